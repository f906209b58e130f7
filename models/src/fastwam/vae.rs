//! The Wan2.2 VAE (`Wan2.2_VAE`, z = 48, stride 4×16×16): the encoder turns
//! the current camera frame into the latent the video expert prefills
//! (keys `encoder.*`, `conv1.*`); the decoder turns dreamed latents back
//! into frames to show (keys `decoder.*`, `conv2.*`).
//!
//! One image per call (`T = 1`, the first chunk of Wan's causal video
//! encoding), which is all a chunk needs: every causal 3×3×3 convolution
//! then sees two zero frames in front, the temporal downsamplers skip their
//! `time_conv` (as Wan does on a first chunk), and the average-pool
//! shortcut averages in the zero frame it pads. The pixels are patchified
//! 2×2 into 12 channels in Wan's `(c, w-sub, h-sub)` order first; the mean
//! of the posterior is returned, scaled by the checkpoint's per-channel
//! latent statistics: `(μ − mean) / std`.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::error::ConfigError;
use crate::tensor_source::TensorSource;

/// The VAE's configuration (`vae` in a Fast-WAM config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    /// Base width (160).
    pub dim: i64,
    /// Latent channels (48).
    pub z_dim: i64,
    /// Width multipliers of the four stages ([1, 2, 4, 4]).
    pub dim_mult: Vec<i64>,
    /// Residual blocks per stage (2).
    pub num_res_blocks: i64,
    /// Which of the first stages also halve time ([false, true, true]).
    pub temporal_downsample: Vec<bool>,
    /// Pixel patch before the encoder (2).
    pub patch_size: i64,
    /// Base width of the decoder (256); absent when the directory holds
    /// only the encoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoder_dim: Option<i64>,
    /// Per-channel latent mean (z_dim values, from the Wan2.2 release).
    pub latents_mean: Vec<f64>,
    /// Per-channel latent standard deviation (z_dim values).
    pub latents_std: Vec<f64>,
}

impl VaeConfig {
    /// The Wan2.2 VAE's shapes (`VideoVAE38_`: dim 160, z 48, stages
    /// [1, 2, 4, 4], pixel patch 2, decoder 256), with latent statistics 0
    /// and 1: for benchmarks with random weights. A model directory carries
    /// the release's statistics.
    pub fn wan22() -> Self {
        VaeConfig {
            dim: 160,
            z_dim: 48,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            temporal_downsample: vec![false, true, true],
            patch_size: 2,
            decoder_dim: Some(256),
            latents_mean: vec![0.0; 48],
            latents_std: vec![1.0; 48],
        }
    }

    /// Checks the fields; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let f = |n: &str| format!("vae.{n}");
        super::at_least_one(
            "vae",
            &[
                ("dim", self.dim),
                ("z_dim", self.z_dim),
                ("num_res_blocks", self.num_res_blocks),
                ("patch_size", self.patch_size),
            ],
        )?;
        if self.decoder_dim.is_some_and(|d| d < 1) {
            return Err(ConfigError::invalid(f("decoder_dim"), "must be at least 1"));
        }
        if self.dim_mult.is_empty() || self.dim_mult.iter().any(|&m| m < 1) {
            return Err(ConfigError::invalid(
                f("dim_mult"),
                "must list at least one positive multiplier",
            ));
        }
        if self.temporal_downsample.len() + 1 != self.dim_mult.len() {
            return Err(ConfigError::invalid(
                f("temporal_downsample"),
                format!(
                    "has {} entries; one per downsampling stage ({}) is needed",
                    self.temporal_downsample.len(),
                    self.dim_mult.len() - 1
                ),
            ));
        }
        for (name, v) in [
            ("latents_mean", &self.latents_mean),
            ("latents_std", &self.latents_std),
        ] {
            if v.len() as i64 != self.z_dim {
                return Err(ConfigError::invalid(
                    f(name),
                    format!("has {} values, z_dim is {}", v.len(), self.z_dim),
                ));
            }
        }
        if self.latents_std.iter().any(|&s| s.is_nan() || s <= 0.0) {
            return Err(ConfigError::invalid(
                f("latents_std"),
                "every value must be positive",
            ));
        }
        Ok(())
    }

    /// Elements the encoder holds at its peak for one `height × width`
    /// image: six tensors of its first stage (the patchified image at
    /// `dim` channels: a residual block's input, norms, convolution outputs
    /// and the causal padding's copy). For [`crate::memory_plan`].
    pub fn encode_activation_elements(&self, height: i64, width: i64) -> i64 {
        let p = self.patch_size.max(1);
        6 * (height / p) * (width / p) * self.dim
    }

    /// Elements the decoder holds at its peak while it decodes one latent
    /// frame (four video frames) of a `height × width` video: six tensors
    /// of its last stage at `decoder_dim` channels; 0 without a decoder.
    /// For [`crate::memory_plan`].
    pub fn decode_activation_elements(&self, height: i64, width: i64) -> i64 {
        let p = self.patch_size.max(1);
        self.decoder_dim
            .map_or(0, |d| 6 * 4 * (height / p) * (width / p) * d)
    }

    /// Total spatial stride: the patch times 2 per downsampling stage (16).
    pub fn spatial_stride(&self) -> i64 {
        self.patch_size * (1 << (self.dim_mult.len() - 1))
    }
}

/// Wan's `RMS_norm`: `normalize(x, dim = 1) · √C · γ` (in float32).
#[derive(Debug)]
struct RmsNorm {
    gamma: Tensor,
    scale: f64,
}

impl RmsNorm {
    fn take(src: &mut TensorSource, name: &str, dim: i64, shape: &[i64]) -> Self {
        RmsNorm {
            gamma: src.scoped(name, |s| s.take("gamma", shape)),
            scale: (dim as f64).sqrt(),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let xf = x.to_kind(Kind::Float);
        let norm = xf
            .square()
            .sum_dim_intlist(1, true, Kind::Float)
            .sqrt()
            .clamp_min(1e-12);
        (xf / norm).to_kind(x.kind()) * self.scale * &self.gamma
    }
}

/// A causal 3-D convolution: zero padding `2p` frames in front, none behind.
#[derive(Debug)]
struct CausalConv3d {
    weight: Tensor,
    bias: Tensor,
    pad_t: i64,
    pad_s: i64,
}

/// What each causal convolution of the decoder carries from one latent
/// frame to the next (Wan's `feat_cache`), in the order they run.
#[derive(Debug, Default)]
pub struct FrameCache {
    slots: Vec<Slot>,
    idx: usize,
}

#[derive(Debug, Default)]
enum Slot {
    /// Nothing seen yet.
    #[default]
    Empty,
    /// A temporal upsampler that has seen the first chunk (it skips its
    /// `time_conv` there).
    Rep,
    /// The last input frames, prepended to the next chunk's.
    Frames(Tensor),
}

impl FrameCache {
    fn next(&mut self) -> &mut Slot {
        if self.idx == self.slots.len() {
            self.slots.push(Slot::Empty);
        }
        self.idx += 1;
        &mut self.slots[self.idx - 1]
    }

    fn rewind(&mut self) {
        self.idx = 0;
    }
}

/// The last two frames of `x`, with the previous chunk's last frame in
/// front when `x` has only one.
fn carried(x: &Tensor, slot: &Slot) -> Tensor {
    let t = x.size()[2];
    let keep = x.narrow(2, (t - 2).max(0), t.min(2));
    match slot {
        Slot::Frames(prev) if keep.size()[2] < 2 => {
            let last = prev.size()[2] - 1;
            Tensor::cat(&[&prev.narrow(2, last, 1), &keep], 2)
        }
        Slot::Rep if keep.size()[2] < 2 => Tensor::cat(&[&keep.zeros_like(), &keep], 2),
        _ => keep,
    }
}

impl CausalConv3d {
    fn take(src: &mut TensorSource, name: &str, cin: i64, cout: i64, k: i64) -> Self {
        src.scoped(name, |s| CausalConv3d {
            weight: s.take("weight", &[cout, cin, k, k, k]),
            bias: s.take("bias", &[cout]),
            pad_t: k / 2,
            pad_s: k / 2,
        })
    }

    /// A `(3, 1, 1)` temporal convolution, `cin → cout`.
    fn take_temporal(src: &mut TensorSource, name: &str, cin: i64, cout: i64) -> Self {
        src.scoped(name, |s| CausalConv3d {
            weight: s.take("weight", &[cout, cin, 3, 1, 1]),
            bias: s.take("bias", &[cout]),
            pad_t: 1,
            pad_s: 0,
        })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.forward_after(x, None)
    }

    /// `prev` frames stand in for as many of the zero frames in front.
    fn forward_after(&self, x: &Tensor, prev: Option<&Tensor>) -> Tensor {
        let (p, mut front) = (self.pad_s, 2 * self.pad_t);
        let x = match prev {
            Some(c) if front > 0 => {
                front -= c.size()[2];
                Tensor::cat(&[c, x], 2)
            }
            _ => x.shallow_clone(),
        };
        x.constant_pad_nd([p, p, p, p, front, 0]).conv3d(
            &self.weight,
            Some(&self.bias),
            [1, 1, 1],
            [0, 0, 0],
            [1, 1, 1],
            1,
        )
    }

    /// One chunk of a causal sequence: the cached frames of the previous
    /// chunk in front, this chunk's last frames kept for the next.
    fn forward_cached(&self, x: &Tensor, cache: &mut FrameCache) -> Tensor {
        let slot = cache.next();
        let keep = carried(x, slot);
        let out = match slot {
            Slot::Frames(prev) => self.forward_after(x, Some(prev)),
            _ => self.forward_after(x, None),
        };
        *slot = Slot::Frames(keep);
        out
    }
}

#[derive(Debug)]
struct ResidualBlock {
    norm1: RmsNorm,
    conv1: CausalConv3d,
    norm2: RmsNorm,
    conv2: CausalConv3d,
    shortcut: Option<CausalConv3d>,
}

impl ResidualBlock {
    fn take(src: &mut TensorSource, cin: i64, cout: i64) -> Self {
        let res = |s: &mut TensorSource| {
            (
                RmsNorm::take(s, "0", cin, &[cin, 1, 1, 1]),
                CausalConv3d::take(s, "2", cin, cout, 3),
                RmsNorm::take(s, "3", cout, &[cout, 1, 1, 1]),
                CausalConv3d::take(s, "6", cout, cout, 3),
            )
        };
        let (norm1, conv1, norm2, conv2) = src.scoped("residual", res);
        ResidualBlock {
            norm1,
            conv1,
            norm2,
            conv2,
            shortcut: (cin != cout).then(|| CausalConv3d::take(src, "shortcut", cin, cout, 1)),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.conv1.forward(&self.norm1.forward(x).silu());
        let h = self.conv2.forward(&self.norm2.forward(&h).silu());
        self.add_shortcut(h, x)
    }

    fn forward_cached(&self, x: &Tensor, cache: &mut FrameCache) -> Tensor {
        let h = self
            .conv1
            .forward_cached(&self.norm1.forward(x).silu(), cache);
        let h = self
            .conv2
            .forward_cached(&self.norm2.forward(&h).silu(), cache);
        self.add_shortcut(h, x)
    }

    fn add_shortcut(&self, h: Tensor, x: &Tensor) -> Tensor {
        match &self.shortcut {
            Some(s) => h + s.forward(x),
            None => h + x,
        }
    }
}

/// Per-frame 2-D map over `[B, C, T, H, W]`.
fn per_frame(x: &Tensor, f: impl FnOnce(&Tensor) -> Tensor) -> Tensor {
    let s = x.size();
    let (b, c, t, h, w) = (s[0], s[1], s[2], s[3], s[4]);
    let y = f(&x.permute([0, 2, 1, 3, 4]).reshape([b * t, c, h, w]));
    let ys = y.size();
    y.view([b, t, ys[1], ys[2], ys[3]]).permute([0, 2, 1, 3, 4])
}

/// The 3×3 convolution of a resampler (`resample.1`), `dim → dim`.
fn resample_conv(src: &mut TensorSource, dim: i64) -> (Tensor, Tensor) {
    src.scoped("resample", |s| {
        s.scoped(1, |s| {
            (s.take("weight", &[dim, dim, 3, 3]), s.take("bias", &[dim]))
        })
    })
}

/// `ZeroPad2d((0, 1, 0, 1))` + a stride-2 3×3 convolution per frame; the
/// temporal `time_conv` of a 3-D downsampler is loaded but, on a first
/// chunk, not run.
#[derive(Debug)]
struct Downsample {
    weight: Tensor,
    bias: Tensor,
    _time_conv: Option<(Tensor, Tensor)>,
}

impl Downsample {
    fn take(src: &mut TensorSource, dim: i64, temporal: bool) -> Self {
        let (weight, bias) = resample_conv(src, dim);
        Downsample {
            weight,
            bias,
            _time_conv: temporal.then(|| {
                src.scoped("time_conv", |s| {
                    (
                        s.take("weight", &[dim, dim, 3, 1, 1]),
                        s.take("bias", &[dim]),
                    )
                })
            }),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        per_frame(x, |f| {
            f.constant_pad_nd([0, 1, 0, 1]).conv2d(
                &self.weight,
                Some(&self.bias),
                [2, 2],
                [0, 0],
                [1, 1],
                1,
            )
        })
    }
}

/// The parameter-free shortcut of a stage: zero frames padded in front to
/// a multiple of `ft`, then the `ft·fs·fs` neighbours folded into channels
/// and averaged in groups down to `cout` channels.
fn avg_down(x: &Tensor, cout: i64, ft: i64, fs: i64) -> Tensor {
    let t = x.size()[2];
    let pad = (ft - t % ft) % ft;
    let x = x.constant_pad_nd([0, 0, 0, 0, pad, 0]);
    let s = x.size();
    let (b, c, t, h, w) = (s[0], s[1], s[2], s[3], s[4]);
    let f = ft * fs * fs;
    let (t2, h2, w2) = (t / ft, h / fs, w / fs);
    x.view(&[b, c, t2, ft, h2, fs, w2, fs][..])
        .permute(&[0, 1, 3, 5, 7, 2, 4, 6][..])
        .contiguous()
        .view([b, cout, c * f / cout, t2, h2, w2])
        .mean_dim(2, false, x.kind())
}

#[derive(Debug)]
struct Stage {
    blocks: Vec<ResidualBlock>,
    down: Option<Downsample>,
    cout: i64,
    shortcut_t: i64,
    shortcut_s: i64,
}

impl Stage {
    fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for b in &self.blocks {
            h = b.forward(&h);
        }
        if let Some(d) = &self.down {
            h = d.forward(&h);
        }
        h + avg_down(x, self.cout, self.shortcut_t, self.shortcut_s)
    }
}

/// The single-head attention of the middle, per frame.
#[derive(Debug)]
struct Attention {
    norm: RmsNorm,
    qkv_w: Tensor,
    qkv_b: Tensor,
    proj_w: Tensor,
    proj_b: Tensor,
}

impl Attention {
    fn take(src: &mut TensorSource, dim: i64) -> Self {
        Attention {
            norm: RmsNorm::take(src, "norm", dim, &[dim, 1, 1]),
            qkv_w: src.scoped("to_qkv", |s| s.take("weight", &[3 * dim, dim, 1, 1])),
            qkv_b: src.scoped("to_qkv", |s| s.take("bias", &[3 * dim])),
            proj_w: src.scoped("proj", |s| s.take("weight", &[dim, dim, 1, 1])),
            proj_b: src.scoped("proj", |s| s.take("bias", &[dim])),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let y = per_frame(x, |f| {
            let s = f.size();
            let (n, c, h, w) = (s[0], s[1], s[2], s[3]);
            let qkv = self
                .norm
                .forward(f)
                .conv2d(&self.qkv_w, Some(&self.qkv_b), [1, 1], [0, 0], [1, 1], 1)
                .view([n, 1, 3 * c, h * w])
                .permute([0, 1, 3, 2]);
            let parts = qkv.chunk(3, -1);
            let a = Tensor::scaled_dot_product_attention(
                &parts[0],
                &parts[1],
                &parts[2],
                None::<&Tensor>,
                0.0,
                false,
                None,
                false,
            );
            a.squeeze_dim(1)
                .permute([0, 2, 1])
                .reshape([n, c, h, w])
                .conv2d(&self.proj_w, Some(&self.proj_b), [1, 1], [0, 0], [1, 1], 1)
        });
        y + x
    }
}

/// The Wan2.2 VAE encoder.
#[derive(Debug)]
pub struct WanVaeEncoder {
    config: VaeConfig,
    conv_in: CausalConv3d,
    stages: Vec<Stage>,
    middle: (ResidualBlock, Attention, ResidualBlock),
    head_norm: RmsNorm,
    head_conv: CausalConv3d,
    quant_w: Tensor,
    quant_b: Tensor,
    mean: Tensor,
    inv_std: Tensor,
}

impl WanVaeEncoder {
    /// Takes `encoder.*` and `conv1.*` under the source's current prefix.
    pub fn take(src: &mut TensorSource, config: &VaeConfig) -> Self {
        let c = config;
        let dims: Vec<i64> = std::iter::once(c.dim)
            .chain(c.dim_mult.iter().map(|m| m * c.dim))
            .collect();
        let cin = 3 * c.patch_size * c.patch_size;
        let last = c.dim_mult.len() - 1;
        let (conv_in, stages, middle, head_norm, head_conv) = src.scoped("encoder", |s| {
            let conv_in = CausalConv3d::take(s, "conv1", cin, dims[0], 3);
            let stages = (0..c.dim_mult.len())
                .map(|i| {
                    let (a, b) = (dims[i], dims[i + 1]);
                    let down = i != last;
                    let temporal = down && c.temporal_downsample[i];
                    s.scoped("downsamples", |s| {
                        s.scoped(i, |s| {
                            s.scoped("downsamples", |s| Stage {
                                blocks: (0..c.num_res_blocks)
                                    .map(|j| {
                                        s.scoped(j, |s| {
                                            ResidualBlock::take(s, if j == 0 { a } else { b }, b)
                                        })
                                    })
                                    .collect(),
                                down: down.then(|| {
                                    s.scoped(c.num_res_blocks, |s| Downsample::take(s, b, temporal))
                                }),
                                cout: b,
                                shortcut_t: if temporal { 2 } else { 1 },
                                shortcut_s: if down { 2 } else { 1 },
                            })
                        })
                    })
                })
                .collect();
            let top = dims[dims.len() - 1];
            let middle = s.scoped("middle", |s| {
                (
                    s.scoped(0, |s| ResidualBlock::take(s, top, top)),
                    s.scoped(1, |s| Attention::take(s, top)),
                    s.scoped(2, |s| ResidualBlock::take(s, top, top)),
                )
            });
            let head_norm = s.scoped("head", |s| RmsNorm::take(s, "0", top, &[top, 1, 1, 1]));
            let head_conv = s.scoped("head", |s| CausalConv3d::take(s, "2", top, 2 * c.z_dim, 3));
            (conv_in, stages, middle, head_norm, head_conv)
        });
        let z2 = 2 * c.z_dim;
        let (quant_w, quant_b) = src.scoped("conv1", |s| {
            (s.take("weight", &[z2, z2, 1, 1, 1]), s.take("bias", &[z2]))
        });
        let (kind, device) = (src.kind(), src.device());
        let stat = |v: &[f64]| {
            Tensor::from_slice(v)
                .to_kind(Kind::Float)
                .view([1, c.z_dim, 1, 1, 1])
                .to_device(device)
        };
        let inv: Vec<f64> = c.latents_std.iter().map(|s| 1.0 / s).collect();
        WanVaeEncoder {
            conv_in,
            stages,
            middle,
            head_norm,
            head_conv,
            quant_w,
            quant_b,
            mean: stat(&c.latents_mean).to_kind(kind),
            inv_std: stat(&inv).to_kind(kind),
            config: config.clone(),
        }
    }

    /// The config.
    pub fn config(&self) -> &VaeConfig {
        &self.config
    }

    /// `[B, 3, H, W]` → `[B, 3·p·p, 1, H/p, W/p]`, channel order (c, w-sub, h-sub).
    fn patchify(&self, x: &Tensor) -> Tensor {
        let p = self.config.patch_size;
        let s = x.size();
        let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
        x.view(&[b, c, h / p, p, w / p, p][..])
            .permute(&[0, 1, 5, 3, 2, 4][..])
            .reshape([b, c * p * p, 1, h / p, w / p])
    }

    /// The posterior mean before scaling, `[B, z, 1, H/16, W/16]`.
    pub fn posterior_mean(&self, pixels: &Tensor) -> Tensor {
        let mut x = self.conv_in.forward(&self.patchify(pixels));
        for s in &self.stages {
            x = s.forward(&x);
        }
        let (r0, attn, r1) = &self.middle;
        x = r1.forward(&attn.forward(&r0.forward(&x)));
        x = self.head_conv.forward(&self.head_norm.forward(&x).silu());
        let q = x.conv3d(
            &self.quant_w,
            Some(&self.quant_b),
            [1, 1, 1],
            [0, 0, 0],
            [1, 1, 1],
            1,
        );
        q.narrow(1, 0, self.config.z_dim)
    }

    /// Encodes images `[B, 3, H, W]` in [−1, 1] (H, W multiples of the
    /// spatial stride) to scaled latents `[B, z, 1, H/16, W/16]`.
    pub fn encode(&self, pixels: &Tensor) -> Tensor {
        (self.posterior_mean(pixels) - &self.mean) * &self.inv_std
    }
}

/// Nearest ×2 per frame, then a 3×3 convolution; a temporal upsampler
/// first doubles the frames with its `time_conv` (from the second chunk on).
#[derive(Debug)]
struct Upsample {
    weight: Tensor,
    bias: Tensor,
    time_conv: Option<CausalConv3d>,
}

impl Upsample {
    fn take(src: &mut TensorSource, dim: i64, temporal: bool) -> Self {
        let (weight, bias) = resample_conv(src, dim);
        Upsample {
            weight,
            bias,
            time_conv: temporal
                .then(|| CausalConv3d::take_temporal(src, "time_conv", dim, 2 * dim)),
        }
    }

    fn forward(&self, x: &Tensor, cache: &mut FrameCache) -> Tensor {
        let mut x = x.shallow_clone();
        if let Some(tc) = &self.time_conv {
            let slot = cache.next();
            match slot {
                Slot::Empty => *slot = Slot::Rep,
                _ => {
                    let keep = carried(&x, slot);
                    let y = match slot {
                        Slot::Frames(prev) => tc.forward_after(&x, Some(prev)),
                        _ => tc.forward_after(&x, None),
                    };
                    *slot = Slot::Frames(keep);
                    let s = y.size();
                    let (b, c, t, h, w) = (s[0], s[1] / 2, s[2], s[3], s[4]);
                    let y = y.view(&[b, 2, c, t, h, w][..]);
                    x = Tensor::stack(&[y.select(1, 0), y.select(1, 1)], 3).reshape([
                        b,
                        c,
                        2 * t,
                        h,
                        w,
                    ]);
                }
            }
        }
        per_frame(&x, |f| {
            let s = f.size();
            f.upsample_nearest2d([s[2] * 2, s[3] * 2], Some(2.0), Some(2.0))
                .conv2d(&self.weight, Some(&self.bias), [1, 1], [1, 1], [1, 1], 1)
        })
    }
}

/// The parameter-free shortcut of an up stage: channels repeated, then
/// unfolded into `ft` frames and `fs × fs` pixels; a first chunk drops the
/// frames before its last.
fn dup_up(x: &Tensor, cout: i64, ft: i64, fs: i64, first_chunk: bool) -> Tensor {
    let s = x.size();
    let (b, c, t, h, w) = (s[0], s[1], s[2], s[3], s[4]);
    let repeats = cout * ft * fs * fs / c;
    let y = x
        .repeat_interleave_self_int(repeats, Some(1), None)
        .view(&[b, cout, ft, fs, fs, t, h, w][..])
        .permute(&[0, 1, 5, 2, 6, 3, 7, 4][..])
        .reshape([b, cout, t * ft, h * fs, w * fs]);
    if first_chunk {
        y.narrow(2, ft - 1, t * ft - (ft - 1))
    } else {
        y
    }
}

#[derive(Debug)]
struct UpStage {
    blocks: Vec<ResidualBlock>,
    up: Option<Upsample>,
    cout: i64,
    temporal: bool,
}

impl UpStage {
    fn forward(&self, x: &Tensor, cache: &mut FrameCache, first_chunk: bool) -> Tensor {
        let mut h = x.shallow_clone();
        for b in &self.blocks {
            h = b.forward_cached(&h, cache);
        }
        match &self.up {
            Some(u) => {
                let h = u.forward(&h, cache);
                h + dup_up(
                    x,
                    self.cout,
                    if self.temporal { 2 } else { 1 },
                    2,
                    first_chunk,
                )
            }
            None => h,
        }
    }
}

/// The Wan2.2 VAE decoder: scaled latents back to pixels, one latent frame
/// at a time through Wan's causal cache (the first latent frame gives one
/// frame, every later one four). Keys `decoder.*` and `conv2.*`.
#[derive(Debug)]
pub struct WanVaeDecoder {
    config: VaeConfig,
    post_quant: CausalConv3d,
    conv_in: CausalConv3d,
    middle: (ResidualBlock, Attention, ResidualBlock),
    stages: Vec<UpStage>,
    head_norm: RmsNorm,
    head_conv: CausalConv3d,
    mean: Tensor,
    std: Tensor,
}

impl WanVaeDecoder {
    /// Takes `decoder.*` and `conv2.*`; the config's `decoder_dim` must be set.
    pub fn take(
        src: &mut TensorSource,
        config: &VaeConfig,
    ) -> Result<Self, crate::error::ConfigError> {
        let c = config;
        let base = c.decoder_dim.ok_or_else(|| {
            crate::error::ConfigError::invalid(
                "vae.decoder_dim",
                "missing: this VAE has no decoder",
            )
        })?;
        let mult: Vec<i64> = std::iter::once(c.dim_mult[c.dim_mult.len() - 1])
            .chain(c.dim_mult.iter().rev().copied())
            .collect();
        let dims: Vec<i64> = mult.iter().map(|m| m * base).collect();
        let temporal: Vec<bool> = c.temporal_downsample.iter().rev().copied().collect();
        let n = c.dim_mult.len();
        let post_quant = src.scoped("conv2", |s| CausalConv3d {
            weight: s.take("weight", &[c.z_dim, c.z_dim, 1, 1, 1]),
            bias: s.take("bias", &[c.z_dim]),
            pad_t: 0,
            pad_s: 0,
        });
        let (conv_in, middle, stages, head_norm, head_conv) = src.scoped("decoder", |s| {
            let conv_in = CausalConv3d::take(s, "conv1", c.z_dim, dims[0], 3);
            let top = dims[0];
            let middle = s.scoped("middle", |s| {
                (
                    s.scoped(0, |s| ResidualBlock::take(s, top, top)),
                    s.scoped(1, |s| Attention::take(s, top)),
                    s.scoped(2, |s| ResidualBlock::take(s, top, top)),
                )
            });
            let stages = (0..n)
                .map(|i| {
                    let (a, b) = (dims[i], dims[i + 1]);
                    let up = i != n - 1;
                    let temporal = up && temporal[i];
                    s.scoped("upsamples", |s| {
                        s.scoped(i, |s| {
                            s.scoped("upsamples", |s| UpStage {
                                blocks: (0..=c.num_res_blocks)
                                    .map(|j| {
                                        s.scoped(j, |s| {
                                            ResidualBlock::take(s, if j == 0 { a } else { b }, b)
                                        })
                                    })
                                    .collect(),
                                up: up.then(|| {
                                    s.scoped(c.num_res_blocks + 1, |s| {
                                        Upsample::take(s, b, temporal)
                                    })
                                }),
                                cout: b,
                                temporal,
                            })
                        })
                    })
                })
                .collect();
            let last = dims[n];
            let head_norm = s.scoped("head", |s| RmsNorm::take(s, "0", last, &[last, 1, 1, 1]));
            let head_conv = s.scoped("head", |s| {
                CausalConv3d::take(s, "2", last, 3 * c.patch_size * c.patch_size, 3)
            });
            (conv_in, middle, stages, head_norm, head_conv)
        });
        let (kind, device) = (src.kind(), src.device());
        let stat = |v: &[f64]| {
            Tensor::from_slice(v)
                .to_kind(Kind::Float)
                .view([1, c.z_dim, 1, 1, 1])
                .to_device(device)
                .to_kind(kind)
        };
        Ok(WanVaeDecoder {
            post_quant,
            conv_in,
            middle,
            stages,
            head_norm,
            head_conv,
            mean: stat(&c.latents_mean),
            std: stat(&c.latents_std),
            config: config.clone(),
        })
    }

    /// `[B, 3·p·p, T, h, w]` → `[B, 3, T, h·p, w·p]`.
    fn unpatchify(&self, x: &Tensor) -> Tensor {
        let p = self.config.patch_size;
        let s = x.size();
        let (b, t, h, w) = (s[0], s[2], s[3], s[4]);
        x.view(&[b, 3, p, p, t, h, w][..])
            .permute(&[0, 1, 4, 5, 3, 6, 2][..])
            .reshape([b, 3, t, h * p, w * p])
    }

    /// Scaled latents `[B, z, F, h, w]` → pixels `[B, 3, 1 + 4(F − 1), 16h, 16w]`
    /// in [−1, 1].
    pub fn decode(&self, latents: &Tensor) -> Tensor {
        let z = latents * &self.std + &self.mean;
        let x = self.post_quant.forward(&z);
        let frames = x.size()[2];
        let mut cache = FrameCache::default();
        let mut out = Vec::with_capacity(frames as usize);
        for i in 0..frames {
            cache.rewind();
            let mut h = self.conv_in.forward_cached(&x.narrow(2, i, 1), &mut cache);
            let (r0, attn, r1) = &self.middle;
            h = r0.forward_cached(&h, &mut cache);
            h = attn.forward(&h);
            h = r1.forward_cached(&h, &mut cache);
            for s in &self.stages {
                h = s.forward(&h, &mut cache, i == 0);
            }
            h = self
                .head_conv
                .forward_cached(&self.head_norm.forward(&h).silu(), &mut cache);
            out.push(h);
        }
        self.unpatchify(&Tensor::cat(&out, 2)).clamp(-1.0, 1.0)
    }
}
