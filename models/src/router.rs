//! Dynamic Router R_ψ: reads `C_t = [pooled z_t ‖ e_l ‖ e_{c_t}]` and predicts
//! two independent logits, `<TR>` (run the text reasoner) and `<VR>` (run the
//! VideoDiT). The thresholds that turn probabilities into bits live in
//! `config.router`.

use tch::nn::{self, Module};
use tch::Tensor;

use crate::config::{InputReference, ModelConfig};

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

/// RMS over channels of each row's z-score `(pooled − mean) / std`:
/// `pooled` `[B, C]` → `[B]` (float32).
fn rms_z(pooled: &Tensor, mean: &Tensor, std: &Tensor) -> Tensor {
    ((pooled.to_kind(tch::Kind::Float) - mean) / std)
        .square()
        .mean_dim(1, false, None)
        .sqrt()
}

/// The input novelty of each row of `latents` `[B, N, C]`: the RMS z-score
/// of its pooled latent (the router's visual input) against `reference`,
/// over the reference frames' 99th percentile. About 1 or below for
/// frames like the training data; far above for images unlike it.
pub fn input_novelty(reference: &InputReference, latents: &Tensor) -> Tensor {
    let dev = latents.device();
    let mean = Tensor::from_slice(&reference.latent_mean).to_device(dev);
    let std = Tensor::from_slice(&reference.latent_std).to_device(dev);
    rms_z(&latents.mean_dim(1, false, None), &mean, &std) / f64::from(reference.novelty_p99)
}

/// The reference of frames whose latents are `latents` `[F, N, C]`: each
/// channel's mean and standard deviation of the pooled latent (floored at
/// 1e-6), and the 99th percentile of the frames' RMS z-score.
pub fn fit_input_reference(latents: &Tensor) -> Result<InputReference, tch::TchError> {
    let pooled = latents.mean_dim(1, false, None).to_kind(tch::Kind::Float);
    let frames = pooled.size()[0];
    let mean = pooled.mean_dim(0, true, None);
    let std = pooled.std_dim(0, false, true).clamp_min(1e-6);
    let z = rms_z(&pooled, &mean, &std);
    let p99 = z
        .quantile_scalar(0.99, None, false, "linear")
        .double_value(&[]) as f32;
    Ok(InputReference {
        latent_mean: Vec::<f32>::try_from(mean.reshape([-1]))?,
        latent_std: Vec::<f32>::try_from(std.reshape([-1]))?,
        novelty_p99: p99.max(1e-6),
        frames: frames as usize,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_frames_score_about_one_and_shifted_frames_far_above() {
        tch::manual_seed(3);
        let frames = Tensor::randn([400, 6, 4], (tch::Kind::Float, tch::Device::Cpu)) * 2.0 + 1.0;
        let r = fit_input_reference(&frames).unwrap();
        assert_eq!((r.latent_mean.len(), r.frames), (4, 400));
        let own = Vec::<f32>::try_from(input_novelty(&r, &frames)).unwrap();
        let above = own.iter().filter(|&&n| n > 1.0).count();
        // The 99th percentile: 1% of the reference frames lie above it.
        assert!((2..=6).contains(&above), "{above} of 400 above 1");
        let shifted =
            Vec::<f32>::try_from(input_novelty(&r, &(frames.narrow(0, 0, 10) + 5.0))).unwrap();
        assert!(shifted.iter().all(|&n| n > 2.0), "{shifted:?}");
    }
}
