//! Failover through the shared session store, against real processes: a
//! real `redis-server` on 127.0.0.1 started by the test, and `adawam serve`
//! replicas sharing it.
//!
//! - 20 sessions run part of their episode on replica A, A is killed with
//!   SIGKILL, and every session continues on replica B. Each session's
//!   actions equal an undisturbed run of the same seed on a server without
//!   Redis, and none is lost.
//!   Half of them first resend the step whose reply A never sent, and get
//!   A's reply from the store (exactly-once steps).
//! - A session that moves back and forth between two live replicas stays
//!   one episode (a replica with an old copy loads the newer version).
//! - A write from an out-of-date version is rejected by the store.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use adawam_client::{ActionChunk, Client, Image, Observation, SessionConfig};
use adawam_engine::error::EngineError;
use adawam_engine::session::SessionOptions;
use adawam_engine::store::{RedisStore, SessionSnapshot, StoreConfig};
use adawam_models::ReasoningMode;
use common::Server;

/// A redis-server of its own on a free 127.0.0.1 port, without persistence;
/// killed on drop.
struct Redis {
    child: Child,
    port: u16,
    _dir: tempfile::TempDir,
}

impl Redis {
    fn start() -> Redis {
        let dir = tempfile::tempdir().unwrap();
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new("redis-server")
            .args(["--bind", "127.0.0.1", "--port", &port.to_string()])
            .args(["--save", "", "--appendonly", "no", "--protected-mode", "yes"])
            .arg("--dir")
            .arg(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("redis-server not found on PATH: scripts/test.sh installs it (scripts/system-deps.sh)");
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Ok(mut s) = TcpStream::connect(("127.0.0.1", port)) {
                let mut buf = [0u8; 7];
                if s.write_all(b"PING\r\n").is_ok() && s.read_exact(&mut buf).is_ok() {
                    assert_eq!(&buf, b"+PONG\r\n");
                    break;
                }
            }
            assert!(Instant::now() < deadline, "redis-server did not start");
            std::thread::sleep(Duration::from_millis(50));
        }
        Redis {
            child,
            port,
            _dir: dir,
        }
    }

    fn url(&self) -> String {
        format!("redis://127.0.0.1:{}", self.port)
    }
}

impl Drop for Redis {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

const SESSIONS: usize = 20;
const STEPS: u64 = 8;
const TASKS: [&str; 3] = [
    "put the red cube in the basket",
    "put both the red cube and the blue cylinder in the basket",
    "open the drawer and put the bowl inside",
];
/// Modes that exercise the text reasoner (subtask) and the VideoDiT
/// (foresight) as well as the adaptive router.
const MODES: [&str; 3] = ["adaptive", "forced:tr=1,vr=1", "forced:tr=1,vr=0"];

fn config(i: usize) -> SessionConfig {
    SessionConfig {
        task: TASKS[i % TASKS.len()].into(),
        mode: MODES[i % MODES.len()].into(),
        seed: 1000 + i as u64,
    }
}

/// The observation session `i` sends at step `t`: differs per session and step.
fn obs(i: usize, t: u64) -> Observation {
    let frame = |cam: usize| {
        let mut data = Vec::with_capacity(64 * 64 * 3);
        for r in 0..64usize {
            for c in 0..64usize {
                let v = (r * 5 + c * 3 + i * 29 + t as usize * 17 + cam * 61) % 256;
                data.extend_from_slice(&[v as u8, (v * 7 % 256) as u8, ((r + c) % 256) as u8]);
            }
        }
        Image::Raw {
            height: 64,
            width: 64,
            channels: 3,
            data,
        }
    };
    Observation {
        images: vec![("front".into(), frame(0)), ("wrist".into(), frame(1))],
        state: (0..8)
            .map(|d| (d as f32 - t as f32) * 0.05 + i as f32 * 0.01)
            .collect(),
        client_timestamp: None,
        prefix: None,
    }
}

fn assert_same(a: &ActionChunk, b: &ActionChunk, what: &str) {
    assert_eq!(a.step, b.step, "{what}: step");
    assert_eq!(a.subtask, b.subtask, "{what}: subtask");
    assert_eq!(
        (a.router.text, a.router.visual),
        (b.router.text, b.router.visual),
        "{what}: router bits"
    );
    let d = a
        .actions
        .iter()
        .zip(&b.actions)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(d <= 1e-4, "{what}: actions differ by {d}");
}

/// The undisturbed run of every session, on a server without Redis.
async fn reference_runs() -> Vec<Vec<ActionChunk>> {
    let s = Server::start(&[]);
    let c = Client::grpc(s.grpc.clone()).await.unwrap();
    let runs = (0..SESSIONS).map(|i| {
        let c = c.clone();
        async move {
            let sess = c.create_session(config(i)).await.unwrap();
            let mut out = Vec::new();
            for t in 0..STEPS {
                out.push(sess.act(&obs(i, t)).await.unwrap());
            }
            sess.close().await.unwrap();
            out
        }
    });
    futures::future::join_all(runs).await
}

/// The sum of a metric's samples whose line starts with `name`.
async fn metric(http: &str, name: &str) -> f64 {
    let body = reqwest::get(format!("{http}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    common::metric(&body, name)
}

#[tokio::test(flavor = "multi_thread")]
async fn sessions_survive_a_sigkilled_replica() {
    let redis = Redis::start();
    let reference = reference_runs().await;

    let mut a = Server::start(&["--redis-url", &redis.url()]);
    let b = Server::start(&["--redis-url", &redis.url()]);
    let on_a = Client::grpc(a.grpc.clone()).await.unwrap();
    // B is reached over HTTP: the stored state does not depend on the API.
    let on_b = Client::http(b.http.clone());

    // Part of each episode on A: session i stops after 1 + i % (STEPS - 1)
    // steps, so A dies with sessions at every stage of their episodes.
    let split = |i: usize| 1 + (i as u64 % (STEPS - 1));
    let first_halves = (0..SESSIONS).map(|i| {
        let c = on_a.clone();
        let reference = &reference[i];
        async move {
            let sess = c.create_session(config(i)).await.unwrap();
            for t in 0..split(i) {
                let chunk = sess.act(&obs(i, t)).await.unwrap();
                assert_same(
                    &chunk,
                    &reference[t as usize],
                    &format!("session {i} step {t} on A"),
                );
            }
            sess.id().to_string()
        }
    });
    let ids = futures::future::join_all(first_halves).await;

    a.child.kill().unwrap(); // SIGKILL: no drain, no goodbye.
    a.child.wait().unwrap();

    // Even sessions lost the reply of their last step on A: they resend
    // it to B, naming its step, and get the stored reply (through Redis)
    // without the episode advancing twice. Odd ones just go on.
    let second_halves = ids.iter().enumerate().map(|(i, id)| {
        let reference = &reference[i];
        let on_b = &on_b;
        async move {
            let sess = if i % 2 == 0 {
                let last = split(i) - 1;
                let sess = on_b.resume(id.clone(), last);
                let again = sess.act(&obs(i, last)).await.unwrap();
                assert!(
                    again.replayed,
                    "session {i}: the resent step was answered from the store"
                );
                assert_same(
                    &again,
                    &reference[last as usize],
                    &format!("session {i} step {last} resent to B"),
                );
                assert_eq!(sess.next_step(), Some(split(i)));
                sess
            } else {
                on_b.session(id.clone())
            };
            for t in split(i)..STEPS {
                let chunk = sess
                    .act(&obs(i, t))
                    .await
                    .unwrap_or_else(|e| panic!("session {i} step {t} on B after A died: {e}"));
                assert_same(
                    &chunk,
                    &reference[t as usize],
                    &format!("session {i} step {t} on B"),
                );
            }
        }
    });
    futures::future::join_all(second_halves).await;

    assert_eq!(
        metric(&b.http, "adawam_session_restores_total{reason=\"missing\"}").await,
        SESSIONS as f64,
        "B loaded every session from Redis exactly once"
    );
    assert_eq!(
        metric(&b.http, "adawam_step_replays_total").await,
        SESSIONS.div_ceil(2) as f64,
        "B answered each resent step from the store, computing nothing"
    );
    for id in &ids {
        on_b.session(id.clone()).close().await.unwrap();
    }
    let gone = on_b.session(ids[0].clone()).act(&obs(0, 0)).await;
    assert!(
        matches!(gone, Err(adawam_client::ClientError::NotFound(_))),
        "a closed session is gone from the store too: {gone:?}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_session_moving_between_live_replicas_stays_one_episode() {
    let redis = Redis::start();
    let reference = reference_runs().await;
    let a = Server::start(&["--redis-url", &redis.url()]);
    let b = Server::start(&["--redis-url", &redis.url()]);
    let ca = Client::http(a.http.clone());
    let cb = Client::grpc(b.grpc.clone()).await.unwrap();
    let i = 1; // both reasoning modules fire every chunk
    let id = ca.create_session(config(i)).await.unwrap().id().to_string();
    // A, B, A, B, …: each replica's copy is one version old when it is next used.
    for t in 0..STEPS {
        let c = if t % 2 == 0 { &ca } else { &cb };
        let chunk = c.session(id.clone()).act(&obs(i, t)).await.unwrap();
        assert_same(&chunk, &reference[i][t as usize], &format!("step {t}"));
    }
    assert!(
        metric(&a.http, "adawam_session_restores_total{reason=\"stale\"}").await >= 1.0,
        "A noticed its copy was old and loaded the newer version"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn the_store_rejects_writes_from_an_out_of_date_version() {
    let redis = Redis::start();
    let store = RedisStore::connect(StoreConfig {
        url: redis.url(),
        prefix: "test:".into(),
        ttl: Duration::from_secs(60),
        timeout: Duration::from_secs(2),
    })
    .await
    .unwrap();
    // From version 2 on, the session carries its last step's reply.
    let reply = adawam_engine::response::ChunkView {
        session_id: "s".into(),
        step: 0,
        horizon: 1,
        action_dim: 2,
        actions: vec![0.5, -0.25],
        router: adawam_models::RouterDecision {
            text_prob: 0.2,
            visual_prob: 0.7,
            text: false,
            visual: true,
            input_novelty: None,
        },
        visual_skipped: false,
        text_skipped: false,
        subtask: "reach".into(),
        subtask_truncated: false,
        queue: Duration::from_micros(250),
        compute: Default::default(),
        staging: Duration::from_micros(40),
        dreams: vec![adawam_engine::response::DreamPng {
            future: 1,
            camera: "front".into(),
            png: vec![0x89, b'P', b'N', b'G'],
        }],
        client_timestamp: Some(3.0),
        prefix_follow: None,
        replayed: false,
    };
    let snap = |version: u64, episode: &[u8]| SessionSnapshot {
        version,
        options: SessionOptions {
            owner: adawam_engine::auth::Tenant::anonymous(),
            mode: ReasoningMode::Adaptive,
            return_dreams: true,
        },
        episode: episode.to_vec(),
        last_reply: (version >= 2).then(|| std::sync::Arc::new(reply.clone())),
    };
    store.put("s", None, &snap(1, b"one")).await.unwrap();
    assert!(
        matches!(
            store.put("s", None, &snap(1, b"again")).await,
            Err(EngineError::Conflict {
                stored: Some(1),
                expected: None,
                ..
            })
        ),
        "creating a session twice is refused"
    );
    store.put("s", Some(1), &snap(2, b"two")).await.unwrap();
    // A replica that still holds version 1 tries to write its step.
    let stale = store.put("s", Some(1), &snap(2, b"forked")).await;
    assert!(
        matches!(
            stale,
            Err(EngineError::Conflict {
                stored: Some(2),
                expected: Some(1),
                ..
            })
        ),
        "{stale:?}"
    );
    let now = store.load("s").await.unwrap().unwrap();
    assert_eq!(now, snap(2, b"two"), "the stored session was not forked");
    assert_eq!(store.version("s").await.unwrap(), Some(2));
    assert!(store.delete("s").await.unwrap());
    assert_eq!(store.load("s").await.unwrap(), None);
    assert!(
        matches!(
            store.put("s", Some(2), &snap(3, b"x")).await,
            Err(EngineError::Conflict { stored: None, .. })
        ),
        "a deleted session is not written back by a late step"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn replicas_racing_on_one_session_never_fork_it() {
    let redis = Redis::start();
    let a = Server::start(&["--redis-url", &redis.url()]);
    let b = Server::start(&["--redis-url", &redis.url()]);
    let ca = Client::grpc(a.grpc.clone()).await.unwrap();
    let cb = Client::grpc(b.grpc.clone()).await.unwrap();
    let id = ca.create_session(config(1)).await.unwrap().id().to_string();
    // Both handles name every step from the first (as a robot resuming at
    // step 0 does): a handle that names none is never resent, so one that
    // lost every race (a loaded machine lets one replica win them all)
    // would never learn the step and the race would test no resend.
    let (sa, sb) = (ca.resume(id.clone(), 0), cb.resume(id.clone(), 0));
    let mut steps = Vec::new();
    let mut replays = Vec::new();
    let mut refused = 0;
    for t in 0..12u64 {
        // The same session stepped on both replicas at once: the loser's
        // SDK resends the step it names and gets the winner's reply from
        // the store.
        let o = obs(1, t);
        let (ra, rb) = tokio::join!(sa.act(&o), sb.act(&o));
        for r in [ra, rb] {
            match r {
                Ok(chunk) if chunk.replayed => replays.push(chunk),
                Ok(chunk) => steps.push(chunk),
                Err(adawam_client::ClientError::Conflict(_)) => refused += 1,
                Err(e) => panic!("unexpected error: {e}"),
            }
        }
    }
    let computed: Vec<u64> = steps.iter().map(|c| c.step).collect();
    let mut sorted = computed.clone();
    sorted.sort_unstable();
    sorted.dedup();
    assert_eq!(
        sorted.len(),
        computed.len(),
        "two computed replies claimed the same step: the session forked ({computed:?})"
    );
    assert_eq!(
        sorted,
        (0..computed.len() as u64).collect::<Vec<_>>(),
        "the applied steps are one unbroken episode"
    );
    for r in &replays {
        let original = steps.iter().find(|c| c.step == r.step).unwrap();
        assert_same(r, original, &format!("replayed step {}", r.step));
    }
    assert!(
        !replays.is_empty(),
        "the losers' resends were answered from the store"
    );
    assert_eq!(computed.len() + replays.len() + refused, 24);
    let steps = computed;
    // Both replicas agree on where the episode is: B's handle names the
    // step A just applied, so it gets A's reply; a handle that names no
    // step gets the next one.
    let next_a = sa.act(&obs(1, 99)).await.unwrap();
    let again_b = sb.act(&obs(1, 100)).await.unwrap();
    assert!(again_b.replayed);
    assert_same(&again_b, &next_a, "B's resend of A's step");
    let next_b = cb.session(id.clone()).act(&obs(1, 100)).await.unwrap().step;
    assert_eq!(
        (next_a.step, next_b),
        (steps.len() as u64, steps.len() as u64 + 1)
    );
}
