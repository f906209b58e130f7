//! Built-in configurations: the tiny CPU model shipped as the embedded default,
//! and the real-scale LIBERO dimensions of `shared/reference/real-scale.md`.
//!
//! Both are built by the same module code; only the numbers differ.

use crate::config::*;

/// `adawam init-model`'s default seed: an untrained model of the tiny
/// preset, for tests and shapes. (The embedded default is trained:
/// `scripts/train-default.sh`.)
pub const DEFAULT_SEED: i64 = 20_260_101;

fn identity_stats(n: usize) -> (Vec<f32>, Vec<f32>) {
    (vec![0.0; n], vec![1.0; n])
}

/// The tiny model: two 64x64 cameras, 32 latent tokens per frame, about 2.5M
/// parameters (the embedded default's architecture). Runs a full adaptive step in milliseconds on one CPU core.
pub fn tiny() -> ModelConfig {
    let (state_mean, state_std) = identity_stats(8);
    let (action_mean, action_std) = identity_stats(7);
    ModelConfig {
        format_version: FORMAT_VERSION,
        name: "adawam-tiny".into(),
        observation: ObservationSpec {
            cameras: vec!["front".into(), "wrist".into()],
            image_height: 64,
            image_width: 64,
            state_dim: 8,
            camera_sizes: None,
        },
        action: ActionSpec {
            action_dim: 7,
            chunk_len: 16,
            execute_len: None,
        },
        normalization: Normalization {
            state_mean,
            state_std,
            action_mean,
            action_std,
        },
        vocab: VocabConfig {
            size: 128,
            pad_token: "[PAD]".into(),
            bos_token: "[BOS]".into(),
            eos_token: "[EOS]".into(),
        },
        visual_encoder: VisualEncoderConfig {
            stages: vec![16, 32, 64, 64],
            latent_channels: 32,
            keypoint_stage: 1,
        },
        text_encoder: TextEncoderConfig {
            dim: 64,
            layers: 1,
            heads: 4,
            max_len: 16,
        },
        router: RouterConfig {
            hidden: 128,
            text_threshold: 0.5,
            visual_threshold: 0.5,
            input_reference: None,
        },
        text_reasoner: TextReasonerConfig {
            dim: 96,
            layers: 2,
            heads: 4,
            mlp_dim: 256,
            max_new_tokens: 12,
            copy: true,
        },
        video_dit: VideoDitConfig {
            dim: 128,
            layers: 2,
            heads: 4,
            mlp_dim: 384,
            history_frames: 2,
            future_frames: 2,
            timestep_dim: 64,
            flow: FlowConfig::new(8, 3.0),
        },
        action_dit: ActionDitConfig {
            dim: 128,
            layers: 3,
            heads: 4,
            mlp_dim: 384,
            context_layers: 1,
            timestep_dim: 64,
            flow: FlowConfig::new(10, 5.0),
            keypoints: 8,
            subtask_keypoints: 4,
            global_condition: true,
            max_prefix_delay: 0,
            prefix_summary: false,
        },
    }
}

/// Real-scale dimensions for LIBERO (see `shared/reference/real-scale.md`):
/// VideoDiT at Wan2.2-5B width (3072, 30 layers, FFN 14336, 24 heads), a
/// 1024-wide ActionDiT as in Fast-WAM (H = 32, 10 Euler steps, shift 5),
/// a Qwen3-VL-4B-sized text reasoner (2560 wide, 36 layers, 32 heads), 2
/// views of 224x224 at stride 32 giving 98 latent tokens per frame with 48
/// channels, and 128 text tokens. No weights ship for it; it exists so that
/// the same code paths are exercised at real widths (e.g. on a GPU host).
pub fn real_scale_libero() -> ModelConfig {
    let (state_mean, state_std) = identity_stats(8);
    let (action_mean, action_std) = identity_stats(7);
    ModelConfig {
        format_version: FORMAT_VERSION,
        name: "adawam-real-scale-libero".into(),
        observation: ObservationSpec {
            cameras: vec!["agentview".into(), "wrist".into()],
            image_height: 224,
            image_width: 224,
            state_dim: 8,
            camera_sizes: None,
        },
        action: ActionSpec {
            action_dim: 7,
            chunk_len: 32,
            execute_len: None,
        },
        normalization: Normalization {
            state_mean,
            state_std,
            action_mean,
            action_std,
        },
        vocab: VocabConfig {
            size: 151_936,
            pad_token: "<|endoftext|>".into(),
            bos_token: "<|im_start|>".into(),
            eos_token: "<|im_end|>".into(),
        },
        visual_encoder: VisualEncoderConfig {
            stages: vec![128, 256, 512, 512, 512],
            latent_channels: 48,
            keypoint_stage: 0,
        },
        text_encoder: TextEncoderConfig {
            dim: 4096,
            layers: 24,
            heads: 64,
            max_len: 128,
        },
        router: RouterConfig {
            hidden: 1024,
            text_threshold: 0.5,
            visual_threshold: 0.5,
            input_reference: None,
        },
        text_reasoner: TextReasonerConfig {
            dim: 2560,
            layers: 36,
            heads: 32,
            mlp_dim: 9728,
            max_new_tokens: 24,
            copy: false,
        },
        video_dit: VideoDitConfig {
            dim: 3072,
            layers: 30,
            heads: 24,
            mlp_dim: 14336,
            history_frames: 1,
            future_frames: 2,
            timestep_dim: 256,
            flow: FlowConfig::new(10, 5.0),
        },
        action_dit: ActionDitConfig {
            dim: 1024,
            layers: 28,
            heads: 16,
            mlp_dim: 4096,
            context_layers: 2,
            timestep_dim: 256,
            flow: FlowConfig::new(10, 5.0),
            keypoints: 0,
            subtask_keypoints: 0,
            global_condition: false,
            max_prefix_delay: 0,
            prefix_summary: false,
        },
    }
}
