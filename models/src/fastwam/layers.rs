//! The layers both Fast-WAM experts share: linear layers and norms taken by
//! checkpoint name, Wan's RMSNorm, the cos-first sinusoidal timestep
//! embedding, rotary position tables (1-D for actions, 3-D for video) in
//! float64 on adjacent pairs, and the Wan DiT block (adaLN-modulated
//! self-attention with q/k RMSNorm over the full attention width, ungated
//! cross-attention to the context, modulated GELU feed-forward).
//!
//! Tensors are `[B, L, D]`; attention inputs are split into
//! `[B, heads, L, head_dim]` only around the attention call.

use tch::{Kind, Tensor};

use crate::tensor_source::TensorSource;

pub use crate::named_layers::{Linear, RmsNorm};

/// Layer norm over the last axis without parameters (adaLN supplies them).
pub fn plain_layer_norm(x: &Tensor, eps: f64) -> Tensor {
    let d = x.size().last().copied().unwrap_or(1);
    x.layer_norm([d], None::<&Tensor>, None::<&Tensor>, eps, false)
}

/// `x·(1 + scale) + shift`.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Tensor {
    x * (scale + 1.0) + shift
}

/// Wan's sinusoidal embedding of timesteps `t` `[N]` (in the model's
/// dtype, values σ·1000): `[cos ‖ sin]` of `t · 10000^(-i/half)`, computed in
/// float64 and returned in `t`'s dtype. `[N, dim]`.
pub fn sinusoid(dim: i64, t: &Tensor) -> Tensor {
    let half = dim / 2;
    let freqs = (Tensor::arange(half, (Kind::Double, t.device()))
        * (-(10_000f64.ln()) / half as f64))
        .exp();
    let args = t.to_kind(Kind::Double).unsqueeze(1) * freqs.unsqueeze(0);
    Tensor::cat(&[args.cos(), args.sin()], 1).to_kind(t.kind())
}

/// Rotary angles of integer positions `pos` `[N]` over a head slice of
/// width `dim`: `pos · theta^(-2i/dim)`, float64 `[N, dim/2]`.
fn rope_angles(dim: i64, pos: &Tensor) -> Tensor {
    let inv = (Tensor::arange_start_step(0, dim, 2, (Kind::Double, pos.device()))
        * (-(10_000f64.ln()) / dim as f64))
        .exp();
    pos.to_kind(Kind::Double).unsqueeze(1) * inv.unsqueeze(0)
}

/// Cos and sin of the rotary angle of each token and frequency, float64
/// `[L, head_dim/2]` each. Applied to adjacent pairs `(2i, 2i+1)` of every head.
#[derive(Debug)]
pub struct Rope {
    cos: Tensor,
    sin: Tensor,
}

impl Rope {
    fn from_angles(angles: Tensor) -> Self {
        Rope {
            cos: angles.cos(),
            sin: angles.sin(),
        }
    }

    /// 1-D positions `0..len` over the whole head (the action expert).
    pub fn linear(head_dim: i64, len: i64, device: tch::Device) -> Self {
        Self::from_angles(rope_angles(
            head_dim,
            &Tensor::arange(len, (Kind::Double, device)),
        ))
    }

    /// 3-D positions of a `(frames, height, width)` token grid, row-major:
    /// the head splits into `head_dim − 2⌊head_dim/3⌋` dims for time and
    /// `⌊head_dim/3⌋` each for height and width (44/42/42 at 128).
    pub fn grid(head_dim: i64, (f, h, w): (i64, i64, i64), device: tch::Device) -> Self {
        let dh = head_dim / 3;
        let df = head_dim - 2 * dh;
        let opts = (Kind::Double, device);
        let axis = |n: i64, dim: i64, shape: [i64; 3]| {
            rope_angles(dim, &Tensor::arange(n, opts))
                .view([shape[0], shape[1], shape[2], dim / 2])
                .expand([f, h, w, dim / 2], false)
        };
        let angles = Tensor::cat(
            &[
                axis(f, df, [f, 1, 1]),
                axis(h, dh, [1, h, 1]),
                axis(w, dh, [1, 1, w]),
            ],
            -1,
        )
        .reshape([f * h * w, head_dim / 2]);
        Self::from_angles(angles)
    }

    /// Rotates `x` `[B, L, heads·head_dim]`, in float64, back to `x`'s dtype.
    pub fn apply(&self, x: &Tensor, heads: i64) -> Tensor {
        let (b, l, width) = x.size3().unwrap_or((0, 0, 0));
        let half = width / heads / 2;
        let xd = x.to_kind(Kind::Double).view([b, l, heads, half, 2]);
        let (x0, x1) = (xd.select(-1, 0), xd.select(-1, 1));
        let cos = self.cos.view([1, l, 1, half]);
        let sin = self.sin.view([1, l, 1, half]);
        let r0 = &x0 * &cos - &x1 * &sin;
        let r1 = x0 * sin + x1 * cos;
        Tensor::stack(&[r0, r1], -1)
            .view([b, l, width])
            .to_kind(x.kind())
    }
}

/// Elements one Wan block holds at its peak, per sample, over `tokens`
/// tokens of width `width` (attention width `attn`, feed-forward `ffn`,
/// `heads` heads) attending to `keys` keys and cross-attending to `context`
/// tokens: the input and its modulated norms, q/k/v and both attentions'
/// outputs, the feed-forward's hidden layer before and after its GELU, and
/// every attention score (as libtorch's math kernel materializes them: an
/// upper bound for the fused kernels). For [`crate::memory_plan`].
pub fn block_activation_elements(
    tokens: i64,
    width: i64,
    attn: i64,
    ffn: i64,
    heads: i64,
    keys: i64,
    context: i64,
) -> i64 {
    tokens * (4 * width + 6 * attn + 2 * ffn) + heads * tokens * (keys + context)
}

/// Keys and values of one attention layer, split into heads:
/// `[B, heads, L, head_dim]` each.
#[derive(Debug)]
pub struct KeyValue {
    /// Keys (after RMSNorm and, for self-attention, RoPE).
    pub k: Tensor,
    /// Values.
    pub v: Tensor,
}

impl KeyValue {
    /// The first `len` positions.
    pub fn narrow(&self, len: i64) -> KeyValue {
        KeyValue {
            k: self.k.narrow(2, 0, len),
            v: self.v.narrow(2, 0, len),
        }
    }
}

/// The shape of attention: heads and per-head width (the same in both experts).
#[derive(Debug, Clone, Copy)]
pub struct Heads {
    /// Number of heads.
    pub heads: i64,
    /// Width of one head.
    pub head_dim: i64,
}

impl Heads {
    /// `heads · head_dim`.
    pub fn width(&self) -> i64 {
        self.heads * self.head_dim
    }

    /// `[B, L, heads·head_dim]` → `[B, heads, L, head_dim]`.
    pub fn split(&self, x: &Tensor) -> Tensor {
        let (b, l, _) = x.size3().unwrap_or((0, 0, 0));
        x.view([b, l, self.heads, self.head_dim]).transpose(1, 2)
    }

    /// Scaled-dot-product attention of split queries over `kv`; merged
    /// output `[B, Lq, heads·head_dim]`. `mask` is boolean, `true` = attend.
    pub fn attend(&self, q: &Tensor, kv: &KeyValue, mask: Option<&Tensor>) -> Tensor {
        let (b, _, l, _) = q.size4().unwrap_or((0, 0, 0, 0));
        Tensor::scaled_dot_product_attention(q, &kv.k, &kv.v, mask, 0.0, false, None, false)
            .transpose(1, 2)
            .reshape([b, l, self.width()])
    }
}

/// q, k, v, o projections with q/k RMSNorm over the full attention width
/// (`self_attn.*` / `cross_attn.*` of a Wan block).
#[derive(Debug)]
struct WanAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    norm_q: RmsNorm,
    norm_k: RmsNorm,
}

impl WanAttention {
    fn take(src: &mut TensorSource, name: &str, dim: i64, heads: Heads, eps: f64) -> Self {
        let w = heads.width();
        src.scoped(name, |s| WanAttention {
            q: Linear::take(s, "q", dim, w),
            k: Linear::take(s, "k", dim, w),
            v: Linear::take(s, "v", dim, w),
            o: Linear::take(s, "o", w, dim),
            norm_q: RmsNorm::take(s, "norm_q", w, eps),
            norm_k: RmsNorm::take(s, "norm_k", w, eps),
        })
    }
}

/// The six adaLN vectors of a block, each broadcastable to `[B, L, D]`
/// (`[B, L, D]` per token in the video expert, `[B, 1, D]` per sample).
#[derive(Debug)]
pub struct Modulation {
    shift_msa: Tensor,
    scale_msa: Tensor,
    gate_msa: Tensor,
    shift_mlp: Tensor,
    scale_mlp: Tensor,
    gate_mlp: Tensor,
}

/// The Wan DiT block, as both experts use it.
#[derive(Debug)]
pub struct WanBlock {
    modulation: Tensor,
    self_attn: WanAttention,
    cross_attn: WanAttention,
    norm3_weight: Tensor,
    norm3_bias: Tensor,
    ffn_in: Linear,
    ffn_out: Linear,
    heads: Heads,
    dim: i64,
    eps: f64,
}

impl WanBlock {
    /// Takes `modulation`, `self_attn.*`, `cross_attn.*`, `norm3.*`, `ffn.{0,2}.*`.
    pub fn take(src: &mut TensorSource, dim: i64, ffn: i64, heads: Heads, eps: f64) -> Self {
        WanBlock {
            modulation: src.take("modulation", &[1, 6, dim]),
            self_attn: WanAttention::take(src, "self_attn", dim, heads, eps),
            cross_attn: WanAttention::take(src, "cross_attn", dim, heads, eps),
            norm3_weight: src.scoped("norm3", |s| s.take("weight", &[dim])),
            norm3_bias: src.scoped("norm3", |s| s.take("bias", &[dim])),
            ffn_in: src.scoped("ffn", |s| Linear::take(s, "0", dim, ffn)),
            ffn_out: src.scoped("ffn", |s| Linear::take(s, "2", ffn, dim)),
            heads,
            dim,
            eps,
        }
    }

    /// Adds the block's own table to the time modulation `t_mod`:
    /// `[B, L, 6, D]` (per token) or `[B, 6, D]` (per sample).
    pub fn modulation(&self, t_mod: &Tensor) -> Modulation {
        let parts: Vec<Tensor> = if t_mod.dim() == 4 {
            (self.modulation.unsqueeze(0) + t_mod)
                .chunk(6, 2)
                .into_iter()
                .map(|c| c.squeeze_dim(2))
                .collect()
        } else {
            (&self.modulation + t_mod).chunk(6, 1)
        };
        let mut it = parts.into_iter();
        let mut next = || {
            it.next()
                .unwrap_or_else(|| Tensor::zeros([1], (Kind::Float, tch::Device::Cpu)))
        };
        Modulation {
            shift_msa: next(),
            scale_msa: next(),
            gate_msa: next(),
            shift_mlp: next(),
            scale_mlp: next(),
            gate_mlp: next(),
        }
    }

    /// The self-attention query (split into heads) and the keys/values of
    /// `x`, after RMSNorm and RoPE.
    pub fn query_key_value(&self, x: &Tensor, m: &Modulation, rope: &Rope) -> (Tensor, KeyValue) {
        let h = modulate(&plain_layer_norm(x, self.eps), &m.shift_msa, &m.scale_msa);
        let a = &self.self_attn;
        let n = self.heads.heads;
        let q = rope.apply(&a.norm_q.forward(&a.q.forward(&h)), n);
        let k = rope.apply(&a.norm_k.forward(&a.k.forward(&h)), n);
        let v = a.v.forward(&h);
        (
            self.heads.split(&q),
            KeyValue {
                k: self.heads.split(&k),
                v: self.heads.split(&v),
            },
        )
    }

    /// The cross-attention keys/values of an embedded context `[B, Lc, D]`
    /// (step-invariant: computed once per chunk).
    pub fn context_key_value(&self, ctx: &Tensor) -> KeyValue {
        let a = &self.cross_attn;
        KeyValue {
            k: self.heads.split(&a.norm_k.forward(&a.k.forward(ctx))),
            v: self.heads.split(&a.v.forward(ctx)),
        }
    }

    /// Everything after the self-attention: output projection and gate,
    /// cross-attention to `ctx`, the modulated feed-forward.
    pub fn finish(&self, x: &Tensor, attn: &Tensor, m: &Modulation, ctx: &KeyValue) -> Tensor {
        let x = x + &m.gate_msa * self.self_attn.o.forward(attn);
        let h = x.layer_norm(
            [self.dim],
            Some(&self.norm3_weight),
            Some(&self.norm3_bias),
            self.eps,
            false,
        );
        let c = &self.cross_attn;
        let q = self.heads.split(&c.norm_q.forward(&c.q.forward(&h)));
        let x = &x + c.o.forward(&self.heads.attend(&q, ctx, None));
        let h = modulate(&plain_layer_norm(&x, self.eps), &m.shift_mlp, &m.scale_mlp);
        let f = self.ffn_out.forward(&self.ffn_in.forward(&h).gelu("tanh"));
        &x + &m.gate_mlp * f
    }

    /// The whole block over `x` alone (self-attention within `x`).
    pub fn forward(
        &self,
        x: &Tensor,
        m: &Modulation,
        rope: &Rope,
        mask: Option<&Tensor>,
        ctx: &KeyValue,
    ) -> Tensor {
        let (q, kv) = self.query_key_value(x, m, rope);
        let a = self.heads.attend(&q, &kv, mask);
        self.finish(x, &a, m, ctx)
    }

    /// Attention shape.
    pub fn heads(&self) -> Heads {
        self.heads
    }
}

/// `Linear → GELU(tanh) → Linear` of the raw context (`text_embedding.{0,2}`).
#[derive(Debug)]
pub struct ContextEmbedding {
    fc0: Linear,
    fc2: Linear,
}

impl ContextEmbedding {
    /// Takes `text_embedding.{0,2}` mapping `text_dim` to `dim`.
    pub fn take(src: &mut TensorSource, text_dim: i64, dim: i64) -> Self {
        src.scoped("text_embedding", |s| ContextEmbedding {
            fc0: Linear::take(s, "0", text_dim, dim),
            fc2: Linear::take(s, "2", dim, dim),
        })
    }

    /// `[B, Lc, text_dim]` → `[B, Lc, dim]`.
    pub fn forward(&self, ctx: &Tensor) -> Tensor {
        self.fc2.forward(&self.fc0.forward(ctx).gelu("tanh"))
    }
}

/// `time_embedding` (Linear → SiLU → Linear of the sinusoid) and
/// `time_projection` (SiLU → Linear to the six modulation vectors).
#[derive(Debug)]
pub struct TimeEmbedding {
    fc0: Linear,
    fc2: Linear,
    projection: Linear,
    freq_dim: i64,
}

impl TimeEmbedding {
    /// Takes `time_embedding.{0,2}` and `time_projection.1`.
    pub fn take(src: &mut TensorSource, freq_dim: i64, dim: i64) -> Self {
        TimeEmbedding {
            fc0: src.scoped("time_embedding", |s| Linear::take(s, "0", freq_dim, dim)),
            fc2: src.scoped("time_embedding", |s| Linear::take(s, "2", dim, dim)),
            projection: src.scoped("time_projection", |s| Linear::take(s, "1", dim, 6 * dim)),
            freq_dim,
        }
    }

    /// Timesteps `[N]` → `(t [N, D], t_mod [N, 6, D])`.
    pub fn forward(&self, t: &Tensor) -> (Tensor, Tensor) {
        let e = self
            .fc2
            .forward(&self.fc0.forward(&sinusoid(self.freq_dim, t)).silu());
        let m = self.projection.forward(&e.silu());
        let n = m.size()[0];
        (e, m.view([n, 6, -1]))
    }
}
