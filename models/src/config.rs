//! `config.json`: the architecture, the observation and action specs, and the
//! normalization statistics of one AdaWAM checkpoint.
//!
//! Every struct rejects unknown fields, so a typo is an error that names the
//! field instead of a silently ignored setting. [`ModelConfig::validate`]
//! checks the values and names the first bad field by its dotted path.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// The version of the model directory format this crate reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// Everything that defines one AdaWAM model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Must equal [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Human-readable model name, reported by the model-info API.
    pub name: String,
    /// What the model sees.
    pub observation: ObservationSpec,
    /// What the model emits.
    pub action: ActionSpec,
    /// State and action normalization statistics.
    pub normalization: Normalization,
    /// Special tokens and vocabulary size shared by the text modules.
    pub vocab: VocabConfig,
    /// Visual encoder E (and its decoder).
    pub visual_encoder: VisualEncoderConfig,
    /// Text embeddings e_l, e_c.
    pub text_encoder: TextEncoderConfig,
    /// Dynamic router R_ψ.
    pub router: RouterConfig,
    /// Text Reasoning Module V_ω.
    pub text_reasoner: TextReasonerConfig,
    /// VideoDiT M_θ.
    pub video_dit: VideoDitConfig,
    /// ActionDiT π_φ.
    pub action_dit: ActionDitConfig,
}

/// Cameras, resolution and proprio size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    /// Camera names, in the order the encoder concatenates their tokens.
    pub cameras: Vec<String>,
    /// Input image height in pixels (every camera).
    pub image_height: usize,
    /// Input image width in pixels (every camera).
    pub image_width: usize,
    /// Length of the proprio state vector.
    pub state_dim: usize,
    /// Per-camera `[height, width]`, in `cameras` order, where the cameras
    /// differ (Fast-WAM's RoboTwin views); absent: every camera is
    /// `image_height × image_width`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_sizes: Option<Vec<[usize; 2]>>,
}

impl ObservationSpec {
    /// The (height, width) images of `camera` are resized to.
    pub fn size_of(&self, camera: &str) -> (usize, usize) {
        self.camera_sizes
            .as_ref()
            .and_then(|sizes| {
                let i = self.cameras.iter().position(|c| c == camera)?;
                sizes.get(i).map(|&[h, w]| (h, w))
            })
            .unwrap_or((self.image_height, self.image_width))
    }
}

/// Action dimension and chunk length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// Values per action (A).
    pub action_dim: usize,
    /// Actions per chunk (H).
    pub chunk_len: usize,
    /// How many actions of each chunk a client should execute before it
    /// asks for the next: the execution stride the model was trained for
    /// (its latent history and dreams are spaced by it). Absent: not
    /// stated (older model directories, converted checkpoints).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub execute_len: Option<usize>,
}

/// Mean and standard deviation per dimension; the model sees
/// `(x - mean) / std` and emits normalized actions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// Per-dimension state mean (`state_dim` values).
    pub state_mean: Vec<f32>,
    /// Per-dimension state std (`state_dim` values, all > 0).
    pub state_std: Vec<f32>,
    /// Per-dimension action mean (`action_dim` values).
    pub action_mean: Vec<f32>,
    /// Per-dimension action std (`action_dim` values, all > 0).
    pub action_std: Vec<f32>,
}

/// Vocabulary shared by the text encoder and the text reasoner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VocabConfig {
    /// Rows of the embedding tables; at least the tokenizer's vocabulary size.
    pub size: usize,
    /// Padding token string in `tokenizer.json`.
    pub pad_token: String,
    /// Begin-of-sequence token string.
    pub bos_token: String,
    /// End-of-sequence token string.
    pub eos_token: String,
}

/// Visual encoder E: strided convolutions from RGB to latent tokens, and a
/// mirrored transposed-convolution decoder back to RGB.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisualEncoderConfig {
    /// Channels of each stride-2 stage; the spatial downsampling is `2^stages.len()`.
    pub stages: Vec<usize>,
    /// Channels of a latent token (C).
    pub latent_channels: usize,
    /// The stage (index into `stages`) whose feature maps the ActionDiT's
    /// keypoints are read from (see [`ActionDitConfig::keypoints`]).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub keypoint_stage: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn is_false(v: &bool) -> bool {
    !*v
}

/// Text embeddings: a small bidirectional transformer over token ids.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextEncoderConfig {
    /// Width (D_text).
    pub dim: usize,
    /// Transformer layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Token positions, including the leading BOS.
    pub max_len: usize,
}

/// Dynamic router R_ψ: an MLP over `[pooled z_t ‖ e_l ‖ e_c]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterConfig {
    /// Hidden width.
    pub hidden: usize,
    /// `<TR>` fires when its probability is at least this.
    pub text_threshold: f32,
    /// `<VR>` fires when its probability is at least this.
    pub visual_threshold: f32,
    /// What the router's pooled visual latent looked like on the training
    /// frames, for the input-novelty signal of every reply
    /// ([`crate::router::input_novelty`]); absent: no signal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_reference: Option<InputReference>,
}

/// Per-channel statistics of the pooled visual latent (`mean over tokens
/// of z_t`) over a model's held-out training frames, and the 99th
/// percentile of their RMS z-score: a reply's input novelty is its own RMS
/// z-score over that percentile (1: as unusual as the 1% most unusual
/// training frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputReference {
    /// Per-channel mean (`visual_encoder.latent_channels` values).
    pub latent_mean: Vec<f32>,
    /// Per-channel standard deviation (as many, positive).
    pub latent_std: Vec<f32>,
    /// The 99th percentile of the reference frames' RMS z-score (positive).
    pub novelty_p99: f32,
    /// Frames the statistics were taken over.
    pub frames: usize,
}

/// Text Reasoning Module V_ω: a causal decoder over
/// `[z_t tokens ‖ pooled history frames ‖ task tokens ‖ BOS ‖ subtask…]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextReasonerConfig {
    /// Width.
    pub dim: usize,
    /// Decoder layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// FFN hidden width.
    pub mlp_dim: usize,
    /// Most tokens generated for one subtask (EOS included).
    pub max_new_tokens: usize,
    /// Pointer-generator output (See, Liu and Manning, 2017): a gate mixes
    /// the tied-embedding head with a copy attention over the instruction's
    /// tokens, and a word of the instruction can only be written by copying
    /// it (docs/model-format.md). Absent in older model directories: false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub copy: bool,
}

/// Euler flow-sampler settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowConfig {
    /// Euler steps from noise to data.
    pub steps: usize,
    /// Timestep shift s (1 = uniform); larger spends more steps at high noise.
    pub shift: f64,
    /// Standard deviation of the seeded initial noise x₀ a served sample
    /// starts from: the training prior N(0, I) has 1; below 1 the samples
    /// stay nearer the flow's typical path (0: every draw starts at the
    /// prior's mean, so the sample no longer depends on the seed). Noise a
    /// caller gives is used as given. Absent in older model directories: 1.
    #[serde(
        default = "FlowConfig::unit_noise",
        skip_serializing_if = "FlowConfig::is_unit_noise"
    )]
    pub noise_scale: f64,
}

impl FlowConfig {
    /// `steps` Euler steps at timestep shift `shift`, from the unit prior.
    pub fn new(steps: usize, shift: f64) -> Self {
        FlowConfig {
            steps,
            shift,
            noise_scale: 1.0,
        }
    }

    fn unit_noise() -> f64 {
        1.0
    }

    fn is_unit_noise(v: &f64) -> bool {
        *v == 1.0
    }

    /// Why `k` cannot be a [`noise_scale`](Self::noise_scale) (`None`: it
    /// can, a finite number ≥ 0). The one rule and its message; training's
    /// `[serve]` and `rollout_noise_scale` check with it too.
    pub fn noise_scale_problem(k: f64) -> Option<String> {
        (!(k.is_finite() && k >= 0.0)).then(|| format!("is {k}; it must be a finite number >= 0"))
    }

    /// Refuses steps of 0, a shift that is not a finite positive number
    /// and an invalid noise scale, naming each field under `prefix` (the
    /// sampler's place in the model config: `action_dit.flow`, `flow`).
    pub fn check(&self, prefix: &str) -> Result<(), ConfigError> {
        positive(&format!("{prefix}.steps"), self.steps)?;
        if !(self.shift.is_finite() && self.shift > 0.0) {
            return Err(ConfigError::invalid(
                format!("{prefix}.shift"),
                format!("is {}; it must be a finite positive number", self.shift),
            ));
        }
        match Self::noise_scale_problem(self.noise_scale) {
            Some(why) => Err(ConfigError::invalid(format!("{prefix}.noise_scale"), why)),
            None => Ok(()),
        }
    }

    /// The factor a drawn noise is multiplied by; `None` at 1, where it is
    /// left untouched, so such a model's samples stay bit for bit.
    pub fn noise_factor(&self) -> Option<f64> {
        (self.noise_scale != 1.0).then_some(self.noise_scale)
    }

    /// Scales a seeded draw in place by its [`noise_factor`](Self::noise_factor).
    pub fn scale_noise(&self, noise: &mut [f32]) {
        if let Some(k) = self.noise_factor() {
            let k = k as f32;
            noise.iter_mut().for_each(|v| *v *= k);
        }
    }
}

/// VideoDiT M_θ: predicts K future latent frames from the latent history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoDitConfig {
    /// Width.
    pub dim: usize,
    /// DiT blocks.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// FFN hidden width.
    pub mlp_dim: usize,
    /// Latent frames of history it conditions on (z_{t-T+1..t}); also the
    /// capacity of the per-session latent history ring.
    pub history_frames: usize,
    /// Future latent frames it dreams (K).
    pub future_frames: usize,
    /// Sinusoidal timestep-embedding width.
    pub timestep_dim: usize,
    /// Sampler settings.
    pub flow: FlowConfig,
}

/// ActionDiT π_φ: cross-attends to a context encoded once per chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionDitConfig {
    /// Width.
    pub dim: usize,
    /// DiT blocks over the action tokens.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// FFN hidden width.
    pub mlp_dim: usize,
    /// Transformer layers of the context encoder (the prefill).
    pub context_layers: usize,
    /// Sinusoidal timestep-embedding width.
    pub timestep_dim: usize,
    /// Sampler settings.
    pub flow: FlowConfig,
    /// Spatial-softmax keypoints per camera with a learned query (0: none):
    /// each is where one learned feature is in the image, read from the
    /// visual encoder's stage `visual_encoder.keypoint_stage` at sub-token
    /// precision, and becomes a context token.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub keypoints: usize,
    /// Keypoints per camera whose query is written by the subtask embedding
    /// (0: none): where the thing the subtask names is.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub subtask_keypoints: usize,
    /// Also condition every DiT block's adaLN modulation, beside the flow
    /// time, on an MLP of the proprio state and the keypoints' coordinates,
    /// so the blocks see where the gripper is relative to what it seeks
    /// directly, not only through cross-attention. Optional, off when absent.
    #[serde(default, skip_serializing_if = "is_false")]
    pub global_condition: bool,
    /// The largest inference delay `d` (in actions) the ActionDiT was
    /// trained to condition on (training-time action conditioning for
    /// real-time chunking, [`crate::realtime_chunking`]): its first `d`
    /// action tokens may be given, clean, at flow time 1, and the rest are
    /// sampled given them. 0 (absent): not trained for it, and a prefix is
    /// followed by inference-time guidance only. Adds no tensors.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub max_prefix_delay: usize,
    /// Also feed the global conditioning a summary of the given prefix
    /// (`[Σ given actions ‖ last given action ‖ d / H]`, normalized; zeros
    /// when nothing is given), so that every block knows where the prefix
    /// leaves the robot without adding it up over the action tokens. Needs
    /// `global_condition`; adds `action_dit.global.prefix.weight`. Optional,
    /// off when absent.
    #[serde(default, skip_serializing_if = "is_false")]
    pub prefix_summary: bool,
}

impl ModelConfig {
    /// Parses and validates `config.json` text.
    pub fn from_json(text: &str) -> Result<Self, ConfigError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let config: ModelConfig =
            serde_path_to_error::deserialize(de).map_err(|e| ConfigError::Parse {
                field: e.path().to_string(),
                reason: e.inner().to_string(),
            })?;
        config.validate()?;
        Ok(config)
    }

    /// Pretty JSON, as written into a model directory.
    pub fn to_json(&self) -> String {
        // Serializing plain structs of numbers and strings cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Spatial downsampling factor of the visual encoder.
    pub fn downsample(&self) -> usize {
        1usize << self.visual_encoder.stages.len()
    }

    /// Latent tokens per camera.
    pub fn tokens_per_camera(&self) -> usize {
        let d = self.downsample();
        (self.observation.image_height / d) * (self.observation.image_width / d)
    }

    /// Keypoint tokens per frame, all cameras together (0 without keypoints).
    pub fn keypoints_per_frame(&self) -> usize {
        (self.action_dit.keypoints + self.action_dit.subtask_keypoints)
            * self.observation.cameras.len()
    }

    /// Latent tokens per frame (N), all cameras together.
    pub fn tokens_per_frame(&self) -> usize {
        self.tokens_per_camera() * self.observation.cameras.len()
    }

    /// Checks every value; the error names the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn bad(field: impl Into<String>, reason: impl Into<String>) -> ConfigError {
            ConfigError::invalid(field, reason)
        }
        if self.format_version != FORMAT_VERSION {
            return Err(bad(
                "format_version",
                format!(
                    "is {}, this runtime reads version {FORMAT_VERSION}",
                    self.format_version
                ),
            ));
        }
        let obs = &self.observation;
        if obs.cameras.is_empty() {
            return Err(bad("observation.cameras", "must name at least one camera"));
        }
        for (i, cam) in obs.cameras.iter().enumerate() {
            if cam.is_empty() {
                return Err(bad(
                    format!("observation.cameras[{i}]"),
                    "must not be empty",
                ));
            }
            if obs.cameras[..i].contains(cam) {
                return Err(bad(
                    format!("observation.cameras[{i}]"),
                    format!("`{cam}` is listed twice"),
                ));
            }
        }
        let d = self.downsample();
        for (field, v) in [
            ("observation.image_height", obs.image_height),
            ("observation.image_width", obs.image_width),
        ] {
            if v == 0 || v % d != 0 {
                return Err(bad(
                    field,
                    format!(
                        "is {v}; it must be a positive multiple of the encoder downsampling {d}"
                    ),
                ));
            }
        }
        positive("observation.state_dim", obs.state_dim)?;
        if obs.camera_sizes.is_some() {
            return Err(bad(
                "observation.camera_sizes",
                "this architecture encodes every camera at image_height x image_width; remove it",
            ));
        }
        positive("action.action_dim", self.action.action_dim)?;
        positive("action.chunk_len", self.action.chunk_len)?;
        if let Some(n) = self.action.execute_len {
            if n == 0 || n > self.action.chunk_len {
                return Err(ConfigError::invalid(
                    "action.execute_len",
                    format!("must be 1 to action.chunk_len ({})", self.action.chunk_len),
                ));
            }
        }

        let n = &self.normalization;
        stats(
            "normalization.state_mean",
            &n.state_mean,
            obs.state_dim,
            false,
        )?;
        stats("normalization.state_std", &n.state_std, obs.state_dim, true)?;
        stats(
            "normalization.action_mean",
            &n.action_mean,
            self.action.action_dim,
            false,
        )?;
        stats(
            "normalization.action_std",
            &n.action_std,
            self.action.action_dim,
            true,
        )?;

        positive("vocab.size", self.vocab.size)?;
        for (field, tok) in [
            ("vocab.pad_token", &self.vocab.pad_token),
            ("vocab.bos_token", &self.vocab.bos_token),
            ("vocab.eos_token", &self.vocab.eos_token),
        ] {
            if tok.is_empty() {
                return Err(bad(field, "must not be empty"));
            }
        }

        if self.visual_encoder.stages.is_empty() {
            return Err(bad("visual_encoder.stages", "needs at least one stage"));
        }
        for (i, &c) in self.visual_encoder.stages.iter().enumerate() {
            positive(&format!("visual_encoder.stages[{i}]"), c)?;
        }
        positive(
            "visual_encoder.latent_channels",
            self.visual_encoder.latent_channels,
        )?;
        let ve = &self.visual_encoder;
        if ve.keypoint_stage >= ve.stages.len() {
            return Err(bad(
                "visual_encoder.keypoint_stage",
                format!(
                    "is {}, but the encoder has {} stages",
                    ve.keypoint_stage,
                    ve.stages.len()
                ),
            ));
        }

        let te = &self.text_encoder;
        heads("text_encoder", te.dim, te.heads)?;
        if te.max_len < 2 {
            return Err(bad(
                "text_encoder.max_len",
                "must be at least 2 (BOS and one token)",
            ));
        }

        positive("router.hidden", self.router.hidden)?;
        probability("router.text_threshold", self.router.text_threshold)?;
        probability("router.visual_threshold", self.router.visual_threshold)?;
        if let Some(r) = &self.router.input_reference {
            let c = self.visual_encoder.latent_channels;
            for (name, v) in [
                ("latent_mean", &r.latent_mean),
                ("latent_std", &r.latent_std),
            ] {
                if v.len() != c {
                    return Err(bad(
                        format!("router.input_reference.{name}"),
                        format!("has {} values, the latent has {c} channels", v.len()),
                    ));
                }
            }
            if r.latent_mean.iter().any(|m| !m.is_finite()) {
                return Err(bad("router.input_reference.latent_mean", "must be finite"));
            }
            if r.latent_std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                return Err(bad(
                    "router.input_reference.latent_std",
                    "must be positive and finite",
                ));
            }
            if !(r.novelty_p99.is_finite() && r.novelty_p99 > 0.0) {
                return Err(bad(
                    "router.input_reference.novelty_p99",
                    "must be positive and finite",
                ));
            }
        }

        let tr = &self.text_reasoner;
        heads("text_reasoner", tr.dim, tr.heads)?;
        positive("text_reasoner.layers", tr.layers)?;
        positive("text_reasoner.mlp_dim", tr.mlp_dim)?;
        positive("text_reasoner.max_new_tokens", tr.max_new_tokens)?;

        let v = &self.video_dit;
        heads("video_dit", v.dim, v.heads)?;
        positive("video_dit.layers", v.layers)?;
        positive("video_dit.mlp_dim", v.mlp_dim)?;
        positive("video_dit.history_frames", v.history_frames)?;
        positive("video_dit.future_frames", v.future_frames)?;
        even("video_dit.timestep_dim", v.timestep_dim)?;
        v.flow.check("video_dit.flow")?;

        let a = &self.action_dit;
        heads("action_dit", a.dim, a.heads)?;
        positive("action_dit.layers", a.layers)?;
        positive("action_dit.mlp_dim", a.mlp_dim)?;
        even("action_dit.timestep_dim", a.timestep_dim)?;
        a.flow.check("action_dit.flow")?;
        if a.max_prefix_delay >= self.action.chunk_len {
            return Err(ConfigError::invalid(
                "action_dit.max_prefix_delay",
                format!(
                    "is {}; it must be shorter than action.chunk_len ({})",
                    a.max_prefix_delay, self.action.chunk_len
                ),
            ));
        }
        if a.prefix_summary && !a.global_condition {
            return Err(ConfigError::invalid(
                "action_dit.prefix_summary",
                "needs action_dit.global_condition, the MLP it feeds",
            ));
        }
        Ok(())
    }
}

fn positive(field: &str, v: usize) -> Result<(), ConfigError> {
    if v == 0 {
        return Err(ConfigError::invalid(field, "must be positive"));
    }
    Ok(())
}

fn even(field: &str, v: usize) -> Result<(), ConfigError> {
    if v == 0 || v % 2 != 0 {
        return Err(ConfigError::invalid(
            field,
            format!("is {v}; it must be a positive even number"),
        ));
    }
    Ok(())
}

fn heads(prefix: &str, dim: usize, heads: usize) -> Result<(), ConfigError> {
    positive(&format!("{prefix}.dim"), dim)?;
    positive(&format!("{prefix}.heads"), heads)?;
    if dim % heads != 0 {
        return Err(ConfigError::invalid(
            format!("{prefix}.heads"),
            format!("is {heads}; it must divide {prefix}.dim = {dim}"),
        ));
    }
    Ok(())
}

fn probability(field: &str, v: f32) -> Result<(), ConfigError> {
    if !(0.0..=1.0).contains(&v) {
        return Err(ConfigError::invalid(
            field,
            format!("is {v}; it must lie in [0, 1]"),
        ));
    }
    Ok(())
}

fn stats(field: &str, values: &[f32], len: usize, is_std: bool) -> Result<(), ConfigError> {
    if values.len() != len {
        return Err(ConfigError::invalid(
            field,
            format!("has {} values, expected {len}", values.len()),
        ));
    }
    for (i, &v) in values.iter().enumerate() {
        if !v.is_finite() || (is_std && v <= 0.0) {
            let need = if is_std { "finite and > 0" } else { "finite" };
            return Err(ConfigError::invalid(
                format!("{field}[{i}]"),
                format!("is {v}; it must be {need}"),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_config_is_valid_and_round_trips() {
        let c = crate::presets::tiny();
        c.validate().unwrap();
        let back = ModelConfig::from_json(&c.to_json()).unwrap();
        assert_eq!(c, back);
        assert_eq!(c.tokens_per_frame(), 32);
    }

    #[test]
    fn unknown_field_is_named() {
        let mut v: serde_json::Value =
            serde_json::from_str(&crate::presets::tiny().to_json()).unwrap();
        v["router"]["treshold"] = serde_json::json!(0.5);
        let err = ModelConfig::from_json(&v.to_string())
            .unwrap_err()
            .to_string();
        assert!(err.contains("treshold"), "{err}");
    }

    #[test]
    fn missing_field_is_named() {
        let mut v: serde_json::Value =
            serde_json::from_str(&crate::presets::tiny().to_json()).unwrap();
        v["video_dit"]
            .as_object_mut()
            .unwrap()
            .remove("future_frames");
        let err = ModelConfig::from_json(&v.to_string())
            .unwrap_err()
            .to_string();
        assert!(err.contains("future_frames"), "{err}");
    }

    #[test]
    fn a_flow_sampler_names_its_bad_field_under_its_prefix() {
        let good = FlowConfig::new(10, 5.0);
        assert!(good.check("flow").is_ok());
        type Mutation = fn(&mut FlowConfig);
        let cases: [(&str, Mutation); 4] = [
            ("flow.steps", |f| f.steps = 0),
            ("flow.shift", |f| f.shift = f64::INFINITY),
            ("flow.shift", |f| f.shift = 0.0),
            ("flow.noise_scale", |f| f.noise_scale = -1.0),
        ];
        for (field, mutate) in cases {
            let mut f = good.clone();
            mutate(&mut f);
            let err = f.check("flow").unwrap_err().to_string();
            assert!(
                err.contains(&format!("`{field}`")),
                "expected `{field}` in: {err}"
            );
        }
    }

    #[test]
    fn bad_values_name_their_field() {
        type Mutation = Box<dyn Fn(&mut ModelConfig)>;
        let cases: Vec<(&str, Mutation)> = vec![
            ("video_dit.heads", Box::new(|c| c.video_dit.heads = 5)),
            (
                "visual_encoder.keypoint_stage",
                Box::new(|c| c.visual_encoder.keypoint_stage = 4),
            ),
            (
                "observation.image_height",
                Box::new(|c| c.observation.image_height = 50),
            ),
            (
                "observation.camera_sizes",
                Box::new(|c| c.observation.camera_sizes = Some(vec![[64, 64], [32, 32]])),
            ),
            (
                "normalization.action_std[2]",
                Box::new(|c| c.normalization.action_std[2] = 0.0),
            ),
            (
                "normalization.state_mean",
                Box::new(|c| c.normalization.state_mean.pop().map(|_| ()).unwrap_or(())),
            ),
            (
                "router.visual_threshold",
                Box::new(|c| c.router.visual_threshold = 1.5),
            ),
            (
                "action_dit.flow.shift",
                Box::new(|c| c.action_dit.flow.shift = f64::NAN),
            ),
            (
                "action_dit.flow.noise_scale",
                Box::new(|c| c.action_dit.flow.noise_scale = -0.5),
            ),
            (
                "video_dit.flow.noise_scale",
                Box::new(|c| c.video_dit.flow.noise_scale = f64::INFINITY),
            ),
            (
                "action_dit.max_prefix_delay",
                Box::new(|c| c.action_dit.max_prefix_delay = c.action.chunk_len),
            ),
            (
                "action_dit.prefix_summary",
                Box::new(|c| {
                    c.action_dit.prefix_summary = true;
                    c.action_dit.global_condition = false;
                }),
            ),
            (
                "observation.cameras[1]",
                Box::new(|c| c.observation.cameras[1] = c.observation.cameras[0].clone()),
            ),
            ("format_version", Box::new(|c| c.format_version = 99)),
            ("action.chunk_len", Box::new(|c| c.action.chunk_len = 0)),
            (
                "action.execute_len",
                Box::new(|c| c.action.execute_len = Some(c.action.chunk_len + 1)),
            ),
            (
                "action.execute_len",
                Box::new(|c| c.action.execute_len = Some(0)),
            ),
            (
                "router.input_reference.latent_std",
                Box::new(|c| {
                    let n = c.visual_encoder.latent_channels;
                    c.router.input_reference = Some(InputReference {
                        latent_mean: vec![0.0; n],
                        latent_std: vec![0.0; n],
                        novelty_p99: 1.0,
                        frames: 2,
                    })
                }),
            ),
            (
                "router.input_reference.latent_mean",
                Box::new(|c| {
                    c.router.input_reference = Some(InputReference {
                        latent_mean: vec![0.0; 1],
                        latent_std: vec![1.0; 1],
                        novelty_p99: 1.0,
                        frames: 2,
                    })
                }),
            ),
        ];
        for (field, mutate) in cases {
            let mut c = crate::presets::tiny();
            mutate(&mut c);
            let err = c.validate().unwrap_err().to_string();
            assert!(
                err.contains(&format!("`{field}`")),
                "expected `{field}` in: {err}"
            );
        }
    }

    #[test]
    fn real_scale_config_is_valid() {
        let c = crate::presets::real_scale_libero();
        c.validate().unwrap();
        assert_eq!(
            c.tokens_per_frame(),
            98,
            "LIBERO: 98 latent tokens per frame"
        );
    }
}
