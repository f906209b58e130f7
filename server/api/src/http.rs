//! HTTP front end (axum), for Python simulation evaluators.
//!
//! | method and path | what it does |
//! |---|---|
//! | `POST /v1/sessions` | create a session; 201 with the session |
//! | `POST /v1/sessions/{id}/act` | one step; the action chunk |
//! | `GET /v1/sessions/{id}` | the session's state |
//! | `POST /v1/sessions/{id}/reset` | a new episode |
//! | `DELETE /v1/sessions/{id}` | close; 204 |
//! | `GET /v1/model` | model info |
//! | `GET /healthz`, `GET /readyz`, `GET /metrics`, `GET /openapi.json` | operations |
//!
//! Bodies are JSON (`application/json`) or msgpack with numpy arrays
//! (`application/msgpack`), chosen by `Content-Type` and answered in the same
//! form. Errors are `{"error": {"code", "message"}}` with the status of
//! [`crate::status::http_status`]; 429 and 503 carry `Retry-After`. A request may
//! carry a deadline in `X-Timeout-Ms`.
//!
//! With API keys configured, every `/v1` route needs `Authorization: Bearer
//! <key>` (or `Api-Key <key>`); without it the answer is 401 with
//! `WWW-Authenticate`. The operations routes stay open for probes and
//! Prometheus.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, Extension, Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use base64::engine::general_purpose::STANDARD as B64;
use base64::Engine;
use metrics_exporter_prometheus::PrometheusHandle;
use rmpv::{Value, ValueRef};
use serde::{Deserialize, Serialize};
use tracing::Instrument;
use utoipa::{OpenApi, ToSchema};

use crate::metrics;
use adawam_engine::auth::Tenant;
use adawam_engine::core::{millis as ms, CreateSession, PolicyCore};
use adawam_engine::error::EngineError;
use adawam_engine::response::{ChunkView, SessionView};
use adawam_wire::json::{act_from_json, ActBody, JsonImage, RawData};
use adawam_wire::msgpack::act_from_msgpack;
use adawam_wire::msgpack_numpy as mpn;

/// Deadline header, in milliseconds from receipt.
pub const TIMEOUT_HEADER: &str = "x-timeout-ms";

/// Shared state of the HTTP handlers.
#[derive(Clone)]
pub struct HttpState {
    /// The service.
    pub core: Arc<PolicyCore>,
    /// Renders `/metrics`.
    pub prometheus: PrometheusHandle,
    /// The body limit (`--max-body-bytes`), named in 413 answers.
    pub max_body_bytes: usize,
}

/// Body format of a request and its answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `application/json`.
    Json,
    /// `application/msgpack`.
    Msgpack,
}

impl Format {
    fn from_headers(h: &HeaderMap) -> Result<Format, EngineError> {
        let ct = h
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_ascii_lowercase();
        let mime = ct.split(';').next().unwrap_or("").trim();
        match mime {
            "application/json" => Ok(Format::Json),
            "application/msgpack" | "application/x-msgpack" | "application/vnd.msgpack" => {
                Ok(Format::Msgpack)
            }
            "" => Err(EngineError::UnsupportedMediaType("(none)".into())),
            other => Err(EngineError::UnsupportedMediaType(other.to_string())),
        }
    }

    /// For bodiless requests: msgpack if the client accepts it, else JSON.
    fn from_accept(h: &HeaderMap) -> Format {
        let accept = h
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("");
        if accept.contains("msgpack") {
            Format::Msgpack
        } else {
            Format::Json
        }
    }

    fn content_type(self) -> &'static str {
        match self {
            Format::Json => "application/json",
            Format::Msgpack => "application/msgpack",
        }
    }
}

/// `POST /v1/sessions` body.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateSessionBody {
    /// Task instruction.
    pub task: String,
    /// `adaptive` (default), `always_visual`, `action_only`, `no_text_reasoning`,
    /// `no_visual_reasoning` or `forced:tr=0|1,vr=0|1`.
    #[serde(default)]
    pub mode: Option<String>,
    /// Episode seed (default 0).
    #[serde(default)]
    pub seed: u64,
    /// Return dreamed foresight frames as PNG when `<VR>` fires.
    #[serde(default)]
    pub return_dreams: bool,
}

/// A session.
#[derive(Debug, Serialize, ToSchema)]
pub struct SessionBody {
    session_id: String,
    task: String,
    subtask: String,
    step: u64,
    seed: u64,
    mode: String,
    return_dreams: bool,
    history_frames: usize,
    idle_seconds: f64,
}

impl From<SessionView> for SessionBody {
    fn from(v: SessionView) -> Self {
        SessionBody {
            session_id: v.session_id,
            task: v.task,
            subtask: v.subtask,
            step: v.step,
            seed: v.seed,
            mode: v.mode.to_string(),
            return_dreams: v.return_dreams,
            history_frames: v.history_frames,
            idle_seconds: v.idle_seconds,
        }
    }
}

/// The router's decision for a chunk.
#[derive(Debug, Serialize, ToSchema)]
pub struct RouterBody {
    text_prob: f32,
    visual_prob: f32,
    text: bool,
    visual: bool,
    /// `<VR>` fired but the dream was skipped: the visual backlog was full
    /// (`--visual-overload degrade`) and the chunk is action-only.
    visual_skipped: bool,
    /// `<TR>` fired but the text stage was skipped: the text backlog was
    /// full (`--text-overload degrade`) and the subtask is unchanged.
    text_skipped: bool,
    /// `<TR>` ran and the reasoner's answer hit its token limit without an
    /// end-of-sequence token: the subtask is the cut answer.
    subtask_truncated: bool,
    /// How unlike the model's training frames this observation is (about
    /// 1 or below in distribution; docs/api.md), when the model carries
    /// the reference.
    #[serde(skip_serializing_if = "Option::is_none")]
    input_novelty: Option<f32>,
}

/// Per-module compute, milliseconds.
#[derive(Debug, Serialize, ToSchema)]
pub struct ComputeBody {
    encoder: f64,
    router: f64,
    text_reasoner: f64,
    video_dit: f64,
    action_dit: f64,
}

/// A dream frame.
#[derive(Debug, Serialize, ToSchema)]
pub struct DreamBody {
    future: usize,
    camera: String,
    /// PNG, base64.
    png: String,
}

/// An action chunk (JSON form; the msgpack form carries `actions` as a
/// float32 ndarray and `png` as bytes).
#[derive(Debug, Serialize, ToSchema)]
pub struct ChunkBody {
    session_id: String,
    step: u64,
    horizon: usize,
    action_dim: usize,
    /// `horizon` rows of `action_dim` values.
    actions: Vec<Vec<f32>>,
    router: RouterBody,
    subtask: String,
    queue_ms: f64,
    compute_ms: ComputeBody,
    dreams: Vec<DreamBody>,
    client_timestamp: Option<f64>,
    /// The stored reply of a step already applied, answered again to a
    /// retry that named its `step`; nothing was computed.
    replayed: bool,
    /// How closely the chunk followed the request's `prefix_actions`
    /// (real-time chunking); absent when it sent none.
    #[serde(skip_serializing_if = "Option::is_none")]
    prefix_follow: Option<PrefixFollowBody>,
}

/// Real-time chunking: how closely a chunk followed its prefix, in the model's normalized action units (each dimension divided by its spread in the training data).
#[derive(Debug, Serialize, ToSchema)]
pub struct PrefixFollowBody {
    /// The largest `|a_i − prefix_i|` over the first `inference_delay` actions.
    delay_max_error: f32,
    /// Root mean square of `a_i − prefix_i` over every prefix row.
    overlap_rms_error: f32,
}

impl From<ChunkView> for ChunkBody {
    fn from(c: ChunkView) -> Self {
        ChunkBody {
            actions: c
                .actions
                .chunks(c.action_dim.max(1))
                .map(|r| r.to_vec())
                .collect(),
            session_id: c.session_id,
            step: c.step,
            horizon: c.horizon,
            action_dim: c.action_dim,
            router: RouterBody {
                text_prob: c.router.text_prob,
                visual_prob: c.router.visual_prob,
                text: c.router.text,
                visual: c.router.visual,
                visual_skipped: c.visual_skipped,
                text_skipped: c.text_skipped,
                subtask_truncated: c.subtask_truncated,
                input_novelty: c.router.input_novelty,
            },
            subtask: c.subtask,
            queue_ms: ms(c.queue),
            compute_ms: ComputeBody {
                encoder: ms(c.compute.encoder),
                router: ms(c.compute.router),
                text_reasoner: ms(c.compute.text_reasoner),
                video_dit: ms(c.compute.video_dit),
                action_dit: ms(c.compute.action_dit),
            },
            dreams: c
                .dreams
                .into_iter()
                .map(|d| DreamBody {
                    future: d.future,
                    camera: d.camera,
                    png: B64.encode(d.png),
                })
                .collect(),
            client_timestamp: c.client_timestamp,
            replayed: c.replayed,
            prefix_follow: c.prefix_follow.map(|f| PrefixFollowBody {
                delay_max_error: f.delay_max_error,
                overlap_rms_error: f.overlap_rms_error,
            }),
        }
    }
}

/// Model info.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelBody {
    name: String,
    /// The model family (`tiny`, `fastwam`).
    family: String,
    version: String,
    origin: String,
    cameras: Vec<String>,
    image_height: usize,
    image_width: usize,
    /// Per-camera `[height, width]` where the cameras differ (in `cameras` order).
    #[serde(skip_serializing_if = "Option::is_none")]
    camera_sizes: Option<Vec<[usize; 2]>>,
    state_dim: usize,
    action_dim: usize,
    chunk_len: usize,
    /// Actions of each chunk a client should execute before it asks for
    /// the next (the stride the model was trained for), when the model
    /// states it.
    #[serde(skip_serializing_if = "Option::is_none")]
    execute_len: Option<usize>,
    parameters: u64,
    device: String,
    dtype: String,
    /// The full config.json.
    #[schema(value_type = Object)]
    config: serde_json::Value,
    /// The most sessions this server holds.
    session_limit: usize,
    /// What sets `session_limit`: `--max-sessions`, or the device memory
    /// plan when it holds fewer.
    session_limit_bound: String,
    /// What the model holds on its device (families that describe it).
    #[serde(skip_serializing_if = "Option::is_none")]
    memory_plan: Option<MemoryPlanBody>,
}

/// The device memory plan, in bytes (docs/performance.md): weights,
/// buffers held whatever the load, each kind of batch row at its peak, and
/// what one session keeps on the device.
#[derive(Debug, Serialize, ToSchema)]
pub struct MemoryPlanBody {
    weights_bytes: u64,
    reserved_bytes: u64,
    fast_row_bytes: u64,
    visual_row_bytes: u64,
    text_row_bytes: u64,
    /// The most rows the text stage holds at once, when the model bounds it.
    #[serde(skip_serializing_if = "Option::is_none")]
    text_rows: Option<usize>,
    per_session_bytes: u64,
}

impl From<&adawam_models::memory_plan::MemoryPlan> for MemoryPlanBody {
    fn from(p: &adawam_models::memory_plan::MemoryPlan) -> Self {
        MemoryPlanBody {
            weights_bytes: p.weights,
            reserved_bytes: p.reserved,
            fast_row_bytes: p.fast_row,
            visual_row_bytes: p.visual_row,
            text_row_bytes: p.text_row,
            text_rows: p.text_rows,
            per_session_bytes: p.per_session,
        }
    }
}

/// An error.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    error: ErrorDetail,
}

/// Error code and message.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// gRPC-style code name, e.g. `INVALID_ARGUMENT`.
    code: String,
    /// What is wrong, naming the field.
    message: String,
}

/// An answer in the request's format.
pub(crate) struct Reply {
    status: StatusCode,
    format: Format,
    json: serde_json::Value,
    msgpack: Option<Value>,
    retry_after: Option<u64>,
    /// `OK` or the gRPC code name: the `outcome` label of the request metrics.
    outcome: &'static str,
}

impl IntoResponse for Reply {
    fn into_response(self) -> Response {
        let body = match self.format {
            Format::Json => serde_json::to_vec(&self.json).unwrap_or_default(),
            Format::Msgpack => {
                mpn::to_bytes(&self.msgpack.unwrap_or_else(|| json_to_msgpack(&self.json)))
            }
        };
        let mut r = (self.status, body).into_response();
        r.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static(self.format.content_type()),
        );
        if let Some(s) = self.retry_after {
            if let Ok(v) = HeaderValue::from_str(&s.to_string()) {
                r.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        if self.status == StatusCode::PAYLOAD_TOO_LARGE {
            // The rest of the body was not read, so the connection cannot be
            // reused: say so, or a pooling client may send its next request
            // on a connection the server is closing (seen in CI as hyper's
            // IncompleteMessage on the request after a 413).
            r.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        if self.status == StatusCode::UNAUTHORIZED {
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"adawam\""),
            );
        }
        r
    }
}

fn ok<T: Serialize>(status: StatusCode, format: Format, body: T) -> Reply {
    Reply {
        status,
        format,
        json: serde_json::to_value(body).unwrap_or_default(),
        msgpack: None,
        retry_after: None,
        outcome: "OK",
    }
}

pub(crate) fn err(format: Format, e: &EngineError) -> Reply {
    Reply {
        status: crate::status::http_status(e),
        format,
        json: serde_json::json!({"error": {"code": e.code_name(), "message": e.to_string()}}),
        msgpack: None,
        retry_after: e.retry_after_secs(),
        outcome: e.code_name(),
    }
}

/// Plain msgpack of a JSON value (str keys, no arrays special-cased).
fn json_to_msgpack(v: &serde_json::Value) -> Value {
    use serde_json::Value as J;
    match v {
        J::Null => Value::Nil,
        J::Bool(b) => Value::Boolean(*b),
        J::Number(n) => {
            if let Some(u) = n.as_u64() {
                Value::from(u)
            } else if let Some(i) = n.as_i64() {
                Value::from(i)
            } else {
                Value::from(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        J::String(s) => Value::from(s.as_str()),
        J::Array(a) => Value::Array(a.iter().map(json_to_msgpack).collect()),
        J::Object(o) => Value::Map(
            o.iter()
                .map(|(k, v)| (Value::from(k.as_str()), json_to_msgpack(v)))
                .collect(),
        ),
    }
}

/// msgpack to JSON, for bodies that hold no arrays (e.g. create-session).
fn msgpack_to_json(v: &ValueRef<'_>) -> Result<serde_json::Value, EngineError> {
    use serde_json::Value as J;
    Ok(match v {
        ValueRef::Nil => J::Null,
        ValueRef::Boolean(b) => J::Bool(*b),
        ValueRef::Integer(i) => match (i.as_u64(), i.as_i64()) {
            (Some(u), _) => J::from(u),
            (_, Some(s)) => J::from(s),
            _ => J::Null,
        },
        ValueRef::F32(f) => J::from(f64::from(*f)),
        ValueRef::F64(f) => J::from(*f),
        ValueRef::String(s) => J::String(s.into_str().unwrap_or("").to_string()),
        ValueRef::Binary(b) => J::String(String::from_utf8_lossy(b).into_owned()),
        ValueRef::Array(a) => J::Array(a.iter().map(msgpack_to_json).collect::<Result<_, _>>()?),
        ValueRef::Map(m) => {
            let mut o = serde_json::Map::new();
            for (k, v) in m {
                let key = match k {
                    ValueRef::String(s) => s.into_str().unwrap_or("").to_string(),
                    ValueRef::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                    _ => {
                        return Err(EngineError::InvalidArgument(
                            "msgpack map keys must be strings".into(),
                        ))
                    }
                };
                o.insert(key, msgpack_to_json(v)?);
            }
            J::Object(o)
        }
        ValueRef::Ext(..) => {
            return Err(EngineError::InvalidArgument(
                "msgpack extension types are not accepted".into(),
            ))
        }
    })
}

fn body_bytes(body: Result<Bytes, BytesRejection>, limit: usize) -> Result<Bytes, EngineError> {
    body.map_err(|rej| {
        if rej.status() == StatusCode::PAYLOAD_TOO_LARGE {
            EngineError::PayloadTooLarge(format!(
                "the body is larger than the limit of {limit} bytes (--max-body-bytes)"
            ))
        } else {
            EngineError::InvalidArgument(format!(
                "cannot read the request body: {}",
                rej.body_text()
            ))
        }
    })
}

fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, EngineError> {
    Ok(adawam_wire::json::parse(bytes)?)
}

fn bad(msg: String) -> EngineError {
    EngineError::InvalidArgument(msg)
}

fn chunk_msgpack(c: &ChunkBody, raw: &ChunkView) -> Value {
    let mut json = serde_json::to_value(c).unwrap_or_default();
    if let Some(o) = json.as_object_mut() {
        o.remove("actions");
        o.remove("dreams");
    }
    let mut v = json_to_msgpack(&json);
    if let Value::Map(m) = &mut v {
        m.push((
            Value::from("actions"),
            mpn::encode_f32(&[raw.horizon, raw.action_dim], &raw.actions),
        ));
        let dreams = raw
            .dreams
            .iter()
            .map(|d| {
                Value::Map(vec![
                    (Value::from("future"), Value::from(d.future as u64)),
                    (Value::from("camera"), Value::from(d.camera.as_str())),
                    (Value::from("png"), Value::Binary(d.png.clone())),
                ])
            })
            .collect();
        m.push((Value::from("dreams"), Value::Array(dreams)));
    }
    v
}

fn deadline(h: &HeaderMap) -> Result<Option<Instant>, EngineError> {
    match h.get(TIMEOUT_HEADER) {
        None => Ok(None),
        Some(v) => {
            let ms: u64 = v
                .to_str()
                .ok()
                .and_then(|s| s.trim().parse().ok())
                .ok_or_else(|| {
                    bad(format!(
                        "{TIMEOUT_HEADER}: expected milliseconds as an integer"
                    ))
                })?;
            Ok(Some(Instant::now() + Duration::from_millis(ms)))
        }
    }
}

async fn observed(method: &'static str, f: impl std::future::Future<Output = Reply>) -> Reply {
    let start = Instant::now();
    let r = f.await;
    metrics::request("http", method, r.outcome, start.elapsed().as_secs_f64());
    r
}

/// Create a session.
#[utoipa::path(post, path = "/v1/sessions", request_body(content = CreateSessionBody, content_type = "application/json"),
    security(("api_key" = [])),
    responses((status = 201, body = SessionBody), (status = 400, body = ErrorBody), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 401, body = ErrorBody, description = "missing or unknown API key (when keys are configured)", headers(("www-authenticate" = String))), (status = 429, body = ErrorBody, description = "a limit: queue, sessions, the key's session count or its request rate", headers(("retry-after" = u64))), (status = 503, body = ErrorBody, description = "draining for shutdown, or the session store is unavailable", headers(("retry-after" = u64)))))]
async fn create_session(
    State(st): State<HttpState>,
    Extension(caller): Extension<Tenant>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Reply {
    observed("CreateSession", async {
        let format = match Format::from_headers(&headers) {
            Ok(f) => f,
            Err(e) => return err(Format::Json, &e),
        };
        let r = async {
            let bytes = body_bytes(body, st.max_body_bytes)?;
            let req = create_from_body(format, &bytes)?;
            st.core.create_session(&caller, req).await
        }
        .await;
        match r {
            Ok(v) => ok(StatusCode::CREATED, format, SessionBody::from(v)),
            Err(e) => err(format, &e),
        }
    })
    .await
}

/// Decodes a create-session body in either format (untrusted input:
/// fuzzed by `fuzz/`).
pub fn create_from_body(format: Format, bytes: &[u8]) -> Result<CreateSession, EngineError> {
    let req: CreateSessionBody = match format {
        Format::Json => parse_json(bytes)?,
        Format::Msgpack => {
            let v = mpn::from_bytes(bytes).map_err(|e| bad(e.0))?;
            let j = msgpack_to_json(&v)?;
            parse_json(&serde_json::to_vec(&j).unwrap_or_default())?
        }
    };
    let mode = match req.mode.as_deref() {
        None | Some("") => None,
        Some(m) => Some(m.parse().map_err(bad)?),
    };
    Ok(CreateSession {
        task: req.task,
        mode,
        seed: req.seed,
        return_dreams: req.return_dreams,
    })
}

/// One step.
#[utoipa::path(post, path = "/v1/sessions/{id}/act",
    params(("id" = String, Path, description = "session id"), ("x-timeout-ms" = Option<u64>, Header, description = "deadline in ms")),
    request_body(content = ActBody, content_type = "application/json"),
    responses((status = 200, body = ChunkBody), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 409, body = ErrorBody), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 401, body = ErrorBody, description = "missing or unknown API key (when keys are configured)", headers(("www-authenticate" = String))), (status = 429, body = ErrorBody, description = "a limit: queue, sessions, the key's session count or its request rate", headers(("retry-after" = u64))), (status = 503, body = ErrorBody, description = "draining for shutdown, or the session store is unavailable", headers(("retry-after" = u64))), (status = 504, body = ErrorBody)),
    security(("api_key" = [])))]
async fn act(
    State(st): State<HttpState>,
    Extension(caller): Extension<Tenant>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Reply {
    let span = tracing::info_span!("act", api = "http", session_id = %id, tenant = %caller);
    let started = Instant::now();
    observed("Act", async {
        let format = match Format::from_headers(&headers) {
            Ok(f) => f,
            Err(e) => return err(Format::Json, &e),
        };
        let r = async {
            let deadline = deadline(&headers)?;
            let bytes = body_bytes(body, st.max_body_bytes)?;
            let obs = match format {
                Format::Json => act_from_json(&bytes)?,
                Format::Msgpack => act_from_msgpack(&bytes)?,
            };
            st.core.act(&caller, &id, obs, deadline).await
        }
        .await;
        match r {
            Ok(c) => {
                let accounted = metrics::accounted(&c);
                let msgpack = (format == Format::Msgpack).then(|| c.clone());
                let body = ChunkBody::from(c);
                let mut reply = ok(StatusCode::OK, format, &body);
                if let Some(raw) = &msgpack {
                    reply.msgpack = Some(chunk_msgpack(&body, raw));
                }
                metrics::overhead("http", started.elapsed(), accounted);
                reply
            }
            Err(e) => err(format, &e),
        }
    })
    .instrument(span)
    .await
}

/// The session's state.
#[utoipa::path(get, path = "/v1/sessions/{id}", params(("id" = String, Path, description = "session id")),
    security(("api_key" = [])),
    responses((status = 200, body = SessionBody), (status = 404, body = ErrorBody), (status = 401, body = ErrorBody, description = "missing or unknown API key (when keys are configured)", headers(("www-authenticate" = String))), (status = 429, body = ErrorBody, description = "a limit: queue, sessions, the key's session count or its request rate", headers(("retry-after" = u64))), (status = 503, body = ErrorBody, description = "draining for shutdown, or the session store is unavailable", headers(("retry-after" = u64)))))]
async fn get_session(
    State(st): State<HttpState>,
    Extension(caller): Extension<Tenant>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Reply {
    let format = Format::from_accept(&headers);
    observed("GetSession", async {
        match st.core.get_session(&caller, &id).await {
            Ok(v) => ok(StatusCode::OK, format, SessionBody::from(v)),
            Err(e) => err(format, &e),
        }
    })
    .await
}

/// A new episode in the same session.
#[utoipa::path(post, path = "/v1/sessions/{id}/reset", params(("id" = String, Path, description = "session id")),
    security(("api_key" = [])),
    responses((status = 200, body = SessionBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody), (status = 401, body = ErrorBody, description = "missing or unknown API key (when keys are configured)", headers(("www-authenticate" = String))), (status = 429, body = ErrorBody, description = "a limit: queue, sessions, the key's session count or its request rate", headers(("retry-after" = u64))), (status = 503, body = ErrorBody, description = "draining for shutdown, or the session store is unavailable", headers(("retry-after" = u64)))))]
async fn reset_session(
    State(st): State<HttpState>,
    Extension(caller): Extension<Tenant>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Reply {
    let format = Format::from_accept(&headers);
    observed("ResetSession", async {
        match st.core.reset_session(&caller, &id).await {
            Ok(v) => ok(StatusCode::OK, format, SessionBody::from(v)),
            Err(e) => err(format, &e),
        }
    })
    .await
}

/// Close a session.
#[utoipa::path(delete, path = "/v1/sessions/{id}", params(("id" = String, Path, description = "session id")),
    security(("api_key" = [])),
    responses((status = 204), (status = 404, body = ErrorBody), (status = 401, body = ErrorBody, description = "missing or unknown API key (when keys are configured)", headers(("www-authenticate" = String))), (status = 429, body = ErrorBody, description = "a limit: queue, sessions, the key's session count or its request rate", headers(("retry-after" = u64))), (status = 503, body = ErrorBody, description = "draining for shutdown, or the session store is unavailable", headers(("retry-after" = u64)))))]
async fn close_session(
    State(st): State<HttpState>,
    Extension(caller): Extension<Tenant>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Response {
    let format = Format::from_accept(&headers);
    let start = Instant::now();
    let r = match st.core.close_session(&caller, &id).await {
        Ok(()) => {
            metrics::request("http", "CloseSession", "OK", start.elapsed().as_secs_f64());
            return StatusCode::NO_CONTENT.into_response();
        }
        Err(e) => e,
    };
    metrics::request(
        "http",
        "CloseSession",
        r.code_name(),
        start.elapsed().as_secs_f64(),
    );
    err(format, &r).into_response()
}

/// Model info.
#[utoipa::path(get, path = "/v1/model", security(("api_key" = [])),
    responses((status = 200, body = ModelBody), (status = 401, body = ErrorBody, description = "missing or unknown API key (when keys are configured)", headers(("www-authenticate" = String))), (status = 429, body = ErrorBody, description = "a limit: queue, sessions, the key's session count or its request rate", headers(("retry-after" = u64))), (status = 503, body = ErrorBody, description = "draining for shutdown, or the session store is unavailable", headers(("retry-after" = u64)))))]
async fn model(State(st): State<HttpState>, headers: HeaderMap) -> Reply {
    let i = st.core.model_info();
    let c = &i.spec;
    ok(
        StatusCode::OK,
        Format::from_accept(&headers),
        ModelBody {
            name: c.name.clone(),
            family: c.family.clone(),
            version: i.version.clone(),
            origin: c.origin.clone(),
            cameras: c.observation.cameras.clone(),
            image_height: c.observation.image_height,
            image_width: c.observation.image_width,
            camera_sizes: c.observation.camera_sizes.clone(),
            state_dim: c.observation.state_dim,
            action_dim: c.action.action_dim,
            chunk_len: c.action.chunk_len,
            execute_len: c.action.execute_len,
            parameters: c.parameters,
            device: c.device.clone(),
            dtype: c.dtype.clone(),
            config: c.config.clone(),
            session_limit: st.core.sessions().max(),
            session_limit_bound: st.core.sessions().bound().to_string(),
            memory_plan: i.memory.as_ref().map(MemoryPlanBody::from),
        },
    )
}

/// Liveness: the process is up.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "alive")))]
async fn healthz() -> &'static str {
    "OK\n"
}

/// Readiness: the model is loaded and warmed up, and the server is not draining.
#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "ready"), (status = 503, description = "not ready")))]
async fn readyz(State(st): State<HttpState>) -> (StatusCode, &'static str) {
    if st.core.is_ready() {
        (StatusCode::OK, "ready\n")
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "not ready\n")
    }
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
async fn metrics_text(State(st): State<HttpState>) -> Response {
    metrics::record_gauges(
        st.core.sessions().len(),
        st.core.sessions().max(),
        st.core.queue_depth(),
    );
    let mut r = st.prometheus.render().into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4"),
    );
    r
}

/// Declares the API-key scheme the `/v1` operations name.
struct ApiKeyScheme;

impl utoipa::Modify for ApiKeyScheme {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{Http, HttpAuthScheme, SecurityScheme};
        let mut scheme = Http::new(HttpAuthScheme::Bearer);
        scheme.description = Some(
            "An API key from --api-keys-file or ADAWAM_API_KEYS, as `Authorization: Bearer <key>` \
             (or `Api-Key <key>`). Required only when the server has keys configured."
                .into(),
        );
        doc.components
            .get_or_insert_with(Default::default)
            .add_security_scheme("api_key", SecurityScheme::Http(scheme));
    }
}

#[derive(OpenApi)]
#[openapi(
    modifiers(&ApiKeyScheme),
    info(
        title = "AdaWAM Serve HTTP API",
        description = "Adaptive multimodal reasoning policy server. Bodies may also be application/msgpack with numpy arrays (msgpack-numpy)."
    ),
    paths(
        create_session,
        act,
        get_session,
        reset_session,
        close_session,
        model,
        healthz,
        readyz,
        metrics_text
    ),
    components(schemas(
        CreateSessionBody,
        SessionBody,
        ActBody,
        JsonImage,
        RawData,
        ChunkBody,
        RouterBody,
        ComputeBody,
        DreamBody,
        ModelBody,
        MemoryPlanBody,
        ErrorBody,
        ErrorDetail
    ))
)]
struct ApiDoc;

/// The OpenAPI document.
pub fn openapi() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

async fn openapi_json() -> Response {
    let mut r = serde_json::to_string_pretty(&openapi())
        .unwrap_or_default()
        .into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    r
}

async fn not_found() -> Reply {
    Reply {
        status: StatusCode::NOT_FOUND,
        format: Format::Json,
        json: serde_json::json!({"error": {"code": "NOT_FOUND", "message": "no such route; see /openapi.json"}}),
        msgpack: None,
        retry_after: None,
        outcome: "NOT_FOUND",
    }
}

/// Checks the API key of a `/v1` request (and counts it against the key's
/// rate limit); the caller's [`Tenant`] goes into the request's extensions
/// for the handler. Refusals are answered here, in the format of `Accept`.
pub(crate) async fn authorize(
    State(st): State<HttpState>,
    mut req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let start = Instant::now();
    // A header that is not visible ASCII cannot hold a valid key.
    let header = req
        .headers()
        .get(header::AUTHORIZATION)
        .map(|v| v.to_str().unwrap_or(""));
    match st.core.authorize(header) {
        Ok(tenant) => {
            req.extensions_mut().insert(tenant);
            next.run(req).await
        }
        Err(e) => {
            metrics::request(
                "http",
                "authorize",
                e.code_name(),
                start.elapsed().as_secs_f64(),
            );
            err(Format::from_accept(req.headers()), &e).into_response()
        }
    }
}

/// The router with every route, and the body limit.
pub fn router(state: HttpState) -> Router {
    with_routes(state, Router::new())
}

/// [`router`], with `more` routes merged in (the inspector's, when it is on).
pub fn with_routes(state: HttpState, more: Router<HttpState>) -> Router {
    let max_body_bytes = state.max_body_bytes;
    let api = Router::new()
        .route("/v1/sessions", post(create_session))
        .route("/v1/sessions/{id}", get(get_session).delete(close_session))
        .route("/v1/sessions/{id}/act", post(act))
        .route("/v1/sessions/{id}/reset", post(reset_session))
        .route("/v1/model", get(model))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            authorize,
        ));
    Router::new()
        .merge(api)
        .merge(more)
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text))
        .route("/openapi.json", get(openapi_json))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .with_state(state)
}
