//! Flow sampler: Euler integration of a learned velocity field from Gaussian
//! noise (τ = 0) to data (τ = 1), with a timestep shift, and the seeded noise
//! that makes every sample reproducible on its own.
//!
//! Convention (paper eq. 1): `x_τ = τ·x_1 + (1-τ)·x_0`, `x_0 ~ N(0, I)`,
//! `x_1` data, and the network regresses `v = x_1 - x_0`. The shift `s` acts on
//! the noise level σ = 1-τ as `σ' = s·σ / (1 + (s-1)·σ)`, so `s > 1` spends
//! more steps at high noise (as in SD3 / Wan / Fast-WAM).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use tch::Tensor;

use crate::config::FlowConfig;

/// Euler sampler.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowSampler {
    /// Number of Euler steps.
    pub steps: usize,
    /// Timestep shift.
    pub shift: f64,
}

impl From<&FlowConfig> for FlowSampler {
    fn from(c: &FlowConfig) -> Self {
        FlowSampler {
            steps: c.steps,
            shift: c.shift,
        }
    }
}

impl FlowSampler {
    /// The `steps + 1` flow times τ_0 = 0 < … < τ_steps = 1.
    pub fn schedule(&self) -> Vec<f64> {
        let n = self.steps.max(1) as f64;
        (0..=self.steps)
            .map(|i| {
                let sigma = 1.0 - i as f64 / n;
                let shifted = self.shift * sigma / (1.0 + (self.shift - 1.0) * sigma);
                1.0 - shifted
            })
            .collect()
    }

    /// Integrates `velocity(x_τ, τ)` from `noise` to τ = 1.
    pub fn sample(
        &self,
        noise: Tensor,
        mut velocity: impl FnMut(&Tensor, f64) -> Tensor,
    ) -> Tensor {
        let ts = self.schedule();
        let mut x = noise;
        for i in 0..self.steps {
            Self::euler_step(&ts, i, &mut x, &mut velocity);
        }
        x
    }

    /// Euler step `i` of the schedule `ts`: `x += v(x, τ_i) (τ_{i+1} − τ_i)`.
    /// [`sample`](Self::sample) is these steps in order; a caller that needs
    /// to pause between steps (the scheduler, to let other work in) runs them
    /// one by one and gets the same result.
    pub fn euler_step(
        ts: &[f64],
        i: usize,
        x: &mut Tensor,
        mut velocity: impl FnMut(&Tensor, f64) -> Tensor,
    ) {
        let v = velocity(x, ts[i]);
        *x += v * (ts[i + 1] - ts[i]);
    }
}

/// Which module a noise draw is for; each gets its own stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseStream {
    /// The ActionDiT's initial noise.
    Action = 1,
    /// The VideoDiT's initial noise.
    Video = 2,
}

/// Standard-normal noise for one sample, a pure function of
/// `(seed, step, stream)`: the same on every device and in every batch.
pub fn seeded_noise(seed: u64, step: u64, stream: NoiseStream, len: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(step.wrapping_mul(4).wrapping_add(stream as u64));
    (0..len).map(|_| StandardNormal.sample(&mut rng)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_is_monotonic_and_shifted() {
        let s = FlowSampler {
            steps: 10,
            shift: 5.0,
        };
        let ts = s.schedule();
        assert_eq!(ts.len(), 11);
        assert!((ts[0] - 0.0).abs() < 1e-12 && (ts[10] - 1.0).abs() < 1e-12);
        assert!(ts.windows(2).all(|w| w[1] > w[0]));
        let uniform = FlowSampler {
            steps: 10,
            shift: 1.0,
        }
        .schedule();
        assert!((uniform[5] - 0.5).abs() < 1e-12);
        assert!(
            ts[5] < uniform[5],
            "shift > 1 keeps τ lower (noisier) for longer"
        );
    }

    #[test]
    fn euler_is_exact_for_a_constant_field() {
        // v = x1 - x0 constant: x_1 must be reached exactly from x_0.
        let x0 = Tensor::from_slice(&[0.5f32, -1.0]);
        let target = Tensor::from_slice(&[2.0f32, 3.0]);
        let v = &target - &x0;
        let s = FlowSampler {
            steps: 7,
            shift: 3.0,
        };
        let x1 = s.sample(x0, |_, _| v.shallow_clone());
        let diff = f64::try_from((x1 - target).abs().max()).unwrap();
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn noise_is_a_function_of_seed_step_and_stream() {
        let a = seeded_noise(7, 3, NoiseStream::Action, 16);
        assert_eq!(a, seeded_noise(7, 3, NoiseStream::Action, 16));
        assert_ne!(a, seeded_noise(7, 4, NoiseStream::Action, 16));
        assert_ne!(a, seeded_noise(7, 3, NoiseStream::Video, 16));
        assert_ne!(a, seeded_noise(8, 3, NoiseStream::Action, 16));
        let mean: f32 = seeded_noise(1, 0, NoiseStream::Video, 10_000)
            .iter()
            .sum::<f32>()
            / 10_000.0;
        assert!(mean.abs() < 0.05);
    }
}
