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
//! Each connection is one session, created from the first observation's
//! `"prompt"`; a changed prompt starts a new episode. The DreamZero/RoboArena
//! `"endpoint": "reset" | "infer"` and `"session_id"` keys are honoured.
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

use crate::auth::Tenant;
use crate::core::{millis, CreateSession, PolicyCore};
use crate::error::ServeError;
use crate::metrics;
use crate::msgpack_numpy as mpn;
use crate::observation::{WireImage, WireImageData, WireObservation};

/// Close reason of the reference server after an error frame.
pub const ERROR_REASON: &str = "Internal server error. Traceback included in previous frame.";

/// Where a model camera's image comes from in an openpi observation.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraKey {
    /// Path of keys into the observation map, e.g. `["images", "cam_high"]`.
    pub path: Vec<String>,
    /// The array is CHW (ALOHA) rather than HWC.
    pub chw: bool,
}

/// How openpi observation keys map onto the model's cameras and state.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyMap {
    /// Preset name.
    pub name: String,
    /// One source per model camera, in the model's camera order.
    pub cameras: Vec<CameraKey>,
    /// Keys whose values are concatenated into the state vector.
    pub state: Vec<String>,
}

impl KeyMap {
    /// A built-in preset, for a model with `n_cameras` cameras.
    pub fn preset(name: &str, n_cameras: usize) -> Result<KeyMap, String> {
        let key = |p: &str, chw: bool| CameraKey {
            path: p.split('.').map(str::to_string).collect(),
            chw,
        };
        let (cams, state): (Vec<CameraKey>, Vec<&str>) = match name {
            "libero" => (
                vec![
                    key("observation/image", false),
                    key("observation/wrist_image", false),
                ],
                vec!["observation/state"],
            ),
            "aloha" => (
                ["cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low"]
                    .iter()
                    .map(|c| key(&format!("images.{c}"), true))
                    .collect(),
                vec!["state"],
            ),
            "droid" => (
                vec![
                    key("observation/exterior_image_1_left", false),
                    key("observation/wrist_image_left", false),
                ],
                vec!["observation/joint_position", "observation/gripper_position"],
            ),
            other => {
                return Err(format!(
                    "openpi preset `{other}`: expected libero, aloha or droid"
                ))
            }
        };
        if cams.len() < n_cameras {
            return Err(format!(
                "openpi preset `{name}` provides {} cameras, the model has {n_cameras}",
                cams.len()
            ));
        }
        Ok(KeyMap {
            name: name.to_string(),
            cameras: cams.into_iter().take(n_cameras).collect(),
            state: state.into_iter().map(str::to_string).collect(),
        })
    }
}

impl KeyMap {
    /// Parses a custom key map for the model's `cameras`:
    /// `CAMERA=PATH[:chw],…,state=KEY[+KEY…]`, where PATH is a dotted key path
    /// into the observation (e.g. `images.cam_high`), `:chw` marks CHW arrays,
    /// and the state keys are concatenated in order. Every model camera and
    /// the state must be given.
    pub fn parse(spec: &str, cameras: &[String]) -> Result<KeyMap, String> {
        let mut map: Vec<(String, CameraKey)> = Vec::new();
        let mut state: Option<Vec<String>> = None;
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (name, src) = part
                .split_once('=')
                .ok_or_else(|| format!("openpi key map: `{part}` is not NAME=KEY"))?;
            if name == "state" {
                state = Some(src.split('+').map(str::to_string).collect());
                continue;
            }
            if !cameras.iter().any(|c| c == name) {
                return Err(format!(
                    "openpi key map: `{name}` is not a camera of the model {cameras:?}"
                ));
            }
            let (path, chw) = match src.strip_suffix(":chw") {
                Some(p) => (p, true),
                None => (src, false),
            };
            map.push((
                name.to_string(),
                CameraKey {
                    path: path.split('.').map(str::to_string).collect(),
                    chw,
                },
            ));
        }
        let cams = cameras
            .iter()
            .map(|c| {
                map.iter()
                    .find(|(n, _)| n == c)
                    .map(|(_, k)| k.clone())
                    .ok_or_else(|| format!("openpi key map: camera `{c}` is not mapped"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(KeyMap {
            name: "custom".into(),
            cameras: cams,
            state: state.ok_or("openpi key map: `state=KEY[+KEY…]` is missing")?,
        })
    }
}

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
            let mut r = (e.http_status(), format!("{e}\n")).into_response();
            if e.http_status() == axum::http::StatusCode::UNAUTHORIZED {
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
    prompt: String,
    client_key: Option<String>,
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
            let e = ServeError::PayloadTooLarge(format!(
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
            r = step(&st, &tenant, &mut episode, &bytes, prev_total) => r,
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

fn bad(msg: String) -> ServeError {
    ServeError::InvalidArgument(msg)
}

/// What kind of msgpack value `v` is, for messages.
fn value_kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "an array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

fn string_at(map: &[(Value, Value)], key: &str) -> Option<String> {
    mpn::get(map, key).and_then(|v| match v {
        Value::String(s) => s.as_str().map(str::to_string),
        Value::Binary(b) => String::from_utf8(b.clone()).ok(),
        _ => None,
    })
}

fn lookup<'a>(map: &'a [(Value, Value)], path: &[String]) -> Option<&'a Value> {
    let (first, rest) = path.split_first()?;
    let v = mpn::get(map, first)?;
    if rest.is_empty() {
        Some(v)
    } else {
        lookup(v.as_map()?, rest)
    }
}

/// Reads one camera image: a uint8 ndarray (HWC, or CHW for ALOHA) or encoded bytes.
fn image(field: &str, v: &Value, chw: bool) -> Result<WireImageData, ServeError> {
    if let Value::Binary(b) = v {
        return Ok(WireImageData::Encoded(b.clone()));
    }
    let a = mpn::decode(field, v).map_err(|e| bad(e.0))?;
    let shape = a.shape.clone();
    let data = a.into_u8(field).map_err(|e| bad(e.0))?;
    match (shape.as_slice(), chw) {
        ([h, w, c], false) => Ok(WireImageData::Raw {
            height: *h,
            width: *w,
            channels: *c,
            data,
        }),
        ([c, h, w], true) => {
            let (c, h, w) = (*c, *h, *w);
            let mut hwc = vec![0u8; data.len()];
            for ci in 0..c {
                for y in 0..h {
                    for x in 0..w {
                        hwc[(y * w + x) * c + ci] = data[(ci * h + y) * w + x];
                    }
                }
            }
            Ok(WireImageData::Raw {
                height: h,
                width: w,
                channels: c,
                data: hwc,
            })
        }
        _ => Err(bad(format!(
            "{field}: expected a 3-D uint8 image ({}), got shape {shape:?}",
            if chw { "CHW" } else { "HWC" }
        ))),
    }
}

/// Converts an openpi observation map with the key map.
pub fn observation(
    map: &[(Value, Value)],
    keys: &KeyMap,
    cameras: &[String],
) -> Result<WireObservation, ServeError> {
    let mut images = Vec::with_capacity(cameras.len());
    for (cam, src) in cameras.iter().zip(&keys.cameras) {
        let field = src.path.join(".");
        let v = lookup(map, &src.path).ok_or_else(|| {
            bad(format!(
                "{field}: missing (model camera `{cam}`, key map `{}`)",
                keys.name
            ))
        })?;
        images.push(WireImage {
            camera: cam.clone(),
            data: image(&field, v, src.chw)?,
        });
    }
    let mut state = Vec::new();
    for k in &keys.state {
        let v = mpn::get(map, k)
            .ok_or_else(|| bad(format!("{k}: missing (key map `{}`)", keys.name)))?;
        state.extend(mpn::numbers(k, v).map_err(|e| bad(e.0))?);
    }
    Ok(WireObservation {
        images,
        state,
        client_timestamp: None,
    })
}

async fn step(
    st: &WsState,
    tenant: &Tenant,
    episode: &mut Option<Episode>,
    bytes: &[u8],
    prev_total: Option<f64>,
) -> Result<Value, ServeError> {
    st.core.rate_limit(tenant)?;
    let v = mpn::from_bytes(bytes).map_err(|e| bad(e.0))?;
    let map = v
        .as_map()
        .ok_or_else(|| bad("observation: expected a msgpack map".into()))?;
    let client_key = string_at(map, "session_id");
    let endpoint = string_at(map, "endpoint").unwrap_or_else(|| "infer".into());
    if endpoint == "reset" {
        if let Some(ep) = episode.take() {
            let _ = st.core.close_session(tenant, &ep.session_id).await;
        }
        return Ok(Value::Map(vec![(
            Value::from("reset"),
            Value::Boolean(true),
        )]));
    }
    if endpoint != "infer" {
        return Err(bad(format!(
            "endpoint: `{endpoint}` is not `infer` or `reset`"
        )));
    }
    // A prompt of the wrong type is an error, never silently the previous one.
    let given = match mpn::get(map, "prompt") {
        None | Some(Value::Nil) => None,
        Some(Value::String(s)) => Some(
            s.as_str()
                .ok_or_else(|| bad("prompt: not valid UTF-8".into()))?
                .to_string(),
        ),
        Some(Value::Binary(b)) => {
            Some(String::from_utf8(b.clone()).map_err(|_| bad("prompt: not valid UTF-8".into()))?)
        }
        Some(other) => {
            return Err(bad(format!(
                "prompt: expected a string, got {}",
                value_kind(other)
            )))
        }
    };
    if given.as_deref().is_some_and(|p| p.trim().is_empty()) {
        return Err(bad("prompt: must not be empty".into()));
    }
    let prompt = given
        .or_else(|| episode.as_ref().map(|e| e.prompt.clone()))
        .or_else(|| st.cfg.default_prompt.clone())
        .ok_or_else(|| {
            bad("prompt: missing, and the server has no --openpi-default-prompt".into())
        })?;
    st.core.check_prompt("prompt", &prompt)?;
    let stale = match episode {
        Some(e) => e.prompt != prompt || (client_key.is_some() && e.client_key != client_key),
        None => true,
    };
    if stale {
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
        *episode = Some(Episode {
            session_id: s.session_id,
            prompt,
            client_key,
        });
    }
    let session_id = episode
        .as_ref()
        .map(|e| e.session_id.clone())
        .unwrap_or_default();
    let cameras = st.core.model_info().spec.observation.cameras.clone();
    let obs = observation(map, &st.cfg.keys, &cameras)?;
    let infer_start = Instant::now();
    let chunk = st.core.act(tenant, &session_id, obs, None).await?;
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
    Ok(Value::Map(vec![
        (
            Value::from("actions"),
            mpn::encode_f32(&[chunk.horizon, chunk.action_dim], &chunk.actions),
        ),
        (Value::from("server_timing"), Value::Map(server_timing)),
        (
            Value::from("policy_timing"),
            Value::Map(vec![(
                Value::from("infer_ms"),
                Value::from(millis(chunk.compute.total())),
            )]),
        ),
    ]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn u8_array(shape: &[usize], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    #[test]
    fn aloha_chw_images_are_transposed() {
        // 3 x 1 x 2 CHW: channel planes [1,2], [3,4], [5,6].
        let v = u8_array(&[3, 1, 2], vec![1, 2, 3, 4, 5, 6]);
        match image("images.cam_high", &v, true).unwrap() {
            WireImageData::Raw {
                height,
                width,
                channels,
                data,
            } => {
                assert_eq!((height, width, channels), (1, 2, 3));
                assert_eq!(data, vec![1, 3, 5, 2, 4, 6]);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn presets_map_keys_and_name_missing_ones() {
        let keys = KeyMap::preset("droid", 2).unwrap();
        let cams = vec!["front".to_string(), "wrist".to_string()];
        let img = u8_array(&[4, 4, 3], vec![0; 48]);
        let map = vec![
            (
                Value::from("observation/exterior_image_1_left"),
                img.clone(),
            ),
            (Value::from("observation/wrist_image_left"), img),
            (
                Value::from("observation/joint_position"),
                mpn::encode_f32(&[7], &[1.0; 7]),
            ),
            (
                Value::from("observation/gripper_position"),
                mpn::encode_f32(&[1], &[0.5]),
            ),
        ];
        let o = observation(&map, &keys, &cams).unwrap();
        assert_eq!(o.state.len(), 8);
        assert_eq!(o.images[1].camera, "wrist");
        let e = observation(&map[1..], &keys, &cams).unwrap_err();
        assert!(
            e.to_string()
                .contains("observation/exterior_image_1_left: missing"),
            "{e}"
        );
        assert!(KeyMap::preset("robomimic", 2).is_err());
    }

    #[test]
    fn custom_key_maps_parse_and_name_their_mistakes() {
        let cams = vec!["front".to_string(), "wrist".to_string()];
        let k = KeyMap::parse(
            "front=images.cam_high:chw, wrist=obs/wrist, state=joints+gripper",
            &cams,
        )
        .unwrap();
        assert_eq!(k.cameras[0].path, vec!["images", "cam_high"]);
        assert!(k.cameras[0].chw && !k.cameras[1].chw);
        assert_eq!(k.state, vec!["joints", "gripper"]);
        assert!(KeyMap::parse("front=a,state=s", &cams)
            .unwrap_err()
            .contains("`wrist` is not mapped"));
        assert!(KeyMap::parse("front=a,wrist=b", &cams)
            .unwrap_err()
            .contains("state"));
        assert!(KeyMap::parse("side=a,front=a,wrist=b,state=s", &cams)
            .unwrap_err()
            .contains("`side`"));
        assert!(KeyMap::parse("front", &cams)
            .unwrap_err()
            .contains("NAME=KEY"));
    }
}
