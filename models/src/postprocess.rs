//! Post-processing of the tiny family's step: the sampled actions back in
//! the robot's units, and the episode state a step leaves for the next one.

use tch::Tensor;

use crate::config::Normalization;
use crate::episode::EpisodeState;
use crate::text_encoder::TextEmbedding;

/// De-normalizes a chunk of actions, row-major `H x A`: each value times
/// its dimension's `action_std`, plus its `action_mean`.
pub fn denormalize_actions(normalized: &[f32], norm: &Normalization) -> Vec<f32> {
    let a = norm.action_mean.len().max(1);
    normalized
        .iter()
        .enumerate()
        .map(|(e, x)| {
            let d = e % a;
            x * norm.action_std[d] + norm.action_mean[d]
        })
        .collect()
}

/// The inverse of [`denormalize_actions`]: robot-unit actions (row-major,
/// any number of rows) in the model's normalized space, for the real-time
/// chunking prefix.
pub fn normalize_actions(actions: &[f32], norm: &Normalization) -> Vec<f32> {
    let a = norm.action_mean.len().max(1);
    actions
        .iter()
        .enumerate()
        .map(|(e, x)| {
            let d = e % a;
            (x - norm.action_mean[d]) / norm.action_std[d]
        })
        .collect()
}

/// The episode after a step: the step counter advanced, the subtask in
/// force (rewritten when `<TR>` fired) with its embedding, and the step's
/// latent frame pushed onto the history ring.
pub fn next_episode(
    prev: EpisodeState,
    subtask: String,
    subtask_embedding: TextEmbedding,
    latents: Tensor,
) -> EpisodeState {
    let mut history = prev.history;
    history.push(latents);
    EpisodeState {
        task: prev.task,
        subtask,
        step: prev.step + 1,
        seed: prev.seed,
        task_ids: prev.task_ids,
        task_embedding: prev.task_embedding,
        subtask_embedding,
        history,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_are_scaled_and_shifted_per_dimension() {
        let norm = Normalization {
            state_mean: vec![],
            state_std: vec![],
            action_mean: vec![1.0, -2.0],
            action_std: vec![0.5, 3.0],
        };
        // Two rows of two dimensions.
        assert_eq!(
            denormalize_actions(&[0.0, 0.0, 2.0, -1.0], &norm),
            vec![1.0, -2.0, 2.0, -5.0]
        );
        let x = [0.25, -1.5, 2.0, 0.75];
        let back = normalize_actions(&denormalize_actions(&x, &norm), &norm);
        for (a, b) in x.iter().zip(back) {
            assert!((a - b).abs() < 1e-6);
        }
    }
}
