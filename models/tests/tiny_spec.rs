//! docs/model-format.md as a specification: `tiny_spec/from_docs.py`, an
//! implementation of the tiny family's action-only chunk written from the
//! docs alone (it reads only the model directory's files), must give the
//! router probabilities, the input novelty and the actions the Rust model
//! gives, on the shipped default, within 1e-5 (from the same initial noise,
//! which the test draws with the model's own seeded stream and passes on).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::Path;

use adawam_models::flow::{seeded_noise, NoiseStream};
use adawam_models::{AdaWam, Observation, ReasoningMode, RuntimeOptions, StagedModel, StepRequest};

#[test]
fn an_implementation_from_the_docs_alone_gives_the_same_router_novelty_and_actions() {
    let model = AdaWam::load_embedded(&RuntimeOptions::default()).unwrap();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("default");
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
        std::fs::write(
            &case,
            serde_json::json!({
                "task": task,
                "images": images,
                "state": obs.state,
                "action_noise": noise,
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
        let got = model
            .step(&[StepRequest {
                episode: &episode,
                observation: &prepared,
                mode: ReasoningMode::ActionOnly,
                return_dreams: false,
            }])
            .unwrap();
        let actions = &got[0].chunk.actions;
        let theirs: Vec<f64> = want["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(actions.len(), theirs.len());
        let d = actions
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (f64::from(*a) - b).abs())
            .fold(0.0, f64::max);
        assert!(d <= 1e-5, "{task}: actions differ from the docs' by {d:e}");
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
