//! Qwen3-VL's language model (`model.language_model.*` and `lm_head`):
//! pre-norm decoder layers (RMSNorm ε from the config), grouped-query
//! attention with per-head q/k RMSNorm, interleaved multimodal RoPE, a
//! SwiGLU MLP, the deepstack additions at the visual positions after the
//! first layers, and the logits head (tied to the token embedding when the
//! config says so).
//!
//! Attention runs over a [`KvCache`] of preallocated slots: a prefill
//! writes each row's prompt keys and values into its slot, a decode step
//! appends one position per row and attends over that row's cached length,
//! so rows of different lengths (and rows that joined at different times)
//! share every decode step.

use tch::{Device, Kind, Tensor};

use super::config::TextConfig;
use super::vision::rotate_half;
use crate::named_layers::{Linear, RmsNorm};
use crate::tensor_source::TensorSource;

#[derive(Debug)]
struct DecoderLayer {
    input_norm: RmsNorm,
    post_norm: RmsNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl DecoderLayer {
    fn take(src: &mut TensorSource, c: &TextConfig) -> Self {
        let (d, hd) = (c.hidden_size, c.head_dim);
        let (qw, kw) = (c.num_attention_heads * hd, c.num_key_value_heads * hd);
        let eps = c.rms_norm_eps;
        DecoderLayer {
            input_norm: RmsNorm::take(src, "input_layernorm", d, eps),
            post_norm: RmsNorm::take(src, "post_attention_layernorm", d, eps),
            q: src.scoped("self_attn", |s| Linear::take_unbiased(s, "q_proj", d, qw)),
            k: src.scoped("self_attn", |s| Linear::take_unbiased(s, "k_proj", d, kw)),
            v: src.scoped("self_attn", |s| Linear::take_unbiased(s, "v_proj", d, kw)),
            o: src.scoped("self_attn", |s| Linear::take_unbiased(s, "o_proj", qw, d)),
            q_norm: src.scoped("self_attn", |s| RmsNorm::take(s, "q_norm", hd, eps)),
            k_norm: src.scoped("self_attn", |s| RmsNorm::take(s, "k_norm", hd, eps)),
            gate: src.scoped("mlp", |s| {
                Linear::take_unbiased(s, "gate_proj", d, c.intermediate_size)
            }),
            up: src.scoped("mlp", |s| {
                Linear::take_unbiased(s, "up_proj", d, c.intermediate_size)
            }),
            down: src.scoped("mlp", |s| {
                Linear::take_unbiased(s, "down_proj", c.intermediate_size, d)
            }),
        }
    }
}

/// Keys and values of every layer for a fixed number of rows ("slots"),
/// each up to `capacity` positions, allocated once: `[slots, kv_heads,
/// capacity, head_dim]` per layer for keys and for values.
#[derive(Debug)]
pub struct KvCache {
    k: Vec<Tensor>,
    v: Vec<Tensor>,
    capacity: i64,
}

impl KvCache {
    /// Bytes of a cache of `slots × capacity` positions for `config` in `kind`.
    pub fn bytes(config: &TextConfig, slots: i64, capacity: i64, kind: Kind) -> u64 {
        let per = 2 * config.num_hidden_layers * config.num_key_value_heads * config.head_dim;
        (per * slots * capacity) as u64 * kind.elt_size_in_bytes() as u64
    }

    /// Positions per slot.
    pub fn capacity(&self) -> i64 {
        self.capacity
    }
}

/// `[rows, keys]` bool: key `j` of row `i` may be attended when
/// `j < visible[i]`.
fn key_mask(visible: &[i64], keys: i64, dev: Device) -> Tensor {
    Tensor::arange(keys, (Kind::Int64, dev))
        .unsqueeze(0)
        .lt_tensor(&Tensor::from_slice(visible).to_device(dev).unsqueeze(1))
}

/// One prompt row of a prefill.
#[derive(Debug)]
pub struct PrefillRow<'a> {
    /// Its cache slot.
    pub slot: i64,
    /// Input embeddings `[L, D]` (image tokens already in place).
    pub embeds: &'a Tensor,
    /// M-RoPE positions `[3, L]` (int64).
    pub positions: &'a Tensor,
    /// `[L]` bool: the visual positions, for deepstack (None: text only).
    pub visual: Option<&'a Tensor>,
    /// Per deepstack level `[visual tokens, D]`.
    pub deepstack: &'a [Tensor],
}

/// One row of a decode step: the token to feed at the row's next position.
#[derive(Debug, Clone, Copy)]
pub struct DecodeRow {
    /// Its cache slot.
    pub slot: i64,
    /// Positions already cached in the slot (where this token goes).
    pub cached: i64,
    /// The token.
    pub token: i64,
    /// Its M-RoPE position (all three axes: `cached + rope delta`).
    pub position: i64,
}

/// `model.language_model` plus the logits head.
#[derive(Debug)]
pub struct TextModel {
    config: TextConfig,
    embed: Tensor,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Tensor,
    inv_freq: Tensor,
    /// Which rotary frequency reads which axis: 0 = T, 1 = H, 2 = W.
    axis: Tensor,
}

impl TextModel {
    /// Takes `language_model.*` under `model` and `lm_head.weight` (or the
    /// embedding when `tied` and the checkpoint has no head).
    pub fn take(src: &mut TensorSource, config: &TextConfig, tied: bool) -> Self {
        let c = config;
        let (embed, layers, norm) = src.scoped("model.language_model", |s| {
            let embed = s.scoped("embed_tokens", |e| {
                e.take("weight", &[c.vocab_size, c.hidden_size])
            });
            let layers = (0..c.num_hidden_layers)
                .map(|i| s.scoped(format!("layers.{i}"), |l| DecoderLayer::take(l, c)))
                .collect();
            let norm = RmsNorm::take(s, "norm", c.hidden_size, c.rms_norm_eps);
            (embed, layers, norm)
        });
        let lm_head = if tied && !src.contains("lm_head.weight") {
            embed.shallow_clone()
        } else {
            src.scoped("lm_head", |s| {
                s.take("weight", &[c.vocab_size, c.hidden_size])
            })
        };
        let half = c.head_dim / 2;
        let inv: Vec<f32> = (0..half)
            .map(|i| 1.0 / c.theta().powf((2 * i) as f64 / c.head_dim as f64) as f32)
            .collect();
        let section = c.mrope_section();
        let axis: Vec<i64> = (0..half)
            .map(|i| {
                if i % 3 == 1 && i < 3 * section[1] {
                    1
                } else if i % 3 == 2 && i < 3 * section[2] {
                    2
                } else {
                    0
                }
            })
            .collect();
        let dev = src.device();
        TextModel {
            config: c.clone(),
            embed,
            layers,
            norm,
            lm_head,
            inv_freq: Tensor::from_slice(&inv).to_device(dev),
            axis: Tensor::from_slice(&axis).to_device(dev),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &TextConfig {
        &self.config
    }

    /// Token embeddings `[..., D]` of int64 ids.
    pub fn embed(&self, ids: &Tensor) -> Tensor {
        self.embed.index_select(0, &ids.flatten(0, -1)).view(
            ids.size()
                .into_iter()
                .chain([self.config.hidden_size])
                .collect::<Vec<_>>()
                .as_slice(),
        )
    }

    /// A zeroed cache of `slots × capacity` positions.
    pub fn new_cache(&self, slots: i64, capacity: i64) -> KvCache {
        let c = &self.config;
        let shape = [slots, c.num_key_value_heads, capacity, c.head_dim];
        let opts = (self.embed.kind(), self.embed.device());
        KvCache {
            k: (0..c.num_hidden_layers)
                .map(|_| Tensor::zeros(shape, opts))
                .collect(),
            v: (0..c.num_hidden_layers)
                .map(|_| Tensor::zeros(shape, opts))
                .collect(),
            capacity,
        }
    }

    /// `cos`, `sin` `[B, L, head_dim]` of M-RoPE positions `[3, B, L]`.
    fn rotary(&self, positions: &Tensor, kind: Kind) -> (Tensor, Tensor) {
        // [3, B, L, half]: every frequency at every axis's position…
        let freqs = positions.to_kind(Kind::Float).unsqueeze(-1) * &self.inv_freq;
        // …then each frequency keeps the axis it reads (interleaved T/H/W).
        let sizes = freqs.size();
        let pick = self
            .axis
            .view([1, 1, 1, -1])
            .expand([1, sizes[1], sizes[2], sizes[3]], false);
        let f = freqs.gather(0, &pick, false).squeeze_dim(0);
        let full = Tensor::cat(&[&f, &f], -1);
        (full.cos().to_kind(kind), full.sin().to_kind(kind))
    }

    /// One layer's attention and MLP over `x` `[B, L, D]`. `keys` gets the
    /// layer's new keys and values `[B, kv, L, hd]`, writes them into the
    /// cache, and returns the keys and values to attend over (the new ones
    /// in a prefill, the rows' cached ones in a decode); `mask` says which
    /// keys each query may see, `[B, 1, L, keys]`.
    fn layer(
        &self,
        layer: &DecoderLayer,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        keys: impl FnOnce(&Tensor, &Tensor) -> (Tensor, Tensor),
        mask: &Tensor,
    ) -> Tensor {
        let c = &self.config;
        let (b, l, _) = x.size3().unwrap_or((0, 0, 0));
        let hd = c.head_dim;
        let h = layer.input_norm.forward(x);
        let q = layer
            .q_norm
            .forward(&layer.q.forward(&h).view([b, l, -1, hd]))
            .transpose(1, 2);
        let k = layer
            .k_norm
            .forward(&layer.k.forward(&h).view([b, l, -1, hd]))
            .transpose(1, 2);
        let v = layer.v.forward(&h).view([b, l, -1, hd]).transpose(1, 2);
        let (cu, su) = (cos.unsqueeze(1), sin.unsqueeze(1));
        let q = &q * &cu + rotate_half(&q) * &su;
        let k = &k * &cu + rotate_half(&k) * &su;
        let (k_all, v_all) = keys(&k, &v);
        let groups = c.num_attention_heads / c.num_key_value_heads;
        let repeat = |t: &Tensor| -> Tensor {
            let (bb, kvh, lk, d) = t.size4().unwrap_or((0, 0, 0, 0));
            t.unsqueeze(2)
                .expand([bb, kvh, groups, lk, d], false)
                .reshape([bb, kvh * groups, lk, d])
        };
        let a = Tensor::scaled_dot_product_attention(
            &q,
            &repeat(&k_all),
            &repeat(&v_all),
            Some(mask),
            0.0,
            false,
            None,
            false,
        )
        .transpose(1, 2)
        .reshape([b, l, -1]);
        let x = x + layer.o.forward(&a);
        let h = layer.post_norm.forward(&x);
        let m = layer
            .down
            .forward(&(layer.gate.forward(&h).silu() * layer.up.forward(&h)));
        x + m
    }

    /// Prefills `rows` into their cache slots and returns the final hidden
    /// states `[rows, L_max, D]` (right-padded; each row's own length is its
    /// embeddings' length).
    pub fn prefill(&self, cache: &mut KvCache, rows: &[PrefillRow<'_>]) -> Tensor {
        let dev = self.embed.device();
        let kind = self.embed.kind();
        let lens: Vec<i64> = rows.iter().map(|r| r.embeds.size()[0]).collect();
        let lmax = lens.iter().copied().max().unwrap_or(0);
        let b = rows.len() as i64;
        let d = self.config.hidden_size;
        let pad = |t: &Tensor, len: i64, dim: i64| -> Tensor {
            if len == lmax {
                t.shallow_clone()
            } else {
                let mut shape = t.size();
                shape[dim as usize] = lmax - len;
                Tensor::cat(
                    &[t, &Tensor::zeros(shape.as_slice(), (t.kind(), t.device()))],
                    dim,
                )
            }
        };
        let mut x = Tensor::stack(
            &rows
                .iter()
                .zip(&lens)
                .map(|(r, &l)| pad(&r.embeds.to_kind(kind), l, 0))
                .collect::<Vec<_>>(),
            0,
        );
        let positions = Tensor::stack(
            &rows
                .iter()
                .zip(&lens)
                .map(|(r, &l)| pad(r.positions, l, 1))
                .collect::<Vec<_>>(),
            1,
        );
        let (cos, sin) = self.rotary(&positions, kind);
        // Causal, and no key past the row's own length.
        let valid = key_mask(&lens, lmax, dev);
        let causal = Tensor::ones([lmax, lmax], (Kind::Bool, dev)).tril(0);
        let mask = causal
            .unsqueeze(0)
            .logical_and(&valid.unsqueeze(1))
            .unsqueeze(1);
        // Deepstack: the visual positions of every row, in row-major order.
        let visual = if rows.iter().any(|r| r.visual.is_some()) {
            Some(Tensor::stack(
                &rows
                    .iter()
                    .zip(&lens)
                    .map(|(r, &l)| match r.visual {
                        Some(v) => pad(v, l, 0),
                        None => Tensor::zeros([lmax], (Kind::Bool, dev)),
                    })
                    .collect::<Vec<_>>(),
                0,
            ))
        } else {
            None
        };
        let levels = rows.iter().map(|r| r.deepstack.len()).max().unwrap_or(0);
        for (i, layer) in self.layers.iter().enumerate() {
            let (kc, vc) = (&cache.k[i], &cache.v[i]);
            x = self.layer(
                layer,
                &x,
                &cos,
                &sin,
                |k, v| {
                    for (r, (row, &l)) in rows.iter().zip(&lens).enumerate() {
                        let r = r as i64;
                        kc.get(row.slot)
                            .narrow(1, 0, l)
                            .copy_(&k.get(r).narrow(1, 0, l));
                        vc.get(row.slot)
                            .narrow(1, 0, l)
                            .copy_(&v.get(r).narrow(1, 0, l));
                    }
                    (k.shallow_clone(), v.shallow_clone())
                },
                &mask,
            );
            if let (Some(vis), true) = (&visual, i < levels) {
                let add: Vec<&Tensor> = rows.iter().filter_map(|r| r.deepstack.get(i)).collect();
                if !add.is_empty() {
                    let add = Tensor::cat(&add, 0).to_kind(kind);
                    let m = vis.unsqueeze(-1).expand([b, lmax, d], false);
                    x = &x + Tensor::zeros_like(&x).masked_scatter(&m, &add);
                }
            }
        }
        self.norm.forward(&x)
    }

    /// Logits `[..., vocab]` of final hidden states.
    pub fn logits(&self, hidden: &Tensor) -> Tensor {
        hidden.linear::<&Tensor>(&self.lm_head, None)
    }

    /// One decode step: each row's token goes to position `cached` of its
    /// slot; returns the final hidden states `[rows, D]`.
    pub fn decode(&self, cache: &mut KvCache, rows: &[DecodeRow]) -> Tensor {
        let dev = self.embed.device();
        let kind = self.embed.kind();
        let ids =
            Tensor::from_slice(&rows.iter().map(|r| r.token).collect::<Vec<_>>()).to_device(dev);
        let mut x = self.embed(&ids).unsqueeze(1);
        let pos: Vec<i64> = rows.iter().map(|r| r.position).collect();
        let positions = Tensor::from_slice(&pos)
            .to_device(dev)
            .view([1, -1, 1])
            .expand([3, rows.len() as i64, 1], false);
        let (cos, sin) = self.rotary(&positions, kind);

        let slots =
            Tensor::from_slice(&rows.iter().map(|r| r.slot).collect::<Vec<_>>()).to_device(dev);
        let seen: Vec<i64> = rows.iter().map(|r| r.cached + 1).collect();
        let keys = seen.iter().copied().max().unwrap_or(1);
        let mask = key_mask(&seen, keys, dev).view([rows.len() as i64, 1, 1, keys]);
        for (i, layer) in self.layers.iter().enumerate() {
            let (kc, vc) = (&cache.k[i], &cache.v[i]);
            x = self.layer(
                layer,
                &x,
                &cos,
                &sin,
                |k, v| {
                    for (r, row) in rows.iter().enumerate() {
                        let r = r as i64;
                        kc.get(row.slot).narrow(1, row.cached, 1).copy_(&k.get(r));
                        vc.get(row.slot).narrow(1, row.cached, 1).copy_(&v.get(r));
                    }
                    (
                        kc.index_select(0, &slots).narrow(2, 0, keys),
                        vc.index_select(0, &slots).narrow(2, 0, keys),
                    )
                },
                &mask,
            );
        }
        self.norm.forward(&x).squeeze_dim(1)
    }

    /// The device of the weights.
    pub fn device(&self) -> Device {
        self.embed.device()
    }

    /// The dtype of the weights.
    pub fn kind(&self) -> Kind {
        self.embed.kind()
    }
}
