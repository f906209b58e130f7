//! Text embeddings: e_l for the task instruction and e_c for the subtask.
//!
//! A small bidirectional transformer over `[BOS, tokens…]` (padded to
//! `text_encoder.max_len`). It yields per-token embeddings, which the DiTs
//! cross-attend to, and a masked mean, which the router and the adaLN
//! conditioning read.

use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::config::ModelConfig;
use crate::nn::{key_mask, layer_norm, table, TransformerBlock};

/// Embedded text, batch-first.
#[derive(Debug)]
pub struct TextEmbedding {
    /// Per-token embeddings `[B, L, D]`.
    pub tokens: Tensor,
    /// Validity mask `[B, L]` (bool).
    pub mask: Tensor,
    /// Masked mean `[B, D]`.
    pub pooled: Tensor,
}

impl TextEmbedding {
    /// Concatenates batch-1 (or any) embeddings along the batch axis.
    pub fn stack(rows: &[&TextEmbedding]) -> TextEmbedding {
        let cat = |f: fn(&TextEmbedding) -> &Tensor| {
            Tensor::cat(&rows.iter().map(|r| f(r)).collect::<Vec<_>>(), 0)
        };
        TextEmbedding {
            tokens: cat(|r| &r.tokens),
            mask: cat(|r| &r.mask),
            pooled: cat(|r| &r.pooled),
        }
    }

    /// Row `i` as a batch-1 embedding.
    pub fn row(&self, i: i64) -> TextEmbedding {
        TextEmbedding {
            tokens: self.tokens.narrow(0, i, 1),
            mask: self.mask.narrow(0, i, 1),
            pooled: self.pooled.narrow(0, i, 1),
        }
    }

    /// A shallow copy (tensors share storage).
    pub fn shallow_clone(&self) -> TextEmbedding {
        TextEmbedding {
            tokens: self.tokens.shallow_clone(),
            mask: self.mask.shallow_clone(),
            pooled: self.pooled.shallow_clone(),
        }
    }
}

/// The text encoder.
#[derive(Debug)]
pub struct TextEncoder {
    embed: nn::Embedding,
    pos: Tensor,
    blocks: Vec<TransformerBlock>,
    norm: nn::LayerNorm,
}

impl TextEncoder {
    /// Builds it under `vs` (`embed`, `pos`, `blocks.{i}`, `norm`).
    pub fn new(vs: nn::Path<'_>, cfg: &ModelConfig) -> Self {
        let te = &cfg.text_encoder;
        let d = te.dim as i64;
        TextEncoder {
            embed: nn::embedding(&vs / "embed", cfg.vocab.size as i64, d, Default::default()),
            pos: table(&vs, "pos", te.max_len as i64, d),
            blocks: (0..te.layers)
                .map(|i| TransformerBlock::new(&vs / "blocks" / i, d, te.heads as i64, 4 * d))
                .collect(),
            norm: layer_norm(&vs / "norm", d),
        }
    }

    /// Embeds padded ids `[B, L]` with validity mask `[B, L]`.
    pub fn forward(&self, ids: &Tensor, mask: &Tensor) -> TextEmbedding {
        let l = ids.size()[1];
        let mut x = self.embed.forward(ids) + self.pos.narrow(0, 0, l).unsqueeze(0);
        let km = key_mask(mask);
        for b in &self.blocks {
            x = b.forward(&x, None, Some(&km)).0;
        }
        let x = self.norm.forward(&x);
        let m = mask.to_kind(x.kind()).unsqueeze(-1);
        let pooled = (&x * &m).sum_dim_intlist(1, false, None)
            / m.sum_dim_intlist(1, false, None).clamp_min(1.0);
        TextEmbedding {
            tokens: x,
            mask: mask.shallow_clone(),
            pooled,
        }
    }

    /// Embeds several padded id rows (from [`crate::tokenizer::TextTokenizer::padded`]).
    pub fn embed_rows(&self, rows: &[(Vec<i64>, Vec<bool>)], device: Device) -> TextEmbedding {
        let b = rows.len() as i64;
        let l = rows.first().map(|r| r.0.len()).unwrap_or(0) as i64;
        let ids: Vec<i64> = rows.iter().flat_map(|r| r.0.iter().copied()).collect();
        let mask: Vec<bool> = rows.iter().flat_map(|r| r.1.iter().copied()).collect();
        let ids = Tensor::from_slice(&ids).view([b, l]).to_device(device);
        let mask = Tensor::from_slice(&mask)
            .view([b, l])
            .to_kind(Kind::Bool)
            .to_device(device);
        self.forward(&ids, &mask)
    }
}
