//! Qwen3-VL's vision tower (`model.visual.*`): the Conv3d patch embedding
//! (as a linear layer over flattened `[C, T, P, P]` patches), the learned
//! square position table resampled bilinearly (corners aligned) to each
//! image's grid, 2-D axial rotary embeddings, pre-norm ViT blocks
//! (LayerNorm ε 1e-6, tanh-GELU MLP) attending within each frame, the
//! 2×2 patch merger, and the deepstack mergers whose outputs the language
//! model adds to its visual positions after its first layers.
//!
//! Patches arrive in the processor's merge-block order (the `m×m` patches of
//! one merged token are consecutive), so the position table, the rotary
//! positions and the mergers all work in that order.

use tch::{Kind, Tensor};

use super::config::VisionConfig;
use crate::named_layers::Linear;
use crate::tensor_source::TensorSource;

const LN_EPS: f64 = 1e-6;

/// A LayerNorm with weight and bias.
#[derive(Debug)]
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    dim: i64,
}

impl LayerNorm {
    fn take(src: &mut TensorSource, name: &str, dim: i64) -> Self {
        src.scoped(name, |s| LayerNorm {
            weight: s.take("weight", &[dim]),
            bias: s.take("bias", &[dim]),
            dim,
        })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.layer_norm(
            [self.dim],
            Some(&self.weight),
            Some(&self.bias),
            LN_EPS,
            false,
        )
    }
}

/// `[..., d]` → `[-x2, x1]` of its two halves.
pub(crate) fn rotate_half(x: &Tensor) -> Tensor {
    let d = x.size().last().copied().unwrap_or(0);
    let x1 = x.narrow(-1, 0, d / 2);
    let x2 = x.narrow(-1, d / 2, d - d / 2);
    Tensor::cat(&[&(-x2), &x1], -1)
}

/// One ViT block: `x + attn(norm1 x)`, then `x + mlp(norm2 x)`.
#[derive(Debug)]
struct VisionBlock {
    norm1: LayerNorm,
    norm2: LayerNorm,
    qkv: Linear,
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
    heads: i64,
}

impl VisionBlock {
    fn take(src: &mut TensorSource, c: &VisionConfig) -> Self {
        let d = c.hidden_size;
        VisionBlock {
            norm1: LayerNorm::take(src, "norm1", d),
            norm2: LayerNorm::take(src, "norm2", d),
            qkv: src.scoped("attn", |s| Linear::take(s, "qkv", d, 3 * d)),
            proj: src.scoped("attn", |s| Linear::take(s, "proj", d, d)),
            fc1: src.scoped("mlp", |s| {
                Linear::take(s, "linear_fc1", d, c.intermediate_size)
            }),
            fc2: src.scoped("mlp", |s| {
                Linear::take(s, "linear_fc2", c.intermediate_size, d)
            }),
            heads: c.num_heads,
        }
    }

    /// `x`: `[F, L, D]`, one frame per row; `cos`/`sin`: `[L, head_dim]`.
    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor) -> Tensor {
        let (f, l, d) = x.size3().unwrap_or((0, 0, 0));
        let hd = d / self.heads;
        let qkv = self
            .qkv
            .forward(&self.norm1.forward(x))
            .view([f, l, 3, self.heads, hd]);
        let rope = |t: Tensor| -> Tensor {
            let kind = t.kind();
            let t = t.to_kind(Kind::Float);
            let (c, s) = (cos.unsqueeze(1), sin.unsqueeze(1));
            (&t * c + rotate_half(&t) * s).to_kind(kind)
        };
        let q = rope(qkv.select(2, 0)).transpose(1, 2);
        let k = rope(qkv.select(2, 1)).transpose(1, 2);
        let v = qkv.select(2, 2).transpose(1, 2);
        let a = Tensor::scaled_dot_product_attention(
            &q,
            &k,
            &v,
            None::<&Tensor>,
            0.0,
            false,
            None,
            false,
        )
        .transpose(1, 2)
        .reshape([f, l, d]);
        let x = x + self.proj.forward(&a);
        let h = self
            .fc2
            .forward(&self.fc1.forward(&self.norm2.forward(&x)).gelu("tanh"));
        x + h
    }
}

/// The 2×2 merger: LayerNorm (before the shuffle for the main merger, after
/// it for the deepstack ones), then `fc2(GELU(fc1 ·))` on the concatenated
/// `m²` patches.
#[derive(Debug)]
struct Merger {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    post_shuffle: bool,
    width: i64,
}

impl Merger {
    fn take(src: &mut TensorSource, c: &VisionConfig, post_shuffle: bool) -> Self {
        let width = c.hidden_size * c.spatial_merge_size * c.spatial_merge_size;
        Merger {
            norm: LayerNorm::take(
                src,
                "norm",
                if post_shuffle { width } else { c.hidden_size },
            ),
            fc1: Linear::take(src, "linear_fc1", width, width),
            fc2: Linear::take(src, "linear_fc2", width, c.out_hidden_size),
            post_shuffle,
            width,
        }
    }

    /// `[N, D]` patches → `[N / m², out]` tokens.
    fn forward(&self, x: &Tensor) -> Tensor {
        let x = if self.post_shuffle {
            self.norm.forward(&x.reshape([-1, self.width]))
        } else {
            self.norm.forward(x).reshape([-1, self.width])
        };
        self.fc2.forward(&self.fc1.forward(&x).gelu("none"))
    }
}

/// The tower's output for a list of images, in order.
#[derive(Debug)]
pub struct VisionOutput {
    /// The merged tokens, `[tokens, out_hidden]`: they replace `<|image_pad|>`.
    pub embeds: Tensor,
    /// One `[tokens, out_hidden]` per deepstack level, added after
    /// language-model layers `0, 1, …`.
    pub deepstack: Vec<Tensor>,
}

/// `model.visual`.
#[derive(Debug)]
pub struct VisionTower {
    config: VisionConfig,
    patch_embed: Linear,
    pos_embed: Tensor,
    blocks: Vec<VisionBlock>,
    merger: Merger,
    deepstack: Vec<Merger>,
    inv_freq: Tensor,
}

/// Per-axis taps and weights of a corner-aligned bilinear resampling of a
/// `side`-long table to `size` positions, at position `index` (float32
/// arithmetic, as `F.interpolate(align_corners=True)` does).
fn taps(index: i64, size: i64, side: i64) -> [(i64, f32); 2] {
    let src = index as f32 * (side - 1) as f32 / (size - 1).max(1) as f32;
    let floor = src.floor();
    let frac = src - floor;
    let f = floor as i64;
    [
        (f.clamp(0, side - 1), (1.0 - frac).max(0.0)),
        (
            (f + 1).clamp(0, side - 1),
            (1.0 - (1.0 - frac).abs()).max(0.0),
        ),
    ]
}

/// Row and column of every patch of an `h × w` grid, in merge-block order.
fn block_order(h: i64, w: i64, m: i64) -> Vec<(i64, i64)> {
    let mut out = Vec::with_capacity((h * w) as usize);
    for br in 0..h / m {
        for bc in 0..w / m {
            for r in 0..m {
                for c in 0..m {
                    out.push((br * m + r, bc * m + c));
                }
            }
        }
    }
    out
}

impl VisionTower {
    /// Takes every tensor under the current prefix (`model.visual`).
    pub fn take(src: &mut TensorSource, config: &VisionConfig) -> Self {
        let c = config;
        let (e, p, t, ch) = (
            c.hidden_size,
            c.patch_size,
            c.temporal_patch_size,
            c.in_channels,
        );
        let patch_embed = src.scoped("patch_embed.proj", |s| {
            let w = s.take("weight", &[e, ch, t, p, p]);
            let b = s.take("bias", &[e]);
            Linear::from_parts(w.reshape([e, ch * t * p * p]), Some(b))
        });
        let pos_embed = src.scoped("pos_embed", |s| {
            s.take("weight", &[c.num_position_embeddings, e])
        });
        let blocks = (0..c.depth)
            .map(|i| src.scoped(format!("blocks.{i}"), |s| VisionBlock::take(s, c)))
            .collect();
        let merger = src.scoped("merger", |s| Merger::take(s, c, false));
        let deepstack = (0..c.deepstack_visual_indexes.len())
            .map(|j| {
                src.scoped(format!("deepstack_merger_list.{j}"), |s| {
                    Merger::take(s, c, true)
                })
            })
            .collect();
        let quarter = c.head_dim() / 4;
        let inv_freq = Tensor::from_slice(
            &(0..quarter)
                .map(|i| 1.0 / c.theta().powf((2 * i) as f64 / (2 * quarter) as f64) as f32)
                .collect::<Vec<f32>>(),
        )
        .to_device(src.device());
        VisionTower {
            config: c.clone(),
            patch_embed,
            pos_embed,
            blocks,
            merger,
            deepstack,
            inv_freq,
        }
    }

    /// The learned positions of an `h × w` grid's patches in `order`
    /// (its [`block_order`]), `[h·w, D]`.
    fn positions(&self, order: &[(i64, i64)], h: i64, w: i64) -> Tensor {
        let side = self.config.grid_side();
        let mut idx = Vec::with_capacity(order.len() * 4);
        let mut wts = Vec::with_capacity(order.len() * 4);
        for &(r, c) in order {
            for (hr, hw) in taps(r, h, side) {
                for (wc, ww) in taps(c, w, side) {
                    idx.push(hr * side + wc);
                    wts.push(hw * ww);
                }
            }
        }
        let dev = self.pos_embed.device();
        let n = order.len() as i64;
        let idx = Tensor::from_slice(&idx).to_device(dev);
        let wts = Tensor::from_slice(&wts).to_device(dev).view([n, 4, 1]);
        (self
            .pos_embed
            .index_select(0, &idx)
            .view([n, 4, -1])
            .to_kind(Kind::Float)
            * wts)
            .sum_dim_intlist(1, false, Kind::Float)
    }

    /// Rotary `cos`, `sin` of the patches at `order`, `[h·w, head_dim]`.
    fn rotary(&self, order: &[(i64, i64)]) -> (Tensor, Tensor) {
        let dev = self.inv_freq.device();
        let rows = Tensor::from_slice(&order.iter().map(|p| p.0 as f32).collect::<Vec<_>>())
            .to_device(dev);
        let cols = Tensor::from_slice(&order.iter().map(|p| p.1 as f32).collect::<Vec<_>>())
            .to_device(dev);
        let fr = rows.unsqueeze(1) * self.inv_freq.unsqueeze(0);
        let fc = cols.unsqueeze(1) * self.inv_freq.unsqueeze(0);
        let half = Tensor::cat(&[fr, fc], 1);
        let full = Tensor::cat(&[&half, &half], 1);
        (full.cos(), full.sin())
    }

    /// Runs the tower over `pixels` (`[patches, C·T·P·P]`, the images'
    /// patches one after another) with each image's `(t, h, w)` grid in
    /// patches. Images of the same grid run as one batch.
    pub fn forward(&self, pixels: &Tensor, grids: &[[i64; 3]]) -> VisionOutput {
        let c = &self.config;
        let merge2 = c.spatial_merge_size * c.spatial_merge_size;
        let kind = self.pos_embed.kind();
        let mut starts = Vec::with_capacity(grids.len());
        let mut at = 0;
        for g in grids {
            starts.push(at);
            at += g[0] * g[1] * g[2];
        }
        let levels = self.deepstack.len();
        let mut embeds: Vec<Option<Tensor>> = (0..grids.len()).map(|_| None).collect();
        let mut stacks: Vec<Vec<Option<Tensor>>> = (0..levels)
            .map(|_| (0..grids.len()).map(|_| None).collect())
            .collect();
        let mut done = vec![false; grids.len()];
        for i in 0..grids.len() {
            if done[i] {
                continue;
            }
            let g = grids[i];
            let same: Vec<usize> = (i..grids.len()).filter(|&j| grids[j] == g).collect();
            let frames = g[0];
            let l = g[1] * g[2];
            let parts: Vec<Tensor> = same
                .iter()
                .map(|&j| pixels.narrow(0, starts[j], frames * l))
                .collect();
            let x = Tensor::cat(&parts, 0)
                .to_kind(kind)
                .view([same.len() as i64 * frames, l, -1]);
            let order = block_order(g[1], g[2], c.spatial_merge_size);
            let pos = self.positions(&order, g[1], g[2]).to_kind(kind);
            let (cos, sin) = self.rotary(&order);
            let mut h = self.patch_embed.forward(&x) + pos.unsqueeze(0);
            let mut deep: Vec<Tensor> = Vec::with_capacity(levels);
            for (b, block) in self.blocks.iter().enumerate() {
                h = block.forward(&h, &cos, &sin);
                if let Some(k) = c
                    .deepstack_visual_indexes
                    .iter()
                    .position(|&d| d == b as i64)
                {
                    deep.push(self.deepstack[k].forward(&h.reshape([-1, c.hidden_size])));
                }
            }
            let merged = self.merger.forward(&h.reshape([-1, c.hidden_size]));
            let per = frames * l / merge2;
            for (n, &j) in same.iter().enumerate() {
                embeds[j] = Some(merged.narrow(0, n as i64 * per, per));
                for (k, d) in deep.iter().enumerate() {
                    stacks[k][j] = Some(d.narrow(0, n as i64 * per, per));
                }
                done[j] = true;
            }
        }
        let cat = |v: Vec<Option<Tensor>>| -> Tensor {
            let v: Vec<Tensor> = v.into_iter().flatten().collect();
            Tensor::cat(&v, 0)
        };
        VisionOutput {
            embeds: cat(embeds),
            deepstack: stacks.into_iter().map(cat).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_align_the_corners() {
        // 4 positions over a 48-entry table: 0, 15.67, 31.33, 47.
        assert_eq!(taps(0, 4, 48), [(0, 1.0), (1, 0.0)]);
        let t = taps(3, 4, 48);
        assert_eq!(t[0], (47, 1.0));
        let m = taps(1, 4, 48);
        assert_eq!((m[0].0, m[1].0), (15, 16));
        assert!((m[0].1 + m[1].1 - 1.0).abs() < 1e-6);
        // A one-position axis reads entry 0.
        assert_eq!(taps(0, 1, 48)[0], (0, 1.0));
    }

    #[test]
    fn block_order_keeps_each_merged_square_together() {
        let o = block_order(4, 4, 2);
        assert_eq!(&o[..4], &[(0, 0), (0, 1), (1, 0), (1, 1)]);
        assert_eq!(&o[4..8], &[(0, 2), (0, 3), (1, 2), (1, 3)]);
        assert_eq!(o[8], (2, 0));
    }
}
