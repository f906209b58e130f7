//! Tokenization with the `tokenizers` crate, from the model directory's
//! `tokenizer.json`, plus the word-level tokenizer that the seeded default
//! model ships with.

use serde_json::json;
use tokenizers::Tokenizer;

use crate::config::ModelConfig;
use crate::error::{ModelError, TextError};

/// Words of the default vocabulary: the language of tabletop manipulation
/// tasks and subtasks (colors, shapes, receptacles, verbs, relations).
pub const DEFAULT_WORDS: &[&str] = &[
    "pick",
    "place",
    "put",
    "move",
    "push",
    "pull",
    "open",
    "close",
    "insert",
    "stack",
    "lift",
    "grasp",
    "release",
    "turn",
    "slide",
    "drop",
    "align",
    "rotate",
    "press",
    "pour",
    "the",
    "a",
    "an",
    "and",
    "both",
    "then",
    "in",
    "into",
    "on",
    "onto",
    "to",
    "of",
    "from",
    "up",
    "down",
    "left",
    "right",
    "front",
    "back",
    "top",
    "bottom",
    "inside",
    "next",
    "near",
    "with",
    "it",
    "red",
    "green",
    "blue",
    "yellow",
    "purple",
    "orange",
    "white",
    "black",
    "cube",
    "block",
    "cylinder",
    "sphere",
    "ball",
    "peg",
    "cup",
    "bowl",
    "plate",
    "mug",
    "bottle",
    "box",
    "basket",
    "tray",
    "drawer",
    "bin",
    "hole",
    "slot",
    "shelf",
    "lid",
    "table",
    "gripper",
    "object",
    "objects",
    "all",
    "first",
    "second",
    "third",
    "fourth",
    "one",
    "two",
    "three",
    "four",
    "small",
    "large",
    "soup",
    "butter",
    "cream",
    "cheese",
    "ketchup",
    "sauce",
    "tomato",
    "alphabet",
    "milk",
    "cabinet",
    "stove",
    "microwave",
    "done",
    ",",
    ".",
];

/// Special tokens, in id order, of the default vocabulary.
pub const DEFAULT_SPECIAL: &[&str] = &["[PAD]", "[UNK]", "[BOS]", "[EOS]"];

/// The `tokenizer.json` of a word-level tokenizer over `words`: lower-casing,
/// BERT-style splitting on whitespace and punctuation, `[UNK]` for the rest.
pub fn word_level_json(words: &[&str]) -> String {
    let mut vocab = serde_json::Map::new();
    let mut added = Vec::new();
    for (i, tok) in DEFAULT_SPECIAL.iter().enumerate() {
        vocab.insert((*tok).to_string(), json!(i));
        added.push(json!({
            "id": i, "content": tok, "single_word": false, "lstrip": false,
            "rstrip": false, "normalized": false, "special": true
        }));
    }
    for w in words {
        if !vocab.contains_key(*w) {
            let id = vocab.len();
            vocab.insert((*w).to_string(), json!(id));
        }
    }
    let doc = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "BertPreTokenizer"},
        "post_processor": null,
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "[UNK]"}
    });
    serde_json::to_string_pretty(&doc).unwrap_or_default()
}

/// A tokenizer checked against the config's vocabulary settings.
#[derive(Clone)]
pub struct TextTokenizer {
    inner: Tokenizer,
    /// Padding id.
    pub pad: i64,
    /// Begin-of-sequence id.
    pub bos: i64,
    /// End-of-sequence id.
    pub eos: i64,
    /// Positions of the text encoder (BOS included).
    pub max_len: usize,
}

impl std::fmt::Debug for TextTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TextTokenizer")
            .field("vocab", &self.inner.get_vocab_size(true))
            .field("max_len", &self.max_len)
            .finish()
    }
}

impl TextTokenizer {
    /// Parses `tokenizer.json` and checks that the special tokens exist and the
    /// vocabulary fits `vocab.size`.
    pub fn from_json(bytes: &[u8], cfg: &ModelConfig) -> Result<Self, ModelError> {
        let inner =
            Tokenizer::from_bytes(bytes).map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        let vocab = inner.get_vocab_size(true);
        if vocab > cfg.vocab.size {
            return Err(ModelError::Tokenizer(format!(
                "has {vocab} tokens, more than config field `vocab.size` = {}",
                cfg.vocab.size
            )));
        }
        let id = |field: &str, tok: &str| {
            inner.token_to_id(tok).map(i64::from).ok_or_else(|| {
                ModelError::Tokenizer(format!("has no token `{tok}` (config field `{field}`)"))
            })
        };
        Ok(TextTokenizer {
            pad: id("vocab.pad_token", &cfg.vocab.pad_token)?,
            bos: id("vocab.bos_token", &cfg.vocab.bos_token)?,
            eos: id("vocab.eos_token", &cfg.vocab.eos_token)?,
            max_len: cfg.text_encoder.max_len,
            inner,
        })
    }

    /// Token ids of `text`, without special tokens. `field` names the input in errors.
    pub fn encode(&self, field: &str, text: &str) -> Result<Vec<i64>, TextError> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| TextError::Tokenizer {
                field: field.into(),
                reason: e.to_string(),
            })?;
        let ids: Vec<i64> = enc.get_ids().iter().map(|&i| i64::from(i)).collect();
        if ids.is_empty() {
            return Err(TextError::Empty {
                field: field.into(),
            });
        }
        let max = self.max_len - 1;
        if ids.len() > max {
            return Err(TextError::TooLong {
                field: field.into(),
                tokens: ids.len(),
                max,
            });
        }
        Ok(ids)
    }

    /// `[BOS, ids…, PAD…]` of length `max_len`, and its validity mask.
    /// `ids` longer than `max_len - 1` are cut.
    pub fn padded(&self, ids: &[i64]) -> (Vec<i64>, Vec<bool>) {
        let n = ids.len().min(self.max_len - 1);
        let mut out = Vec::with_capacity(self.max_len);
        out.push(self.bos);
        out.extend_from_slice(&ids[..n]);
        let mut mask = vec![true; out.len()];
        out.resize(self.max_len, self.pad);
        mask.resize(self.max_len, false);
        (out, mask)
    }

    /// Text of generated ids (special tokens dropped).
    pub fn decode(&self, ids: &[i64]) -> String {
        let ids: Vec<u32> = ids.iter().filter_map(|&i| u32::try_from(i).ok()).collect();
        self.inner.decode(&ids, true).unwrap_or_default()
    }

    /// Vocabulary size including special tokens.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tok() -> TextTokenizer {
        TextTokenizer::from_json(
            word_level_json(DEFAULT_WORDS).as_bytes(),
            &crate::presets::tiny(),
        )
        .unwrap()
    }

    #[test]
    fn encodes_decodes_and_pads() {
        let t = tok();
        let ids = t.encode("task", "Put the red cube in the basket.").unwrap();
        assert_eq!(ids.len(), 8);
        assert_eq!(t.decode(&ids), "put the red cube in the basket .");
        let (p, m) = t.padded(&ids);
        assert_eq!(p.len(), 16);
        assert_eq!(p[0], t.bos);
        assert_eq!(m.iter().filter(|&&b| b).count(), 9);
    }

    #[test]
    fn empty_and_too_long_are_named() {
        let t = tok();
        assert_eq!(
            t.encode("task", "   "),
            Err(TextError::Empty {
                field: "task".into()
            })
        );
        let long = "red ".repeat(20);
        let e = t.encode("task", &long).unwrap_err().to_string();
        assert!(e.contains("task") && e.contains("20 tokens"), "{e}");
    }

    #[test]
    fn missing_special_token_is_named() {
        let mut cfg = crate::presets::tiny();
        cfg.vocab.eos_token = "<eos>".into();
        let e =
            TextTokenizer::from_json(word_level_json(DEFAULT_WORDS).as_bytes(), &cfg).unwrap_err();
        assert!(e.to_string().contains("vocab.eos_token"), "{e}");
    }
}
