//! Fast-WAM as a [`StagedModel`], so that the scheduler serves it like any
//! other family: many sessions per batch, the `<VR>` (IDM) rows apart from
//! the action-only (first-frame) rows, the video pass preemptible between
//! flow steps.
//!
//! | stage | Fast-WAM |
//! |---|---|
//! | perceive | the layout's canvas through the VAE encoder, the prompt's umT5 embedding (cached), the normalized state; no router: both bits come from the mode |
//! | reason | none: Fast-WAM has no text reasoner (a mode forcing `<TR>` is refused) |
//! | imagine | the IDM dream: the video expert denoises the future latents, one flow step per advance |
//! | act | the video prefill (current frame, or the dreamed video), then the action expert's flow over it |
//!
//! A Fast-WAM episode is the task, the seed and the step: the model keeps
//! no latent history (each chunk conditions on the current frame only).
//!
//! **AdaWAM** (family `adawam`, the `adawam` section): perceive also runs
//! the Dynamic Router on `[pooled z_t ‖ e_l ‖ e_c]` and the mode decides the
//! bits from its; `reason` is Qwen3-VL writing the next subtask from the
//! current views, the task and the subtask in force, decoded
//! iteration-level ([`super::text_reasoner`]); both experts condition on
//! the umT5 embedding of the subtask in force (re-encoded when `<TR>`
//! writes a new one, cached by text), and the episode carries the subtask.

use std::any::Any;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::layout::{libero_gripper, Layout, Normalization};
use super::model::{ChunkContext, ChunkMode, DreamPass};
use super::policy::{FastWamPolicy, NoiseSpec, StageOutputs};
use super::text_reasoner::ReasonerDecode;
use crate::config::{ActionSpec, ObservationSpec};
use crate::error::ModelError;
use crate::flow::NoiseStream;
use crate::memory_plan::MemoryPlan;
use crate::mode::ReasoningMode;
use crate::observation::ImageU8;
use crate::observation::{check_state, Observation, PreparedObservation};
use crate::realtime_chunking::{ActionPrefix, Guidance};
use crate::runtime::{guarded, stopwatch};
use crate::staged::{
    BoxedEpisode, Capabilities, Episode, Imagined, ModelSpec, ObservationPreparer, Perceived,
    StagedModel,
};
use crate::step::{
    ActionChunk, DreamFrame, ModuleTimings, RouterDecision, StepOutput, StepRequest,
};

pub use super::model::IDM_FRAMES;

const SNAPSHOT_FORMAT: &str = "fastwam-episode";
const SNAPSHOT_VERSION: u32 = 1;

/// One session's Fast-WAM episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FastWamEpisode {
    /// The task instruction (the prompt).
    pub task: String,
    /// AdaWAM: the subtask in force, once the text reasoner wrote one
    /// (absent: the task is in force).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subtask: Option<String>,
    /// Chunks produced so far; selects the noise.
    pub step: u64,
    /// The noise seed.
    pub seed: u64,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Snapshot {
    format: String,
    version: u32,
    #[serde(flatten)]
    episode: FastWamEpisode,
}

impl Episode for FastWamEpisode {
    fn task(&self) -> &str {
        &self.task
    }

    fn subtask(&self) -> &str {
        self.subtask.as_deref().unwrap_or(&self.task)
    }

    fn step(&self) -> u64 {
        self.step
    }

    fn seed(&self) -> u64 {
        self.seed
    }

    fn history_frames(&self) -> usize {
        0
    }

    /// JSON: `{"format": "fastwam-episode", "version": 1, "task", "step",
    /// "seed"}`, and `"subtask"` once an AdaWAM reasoner wrote one.
    fn to_snapshot(&self) -> Result<Vec<u8>, ModelError> {
        serde_json::to_vec(&Snapshot {
            format: SNAPSHOT_FORMAT.into(),
            version: SNAPSHOT_VERSION,
            episode: self.clone(),
        })
        .map_err(|e| ModelError::Internal(format!("episode snapshot: {e}")))
    }

    fn restart(&self) -> BoxedEpisode {
        Box::new(FastWamEpisode {
            step: 0,
            subtask: None,
            ..self.clone()
        })
    }

    fn clone_boxed(&self) -> BoxedEpisode {
        Box::new(self.clone())
    }

    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The host-side converter: the layout's canvas `[1, 3, H, W]` in [−1, 1]
/// and the normalized state.
#[derive(Debug)]
struct Preparer {
    layout: Layout,
    turn_views_180: bool,
    normalization: Normalization,
    proprio_dim: usize,
}

impl ObservationPreparer for Preparer {
    fn prepare(&self, observation: &Observation) -> Result<PreparedObservation, ModelError> {
        check_state(&observation.state, self.proprio_dim)?;
        Ok(PreparedObservation {
            prefix: None,
            images: self
                .layout
                .canvas_tensor(&observation.images, self.turn_views_180)?,
            state: Tensor::from_slice(&self.normalization.normalize_state(&observation.state)),
        })
    }
}

/// The layout's views of a prepared canvas (`[1, 3, H, W]` in [−1, 1],
/// exactly the cameras' 8-bit values), for the text reasoner.
fn canvas_views(canvas: &Tensor, layout: Layout) -> Result<Vec<ImageU8>, ModelError> {
    let c = canvas.squeeze_dim(0);
    let (_, h, w) = c.size3()?;
    let bytes = guarded(|| {
        Ok(Vec::<u8>::try_from(
            ((c.to_kind(Kind::Float) + 1.0) * 127.5)
                .round()
                .clamp(0.0, 255.0)
                .permute([1, 2, 0])
                .contiguous()
                .to_kind(Kind::Uint8)
                .flatten(0, -1),
        )?)
    })?;
    let image = ImageU8 {
        height: h as usize,
        width: w as usize,
        channels: 3,
        data: bytes,
    };
    Ok(layout
        .split_canvas(&image)
        .into_iter()
        .map(|(_, v)| v)
        .collect())
}

/// Stage-1 output of one row, on the model's device.
#[derive(Debug)]
pub struct FastWamPerception {
    episode: FastWamEpisode,
    latent: Tensor,
    /// The umT5 embedding of the subtask in force (the task for Fast-WAM).
    text: Tensor,
    /// The subtask in force; the reasoner's answer once `<TR>` ran.
    subtask: String,
    /// The current views for the text reasoner (only when `<TR>` fired).
    views: Vec<ImageU8>,
    /// Whether the reasoner's answer ended on an end-of-sequence token
    /// (`Some(false)`: cut at `max_new_tokens`).
    reasoned: Option<bool>,
    state: Tensor,
    noise: NoiseSpec,
    router: RouterDecision,
    return_dreams: bool,
    prefix: Option<ActionPrefix>,
    timings: ModuleTimings,
}

impl Perceived for FastWamPerception {
    fn router(&self) -> RouterDecision {
        self.router
    }

    fn timings(&self) -> ModuleTimings {
        self.timings
    }
}

/// An IDM dream in progress over several rows.
#[derive(Debug)]
pub struct FastWamImagining {
    rows: usize,
    context: ChunkContext,
    pass: DreamPass,
    time: Duration,
}

impl Imagined for FastWamImagining {
    fn steps_left(&self) -> usize {
        self.pass.remaining()
    }
}

/// One row's dream: the denoised latents `[C, 1 + K, h, w]` and, when
/// asked for, their frames.
#[derive(Debug)]
pub struct FastWamForesight {
    video: Tensor,
    dreams: Vec<DreamFrame>,
    time: Duration,
}

/// What the action stage made for one row: the step output and every
/// stage's tensors (for the parity dump).
pub(crate) struct RowResult {
    pub(crate) output: StepOutput<FastWamEpisode>,
    pub(crate) stages: StageOutputs,
}

impl FastWamPolicy {
    /// Stage 1 on rows of (episode, prepared observation, noise, mode,
    /// return dreams): one VAE call for the batch, the prompts from the
    /// cache.
    pub(crate) fn perceive_rows(
        &self,
        rows: Vec<(
            FastWamEpisode,
            &PreparedObservation,
            NoiseSpec,
            ReasoningMode,
            bool,
        )>,
    ) -> Result<Vec<FastWamPerception>, ModelError> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let (device, kind) = (self.core().device(), self.core().kind());
        let elapsed = stopwatch(device);
        let t0 = Instant::now();
        let subtasks: Vec<String> = rows.iter().map(|r| r.0.subtask().to_string()).collect();
        let texts = subtasks
            .iter()
            .map(|t| self.prompt_embedding(t, "subtask"))
            .collect::<Result<Vec<_>, _>>()?;
        let latent = guarded(|| {
            let pixels = Tensor::cat(&rows.iter().map(|r| &r.1.images).collect::<Vec<_>>(), 0)
                .to_device(device)
                .to_kind(kind);
            Ok(self.vae().encode(&pixels))
        })?;
        let took = elapsed(t0);
        // The router's probabilities, `[B, 2]` on the CPU.
        let t1 = Instant::now();
        // Per row, the router's (<TR>, <VR>) probabilities, when there is one.
        let probs: Option<Vec<(f32, f32)>> = match self.router() {
            Some(router) => {
                let tasks = rows
                    .iter()
                    .map(|r| self.prompt_embedding(&r.0.task, "task").map(|e| e.1))
                    .collect::<Result<Vec<_>, _>>()?;
                let p = guarded(|| {
                    let pooled_sub: Vec<&Tensor> = texts.iter().map(|t| &t.1).collect();
                    let p = router.probabilities(
                        &latent,
                        &Tensor::stack(&tasks, 0),
                        &Tensor::stack(&pooled_sub, 0),
                    );
                    Ok(Vec::<f32>::try_from(
                        p.flatten(0, -1).to_device(tch::Device::Cpu),
                    )?)
                })?;
                Some(p.chunks(2).map(|c| (c[0], c[1])).collect())
            }
            None => None,
        };
        let router_time = match probs {
            Some(_) => elapsed(t1),
            None => Duration::ZERO,
        };
        let layout = self.layout();
        let has_reasoner = self.reasoner().is_some();
        rows.into_iter()
            .zip(texts)
            .zip(subtasks)
            .enumerate()
            .map(
                |(i, (((episode, obs, noise, mode, return_dreams), text), subtask))| {
                    let router = match (self.router(), &probs) {
                        (Some(r), Some(p)) => {
                            let ((tp, vp), c) = (p[i], r.config());
                            let (text_bit, visual) =
                                mode.decide(tp > c.text_threshold, vp > c.visual_threshold);
                            RouterDecision {
                                text_prob: tp,
                                visual_prob: vp,
                                text: text_bit,
                                visual,
                                input_novelty: None,
                            }
                        }
                        _ => {
                            // No router: the bits are the mode's, the probabilities those bits.
                            let (text_bit, visual) = mode.decide(false, false);
                            RouterDecision {
                                text_prob: f32::from(u8::from(text_bit)),
                                visual_prob: f32::from(u8::from(visual)),
                                text: text_bit,
                                visual,
                                input_novelty: None,
                            }
                        }
                    };
                    let views = if router.text && has_reasoner {
                        canvas_views(&obs.images, layout)?
                    } else {
                        Vec::new()
                    };
                    Ok(FastWamPerception {
                        episode,
                        latent: latent.get(i as i64),
                        text: text.0,
                        subtask,
                        views,
                        reasoned: None,
                        state: obs.state.shallow_clone(),
                        noise,
                        router,
                        return_dreams,
                        prefix: obs.prefix.clone(),
                        timings: ModuleTimings {
                            encoder: took,
                            router: router_time,
                            ..ModuleTimings::default()
                        },
                    })
                },
            )
            .collect()
    }

    fn stack(rows: &[&FastWamPerception], f: fn(&FastWamPerception) -> &Tensor) -> Tensor {
        Tensor::stack(&rows.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
    }

    fn dream_frames(&self, video: &Tensor) -> Result<Vec<DreamFrame>, ModelError> {
        let frames = self.decode_dreams(video)?;
        let layout = self.layout();
        Ok(frames
            .iter()
            .enumerate()
            .skip(1) // frame 0 is the current frame's reconstruction
            .flat_map(|(t, canvas)| {
                layout
                    .split_canvas(canvas)
                    .into_iter()
                    .map(move |(camera, image)| DreamFrame {
                        future: t,
                        camera,
                        image,
                    })
            })
            .collect())
    }

    /// The action stage: one call for the first-frame rows and one for the
    /// rows with a dream.
    pub(crate) fn act_rows(
        &self,
        rows: Vec<(FastWamPerception, Option<FastWamForesight>)>,
    ) -> Result<Vec<RowResult>, ModelError> {
        let cfg = self.config().clone();
        let (h, a) = (cfg.action_horizon, cfg.action_dit.action_dim);
        let elapsed = stopwatch(self.core().device());
        let b = rows.len();
        // Per row: its chunk, first velocity, time, and its prefix in the
        // model's space (made once, for the guidance and the follow).
        #[allow(clippy::type_complexity)]
        let mut results: Vec<Option<(Tensor, Tensor, Duration, Option<ActionPrefix>)>> =
            (0..b).map(|_| None).collect();
        let norm = &self.pipeline().normalization;
        let libero = self.layout() == Layout::Libero;
        // One call per kind of row: first-frame or IDM, with or without a
        // real-time chunking prefix (guided rows are sampled apart, so the
        // others' chunks are unchanged).
        let kinds = [
            (ChunkMode::FirstFrame, false),
            (ChunkMode::Idm, false),
            (ChunkMode::FirstFrame, true),
            (ChunkMode::Idm, true),
        ];
        for (mode, guided) in kinds {
            let group: Vec<usize> = (0..b)
                .filter(|&i| {
                    (rows[i].1.is_some() == (mode == ChunkMode::Idm))
                        && (rows[i].0.prefix.is_some() == guided)
                })
                .collect();
            if group.is_empty() {
                continue;
            }
            let t0 = Instant::now();
            let refs: Vec<&FastWamPerception> = group.iter().map(|&i| &rows[i].0).collect();
            let ctx = self.core().chunk_context(
                &Self::stack(&refs, |p| &p.text),
                &Self::stack(&refs, |p| &p.state),
            )?;
            let video = match mode {
                ChunkMode::FirstFrame => Self::stack(&refs, |p| &p.latent),
                ChunkMode::Idm => Tensor::stack(
                    &group
                        .iter()
                        .filter_map(|&i| rows[i].1.as_ref().map(|f| &f.video))
                        .collect::<Vec<_>>(),
                    0,
                ),
            };
            let noise = Tensor::cat(
                &refs
                    .iter()
                    .map(|p| self.noise(&p.noise, &[1, h, a], NoiseStream::Action))
                    .collect::<Result<Vec<_>, _>>()?,
                0,
            );
            let mut targets: Vec<Option<ActionPrefix>> = refs
                .iter()
                .map(|p| {
                    p.prefix
                        .as_ref()
                        .map(|f| f.normalized(|r| norm.normalize_action(r, libero)))
                })
                .collect();
            let prefixes: Vec<&ActionPrefix> = targets.iter().flatten().collect();
            let guidance = (!prefixes.is_empty()).then(|| {
                Guidance::new(
                    &prefixes,
                    h as usize,
                    a as usize,
                    self.core().kind(),
                    self.core().device(),
                )
            });
            let cache = self.core().prefill(&video, &ctx, mode)?;
            let (actions, velocity) =
                self.core()
                    .sample_actions(&cache, &ctx, &noise, guidance.as_ref())?;
            let took = elapsed(t0);
            for (j, &i) in group.iter().enumerate() {
                results[i] = Some((
                    actions.get(j as i64),
                    velocity.get(j as i64),
                    took,
                    targets[j].take(),
                ));
            }
        }
        rows.into_iter()
            .zip(results)
            .map(|((p, foresight), r)| {
                let (chunk, velocity0, took, target) = r.ok_or_else(|| {
                    ModelError::Internal("a row of the action stage got no chunk".into())
                })?;
                let normalized = Vec::<f32>::try_from(chunk.flatten(0, -1))?;
                let prefix_follow = target.map(|t| t.follow(&normalized, a as usize));
                let mut actions = norm.denormalize_action(&normalized);
                if libero {
                    for row in actions.chunks_mut(a as usize) {
                        libero_gripper(row);
                    }
                }
                let mut timings = p.timings;
                timings.action_dit = took;
                let (dreams, video) = match foresight {
                    Some(f) => {
                        timings.video_dit = f.time;
                        (f.dreams, Some(f.video.to_kind(Kind::Float)))
                    }
                    None => (Vec::new(), None),
                };
                let next = FastWamEpisode {
                    step: p.episode.step + 1,
                    subtask: (p.subtask != p.episode.task).then(|| p.subtask.clone()),
                    ..p.episode.clone()
                };
                Ok(RowResult {
                    output: StepOutput {
                        chunk: ActionChunk {
                            step: p.episode.step,
                            horizon: h as usize,
                            action_dim: a as usize,
                            prefix_follow,
                            actions,
                            router: p.router,
                            subtask: p.subtask.clone(),
                            subtask_truncated: p.reasoned == Some(false),
                            dreams,
                            timings,
                        },
                        episode: next,
                    },
                    stages: StageOutputs {
                        latent: p.latent,
                        text: p.text,
                        velocity0,
                        chunk,
                        video,
                    },
                })
            })
            .collect()
    }
}

impl StagedModel for FastWamPolicy {
    type Episode = FastWamEpisode;
    type Perception = FastWamPerception;
    type Decode = ReasonerDecode;
    type Imagining = FastWamImagining;
    type Foresight = FastWamForesight;

    fn spec(&self) -> ModelSpec {
        let cfg = self.config();
        let layout = self.layout();
        let views = layout.views();
        let first = views[0];
        ModelSpec {
            family: cfg.family.clone(),
            name: format!("{}-{}", cfg.family, layout.name()),
            observation: ObservationSpec {
                cameras: layout.cameras(),
                image_height: first.size.0 as usize,
                image_width: first.size.1 as usize,
                state_dim: cfg.proprio_dim as usize,
                camera_sizes: views.iter().any(|v| v.size != first.size).then(|| {
                    views
                        .iter()
                        .map(|v| [v.size.0 as usize, v.size.1 as usize])
                        .collect()
                }),
            },
            action: ActionSpec {
                action_dim: cfg.action_dit.action_dim as usize,
                chunk_len: cfg.action_horizon as usize,
                execute_len: None,
            },
            capabilities: Capabilities {
                router: self.router().is_some(),
                text_reasoner: self.reasoner().is_some(),
                visual_reasoner: true,
            },
            config: serde_json::to_value(cfg).unwrap_or_default(),
            origin: self.origin().to_string(),
            parameters: self.parameter_count(),
            device: format!("{:?}", self.core().device()),
            dtype: format!("{:?}", self.core().kind()),
        }
    }

    /// AdaWAM: one KV-cache group (`adawam.text_reasoner.decode_slots`).
    fn max_text_rows(&self) -> Option<usize> {
        self.reasoner().map(|r| r.config().decode_slots)
    }

    fn memory_plan(&self) -> Option<MemoryPlan> {
        Some(FastWamPolicy::memory_plan(self))
    }

    fn hold_sessions(&self, sessions: usize) {
        FastWamPolicy::hold_sessions(self, sessions);
    }

    fn preparer(&self) -> Arc<dyn ObservationPreparer> {
        Arc::new(Preparer {
            layout: self.layout(),
            turn_views_180: self.pipeline().turn_views_180,
            normalization: self.pipeline().normalization.clone(),
            proprio_dim: self.config().proprio_dim as usize,
        })
    }

    /// Embeds the task once (into the prompt cache), so that a bad task
    /// fails here.
    fn new_episode(&self, task: &str, seed: u64) -> Result<FastWamEpisode, ModelError> {
        let _ = self.text_embedding(task)?;
        Ok(FastWamEpisode {
            task: task.trim().to_string(),
            subtask: None,
            step: 0,
            seed,
        })
    }

    fn restore_episode(&self, snapshot: &[u8]) -> Result<FastWamEpisode, ModelError> {
        let bad = |m: String| ModelError::InvalidRequest(format!("episode snapshot: {m}"));
        let s: Snapshot = serde_json::from_slice(snapshot).map_err(|e| bad(e.to_string()))?;
        if s.format != SNAPSHOT_FORMAT || s.version != SNAPSHOT_VERSION {
            return Err(bad(format!(
                "format {} v{} (this model reads {SNAPSHOT_FORMAT} v{SNAPSHOT_VERSION})",
                s.format, s.version
            )));
        }
        Ok(s.episode)
    }

    fn perceive(
        &self,
        batch: &[StepRequest<'_, FastWamEpisode>],
    ) -> Result<Vec<FastWamPerception>, ModelError> {
        self.perceive_rows(
            batch
                .iter()
                .map(|r| {
                    let noise = NoiseSpec::Seeded {
                        seed: r.episode.seed,
                        step: r.episode.step,
                    };
                    (
                        r.episode.clone(),
                        r.observation,
                        noise,
                        r.mode,
                        r.return_dreams,
                    )
                })
                .collect(),
        )
    }

    fn reason_begin(&self, rows: &[&FastWamPerception]) -> Result<ReasonerDecode, ModelError> {
        let mut decode = ReasonerDecode::default();
        self.reason_join(&mut decode, rows)?;
        Ok(decode)
    }

    /// Prefills the rows' prompts (their views, task and subtask in force).
    fn reason_join(
        &self,
        decode: &mut ReasonerDecode,
        rows: &[&FastWamPerception],
    ) -> Result<(), ModelError> {
        if rows.is_empty() {
            return Ok(());
        }
        let Some(reasoner) = self.reasoner() else {
            return Err(ModelError::InvalidRequest(
                "this Fast-WAM model has no text reasoner (<TR>)".into(),
            ));
        };
        let prompts = rows
            .iter()
            .map(|p| reasoner.prepare(&p.views, &p.episode.task, &p.subtask))
            .collect::<Result<Vec<_>, _>>()?;
        reasoner.join(decode, &prompts)
    }

    fn reason_advance(&self, decode: &mut ReasonerDecode) -> Result<Vec<usize>, ModelError> {
        match self.reasoner() {
            Some(r) => r.advance(decode),
            None => Ok(Vec::new()),
        }
    }

    /// The answer becomes the subtask in force (an empty one keeps the old),
    /// re-embedded for the experts; the decode's time is the row's.
    fn reason_finish(
        &self,
        decode: &mut ReasonerDecode,
        rows: &mut [(usize, &mut FastWamPerception)],
    ) -> Result<(), ModelError> {
        let Some(reasoner) = self.reasoner() else {
            return Ok(());
        };
        let elapsed = stopwatch(self.core().device());
        for (i, p) in rows.iter_mut() {
            let g = decode.take(*i).ok_or_else(|| {
                ModelError::Internal(format!(
                    "reason_finish: row {i} of the decode has not finished"
                ))
            })?;
            let t0 = Instant::now();
            let answer = reasoner.text_of(&g)?;
            if !answer.is_empty() && answer != p.subtask {
                p.text = self.prompt_embedding(&answer, "subtask")?.0;
                p.subtask = answer;
            }
            p.reasoned = Some(g.ended);
            p.views = Vec::new();
            p.timings.text_reasoner = decode.compute(*i) + elapsed(t0);
        }
        Ok(())
    }

    /// The chunk context of the rows and their dream's initial noise (the
    /// current latent in frame 0).
    fn imagine_begin(&self, rows: &[&FastWamPerception]) -> Result<FastWamImagining, ModelError> {
        let elapsed = stopwatch(self.core().device());
        let t0 = Instant::now();
        let context = self.core().chunk_context(
            &Self::stack(rows, |p| &p.text),
            &Self::stack(rows, |p| &p.state),
        )?;
        let latent = Self::stack(rows, |p| &p.latent);
        let s = latent.size();
        let shape = [1, s[1], IDM_FRAMES, s[3], s[4]];
        let noise = Tensor::cat(
            &rows
                .iter()
                .map(|p| self.noise(&p.noise, &shape, NoiseStream::Video))
                .collect::<Result<Vec<_>, _>>()?,
            0,
        );
        let pass = self.core().dream_begin(&latent, &noise)?;
        Ok(FastWamImagining {
            rows: rows.len(),
            context,
            pass,
            time: elapsed(t0),
        })
    }

    fn imagine_advance(&self, pass: &mut FastWamImagining, steps: usize) -> Result<(), ModelError> {
        let elapsed = stopwatch(self.core().device());
        let t0 = Instant::now();
        self.core()
            .dream_advance(&mut pass.pass, &pass.context, steps)?;
        pass.time += elapsed(t0);
        Ok(())
    }

    fn imagine_finish(
        &self,
        pass: FastWamImagining,
        rows: &[&FastWamPerception],
    ) -> Result<Vec<FastWamForesight>, ModelError> {
        if !pass.done() || pass.rows != rows.len() {
            return Err(ModelError::InvalidRequest(format!(
                "imagine_finish: {} flow steps left in a pass of {} rows; given {} rows",
                pass.steps_left(),
                pass.rows,
                rows.len()
            )));
        }
        let elapsed = stopwatch(self.core().device());
        let t0 = Instant::now();
        let video = self.core().dream_finish(pass.pass);
        let mut out = Vec::with_capacity(rows.len());
        for (i, p) in rows.iter().enumerate() {
            let v = video.get(i as i64);
            let dreams = if p.return_dreams && self.has_decoder() {
                self.dream_frames(&v)?
            } else {
                Vec::new()
            };
            out.push((v, dreams));
        }
        let time = pass.time + elapsed(t0);
        Ok(out
            .into_iter()
            .map(|(video, dreams)| FastWamForesight {
                video,
                dreams,
                time,
            })
            .collect())
    }

    fn act(
        &self,
        rows: Vec<(FastWamPerception, Option<FastWamForesight>)>,
    ) -> Result<Vec<StepOutput<FastWamEpisode>>, ModelError> {
        Ok(self.act_rows(rows)?.into_iter().map(|r| r.output).collect())
    }
}
