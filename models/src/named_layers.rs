//! Layers whose tensors a module takes by checkpoint name from a
//! [`TensorSource`], shared by the families ported from PyTorch
//! checkpoints (Fast-WAM in [`crate::fastwam`], Qwen3-VL in
//! [`crate::qwen3_vl`]): a linear layer with or without bias, and the
//! RMSNorm both use (normalized in float32, cast back, then scaled).

use tch::{Kind, Tensor};

use crate::tensor_source::TensorSource;

/// `y = x Wᵀ + b`, weight `[out, in]`, bias `[out]` (present in every
/// Fast-WAM linear layer; Qwen3-VL's language model has none).
#[derive(Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// Takes `{name}.weight` and `{name}.bias`.
    pub fn take(src: &mut TensorSource, name: &str, fan_in: i64, fan_out: i64) -> Self {
        src.scoped(name, |s| Linear {
            weight: s.take("weight", &[fan_out, fan_in]),
            bias: Some(s.take("bias", &[fan_out])),
        })
    }

    /// Takes `{name}.weight` only: a layer without bias.
    pub fn take_unbiased(src: &mut TensorSource, name: &str, fan_in: i64, fan_out: i64) -> Self {
        src.scoped(name, |s| Linear {
            weight: s.take("weight", &[fan_out, fan_in]),
            bias: None,
        })
    }

    /// A layer from its tensors (a weight reshaped from a convolution kernel).
    pub fn from_parts(weight: Tensor, bias: Option<Tensor>) -> Self {
        Linear { weight, bias }
    }

    /// Applies the layer to the last axis.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.weight, self.bias.as_ref())
    }
}

/// RMSNorm as Wan and Qwen write it: normalized in float32, cast back,
/// then scaled in the model's dtype.
#[derive(Debug)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    /// Takes `{name}.weight` `[dim]`.
    pub fn take(src: &mut TensorSource, name: &str, dim: i64, eps: f64) -> Self {
        RmsNorm {
            weight: src.scoped(name, |s| s.take("weight", &[dim])),
            eps,
        }
    }

    /// Normalizes the last axis.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let xf = x.to_kind(Kind::Float);
        let r = (xf.square().mean_dim(-1, true, Kind::Float) + self.eps).rsqrt();
        (xf * r).to_kind(x.kind()) * &self.weight
    }
}
