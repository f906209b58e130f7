//! Hardening, end to end against real `adawam serve` processes on
//! 127.0.0.1: API keys and tenant isolation, per-key limits, input limits,
//! TLS with a generated certificate, SIGTERM with requests in flight, and
//! clients that vanish mid-request or mid-stream.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::Write;
use std::time::Duration;

use adawam_client::{Client, ClientError, ConnectOptions, Image, Observation, SessionConfig};
use base64::Engine;
use common::{metric, raw_image, Server};
use serde_json::{json, Value as Json};

const KEY_A: &str = "k3y-of-lab-a-0123456789abcdef";
const KEY_B: &str = "k3y-of-lab-b-fedcba9876543210";
const TASK: &str = "put both the red cube and the blue cylinder in the basket";

fn keys_env() -> String {
    format!("lab-a:{KEY_A},lab-b:{KEY_B}")
}

/// An HTTP caller with an optional `Authorization` header.
struct Api {
    c: reqwest::Client,
    base: String,
}

struct Answer {
    status: u16,
    headers: reqwest::header::HeaderMap,
    body: Json,
}

impl Answer {
    fn code(&self) -> &str {
        self.body["error"]["code"].as_str().unwrap_or("")
    }
    fn message(&self) -> &str {
        self.body["error"]["message"].as_str().unwrap_or("")
    }
    fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }
}

impl Api {
    fn new(s: &Server) -> Api {
        Api {
            c: reqwest::Client::new(),
            base: s.http.clone(),
        }
    }

    async fn call(
        &self,
        method: reqwest::Method,
        path: &str,
        auth: Option<&str>,
        body: Option<&Json>,
    ) -> Answer {
        let mut r = self.c.request(method, format!("{}{path}", self.base));
        if let Some(a) = auth {
            r = r.header("authorization", a);
        }
        if let Some(b) = body {
            r = r.json(b);
        }
        let resp = r.send().await.unwrap();
        let status = resp.status().as_u16();
        let headers = resp.headers().clone();
        let text = resp.text().await.unwrap();
        Answer {
            status,
            headers,
            body: serde_json::from_str(&text).unwrap_or(Json::String(text)),
        }
    }

    async fn create(&self, auth: &str, task: &str, mode: &str) -> Answer {
        self.call(
            reqwest::Method::POST,
            "/v1/sessions",
            Some(auth),
            Some(&json!({"task": task, "mode": mode})),
        )
        .await
    }

    async fn act(&self, auth: &str, id: &str, body: &Json) -> Answer {
        self.call(
            reqwest::Method::POST,
            &format!("/v1/sessions/{id}/act"),
            Some(auth),
            Some(body),
        )
        .await
    }
}

fn bearer(key: &str) -> String {
    format!("Bearer {key}")
}

fn act_body(fill: u8) -> Json {
    json!({"images": {"front": raw_image(64, 64, 3, fill), "wrist": raw_image(64, 64, 3, fill)},
           "state": vec![0.1f32; 8]})
}

fn observation(fill: u8) -> Observation {
    let img = Image::Raw {
        height: 64,
        width: 64,
        channels: 3,
        data: vec![fill; 64 * 64 * 3],
    };
    Observation {
        images: vec![("front".into(), img.clone()), ("wrist".into(), img)],
        state: vec![0.1; 8],
        client_timestamp: None,
        prefix: None,
    }
}

/// A PNG whose header claims `w` x `h` pixels but holds a tiny image: a
/// decompression bomb's shape (a valid CRC, so only the size is wrong).
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(4, 4, image::Rgb([9, 9, 9]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    let mut png = out.into_inner();
    png[16..20].copy_from_slice(&w.to_be_bytes());
    png[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32fast::hash(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    png
}

#[tokio::test(flavor = "multi_thread")]
async fn api_keys_gate_every_api_and_sessions_stay_with_their_key() {
    // Debug logging, so that the check that keys never reach the log covers
    // the chattiest level an operator would turn on.
    let s = Server::start_with(
        &[],
        &[("ADAWAM_API_KEYS", &keys_env()), ("RUST_LOG", "debug")],
    );
    let api = Api::new(&s);
    let (a, b) = (bearer(KEY_A), format!("Api-Key {KEY_B}"));

    // Strangers are refused on every /v1 route, with WWW-Authenticate.
    for (method, path) in [
        (reqwest::Method::GET, "/v1/model"),
        (reqwest::Method::POST, "/v1/sessions"),
        (reqwest::Method::GET, "/v1/sessions/x"),
        (reqwest::Method::DELETE, "/v1/sessions/x"),
    ] {
        for auth in [None, Some("Bearer not-a-key-at-all-0000"), Some(KEY_A)] {
            let r = api.call(method.clone(), path, auth, None).await;
            assert_eq!(
                (r.status, r.code()),
                (401, "UNAUTHENTICATED"),
                "{path} {auth:?}"
            );
            assert!(r.header("www-authenticate").is_some(), "{path}");
        }
    }
    // Probes, metrics and the schema stay open.
    for path in ["/healthz", "/readyz", "/metrics", "/openapi.json"] {
        let r = api.call(reqwest::Method::GET, path, None, None).await;
        assert_eq!(r.status, 200, "{path}");
    }

    // Key A's session: both header schemes work.
    let created = api.create(&a, TASK, "adaptive").await;
    assert_eq!(created.status, 201, "{}", created.body);
    let id = created.body["session_id"].as_str().unwrap().to_string();
    let r = api
        .act(&format!("Api-Key {KEY_A}"), &id, &act_body(3))
        .await;
    assert_eq!(r.status, 200, "{}", r.body);

    // Key B cannot see, step, reset or close it: 404, as if it did not exist.
    let unknown = api
        .call(reqwest::Method::GET, "/v1/sessions/0000", Some(&b), None)
        .await;
    for (method, path, body) in [
        (reqwest::Method::GET, format!("/v1/sessions/{id}"), None),
        (
            reqwest::Method::POST,
            format!("/v1/sessions/{id}/act"),
            Some(act_body(4)),
        ),
        (
            reqwest::Method::POST,
            format!("/v1/sessions/{id}/reset"),
            None,
        ),
        (reqwest::Method::DELETE, format!("/v1/sessions/{id}"), None),
    ] {
        let r = api.call(method, &path, Some(&b), body.as_ref()).await;
        assert_eq!(
            (r.status, r.code()),
            (404, "NOT_FOUND"),
            "{path}: {}",
            r.body
        );
        assert_eq!(
            r.message().replace(&id, "ID"),
            unknown.message().replace("0000", "ID"),
            "a foreign session must read exactly like an unknown one"
        );
    }
    // ...and A's session is untouched by B's attempts.
    let r = api
        .call(
            reqwest::Method::GET,
            &format!("/v1/sessions/{id}"),
            Some(&a),
            None,
        )
        .await;
    assert_eq!(
        (r.status, r.body["step"].as_u64()),
        (200, Some(1)),
        "{}",
        r.body
    );

    // gRPC: the same gate and the same isolation.
    let anon = Client::grpc(&s.grpc).await.unwrap();
    let e = anon
        .create_session(SessionConfig::new(TASK))
        .await
        .unwrap_err();
    assert!(matches!(e, ClientError::Unauthenticated(_)), "{e}");
    let grpc_b = Client::grpc_with(&s.grpc, ConnectOptions::default().api_key(KEY_B))
        .await
        .unwrap();
    let e = grpc_b.session(&id).act(&observation(5)).await.unwrap_err();
    assert!(matches!(e, ClientError::NotFound(_)), "{e}");
    let grpc_a = Client::grpc_with(&s.grpc, ConnectOptions::default().api_key(KEY_A))
        .await
        .unwrap();
    let chunk = grpc_a.session(&id).act(&observation(5)).await.unwrap();
    assert_eq!(
        chunk.step, 1,
        "B's refused step did not advance the episode"
    );
    let own_b = grpc_b
        .create_session(SessionConfig::new(TASK))
        .await
        .unwrap();
    own_b.act(&observation(6)).await.unwrap();
    // gRPC health needs no key (for probes).
    let channel = tonic::transport::Channel::from_shared(s.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let health = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    assert_eq!(health.into_inner().status, 1);

    // Keys never reach the log; key names do.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let log = s.log();
    assert!(log.contains("lab-a"), "the log names the key's owner");
    for secret in [KEY_A, KEY_B, "not-a-key-at-all"] {
        assert!(!log.contains(secret), "a key reached the log");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn per_key_session_and_rate_limits_answer_429_with_retry_after() {
    let s = Server::start_with(
        &["--max-sessions-per-key", "2"],
        &[("ADAWAM_API_KEYS", &keys_env())],
    );
    let api = Api::new(&s);
    let (a, b) = (bearer(KEY_A), bearer(KEY_B));
    let first = api.create(&a, TASK, "action_only").await;
    assert_eq!(api.create(&a, TASK, "action_only").await.status, 201);
    let third = api.create(&a, TASK, "action_only").await;
    assert_eq!((third.status, third.code()), (429, "RESOURCE_EXHAUSTED"));
    assert!(third.message().contains("lab-a") && third.message().contains('2'));
    assert_eq!(third.header("retry-after"), Some("1"));
    // Another key has its own quota; closing one of A's frees a slot.
    assert_eq!(api.create(&b, TASK, "action_only").await.status, 201);
    let id = first.body["session_id"].as_str().unwrap();
    let closed = api
        .call(
            reqwest::Method::DELETE,
            &format!("/v1/sessions/{id}"),
            Some(&a),
            None,
        )
        .await;
    assert_eq!(closed.status, 204);
    assert_eq!(api.create(&a, TASK, "action_only").await.status, 201);

    // The request rate: a burst of 2 at 1 request/s per key.
    let s = Server::start_with(
        &["--key-rate-limit", "1", "--key-rate-burst", "2"],
        &[("ADAWAM_API_KEYS", &keys_env())],
    );
    let api = Api::new(&s);
    let mut statuses = Vec::new();
    let mut limited = None;
    for _ in 0..12 {
        let r = api
            .call(reqwest::Method::GET, "/v1/model", Some(&a), None)
            .await;
        if r.status == 429 {
            limited.get_or_insert(r);
        } else {
            statuses.push(r.status);
        }
    }
    let limited = limited.expect("12 requests at once stayed under 1/s with a burst of 2");
    assert_eq!(limited.code(), "RESOURCE_EXHAUSTED");
    assert!(
        limited.message().contains("rate limit"),
        "{}",
        limited.message()
    );
    let wait: u64 = limited.header("retry-after").unwrap().parse().unwrap();
    assert!(wait >= 1, "Retry-After {wait}");
    assert!(statuses.iter().all(|s| *s == 200), "{statuses:?}");
    // B's bucket is its own.
    let r = api
        .call(reqwest::Method::GET, "/v1/model", Some(&b), None)
        .await;
    assert_eq!(r.status, 200);
    // gRPC shares the bucket and says when to retry.
    let grpc_a = Client::grpc_with(&s.grpc, ConnectOptions::default().api_key(KEY_A))
        .await
        .unwrap();
    let mut seen = None;
    for _ in 0..6 {
        if let Err(e) = grpc_a.create_session(SessionConfig::new(TASK)).await {
            seen = Some(e);
            break;
        }
    }
    match seen {
        Some(ClientError::ResourceExhausted {
            retry_after_secs, ..
        }) => assert!(retry_after_secs.unwrap_or(0) >= 1),
        other => panic!("expected RESOURCE_EXHAUSTED, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn size_prompt_and_image_limits_name_the_field_and_keep_the_session() {
    let s = Server::start(&[
        "--max-prompt-chars",
        "60",
        "--max-image-dim",
        "128",
        "--max-body-bytes",
        "300000",
    ]);
    let api = Api::new(&s);
    let anon = "Bearer unused";
    let long = api.create(anon, &"x".repeat(61), "adaptive").await;
    assert_eq!((long.status, long.code()), (400, "INVALID_ARGUMENT"));
    assert!(
        long.message().starts_with("task: 61 characters") && long.message().contains("60"),
        "{}",
        long.message()
    );
    let created = api.create(anon, TASK, "adaptive").await;
    let id = created.body["session_id"].as_str().unwrap().to_string();
    let b64 = |b: Vec<u8>| base64::engine::general_purpose::STANDARD.encode(b);
    let with_front = |front: Json| json!({"images": {"front": front, "wrist": raw_image(64, 64, 3, 1)}, "state": vec![0.0f32; 8]});
    // A decompression bomb's header: a ~70-byte PNG claiming 100000 x 100000
    // pixels; refused from the header, before any pixel is decoded.
    for (front, want) in [
        (
            json!(b64(png_claiming(100_000, 100_000))),
            "128 pixels a side",
        ),
        (json!(b64(png_claiming(129, 64))), "64x129"),
        (raw_image(64, 200, 3, 0), "64x200"),
    ] {
        let r = api.act(anon, &id, &with_front(front)).await;
        assert_eq!(
            (r.status, r.code()),
            (400, "INVALID_ARGUMENT"),
            "{}",
            r.body
        );
        assert!(
            r.message().starts_with("observation.images.front:") && r.message().contains(want),
            "{}",
            r.message()
        );
    }
    // A body over the limit: 413, over gRPC RESOURCE_EXHAUSTED.
    let big = with_front(raw_image(400, 400, 3, 0));
    let r = api.act(anon, &id, &big).await;
    assert_eq!(r.status, 413, "{}", r.body);
    let grpc = Client::grpc(&s.grpc).await.unwrap();
    let huge = Observation {
        images: vec![(
            "front".into(),
            Image::Raw {
                height: 400,
                width: 400,
                channels: 3,
                data: vec![0; 400 * 400 * 3],
            },
        )],
        state: vec![0.0; 8],
        client_timestamp: None,
        prefix: None,
    };
    let e = grpc.session(&id).act(&huge).await.unwrap_err();
    assert!(
        matches!(
            e,
            ClientError::ResourceExhausted { .. } | ClientError::PayloadTooLarge(_)
        ),
        "{e}"
    );
    // None of it touched the session.
    let r = api.act(anon, &id, &act_body(2)).await;
    assert_eq!(
        (r.status, r.body["step"].as_u64()),
        (200, Some(0)),
        "{}",
        r.body
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn tls_serves_grpc_and_http_with_a_generated_certificate() {
    let ca =
        rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    std::fs::write(&cert, ca.cert.pem()).unwrap();
    std::fs::write(&key, ca.signing_key.serialize_pem()).unwrap();
    let s = Server::start_with(
        &[
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
        ],
        &[("ADAWAM_API_KEYS", &keys_env())],
    );
    assert!(s.http.starts_with("https://") && s.grpc.starts_with("https://"));
    let trust = ConnectOptions::default()
        .api_key(KEY_A)
        .ca_pem(ca.cert.pem().into_bytes());
    let http = Client::http_with(&s.http, trust.clone()).unwrap();
    let session = http.create_session(SessionConfig::new(TASK)).await.unwrap();
    assert_eq!(session.act(&observation(1)).await.unwrap().step, 0);
    let grpc = Client::grpc_with(&s.grpc, trust).await.unwrap();
    assert_eq!(
        grpc.session(session.id())
            .act(&observation(1))
            .await
            .unwrap()
            .step,
        1
    );
    // A client that does not trust the certificate cannot connect.
    let other = rcgen::generate_simple_self_signed(vec!["127.0.0.1".into()]).unwrap();
    let e = Client::http_with(
        &s.http,
        ConnectOptions::default()
            .api_key(KEY_A)
            .ca_pem(other.cert.pem().into_bytes()),
    )
    .unwrap()
    .create_session(SessionConfig::new(TASK))
    .await
    .unwrap_err();
    assert!(
        matches!(e, ClientError::Connect(_) | ClientError::Unavailable(_)),
        "{e}"
    );
    // No port speaks plaintext.
    for url in [&s.http, &s.grpc, &s.openpi] {
        let plain = url
            .replacen("https://", "http://", 1)
            .replacen("wss://", "http://", 1);
        let r = reqwest::Client::new()
            .get(format!("{plain}/healthz"))
            .timeout(Duration::from_secs(5))
            .send()
            .await;
        assert!(
            r.as_ref().map_or(true, |r| !r.status().is_success()),
            "{plain} answered plaintext: {r:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn sigterm_finishes_in_flight_steps_and_refuses_new_work() {
    // Each <VR> pass runs 400 flow steps, so the drain is long enough to be
    // seen: while it lasts, new work and readiness are refused.
    let dir = common::slow_video_model(800);
    let mut s = Server::start(&["--model-dir", dir.path().to_str().unwrap()]);
    let api = std::sync::Arc::new(Api::new(&s));
    let anon = "Bearer unused";
    let mut ids = Vec::new();
    for _ in 0..3 {
        let r = api.create(anon, TASK, "always_visual").await;
        ids.push(r.body["session_id"].as_str().unwrap().to_string());
    }
    let idle = api.create(anon, TASK, "action_only").await;
    let idle = idle.body["session_id"].as_str().unwrap().to_string();
    let encoded = |api: std::sync::Arc<Api>| async move {
        let m = api.call(reqwest::Method::GET, "/metrics", None, None).await;
        metric(
            m.body.as_str().unwrap_or_default(),
            "adawam_module_samples_total{module=\"encoder\"}",
        )
    };
    let before = encoded(std::sync::Arc::clone(&api)).await;
    let mut in_flight = Vec::new();
    for id in &ids {
        let (api, id) = (std::sync::Arc::clone(&api), id.clone());
        in_flight.push(tokio::spawn(async move {
            api.act("Bearer unused", &id, &act_body(1)).await
        }));
    }
    // Once the three observations are encoded, their VideoDiT pass is running.
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while encoded(std::sync::Arc::clone(&api)).await < before + 3.0 {
        assert!(
            std::time::Instant::now() < deadline,
            "the steps never started"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    s.terminate();
    // During the drain: not ready, and new steps and sessions get 503.
    let mut refused = 0;
    for _ in 0..50 {
        let ready = api.call(reqwest::Method::GET, "/readyz", None, None).await;
        if ready.status == 503 {
            let r = api.act(anon, &idle, &act_body(2)).await;
            assert_eq!((r.status, r.code()), (503, "UNAVAILABLE"), "{}", r.body);
            assert!(r.header("retry-after").is_some());
            let c = api.create(anon, TASK, "adaptive").await;
            assert_eq!(c.status, 503);
            refused += 1;
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(refused, 1, "the server never reported the drain");
    for t in in_flight {
        let r = t.await.unwrap();
        assert_eq!(r.status, 200, "an in-flight step was cut: {}", r.body);
    }
    let status = tokio::task::spawn_blocking(move || s.child.wait().unwrap())
        .await
        .unwrap();
    assert!(status.success(), "exit {status:?}");
}

/// Sends an HTTP request on a raw socket and closes it without reading the
/// answer: a client that vanishes mid-request.
fn vanish_mid_request(base: &str, path: &str, body: &Json) {
    let addr = base.trim_start_matches("http://");
    let mut tcp = std::net::TcpStream::connect(addr).unwrap();
    let body = body.to_string();
    write!(
        tcp,
        "POST {path} HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    tcp.flush().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    drop(tcp);
}

#[tokio::test(flavor = "multi_thread")]
async fn clients_that_vanish_leave_no_session_work_behind() {
    // The pass must outlast both clients' send-and-vanish (about 0.5 s) and
    // the server noticing; 400 flow steps (~0.8 s) once left too little
    // margin on a loaded CI machine, so 1500 (~3 s).
    let dir = common::slow_video_model(1500);
    let s = Server::start(&["--model-dir", dir.path().to_str().unwrap()]);
    let api = std::sync::Arc::new(Api::new(&s));
    let anon = "Bearer unused";
    let id_of = |a: Answer| a.body["session_id"].as_str().unwrap().to_string();
    let busy = id_of(api.create(anon, TASK, "always_visual").await);
    let gone_http = id_of(api.create(anon, TASK, "always_visual").await);
    let gone_stream = id_of(api.create(anon, TASK, "always_visual").await);

    // A long <VR> pass runs for `busy`; meanwhile two clients send <VR>
    // steps that must wait for the next VideoDiT batch, and vanish.
    let first = {
        let (api, id) = (std::sync::Arc::clone(&api), busy.clone());
        tokio::spawn(async move { api.act("Bearer unused", &id, &act_body(1)).await })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (base, path, body) = (
        s.http.clone(),
        format!("/v1/sessions/{gone_http}/act"),
        act_body(2),
    );
    tokio::task::spawn_blocking(move || vanish_mid_request(&base, &path, &body))
        .await
        .unwrap();
    {
        use adawam_proto::v1 as pb;
        let mut stub = pb::policy_service_client::PolicyServiceClient::connect(s.grpc.clone())
            .await
            .unwrap();
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tx.send(pb::ActRequest {
            step: None,
            session_id: gone_stream.clone(),
            observation: Some(pb::Observation {
                images: ["front", "wrist"]
                    .iter()
                    .map(|c| pb::Image {
                        camera: (*c).into(),
                        data: Some(pb::image::Data::Raw(pb::RawImage {
                            height: 64,
                            width: 64,
                            channels: 3,
                            data: vec![3; 64 * 64 * 3],
                        })),
                    })
                    .collect(),
                state: vec![0.0; 8],
                client_timestamp: None,
                prefix_actions: vec![],
                inference_delay: None,
            }),
        })
        .await
        .unwrap();
        let call = tokio::spawn(async move {
            stub.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
        });
        tokio::time::sleep(Duration::from_millis(200)).await;
        call.abort(); // the client process "dies": its HTTP/2 stream is reset
        drop(tx);
    }
    let r = first.await.unwrap();
    assert_eq!(r.status, 200, "{}", r.body);

    // Both vanished steps are dropped uncomputed, and both sessions are free
    // and unchanged: their next step is their first.
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    let metrics = loop {
        let m = api.call(reqwest::Method::GET, "/metrics", None, None).await;
        let text = m.body.as_str().unwrap_or_default().to_string();
        if metric(&text, "adawam_steps_abandoned_total") >= 2.0
            && metric(&text, "adawam_queue_depth") == 0.0
        {
            break text;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "vanished steps were not dropped:\n{text}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(metric(&metrics, "adawam_queue_depth"), 0.0);
    for id in [&gone_http, &gone_stream] {
        let r = api
            .call(
                reqwest::Method::GET,
                &format!("/v1/sessions/{id}"),
                Some(anon),
                None,
            )
            .await;
        assert_eq!(r.body["step"].as_u64(), Some(0), "{}", r.body);
        let r = api.act(anon, id, &act_body(4)).await;
        assert_eq!(
            (r.status, r.body["step"].as_u64()),
            (200, Some(0)),
            "{}",
            r.body
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn slow_clients_cannot_hold_the_listeners() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = Server::start(&["--max-connections", "3", "--header-read-timeout-ms", "1500"]);
    let addr = server.http.trim_start_matches("http://").to_string();
    // Three clients that never finish their headers take every slot.
    let mut slow = Vec::new();
    for _ in 0..3 {
        let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: adawam\r\n")
            .await
            .unwrap();
        slow.push(s);
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    // A fourth connection is closed at once, unanswered.
    let mut extra = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let _ = extra
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: adawam\r\n\r\n")
        .await;
    let mut reply = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(10), extra.read_to_end(&mut reply)).await;
    assert!(read.is_ok(), "the connection past the cap stays open");
    assert!(
        !String::from_utf8_lossy(&reply).contains("200 OK"),
        "the connection past the cap was served"
    );
    // The header deadline closes the slow ones, unanswered.
    for mut s in slow {
        let mut got = Vec::new();
        let read = tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut got)).await;
        assert!(read.is_ok(), "a client that never ends its headers is kept");
        assert!(!String::from_utf8_lossy(&got).contains("200 OK"));
    }
    // Then the listener serves again, and the refusal was counted.
    let c = reqwest::Client::new();
    let health = c
        .get(format!("{}/healthz", server.http))
        .send()
        .await
        .unwrap();
    assert_eq!(health.status(), 200);
    let text = c
        .get(format!("{}/metrics", server.http))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metric(&text, "adawam_connections_refused_total{listener=\"http\"}") >= 1.0);
}

#[tokio::test(flavor = "multi_thread")]
async fn hundreds_of_images_claiming_huge_sizes_are_refused_before_decoding() {
    use adawam_proto::v1 as pb;
    use adawam_proto::v1::policy_service_client::PolicyServiceClient;
    let server = Server::start(&[]);
    let mut grpc = PolicyServiceClient::connect(server.grpc.clone())
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    let id = grpc
        .create_session(pb::CreateSessionRequest {
            task: TASK.into(),
            seed: 1,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .session_id;
    // 300 small PNGs that each claim 4096 x 4096 pixels (about 15 GB once
    // decoded), all for the model's cameras: one of them twice is enough to
    // refuse the body without decoding any.
    let bomb = png_claiming(4096, 4096);
    let images: Vec<pb::Image> = (0..300)
        .map(|i| pb::Image {
            camera: if i % 2 == 0 { "front" } else { "wrist" }.into(),
            data: Some(pb::image::Data::Encoded(bomb.clone())),
        })
        .collect();
    let act = grpc.act(pb::ActRequest {
        step: None,
        session_id: id.clone(),
        observation: Some(pb::Observation {
            images,
            state: vec![0.0; 8],
            client_timestamp: None,
            prefix_actions: vec![],
            inference_delay: None,
        }),
    });
    // The liveness probe answers while the body is refused.
    let http = server.http.clone();
    let probe = tokio::spawn(async move {
        let c = reqwest::Client::new();
        for _ in 0..20 {
            let r = c.get(format!("{http}/healthz")).send().await.unwrap();
            assert_eq!(r.status(), 200);
        }
    });
    let e = act.await.unwrap_err();
    probe.await.unwrap();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message()
            .contains("camera `front` appears more than once"),
        "{}",
        e.message()
    );
    // The session is as it was.
    let s = grpc
        .get_session(pb::GetSessionRequest { session_id: id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.step, 0);
}
