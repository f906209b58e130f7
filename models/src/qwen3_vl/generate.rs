//! Iteration-level (continuous) greedy decoding: rows are prefilled into
//! free cache slots between decode steps ([`ContinuousDecoder::admit`]),
//! every active row advances one token per [`ContinuousDecoder::step`], and
//! a row leaves the batch, freeing its slot, the step it emits an
//! end-of-sequence token or reaches its token budget.

use tch::{Kind, Tensor};

use super::text::{DecodeRow, KvCache, PrefillRow};
use super::{PreparedPrompt, Qwen3Vl};
use crate::error::ModelError;
use crate::runtime::guarded;

/// What one row decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// The generated tokens, without the end-of-sequence token.
    pub tokens: Vec<i64>,
    /// Whether it ended on an end-of-sequence token (false: it hit the
    /// token budget or the cache's capacity, and the text is cut).
    pub ended: bool,
}

/// A row that left the batch.
#[derive(Debug, Clone, PartialEq)]
pub struct Finished {
    /// The caller's id of the row.
    pub id: u64,
    /// Its tokens.
    pub generation: Generation,
}

#[derive(Debug)]
struct Active {
    id: u64,
    slot: i64,
    cached: i64,
    delta: i64,
    next: i64,
    tokens: Vec<i64>,
}

/// A batch of decoding rows over one preallocated [`KvCache`]. It holds no
/// reference to the model (each call takes it), so a decode in flight can
/// live in a scheduler's queue between steps.
#[derive(Debug)]
pub struct ContinuousDecoder {
    cache: KvCache,
    free: Vec<i64>,
    rows: Vec<Active>,
    max_new: usize,
}

fn argmax(logits: &Tensor) -> Result<Vec<i64>, ModelError> {
    Vec::<i64>::try_from(
        logits
            .argmax(-1, false)
            .to_kind(Kind::Int64)
            .to_device(tch::Device::Cpu),
    )
    .map_err(ModelError::Torch)
}

impl ContinuousDecoder {
    /// `slots` rows of up to `capacity` positions (prompt plus generated),
    /// each generating at most `max_new` tokens.
    pub fn new(model: &Qwen3Vl, slots: usize, capacity: usize, max_new: usize) -> Self {
        ContinuousDecoder {
            cache: model.text().new_cache(slots as i64, capacity as i64),
            free: (0..slots as i64).rev().collect(),
            rows: Vec::new(),
            max_new,
        }
    }

    /// Free slots.
    pub fn free_slots(&self) -> usize {
        self.free.len()
    }

    /// The caller's ids of the rows still decoding.
    pub fn ids(&self) -> impl Iterator<Item = u64> + '_ {
        self.rows.iter().map(|r| r.id)
    }

    /// Rows still decoding.
    pub fn active(&self) -> usize {
        self.rows.len()
    }

    /// Prefills `prompts` (one batched pass) into free slots; each row's
    /// first token is chosen here. Fails, admitting none, when there are
    /// fewer free slots than prompts or a prompt leaves no room to decode.
    pub fn admit(
        &mut self,
        model: &Qwen3Vl,
        prompts: &[(u64, &PreparedPrompt)],
    ) -> Result<(), ModelError> {
        if prompts.is_empty() {
            return Ok(());
        }
        if prompts.len() > self.free.len() {
            return Err(ModelError::InvalidRequest(format!(
                "{} prompts for {} free decode slots",
                prompts.len(),
                self.free.len()
            )));
        }
        let cap = self.cache.capacity() as usize;
        if let Some((id, p)) = prompts.iter().find(|(_, p)| p.input_ids.len() >= cap) {
            return Err(ModelError::InvalidRequest(format!(
                "prompt {id} has {} tokens; the decode cache holds {cap} per row",
                p.input_ids.len()
            )));
        }
        let embedded = prompts
            .iter()
            .map(|(_, p)| model.embed_prompt(p))
            .collect::<Result<Vec<_>, _>>()?;
        let slots: Vec<i64> = (0..prompts.len()).filter_map(|_| self.free.pop()).collect();
        let cache = &mut self.cache;
        let first = guarded(|| {
            let rows: Vec<PrefillRow<'_>> = embedded
                .iter()
                .zip(prompts)
                .zip(&slots)
                .map(|((e, (_, p)), &slot)| e.row(slot, p))
                .collect();
            let hidden = model.text().prefill(cache, &rows);
            let last: Vec<Tensor> = prompts
                .iter()
                .enumerate()
                .map(|(i, (_, p))| hidden.get(i as i64).get(p.input_ids.len() as i64 - 1))
                .collect();
            argmax(&model.text().logits(&Tensor::stack(&last, 0)))
        });
        let first = match first {
            Ok(f) => f,
            Err(e) => {
                self.free.extend(slots);
                return Err(e);
            }
        };
        for (((id, p), slot), next) in prompts.iter().zip(slots).zip(first) {
            self.rows.push(Active {
                id: *id,
                slot,
                cached: p.input_ids.len() as i64,
                delta: p.rope_delta,
                next,
                tokens: Vec::new(),
            });
        }
        Ok(())
    }

    /// Takes every row's pending token: rows that ended (EOS, budget, or a
    /// full slot) leave; the others advance one position in one batched
    /// decode step. Returns the rows that left.
    pub fn step(&mut self, model: &Qwen3Vl) -> Result<Vec<Finished>, ModelError> {
        let eos = model.processor().eos().to_vec();
        let cap = self.cache.capacity();
        let mut finished = Vec::new();
        let mut keep = Vec::with_capacity(self.rows.len());
        for mut row in std::mem::take(&mut self.rows) {
            let ended = eos.contains(&row.next);
            if !ended {
                row.tokens.push(row.next);
            }
            if ended || row.tokens.len() >= self.max_new || row.cached >= cap {
                self.free.push(row.slot);
                finished.push(Finished {
                    id: row.id,
                    generation: Generation {
                        tokens: row.tokens,
                        ended,
                    },
                });
            } else {
                keep.push(row);
            }
        }
        self.rows = keep;
        if self.rows.is_empty() {
            return Ok(finished);
        }
        let decode: Vec<DecodeRow> = self
            .rows
            .iter()
            .map(|r| DecodeRow {
                slot: r.slot,
                cached: r.cached,
                token: r.next,
                position: r.cached + r.delta,
            })
            .collect();
        let cache = &mut self.cache;
        let next = guarded(|| argmax(&model.text().logits(&model.text().decode(cache, &decode))))?;
        for (row, n) in self.rows.iter_mut().zip(next) {
            row.cached += 1;
            row.next = n;
        }
        Ok(finished)
    }
}
