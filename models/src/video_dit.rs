//! VideoDiT M_θ: the latent world model. A flow-matching DiT that dreams K
//! future latent frames z_{t+1..t+K} from the latent history z_{t-T+1..t} and
//! the subtask c̃_t.
//!
//! The clean history tokens and the noisy future tokens share one sequence,
//! with a block mask: history attends to history only, the future attends to
//! everything. History tokens are conditioned on τ = 1 (clean), so their
//! per-layer keys/values do not change across flow steps: [`VideoDit::prefill`]
//! computes them once per chunk (with the subtask's cross-attention
//! keys/values) and every Euler step reuses them.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::ModelConfig;
use crate::flow::FlowSampler;
use crate::nn::{key_mask, table, DitBlock, DitHead, KeyValue, TimestepEmbedder};
use crate::text_encoder::TextEmbedding;

/// The VideoDiT.
#[derive(Debug)]
pub struct VideoDit {
    in_proj: nn::Linear,
    spatial_pos: Tensor,
    temporal_pos: Tensor,
    t_embed: TimestepEmbedder,
    text_cond: nn::Linear,
    blocks: Vec<DitBlock>,
    head: DitHead,
    history: i64,
    future: i64,
    tokens: i64,
    channels: i64,
}

/// Everything about one chunk that stays fixed across flow steps.
#[derive(Debug)]
pub struct VideoContext {
    history_kv: Vec<KeyValue>,
    text_kv: Vec<KeyValue>,
    self_mask: Tensor,
    text_mask: Tensor,
    text_cond: Tensor,
}

impl VideoDit {
    /// Builds it under `vs` (`in_proj`, `spatial_pos`, `temporal_pos`, `t_embed`,
    /// `text_cond`, `blocks.{i}`, `head`).
    pub fn new(vs: nn::Path<'_>, cfg: &ModelConfig) -> Self {
        let v = &cfg.video_dit;
        let d = v.dim as i64;
        let c = cfg.visual_encoder.latent_channels as i64;
        let dt = cfg.text_encoder.dim as i64;
        let n = cfg.tokens_per_frame() as i64;
        VideoDit {
            in_proj: nn::linear(&vs / "in_proj", c, d, Default::default()),
            spatial_pos: table(&vs, "spatial_pos", n, d),
            temporal_pos: table(
                &vs,
                "temporal_pos",
                (v.history_frames + v.future_frames) as i64,
                d,
            ),
            t_embed: TimestepEmbedder::new(&vs / "t_embed", v.timestep_dim as i64, d),
            text_cond: nn::linear(&vs / "text_cond", dt, d, Default::default()),
            blocks: (0..v.layers)
                .map(|i| DitBlock::new(&vs / "blocks" / i, d, dt, v.heads as i64, v.mlp_dim as i64))
                .collect(),
            head: DitHead::new(&vs / "head", d, c),
            history: v.history_frames as i64,
            future: v.future_frames as i64,
            tokens: n,
            channels: c,
        }
    }

    /// Future latent frames it predicts (K).
    pub fn future_frames(&self) -> i64 {
        self.future
    }

    fn embed(&self, latents: &Tensor, first_frame: i64, frames: i64) -> Tensor {
        let b = latents.size()[0];
        let d = self.spatial_pos.size()[1];
        let pos = self
            .temporal_pos
            .narrow(0, first_frame, frames)
            .unsqueeze(1)
            + self.spatial_pos.unsqueeze(0);
        self.in_proj.forward(latents)
            + pos
                .reshape([1, frames * self.tokens, d])
                .expand([b, -1, -1], false)
    }

    /// Encodes the clean history `[B, T, N, C]` (validity `[B, T]`) and the
    /// subtask once per chunk.
    pub fn prefill(
        &self,
        history: &Tensor,
        history_mask: &Tensor,
        subtask: &TextEmbedding,
    ) -> VideoContext {
        let b = history.size()[0];
        let device = history.device();
        let kind = history.kind();
        let hist_tokens = history.reshape([b, self.history * self.tokens, self.channels]);
        let mut x = self.embed(&hist_tokens, 0, self.history);
        let token_mask = history_mask
            .unsqueeze(-1)
            .expand([b, self.history, self.tokens], false)
            .reshape([b, self.history * self.tokens]);
        let hist_mask = key_mask(&token_mask);
        let text_mask = key_mask(&subtask.mask);
        let text_cond = self.text_cond.forward(&subtask.pooled);
        let clean = Tensor::ones([b], (Kind::Float, device));
        let cond = self.t_embed.forward(&clean).to_kind(kind) + &text_cond;
        let mut history_kv = Vec::with_capacity(self.blocks.len());
        let mut text_kv = Vec::with_capacity(self.blocks.len());
        for blk in &self.blocks {
            let m = blk.modulation(&cond);
            let tkv = blk.context_key_value(&subtask.tokens);
            let (out, kv) = blk.forward(&x, &m, None, Some(&hist_mask), &tkv, Some(&text_mask));
            x = out;
            history_kv.push(kv);
            text_kv.push(tkv);
        }
        let future_mask = Tensor::ones([b, self.future * self.tokens], (Kind::Bool, device));
        let self_mask = key_mask(&Tensor::cat(&[token_mask, future_mask], 1));
        VideoContext {
            history_kv,
            text_kv,
            self_mask,
            text_mask,
            text_cond,
        }
    }

    /// Velocity of the future tokens `x` `[B, K·N, C]` at flow time `tau` `[B]`.
    pub fn velocity(&self, ctx: &VideoContext, x: &Tensor, tau: &Tensor) -> Tensor {
        let mut h = self.embed(x, self.history, self.future);
        let cond = self.t_embed.forward(tau).to_kind(h.kind()) + &ctx.text_cond;
        for (i, blk) in self.blocks.iter().enumerate() {
            let m = blk.modulation(&cond);
            h = blk
                .forward(
                    &h,
                    &m,
                    Some(&ctx.history_kv[i]),
                    Some(&ctx.self_mask),
                    &ctx.text_kv[i],
                    Some(&ctx.text_mask),
                )
                .0;
        }
        self.head.forward(&h, &cond)
    }

    /// Dreams the future: integrates from `noise` `[B, K·N, C]`; returns `[B, K, N, C]`.
    pub fn sample(&self, ctx: &VideoContext, noise: Tensor, sampler: &FlowSampler) -> Tensor {
        let out = sampler.sample(noise, |x, tau| self.velocity_at(ctx, x, tau));
        self.unflatten(out)
    }

    /// The velocity at one flow time `tau` for the whole batch.
    pub fn velocity_at(&self, ctx: &VideoContext, x: &Tensor, tau: f64) -> Tensor {
        let t = Tensor::full([x.size()[0]], tau, (Kind::Float, x.device()));
        self.velocity(ctx, x, &t)
    }

    /// `[B, K·N, C]` → `[B, K, N, C]`.
    pub fn unflatten(&self, x: Tensor) -> Tensor {
        let b = x.size()[0];
        x.view([b, self.future, self.tokens, self.channels])
    }
}
