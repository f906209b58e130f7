//! Parity of the Fast-WAM port, on tiny random weights in the released
//! checkpoint's key layout, with two kinds of reference:
//! - a PyTorch reference written from the documented behaviour
//!   (`models/tests/fastwam/reference.py`) for the action expert, the
//!   mixture and whole chunks in both modes;
//! - the PyPI implementations of the upstream modules
//!   (`models/tests/fastwam/pypi_reference.py`): diffusers'
//!   `WanTransformer3DModel` for the video expert, `AutoencoderKLWan` for
//!   the VAE encoder and decoder, transformers'
//!   `UMT5EncoderModel` and fast tokenizer for the prompt path.
//!
//! The reference runs the mixture's joint attention at every flow step; the
//! port prefills the video once and caches every step-invariant K/V, so
//! equality also checks the caches. The test set-up (`scripts/env.sh`)
//! installs torch and safetensors; the reference runs in the project's
//! virtual environment.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use adawam_models::fastwam::convert::{convert, Sources};
use adawam_models::fastwam::layout::Layout;
use adawam_models::fastwam::mot::{action_velocity, VideoCache};
use adawam_models::fastwam::text_encoder::{TextEncoderConfig, UmT5Encoder};
use adawam_models::fastwam::tokenizer::PromptTokenizer;
use adawam_models::fastwam::vae::{VaeConfig, WanVaeDecoder, WanVaeEncoder};
use adawam_models::fastwam::video_dit::{VideoDitConfig, WanVideoDit};
use adawam_models::fastwam::{ChunkMode, FastWam, FastWamPolicy, NoiseSpec, PolicyInput};
use adawam_models::model::WEIGHTS_FILE;
use adawam_models::tensor_source::TensorSource;
use adawam_models::{DType, ImageU8, ModelError, RuntimeOptions, WeightError};
use tch::{Kind, Tensor};

/// Runs `models/tests/fastwam/SCRIPT ARGS... DIR` into a fresh directory.
fn run_reference(script: &str, args: &[&str]) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::Builder::new()
        .prefix("fastwam")
        .tempdir()
        .unwrap();
    let dir = tmp.path().join("model");
    let mut all: Vec<&std::ffi::OsStr> = args.iter().map(std::ffi::OsStr::new).collect();
    all.push(dir.as_os_str());
    support::run_script(&format!("fastwam/{script}"), &all);
    (tmp, dir)
}

/// The spec-written reference: config.json, model.safetensors, case.safetensors.
fn reference() -> (tempfile::TempDir, PathBuf) {
    run_reference("reference.py", &[])
}

fn read(path: &Path) -> HashMap<String, Tensor> {
    Tensor::read_safetensors(path)
        .unwrap()
        .into_iter()
        .collect()
}

fn case(dir: &Path) -> HashMap<String, Tensor> {
    read(&dir.join("case.safetensors"))
}

fn mean_abs(a: &Tensor) -> f64 {
    f64::try_from(a.to_kind(Kind::Double).abs().mean(Kind::Double)).unwrap()
}

fn assert_close(name: &str, ours: &Tensor, theirs: &Tensor, tol: f64) {
    let d = support::max_diff(ours, theirs);
    assert!(d <= tol, "{name}: max abs diff {d:e} > {tol:e}");
}

const TOL: f64 = 1e-4;

#[test]
fn first_frame_and_idm_chunks_match_the_reference_in_f32() {
    let (_tmp, dir) = reference();
    let c = case(&dir);
    let m = FastWam::load(&dir, &RuntimeOptions::default()).unwrap();
    let first = &c["input.first_frame_latents"];
    let text = &c["input.text_context"];
    let state = &c["input.state"];
    let noise = &c["input.action_noise"];
    let vnoise = &c["input.video_noise"];

    // The weights are not inert: the chunk moves far from its noise, and the
    // two modes disagree (the dream conditions the actions).
    let ref_ff = &c["output.first_frame.actions"];
    assert!(mean_abs(&(ref_ff - noise)) > 0.3);
    assert!(mean_abs(&(ref_ff - &c["output.idm.actions"])) > 0.05);

    let ctx = m.chunk_context(text, state).unwrap();
    assert_close("context", &ctx.context, &c["output.context"], 1e-5);

    let t = Tensor::from_slice(&[f32::try_from(&c["input.probe_timestep"].get(0)).unwrap(); 2]);
    let v = tch::no_grad(|| m.video().velocity(vnoise, &t, &ctx.video));
    assert_close("video velocity", &v, &c["output.video_velocity"], TOL);

    let ff = m
        .chunk(ChunkMode::FirstFrame, first, text, state, noise, None)
        .unwrap();
    assert_close(
        "first_frame velocity0",
        &ff.first_velocity,
        &c["output.first_frame.velocity0"],
        TOL,
    );
    assert_close("first_frame actions", &ff.actions, ref_ff, TOL);
    assert!(ff.video.is_none());

    let idm = m
        .chunk(ChunkMode::Idm, first, text, state, noise, Some(vnoise))
        .unwrap();
    assert_close(
        "idm video",
        idm.video.as_ref().unwrap(),
        &c["output.idm.video"],
        TOL,
    );
    assert_close(
        "idm velocity0",
        &idm.first_velocity,
        &c["output.idm.velocity0"],
        TOL,
    );
    assert_close("idm actions", &idm.actions, &c["output.idm.actions"], TOL);
    // The caller's noise is not changed by the dream.
    assert!(vnoise.equal(&c["input.video_noise"]));
    // A dream run a few flow steps at a time is the same dream.
    let ctx = m.chunk_context(text, state).unwrap();
    let mut pass = m.dream_begin(first, vnoise).unwrap();
    assert_eq!(pass.remaining(), 10);
    assert_eq!(m.dream_advance(&mut pass, &ctx, 3).unwrap(), 7);
    assert_eq!(m.dream_advance(&mut pass, &ctx, 1).unwrap(), 6);
    assert_eq!(m.dream_advance(&mut pass, &ctx, 100).unwrap(), 0);
    let staged = m.dream_finish(pass);
    assert_close("staged dream", &staged, &c["output.idm.video"], TOL);
}

#[test]
fn real_time_chunking_guidance_matches_the_reference() {
    use adawam_models::realtime_chunking::{ActionPrefix, Guidance};
    let (_tmp, dir) = reference();
    let c = case(&dir);
    let m = FastWam::load(&dir, &RuntimeOptions::default()).unwrap();
    let (text, state, noise) = (
        &c["input.text_context"],
        &c["input.state"],
        &c["input.action_noise"],
    );
    let prefix = &c["input.rtc_prefix"];
    let (rows, a) = (prefix.size()[1] as usize, prefix.size()[2] as usize);
    let prefixes: Vec<ActionPrefix> = (0..prefix.size()[0])
        .map(|j| ActionPrefix {
            actions: Vec::<f32>::try_from(prefix.get(j).flatten(0, -1)).unwrap(),
            rows,
            delay: 2,
        })
        .collect();
    let refs: Vec<&ActionPrefix> = prefixes.iter().collect();
    // The prefix is given in the model's normalized space here.
    let g = Guidance::new(&refs, 8, a, Kind::Float, tch::Device::Cpu);
    let ctx = m.chunk_context(text, state).unwrap();
    let cache = m
        .prefill(&c["input.first_frame_latents"], &ctx, ChunkMode::FirstFrame)
        .unwrap();
    let (guided, _) = m.sample_actions(&cache, &ctx, noise, Some(&g)).unwrap();
    let theirs = &c["output.first_frame.rtc_actions"];
    assert_close("guided actions", &guided, theirs, TOL);
    // Not inert: the guided chunk follows the prefix where the plain one
    // does not, over the delay most of all.
    let plain = &c["output.first_frame.actions"];
    let off = |x: &Tensor, n: i64| support::max_diff(&x.narrow(1, 0, n), &prefix.narrow(1, 0, n));
    assert!(
        off(&guided, 2) < 0.5 * off(plain, 2),
        "{} vs {}",
        off(&guided, 2),
        off(plain, 2)
    );
    assert!(off(&guided, rows as i64) < off(plain, rows as i64));
}

#[test]
fn a_session_gets_the_same_chunk_alone_or_in_a_batch() {
    let (_tmp, dir) = reference();
    let c = case(&dir);
    let m = FastWam::load(&dir, &RuntimeOptions::default()).unwrap();
    let row = |k: &str| c[k].narrow(0, 1, 1);
    for mode in [ChunkMode::FirstFrame, ChunkMode::Idm] {
        let alone = m
            .chunk(
                mode,
                &row("input.first_frame_latents"),
                &row("input.text_context"),
                &row("input.state"),
                &row("input.action_noise"),
                Some(&row("input.video_noise")),
            )
            .unwrap();
        let key = match mode {
            ChunkMode::FirstFrame => "output.first_frame.actions",
            ChunkMode::Idm => "output.idm.actions",
        };
        assert_close(&format!("{mode:?} alone"), &alone.actions, &row(key), TOL);
    }
}

#[test]
fn the_preallocated_video_kv_gives_the_concatenating_velocity() {
    // The tail of the preallocated buffers is rewritten at every step: two
    // steps at different times must each equal the reference's
    // concatenation (`horizon: None`).
    let (_tmp, dir) = reference();
    let c = case(&dir);
    let m = FastWam::load(&dir, &RuntimeOptions::default()).unwrap();
    let ctx = m
        .chunk_context(&c["input.text_context"], &c["input.state"])
        .unwrap();
    let first = &c["input.first_frame_latents"];
    let noise = &c["input.action_noise"];
    let b = noise.size()[0];
    let h = noise.size()[1];
    for see_all in [false, true] {
        let latents = if see_all {
            m.dream(first, &c["input.video_noise"], &ctx).unwrap()
        } else {
            first.shallow_clone()
        };
        let (pre, cat) = tch::no_grad(|| {
            (
                VideoCache::prefill(m.video(), &latents, &ctx.video, see_all, Some(h)),
                VideoCache::prefill(m.video(), &latents, &ctx.video, see_all, None),
            )
        });
        assert_eq!(pre.horizon, h);
        for t in [1000.0, 371.0] {
            let t = Tensor::full([b], t, (Kind::Float, tch::Device::Cpu));
            let (a, z) = tch::no_grad(|| {
                (
                    action_velocity(m.action(), &pre, &ctx.action, noise, &t),
                    action_velocity(m.action(), &cat, &ctx.action, noise, &t),
                )
            });
            assert!(mean_abs(&z) > 1e-3, "a velocity that moves");
            assert_close(&format!("see_all={see_all} t={t:?}"), &a, &z, 1e-6);
        }
    }
}

#[test]
fn bf16_follows_the_f32_reference_loosely() {
    let (_tmp, dir) = reference();
    let c = case(&dir);
    let opts = RuntimeOptions {
        dtype: DType::BF16,
        ..RuntimeOptions::default()
    };
    let m = FastWam::load(&dir, &opts).unwrap();
    assert_eq!(m.kind(), Kind::BFloat16);
    let out = m
        .chunk(
            ChunkMode::FirstFrame,
            &c["input.first_frame_latents"],
            &c["input.text_context"],
            &c["input.state"],
            &c["input.action_noise"],
            None,
        )
        .unwrap();
    let reference = &c["output.first_frame.actions"];
    let rel = mean_abs(&(&out.actions - reference)) / mean_abs(reference);
    assert!(rel < 0.05, "bf16 mean relative error {rel}");
}

#[test]
fn a_wrong_checkpoint_names_every_bad_tensor() {
    let (_tmp, dir) = reference();
    let path = dir.join(WEIGHTS_FILE);
    let mut tensors = Tensor::read_safetensors(&path).unwrap();
    let missing = "mot.mixtures.action.blocks.1.ffn.2.bias";
    let reshaped = "mot.mixtures.video.blocks.0.self_attn.q.weight";
    tensors.retain(|(n, _)| n != missing);
    for (n, t) in tensors.iter_mut() {
        if n == reshaped {
            *t = Tensor::zeros([48, 40], (Kind::Float, tch::Device::Cpu));
        }
    }
    tensors.push((
        "mot.mixtures.video.freqs".into(),
        Tensor::zeros([3], (Kind::Float, tch::Device::Cpu)),
    ));
    Tensor::write_safetensors(&tensors, &path).unwrap();
    let err = FastWam::load(&dir, &RuntimeOptions::default()).unwrap_err();
    let ModelError::Weights(WeightError::Checkpoint { file, problems }) = &err else {
        panic!("unexpected error: {err}");
    };
    assert!(file.ends_with(WEIGHTS_FILE));
    assert_eq!(problems.len(), 3, "{err}");
    let text = err.to_string();
    assert!(text.contains(missing) && text.contains("[32]"), "{text}");
    assert!(
        text.contains(reshaped) && text.contains("[48, 40]") && text.contains("[48, 48]"),
        "{text}"
    );
    assert!(text.contains("mot.mixtures.video.freqs"), "{text}");
}

#[test]
fn a_bad_config_names_its_field() {
    let (_tmp, dir) = reference();
    let path = dir.join("config.json");
    let good: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    type Edit = fn(&mut serde_json::Value);
    let cases: [(Edit, &[&str]); 3] = [
        (
            |j| j["action_dit"]["num_layers"] = 3.into(),
            &["action_dit.num_layers"],
        ),
        (
            |j| {
                j["video_dit"]["attn_head_dim"] = 16.into();
                j["action_dit"]["attn_head_dim"] = 16.into();
            },
            &["video_dit.attn_head_dim"],
        ),
        (
            |j| j["video_dit"]["heads"] = 2.into(),
            &["video_dit", "heads"],
        ),
    ];
    for (edit, wants) in cases {
        let mut json = good.clone();
        edit(&mut json);
        std::fs::write(&path, json.to_string()).unwrap();
        let err = FastWam::load(&dir, &RuntimeOptions::default())
            .unwrap_err()
            .to_string();
        for want in wants {
            assert!(err.contains(want), "`{want}` not in {err}");
        }
    }
}

#[test]
fn inputs_of_the_wrong_shape_are_named() {
    let (_tmp, dir) = reference();
    let c = case(&dir);
    let m = FastWam::load(&dir, &RuntimeOptions::default()).unwrap();
    let first = &c["input.first_frame_latents"];
    let text = &c["input.text_context"];
    let state = &c["input.state"];
    let noise = &c["input.action_noise"];
    let err = |r: Result<_, ModelError>| r.unwrap_err().to_string();
    let bad_state = state.narrow(1, 0, 5);
    assert!(
        err(m.chunk(ChunkMode::FirstFrame, first, text, &bad_state, noise, None))
            .starts_with("state:")
    );
    let bad_text = text.narrow(2, 0, 8);
    assert!(
        err(m.chunk(ChunkMode::FirstFrame, first, &bad_text, state, noise, None))
            .starts_with("text:")
    );
    let bad_noise = noise.narrow(1, 0, 3);
    assert!(
        err(m.chunk(ChunkMode::FirstFrame, first, text, state, &bad_noise, None))
            .starts_with("action_noise:")
    );
    assert!(
        err(m.chunk(ChunkMode::Idm, first, text, state, noise, None)).starts_with("video_noise:")
    );
    let two_frames = Tensor::cat(&[first, first], 2);
    assert!(
        err(m.chunk(ChunkMode::FirstFrame, &two_frames, text, state, noise, None))
            .starts_with("first_frame_latents:")
    );
}

#[test]
fn the_video_expert_matches_diffusers_wan_transformer() {
    let (_tmp, dir) = run_reference("pypi_reference.py", &["video_dit"]);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("video_dit.json")).unwrap())
            .unwrap();
    let cfg: VideoDitConfig = serde_json::from_value(meta["video_dit"].clone()).unwrap();
    cfg.validate().unwrap();
    let text_dim = meta["text_dim"].as_i64().unwrap();
    let mut src = TensorSource::open(
        &dir.join("video_dit.safetensors"),
        tch::Device::Cpu,
        Kind::Float,
    )
    .unwrap();
    let dit = WanVideoDit::take(&mut src, &cfg, text_dim);
    src.finish().unwrap();
    let c = read(&dir.join("video_dit_case.safetensors"));
    let v = tch::no_grad(|| {
        let tokens = dit.patchify(&c["latents"]);
        let ctx = dit.context_key_values(&dit.embed_context(&c["context"]));
        dit.denoise(&tokens, &c["token_timesteps"], &ctx, None)
    });
    assert!(mean_abs(&c["velocity"]) > 0.3);
    assert_close("video expert vs diffusers", &v, &c["velocity"], TOL);
}

#[test]
fn the_text_encoder_and_tokenizer_match_transformers_umt5() {
    let (_tmp, dir) = run_reference("pypi_reference.py", &["umt5"]);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("umt5.json")).unwrap()).unwrap();
    let cfg: TextEncoderConfig = serde_json::from_value(meta["text_encoder"].clone()).unwrap();
    cfg.validate().unwrap();
    let c = read(&dir.join("umt5_case.safetensors"));

    let tok = PromptTokenizer::from_json(
        &std::fs::read(dir.join("tokenizer.json")).unwrap(),
        cfg.max_len as usize,
    )
    .unwrap();
    let prompts: Vec<&str> = meta["prompts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap())
        .collect();
    let tokens = tok.encode(&prompts, "task").unwrap();
    assert!(tokens.ids.equal(&c["ids"]), "ids {:?}", tokens.ids);
    assert!(tokens.mask.equal(&c["mask"]));
    // The long prompt was truncated and still ends in `</s>` (id 1).
    assert_eq!(tokens.lengths[2], cfg.max_len as usize);
    assert_eq!(
        i64::try_from(tokens.ids.get(2).get(cfg.max_len - 1)).unwrap(),
        1
    );

    let mut src =
        TensorSource::open(&dir.join("umt5.safetensors"), tch::Device::Cpu, Kind::Float).unwrap();
    let t5 = UmT5Encoder::take(&mut src, &cfg);
    src.finish().unwrap();
    let hidden = tch::no_grad(|| t5.encode(&tokens.ids, &tokens.mask));
    assert!(mean_abs(&c["hidden"]) > 0.2);
    assert_close("umT5 vs transformers", &hidden, &c["hidden"], TOL);
    // Padded positions are exactly zero.
    assert_eq!(
        f64::try_from(hidden.get(1).narrow(0, 4, 12).abs().max()).unwrap(),
        0.0
    );
}

#[test]
fn the_vae_encoder_matches_diffusers_autoencoder_kl_wan() {
    let (_tmp, dir) = run_reference("pypi_reference.py", &["vae"]);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("vae.json")).unwrap()).unwrap();
    let cfg: VaeConfig = serde_json::from_value(meta["vae"].clone()).unwrap();
    cfg.validate().unwrap();
    assert_eq!(cfg.spatial_stride(), 16);
    let mut src =
        TensorSource::open(&dir.join("vae.safetensors"), tch::Device::Cpu, Kind::Float).unwrap();
    let vae = WanVaeEncoder::take(&mut src, &cfg);
    let dec = WanVaeDecoder::take(&mut src, &cfg).unwrap();
    src.finish().unwrap();
    let c = read(&dir.join("vae_case.safetensors"));
    let z = tch::no_grad(|| vae.encode(&c["pixels"]));
    assert_eq!(z.size(), [2, 8, 1, 4, 6]);
    assert!(mean_abs(&c["latents"]) > 0.2);
    assert_close("VAE encoder vs diffusers", &z, &c["latents"], TOL);
    // Three latent frames through the causal cache: 1 + 4 + 4 frames.
    let px = tch::no_grad(|| dec.decode(&c["dream"]));
    assert_eq!(px.size(), [2, 3, 9, 64, 96]);
    assert!(mean_abs(&c["decoded"]) > 0.1);
    assert_close("VAE decoder vs diffusers", &px, &c["decoded"], TOL);
}

fn release_sources(rel: &Path) -> Sources {
    Sources {
        checkpoint: rel.join("checkpoint.pt"),
        dataset_stats: rel.join("dataset_stats.json"),
        vae: rel.join("vae.pth"),
        text_encoder: rel.join("t5.pth"),
        tokenizer: rel.join("tokenizer.json"),
        layout: Layout::Libero,
        attn_head_dim: 24,
        latents_stats: None,
        adawam: None,
    }
}

#[test]
fn a_release_in_the_published_layout_converts_loads_and_matches_upstream_actions() {
    let (_tmp, rel) = run_reference("release.py", &[]);
    let out = rel.with_file_name("converted");
    let report = convert(&release_sources(&rel), &out).unwrap();
    assert_eq!(report.dropped, 0);
    let pipeline = report.config.pipeline.as_ref().unwrap();
    assert_eq!(pipeline.vae.z_dim, 48);
    assert_eq!(pipeline.vae.decoder_dim, Some(16));
    assert_eq!(report.config.action_dit.action_dim, 7);

    let policy = FastWamPolicy::load(&out, &RuntimeOptions::default()).unwrap();
    let c = read(&rel.join("expected.safetensors"));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rel.join("inputs.json")).unwrap()).unwrap();
    let tasks: Vec<&str> = meta["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    let images: Vec<Vec<(String, ImageU8)>> = (0..2)
        .map(|i| {
            vec![
                (
                    "agentview".to_string(),
                    support::image(&c["input.agentview"].get(i)),
                ),
                (
                    "wrist".to_string(),
                    support::image(&c["input.wrist"].get(i)),
                ),
            ]
        })
        .collect();
    let states: Vec<Vec<f32>> = (0..2)
        .map(|i| Vec::<f32>::try_from(c["input.state"].get(i)).unwrap())
        .collect();
    let batch: Vec<PolicyInput<'_>> = (0..2)
        .map(|i| PolicyInput {
            images: &images[i],
            state: &states[i],
            task: tasks[i],
            noise: NoiseSpec::Reference { seed: 42 },
        })
        .collect();
    let out = policy.act(&batch, ChunkMode::FirstFrame).unwrap();
    assert_eq!(policy.cached_prompts(), 2);
    for (i, o) in out.iter().enumerate() {
        let i = i as i64;
        assert_close("latent", &o.stages.latent, &c["latent"].get(i), TOL);
        assert_close("text", &o.stages.text, &c["text"].get(i), TOL);
        assert_close("chunk", &o.stages.chunk, &c["chunk"].get(i), TOL);
        let expected = Vec::<f32>::try_from(c["actions"].get(i).flatten(0, -1)).unwrap();
        assert_eq!((o.horizon, o.action_dim), (32, 7));
        for (a, b) in o.actions.iter().zip(&expected) {
            assert!((a - b).abs() < 1e-3, "action {a} vs {b}");
        }
    }
    // A short state is refused, naming the field.
    let short = [0.0f32; 3];
    let bad = [PolicyInput {
        state: &short,
        ..batch[0].clone()
    }];
    let err = policy
        .act(&bad, ChunkMode::FirstFrame)
        .unwrap_err()
        .to_string();
    assert!(err.contains("observation.state: has 3 values"), "{err}");
    // Noise given in a file (here: upstream's seed-42 draw) gives the same chunk.
    tch::manual_seed(42);
    let noise = Tensor::randn([32, 7], (Kind::Float, tch::Device::Cpu));
    let noise_path = rel.join("noise.safetensors");
    Tensor::write_safetensors(&[("action_noise".to_string(), noise)], &noise_path).unwrap();
    let given = NoiseSpec::from_file(&noise_path).unwrap();
    let one = [PolicyInput {
        noise: given,
        ..batch[0].clone()
    }];
    let from_file = policy.act(&one, ChunkMode::FirstFrame).unwrap();
    for (a, b) in from_file[0].actions.iter().zip(&out[0].actions) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}"); // batch of one vs two: BLAS rounding
    }
    // The same prompt again is served from the cache.
    let again = policy.act(&batch[..1], ChunkMode::Idm).unwrap();
    assert_eq!(policy.cached_prompts(), 2);
    // The dream decodes to 1 + 4 + 4 frames of the canvas.
    let frames = policy
        .decode_dreams(again[0].stages.video.as_ref().unwrap())
        .unwrap();
    assert_eq!(frames.len(), 9);
    assert_eq!((frames[0].height, frames[0].width), (224, 448));
}

#[test]
fn a_release_with_a_bad_file_is_refused_naming_it() {
    let (_tmp, rel) = run_reference("release.py", &[]);
    let mut src = release_sources(&rel);
    std::fs::write(rel.join("bad_stats.json"), r#"{"state": {"default": {}}}"#).unwrap();
    src.dataset_stats = rel.join("bad_stats.json");
    let err = convert(&src, &rel.with_file_name("c1"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("state.default.global_min"), "{err}");
    let mut src = release_sources(&rel);
    src.vae = rel.join("t5.pth");
    let err = convert(&src, &rel.with_file_name("c2"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("t5.pth") && err.contains("encoder.conv1.weight"),
        "{err}"
    );
    // A tokenizer with more ids than the text encoder has rows is not its tokenizer.
    let tok: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rel.join("tokenizer.json")).unwrap())
            .unwrap();
    let mut big = tok.clone();
    let vocab = big["model"]["vocab"].as_array_mut().unwrap();
    for i in 0..400 {
        vocab.push(serde_json::json!([format!("\u{2581}extra{i}"), -20.0]));
    }
    std::fs::write(rel.join("big.json"), big.to_string()).unwrap();
    let mut src = release_sources(&rel);
    src.tokenizer = rel.join("big.json");
    let err = convert(&src, &rel.with_file_name("c4"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("big.json") && err.contains("text encoder"),
        "{err}"
    );
    // A converted directory whose VAE file lost a tensor does not load.
    let out = rel.with_file_name("c3");
    convert(&release_sources(&rel), &out).unwrap();
    let vae = out.join("vae.safetensors");
    let mut t = Tensor::read_safetensors(&vae).unwrap();
    t.retain(|(n, _)| n != "encoder.head.2.bias");
    Tensor::write_safetensors(&t, &vae).unwrap();
    let err = FastWamPolicy::load(&out, &RuntimeOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("vae.safetensors") && err.contains("encoder.head.2.bias"),
        "{err}"
    );
}
