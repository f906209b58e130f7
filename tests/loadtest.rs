//! The load generator (`adawam-load`, loadtests/) against a real
//! `adawam serve`: every target and pattern runs, stays within its bounds,
//! counts what the server counted, and writes its JSON and PNG plots.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;

use common::{load_bin, Server};

fn load(args: &[&str]) -> serde_json::Value {
    let out = Command::new(load_bin()).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "adawam-load {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

#[test]
fn every_target_and_pattern_runs_bounded_and_reports() {
    let s = Server::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    for (target, url) in [
        ("grpc", s.grpc.as_str()),
        ("http", s.http.as_str()),
        ("openpi", s.openpi.as_str()),
    ] {
        for pattern in ["closed", "open"] {
            let out = dir.path().join(format!("{target}-{pattern}"));
            let out_s = out.to_str().unwrap();
            let mut args = vec![
                "run",
                "--quiet",
                "--target",
                target,
                "--url",
                url,
                "--metrics-url",
                &s.http,
                "--pattern",
                pattern,
                "--sessions",
                "4",
                "--duration-secs",
                "20",
                "--max-requests",
                "24",
                "--rate",
                "40",
                "--label",
                target,
                "--out",
                out_s,
                "--mode",
                "action_only@3",
                "--mode",
                "forced:tr=0,vr=1@1",
            ];
            if target == "openpi" {
                args.truncate(args.len() - 4);
            }
            let status = Command::new(load_bin()).args(&args).output().unwrap();
            assert!(
                status.status.success(),
                "{target} {pattern}: {}",
                String::from_utf8_lossy(&status.stderr)
            );
            let summary: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                    .unwrap();
            let requests = summary["requests"].as_u64().unwrap();
            assert!(
                requests <= 24,
                "{target} {pattern}: the request bound holds ({requests})"
            );
            let ok = summary["ok"].as_u64().unwrap();
            let shed = summary["errors"]["NO_IDLE_SESSION"].as_u64().unwrap_or(0);
            assert_eq!(
                ok + shed,
                requests,
                "{target} {pattern}: no server errors: {summary}"
            );
            assert!(ok >= 4, "{target} {pattern}: {summary}");
            assert_eq!(
                summary["server"]["chunks"].as_f64().unwrap(),
                ok as f64,
                "{target} {pattern}: the server produced exactly the chunks the generator got"
            );
            if target != "openpi" {
                // One session in four is forced to dream.
                let vr = summary["visual_fire_rate"].as_f64().unwrap();
                assert!(vr > 0.0 && vr < 1.0, "{target} {pattern}: <VR> rate {vr}");
                assert_eq!(vr, summary["server"]["visual_fire_rate"].as_f64().unwrap());
                assert!(summary["compute_ms"]["p50"].as_f64().unwrap() > 0.0);
            }
            for png in ["latency_cdf.png", "timeline.png"] {
                let b = std::fs::read(out.join(png)).unwrap();
                assert!(b.starts_with(b"\x89PNG"), "{png}");
            }
        }
    }
}

#[test]
fn in_process_and_memory_measurements_run() {
    let r = load(&[
        "in-process",
        "--batch",
        "4",
        "--vr-fraction",
        "0.25",
        "--seconds",
        "0.3",
        "--torch-threads",
        "1",
    ]);
    assert_eq!(r["batch"], 4);
    assert_eq!(r["vr_fired"].as_f64().unwrap(), 0.25, "{r}");
    assert!(r["chunks_per_s"].as_f64().unwrap() > 0.0);

    let s = Server::start(&[]);
    let pid = s.child.id().to_string();
    let m = load(&[
        "memory", "--url", &s.http, "--pid", &pid, "--active", "3", "--idle", "50",
    ]);
    assert_eq!(
        (m["active"].as_u64(), m["idle"].as_u64()),
        (Some(3), Some(50))
    );
    assert!(m["baseline_mib"].as_f64().unwrap() > 10.0, "{m}");
    // It closes what it made.
    let body = std::thread::spawn({
        let url = format!("{}/metrics", s.http);
        move || {
            tokio::runtime::Runtime::new()
                .unwrap()
                .block_on(async { reqwest::get(&url).await.unwrap().text().await.unwrap() })
        }
    })
    .join()
    .unwrap();
    let active = body
        .lines()
        .find(|l| l.starts_with("adawam_active_sessions "))
        .and_then(|l| l.rsplit(' ').next()?.parse::<f64>().ok());
    assert_eq!(active, Some(0.0), "every session was closed");
}

#[test]
fn a_random_fastwam_checkpoint_is_written_in_the_real_layout_and_loads_strictly() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("fastwam-tiny");
    let model_s = model.to_str().unwrap();
    let run = |args: &[&str]| -> serde_json::Value {
        let out = Command::new(load_bin()).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "adawam-load {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let saved = run(&["fastwam", "--config", "tiny", "--save", model_s]);
    assert!(saved["save_s"].as_f64().unwrap() > 0.0);
    let drawn = saved["parameters"].as_f64().unwrap();
    assert!(drawn > 1e5, "{saved}");
    // The strict loader takes every tensor of the file: the layout is the real one.
    let loaded = run(&["fastwam", "--model-dir", model_s, "--load-only"]);
    assert_eq!(loaded["parameters"].as_f64().unwrap(), drawn);
    assert_eq!(loaded["weights"], model_s);
    assert!(loaded["peak_rss_mib"].as_f64().unwrap() > 0.0);
}
