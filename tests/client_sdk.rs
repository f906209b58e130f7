//! The Rust SDK (`adawam-client`) against a real `adawam serve` on 127.0.0.1.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use adawam_client::{
    ActionChunkBroker, BrokeredSession, Client, ClientError, Image, Merge, Observation,
    RealtimeConfig, RealtimeExecutor, SessionConfig,
};
use common::Server;

fn obs(fill: u8) -> Observation {
    let frame = |f: u8| Image::Raw {
        height: 64,
        width: 64,
        channels: 3,
        data: vec![f; 64 * 64 * 3],
    };
    Observation {
        images: vec![
            ("front".into(), frame(fill)),
            ("wrist".into(), frame(fill / 2)),
        ],
        state: vec![0.25; 8],
        client_timestamp: Some(3.0),
        prefix: None,
    }
}

fn config(mode: &str) -> SessionConfig {
    SessionConfig {
        task: "put the red cube in the basket".into(),
        mode: mode.into(),
        seed: 11,
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_and_http_sessions_agree_and_errors_are_typed() {
    let s = Server::start(&[]);
    let grpc = Client::grpc(s.grpc.clone()).await.unwrap();
    let http = Client::http(s.http.clone());
    // Both transports describe the embedded default alike, with the
    // execution stride it was trained for.
    let (ma, mb) = (
        grpc.model_info().await.unwrap(),
        http.model_info().await.unwrap(),
    );
    assert_eq!(ma, mb);
    assert_eq!(
        (ma.action_dim, ma.chunk_len, ma.execute_len, ma.state_dim),
        (7, 16, Some(4), 8)
    );
    assert_eq!(ma.cameras.len(), 2, "{ma:?}");
    assert!(ma.parameters > 0 && !ma.name.is_empty(), "{ma:?}");
    for mode in ["adaptive", "forced:tr=1,vr=1", "action_only"] {
        let a = grpc.create_session(config(mode)).await.unwrap();
        let b = http.create_session(config(mode)).await.unwrap();
        for step in 0..2u8 {
            let ca = a.act(&obs(step * 40)).await.unwrap();
            let cb = b.act(&obs(step * 40)).await.unwrap();
            assert_eq!(
                (ca.step, ca.horizon, ca.action_dim),
                (u64::from(step), 16, 7)
            );
            assert_eq!(ca.client_timestamp, Some(3.0));
            assert_eq!(ca.router.visual, cb.router.visual, "{mode}");
            assert_eq!(ca.subtask, cb.subtask, "{mode}");
            // The default carries its input reference: both transports
            // report the same novelty of the same observation.
            let (na, nb) = (ca.router.input_novelty, cb.router.input_novelty);
            assert!(
                matches!((na, nb), (Some(x), Some(y)) if x > 0.0 && (x - y).abs() <= 1e-4),
                "{mode}: {na:?} {nb:?}"
            );
            let d = ca
                .actions
                .iter()
                .zip(&cb.actions)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(d <= 1e-4, "{mode} step {step}: gRPC and HTTP differ by {d}");
        }
        a.reset().await.unwrap();
        assert_eq!(
            a.act(&obs(0)).await.unwrap().step,
            0,
            "reset starts a new episode"
        );
        let a2 = a.clone();
        a.close().await.unwrap();
        assert!(matches!(
            a2.act(&obs(0)).await,
            Err(ClientError::NotFound(_))
        ));
        b.close().await.unwrap();
    }
    let sess = http.create_session(config("adaptive")).await.unwrap();
    let mut bad = obs(0);
    bad.state.pop();
    match sess.act(&bad).await {
        Err(ClientError::InvalidArgument(m)) => assert!(m.contains("observation.state"), "{m}"),
        other => panic!("{other:?}"),
    }
    let mut bad = obs(0);
    bad.images.pop();
    let grpc_sess = grpc.create_session(config("adaptive")).await.unwrap();
    assert!(
        matches!(grpc_sess.act(&bad).await, Err(ClientError::InvalidArgument(m)) if m.contains("missing camera"))
    );
    assert!(matches!(
        http.create_session(config("sometimes")).await,
        Err(ClientError::InvalidArgument(m)) if m.contains("mode")
    ));
}

#[tokio::test(flavor = "multi_thread")]
async fn a_brokered_session_hands_out_one_action_per_tick() {
    let s = Server::start(&[]);
    let client = Client::grpc(s.grpc.clone()).await.unwrap();
    let session = client.create_session(config("adaptive")).await.unwrap();
    let mut robot = BrokeredSession::new(
        session,
        ActionChunkBroker::new(4, Merge::WeightedAverage { new_weight: 0.5 }),
    );
    let mut requests = 0;
    for tick in 0..40u8 {
        let action = robot
            .tick(|| {
                requests += 1;
                obs(tick)
            })
            .await
            .unwrap();
        assert_eq!(action.len(), 7);
        assert!(action.iter().all(|v| v.is_finite()));
    }
    // 40 ticks of 16-action chunks refilled at 4 left: about one request per 12 ticks.
    assert!(
        (3..=8).contains(&requests),
        "{requests} requests for 40 ticks"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn connecting_to_a_closed_port_is_a_connect_error() {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    drop(listener);
    let err = Client::grpc(format!("http://127.0.0.1:{port}"))
        .await
        .unwrap_err();
    assert!(matches!(err, ClientError::Connect(_)), "{err:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn the_realtime_executor_runs_at_the_control_rate_and_sends_prefixes() {
    let s = Server::start(&[]);
    for client in [
        Client::grpc(s.grpc.clone()).await.unwrap(),
        Client::http(s.http.clone()),
    ] {
        let session = client.create_session(config("action_only")).await.unwrap();
        let mut exec = RealtimeExecutor::new(session, 100.0, RealtimeConfig::guided(8));
        let mut executed: Vec<Option<Vec<f32>>> = Vec::new();
        let stats = exec
            .run(60, || obs(30), |a| executed.push(a.map(<[f32]>::to_vec)))
            .await
            .unwrap();
        assert_eq!((stats.ticks, executed.len()), (60, 60));
        // The first chunk, then at least one asked for in the loop (more
        // when the server answers within the 8 ticks the queue lasts).
        assert!(stats.chunks >= 2, "{stats:?}");
        // Every chunk after the first was requested in the loop, with the
        // queued actions as its prefix, and its delay measured.
        assert_eq!(stats.delays.len(), stats.chunks - 1);
        assert_eq!(
            stats.stalls,
            executed.iter().filter(|a| a.is_none()).count()
        );
        assert!(executed
            .iter()
            .flatten()
            .all(|a| a.len() == 7 && a.iter().all(|x| x.is_finite())));
        let session = exec.finish().await.unwrap();
        session.close().await.unwrap();
    }
}
