//! The action expert (`mot.mixtures.action.*`): Fast-WAM's 1B ActionDiT.
//!
//! Width 1024 with the video expert's attention shape (24 heads × 128), FFN
//! 4096, 1-D RoPE over the H action tokens, one modulation per sample (every
//! token of a chunk shares the flow time), a plain linear head. The action
//! tokens have no positional embedding beyond RoPE.

use serde::{Deserialize, Serialize};
use tch::Tensor;

use super::layers::{ContextEmbedding, Linear, TimeEmbedding, WanBlock};
use super::video_dit::VideoDitConfig;
use crate::error::ConfigError;
use crate::tensor_source::TensorSource;

/// `action_dit` in a Fast-WAM `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionDitConfig {
    /// Action width (7 on LIBERO, 14 on RoboTwin).
    pub action_dim: i64,
    /// Token width (1024).
    pub hidden_dim: i64,
    /// Feed-forward width (4096).
    pub ffn_dim: i64,
    /// Sinusoid width of the timestep embedding (256).
    pub freq_dim: i64,
    /// Attention heads: must equal the video expert's.
    pub num_heads: i64,
    /// Width of one head: must equal the video expert's.
    pub attn_head_dim: i64,
    /// Blocks: must equal the video expert's.
    pub num_layers: i64,
    /// Norm epsilon (1e-6).
    pub eps: f64,
}

impl ActionDitConfig {
    /// Fast-WAM's action expert for `action_dim` actions.
    pub fn fastwam_1b(action_dim: i64) -> Self {
        ActionDitConfig {
            action_dim,
            hidden_dim: 1024,
            ffn_dim: 4096,
            freq_dim: 256,
            num_heads: 24,
            attn_head_dim: 128,
            num_layers: 30,
            eps: 1e-6,
        }
    }

    /// Checks the fields, and that the attention matches the video expert's
    /// layer for layer (the mixture shares one attention per layer).
    pub fn validate(&self, video: &VideoDitConfig) -> Result<(), ConfigError> {
        let f = |name: &str| format!("action_dit.{name}");
        super::at_least_one(
            "action_dit",
            &[
                ("action_dim", self.action_dim),
                ("hidden_dim", self.hidden_dim),
                ("ffn_dim", self.ffn_dim),
            ],
        )?;
        super::check_time_and_eps("action_dit", self.freq_dim, self.eps)?;
        for (name, mine, theirs) in [
            ("num_heads", self.num_heads, video.num_heads),
            ("attn_head_dim", self.attn_head_dim, video.attn_head_dim),
            ("num_layers", self.num_layers, video.num_layers),
        ] {
            if mine != theirs {
                return Err(ConfigError::invalid(
                    f(name),
                    format!("{mine} differs from video_dit.{name} = {theirs}: the mixture of transformers shares each layer's attention"),
                ));
            }
        }
        Ok(())
    }
}

/// The action expert.
#[derive(Debug)]
pub struct ActionDit {
    config: ActionDitConfig,
    action_encoder: Linear,
    context: ContextEmbedding,
    time: TimeEmbedding,
    blocks: Vec<WanBlock>,
    head: Linear,
}

impl ActionDit {
    /// Takes every tensor of the expert under the source's current prefix.
    pub fn take(src: &mut TensorSource, config: &ActionDitConfig, text_dim: i64) -> Self {
        let c = config;
        let d = c.hidden_dim;
        let heads = super::layers::Heads {
            heads: c.num_heads,
            head_dim: c.attn_head_dim,
        };
        ActionDit {
            action_encoder: Linear::take(src, "action_encoder", c.action_dim, d),
            context: ContextEmbedding::take(src, text_dim, d),
            time: TimeEmbedding::take(src, c.freq_dim, d),
            blocks: (0..c.num_layers)
                .map(|i| {
                    src.scoped("blocks", |s| {
                        s.scoped(i, |s| WanBlock::take(s, d, c.ffn_dim, heads, c.eps))
                    })
                })
                .collect(),
            head: Linear::take(src, "head", d, c.action_dim),
            config: config.clone(),
        }
    }

    /// The config it was built from.
    pub fn config(&self) -> &ActionDitConfig {
        &self.config
    }

    /// The blocks, for the mixture-of-transformers attention.
    pub fn blocks(&self) -> &[WanBlock] {
        &self.blocks
    }

    /// Noisy actions `[B, H, A]` → tokens `[B, H, D]`.
    pub fn encode(&self, actions: &Tensor) -> Tensor {
        self.action_encoder.forward(actions)
    }

    /// The context `[B, Lc, text_dim]` embedded to the expert's width.
    pub fn embed_context(&self, ctx: &Tensor) -> Tensor {
        self.context.forward(ctx)
    }

    /// One modulation per sample: timesteps `[B]` → `t_mod [B, 6, D]`.
    pub fn time(&self, timestep: &Tensor) -> Tensor {
        self.time.forward(timestep).1
    }

    /// Tokens `[B, H, D]` → velocity `[B, H, A]`.
    pub fn head(&self, x: &Tensor) -> Tensor {
        self.head.forward(x)
    }
}
