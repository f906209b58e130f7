//! # Fast-WAM in tch
//!
//! Fast-WAM (github yuantianyuan01/FastWAM) is the backbone the paper's
//! AdaWAM builds on: a mixture of transformers of a video expert (the
//! Wan2.2-TI2V-5B DiT) and a 1B action expert that attend together at every
//! layer. Its `first_frame` inference (prefill the current latent, then
//! sample the actions) is the paper's action-only chunk; its `idm` inference
//! (dream the future latents, then sample the actions on them) is the `<VR>`
//! chunk. The facts this port follows are in
//! `shared/reference/fastwam.md`; parity with a PyTorch reference is tested
//! in `models/tests/fastwam_parity.rs`.
//!
//! | module | file | checkpoint keys |
//! |---|---|---|
//! | shared layers: RMSNorm, RoPE, sinusoid, the Wan DiT block | [`layers`] | `blocks.{i}.*` |
//! | video expert (`WanVideoDiT`) | [`video_dit`] | `mot.mixtures.video.*` |
//! | action expert (`ActionDiT`) | [`action_dit`] | `mot.mixtures.action.*` |
//! | mixture-of-transformers attention, video prefill, cached action pass | [`mot`] | |
//! | flow matching as Fast-WAM samples | [`flow`] | |
//! | umT5-XXL text encoder | [`text_encoder`] | `token_embedding`, `blocks.{i}.*`, `norm` |
//! | prompt template, Wan's text cleaning, the padded umT5 tokenizer | [`tokenizer`] | `tokenizer.json` |
//! | Wan2.2 VAE encoder and decoder (z = 48, stride 16) | [`vae`] | `encoder.*`, `conv1.*`, `decoder.*`, `conv2.*` |
//! | config, loader, proprio encoder, one chunk | [`model`] | `proprio_encoder.*` |
//! | LIBERO / RoboTwin views, canvas, normalization, gripper | [`layout`] | `dataset_stats.json` |
//! | observation → actions: prompt cache, VAE, chunk, de-normalization | [`policy`] | |
//! | the device memory plan from the shapes (weights, caches, rows, sessions) | [`memory`] | |
//! | the staged step the scheduler serves (perceive, imagine, act; episodes) | [`staged`] | |
//! | the released files → a model directory | [`convert`] | `*.pt`, `*.pth`, `*.safetensors` |
//! | AdaWAM: the Dynamic Router on `[pooled z_t ‖ e_l ‖ e_c]` | [`router`] | `router.*` |
//! | AdaWAM: the Text Reasoning Module (Qwen3-VL), its prompt and decode | [`text_reasoner`] | `text_reasoner/` (hub layout) |
//!
//! **AdaWAM** is this backbone with the `adawam` section in `config.json`
//! (family `adawam`): a router decides `<TR>` and `<VR>` per chunk, Qwen3-VL
//! writes the next subtask when `<TR>` fires, and both experts condition on
//! the umT5 embedding of the subtask in force (docs/models/adawam.md).
//!
pub mod action_dit;
pub mod convert;
pub mod flow;
pub mod layers;
pub mod layout;
pub mod memory;
pub mod model;
pub mod mot;
pub mod policy;
pub mod router;
pub mod staged;
pub mod text_encoder;
pub mod text_reasoner;
pub mod tokenizer;
pub mod vae;
pub mod video_dit;

pub(crate) use crate::error::at_least_one;

/// The sinusoid width and the norm epsilon every Wan expert has, checked
/// under `section`.
pub(crate) fn check_time_and_eps(
    section: &str,
    freq_dim: i64,
    eps: f64,
) -> Result<(), crate::error::ConfigError> {
    if freq_dim < 2 || freq_dim % 2 != 0 {
        return Err(crate::error::ConfigError::invalid(
            format!("{section}.freq_dim"),
            "must be even and at least 2",
        ));
    }
    if eps.is_nan() || eps <= 0.0 {
        return Err(crate::error::ConfigError::invalid(
            format!("{section}.eps"),
            "must be positive",
        ));
    }
    Ok(())
}

pub use model::{
    ChunkContext, ChunkMode, ChunkOutput, DreamPass, FastWam, FastWamConfig, PipelineConfig,
};
pub use policy::{FastWamPolicy, NoiseSpec, PolicyInput, PolicyOutput};
pub use staged::FastWamEpisode;
