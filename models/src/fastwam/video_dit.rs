//! The video expert: the Wan2.2-TI2V-5B DiT (`mot.mixtures.video.*`).
//!
//! Latents `[B, 48, F, H, W]` are patchified by a `(1, 2, 2)` Conv3d into
//! `F·H/2·W/2` tokens (row-major f, h, w) of width 3072. Time is per token:
//! the first latent frame is the clean condition (t = 0), the others carry
//! the step's timestep. Self-attention uses 3-D RoPE and, over several
//! frames, the first-frame-causal mask (first-frame tokens see only the first
//! frame). The head maps tokens back to latents (used when the video is
//! denoised, i.e. visual reasoning); the prefill that conditions the actions
//! stops before it.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::layers::{
    modulate, plain_layer_norm, ContextEmbedding, Heads, KeyValue, Linear, Rope, TimeEmbedding,
    WanBlock,
};
use crate::error::ConfigError;
use crate::tensor_source::TensorSource;

/// `video_dit` in a Fast-WAM `config.json`. The defaults are Wan2.2-TI2V-5B's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoDitConfig {
    /// Latent channels in (48: the Wan2.2 VAE).
    pub in_dim: i64,
    /// Latent channels out (48).
    pub out_dim: i64,
    /// Token width (3072).
    pub hidden_dim: i64,
    /// Feed-forward width (14336).
    pub ffn_dim: i64,
    /// Sinusoid width of the timestep embedding (256).
    pub freq_dim: i64,
    /// Attention heads (24); the action expert uses the same.
    pub num_heads: i64,
    /// Width of one head (128).
    pub attn_head_dim: i64,
    /// Blocks (30); the action expert has as many.
    pub num_layers: i64,
    /// Patch `(t, h, w)`: `(1, 2, 2)`.
    pub patch_size: [i64; 3],
    /// Norm epsilon (1e-6).
    pub eps: f64,
}

impl VideoDitConfig {
    /// Wan2.2-TI2V-5B.
    pub fn wan22_ti2v_5b() -> Self {
        VideoDitConfig {
            in_dim: 48,
            out_dim: 48,
            hidden_dim: 3072,
            ffn_dim: 14336,
            freq_dim: 256,
            num_heads: 24,
            attn_head_dim: 128,
            num_layers: 30,
            patch_size: [1, 2, 2],
            eps: 1e-6,
        }
    }

    /// Checks what the arithmetic needs (the 3-D RoPE split needs an even
    /// head width whose third is even).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let f = |name: &str| format!("video_dit.{name}");
        super::at_least_one(
            "video_dit",
            &[
                ("in_dim", self.in_dim),
                ("out_dim", self.out_dim),
                ("hidden_dim", self.hidden_dim),
                ("ffn_dim", self.ffn_dim),
                ("num_heads", self.num_heads),
                ("num_layers", self.num_layers),
            ],
        )?;
        super::check_time_and_eps("video_dit", self.freq_dim, self.eps)?;
        let d = self.attn_head_dim;
        if d < 6 || d % 2 != 0 || (d / 3) % 2 != 0 {
            return Err(ConfigError::invalid(
                f("attn_head_dim"),
                format!("{d} does not split into the 3-D RoPE's time/height/width parts: it must be even, with an even third (e.g. 24, 48, 128)"),
            ));
        }
        if self.patch_size.iter().any(|&p| p < 1) {
            return Err(ConfigError::invalid(
                f("patch_size"),
                "every entry must be at least 1",
            ));
        }
        Ok(())
    }

    /// Heads of the shared attention.
    pub fn heads(&self) -> Heads {
        Heads {
            heads: self.num_heads,
            head_dim: self.attn_head_dim,
        }
    }
}

/// Patchified video: tokens, their grid, and the RoPE of that grid.
#[derive(Debug)]
pub struct VideoTokens {
    /// `[B, F·H'·W', D]`.
    pub x: Tensor,
    /// `(F, H', W')` after patchifying.
    pub grid: (i64, i64, i64),
    /// 3-D rotary table of the grid.
    pub rope: Rope,
}

impl VideoTokens {
    /// Tokens of one latent frame.
    pub fn per_frame(&self) -> i64 {
        self.grid.1 * self.grid.2
    }

    /// All tokens.
    pub fn len(&self) -> i64 {
        self.grid.0 * self.per_frame()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The first-frame-causal mask over `frames · per_frame` tokens, boolean
/// `[S, S]` (`true` = may attend): tokens of the first frame see only that
/// frame, later tokens see everything. `None` for one frame (nothing masked).
pub fn first_frame_causal(frames: i64, per_frame: i64, device: Device) -> Option<Tensor> {
    if frames <= 1 {
        return None;
    }
    let s = frames * per_frame;
    let mask = Tensor::ones([s, s], (Kind::Bool, device));
    let _ = mask
        .narrow(0, 0, per_frame)
        .narrow(1, per_frame, s - per_frame)
        .fill_(0);
    Some(mask)
}

/// The video expert.
#[derive(Debug)]
pub struct WanVideoDit {
    config: VideoDitConfig,
    patch_weight: Tensor,
    patch_bias: Tensor,
    context: ContextEmbedding,
    time: TimeEmbedding,
    blocks: Vec<WanBlock>,
    head_modulation: Tensor,
    head: Linear,
}

impl WanVideoDit {
    /// Takes every tensor of the expert under the source's current prefix.
    pub fn take(src: &mut TensorSource, config: &VideoDitConfig, text_dim: i64) -> Self {
        let c = config;
        let d = c.hidden_dim;
        let [pt, ph, pw] = c.patch_size;
        WanVideoDit {
            patch_weight: src.scoped("patch_embedding", |s| {
                s.take("weight", &[d, c.in_dim, pt, ph, pw])
            }),
            patch_bias: src.scoped("patch_embedding", |s| s.take("bias", &[d])),
            context: ContextEmbedding::take(src, text_dim, d),
            time: TimeEmbedding::take(src, c.freq_dim, d),
            blocks: (0..c.num_layers)
                .map(|i| {
                    src.scoped("blocks", |s| {
                        s.scoped(i, |s| WanBlock::take(s, d, c.ffn_dim, c.heads(), c.eps))
                    })
                })
                .collect(),
            head_modulation: src.scoped("head", |s| s.take("modulation", &[1, 2, d])),
            head: src.scoped("head", |s| {
                Linear::take(s, "head", d, pt * ph * pw * c.out_dim)
            }),
            config: config.clone(),
        }
    }

    /// The config it was built from.
    pub fn config(&self) -> &VideoDitConfig {
        &self.config
    }

    /// The blocks, for the mixture-of-transformers attention.
    pub fn blocks(&self) -> &[WanBlock] {
        &self.blocks
    }

    /// Latents `[B, C, F, H, W]` → tokens.
    pub fn patchify(&self, latents: &Tensor) -> VideoTokens {
        let [pt, ph, pw] = self.config.patch_size;
        let x = latents.conv3d(
            &self.patch_weight,
            Some(&self.patch_bias),
            [pt, ph, pw],
            [0, 0, 0],
            [1, 1, 1],
            1,
        );
        let size = x.size();
        let (f, h, w) = (size[2], size[3], size[4]);
        VideoTokens {
            x: x.flatten(2, 4).transpose(1, 2),
            grid: (f, h, w),
            rope: Rope::grid(self.config.attn_head_dim, (f, h, w), latents.device()),
        }
    }

    /// The context `[B, Lc, text_dim]` embedded to the expert's width.
    pub fn embed_context(&self, ctx: &Tensor) -> Tensor {
        self.context.forward(ctx)
    }

    /// Per-token timesteps of a denoising step: frame 0 at t = 0 (the clean
    /// condition), every other token at `timestep` `[B]`. `[B, S]`.
    pub fn token_timesteps(&self, timestep: &Tensor, tokens: &VideoTokens) -> Tensor {
        let tok = timestep.unsqueeze(1).repeat([1, tokens.len()]);
        let _ = tok.narrow(1, 0, tokens.per_frame()).fill_(0.0);
        tok
    }

    /// `(t [B, S, D], t_mod [B, S, 6, D])` of per-token timesteps `[B, S]`.
    pub fn time(&self, token_t: &Tensor) -> (Tensor, Tensor) {
        let (b, s) = token_t.size2().unwrap_or((0, 0));
        let (t, m) = self.time.forward(&token_t.flatten(0, 1));
        (t.view([b, s, -1]), m.view([b, s, 6, -1]))
    }

    /// Time of clean video (every token at t = 0): one row per sample,
    /// `t_mod [B, 6, D]`, broadcast over the tokens.
    pub fn clean_time(&self, batch: i64, device: Device, kind: Kind) -> Tensor {
        self.time.forward(&Tensor::zeros([batch], (kind, device))).1
    }

    /// Each block's cross-attention keys/values over the embedded context;
    /// step-invariant, so computed once per chunk.
    pub fn context_key_values(&self, ctx: &Tensor) -> Vec<KeyValue> {
        self.blocks
            .iter()
            .map(|b| b.context_key_value(ctx))
            .collect()
    }

    /// Velocity of every latent frame at `timestep` `[B]` (frame 0 held at
    /// t = 0), attending within the video under the first-frame-causal mask:
    /// Fast-WAM's video denoising step. `ctx` holds each block's context
    /// keys/values ([`context_key_values`](Self::context_key_values)).
    /// `[B, C_out, F, H, W]`.
    pub fn velocity(&self, latents: &Tensor, timestep: &Tensor, ctx: &[KeyValue]) -> Tensor {
        let tokens = self.patchify(latents);
        let token_t = self.token_timesteps(timestep, &tokens);
        let mask = first_frame_causal(tokens.grid.0, tokens.per_frame(), latents.device());
        self.denoise(&tokens, &token_t, ctx, mask.as_ref())
    }

    /// The plain Wan2.2 DiT forward: velocity of `tokens` at per-token
    /// timesteps `[B, S]` under `mask` (`None`: bidirectional).
    pub fn denoise(
        &self,
        tokens: &VideoTokens,
        token_t: &Tensor,
        ctx: &[KeyValue],
        mask: Option<&Tensor>,
    ) -> Tensor {
        let (t, t_mod) = self.time(token_t);
        let mut x = tokens.x.shallow_clone();
        for (block, ctx_kv) in self.blocks.iter().zip(ctx) {
            let m = block.modulation(&t_mod);
            x = block.forward(&x, &m, &tokens.rope, mask, ctx_kv);
        }
        self.unpatchify(&self.head_forward(&x, &t), tokens.grid)
    }

    fn head_forward(&self, x: &Tensor, t: &Tensor) -> Tensor {
        let m = self.head_modulation.unsqueeze(0) + t.unsqueeze(2);
        let parts = m.chunk(2, 2);
        let h = modulate(
            &plain_layer_norm(x, self.config.eps),
            &parts[0].squeeze_dim(2),
            &parts[1].squeeze_dim(2),
        );
        self.head.forward(&h)
    }

    /// `[B, F·H'·W', pt·ph·pw·C]` → `[B, C, F·pt, H'·ph, W'·pw]` (channel
    /// fastest within a patch).
    fn unpatchify(&self, x: &Tensor, (f, h, w): (i64, i64, i64)) -> Tensor {
        let [pt, ph, pw] = self.config.patch_size;
        let c = self.config.out_dim;
        let b = x.size()[0];
        x.view(&[b, f, h, w, pt, ph, pw, c][..])
            .permute(&[0, 7, 1, 4, 2, 5, 3, 6][..])
            .reshape([b, c, f * pt, h * ph, w * pw])
    }
}
