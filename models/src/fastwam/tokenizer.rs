//! Fast-WAM's prompts: the template, Wan's text cleaning, and the umT5
//! tokenizer (`tokenizer.json`, through the tokenizers crate) padded or
//! truncated to a fixed length.
//!
//! Cleaning follows Wan's `clean="whitespace"`: HTML entities unescaped
//! (twice), surrounding space stripped, runs of whitespace collapsed to one
//! space. Wan also runs `ftfy.fix_text` first when ftfy is installed; that
//! repairs mis-decoded Unicode (mojibake) and is not done here, so a prompt
//! with such damage can tokenize differently (documented in
//! docs/models/fastwam.md).

use tch::{Kind, Tensor};
use tokenizers::{PaddingDirection, PaddingParams, PaddingStrategy, Tokenizer, TruncationParams};

use crate::error::{ModelError, TextError};

/// `DEFAULT_PROMPT` of Fast-WAM's datasets: the task goes in place of `{task}`.
pub const PROMPT_TEMPLATE: &str =
    "A video recorded from a robot's point of view executing the following instruction: {task}";

/// The prompt Fast-WAM encodes for a task instruction.
pub fn prompt(task: &str) -> String {
    PROMPT_TEMPLATE.replace("{task}", task)
}

/// Wan's whitespace cleaning.
pub fn clean(text: &str) -> String {
    let once = html_escape::decode_html_entities(text);
    let twice = html_escape::decode_html_entities(&once);
    twice.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The umT5 tokenizer with Fast-WAM's fixed length.
#[derive(Debug)]
pub struct PromptTokenizer {
    inner: Tokenizer,
    max_len: usize,
}

/// Token ids `[B, max_len]` and their mask `[B, max_len]` (1 = token), int64.
#[derive(Debug)]
pub struct Tokens {
    /// Ids, padded with the pad id.
    pub ids: Tensor,
    /// 1 for real tokens (the closing `</s>` included), 0 for padding.
    pub mask: Tensor,
    /// Real tokens per prompt.
    pub lengths: Vec<usize>,
}

impl PromptTokenizer {
    /// Loads a `tokenizer.json`; prompts become `max_len` tokens.
    pub fn from_json(bytes: &[u8], max_len: usize) -> Result<Self, ModelError> {
        let mut inner =
            Tokenizer::from_bytes(bytes).map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        let pad_id = inner
            .get_padding()
            .map(|p| p.pad_id)
            .or_else(|| inner.token_to_id("<pad>"))
            .unwrap_or(0);
        let pad_token = inner.id_to_token(pad_id).unwrap_or_else(|| "<pad>".into());
        inner
            .with_truncation(Some(TruncationParams {
                max_length: max_len,
                ..Default::default()
            }))
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        inner.with_padding(Some(PaddingParams {
            strategy: PaddingStrategy::Fixed(max_len),
            direction: PaddingDirection::Right,
            pad_id,
            pad_token,
            ..Default::default()
        }));
        Ok(PromptTokenizer { inner, max_len })
    }

    /// Ids the tokenizer can produce (its vocabulary with added tokens).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Checks that every id fits an embedding table of `vocab` rows.
    pub fn check_vocab(&self, vocab: i64) -> Result<(), ModelError> {
        let n = self.vocab_size();
        if n as i64 > vocab {
            return Err(ModelError::Tokenizer(format!(
                "{n} tokens, more than the text encoder's {vocab}: not the text encoder's tokenizer"
            )));
        }
        Ok(())
    }

    /// Tokens per prompt.
    pub fn max_len(&self) -> usize {
        self.max_len
    }

    /// Cleans and tokenizes `prompts` (already templated) with special
    /// tokens. An empty prompt is an error naming `field`.
    pub fn encode(&self, prompts: &[&str], field: &str) -> Result<Tokens, ModelError> {
        let mut ids = Vec::with_capacity(prompts.len() * self.max_len);
        let mut mask = Vec::with_capacity(prompts.len() * self.max_len);
        let mut lengths = Vec::with_capacity(prompts.len());
        for p in prompts {
            let text = clean(p);
            if text.is_empty() {
                return Err(TextError::Empty {
                    field: field.into(),
                }
                .into());
            }
            let enc = self
                .inner
                .encode(text, true)
                .map_err(|e| TextError::Tokenizer {
                    field: field.into(),
                    reason: e.to_string(),
                })?;
            ids.extend(enc.get_ids().iter().map(|&i| i64::from(i)));
            mask.extend(enc.get_attention_mask().iter().map(|&m| i64::from(m)));
            lengths.push(enc.get_attention_mask().iter().filter(|&&m| m == 1).count());
        }
        let shape = [prompts.len() as i64, self.max_len as i64];
        Ok(Tokens {
            ids: Tensor::from_slice(&ids).view(shape).to_kind(Kind::Int64),
            mask: Tensor::from_slice(&mask).view(shape).to_kind(Kind::Int64),
            lengths,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleaning_unescapes_twice_and_collapses_whitespace() {
        assert_eq!(
            clean("  pick &amp;amp; place\n\tthe  bowl "),
            "pick & place the bowl"
        );
        assert_eq!(clean("a&lt;b"), "a<b");
        assert_eq!(
            prompt("open the drawer"),
            "A video recorded from a robot's point of view executing the following instruction: open the drawer"
        );
    }
}
