//! Building blocks shared by the AdaWAM modules: multi-head attention whose
//! keys and values can be computed once and reused (prefill / KV cache), a
//! pre-norm transformer block, an adaLN DiT block, and the sinusoidal
//! timestep embedding.
//!
//! Shapes: tokens are `[B, L, D]`; keys and values are `[B, heads, L, head_dim]`;
//! a key mask is boolean `[B, L]` with `true` for keys that may be attended.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Keys and values of one attention layer, `[B, heads, L, head_dim]` each.
#[derive(Debug)]
pub struct KeyValue {
    /// Keys.
    pub k: Tensor,
    /// Values.
    pub v: Tensor,
}

impl KeyValue {
    /// Concatenates along the sequence axis: `self` first.
    pub fn cat(&self, other: &KeyValue) -> KeyValue {
        KeyValue {
            k: Tensor::cat(&[&self.k, &other.k], 2),
            v: Tensor::cat(&[&self.v, &other.v], 2),
        }
    }
}

/// Expands a boolean key mask `[B, Lk]` to the `[B, 1, 1, Lk]` form that
/// scaled-dot-product attention broadcasts over heads and queries.
pub fn key_mask(mask: &Tensor) -> Tensor {
    let (b, l) = mask.size2().unwrap_or((1, 1));
    mask.view([b, 1, 1, l])
}

/// Multi-head attention with separate query and key/value inputs, so that it
/// serves as self-attention, cross-attention, and attention over a cached prefix.
#[derive(Debug)]
pub struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    out: nn::Linear,
    heads: i64,
    head_dim: i64,
}

impl Attention {
    /// Queries of width `dim`, keys/values projected from width `kv_dim`.
    pub fn new(vs: nn::Path<'_>, dim: i64, kv_dim: i64, heads: i64) -> Self {
        let c = nn::LinearConfig::default();
        Attention {
            q: nn::linear(&vs / "q", dim, dim, c),
            k: nn::linear(&vs / "k", kv_dim, dim, c),
            v: nn::linear(&vs / "v", kv_dim, dim, c),
            out: nn::linear(&vs / "out", dim, dim, c),
            heads,
            head_dim: dim / heads,
        }
    }

    fn split_heads(&self, x: &Tensor) -> Tensor {
        let (b, l, _) = x.size3().unwrap_or((0, 0, 0));
        x.view([b, l, self.heads, self.head_dim]).transpose(1, 2)
    }

    /// Projects `x` `[B, L, kv_dim]` to keys and values.
    pub fn key_value(&self, x: &Tensor) -> KeyValue {
        KeyValue {
            k: self.split_heads(&self.k.forward(x)),
            v: self.split_heads(&self.v.forward(x)),
        }
    }

    /// Attends queries from `x` `[B, Lq, dim]` to `kv`. `mask` is boolean and
    /// broadcastable to `[B, heads, Lq, Lk]` (`true` = may attend).
    pub fn attend(&self, x: &Tensor, kv: &KeyValue, mask: Option<&Tensor>) -> Tensor {
        let (b, l, _) = x.size3().unwrap_or((0, 0, 0));
        let q = self.split_heads(&self.q.forward(x));
        let y =
            Tensor::scaled_dot_product_attention(&q, &kv.k, &kv.v, mask, 0.0, false, None, false);
        self.out.forward(
            &y.transpose(1, 2)
                .reshape([b, l, self.heads * self.head_dim]),
        )
    }

    /// Self-attention of `x` over `[prefix ‖ x]`. Returns the output and the
    /// keys/values of `x` alone, so callers can cache them.
    pub fn self_attend(
        &self,
        x: &Tensor,
        prefix: Option<&KeyValue>,
        mask: Option<&Tensor>,
    ) -> (Tensor, KeyValue) {
        let own = self.key_value(x);
        let y = match prefix {
            Some(p) => self.attend(x, &p.cat(&own), mask),
            None => self.attend(x, &own, mask),
        };
        (y, own)
    }
}

/// Two-layer GELU feed-forward network.
#[derive(Debug)]
pub struct Mlp {
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl Mlp {
    /// `dim -> hidden -> dim`.
    pub fn new(vs: nn::Path<'_>, dim: i64, hidden: i64) -> Self {
        let c = nn::LinearConfig::default();
        Mlp {
            fc1: nn::linear(&vs / "fc1", dim, hidden, c),
            fc2: nn::linear(&vs / "fc2", hidden, dim, c),
        }
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.fc2.forward(&self.fc1.forward(x).gelu("tanh"))
    }
}

/// A layer norm with learned affine parameters.
pub fn layer_norm(vs: nn::Path<'_>, dim: i64) -> nn::LayerNorm {
    nn::layer_norm(vs, vec![dim], Default::default())
}

/// A layer norm without parameters, modulated by adaLN.
pub fn plain_norm(vs: nn::Path<'_>, dim: i64) -> nn::LayerNorm {
    let c = nn::LayerNormConfig {
        elementwise_affine: false,
        eps: 1e-6,
        ..Default::default()
    };
    nn::layer_norm(vs, vec![dim], c)
}

/// Pre-norm transformer block (self-attention, optional KV prefix, MLP),
/// used by the text encoder, the text reasoner and the ActionDiT context encoder.
#[derive(Debug)]
pub struct TransformerBlock {
    norm1: nn::LayerNorm,
    attn: Attention,
    norm2: nn::LayerNorm,
    mlp: Mlp,
}

impl TransformerBlock {
    /// A block of width `dim`.
    pub fn new(vs: nn::Path<'_>, dim: i64, heads: i64, mlp_dim: i64) -> Self {
        TransformerBlock {
            norm1: layer_norm(&vs / "norm1", dim),
            attn: Attention::new(&vs / "attn", dim, dim, heads),
            norm2: layer_norm(&vs / "norm2", dim),
            mlp: Mlp::new(&vs / "mlp", dim, mlp_dim),
        }
    }

    /// Runs the block over `x`, attending to `[prefix ‖ x]`; returns the
    /// output and `x`'s keys/values (for a KV cache).
    pub fn forward(
        &self,
        x: &Tensor,
        prefix: Option<&KeyValue>,
        mask: Option<&Tensor>,
    ) -> (Tensor, KeyValue) {
        let h = self.norm1.forward(x);
        let (a, kv) = self.attn.self_attend(&h, prefix, mask);
        let x = x + a;
        let x = &x + self.mlp.forward(&self.norm2.forward(&x));
        (x, kv)
    }
}

/// Shift, scale and gate for the two adaLN-modulated sub-layers of a [`DitBlock`].
#[derive(Debug)]
pub struct Modulation {
    shift_attn: Tensor,
    scale_attn: Tensor,
    gate_attn: Tensor,
    shift_mlp: Tensor,
    scale_mlp: Tensor,
    gate_mlp: Tensor,
}

/// adaLN parameters `[B, L, ·]` from the projection of a per-row `[B, ·]`
/// (broadcast over the tokens) or a per-token `[B, L, ·]` conditioning.
fn per_token(m: Tensor) -> Tensor {
    if m.dim() == 2 {
        m.unsqueeze(1)
    } else {
        m
    }
}

fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Tensor {
    x * (scale + 1.0) + shift
}

/// DiT block: adaLN-modulated self-attention (optionally over a cached
/// prefix), cross-attention to a context, and an adaLN-modulated MLP.
#[derive(Debug)]
pub struct DitBlock {
    norm1: nn::LayerNorm,
    attn: Attention,
    norm_cross: nn::LayerNorm,
    cross: Attention,
    norm2: nn::LayerNorm,
    mlp: Mlp,
    ada: nn::Linear,
}

impl DitBlock {
    /// A block of width `dim` whose cross-attention reads a context of width `ctx_dim`.
    pub fn new(vs: nn::Path<'_>, dim: i64, ctx_dim: i64, heads: i64, mlp_dim: i64) -> Self {
        DitBlock {
            norm1: plain_norm(&vs / "norm1", dim),
            attn: Attention::new(&vs / "attn", dim, dim, heads),
            norm_cross: layer_norm(&vs / "norm_cross", dim),
            cross: Attention::new(&vs / "cross", dim, ctx_dim, heads),
            norm2: plain_norm(&vs / "norm2", dim),
            mlp: Mlp::new(&vs / "mlp", dim, mlp_dim),
            ada: nn::linear(&vs / "ada", dim, 6 * dim, Default::default()),
        }
    }

    /// adaLN parameters from the conditioning `cond`: one vector per row
    /// `[B, dim]`, or one per token `[B, L, dim]` (a per-token flow time).
    pub fn modulation(&self, cond: &Tensor) -> Modulation {
        let m = per_token(self.ada.forward(&cond.silu()));
        let d = m.size().last().copied().unwrap_or(0) / 6;
        let part = |i: i64| m.narrow(-1, i * d, d);
        Modulation {
            shift_attn: part(0),
            scale_attn: part(1),
            gate_attn: part(2),
            shift_mlp: part(3),
            scale_mlp: part(4),
            gate_mlp: part(5),
        }
    }

    /// Keys/values of the cross-attention over a context `[B, Lc, ctx_dim]`;
    /// computed once per chunk and reused for every flow step.
    pub fn context_key_value(&self, ctx: &Tensor) -> KeyValue {
        self.cross.key_value(ctx)
    }

    /// Runs the block. `prefix` are cached self-attention keys/values that the
    /// tokens also attend to; `self_mask` covers `[prefix ‖ x]`.
    pub fn forward(
        &self,
        x: &Tensor,
        m: &Modulation,
        prefix: Option<&KeyValue>,
        self_mask: Option<&Tensor>,
        ctx: &KeyValue,
        ctx_mask: Option<&Tensor>,
    ) -> (Tensor, KeyValue) {
        let h = modulate(&self.norm1.forward(x), &m.shift_attn, &m.scale_attn);
        let (a, kv) = self.attn.self_attend(&h, prefix, self_mask);
        let x = x + &m.gate_attn * a;
        let x = &x
            + self
                .cross
                .attend(&self.norm_cross.forward(&x), ctx, ctx_mask);
        let h = modulate(&self.norm2.forward(&x), &m.shift_mlp, &m.scale_mlp);
        let x = &x + &m.gate_mlp * self.mlp.forward(&h);
        (x, kv)
    }
}

/// The final adaLN norm and linear projection of a DiT.
#[derive(Debug)]
pub struct DitHead {
    norm: nn::LayerNorm,
    ada: nn::Linear,
    out: nn::Linear,
}

impl DitHead {
    /// Projects width `dim` to `out_dim`.
    pub fn new(vs: nn::Path<'_>, dim: i64, out_dim: i64) -> Self {
        DitHead {
            norm: plain_norm(&vs / "norm", dim),
            ada: nn::linear(&vs / "ada", dim, 2 * dim, Default::default()),
            out: nn::linear(&vs / "out", dim, out_dim, Default::default()),
        }
    }

    /// `x` `[B, L, dim]`, `cond` `[B, dim]` or `[B, L, dim]` → `[B, L, out_dim]`.
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Tensor {
        let m = per_token(self.ada.forward(&cond.silu()));
        let d = m.size().last().copied().unwrap_or(0) / 2;
        let h = modulate(
            &self.norm.forward(x),
            &m.narrow(-1, 0, d),
            &m.narrow(-1, d, d),
        );
        self.out.forward(&h)
    }
}

/// Sinusoidal embedding of flow time τ ∈ [0, 1] followed by a two-layer MLP.
#[derive(Debug)]
pub struct TimestepEmbedder {
    fc1: nn::Linear,
    fc2: nn::Linear,
    freq_dim: i64,
}

impl TimestepEmbedder {
    /// Embeds τ into width `dim` through `freq_dim` sinusoids.
    pub fn new(vs: nn::Path<'_>, freq_dim: i64, dim: i64) -> Self {
        let c = nn::LinearConfig::default();
        TimestepEmbedder {
            fc1: nn::linear(&vs / "fc1", freq_dim, dim, c),
            fc2: nn::linear(&vs / "fc2", dim, dim, c),
            freq_dim,
        }
    }

    /// `tau` `[B]` (float) → `[B, dim]`; any shape `[..]` → `[.., dim]`
    /// (`[B, H]`: a flow time per token).
    pub fn forward(&self, tau: &Tensor) -> Tensor {
        let half = self.freq_dim / 2;
        let device = tau.device();
        let freqs =
            (Tensor::arange(half, (Kind::Float, device)) * (-(10_000f64.ln()) / half as f64)).exp();
        let args = (tau.to_kind(Kind::Float) * 1000.0).unsqueeze(-1) * freqs;
        let emb = Tensor::cat(&[args.cos(), args.sin()], -1).to_kind(self.fc1.ws.kind());
        self.fc2.forward(&self.fc1.forward(&emb).silu())
    }
}

/// A learned parameter table `[rows, dim]`, e.g. positional embeddings.
pub fn table(vs: &nn::Path<'_>, name: &str, rows: i64, dim: i64) -> Tensor {
    vs.var(
        name,
        &[rows, dim],
        nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
    )
}
