//! What Qwen3-VL reads, made from images and text: the image processor
//! (smart resize, rescale and normalize, the merge-block patch layout),
//! the chat prompt with one `<|image_pad|>` per merged visual token, the
//! tokenizer (`tokenizer.json`, through the tokenizers crate), and the
//! multimodal RoPE positions.
//!
//! **The prompt** (a single user turn, no system turn, then the assistant's
//! turn opened), for images `I₁ … Iₙ` and text `T`:
//!
//! ```text
//! <|im_start|>user\n<|vision_start|><|image_pad|>×N₁<|vision_end|>…<|vision_start|><|image_pad|>×Nₙ<|vision_end|>T<|im_end|>\n<|im_start|>assistant\n
//! ```
//!
//! where `Nᵢ` is the image's merged tokens (`grid_h · grid_w / merge²`).
//! It is what Qwen3-VL's chat template renders for one user message whose
//! content lists the images and then the text (transformers'
//! `apply_chat_template(..., add_generation_prompt=True)`); a checkpoint
//! whose own template renders anything else is refused at load
//! ([`super::chat_template`]).
//!
//! **Resizing** follows transformers' torchvision image processor: the
//! image becomes `(h, w)` from `smart_resize` (multiples of patch × merge,
//! the pixel count within the configured bounds, the aspect kept), by
//! antialiased bicubic interpolation of the 8-bit image (libtorch's native
//! uint8 kernel on the CPU, which torchvision's `resize` calls), then
//! rescaled by 1/255 and normalized.

use std::path::Path;

use tch::{Device, Kind, Tensor};
use tokenizers::Tokenizer;

use super::config::{ImageProcessorConfig, Qwen3VlConfig};
use crate::error::{ModelError, ObservationError, TextError};
use crate::observation::ImageU8;

/// The special tokens the prompt is made of.
pub const IM_START: &str = "<|im_start|>";
/// End of a turn (the Instruct models' end of sequence).
pub const IM_END: &str = "<|im_end|>";
/// Opens an image.
pub const VISION_START: &str = "<|vision_start|>";
/// Closes an image.
pub const VISION_END: &str = "<|vision_end|>";
/// One merged visual token.
pub const IMAGE_PAD: &str = "<|image_pad|>";

/// transformers' `smart_resize`: the size nearest `(height, width)` whose
/// sides are multiples of `factor` and whose area lies in `[min, max]`.
pub fn smart_resize(
    height: i64,
    width: i64,
    factor: i64,
    min_pixels: i64,
    max_pixels: i64,
) -> Result<(i64, i64), String> {
    if height <= 0 || width <= 0 {
        return Err(format!("image of {height}x{width} pixels"));
    }
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    if h.max(w) / h.min(w) > 200.0 {
        return Err(format!(
            "aspect ratio {:.1} is above 200",
            h.max(w) / h.min(w)
        ));
    }
    // Python's round() rounds half to even.
    let mut hb = (h / f).round_ties_even() * f;
    let mut wb = (w / f).round_ties_even() * f;
    if hb * wb > max_pixels as f64 {
        let beta = ((h * w) / max_pixels as f64).sqrt();
        hb = f.max((h / beta / f).floor() * f);
        wb = f.max((w / beta / f).floor() * f);
    } else if hb * wb < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        hb = (h * beta / f).ceil() * f;
        wb = (w * beta / f).ceil() * f;
    }
    Ok((hb as i64, wb as i64))
}

/// A prompt ready for the model: token ids, the images' patches and grids,
/// and the M-RoPE positions.
#[derive(Debug)]
pub struct PreparedPrompt {
    /// Token ids, `<|image_pad|>` repeated once per merged visual token.
    pub input_ids: Vec<i64>,
    /// `[patches, C·T·P·P]` float32, the images one after another.
    pub pixel_values: Tensor,
    /// `(t, h, w)` of each image, in patches.
    pub grids: Vec<[i64; 3]>,
    /// `[3, L]` int64 positions (T, H, W).
    pub positions: Tensor,
    /// `max position + 1 − L`: decode position = cached length + delta.
    pub rope_delta: i64,
}

/// The processor of one Qwen3-VL checkpoint.
#[derive(Debug)]
pub struct Processor {
    tokenizer: Tokenizer,
    image: ImageProcessorConfig,
    image_token: i64,
    eos: Vec<i64>,
}

fn tokenizer_error(field: &str, reason: String) -> ModelError {
    ModelError::Text(TextError::Tokenizer {
        field: field.to_string(),
        reason,
    })
}

fn token_id(tok: &Tokenizer, text: &str, want: Option<i64>) -> Result<i64, ModelError> {
    let id = tok.token_to_id(text).ok_or_else(|| {
        ModelError::Tokenizer(format!("has no `{text}` token: not a Qwen3-VL tokenizer"))
    })? as i64;
    if let Some(w) = want {
        if w != id {
            return Err(ModelError::Tokenizer(format!(
                "`{text}` is token {id}, config.json says {w}: the tokenizer does not match the checkpoint"
            )));
        }
    }
    Ok(id)
}

impl Processor {
    /// Loads `tokenizer.json` and `preprocessor_config.json` of `dir` and
    /// checks them against the model: the prompt's special tokens must
    /// exist (as the config numbers them) and every end-of-sequence token
    /// must be in the vocabulary.
    pub fn load(dir: &Path, config: &Qwen3VlConfig, eos: Vec<i64>) -> Result<Self, ModelError> {
        let path = dir.join("tokenizer.json");
        let tokenizer = Tokenizer::from_file(&path)
            .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", path.display())))?;
        let image = ImageProcessorConfig::load(dir, &config.vision_config)?;
        if let Some((template, file)) = super::chat_template::read(dir)? {
            super::chat_template::check(&template, &file)?;
        }
        let image_token = token_id(&tokenizer, IMAGE_PAD, Some(config.image_token_id))?;
        token_id(&tokenizer, VISION_START, Some(config.vision_start_token_id))?;
        token_id(&tokenizer, VISION_END, Some(config.vision_end_token_id))?;
        token_id(&tokenizer, IM_START, None)?;
        token_id(&tokenizer, IM_END, None)?;
        let vocab = tokenizer.get_vocab_size(true) as i64;
        if vocab > config.text_config.vocab_size {
            return Err(ModelError::Tokenizer(format!(
                "{vocab} tokens, more than text_config.vocab_size {}",
                config.text_config.vocab_size
            )));
        }
        if let Some(bad) = eos.iter().find(|&&e| e < 0 || e >= vocab) {
            return Err(ModelError::Tokenizer(format!(
                "generation_config.json: eos_token_id {bad} is not a token of the {vocab}-token vocabulary"
            )));
        }
        Ok(Processor {
            tokenizer,
            image,
            image_token,
            eos,
        })
    }

    /// The end-of-sequence tokens.
    pub fn eos(&self) -> &[i64] {
        &self.eos
    }

    /// The prompt text for `images` images of `tokens[i]` merged tokens each.
    pub fn prompt_text(tokens: &[i64], text: &str) -> String {
        let mut s = format!("{IM_START}user\n");
        for &n in tokens {
            s.push_str(VISION_START);
            for _ in 0..n {
                s.push_str(IMAGE_PAD);
            }
            s.push_str(VISION_END);
        }
        s.push_str(text);
        s.push_str(IM_END);
        s.push('\n');
        s.push_str(IM_START);
        s.push_str("assistant\n");
        s
    }

    /// One image's patches `[h·w, C·T·P·P]` and its `(1, h, w)` grid;
    /// errors name `camera`.
    pub fn pixels(&self, image: &ImageU8, camera: &str) -> Result<(Tensor, [i64; 3]), ModelError> {
        let c = &self.image;
        if image.channels != 3 || image.data.len() != image.height * image.width * 3 {
            return Err(ObservationError::DataLength {
                camera: camera.to_string(),
                len: image.data.len(),
                height: image.height,
                width: image.width,
                channels: image.channels,
            }
            .into());
        }
        let (rh, rw) = c
            .resized(image.height as i64, image.width as i64)
            .map_err(|reason| ObservationError::Image {
                camera: camera.to_string(),
                reason,
            })?;
        // On the CPU, in 8 bits, as torchvision resizes an 8-bit image
        // (libtorch's native uint8 kernel, integer weights).
        let x = Tensor::from_slice(&image.data)
            .view([image.height as i64, image.width as i64, 3])
            .permute([2, 0, 1])
            .unsqueeze(0)
            .contiguous();
        let x = if (rh, rw) == (image.height as i64, image.width as i64) {
            x
        } else {
            Tensor::internal_upsample_bicubic2d_aa(&x, [rh, rw], false, None, None)
        }
        .to_kind(Kind::Float);
        let mean = Tensor::from_slice(&c.image_mean)
            .to_kind(Kind::Float)
            .view([1, 3, 1, 1]);
        let std = Tensor::from_slice(&c.image_std)
            .to_kind(Kind::Float)
            .view([1, 3, 1, 1]);
        let x = (x * c.rescale_factor - mean) / std;
        let (p, m, t) = (c.patch_size, c.merge_size, c.temporal_patch_size);
        let (gh, gw) = (rh / p, rw / p);
        let patches = x
            .view(&[3, gh / m, m, p, gw / m, m, p][..])
            .permute([1, 4, 2, 5, 0, 3, 6])
            .unsqueeze(5)
            .expand(&[gh / m, gw / m, m, m, 3, t, p, p][..], false)
            .reshape([gh * gw, 3 * t * p * p]);
        Ok((patches, [1, gh, gw]))
    }

    /// The image settings of `preprocessor_config.json`.
    pub fn image_config(&self) -> &ImageProcessorConfig {
        &self.image
    }

    /// Tokenizes `text` (special tokens inside it are honoured).
    pub fn encode(&self, text: &str) -> Result<Vec<i64>, ModelError> {
        let enc = self
            .tokenizer
            .encode(text, false)
            .map_err(|e| tokenizer_error("text", e.to_string()))?;
        Ok(enc.get_ids().iter().map(|&i| i as i64).collect())
    }

    /// Decodes generated tokens, special tokens left out.
    pub fn decode(&self, ids: &[i64]) -> Result<String, ModelError> {
        let ids: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
        self.tokenizer
            .decode(&ids, true)
            .map_err(|e| tokenizer_error("generated", e.to_string()))
    }

    /// The whole prompt for `images` and `text`.
    pub fn prepare(
        &self,
        images: &[ImageU8],
        text: &str,
        device: Device,
    ) -> Result<PreparedPrompt, ModelError> {
        let mut patches = Vec::with_capacity(images.len());
        let mut grids = Vec::with_capacity(images.len());
        for (i, img) in images.iter().enumerate() {
            let (p, g) = self.pixels(img, &i.to_string())?;
            patches.push(p);
            grids.push(g);
        }
        let merge2 = self.image.merge_size * self.image.merge_size;
        let tokens: Vec<i64> = grids.iter().map(|g| g[0] * g[1] * g[2] / merge2).collect();
        let input_ids = self.encode(&Self::prompt_text(&tokens, text))?;
        let pads = input_ids.iter().filter(|&&t| t == self.image_token).count() as i64;
        if pads != tokens.iter().sum::<i64>() {
            return Err(tokenizer_error(
                "text",
                format!(
                    "holds `{IMAGE_PAD}` itself ({pads} image tokens for {} visual tokens)",
                    tokens.iter().sum::<i64>()
                ),
            ));
        }
        let (positions, rope_delta) =
            rope_positions(&input_ids, self.image_token, &grids, self.image.merge_size);
        let pixel_values = if patches.is_empty() {
            Tensor::zeros(
                [
                    0,
                    3 * self.image.temporal_patch_size
                        * self.image.patch_size
                        * self.image.patch_size,
                ],
                (Kind::Float, Device::Cpu),
            )
        } else {
            Tensor::cat(&patches, 0)
        };
        Ok(PreparedPrompt {
            input_ids,
            pixel_values: pixel_values.to_device(device),
            grids,
            positions: positions.to_device(device),
            rope_delta,
        })
    }
}

/// Qwen3-VL's M-RoPE positions `[3, L]` and the decode delta: text tokens
/// count up on all three axes; an image's tokens sit at the text position
/// where it starts (T) plus their merged row (H) and column (W); the text
/// after it resumes past the larger of its merged sides.
pub fn rope_positions(
    ids: &[i64],
    image_token: i64,
    grids: &[[i64; 3]],
    merge: i64,
) -> (Tensor, i64) {
    let n = ids.len();
    let (mut t, mut h, mut w) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let mut current = 0i64;
    let mut i = 0;
    let mut image = 0;
    while i < n {
        if ids[i] == image_token && image < grids.len() {
            let [gt, gh, gw] = grids[image];
            let (lh, lw) = (gh / merge, gw / merge);
            for ft in 0..gt {
                for r in 0..lh {
                    for c in 0..lw {
                        t.push(current + ft);
                        h.push(current + r);
                        w.push(current + c);
                    }
                }
            }
            i += (gt * lh * lw) as usize;
            current += lh.max(lw);
            image += 1;
        } else {
            t.push(current);
            h.push(current);
            w.push(current);
            current += 1;
            i += 1;
        }
    }
    t.truncate(n);
    h.truncate(n);
    w.truncate(n);
    let max = t.iter().chain(&h).chain(&w).copied().max().unwrap_or(-1);
    let delta = max + 1 - n as i64;
    let pos = Tensor::stack(
        &[
            Tensor::from_slice(&t),
            Tensor::from_slice(&h),
            Tensor::from_slice(&w),
        ],
        0,
    );
    (pos, delta)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_matches_the_hub_processor_on_the_issue_sizes() {
        // A 224x224 view becomes 256x256 (65 536 pixels at least): 64 tokens.
        assert_eq!(
            smart_resize(224, 224, 32, 65_536, 16_777_216),
            Ok((256, 256))
        );
        // Already large enough: the nearest multiples of 32.
        assert_eq!(
            smart_resize(480, 640, 32, 65_536, 16_777_216),
            Ok((480, 640))
        );
        assert_eq!(
            smart_resize(500, 700, 32, 65_536, 16_777_216),
            Ok((512, 704))
        );
        // Python's round(): 2.5 rounds to 2.
        assert_eq!(smart_resize(20, 80, 8, 1, 1 << 20), Ok((16, 80)));
        assert!(smart_resize(1, 300, 32, 65_536, 16_777_216).is_err());
    }

    #[test]
    fn rope_positions_resume_after_the_larger_image_side() {
        // 2 text, an image of 2x3 merged tokens (grid 4x6, merge 2), 2 text.
        let img = 9;
        let ids = [1, 2, img, img, img, img, img, img, 3, 4];
        let (p, delta) = rope_positions(&ids, img, &[[1, 4, 6]], 2);
        let p: Vec<Vec<i64>> = (0..3)
            .map(|a| Vec::<i64>::try_from(p.get(a)).unwrap())
            .collect();
        assert_eq!(p[0], vec![0, 1, 2, 2, 2, 2, 2, 2, 5, 6]);
        assert_eq!(p[1], vec![0, 1, 2, 2, 2, 3, 3, 3, 5, 6]);
        assert_eq!(p[2], vec![0, 1, 2, 3, 4, 2, 3, 4, 5, 6]);
        assert_eq!(delta, 7 - 10);
    }
}
