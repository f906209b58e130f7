//! The types of one step, shared by every model family: a sample's request,
//! the router's decision, per-module timings, dream frames, the action
//! chunk and the step's output (the chunk and the next episode state).

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::episode::EpisodeState;
use crate::mode::ReasoningMode;
use crate::observation::{ImageU8, PreparedObservation};
use crate::realtime_chunking::PrefixFollow;

/// One sample of a step, for a model whose episodes are `E`.
#[derive(Debug)]
pub struct StepRequest<'a, E = EpisodeState> {
    /// The session's episode context (not modified).
    pub episode: &'a E,
    /// The new observation, already validated.
    pub observation: &'a PreparedObservation,
    /// How the bits are decided.
    pub mode: ReasoningMode,
    /// Decode the dreamed foresight to RGB frames (only when `<VR>` fires).
    pub return_dreams: bool,
}

/// The router's view of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RouterDecision {
    /// σ(`<TR>` logit).
    pub text_prob: f32,
    /// σ(`<VR>` logit).
    pub visual_prob: f32,
    /// Whether the text reasoner ran for this chunk.
    pub text: bool,
    /// Whether the VideoDiT ran for this chunk.
    pub visual: bool,
    /// How unlike the training frames the router's visual input is (its
    /// pooled latent's RMS z-score over the training frames' 99th
    /// percentile: about 1 or below in distribution), when the model
    /// carries the reference (`router.input_reference`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_novelty: Option<f32>,
}

/// Wall time of each module's batched call that this sample took part in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ModuleTimings {
    /// Visual encoder.
    pub encoder: Duration,
    /// Router.
    pub router: Duration,
    /// Text reasoner (decode and re-embedding), zero when `<TR>` did not fire.
    pub text_reasoner: Duration,
    /// VideoDiT (prefill, sampling and dream decoding), zero when `<VR>` did not fire.
    pub video_dit: Duration,
    /// ActionDiT (prefill and sampling).
    pub action_dit: Duration,
}

impl ModuleTimings {
    /// Sum of all modules.
    pub fn total(&self) -> Duration {
        self.encoder + self.router + self.text_reasoner + self.video_dit + self.action_dit
    }
}

/// One decoded dream frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DreamFrame {
    /// 1-based offset into the future (t + k).
    pub future: usize,
    /// Camera name.
    pub camera: String,
    /// The RGB image.
    pub image: ImageU8,
}

/// The chunk for one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    /// Step index of this chunk within the episode (0-based).
    pub step: u64,
    /// H.
    pub horizon: usize,
    /// A.
    pub action_dim: usize,
    /// `H x A` de-normalized actions, row-major.
    pub actions: Vec<f32>,
    /// Router output and the bits that were applied.
    pub router: RouterDecision,
    /// The subtask in force for this chunk (c̃_t).
    pub subtask: String,
    /// `<TR>` ran and the reasoner's answer hit its token limit without an
    /// end-of-sequence token: the subtask is the cut answer.
    pub subtask_truncated: bool,
    /// Decoded foresight, when asked for and `<VR>` fired.
    pub dreams: Vec<DreamFrame>,
    /// Per-module compute time.
    pub timings: ModuleTimings,
    /// How closely the chunk followed the request's real-time chunking
    /// prefix, when it sent one.
    pub prefix_follow: Option<PrefixFollow>,
}

/// A chunk and the episode state to keep for the next step.
#[derive(Debug)]
pub struct StepOutput<E = EpisodeState> {
    /// The chunk.
    pub chunk: ActionChunk,
    /// The next episode state (history, subtask and step advanced).
    pub episode: E,
}
