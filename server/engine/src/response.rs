//! What the service answers: a session's state, and one action chunk with
//! its router decision, timings and dreams. The front ends render these
//! in their own formats; the session keeps its last chunk to answer a
//! retry of the same step (exactly-once steps).

use std::time::Duration;

use adawam_models::realtime_chunking::PrefixFollow;
use adawam_models::{ModuleTimings, ReasoningMode, RouterDecision};
use serde::{Deserialize, Serialize};

/// A session as reported to clients.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionView {
    /// Id.
    pub session_id: String,
    /// Task instruction.
    pub task: String,
    /// Subtask in force.
    pub subtask: String,
    /// Chunks produced in this episode.
    pub step: u64,
    /// Episode seed.
    pub seed: u64,
    /// Mode.
    pub mode: ReasoningMode,
    /// Whether dreams are returned.
    pub return_dreams: bool,
    /// Latent frames in the history ring.
    pub history_frames: usize,
    /// Seconds since last use.
    pub idle_seconds: f64,
}

/// A decoded dream frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DreamPng {
    /// 1-based future offset.
    pub future: usize,
    /// Camera.
    pub camera: String,
    /// PNG bytes.
    #[serde(with = "serde_bytes")]
    pub png: Vec<u8>,
}

/// One chunk as answered. The last one of each session is kept with it
/// (and in the shared store), to answer a retry of the same step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkView {
    /// Session id.
    pub session_id: String,
    /// Step index within the episode.
    pub step: u64,
    /// H.
    pub horizon: usize,
    /// A.
    pub action_dim: usize,
    /// H x A actions, row-major.
    pub actions: Vec<f32>,
    /// Router output and applied bits.
    pub router: RouterDecision,
    /// `<VR>` fired but the dream was skipped (the visual backlog was full).
    pub visual_skipped: bool,
    /// `<TR>` fired but the text stage was skipped (the text backlog was full).
    pub text_skipped: bool,
    /// Subtask in force.
    pub subtask: String,
    /// `<TR>` ran and the reasoner's answer hit its token limit without an
    /// end-of-sequence token (the subtask is the cut answer).
    #[serde(default)]
    pub subtask_truncated: bool,
    /// Queue time.
    pub queue: Duration,
    /// Per-module compute.
    pub compute: ModuleTimings,
    /// The staged model's own time in its stage calls beyond `compute`:
    /// batching the rows into tensors, updating the latent history,
    /// post-processing the actions. Model time, as the in-process step
    /// counts it, not time the server adds.
    #[serde(default)]
    pub staging: Duration,
    /// Dream frames.
    pub dreams: Vec<DreamPng>,
    /// Echo of the client's timestamp.
    pub client_timestamp: Option<f64>,
    /// This is the stored reply of a step already applied, answered again
    /// to a retry that named its step; nothing was computed.
    #[serde(default)]
    pub replayed: bool,
    /// How closely the chunk followed the request's real-time chunking
    /// prefix, when it sent one.
    #[serde(default)]
    pub prefix_follow: Option<PrefixFollow>,
}

impl ChunkView {
    /// The reply's bytes as the shared store keeps them (msgpack).
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        rmp_serde::to_vec_named(self).map_err(|e| format!("encoding the last reply: {e}"))
    }

    /// A reply from [`to_bytes`](Self::to_bytes).
    pub fn from_bytes(bytes: &[u8]) -> Result<ChunkView, String> {
        rmp_serde::from_slice(bytes).map_err(|e| format!("the stored last reply: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reply_round_trips_through_its_stored_bytes() {
        let c = ChunkView {
            session_id: "s".into(),
            step: 3,
            horizon: 2,
            action_dim: 1,
            actions: vec![0.25, -1.5],
            router: RouterDecision {
                text_prob: 0.1,
                visual_prob: 0.9,
                text: false,
                visual: true,
                input_novelty: None,
            },
            visual_skipped: false,
            text_skipped: true,
            subtask: "grasp".into(),
            subtask_truncated: false,
            queue: Duration::from_micros(1500),
            compute: ModuleTimings {
                encoder: Duration::from_millis(2),
                ..Default::default()
            },
            staging: Duration::from_micros(120),
            dreams: vec![DreamPng {
                future: 1,
                camera: "front".into(),
                png: vec![0xff; 1000],
            }],
            client_timestamp: Some(12.5),
            replayed: false,
            prefix_follow: Some(PrefixFollow {
                delay_max_error: 0.5,
                overlap_rms_error: 0.25,
            }),
        };
        let b = c.to_bytes().unwrap();
        // As bytes, 1000 PNG bytes take about 1000; as a list of integers
        // each 0xff would take two.
        assert!(
            b.len() < 1000 + 500,
            "PNG bytes are stored as bytes, not a list: {} bytes",
            b.len()
        );
        assert_eq!(ChunkView::from_bytes(&b).unwrap(), c);
        assert!(ChunkView::from_bytes(&b[..b.len() - 1]).is_err());
    }
}
