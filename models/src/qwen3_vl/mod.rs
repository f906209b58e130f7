//! Qwen3-VL (`Qwen3VLForConditionalGeneration`), the paper's Text Reasoning
//! Module: a vision tower whose merged tokens replace the prompt's
//! `<|image_pad|>` tokens and whose deepstack features are added after the
//! first language-model layers, and a decoder-only language model that
//! writes the next subtask by greedy decoding over a KV cache.
//!
//! | concept | file |
//! |---|---|
//! | `config.json`, `preprocessor_config.json`, `generation_config.json` | [`config`] |
//! | image processor, chat prompt, tokenizer, M-RoPE positions | [`processor`] |
//! | the checkpoint's Jinja chat template, checked against the prompt at load | [`chat_template`] |
//! | vision tower: patch embedding, position table, 2-D RoPE, blocks, mergers | [`vision`] |
//! | language model: GQA with q/k norm, interleaved M-RoPE, deepstack, logits; the slotted KV cache | [`text`] |
//! | batched greedy decoding, rows joining and leaving between steps | [`generate`] |
//!
//! A model directory is the hub's own (`Qwen/Qwen3-VL-4B-Instruct`): the
//! three JSON files above, `tokenizer.json`, and the weights as
//! `model.safetensors` or shards named by `model.safetensors.index.json`,
//! under the hub's names (`model.visual.*`, `model.language_model.*`,
//! `lm_head.weight` unless tied). Loading is strict: every missing,
//! misshapen or unexpected tensor is named. Parity with transformers is
//! tested in `models/tests/qwen3_vl_parity.rs`.

pub mod chat_template;
pub mod config;
pub mod generate;
pub mod processor;
pub mod text;
pub mod vision;

use std::path::Path;

use tch::{Device, Kind, Tensor};

use crate::error::ModelError;
use crate::runtime::{guarded, RuntimeOptions};
use crate::tensor_source::TensorSource;

pub use config::{ImageProcessorConfig, Qwen3VlConfig, TextConfig, VisionConfig};
pub use generate::{ContinuousDecoder, Finished, Generation};
pub use processor::{PreparedPrompt, Processor};
pub use text::{KvCache, TextModel};
pub use vision::{VisionOutput, VisionTower};

/// The weights file of a one-file checkpoint.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// The index of a sharded checkpoint.
pub const WEIGHTS_INDEX: &str = "model.safetensors.index.json";

/// A prompt's input to the language model.
#[derive(Debug)]
pub struct PromptEmbedding {
    /// `[L, D]`: token embeddings, visual tokens in place of `<|image_pad|>`.
    pub embeds: Tensor,
    /// `[L]` bool: the visual positions.
    pub visual: Tensor,
    /// Per deepstack level, `[visual tokens, D]`.
    pub deepstack: Vec<Tensor>,
}

impl PromptEmbedding {
    /// `prompt`'s prefill row into cache slot `slot`.
    pub fn row<'a>(&'a self, slot: i64, prompt: &'a PreparedPrompt) -> text::PrefillRow<'a> {
        text::PrefillRow {
            slot,
            embeds: &self.embeds,
            positions: &prompt.positions,
            visual: Some(&self.visual),
            deepstack: &self.deepstack,
        }
    }
}

/// Qwen3-VL with its processor.
#[derive(Debug)]
pub struct Qwen3Vl {
    config: Qwen3VlConfig,
    vision: VisionTower,
    text: TextModel,
    processor: Processor,
    parameters: u64,
}

/// Opens the weights of `dir`: the shards of its index when it has one,
/// else its `model.safetensors`.
pub fn open_weights(dir: &Path, device: Device, kind: Kind) -> Result<TensorSource, ModelError> {
    let index = dir.join(WEIGHTS_INDEX);
    if index.exists() {
        TensorSource::open_sharded(&index, device, kind)
    } else {
        TensorSource::open(&dir.join(WEIGHTS_FILE), device, kind)
    }
}

impl Qwen3Vl {
    /// Loads a hub model directory (see the module docs).
    pub fn load(dir: &Path, opts: &RuntimeOptions) -> Result<Self, ModelError> {
        opts.check().map_err(ModelError::InvalidRequest)?;
        let config = Qwen3VlConfig::load(dir)?;
        let eos = config::eos_tokens(dir)?;
        let processor = Processor::load(dir, &config, eos)?;
        let src = open_weights(dir, opts.device, opts.dtype.kind())?;
        guarded(|| Self::from_source(config, processor, src))
    }

    /// Builds the model from `src` (a checkpoint, or seeded random tensors
    /// of the real shapes) and checks that every tensor was used.
    pub fn from_source(
        config: Qwen3VlConfig,
        processor: Processor,
        mut src: TensorSource,
    ) -> Result<Self, ModelError> {
        let parameters = src.elements();
        let vision = src.scoped("model.visual", |s| {
            VisionTower::take(s, &config.vision_config)
        });
        let text = TextModel::take(&mut src, &config.text_config, config.tie_word_embeddings);
        src.finish()?;
        Ok(Qwen3Vl {
            config,
            vision,
            text,
            processor,
            parameters,
        })
    }

    /// Parameters of the checkpoint's tensors (0 for random weights).
    pub fn parameter_count(&self) -> u64 {
        self.parameters
    }

    /// The configuration.
    pub fn config(&self) -> &Qwen3VlConfig {
        &self.config
    }

    /// The processor (prompt, images, tokenizer).
    pub fn processor(&self) -> &Processor {
        &self.processor
    }

    /// The language model.
    pub fn text(&self) -> &TextModel {
        &self.text
    }

    /// Runs the vision tower and places its tokens in the prompt.
    pub fn embed_prompt(&self, prompt: &PreparedPrompt) -> Result<PromptEmbedding, ModelError> {
        guarded(|| {
            let dev = self.text.device();
            let ids = Tensor::from_slice(&prompt.input_ids).to_device(dev);
            let mut embeds = self.text.embed(&ids);
            let visual = ids.eq(self.config.image_token_id);
            let mut deepstack = Vec::new();
            if !prompt.grids.is_empty() {
                // `Processor::prepare` made one `<|image_pad|>` per visual
                // token (and refused a text holding its own).
                let out = self.vision.forward(&prompt.pixel_values, &prompt.grids);
                let m = visual.unsqueeze(-1).expand_as(&embeds);
                embeds = embeds.masked_scatter(&m, &out.embeds.to_kind(embeds.kind()));
                deepstack = out.deepstack;
            }
            Ok(PromptEmbedding {
                embeds,
                visual,
                deepstack,
            })
        })
    }

    /// The logits of every prompt position, `[L_i, vocab]` per prompt, in
    /// one batched prefill (for parity tests and scoring).
    pub fn prompt_logits(&self, prompts: &[PreparedPrompt]) -> Result<Vec<Tensor>, ModelError> {
        let embedded = prompts
            .iter()
            .map(|p| self.embed_prompt(p))
            .collect::<Result<Vec<_>, _>>()?;
        guarded(|| {
            let longest = prompts
                .iter()
                .map(|p| p.input_ids.len() as i64)
                .max()
                .unwrap_or(1);
            let mut cache = self.text.new_cache(prompts.len() as i64, longest);
            let rows: Vec<text::PrefillRow<'_>> = embedded
                .iter()
                .zip(prompts)
                .enumerate()
                .map(|(i, (e, p))| e.row(i as i64, p))
                .collect();
            let hidden = self.text.prefill(&mut cache, &rows);
            Ok(prompts
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    self.text
                        .logits(&hidden.get(i as i64).narrow(0, 0, p.input_ids.len() as i64))
                })
                .collect())
        })
    }

    /// Greedy decoding of every prompt, batched, at most `max_new` tokens
    /// each (rows leave the batch as they finish).
    pub fn generate(
        &self,
        prompts: &[PreparedPrompt],
        max_new: usize,
    ) -> Result<Vec<Generation>, ModelError> {
        let longest = prompts.iter().map(|p| p.input_ids.len()).max().unwrap_or(0);
        let mut decoder =
            ContinuousDecoder::new(self, prompts.len().max(1), longest + max_new, max_new);
        decoder.admit(
            self,
            &prompts
                .iter()
                .enumerate()
                .map(|(i, p)| (i as u64, p))
                .collect::<Vec<_>>(),
        )?;
        let mut out: Vec<Option<Generation>> = (0..prompts.len()).map(|_| None).collect();
        while decoder.active() > 0 {
            for f in decoder.step(self)? {
                out[f.id as usize] = Some(f.generation);
            }
        }
        out.into_iter()
            .enumerate()
            .map(|(i, g)| {
                g.ok_or_else(|| ModelError::Internal(format!("prompt {i} never finished")))
            })
            .collect()
    }
}
