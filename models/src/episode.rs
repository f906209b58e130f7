//! Per-episode context: the task and its embedding e_l, the subtask in force
//! c_t and its embedding e_{c_t}, the latent history ring z_≤t, the step
//! counter and the seed.
//!
//! The serving layer keeps one [`EpisodeState`] per session and hands it to
//! the adaptive step, which returns the next state; it is never mutated in
//! place, so a failed step leaves the session exactly as it was.

use std::collections::VecDeque;

use tch::{Kind, Tensor};

use crate::text_encoder::TextEmbedding;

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
