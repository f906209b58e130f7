//! docs/model-format.md as a specification: `tiny_spec/from_docs.py`, an
//! implementation of the tiny family's action-only chunk written from the
//! docs alone (it reads only the model directory's files), must give the
//! router probabilities, the input novelty and the actions the Rust model
//! gives, on the shipped default, within 1e-5: of an action-only chunk and
//! of a `<VR>` chunk (the VideoDiT's dream, then the ActionDiT on it) and of
//! an action-only chunk given a real-time chunking prefix (the default's
//! `action_dit.max_prefix_delay` is 8, so the prefix is given, not
//! guided), from the same initial noise, which the test draws
//! with the model's own seeded streams and passes on. A second test does
//! the same on the default given a prefix summary (`action_dit.
//! prefix_summary`, which the shipped default does not have) whose weight
//! is drawn N(0, 1/fan_in), so that the summary's definition is checked at
//! weights large enough for any slip to show.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::Path;

use adawam_models::action_dit::PREFIX_SUMMARY_WEIGHT;
use adawam_models::flow::{seeded_noise, NoiseStream};
use adawam_models::realtime_chunking::ActionPrefix;
use adawam_models::{
    AdaWam, ModelConfig, Observation, ReasoningMode, RuntimeOptions, StagedModel, StepRequest,
};

#[test]
fn an_implementation_from_the_docs_alone_gives_the_same_router_novelty_and_actions() {
    // The shipped default, whose ActionDiT is given prefixes of up to 8
    // actions and reads their summary (`--action-prefix`,
    // docs/training.md).
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("default");
    let model = AdaWam::load_dir(&dir, &RuntimeOptions::default()).unwrap();
    assert_eq!(model.config().action_dit.max_prefix_delay, 8);
    assert!(model.config().action_dit.prefix_summary);
    agrees_with_the_docs(&dir, &model);
}

#[test]
fn the_prefix_summary_agrees_with_the_docs_at_random_weights() {
    // The default with its prefix summary's weight drawn N(0, 1/fan_in)
    // from a seeded stream in place of the trained one, so that any slip
    // in the summary's definition moves the given chunk. (The gaining
    // load also serves a default without the weight.)
    let default = Path::new(env!("CARGO_MANIFEST_DIR")).join("default");
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(default.join("config.json")).unwrap();
    let mut cfg = ModelConfig::from_json(&text).unwrap();
    cfg.action_dit.prefix_summary = true;
    let tokenizer = std::fs::read(default.join("tokenizer.json")).unwrap();
    let model = AdaWam::seeded(cfg, &tokenizer, 0).unwrap();
    model
        .load_all_gaining(&default, &[PREFIX_SUMMARY_WEIGHT])
        .unwrap();
    let vars = model.var_store().variables();
    let w = &vars[PREFIX_SUMMARY_WEIGHT];
    let size = w.size();
    let fan_in = size[1] as f32;
    let values: Vec<f32> = seeded_noise(7, 0, NoiseStream::Action, (size[0] * size[1]) as usize)
        .into_iter()
        .map(|v| v / fan_in.sqrt())
        .collect();
    tch::no_grad(|| {
        w.shallow_clone()
            .copy_(&tch::Tensor::from_slice(&values).view([size[0], size[1]]))
    });
    model.save_dir(tmp.path()).unwrap();
    let model = AdaWam::load_dir(tmp.path(), &RuntimeOptions::default()).unwrap();
    agrees_with_the_docs(tmp.path(), &model);
}

/// `from_docs.py` on `dir` gives `model`'s router probabilities, novelty
/// and chunks (plain, with foresight, given a prefix) within 1e-5.
fn agrees_with_the_docs(dir: &Path, model: &AdaWam) {
    let tmp = tempfile::tempdir().unwrap();
    for (variant, task) in [
        (1, "pick up the red cube"),
        (5, "put the green ball in the basket"),
    ] {
        let obs = Observation::synthetic(&model.config().observation, variant);
        let images: serde_json::Map<String, serde_json::Value> = obs
            .images
            .iter()
            .map(|(cam, img)| (cam.clone(), serde_json::json!(img.data)))
            .collect();
        let case = tmp.path().join(format!("case{variant}.json"));
        let out = tmp.path().join(format!("out{variant}.json"));
        let chunk = &model.config().action;
        let noise = seeded_noise(
            1,
            0,
            NoiseStream::Action,
            chunk.chunk_len * chunk.action_dim,
        );
        let c = model.config();
        let video_noise = seeded_noise(
            1,
            0,
            NoiseStream::Video,
            c.video_dit.future_frames * c.tokens_per_frame() * c.visual_encoder.latent_channels,
        );
        // The robot executes 3 actions of its previous chunk (any values
        // in robot units) while this one is computed.
        let a = chunk.action_dim;
        let prefix = ActionPrefix {
            actions: (0..5 * a)
                .map(|e| ((e * 7 % 11) as f32 - 5.0) * 0.004)
                .collect(),
            rows: 5,
            delay: 3,
        };
        std::fs::write(
            &case,
            serde_json::json!({
                "task": task,
                "images": images,
                "state": obs.state,
                "action_noise": noise,
                "video_noise": video_noise,
                "prefix": {"actions": prefix.actions, "delay": prefix.delay},
            })
            .to_string(),
        )
        .unwrap();
        support::run_script(
            "tiny_spec/from_docs.py",
            &[dir.as_os_str(), case.as_os_str(), out.as_os_str()],
        );
        let want: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let episode = model.new_episode(task, 1).unwrap();
        let prepared = model.prepare(&obs).unwrap();
        let with_prefix = model
            .prepare(&obs)
            .unwrap()
            .with_prefix(Some(prefix.clone()));
        let step = |mode, observation| {
            model
                .step(&[StepRequest {
                    episode: &episode,
                    observation,
                    mode,
                    return_dreams: false,
                }])
                .unwrap()
        };
        let got = step(ReasoningMode::ActionOnly, &prepared);
        let dreamed = step(
            ReasoningMode::Forced {
                text: false,
                visual: true,
            },
            &prepared,
        );
        let given = step(ReasoningMode::ActionOnly, &with_prefix);
        assert_eq!(given[0].chunk.prefix_follow.unwrap().delay_max_error, 0.0);
        for (key, chunk) in [
            ("actions", &got[0].chunk),
            ("actions_with_foresight", &dreamed[0].chunk),
            ("actions_with_prefix", &given[0].chunk),
        ] {
            let theirs: Vec<f64> = want[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            assert_eq!(chunk.actions.len(), theirs.len());
            let d = chunk
                .actions
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (f64::from(*a) - b).abs())
                .fold(0.0, f64::max);
            assert!(d <= 1e-5, "{task}: {key} differ from the docs' by {d:e}");
        }
        assert!(dreamed[0].chunk.router.visual);
        let r = got[0].chunk.router;
        for (name, mine) in [
            ("text_prob", f64::from(r.text_prob)),
            ("visual_prob", f64::from(r.visual_prob)),
            ("input_novelty", f64::from(r.input_novelty.unwrap())),
        ] {
            let theirs = want[name].as_f64().unwrap();
            assert!(
                (mine - theirs).abs() <= 1e-5,
                "{task}: {name} is {mine} here, {theirs} from the docs"
            );
        }
    }
}
