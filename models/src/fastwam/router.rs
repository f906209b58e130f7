//! AdaWAM's Dynamic Router R_ψ on the Fast-WAM backbone (`router.*` in
//! `model.safetensors`): it reads `C_t = [v_t ‖ e_l ‖ e_c]`, where `v_t` is
//! the current VAE latent averaged over time, height and width (`z_dim`
//! values), and `e_l`, `e_c` are the umT5 embeddings of the task's and the
//! subtask's prompts averaged over their tokens (`text_dim` values each),
//! and predicts two independent logits, `<TR>` then `<VR>`:
//!
//! `logits = out(GELU_tanh(fc2(GELU_tanh(fc1(C_t)))))`.
//!
//! A bit is on when its sigmoid is above its threshold (`adawam.router`).

use serde::{Deserialize, Serialize};
use tch::Tensor;

use super::layers::Linear;
use crate::error::ConfigError;
use crate::tensor_source::TensorSource;

/// `adawam.router` of `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterConfig {
    /// Width of the two hidden layers.
    pub hidden: i64,
    /// `<TR>` fires above this probability.
    #[serde(default = "half")]
    pub text_threshold: f32,
    /// `<VR>` fires above this probability.
    #[serde(default = "half")]
    pub visual_threshold: f32,
}

fn half() -> f32 {
    0.5
}

impl RouterConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.hidden < 1 {
            return Err(ConfigError::invalid(
                "adawam.router.hidden",
                "must be at least 1",
            ));
        }
        for (name, t) in [
            ("text_threshold", self.text_threshold),
            ("visual_threshold", self.visual_threshold),
        ] {
            if !(0.0..1.0).contains(&t) {
                return Err(ConfigError::invalid(
                    format!("adawam.router.{name}"),
                    format!("{t} is not in [0, 1)"),
                ));
            }
        }
        Ok(())
    }
}

/// The router MLP.
#[derive(Debug)]
pub struct DynamicRouter {
    fc1: Linear,
    fc2: Linear,
    out: Linear,
    config: RouterConfig,
}

impl DynamicRouter {
    /// Takes `fc1`, `fc2` and `out` under the current prefix (`router`).
    pub fn take(src: &mut TensorSource, config: &RouterConfig, z_dim: i64, text_dim: i64) -> Self {
        let h = config.hidden;
        DynamicRouter {
            fc1: Linear::take(src, "fc1", z_dim + 2 * text_dim, h),
            fc2: Linear::take(src, "fc2", h, h),
            out: Linear::take(src, "out", h, 2),
            config: config.clone(),
        }
    }

    /// The thresholds.
    pub fn config(&self) -> &RouterConfig {
        &self.config
    }

    /// `latents` `[B, C, T, h, w]`, `task`, `subtask` pooled `[B, text_dim]`
    /// → probabilities `[B, 2]` (`<TR>`, `<VR>`), float32.
    pub fn probabilities(&self, latents: &Tensor, task: &Tensor, subtask: &Tensor) -> Tensor {
        let v = latents.mean_dim(&[2i64, 3, 4][..], false, None);
        let kind = v.kind();
        let c = Tensor::cat(&[&v, &task.to_kind(kind), &subtask.to_kind(kind)], 1);
        let h = self.fc1.forward(&c).gelu("tanh");
        let h = self.fc2.forward(&h).gelu("tanh");
        self.out.forward(&h).sigmoid().to_kind(tch::Kind::Float)
    }
}
