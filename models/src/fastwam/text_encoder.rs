//! The umT5-XXL encoder that embeds Fast-WAM's prompts (Wan's `T5Encoder`,
//! keys as in `models_t5_umt5-xxl-enc-bf16`).
//!
//! Token embedding, then per layer: `x += attn(norm1 x)` with a relative
//! position bias of its own (32 bidirectional buckets, max distance 128) and
//! NO 1/√d scaling, then `x += fc2(fc1(norm2 x) · gelu_tanh(gate(norm2 x)))`;
//! a final RMS norm. Padded keys are masked out; Fast-WAM then zeroes the
//! outputs past each prompt's length ([`UmT5Encoder::encode`] does too), and
//! the context's cross-attention sees all positions.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::error::ConfigError;
use crate::tensor_source::TensorSource;

/// The umT5 encoder's configuration (`text_encoder` in a Fast-WAM config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextEncoderConfig {
    /// Vocabulary (256384).
    pub vocab: i64,
    /// Width (4096).
    pub dim: i64,
    /// Attention width, `heads · head_dim` (4096).
    pub dim_attn: i64,
    /// Gated feed-forward width (10240).
    pub dim_ffn: i64,
    /// Heads (64).
    pub num_heads: i64,
    /// Layers (24).
    pub num_layers: i64,
    /// Relative-position buckets (32).
    pub num_buckets: i64,
    /// Distance past which buckets are shared (128).
    pub max_distance: i64,
    /// Tokens per prompt, padded or truncated (128).
    pub max_len: i64,
}

impl TextEncoderConfig {
    /// umT5-XXL as Wan2.2 and Fast-WAM use it.
    pub fn umt5_xxl() -> Self {
        TextEncoderConfig {
            vocab: 256_384,
            dim: 4096,
            dim_attn: 4096,
            dim_ffn: 10240,
            num_heads: 64,
            num_layers: 24,
            num_buckets: 32,
            max_distance: 128,
            max_len: 128,
        }
    }

    /// Elements one prompt's encoder pass holds at its peak: a layer's
    /// input and norm, q/k/v and the attention's output, the gated
    /// feed-forward's three hidden tensors, and the scores with their
    /// relative-position bias. For [`crate::memory_plan`].
    pub fn encode_activation_elements(&self) -> i64 {
        let l = self.max_len;
        l * (2 * self.dim + 4 * self.dim_attn + 3 * self.dim_ffn) + 2 * self.num_heads * l * l
    }

    /// Checks the fields; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let f = |n: &str| format!("text_encoder.{n}");
        super::at_least_one(
            "text_encoder",
            &[
                ("vocab", self.vocab),
                ("dim", self.dim),
                ("dim_ffn", self.dim_ffn),
                ("num_heads", self.num_heads),
                ("num_layers", self.num_layers),
                ("max_len", self.max_len),
            ],
        )?;
        if self.dim_attn < 1 || self.dim_attn % self.num_heads != 0 {
            return Err(ConfigError::invalid(
                f("dim_attn"),
                "must be a positive multiple of num_heads",
            ));
        }
        if self.num_buckets < 4 || self.num_buckets % 2 != 0 {
            return Err(ConfigError::invalid(
                f("num_buckets"),
                "must be even and at least 4",
            ));
        }
        if self.max_distance <= self.num_buckets / 4 {
            return Err(ConfigError::invalid(
                f("max_distance"),
                "must exceed num_buckets / 4",
            ));
        }
        Ok(())
    }
}

/// T5's RMS norm: in float32, cast to the weight's dtype, scaled.
#[derive(Debug)]
struct T5Norm {
    weight: Tensor,
}

impl T5Norm {
    fn take(src: &mut TensorSource, name: &str, dim: i64) -> Self {
        T5Norm {
            weight: src.scoped(name, |s| s.take("weight", &[dim])),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let xf = x.to_kind(Kind::Float);
        let r = (xf.square().mean_dim(-1, true, Kind::Float) + 1e-6).rsqrt();
        (xf * r).to_kind(self.weight.kind()) * &self.weight
    }
}

#[derive(Debug)]
struct T5Block {
    norm1: T5Norm,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    o: Tensor,
    norm2: T5Norm,
    gate: Tensor,
    fc1: Tensor,
    fc2: Tensor,
    pos_embedding: Tensor,
}

/// The relative-position bucket of every (query, key) pair of `len` tokens,
/// bidirectional, `[len, len]` int64.
pub fn relative_buckets(len: i64, num_buckets: i64, max_distance: i64) -> Tensor {
    let pos = Tensor::arange(len, (Kind::Int64, tch::Device::Cpu));
    let rel = pos.unsqueeze(0) - pos.unsqueeze(1); // key − query
    let half = num_buckets / 2;
    let exact = half / 2;
    let sign = rel.gt(0).to_kind(Kind::Int64) * half;
    let dist = rel.abs();
    let large = ((dist.to_kind(Kind::Float) / exact as f64).log()
        / (max_distance as f64 / exact as f64).ln()
        * (half - exact) as f64)
        .to_kind(Kind::Int64)
        + exact;
    let large = large.clamp_max(half - 1);
    sign + dist.where_self(&dist.lt(exact), &large)
}

/// The umT5 encoder.
#[derive(Debug)]
pub struct UmT5Encoder {
    config: TextEncoderConfig,
    token_embedding: Tensor,
    blocks: Vec<T5Block>,
    norm: T5Norm,
}

impl UmT5Encoder {
    /// Takes every tensor under the source's current prefix.
    pub fn take(src: &mut TensorSource, config: &TextEncoderConfig) -> Self {
        let c = config;
        let (d, a, f) = (c.dim, c.dim_attn, c.dim_ffn);
        let token_embedding = src.scoped("token_embedding", |s| s.take("weight", &[c.vocab, d]));
        let blocks = (0..c.num_layers)
            .map(|i| {
                src.scoped("blocks", |s| {
                    s.scoped(i, |s| T5Block {
                        norm1: T5Norm::take(s, "norm1", d),
                        q: s.scoped("attn", |s| s.scoped("q", |s| s.take("weight", &[a, d]))),
                        k: s.scoped("attn", |s| s.scoped("k", |s| s.take("weight", &[a, d]))),
                        v: s.scoped("attn", |s| s.scoped("v", |s| s.take("weight", &[a, d]))),
                        o: s.scoped("attn", |s| s.scoped("o", |s| s.take("weight", &[d, a]))),
                        norm2: T5Norm::take(s, "norm2", d),
                        gate: s.scoped("ffn", |s| {
                            s.scoped("gate", |s| s.scoped(0, |s| s.take("weight", &[f, d])))
                        }),
                        fc1: s.scoped("ffn", |s| s.scoped("fc1", |s| s.take("weight", &[f, d]))),
                        fc2: s.scoped("ffn", |s| s.scoped("fc2", |s| s.take("weight", &[d, f]))),
                        pos_embedding: s.scoped("pos_embedding", |s| {
                            s.scoped("embedding", |s| {
                                s.take("weight", &[c.num_buckets, c.num_heads])
                            })
                        }),
                    })
                })
            })
            .collect();
        UmT5Encoder {
            token_embedding,
            blocks,
            norm: T5Norm::take(src, "norm", d),
            config: config.clone(),
        }
    }

    /// The config.
    pub fn config(&self) -> &TextEncoderConfig {
        &self.config
    }

    /// Embeds token ids `[B, L]` with their mask `[B, L]` (1 = real token).
    /// Outputs at padded positions are zeroed, as Fast-WAM's `encode_prompt`
    /// does. `[B, L, dim]` in the weights' dtype.
    pub fn encode(&self, ids: &Tensor, mask: &Tensor) -> Tensor {
        let c = &self.config;
        let device = self.token_embedding.device();
        let kind = self.token_embedding.kind();
        let ids = ids.to_device(device).to_kind(Kind::Int64);
        let keep = mask.to_device(device).gt(0);
        let (b, l) = ids.size2().unwrap_or((0, 0));
        let heads = c.num_heads;
        let hd = c.dim_attn / heads;
        let buckets = relative_buckets(l, c.num_buckets, c.max_distance).to_device(device);
        // Padded keys get the dtype's lowest value added to their scores.
        let key_bias = keep.logical_not().to_kind(kind).view([b, 1, 1, l]) * f64_min(kind);
        let split = |x: Tensor| x.view([b, l, heads, hd]).transpose(1, 2);
        let mut x = Tensor::embedding(&self.token_embedding, &ids, -1, false, false);
        for blk in &self.blocks {
            let pos = Tensor::embedding(&blk.pos_embedding, &buckets, -1, false, false) // [L, L, heads]
                .permute([2, 0, 1])
                .unsqueeze(0);
            let bias = pos + &key_bias;
            let h = blk.norm1.forward(&x);
            let q = split(h.linear(&blk.q, None::<&Tensor>));
            let k = split(h.linear(&blk.k, None::<&Tensor>));
            let v = split(h.linear(&blk.v, None::<&Tensor>));
            let a = Tensor::scaled_dot_product_attention(
                &q,
                &k,
                &v,
                Some(&bias),
                0.0,
                false,
                Some(1.0),
                false,
            )
            .transpose(1, 2)
            .reshape([b, l, c.dim_attn]);
            x += a.linear(&blk.o, None::<&Tensor>);
            let h = blk.norm2.forward(&x);
            let gated = h.linear(&blk.fc1, None::<&Tensor>)
                * h.linear(&blk.gate, None::<&Tensor>).gelu("tanh");
            x = &x + gated.linear(&blk.fc2, None::<&Tensor>);
        }
        let out = self.norm.forward(&x);
        out * keep.unsqueeze(-1).to_kind(kind)
    }
}

/// The lowest finite value of `kind` (the masked-score fill).
fn f64_min(kind: Kind) -> f64 {
    match kind {
        Kind::BFloat16 => -3.389_531_389_251_535e38,
        Kind::Half => -65504.0,
        Kind::Double => f64::MIN,
        _ => f64::from(f32::MIN),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_follow_t5s_bidirectional_rule() {
        let b = relative_buckets(200, 32, 128);
        let at = |q: i64, k: i64| i64::try_from(b.get(q).get(k)).unwrap();
        assert_eq!(at(0, 0), 0);
        assert_eq!(at(5, 0), 5); // key 5 before: |rel| < 8 is exact
        assert_eq!(at(0, 5), 16 + 5); // after: the upper half
        assert_eq!(at(0, 8), 16 + 8);
        assert_eq!(at(0, 199), 31); // far: the last bucket of its side
        assert_eq!(at(199, 0), 15);
    }
}
