//! Flow matching as Fast-WAM samples it (`WanContinuousFlowMatchScheduler`).
//!
//! Noise level σ runs from 1 to 0: `u = linspace(1, 0, N + 1)` (float32),
//! `σ = shift·u / (1 + (shift − 1)·u)`, the network sees `timestep = σ·1000`
//! and predicts the velocity `noise − x₀`, and each Euler step is
//! `x += v · (σ_{i+1} − σ_i)` (a negative delta). Timesteps and deltas are
//! computed in float32 and then cast to the model's dtype, as the reference
//! does (so in bf16 the deltas are the bf16-rounded ones).
//!
//! This is the same ODE as the project's own sampler (`crate::flow`, where
//! τ = 1 − σ and v = x₁ − x₀ has the opposite sign), kept apart because a
//! checkpoint trained with it must be sampled with its exact timesteps and
//! rounding.

use tch::{Device, Kind, Tensor};

use crate::config::FlowConfig;

/// The inference schedule of one sampling run.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowSchedule {
    /// `σ_i · 1000` for each of the N steps, float32.
    pub timesteps: Vec<f32>,
    /// `σ_{i+1} − σ_i` for each step (negative), float32.
    pub deltas: Vec<f32>,
}

/// torch.linspace's float32 values: the first half counted from the start,
/// the second from the end.
fn linspace(start: f32, end: f32, n: usize) -> Vec<f32> {
    if n == 1 {
        return vec![start];
    }
    let step = (end - start) / (n - 1) as f32;
    let half = n / 2;
    (0..n)
        .map(|i| {
            if i < half {
                start + step * i as f32
            } else {
                end - step * (n - 1 - i) as f32
            }
        })
        .collect()
}

impl FlowSchedule {
    /// The schedule of `steps` Euler steps with timestep shift `shift`.
    pub fn new(config: &FlowConfig) -> Self {
        let shift = config.shift as f32;
        let sigma: Vec<f32> = linspace(1.0, 0.0, config.steps + 1)
            .into_iter()
            .map(|u| shift * u / (1.0 + (shift - 1.0) * u))
            .collect();
        FlowSchedule {
            timesteps: sigma[..config.steps].iter().map(|s| s * 1000.0).collect(),
            deltas: sigma.windows(2).map(|w| w[1] - w[0]).collect(),
        }
    }

    /// Number of steps.
    pub fn steps(&self) -> usize {
        self.timesteps.len()
    }

    /// Step `i`'s timestep for a batch of `b`, `[b]` in `kind`.
    pub fn timestep(&self, i: usize, b: i64, kind: Kind, device: Device) -> Tensor {
        Tensor::full([b], f64::from(self.timesteps[i]), (Kind::Float, device)).to_kind(kind)
    }

    /// `x + v · δ_i`, with δ_i rounded to `x`'s dtype first.
    pub fn euler(&self, i: usize, x: &Tensor, v: &Tensor) -> Tensor {
        let delta = Tensor::from(self.deltas[i])
            .to_kind(x.kind())
            .to_device(x.device());
        x + v * delta
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_reference_schedule() {
        // fastwam.md 1.8 (float32 timesteps; bf16 deltas).
        let s = FlowSchedule::new(&FlowConfig::new(10, 5.0));
        let expected = [
            1000.0, 978.2609, 952.381, 921.0526, 882.3529, 833.3333, 769.2308, 681.8182, 555.5556,
            357.1429,
        ];
        for (a, b) in s.timesteps.iter().zip(expected) {
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
        let bf16 = [
            -0.021728515625,
            -0.02587890625,
            -0.03125,
            -0.038818359375,
            -0.049072265625,
            -0.06396484375,
            -0.08740234375,
            -0.1259765625,
            -0.1982421875,
            -0.357421875,
        ];
        for (d, b) in s.deltas.iter().zip(bf16) {
            let r = f64::try_from(
                Tensor::from(*d)
                    .to_kind(Kind::BFloat16)
                    .to_kind(Kind::Double),
            )
            .unwrap_or(f64::NAN);
            assert_eq!(r, b);
        }
        assert!((s.deltas.iter().sum::<f32>() + 1.0).abs() < 1e-6);
    }

    #[test]
    fn euler_rounds_delta_to_the_tensor_dtype() {
        let s = FlowSchedule::new(&FlowConfig::new(10, 5.0));
        let x = Tensor::zeros([1], (Kind::BFloat16, Device::Cpu));
        let v = Tensor::ones([1], (Kind::BFloat16, Device::Cpu));
        let y = f64::try_from(s.euler(0, &x, &v).to_kind(Kind::Double)).unwrap_or(f64::NAN);
        assert_eq!(y, -0.021728515625);
    }
}
