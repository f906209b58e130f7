//! Parity of the Qwen3-VL port with transformers' own implementation
//! (`Qwen3VLForConditionalGeneration`, `Qwen3VLProcessor` with the
//! torchvision image processor), on a tiny random configuration written by
//! `models/tests/qwen3_vl/reference.py` in the hub's layout (sharded
//! safetensors with an index, `config.json`, `preprocessor_config.json`,
//! `generation_config.json`, `tokenizer.json`). Two prompt rows: two
//! images of different sizes (one upscaled to the pixel minimum, one
//! resized down and up) and one image; the rows run as one padded batch.
//!
//! The reference runs in the project's virtual environment
//! (`scripts/env.sh` installs torch, torchvision and transformers).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use adawam_models::qwen3_vl::{chat_template, PreparedPrompt, Qwen3Vl};
use adawam_models::{ImageU8, ModelError, RuntimeOptions};
use tch::{Kind, Tensor};

/// The reference directory, written once per test binary.
fn reference() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let tmp = tempfile::Builder::new()
            .prefix("qwen3vl")
            .tempdir()
            .unwrap();
        let dir = tmp.path().join("model");
        support::run_script("qwen3_vl/reference.py", &[&dir]);
        (tmp, dir)
    })
    .1
}

fn case() -> HashMap<String, Tensor> {
    Tensor::read_safetensors(reference().join("case.safetensors"))
        .unwrap()
        .into_iter()
        .collect()
}

struct Row {
    text: String,
    images: Vec<ImageU8>,
}

fn rows(c: &HashMap<String, Tensor>) -> Vec<Row> {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(reference().join("case.json")).unwrap())
            .unwrap();
    meta["rows"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(r, row)| Row {
            text: row["text"].as_str().unwrap().to_string(),
            images: (0..row["images"].as_array().unwrap().len())
                .map(|i| support::image(&c[&format!("row{r}.image{i}")]))
                .collect(),
        })
        .collect()
}

fn ids(t: &Tensor) -> Vec<i64> {
    Vec::<i64>::try_from(t.to_kind(Kind::Int64).flatten(0, -1)).unwrap()
}

fn load(dir: &Path) -> Qwen3Vl {
    Qwen3Vl::load(dir, &RuntimeOptions::default()).unwrap()
}

fn prepared(m: &Qwen3Vl, rows: &[Row]) -> Vec<PreparedPrompt> {
    rows.iter()
        .map(|r| {
            m.processor()
                .prepare(&r.images, &r.text, tch::Device::Cpu)
                .unwrap()
        })
        .collect()
}

#[test]
fn the_processor_matches_transformers() {
    let c = case();
    let m = load(reference());
    for (r, p) in prepared(&m, &rows(&c)).iter().enumerate() {
        assert_eq!(
            p.input_ids,
            ids(&c[&format!("row{r}.input_ids")]),
            "row {r}: prompt tokens"
        );
        let grids: Vec<i64> = p.grids.iter().flatten().copied().collect();
        assert_eq!(
            grids,
            ids(&c[&format!("row{r}.image_grid_thw")]),
            "row {r}: grids"
        );
        let d = support::max_diff(&p.pixel_values, &c[&format!("row{r}.pixel_values")]);
        assert!(d <= 1e-5, "row {r}: pixel values differ by {d:e}");
        assert_eq!(
            ids(&p.positions),
            ids(&c[&format!("row{r}.position_ids")]),
            "row {r}: M-RoPE positions"
        );
        assert_eq!(
            p.rope_delta,
            ids(&c[&format!("row{r}.rope_delta")])[0],
            "row {r}: rope delta"
        );
    }
}

#[test]
fn batched_logits_match_transformers_in_f32() {
    let c = case();
    let m = load(reference());
    let logits = m.prompt_logits(&prepared(&m, &rows(&c))).unwrap();
    for (r, l) in logits.iter().enumerate() {
        let theirs = &c[&format!("row{r}.logits")];
        // Not inert: the logits spread far beyond the tolerance.
        let spread = f64::try_from(theirs.std(true)).unwrap();
        assert!(spread > 0.5, "row {r}: logits std {spread}");
        let d = support::max_diff(l, theirs);
        eprintln!("row {r}: max |logit difference| {d:e}, logits std {spread:.3}");
        assert!(d <= 1e-4, "row {r}: logits differ by {d:e} (std {spread})");
    }
}

#[test]
fn batched_greedy_decoding_matches_transformers_generate() {
    let c = case();
    let m = load(reference());
    let out = m.generate(&prepared(&m, &rows(&c)), 10).unwrap();
    for (r, g) in out.iter().enumerate() {
        let theirs = ids(&c[&format!("row{r}.generated")]);
        assert_eq!(g.tokens, theirs, "row {r}: greedy tokens");
        assert!(
            !g.ended,
            "row {r}: the reference hit no end-of-sequence token"
        );
    }
    // The rows decode different text: the test sees each row's own cache.
    assert_ne!(out[0].tokens, out[1].tokens);
}

#[test]
fn decoding_stops_at_any_end_of_sequence_token_as_generate_does() {
    let c = case();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(reference().join("case.json")).unwrap())
            .unwrap();
    let stop = meta["second_eos"].as_i64().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("eos");
    copy_dir(reference(), &dir);
    edit_json(&dir.join("generation_config.json"), |v| {
        v["eos_token_id"] = serde_json::json!([v["eos_token_id"].clone(), stop])
    });
    let m = load(&dir);
    let out = m.generate(&prepared(&m, &rows(&c)), 10).unwrap();
    for (r, g) in out.iter().enumerate() {
        let theirs = ids(&c[&format!("row{r}.generated_eos")]);
        // generate keeps the end-of-sequence token; the port reports it as `ended`.
        assert_eq!(theirs.last(), Some(&stop), "row {r}: {theirs:?}");
        assert_eq!(g.tokens, theirs[..theirs.len() - 1], "row {r}");
        assert!(g.ended, "row {r}");
        assert!(g.tokens.len() < 10, "row {r} stopped early");
    }
}

#[test]
fn a_row_joining_mid_decode_gets_the_tokens_it_gets_alone() {
    let c = case();
    let m = load(reference());
    let p = prepared(&m, &rows(&c));
    let mut dec = adawam_models::qwen3_vl::ContinuousDecoder::new(&m, 2, 200, 10);
    dec.admit(&m, &[(0, &p[0])]).unwrap();
    let mut done = HashMap::new();
    for _ in 0..4 {
        for f in dec.step(&m).unwrap() {
            done.insert(f.id, f.generation.tokens);
        }
    }
    // Row 1 is prefilled between decode steps of row 0.
    dec.admit(&m, &[(1, &p[1])]).unwrap();
    while dec.active() > 0 {
        for f in dec.step(&m).unwrap() {
            done.insert(f.id, f.generation.tokens);
        }
    }
    assert_eq!(dec.free_slots(), 2, "finished rows give their slots back");
    for r in 0..2u64 {
        assert_eq!(done[&r], ids(&c[&format!("row{r}.generated")]), "row {r}");
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn a_tied_checkpoint_without_lm_head_loads_and_matches() {
    let c = case();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tied");
    copy_dir(&reference().join("tied"), &dir);
    for f in ["tokenizer.json", "preprocessor_config.json"] {
        std::fs::copy(reference().join(f), dir.join(f)).unwrap();
    }
    std::fs::copy(
        reference().join("generation_config.json"),
        dir.join("generation_config.json"),
    )
    .unwrap();
    let m = load(&dir);
    let logits = m.prompt_logits(&prepared(&m, &rows(&c))).unwrap();
    for (r, l) in logits.iter().enumerate() {
        let d = support::max_diff(l, &c[&format!("row{r}.tied_logits")]);
        assert!(d <= 1e-4, "row {r}: tied logits differ by {d:e}");
    }
}

#[test]
fn the_checkpoints_chat_template_renders_as_transformers_renders_it() {
    // The same Qwen-style template, rendered by transformers (jinja2) in
    // the reference and by the port's engine here.
    let template = std::fs::read_to_string(reference().join("chat_template.jinja")).unwrap();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(reference().join("case.json")).unwrap())
            .unwrap();
    for (r, row) in meta["rows"].as_array().unwrap().iter().enumerate() {
        let images = row["images"].as_array().unwrap().len();
        let text = row["text"].as_str().unwrap();
        assert_eq!(
            chat_template::render(&template, images, text).unwrap(),
            row["prompt"].as_str().unwrap(),
            "row {r}"
        );
    }
    // A checkpoint whose template opens with a system turn is refused at
    // load, naming the file.
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("system");
    copy_dir(reference(), &d);
    std::fs::write(
        d.join("chat_template.jinja"),
        format!("<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{template}"),
    )
    .unwrap();
    let e = load_err(&d);
    assert!(
        e.contains("chat_template.jinja: chat_template")
            && e.contains("does not match the checkpoint"),
        "{e}"
    );
}

fn load_err(dir: &Path) -> String {
    match Qwen3Vl::load(dir, &RuntimeOptions::default()) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn edit_json(path: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn bad_checkpoints_name_what_is_wrong() {
    let tmp = tempfile::tempdir().unwrap();
    let fresh = |name: &str| {
        let d = tmp.path().join(name);
        copy_dir(reference(), &d);
        d
    };
    // A tokenizer whose image token is not the config's.
    let d = fresh("token");
    edit_json(&d.join("config.json"), |v| v["image_token_id"] = 7.into());
    let e = load_err(&d);
    assert!(
        e.contains("<|image_pad|>") && e.contains("config.json says 7"),
        "{e}"
    );
    // One more vision block than the weights hold: each missing tensor is named.
    let d = fresh("depth");
    edit_json(&d.join("config.json"), |v| {
        v["vision_config"]["depth"] = 5.into()
    });
    let e = load_err(&d);
    assert!(
        e.contains("missing tensor `model.visual.blocks.4.attn.qkv.weight`"),
        "{e}"
    );
    // Fewer layers than the weights hold: the extra tensors are named.
    let d = fresh("layers");
    edit_json(&d.join("config.json"), |v| {
        v["text_config"]["num_hidden_layers"] = 3.into()
    });
    let e = load_err(&d);
    assert!(
        e.contains("unexpected tensor `model.language_model.layers.3.mlp.down_proj.weight`"),
        "{e}"
    );
    // An index that names a tensor no shard holds.
    let d = fresh("index");
    edit_json(&d.join("model.safetensors.index.json"), |v| {
        let shard = v["weight_map"]["lm_head.weight"].clone();
        v["weight_map"]["model.visual.extra.weight"] = shard;
    });
    let e = load_err(&d);
    assert!(
        e.contains("tensor `model.visual.extra.weight` is in the index but in no shard"),
        "{e}"
    );
    // Qwen2.5-VL's block M-RoPE is not this model.
    let d = fresh("rope");
    edit_json(&d.join("config.json"), |v| {
        v["text_config"]["rope_parameters"]["mrope_interleaved"] = false.into()
    });
    let e = load_err(&d);
    assert!(
        e.contains("text_config.rope_parameters.mrope_interleaved"),
        "{e}"
    );
    // A processor of another patch size.
    let d = fresh("patch");
    edit_json(&d.join("preprocessor_config.json"), |v| {
        v["patch_size"] = 8.into()
    });
    let e = load_err(&d);
    assert!(e.contains("preprocessor_config.json: patch_size"), "{e}");
}

#[test]
fn bad_images_and_texts_are_refused_naming_the_field() {
    let m = load(reference());
    let thin = ImageU8::from_fn(1, 300, |_, _| [0, 0, 0]);
    match m.processor().prepare(&[thin], "x", tch::Device::Cpu) {
        Err(ModelError::Observation(e)) => {
            assert!(e.to_string().contains("observation.images.0"), "{e}")
        }
        other => panic!("{other:?}"),
    }
    let img = ImageU8::from_fn(32, 32, |r, c| [r as u8, c as u8, 0]);
    match m
        .processor()
        .prepare(&[img], "a <|image_pad|> inside", tch::Device::Cpu)
    {
        Err(ModelError::Text(e)) => assert!(e.to_string().starts_with("text:"), "{e}"),
        other => panic!("{other:?}"),
    }
}
