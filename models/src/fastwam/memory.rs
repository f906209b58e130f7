//! The device memory plan of a Fast-WAM or AdaWAM model directory
//! ([`crate::memory_plan`]), from its shapes.
//!
//! | term | what |
//! |---|---|
//! | weights | every file's tensors (experts, router, VAE, umT5, Qwen3-VL) |
//! | reserved | the text reasoner's KV-cache group (`decode_slots` rows of `max_prompt_tokens + max_new_tokens` positions), one prompt's umT5 pass, one dream's VAE decode |
//! | fast row | the larger of the VAE encode and an action-only chunk: the context and both experts' cross-attention K/V over it, the video prefill's per-layer K/V with room for the action tokens, a block's peak |
//! | visual row | the same chunk over the current and the dreamed latent frames (`IDM_FRAMES`), the dream's latents |
//! | text row | one reasoner prefill of `max_prompt_tokens` (or its views through the vision tower) |
//! | per session | the cached umT5 embeddings of its task and of its subtask in force (the prompt cache holds two per session) |
//!
//! Rows waiting between stages hold only their latent and state (kilobytes):
//! they are not counted.

use tch::Kind;

use super::layout::Layout;
use super::model::{FastWamConfig, PipelineConfig, IDM_FRAMES};
use super::text_encoder::TextEncoderConfig;
use super::text_reasoner::TextReasonerConfig;
use super::vae::VaeConfig;
use crate::memory_plan::MemoryPlan;
use crate::qwen3_vl::{ImageProcessorConfig, KvCache, Qwen3VlConfig};

/// The text reasoner's shapes, for [`plan`].
#[derive(Debug, Clone, Copy)]
pub struct ReasonerShapes<'a> {
    /// Qwen3-VL's config.
    pub model: &'a Qwen3VlConfig,
    /// The `adawam.text_reasoner` settings.
    pub reasoner: &'a TextReasonerConfig,
    /// Views per prompt (the layout's cameras).
    pub views: i64,
    /// The vision tower's patches for one view.
    pub patches_per_view: i64,
}

impl<'a> ReasonerShapes<'a> {
    /// The shapes of a reasoner whose processor is `image`, prompted with
    /// the views of `layout`: the most patches any view makes (a view the
    /// processor refuses counts as the whole prompt's budget,
    /// `max_prompt_tokens · merge²`).
    pub fn for_layout(
        model: &'a Qwen3VlConfig,
        reasoner: &'a TextReasonerConfig,
        image: &ImageProcessorConfig,
        layout: Layout,
    ) -> Self {
        let bound = reasoner.max_prompt_tokens as i64 * image.merge_size * image.merge_size;
        let views = layout.views();
        let patches_per_view = views
            .iter()
            .map(|v| {
                image
                    .patches(i64::from(v.size.0), i64::from(v.size.1))
                    .unwrap_or(bound)
            })
            .max()
            .unwrap_or(0);
        ReasonerShapes {
            model,
            reasoner,
            views: views.len() as i64,
            patches_per_view,
        }
    }
}

/// The observation side's shapes, for [`plan`].
#[derive(Debug, Clone, Copy)]
pub struct PipelineShapes<'a> {
    /// The embodiment (its canvas).
    pub layout: Layout,
    /// umT5.
    pub text_encoder: &'a TextEncoderConfig,
    /// The VAE.
    pub vae: &'a VaeConfig,
}

impl<'a> From<&'a PipelineConfig> for PipelineShapes<'a> {
    fn from(p: &'a PipelineConfig) -> Self {
        PipelineShapes {
            layout: p.layout,
            text_encoder: &p.text_encoder,
            vae: &p.vae,
        }
    }
}

/// The plan of a model with `weights` bytes of weights, run in `kind`.
pub fn plan(
    config: &FastWamConfig,
    pipeline: PipelineShapes<'_>,
    reasoner: Option<ReasonerShapes<'_>>,
    weights: u64,
    kind: Kind,
) -> MemoryPlan {
    let elt = kind.elt_size_in_bytes() as u64;
    let te = pipeline.text_encoder;
    let (v, a, vae) = (&config.video_dit, &config.action_dit, pipeline.vae);
    let context = te.max_len + 1; // the text tokens and the proprio token
    let (ch, cw) = pipeline.layout.canvas();
    let (ch, cw) = (i64::from(ch), i64::from(cw));
    let stride = vae.spatial_stride();
    let [_, ph, pw] = v.patch_size;
    let (lh, lw) = (ch / stride, cw / stride);
    let per_frame = (lh / ph.max(1)) * (lw / pw.max(1));
    let horizon = config.action_horizon;
    let v_attn = v.num_heads * v.attn_head_dim;
    let a_attn = a.num_heads * a.attn_head_dim;
    let context_kv = 2 * context * (v.num_layers * v_attn + a.num_layers * a_attn);
    let chunk = |frames: i64| {
        let tokens = per_frame * frames;
        let video_cache = v.num_layers * 2 * (tokens + horizon) * v_attn;
        let video_block = super::layers::block_activation_elements(
            tokens,
            v.hidden_dim,
            v_attn,
            v.ffn_dim,
            v.num_heads,
            tokens,
            context,
        );
        let action_block = super::layers::block_activation_elements(
            horizon,
            a.hidden_dim,
            a_attn,
            a.ffn_dim,
            a.num_heads,
            tokens + horizon,
            context,
        );
        // The latents being denoised, their velocity and the clean first frame.
        let latents = 3 * v.in_dim * frames * lh * lw;
        context * config.text_dim
            + context_kv
            + video_cache
            + video_block.max(action_block)
            + latents
    };
    let e = |elements: i64| elements.max(0) as u64 * elt;
    let fast_row = e(vae.encode_activation_elements(ch, cw).max(chunk(1)));
    let visual_row = e(chunk(IDM_FRAMES));
    let mut reserved =
        e(te.encode_activation_elements()) + e(vae.decode_activation_elements(ch, cw));
    let (mut text_row, mut text_rows) = (0, None);
    if let Some(r) = reasoner {
        let c = r.reasoner;
        let positions = (c.max_prompt_tokens + c.max_new_tokens) as i64;
        reserved += KvCache::bytes(&r.model.text_config, c.decode_slots as i64, positions, kind);
        text_row = e(r.model.prefill_activation_elements(
            c.max_prompt_tokens as i64,
            r.views,
            r.patches_per_view,
        ));
        text_rows = Some(c.decode_slots);
    }
    MemoryPlan {
        weights,
        reserved,
        fast_row,
        visual_row,
        text_row,
        text_rows,
        // Each cache entry is the embedding [max_len, text_dim] and its average [text_dim].
        per_session: 2 * e((te.max_len + 1) * config.text_dim),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_real_configuration_counts_its_caches_sessions_and_dreamed_frames() {
        let config = FastWamConfig::libero();
        let (te, vae) = (TextEncoderConfig::umt5_xxl(), VaeConfig::wan22());
        let q = Qwen3VlConfig::qwen3_vl_4b();
        let reasoner = TextReasonerConfig::default();
        let image = ImageProcessorConfig::qwen3_vl();
        let patches = image.patches(224, 224).expect("a view");
        assert_eq!(
            patches, 256,
            "a 224×224 view becomes 256×256: 16×16 patches"
        );
        let libero = ReasonerShapes::for_layout(&q, &reasoner, &image, Layout::Libero);
        assert_eq!((libero.views, libero.patches_per_view), (2, patches));
        let shapes = |layout| PipelineShapes {
            layout,
            text_encoder: &te,
            vae: &vae,
        };
        let with = plan(
            &config,
            shapes(Layout::Libero),
            Some(libero),
            1,
            Kind::BFloat16,
        );
        let without = plan(&config, shapes(Layout::Libero), None, 1, Kind::BFloat16);
        // Two cached embeddings of 128 + 1 rows × 4096 in bf16 per session.
        assert_eq!(with.per_session, 2 * 129 * 4096 * 2);
        // One KV group: 36 layers × K and V × 8 heads × 128 × 32 rows × 536 positions.
        assert_eq!(
            with.reserved - without.reserved,
            36 * 2 * 8 * 128 * 32 * 536 * 2
        );
        assert_eq!((with.text_rows, without.text_rows), (Some(32), None));
        assert!(with.text_row > 0 && without.text_row == 0);
        // A visual row caches the K/V of two more latent frames (98 tokens
        // each on LIBERO) in all 30 video layers, besides its larger block.
        let extra = 30 * 2 * (2 * 98) * 3072 * 2;
        assert!(
            with.visual_row >= with.fast_row + extra,
            "{} < {} + {extra}",
            with.visual_row,
            with.fast_row
        );
        // RoboTwin's canvas has 120 tokens a frame: more per row.
        let robotwin = plan(&config, shapes(Layout::Robotwin), None, 1, Kind::BFloat16);
        assert!(robotwin.visual_row > without.visual_row);
        // f32 doubles every per-row and per-session term.
        let f32 = plan(&config, shapes(Layout::Libero), None, 1, Kind::Float);
        assert_eq!(f32.per_session, 2 * without.per_session);
        assert_eq!(f32.visual_row, 2 * without.visual_row);
    }
}
