//! End-to-end: the `adawam` command-line tool as a real process.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::adawam;

fn json_lines(out: &std::process::Output) -> Vec<serde_json::Value> {
    assert!(
        out.status.success(),
        "adawam failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad JSON line {l:?}: {e}")))
        .collect()
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn run_prints_chunks_router_decisions_and_timings() {
    let out = adawam(&[
        "run",
        "--json",
        "--steps",
        "3",
        "--batch",
        "2",
        "--mode",
        "forced:tr=1,vr=1",
    ]);
    let lines = json_lines(&out);
    assert_eq!(lines.len(), 6);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["step"], (i / 2) as u64);
        assert_eq!(l["sample"], (i % 2) as u64);
        let actions = l["actions"].as_array().unwrap();
        assert_eq!(actions.len(), 16);
        for row in actions {
            let row = row.as_array().unwrap();
            assert_eq!(row.len(), 7);
            assert!(row.iter().all(|v| v.as_f64().is_some_and(f64::is_finite)));
        }
        assert_eq!(l["router"]["text"], true);
        assert_eq!(l["router"]["visual"], true);
        assert!(l["timings_ms"]["video_dit"].as_f64().unwrap() > 0.0);
        assert!(l["subtask"].as_str().is_some_and(|s| !s.is_empty()));
    }
    // Two samples with different seeds get different actions.
    assert_ne!(lines[0]["actions"], lines[1]["actions"]);
}

#[test]
fn action_only_never_runs_the_reasoning_modules() {
    let task = "put the red cube in the basket";
    let out = adawam(&[
        "run",
        "--json",
        "--steps",
        "2",
        "--mode",
        "action_only",
        "--task",
        task,
    ]);
    for l in json_lines(&out) {
        assert_eq!(l["router"]["text"], false);
        assert_eq!(l["router"]["visual"], false);
        assert_eq!(l["timings_ms"]["video_dit"], 0.0);
        assert_eq!(l["timings_ms"]["text_reasoner"], 0.0);
        assert_eq!(l["subtask"], task);
    }
}

#[test]
fn a_saved_model_directory_loads_like_the_embedded_one() {
    // models/default as a directory gives what the compiled-in copy gives.
    let copy = common::model_dir_with(|_| {});
    let dir = copy.path();
    let args = [
        "run",
        "--json",
        "--steps",
        "2",
        "--mode",
        "forced:tr=1,vr=1",
        "--seed",
        "4",
    ];
    let embedded = json_lines(&adawam(&args));
    let mut with_dir = args.to_vec();
    with_dir.extend(["--model-dir", dir.to_str().unwrap()]);
    let from_dir = json_lines(&adawam(&with_dir));
    assert_eq!(embedded.len(), from_dir.len());
    for (a, b) in embedded.iter().zip(&from_dir) {
        assert_eq!(a["actions"], b["actions"]);
        assert_eq!(a["subtask"], b["subtask"]);
    }
    // An untrained directory from `init-model` loads and runs too.
    let tmp = tempfile::tempdir().unwrap();
    let seeded = tmp.path().join("m");
    let out = adawam(&["init-model", "--out", seeded.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let mut with_seeded = args.to_vec();
    with_seeded.extend(["--model-dir", seeded.to_str().unwrap()]);
    let untrained = json_lines(&adawam(&with_seeded));
    assert_eq!(untrained.len(), 2);
    assert_ne!(untrained[0]["actions"], embedded[0]["actions"]);
}

#[test]
fn images_are_resized_and_dreams_are_written() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("front.png");
    image::RgbImage::from_fn(100, 80, |x, y| image::Rgb([x as u8, y as u8, 128]))
        .save(&png)
        .unwrap();
    let dreams = tmp.path().join("dreams");
    let image_arg = format!("front={}", png.display());
    let out = adawam(&[
        "run",
        "--json",
        "--mode",
        "forced:tr=0,vr=1",
        "--image",
        &image_arg,
        "--dreams-dir",
        dreams.to_str().unwrap(),
    ]);
    let lines = json_lines(&out);
    assert_eq!(
        lines[0]["dream_frames"], 4,
        "K = 2 future frames x 2 cameras"
    );
    let mut files: Vec<_> = std::fs::read_dir(&dreams)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert_eq!(files.len(), 4);
    for f in files {
        let img = image::open(&f).unwrap();
        assert_eq!((img.width(), img.height()), (64, 64), "{}", f.display());
    }
}

#[test]
fn bad_arguments_fail_with_a_message_that_names_the_problem() {
    let cases: [(&[&str], &str); 5] = [
        (&["run", "--mode", "sometimes"], "mode `sometimes`"),
        (
            &["run", "--state", "1,2"],
            "observation.state: has 2 values, the model expects 8",
        ),
        (
            &["run", "--model-dir", "/nonexistent/model"],
            "/nonexistent/model",
        ),
        (&["run", "--task", "   "], "task: must not be empty"),
        (&["run", "--device", "tpu"], "device `tpu`"),
    ];
    for (args, want) in cases {
        let out = adawam(args);
        assert!(!out.status.success(), "{args:?} should fail");
        let err = stderr(&out);
        assert!(err.contains(want), "{args:?}: expected `{want}` in:\n{err}");
    }
    let tmp = tempfile::tempdir().unwrap();
    let junk = tmp.path().join("junk.png");
    std::fs::write(&junk, b"not an image").unwrap();
    let out = adawam(&["run", "--image", &format!("front={}", junk.display())]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("junk.png"), "{}", stderr(&out));
}

/// `adawam inspect --markdown` (the default's tensor table) and
/// docs/model-format.md.
fn tensor_table_and_doc() -> (String, String) {
    let out = adawam(&["inspect", "--markdown"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let doc = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/model-format.md"
    ))
    .unwrap();
    (String::from_utf8_lossy(&out.stdout).into_owned(), doc)
}

#[test]
fn the_tensor_table_in_the_docs_matches_the_model() {
    let (table, doc) = tensor_table_and_doc();
    let begin = doc
        .find("<!-- tensor-table:begin -->\n")
        .expect("begin marker")
        + "<!-- tensor-table:begin -->\n".len();
    let end = doc.find("<!-- tensor-table:end -->").expect("end marker");
    assert_eq!(
        &doc[begin..end],
        table,
        "docs/model-format.md is stale: regenerate with `adawam inspect --markdown`"
    );
}

/// Whether `name` matches `pattern`, segment by segment (`.`): `{i}` is
/// any index, `{a,b}` any of its alternatives, anything else itself.
fn matches_pattern(pattern: &str, name: &str) -> bool {
    let (p, n): (Vec<&str>, Vec<&str>) = (pattern.split('.').collect(), name.split('.').collect());
    p.len() == n.len()
        && p.iter().zip(&n).all(|(p, n)| {
            match p.strip_prefix('{').and_then(|p| p.strip_suffix('}')) {
                Some("i") => !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()),
                Some(alts) => alts.split(',').any(|a| a == *n),
                None => p == n,
            }
        })
}

#[test]
fn the_tensor_patterns_in_the_docs_cover_the_model_exactly() {
    let (table, doc) = tensor_table_and_doc();
    let names: Vec<String> = table
        .lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split('`').next().map(str::to_string))
        .collect();
    assert!(names.len() > 100, "{} tensors", names.len());
    let begin = doc
        .find("<!-- tensor-patterns:begin -->")
        .expect("begin marker");
    let end = doc
        .find("<!-- tensor-patterns:end -->")
        .expect("end marker");
    // (the row's patterns, whether it is optional)
    let rows: Vec<(Vec<String>, bool)> = doc[begin..end]
        .lines()
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let cells: Vec<&str> = l.split(" | ").collect();
            let patterns = cells[0]
                .split('`')
                .skip(1)
                .step_by(2)
                .map(str::to_string)
                .collect();
            (
                patterns,
                cells.get(1).is_some_and(|c| c.contains("*optional*")),
            )
        })
        .collect();
    assert!(rows.len() > 30, "{} rows", rows.len());
    for n in &names {
        let hits: Vec<&Vec<String>> = rows
            .iter()
            .filter(|(ps, _)| ps.iter().any(|p| matches_pattern(p, n)))
            .map(|(ps, _)| ps)
            .collect();
        assert_eq!(
            hits.len(),
            1,
            "docs/model-format.md: `{n}` matches {} rows of the by-module table: {hits:?}",
            hits.len()
        );
    }
    for (ps, optional) in &rows {
        assert!(
            *optional
                || names
                    .iter()
                    .any(|n| ps.iter().any(|p| matches_pattern(p, n))),
            "docs/model-format.md: no tensor of the default matches the row {ps:?}"
        );
    }
}

#[test]
fn every_serve_flag_and_variable_is_documented() {
    let out = adawam(&["serve", "--help"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let help = String::from_utf8_lossy(&out.stdout).into_owned();
    let doc = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/configuration.md"
    ))
    .unwrap();
    let mut seen = 0;
    for word in
        help.split(|c: char| c.is_whitespace() || c == '[' || c == ']' || c == '=' || c == ',')
    {
        let is_flag = word.starts_with("--") && word.len() > 2 && word != "--help";
        let is_var = word.starts_with("ADAWAM_");
        if is_flag || is_var {
            let w = word.trim_end_matches(':');
            assert!(
                doc.contains(w),
                "`{w}` from `adawam serve --help` is not in docs/configuration.md"
            );
            seen += 1;
        }
    }
    assert!(
        seen >= 30,
        "parsed only {seen} flags and variables from --help"
    );
}

#[test]
fn an_unreachable_session_store_stops_start_up_without_leaking_its_password() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port(); // nothing listens there once the listener is dropped
    let url = format!("redis://:hunter2@127.0.0.1:{port}");
    let out = common::serve_command(&["--redis-url", &url])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains(&format!("cannot reach Redis at 127.0.0.1:{port}")),
        "{err}"
    );
    assert!(!err.contains("hunter2"), "the password leaked: {err}");
}

#[test]
fn convert_fastwam_then_run_gives_the_reference_actions_and_dumps_every_stage() {
    let (_tmp, rel) = common::fastwam_release();
    let p = |name: &str| rel.join(name).display().to_string();
    let (out, model) = common::convert_fastwam(&rel);
    let model = model.display().to_string();
    assert!(out.status.success(), "convert: {}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("model.safetensors") && text.contains("vae.safetensors"),
        "{text}"
    );

    let inputs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rel.join("inputs.json")).unwrap()).unwrap();
    let state: Vec<String> = inputs["states"][0]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap().to_string())
        .collect();
    let state = state.join(",");
    let agent = format!("agentview={}", p("agentview0.png"));
    let wrist = format!("wrist={}", p("wrist0.png"));
    let dump = p("stages.safetensors");
    let task = inputs["tasks"][0].as_str().unwrap();
    let base = [
        "run",
        "--model-dir",
        &model,
        "--image",
        &agent,
        "--image",
        &wrist,
        "--state",
        &state,
        "--task",
        task,
    ];
    let mut args = base.to_vec();
    args.extend([
        "--mode",
        "action_only",
        "--reference-noise",
        "--seed",
        "42",
        "--json",
        "--dump",
        &dump,
    ]);
    let lines = json_lines(&adawam(&args));
    assert_eq!(lines.len(), 1);
    let got = lines[0]["actions"].as_array().unwrap();
    let want = inputs["actions"][0].as_array().unwrap();
    assert_eq!(got.len(), 32);
    for (g, w) in got.iter().zip(want) {
        for (a, b) in g.as_array().unwrap().iter().zip(w.as_array().unwrap()) {
            let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
    }
    // Five named tensors per chunk (no dream in action-only).
    let names: Vec<String> =
        adawam_models::tensor_source::TensorSource::shapes(std::path::Path::new(&dump))
            .unwrap()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
    for n in [
        "vae_latent",
        "text_embedding",
        "action_velocity0",
        "actions_normalized",
        "actions",
    ] {
        assert!(names.contains(&format!("step0.sample0.{n}")), "{names:?}");
    }

    // IDM: the dream is decoded to 1 + 4 + 4 frames of the canvas.
    let dreams = rel.join("dreams");
    let mut args = base.to_vec();
    let dreams_arg = dreams.display().to_string();
    args.extend(["--mode", "always_visual", "--dreams-dir", &dreams_arg]);
    let out = adawam(&args);
    assert!(out.status.success(), "idm run: {}", stderr(&out));
    let frames = std::fs::read_dir(&dreams).unwrap().count();
    assert_eq!(frames, 9);
    let f = image::open(dreams.join("s0_step0_f8.png")).unwrap();
    assert_eq!((f.width(), f.height()), (448, 224));

    // inspect loads the directory strictly and lists every file's tensors.
    let out = adawam(&["inspect", "--model-dir", &model]);
    assert!(out.status.success(), "inspect: {}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    for needle in [
        "Fast-WAM",
        "mot.mixtures.video.patch_embedding.weight",
        "encoder.conv1.weight",
        "token_embedding.weight",
    ] {
        assert!(text.contains(needle), "{needle} not in {text}");
    }

    // A Fast-WAM checkpoint has no router: adaptive is refused, saying why.
    let mut args = base.to_vec();
    args.extend(["--mode", "adaptive"]);
    let out = adawam(&args);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("no router"), "{}", stderr(&out));
}

#[test]
fn init_model_needs_an_explicit_out_and_writes_nothing_without_it() {
    // Run where the old default (`models/default`) would have landed.
    let tmp = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(common::adawam_bin())
        .arg("init-model")
        .current_dir(tmp.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--out"), "{}", stderr(&out));
    assert!(!tmp.path().join("models").exists());
}

#[test]
fn run_exits_quietly_when_its_reader_goes_away() {
    use std::io::Read;
    let mut child = std::process::Command::new(common::adawam_bin())
        .args(["run", "--steps", "50"])
        .env_remove("ADAWAM_MODEL_DIR")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = [0u8; 16];
    child
        .stdout
        .as_mut()
        .unwrap()
        .read_exact(&mut first)
        .unwrap();
    drop(child.stdout.take()); // like `| head` closing the pipe
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {err}", out.status);
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn key_weights_must_name_configured_keys() {
    for (weights, want) in [
        (
            "nobody=2",
            "`nobody` is not the name of a configured API key",
        ),
        ("lab-a=0", "at least 1"),
        ("lab-a", "NAME=WEIGHT"),
    ] {
        let out = common::serve_command(&["--key-weights", weights])
            .env("ADAWAM_API_KEYS", "lab-a:k3y-of-lab-a-0123456789abcdef")
            .output()
            .unwrap();
        assert!(!out.status.success(), "{weights} was accepted");
        assert!(stderr(&out).contains(want), "{weights}: {}", stderr(&out));
    }
}
