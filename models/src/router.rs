//! Dynamic Router R_ψ: reads `C_t = [pooled z_t ‖ e_l ‖ e_{c_t}]` and predicts
//! two independent logits, `<TR>` (run the text reasoner) and `<VR>` (run the
//! VideoDiT). The thresholds that turn probabilities into bits live in
//! `config.router`.

use tch::nn::{self, Module};
use tch::Tensor;

use crate::config::ModelConfig;

/// Index of the `<TR>` logit.
pub const TEXT: i64 = 0;
/// Index of the `<VR>` logit.
pub const VISUAL: i64 = 1;

/// The router MLP.
#[derive(Debug)]
pub struct Router {
    fc1: nn::Linear,
    fc2: nn::Linear,
    out: nn::Linear,
}

impl Router {
    /// Builds it under `vs` (`fc1`, `fc2`, `out`).
    pub fn new(vs: nn::Path<'_>, cfg: &ModelConfig) -> Self {
        let input = (cfg.visual_encoder.latent_channels + 2 * cfg.text_encoder.dim) as i64;
        let h = cfg.router.hidden as i64;
        let c = nn::LinearConfig::default();
        Router {
            fc1: nn::linear(&vs / "fc1", input, h, c),
            fc2: nn::linear(&vs / "fc2", h, h, c),
            out: nn::linear(&vs / "out", h, 2, c),
        }
    }

    /// `latents` `[B, N, C]`, `task` and `subtask` pooled `[B, D_text]` →
    /// logits `[B, 2]` (`<TR>`, `<VR>`).
    pub fn forward(&self, latents: &Tensor, task: &Tensor, subtask: &Tensor) -> Tensor {
        let pooled = latents.mean_dim(1, false, None);
        let c = Tensor::cat(&[&pooled, task, subtask], 1);
        let h = self.fc1.forward(&c).gelu("tanh");
        let h = self.fc2.forward(&h).gelu("tanh");
        self.out.forward(&h)
    }
}
