//! ActionDiT π_φ: the policy. A flow-matching DiT over the H action tokens
//! of a chunk, conditioned on the current latent z_t, the proprio state, the
//! subtask c̃_t and, only when `<VR>` fired, the foresight z̃_f.
//!
//! **Design choice: cross-attention to a prefilled context**, rather than
//! Fast-WAM's attention shared with the video expert's layers. The context
//! `[z_t tokens ‖ keypoint tokens? ‖ state token ‖ subtask tokens ‖
//! foresight tokens?]` is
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
use crate::realtime_chunking::{summary_width, GivenPrefix, PrefixSteering};
use crate::text_encoder::TextEmbedding;

/// The name of the prefix summary's weight (`action_dit.prefix_summary`).
pub const PREFIX_SUMMARY_WEIGHT: &str = "action_dit.global.prefix.weight";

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
    keypoints: Option<KeypointReadout>,
    /// The state-and-keypoints MLP whose output joins the flow time in
    /// every block's adaLN conditioning (`action_dit.global_condition`).
    global: Option<(nn::Linear, nn::Linear)>,
    /// The prefix summary's weight `[D, 2A + 1]`, added to the global MLP's
    /// hidden layer (`action_dit.global.prefix.weight`, with
    /// `action_dit.prefix_summary`); initialised to zero, so that a model
    /// gaining it starts as the model it was.
    prefix_in: Option<Tensor>,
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
    global: Option<Tensor>,
}

/// Inputs of the prefill, batch-first.
#[derive(Debug)]
pub struct ActionConditioning<'a> {
    /// Current latent z_t `[B, N, C]`.
    pub latents: &'a Tensor,
    /// The visual encoder's feature maps of the current frame
    /// `[B, cameras, channels, h, w]` (`Encoded::features`), which a model
    /// with keypoints reads them from (ignored by one without).
    pub features: Option<&'a Tensor>,
    /// Normalized proprio state `[B, S]`.
    pub state: &'a Tensor,
    /// Subtask embedding c̃_t.
    pub subtask: &'a TextEmbedding,
    /// Foresight z̃_f `[B, K·N, C]`, for a batch whose `<VR>` fired.
    pub foresight: Option<&'a Tensor>,
    /// The rows' given prefixes, whose [`GivenPrefix::summary`] a model
    /// with `action_dit.prefix_summary` reads (computed only then); `None`
    /// is no prefix (a summary of zeros).
    pub given_prefix: Option<&'a GivenPrefix>,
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
            keypoints: (cfg.keypoints_per_frame() > 0)
                .then(|| KeypointReadout::new(&vs / "keypoints", cfg)),
            global: a.global_condition.then(|| {
                let inputs = cfg.observation.state_dim as i64
                    + cfg.keypoints_per_frame() as i64 * KEYPOINT_FEATURES;
                (
                    nn::linear(&vs / "global" / "fc1", inputs, d, lc),
                    nn::linear(&vs / "global" / "fc2", d, d, lc),
                )
            }),
            prefix_in: (a.global_condition && a.prefix_summary).then(|| {
                (&vs / "global" / "prefix").var(
                    "weight",
                    &[d, summary_width(cfg.action.action_dim as i64)],
                    nn::Init::Const(0.0),
                )
            }),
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
        let mut fixed = n + 1;
        let mut keypoint_coords = None;
        if let (Some(readout), Some(f)) = (&self.keypoints, cond.features) {
            let (kp, coords) = readout.forward(f, &cond.subtask.pooled);
            fixed += kp.size()[1];
            parts.insert(1, kp);
            keypoint_coords = Some(coords);
        }
        let global = self.global.as_ref().map(|(fc1, fc2)| {
            let mut inputs = vec![cond.state.shallow_clone()];
            if let Some(coords) = &keypoint_coords {
                inputs.push(coords.reshape([b, -1]).to_kind(cond.state.kind()));
            }
            let mut hidden = fc1.forward(&Tensor::cat(&inputs, 1));
            if let (Some(w), Some(g)) = (&self.prefix_in, cond.given_prefix) {
                hidden += g.summary().to_kind(hidden.kind()).matmul(&w.tr());
            }
            fc2.forward(&hidden.gelu("tanh"))
        });
        let mut masks = vec![
            Tensor::ones([b, fixed], (Kind::Bool, device)),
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
        ActionContext { kv, mask, global }
    }

    /// Velocity of the (normalized) action tokens `x` `[B, H, A]` at flow
    /// time `tau`: `[B]`, or `[B, H]` for a flow time per token (given
    /// tokens at 1, [`GivenPrefix`](crate::realtime_chunking::GivenPrefix)).
    pub fn velocity(&self, ctx: &ActionContext, x: &Tensor, tau: &Tensor) -> Tensor {
        let mut h = self.action_in.forward(x) + self.action_pos.unsqueeze(0);
        let mut cond = self.t_embed.forward(tau).to_kind(h.kind());
        if let Some(g) = &ctx.global {
            cond += if tau.dim() == 2 {
                g.unsqueeze(1)
            } else {
                g.shallow_clone()
            };
        }
        for (blk, kv) in self.blocks.iter().zip(&ctx.kv) {
            let m = blk.modulation(&cond);
            h = blk.forward(&h, &m, None, None, kv, Some(&ctx.mask)).0;
        }
        self.head.forward(&h, &cond)
    }

    /// Samples a normalized chunk `[B, H, A]` from `noise` of that shape;
    /// with `prefix`, towards the rows' prefixes (real-time chunking): each
    /// flow step guided, or the prefixes' first `d` tokens given and held.
    pub fn sample(
        &self,
        ctx: &ActionContext,
        noise: Tensor,
        sampler: &FlowSampler,
        prefix: Option<&PrefixSteering>,
    ) -> Tensor {
        let b = noise.size()[0];
        let device = noise.device();
        let noise = match prefix {
            Some(PrefixSteering::Given(g)) => g.apply(&noise),
            _ => noise,
        };
        sampler.sample(noise, |x, tau| {
            let t = Tensor::full([b], tau, (Kind::Float, device));
            match prefix {
                Some(PrefixSteering::Guided(g)) => {
                    g.velocity(x, tau, |x| self.velocity(ctx, x, &t))
                }
                Some(PrefixSteering::Given(g)) => g.hold(&self.velocity(ctx, x, &g.times(&t))),
                None => self.velocity(ctx, x, &t),
            }
        })
    }

    /// `(H, A)`.
    pub fn chunk_shape(&self) -> (i64, i64) {
        (self.horizon, self.action_dim)
    }
}

/// Features per keypoint: mean x, mean y, spread x, spread y.
const KEYPOINT_FEATURES: i64 = 4;

/// Spatial-softmax keypoints (Levine et al. 2016), read from the visual
/// encoder's feature maps at stage `keypoint_stage`, finer than the latent
/// grid. Per camera, each query (a learned vector, or one written by the
/// subtask embedding) scores every position of the map against a key
/// projection of its features; the softmax over positions is a distribution
/// whose mean and spread `[x, y, σx, σy]` (image coordinates in [-1, 1]) and
/// mean feature become one context token. The latent tokens are 16x16-pixel
/// cells of a 64x64 image; a keypoint locates a 3-pixel object to a
/// fraction of a pixel, and a subtask query finds the object the subtask
/// names.
#[derive(Debug)]
struct KeypointReadout {
    key: nn::Linear,
    value: nn::Linear,
    coords: nn::Linear,
    learned: Option<Tensor>,
    from_subtask: Option<nn::Linear>,
    pos: Tensor,
    learned_n: i64,
    subtask_n: i64,
    key_dim: i64,
}

impl KeypointReadout {
    fn new(vs: nn::Path<'_>, cfg: &ModelConfig) -> Self {
        let a = &cfg.action_dit;
        let d = a.dim as i64;
        let ve = &cfg.visual_encoder;
        let c = ve.stages[ve.keypoint_stage] as i64; // validated index
        let key_dim = c;
        let (learned_n, subtask_n) = (a.keypoints as i64, a.subtask_keypoints as i64);
        let lc = nn::LinearConfig::default();
        KeypointReadout {
            key: nn::linear(&vs / "key", c, key_dim, lc),
            value: nn::linear(&vs / "value", c, d, lc),
            coords: nn::linear(&vs / "coords", KEYPOINT_FEATURES, d, lc),
            learned: (learned_n > 0).then(|| {
                vs.var(
                    "queries",
                    &[learned_n, key_dim],
                    nn::Init::Randn {
                        mean: 0.0,
                        stdev: 1.0,
                    },
                )
            }),
            from_subtask: (subtask_n > 0).then(|| {
                nn::linear(
                    &vs / "subtask_query",
                    cfg.text_encoder.dim as i64,
                    subtask_n * key_dim,
                    lc,
                )
            }),
            pos: table(&vs, "pos", cfg.keypoints_per_frame() as i64, d),
            learned_n,
            subtask_n,
            key_dim,
        }
    }

    /// `features` `[B, cams, c, h, w]`, `subtask` pooled `[B, D_text]` →
    /// keypoint tokens `[B, cams · (K + K_s), D]` and their coordinates
    /// `[B, cams, K + K_s, 4]`.
    fn forward(&self, features: &Tensor, subtask: &Tensor) -> (Tensor, Tensor) {
        let s = features.size();
        let (b, cams, c, h, w) = (s[0], s[1], s[2], s[3], s[4]);
        let f = features.view([b, cams, c, h * w]).transpose(2, 3); // [B, cams, hw, c]
        let keys = self.key.forward(&f); // [B, cams, hw, dk]
        let mut queries = Vec::new();
        if let Some(q) = &self.learned {
            queries.push(
                q.unsqueeze(0)
                    .expand([b, self.learned_n, self.key_dim], false),
            );
        }
        if let Some(q) = &self.from_subtask {
            queries.push(q.forward(subtask).view([b, self.subtask_n, self.key_dim]));
        }
        let q = Tensor::cat(&queries, 1).to_kind(keys.kind()); // [B, M, dk]
        let m = q.size()[1];
        let logits = q.unsqueeze(1).matmul(&keys.transpose(2, 3)) / (self.key_dim as f64).sqrt();
        let p = logits.softmax(-1, logits.kind()).view([b, cams, m, h, w]);
        let coords = spatial_moments(&p); // [B, cams, M, 4]
        let mean_feature = p.view([b, cams, m, h * w]).matmul(&f); // [B, cams, M, c]
        let tokens = self.coords.forward(&coords) + self.value.forward(&mean_feature);
        let d = tokens.size()[3];
        (
            tokens.reshape([b, cams * m, d]) + self.pos.unsqueeze(0),
            coords,
        )
    }
}

/// The mean and spread `[x, y, σx, σy]` of distributions `p` `[..., h, w]`
/// over cell centres in [-1, 1] → `[..., 4]`.
fn spatial_moments(p: &Tensor) -> Tensor {
    let s = p.size();
    let (h, w) = (s[s.len() - 2], s[s.len() - 1]);
    let kind = p.kind();
    let opts = (kind, p.device());
    let xs = (Tensor::arange(w, opts) * 2.0 + 1.0) / w as f64 - 1.0;
    let ys = (Tensor::arange(h, opts) * 2.0 + 1.0) / h as f64 - 1.0;
    let last = s.len() as i64 - 1;
    let px = p.sum_dim_intlist(last - 1, false, kind); // [..., w]
    let py = p.sum_dim_intlist(last, false, kind); // [..., h]
    let moment = |marginal: &Tensor, grid: &Tensor| {
        let mean = (marginal * grid).sum_dim_intlist(-1, false, kind);
        let var = (marginal * grid.square()).sum_dim_intlist(-1, false, kind) - mean.square();
        (mean, (var.clamp_min(0.0) + 1e-6).sqrt())
    };
    let (mx, sx) = moment(&px, &xs);
    let (my, sy) = moment(&py, &ys);
    Tensor::stack(&[mx, my, sx, sy], -1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn spatial_moments_find_a_peak_and_its_spread() {
        // One sharp peak at row 1, column 6 of a 4x8 map; one flat map.
        let logits = Tensor::zeros([2, 4 * 8], (Kind::Float, Device::Cpu));
        let _ = logits.get(0).get(8 + 6).fill_(50.0);
        let p = logits.softmax(-1, Kind::Float).view([2, 4, 8]);
        let kp = Vec::<f32>::try_from(spatial_moments(&p).reshape([-1])).unwrap();
        let (x, y) = ((2.0 * 6.0 + 1.0) / 8.0 - 1.0, (2.0 * 1.0 + 1.0) / 4.0 - 1.0);
        assert!(
            (kp[0] - x).abs() < 1e-4 && (kp[1] - y).abs() < 1e-4,
            "{kp:?}"
        );
        assert!(kp[2] < 0.01 && kp[3] < 0.01, "a peak has no spread: {kp:?}");
        // The flat map: centred, with the spread of a uniform grid
        // (sqrt(21/64) across 8 cells, sqrt(5/16) across 4).
        assert!(kp[4].abs() < 1e-5 && kp[5].abs() < 1e-5, "{kp:?}");
        assert!((kp[6] - (21.0f32 / 64.0).sqrt()).abs() < 1e-4, "{kp:?}");
        assert!((kp[7] - (5.0f32 / 16.0).sqrt()).abs() < 1e-4, "{kp:?}");
    }

    #[test]
    fn the_prefix_summary_starts_at_zero_and_moves_only_a_chunk_given_a_prefix() {
        let mut cfg = crate::presets::tiny();
        cfg.action_dit.keypoints = 0;
        cfg.action_dit.subtask_keypoints = 0;
        cfg.action_dit.global_condition = true;
        cfg.action_dit.prefix_summary = true;
        let vs = nn::VarStore::new(Device::Cpu);
        let dit = ActionDit::new(vs.root() / "action_dit", &cfg);
        let vars = vs.variables();
        let w = &vars[PREFIX_SUMMARY_WEIGHT];
        let (h, a) = dit.chunk_shape();
        assert_eq!(w.size(), [cfg.action_dit.dim as i64, 2 * a + 1]);
        assert_eq!(w.abs().sum(Kind::Float).double_value(&[]), 0.0);
        // Trained: N(0, 1/fan_in), so that the summary matters.
        tch::no_grad(|| {
            let mut w = w.shallow_clone();
            w.copy_(
                &(Tensor::randn(w.size(), (Kind::Float, Device::Cpu))
                    / ((2 * a + 1) as f64).sqrt()),
            );
        });
        let opts = (Kind::Float, Device::Cpu);
        let (b, n, c) = (
            2,
            cfg.tokens_per_frame() as i64,
            cfg.visual_encoder.latent_channels as i64,
        );
        let (l, dt) = (4, cfg.text_encoder.dim as i64);
        let latents = Tensor::randn([b, n, c], opts);
        let state = Tensor::randn([b, cfg.observation.state_dim as i64], opts);
        let subtask = TextEmbedding {
            tokens: Tensor::randn([b, l, dt], opts),
            mask: Tensor::ones([b, l], (Kind::Bool, Device::Cpu)),
            pooled: Tensor::randn([b, dt], opts),
        };
        let velocity = |given: Option<&GivenPrefix>| {
            let ctx = dit.prefill(&ActionConditioning {
                latents: &latents,
                features: None,
                state: &state,
                subtask: &subtask,
                foresight: None,
                given_prefix: given,
            });
            let x = Tensor::ones([b, h, a], opts) * 0.3;
            dit.velocity(&ctx, &x, &Tensor::full([b], 0.5, opts))
        };
        let plain = velocity(None);
        let lens = Tensor::from_slice(&[0i64, 0]);
        let nothing_given = GivenPrefix::from_lengths(Tensor::randn([b, h, a], opts), &lens);
        assert!(plain.equal(&velocity(Some(&nothing_given))));
        let lens = Tensor::from_slice(&[3i64, 5]);
        let given = GivenPrefix::from_lengths(Tensor::randn([b, h, a], opts), &lens);
        let moved = (velocity(Some(&given)) - &plain)
            .abs()
            .max()
            .double_value(&[]);
        assert!(moved > 1e-3, "the summary moved the velocity by {moved}");
    }
}
