//! End-to-end tests of `adawam serve` over real sockets on 127.0.0.1, with a
//! real gRPC client (tonic) and a real HTTP client (reqwest).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::Duration;

use adawam_proto::v1 as pb;
use adawam_proto::v1::policy_service_client::PolicyServiceClient;
use adawam_wire::msgpack_numpy as mpn;
use base64::Engine;
use common::{metric, raw_image, Server};
use rmpv::Value;
use serde_json::{json, Value as Json};

const TASK: &str = "put the red cube in the basket";

fn act_body(fill: u8) -> Json {
    json!({"images": {"front": raw_image(64, 64, 3, fill), "wrist": raw_image(64, 64, 3, fill / 2)}, "state": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]})
}

fn pb_observation(fill: u8) -> pb::Observation {
    let img = |cam: &str, f: u8| pb::Image {
        camera: cam.into(),
        data: Some(pb::image::Data::Raw(pb::RawImage {
            height: 64,
            width: 64,
            channels: 3,
            data: vec![f; 64 * 64 * 3],
        })),
    };
    pb::Observation {
        images: vec![img("front", fill), img("wrist", fill / 2)],
        state: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8],
        client_timestamp: Some(1.5),
        prefix_actions: vec![],
        inference_delay: None,
    }
}

struct Http {
    c: reqwest::Client,
    base: String,
}

impl Http {
    fn new(s: &Server) -> Http {
        Http {
            c: reqwest::Client::new(),
            base: s.http.clone(),
        }
    }

    async fn post(&self, path: &str, body: &Json) -> (u16, Json) {
        let r = self
            .c
            .post(format!("{}{path}", self.base))
            .json(body)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        (
            status,
            serde_json::from_str(&text).unwrap_or(Json::String(text)),
        )
    }

    async fn raw(
        &self,
        path: &str,
        content_type: &str,
        body: Vec<u8>,
    ) -> (u16, reqwest::header::HeaderMap, Vec<u8>) {
        let r = self
            .c
            .post(format!("{}{path}", self.base))
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let headers = r.headers().clone();
        (status, headers, r.bytes().await.unwrap().to_vec())
    }

    async fn get(&self, path: &str) -> (u16, Json) {
        let r = self
            .c
            .get(format!("{}{path}", self.base))
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        (
            status,
            serde_json::from_str(&text).unwrap_or(Json::String(text)),
        )
    }

    async fn create(&self, task: &str, mode: &str, seed: u64) -> String {
        let (s, b) = self
            .post(
                "/v1/sessions",
                &json!({"task": task, "mode": mode, "seed": seed}),
            )
            .await;
        assert_eq!(s, 201, "{b}");
        b["session_id"].as_str().unwrap().to_string()
    }

    async fn metrics(&self) -> String {
        self.c
            .get(format!("{}/metrics", self.base))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }
}

/// Sends one step of session `id` in a task of its own, and reports
/// `(name, status)` on `tx` when it is answered: for tests of answer order.
fn spawn_act(
    h: &std::sync::Arc<Http>,
    id: String,
    name: &'static str,
    tx: &tokio::sync::mpsc::UnboundedSender<(&'static str, u16)>,
) {
    let (h, tx) = (std::sync::Arc::clone(h), tx.clone());
    tokio::spawn(async move {
        let (st, _) = h
            .post(&format!("/v1/sessions/{id}/act"), &act_body(5))
            .await;
        let _ = tx.send((name, st));
    });
}

/// One gRPC step of session `id`, without a step number.
async fn grpc_act(
    c: &mut PolicyServiceClient<tonic::transport::Channel>,
    id: &str,
    obs: pb::Observation,
) -> Result<tonic::Response<pb::ActionChunk>, tonic::Status> {
    c.act(pb::ActRequest {
        step: None,
        session_id: id.to_string(),
        observation: Some(obs),
    })
    .await
}

/// The msgpack form of `act_body(fill)`, with `extra` keys.
fn msgpack_act(fill: u8, extra: Vec<(Value, Value)>) -> Value {
    let img = |f: u8| mpn::encode_u8(&[64, 64, 3], vec![f; 64 * 64 * 3]);
    let mut m = vec![
        (
            Value::from("images"),
            Value::Map(vec![
                (Value::from("front"), img(fill)),
                (Value::from("wrist"), img(fill / 2)),
            ]),
        ),
        (
            Value::from("state"),
            mpn::encode_f32(&[8], &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]),
        ),
    ];
    m.extend(extra);
    Value::Map(m)
}

fn actions(b: &Json) -> Vec<f32> {
    b["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn http_session_lifecycle() {
    let s = Server::start(&[]);
    let h = Http::new(&s);
    assert_eq!(h.get("/healthz").await.0, 200);
    assert_eq!(h.get("/readyz").await.0, 200);
    let (st, model) = h.get("/v1/model").await;
    assert_eq!(st, 200);
    assert_eq!(model["cameras"], json!(["front", "wrist"]));
    assert_eq!(
        (model["chunk_len"].as_u64(), model["action_dim"].as_u64()),
        (Some(16), Some(7))
    );

    let id = h.create(TASK, "forced:tr=1,vr=1", 7).await;
    let (st, c) = h
        .post(&format!("/v1/sessions/{id}/act"), &act_body(90))
        .await;
    assert_eq!(st, 200, "{c}");
    assert_eq!(
        (
            c["step"].as_u64(),
            c["horizon"].as_u64(),
            c["action_dim"].as_u64()
        ),
        (Some(0), Some(16), Some(7))
    );
    assert_eq!(c["router"]["visual"], true);
    assert!(
        c["router"]["input_novelty"]
            .as_f64()
            .is_some_and(|n| n > 0.0),
        "{c}"
    );
    assert!(actions(&c).iter().all(|v| v.is_finite()));
    assert!(c["compute_ms"]["video_dit"].as_f64().unwrap() > 0.0);
    let first = actions(&c);
    let (_, c2) = h
        .post(&format!("/v1/sessions/{id}/act"), &act_body(90))
        .await;
    assert_eq!(c2["step"], 1);
    let (st, sess) = h.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(
        (st, sess["step"].as_u64(), sess["history_frames"].as_u64()),
        (200, Some(2), Some(2))
    );

    let (st, sess) = h
        .post(&format!("/v1/sessions/{id}/reset"), &json!({}))
        .await;
    assert_eq!(
        (st, sess["step"].as_u64(), sess["subtask"].as_str()),
        (200, Some(0), Some(TASK))
    );
    let (_, again) = h
        .post(&format!("/v1/sessions/{id}/act"), &act_body(90))
        .await;
    assert_eq!(
        actions(&again),
        first,
        "a reset episode replays the first chunk"
    );

    let r =
        h.c.delete(format!("{}/v1/sessions/{id}", h.base))
            .send()
            .await
            .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    assert_eq!(h.get(&format!("/v1/sessions/{id}")).await.0, 404);

    // msgpack in, msgpack out, with numpy arrays.
    let id = h.create(TASK, "action_only", 1).await;
    let img = |fill: u8| {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(vec![fill; 64 * 64 * 3]),
            ),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(vec![64.into(), 64.into(), 3.into()]),
            ),
        ])
    };
    let body = Value::Map(vec![
        (
            Value::from("images"),
            Value::Map(vec![
                (Value::from("front"), img(90)),
                (Value::from("wrist"), img(45)),
            ]),
        ),
        (
            Value::from("state"),
            mpn::encode_f32(&[8], &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]),
        ),
    ]);
    let (st, headers, bytes) = h
        .raw(
            &format!("/v1/sessions/{id}/act"),
            "application/msgpack",
            mpn::to_bytes(&body),
        )
        .await;
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&bytes));
    assert_eq!(headers["content-type"], "application/msgpack");
    let v = mpn::from_bytes(&bytes).unwrap();
    let acts = mpn::get(mpn::as_map(&v).unwrap(), "actions").unwrap();
    let arr = mpn::decode("actions", acts).unwrap();
    assert_eq!(arr.shape, vec![16, 7]);
    assert!(arr.to_f32("actions").unwrap().iter().all(|x| x.is_finite()));

    let (st, doc) = h.get("/openapi.json").await;
    assert_eq!(st, 200);
    for path in [
        "/v1/sessions",
        "/v1/sessions/{id}/act",
        "/v1/sessions/{id}",
        "/v1/sessions/{id}/reset",
        "/v1/model",
        "/healthz",
        "/readyz",
        "/metrics",
    ] {
        assert!(
            doc["paths"][path].is_object(),
            "{path} missing from the OpenAPI document"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_session_lifecycle_health_and_stream() {
    let s = Server::start(&[]);
    let mut c = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let channel = tonic::transport::Channel::from_shared(s.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let st = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "adawam.v1.PolicyService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        st.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    let info = c
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.observation.unwrap().cameras, vec!["front", "wrist"]);
    assert_eq!(info.action.unwrap().chunk_len, 16);

    let sess = c
        .create_session(pb::CreateSessionRequest {
            task: TASK.into(),
            mode: pb::Mode::Forced as i32,
            forced: Some(pb::ForcedBits {
                text: false,
                visual: true,
            }),
            seed: 3,
            options: Some(pb::SessionOptions {
                return_dreams: true,
            }),
        })
        .await
        .unwrap()
        .into_inner();
    let id = sess.session_id.clone();
    let chunk = c
        .act(pb::ActRequest {
            step: None,
            session_id: id.clone(),
            observation: Some(pb_observation(80)),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (
            chunk.step,
            chunk.horizon,
            chunk.action_dim,
            chunk.actions.len()
        ),
        (0, 16, 7, 112)
    );
    assert!(chunk.router.unwrap().visual);
    assert_eq!(chunk.client_timestamp, Some(1.5));
    assert_eq!(chunk.dreams.len(), 4, "2 future frames x 2 cameras");
    assert!(chunk.dreams[0].png.starts_with(b"\x89PNG"));

    // ActStream: three observations on one stream, answered in order.
    let reqs: Vec<pb::ActRequest> = (0..3)
        .map(|i| pb::ActRequest {
            step: None,
            session_id: id.clone(),
            observation: Some(pb_observation(80 + i)),
        })
        .collect();
    let mut stream = c
        .act_stream(futures::stream::iter(reqs))
        .await
        .unwrap()
        .into_inner();
    let mut steps = Vec::new();
    while let Some(ch) = stream.message().await.unwrap() {
        steps.push(ch.step);
    }
    assert_eq!(steps, vec![1, 2, 3]);
    let got = c
        .get_session(pb::GetSessionRequest {
            session_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.step, 4);
    let reset = c
        .reset_session(pb::ResetSessionRequest {
            session_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reset.step, 0);
    c.close_session(pb::CloseSessionRequest {
        session_id: id.clone(),
    })
    .await
    .unwrap();
    let e = c
        .get_session(pb::GetSessionRequest { session_id: id })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
}

#[tokio::test(flavor = "multi_thread")]
async fn concurrent_sessions_match_one_at_a_time_and_batch_the_router() {
    let s = Server::start(&["--max-wait-us", "3000"]);
    let h = std::sync::Arc::new(Http::new(&s));
    let modes = [
        "adaptive",
        "action_only",
        "forced:tr=0,vr=1",
        "forced:tr=1,vr=0",
    ];
    let n = 32;
    let steps = 2;
    // One at a time.
    let mut sequential = Vec::new();
    for i in 0..n {
        let id = h.create(TASK, modes[i % 4], i as u64).await;
        let mut per = Vec::new();
        for k in 0..steps {
            let (st, c) = h
                .post(
                    &format!("/v1/sessions/{id}/act"),
                    &act_body((i * 5 + k) as u8),
                )
                .await;
            assert_eq!(st, 200, "{c}");
            per.push(actions(&c));
        }
        sequential.push(per);
    }
    let before = h.metrics().await;
    // All 32 at once, same seeds and observations.
    let mut tasks = Vec::new();
    for i in 0..n {
        let h = std::sync::Arc::clone(&h);
        tasks.push(tokio::spawn(async move {
            let id = h.create(TASK, modes[i % 4], i as u64).await;
            let mut per = Vec::new();
            for k in 0..steps {
                let (st, c) = h
                    .post(
                        &format!("/v1/sessions/{id}/act"),
                        &act_body((i * 5 + k) as u8),
                    )
                    .await;
                assert_eq!(st, 200, "{c}");
                per.push(actions(&c));
            }
            per
        }));
    }
    for (i, t) in tasks.into_iter().enumerate() {
        let per = t.await.unwrap();
        for k in 0..steps {
            let d = per[k]
                .iter()
                .zip(&sequential[i][k])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                d <= 1e-4,
                "session {i} step {k}: concurrent and sequential differ by {d}"
            );
        }
    }
    let after = h.metrics().await;
    let batches = metric(&after, "adawam_batch_size_count{stage=\"perceive\"}")
        - metric(&before, "adawam_batch_size_count{stage=\"perceive\"}");
    let rows = metric(&after, "adawam_batch_size_sum{stage=\"perceive\"}")
        - metric(&before, "adawam_batch_size_sum{stage=\"perceive\"}");
    assert_eq!(rows as usize, n * steps);
    assert!(
        rows / batches > 1.5,
        "router batches under concurrency average {} rows",
        rows / batches
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn the_video_dit_runs_only_for_vr_sessions() {
    let s = Server::start(&[]);
    let h = Http::new(&s);
    let before = metric(
        &h.metrics().await,
        "adawam_module_samples_total{module=\"video_dit\"}",
    );
    let mut vr = Vec::new();
    let mut plain = Vec::new();
    for i in 0..3 {
        vr.push(h.create(TASK, "forced:tr=0,vr=1", i).await);
        plain.push(h.create(TASK, "action_only", i).await);
    }
    for _ in 0..2 {
        for id in vr.iter().chain(&plain) {
            let (st, c) = h
                .post(&format!("/v1/sessions/{id}/act"), &act_body(60))
                .await;
            assert_eq!(st, 200);
            let is_vr = vr.contains(id);
            assert_eq!(c["router"]["visual"], is_vr);
            assert_eq!(c["compute_ms"]["video_dit"].as_f64().unwrap() > 0.0, is_vr);
        }
    }
    let after = metric(
        &h.metrics().await,
        "adawam_module_samples_total{module=\"video_dit\"}",
    );
    assert_eq!(
        after - before,
        6.0,
        "exactly the 6 VR chunks went through the VideoDiT"
    );
}

/// Sends `body` as the raw protobuf payload of a unary call and returns the error status.
async fn raw_grpc(addr: &str, path: &'static str, body: Vec<u8>) -> tonic::Status {
    use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
    #[derive(Clone, Default)]
    struct RawCodec;
    struct RawEncoder;
    struct RawDecoder;
    impl Encoder for RawEncoder {
        type Item = Vec<u8>;
        type Error = tonic::Status;
        fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
            use bytes::BufMut;
            dst.put_slice(&item);
            Ok(())
        }
    }
    impl Decoder for RawDecoder {
        type Item = Vec<u8>;
        type Error = tonic::Status;
        fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
            use bytes::Buf;
            let n = src.remaining();
            Ok(Some(src.copy_to_bytes(n).to_vec()))
        }
    }
    impl Codec for RawCodec {
        type Encode = Vec<u8>;
        type Decode = Vec<u8>;
        type Encoder = RawEncoder;
        type Decoder = RawDecoder;
        fn encoder(&mut self) -> RawEncoder {
            RawEncoder
        }
        fn decoder(&mut self) -> RawDecoder {
            RawDecoder
        }
    }
    let channel = tonic::transport::Channel::from_shared(addr.to_string())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.unwrap();
    grpc.unary(
        tonic::Request::new(body),
        tonic::codegen::http::uri::PathAndQuery::from_static(path),
        RawCodec,
    )
    .await
    .unwrap_err()
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_inputs_get_specific_errors_and_leave_sessions_intact() {
    let s = Server::start(&["--no-resize", "--max-body-bytes", "300000"]);
    let h = Http::new(&s);
    let id = h.create(TASK, "forced:tr=1,vr=1", 5).await;
    let (st, _) = h
        .post(&format!("/v1/sessions/{id}/act"), &act_body(10))
        .await;
    assert_eq!(st, 200);
    let snapshot = h.get(&format!("/v1/sessions/{id}")).await.1;
    let act = format!("/v1/sessions/{id}/act");

    let with = |f: &dyn Fn(&mut Json)| {
        let mut b = act_body(10);
        f(&mut b);
        b
    };
    let json_cases: Vec<(String, Json, u16, &str)> = vec![
        (
            act.clone(),
            with(&|b| b["images"]["front"] = raw_image(32, 64, 3, 1)),
            400,
            "observation.images.front: image is 32x64",
        ),
        (
            act.clone(),
            with(&|b| b["images"]["front"] = raw_image(64, 64, 4, 1)),
            400,
            "image has 4 channels",
        ),
        (
            act.clone(),
            with(&|b| {
                b["images"]["front"] =
                    json!(base64::engine::general_purpose::STANDARD.encode(b"not an image"))
            }),
            400,
            "observation.images.front: cannot decode",
        ),
        (
            act.clone(),
            with(&|b| b["images"]["front"] = json!("%%%not base64%%%")),
            400,
            "images.front: not valid base64",
        ),
        (
            act.clone(),
            with(&|b| {
                b["images"].as_object_mut().unwrap().remove("wrist");
            }),
            400,
            "missing camera `wrist`",
        ),
        (
            act.clone(),
            with(&|b| b["images"]["side"] = raw_image(64, 64, 3, 1)),
            400,
            "unknown camera `side`",
        ),
        (
            act.clone(),
            with(&|b| b["state"] = json!([1.0, 2.0, 3.0])),
            400,
            "observation.state: has 3 values, the model expects 8",
        ),
        (
            act.clone(),
            with(&|b| b["images"]["front"]["shape"] = json!([64, 64])),
            400,
            "images.front.shape",
        ),
        (
            act.clone(),
            with(&|b| b["images"]["front"]["shape"] = json!([64, 64, 2])),
            400,
            "observation.images.front",
        ),
        (
            act.clone(),
            with(&|b| b["extra"] = json!(1)),
            400,
            "unknown field `extra`",
        ),
        (
            act.clone(),
            with(&|b| b["state"] = json!("fast")),
            400,
            "state",
        ),
        (
            "/v1/sessions/nope/act".into(),
            act_body(10),
            404,
            "session `nope` not found",
        ),
        (
            "/v1/sessions".into(),
            json!({"task": "   "}),
            400,
            "task: must not be empty",
        ),
        (
            "/v1/sessions".into(),
            json!({"task": TASK, "mode": "sometimes"}),
            400,
            "mode `sometimes`",
        ),
        (
            "/v1/sessions".into(),
            json!({"mode": "adaptive"}),
            400,
            "missing field `task`",
        ),
    ];
    let n_json = json_cases.len();
    for (path, body, status, want) in json_cases {
        let (st, b) = h.post(&path, &body).await;
        let msg = b["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .to_string();
        assert_eq!(st, status, "{path}: {b}");
        assert!(msg.contains(want), "expected `{want}` in `{msg}`");
        assert_eq!(
            h.get(&format!("/v1/sessions/{id}")).await.1["step"],
            snapshot["step"],
            "state unchanged after `{want}`"
        );
    }
    // Bodies that are not JSON at all.
    let raw_cases: Vec<(&str, Vec<u8>, u16, &str)> = vec![
        (
            "text/plain",
            b"hello".to_vec(),
            415,
            "UNSUPPORTED_MEDIA_TYPE",
        ),
        (
            "application/json",
            b"{\"images\": ".to_vec(),
            400,
            "EOF while parsing",
        ),
        (
            "application/msgpack",
            vec![0xc1, 0x00],
            400,
            "malformed msgpack",
        ),
        (
            "application/msgpack",
            mpn::to_bytes(&Value::Map(vec![
                (
                    Value::from("images"),
                    Value::Map(vec![(
                        Value::from("front"),
                        mpn::encode_f32(&[64, 64, 3], &vec![0.5; 64 * 64 * 3]),
                    )]),
                ),
                (Value::from("state"), mpn::encode_f32(&[8], &[0.0; 8])),
            ])),
            400,
            "expected uint8",
        ),
        (
            "application/msgpack",
            mpn::to_bytes(&Value::Map(vec![
                (Value::from("images"), Value::Map(vec![])),
                (
                    Value::from("state"),
                    mpn::encode_f32(&[8], &[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]),
                ),
            ])),
            400,
            "missing camera",
        ),
        (
            "application/json",
            vec![b'x'; 400_000],
            413,
            "larger than the limit of 300000 bytes (--max-body-bytes)",
        ),
    ];
    let n_raw = raw_cases.len();
    for (ct, body, status, want) in raw_cases {
        let (st, headers, bytes) = h.raw(&act, ct, body).await;
        let text = String::from_utf8_lossy(&bytes).to_string();
        assert_eq!(st, status, "{ct}: {text}");
        if st == 413 {
            // The unread body makes the connection unusable: the server says so.
            assert_eq!(
                headers.get("connection").map(|v| v.as_bytes()),
                Some(&b"close"[..])
            );
        }
        assert!(
            text.to_lowercase().contains(&want.to_lowercase()),
            "expected `{want}` in `{text}`"
        );
        let step = h.get(&format!("/v1/sessions/{id}")).await.1["step"].clone();
        assert_eq!(step, snapshot["step"], "state unchanged after `{want}`");
    }
    // NaN and infinity need a binary format: msgpack and gRPC.
    for bad in [f32::NAN, f32::INFINITY] {
        let mut state = [0.0f32; 8];
        state[2] = bad;
        let front = mpn::encode_u8(&[64, 64, 3], vec![3; 64 * 64 * 3]);
        let m = Value::Map(vec![
            (
                Value::from("images"),
                Value::Map(vec![
                    (Value::from("front"), front.clone()),
                    (Value::from("wrist"), front),
                ]),
            ),
            (Value::from("state"), mpn::encode_f32(&[8], &state)),
        ]);
        let (st, _, bytes) = h.raw(&act, "application/msgpack", mpn::to_bytes(&m)).await;
        let v = mpn::from_bytes(&bytes).unwrap();
        let msg = format!("{v}");
        assert_eq!(st, 400, "{msg}");
        assert!(
            msg.contains("observation.state[2]") && msg.contains("not finite"),
            "{msg}"
        );
    }

    // gRPC.
    let mut c = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let grpc_act = |obs: Option<pb::Observation>, sid: &str| pb::ActRequest {
        step: None,
        session_id: sid.to_string(),
        observation: obs,
    };
    let mut nan = pb_observation(10);
    nan.state[0] = f32::NAN;
    let mut inf = pb_observation(10);
    inf.state[7] = f32::NEG_INFINITY;
    let mut small = pb_observation(10);
    small.images[1].data = Some(pb::image::Data::Raw(pb::RawImage {
        height: 8,
        width: 8,
        channels: 3,
        data: vec![0; 192],
    }));
    let mut empty_image = pb_observation(10);
    empty_image.images[0].data = None;
    let mut junk = pb_observation(10);
    junk.images[0].data = Some(pb::image::Data::Encoded(b"\x89PNG garbage".to_vec()));
    let grpc_cases: Vec<(pb::ActRequest, tonic::Code, &str)> = vec![
        (
            grpc_act(Some(nan), &id),
            tonic::Code::InvalidArgument,
            "observation.state[0]",
        ),
        (
            grpc_act(Some(inf), &id),
            tonic::Code::InvalidArgument,
            "observation.state[7]",
        ),
        (
            grpc_act(Some(small), &id),
            tonic::Code::InvalidArgument,
            "observation.images.wrist: image is 8x8",
        ),
        (
            grpc_act(Some(empty_image), &id),
            tonic::Code::InvalidArgument,
            "set `encoded` or `raw`",
        ),
        (
            grpc_act(Some(junk), &id),
            tonic::Code::InvalidArgument,
            "observation.images.front: cannot decode",
        ),
        (
            grpc_act(None, &id),
            tonic::Code::InvalidArgument,
            "observation: required",
        ),
        (
            grpc_act(Some(pb_observation(10)), "closed-or-unknown"),
            tonic::Code::NotFound,
            "not found",
        ),
    ];
    let n_grpc = grpc_cases.len();
    for (req, code, want) in grpc_cases {
        let e = c.act(req).await.unwrap_err();
        assert_eq!(e.code(), code, "{}", e.message());
        assert!(
            e.message().contains(want),
            "expected `{want}` in `{}`",
            e.message()
        );
        let step = h.get(&format!("/v1/sessions/{id}")).await.1["step"].clone();
        assert_eq!(step, snapshot["step"], "state unchanged after `{want}`");
    }
    // Bytes that are not an ActRequest at all (field 1 claims 100 bytes, 3 follow).
    let e = raw_grpc(
        &s.grpc,
        "/adawam.v1.PolicyService/Act",
        vec![0x0a, 0x64, 1, 2, 3],
    )
    .await;
    assert_eq!(
        e.code(),
        tonic::Code::Internal,
        "gRPC maps request parse errors to INTERNAL"
    );
    assert!(
        e.message().contains("failed to decode Protobuf message"),
        "{}",
        e.message()
    );
    assert_eq!(
        h.get(&format!("/v1/sessions/{id}")).await.1["step"],
        snapshot["step"]
    );
    let e = c
        .create_session(pb::CreateSessionRequest {
            task: TASK.into(),
            mode: pb::Mode::Forced as i32,
            forced: None,
            seed: 0,
            options: None,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("forced"));
    let e = c
        .create_session(pb::CreateSessionRequest {
            task: String::new(),
            mode: 0,
            forced: None,
            seed: 0,
            options: None,
        })
        .await
        .unwrap_err();
    assert!(
        e.message().contains("task: must not be empty"),
        "{}",
        e.message()
    );
    // A closed session is gone on both APIs.
    let closed = h.create(TASK, "action_only", 0).await;
    assert_eq!(
        h.c.delete(format!("{}/v1/sessions/{closed}", h.base))
            .send()
            .await
            .unwrap()
            .status(),
        204
    );
    assert_eq!(
        h.post(&format!("/v1/sessions/{closed}/act"), &act_body(1))
            .await
            .0,
        404
    );
    assert_eq!(
        c.act(grpc_act(Some(pb_observation(1)), &closed))
            .await
            .unwrap_err()
            .code(),
        tonic::Code::NotFound
    );

    // Two concurrent steps on one session: one succeeds, the other is refused, never reordered.
    let mut conflicts = 0;
    for _ in 0..5 {
        let body = act_body(10);
        let a = h.post(&act, &body);
        let b = h.post(&act, &body);
        let ((sa, _), (sb, bb)) = tokio::join!(a, b);
        let codes = [sa, sb];
        assert!(codes.contains(&200), "{codes:?}");
        if codes.contains(&409) {
            conflicts += 1;
            if sb == 409 {
                assert!(
                    bb["error"]["message"]
                        .as_str()
                        .unwrap()
                        .contains("already has a step in flight"),
                    "{bb}"
                );
            }
        }
    }
    assert!(conflicts > 0, "no 409 in 5 tries of two concurrent steps");
    assert!(n_json + n_raw + n_grpc + 2 + 3 + 1 >= 20);

    // The session is still usable and its step count only moved with the good steps.
    let (st, c1) = h.post(&act, &act_body(10)).await;
    assert_eq!(st, 200, "{c1}");
    assert_eq!(h.get("/readyz").await.0, 200, "the server goes on serving");
}

#[tokio::test(flavor = "multi_thread")]
async fn expired_sessions_deadlines_and_full_queues() {
    let s = Server::start(&[
        "--session-ttl-secs",
        "1",
        "--queue-capacity",
        "1",
        "--max-batch",
        "1",
    ]);
    let h = std::sync::Arc::new(Http::new(&s));
    let id = h.create(TASK, "action_only", 0).await;
    tokio::time::sleep(Duration::from_millis(1600)).await;
    let (st, b) = h
        .post(&format!("/v1/sessions/{id}/act"), &act_body(1))
        .await;
    assert_eq!(st, 404, "{b}");

    // A deadline of 0 ms cannot be met.
    let id = h.create(TASK, "always_visual", 0).await;
    let r =
        h.c.post(format!("{}/v1/sessions/{id}/act", h.base))
            .header("x-timeout-ms", "0")
            .json(&act_body(1))
            .send()
            .await
            .unwrap();
    assert_eq!(r.status().as_u16(), 504);
    assert_eq!(
        h.get(&format!("/v1/sessions/{id}")).await.1["step"],
        0,
        "dropped work changes nothing"
    );

    // Many sessions at once against a queue of one: some are refused with Retry-After.
    // (Creating a session also takes a queue slot, which the dropped step
    // above may still hold for a moment: wait for it to drain first.)
    for _ in 0..500 {
        if metric(&h.metrics().await, "adawam_queue_depth") == 0.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let mut ids = Vec::new();
    for i in 0..24 {
        ids.push(h.create(TASK, "always_visual", i).await);
    }
    let mut tasks = Vec::new();
    for id in ids {
        let h = std::sync::Arc::clone(&h);
        tasks.push(tokio::spawn(async move {
            let r =
                h.c.post(format!("{}/v1/sessions/{id}/act", h.base))
                    .json(&act_body(1))
                    .send()
                    .await
                    .unwrap();
            (
                r.status().as_u16(),
                r.headers().get("retry-after").is_some(),
            )
        }));
    }
    let mut ok = 0;
    let mut refused = 0;
    for t in tasks {
        match t.await.unwrap() {
            (200, _) => ok += 1,
            (429, true) => refused += 1,
            other => panic!("unexpected {other:?}"),
        }
    }
    assert!(ok > 0 && refused > 0, "ok {ok}, refused {refused}");
}

#[tokio::test(flavor = "multi_thread")]
async fn grpcurl_works_through_reflection_without_a_proto_file() {
    let s = Server::start(&[]);
    let addr = s.grpc.trim_start_matches("http://").to_string();
    let run = |args: Vec<String>| {
        let out = std::process::Command::new("grpcurl")
            .args(args)
            .output()
            .expect("grpcurl is installed by scripts/env.sh (scripts/requirements.txt)");
        assert!(
            out.status.success(),
            "grpcurl failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let list = tokio::task::spawn_blocking({
        let addr = addr.clone();
        move || run(vec!["-plaintext".into(), addr, "list".into()])
    })
    .await
    .unwrap();
    assert!(
        list.contains("adawam.v1.PolicyService") && list.contains("grpc.health.v1.Health"),
        "{list}"
    );
    let created = tokio::task::spawn_blocking(move || {
        run(vec![
            "-plaintext".into(),
            "-d".into(),
            format!(r#"{{"task": "{TASK}", "mode": "MODE_ACTION_ONLY", "seed": 2}}"#),
            addr,
            "adawam.v1.PolicyService/CreateSession".into(),
        ])
    })
    .await
    .unwrap();
    let v: Json = serde_json::from_str(&created).unwrap();
    assert_eq!(v["mode"], "MODE_ACTION_ONLY");
    assert_eq!(v["task"], TASK);
}

#[tokio::test(flavor = "multi_thread")]
async fn action_only_rows_are_answered_before_the_video_dit_pass() {
    // Two requests at once. Whether they share a stage-1 batch (the long
    // batching window applies once a batch has had company) or not (the
    // action-only one then arrives during the VideoDiT pass, or is queued
    // before it), the action-only chunk must come back before the <VR> row's
    // pass ends. This checks an order, not a duration.
    let s = Server::start(&["--max-wait-us", "200000"]);
    let h = std::sync::Arc::new(Http::new(&s));
    for round in 0..3 {
        let vr = h.create(TASK, "always_visual", round).await;
        let plain = h.create(TASK, "action_only", round).await;
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        for (id, name) in [(vr, "visual"), (plain, "action_only")] {
            spawn_act(&h, id, name, &tx);
        }
        let first = rx.recv().await.unwrap();
        let second = rx.recv().await.unwrap();
        assert_eq!((first.1, second.1), (200, 200));
        assert_eq!(
            first.0, "action_only",
            "round {round}: the action-only chunk waited for the VideoDiT"
        );
    }
}

/// Against a model whose VideoDiT takes 400 flow steps (the embedded weights,
/// a longer sampler, so one pass is long), served with `flags`: starts a
/// `<VR>` step, sends an action-only step while its pass runs, and returns
/// which chunk came back first and the preemption count.
async fn first_answer_during_a_long_video_dit_pass(flags: &[&str]) -> (&'static str, f64) {
    let dir = common::slow_video_model(400);
    let mut args = vec!["--model-dir", dir.path().to_str().unwrap()];
    args.extend_from_slice(flags);
    let s = Server::start(&args);
    let h = std::sync::Arc::new(Http::new(&s));
    let vr = h.create(TASK, "always_visual", 1).await;
    let plain = h.create(TASK, "action_only", 1).await;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    spawn_act(&h, vr, "visual", &tx);
    // Let the VideoDiT pass start (its perceive stage is a few ms).
    tokio::time::sleep(Duration::from_millis(150)).await;
    spawn_act(&h, plain, "action_only", &tx);
    let first = rx.recv().await.unwrap();
    let second = rx.recv().await.unwrap();
    assert_eq!((first.1, second.1), (200, 200));
    let preemptions = metric(&h.metrics().await, "adawam_video_dit_preemptions_total");
    (first.0, preemptions)
}

#[tokio::test(flavor = "multi_thread")]
async fn action_only_requests_run_between_the_flow_steps_of_a_long_video_dit_pass() {
    // The action-only request must be answered before the pass ends: the
    // scheduler preempts the pass between flow steps. This checks an order,
    // not a duration.
    let (first, preemptions) = first_answer_during_a_long_video_dit_pass(&[]).await;
    assert_eq!(
        first, "action_only",
        "the action-only chunk waited for the whole VideoDiT pass"
    );
    assert!(preemptions >= 1.0);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_video_yield_share_of_zero_turns_the_preemption_off() {
    // With `--video-yield-share 0` the pass may give no time away, so the
    // action-only request is answered only after the dream.
    let (first, preemptions) =
        first_answer_during_a_long_video_dit_pass(&["--video-yield-share", "0"]).await;
    assert_eq!(first, "visual", "the pass yielded with a share of 0");
    assert_eq!(preemptions, 0.0);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_lone_robot_does_not_wait_out_the_batching_window() {
    // A 2 s batching window. It applies only after a batch that had company,
    // so a robot that is alone gets its batch at once instead of waiting 2 s
    // for every chunk. The margin is a second, not a measured speed.
    let s = Server::start(&["--max-wait-us", "2000000"]);
    let h = Http::new(&s);
    let id = h.create(TASK, "action_only", 3).await;
    let mut queue_ms = Vec::new();
    for k in 0..3u8 {
        let (st, c) = h
            .post(&format!("/v1/sessions/{id}/act"), &act_body(k * 9))
            .await;
        assert_eq!(st, 200, "{c}");
        queue_ms.push(c["queue_ms"].as_f64().unwrap());
    }
    assert!(
        queue_ms.iter().all(|&q| q < 1000.0),
        "a lone robot waited out the window: {queue_ms:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zero_size_images_are_refused_on_every_api_naming_the_camera() {
    // The default server resizes images; a 0-row or 0-column image used to be
    // "resized" into a real step.
    let s = Server::start(&[]);
    let h = Http::new(&s);
    let id = h.create(TASK, "action_only", 3).await;
    let act = format!("/v1/sessions/{id}/act");
    let step = |b: Json| b["step"].clone();
    let before = step(h.get(&format!("/v1/sessions/{id}")).await.1);
    let check = |what: &str, text: &str| {
        assert!(
            text.contains("observation.images.front") && text.contains("at least one row"),
            "{what}: {text}"
        );
    };
    // HTTP JSON.
    for shape in [json!([0, 64, 3]), json!([64, 0, 3])] {
        let mut body = act_body(10);
        body["images"]["front"] = json!({"shape": shape, "data": ""});
        let (st, b) = h.post(&act, &body).await;
        assert_eq!(st, 400, "{b}");
        check("json", b["error"]["message"].as_str().unwrap_or_default());
    }
    // HTTP msgpack-numpy.
    let empty = mpn::encode_u8(&[0, 64, 3], Vec::new());
    let wrist = mpn::encode_u8(&[64, 64, 3], vec![3; 64 * 64 * 3]);
    let m = Value::Map(vec![
        (
            Value::from("images"),
            Value::Map(vec![
                (Value::from("front"), empty),
                (Value::from("wrist"), wrist),
            ]),
        ),
        (Value::from("state"), mpn::encode_f32(&[8], &[0.0; 8])),
    ]);
    let (st, _, bytes) = h.raw(&act, "application/msgpack", mpn::to_bytes(&m)).await;
    assert_eq!(st, 400);
    check("msgpack", &format!("{}", mpn::from_bytes(&bytes).unwrap()));
    // gRPC raw.
    let mut c = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    for (height, width) in [(0, 64), (64, 0)] {
        let mut obs = pb_observation(10);
        obs.images[0].data = Some(pb::image::Data::Raw(pb::RawImage {
            height,
            width,
            channels: 3,
            data: Vec::new(),
        }));
        let e = grpc_act(&mut c, &id, obs).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        check("grpc", e.message());
    }
    // No step was applied, and the session still serves.
    assert_eq!(step(h.get(&format!("/v1/sessions/{id}")).await.1), before);
    let (st, b) = h.post(&act, &act_body(10)).await;
    assert_eq!(st, 200, "{b}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grpc_timeout_past_what_an_instant_holds_is_no_deadline() {
    let s = Server::start(&[]);
    let h = Http::new(&s);
    let id = h.create(TASK, "action_only", 4).await;
    let mut c = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let req = || pb::ActRequest {
        step: None,
        session_id: id.clone(),
        observation: Some(pb_observation(10)),
    };
    let mut unary = tonic::Request::new(req());
    unary
        .metadata_mut()
        .insert("grpc-timeout", "18446744073709551615S".parse().unwrap());
    let chunk = c.act(unary).await.unwrap().into_inner();
    assert_eq!(chunk.step, 0);
    let mut streamed = tonic::Request::new(futures::stream::iter(vec![req(), req()]));
    streamed
        .metadata_mut()
        .insert("grpc-timeout", "18446744073709551615S".parse().unwrap());
    let mut stream = c.act_stream(streamed).await.unwrap().into_inner();
    let mut steps = Vec::new();
    while let Some(ch) = stream.message().await.unwrap() {
        steps.push(ch.step);
    }
    assert_eq!(steps, vec![1, 2]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_metric_is_exported_before_the_first_request() {
    let s = Server::start(&[]);
    let text = Http::new(&s).metrics().await;
    for name in adawam_engine::metrics::ALL {
        assert!(
            text.lines().any(|l| l.starts_with(name)),
            "{name} is not exported before the first request"
        );
    }
    assert!(
        text.contains(r#"adawam_requests_total{api="grpc",method="Act",outcome="OK"} 0"#),
        "{text}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_retry_of_an_applied_step_gets_the_same_reply_and_changes_nothing() {
    let s = Server::start(&[]);
    let h = Http::new(&s);
    let id = h.create(TASK, "adaptive", 7).await;
    let act = format!("/v1/sessions/{id}/act");
    let with_step = |fill: u8, step: Option<u64>| {
        let mut b = act_body(fill);
        b["step"] = json!(step);
        b
    };
    // Step 0 is applied; its retry is answered from the stored reply.
    let (st, first) = h.post(&act, &with_step(3, Some(0))).await;
    assert_eq!(st, 200, "{first}");
    assert_eq!(
        (first["step"].as_u64(), first["replayed"].as_bool()),
        (Some(0), Some(false))
    );
    // The retry's observation differs on purpose: nothing is recomputed.
    let (st, again) = h.post(&act, &with_step(200, Some(0))).await;
    assert_eq!(st, 200, "{again}");
    assert_eq!(again["replayed"], json!(true));
    assert_eq!(actions(&again), actions(&first));
    assert_eq!(again["router"], first["router"]);
    assert_eq!(again["subtask"], first["subtask"]);
    let (_, view) = h.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(
        view["step"],
        json!(1),
        "the retry did not advance the episode"
    );
    // Neither the past nor the future: 409 naming the step and where the session is.
    for wrong in [5, 2] {
        let (st, e) = h.post(&act, &with_step(3, Some(wrong))).await;
        assert_eq!(st, 409, "{e}");
        assert_eq!(e["error"]["code"], json!("STEP_MISMATCH"));
        let msg = e["error"]["message"].as_str().unwrap();
        assert!(
            msg.starts_with(&format!("step: the request is for step {wrong}"))
                && msg.contains("at step 1"),
            "{msg}"
        );
    }
    // The next step computes; a step-less request still works as before.
    let (st, second) = h.post(&act, &with_step(3, Some(1))).await;
    assert_eq!(
        (st, second["step"].as_u64(), second["replayed"].as_bool()),
        (200, Some(1), Some(false))
    );
    let (st, third) = h.post(&act, &with_step(3, None)).await;
    assert_eq!((st, third["step"].as_u64()), (200, Some(2)));
    // msgpack bodies carry `step` too; after a reset the episode restarts at 0.
    let (st, _) = h
        .post(&format!("/v1/sessions/{id}/reset"), &json!({}))
        .await;
    assert_eq!(st, 200);
    let m = msgpack_act(3, vec![(Value::from("step"), Value::from(2u64))]);
    let (st, _, body) = h.raw(&act, "application/msgpack", mpn::to_bytes(&m)).await;
    assert_eq!(
        st,
        409,
        "the reset cleared the last reply: {}",
        String::from_utf8_lossy(&body)
    );
    let mut m0 = m.clone();
    if let Value::Map(kv) = &mut m0 {
        kv[2].1 = Value::from(0u64);
    }
    let (st, _, body) = h.raw(&act, "application/msgpack", mpn::to_bytes(&m0)).await;
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&body));
    let (st, _, body2) = h.raw(&act, "application/msgpack", mpn::to_bytes(&m0)).await;
    assert_eq!(st, 200);
    let (a, b) = (
        mpn::from_bytes(&body).unwrap(),
        mpn::from_bytes(&body2).unwrap(),
    );
    let field = |v: &rmpv::ValueRef<'_>, k: &str| {
        format!("{:?}", mpn::get(mpn::as_map(v).unwrap(), k).unwrap())
    };
    assert_eq!(field(&a, "actions"), field(&b, "actions"));
    assert_eq!(
        (field(&a, "replayed"), field(&b, "replayed")),
        ("Boolean(false)".into(), "Boolean(true)".into())
    );
    // gRPC: the same, with FAILED_PRECONDITION and the error code in the metadata.
    let mut c = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let sid = c
        .create_session(pb::CreateSessionRequest {
            task: TASK.into(),
            seed: 7,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .session_id;
    let req = |step: Option<u64>| pb::ActRequest {
        session_id: sid.clone(),
        observation: Some(pb_observation(3)),
        step,
    };
    let one = c.act(req(Some(0))).await.unwrap().into_inner();
    let two = c.act(req(Some(0))).await.unwrap().into_inner();
    assert!(!one.replayed && two.replayed);
    assert_eq!(
        (one.actions.clone(), one.step),
        (two.actions.clone(), two.step)
    );
    assert_eq!(
        one.actions,
        actions(&first),
        "the same seed and observation as the HTTP session"
    );
    let e = c.act(req(Some(3))).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert_eq!(
        e.metadata().get("adawam-error-code").unwrap(),
        "STEP_MISMATCH"
    );
    assert!(
        e.message().starts_with("step: the request is for step 3"),
        "{}",
        e.message()
    );
    let text = h.metrics().await;
    assert_eq!(
        metric(&text, "adawam_step_replays_total"),
        3.0,
        "one HTTP JSON, one msgpack, one gRPC"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn real_time_chunking_follows_the_prefix_on_every_api_and_bad_prefixes_are_named() {
    let s = Server::start(&[]);
    let h = Http::new(&s);
    let (horizon, dim) = (16usize, 7usize);
    // Two sessions with the same seed see the same observations: one sends
    // a prefix with its second step, the other does not.
    let given = h.create(TASK, "action_only", 9).await;
    let plain = h.create(TASK, "action_only", 9).await;
    let mut first = Vec::new();
    for id in [&given, &plain] {
        let (st, b) = h
            .post(&format!("/v1/sessions/{id}/act"), &act_body(40))
            .await;
        assert_eq!(st, 200, "{b}");
        assert!(
            b.get("prefix_follow").is_none(),
            "no prefix, no report: {b}"
        );
        first.push(actions(&b));
    }
    assert_eq!(first[0], first[1]);
    // The robot will still execute the second half of its chunk, 3 steps
    // of it before the next chunk arrives; its motion there is offset from
    // what the policy would do now (two standard deviations of the data's
    // dx, dy, dz), so that following it shows.
    let offset = [0.05f32, -0.05, 0.05, 0.0, 0.0, 0.0, 0.0];
    let rows: Vec<Vec<f32>> = first[0][(horizon / 2) * dim..]
        .chunks(dim)
        .map(|r| r.iter().zip(offset).map(|(a, o)| a + o).collect())
        .collect();
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    // Summed |a − prefix| over dx, dy, dz of the first n actions.
    let follow = |a: &[f32], n: usize| -> f32 {
        (0..n * dim)
            .filter(|e| e % dim < 3)
            .map(|e| (a[e] - flat[e]).abs())
            .sum()
    };
    let mut body = act_body(40);
    body["prefix_actions"] = json!(rows);
    body["inference_delay"] = json!(3);
    let (st, g) = h.post(&format!("/v1/sessions/{given}/act"), &body).await;
    assert_eq!(st, 200, "{g}");
    let (st, u) = h
        .post(&format!("/v1/sessions/{plain}/act"), &act_body(40))
        .await;
    assert_eq!(st, 200, "{u}");
    let (ga, ua) = (actions(&g), actions(&u));
    // The motion (dx, dy, dz) over the delay follows the prefix: the
    // embedded default's ActionDiT is trained for delays up to 8
    // (`action_dit.max_prefix_delay`), so the prefix is given and its
    // first 3 actions are the chunk's, where the plain chunk's differ.
    let (gm, um) = (follow(&ga, 3), follow(&ua, 3));
    assert!(gm < 1e-4 && um > 0.05, "given {gm} vs plain {um}");
    let f = &g["prefix_follow"];
    assert_eq!(f["delay_max_error"].as_f64().unwrap(), 0.0, "{g}");
    // The rest of the chunk is sampled, not copied from the prefix.
    assert!(f["overlap_rms_error"].as_f64().unwrap() > 0.0, "{g}");

    // gRPC: a flat prefix.
    let mut c = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let id = h.create(TASK, "adaptive", 9).await;
    let mut obs = pb_observation(40);
    obs.prefix_actions = flat.clone();
    obs.inference_delay = Some(2);
    let chunk = grpc_act(&mut c, &id, obs).await.unwrap().into_inner();
    let f = chunk.prefix_follow.expect("gRPC reports prefix_follow");
    assert!(f.delay_max_error.is_finite() && f.overlap_rms_error > 0.0);

    // HTTP msgpack: the prefix as a float32 ndarray.
    let m = |prefix: Value, delay: Value| {
        msgpack_act(
            40,
            vec![
                (Value::from("prefix_actions"), prefix),
                (Value::from("inference_delay"), delay),
            ],
        )
    };
    let act = format!("/v1/sessions/{id}/act");
    // An 8 x 7 float32 prefix with delay 3, as msgpack.
    let post_msgpack = |values: Vec<f32>| {
        h.raw(
            &act,
            "application/msgpack",
            mpn::to_bytes(&m(mpn::encode_f32(&[8, 7], &values), Value::from(3))),
        )
    };
    let (st, _, bytes) = post_msgpack(flat.clone()).await;
    assert_eq!(st, 200, "{}", mpn::from_bytes(&bytes).unwrap());

    // Bad prefixes: 400 naming the field, and the session is unchanged.
    let before = h.get(&format!("/v1/sessions/{id}")).await.1["step"].clone();
    let with = |prefix: Json, delay: Json| {
        let mut b = act_body(40);
        b["prefix_actions"] = prefix;
        b["inference_delay"] = delay;
        b
    };
    let long: Vec<Vec<f32>> = vec![vec![0.0; 7]; 17];
    let cases = [
        (
            with(json!([vec![0.0; 6]]), json!(0)),
            "prefix_actions: rows of 6 values, the model's actions have 7",
        ),
        (
            with(json!([vec![0.0; 7], vec![0.0; 6]]), json!(0)),
            "prefix_actions[1]: has 6 values, row 0 has 7",
        ),
        (
            with(json!(long), json!(0)),
            "prefix_actions: 17 rows, more than the chunk's 16",
        ),
        (with(json!([]), json!(0)), "prefix_actions: 0 values"),
        (
            with(json!(rows), json!(-1)),
            "inference_delay: -1 is negative",
        ),
        (
            with(json!(vec![vec![0.0; 7]; 16]), json!(16)),
            "inference_delay: 16 is not shorter than the chunk (16 actions)",
        ),
        (
            with(json!(rows), json!(9)),
            "inference_delay: 9 is more than the 8 rows of prefix_actions",
        ),
        (
            with(Json::Null, json!(2)),
            "inference_delay: given without prefix_actions",
        ),
        (with(json!("left"), json!(0)), "prefix_actions"),
    ];
    for (body, want) in cases {
        let (st, b) = h.post(&act, &body).await;
        assert_eq!(st, 400, "{want}: {b}");
        let msg = b["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .to_string();
        assert!(msg.contains(want), "wanted `{want}`, got `{msg}`");
    }
    let mut nan = flat.clone();
    nan[9] = f32::NAN;
    let (st, _, bytes) = post_msgpack(nan).await;
    assert_eq!(st, 400);
    let text = format!("{}", mpn::from_bytes(&bytes).unwrap());
    assert!(
        text.contains("prefix_actions[1][2]: NaN is not finite"),
        "{text}"
    );
    let mut obs = pb_observation(40);
    obs.prefix_actions = vec![0.0; 15];
    let e = grpc_act(&mut c, &id, obs).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().contains("prefix_actions: 15 values"),
        "{}",
        e.message()
    );
    assert_eq!(h.get(&format!("/v1/sessions/{id}")).await.1["step"], before);
    let (st, b) = h.post(&act, &act_body(40)).await;
    assert_eq!(st, 200, "{b}");
}
