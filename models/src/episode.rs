//! Per-episode context: the task and its embedding e_l, the subtask in force
//! c_t and its embedding e_{c_t}, the latent history ring z_≤t, the step
//! counter and the seed.
//!
//! The serving layer keeps one [`EpisodeState`] per session and hands it to
//! the adaptive step, which returns the next state; it is never mutated in
//! place, so a failed step leaves the session exactly as it was.

use std::collections::{BTreeMap, HashMap, VecDeque};

use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::error::ModelError;
use crate::text_encoder::TextEmbedding;

/// `format` of an episode snapshot's metadata.
pub const SNAPSHOT_FORMAT: &str = "adawam-episode";
/// Version of the episode snapshot layout.
pub const SNAPSHOT_VERSION: u32 = 1;

/// A bounded ring of the most recent latent frames, each `[N, C]`.
#[derive(Debug)]
pub struct LatentHistory {
    frames: VecDeque<Tensor>,
    capacity: usize,
}

impl LatentHistory {
    /// An empty ring holding at most `capacity` frames.
    pub fn new(capacity: usize) -> Self {
        LatentHistory {
            frames: VecDeque::with_capacity(capacity),
            capacity,
        }
    }

    /// Appends a frame, dropping the oldest past capacity.
    pub fn push(&mut self, frame: Tensor) {
        if self.frames.len() == self.capacity {
            self.frames.pop_front();
        }
        self.frames.push_back(frame);
    }

    /// Frames held, oldest first.
    pub fn frames(&self) -> impl Iterator<Item = &Tensor> {
        self.frames.iter()
    }

    /// Number of frames held.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True before the first step.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Capacity of the ring.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The last `T = capacity` frames of `[held frames…, current]` as
    /// `[T, N, C]`, zero-padded at the front, with a validity mask `[T]`.
    pub fn window_with(&self, current: &Tensor) -> (Tensor, Tensor) {
        let t = self.capacity;
        let mut window: Vec<&Tensor> = self.frames.iter().collect();
        window.push(current);
        let keep = window.len().min(t);
        let window = &window[window.len() - keep..];
        let pad = t - keep;
        let mut parts: Vec<Tensor> = Vec::with_capacity(t);
        if pad > 0 {
            let mut shape = vec![pad as i64];
            shape.extend(current.size());
            parts.push(Tensor::zeros(shape, (current.kind(), current.device())));
        }
        parts.extend(window.iter().map(|f| f.unsqueeze(0)));
        let mut mask = vec![false; pad];
        mask.extend(std::iter::repeat_n(true, keep));
        let mask = Tensor::from_slice(&mask)
            .to_kind(Kind::Bool)
            .to_device(current.device());
        (Tensor::cat(&parts, 0), mask)
    }
}

impl Clone for LatentHistory {
    fn clone(&self) -> Self {
        LatentHistory {
            frames: self.frames.iter().map(Tensor::shallow_clone).collect(),
            capacity: self.capacity,
        }
    }
}

/// The context of one episode.
#[derive(Debug)]
pub struct EpisodeState {
    /// The task instruction l, as given.
    pub task: String,
    /// The subtask instruction in force, c_t (the task itself until the text
    /// reasoner first writes one).
    pub subtask: String,
    /// Chunks produced so far in this episode; also selects the noise draws.
    pub step: u64,
    /// Seed of the episode's noise.
    pub seed: u64,
    pub(crate) task_ids: (Vec<i64>, Vec<bool>),
    pub(crate) task_embedding: TextEmbedding,
    pub(crate) subtask_embedding: TextEmbedding,
    pub(crate) history: LatentHistory,
}

impl Clone for EpisodeState {
    fn clone(&self) -> Self {
        EpisodeState {
            task: self.task.clone(),
            subtask: self.subtask.clone(),
            step: self.step,
            seed: self.seed,
            task_ids: self.task_ids.clone(),
            task_embedding: self.task_embedding.shallow_clone(),
            subtask_embedding: self.subtask_embedding.shallow_clone(),
            history: self.history.clone(),
        }
    }
}

impl EpisodeState {
    /// A fresh episode with the same task and seed: step 0, history cleared,
    /// the subtask back to the task. Needs no model: the embeddings are kept.
    pub fn restart(&self) -> EpisodeState {
        EpisodeState {
            task: self.task.clone(),
            subtask: self.task.clone(),
            step: 0,
            seed: self.seed,
            task_ids: self.task_ids.clone(),
            task_embedding: self.task_embedding.shallow_clone(),
            subtask_embedding: self.task_embedding.shallow_clone(),
            history: LatentHistory::new(self.history.capacity()),
        }
    }

    /// Serialises the whole episode as a self-describing safetensors buffer:
    /// task, subtask, step, seed and the noise position in the metadata; the
    /// task token ids, both text embeddings and every latent history frame
    /// as F32 tensors. [`EpisodeState::from_snapshot`] restores it exactly,
    /// so an episode can continue on another replica.
    ///
    /// The noise of step `t` is a pure function of `(seed, t, stream)` (see
    /// [`crate::flow::seeded_noise`]), so the RNG position is the step
    /// counter; it is written out explicitly and checked on restore.
    pub fn to_snapshot(&self) -> Result<Vec<u8>, ModelError> {
        let meta = SnapshotMeta {
            format: SNAPSHOT_FORMAT.to_string(),
            version: SNAPSHOT_VERSION,
            task: self.task.clone(),
            subtask: self.subtask.clone(),
            step: self.step,
            seed: self.seed,
            rng: RngPosition {
                algorithm: "chacha8(seed, stream = 4 * step + kind)".to_string(),
                position: self.step,
            },
            history_capacity: self.history.capacity(),
            history_frames: self.history.len(),
        };
        let meta = serde_json::to_string(&meta)
            .map_err(|e| ModelError::Internal(format!("episode snapshot metadata: {e}")))?;
        let cpu = |t: &Tensor| {
            t.detach()
                .to_device(Device::Cpu)
                .to_kind(Kind::Float)
                .contiguous()
        };
        let mut tensors: Vec<(String, Tensor)> = vec![
            (
                "task_ids".into(),
                Tensor::from_slice(&self.task_ids.0).to_kind(Kind::Int64),
            ),
            (
                "task_mask".into(),
                Tensor::from_slice(&self.task_ids.1).to_kind(Kind::Uint8),
            ),
        ];
        for (prefix, e) in [
            ("task_embedding", &self.task_embedding),
            ("subtask_embedding", &self.subtask_embedding),
        ] {
            tensors.push((format!("{prefix}.tokens"), cpu(&e.tokens)));
            tensors.push((
                format!("{prefix}.mask"),
                e.mask.to_kind(Kind::Uint8).to_device(Device::Cpu),
            ));
            tensors.push((format!("{prefix}.pooled"), cpu(&e.pooled)));
        }
        for (i, f) in self.history.frames().enumerate() {
            tensors.push((format!("history.{i}"), cpu(f)));
        }
        let mut metadata = HashMap::new();
        metadata.insert("episode".to_string(), meta);
        let named: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
        let bytes = write_safetensors(&named, metadata)?;
        Ok(bytes)
    }

    /// Restores an episode written by [`EpisodeState::to_snapshot`] onto
    /// `device` in `kind`. The shapes are checked against `expect`, the
    /// episode layout of the model that will continue it, so a snapshot of
    /// another model is refused with the offending field named.
    pub fn from_snapshot(
        bytes: &[u8],
        expect: &SnapshotShape,
        device: Device,
        kind: Kind,
    ) -> Result<EpisodeState, ModelError> {
        let bad = |m: String| ModelError::InvalidRequest(format!("episode snapshot: {m}"));
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let meta_json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("episode"))
            .ok_or_else(|| bad("no `episode` metadata".into()))?;
        let meta: SnapshotMeta =
            serde_json::from_str(meta_json).map_err(|e| bad(format!("metadata: {e}")))?;
        if meta.format != SNAPSHOT_FORMAT || meta.version != SNAPSHOT_VERSION {
            return Err(bad(format!(
                "format {} v{} (this server reads {SNAPSHOT_FORMAT} v{SNAPSHOT_VERSION})",
                meta.format, meta.version
            )));
        }
        if meta.rng.position != meta.step {
            return Err(bad(format!(
                "rng.position {} differs from step {}",
                meta.rng.position, meta.step
            )));
        }
        if meta.history_capacity != expect.history_frames {
            return Err(bad(format!(
                "history_capacity is {}, the model keeps {} frames",
                meta.history_capacity, expect.history_frames
            )));
        }
        if meta.history_frames > meta.history_capacity {
            return Err(bad(format!(
                "history_frames {} exceeds history_capacity {}",
                meta.history_frames, meta.history_capacity
            )));
        }
        let st = SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let mut named: BTreeMap<String, Tensor> = BTreeMap::new();
        for (name, view) in st.tensors() {
            named.insert(name, Tensor::try_from(view)?);
        }
        let mut take = |name: &str, shape: &[i64]| -> Result<Tensor, ModelError> {
            let t = named
                .remove(name)
                .ok_or_else(|| bad(format!("missing tensor `{name}`")))?;
            if t.size() != shape {
                return Err(bad(format!(
                    "tensor `{name}` has shape {:?}, the model expects {shape:?}",
                    t.size()
                )));
            }
            Ok(t)
        };
        let l = expect.text_tokens;
        let d = expect.text_dim;
        let ids = take("task_ids", &[l])?;
        let mask = take("task_mask", &[l])?;
        let task_ids = (
            Vec::<i64>::try_from(&ids)?,
            Vec::<u8>::try_from(&mask)?
                .iter()
                .map(|&b| b != 0)
                .collect(),
        );
        let mut embedding = |prefix: &str| -> Result<TextEmbedding, ModelError> {
            Ok(TextEmbedding {
                tokens: take(&format!("{prefix}.tokens"), &[1, l, d])?
                    .to_kind(kind)
                    .to_device(device),
                mask: take(&format!("{prefix}.mask"), &[1, l])?
                    .to_kind(Kind::Bool)
                    .to_device(device),
                pooled: take(&format!("{prefix}.pooled"), &[1, d])?
                    .to_kind(kind)
                    .to_device(device),
            })
        };
        let task_embedding = embedding("task_embedding")?;
        let subtask_embedding = embedding("subtask_embedding")?;
        let mut history = LatentHistory::new(meta.history_capacity);
        for i in 0..meta.history_frames {
            let f = take(&format!("history.{i}"), &expect.latent_frame)?;
            history.push(f.to_kind(kind).to_device(device));
        }
        if let Some(name) = named.keys().next() {
            return Err(bad(format!("unexpected tensor `{name}`")));
        }
        Ok(EpisodeState {
            task: meta.task,
            subtask: meta.subtask,
            step: meta.step,
            seed: meta.seed,
            task_ids,
            task_embedding,
            subtask_embedding,
            history,
        })
    }

    /// The latent history ring.
    pub fn history(&self) -> &LatentHistory {
        &self.history
    }

    /// Pooled task embedding e_l `[1, D_text]`.
    pub fn task_embedding(&self) -> &Tensor {
        &self.task_embedding.pooled
    }

    /// Pooled subtask embedding e_{c_t} `[1, D_text]`.
    pub fn subtask_embedding(&self) -> &Tensor {
        &self.subtask_embedding.pooled
    }
}

/// The shapes an episode of one model has; a snapshot must match them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SnapshotShape {
    /// Padded token count of a text (`text_encoder.max_len`).
    pub text_tokens: i64,
    /// Text embedding width.
    pub text_dim: i64,
    /// Shape of one latent frame `[N, C]`.
    pub latent_frame: Vec<i64>,
    /// Frames the latent history ring keeps.
    pub history_frames: usize,
}

impl SnapshotShape {
    /// The shapes of the episodes of a model of config `cfg`.
    pub fn of(cfg: &crate::config::ModelConfig) -> Self {
        SnapshotShape {
            text_tokens: cfg.text_encoder.max_len as i64,
            text_dim: cfg.text_encoder.dim as i64,
            latent_frame: vec![
                cfg.tokens_per_frame() as i64,
                cfg.visual_encoder.latent_channels as i64,
            ],
            history_frames: cfg.video_dit.history_frames,
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SnapshotMeta {
    format: String,
    version: u32,
    task: String,
    subtask: String,
    step: u64,
    seed: u64,
    rng: RngPosition,
    history_capacity: usize,
    history_frames: usize,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RngPosition {
    algorithm: String,
    position: u64,
}

fn write_safetensors(
    tensors: &[(&str, &Tensor)],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>, ModelError> {
    use safetensors::tensor::{Dtype, TensorView};
    let mut bufs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let (dtype, elem) = match t.kind() {
            Kind::Float => (Dtype::F32, 4),
            Kind::Int64 => (Dtype::I64, 8),
            Kind::Uint8 => (Dtype::U8, 1),
            k => {
                return Err(ModelError::Internal(format!(
                    "episode snapshot: tensor `{name}` has unsupported kind {k:?}"
                )))
            }
        };
        let n = t.numel();
        let mut data = vec![0u8; n * elem];
        t.f_copy_data_u8(&mut data, n)?;
        let shape = t.size().iter().map(|&d| d as usize).collect();
        bufs.push((name.to_string(), dtype, shape, data));
    }
    let views = bufs
        .iter()
        .map(|(n, dt, sh, d)| {
            TensorView::new(*dt, sh.clone(), d)
                .map(|v| (n.clone(), v))
                .map_err(|e| ModelError::Internal(format!("episode snapshot: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize(views, &Some(metadata))
        .map_err(|e| ModelError::Internal(format!("episode snapshot: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_is_bounded_and_window_pads_at_the_front() {
        let mut h = LatentHistory::new(3);
        let frame = |v: f32| Tensor::full([2, 4], v as f64, (Kind::Float, tch::Device::Cpu));
        let (w, m) = h.window_with(&frame(9.0));
        assert_eq!(w.size(), vec![3, 2, 4]);
        assert_eq!(Vec::<bool>::try_from(&m).unwrap(), vec![false, false, true]);
        for v in 0..5 {
            h.push(frame(v as f32));
        }
        assert_eq!(h.len(), 3);
        let (w, m) = h.window_with(&frame(9.0));
        let firsts: Vec<f32> = (0..3)
            .map(|i| w.get(i).get(0).get(0).double_value(&[]) as f32)
            .collect();
        assert_eq!(firsts, vec![3.0, 4.0, 9.0]);
        assert!(Vec::<bool>::try_from(&m).unwrap().iter().all(|&b| b));
    }
}
