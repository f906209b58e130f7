//! The staged step that every model family implements, so that one
//! scheduler serves any of them (the tiny AdaWAM in [`crate::pipeline`],
//! Fast-WAM in [`crate::fastwam::staged`]).
//!
//! ```text
//!  perceive (all rows)        encoder, router ─► bits per row
//!  reason   (<TR> rows)       begin ─► advance (one token) … ─► finish: the subtask in force;
//!                             rows join between tokens and leave when done
//!  imagine  (<VR> rows)       begin ─► advance … advance ─► finish: foresight
//!  act      (all rows)        the action expert, with foresight where it ran
//! ```
//!
//! The stages take and return model-owned values ([`StagedModel::Perception`],
//! [`StagedModel::Foresight`], …) that live on the model's device; a
//! scheduler only moves them between queues. The episode is the one value
//! that leaves the executor: sessions hold it as a [`BoxedEpisode`], read
//! its [`Episode`] summary and snapshot it, and hand it back for the next
//! step.

use std::any::Any;
use std::fmt;
use std::sync::Arc;

use serde::Serialize;

use crate::config::{ActionSpec, ObservationSpec};
use crate::error::ModelError;
use crate::memory_plan::MemoryPlan;
use crate::mode::ReasoningMode;
use crate::observation::{Observation, PreparedObservation};
use crate::step::{ModuleTimings, RouterDecision, StepOutput, StepRequest};

/// One session's episode as the serving layers see it: a summary, a
/// snapshot, a restart. The model family's own type is behind it.
pub trait Episode: fmt::Debug + Send + 'static {
    /// The task instruction l.
    fn task(&self) -> &str;
    /// The subtask in force c_t.
    fn subtask(&self) -> &str;
    /// Chunks produced in this episode.
    fn step(&self) -> u64;
    /// The episode's noise seed.
    fn seed(&self) -> u64;
    /// Latent frames kept for the next step.
    fn history_frames(&self) -> usize;
    /// A self-describing snapshot that [`StagedModel::restore_episode`] reads.
    fn to_snapshot(&self) -> Result<Vec<u8>, ModelError>;
    /// The same task and seed at step 0.
    fn restart(&self) -> BoxedEpisode;
    /// A copy (tensors shared: episodes are never modified in place, a
    /// step returns the next one).
    fn clone_boxed(&self) -> BoxedEpisode;
    /// For the executor's downcast to the family's type.
    fn as_any(&self) -> &dyn Any;
}

/// An episode of any family, as a session holds it.
pub type BoxedEpisode = Box<dyn Episode>;

impl Clone for BoxedEpisode {
    fn clone(&self) -> Self {
        self.clone_boxed()
    }
}

/// The family's episode type behind `episode`, or a clear error when it
/// belongs to another family (e.g. a snapshot restored onto the wrong server).
pub fn downcast_episode<E: Episode>(episode: &BoxedEpisode) -> Result<&E, ModelError> {
    episode.as_any().downcast_ref::<E>().ok_or_else(|| {
        ModelError::InvalidRequest("episode: it belongs to another model family".into())
    })
}

/// Which stages a model has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Capabilities {
    /// A Dynamic Router decides the bits (without one, both stay off unless
    /// the mode forces them).
    pub router: bool,
    /// A text reasoner can write subtasks (`<TR>`).
    pub text_reasoner: bool,
    /// A video model can dream foresight (`<VR>`).
    pub visual_reasoner: bool,
}

impl Capabilities {
    /// The mode of a session that names none: adaptive where a router
    /// decides, action-only where none does.
    pub fn default_mode(&self) -> ReasoningMode {
        if self.router {
            ReasoningMode::Adaptive
        } else {
            ReasoningMode::ActionOnly
        }
    }

    /// Refuses a mode that needs a stage this model lacks, naming it: a
    /// router (adaptive, no_text_reasoning, no_visual_reasoning) or a
    /// stage it forces on.
    pub fn check_mode(&self, mode: ReasoningMode) -> Result<(), String> {
        let needs_router = matches!(
            mode,
            ReasoningMode::Adaptive
                | ReasoningMode::NoTextReasoning
                | ReasoningMode::NoVisualReasoning
        );
        if needs_router && !self.router {
            return Err(format!(
                "mode `{mode}`: this model has no router to decide the bits; use action_only, \
                 always_visual or forced:tr=0,vr=0|1"
            ));
        }
        let (text, visual) = match mode {
            ReasoningMode::AlwaysVisual => (false, true),
            ReasoningMode::Forced { text, visual } => (text, visual),
            _ => (false, false),
        };
        if text && !self.text_reasoner {
            return Err(format!(
                "mode `{mode}`: this model has no text reasoner, so <TR> cannot be forced on"
            ));
        }
        if visual && !self.visual_reasoner {
            return Err(format!(
                "mode `{mode}`: this model has no video model, so <VR> cannot be forced on"
            ));
        }
        Ok(())
    }
}

/// What a loaded model is, for the model-info APIs and the wire layers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelSpec {
    /// The family (`tiny`, `fastwam`).
    pub family: String,
    /// The model's name.
    pub name: String,
    /// What an observation must hold.
    pub observation: ObservationSpec,
    /// The chunk's shape.
    pub action: ActionSpec,
    /// Its stages.
    pub capabilities: Capabilities,
    /// The full configuration, as the family writes it.
    pub config: serde_json::Value,
    /// Where the weights came from.
    pub origin: String,
    /// Parameter count.
    pub parameters: u64,
    /// Device, e.g. `Cpu` or `Cuda(0)`.
    pub device: String,
    /// Dtype of weights and activations.
    pub dtype: String,
}

/// Turns a validated observation into the model's input tensors, on the
/// host, off the executor (API threads call it before admission).
pub trait ObservationPreparer: fmt::Debug + Send + Sync {
    /// The observation's tensors, or the error naming the bad field.
    fn prepare(&self, observation: &Observation) -> Result<PreparedObservation, ModelError>;
}

/// Per-row results of [`StagedModel::perceive`] that the scheduler reads.
pub trait Perceived {
    /// The router's probabilities and the bits applied.
    fn router(&self) -> RouterDecision;
    /// Module times so far.
    fn timings(&self) -> ModuleTimings;
    /// `<TR>` fired: [`StagedModel::reason`] before the next stage.
    fn wants_text(&self) -> bool {
        self.router().text
    }
    /// `<VR>` fired: [`StagedModel::imagine_begin`] before [`StagedModel::act`].
    fn wants_foresight(&self) -> bool {
        self.router().visual
    }
}

/// A text decode in progress (iteration-level batching): rows join it
/// between tokens with [`StagedModel::reason_join`] and leave it as soon as
/// they are done.
pub trait Decoding {
    /// Rows still decoding.
    fn active(&self) -> usize;
}

/// The decode of a family without a text reasoner: it never holds a row.
#[derive(Debug, Default)]
pub struct NoDecode;

impl Decoding for NoDecode {
    fn active(&self) -> usize {
        0
    }
}

/// A video pass in progress.
pub trait Imagined {
    /// Flow steps still to run.
    fn steps_left(&self) -> usize;
    /// Every flow step has run.
    fn done(&self) -> bool {
        self.steps_left() == 0
    }
}

/// The staged step (see the module docs). Every method takes a batch; a
/// libtorch failure is a [`ModelError`] for the whole call and changes no
/// input.
pub trait StagedModel: Send + 'static {
    /// The family's episode.
    type Episode: Episode + Clone;
    /// Stage-1 output of one row.
    type Perception: Perceived + Send;
    /// A text decode in progress.
    type Decode: Decoding + Send;
    /// A video pass in progress.
    type Imagining: Imagined + Send;
    /// Stage-2 output of one row.
    type Foresight: Send;

    /// What the model is.
    fn spec(&self) -> ModelSpec;
    /// The most rows one text decode may hold (its preallocated KV cache),
    /// when the model bounds it; the scheduler's text stage never holds
    /// more than this or `max_batch`, whichever is smaller.
    fn max_text_rows(&self) -> Option<usize> {
        None
    }
    /// What the loaded model holds on its device, when the family
    /// describes it ([`crate::memory_plan`]); the server derives its
    /// session limit from it.
    fn memory_plan(&self) -> Option<MemoryPlan> {
        None
    }
    /// Sizes the model's per-session caches for at most `sessions`
    /// sessions (the limit the server enforces).
    fn hold_sessions(&self, _sessions: usize) {}
    /// The host-side observation converter.
    fn preparer(&self) -> Arc<dyn ObservationPreparer>;
    /// A new episode of `task` with noise seed `seed`.
    fn new_episode(&self, task: &str, seed: u64) -> Result<Self::Episode, ModelError>;
    /// An episode from [`Episode::to_snapshot`]'s bytes, refused when they
    /// are not this model's.
    fn restore_episode(&self, snapshot: &[u8]) -> Result<Self::Episode, ModelError>;
    /// Encoder and router on every row; the bits decided per row's mode.
    fn perceive(
        &self,
        batch: &[StepRequest<'_, Self::Episode>],
    ) -> Result<Vec<Self::Perception>, ModelError>;
    /// Starts a text decode over `rows` (`<TR>` fired): their prompts are
    /// prefilled and their first tokens chosen. Row `i` of the decode is
    /// `rows[i]`.
    fn reason_begin(&self, rows: &[&Self::Perception]) -> Result<Self::Decode, ModelError>;
    /// Adds `rows` to a decode in flight, prefilled; they take the next
    /// indices, in order, and decode from their first token alongside the
    /// rows already there. A row's tokens do not depend on which rows share
    /// the decode, or when it joined.
    fn reason_join(
        &self,
        decode: &mut Self::Decode,
        rows: &[&Self::Perception],
    ) -> Result<(), ModelError>;
    /// One token for every active row. Returns the indices of the rows that
    /// finished with it (end of text or the length limit); they leave the
    /// decode.
    fn reason_advance(&self, decode: &mut Self::Decode) -> Result<Vec<usize>, ModelError>;
    /// Writes the subtask each finished row wrote (its index, its
    /// perception) into its perception, with its embedding and timing.
    fn reason_finish(
        &self,
        decode: &mut Self::Decode,
        rows: &mut [(usize, &mut Self::Perception)],
    ) -> Result<(), ModelError>;
    /// Starts one batched video pass over `rows`.
    fn imagine_begin(&self, rows: &[&Self::Perception]) -> Result<Self::Imagining, ModelError>;
    /// Runs up to `steps` more flow steps.
    fn imagine_advance(&self, pass: &mut Self::Imagining, steps: usize) -> Result<(), ModelError>;
    /// The foresight of each of `rows` (the rows the pass began with).
    fn imagine_finish(
        &self,
        pass: Self::Imagining,
        rows: &[&Self::Perception],
    ) -> Result<Vec<Self::Foresight>, ModelError>;
    /// The action stage over every row; the chunks and the next episodes, in order.
    fn act(
        &self,
        rows: Vec<(Self::Perception, Option<Self::Foresight>)>,
    ) -> Result<Vec<StepOutput<Self::Episode>>, ModelError>;

    /// All stages in order on one batch, as a scheduler runs them when
    /// nothing else is waiting. Returns one output per request, in order.
    fn step(
        &self,
        batch: &[StepRequest<'_, Self::Episode>],
    ) -> Result<Vec<StepOutput<Self::Episode>>, ModelError> {
        let rows = self.perceive(batch)?;
        self.act(self.reason_and_imagine(rows)?)
    }

    /// The text stage on `rows`, start to end: one decode of them all.
    fn reason(&self, rows: &mut [&mut Self::Perception]) -> Result<(), ModelError> {
        if rows.is_empty() {
            return Ok(());
        }
        let mut decode = {
            let refs: Vec<&Self::Perception> = rows.iter().map(|p| &**p).collect();
            self.reason_begin(&refs)?
        };
        let mut finished = Vec::with_capacity(rows.len());
        while decode.active() > 0 {
            finished.extend(self.reason_advance(&mut decode)?);
        }
        let mut by_index: Vec<(usize, &mut Self::Perception)> = rows
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| finished.contains(i))
            .map(|(i, p)| (i, &mut **p))
            .collect();
        self.reason_finish(&mut decode, &mut by_index)
    }

    /// The middle stages, unpaused: [`reason`](Self::reason) on the `<TR>`
    /// rows, then one whole video pass over the `<VR>` rows. Returns every
    /// row, in order, with its foresight where `<VR>` fired.
    #[allow(clippy::type_complexity)]
    fn reason_and_imagine(
        &self,
        mut rows: Vec<Self::Perception>,
    ) -> Result<Vec<(Self::Perception, Option<Self::Foresight>)>, ModelError> {
        {
            let mut text: Vec<&mut Self::Perception> =
                rows.iter_mut().filter(|p| p.wants_text()).collect();
            if !text.is_empty() {
                self.reason(&mut text)?;
            }
        }
        let seeing: Vec<&Self::Perception> = rows.iter().filter(|p| p.wants_foresight()).collect();
        let foresight = if seeing.is_empty() {
            Vec::new()
        } else {
            let mut pass = self.imagine_begin(&seeing)?;
            self.imagine_advance(&mut pass, usize::MAX)?;
            self.imagine_finish(pass, &seeing)?
        };
        let mut foresight = foresight.into_iter();
        Ok(rows
            .into_iter()
            .map(|p| {
                let f = if p.wants_foresight() {
                    foresight.next()
                } else {
                    None
                };
                (p, f)
            })
            .collect())
    }
}
