//! End-to-end: `adawam-train` makes a model directory from a config, the real
//! server serves it, and `adawam-eval` evaluates the five variants against
//! that server over HTTP.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;

use common::{workspace_bin, Server};

/// A run small enough for CI: 3 demonstrations, a few steps of each stage,
/// one DAgger round of two rollouts.
const SMALL: &str = r#"
seed = 3
threads = 1
[data]
demos = 3
validation_demos = 2
noise_aim = 0.006
noise_jitter = 0.004
stride = 8
p_stale_subtask = 0.3
p_task_as_subtask = 0.15
p_foresight = 0.5
[stage1]
steps = 6
batch_size = 4
lr = 1e-3
min_lr = 1e-4
warmup = 2
weight_decay = 0.01
grad_clip = 1.0
eval_every = 3
bce_weight = 0.5
reconstruction_weight = 1.0
latent_scale_weight = 0.1
[stage2]
steps = 4
batch_size = 4
lr = 1e-3
min_lr = 1e-4
warmup = 1
weight_decay = 0.01
grad_clip = 1.0
eval_every = 2
transition_window = 8
rename_objects = 0.5
[dagger]
rounds = 1
episodes = 2
rollout_batch = 2
stride = 4
modes = ["adaptive", "always_visual"]
demo_fraction = 0.5
aggregate_text_bce = true
steps = 2
batch_size = 4
lr = 1e-4
min_lr = 1e-5
warmup = 1
weight_decay = 0.01
grad_clip = 1.0
eval_every = 2
[refit_visual]
visual_window = 1
steps = 2
batch_size = 4
lr = 1e-3
min_lr = 1e-4
warmup = 1
weight_decay = 0.0
grad_clip = 1.0
eval_every = 2
[action_prefix]
max_delay = 3
prefix_summary = true
p_given = 0.5
rollout_delays = [2]
rounds = 1
episodes = 1
demo_fraction = 0.5
action_draws = 2
steps = 2
batch_size = 4
lr = 1e-3
min_lr = 1e-4
warmup = 1
weight_decay = 0.01
grad_clip = 1.0
eval_every = 2
[action_prefix.polish]
p_given = 0.25
rollout_delays = [0]
rollout_noise_scale = 0.125
rounds = 1
demo_fraction = 0.5
steps = 2
batch_size = 4
lr = 1e-4
min_lr = 1e-5
warmup = 1
weight_decay = 0.01
grad_clip = 1.0
eval_every = 2
[serve]
action_noise_scale = 0.5
"#;

#[test]
fn a_trained_checkpoint_is_served_and_evaluated_in_closed_loop() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("small.toml");
    std::fs::write(&cfg, SMALL).unwrap();
    let model = dir.path().join("model");
    let out = Command::new(workspace_bin("adawam-train"))
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            model.to_str().unwrap(),
            "--no-progress",
        ])
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "adawam-train failed: {log}");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["demos"], 3);
    assert!(report["stage1"]["action_fm"].as_f64().unwrap().is_finite());
    for f in [
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "training.toml",
        "training-log.txt",
        "training.json",
        "loss.csv",
        "loss.png",
        "loss-stage2.png",
        "loss-dagger.png",
        "checkpoints/stage1/model.safetensors",
    ] {
        assert!(model.join(f).exists(), "{f} missing; log: {log}");
    }
    partial_runs_change_only_their_tensors(&cfg, &model, dir.path());
    // The DAgger round rolled the policy out on both worlds, to the end of
    // each episode (240 steps, 4 per chunk, unless solved), and labelled
    // every chunk boundary.
    let round = &report["dagger"][0];
    assert_eq!(round["episodes"], 2, "{report}");
    let chunks = round["chunks"].as_u64().unwrap();
    assert!((2..=120).contains(&chunks), "{round}");
    assert_eq!(round["samples"], chunks);
    assert!(log.contains("DAgger round 1/1: the policy solved"), "{log}");
    // Train rows every step (eval_every / 10 rounds up to 1), validation
    // rows at the evaluation steps: 6 + 2 for stage 1, 4 + 2 for stage 2,
    // 2 + 1 for the DAgger round and 4 + 2 for stage 2 again.
    let csv = std::fs::read_to_string(model.join("loss.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 23, "{csv}");
    assert_eq!(rows.iter().filter(|r| r.starts_with("3,")).count(), 3);
    assert_eq!(
        rows.iter()
            .filter(|r| r.starts_with("1,") && r.contains(",val,"))
            .count(),
        2
    );
    assert!(rows.iter().all(|r| r.split(',').count() == 14));
    // The normalization comes from the demonstrations, not the identity.
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.join("config.json")).unwrap()).unwrap();
    assert_ne!(config["normalization"]["action_std"][0], 1.0);
    // The model states the stride it was trained to be executed at: the
    // DAgger rounds' (4), not stage 1's (8).
    assert_eq!(config["action"]["execute_len"], 4, "{config}");
    // A bad config is refused with the field's name.
    std::fs::write(&cfg, SMALL.replace("stride = 8", "stride = 0")).unwrap();
    let bad = Command::new(workspace_bin("adawam-train"))
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            dir.path().join("x").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("data.stride"));
    // A DAgger stride longer than the model's chunk is refused before any
    // work: no output directory is made.
    std::fs::write(&cfg, SMALL.replace("stride = 4", "stride = 17")).unwrap();
    let never = dir.path().join("never");
    let bad = Command::new(workspace_bin("adawam-train"))
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            never.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("dagger.stride"));
    assert!(!never.exists());

    // Serve it and evaluate every variant, one episode per split.
    let server = Server::start(&["--model-dir", model.to_str().unwrap()]);
    let results = dir.path().join("eval");
    let out = Command::new(workspace_bin("adawam-eval"))
        .args([
            "--url",
            &server.http,
            "--episodes",
            "1",
            "--concurrency",
            "2",
            "--out",
            results.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "adawam-eval failed: {}\nserver: {}",
        String::from_utf8_lossy(&out.stderr),
        server.log()
    );
    let table = String::from_utf8_lossy(&out.stdout);
    assert_eq!(table.lines().count(), 2 + 10, "{table}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("summary.json")).unwrap())
            .unwrap();
    let rows = s["summary"].as_array().unwrap();
    assert_eq!(rows.len(), 10);
    let rate = |variant: &str, key: &str| -> Vec<f64> {
        rows.iter()
            .filter(|r| r["variant"] == variant)
            .map(|r| r[key].as_f64().unwrap())
            .collect()
    };
    // What each variant forces, as the server reported it chunk by chunk.
    assert_eq!(rate("action_only", "text_fire_rate"), [0.0, 0.0]);
    assert_eq!(rate("action_only", "visual_fire_rate"), [0.0, 0.0]);
    assert_eq!(rate("always_visual", "visual_fire_rate"), [1.0, 1.0]);
    assert_eq!(rate("no_text_reasoning", "text_fire_rate"), [0.0, 0.0]);
    assert_eq!(rate("no_visual_reasoning", "visual_fire_rate"), [0.0, 0.0]);
    for r in rows {
        assert!(r["episode_chunks"].as_f64().unwrap() >= 1.0, "{r}");
        assert!(r["step_latency_ms"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["step_compute_ms"].as_f64().unwrap() > 0.0, "{r}");
    }
    let episodes: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("episodes.json")).unwrap())
            .unwrap();
    let episodes = episodes.as_array().unwrap();
    assert_eq!(episodes.len(), 10);
    for e in episodes {
        // An episode ends on success or after the world's 240 steps.
        let steps = e["env_steps"].as_u64().unwrap();
        assert!(e["success"].as_bool().unwrap() || steps == 240, "{e}");
        assert_eq!(
            e["latency_ms"].as_array().unwrap().len() as u64,
            e["chunks"].as_u64().unwrap()
        );
    }
    for f in ["results.md", "success.png", "time.png", "fire-rates.png"] {
        assert!(results.join(f).exists(), "{f}");
    }
}

/// `--refit-visual` on the trained `model` changes the `<VR>` row of
/// `router.out` and nothing else; `--reasoner-only` changes only the text
/// reasoner's tensors; `--action-prefix` only the ActionDiT's, gains the
/// prefix summary's weight (from zero: trained), and records the delay it
/// trained and the summary in the model's config; `--action-prefix-polish`
/// on that model changes only ActionDiT tensors again and keeps both.
fn partial_runs_change_only_their_tensors(
    cfg: &std::path::Path,
    model: &std::path::Path,
    dir: &std::path::Path,
) {
    use adawam_models::AdaWam;
    let vars = |d: &std::path::Path| {
        AdaWam::load_dir(d, &Default::default())
            .unwrap()
            .var_store()
            .variables()
    };
    let changed_from = |flag: &str, from: &std::path::Path| {
        let base = vars(from);
        let to = dir.join(flag.trim_start_matches('-'));
        let out = Command::new(workspace_bin("adawam-train"))
            .args([
                "--config",
                cfg.to_str().unwrap(),
                flag,
                "--resume-stage1",
                from.to_str().unwrap(),
                "--out",
                to.to_str().unwrap(),
                "--no-progress",
            ])
            .output()
            .unwrap();
        let log = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{flag} failed: {log}");
        let v = vars(&to);
        let mut names: Vec<String> = base
            .iter()
            .filter(|(n, t)| !t.equal(&v[n.as_str()]))
            .map(|(n, _)| n.clone())
            .collect();
        names.sort();
        (base, names, v)
    };
    let changed = |flag: &str| changed_from(flag, model);
    let (base, names, v) = changed("--refit-visual");
    assert_eq!(names, ["router.out.bias", "router.out.weight"]);
    for t in ["router.out.bias", "router.out.weight"] {
        // Row 0 is <TR>: bit for bit; row 1, <VR>, moved.
        assert!(
            base[t].get(0).equal(&v[t].get(0)),
            "{t}: the <TR> row moved"
        );
        assert!(
            !base[t].get(1).equal(&v[t].get(1)),
            "{t}: the <VR> row did not move"
        );
    }
    let (_, names, _) = changed("--reasoner-only");
    assert!(!names.is_empty(), "--reasoner-only trained nothing");
    assert!(
        names.iter().all(|n| n.starts_with("text_reasoner.")),
        "--reasoner-only changed {names:?}"
    );
    let (_, names, v) = changed("--action-prefix");
    assert!(!names.is_empty(), "--action-prefix trained nothing");
    let gained = &v[adawam_models::action_dit::PREFIX_SUMMARY_WEIGHT];
    assert!(
        !gained.equal(&gained.zeros_like()),
        "the prefix summary's weight did not train"
    );
    assert_eq!(v.len(), base.len() + 1);
    assert!(
        names.iter().all(|n| n.starts_with("action_dit.")),
        "--action-prefix changed {names:?}"
    );
    let config: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("action-prefix").join("config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(config["action_dit"]["max_prefix_delay"], 3);
    assert_eq!(config["action_dit"]["prefix_summary"], true);
    let (prefixed, names, v) = changed_from("--action-prefix-polish", &dir.join("action-prefix"));
    assert!(!names.is_empty(), "--action-prefix-polish trained nothing");
    assert!(
        names.iter().all(|n| n.starts_with("action_dit.")),
        "--action-prefix-polish changed {names:?}"
    );
    assert_eq!(v.len(), prefixed.len());
    let config: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("action-prefix-polish").join("config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(config["action_dit"]["max_prefix_delay"], 3);
    assert_eq!(config["action_dit"]["prefix_summary"], true);
    // [serve] is written into the model it made; the polish pass's rollouts
    // sampled at its own rollout_noise_scale, the first pass's at the prior.
    assert_eq!(config["action_dit"]["flow"]["noise_scale"], 0.5);
    let log = |run: &str| std::fs::read_to_string(dir.join(run).join("training-log.txt")).unwrap();
    assert!(log("action-prefix").contains("initial noise 1)"));
    assert!(log("action-prefix-polish").contains("initial noise 0.125)"));
    // The first pass's action_draws, inherited by the polish pass.
    for run in ["action-prefix", "action-prefix-polish"] {
        assert!(
            log(run).contains("flow-matching draws per sample: 2"),
            "{run}: {}",
            log(run)
        );
    }
}
