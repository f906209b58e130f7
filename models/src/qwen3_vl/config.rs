//! Qwen3-VL's configuration, read from the hub's own files: `config.json`
//! (the model), `preprocessor_config.json` (the image processor) and
//! `generation_config.json` (end-of-sequence tokens).
//!
//! Both spellings of the text model's rotary settings are accepted: the
//! hub's (`rope_theta` beside `rope_scaling: {mrope_section,
//! mrope_interleaved}`, transformers 4.57) and transformers 5's
//! (`rope_parameters: {rope_theta, mrope_section, mrope_interleaved}`).

use std::path::Path;

use serde::Deserialize;

use crate::error::{ConfigError, ModelError};

fn parse<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    let file = path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    serde_path_to_error::deserialize(de).map_err(|e| {
        ConfigError::Parse {
            field: format!("{file}: {}", e.path()),
            reason: e.inner().to_string(),
        }
        .into()
    })
}

/// The rotary settings of the text model.
#[derive(Debug, Clone, Deserialize)]
pub struct RopeParameters {
    /// θ.
    #[serde(default)]
    pub rope_theta: Option<f64>,
    /// The frequencies of the T, H and W axes (sums to `head_dim / 2`).
    #[serde(default)]
    pub mrope_section: Option<Vec<i64>>,
    /// Whether the axes are interleaved (Qwen3-VL) rather than in blocks.
    #[serde(default)]
    pub mrope_interleaved: Option<bool>,
    /// `default` is the only type supported.
    #[serde(default)]
    pub rope_type: Option<String>,
}

/// The language model (`text_config`).
#[derive(Debug, Clone, Deserialize)]
pub struct TextConfig {
    /// Vocabulary size.
    pub vocab_size: i64,
    /// Model width.
    pub hidden_size: i64,
    /// SwiGLU width.
    pub intermediate_size: i64,
    /// Decoder layers.
    pub num_hidden_layers: i64,
    /// Query heads.
    pub num_attention_heads: i64,
    /// Key/value heads (grouped-query attention).
    pub num_key_value_heads: i64,
    /// Width of one head.
    pub head_dim: i64,
    /// RMSNorm epsilon.
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
    /// Must be `silu`.
    #[serde(default = "default_silu")]
    pub hidden_act: String,
    /// Must be false.
    #[serde(default)]
    pub attention_bias: bool,
    /// θ, hub spelling.
    #[serde(default)]
    pub rope_theta: Option<f64>,
    /// The M-RoPE settings, hub spelling.
    #[serde(default)]
    pub rope_scaling: Option<RopeParameters>,
    /// The M-RoPE settings, transformers 5 spelling.
    #[serde(default)]
    pub rope_parameters: Option<RopeParameters>,
    /// The longest sequence (prompt plus decode).
    #[serde(default = "default_max_positions")]
    pub max_position_embeddings: i64,
}

fn default_rms_eps() -> f64 {
    1e-6
}
fn default_silu() -> String {
    "silu".into()
}
fn default_max_positions() -> i64 {
    262_144
}
fn default_gelu_tanh() -> String {
    "gelu_pytorch_tanh".into()
}
fn default_positions() -> i64 {
    2304
}

impl TextConfig {
    /// θ of the rotary embedding.
    pub fn theta(&self) -> f64 {
        self.rope_parameters
            .as_ref()
            .and_then(|r| r.rope_theta)
            .or(self.rope_theta)
            .unwrap_or(5_000_000.0)
    }

    fn rope(&self) -> Option<&RopeParameters> {
        self.rope_parameters.as_ref().or(self.rope_scaling.as_ref())
    }

    /// `[T, H, W]` frequencies of M-RoPE.
    pub fn mrope_section(&self) -> Vec<i64> {
        self.rope()
            .and_then(|r| r.mrope_section.clone())
            .unwrap_or_else(|| vec![24, 20, 20])
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let f = |name: &str| format!("config.json: text_config.{name}");
        crate::error::at_least_one(
            "config.json: text_config",
            &[
                ("vocab_size", self.vocab_size),
                ("hidden_size", self.hidden_size),
                ("intermediate_size", self.intermediate_size),
                ("num_hidden_layers", self.num_hidden_layers),
                ("num_attention_heads", self.num_attention_heads),
                ("num_key_value_heads", self.num_key_value_heads),
                ("head_dim", self.head_dim),
            ],
        )?;
        if self.num_attention_heads % self.num_key_value_heads != 0 {
            return Err(ConfigError::invalid(
                f("num_key_value_heads"),
                format!(
                    "{} query heads are not a multiple of {} key/value heads",
                    self.num_attention_heads, self.num_key_value_heads
                ),
            ));
        }
        if self.hidden_act != "silu" {
            return Err(ConfigError::invalid(
                f("hidden_act"),
                format!("`{}` is not `silu`", self.hidden_act),
            ));
        }
        if self.attention_bias {
            return Err(ConfigError::invalid(
                f("attention_bias"),
                "Qwen3-VL's attention has no bias",
            ));
        }
        let section = self.mrope_section();
        if section.len() != 3
            || section.iter().sum::<i64>() * 2 != self.head_dim
            || section.iter().any(|&s| s < 0)
        {
            return Err(ConfigError::invalid(
                f("rope_parameters.mrope_section"),
                format!(
                    "{section:?} must be three sizes summing to head_dim / 2 = {}",
                    self.head_dim / 2
                ),
            ));
        }
        if section[1] > section[0] || section[2] > section[0] {
            return Err(ConfigError::invalid(
                f("rope_parameters.mrope_section"),
                format!(
                    "{section:?}: interleaving needs the T section at least as large as H and W"
                ),
            ));
        }
        if let Some(r) = self.rope() {
            if r.mrope_interleaved == Some(false) {
                return Err(ConfigError::invalid(
                    f("rope_parameters.mrope_interleaved"),
                    "Qwen3-VL interleaves the M-RoPE axes; false is Qwen2.5-VL's layout",
                ));
            }
            if let Some(t) = &r.rope_type {
                if t != "default" {
                    return Err(ConfigError::invalid(
                        f("rope_parameters.rope_type"),
                        format!("`{t}` is not `default`"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The vision tower (`vision_config`).
#[derive(Debug, Clone, Deserialize)]
pub struct VisionConfig {
    /// Blocks.
    pub depth: i64,
    /// Width.
    pub hidden_size: i64,
    /// MLP width.
    pub intermediate_size: i64,
    /// Heads.
    pub num_heads: i64,
    /// Input channels (3).
    #[serde(default = "default_three")]
    pub in_channels: i64,
    /// Spatial patch side in pixels.
    pub patch_size: i64,
    /// Side of the square of patches merged into one token.
    pub spatial_merge_size: i64,
    /// Frames per temporal patch (an image is repeated this many times).
    pub temporal_patch_size: i64,
    /// Width of the merged tokens (the language model's `hidden_size`).
    pub out_hidden_size: i64,
    /// Entries of the learned position table (a square grid).
    #[serde(default = "default_positions")]
    pub num_position_embeddings: i64,
    /// Blocks whose output a deepstack merger reads.
    pub deepstack_visual_indexes: Vec<i64>,
    /// Must be `gelu_pytorch_tanh`.
    #[serde(default = "default_gelu_tanh")]
    pub hidden_act: String,
    /// The axial rotary settings (θ; 10 000 when absent).
    #[serde(default)]
    pub rope_parameters: Option<RopeParameters>,
}

fn default_three() -> i64 {
    3
}

impl VisionConfig {
    /// Width of one head.
    pub fn head_dim(&self) -> i64 {
        self.hidden_size / self.num_heads
    }

    /// θ of the axial rotary embedding.
    pub fn theta(&self) -> f64 {
        self.rope_parameters
            .as_ref()
            .and_then(|r| r.rope_theta)
            .unwrap_or(10_000.0)
    }

    /// Side of the learned position grid.
    pub fn grid_side(&self) -> i64 {
        (self.num_position_embeddings as f64).sqrt().round() as i64
    }

    fn validate(&self, text: &TextConfig) -> Result<(), ConfigError> {
        let f = |name: &str| format!("config.json: vision_config.{name}");
        crate::error::at_least_one(
            "config.json: vision_config",
            &[
                ("depth", self.depth),
                ("hidden_size", self.hidden_size),
                ("intermediate_size", self.intermediate_size),
                ("num_heads", self.num_heads),
                ("in_channels", self.in_channels),
                ("patch_size", self.patch_size),
                ("spatial_merge_size", self.spatial_merge_size),
                ("temporal_patch_size", self.temporal_patch_size),
            ],
        )?;
        if self.hidden_size % self.num_heads != 0 || self.head_dim() % 4 != 0 {
            return Err(ConfigError::invalid(
                f("num_heads"),
                format!(
                    "hidden_size {} / {} heads must be a multiple of 4 (2-D rotary halves)",
                    self.hidden_size, self.num_heads
                ),
            ));
        }
        let side = self.grid_side();
        if side * side != self.num_position_embeddings {
            return Err(ConfigError::invalid(
                f("num_position_embeddings"),
                format!("{} is not a square", self.num_position_embeddings),
            ));
        }
        if self.out_hidden_size != text.hidden_size {
            return Err(ConfigError::invalid(
                f("out_hidden_size"),
                format!(
                    "{} differs from text_config.hidden_size {}",
                    self.out_hidden_size, text.hidden_size
                ),
            ));
        }
        if self.hidden_act != "gelu_pytorch_tanh" {
            return Err(ConfigError::invalid(
                f("hidden_act"),
                format!("`{}` is not `gelu_pytorch_tanh`", self.hidden_act),
            ));
        }
        for &i in &self.deepstack_visual_indexes {
            if i < 0 || i >= self.depth {
                return Err(ConfigError::invalid(
                    f("deepstack_visual_indexes"),
                    format!("block {i} of {}", self.depth),
                ));
            }
        }
        if self.deepstack_visual_indexes.len() as i64 > text.num_hidden_layers {
            return Err(ConfigError::invalid(
                f("deepstack_visual_indexes"),
                "more deepstack levels than language-model layers",
            ));
        }
        Ok(())
    }
}

/// `config.json` of `Qwen3VLForConditionalGeneration`.
#[derive(Debug, Clone, Deserialize)]
pub struct Qwen3VlConfig {
    /// The language model.
    pub text_config: TextConfig,
    /// The vision tower.
    pub vision_config: VisionConfig,
    /// `<|image_pad|>`.
    pub image_token_id: i64,
    /// `<|video_pad|>`.
    #[serde(default)]
    pub video_token_id: Option<i64>,
    /// `<|vision_start|>`.
    pub vision_start_token_id: i64,
    /// `<|vision_end|>`.
    pub vision_end_token_id: i64,
    /// Whether `lm_head` is the token embedding (Qwen3-VL-4B: true).
    #[serde(default)]
    pub tie_word_embeddings: bool,
}

impl Qwen3VlConfig {
    /// Elements one prefill row holds at its peak: a prompt of `tokens`
    /// tokens through a decoder layer (input, norm, q, k and v with the KV
    /// heads repeated, the attention's output, SwiGLU's three hidden
    /// tensors, every score), or `images` images of `patches` patches each
    /// through a vision block (per-image attention), whichever is larger;
    /// and the last position's logits in float32. For
    /// [`crate::memory_plan`].
    pub fn prefill_activation_elements(&self, tokens: i64, images: i64, patches: i64) -> i64 {
        let t = &self.text_config;
        let q = t.num_attention_heads * t.head_dim;
        let kv = t.num_key_value_heads * t.head_dim;
        let text = tokens * (2 * t.hidden_size + 4 * q + 2 * kv + 3 * t.intermediate_size)
            + t.num_attention_heads * tokens * tokens;
        let v = &self.vision_config;
        let n = images * patches;
        let vision = n * (8 * v.hidden_size + 2 * v.intermediate_size)
            + v.num_heads * images * patches * patches;
        text.max(vision) + 2 * t.vocab_size
    }

    /// Qwen3-VL-4B-Instruct's shapes (real-scale.md; the deepstack levels
    /// and token ids as the hub's `config.json` has them), for benchmarks
    /// with random weights. A model directory is always read from its own
    /// `config.json`.
    pub fn qwen3_vl_4b() -> Self {
        Qwen3VlConfig {
            text_config: TextConfig {
                vocab_size: 151_936,
                hidden_size: 2560,
                intermediate_size: 9728,
                num_hidden_layers: 36,
                num_attention_heads: 32,
                num_key_value_heads: 8,
                head_dim: 128,
                rms_norm_eps: 1e-6,
                hidden_act: "silu".into(),
                attention_bias: false,
                rope_theta: Some(5_000_000.0),
                rope_scaling: Some(RopeParameters {
                    rope_theta: None,
                    mrope_section: Some(vec![24, 20, 20]),
                    mrope_interleaved: Some(true),
                    rope_type: Some("default".into()),
                }),
                rope_parameters: None,
                max_position_embeddings: 262_144,
            },
            vision_config: VisionConfig {
                depth: 24,
                hidden_size: 1024,
                intermediate_size: 4096,
                num_heads: 16,
                in_channels: 3,
                patch_size: 16,
                spatial_merge_size: 2,
                temporal_patch_size: 2,
                out_hidden_size: 2560,
                num_position_embeddings: 2304,
                deepstack_visual_indexes: vec![5, 11, 17],
                hidden_act: "gelu_pytorch_tanh".into(),
                rope_parameters: None,
            },
            image_token_id: 151_655,
            video_token_id: Some(151_656),
            vision_start_token_id: 151_652,
            vision_end_token_id: 151_653,
            tie_word_embeddings: true,
        }
    }

    /// Checks the shapes (as [`load`](Self::load) does).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.text_config.validate()?;
        self.vision_config.validate(&self.text_config)
    }

    /// Reads and checks `DIR/config.json`.
    pub fn load(dir: &Path) -> Result<Self, ModelError> {
        let c: Qwen3VlConfig = parse(&dir.join("config.json"))?;
        c.validate()?;
        Ok(c)
    }
}

#[derive(Debug, Deserialize)]
struct SizeField {
    shortest_edge: Option<i64>,
    longest_edge: Option<i64>,
}

#[derive(Debug, Deserialize)]
struct PreprocessorFile {
    patch_size: i64,
    merge_size: i64,
    temporal_patch_size: i64,
    #[serde(default)]
    size: Option<SizeField>,
    #[serde(default)]
    min_pixels: Option<i64>,
    #[serde(default)]
    max_pixels: Option<i64>,
    image_mean: [f64; 3],
    image_std: [f64; 3],
    #[serde(default = "default_rescale")]
    rescale_factor: f64,
    #[serde(default = "default_bicubic")]
    resample: i64,
}

fn default_rescale() -> f64 {
    1.0 / 255.0
}
fn default_bicubic() -> i64 {
    3
}

/// `preprocessor_config.json`: how images become patches.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageProcessorConfig {
    /// Spatial patch side.
    pub patch_size: i64,
    /// Merge side.
    pub merge_size: i64,
    /// Frames per temporal patch.
    pub temporal_patch_size: i64,
    /// The fewest pixels after resizing (hub: 65 536).
    pub min_pixels: i64,
    /// The most pixels after resizing.
    pub max_pixels: i64,
    /// Per-channel mean, after rescaling to [0, 1].
    pub image_mean: [f64; 3],
    /// Per-channel standard deviation.
    pub image_std: [f64; 3],
    /// 1/255.
    pub rescale_factor: f64,
}

impl ImageProcessorConfig {
    /// Qwen3-VL's hub `preprocessor_config.json` (patch 16, merge 2, two
    /// frames per temporal patch, 65 536 to 16 777 216 pixels, mean and
    /// standard deviation 0.5), for benchmarks; a model directory is always
    /// read from its own file.
    pub fn qwen3_vl() -> Self {
        ImageProcessorConfig {
            patch_size: 16,
            merge_size: 2,
            temporal_patch_size: 2,
            min_pixels: 65_536,
            max_pixels: 16_777_216,
            image_mean: [0.5; 3],
            image_std: [0.5; 3],
            rescale_factor: 1.0 / 255.0,
        }
    }

    /// The size `smart_resize` gives an image of `height × width`.
    pub fn resized(&self, height: i64, width: i64) -> Result<(i64, i64), String> {
        crate::qwen3_vl::processor::smart_resize(
            height,
            width,
            self.patch_size * self.merge_size,
            self.min_pixels,
            self.max_pixels,
        )
    }

    /// The vision tower's patches for an image of `height × width`.
    pub fn patches(&self, height: i64, width: i64) -> Result<i64, String> {
        let (h, w) = self.resized(height, width)?;
        Ok((h / self.patch_size) * (w / self.patch_size))
    }

    /// Reads `DIR/preprocessor_config.json` and checks it against the model.
    pub fn load(dir: &Path, vision: &VisionConfig) -> Result<Self, ModelError> {
        let p: PreprocessorFile = parse(&dir.join("preprocessor_config.json"))?;
        let f = |name: &str| format!("preprocessor_config.json: {name}");
        let min = p
            .size
            .as_ref()
            .and_then(|s| s.shortest_edge)
            .or(p.min_pixels);
        let max = p
            .size
            .as_ref()
            .and_then(|s| s.longest_edge)
            .or(p.max_pixels);
        let (Some(min_pixels), Some(max_pixels)) = (min, max) else {
            return Err(ConfigError::invalid(
                f("size"),
                "needs `shortest_edge` and `longest_edge` (the pixel bounds)",
            )
            .into());
        };
        for (name, mine, model) in [
            ("patch_size", p.patch_size, vision.patch_size),
            ("merge_size", p.merge_size, vision.spatial_merge_size),
            (
                "temporal_patch_size",
                p.temporal_patch_size,
                vision.temporal_patch_size,
            ),
        ] {
            if mine != model {
                return Err(ConfigError::invalid(
                    f(name),
                    format!("{mine} differs from the model's {model}"),
                )
                .into());
            }
        }
        if p.resample != 3 {
            return Err(ConfigError::invalid(
                f("resample"),
                format!(
                    "{} is not 3 (bicubic), the only filter supported",
                    p.resample
                ),
            )
            .into());
        }
        if min_pixels <= 0 || max_pixels < min_pixels {
            return Err(ConfigError::invalid(
                f("size"),
                format!("pixel bounds {min_pixels}..{max_pixels}"),
            )
            .into());
        }
        if p.image_std.iter().any(|&s| s <= 0.0) {
            return Err(ConfigError::invalid(f("image_std"), "must be positive").into());
        }
        Ok(ImageProcessorConfig {
            patch_size: p.patch_size,
            merge_size: p.merge_size,
            temporal_patch_size: p.temporal_patch_size,
            min_pixels,
            max_pixels,
            image_mean: p.image_mean,
            image_std: p.image_std,
            rescale_factor: p.rescale_factor,
        })
    }
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum OneOrMany {
    One(i64),
    Many(Vec<i64>),
}

#[derive(Debug, Deserialize)]
struct GenerationFile {
    #[serde(default)]
    eos_token_id: Option<OneOrMany>,
}

/// The end-of-sequence tokens of `generation_config.json` (the hub's
/// Instruct models list `<|im_end|>` and `<|endoftext|>`).
pub fn eos_tokens(dir: &Path) -> Result<Vec<i64>, ModelError> {
    let path = dir.join("generation_config.json");
    let g: GenerationFile = parse(&path)?;
    let ids = match g.eos_token_id {
        Some(OneOrMany::One(i)) => vec![i],
        Some(OneOrMany::Many(v)) => v,
        None => Vec::new(),
    };
    if ids.is_empty() {
        return Err(ConfigError::invalid(
            "generation_config.json: eos_token_id",
            "no end-of-sequence token",
        )
        .into());
    }
    Ok(ids)
}
