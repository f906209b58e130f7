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
//!
//! [`TextReasoner::generate`] decodes one batch start to end. [`Decode`] is
//! the same greedy decode with iteration-level batching: rows join between
//! tokens ([`TextReasoner::join`]), each with its own KV cache and position,
//! and leave when done ([`TextReasoner::advance`]); a row's tokens equal
//! its `generate` alone.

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

    /// Greedy batched decode. Returns each sample's ids, without BOS/EOS:
    /// one [`Decode`] that all rows join at once, run to its end.
    pub fn generate(&self, input: &ReasonerInput<'_>) -> Result<Vec<Vec<i64>>, tch::TchError> {
        let mut decode = Decode::default();
        self.join(&mut decode, input)?;
        while decode.active() > 0 {
            self.advance(&mut decode)?;
        }
        Ok(decode.rows.into_iter().map(|r| r.out).collect())
    }
}

/// One row of a [`Decode`].
#[derive(Debug)]
struct DecodeRow {
    /// Per layer, this row's keys and values `[1, H, P + fed - 1, dh]`.
    cache: Vec<KeyValue>,
    /// Validity of each cached key `[1, P + fed - 1]`.
    valid: Tensor,
    /// The next token to take (already chosen).
    next: i64,
    /// Tokens taken so far.
    fed: i64,
    /// The ids written, without BOS/EOS.
    out: Vec<i64>,
    done: bool,
    /// Done at `max_new` tokens, with no EOS.
    cut: bool,
}

/// A greedy decode in flight, whose rows join between tokens and leave
/// when done (continuous batching). Row indices are in join order.
#[derive(Debug, Default)]
pub struct Decode {
    rows: Vec<DecodeRow>,
}

impl Decode {
    /// Rows still decoding.
    pub fn active(&self) -> usize {
        self.rows.iter().filter(|r| !r.done).count()
    }

    /// Rows that ever joined.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// True when no row ever joined.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Whether row `i` is done (or never joined).
    pub fn is_done(&self, i: usize) -> bool {
        self.rows.get(i).is_none_or(|r| r.done)
    }

    /// The ids row `i` wrote (complete once it is done).
    pub fn output(&self, i: usize) -> Option<&[i64]> {
        self.rows.get(i).map(|r| r.out.as_slice())
    }

    /// Row `i` finished at the token limit without EOS.
    pub fn cut(&self, i: usize) -> bool {
        self.rows.get(i).is_some_and(|r| r.cut)
    }
}

impl TextReasoner {
    /// Prefills `input`'s rows and chooses their first tokens: they join
    /// `decode` at the next indices, in order.
    pub fn join(
        &self,
        decode: &mut Decode,
        input: &ReasonerInput<'_>,
    ) -> Result<(), tch::TchError> {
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
        let next = self
            .generation_logits(&h.narrow(1, self.prefix_len - 1, 1))
            .argmax(-1, false);
        let next = Vec::<i64>::try_from(next.reshape([-1]).to_device(Device::Cpu))?;
        for (i, &next) in next.iter().enumerate() {
            let i = i as i64;
            decode.rows.push(DecodeRow {
                cache: cache
                    .iter()
                    .map(|kv| KeyValue {
                        k: kv.k.narrow(0, i, 1),
                        v: kv.v.narrow(0, i, 1),
                    })
                    .collect(),
                valid: valid.narrow(0, i, 1),
                next,
                fed: 0,
                out: Vec::new(),
                done: false,
                cut: false,
            });
        }
        debug_assert_eq!(next.len() as i64, b);
        Ok(())
    }

    /// Takes one token for every active row, and chooses the next token of
    /// the rows still going, in one batched forward over their caches
    /// (padded to the longest, the padding masked). Returns the indices of
    /// the rows that finished.
    pub fn advance(&self, decode: &mut Decode) -> Result<Vec<usize>, tch::TchError> {
        let mut finished = Vec::new();
        let mut going = Vec::new();
        for (i, r) in decode.rows.iter_mut().enumerate() {
            if r.done {
                continue;
            }
            if r.next == self.eos {
                r.done = true;
            } else {
                r.out.push(r.next);
                r.fed += 1;
                r.done = r.fed == self.max_new;
                r.cut = r.done;
            }
            if r.done {
                finished.push(i);
            } else {
                going.push(i);
            }
        }
        if going.is_empty() {
            return Ok(finished);
        }
        let rows: Vec<&DecodeRow> = going.iter().map(|&i| &decode.rows[i]).collect();
        let device = rows[0].valid.device();
        let longest = rows.iter().map(|r| r.valid.size()[1]).max().unwrap_or(0);
        let pad = |t: &Tensor, dim: usize| -> Tensor {
            let mut shape = t.size();
            let missing = longest - shape[dim];
            if missing == 0 {
                return t.shallow_clone();
            }
            shape[dim] = missing;
            Tensor::cat(
                &[t, &Tensor::zeros(shape.as_slice(), (t.kind(), device))],
                dim as i64,
            )
        };
        let n = rows.len() as i64;
        let tokens: Vec<i64> = rows.iter().map(|r| r.next).collect();
        let positions: Vec<i64> = rows.iter().map(|r| self.prefix_len + r.fed - 1).collect();
        let tokens = Tensor::from_slice(&tokens).view([n, 1]).to_device(device);
        let positions = Tensor::from_slice(&positions).to_device(device);
        let valid = Tensor::cat(
            &[
                Tensor::cat(
                    &rows.iter().map(|r| pad(&r.valid, 1)).collect::<Vec<_>>(),
                    0,
                ),
                Tensor::ones([n, 1], (Kind::Bool, device)),
            ],
            1,
        );
        let km = crate::nn::key_mask(&valid);
        let mut h = self.embed.forward(&tokens) + self.pos.index_select(0, &positions).unsqueeze(1);
        let mut own = Vec::with_capacity(self.blocks.len());
        for (l, blk) in self.blocks.iter().enumerate() {
            let kv = KeyValue {
                k: Tensor::cat(
                    &rows
                        .iter()
                        .map(|r| pad(&r.cache[l].k, 2))
                        .collect::<Vec<_>>(),
                    0,
                ),
                v: Tensor::cat(
                    &rows
                        .iter()
                        .map(|r| pad(&r.cache[l].v, 2))
                        .collect::<Vec<_>>(),
                    0,
                ),
            };
            let (o, new) = blk.forward(&h, Some(&kv), Some(&km));
            h = o;
            own.push(new);
        }
        let next = self.generation_logits(&h).argmax(-1, false);
        let next = Vec::<i64>::try_from(next.reshape([-1]).to_device(Device::Cpu))?;
        for (j, &i) in going.iter().enumerate() {
            let j = j as i64;
            let r = &mut decode.rows[i];
            for (l, kv) in own.iter().enumerate() {
                r.cache[l] = r.cache[l].cat(&KeyValue {
                    k: kv.k.narrow(0, j, 1),
                    v: kv.v.narrow(0, j, 1),
                });
            }
            r.valid = Tensor::cat(&[&r.valid, &Tensor::ones([1, 1], (Kind::Bool, device))], 1);
            r.next = next[j as usize];
        }
        Ok(finished)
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
