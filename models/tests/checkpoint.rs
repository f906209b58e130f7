//! The model directory format: a save/load round trip, and every load error
//! naming what is wrong.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use adawam_models::model::{CONFIG_FILE, TOKENIZER_FILE, WEIGHTS_FILE};
use adawam_models::{AdaWam, ModelError, ModelSource, RuntimeOptions, WeightError};
use tch::Tensor;

fn opts() -> RuntimeOptions {
    RuntimeOptions::default()
}

/// A fresh copy of the embedded model directory in a temporary folder.
fn model_dir(tag: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::Builder::new().prefix(tag).tempdir().unwrap();
    let dir = tmp.path().join("model");
    AdaWam::load_embedded(&opts())
        .unwrap()
        .save_dir(&dir)
        .unwrap();
    (tmp, dir)
}

fn tensors(dir: &Path) -> Vec<(String, Tensor)> {
    Tensor::read_safetensors(dir.join(WEIGHTS_FILE)).unwrap()
}

fn write_tensors(dir: &Path, t: &[(String, Tensor)]) {
    Tensor::write_safetensors(t, dir.join(WEIGHTS_FILE)).unwrap();
}

fn load_err(dir: &Path) -> ModelError {
    AdaWam::load_dir(dir, &opts()).unwrap_err()
}

#[test]
fn save_then_load_gives_the_same_parameters() {
    let (_tmp, dir) = model_dir("rt");
    let a = AdaWam::load_embedded(&opts()).unwrap();
    let b = AdaWam::load_dir(&dir, &opts()).unwrap();
    assert_eq!(a.config(), b.config());
    let va = a.var_store().variables();
    let vb = b.var_store().variables();
    assert_eq!(va.len(), vb.len());
    for (name, t) in &va {
        assert!(t.equal(&vb[name]), "{name} differs after the round trip");
    }
    // A seeded build saved and loaded again is identical too.
    let tok = std::fs::read(dir.join(TOKENIZER_FILE)).unwrap();
    let s = AdaWam::seeded(a.config().clone(), &tok, 42).unwrap();
    let dir2 = dir.with_file_name("seeded");
    s.save_dir(&dir2).unwrap();
    let s2 = AdaWam::load_dir(&dir2, &opts()).unwrap();
    for (name, t) in s.var_store().variables() {
        assert!(t.equal(&s2.var_store().variables()[&name]), "{name}");
    }
    let again = AdaWam::seeded(a.config().clone(), &tok, 42).unwrap();
    for (name, t) in again.var_store().variables() {
        assert!(
            t.equal(&s.var_store().variables()[&name]),
            "seeded init is deterministic: {name}"
        );
    }
}

#[test]
fn missing_tensor_is_named_with_its_shape() {
    let (_tmp, dir) = model_dir("missing");
    let mut t = tensors(&dir);
    let idx = t
        .iter()
        .position(|(n, _)| n == "router.out.weight")
        .unwrap();
    let _ = t.remove(idx);
    write_tensors(&dir, &t);
    match load_err(&dir) {
        ModelError::Weights(WeightError::Missing { name, expected }) => {
            assert_eq!(name, "router.out.weight");
            assert_eq!(expected, vec![2, 128]);
        }
        e => panic!("wrong error: {e}"),
    }
}

#[test]
fn unexpected_tensor_is_named() {
    let (_tmp, dir) = model_dir("unexpected");
    let mut t = tensors(&dir);
    t.push((
        "router.extra.weight".into(),
        Tensor::zeros([3, 4], (tch::Kind::Float, tch::Device::Cpu)),
    ));
    write_tensors(&dir, &t);
    let e = load_err(&dir);
    assert!(
        matches!(&e, ModelError::Weights(WeightError::Unexpected { name, shape }) if name == "router.extra.weight" && shape == &vec![3, 4]),
        "{e}"
    );
    assert!(e.to_string().contains("router.extra.weight"));
}

#[test]
fn wrong_shape_names_the_tensor_and_both_shapes() {
    let (_tmp, dir) = model_dir("shape");
    let mut t = tensors(&dir);
    for (name, v) in t.iter_mut() {
        if name == "video_dit.in_proj.weight" {
            *v = Tensor::zeros([128, 31], (tch::Kind::Float, tch::Device::Cpu));
        }
    }
    write_tensors(&dir, &t);
    let msg = load_err(&dir).to_string();
    assert!(
        msg.contains("video_dit.in_proj.weight")
            && msg.contains("[128, 31]")
            && msg.contains("[128, 32]"),
        "{msg}"
    );
}

#[test]
fn integer_tensor_is_rejected_by_dtype() {
    let (_tmp, dir) = model_dir("dtype");
    let mut t = tensors(&dir);
    for (name, v) in t.iter_mut() {
        if name == "router.out.bias" {
            *v = Tensor::zeros([2], (tch::Kind::Int64, tch::Device::Cpu));
        }
    }
    write_tensors(&dir, &t);
    let msg = load_err(&dir).to_string();
    assert!(
        msg.contains("router.out.bias") && msg.contains("I64"),
        "{msg}"
    );
}

#[test]
fn weights_of_another_architecture_fail_on_shapes() {
    let (_tmp, dir) = model_dir("arch");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(CONFIG_FILE)).unwrap()).unwrap();
    cfg["router"]["hidden"] = serde_json::json!(64);
    std::fs::write(dir.join(CONFIG_FILE), cfg.to_string()).unwrap();
    let msg = load_err(&dir).to_string();
    assert!(
        msg.contains("router.fc1") && msg.contains("[64") && msg.contains("[128"),
        "{msg}"
    );
}

#[test]
fn bad_config_names_the_field() {
    let cases: [(&str, serde_json::Value, &str); 4] = [
        ("/video_dit/heads", serde_json::json!(5), "video_dit.heads"),
        (
            "/action/chunk_len",
            serde_json::json!("sixteen"),
            "`action.chunk_len`",
        ),
        (
            "/observation/state_dim",
            serde_json::json!(0),
            "observation.state_dim",
        ),
        (
            "/router/text_threshold",
            serde_json::json!(2.0),
            "router.text_threshold",
        ),
    ];
    for (pointer, value, field) in cases {
        let mut src = ModelSource::embedded();
        let mut cfg: serde_json::Value = serde_json::from_str(&src.config_json).unwrap();
        *cfg.pointer_mut(pointer).unwrap() = value;
        src.config_json = cfg.to_string();
        let msg = AdaWam::load(&src, &opts()).unwrap_err().to_string();
        assert!(msg.contains(field), "expected `{field}` in: {msg}");
    }
}

#[test]
fn missing_files_and_garbage_are_clear_errors() {
    let (_tmp, dir) = model_dir("files");
    std::fs::remove_file(dir.join(TOKENIZER_FILE)).unwrap();
    let msg = load_err(&dir).to_string();
    assert!(msg.contains(TOKENIZER_FILE), "{msg}");

    let (_tmp2, dir) = model_dir("garbage");
    std::fs::write(dir.join(WEIGHTS_FILE), b"not a safetensors file").unwrap();
    let msg = load_err(&dir).to_string();
    assert!(msg.contains("safetensors"), "{msg}");

    let (_tmp3, dir) = model_dir("tok");
    std::fs::write(dir.join(TOKENIZER_FILE), b"{").unwrap();
    assert!(matches!(load_err(&dir), ModelError::Tokenizer(_)));
}

#[test]
fn the_embedded_default_is_the_trained_checkpoint_with_its_training_record() {
    // models/default is the output of `bash scripts/train-default.sh`: a
    // model directory plus the run's record (checked against the committed
    // config by adawam-training's own tests).
    let embedded = AdaWam::load_embedded(&opts()).unwrap();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("default");
    let on_disk = AdaWam::load_dir(&dir, &opts()).unwrap();
    assert_eq!(embedded.config(), on_disk.config());
    for (name, t) in on_disk.var_store().variables() {
        assert!(t.equal(&embedded.var_store().variables()[&name]), "{name}");
    }
    let tok = adawam_models::tokenizer::word_level_json(adawam_models::tokenizer::DEFAULT_WORDS);
    assert_eq!(
        ModelSource::embedded().tokenizer_json.as_ref(),
        tok.as_bytes()
    );
    // Trained, not drawn from a seed: its normalization comes from the
    // demonstrations, and its weights are not the initialization.
    let n = &embedded.config().normalization;
    assert!(
        n.action_std.iter().any(|s| (*s - 1.0).abs() > 1e-3),
        "{n:?}"
    );
    let seeded = AdaWam::seeded(
        adawam_models::presets::tiny(),
        tok.as_bytes(),
        adawam_models::presets::DEFAULT_SEED,
    )
    .unwrap();
    let vars = embedded.var_store().variables();
    let name = vars
        .keys()
        .filter(|k| k.starts_with("action_dit."))
        .min()
        .cloned()
        .unwrap();
    assert!(
        !vars[&name].equal(&seeded.var_store().variables()[&name]),
        "{name}"
    );
    for f in [
        "training.toml",
        "training-log.txt",
        "training.json",
        "loss.csv",
        "loss.png",
    ] {
        assert!(dir.join(f).exists(), "models/default/{f} is missing");
    }
}
