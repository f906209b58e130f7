//! The mixture-of-transformers attention that joins the two experts.
//!
//! At every layer the action tokens' queries attend over
//! `[that layer's video K/V ‖ action K/V]`; video tokens never attend to
//! actions. Because the video side does not depend on the actions, its
//! per-layer K/V is computed once per chunk (the *prefill*) and reused by
//! every action flow step. So is the context's cross-attention K/V of both
//! experts (the reference recomputes it at every step). Which video tokens
//! the actions may see is the only difference between the modes: the first
//! latent frame (base Fast-WAM, `first_frame`) or every frame of the
//! denoised video (`idm`).
//!
//! The video K/V lives in a buffer preallocated per layer for the whole
//! joint sequence, `[B, heads, visible + H, head_dim]`: the prefill writes
//! the visible video K/V at its front once, and each action step writes its
//! own K/V into the tail, so no step copies the video K/V again (the
//! reference concatenates `[video K/V ‖ action K/V]` at every step of every
//! layer).

use tch::Tensor;

use super::action_dit::ActionDit;
use super::layers::{KeyValue, Rope};
use super::video_dit::{first_frame_causal, WanVideoDit};

/// The video side of one chunk, per layer.
#[derive(Debug)]
pub struct VideoCache {
    /// Each layer's keys (after RMSNorm and RoPE) and values: the visible
    /// video tokens, then (when preallocated) room for the H action tokens,
    /// `[B, heads, visible (+ H), head_dim]`. The tail is scratch space for
    /// the step in progress: one sampler uses a cache at a time.
    pub layers: Vec<KeyValue>,
    /// How many video tokens the action queries attend to.
    pub visible: i64,
    /// Action tokens the buffers have room for (0: not preallocated; each
    /// step concatenates, as the reference does).
    pub horizon: i64,
}

impl VideoCache {
    /// Runs the video expert over clean latents `[B, C, F, H, W]` (every
    /// token at t = 0, first-frame-causal over several frames) and keeps
    /// each layer's K/V. The last layer stops after its K/V: nothing reads
    /// its output. `ctx` holds the video blocks' context K/V.
    /// `actions_see_all` picks the IDM visibility (every frame) over the
    /// base one (the first frame). With `horizon`, the buffers are
    /// preallocated for that many action tokens.
    pub fn prefill(
        video: &WanVideoDit,
        latents: &Tensor,
        ctx: &[KeyValue],
        actions_see_all: bool,
        horizon: Option<i64>,
    ) -> VideoCache {
        let tokens = video.patchify(latents);
        let (b, kind, device) = (latents.size()[0], latents.kind(), latents.device());
        let t_mod = video.clean_time(b, device, kind);
        let mask = first_frame_causal(tokens.grid.0, tokens.per_frame(), device);
        let blocks = video.blocks();
        let mut x = tokens.x.shallow_clone();
        let visible = if actions_see_all {
            tokens.len()
        } else {
            tokens.per_frame()
        };
        let horizon = horizon.unwrap_or(0);
        let mut layers = Vec::with_capacity(blocks.len());
        for (i, (block, ctx_kv)) in blocks.iter().zip(ctx).enumerate() {
            let m = block.modulation(&t_mod);
            let (q, kv) = block.query_key_value(&x, &m, &tokens.rope);
            if i + 1 < blocks.len() {
                let a = block.heads().attend(&q, &kv, mask.as_ref());
                x = block.finish(&x, &a, &m, ctx_kv);
            }
            let seen = kv.narrow(visible);
            layers.push(if horizon > 0 {
                let joint = |t: &Tensor| {
                    let mut size = t.size();
                    size[2] = visible + horizon;
                    let buf = Tensor::empty(size.as_slice(), (t.kind(), t.device()));
                    buf.narrow(2, 0, visible).copy_(t);
                    buf
                };
                KeyValue {
                    k: joint(&seen.k),
                    v: joint(&seen.v),
                }
            } else {
                KeyValue {
                    k: seen.k.contiguous(),
                    v: seen.v.contiguous(),
                }
            });
        }
        VideoCache {
            layers,
            visible,
            horizon,
        }
    }

    /// Each layer's `[video ‖ action]` K/V for one step: written into the
    /// preallocated tail, or concatenated when there is none (or its size
    /// differs from the actions').
    fn joint(&self, layer: usize, own: &KeyValue) -> KeyValue {
        let cached = &self.layers[layer];
        let h = own.k.size()[2];
        if self.horizon == h {
            cached.k.narrow(2, self.visible, h).copy_(&own.k);
            cached.v.narrow(2, self.visible, h).copy_(&own.v);
            KeyValue {
                k: cached.k.shallow_clone(),
                v: cached.v.shallow_clone(),
            }
        } else {
            let seen = cached.narrow(self.visible);
            KeyValue {
                k: Tensor::cat(&[&seen.k, &own.k], 2),
                v: Tensor::cat(&[&seen.v, &own.v], 2),
            }
        }
    }
}

/// The action side's step-invariant part of one chunk: the RoPE of the H
/// action tokens and each block's cross-attention K/V over the context.
#[derive(Debug)]
pub struct ActionContext {
    /// Per block, `[B, heads, Lc, head_dim]`.
    pub layers: Vec<KeyValue>,
    rope: Rope,
}

impl ActionContext {
    /// From the raw context `[B, Lc, text_dim]` (text tokens ‖ proprio token).
    pub fn new(action: &ActionDit, ctx: &Tensor, horizon: i64) -> ActionContext {
        let emb = action.embed_context(ctx);
        ActionContext {
            layers: action
                .blocks()
                .iter()
                .map(|b| b.context_key_value(&emb))
                .collect(),
            rope: Rope::linear(action.config().attn_head_dim, horizon, ctx.device()),
        }
    }
}

/// One flow step of the action expert: velocity `[B, H, A]` of the noisy
/// actions `x` at `timestep` `[B]`, attending to the cached video.
pub fn action_velocity(
    action: &ActionDit,
    video: &VideoCache,
    ctx: &ActionContext,
    x: &Tensor,
    timestep: &Tensor,
) -> Tensor {
    let mut h = action.encode(x);
    let t_mod = action.time(timestep);
    for (layer, (block, ctx_kv)) in action.blocks().iter().zip(&ctx.layers).enumerate() {
        let m = block.modulation(&t_mod);
        let (q, own) = block.query_key_value(&h, &m, &ctx.rope);
        let kv = video.joint(layer, &own);
        let a = block.heads().attend(&q, &kv, None);
        h = block.finish(&h, &a, &m, ctx_kv);
    }
    action.head(&h)
}
