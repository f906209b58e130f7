//! The client over gRPC or HTTP, and the [`Session`] handle.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use adawam_proto::v1 as pb;
use adawam_proto::v1::policy_service_client::PolicyServiceClient;
use base64::Engine;
use serde_json::json;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

use crate::error::{from_http, ClientError};

/// One camera image.
#[derive(Debug, Clone, PartialEq)]
pub enum Image {
    /// PNG or JPEG file bytes.
    Encoded(Vec<u8>),
    /// uint8 pixels, row-major HWC.
    Raw {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// Channels (3).
        channels: usize,
        /// Pixels.
        data: Vec<u8>,
    },
}

/// One observation.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// `(camera, image)` pairs.
    pub images: Vec<(String, Image)>,
    /// Proprio state.
    pub state: Vec<f32>,
    /// Echoed back in the chunk.
    pub client_timestamp: Option<f64>,
    /// Real-time chunking: what the robot will still execute from its
    /// previous chunk while this one is computed ([`crate::realtime`]).
    pub prefix: Option<Prefix>,
}

/// Real-time chunking fields of an observation: the server guides the new
/// chunk so that its first `delay` actions follow `actions` and the rest
/// continue smoothly from them.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Prefix {
    /// The actions of the previous chunk the robot will still execute from
    /// the moment the observation was taken, in order (1 to `chunk_len`
    /// rows of `action_dim` values).
    pub actions: Vec<Vec<f32>>,
    /// Control steps until the new chunk arrives (`0 ≤ delay <
    /// chunk_len`, at most the rows of `actions`).
    pub delay: usize,
}

/// How closely a chunk followed its [`Prefix`], in the model's normalized action units (each dimension divided by its spread in the training data).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PrefixFollow {
    /// The largest `|a_i − prefix_i|` over the first `delay` actions.
    pub delay_max_error: f32,
    /// Root mean square of `a_i − prefix_i` over every prefix row.
    pub overlap_rms_error: f32,
}

/// What a server serves ([`Client::model_info`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelInfo {
    /// The model's name.
    pub name: String,
    /// The server's version.
    pub version: String,
    /// Camera names, in the order the model reads them.
    pub cameras: Vec<String>,
    /// Image rows the model sees.
    pub image_height: usize,
    /// Image columns the model sees.
    pub image_width: usize,
    /// Proprio values per observation.
    pub state_dim: usize,
    /// Values per action (A).
    pub action_dim: usize,
    /// Actions per chunk (H).
    pub chunk_len: usize,
    /// Actions of each chunk to execute before asking for the next: the
    /// stride the model was trained for, when the model states it.
    pub execute_len: Option<usize>,
    /// Parameters.
    pub parameters: u64,
}

/// The router's decision for a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Router {
    /// σ(`<TR>`).
    pub text_prob: f32,
    /// σ(`<VR>`).
    pub visual_prob: f32,
    /// The text reasoner ran.
    pub text: bool,
    /// The VideoDiT ran.
    pub visual: bool,
    /// `<VR>` fired but the server skipped the dream (its visual backlog
    /// was full): the chunk is action-only.
    pub visual_skipped: bool,
    /// `<TR>` fired but the server skipped the text stage (its text backlog
    /// was full): the subtask is unchanged.
    pub text_skipped: bool,
    /// `<TR>` ran and the reasoner's answer hit its token limit: the
    /// subtask is cut.
    pub subtask_truncated: bool,
    /// How unlike the model's training frames the observation was (about
    /// 1 or below in distribution), when the model reports it.
    pub input_novelty: Option<f32>,
}

/// One action chunk.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ActionChunk {
    /// Step index in the episode.
    pub step: u64,
    /// H.
    pub horizon: usize,
    /// A.
    pub action_dim: usize,
    /// H x A, row-major.
    pub actions: Vec<f32>,
    /// Router output.
    pub router: Router,
    /// Subtask in force.
    pub subtask: String,
    /// Server queue time, ms.
    pub queue_ms: f64,
    /// Compute time of the chunk on the server, summed over the modules
    /// that ran for it (each is the wall time of the batched call it joined).
    pub compute_ms: f64,
    /// Echo of the observation's timestamp.
    pub client_timestamp: Option<f64>,
    /// The server answered a retry of an already applied step with its
    /// stored reply (exactly-once steps): nothing was computed.
    pub replayed: bool,
    /// How closely the chunk followed the observation's [`Prefix`], when it
    /// sent one.
    pub prefix_follow: Option<PrefixFollow>,
}

impl ActionChunk {
    /// Action `i` of the chunk.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.actions[i * self.action_dim..(i + 1) * self.action_dim]
    }
}

/// Parameters of a new session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    /// Task instruction.
    pub task: String,
    /// `adaptive`, `always_visual`, `action_only`, `no_text_reasoning`,
    /// `no_visual_reasoning` or `forced:tr=B,vr=B`.
    pub mode: String,
    /// Episode seed.
    pub seed: u64,
}

impl SessionConfig {
    /// An adaptive session for `task` with seed 0.
    pub fn new(task: impl Into<String>) -> Self {
        SessionConfig {
            task: task.into(),
            mode: "adaptive".into(),
            seed: 0,
        }
    }
}

/// Retry policy. Connecting is retried (nothing was sent), and so is a
/// step whose index the session knows: [`Session::act`] names the step it
/// expects, so a resend after a lost reply gets the stored reply instead of
/// advancing the episode twice.
#[derive(Debug, Clone, Copy)]
pub struct Retry {
    /// Attempts in all.
    pub attempts: u32,
    /// Wait before the second attempt; doubles after each.
    pub backoff: Duration,
}

impl Default for Retry {
    fn default() -> Self {
        Retry {
            attempts: 5,
            backoff: Duration::from_millis(100),
        }
    }
}

async fn with_retry<T, F, Fut>(retry: Retry, mut f: F) -> Result<T, ClientError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, ClientError>>,
{
    let mut wait = retry.backoff;
    let mut last = ClientError::Connect("no attempt made".into());
    for attempt in 0..retry.attempts.max(1) {
        match f().await {
            Err(e) if e.is_retryable() && attempt + 1 < retry.attempts => {
                last = e;
                tokio::time::sleep(wait).await;
                wait *= 2;
            }
            other => return other,
        }
    }
    Err(last)
}

/// How to reach a server that requires an API key, TLS, or both.
#[derive(Clone, Default)]
pub struct ConnectOptions {
    /// Sent as `Authorization: Bearer <key>` on every call.
    pub api_key: Option<String>,
    /// PEM of a certificate authority to trust for `https://` URLs, besides
    /// the Mozilla roots (webpki-roots): for a private or self-signed
    /// server certificate.
    pub ca_pem: Option<Vec<u8>>,
}

impl std::fmt::Debug for ConnectOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the key.
        f.debug_struct("ConnectOptions")
            .field("api_key", &self.api_key.as_ref().map(|_| "<redacted>"))
            .field("ca_pem", &self.ca_pem.as_ref().map(Vec::len))
            .finish()
    }
}

impl ConnectOptions {
    /// With an API key.
    pub fn api_key(mut self, key: impl Into<String>) -> Self {
        self.api_key = Some(key.into());
        self
    }

    /// Trusting the CA certificate `pem` for TLS.
    pub fn ca_pem(mut self, pem: impl Into<Vec<u8>>) -> Self {
        self.ca_pem = Some(pem.into());
        self
    }

    fn authorization(&self) -> Result<Option<String>, ClientError> {
        match &self.api_key {
            None => Ok(None),
            Some(k) if k.is_empty() || k.chars().any(|c| c.is_whitespace() || c.is_control()) => {
                Err(ClientError::InvalidArgument(
                    "api_key: must be non-empty, without whitespace".into(),
                ))
            }
            Some(k) => Ok(Some(format!("Bearer {k}"))),
        }
    }
}

/// Adds the `authorization` metadata to every gRPC call.
#[derive(Clone)]
struct Auth(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Auth(<redacted>)")
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

type GrpcStub = PolicyServiceClient<InterceptedService<Channel, Auth>>;

#[derive(Debug, Clone)]
enum Transport {
    Grpc(GrpcStub),
    Http { http: reqwest::Client, base: String },
}

/// A client of one AdaWAM Serve endpoint, over gRPC or HTTP. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Client {
    transport: Transport,
    retry: Retry,
}

fn mode_to_pb(mode: &str) -> Result<(pb::Mode, Option<pb::ForcedBits>), ClientError> {
    Ok(match mode {
        "" | "adaptive" => (pb::Mode::Adaptive, None),
        "always_visual" => (pb::Mode::AlwaysVisual, None),
        "action_only" => (pb::Mode::ActionOnly, None),
        "no_text_reasoning" => (pb::Mode::NoTextReasoning, None),
        "no_visual_reasoning" => (pb::Mode::NoVisualReasoning, None),
        forced => {
            let bad = || {
                ClientError::InvalidArgument(format!(
                    "mode `{mode}`: expected adaptive, always_visual, action_only, \
                     no_text_reasoning, no_visual_reasoning or forced:tr=0|1,vr=0|1"
                ))
            };
            let bits = forced.strip_prefix("forced:").ok_or_else(bad)?;
            let (mut text, mut visual) = (None, None);
            for part in bits.split(',') {
                let (k, v) = part.split_once('=').ok_or_else(bad)?;
                let v = match v {
                    "0" | "false" => false,
                    "1" | "true" => true,
                    _ => return Err(bad()),
                };
                match k {
                    "tr" => text = Some(v),
                    "vr" => visual = Some(v),
                    _ => return Err(bad()),
                }
            }
            let (Some(text), Some(visual)) = (text, visual) else {
                return Err(bad());
            };
            (pb::Mode::Forced, Some(pb::ForcedBits { text, visual }))
        }
    })
}

fn chunk_from_pb(c: pb::ActionChunk) -> ActionChunk {
    let r = c.router.unwrap_or_default();
    ActionChunk {
        step: c.step,
        horizon: c.horizon as usize,
        action_dim: c.action_dim as usize,
        actions: c.actions,
        router: Router {
            text_prob: r.text_prob,
            visual_prob: r.visual_prob,
            text: r.text,
            visual: r.visual,
            visual_skipped: r.visual_skipped,
            text_skipped: r.text_skipped,
            subtask_truncated: r.subtask_truncated,
            input_novelty: r.input_novelty,
        },
        subtask: c.subtask,
        queue_ms: c.queue_ms,
        compute_ms: c.compute.map_or(0.0, |t| {
            t.encoder_ms + t.router_ms + t.text_reasoner_ms + t.video_dit_ms + t.action_dit_ms
        }),
        client_timestamp: c.client_timestamp,
        replayed: c.replayed,
        prefix_follow: c.prefix_follow.map(|f| PrefixFollow {
            delay_max_error: f.delay_max_error,
            overlap_rms_error: f.overlap_rms_error,
        }),
    }
}

fn chunk_from_json(v: &serde_json::Value) -> Result<ActionChunk, ClientError> {
    let bad = || ClientError::Protocol(format!("not an action chunk: {v}"));
    let num = |p: &str| v.pointer(p).and_then(|x| x.as_f64());
    let actions: Vec<f32> = v["actions"]
        .as_array()
        .ok_or_else(bad)?
        .iter()
        .flat_map(|row| row.as_array().into_iter().flatten())
        .map(|x| x.as_f64().map(|f| f as f32).ok_or_else(bad))
        .collect::<Result<_, _>>()?;
    Ok(ActionChunk {
        step: v["step"].as_u64().ok_or_else(bad)?,
        horizon: v["horizon"].as_u64().ok_or_else(bad)? as usize,
        action_dim: v["action_dim"].as_u64().ok_or_else(bad)? as usize,
        actions,
        router: Router {
            text_prob: num("/router/text_prob").unwrap_or(0.0) as f32,
            visual_prob: num("/router/visual_prob").unwrap_or(0.0) as f32,
            text: v["router"]["text"].as_bool().unwrap_or(false),
            visual: v["router"]["visual"].as_bool().unwrap_or(false),
            visual_skipped: v["router"]["visual_skipped"].as_bool().unwrap_or(false),
            text_skipped: v["router"]["text_skipped"].as_bool().unwrap_or(false),
            subtask_truncated: v["router"]["subtask_truncated"].as_bool().unwrap_or(false),
            input_novelty: num("/router/input_novelty").map(|n| n as f32),
        },
        subtask: v["subtask"].as_str().unwrap_or_default().to_string(),
        queue_ms: num("/queue_ms").unwrap_or(0.0),
        compute_ms: v["compute_ms"]
            .as_object()
            .map_or(0.0, |m| m.values().filter_map(|x| x.as_f64()).sum()),
        client_timestamp: num("/client_timestamp"),
        replayed: v["replayed"].as_bool().unwrap_or(false),
        prefix_follow: v.get("prefix_follow").and_then(|f| {
            Some(PrefixFollow {
                delay_max_error: f["delay_max_error"].as_f64()? as f32,
                overlap_rms_error: f["overlap_rms_error"].as_f64()? as f32,
            })
        }),
    })
}

impl Client {
    /// Connects to the gRPC endpoint `url` (e.g. `http://127.0.0.1:50051`),
    /// retrying the connection.
    pub async fn grpc(url: impl Into<String>) -> Result<Client, ClientError> {
        Self::grpc_with(url, ConnectOptions::default()).await
    }

    /// Connects to the gRPC endpoint `url` with an API key and/or TLS
    /// (`https://…` with [`ConnectOptions::ca_pem`]).
    pub async fn grpc_with(
        url: impl Into<String>,
        opts: ConnectOptions,
    ) -> Result<Client, ClientError> {
        let url = url.into();
        let retry = Retry::default();
        let auth = match opts.authorization()? {
            Some(v) => Some(v.parse().map_err(|_| {
                ClientError::InvalidArgument("api_key: not valid in a header".into())
            })?),
            None => None,
        };
        let mut endpoint = Channel::from_shared(url.clone())
            .map_err(|e| ClientError::InvalidArgument(format!("url `{url}`: {e}")))?;
        if url.starts_with("https://") {
            let mut tls = ClientTlsConfig::new().with_webpki_roots();
            if let Some(ca) = &opts.ca_pem {
                tls = tls.ca_certificate(Certificate::from_pem(ca));
            }
            endpoint = endpoint
                .tls_config(tls)
                .map_err(|e| ClientError::InvalidArgument(format!("TLS settings: {e}")))?;
        }
        let channel = with_retry(retry, || {
            let endpoint = endpoint.clone();
            async move {
                endpoint.connect().await.map_err(|e| {
                    // Show the cause (e.g. a certificate the CA does not sign).
                    let mut msg = e.to_string();
                    let mut src = std::error::Error::source(&e);
                    while let Some(s) = src {
                        msg = format!("{msg}: {s}");
                        src = s.source();
                    }
                    ClientError::Connect(msg)
                })
            }
        })
        .await?;
        Ok(Client {
            transport: Transport::Grpc(PolicyServiceClient::with_interceptor(channel, Auth(auth))),
            retry,
        })
    }

    /// A client of the HTTP endpoint `base` (e.g. `http://127.0.0.1:8080`).
    pub fn http(base: impl Into<String>) -> Client {
        Client {
            transport: Transport::Http {
                http: reqwest::Client::new(),
                base: base.into().trim_end_matches('/').to_string(),
            },
            retry: Retry::default(),
        }
    }

    /// A client of the HTTP endpoint `base` with an API key and/or TLS
    /// (`https://…` with [`ConnectOptions::ca_pem`]).
    pub fn http_with(base: impl Into<String>, opts: ConnectOptions) -> Result<Client, ClientError> {
        let mut b = reqwest::Client::builder();
        if let Some(v) = opts.authorization()? {
            let mut v = reqwest::header::HeaderValue::from_str(&v).map_err(|_| {
                ClientError::InvalidArgument("api_key: not valid in a header".into())
            })?;
            v.set_sensitive(true);
            let mut h = reqwest::header::HeaderMap::new();
            h.insert(reqwest::header::AUTHORIZATION, v);
            b = b.default_headers(h);
        }
        if let Some(ca) = &opts.ca_pem {
            let cert = reqwest::Certificate::from_pem(ca)
                .map_err(|e| ClientError::InvalidArgument(format!("ca_pem: {e}")))?;
            b = b.add_root_certificate(cert);
        }
        let http = b
            .build()
            .map_err(|e| ClientError::InvalidArgument(format!("HTTP client settings: {e}")))?;
        Ok(Client {
            transport: Transport::Http {
                http,
                base: base.into().trim_end_matches('/').to_string(),
            },
            retry: Retry::default(),
        })
    }

    /// Changes the connection retry policy.
    pub fn with_retry(mut self, retry: Retry) -> Self {
        self.retry = retry;
        self
    }

    async fn post(
        &self,
        path: &str,
        session: Option<&str>,
        body: serde_json::Value,
    ) -> Result<serde_json::Value, ClientError> {
        self.call(reqwest::Method::POST, path, session, Some(body))
            .await
    }

    /// One HTTP request with a JSON body (if any); the JSON reply, or the
    /// server's error.
    async fn call(
        &self,
        method: reqwest::Method,
        path: &str,
        session: Option<&str>,
        body: Option<serde_json::Value>,
    ) -> Result<serde_json::Value, ClientError> {
        let Transport::Http { http, base } = &self.transport else {
            return Err(ClientError::Protocol("not an HTTP client".into()));
        };
        let url = format!("{base}{path}");
        let resp = with_retry(self.retry, || async {
            let mut req = http.request(method.clone(), &url);
            if let Some(b) = &body {
                req = req.json(b);
            }
            if let Some(id) = session {
                req = req.header(SESSION_HEADER, id);
            }
            req.send().await.map_err(|e| {
                if e.is_connect() {
                    ClientError::Connect(e.to_string())
                } else {
                    ClientError::Unavailable(e.to_string())
                }
            })
        })
        .await?;
        let status = resp.status().as_u16();
        let retry_after = resp
            .headers()
            .get("retry-after")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok());
        let text = resp
            .text()
            .await
            .map_err(|e| ClientError::Protocol(e.to_string()))?;
        if !(200..300).contains(&status) {
            return Err(from_http(status, retry_after, &text));
        }
        if text.is_empty() {
            return Ok(serde_json::Value::Null);
        }
        serde_json::from_str(&text).map_err(|e| ClientError::Protocol(format!("{e}: {text}")))
    }

    /// A handle on an existing session, by id: for a robot that reconnects,
    /// possibly through another replica (the session must still exist on
    /// the server, or in its shared store).
    ///
    /// Its first step names no step index (the handle does not know it);
    /// every later one does.
    pub fn session(&self, id: impl Into<String>) -> Session {
        Session {
            client: self.clone(),
            id: id.into(),
            next_step: Arc::new(Mutex::new(None)),
        }
    }

    /// A handle on an existing session whose next step the robot knows
    /// (e.g. kept across its own restart): every step names its index, so
    /// resending the step whose reply was lost, on any replica, gets the
    /// stored reply instead of advancing the episode twice.
    pub fn resume(&self, id: impl Into<String>, next_step: u64) -> Session {
        Session {
            client: self.clone(),
            id: id.into(),
            next_step: Arc::new(Mutex::new(Some(next_step))),
        }
    }

    /// What the server serves: the model's name, observation and action
    /// specs, and the execution stride it was trained for.
    pub async fn model_info(&self) -> Result<ModelInfo, ClientError> {
        match &self.transport {
            Transport::Grpc(c) => {
                let m = c
                    .clone()
                    .get_model_info(pb::GetModelInfoRequest {})
                    .await?
                    .into_inner();
                let (o, a) = (
                    m.observation.unwrap_or_default(),
                    m.action.unwrap_or_default(),
                );
                Ok(ModelInfo {
                    name: m.name,
                    version: m.version,
                    cameras: o.cameras,
                    image_height: o.image_height as usize,
                    image_width: o.image_width as usize,
                    state_dim: o.state_dim as usize,
                    action_dim: a.action_dim as usize,
                    chunk_len: a.chunk_len as usize,
                    execute_len: a.execute_len.map(|n| n as usize),
                    parameters: m.parameters,
                })
            }
            Transport::Http { .. } => {
                let v = self
                    .call(reqwest::Method::GET, "/v1/model", None, None)
                    .await?;
                let field = |k: &str| {
                    v[k].as_u64().ok_or_else(|| {
                        ClientError::Protocol(format!("no {k} in the model info {v}"))
                    })
                };
                let text = |k: &str| v[k].as_str().unwrap_or_default().to_string();
                Ok(ModelInfo {
                    name: text("name"),
                    version: text("version"),
                    cameras: v["cameras"]
                        .as_array()
                        .map(|c| {
                            c.iter()
                                .filter_map(|x| x.as_str().map(String::from))
                                .collect()
                        })
                        .unwrap_or_default(),
                    image_height: field("image_height")? as usize,
                    image_width: field("image_width")? as usize,
                    state_dim: field("state_dim")? as usize,
                    action_dim: field("action_dim")? as usize,
                    chunk_len: field("chunk_len")? as usize,
                    execute_len: v["execute_len"].as_u64().map(|n| n as usize),
                    parameters: v["parameters"].as_u64().unwrap_or_default(),
                })
            }
        }
    }

    /// Starts a session.
    pub async fn create_session(&self, cfg: SessionConfig) -> Result<Session, ClientError> {
        let id = match &self.transport {
            Transport::Grpc(c) => {
                let (mode, forced) = mode_to_pb(&cfg.mode)?;
                c.clone()
                    .create_session(pb::CreateSessionRequest {
                        task: cfg.task,
                        mode: mode as i32,
                        forced,
                        seed: cfg.seed,
                        options: None,
                    })
                    .await?
                    .into_inner()
                    .session_id
            }
            Transport::Http { .. } => {
                let v = self
                    .post(
                        "/v1/sessions",
                        None,
                        json!({"task": cfg.task, "mode": cfg.mode, "seed": cfg.seed}),
                    )
                    .await?;
                v["session_id"]
                    .as_str()
                    .ok_or_else(|| ClientError::Protocol(format!("no session_id in {v}")))?
                    .to_string()
            }
        };
        Ok(Session {
            client: self.clone(),
            id,
            next_step: Arc::new(Mutex::new(Some(0))),
        })
    }
}

/// The header (HTTP) and metadata key (gRPC) that carries the session id on
/// every session-scoped request, so that a front proxy can route all of a
/// session's requests to one replica (`deploy/envoy/envoy.yaml` hashes on it).
pub const SESSION_HEADER: &str = "x-session-id";

/// A gRPC request with the session id in its metadata (see [`SESSION_HEADER`]).
fn with_session<T>(msg: T, id: &str) -> tonic::Request<T> {
    let mut req = tonic::Request::new(msg);
    if let Ok(v) = id.parse() {
        req.metadata_mut().insert(SESSION_HEADER, v);
    }
    req
}

/// A handle on one server-side session. Clones share its step counter.
#[derive(Debug, Clone)]
pub struct Session {
    client: Client,
    id: String,
    /// The episode step the next request is for, when known.
    next_step: Arc<Mutex<Option<u64>>>,
}

impl Session {
    /// The session id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The episode step the next [`act`](Self::act) will name (`None`
    /// for a handle from [`Client::session`] before its first step).
    pub fn next_step(&self) -> Option<u64> {
        *self.next_step.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn set_next_step(&self, step: Option<u64>) {
        *self.next_step.lock().unwrap_or_else(|p| p.into_inner()) = step;
    }

    /// One step: an observation in, an action chunk out.
    ///
    /// Exactly once: the request names the step it is for. When the reply
    /// is lost (the connection broke, the server was unavailable, the
    /// session was still busy with the lost attempt, or another replica
    /// raced), the same request is resent under the client's [`Retry`]
    /// policy, and a step the server had already applied comes back as its
    /// stored reply ([`ActionChunk::replayed`]) instead of advancing the
    /// episode twice.
    pub async fn act(&self, obs: &Observation) -> Result<ActionChunk, ClientError> {
        let step = self.next_step();
        let retry = self.client.retry;
        let attempts = if step.is_some() {
            retry.attempts.max(1)
        } else {
            1
        };
        let mut wait = retry.backoff;
        let mut attempt = 0;
        loop {
            attempt += 1;
            match self.act_once(obs, step).await {
                Ok(chunk) => {
                    self.set_next_step(Some(chunk.step + 1));
                    return Ok(chunk);
                }
                Err(e) if e.is_retryable_step() && attempt < attempts => {
                    tokio::time::sleep(wait).await;
                    wait *= 2;
                }
                Err(e) => return Err(e),
            }
        }
    }

    async fn act_once(
        &self,
        obs: &Observation,
        step: Option<u64>,
    ) -> Result<ActionChunk, ClientError> {
        match &self.client.transport {
            Transport::Grpc(c) => {
                let images = obs
                    .images
                    .iter()
                    .map(|(cam, img)| pb::Image {
                        camera: cam.clone(),
                        data: Some(match img {
                            Image::Encoded(b) => pb::image::Data::Encoded(b.clone()),
                            Image::Raw {
                                height,
                                width,
                                channels,
                                data,
                            } => pb::image::Data::Raw(pb::RawImage {
                                height: *height as u32,
                                width: *width as u32,
                                channels: *channels as u32,
                                data: data.clone(),
                            }),
                        }),
                    })
                    .collect();
                let req = pb::ActRequest {
                    session_id: self.id.clone(),
                    observation: Some(pb::Observation {
                        images,
                        state: obs.state.clone(),
                        client_timestamp: obs.client_timestamp,
                        prefix_actions: obs
                            .prefix
                            .iter()
                            .flat_map(|p| p.actions.iter().flatten().copied())
                            .collect(),
                        inference_delay: obs.prefix.as_ref().map(|p| p.delay as i32),
                    }),
                    step,
                };
                Ok(chunk_from_pb(
                    c.clone()
                        .act(with_session(req, &self.id))
                        .await?
                        .into_inner(),
                ))
            }
            Transport::Http { .. } => {
                let b64 = |d: &[u8]| base64::engine::general_purpose::STANDARD.encode(d);
                let mut images = serde_json::Map::new();
                for (cam, img) in &obs.images {
                    let v = match img {
                        Image::Encoded(b) => json!(b64(b)),
                        Image::Raw {
                            height,
                            width,
                            channels,
                            data,
                        } => json!({"shape": [height, width, channels], "data": b64(data)}),
                    };
                    images.insert(cam.clone(), v);
                }
                let mut body = json!({"images": images, "state": obs.state, "client_timestamp": obs.client_timestamp, "step": step});
                if let Some(p) = &obs.prefix {
                    body["prefix_actions"] = json!(p.actions);
                    body["inference_delay"] = json!(p.delay);
                }
                chunk_from_json(
                    &self
                        .client
                        .post(
                            &format!("/v1/sessions/{}/act", self.id),
                            Some(&self.id),
                            body,
                        )
                        .await?,
                )
            }
        }
    }

    /// Starts a new episode in the same session (its next step is 0).
    pub async fn reset(&self) -> Result<(), ClientError> {
        match &self.client.transport {
            Transport::Grpc(c) => {
                c.clone()
                    .reset_session(with_session(
                        pb::ResetSessionRequest {
                            session_id: self.id.clone(),
                        },
                        &self.id,
                    ))
                    .await?;
            }
            Transport::Http { .. } => {
                self.client
                    .post(
                        &format!("/v1/sessions/{}/reset", self.id),
                        Some(&self.id),
                        json!({}),
                    )
                    .await?;
            }
        }
        self.set_next_step(Some(0));
        Ok(())
    }

    /// Closes the session.
    pub async fn close(self) -> Result<(), ClientError> {
        match &self.client.transport {
            Transport::Grpc(c) => {
                c.clone()
                    .close_session(with_session(
                        pb::CloseSessionRequest {
                            session_id: self.id.clone(),
                        },
                        &self.id,
                    ))
                    .await?;
            }
            Transport::Http { http, base } => {
                let r = http
                    .delete(format!("{base}/v1/sessions/{}", self.id))
                    .header(SESSION_HEADER, &self.id)
                    .send()
                    .await
                    .map_err(|e| ClientError::Unavailable(e.to_string()))?;
                let status = r.status().as_u16();
                if status != 204 {
                    let text = r.text().await.unwrap_or_default();
                    return Err(from_http(status, None, &text));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_translate_to_protobuf() {
        assert_eq!(mode_to_pb("adaptive").unwrap().0, pb::Mode::Adaptive);
        let (m, bits) = mode_to_pb("forced:tr=1,vr=0").unwrap();
        assert_eq!(m, pb::Mode::Forced);
        assert_eq!(
            bits,
            Some(pb::ForcedBits {
                text: true,
                visual: false
            })
        );
        assert!(mode_to_pb("sometimes").is_err());
    }

    #[tokio::test]
    async fn connecting_to_nothing_retries_then_fails() {
        let retry = Retry {
            attempts: 3,
            backoff: Duration::from_millis(1),
        };
        let mut calls = 0;
        let r: Result<(), _> = with_retry(retry, || {
            calls += 1;
            async { Err(ClientError::Connect("refused".into())) }
        })
        .await;
        assert_eq!(calls, 3);
        assert!(matches!(r, Err(ClientError::Connect(_))));
        let mut calls = 0;
        let r: Result<(), _> = with_retry(retry, || {
            calls += 1;
            async { Err(ClientError::Busy("in flight".into())) }
        })
        .await;
        assert_eq!(
            calls, 1,
            "a request that reached the server is never retried"
        );
        assert!(r.is_err());
    }
}
