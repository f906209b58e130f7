//! AdaWAM on the Fast-WAM backbone: a tiny random Fast-WAM release
//! (`models/tests/fastwam/release.py`) with a router entry
//! (`adawam_checkpoint.py`) and a tiny random Qwen3-VL in the hub's layout
//! (`qwen3_vl/reference.py`), converted with the text reasoner, loaded, and
//! stepped through the staged model in all six modes.
//!
//! What it checks: the router decides the bits from its probabilities in
//! adaptive mode and the modes override them as documented; when `<TR>`
//! fires, the subtask in force becomes exactly Qwen3-VL's greedy answer to
//! the documented prompt over the current views (computed here directly
//! from the reasoner), the experts then condition on it (the chunk moves),
//! and the next episode and its snapshot carry it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::{Path, PathBuf};

use adawam_models::fastwam::convert::{convert, AdaWamSources, Sources};
use adawam_models::fastwam::layout::Layout;
use adawam_models::fastwam::text_reasoner::TextReasonerConfig;
use adawam_models::fastwam::{FastWamEpisode, FastWamPolicy};
use adawam_models::qwen3_vl::Qwen3Vl;
use adawam_models::staged::Episode;
use adawam_models::{
    ImageU8, Observation, ReasoningMode, RuntimeOptions, StagedModel, StepRequest,
};
use tch::Tensor;

struct Fixture {
    _tmp: tempfile::TempDir,
    model: PathBuf,
    rel: PathBuf,
}

fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let rel = tmp.path().join("release");
    let qwen = tmp.path().join("qwen");
    support::run_script("fastwam/release.py", &[&rel]);
    support::run_script(
        "fastwam/adawam_checkpoint.py",
        &[rel.as_os_str(), "24".as_ref()],
    );
    support::run_script("qwen3_vl/reference.py", &[&qwen]);
    let model = tmp.path().join("adawam");
    let src = Sources {
        checkpoint: rel.join("adawam.pt"),
        dataset_stats: rel.join("dataset_stats.json"),
        vae: rel.join("vae.pth"),
        text_encoder: rel.join("t5.pth"),
        tokenizer: rel.join("tokenizer.json"),
        layout: Layout::Libero,
        attn_head_dim: 24,
        latents_stats: None,
        adawam: Some(AdaWamSources {
            thresholds: (0.5, 0.5),
            text_reasoner: qwen,
            reasoner: TextReasonerConfig {
                max_new_tokens: 6,
                decode_slots: 2,
                ..TextReasonerConfig::default()
            },
        }),
    };
    let report = convert(&src, &model).unwrap();
    assert_eq!(report.config.family, "adawam");
    assert_eq!(report.config.adawam.as_ref().unwrap().router.hidden, 24);
    Fixture {
        _tmp: tmp,
        model,
        rel,
    }
}

fn observations(rel: &Path) -> Vec<Observation> {
    let c: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(rel.join("expected.safetensors"))
            .unwrap()
            .into_iter()
            .collect();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rel.join("inputs.json")).unwrap()).unwrap();
    (0..2usize)
        .map(|i| Observation {
            images: vec![
                (
                    "agentview".to_string(),
                    support::image(&c["input.agentview"].get(i as i64)),
                ),
                (
                    "wrist".to_string(),
                    support::image(&c["input.wrist"].get(i as i64)),
                ),
            ],
            state: meta["states"][i]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect(),
        })
        .collect()
}

#[test]
fn adawam_routes_reasons_with_qwen3_vl_and_conditions_the_experts_on_the_subtask() {
    let f = fixture();
    let m = FastWamPolicy::load(&f.model, &RuntimeOptions::default()).unwrap();
    let spec = m.spec();
    assert_eq!(spec.family, "adawam");
    assert!(spec.capabilities.router && spec.capabilities.text_reasoner);
    let obs = observations(&f.rel);
    let prepared: Vec<_> = obs
        .iter()
        .map(|o| m.preparer().prepare(o).unwrap())
        .collect();
    let task = "put the red cube in the basket";
    let ep = m.new_episode(task, 3).unwrap();
    let step = |mode: ReasoningMode, i: usize, ep: &FastWamEpisode| {
        m.step(&[StepRequest {
            episode: ep,
            observation: &prepared[i],
            mode,
            return_dreams: false,
        }])
        .unwrap()
        .pop()
        .unwrap()
    };

    // Adaptive: the bits are the router's, at its thresholds.
    for i in 0..2 {
        let out = step(ReasoningMode::Adaptive, i, &ep);
        let r = out.chunk.router;
        assert!(r.text_prob > 0.0 && r.text_prob < 1.0, "{r:?}");
        assert!(r.visual_prob > 0.0 && r.visual_prob < 1.0, "{r:?}");
        assert_eq!(r.text, r.text_prob > 0.5, "{r:?}");
        assert_eq!(r.visual, r.visual_prob > 0.5, "{r:?}");
    }
    // Each mode overrides the bits as documented; the probabilities stay the router's.
    let forced = ReasoningMode::Forced {
        text: true,
        visual: true,
    };
    let adaptive = step(ReasoningMode::Adaptive, 0, &ep).chunk.router;
    for (mode, text, visual) in [
        (ReasoningMode::ActionOnly, Some(false), Some(false)),
        (ReasoningMode::AlwaysVisual, None, Some(true)),
        (ReasoningMode::NoTextReasoning, Some(false), None),
        (ReasoningMode::NoVisualReasoning, None, Some(false)),
        (forced, Some(true), Some(true)),
    ] {
        let r = step(mode, 0, &ep).chunk.router;
        assert_eq!(r.text, text.unwrap_or(adaptive.text), "{mode}");
        assert_eq!(r.visual, visual.unwrap_or(adaptive.visual), "{mode}");
        assert_eq!(r.text_prob, adaptive.text_prob, "{mode}");
    }

    // <TR>: the subtask is Qwen3-VL's greedy answer to the documented
    // prompt over the current views, computed here from the reasoner.
    let reasoner = m.reasoner().unwrap();
    let views: Vec<ImageU8> = obs[0].images.iter().map(|(_, v)| v.clone()).collect();
    let prompt = reasoner.prepare(&views, task, task).unwrap();
    let qwen: &Qwen3Vl = reasoner.model();
    let want = qwen.generate(&[prompt], 6).unwrap().pop().unwrap();
    let want = reasoner.text_of(&want).unwrap();
    assert!(!want.is_empty());
    let tr = ReasoningMode::Forced {
        text: true,
        visual: false,
    };
    let with = step(tr, 0, &ep);
    assert_eq!(with.chunk.subtask, want);
    // The tiny reasoner emits no EOS within its 6 tokens: the answer is cut, and says so.
    assert!(with.chunk.subtask_truncated);
    assert_eq!(with.episode.subtask(), want, "the next episode carries it");
    assert!(with.chunk.timings.text_reasoner > std::time::Duration::ZERO);
    // The experts condition on the subtask: the same step without <TR> differs.
    let without = step(ReasoningMode::ActionOnly, 0, &ep);
    assert_eq!(without.chunk.subtask, task);
    assert!(!without.chunk.subtask_truncated);
    assert_ne!(with.chunk.actions, without.chunk.actions);
    // Its snapshot round-trips the subtask; a restart drops it.
    let snap = with.episode.to_snapshot().unwrap();
    let back = m.restore_episode(&snap).unwrap();
    assert_eq!(back, with.episode);
    assert_eq!(with.episode.restart().subtask(), task);
    // A later action-only chunk keeps the subtask in force, and conditions on it.
    let later = step(ReasoningMode::ActionOnly, 0, &with.episode);
    assert_eq!(later.chunk.subtask, want);
}

#[test]
fn rows_join_a_decode_in_flight_and_get_what_they_get_alone() {
    let f = fixture();
    let m = FastWamPolicy::load(&f.model, &RuntimeOptions::default()).unwrap();
    let obs = observations(&f.rel);
    let prepared: Vec<_> = obs
        .iter()
        .map(|o| m.preparer().prepare(o).unwrap())
        .collect();
    let tr = ReasoningMode::Forced {
        text: true,
        visual: false,
    };
    let tasks = ["put the red cube in the basket", "open the drawer"];
    let eps: Vec<FastWamEpisode> = tasks.iter().map(|t| m.new_episode(t, 1).unwrap()).collect();
    let reqs: Vec<StepRequest<'_, FastWamEpisode>> = (0..2)
        .map(|i| StepRequest {
            episode: &eps[i],
            observation: &prepared[i],
            mode: tr,
            return_dreams: false,
        })
        .collect();
    // Alone, one row at a time.
    let alone: Vec<String> = (0..2)
        .map(|i| m.step(&reqs[i..=i]).unwrap().pop().unwrap().chunk.subtask)
        .collect();
    // Row 1 joins after row 0 decoded two tokens; the decode has 2 slots,
    // and a third row opens a second cache group.
    let mut rows = m.perceive(&reqs).unwrap();
    let extra = m.perceive(&reqs[1..]).unwrap().pop().unwrap();
    rows.push(extra);
    let mut decode = m.reason_begin(&[&rows[0]]).unwrap();
    let mut finished = Vec::new();
    for _ in 0..2 {
        finished.extend(m.reason_advance(&mut decode).unwrap());
    }
    m.reason_join(&mut decode, &[&rows[1], &rows[2]]).unwrap();
    while adawam_models::staged::Decoding::active(&decode) > 0 {
        finished.extend(m.reason_advance(&mut decode).unwrap());
    }
    finished.sort();
    assert_eq!(finished, vec![0, 1, 2]);
    let mut refs: Vec<(usize, &mut _)> = rows.iter_mut().enumerate().collect();
    m.reason_finish(&mut decode, &mut refs).unwrap();
    let outs = StagedModel::act(&m, rows.into_iter().map(|p| (p, None)).collect()).unwrap();
    let got: Vec<&str> = outs.iter().map(|o| o.chunk.subtask.as_str()).collect();
    assert_eq!(
        got,
        vec![alone[0].as_str(), alone[1].as_str(), alone[1].as_str()]
    );
}
