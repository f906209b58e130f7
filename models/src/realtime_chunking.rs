//! Real-time chunking (Black, Galliker and Levine, 2025, "Real-Time
//! Execution of Action Chunking Flow Policies"): inference-time guidance of
//! the flow sampler, so that a chunk computed while the robot still
//! executes its previous one agrees with the actions it will execute
//! meanwhile and continues smoothly from them. No training is involved.
//!
//! The request carries the *prefix* (the actions of the previous chunk that
//! the robot will still execute from the moment the observation was taken,
//! `k` rows in robot units) and the inference delay `d` (control steps until
//! the new chunk arrives, `d ≤ k`, `d < H`). Each flow step is guided
//! towards the prefix with the paper's soft mask (eq. 5):
//!
//! - `W_i = 1` for `i < d` (the actions executed before the chunk arrives),
//! - `W_i = c_i (e^{c_i} − 1) / (e − 1)`, `c_i = (k − i) / (k − d + 1)`, for
//!   `d ≤ i < k` (the overlap, decaying),
//! - `W_i = 0` for `i ≥ k`,
//!
//! and the ΠGDM correction (eq. 2-4), in the project's convention (τ = 0
//! noise, τ = 1 data, `v = x₁ − x₀`):
//!
//! - `Â¹ = x + (1 − τ) v(x, τ)`, the predicted final chunk;
//! - `g = ((Y − Â¹) ⊙ W)ᵀ ∂Â¹/∂x`, a vector-Jacobian product through the
//!   ActionDiT;
//! - `v' = v + min(β, (1 − τ) / (τ r²)) g`, `r² = (1 − τ)² / (τ² + (1 − τ)²)`,
//!   with the guidance weight clipped at β = [`MAX_GUIDANCE_WEIGHT`].
//!
//! Each family's sampler calls [`Guidance::velocity`] in place of its plain
//! velocity for the rows that sent a prefix; rows without one are sampled
//! apart, unguided, so their chunks are unchanged.
//!
//! **Training-time action conditioning** (Black, Ren, Equi and Levine,
//! 2025, "Training-Time Action Conditioning for Efficient Real-Time
//! Chunking"), for an ActionDiT trained for it
//! (`action_dit.max_prefix_delay` ≥ d): the first `d` action tokens are
//! *given* ([`GivenPrefix`]): set to the prefix, clean, at flow time 1 (a
//! per-token flow time), and held there while the other tokens are sampled
//! given them. The first `d` actions are then the prefix exactly, the rest
//! continue from where it leaves the robot, and no backward pass is run.
//! The rest of the overlap is not guided. In training, the given tokens
//! are the sample's own first `d` actions and are left out of the loss.
//! An ActionDiT with `action_dit.prefix_summary` also reads
//! [`GivenPrefix::summary`] (the given actions' sum, the last of them and
//! `d / H`) in its global conditioning: the tokens carry the prefix's
//! actions one by one, the summary says where they leave the robot.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// β: the largest guidance weight (the paper's choice).
pub const MAX_GUIDANCE_WEIGHT: f64 = 5.0;

/// What a request carries for real-time chunking.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionPrefix {
    /// The actions the robot will still execute from its previous chunk,
    /// row-major `rows × action_dim`: in robot units as the request sends
    /// them, in the model's normalized space after
    /// [`normalized`](Self::normalized).
    pub actions: Vec<f32>,
    /// Rows of `actions` (the overlap `k`).
    pub rows: usize,
    /// The inference delay `d`, in control steps.
    pub delay: usize,
}

/// How closely a chunk followed its prefix, in the model's normalized
/// action units (each dimension divided by its spread in the training
/// data, as the guidance sees it), so that a dimension with a wide range in
/// robot units does not hide the others.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PrefixFollow {
    /// The largest `|a_i − prefix_i|` over the first `d` actions (those the
    /// robot executes from its old chunk before this one arrives); 0 when
    /// `d = 0`.
    pub delay_max_error: f32,
    /// The root mean square of `a_i − prefix_i` over every prefix row.
    pub overlap_rms_error: f32,
}

impl ActionPrefix {
    /// This prefix in the model's normalized space: `normalize` maps
    /// robot-unit action rows (row-major) to it. The families make it once
    /// per row, for the guidance and for [`follow`](Self::follow).
    pub fn normalized(&self, normalize: impl Fn(&[f32]) -> Vec<f32>) -> ActionPrefix {
        ActionPrefix {
            actions: normalize(&self.actions),
            rows: self.rows,
            delay: self.delay,
        }
    }

    /// How closely `actions` (a chunk, row-major with `action_dim`
    /// columns, in this prefix's units) follows this prefix.
    pub fn follow(&self, actions: &[f32], action_dim: usize) -> PrefixFollow {
        let n = (self.rows * action_dim)
            .min(actions.len())
            .min(self.actions.len());
        let diff = |e: usize| (actions[e] - self.actions[e]).abs();
        let delay_max_error = (0..(self.delay * action_dim).min(n))
            .map(diff)
            .fold(0.0, f32::max);
        let sq: f32 = (0..n).map(|e| diff(e).powi(2)).sum();
        PrefixFollow {
            delay_max_error,
            overlap_rms_error: if n == 0 { 0.0 } else { (sq / n as f32).sqrt() },
        }
    }
}

/// The soft mask `W_i` for `i < horizon` (eq. 5): 1 over the delay,
/// exponentially decaying over the rest of the overlap, 0 after it.
pub fn soft_mask(horizon: usize, delay: usize, overlap: usize) -> Vec<f32> {
    let e = std::f64::consts::E;
    (0..horizon)
        .map(|i| {
            if i < delay {
                1.0
            } else if i < overlap {
                let c = (overlap - i) as f64 / (overlap - delay + 1) as f64;
                (c * (c.exp() - 1.0) / (e - 1.0)) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// The clipped guidance weight at flow time `tau`.
pub fn guidance_weight(tau: f64) -> f64 {
    if tau <= 0.0 || tau >= 1.0 {
        return MAX_GUIDANCE_WEIGHT;
    }
    let r2 = (1.0 - tau).powi(2) / (tau.powi(2) + (1.0 - tau).powi(2));
    ((1.0 - tau) / (tau * r2)).min(MAX_GUIDANCE_WEIGHT)
}

/// Each row's prefix (up to `horizon` rows), zero past it, `[B, H, A]`.
fn prefix_target(
    prefixes: &[&ActionPrefix],
    horizon: usize,
    action_dim: usize,
    kind: Kind,
    device: Device,
) -> Tensor {
    let b = prefixes.len();
    let mut target = vec![0f32; b * horizon * action_dim];
    for (j, p) in prefixes.iter().enumerate() {
        let n = (p.rows.min(horizon) * action_dim).min(p.actions.len());
        let start = j * horizon * action_dim;
        target[start..start + n].copy_from_slice(&p.actions[..n]);
    }
    Tensor::from_slice(&target)
        .view([b as i64, horizon as i64, action_dim as i64])
        .to_kind(kind)
        .to_device(device)
}

/// The guidance of one sampling call: the target chunk and the mask of
/// each row, in the model's normalized action space.
#[derive(Debug)]
pub struct Guidance {
    /// `Y`: each row's prefix, zero past it, `[B, H, A]`.
    target: Tensor,
    /// `W`, `[B, H, 1]`.
    weights: Tensor,
}

impl Guidance {
    /// The guidance of a batch whose every row sent a prefix, each already
    /// [`normalized`](ActionPrefix::normalized) to the model's space.
    pub fn new(
        prefixes: &[&ActionPrefix],
        horizon: usize,
        action_dim: usize,
        kind: Kind,
        device: Device,
    ) -> Guidance {
        let weights: Vec<f32> = prefixes
            .iter()
            .flat_map(|p| {
                let rows = p.rows.min(horizon);
                soft_mask(horizon, p.delay.min(rows), rows)
            })
            .collect();
        let (b, h) = (prefixes.len() as i64, horizon as i64);
        Guidance {
            target: prefix_target(prefixes, horizon, action_dim, kind, device),
            weights: Tensor::from_slice(&weights)
                .view([b, h, 1])
                .to_kind(kind)
                .to_device(device),
        }
    }

    /// The guided velocity at `x` (`[B, H, A]`) and flow time `tau`, where
    /// `velocity` is the model's own field in the data direction
    /// (`v = x₁ − x₀`; a family whose network predicts `x₀ − x₁` negates it
    /// on the way in and out). Runs `velocity` once, with autograd on, and
    /// differentiates through it once.
    pub fn velocity(
        &self,
        x: &Tensor,
        tau: f64,
        velocity: impl FnOnce(&Tensor) -> Tensor,
    ) -> Tensor {
        tch::with_grad(|| {
            let x_in = x.detach().set_requires_grad(true);
            let v = velocity(&x_in);
            let predicted = &x_in + &v * (1.0 - tau);
            let error = ((&self.target - &predicted) * &self.weights).detach();
            // d/dx of Σ Â¹ ⊙ e is eᵀ ∂Â¹/∂x: the vector-Jacobian product.
            let objective = (&predicted * &error).sum(Kind::Float);
            let grad = Tensor::run_backward(&[objective], &[&x_in], false, false)
                .into_iter()
                .next()
                .unwrap_or_else(|| x_in.zeros_like());
            v.detach() + grad.detach() * guidance_weight(tau)
        })
    }
}

/// Training-time action conditioning (see the module docs): which leading
/// action tokens of each row are given, and their values, in the model's
/// normalized action space.
#[derive(Debug)]
pub struct GivenPrefix {
    /// The given values, zero past them, `[B, H, A]`.
    target: Tensor,
    /// 1 on the given tokens, 0 elsewhere, `[B, H, 1]`.
    given: Tensor,
}

impl GivenPrefix {
    /// The first `delay` actions of each prefix given (each already
    /// [`normalized`](ActionPrefix::normalized) to the model's space).
    pub fn new(
        prefixes: &[&ActionPrefix],
        horizon: usize,
        action_dim: usize,
        kind: Kind,
        device: Device,
    ) -> GivenPrefix {
        let lens: Vec<i64> = prefixes
            .iter()
            .map(|p| p.delay.min(p.rows).min(horizon) as i64)
            .collect();
        let target = prefix_target(prefixes, horizon, action_dim, kind, device);
        GivenPrefix::from_lengths(target, &Tensor::from_slice(&lens).to_device(device))
    }

    /// Row `i`'s first `lens[i]` tokens of `target` (`[B, H, A]`) given;
    /// `lens` is `[B]` (int64). Training builds it from the sample's own
    /// actions.
    pub fn from_lengths(target: Tensor, lens: &Tensor) -> GivenPrefix {
        let h = target.size()[1];
        let idx = Tensor::arange(h, (Kind::Int64, target.device())).unsqueeze(0);
        let given = idx
            .lt_tensor(&lens.to_kind(Kind::Int64).unsqueeze(1))
            .to_kind(target.kind())
            .unsqueeze(-1);
        GivenPrefix {
            target: target * &given,
            given,
        }
    }

    /// `x` (`[B, H, A]`) with the given tokens set to their values.
    pub fn apply(&self, x: &Tensor) -> Tensor {
        x * (1.0 - &self.given) + &self.target
    }

    /// The per-token flow time `[B, H]`: 1 on the given tokens, `tau`
    /// (`[B]`) elsewhere.
    pub fn times(&self, tau: &Tensor) -> Tensor {
        let g = self.given.squeeze_dim(-1).to_kind(Kind::Float);
        tau.to_kind(Kind::Float).unsqueeze(1) * (1.0 - &g) + &g
    }

    /// `v` (`[B, H, A]`) with the given tokens' velocity zeroed, so that a
    /// flow step leaves them where they are.
    pub fn hold(&self, v: &Tensor) -> Tensor {
        v * (1.0 - &self.given)
    }

    /// The share of each row's elements that are sampled (not given), for a
    /// loss over them: `[B, H, 1]` of 0/1 weights.
    pub fn sampled(&self) -> Tensor {
        1.0 - &self.given
    }

    /// Each row's prefix summary `[B, 2A + 1]` (an ActionDiT with
    /// `action_dit.prefix_summary` reads it in its global conditioning):
    /// the sum of the given actions, the last given action and `d / H`,
    /// all zero for a row with nothing given. The sum is where the prefix
    /// leaves the robot (for delta actions, up to the affine
    /// normalization, which `d / H` lets a linear layer undo); the last
    /// action is the command in force, such as the gripper's.
    pub fn summary(&self) -> Tensor {
        let h = self.given.size()[1];
        let sum = self.target.sum_dim_intlist(1, false, None);
        // 1 on each row's last given token: given_i − given_{i+1}.
        let next = Tensor::cat(
            &[
                self.given.narrow(1, 1, h - 1),
                self.given.narrow(1, 0, 1).zeros_like(),
            ],
            1,
        );
        let last = (&self.target * (&self.given - next)).sum_dim_intlist(1, false, None);
        let share = self.given.sum_dim_intlist(1, false, None) / h as f64;
        Tensor::cat(&[sum, last, share], 1)
    }
}

/// The width of [`GivenPrefix::summary`] for `action_dim` actions.
pub fn summary_width(action_dim: i64) -> i64 {
    2 * action_dim + 1
}

/// How a family's sampler honours the prefixes of one sampling call.
#[derive(Debug)]
pub enum PrefixSteering {
    /// Inference-time guidance (every family).
    Guided(Guidance),
    /// Training-time action conditioning (an ActionDiT trained for it).
    Given(GivenPrefix),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_given_prefix_sets_holds_and_times_only_its_rows() {
        let p = ActionPrefix {
            actions: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            rows: 3,
            delay: 2,
        };
        let none = ActionPrefix {
            actions: vec![7.0, 8.0],
            rows: 1,
            delay: 0,
        };
        let g = GivenPrefix::new(&[&p, &none], 4, 2, Kind::Float, Device::Cpu);
        let x = Tensor::full([2, 4, 2], -1.0, (Kind::Float, Device::Cpu));
        let applied = Vec::<f32>::try_from(g.apply(&x).reshape([-1])).unwrap();
        // Row 0: its first d = 2 actions given (not the third overlap row).
        assert_eq!(&applied[..8], &[1.0, 2.0, 3.0, 4.0, -1.0, -1.0, -1.0, -1.0]);
        // Row 1: d = 0, nothing given.
        assert_eq!(&applied[8..], &[-1.0; 8]);
        let t = Vec::<f32>::try_from(g.times(&Tensor::from_slice(&[0.25f32, 0.5])).reshape([-1]))
            .unwrap();
        assert_eq!(t, vec![1.0, 1.0, 0.25, 0.25, 0.5, 0.5, 0.5, 0.5]);
        let held = Vec::<f32>::try_from(g.hold(&x.ones_like()).reshape([-1])).unwrap();
        assert_eq!(&held[..8], &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
        assert_eq!(&held[8..], &[1.0; 8]);
        // The summary: Σ given ‖ last given ‖ d / H; zeros with nothing given.
        assert_eq!(summary_width(2), 5);
        let s = Vec::<f32>::try_from(g.summary().reshape([-1])).unwrap();
        assert_eq!(&s[..5], &[4.0, 6.0, 3.0, 4.0, 0.5]);
        assert_eq!(&s[5..], &[0.0; 5]);
    }

    #[test]
    fn the_soft_mask_is_one_over_the_delay_decays_over_the_overlap_and_is_zero_after() {
        let w = soft_mask(16, 3, 10);
        assert_eq!(&w[..3], &[1.0; 3]);
        assert!(w[3..10].windows(2).all(|p| p[1] < p[0]), "{w:?}");
        assert!(w[3] < 1.0 && w[9] > 0.0);
        assert_eq!(&w[10..], &[0.0; 6]);
        // c = 1 at i = d - 1 + ... : the first decayed weight is c(e^c-1)/(e-1)
        // with c = (k - d) / (k - d + 1).
        let c = 7.0f64 / 8.0;
        assert!((f64::from(w[3]) - c * (c.exp() - 1.0) / (std::f64::consts::E - 1.0)).abs() < 1e-6);
        // No delay, no overlap: nothing guided.
        assert_eq!(soft_mask(4, 0, 0), vec![0.0; 4]);
    }

    #[test]
    fn the_guidance_weight_is_clipped_at_beta() {
        assert_eq!(guidance_weight(0.0), MAX_GUIDANCE_WEIGHT);
        assert_eq!(guidance_weight(1.0), MAX_GUIDANCE_WEIGHT);
        assert!((guidance_weight(0.5) - 2.0).abs() < 1e-12);
        assert_eq!(guidance_weight(0.01), MAX_GUIDANCE_WEIGHT);
        assert!(guidance_weight(0.3) < MAX_GUIDANCE_WEIGHT);
    }

    /// A field whose flow carries every sample to one fixed chunk `c`:
    /// `v(x, τ) = (c − x) / (1 − τ)`. Its predicted final chunk is `c`
    /// whatever `x` is, so the Jacobian is zero and guidance changes
    /// nothing; with a linear field that depends on `x`, guidance pulls the
    /// masked rows to the target.
    #[test]
    fn guidance_pulls_the_masked_actions_to_the_prefix_and_leaves_the_rest() {
        let (h, a) = (8usize, 2usize);
        let prefix = ActionPrefix {
            actions: (0..6 * a).map(|e| 1.0 + e as f32 * 0.1).collect(),
            rows: 6,
            delay: 3,
        };
        let g = Guidance::new(&[&prefix], h, a, Kind::Float, Device::Cpu);
        let sampler = crate::flow::FlowSampler {
            steps: 20,
            shift: 1.0,
        };
        // The unguided field flows noise x₀ to 0.5·x₀ (v = −0.5·x₀ at every
        // point on the path, written in terms of x_τ).
        let field = |x: &Tensor, tau: f64| x * (-0.5 / (1.0 - 0.5 * tau));
        let noise = Tensor::from_slice(
            &(0..h * a)
                .map(|e| ((e * 7 % 5) as f32 - 2.0) * 0.3)
                .collect::<Vec<_>>(),
        )
        .view([1, h as i64, a as i64]);
        let plain = sampler.sample(noise.copy(), field);
        let guided = sampler.sample(noise, |x, tau| g.velocity(x, tau, |x| field(x, tau)));
        let plain = Vec::<f32>::try_from(plain.reshape([-1])).unwrap();
        let guided = Vec::<f32>::try_from(guided.reshape([-1])).unwrap();
        let before = prefix.follow(&plain, a);
        let after = prefix.follow(&guided, a);
        assert!(
            after.delay_max_error < 0.25 * before.delay_max_error,
            "{before:?} -> {after:?}"
        );
        assert!(after.overlap_rms_error < before.overlap_rms_error);
        // Past the overlap the mask is zero: those actions are the field's own.
        for e in 6 * a..h * a {
            assert!(
                (guided[e] - plain[e]).abs() < 1e-6,
                "action {e}: {} vs {}",
                guided[e],
                plain[e]
            );
        }
    }

    #[test]
    fn follow_measures_the_delay_and_the_overlap() {
        let p = ActionPrefix {
            actions: vec![0.0, 0.0, 1.0, 1.0],
            rows: 2,
            delay: 1,
        };
        let f = p.follow(&[0.5, -0.25, 1.0, 0.0, 9.0, 9.0], 2);
        assert_eq!(f.delay_max_error, 0.5);
        assert!((f.overlap_rms_error - ((0.25 + 0.0625 + 0.0 + 1.0) / 4.0f32).sqrt()).abs() < 1e-6);
    }
}
