//! Overload, in the style of Triton's L0 suites: a real server is offered
//! three times the throughput it can sustain for 60 s. The requests it
//! admits keep a bounded latency, the rest are refused at once with
//! RESOURCE_EXHAUSTED / 429 and Retry-After, its memory stays flat, and it
//! serves normally afterwards. Bounded: 8 s of calibration, three 20 s
//! windows of overload, each capped in requests as well as time.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::{load_bin, metric, raw_image, rss_kib, Server};
use serde_json::{json, Value as Json};

/// Runs adawam-load and returns its summary.json (`args` hold `--out`).
fn load(args: &[String]) -> Json {
    let out = Command::new(load_bin()).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "adawam-load {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = args
        .iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1))
        .expect("--out");
    serde_json::from_str(&std::fs::read_to_string(format!("{dir}/summary.json")).unwrap()).unwrap()
}

fn args(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

fn act_body() -> Json {
    let img = raw_image(64, 64, 3, 7);
    json!({"images": {"front": img.clone(), "wrist": img}, "state": vec![0.0f32; 8]})
}

async fn create(c: &reqwest::Client, base: &str, mode: &str) -> String {
    let created: Json = c
        .post(format!("{base}/v1/sessions"))
        .json(&json!({"task": "put the red cube in the basket", "mode": mode}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    created["session_id"].as_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread")]
async fn three_times_capacity_is_refused_with_retry_after_and_stays_bounded() {
    let s = Server::start(&["--queue-capacity", "16", "--max-batch", "8"]);
    let pid = s.child.id();
    let dir = tempfile::tempdir().unwrap();
    let out = |name: &str| dir.path().join(name).to_str().unwrap().to_string();

    // Capacity: 16 robots that ask again as soon as a chunk arrives.
    let mut calibrate = args(&[
        "run",
        "--quiet",
        "--target",
        "http",
        "--pattern",
        "closed",
        "--control-hz",
        "0",
        "--sessions",
        "16",
        "--duration-secs",
        "8",
        "--max-requests",
        "20000",
        "--mode",
        "action_only",
    ]);
    calibrate.extend([
        "--url".into(),
        s.http.clone(),
        "--out".into(),
        out("capacity"),
    ]);
    let cap = tokio::task::spawn_blocking(move || load(&calibrate))
        .await
        .unwrap();
    let capacity = cap["throughput"].as_f64().unwrap();
    assert!(
        capacity > 0.0 && cap["errors"].as_object().unwrap().is_empty(),
        "{cap}"
    );
    let rate = 3.0 * capacity;

    // A probe beside the load: every 429 it gets must say when to retry.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let probe = {
        let (base, stop) = (s.http.clone(), std::sync::Arc::clone(&stop));
        tokio::spawn(async move {
            let c = reqwest::Client::new();
            let id = create(&c, &base, "action_only").await;
            let (mut ok, mut refused, mut other) = (0u32, 0u32, Vec::new());
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let r = c
                    .post(format!("{base}/v1/sessions/{id}/act"))
                    .json(&act_body())
                    .send()
                    .await
                    .unwrap();
                match r.status().as_u16() {
                    200 => ok += 1,
                    429 => {
                        assert!(
                            r.headers().get("retry-after").is_some(),
                            "a 429 without Retry-After"
                        );
                        let b: Json = r.json().await.unwrap();
                        assert_eq!(b["error"]["code"], "RESOURCE_EXHAUSTED", "{b}");
                        refused += 1;
                    }
                    s => other.push(s),
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            (ok, refused, other)
        })
    };

    // 3x capacity, open loop (Poisson arrivals), in three 20 s windows.
    let mut windows = Vec::new();
    let mut rss = vec![(0.0, rss_kib(pid))];
    let t0 = Instant::now();
    for w in 0..3 {
        let mut a = args(&[
            "run",
            "--quiet",
            "--target",
            "http",
            "--pattern",
            "open",
            "--sessions",
            "64",
            "--duration-secs",
            "20",
            "--max-requests",
            "60000",
            "--mode",
            "action_only",
        ]);
        a.extend([
            "--rate".into(),
            format!("{rate:.1}"),
            "--url".into(),
            s.http.clone(),
            "--out".into(),
            out(&format!("overload{w}")),
        ]);
        windows.push(tokio::task::spawn_blocking(move || load(&a)).await.unwrap());
        rss.push((t0.elapsed().as_secs_f64(), rss_kib(pid)));
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (probe_ok, probe_refused, probe_other) = probe.await.unwrap();

    let mut p99 = Vec::new();
    let (mut admitted, mut refused) = (0.0, 0.0);
    for w in &windows {
        let errors = w["errors"].as_object().unwrap();
        for (code, n) in errors {
            assert!(
                code == "RESOURCE_EXHAUSTED" || code == "NO_IDLE_SESSION",
                "overload answered {code} x{n}: {w}"
            );
        }
        admitted += w["ok"].as_f64().unwrap();
        refused += errors
            .get("RESOURCE_EXHAUSTED")
            .and_then(Json::as_f64)
            .unwrap_or(0.0);
        p99.push(w["latency_ms"]["p99"].as_f64().unwrap());
    }
    let summary = format!(
        "capacity {capacity:.1}/s (p99 {:.1} ms); offered {rate:.1}/s; admitted {admitted}, \
         refused {refused}; admitted p99 by window {p99:?} ms; RSS (s, KiB) {rss:?}; \
         probe ok {probe_ok} refused {probe_refused}",
        cap["latency_ms"]["p99"].as_f64().unwrap_or(0.0)
    );
    println!("{summary}");
    assert!(
        refused > 0.0,
        "nothing was refused at 3x capacity: {summary}"
    );
    assert!(admitted > 0.0, "nothing was admitted: {summary}");
    assert!(probe_other.is_empty(), "probe statuses {probe_other:?}");
    // Bounded, not growing: an unbounded queue at 3x would add ~2/3 of
    // every second waited to every later request, so the last window's p99
    // would be many times the first's. (A ratio within one run.)
    assert!(
        p99[2] <= 3.0 * p99[0].max(1.0),
        "the admitted p99 grew under sustained overload: {summary}"
    );
    // Memory flat: no growth from the first window to the last beyond noise.
    let (after_first, last) = (rss[1].1 as f64, rss[3].1 as f64);
    assert!(
        last <= after_first * 1.2 + 16_384.0,
        "RSS grew under overload: {summary}"
    );
    // And afterwards the server is idle and serves normally.
    let c = reqwest::Client::new();
    let m = c.get(format!("{}/metrics", s.http)).send().await.unwrap();
    let text = m.text().await.unwrap();
    assert_eq!(metric(&text, "adawam_queue_depth"), 0.0);
    let id = create(&c, &s.http, "adaptive").await;
    let r = c
        .post(format!("{}/v1/sessions/{id}/act", s.http))
        .json(&act_body())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}
