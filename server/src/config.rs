//! Command-line configuration. Every flag is also an environment variable
//! (`ADAWAM_*`); `adawam serve --help` lists them, and `docs/configuration.md`
//! documents them.

use std::path::PathBuf;
use std::time::Duration;

use adawam_models::fastwam::FastWamPolicy;
use adawam_models::{AdaWam, DType, RuntimeOptions};
use anyhow::Context;

/// Which model to load, where, in which precision.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelArgs {
    /// Model directory (config.json, model.safetensors, tokenizer.json).
    /// Default: the embedded model compiled from models/default/.
    #[arg(long, env = "ADAWAM_MODEL_DIR")]
    pub model_dir: Option<PathBuf>,
    /// cpu, cuda or cuda:N.
    #[arg(long, env = "ADAWAM_DEVICE", default_value = "cpu", value_parser = adawam_models::runtime::parse_device)]
    pub device: adawam_models::runtime::Device,
    /// f32, bf16 or f16.
    #[arg(long, env = "ADAWAM_DTYPE", default_value = "f32")]
    pub dtype: DType,
    /// libtorch intra-op threads (0 = auto: half the cores, at least one,
    /// leaving the rest to the I/O threads; see docs/performance.md).
    #[arg(long, env = "ADAWAM_TORCH_THREADS", default_value_t = 0)]
    pub torch_threads: i32,
}

/// The intra-op thread count `--torch-threads 0` picks on a machine with
/// `cores` cores: half of them, at least one. On the 2-core VM a second
/// libtorch thread made a served step 2-5x slower (docs/performance.md):
/// the OpenMP team and the tokio I/O threads contend for the cores.
pub fn auto_torch_threads(cores: usize) -> i32 {
    (cores / 2).max(1) as i32
}

impl ModelArgs {
    /// Sets libtorch's thread count and returns the device and dtype.
    pub fn runtime(&self) -> RuntimeOptions {
        let threads = if self.torch_threads > 0 {
            self.torch_threads
        } else {
            auto_torch_threads(std::thread::available_parallelism().map_or(1, |n| n.get()))
        };
        adawam_models::runtime::set_threads(threads);
        RuntimeOptions {
            device: self.device,
            dtype: self.dtype,
        }
    }

    /// Whether `--model-dir` holds a Fast-WAM-backbone model (its
    /// `config.json` says `"family": "fastwam"`, or `"adawam"` with the
    /// router and the Qwen3-VL text reasoner).
    pub fn is_fastwam(&self) -> bool {
        self.model_dir.as_ref().is_some_and(|d| {
            std::fs::read_to_string(d.join(adawam_models::model::CONFIG_FILE))
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                .is_some_and(|v| {
                    v["family"] == adawam_models::fastwam::model::FAMILY
                        || v["family"] == adawam_models::fastwam::model::ADAWAM_FAMILY
                })
        })
    }

    /// Loads a Fast-WAM model directory (see [`is_fastwam`](Self::is_fastwam)).
    pub fn load_fastwam(&self) -> anyhow::Result<FastWamPolicy> {
        let dir = self
            .model_dir
            .as_ref()
            .context("a Fast-WAM model needs --model-dir")?;
        FastWamPolicy::load(dir, &self.runtime())
            .with_context(|| format!("loading Fast-WAM model directory {}", dir.display()))
    }

    /// Loads the model of the project's own (tiny) architecture.
    pub fn load(&self) -> anyhow::Result<AdaWam> {
        let opts = self.runtime();
        match &self.model_dir {
            Some(dir) => AdaWam::load_dir(dir, &opts)
                .with_context(|| format!("loading model directory {}", dir.display())),
            None => AdaWam::load_embedded(&opts).context("loading the embedded default model"),
        }
    }
}

/// Log line format.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

/// `adawam serve`.
#[derive(clap::Args, Debug, Clone)]
pub struct ServeArgs {
    /// The model.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Address to listen on (use 0.0.0.0 to accept remote robots).
    #[arg(long, env = "ADAWAM_HOST", default_value = "127.0.0.1")]
    pub host: String,
    /// gRPC port (0 = any free port).
    #[arg(long, env = "ADAWAM_GRPC_PORT", default_value_t = 50051)]
    pub grpc_port: u16,
    /// HTTP port (0 = any free port).
    #[arg(long, env = "ADAWAM_HTTP_PORT", default_value_t = 8080)]
    pub http_port: u16,
    /// Most rows per batched stage call.
    #[arg(long, env = "ADAWAM_MAX_BATCH", default_value_t = 32)]
    pub max_batch: usize,
    /// Longest wait for more requests after the first of a batch, in microseconds.
    #[arg(long, env = "ADAWAM_MAX_WAIT_US", default_value_t = 500)]
    pub max_wait_us: u64,
    /// After finishing work, how long the executor polls the queue before it
    /// sleeps, in microseconds (0 = sleep at once). A closed-loop robot's
    /// next request arrives a round trip after its reply; a core that went to
    /// sleep meanwhile runs the next step markedly slower (docs/performance.md).
    #[arg(long, env = "ADAWAM_IDLE_SPIN_US", default_value_t = 2_000)]
    pub idle_spin_us: u64,
    /// Longest a <VR> row waits for its VideoDiT batch under load, in microseconds.
    #[arg(long, env = "ADAWAM_VIDEO_MAX_WAIT_US", default_value_t = 20_000)]
    pub video_max_wait_us: u64,
    /// How much time a long pass (a VideoDiT dream, or a <TR> decode between
    /// its tokens) may give to batches of requests that arrive during it, as
    /// a multiple of its own compute time (0 = none: no preemption). A dream
    /// or decode then takes at most about 1 + this times its compute.
    #[arg(long, env = "ADAWAM_VIDEO_YIELD_SHARE", default_value_t = 16.0)]
    pub video_yield_share: f64,
    /// Most `<VR>` rows waiting for a video pass (the visual backlog); a
    /// `<VR>` row past it is degraded or refused (--visual-overload).
    #[arg(long, env = "ADAWAM_VISUAL_BACKLOG", default_value_t = 64)]
    pub visual_backlog: usize,
    /// What a `<VR>` row gets when the visual backlog is full: `degrade`
    /// (an action-only chunk, its `visual` bit off) or `refuse` (429).
    #[arg(long, env = "ADAWAM_VISUAL_OVERLOAD", default_value_t = adawam_engine::scheduler::Overload::Degrade)]
    pub visual_overload: adawam_engine::scheduler::Overload,
    /// Longest a `<TR>` row waits for its text-stage batch under load, in
    /// microseconds (`<TR>` rows of several batches decode together).
    #[arg(long, env = "ADAWAM_TEXT_MAX_WAIT_US", default_value_t = 5_000)]
    pub text_max_wait_us: u64,
    /// Most `<TR>` rows waiting for the text stage; a `<TR>` row past it is
    /// degraded or refused (--text-overload).
    #[arg(long, env = "ADAWAM_TEXT_BACKLOG", default_value_t = 64)]
    pub text_backlog: usize,
    /// What a `<TR>` row gets when the text backlog is full: `degrade` (the
    /// chunk without a new subtask) or `refuse` (429).
    #[arg(long, env = "ADAWAM_TEXT_OVERLOAD", default_value_t = adawam_engine::scheduler::Overload::Degrade)]
    pub text_overload: adawam_engine::scheduler::Overload,
    /// The most steps one API key may have waiting, as a fraction of
    /// --queue-capacity (1 = no per-key bound); steps are also taken into
    /// batches one key at a time in turn. Keyless requests are one tenant
    /// and not bounded by it.
    #[arg(long, env = "ADAWAM_KEY_QUEUE_SHARE", default_value_t = 0.5)]
    pub key_queue_share: f64,
    /// Weights of the fair turns, `NAME=W,...` (API key names, W ≥ 1;
    /// unlisted keys weigh 1): at its turn a key puts up to W waiting
    /// steps into a batch.
    #[arg(long, env = "ADAWAM_KEY_WEIGHTS", default_value = "")]
    pub key_weights: String,
    /// Requests that may wait in the scheduler queue; past it: 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "ADAWAM_QUEUE_CAPACITY", default_value_t = 256)]
    pub queue_capacity: usize,
    /// Idle seconds after which a session expires.
    #[arg(long, env = "ADAWAM_SESSION_TTL_SECS", default_value_t = 600)]
    pub session_ttl_secs: u64,
    /// Most sessions held at once. With a model that describes its device
    /// memory (Fast-WAM, AdaWAM), the server holds at most what the device
    /// plan allows, if that is fewer (the start-up log gives both).
    #[arg(long, env = "ADAWAM_MAX_SESSIONS", default_value_t = 10_000)]
    pub max_sessions: usize,
    /// The device's memory in GB, for the session limit of the device
    /// memory plan (80: an H100 or A100 80 GB; 141 for an H200).
    #[arg(long, env = "ADAWAM_DEVICE_MEMORY_GB", default_value_t = 80.0)]
    pub device_memory_gb: f64,
    /// The share of --device-memory-gb the plan may fill, in (0, 1]; the
    /// rest is for the CUDA context, the allocator's fragmentation and
    /// libraries' workspaces.
    #[arg(long, env = "ADAWAM_DEVICE_MEMORY_UTILIZATION", default_value_t = 0.9)]
    pub device_memory_utilization: f64,
    /// openpi WebSocket port (0 = any free port).
    #[arg(long, env = "ADAWAM_OPENPI_PORT", default_value_t = 8000)]
    pub openpi_port: u16,
    /// How openpi observation keys map to the model: libero, aloha or droid.
    #[arg(long, env = "ADAWAM_OPENPI_PRESET", default_value = "libero")]
    pub openpi_preset: String,
    /// Custom openpi key map, overriding the preset:
    /// CAMERA=KEY.PATH[:chw],…,state=KEY[+KEY…].
    #[arg(long, env = "ADAWAM_OPENPI_KEY_MAP")]
    pub openpi_key_map: Option<String>,
    /// Reasoning mode of openpi sessions (default: the model's, adaptive
    /// where it has a router, action_only where not).
    #[arg(long, env = "ADAWAM_OPENPI_MODE")]
    pub openpi_mode: Option<adawam_models::ReasoningMode>,
    /// Task for openpi observations without a "prompt" (e.g. ALOHA).
    #[arg(long, env = "ADAWAM_OPENPI_DEFAULT_PROMPT")]
    pub openpi_default_prompt: Option<String>,
    /// An openpi observation whose state jumps by more than this (the
    /// largest change of one value, in the client's units) back towards
    /// its episode's first state starts a new episode, as when the arm is
    /// reset to its initial pose (0 = off).
    #[arg(long, env = "ADAWAM_OPENPI_STATE_JUMP", default_value_t = 0.1)]
    pub openpi_state_jump: f32,
    /// An openpi observation that comes more than this many seconds after
    /// the connection's last reply starts a new episode (0 = off).
    #[arg(long, env = "ADAWAM_OPENPI_IDLE_GAP_SECS", default_value_t = 10.0)]
    pub openpi_idle_gap_secs: f64,
    /// Turn the live session inspector (`/ui`) off: no page, no rings of
    /// recent steps, nothing sampled.
    #[arg(long, env = "ADAWAM_NO_INSPECTOR")]
    pub no_inspector: bool,
    /// Recent steps the inspector keeps per session.
    #[arg(long, env = "ADAWAM_INSPECTOR_STEPS", default_value_t = 128)]
    pub inspector_steps: usize,
    /// Inspector events buffered per session for a page that has not read
    /// them yet; a page further behind loses the oldest.
    #[arg(long, env = "ADAWAM_INSPECTOR_EVENTS", default_value_t = 64)]
    pub inspector_events: usize,
    /// The inspector decodes the dream frames of every this-many-th `<VR>`
    /// chunk of a session, with its camera frames (0: only for sessions
    /// that ask for dreams, which it always shows).
    #[arg(long, env = "ADAWAM_INSPECTOR_DREAM_EVERY", default_value_t = 10)]
    pub inspector_dream_every: u64,
    /// Sampled dreams per session whose frames the inspector keeps (with
    /// the camera frames after them); older steps keep their numbers only.
    #[arg(long, env = "ADAWAM_INSPECTOR_FRAMES", default_value_t = 4)]
    pub inspector_frames: usize,
    /// Largest HTTP body and gRPC message, in bytes.
    #[arg(long, env = "ADAWAM_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Most connections open at once on each listener (HTTP, gRPC, openpi);
    /// past it a new connection is closed at once.
    #[arg(long, env = "ADAWAM_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Longest a client may take to send a request's headers (HTTP/1, the
    /// HTTP and openpi listeners), in milliseconds; then the connection
    /// closes. It also bounds how long a keep-alive connection may sit idle.
    #[arg(long, env = "ADAWAM_HEADER_READ_TIMEOUT_MS", default_value_t = 30_000)]
    pub header_read_timeout_ms: u64,
    /// Longest a client may take to send an HTTP request's body, in
    /// milliseconds; then 408.
    #[arg(long, env = "ADAWAM_BODY_READ_TIMEOUT_MS", default_value_t = 30_000)]
    pub body_read_timeout_ms: u64,
    /// Longest image side accepted, in pixels; checked from the image header
    /// before decoding, and for raw pixel arrays.
    #[arg(long, env = "ADAWAM_MAX_IMAGE_DIM", default_value_t = adawam_wire::observation::DEFAULT_MAX_IMAGE_DIM)]
    pub max_image_dim: u32,
    /// Longest task instruction (openpi `prompt`) accepted, in characters.
    #[arg(long, env = "ADAWAM_MAX_PROMPT_CHARS", default_value_t = adawam_engine::core::DEFAULT_MAX_PROMPT_CHARS)]
    pub max_prompt_chars: usize,
    /// API keys, one `NAME:KEY` (or bare `KEY`) per line. With keys (here or
    /// in the ADAWAM_API_KEYS environment variable, comma-separated) every
    /// API call needs `Authorization: Bearer <key>` or `Api-Key <key>`.
    #[arg(long, env = "ADAWAM_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// Most sessions one API key may hold on this server (0 = no limit).
    #[arg(long, env = "ADAWAM_MAX_SESSIONS_PER_KEY", default_value_t = 1000)]
    pub max_sessions_per_key: usize,
    /// Requests per second allowed per API key, on average (0 = no limit).
    /// Over it: 429 / RESOURCE_EXHAUSTED with Retry-After.
    #[arg(long, env = "ADAWAM_KEY_RATE_LIMIT", default_value_t = 0.0)]
    pub key_rate_limit: f64,
    /// Requests one API key may send at once above its average rate
    /// (0 = twice the rate, at least 1).
    #[arg(long, env = "ADAWAM_KEY_RATE_BURST", default_value_t = 0)]
    pub key_rate_burst: u32,
    /// TLS certificate chain (PEM). With --tls-key, gRPC, HTTP and the openpi
    /// WebSocket are served over TLS (rustls) only.
    #[arg(long, env = "ADAWAM_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "ADAWAM_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Reject images whose resolution differs from the model's instead of resizing them.
    #[arg(long, env = "ADAWAM_NO_RESIZE")]
    pub no_resize: bool,
    /// Seconds that in-flight requests get to finish after SIGTERM/SIGINT.
    #[arg(long, env = "ADAWAM_SHUTDOWN_GRACE_SECS", default_value_t = 30)]
    pub shutdown_grace_secs: u64,
    /// Log format.
    #[arg(long, env = "ADAWAM_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Shared session store: redis://[:PASSWORD@]HOST:PORT[/DB] (no TLS to Redis yet).
    /// Each session is written there after every step, so another replica
    /// can continue it. Unset: sessions live only in this process.
    #[arg(long, env = "ADAWAM_REDIS_URL")]
    pub redis_url: Option<String>,
    /// Prefix of the session store's keys (several deployments can share one Redis).
    #[arg(long, env = "ADAWAM_REDIS_KEY_PREFIX", default_value = "adawam:")]
    pub redis_key_prefix: String,
    /// Limit on each session-store call (connect and reply), in milliseconds.
    #[arg(long, env = "ADAWAM_REDIS_TIMEOUT_MS", default_value_t = 1000)]
    pub redis_timeout_ms: u64,
}

impl ServeArgs {
    /// The TTL.
    pub fn session_ttl(&self) -> Duration {
        Duration::from_secs(self.session_ttl_secs)
    }

    /// The API keys of `--api-keys-file` and of `api_keys_env` (the value of
    /// `ADAWAM_API_KEYS`), together.
    pub fn api_keys(
        &self,
        api_keys_env: Option<&str>,
    ) -> anyhow::Result<adawam_engine::auth::ApiKeys> {
        use adawam_engine::auth::ApiKeys;
        let file = match &self.api_keys_file {
            Some(path) => ApiKeys::from_file(path).context("--api-keys-file")?,
            None => ApiKeys::none(),
        };
        let env = match api_keys_env {
            Some(v) => ApiKeys::from_env_value(v).context("ADAWAM_API_KEYS")?,
            None => ApiKeys::none(),
        };
        Ok(file.merge(env)?)
    }

    /// `--key-weights`, each name checked against the configured keys.
    pub fn key_weights(
        &self,
        keys: &adawam_engine::auth::ApiKeys,
    ) -> anyhow::Result<std::collections::HashMap<adawam_engine::auth::Tenant, usize>> {
        let mut weights = std::collections::HashMap::new();
        for entry in self
            .key_weights
            .split(',')
            .map(str::trim)
            .filter(|e| !e.is_empty())
        {
            let (name, w) = entry
                .split_once('=')
                .with_context(|| format!("--key-weights: `{entry}` is not NAME=WEIGHT"))?;
            let w: usize = w.trim().parse().ok().filter(|&w| w >= 1).with_context(|| {
                format!("--key-weights: `{entry}`: the weight must be a whole number of at least 1")
            })?;
            let name = name.trim();
            if !keys.has_name(name) {
                anyhow::bail!("--key-weights: `{name}` is not the name of a configured API key");
            }
            weights.insert(adawam_engine::auth::Tenant::named(name), w);
        }
        Ok(weights)
    }

    /// The per-key rate: requests a second and the burst.
    pub fn key_rate(&self) -> (f64, u32) {
        let burst = if self.key_rate_burst > 0 {
            self.key_rate_burst
        } else {
            (self.key_rate_limit * 2.0)
                .ceil()
                .clamp(1.0, f64::from(u32::MAX)) as u32
        };
        (self.key_rate_limit, burst)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn auto_threads_leave_room_for_io() {
        assert_eq!(super::auto_torch_threads(1), 1);
        assert_eq!(super::auto_torch_threads(2), 1);
        assert_eq!(super::auto_torch_threads(16), 8);
    }
}
