//! # adawam-models: the tensor math of AdaWAM
//!
//! Every module of the paper (§3.2) as a tch module with a typed config, the
//! model directory format, and the batched adaptive step (§3.4). This crate
//! has no sockets and no async: the server crates (`server/`) own I/O, sessions and
//! scheduling, and drive any [`StagedModel`] stage by stage.
//!
//! ## Layout, in the order data flows through one step
//!
//! | paper | module |
//! |---|---|
//! | o_t, proprio | [`observation`]: validation against the spec, to tensors |
//! | visual encoder E, z_t = E(o_t) (and its decoder) | [`visual_encoder`] |
//! | text embeddings e_l, e_c | [`tokenizer`] (`tokenizer.json`), [`text_encoder`] |
//! | latent history z_≤t, subtask c_t, step, seed | [`episode`] |
//! | Dynamic Router R_ψ, `<TR>` / `<VR>` | [`router`] |
//! | Text Reasoning Module V_ω | [`text_reasoner`] |
//! | VideoDiT M_θ, foresight z̃_f | [`video_dit`] |
//! | ActionDiT π_φ, a_{t:t+H} | [`action_dit`] |
//! | flow matching, Euler sampler | [`flow`] |
//! | real-time chunking: the prefix guidance of the action sampler | [`realtime_chunking`] |
//! | how the bits are decided: adaptive, the ablations, forced | [`mode`] |
//! | one step's types: request, router decision, timings, chunk, output | [`step`] |
//! | the tiny family's stages (the batched adaptive step) | [`pipeline`] |
//! | post-processing: de-normalized actions, the chunk and the next episode | [`postprocess`] |
//! | the staged step every family implements (perceive, reason, imagine, act; episodes) | [`staged`] |
//! | shared layers (attention, adaLN DiT block) | [`nn`] |
//! | `config.json`, presets, weights, loading | [`config`], [`presets`], [`weights`], [`model`] |
//! | device and dtype | [`runtime`] |
//! | which kernels libtorch's MKL runs on a non-Intel CPU | [`mkl_dispatch`] |
//! | the device memory plan: weights, caches, batch rows, sessions; the session limit of a device | [`memory_plan`] |
//! | stage-1 / stage-2 objectives (§3.3): L_FM + λ Σ L_BCE, L_NLL | [`training`] |
//! | Fast-WAM (the real backbone): video expert, action expert, mixture-of-transformers attention | [`fastwam`] |
//! | checkpoint tensors by name, strict, read one at a time | [`tensor_source`] |
//! | layers taken by checkpoint name (linear, RMSNorm), shared by the ported families | [`named_layers`] |
//! | Qwen3-VL (the real Text Reasoning Module): vision tower, language model, processor, KV-cached decoding | [`qwen3_vl`] |
//!
//! ## A first step
//!
//! ```no_run
//! use adawam_models::{AdaWam, RuntimeOptions, ReasoningMode, StagedModel, StepRequest};
//! # fn main() -> Result<(), adawam_models::ModelError> {
//! let model = AdaWam::load_embedded(&RuntimeOptions::default())?;
//! let episode = model.new_episode("put the red cube in the basket", 7)?;
//! # let observation: adawam_models::Observation = unimplemented!();
//! let obs = model.prepare(&observation)?;
//! let out = model.step(&[StepRequest {
//!     episode: &episode, observation: &obs, mode: ReasoningMode::Adaptive, return_dreams: false,
//! }])?;
//! println!("{:?}", out[0].chunk.actions);
//! # Ok(()) }
//! ```

pub mod action_dit;
pub mod config;
pub mod episode;
pub mod error;
pub mod fastwam;
pub mod flow;
pub mod memory_plan;
pub mod mkl_dispatch;
pub mod mode;
pub mod model;
pub mod named_layers;
pub mod nn;
pub mod observation;
pub mod pipeline;
pub mod postprocess;
pub mod presets;
pub mod qwen3_vl;
pub mod realtime_chunking;
pub mod router;
pub mod runtime;
pub mod staged;
pub mod step;
pub mod tensor_source;
pub mod text_encoder;
pub mod text_reasoner;
pub mod tokenizer;
pub mod training;
pub mod video_dit;
pub mod visual_encoder;
pub mod weights;

pub use config::ModelConfig;
pub use episode::EpisodeState;
pub use error::{ConfigError, ModelError, ObservationError, TextError, WeightError};
pub use mode::ReasoningMode;
pub use model::{AdaWam, ModelSource};
pub use observation::{ImageU8, Observation, PreparedObservation};
pub use pipeline::{Foresight, Imagining, Perception};
pub use runtime::{DType, RuntimeOptions};
pub use staged::{
    BoxedEpisode, Capabilities, Decoding, Episode, Imagined, ModelSpec, NoDecode,
    ObservationPreparer, Perceived, StagedModel,
};
pub use step::{ActionChunk, DreamFrame, ModuleTimings, RouterDecision, StepOutput, StepRequest};
