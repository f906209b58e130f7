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
//! With `text_reasoner.copy` the output is a pointer-generator (See, Liu
//! and Manning, 2017): a copy attention from the normed hidden state h over
//! the normed final hidden states of the task's tokens (the copy sources:
//! valid, never-generated ids and EOS excluded) and a gate g = σ(w·h + b)
//! mix two distributions,
//!
//! ```text
//! p(w) = g · softmax(logits, instruction words and banned ids masked)(w)
//!      + (1 − g) · Σ_{i : task_i = w} softmax_i(score_i)
//! ```
//!
//! so a word of the instruction (an object's name) can only be written by
//! copying it from the instruction, wherever it stands there: a pair of
//! objects never seen together is named as well as a seen one. The copy
//! scores carry a learned copy-next bonus β (`copy_next`) on every task
//! position right after one that holds the token just fed, so a colour
//! copied from one object is followed by that object's shape:
//!
//! ```text
//! score_i = W_q h · k_i / √d + β · [task_{i−1} = fed token]
//! ```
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
    /// The pointer-generator's copy half (`text_reasoner.copy`).
    copy: Option<CopyHead>,
    /// Where the task's tokens start in the prefix (N + T).
    task_start: i64,
    /// The task's padded length L.
    task_len: i64,
}

/// The copy half of the pointer-generator output: the query projection of
/// the copy attention (`copy_query`), the gate between generating and
/// copying (`copy_gate`), and the weight of the copy-next bonus
/// (`copy_next`, a scalar).
#[derive(Debug)]
struct CopyHead {
    query: nn::Linear,
    gate: nn::Linear,
    next: Tensor,
}

/// What a copy may take, per row: the task tokens' normed final hidden
/// states, their ids, which of them may be copied, and the ids that can
/// therefore only be copied. Made once per prefill, read at every token.
#[derive(Debug)]
struct CopySource {
    /// `[B, L, d]`.
    keys: Tensor,
    /// `[B, L]` (int64).
    ids: Tensor,
    /// `[B, L]` (bool): a valid task token that is neither banned nor EOS.
    valid: Tensor,
    /// `[B, 1, vocab]` (bool): the ids of the copyable task tokens, which
    /// the generating half never writes.
    in_task: Tensor,
}

impl CopySource {
    fn row(&self, i: i64) -> CopySource {
        CopySource {
            keys: self.keys.narrow(0, i, 1),
            ids: self.ids.narrow(0, i, 1),
            valid: self.valid.narrow(0, i, 1),
            in_task: self.in_task.narrow(0, i, 1),
        }
    }

    fn cat(rows: &[&CopySource]) -> CopySource {
        let part = |f: fn(&CopySource) -> &Tensor| {
            Tensor::cat(&rows.iter().map(|r| f(r)).collect::<Vec<_>>(), 0)
        };
        CopySource {
            keys: part(|r| &r.keys),
            ids: part(|r| &r.ids),
            valid: part(|r| &r.valid),
            in_task: part(|r| &r.in_task),
        }
    }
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
    /// Builds it under `vs` (`visual_proj`, `embed`, `pos`, `blocks.{i}`,
    /// `norm`, and with `text_reasoner.copy` `copy_query`, `copy_gate` and
    /// `copy_next`).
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
        let copy = tr.copy.then(|| CopyHead {
            query: nn::linear(&vs / "copy_query", d, d, Default::default()),
            gate: nn::linear(&vs / "copy_gate", d, 1, Default::default()),
            next: vs.var("copy_next", &[1], nn::Init::Const(1.0)),
        });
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
            copy,
            task_start: (cfg.tokens_per_frame() + cfg.video_dit.history_frames) as i64,
            task_len: cfg.text_encoder.max_len as i64,
        }
    }

    /// Which task positions may be copied `[B, L]`: valid, neither banned
    /// nor EOS.
    fn copyable(&self, input: &ReasonerInput<'_>) -> Tensor {
        let ids = input.task_ids;
        let banned = self
            .banned
            .index_select(0, &ids.reshape([-1]))
            .view_as(ids)
            .logical_or(&ids.eq(self.eos));
        input.task_mask.logical_and(&banned.logical_not())
    }

    /// The copy sources of a prefix whose final hidden states are `h`
    /// `[B, ≥ P, d]`; none without the copy head.
    fn copy_source(&self, h: &Tensor, input: &ReasonerInput<'_>) -> Option<CopySource> {
        self.copy.as_ref()?;
        let ids = input.task_ids;
        let valid = self.copyable(input);
        let in_task = Tensor::zeros(
            [ids.size()[0], self.banned.size()[0]],
            (Kind::Int64, ids.device()),
        )
        .scatter_add(1, ids, &valid.to_kind(Kind::Int64))
        .gt(0)
        .unsqueeze(1);
        Some(CopySource {
            keys: self
                .norm
                .forward(&h.narrow(1, self.task_start, self.task_len)),
            ids: ids.shallow_clone(),
            valid,
            in_task,
        })
    }

    /// Where the fed tokens `fed` `[B, S]` could have been copied from,
    /// shifted one place on: `[B, S, L]`, 1 at each task position right
    /// after a copyable position that holds the fed id.
    fn after_fed(fed: &Tensor, src: &CopySource) -> Tensor {
        let hits = fed
            .unsqueeze(-1)
            .eq_tensor(&src.ids.unsqueeze(1))
            .logical_and(&src.valid.unsqueeze(1))
            .to_kind(Kind::Float); // [B, S, L]
        let l = hits.size()[2];
        Tensor::cat(
            &[
                Tensor::zeros_like(&hits.narrow(2, 0, 1)),
                hits.narrow(2, 0, l - 1),
            ],
            2,
        )
    }

    /// Scores of the next token after the hidden states `h` `[B, S, d]`,
    /// whose log-softmax is its distribution. Without the copy head: the
    /// tied head's logits, with the never-generated ids at −∞ when
    /// `generating`. With it, given the copy sources and the token fed at
    /// each of the `S` positions: the pointer-generator's
    /// log-probabilities (module docs), which never give a banned id mass.
    fn next_scores(
        &self,
        h: &Tensor,
        copy: Option<(&CopySource, &Tensor)>,
        generating: bool,
    ) -> Tensor {
        let hn = self.norm.forward(h);
        let logits = hn.matmul(&self.embed.ws.transpose(0, 1));
        let (Some(head), Some((src, fed))) = (&self.copy, copy) else {
            return if generating {
                logits.masked_fill(&self.banned, f64::NEG_INFINITY)
            } else {
                logits
            };
        };
        let (b, s, d) = (hn.size()[0], hn.size()[1], hn.size()[2]);
        let v = logits.size()[2];
        let l = src.ids.size()[1];
        let device = hn.device();
        let generated = logits
            .masked_fill(&self.banned, f64::NEG_INFINITY)
            .masked_fill(&src.in_task, f64::NEG_INFINITY)
            .softmax(-1, Kind::Float);
        let attention = (head.query.forward(&hn).matmul(&src.keys.transpose(1, 2))
            / (d as f64).sqrt()
            + &head.next * Self::after_fed(fed, src))
        .masked_fill(&src.valid.logical_not().unsqueeze(1), f64::NEG_INFINITY)
        .softmax(-1, Kind::Float)
        .nan_to_num(0.0, None, None); // a task with nothing to copy
        let copied = Tensor::zeros([b, s, v], (Kind::Float, device)).scatter_add(
            2,
            &src.ids.unsqueeze(1).expand([b, s, l], false),
            &attention,
        );
        let g = head.gate.forward(&hn).sigmoid();
        let mixed: Tensor = &g * generated + g.neg().g_add_scalar(1.0) * copied;
        mixed.clamp_min(1e-30).log()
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

    /// Teacher-forced scores for training: `targets` `[B, S]` are the subtask
    /// ids fed after BOS. Returns `[B, S + 1, vocab]` scores whose
    /// log-softmax predicts `targets[0..S]` and then EOS (logits, or with
    /// the copy head log-probabilities).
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
        // With the copy head: its sources, and the token fed at each
        // predicting position (BOS, then the targets).
        let copy = self.copy_source(&h, input).map(|c| {
            let bos = Tensor::full([b, 1], self.bos, (Kind::Int64, device));
            (c, Tensor::cat(&[&bos, targets], 1))
        });
        self.next_scores(
            &h.narrow(1, self.prefix_len - 1, s + 1),
            copy.as_ref().map(|(c, fed)| (c, fed)),
            false,
        )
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
    /// This row's copy sources (with the copy head).
    copy: Option<CopySource>,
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
        let copy = self.copy_source(&h, input);
        let bos = copy
            .as_ref()
            .map(|_| Tensor::full([b, 1], self.bos, (Kind::Int64, device)));
        let next = self
            .next_scores(
                &h.narrow(1, self.prefix_len - 1, 1),
                copy.as_ref().zip(bos.as_ref()),
                true,
            )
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
                copy: copy.as_ref().map(|c| c.row(i)),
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
        let copy: Option<Vec<&CopySource>> = rows.iter().map(|r| r.copy.as_ref()).collect();
        let copy = copy.map(|c| CopySource::cat(&c));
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
        let next = self
            .next_scores(&h, copy.as_ref().map(|c| (c, &tokens)), true)
            .argmax(-1, false);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    const IDS: TokenIds = TokenIds {
        pad: 0,
        bos: 1,
        eos: 2,
        used_vocab: 40,
    };

    /// `[n]` deterministic values spread over [-1, 1] (libtorch's global
    /// generator is shared by the tests running in parallel, so nothing
    /// here draws from it).
    fn wave(n: i64, phase: f64) -> Tensor {
        (Tensor::arange(n, (Kind::Float, Device::Cpu)) * 0.754_877_7 + phase).sin()
    }

    /// A tiny reasoner (the preset's shapes, with or without the copy
    /// head) with deterministic weights: matrices of variance 1/fan_in,
    /// LayerNorm scales near 1, nothing zero.
    fn reasoner(copy: bool) -> (nn::VarStore, TextReasoner, ModelConfig) {
        let mut cfg = crate::presets::tiny();
        cfg.text_reasoner.copy = copy;
        let vs = nn::VarStore::new(Device::Cpu);
        let r = TextReasoner::new(vs.root(), &cfg, IDS);
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        tch::no_grad(|| {
            for (i, (name, var)) in vars.iter().enumerate() {
                let size = var.size();
                let w = wave(var.numel() as i64, 1.3 * i as f64).view(size.as_slice());
                let value = if name.contains("norm") && name.ends_with("weight") {
                    w * 0.1 + 1.0
                } else if size.len() == 2 {
                    w * (2.0 / size[1] as f64).sqrt()
                } else {
                    w * 0.1
                };
                var.shallow_clone().copy_(&value);
            }
        });
        (vs, r, cfg)
    }

    struct Batch {
        latents: Tensor,
        history: Tensor,
        history_mask: Tensor,
        task_ids: Tensor,
        task_mask: Tensor,
    }

    impl Batch {
        fn new(cfg: &ModelConfig, rows: &[&[i64]]) -> Batch {
            let b = rows.len() as i64;
            let n = cfg.tokens_per_frame() as i64;
            let t = cfg.video_dit.history_frames as i64;
            let c = cfg.visual_encoder.latent_channels as i64;
            let l = cfg.text_encoder.max_len;
            let mut ids = Vec::new();
            let mut mask = Vec::new();
            for r in rows {
                ids.push(IDS.bos);
                ids.extend_from_slice(r);
                ids.resize(ids.len() + l - 1 - r.len(), IDS.pad);
                mask.push(true);
                mask.extend(std::iter::repeat_n(true, r.len()));
                mask.resize(mask.len() + l - 1 - r.len(), false);
            }
            Batch {
                latents: wave(b * n * c, 0.4).view([b, n, c]) * 1.7,
                history: wave(b * t * c, 2.9).view([b, t, c]) * 1.7,
                history_mask: Tensor::ones([b, t], (Kind::Bool, Device::Cpu)),
                task_ids: Tensor::from_slice(&ids).view([b, l as i64]),
                task_mask: Tensor::from_slice(&mask).view([b, l as i64]),
            }
        }

        fn input(&self) -> ReasonerInput<'_> {
            ReasonerInput {
                latents: &self.latents,
                history: &self.history,
                history_mask: &self.history_mask,
                task_ids: &self.task_ids,
                task_mask: &self.task_mask,
            }
        }

        fn row(&self, i: i64) -> Batch {
            let r = |t: &Tensor| t.narrow(0, i, 1);
            Batch {
                latents: r(&self.latents),
                history: r(&self.history),
                history_mask: r(&self.history_mask),
                task_ids: r(&self.task_ids),
                task_mask: r(&self.task_mask),
            }
        }
    }

    /// Three rows' tasks (after BOS): 5, 7 and 3 tokens.
    const TASKS: [&[i64]; 3] = [
        &[5, 6, 7, 5, 9],
        &[12, 13, 14, 15, 16, 17, 2],
        &[20, 21, 22],
    ];

    /// The distinct ids each row's copy may take: its task's, minus EOS.
    fn copyable(row: usize) -> Vec<i64> {
        let mut ids: Vec<i64> = TASKS[row]
            .iter()
            .copied()
            .filter(|&i| i != IDS.eos)
            .collect();
        ids.sort_unstable();
        ids.dedup();
        ids
    }

    fn probabilities(r: &TextReasoner, batch: &Batch) -> Vec<Vec<Vec<f32>>> {
        let targets = Tensor::from_slice(&[3i64, 4, 5, 3, 4, 5, 3, 4, 5]).view([3, 3]);
        let p =
            tch::no_grad(|| r.forward_teacher(&batch.input(), &targets)).softmax(-1, Kind::Float);
        Vec::<Vec<Vec<f32>>>::try_from(p).unwrap()
    }

    #[test]
    fn the_pointer_generator_copies_only_task_words_and_generates_only_the_rest() {
        let (vs, r, cfg) = reasoner(true);
        let batch = Batch::new(&cfg, &TASKS);
        let bias = vs.variables()["copy_gate.bias"].shallow_clone();
        // As initialized: a proper distribution, nothing on a banned id,
        // some mass on both kinds of word.
        for (row, steps) in probabilities(&r, &batch).iter().enumerate() {
            for p in steps {
                let total: f32 = p.iter().sum();
                assert!((total - 1.0).abs() < 1e-4, "row {row}: {total}");
                for (id, &q) in p.iter().enumerate() {
                    let id = id as i64;
                    if id == IDS.pad || id == IDS.bos || id >= IDS.used_vocab {
                        assert!(q < 1e-20, "row {row}: banned id {id} has {q}");
                    }
                }
                let on_task: f32 = copyable(row).iter().map(|&i| p[i as usize]).sum();
                assert!(on_task > 0.01 && on_task < 0.99, "row {row}: {on_task}");
            }
        }
        // Gate shut (pure copy): the mass is exactly on the task's words,
        // EOS excluded.
        let _ = tch::no_grad(|| bias.shallow_clone().fill_(-40.0));
        for (row, steps) in probabilities(&r, &batch).iter().enumerate() {
            for p in steps {
                let on_task: f32 = copyable(row).iter().map(|&i| p[i as usize]).sum();
                assert!((on_task - 1.0).abs() < 1e-4, "row {row}: {on_task}");
            }
        }
        // Gate open (pure generation): no mass on any word of the task.
        let _ = tch::no_grad(|| bias.shallow_clone().fill_(40.0));
        for (row, steps) in probabilities(&r, &batch).iter().enumerate() {
            for p in steps {
                let on_task: f32 = copyable(row).iter().map(|&i| p[i as usize]).sum();
                assert!(on_task < 1e-6, "row {row}: {on_task}");
                assert!(p[IDS.eos as usize] > 0.0, "row {row}: EOS is generated");
            }
        }
    }

    #[test]
    fn the_copy_next_bonus_continues_the_instruction() {
        let (vs, r, cfg) = reasoner(true);
        let batch = Batch::new(&cfg, &TASKS).row(1);
        let vars = vs.variables();
        tch::no_grad(|| {
            let _ = vars["copy_gate.bias"].shallow_clone().fill_(-40.0);
            let _ = vars["copy_next"].shallow_clone().fill_(50.0);
        });
        // Fed 12, 13, 14 (the task's first three words): after each, the
        // copy takes the word after it in the task.
        let targets = Tensor::from_slice(&[12i64, 13, 14]).view([1, 3]);
        let p =
            tch::no_grad(|| r.forward_teacher(&batch.input(), &targets)).softmax(-1, Kind::Float);
        let p = Vec::<Vec<Vec<f32>>>::try_from(p).unwrap();
        for (j, want) in [(1, 13usize), (2, 14), (3, 15)] {
            assert!(
                p[0][j][want] > 0.999,
                "after the {j}th word: {}",
                p[0][j][want]
            );
        }
    }

    #[test]
    fn a_row_decodes_alike_alone_batched_and_teacher_forced() {
        for copy in [false, true] {
            let (_vs, r, cfg) = reasoner(copy);
            let batch = Batch::new(&cfg, &TASKS);
            let together = tch::no_grad(|| r.generate(&batch.input())).unwrap();
            for (i, out) in together.iter().enumerate() {
                let alone = tch::no_grad(|| r.generate(&batch.row(i as i64).input())).unwrap();
                assert_eq!(&alone[0], out, "copy {copy}, row {i}");
                assert!(!out.is_empty(), "copy {copy}, row {i}: an empty decode");
                // Teacher-forced on its own decode, the argmax at every
                // position is the token the cached decode chose.
                let s = out.len() as i64;
                let targets = Tensor::from_slice(out).view([1, s]);
                let row = batch.row(i as i64);
                let scores = tch::no_grad(|| r.forward_teacher(&row.input(), &targets));
                let scores = scores
                    .narrow(1, 0, s)
                    .masked_fill(&r.banned, f64::NEG_INFINITY);
                let best = Vec::<i64>::try_from(scores.argmax(-1, false).reshape([-1])).unwrap();
                assert_eq!(&best, out, "copy {copy}, row {i}");
            }
        }
    }
}
