//! ActionDiT π_φ: the policy. A flow-matching DiT over the H action tokens
//! of a chunk, conditioned on the current latent z_t, the proprio state, the
//! subtask c̃_t and, only when `<VR>` fired, the foresight z̃_f.
//!
//! **Design choice: cross-attention to a prefilled context**, rather than
//! Fast-WAM's attention shared with the video expert's layers. The context
//! `[z_t tokens ‖ state token ‖ subtask tokens ‖ foresight tokens?]` is
//! encoded once per chunk by a small transformer ([`ActionDit::prefill`]),
//! and each DiT block's cross-attention keys/values over it are computed
//! then too, so the flow steps only run the H action tokens. This keeps the
//! ActionDiT independent of the VideoDiT's depth and width: an action-only
//! chunk needs no VideoDiT pass at all, and a chunk with foresight simply has
//! a longer context. The prefill plays the role of Fast-WAM's video prefill.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::ModelConfig;
use crate::flow::FlowSampler;
use crate::nn::{
    key_mask, layer_norm, table, DitBlock, DitHead, KeyValue, TimestepEmbedder, TransformerBlock,
};
use crate::text_encoder::TextEmbedding;

/// Token-type rows of the `types` table.
const TYPE_LATENT: i64 = 0;
const TYPE_STATE: i64 = 1;
const TYPE_TEXT: i64 = 2;
const TYPE_FORESIGHT: i64 = 3;

/// The ActionDiT.
#[derive(Debug)]
pub struct ActionDit {
    ctx_latent: nn::Linear,
    ctx_state: nn::Linear,
    ctx_text: nn::Linear,
    ctx_foresight: nn::Linear,
    latent_pos: Tensor,
    foresight_pos: Tensor,
    types: Tensor,
    ctx_blocks: Vec<TransformerBlock>,
    ctx_norm: nn::LayerNorm,
    action_in: nn::Linear,
    action_pos: Tensor,
    t_embed: TimestepEmbedder,
    blocks: Vec<DitBlock>,
    head: DitHead,
    horizon: i64,
    action_dim: i64,
}

/// The per-chunk context: cross-attention keys/values for every block.
#[derive(Debug)]
pub struct ActionContext {
    kv: Vec<KeyValue>,
    mask: Tensor,
}

/// Inputs of the prefill, batch-first.
#[derive(Debug)]
pub struct ActionConditioning<'a> {
    /// Current latent z_t `[B, N, C]`.
    pub latents: &'a Tensor,
    /// Normalized proprio state `[B, S]`.
    pub state: &'a Tensor,
    /// Subtask embedding c̃_t.
    pub subtask: &'a TextEmbedding,
    /// Foresight z̃_f `[B, K·N, C]`, for a batch whose `<VR>` fired.
    pub foresight: Option<&'a Tensor>,
}

impl ActionDit {
    /// Builds it under `vs`.
    pub fn new(vs: nn::Path<'_>, cfg: &ModelConfig) -> Self {
        let a = &cfg.action_dit;
        let d = a.dim as i64;
        let c = cfg.visual_encoder.latent_channels as i64;
        let n = cfg.tokens_per_frame() as i64;
        let k = cfg.video_dit.future_frames as i64;
        let lc = nn::LinearConfig::default();
        ActionDit {
            ctx_latent: nn::linear(&vs / "ctx_latent", c, d, lc),
            ctx_state: nn::linear(&vs / "ctx_state", cfg.observation.state_dim as i64, d, lc),
            ctx_text: nn::linear(&vs / "ctx_text", cfg.text_encoder.dim as i64, d, lc),
            ctx_foresight: nn::linear(&vs / "ctx_foresight", c, d, lc),
            latent_pos: table(&vs, "latent_pos", n, d),
            foresight_pos: table(&vs, "foresight_pos", k * n, d),
            types: table(&vs, "types", 4, d),
            ctx_blocks: (0..a.context_layers)
                .map(|i| {
                    TransformerBlock::new(
                        &vs / "ctx_blocks" / i,
                        d,
                        a.heads as i64,
                        a.mlp_dim as i64,
                    )
                })
                .collect(),
            ctx_norm: layer_norm(&vs / "ctx_norm", d),
            action_in: nn::linear(&vs / "action_in", cfg.action.action_dim as i64, d, lc),
            action_pos: table(&vs, "action_pos", cfg.action.chunk_len as i64, d),
            t_embed: TimestepEmbedder::new(&vs / "t_embed", a.timestep_dim as i64, d),
            blocks: (0..a.layers)
                .map(|i| DitBlock::new(&vs / "blocks" / i, d, d, a.heads as i64, a.mlp_dim as i64))
                .collect(),
            head: DitHead::new(&vs / "head", d, cfg.action.action_dim as i64),
            horizon: cfg.action.chunk_len as i64,
            action_dim: cfg.action.action_dim as i64,
        }
    }

    /// Encodes the conditioning set S_t once per chunk.
    pub fn prefill(&self, cond: &ActionConditioning<'_>) -> ActionContext {
        let b = cond.latents.size()[0];
        let device = cond.latents.device();
        let ty = |i: i64| self.types.narrow(0, i, 1).unsqueeze(0);
        let mut parts = vec![
            self.ctx_latent.forward(cond.latents) + self.latent_pos.unsqueeze(0) + ty(TYPE_LATENT),
            self.ctx_state.forward(cond.state).unsqueeze(1) + ty(TYPE_STATE),
            self.ctx_text.forward(&cond.subtask.tokens) + ty(TYPE_TEXT),
        ];
        let n = cond.latents.size()[1];
        let mut masks = vec![
            Tensor::ones([b, n + 1], (Kind::Bool, device)),
            cond.subtask.mask.shallow_clone(),
        ];
        if let Some(f) = cond.foresight {
            parts.push(
                self.ctx_foresight.forward(f)
                    + self.foresight_pos.unsqueeze(0)
                    + ty(TYPE_FORESIGHT),
            );
            masks.push(Tensor::ones([b, f.size()[1]], (Kind::Bool, device)));
        }
        let mut x = Tensor::cat(&parts, 1);
        let mask = key_mask(&Tensor::cat(&masks, 1));
        for blk in &self.ctx_blocks {
            x = blk.forward(&x, None, Some(&mask)).0;
        }
        let x = self.ctx_norm.forward(&x);
        let kv = self
            .blocks
            .iter()
            .map(|blk| blk.context_key_value(&x))
            .collect();
        ActionContext { kv, mask }
    }

    /// Velocity of the (normalized) action tokens `x` `[B, H, A]` at flow time `tau` `[B]`.
    pub fn velocity(&self, ctx: &ActionContext, x: &Tensor, tau: &Tensor) -> Tensor {
        let mut h = self.action_in.forward(x) + self.action_pos.unsqueeze(0);
        let cond = self.t_embed.forward(tau).to_kind(h.kind());
        for (blk, kv) in self.blocks.iter().zip(&ctx.kv) {
            let m = blk.modulation(&cond);
            h = blk.forward(&h, &m, None, None, kv, Some(&ctx.mask)).0;
        }
        self.head.forward(&h, &cond)
    }

    /// Samples a normalized chunk `[B, H, A]` from `noise` of that shape.
    pub fn sample(&self, ctx: &ActionContext, noise: Tensor, sampler: &FlowSampler) -> Tensor {
        let b = noise.size()[0];
        let device = noise.device();
        sampler.sample(noise, |x, tau| {
            let t = Tensor::full([b], tau, (Kind::Float, device));
            self.velocity(ctx, x, &t)
        })
    }

    /// `(H, A)`.
    pub fn chunk_shape(&self) -> (i64, i64) {
        (self.horizon, self.action_dim)
    }
}
