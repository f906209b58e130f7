//! [`FastWam`]: the two experts and the proprio encoder of one Fast-WAM
//! checkpoint, its `config.json`, its strict loader, and one action chunk
//! in either inference mode.
//!
//! A Fast-WAM model directory holds `config.json` ([`FastWamConfig`]) and
//! `model.safetensors` with the released checkpoint's tensor names:
//! `mot.mixtures.video.*`, `mot.mixtures.action.*` and `proprio_encoder.*`
//! (docs/model-format.md lists them).

use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::action_dit::{ActionDit, ActionDitConfig};
use super::flow::FlowSchedule;
use super::layers::{KeyValue, Linear};
use super::layout::{Layout, Normalization};
use super::mot::{action_velocity, ActionContext, VideoCache};
use super::text_encoder::TextEncoderConfig;
use super::vae::VaeConfig;
use super::video_dit::{VideoDitConfig, WanVideoDit};
use crate::config::FlowConfig;
use crate::error::{ConfigError, ModelError};
use crate::realtime_chunking::Guidance;
use crate::runtime::{guarded, RuntimeOptions};
use crate::tensor_source::TensorSource;

/// The value of `family` in a Fast-WAM `config.json`.
pub const FAMILY: &str = "fastwam";

/// The value of `family` in an AdaWAM `config.json`: the Fast-WAM backbone
/// with the `adawam` section (router and text reasoner).
pub const ADAWAM_FAMILY: &str = "adawam";

/// The `adawam` section: what AdaWAM adds to the Fast-WAM backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaWamConfig {
    /// The Dynamic Router (`router.*` in `model.safetensors`).
    pub router: super::router::RouterConfig,
    /// The Text Reasoning Module (Qwen3-VL in a subdirectory).
    pub text_reasoner: super::text_reasoner::TextReasonerConfig,
}

/// Latent frames an IDM chunk denoises: the current one and two future ones.
pub const IDM_FRAMES: i64 = 3;

/// A Fast-WAM `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FastWamConfig {
    /// `"fastwam"`, or `"adawam"` with the [`adawam`](Self::adawam) section.
    pub family: String,
    /// The video expert.
    pub video_dit: VideoDitConfig,
    /// The action expert.
    pub action_dit: ActionDitConfig,
    /// Width of the text encoder's embeddings (4096: umT5-XXL).
    pub text_dim: i64,
    /// Proprio state width (8 on LIBERO, 14 on RoboTwin).
    pub proprio_dim: i64,
    /// Actions per chunk (32).
    pub action_horizon: i64,
    /// Euler steps and timestep shift (10, 5), shared by video and actions.
    pub flow: FlowConfig,
    /// What turns observations into the experts' inputs and their output
    /// into robot actions; absent in a directory that holds only the
    /// experts (then chunks take latents and text embeddings as tensors).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pipeline: Option<PipelineConfig>,
    /// AdaWAM's router and text reasoner (family `adawam` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adawam: Option<AdaWamConfig>,
}

/// The observation side of a Fast-WAM model directory (`pipeline`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Embodiment conventions (cameras, canvas, gripper).
    pub layout: Layout,
    /// The umT5 encoder (`text_encoder.safetensors`).
    pub text_encoder: TextEncoderConfig,
    /// The VAE encoder (`vae.safetensors`).
    pub vae: VaeConfig,
    /// State and action statistics.
    pub normalization: Normalization,
    /// Turn every view 180° before placing it: for clients that send
    /// LIBERO's raw renders (upside down). Off by default: openpi's LIBERO
    /// client, like Fast-WAM's evaluation, turns them before sending.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub turn_views_180: bool,
}

impl FastWamConfig {
    /// The released LIBERO checkpoint's architecture
    /// (`libero_uncond_2cam224.pt`): 7-D actions, 8-D state.
    pub fn libero() -> Self {
        Self::with_dims(7, 8)
    }

    /// The released RoboTwin checkpoint's architecture: 14-D actions and state.
    pub fn robotwin() -> Self {
        Self::with_dims(14, 14)
    }

    fn with_dims(action_dim: i64, proprio_dim: i64) -> Self {
        FastWamConfig {
            family: FAMILY.into(),
            video_dit: VideoDitConfig::wan22_ti2v_5b(),
            action_dit: ActionDitConfig::fastwam_1b(action_dim),
            text_dim: 4096,
            proprio_dim,
            action_horizon: 32,
            flow: FlowConfig::new(10, 5.0),
            pipeline: None,
            adawam: None,
        }
    }

    /// Parses `config.json`, naming the field of any error.
    pub fn from_json(text: &str) -> Result<Self, ConfigError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let c: FastWamConfig =
            serde_path_to_error::deserialize(de).map_err(|e| ConfigError::Parse {
                field: e.path().to_string(),
                reason: e.inner().to_string(),
            })?;
        c.validate()?;
        Ok(c)
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        match (self.family.as_str(), &self.adawam) {
            (FAMILY, None) => {}
            (ADAWAM_FAMILY, Some(a)) => {
                a.router.validate()?;
                a.text_reasoner.validate()?;
            }
            (FAMILY, Some(_)) => {
                return Err(ConfigError::invalid(
                    "adawam",
                    format!("the `adawam` section needs `family` = `{ADAWAM_FAMILY}`"),
                ))
            }
            (ADAWAM_FAMILY, None) => {
                return Err(ConfigError::invalid(
                    "adawam",
                    "missing: family `adawam` needs its router and text reasoner",
                ))
            }
            (other, _) => {
                return Err(ConfigError::invalid(
                    "family",
                    format!("`{other}` is not `{FAMILY}` or `{ADAWAM_FAMILY}`"),
                ))
            }
        }
        self.video_dit.validate()?;
        self.action_dit.validate(&self.video_dit)?;
        for (name, v) in [
            ("text_dim", self.text_dim),
            ("proprio_dim", self.proprio_dim),
            ("action_horizon", self.action_horizon),
        ] {
            if v < 1 {
                return Err(ConfigError::invalid(name, "must be at least 1"));
            }
        }
        self.flow.check("flow")?;
        if let Some(p) = &self.pipeline {
            p.text_encoder.validate()?;
            if p.text_encoder.dim != self.text_dim {
                return Err(ConfigError::invalid(
                    "pipeline.text_encoder.dim",
                    format!(
                        "{} differs from text_dim = {}",
                        p.text_encoder.dim, self.text_dim
                    ),
                ));
            }
            p.vae.validate()?;
            if p.vae.z_dim != self.video_dit.in_dim {
                return Err(ConfigError::invalid(
                    "pipeline.vae.z_dim",
                    format!(
                        "{} differs from video_dit.in_dim = {}",
                        p.vae.z_dim, self.video_dit.in_dim
                    ),
                ));
            }
            p.normalization.validate_dims(
                Some(self.proprio_dim as usize),
                Some(self.action_dit.action_dim as usize),
            )?;
        }
        Ok(())
    }
}

/// Whether the actions condition on the current frame alone or on a dreamed
/// future as well.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkMode {
    /// Base Fast-WAM (`first_frame`): the video prefill of the current latent
    /// once per chunk, its K/V reused by every action step. The paper's
    /// action-only chunk.
    FirstFrame,
    /// IDM (`idm`): N video denoising steps over the future latents, a
    /// prefill of the clean video, then the actions attending to all of it.
    /// The paper's `<VR>` chunk.
    Idm,
}

/// The step-invariant context of one chunk, computed once.
#[derive(Debug)]
pub struct ChunkContext {
    /// The raw context `[B, Lc, text_dim]`: text tokens ‖ proprio token.
    pub context: Tensor,
    /// The video blocks' cross-attention K/V over it.
    pub video: Vec<KeyValue>,
    /// The action blocks' cross-attention K/V and the action RoPE.
    pub action: ActionContext,
}

/// A dream in progress: the latents after the steps run so far.
#[derive(Debug)]
pub struct DreamPass {
    x: Tensor,
    first: Tensor,
    schedule: FlowSchedule,
    next: usize,
}

impl DreamPass {
    /// Flow steps still to run.
    pub fn remaining(&self) -> usize {
        self.schedule.steps() - self.next
    }
}

/// What one chunk produced, for a batch of B.
#[derive(Debug)]
pub struct ChunkOutput {
    /// Normalized actions `[B, H, A]` (float32).
    pub actions: Tensor,
    /// The first flow step's action velocity `[B, H, A]` (float32), for
    /// comparison with other implementations.
    pub first_velocity: Tensor,
    /// The denoised video latents `[B, C, 1 + K, h, w]` (float32), IDM only.
    pub video: Option<Tensor>,
}

/// A loaded Fast-WAM model.
#[derive(Debug)]
pub struct FastWam {
    config: FastWamConfig,
    video: WanVideoDit,
    action: ActionDit,
    proprio: Linear,
    device: Device,
    kind: Kind,
}

impl FastWam {
    /// Takes every tensor from `src`, strictly: a missing, unexpected or
    /// wrong-shaped tensor fails the load, and the error names all of them.
    pub fn from_source(config: FastWamConfig, mut src: TensorSource) -> Result<Self, ModelError> {
        config.validate()?;
        let c = &config;
        let (video, action) = src.scoped("mot", |s| {
            s.scoped("mixtures", |s| {
                (
                    s.scoped("video", |s| WanVideoDit::take(s, &c.video_dit, c.text_dim)),
                    s.scoped("action", |s| ActionDit::take(s, &c.action_dit, c.text_dim)),
                )
            })
        });
        let proprio = Linear::take(&mut src, "proprio_encoder", c.proprio_dim, c.text_dim);
        let (device, kind) = (src.device(), src.kind());
        src.finish()?;
        Ok(FastWam {
            config,
            video,
            action,
            proprio,
            device,
            kind,
        })
    }

    /// Loads `config.json` and `model.safetensors` (read tensor by tensor) from a
    /// model directory.
    pub fn load(dir: &Path, opts: &RuntimeOptions) -> Result<Self, ModelError> {
        opts.check().map_err(ModelError::InvalidRequest)?;
        let cfg_path = dir.join(crate::model::CONFIG_FILE);
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| ModelError::io(&cfg_path, e))?;
        let config = FastWamConfig::from_json(&text)?;
        let src = TensorSource::open(
            &dir.join(crate::model::WEIGHTS_FILE),
            opts.device,
            opts.dtype.kind(),
        )?;
        guarded(|| Self::from_source(config, src))
    }

    /// Seeded random weights of the config's real shapes (benchmarks).
    pub fn random(
        config: FastWamConfig,
        seed: i64,
        opts: &RuntimeOptions,
    ) -> Result<Self, ModelError> {
        guarded(|| {
            Self::from_source(
                config,
                TensorSource::random(seed, opts.device, opts.dtype.kind()),
            )
        })
    }

    /// The config.
    pub fn config(&self) -> &FastWamConfig {
        &self.config
    }

    /// The video expert.
    pub fn video(&self) -> &WanVideoDit {
        &self.video
    }

    /// The action expert.
    pub fn action(&self) -> &ActionDit {
        &self.action
    }

    /// The dtype of weights and activations.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// The device.
    pub fn device(&self) -> Device {
        self.device
    }

    fn input(&self, t: &Tensor) -> Tensor {
        t.to_device(self.device).to_kind(self.kind)
    }

    fn check(&self, name: &str, t: &Tensor, want: &[Option<i64>]) -> Result<(), ModelError> {
        let size = t.size();
        let ok = size.len() == want.len()
            && size
                .iter()
                .zip(want)
                .all(|(s, w)| w.is_none_or(|w| w == *s));
        if ok {
            Ok(())
        } else {
            let want: Vec<String> = want
                .iter()
                .map(|w| w.map_or("_".to_string(), |w| w.to_string()))
                .collect();
            Err(ModelError::InvalidRequest(format!(
                "{name}: shape {size:?}, expected [{}]",
                want.join(", ")
            )))
        }
    }

    /// The context of a chunk: text embeddings `[B, L, text_dim]` (the
    /// text encoder's output with padded positions zeroed) followed by the
    /// proprio token of the normalized state `[B, proprio_dim]`; and each
    /// block's cross-attention K/V over it.
    pub fn chunk_context(&self, text: &Tensor, state: &Tensor) -> Result<ChunkContext, ModelError> {
        let b = text.size().first().copied().unwrap_or(0);
        self.check("text", text, &[None, None, Some(self.config.text_dim)])?;
        self.check("state", state, &[Some(b), Some(self.config.proprio_dim)])?;
        guarded(|| {
            let proprio = self.proprio.forward(&self.input(state)).unsqueeze(1);
            let context = Tensor::cat(&[self.input(text), proprio], 1);
            let video = self
                .video
                .context_key_values(&self.video.embed_context(&context));
            let action = ActionContext::new(&self.action, &context, self.config.action_horizon);
            Ok(ChunkContext {
                context,
                video,
                action,
            })
        })
    }

    /// Denoises the future latent frames (IDM stage 1): `video_noise`
    /// `[B, C, 1 + K, h, w]`, with frame 0 replaced by `first_frame`
    /// `[B, C, 1, h, w]` before and after every step. The same as
    /// [`dream_begin`](Self::dream_begin), every [`dream_advance`](Self::dream_advance)
    /// step and [`dream_finish`](Self::dream_finish) in order.
    pub fn dream(
        &self,
        first_frame: &Tensor,
        video_noise: &Tensor,
        ctx: &ChunkContext,
    ) -> Result<Tensor, ModelError> {
        let mut pass = self.dream_begin(first_frame, video_noise)?;
        self.dream_advance(&mut pass, ctx, usize::MAX)?;
        Ok(self.dream_finish(pass))
    }

    /// Starts a dream that runs one flow step at a time, so that a
    /// scheduler can run other work between the steps of a long pass.
    pub fn dream_begin(
        &self,
        first_frame: &Tensor,
        video_noise: &Tensor,
    ) -> Result<DreamPass, ModelError> {
        guarded(|| {
            let first = self.input(first_frame);
            // A copy: the caller's noise must not change under it.
            let x = self.input(video_noise).copy();
            x.narrow(2, 0, 1).copy_(&first);
            Ok(DreamPass {
                x,
                first,
                schedule: FlowSchedule::new(&self.config.flow),
                next: 0,
            })
        })
    }

    /// Runs up to `steps` more flow steps of `pass`; returns how many remain.
    pub fn dream_advance(
        &self,
        pass: &mut DreamPass,
        ctx: &ChunkContext,
        steps: usize,
    ) -> Result<usize, ModelError> {
        guarded(|| {
            let b = pass.x.size()[0];
            let end = pass.schedule.steps().min(pass.next.saturating_add(steps));
            for i in pass.next..end {
                let t = pass.schedule.timestep(i, b, self.kind, self.device);
                let v = self.video.velocity(&pass.x, &t, &ctx.video);
                pass.x = pass.schedule.euler(i, &pass.x, &v);
                pass.x.narrow(2, 0, 1).copy_(&pass.first);
            }
            pass.next = end;
            Ok(pass.remaining())
        })
    }

    /// The dreamed latents of a pass (whatever steps it has run).
    pub fn dream_finish(&self, pass: DreamPass) -> Tensor {
        pass.x
    }

    /// The video K/V that conditions the actions: a prefill of clean
    /// latents `[B, C, F, h, w]` (the current frame, or the dreamed video).
    pub fn prefill(
        &self,
        latents: &Tensor,
        ctx: &ChunkContext,
        mode: ChunkMode,
    ) -> Result<VideoCache, ModelError> {
        guarded(|| {
            Ok(VideoCache::prefill(
                &self.video,
                &self.input(latents),
                &ctx.video,
                mode == ChunkMode::Idm,
                Some(self.config.action_horizon),
            ))
        })
    }

    /// Samples the actions from `noise` `[B, H, A]` by N Euler steps, each
    /// attending to `video`; with `guidance`, each step is guided towards
    /// the rows' real-time chunking prefixes. Returns the final actions and
    /// the first step's velocity, both float32.
    pub fn sample_actions(
        &self,
        video: &VideoCache,
        ctx: &ChunkContext,
        noise: &Tensor,
        guidance: Option<&Guidance>,
    ) -> Result<(Tensor, Tensor), ModelError> {
        let a = &self.config.action_dit;
        let b = noise.size().first().copied().unwrap_or(0);
        self.check(
            "action_noise",
            noise,
            &[
                Some(b),
                Some(self.config.action_horizon),
                Some(a.action_dim),
            ],
        )?;
        let sched = FlowSchedule::new(&self.config.flow);
        guarded(|| {
            let mut x = self.input(noise);
            let mut first = None;
            for i in 0..sched.steps() {
                let t = sched.timestep(i, b, self.kind, self.device);
                let velocity =
                    |x: &Tensor| action_velocity(&self.action, video, &ctx.action, x, &t);
                let v = match guidance {
                    // The network predicts noise − x₀ at noise level σ: the
                    // data-direction field at τ = 1 − σ is its negation.
                    Some(g) => {
                        let tau = 1.0 - f64::from(sched.timesteps[i]) / 1000.0;
                        -g.velocity(&x, tau, |x| -velocity(x))
                    }
                    None => velocity(&x),
                };
                x = sched.euler(i, &x, &v);
                first.get_or_insert(v);
            }
            let first = first.unwrap_or_else(|| x.zeros_like());
            Ok((x.to_kind(Kind::Float), first.to_kind(Kind::Float)))
        })
    }

    /// One whole chunk for a batch: context, (dream,) prefill, actions.
    /// `video_noise` `[B, C, 1 + K, h, w]` is required for [`ChunkMode::Idm`].
    pub fn chunk(
        &self,
        mode: ChunkMode,
        first_frame: &Tensor,
        text: &Tensor,
        state: &Tensor,
        action_noise: &Tensor,
        video_noise: Option<&Tensor>,
    ) -> Result<ChunkOutput, ModelError> {
        let v = &self.config.video_dit;
        let b = first_frame.size().first().copied().unwrap_or(0);
        self.check(
            "first_frame_latents",
            first_frame,
            &[Some(b), Some(v.in_dim), Some(1), None, None],
        )?;
        let ctx = self.chunk_context(text, state)?;
        let video = match mode {
            ChunkMode::FirstFrame => None,
            ChunkMode::Idm => {
                let noise = video_noise.ok_or_else(|| {
                    ModelError::InvalidRequest("video_noise: required for an IDM chunk".into())
                })?;
                let size = first_frame.size();
                self.check(
                    "video_noise",
                    noise,
                    &[Some(b), Some(v.in_dim), None, Some(size[3]), Some(size[4])],
                )?;
                Some(self.dream(first_frame, noise, &ctx)?)
            }
        };
        let cache = self.prefill(video.as_ref().unwrap_or(first_frame), &ctx, mode)?;
        let (actions, first_velocity) = self.sample_actions(&cache, &ctx, action_noise, None)?;
        Ok(ChunkOutput {
            actions,
            first_velocity,
            video: video.map(|v| v.to_kind(Kind::Float)),
        })
    }
}
