//! The openpi policy-server WebSocket protocol (`shared/reference/openpi-protocol.md`),
//! so that `openpi-client` evaluation scripts (LIBERO, ALOHA, DROID) and
//! DreamZero/RoboArena clients work unchanged.
//!
//! - The server speaks first: one binary frame, `msgpack(metadata)`.
//! - Then lockstep: a binary `msgpack(observation)` in, a binary
//!   `msgpack({"actions": ndarray[H, A], "server_timing", "policy_timing"})` out
//!   (`server_timing.infer_ms` is the policy call as the reference server
//!   measures it, `queue_ms` the scheduler queue, `request_ms` both).
//! - An error is a text frame with the message, then close code 1011; only
//!   that connection is affected.
//! - `GET /healthz` answers `OK` on the same port.
//!
//! Each connection drives one session at a time, created from the first
//! observation's `"prompt"`. A new episode (a new session) starts at an
//! explicit reset (the DreamZero/RoboArena `"endpoint": "reset"`), a changed
//! prompt or `"session_id"`, an idle gap, or a state jump back towards the
//! episode's first state ([`adawam_engine::episode_boundary`]): openpi's
//! LIBERO script runs every trial over one connection with one prompt, and
//! `openpi-client`'s `reset()` sends nothing. Each boundary is counted in
//! `adawam_episode_boundaries_total{reason}` and logged, and every reply
//! says which episode answered (`"episode": {"session_id", "step",
//! "boundary"}`).
//! Observation keys map onto the model's cameras and state through a
//! [`KeyMap`] (presets: LIBERO, ALOHA with CHW images, DROID). Steps go
//! through [`PolicyCore::act`], the same path as gRPC and HTTP. The socket is
//! read by its own task, so pings are answered while inference runs.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use futures::{SinkExt, StreamExt};
use rmpv::Value;

use crate::metrics;
use adawam_engine::auth::Tenant;
use adawam_engine::core::{millis, CreateSession, PolicyCore};
use adawam_engine::episode_boundary::{Boundary, BoundaryConfig, EpisodeTrack};
use adawam_engine::error::EngineError;
use adawam_wire::msgpack_numpy as mpn;
use adawam_wire::openpi::KeyMap;
use adawam_wire::openpi::{self as frames, Endpoint};

/// Close reason of the reference server after an error frame.
pub const ERROR_REASON: &str = "Internal server error. Traceback included in previous frame.";

/// Settings of the openpi endpoint.
#[derive(Debug, Clone)]
pub struct OpenPiConfig {
    /// Key map.
    pub keys: KeyMap,
    /// Largest WebSocket message accepted, in bytes.
    pub max_message_bytes: usize,
    /// Mode of the sessions it creates.
    pub mode: adawam_models::ReasoningMode,
    /// Task used when an observation has no `"prompt"`.
    pub default_prompt: Option<String>,
    /// When a connection's observation starts a new episode.
    pub boundaries: BoundaryConfig,
}

#[derive(Clone)]
struct WsState {
    core: Arc<PolicyCore>,
    cfg: Arc<OpenPiConfig>,
}

/// The router for the openpi port: the WebSocket at `/` and `/healthz`.
pub fn router(core: Arc<PolicyCore>, cfg: OpenPiConfig) -> Router {
    Router::new()
        .route("/", get(upgrade))
        .route("/healthz", get(|| async { "OK\n" }))
        .with_state(WsState {
            core,
            cfg: Arc::new(cfg),
        })
}

/// The handshake: with API keys configured, the upgrade request must carry
/// `Authorization: Api-Key <key>` (what openpi-client sends) or `Bearer
/// <key>`; otherwise it is answered 401 and no WebSocket is opened.
async fn upgrade(
    ws: WebSocketUpgrade,
    headers: axum::http::HeaderMap,
    State(st): State<WsState>,
) -> Response {
    let header = headers
        .get(axum::http::header::AUTHORIZATION)
        .map(|v| v.to_str().unwrap_or(""));
    let tenant = match st.core.authorize(header) {
        Ok(t) => t,
        Err(e) => {
            metrics::request("openpi", "connect", e.code_name(), 0.0);
            let mut r = (crate::status::http_status(&e), format!("{e}\n")).into_response();
            if crate::status::http_status(&e) == axum::http::StatusCode::UNAUTHORIZED {
                r.headers_mut().insert(
                    axum::http::header::WWW_AUTHENTICATE,
                    axum::http::HeaderValue::from_static("Api-Key realm=\"adawam\""),
                );
            }
            if let Some(secs) = e.retry_after_secs() {
                if let Ok(v) = axum::http::HeaderValue::from_str(&secs.to_string()) {
                    r.headers_mut().insert(axum::http::header::RETRY_AFTER, v);
                }
            }
            return r;
        }
    };
    // The WebSocket layer drops a connection past twice the limit (memory
    // stays bounded); up to there, an oversized message gets a clear error
    // and close code 1009 from `connection`.
    let hard = st.cfg.max_message_bytes.saturating_mul(2);
    ws.max_message_size(hard)
        .max_frame_size(hard)
        .on_upgrade(move |socket| connection(socket, st, tenant))
}

fn metadata(core: &PolicyCore, cfg: &OpenPiConfig) -> Value {
    let c = &core.model_info().spec;
    let o = &c.observation;
    Value::Map(vec![
        (Value::from("server"), Value::from("adawam-serve")),
        (Value::from("model"), Value::from(c.name.as_str())),
        (Value::from("key_map"), Value::from(cfg.keys.name.as_str())),
        (
            Value::from("image_resolution"),
            Value::Array(vec![
                Value::from(o.image_height as u64),
                Value::from(o.image_width as u64),
            ]),
        ),
        (
            Value::from("cameras"),
            Value::Array(o.cameras.iter().map(|s| Value::from(s.as_str())).collect()),
        ),
        (
            Value::from("needs_wrist_camera"),
            Value::Boolean(o.cameras.len() > 1),
        ),
        (Value::from("n_external_cameras"), Value::from(1u64)),
        (
            Value::from("action_dim"),
            Value::from(c.action.action_dim as u64),
        ),
        (
            Value::from("action_horizon"),
            Value::from(c.action.chunk_len as u64),
        ),
        (Value::from("state_dim"), Value::from(o.state_dim as u64)),
        (
            Value::from("action_space"),
            Value::from("normalized policy actions, de-normalized with the model's statistics"),
        ),
    ])
}

/// The session a connection is driving.
struct Episode {
    session_id: String,
    track: EpisodeTrack,
}

async fn connection(socket: WebSocket, st: WsState, tenant: Tenant) {
    let (mut sink, mut stream) = socket.split();
    if sink
        .send(Message::Binary(
            mpn::to_bytes(&metadata(&st.core, &st.cfg)).into(),
        ))
        .await
        .is_err()
    {
        return;
    }
    // Read in a task of its own, so pings are answered during inference.
    let (tx, mut rx) = tokio::sync::mpsc::channel::<Message>(4);
    let mut reader = tokio::spawn(async move {
        while let Some(Ok(msg)) = stream.next().await {
            match msg {
                Message::Binary(_) | Message::Text(_) | Message::Close(_) => {
                    let close = matches!(msg, Message::Close(_));
                    if tx.send(msg).await.is_err() || close {
                        break;
                    }
                }
                Message::Ping(_) | Message::Pong(_) => {}
            }
        }
    });
    let mut episode: Option<Episode> = None;
    let mut reset = false;
    let mut prev_total: Option<f64> = None;
    while let Some(msg) = rx.recv().await {
        let start = Instant::now();
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                fail(&mut sink, "expected a binary msgpack frame, got text", 1011).await;
                break;
            }
            _ => break,
        };
        if bytes.len() > st.cfg.max_message_bytes {
            let e = EngineError::PayloadTooLarge(format!(
                "message of {} bytes, over the limit of {} (--max-body-bytes)",
                bytes.len(),
                st.cfg.max_message_bytes
            ));
            metrics::request("openpi", "infer", e.code_name(), 0.0);
            fail(&mut sink, &e.to_string(), 1009).await;
            break;
        }
        // If the client hangs up mid-step, the reader ends: drop the step, which
        // drops its queued work (the scheduler skips a job whose reply closed).
        let result = tokio::select! {
            r = step(&st, &tenant, &mut episode, &mut reset, &bytes, prev_total) => r,
            _ = &mut reader => break,
        };
        let outcome = result
            .as_ref()
            .map(|_| "OK")
            .unwrap_or_else(|e| e.code_name());
        metrics::request("openpi", "infer", outcome, start.elapsed().as_secs_f64());
        match result {
            Ok(reply) => {
                if sink
                    .send(Message::Binary(mpn::to_bytes(&reply).into()))
                    .await
                    .is_err()
                {
                    break;
                }
                prev_total = Some(millis(start.elapsed()));
            }
            Err(e) => {
                fail(&mut sink, &e.to_string(), 1011).await;
                break;
            }
        }
    }
    reader.abort();
    if let Some(ep) = episode {
        let _ = st.core.close_session(&tenant, &ep.session_id).await;
    }
}

/// Sends the error text (openpi-client raises it) and closes with `code`:
/// 1011 (internal error, what the reference server sends) or 1009 (message
/// too big).
async fn fail(sink: &mut futures::stream::SplitSink<WebSocket, Message>, msg: &str, code: u16) {
    let _ = sink.send(Message::Text(msg.to_string().into())).await;
    let reason = if code == 1009 {
        "message too big"
    } else {
        ERROR_REASON
    };
    let _ = sink
        .send(Message::Close(Some(CloseFrame {
            code,
            reason: reason.into(),
        })))
        .await;
}

/// Counts and logs the start of `session_id`'s episode, for `reason`.
fn boundary(reason: Boundary, session_id: &str) {
    ::metrics::counter!(
        adawam_engine::metrics::EPISODE_BOUNDARIES,
        "reason" => reason.as_str()
    )
    .increment(1);
    tracing::info!(
        session = session_id,
        reason = reason.as_str(),
        "openpi: new episode"
    );
}

fn bad(msg: String) -> EngineError {
    EngineError::InvalidArgument(msg)
}

async fn step(
    st: &WsState,
    tenant: &Tenant,
    episode: &mut Option<Episode>,
    reset: &mut bool,
    bytes: &[u8],
    prev_total: Option<f64>,
) -> Result<Value, EngineError> {
    let started = Instant::now();
    st.core.rate_limit(tenant)?;
    let frame = frames::parse(bytes)?;
    let client_key = frame.session_id();
    if frame.endpoint()? == Endpoint::Reset {
        if let Some(ep) = episode.take() {
            tracing::debug!(session = ep.session_id, "openpi: reset message");
            let _ = st.core.close_session(tenant, &ep.session_id).await;
            *reset = true;
        }
        return Ok(Value::Map(vec![(
            Value::from("reset"),
            Value::Boolean(true),
        )]));
    }
    let given = frame.prompt()?;
    let prompt = given
        .or_else(|| episode.as_ref().map(|e| e.track.prompt().to_string()))
        .or_else(|| st.cfg.default_prompt.clone())
        .ok_or_else(|| {
            bad("prompt: missing, and the server has no --openpi-default-prompt".into())
        })?;
    st.core.check_prompt("prompt", &prompt)?;
    // The whole observation is read (and checked) before any episode ends.
    let cameras = st.core.model_info().spec.observation.cameras.clone();
    let obs = frame.observation(&st.cfg.keys, &cameras)?;
    let arrived = Instant::now();
    let started_by = match episode {
        Some(e) => e.track.boundary(
            &st.cfg.boundaries,
            &prompt,
            client_key.as_deref(),
            &obs.state,
            arrived,
        ),
        None if *reset => Some(Boundary::Reset),
        None => Some(Boundary::First),
    };
    if let Some(reason) = started_by {
        if let Some(old) = episode.take() {
            let _ = st.core.close_session(tenant, &old.session_id).await;
        }
        let s = st
            .core
            .create_session(
                tenant,
                CreateSession {
                    task: prompt.clone(),
                    mode: Some(st.cfg.mode),
                    seed: 0,
                    return_dreams: false,
                },
            )
            .await?;
        boundary(reason, &s.session_id);
        *reset = false;
        *episode = Some(Episode {
            session_id: s.session_id,
            track: EpisodeTrack::new(prompt, client_key, &obs.state),
        });
    }
    let session_id = episode
        .as_ref()
        .map(|e| e.session_id.clone())
        .unwrap_or_default();
    let state = obs.state.clone();
    let infer_start = Instant::now();
    let chunk = st.core.act(tenant, &session_id, obs, None).await?;
    if let Some(e) = episode.as_mut() {
        e.track.answered(&state, Instant::now());
    }
    let request = infer_start.elapsed();
    // `infer_ms` as the reference server means it: the policy call, without
    // the time this request waited in the scheduler queue behind other
    // robots; `request_ms` is the whole wait, queue included.
    let mut server_timing = vec![
        (
            Value::from("infer_ms"),
            Value::from(millis(request.saturating_sub(chunk.queue))),
        ),
        (Value::from("queue_ms"), Value::from(millis(chunk.queue))),
        (Value::from("request_ms"), Value::from(millis(request))),
    ];
    if let Some(p) = prev_total {
        server_timing.push((Value::from("prev_total_ms"), Value::from(p)));
    }
    let mut reply = vec![
        (
            Value::from("actions"),
            mpn::encode_f32(&[chunk.horizon, chunk.action_dim], &chunk.actions),
        ),
        (Value::from("server_timing"), Value::Map(server_timing)),
        (
            Value::from("episode"),
            Value::Map(vec![
                (
                    Value::from("session_id"),
                    Value::from(chunk.session_id.as_str()),
                ),
                (Value::from("step"), Value::from(chunk.step)),
                (
                    Value::from("boundary"),
                    started_by.map_or(Value::Nil, |b| Value::from(b.as_str())),
                ),
            ]),
        ),
        (
            Value::from("policy_timing"),
            Value::Map(vec![(
                Value::from("infer_ms"),
                Value::from(millis(chunk.compute.total())),
            )]),
        ),
    ];
    if let Some(f) = chunk.prefix_follow {
        reply.push((
            Value::from("prefix_follow"),
            Value::Map(vec![
                (
                    Value::from("delay_max_error"),
                    Value::from(f64::from(f.delay_max_error)),
                ),
                (
                    Value::from("overlap_rms_error"),
                    Value::from(f64::from(f.overlap_rms_error)),
                ),
            ]),
        ));
    }
    let reply = Value::Map(reply);
    metrics::overhead("openpi", started.elapsed(), metrics::accounted(&chunk));
    Ok(reply)
}
