//! [`AdaWam`]: every module of the model, built from a [`ModelConfig`] into one
//! `VarStore`, and the model directory format it loads from and saves to.
//!
//! A model directory holds `config.json`, `model.safetensors` and
//! `tokenizer.json` (see `docs/model-format.md`). The embedded default model
//! is the directory `models/default/`, compiled into the binary, and it loads
//! through the same [`AdaWam::load`] as any other checkpoint.

use std::borrow::Cow;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use tch::nn::VarStore;
use tch::{Device, Kind};

use crate::action_dit::ActionDit;
use crate::config::{FlowConfig, ModelConfig};
use crate::error::{ConfigError, ModelError};
use crate::flow::FlowSampler;
use crate::router::Router;
use crate::runtime::RuntimeOptions;
use crate::text_encoder::TextEncoder;
use crate::text_reasoner::{TextReasoner, TokenIds};
use crate::tokenizer::TextTokenizer;
use crate::video_dit::VideoDit;
use crate::visual_encoder::VisualEncoder;
use crate::weights;

/// File names inside a model directory.
pub const CONFIG_FILE: &str = "config.json";
/// Weights file.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Tokenizer file.
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// The three files of a model directory, read into memory.
#[derive(Debug, Clone)]
pub struct ModelSource {
    /// `config.json` text.
    pub config_json: String,
    /// `tokenizer.json` bytes.
    pub tokenizer_json: Cow<'static, [u8]>,
    /// `model.safetensors` bytes.
    pub weights: Cow<'static, [u8]>,
    /// Where it came from, for messages and the model-info API.
    pub origin: String,
}

impl ModelSource {
    /// Reads a model directory.
    pub fn from_dir(dir: impl AsRef<Path>) -> Result<Self, ModelError> {
        let dir = dir.as_ref();
        let read = |name: &str| {
            let p = dir.join(name);
            std::fs::read(&p).map_err(|e| ModelError::io(&p, e))
        };
        let config_json = String::from_utf8(read(CONFIG_FILE)?).map_err(|e| {
            ModelError::Config(ConfigError::invalid("(file)", format!("not UTF-8: {e}")))
        })?;
        Ok(ModelSource {
            config_json,
            tokenizer_json: Cow::Owned(read(TOKENIZER_FILE)?),
            weights: Cow::Owned(read(WEIGHTS_FILE)?),
            origin: dir.display().to_string(),
        })
    }

    /// The embedded default model (`models/default/`, compiled in).
    pub fn embedded() -> Self {
        ModelSource {
            config_json: include_str!("../default/config.json").to_string(),
            tokenizer_json: Cow::Borrowed(include_bytes!("../default/tokenizer.json")),
            weights: Cow::Borrowed(include_bytes!("../default/model.safetensors")),
            origin: "embedded:models/default".into(),
        }
    }
}

/// How many times each module ran: batched calls and samples in them.
#[derive(Debug, Default)]
pub struct Invocations {
    calls: [AtomicU64; 5],
    samples: [AtomicU64; 5],
}

/// The modules, for [`Invocations`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Module {
    /// Visual encoder E.
    Encoder = 0,
    /// Dynamic router.
    Router = 1,
    /// Text Reasoning Module.
    TextReasoner = 2,
    /// VideoDiT.
    VideoDit = 3,
    /// ActionDiT.
    ActionDit = 4,
}

impl Invocations {
    pub(crate) fn record(&self, m: Module, samples: usize) {
        self.calls[m as usize].fetch_add(1, Ordering::Relaxed);
        self.samples[m as usize].fetch_add(samples as u64, Ordering::Relaxed);
    }

    /// Batched calls of `m` so far.
    pub fn calls(&self, m: Module) -> u64 {
        self.calls[m as usize].load(Ordering::Relaxed)
    }

    /// Samples processed by `m` so far.
    pub fn samples(&self, m: Module) -> u64 {
        self.samples[m as usize].load(Ordering::Relaxed)
    }
}

/// A loaded AdaWAM model.
#[derive(Debug)]
pub struct AdaWam {
    pub(crate) config: ModelConfig,
    pub(crate) tokenizer: TextTokenizer,
    pub(crate) tokenizer_json: Vec<u8>,
    pub(crate) vs: VarStore,
    pub(crate) device: Device,
    pub(crate) kind: Kind,
    pub(crate) visual_encoder: VisualEncoder,
    pub(crate) text_encoder: TextEncoder,
    pub(crate) router: Router,
    pub(crate) text_reasoner: TextReasoner,
    pub(crate) video_dit: VideoDit,
    pub(crate) action_dit: ActionDit,
    pub(crate) video_sampler: FlowSampler,
    pub(crate) action_sampler: FlowSampler,
    pub(crate) invocations: Invocations,
    pub(crate) origin: String,
}

impl AdaWam {
    /// Builds every module with fresh (random) parameters, in f32, on `device`.
    /// Parameter names are `visual_encoder.*`, `text_encoder.*`, `router.*`,
    /// `text_reasoner.*`, `video_dit.*` and `action_dit.*`.
    pub fn build(
        config: ModelConfig,
        tokenizer_json: &[u8],
        device: Device,
    ) -> Result<Self, ModelError> {
        Self::build_seeded(config, tokenizer_json, device, None)
    }

    /// Builds under [`crate::runtime::lock_global_rng`]: parameter initialization draws from
    /// libtorch's global generator, so two concurrent builds would interleave
    /// their draws and a seeded build would stop being reproducible.
    fn build_seeded(
        config: ModelConfig,
        tokenizer_json: &[u8],
        device: Device,
        seed: Option<i64>,
    ) -> Result<Self, ModelError> {
        let _guard = crate::runtime::lock_global_rng();
        if let Some(seed) = seed {
            tch::manual_seed(seed);
        }
        config.validate()?;
        let tokenizer = TextTokenizer::from_json(tokenizer_json, &config)?;
        let vs = VarStore::new(device);
        let root = vs.root();
        let visual_encoder = VisualEncoder::new(&root / "visual_encoder", &config);
        let text_encoder = TextEncoder::new(&root / "text_encoder", &config);
        let router = Router::new(&root / "router", &config);
        let ids = TokenIds {
            pad: tokenizer.pad,
            bos: tokenizer.bos,
            eos: tokenizer.eos,
            used_vocab: tokenizer.vocab_size() as i64,
        };
        let text_reasoner = TextReasoner::new(&root / "text_reasoner", &config, ids);
        let video_dit = VideoDit::new(&root / "video_dit", &config);
        let action_dit = ActionDit::new(&root / "action_dit", &config);
        Ok(AdaWam {
            video_sampler: FlowSampler::from(&config.video_dit.flow),
            action_sampler: FlowSampler::from(&config.action_dit.flow),
            config,
            tokenizer,
            tokenizer_json: tokenizer_json.to_vec(),
            vs,
            device,
            kind: Kind::Float,
            visual_encoder,
            text_encoder,
            router,
            text_reasoner,
            video_dit,
            action_dit,
            invocations: Invocations::default(),
            origin: "built".into(),
        })
    }

    /// Builds with parameters drawn from libtorch's generator seeded with `seed`
    /// (deterministic on the CPU).
    pub fn seeded(
        config: ModelConfig,
        tokenizer_json: &[u8],
        seed: i64,
    ) -> Result<Self, ModelError> {
        let mut m = Self::build_seeded(config, tokenizer_json, Device::Cpu, Some(seed))?;
        m.origin = format!("seeded:{seed}");
        Ok(m)
    }

    /// Loads a checkpoint: validates the config, builds the modules, strictly
    /// loads the weights, then moves to the requested dtype.
    pub fn load(source: &ModelSource, opts: &RuntimeOptions) -> Result<Self, ModelError> {
        opts.check().map_err(ModelError::InvalidRequest)?;
        let config = ModelConfig::from_json(&source.config_json)?;
        let mut m = Self::build(config, &source.tokenizer_json, opts.device)?;
        weights::load_into(&m.vs, &source.weights)?;
        m.set_dtype(opts.dtype.kind());
        m.origin = source.origin.clone();
        Ok(m)
    }

    /// Loads a model directory.
    pub fn load_dir(dir: impl AsRef<Path>, opts: &RuntimeOptions) -> Result<Self, ModelError> {
        Self::load(&ModelSource::from_dir(dir)?, opts)
    }

    /// Loads the embedded default model.
    pub fn load_embedded(opts: &RuntimeOptions) -> Result<Self, ModelError> {
        Self::load(&ModelSource::embedded(), opts)
    }

    /// Writes `config.json`, `tokenizer.json` and `model.safetensors` (f32) into `dir`.
    pub fn save_dir(&self, dir: impl AsRef<Path>) -> Result<(), ModelError> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        self.save_config(dir)?;
        let p = dir.join(TOKENIZER_FILE);
        std::fs::write(&p, &self.tokenizer_json).map_err(|e| ModelError::io(&p, e))?;
        weights::save(&self.vs, &dir.join(WEIGHTS_FILE))
    }

    /// Writes only `config.json` into the existing directory `dir` (for a
    /// config change that leaves the weights as they are).
    pub fn save_config(&self, dir: impl AsRef<Path>) -> Result<(), ModelError> {
        let p = dir.as_ref().join(CONFIG_FILE);
        std::fs::write(&p, self.config.to_json() + "\n").map_err(|e| ModelError::io(&p, e))
    }

    /// Converts every parameter to `kind` (f32, bf16 or f16).
    pub fn set_dtype(&mut self, kind: Kind) {
        if kind != self.kind {
            self.vs.set_kind(kind);
            self.kind = kind;
        }
    }

    /// Sets the ActionDiT's `action_dit.flow.noise_scale` (the initial
    /// noise of every chunk sampled from now on; [`save_config`](Self::save_config)
    /// writes it); refused unless finite and ≥ 0.
    pub fn set_action_noise_scale(&mut self, k: f64) -> Result<(), ModelError> {
        if let Some(why) = FlowConfig::noise_scale_problem(k) {
            return Err(ConfigError::invalid("action_dit.flow.noise_scale", why).into());
        }
        self.config.action_dit.flow.noise_scale = k;
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &TextTokenizer {
        &self.tokenizer
    }

    /// The parameter store (for training and inspection).
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// Mutable parameter store (for training: freezing, optimizers).
    pub fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    /// Device of the weights.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Kind (dtype) of the weights.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// Where the weights came from.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// Total parameter count.
    pub fn parameter_count(&self) -> usize {
        self.vs.variables().values().map(|t| t.numel()).sum()
    }

    /// Module invocation counters.
    pub fn invocations(&self) -> &Invocations {
        &self.invocations
    }
}
