//! Text Reasoning Module V_ω: a compact causal decoder that writes the next
//! subtask instruction, conditioned on the visual tokens of z_≤t and on the
//! task instruction l.
//!
//! Sequence layout (fixed length, so a batch needs no ragged handling):
//!
//! ```text
//! [ z_t tokens (N) | pooled z_{t-T+1..t} (T) | task [BOS, ids, PAD…] (L) | BOS | subtask tokens… ]
//!   └──────────────────────── prefix, P = N + T + L + 1 ────────────────────┘
//! ```
//!
//! Padding positions are masked out as keys. Decoding is greedy, batched
//! over every sample whose `<TR>` fired, with a per-layer KV cache, and stops
//! at EOS or after `max_new_tokens`. The output head is tied to the token
//! embedding.

use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::config::ModelConfig;
use crate::nn::{layer_norm, table, KeyValue, TransformerBlock};

/// Inputs of one batched decode.
#[derive(Debug)]
pub struct ReasonerInput<'a> {
    /// Current latent tokens z_t `[B, N, C]`.
    pub latents: &'a Tensor,
    /// Per-frame pooled history `[B, T, C]` (z_{t-T+1..t}).
    pub history: &'a Tensor,
    /// Validity of each history frame `[B, T]` (bool).
    pub history_mask: &'a Tensor,
    /// Padded task ids `[B, L]` (int64).
    pub task_ids: &'a Tensor,
    /// Task validity `[B, L]` (bool).
    pub task_mask: &'a Tensor,
}

/// The decoder.
#[derive(Debug)]
pub struct TextReasoner {
    visual_proj: nn::Linear,
    embed: nn::Embedding,
    pos: Tensor,
    blocks: Vec<TransformerBlock>,
    norm: nn::LayerNorm,
    prefix_len: i64,
    max_new: i64,
    bos: i64,
    eos: i64,
    banned: Tensor,
}

/// Token ids the decoder may emit: the tokenizer's ids except PAD and BOS.
#[derive(Debug, Clone, Copy)]
pub struct TokenIds {
    /// Padding id (never generated).
    pub pad: i64,
    /// Begin-of-sequence id (never generated).
    pub bos: i64,
    /// End-of-sequence id.
    pub eos: i64,
    /// The tokenizer's vocabulary size; rows of the embedding past it are never generated.
    pub used_vocab: i64,
}

impl TextReasoner {
    /// Builds it under `vs` (`visual_proj`, `embed`, `pos`, `blocks.{i}`, `norm`).
    pub fn new(vs: nn::Path<'_>, cfg: &ModelConfig, ids: TokenIds) -> Self {
        let tr = &cfg.text_reasoner;
        let d = tr.dim as i64;
        let prefix_len =
            (cfg.tokens_per_frame() + cfg.video_dit.history_frames + cfg.text_encoder.max_len + 1)
                as i64;
        let max_new = tr.max_new_tokens as i64;
        let vocab = cfg.vocab.size as i64;
        let banned = Tensor::arange(vocab, (Kind::Int64, vs.device())).ge(ids.used_vocab);
        let _ = banned.get(ids.pad).fill_(1);
        let _ = banned.get(ids.bos).fill_(1);
        TextReasoner {
            visual_proj: nn::linear(
                &vs / "visual_proj",
                cfg.visual_encoder.latent_channels as i64,
                d,
                Default::default(),
            ),
            embed: nn::embedding(&vs / "embed", cfg.vocab.size as i64, d, Default::default()),
            pos: table(&vs, "pos", prefix_len + max_new, d),
            blocks: (0..tr.layers)
                .map(|i| {
                    TransformerBlock::new(&vs / "blocks" / i, d, tr.heads as i64, tr.mlp_dim as i64)
                })
                .collect(),
            norm: layer_norm(&vs / "norm", d),
            prefix_len,
            max_new,
            bos: ids.bos,
            eos: ids.eos,
            banned,
        }
    }

    fn logits(&self, h: &Tensor) -> Tensor {
        self.norm.forward(h).matmul(&self.embed.ws.transpose(0, 1))
    }

    /// Logits with the never-generated ids masked out.
    fn generation_logits(&self, h: &Tensor) -> Tensor {
        self.logits(h).masked_fill(&self.banned, f64::NEG_INFINITY)
    }

    fn prefix(&self, input: &ReasonerInput<'_>) -> (Tensor, Tensor) {
        let b = input.latents.size()[0];
        let device = input.latents.device();
        let n = input.latents.size()[1];
        let bos = Tensor::full([b, 1], self.bos, (Kind::Int64, device));
        let x = Tensor::cat(
            &[
                self.visual_proj.forward(input.latents),
                self.visual_proj.forward(input.history),
                self.embed.forward(input.task_ids),
                self.embed.forward(&bos),
            ],
            1,
        );
        let x = x + self.pos.narrow(0, 0, self.prefix_len).unsqueeze(0);
        let valid = Tensor::cat(
            &[
                Tensor::ones([b, n], (Kind::Bool, device)),
                input.history_mask.shallow_clone(),
                input.task_mask.shallow_clone(),
                Tensor::ones([b, 1], (Kind::Bool, device)),
            ],
            1,
        );
        (x, valid)
    }

    /// Teacher-forced logits for training: `targets` `[B, S]` are the subtask
    /// ids fed after BOS. Returns logits `[B, S + 1, vocab]` predicting
    /// `targets[0..S]` and then EOS.
    pub fn forward_teacher(&self, input: &ReasonerInput<'_>, targets: &Tensor) -> Tensor {
        let (x, valid) = self.prefix(input);
        let s = targets.size()[1];
        let b = x.size()[0];
        let device = x.device();
        let t = self.embed.forward(targets) + self.pos.narrow(0, self.prefix_len, s).unsqueeze(0);
        let x = Tensor::cat(&[x, t], 1);
        let total = self.prefix_len + s;
        let valid = Tensor::cat(&[valid, Tensor::ones([b, s], (Kind::Bool, device))], 1);
        let mask = causal_mask(&valid, total, device);
        let mut h = x;
        for blk in &self.blocks {
            h = blk.forward(&h, None, Some(&mask)).0;
        }
        self.logits(&h.narrow(1, self.prefix_len - 1, s + 1))
    }

    /// Greedy batched decode. Returns each sample's ids, without BOS/EOS.
    pub fn generate(&self, input: &ReasonerInput<'_>) -> Result<Vec<Vec<i64>>, tch::TchError> {
        let (x, valid) = self.prefix(input);
        let b = x.size()[0];
        let device = x.device();
        let mask = causal_mask(&valid, self.prefix_len, device);
        let mut cache: Vec<KeyValue> = Vec::with_capacity(self.blocks.len());
        let mut h = x;
        for blk in &self.blocks {
            let (out, kv) = blk.forward(&h, None, Some(&mask));
            h = out;
            cache.push(kv);
        }
        let mut key_valid = valid;
        let mut next = self
            .generation_logits(&h.narrow(1, self.prefix_len - 1, 1))
            .argmax(-1, false); // [B, 1]
        let mut out: Vec<Vec<i64>> = vec![Vec::new(); b as usize];
        let mut done = vec![false; b as usize];
        for step in 0..self.max_new {
            let ids = Vec::<i64>::try_from(next.reshape([-1]).to_device(Device::Cpu))?;
            for (i, &id) in ids.iter().enumerate() {
                if done[i] {
                    continue;
                }
                if id == self.eos {
                    done[i] = true;
                } else {
                    out[i].push(id);
                }
            }
            if done.iter().all(|&d| d) || step + 1 == self.max_new {
                break;
            }
            let mut h = self.embed.forward(&next)
                + self.pos.narrow(0, self.prefix_len + step, 1).unsqueeze(0);
            key_valid = Tensor::cat(&[key_valid, Tensor::ones([b, 1], (Kind::Bool, device))], 1);
            let km = crate::nn::key_mask(&key_valid);
            for (blk, kv) in self.blocks.iter().zip(cache.iter_mut()) {
                let (o, own) = blk.forward(&h, Some(kv), Some(&km));
                h = o;
                *kv = kv.cat(&own);
            }
            next = self.generation_logits(&h).argmax(-1, false);
        }
        Ok(out)
    }
}

/// Causal mask combined with key validity: `[B, 1, L, L]`, true where query
/// `i` may attend key `j` (`j ≤ i` and `j` valid).
fn causal_mask(valid: &Tensor, len: i64, device: Device) -> Tensor {
    let causal = Tensor::ones([len, len], (Kind::Bool, device)).tril(0);
    causal
        .unsqueeze(0)
        .unsqueeze(0)
        .logical_and(&crate::nn::key_mask(valid))
}
