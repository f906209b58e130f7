//! [`FastWamPolicy`]: a whole Fast-WAM model directory, from observations
//! (camera images, proprio state, task instruction) to robot actions.
//!
//! Per chunk, for a batch of sessions: the prompt's umT5 embedding (from a
//! bounded LRU shared by every session with the same prompt: the reference
//! re-encodes it every chunk), the canvas of the layout's views through the
//! VAE encoder, the state normalized, the chunk in the mode asked for, the
//! actions de-normalized (and LIBERO's gripper mapped). Every stage's
//! output can be returned for comparison with a PyTorch run.

use std::num::NonZeroUsize;
use std::path::Path;
use std::sync::Mutex;

use lru::LruCache;
use tch::{Device, Kind, Tensor};

use super::layout::Layout;
use super::memory::ReasonerShapes;
use super::model::{ChunkMode, FastWam, FastWamConfig, PipelineConfig};
use super::router::DynamicRouter;
use super::staged::FastWamEpisode;
use super::text_encoder::UmT5Encoder;
use super::text_reasoner::TextReasoner;
use super::tokenizer::{prompt, PromptTokenizer};
use super::vae::{WanVaeDecoder, WanVaeEncoder};
use crate::error::{ConfigError, ModelError};
use crate::flow::{seeded_noise, NoiseStream};
use crate::memory_plan::MemoryPlan;
use crate::mode::ReasoningMode;
use crate::model::{CONFIG_FILE, TOKENIZER_FILE, WEIGHTS_FILE};
use crate::observation::{ImageU8, Observation};
use crate::runtime::{guarded, lock_global_rng, RuntimeOptions};
use crate::staged::StagedModel;
use crate::tensor_source::TensorSource;

/// The VAE encoder's weights in a Fast-WAM model directory.
pub const VAE_FILE: &str = "vae.safetensors";
/// The umT5 encoder's weights in a Fast-WAM model directory.
pub const TEXT_ENCODER_FILE: &str = "text_encoder.safetensors";
/// Prompts whose embeddings are kept, by default.
pub const PROMPT_CACHE: usize = 256;

/// Where a chunk's initial noise comes from.
#[derive(Debug, Clone)]
pub enum NoiseSpec {
    /// Fast-WAM's own convention: a CPU generator seeded with `seed` at
    /// every call, so every chunk starts from the same noise (upstream uses
    /// 42). The video noise comes from a second generator with the same
    /// seed. Reproduces an upstream run.
    Reference {
        /// The generator's seed.
        seed: u64,
    },
    /// The project's counter-based noise: a pure function of the session's
    /// seed and step (`crate::flow::seeded_noise`), the same on every device
    /// and in every batch.
    Seeded {
        /// The session's seed.
        seed: u64,
        /// The chunk's step index.
        step: u64,
    },
    /// Noise given by the caller (e.g. saved from an upstream run):
    /// actions `[H, A]`, and for an IDM chunk the video `[C, 1 + K, h, w]`.
    Given {
        /// The actions' initial noise.
        action: std::sync::Arc<HostTensor>,
        /// The video's initial noise (IDM only).
        video: Option<std::sync::Arc<HostTensor>>,
    },
}

/// A float32 tensor in host memory (shareable across threads).
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    /// Its shape.
    pub shape: Vec<i64>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl HostTensor {
    fn from_tensor(t: &Tensor) -> Result<Self, ModelError> {
        Ok(HostTensor {
            shape: t.size(),
            data: Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1))?,
        })
    }

    fn to_tensor(&self) -> Tensor {
        Tensor::from_slice(&self.data).view(self.shape.as_slice())
    }
}

impl NoiseSpec {
    /// Reads given noise from a safetensors file holding `action_noise`
    /// `[H, A]` and, for IDM chunks, `video_noise` `[C, 1 + K, h, w]`.
    pub fn from_file(path: &Path) -> Result<Self, ModelError> {
        let tensors = Tensor::read_safetensors(path)
            .map_err(|e| ModelError::io(path, std::io::Error::other(e.to_string())))?;
        let mut action = None;
        let mut video = None;
        for (name, t) in tensors {
            match name.as_str() {
                "action_noise" => action = Some(std::sync::Arc::new(HostTensor::from_tensor(&t)?)),
                "video_noise" => video = Some(std::sync::Arc::new(HostTensor::from_tensor(&t)?)),
                other => {
                    return Err(ModelError::InvalidRequest(format!(
                        "{}: unexpected tensor `{other}` (expected action_noise, video_noise)",
                        path.display()
                    )))
                }
            }
        }
        let action = action.ok_or_else(|| {
            ModelError::InvalidRequest(format!("{}: no tensor `action_noise`", path.display()))
        })?;
        Ok(NoiseSpec::Given { action, video })
    }
}

/// One session's observation.
#[derive(Debug, Clone)]
pub struct PolicyInput<'a> {
    /// Camera name → RGB image, the layout's cameras.
    pub images: &'a [(String, ImageU8)],
    /// Proprio state in robot units.
    pub state: &'a [f32],
    /// The task instruction (the prompt template is applied).
    pub task: &'a str,
    /// Its noise.
    pub noise: NoiseSpec,
}

/// Every stage's output for one session: views of the batch's tensors, in
/// the model's dtype and on its device (nothing is copied per chunk;
/// [`write_stages`] converts to float32 on the CPU when it writes them).
#[derive(Debug)]
pub struct StageOutputs {
    /// The VAE latent of the current canvas `[48, 1, h, w]`.
    pub latent: Tensor,
    /// The prompt's text embedding `[max_len, text_dim]` (padding zeroed).
    pub text: Tensor,
    /// The first flow step's action velocity `[H, A]`.
    pub velocity0: Tensor,
    /// The normalized chunk `[H, A]`.
    pub chunk: Tensor,
    /// The dreamed latents `[48, 1 + K, h, w]` (IDM only).
    pub video: Option<Tensor>,
}

impl StageOutputs {
    /// The named tensors `{prefix}.vae_latent`, `.text_embedding`,
    /// `.action_velocity0`, `.actions_normalized` and (IDM) `.video_latents`.
    fn named(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let host = |t: &Tensor| t.to_kind(Kind::Float).to_device(Device::Cpu).contiguous();
        let mut v = vec![
            (format!("{prefix}.vae_latent"), host(&self.latent)),
            (format!("{prefix}.text_embedding"), host(&self.text)),
            (format!("{prefix}.action_velocity0"), host(&self.velocity0)),
            (format!("{prefix}.actions_normalized"), host(&self.chunk)),
        ];
        if let Some(video) = &self.video {
            v.push((format!("{prefix}.video_latents"), host(video)));
        }
        v
    }
}

/// Writes the stage outputs of several results into one safetensors file:
/// for each `(prefix, output)`, the [`StageOutputs`] tensors and
/// `{prefix}.actions` (robot units, `[H, A]`). Returns the tensor count.
pub fn write_stages(path: &Path, outputs: &[(String, &PolicyOutput)]) -> Result<usize, ModelError> {
    let mut all = Vec::new();
    for (prefix, o) in outputs {
        all.extend(o.stages.named(prefix));
        all.push((
            format!("{prefix}.actions"),
            Tensor::from_slice(&o.actions).view([o.horizon as i64, o.action_dim as i64]),
        ));
    }
    Tensor::write_safetensors(&all, path)
        .map_err(|e| ModelError::io(path, std::io::Error::other(e.to_string())))?;
    Ok(all.len())
}

/// One session's result.
#[derive(Debug)]
pub struct PolicyOutput {
    /// `H × A` actions in robot units, row-major.
    pub actions: Vec<f32>,
    /// Actions per chunk.
    pub horizon: usize,
    /// Width of one action.
    pub action_dim: usize,
    /// Every stage's output.
    pub stages: StageOutputs,
}

/// A loaded Fast-WAM model directory.
#[derive(Debug)]
pub struct FastWamPolicy {
    core: FastWam,
    pipeline: PipelineConfig,
    text_encoder: UmT5Encoder,
    tokenizer: PromptTokenizer,
    vae: WanVaeEncoder,
    decoder: Option<WanVaeDecoder>,
    /// Prompt → (its umT5 embedding `[max_len, text_dim]`, that embedding
    /// averaged over the prompt's tokens `[text_dim]`).
    prompts: Mutex<LruCache<String, (Tensor, Tensor)>>,
    router: Option<DynamicRouter>,
    reasoner: Option<TextReasoner>,
    origin: String,
    parameters: u64,
}

impl FastWamPolicy {
    /// Loads `config.json` (with its `pipeline`), `model.safetensors`,
    /// `vae.safetensors`, `text_encoder.safetensors` and `tokenizer.json`.
    /// Any bad file fails the whole load, naming the file and the tensor or field.
    pub fn load(dir: &Path, opts: &RuntimeOptions) -> Result<Self, ModelError> {
        opts.check().map_err(ModelError::InvalidRequest)?;
        let cfg_path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| ModelError::io(&cfg_path, e))?;
        let config = FastWamConfig::from_json(&text)?;
        let pipeline = config.pipeline.clone().ok_or_else(|| {
            ConfigError::invalid(
                "pipeline",
                "missing: this directory holds only the experts (convert the release with `adawam convert-fastwam`)",
            )
        })?;
        let (device, kind) = (opts.device, opts.dtype.kind());
        let tok_path = dir.join(TOKENIZER_FILE);
        let tok_bytes = std::fs::read(&tok_path).map_err(|e| ModelError::io(&tok_path, e))?;
        let tokenizer =
            PromptTokenizer::from_json(&tok_bytes, pipeline.text_encoder.max_len as usize)?;
        let reasoner = match &config.adawam {
            Some(a) => Some(TextReasoner::load(dir, &a.text_reasoner, opts)?),
            None => None,
        };
        guarded(|| {
            let mut src = TensorSource::open(&dir.join(WEIGHTS_FILE), device, kind)?;
            let mut parameters = src.elements();
            let router = config.adawam.as_ref().map(|a| {
                src.scoped("router", |s| {
                    DynamicRouter::take(s, &a.router, pipeline.vae.z_dim, config.text_dim)
                })
            });
            let core = FastWam::from_source(config.clone(), src)?;
            if let Some(r) = &reasoner {
                parameters += r.model().parameter_count();
            }
            let mut src = TensorSource::open(&dir.join(VAE_FILE), device, kind)?;
            parameters += src.elements();
            let vae = WanVaeEncoder::take(&mut src, &pipeline.vae);
            let decoder = match pipeline.vae.decoder_dim {
                Some(_) => Some(WanVaeDecoder::take(&mut src, &pipeline.vae)?),
                None => None,
            };
            src.finish()?;
            let mut src = TensorSource::open(&dir.join(TEXT_ENCODER_FILE), device, kind)?;
            parameters += src.elements();
            let text_encoder = UmT5Encoder::take(&mut src, &pipeline.text_encoder);
            src.finish()?;
            Ok(FastWamPolicy {
                core,
                pipeline,
                text_encoder,
                tokenizer,
                vae,
                decoder,
                prompts: Mutex::new(LruCache::new(
                    NonZeroUsize::MIN.saturating_add(PROMPT_CACHE - 1),
                )),
                router,
                reasoner,
                origin: dir.display().to_string(),
                parameters,
            })
        })
    }

    /// The experts.
    pub fn core(&self) -> &FastWam {
        &self.core
    }

    /// The config.
    pub fn config(&self) -> &FastWamConfig {
        self.core.config()
    }

    /// The embodiment.
    pub fn layout(&self) -> Layout {
        self.pipeline.layout
    }

    /// The observation side of the config.
    pub fn pipeline(&self) -> &PipelineConfig {
        &self.pipeline
    }

    /// The VAE encoder.
    pub fn vae(&self) -> &WanVaeEncoder {
        &self.vae
    }

    /// Whether the directory's VAE has its decoder (dreams can be shown).
    pub fn has_decoder(&self) -> bool {
        self.decoder.is_some()
    }

    /// The model directory it was loaded from.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// Parameters of every file (experts, VAE, text encoder).
    pub fn parameter_count(&self) -> u64 {
        self.parameters
    }

    /// Prompts whose embeddings are cached now.
    pub fn cached_prompts(&self) -> usize {
        self.prompts.lock().map(|c| c.len()).unwrap_or(0)
    }

    /// The text embedding `[max_len, text_dim]` of a task, from the cache
    /// or encoded once.
    pub fn text_embedding(&self, task: &str) -> Result<Tensor, ModelError> {
        Ok(self.prompt_embedding(task, "task")?.0)
    }

    /// The embedding of `text`'s prompt and its token average, from the
    /// cache or encoded once; `field` names the text in errors.
    pub fn prompt_embedding(
        &self,
        text: &str,
        field: &str,
    ) -> Result<(Tensor, Tensor), ModelError> {
        let p = prompt(text.trim());
        if text.trim().is_empty() {
            return Err(crate::error::TextError::Empty {
                field: field.into(),
            }
            .into());
        }
        if let Some(t) = self.prompts.lock().ok().and_then(|mut c| {
            c.get(&p)
                .map(|(a, b)| (a.shallow_clone(), b.shallow_clone()))
        }) {
            return Ok(t);
        }
        let tokens = self.tokenizer.encode(&[p.as_str()], field)?;
        let emb = guarded(|| {
            let full = self
                .text_encoder
                .encode(&tokens.ids, &tokens.mask)
                .squeeze_dim(0);
            // Positions past the prompt are zero: the sum over all rows
            // divided by the token count is the average over the tokens.
            let n = tokens
                .mask
                .sum(Kind::Float)
                .clamp_min(1.0)
                .to_kind(full.kind())
                .to_device(full.device());
            let pooled = full.sum_dim_intlist(0, false, full.kind()) / n;
            Ok((full, pooled))
        })?;
        if let Ok(mut c) = self.prompts.lock() {
            c.put(p, (emb.0.shallow_clone(), emb.1.shallow_clone()));
        }
        Ok(emb)
    }

    /// What the loaded model holds on its device ([`super::memory`]): its
    /// weights as loaded, and the caches, batch rows and sessions from its
    /// shapes.
    pub fn memory_plan(&self) -> MemoryPlan {
        let kind = self.core.kind();
        let weights = self.parameters * kind.elt_size_in_bytes() as u64;
        let reasoner = self.reasoner.as_ref().map(|r| {
            ReasonerShapes::for_layout(
                r.model().config(),
                r.config(),
                r.model().processor().image_config(),
                self.pipeline.layout,
            )
        });
        super::memory::plan(
            self.config(),
            (&self.pipeline).into(),
            reasoner,
            weights,
            kind,
        )
    }

    /// Sizes the prompt cache for `sessions` sessions: two embeddings each
    /// (the task and the subtask in force), which the memory plan counts per
    /// session; so no live session's prompts are evicted by the others'.
    pub fn hold_sessions(&self, sessions: usize) {
        if let Ok(mut c) = self.prompts.lock() {
            c.resize(NonZeroUsize::new(sessions.saturating_mul(2)).unwrap_or(NonZeroUsize::MIN));
        }
    }

    /// AdaWAM's router, when the directory has one.
    pub fn router(&self) -> Option<&DynamicRouter> {
        self.router.as_ref()
    }

    /// AdaWAM's text reasoner, when the directory has one.
    pub fn reasoner(&self) -> Option<&TextReasoner> {
        self.reasoner.as_ref()
    }

    /// A row's initial noise `shape` (leading 1) from its spec, on the CPU:
    /// a drawn one scaled by `flow.noise_scale`, a given one as given.
    pub(crate) fn noise(
        &self,
        spec: &NoiseSpec,
        shape: &[i64],
        stream: NoiseStream,
    ) -> Result<Tensor, ModelError> {
        Ok(match *spec {
            NoiseSpec::Reference { seed } => {
                let _guard = lock_global_rng();
                tch::manual_seed(seed as i64);
                let x = Tensor::randn(shape, (Kind::Float, Device::Cpu));
                match self.config().flow.noise_factor() {
                    Some(k) => x * k,
                    None => x,
                }
            }
            NoiseSpec::Seeded { seed, step } => {
                let n: i64 = shape.iter().product();
                let mut x = seeded_noise(seed, step, stream, n as usize);
                self.config().flow.scale_noise(&mut x);
                Tensor::from_slice(&x).view(shape)
            }
            NoiseSpec::Given {
                ref action,
                ref video,
            } => {
                let (t, field) = match stream {
                    NoiseStream::Action => (Some(action), "action_noise"),
                    NoiseStream::Video => (video.as_ref(), "video_noise"),
                };
                let t =
                    t.ok_or_else(|| ModelError::InvalidRequest(format!("{field}: not given")))?;
                if t.shape != shape[1..] {
                    return Err(ModelError::InvalidRequest(format!(
                        "{field}: shape {:?}, expected {:?}",
                        t.shape,
                        &shape[1..]
                    )));
                }
                t.to_tensor().unsqueeze(0)
            }
        })
    }

    /// Decodes dreamed latents `[z, F, h, w]` (an IDM chunk's
    /// `stages.video`) into `1 + 4(F − 1)` RGB frames. An error when the
    /// directory's VAE has no decoder.
    pub fn decode_dreams(&self, latents: &Tensor) -> Result<Vec<ImageU8>, ModelError> {
        let dec = self.decoder.as_ref().ok_or_else(|| {
            ModelError::InvalidRequest(
                "this model directory's VAE has no decoder (vae.decoder_dim)".into(),
            )
        })?;
        guarded(|| {
            let x = latents
                .to_device(self.core.device())
                .to_kind(self.core.kind())
                .unsqueeze(0);
            let px = dec.decode(&x).squeeze_dim(0); // [3, T, H, W] in [-1, 1]
            let u8s = ((px.to_kind(Kind::Float) + 1.0) * 127.5)
                .round()
                .clamp(0.0, 255.0)
                .to_kind(Kind::Uint8)
                .permute([1, 2, 3, 0])
                .to_device(Device::Cpu)
                .contiguous();
            let s = u8s.size();
            (0..s[0])
                .map(|t| {
                    Ok(ImageU8 {
                        height: s[1] as usize,
                        width: s[2] as usize,
                        channels: 3,
                        data: Vec::<u8>::try_from(u8s.get(t).flatten(0, -1))?,
                    })
                })
                .collect()
        })
    }

    /// One chunk for each session of the batch, in `mode`, through the
    /// same stages the scheduler runs ([`StagedModel`]), with every stage's
    /// output kept.
    pub fn act(
        &self,
        batch: &[PolicyInput<'_>],
        mode: ChunkMode,
    ) -> Result<Vec<PolicyOutput>, ModelError> {
        let preparer = self.preparer();
        let prepared = batch
            .iter()
            .map(|input| {
                preparer.prepare(&Observation {
                    images: input.images.to_vec(),
                    state: input.state.to_vec(),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mode = ReasoningMode::Forced {
            text: false,
            visual: mode == ChunkMode::Idm,
        };
        let rows = self.perceive_rows(
            batch
                .iter()
                .zip(&prepared)
                .map(|(input, obs)| {
                    let episode = FastWamEpisode {
                        task: input.task.to_string(),
                        subtask: None,
                        step: 0,
                        seed: 0,
                    };
                    (episode, obs, input.noise.clone(), mode, false)
                })
                .collect(),
        )?;
        let rows = self.reason_and_imagine(rows)?;
        Ok(self
            .act_rows(rows)?
            .into_iter()
            .map(|r| PolicyOutput {
                horizon: r.output.chunk.horizon,
                action_dim: r.output.chunk.action_dim,
                actions: r.output.chunk.actions,
                stages: r.stages,
            })
            .collect())
    }
}
