//! AdaWAM's Text Reasoning Module on the Fast-WAM backbone: Qwen3-VL
//! ([`crate::qwen3_vl`]) in the model directory's `text_reasoner/`
//! subdirectory, in the hub's own layout, writing the next subtask when
//! `<TR>` fires.
//!
//! **The prompt** (the user text of [`crate::qwen3_vl::processor`]'s chat
//! prompt, after the current views in the layout's camera order):
//!
//! ```text
//! Task: {task}
//! Current subtask: {subtask in force}
//! What is the next subtask?
//! ```
//!
//! The answer is the greedy decode up to an end-of-sequence token or
//! `max_new_tokens`, trimmed. An empty answer keeps the subtask in force;
//! an answer cut by the token budget is used and reported as cut.
//!
//! Decoding is iteration-level: a [`ReasonerDecode`] holds groups of
//! `decode_slots` preallocated KV-cache rows; rows join between tokens
//! into free slots (a new group when all are taken) and leave the step they
//! finish.

use std::path::Path;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, ModelError};
use crate::observation::ImageU8;
use crate::qwen3_vl::{ContinuousDecoder, Generation, PreparedPrompt, Qwen3Vl};
use crate::runtime::{stopwatch, RuntimeOptions};
use crate::staged::Decoding;

/// The reasoner's user text: `{task}` and `{subtask}` are replaced.
pub const PROMPT_TEMPLATE: &str =
    "Task: {task}\nCurrent subtask: {subtask}\nWhat is the next subtask?";

/// `adawam.text_reasoner` of `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextReasonerConfig {
    /// The Qwen3-VL directory, relative to the model directory.
    #[serde(default = "default_dir")]
    pub dir: String,
    /// The longest subtask, in tokens.
    #[serde(default = "default_max_new")]
    pub max_new_tokens: usize,
    /// Rows per preallocated KV-cache group.
    #[serde(default = "default_slots")]
    pub decode_slots: usize,
    /// The longest prompt (views and text), in tokens; with
    /// `max_new_tokens` it sizes each cache row.
    #[serde(default = "default_prompt")]
    pub max_prompt_tokens: usize,
}

impl Default for TextReasonerConfig {
    fn default() -> Self {
        TextReasonerConfig {
            dir: default_dir(),
            max_new_tokens: default_max_new(),
            decode_slots: default_slots(),
            max_prompt_tokens: default_prompt(),
        }
    }
}

fn default_dir() -> String {
    "text_reasoner".into()
}
fn default_max_new() -> usize {
    24
}
fn default_slots() -> usize {
    32
}
fn default_prompt() -> usize {
    512
}

impl TextReasonerConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let f = |n: &str| format!("adawam.text_reasoner.{n}");
        if self.dir.is_empty()
            || self.dir.starts_with('/')
            || self.dir.split('/').any(|p| p == "..")
        {
            return Err(ConfigError::invalid(
                f("dir"),
                format!(
                    "`{}` is not a subdirectory of the model directory",
                    self.dir
                ),
            ));
        }
        let n = |v: usize| i64::try_from(v).unwrap_or(i64::MAX);
        super::at_least_one(
            "adawam.text_reasoner",
            &[
                ("max_new_tokens", n(self.max_new_tokens)),
                ("decode_slots", n(self.decode_slots)),
                ("max_prompt_tokens", n(self.max_prompt_tokens)),
            ],
        )
    }
}

/// The user text for `task` with `subtask` in force.
pub fn prompt_text(task: &str, subtask: &str) -> String {
    PROMPT_TEMPLATE
        .replace("{task}", task)
        .replace("{subtask}", subtask)
}

/// The loaded reasoner.
#[derive(Debug)]
pub struct TextReasoner {
    model: Qwen3Vl,
    config: TextReasonerConfig,
}

impl TextReasoner {
    /// Loads `model_dir/{config.dir}`.
    pub fn load(
        model_dir: &Path,
        config: &TextReasonerConfig,
        opts: &RuntimeOptions,
    ) -> Result<Self, ModelError> {
        Ok(TextReasoner {
            model: Qwen3Vl::load(&model_dir.join(&config.dir), opts)?,
            config: config.clone(),
        })
    }

    /// Qwen3-VL.
    pub fn model(&self) -> &Qwen3Vl {
        &self.model
    }

    /// The settings.
    pub fn config(&self) -> &TextReasonerConfig {
        &self.config
    }

    /// The prompt for `views` (in camera order), `task` and `subtask`;
    /// refused when it is longer than `max_prompt_tokens`.
    pub fn prepare(
        &self,
        views: &[ImageU8],
        task: &str,
        subtask: &str,
    ) -> Result<PreparedPrompt, ModelError> {
        let p = self.model.processor().prepare(
            views,
            &prompt_text(task, subtask),
            self.model.text().device(),
        )?;
        if p.input_ids.len() > self.config.max_prompt_tokens {
            return Err(ModelError::InvalidRequest(format!(
                "the text reasoner's prompt has {} tokens, more than adawam.text_reasoner.max_prompt_tokens = {}",
                p.input_ids.len(),
                self.config.max_prompt_tokens
            )));
        }
        Ok(p)
    }

    /// The subtask a generation wrote (special tokens out, trimmed).
    pub fn text_of(&self, g: &Generation) -> Result<String, ModelError> {
        Ok(self.model.processor().decode(&g.tokens)?.trim().to_string())
    }

    fn group(&self) -> ContinuousDecoder {
        let c = &self.config;
        ContinuousDecoder::new(
            &self.model,
            c.decode_slots,
            c.max_prompt_tokens + c.max_new_tokens,
            c.max_new_tokens,
        )
    }

    /// Adds rows (prepared prompts) to `decode`; they take the next indices.
    pub fn join(
        &self,
        decode: &mut ReasonerDecode,
        prompts: &[PreparedPrompt],
    ) -> Result<(), ModelError> {
        let first = decode.results.len();
        decode.results.extend(prompts.iter().map(|_| None));
        decode
            .compute
            .extend(prompts.iter().map(|_| Duration::ZERO));
        let elapsed = stopwatch(self.model.text().device());
        let mut rest: Vec<(u64, &PreparedPrompt)> = prompts
            .iter()
            .enumerate()
            .map(|(i, p)| ((first + i) as u64, p))
            .collect();
        while !rest.is_empty() {
            let g = match decode.groups.iter().position(|g| g.free_slots() > 0) {
                Some(g) => g,
                None => {
                    decode.groups.push(self.group());
                    decode.groups.len() - 1
                }
            };
            let take = decode.groups[g].free_slots().min(rest.len());
            let now: Vec<(u64, &PreparedPrompt)> = rest.drain(..take).collect();
            let t0 = Instant::now();
            decode.groups[g].admit(&self.model, &now)?;
            decode.charge(now.iter().map(|(id, _)| *id), elapsed(t0));
        }
        Ok(())
    }

    /// One token for every active row; the indices of the rows that finished.
    pub fn advance(&self, decode: &mut ReasonerDecode) -> Result<Vec<usize>, ModelError> {
        let elapsed = stopwatch(self.model.text().device());
        let mut done = Vec::new();
        for g in 0..decode.groups.len() {
            let ids: Vec<u64> = decode.groups[g].ids().collect();
            let t0 = Instant::now();
            let finished = decode.groups[g].step(&self.model)?;
            decode.charge(ids.into_iter(), elapsed(t0));
            for f in finished {
                let i = f.id as usize;
                if let Some(slot) = decode.results.get_mut(i) {
                    *slot = Some(f.generation);
                    done.push(i);
                }
            }
        }
        Ok(done)
    }
}

/// A text decode in flight (the staged model's `Decode`).
#[derive(Debug, Default)]
pub struct ReasonerDecode {
    groups: Vec<ContinuousDecoder>,
    results: Vec<Option<Generation>>,
    /// Per row: the wall time of the batched calls (its prefill, the decode
    /// steps it took part in) it shared.
    compute: Vec<Duration>,
}

impl ReasonerDecode {
    /// The generation of finished row `i`, once.
    pub fn take(&mut self, i: usize) -> Option<Generation> {
        self.results.get_mut(i).and_then(Option::take)
    }

    /// Row `i`'s share of the text stage: the wall time of every batched
    /// call it took part in.
    pub fn compute(&self, i: usize) -> Duration {
        self.compute.get(i).copied().unwrap_or_default()
    }

    fn charge(&mut self, ids: impl Iterator<Item = u64>, took: Duration) {
        for id in ids {
            if let Some(c) = self.compute.get_mut(id as usize) {
                *c += took;
            }
        }
    }
}

impl Decoding for ReasonerDecode {
    fn active(&self) -> usize {
        self.groups.iter().map(ContinuousDecoder::active).sum()
    }
}
