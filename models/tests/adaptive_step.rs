//! The batched adaptive step: batch invariance, determinism, invocation
//! counting, `<TR>` updating the subtask, each mode, finiteness and dreams.
//! All on the embedded default model (seeded weights), on the CPU.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use adawam_models::model::Module;
use adawam_models::{
    AdaWam, ImageU8, Imagined, ModelSource, Observation, Perceived, PreparedObservation,
    ReasoningMode, RuntimeOptions, StagedModel, StepOutput, StepRequest,
};

fn model() -> AdaWam {
    AdaWam::load_embedded(&RuntimeOptions::default()).unwrap()
}

/// The embedded model's files with its config changed by `edit`.
fn source_with(edit: impl FnOnce(&mut serde_json::Value)) -> ModelSource {
    let mut src = ModelSource::embedded();
    let mut cfg: serde_json::Value = serde_json::from_str(&src.config_json).unwrap();
    edit(&mut cfg);
    src.config_json = cfg.to_string();
    src
}

/// The embedded model with its config changed by `edit`.
fn model_with(edit: impl FnOnce(&mut serde_json::Value)) -> AdaWam {
    AdaWam::load(&source_with(edit), &RuntimeOptions::default()).unwrap()
}

/// The embedded model with both router thresholds set to `thr`.
fn model_with_thresholds(text: f32, visual: f32) -> AdaWam {
    model_with(|cfg| {
        cfg["router"]["text_threshold"] = serde_json::json!(text);
        cfg["router"]["visual_threshold"] = serde_json::json!(visual);
    })
}

/// The embedded model with `action_dit.max_prefix_delay` set to `d`.
fn model_with_prefix_delay(d: usize) -> AdaWam {
    model_with(|cfg| cfg["action_dit"]["max_prefix_delay"] = serde_json::json!(d))
}

/// A deterministic observation that differs by `variant`.
fn observation(m: &AdaWam, variant: usize) -> PreparedObservation {
    let spec = &m.config().observation;
    let images = spec
        .cameras
        .iter()
        .enumerate()
        .map(|(ci, cam)| {
            let img = ImageU8::from_fn(spec.image_height, spec.image_width, |r, c| {
                let v = (r * 7 + c * 3 + variant * 31 + ci * 57) % 256;
                [
                    v as u8,
                    ((v * 5) % 256) as u8,
                    ((r + variant * 13) % 256) as u8,
                ]
            });
            (cam.clone(), img)
        })
        .collect();
    // Within the range of the world's states (positions in the unit cube,
    // flags in {0, 1}), as the policy is trained on.
    let state = (0..spec.state_dim)
        .map(|i| ((i * 37 + variant * 11) % 100) as f32 / 100.0)
        .collect();
    m.prepare(&Observation { images, state }).unwrap()
}

const TASKS: [&str; 3] = [
    "put the red cube in the basket",
    "put both the red cube and the blue cylinder in the basket",
    "open the drawer and put the bowl inside",
];

fn run(
    m: &AdaWam,
    eps: &[adawam_models::EpisodeState],
    obs: &[PreparedObservation],
    modes: &[ReasoningMode],
    dreams: bool,
) -> Vec<StepOutput> {
    let batch: Vec<StepRequest<'_>> = eps
        .iter()
        .zip(obs)
        .zip(modes)
        .map(|((e, o), &mode)| StepRequest {
            episode: e,
            observation: o,
            mode,
            return_dreams: dreams,
        })
        .collect();
    m.step(&batch).unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Stated tolerance for batch invariance: BLAS reductions may block
/// differently for different batch sizes.
const BATCH_TOLERANCE: f32 = 1e-4;

#[test]
fn a_sample_does_not_depend_on_its_batch() {
    let m = model();
    let modes = [
        ReasoningMode::Adaptive,
        ReasoningMode::Forced {
            text: true,
            visual: true,
        },
        ReasoningMode::ActionOnly,
        ReasoningMode::Forced {
            text: false,
            visual: true,
        },
        ReasoningMode::AlwaysVisual,
        ReasoningMode::NoVisualReasoning,
        ReasoningMode::Forced {
            text: true,
            visual: false,
        },
        ReasoningMode::NoTextReasoning,
    ];
    let n = modes.len();
    let mut alone: Vec<_> = (0..n)
        .map(|i| m.new_episode(TASKS[i % 3], 100 + i as u64).unwrap())
        .collect();
    let mut together = alone.clone();
    for step in 0..3 {
        let obs: Vec<_> = (0..n).map(|i| observation(&m, i + step * 10)).collect();
        let joint = run(&m, &together, &obs, &modes, false);
        for i in 0..n {
            let single = run(&m, &alone[i..=i], &obs[i..=i], &modes[i..=i], false).remove(0);
            let j = &joint[i].chunk;
            let s = &single.chunk;
            let d = max_abs_diff(&j.actions, &s.actions);
            assert!(
                d <= BATCH_TOLERANCE,
                "step {step} sample {i}: actions differ by {d}"
            );
            assert_eq!(
                (j.router.text, j.router.visual),
                (s.router.text, s.router.visual),
                "sample {i}"
            );
            assert!((j.router.text_prob - s.router.text_prob).abs() < 1e-5);
            assert!((j.router.visual_prob - s.router.visual_prob).abs() < 1e-5);
            assert_eq!(j.subtask, s.subtask, "sample {i}");
            alone[i] = single.episode;
        }
        together = joint.into_iter().map(|o| o.episode).collect();
    }
}

#[test]
fn same_inputs_and_seed_give_identical_outputs_and_seeds_matter() {
    let (m1, m2) = (model(), model());
    let mode = [ReasoningMode::Forced {
        text: true,
        visual: true,
    }];
    let a = run(
        &m1,
        &[m1.new_episode(TASKS[1], 5).unwrap()],
        &[observation(&m1, 1)],
        &mode,
        true,
    );
    let b = run(
        &m2,
        &[m2.new_episode(TASKS[1], 5).unwrap()],
        &[observation(&m2, 1)],
        &mode,
        true,
    );
    assert_eq!(a[0].chunk.actions, b[0].chunk.actions);
    assert_eq!(a[0].chunk.subtask, b[0].chunk.subtask);
    assert_eq!(a[0].chunk.dreams, b[0].chunk.dreams);
    let c = run(
        &m1,
        &[m1.new_episode(TASKS[1], 6).unwrap()],
        &[observation(&m1, 1)],
        &mode,
        false,
    );
    assert!(
        max_abs_diff(&a[0].chunk.actions, &c[0].chunk.actions) > 1e-3,
        "another seed, other noise"
    );
}

#[test]
fn the_action_noise_scale_narrows_the_draw_and_zero_leaves_the_seed_out() {
    let with =
        |k: f64| model_with(|c| c["action_dit"]["flow"]["noise_scale"] = serde_json::json!(k));
    let chunk = |m: &AdaWam, seed: u64| {
        let mode = [ReasoningMode::Forced {
            text: false,
            visual: false,
        }];
        let ep = m.new_episode(TASKS[0], seed).unwrap();
        run(m, &[ep], &[observation(m, 2)], &mode, false)[0]
            .chunk
            .actions
            .clone()
    };
    let spread = |m: &AdaWam| max_abs_diff(&chunk(m, 1), &chunk(m, 2));
    let (unit, half, zero) = (with(1.0), with(0.5), with(0.0));
    assert_eq!(unit.config().action_dit.flow.noise_scale, 1.0);
    // At 0 every draw starts at the prior's mean: the seed no longer matters.
    assert_eq!(chunk(&zero, 1), chunk(&zero, 2));
    // Below 1 two seeds' chunks lie closer together, and still differ.
    let (s1, s05) = (spread(&unit), spread(&half));
    assert!(s05 < s1 && s05 > 1e-4, "spread {s05} at 0.5, {s1} at 1");
    // The scale is part of the model's config, refused out of range.
    let src = source_with(|c| c["action_dit"]["flow"]["noise_scale"] = serde_json::json!(-1.0));
    let e = AdaWam::load(&src, &RuntimeOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("action_dit.flow.noise_scale"), "{e}");
}

#[test]
fn text_and_video_modules_run_only_for_rows_that_fire() {
    let m = model_with_thresholds(1.0, 1.0); // the router never fires
    let inv = m.invocations();
    let eps: Vec<_> = (0..4)
        .map(|i| m.new_episode(TASKS[i % 3], i as u64).unwrap())
        .collect();
    let obs: Vec<_> = (0..4).map(|i| observation(&m, i)).collect();
    let adaptive = [ReasoningMode::Adaptive; 4];
    let out = run(&m, &eps, &obs, &adaptive, false);
    assert!(out
        .iter()
        .all(|o| !o.chunk.router.text && !o.chunk.router.visual));
    assert_eq!(inv.calls(Module::TextReasoner), 0);
    assert_eq!(inv.calls(Module::VideoDit), 0);
    assert_eq!(
        (inv.calls(Module::Encoder), inv.samples(Module::Encoder)),
        (1, 4)
    );
    assert_eq!(
        (inv.calls(Module::Router), inv.samples(Module::Router)),
        (1, 4)
    );
    assert_eq!(
        (inv.calls(Module::ActionDit), inv.samples(Module::ActionDit)),
        (1, 4)
    );
    assert!(out
        .iter()
        .all(|o| o.chunk.timings.video_dit.is_zero() && o.chunk.timings.text_reasoner.is_zero()));

    // Two rows force <VR>, one forces <TR>: one batched call each, with only those rows.
    let mixed = [
        ReasoningMode::Forced {
            text: false,
            visual: true,
        },
        ReasoningMode::Adaptive,
        ReasoningMode::Forced {
            text: true,
            visual: true,
        },
        ReasoningMode::ActionOnly,
    ];
    let out = run(&m, &eps, &obs, &mixed, false);
    assert_eq!(
        (inv.calls(Module::VideoDit), inv.samples(Module::VideoDit)),
        (1, 2)
    );
    assert_eq!(
        (
            inv.calls(Module::TextReasoner),
            inv.samples(Module::TextReasoner)
        ),
        (1, 1)
    );
    // ActionDiT: one call without foresight (rows 1, 3) and one with (rows 0, 2).
    assert_eq!(
        (inv.calls(Module::ActionDit), inv.samples(Module::ActionDit)),
        (3, 8)
    );
    let fired: Vec<bool> = out.iter().map(|o| o.chunk.router.visual).collect();
    assert_eq!(fired, vec![true, false, true, false]);
    assert!(!out[0].chunk.timings.video_dit.is_zero() && out[1].chunk.timings.video_dit.is_zero());
}

#[test]
fn text_reasoning_updates_the_subtask_and_its_embedding() {
    let m = model();
    // On these synthetic frames the copying reasoner may write the whole
    // instruction back (it copies word after word), which leaves nothing
    // to observe: take the first task and frame where it writes something
    // else.
    let forced = [ReasoningMode::Forced {
        text: true,
        visual: false,
    }];
    let (task, ep, obs, tr) = TASKS
        .iter()
        .flat_map(|&task| (0..6).map(move |v| (task, v)))
        .find_map(|(task, v)| {
            let ep = m.new_episode(task, 3).unwrap();
            let obs = [observation(&m, v)];
            let tr = run(&m, std::slice::from_ref(&ep), &obs, &forced, false).remove(0);
            (tr.chunk.subtask != task).then_some((task, ep, obs, tr))
        })
        .expect("on some task and frame the reasoner writes a subtask other than the task");
    assert_eq!(
        ep.subtask, task,
        "an episode starts with the task as its subtask"
    );
    assert!(tr.chunk.router.text);
    assert_ne!(tr.chunk.subtask, task, "the reasoner wrote a new subtask");
    assert!(!tr.chunk.subtask.is_empty());
    assert_eq!(
        tr.episode.subtask, tr.chunk.subtask,
        "the next step keeps it"
    );
    let diff = (tr.episode.subtask_embedding() - ep.subtask_embedding())
        .abs()
        .max()
        .double_value(&[]);
    assert!(diff > 1e-4, "the subtask embedding changed too");
    assert_eq!(ep.subtask, task, "the input episode is not modified");
    // Without <TR>, the subtask carries over unchanged.
    let next = run(
        &m,
        std::slice::from_ref(&tr.episode),
        &obs,
        &[ReasoningMode::Forced {
            text: false,
            visual: false,
        }],
        false,
    )
    .remove(0);
    assert_eq!(next.chunk.subtask, tr.chunk.subtask);
    assert_eq!(next.episode.step, 2);
}

#[test]
fn each_mode_behaves_as_named() {
    // Thresholds at 0 make the router fire both bits, so every mode's
    // override shows; at 1 the router fires only a bit whose probability
    // saturates to exactly 1.0 in f32 (the trained default's `<TR>` on a
    // fresh episode does), so there the bits follow the probabilities.
    for thr in [0.0f32, 1.0] {
        let m = model_with_thresholds(thr, thr);
        for mode in ReasoningMode::NAMED {
            let mut ep = m.new_episode(TASKS[1], 9).unwrap();
            let (calls_t, calls_v) = (
                m.invocations().calls(Module::TextReasoner),
                m.invocations().calls(Module::VideoDit),
            );
            let mut fired_t = 0;
            let mut fired_v = 0;
            for step in 0..2 {
                let out = run(&m, &[ep], &[observation(&m, step)], &[mode], false).remove(0);
                let r = out.chunk.router;
                let (router_t, router_v) = (r.text_prob >= thr, r.visual_prob >= thr);
                if thr == 0.0 {
                    assert!(router_t && router_v, "{mode}: threshold 0 fires both");
                }
                let (want_t, want_v) = match mode {
                    ReasoningMode::Adaptive => (router_t, router_v),
                    ReasoningMode::AlwaysVisual => (router_t, true),
                    ReasoningMode::ActionOnly => (false, false),
                    ReasoningMode::NoTextReasoning => (false, router_v),
                    ReasoningMode::NoVisualReasoning => (router_t, false),
                    ReasoningMode::Forced { .. } => unreachable!(),
                };
                assert_eq!((r.text, r.visual), (want_t, want_v), "{mode} thr {thr}");
                fired_t += usize::from(r.text);
                if fired_t == 0 {
                    assert_eq!(
                        out.chunk.subtask, TASKS[1],
                        "{mode}: until <TR> fires the subtask stays the task"
                    );
                }
                fired_v += usize::from(r.visual);
                ep = out.episode;
            }
            let inv = m.invocations();
            assert_eq!(
                inv.calls(Module::TextReasoner) - calls_t,
                fired_t as u64,
                "{mode}"
            );
            assert_eq!(
                inv.calls(Module::VideoDit) - calls_v,
                fired_v as u64,
                "{mode}"
            );
        }
    }
}

#[test]
fn foresight_conditions_the_actions_and_dreams_decode() {
    let m = model();
    let cfg = m.config().clone();
    let ep = m.new_episode(TASKS[2], 11).unwrap();
    let obs = [observation(&m, 4)];
    let with = run(
        &m,
        std::slice::from_ref(&ep),
        &obs,
        &[ReasoningMode::Forced {
            text: false,
            visual: true,
        }],
        true,
    )
    .remove(0);
    let without = run(
        &m,
        std::slice::from_ref(&ep),
        &obs,
        &[ReasoningMode::Forced {
            text: false,
            visual: false,
        }],
        true,
    )
    .remove(0);
    assert!(
        max_abs_diff(&with.chunk.actions, &without.chunk.actions) > 1e-3,
        "foresight is used"
    );
    assert!(without.chunk.dreams.is_empty());
    let k = cfg.video_dit.future_frames;
    assert_eq!(with.chunk.dreams.len(), k * cfg.observation.cameras.len());
    for d in &with.chunk.dreams {
        assert!((1..=k).contains(&d.future));
        assert!(cfg.observation.cameras.contains(&d.camera));
        assert_eq!(
            d.image.data.len(),
            cfg.observation.image_height * cfg.observation.image_width * 3
        );
    }
}

#[test]
fn outputs_are_finite_and_shaped() {
    let m = model();
    let cfg = m.config().clone();
    let n = 6;
    let mut eps: Vec<_> = (0..n)
        .map(|i| m.new_episode(TASKS[i % 3], i as u64).unwrap())
        .collect();
    let modes: Vec<_> = (0..n)
        .map(|i| ReasoningMode::Forced {
            text: i % 2 == 0,
            visual: i % 3 == 0,
        })
        .collect();
    for step in 0..4 {
        let obs: Vec<_> = (0..n).map(|i| observation(&m, i * 3 + step)).collect();
        let out = run(&m, &eps, &obs, &modes, true);
        for (i, o) in out.iter().enumerate() {
            let c = &o.chunk;
            assert_eq!(c.step, step as u64);
            assert_eq!(
                (c.horizon, c.action_dim),
                (cfg.action.chunk_len, cfg.action.action_dim)
            );
            assert_eq!(c.actions.len(), c.horizon * c.action_dim);
            assert!(
                c.actions.iter().all(|v| v.is_finite()),
                "sample {i} step {step}"
            );
            for p in [c.router.text_prob, c.router.visual_prob] {
                assert!(p.is_finite() && (0.0..=1.0).contains(&p));
            }
            assert!(o.episode.history().len() == (step + 1).min(cfg.video_dit.history_frames));
        }
        eps = out.into_iter().map(|o| o.episode).collect();
    }
}

#[test]
fn reset_starts_the_episode_over() {
    let m = model();
    let ep = m.new_episode(TASKS[0], 21).unwrap();
    let mode = [ReasoningMode::Forced {
        text: true,
        visual: true,
    }];
    let first = run(
        &m,
        std::slice::from_ref(&ep),
        &[observation(&m, 0)],
        &mode,
        false,
    )
    .remove(0);
    let second = run(&m, &[first.episode], &[observation(&m, 1)], &mode, false).remove(0);
    let reset = m.reset_episode(&second.episode);
    assert_eq!(
        (reset.step, reset.subtask.as_str(), reset.history().len()),
        (0, TASKS[0], 0)
    );
    let again = run(&m, &[reset], &[observation(&m, 0)], &mode, false).remove(0);
    assert_eq!(
        again.chunk.actions, first.chunk.actions,
        "a reset episode replays the first"
    );
}

#[test]
fn bad_observations_are_typed_errors_through_the_model() {
    let m = model();
    let spec = m.config().observation.clone();
    let img = ImageU8::from_fn(spec.image_height, spec.image_width, |_, _| [1, 2, 3]);
    let mut obs = Observation {
        images: spec
            .cameras
            .iter()
            .map(|c| (c.clone(), img.clone()))
            .collect(),
        state: vec![0.0; spec.state_dim],
    };
    obs.state[0] = f32::NAN;
    let e = m.prepare(&obs).unwrap_err();
    assert!(
        matches!(e, adawam_models::ModelError::Observation(_)),
        "{e:?}"
    );
    assert!(e.to_string().contains("observation.state[0]"));
    let e = m.new_episode("", 0).unwrap_err();
    assert!(e.to_string().contains("task: must not be empty"), "{e}");
}

#[test]
fn reduced_precision_runs_and_stays_finite() {
    let m = AdaWam::load_embedded(&RuntimeOptions {
        device: tch::Device::Cpu,
        dtype: adawam_models::DType::BF16,
    })
    .unwrap();
    assert_eq!(m.kind(), tch::Kind::BFloat16);
    let ep = m.new_episode(TASKS[0], 1).unwrap();
    let out = run(
        &m,
        &[ep],
        &[observation(&m, 0)],
        &[ReasoningMode::Forced {
            text: true,
            visual: true,
        }],
        true,
    )
    .remove(0);
    assert!(out.chunk.actions.iter().all(|v| v.is_finite()));
    let f32_model = model();
    let ep = f32_model.new_episode(TASKS[0], 1).unwrap();
    let reference = run(
        &f32_model,
        &[ep],
        &[observation(&f32_model, 0)],
        &[ReasoningMode::Forced {
            text: false,
            visual: true,
        }],
        false,
    )
    .remove(0);
    let bf16 = run(
        &m,
        &[m.new_episode(TASKS[0], 1).unwrap()],
        &[observation(&m, 0)],
        &[ReasoningMode::Forced {
            text: false,
            visual: true,
        }],
        false,
    )
    .remove(0);
    let scale = reference
        .chunk
        .actions
        .iter()
        .map(|v| v.abs())
        .fold(0.0, f32::max);
    let d = max_abs_diff(&reference.chunk.actions, &bf16.chunk.actions);
    assert!(
        d < 0.25 * scale.max(1.0),
        "bf16 stays close to f32: {d} vs scale {scale}"
    );
}

#[test]
fn staged_execution_across_batches_equals_the_step() {
    // The scheduler's pattern: two stage-1 batches, their <VR> rows imagined
    // together, the other rows acted on at once.
    let m = model();
    let modes: Vec<ReasoningMode> = (0..8)
        .map(|i| ReasoningMode::Forced {
            text: i % 3 == 0,
            visual: i % 2 == 0,
        })
        .collect();
    let eps: Vec<_> = (0..8)
        .map(|i| m.new_episode(TASKS[i % 3], 40 + i as u64).unwrap())
        .collect();
    let obs: Vec<_> = (0..8).map(|i| observation(&m, i)).collect();
    let reference = run(&m, &eps, &obs, &modes, true);

    let request = |i: usize| StepRequest {
        episode: &eps[i],
        observation: &obs[i],
        mode: modes[i],
        return_dreams: true,
    };
    let first: Vec<_> = (0..4).map(request).collect();
    let second: Vec<_> = (4..8).map(request).collect();
    let mut perceptions: Vec<_> = m.perceive(&first).unwrap();
    perceptions.extend(m.perceive(&second).unwrap());
    // The text stage on the <TR> rows of both batches together.
    let mut text: Vec<_> = perceptions.iter_mut().filter(|p| p.wants_text()).collect();
    assert!(!text.is_empty());
    m.reason(&mut text).unwrap();
    let (seeing, plain): (Vec<_>, Vec<_>) = perceptions
        .into_iter()
        .enumerate()
        .partition(|(_, p)| p.wants_foresight());
    let imagined = imagine(&m, &seeing.iter().map(|(_, p)| p).collect::<Vec<_>>());
    let mut staged: Vec<(usize, adawam_models::StepOutput)> = Vec::new();
    let plain_idx: Vec<usize> = plain.iter().map(|(i, _)| *i).collect();
    let plain_out = m
        .act(plain.into_iter().map(|(_, p)| (p, None)).collect())
        .unwrap();
    staged.extend(plain_idx.into_iter().zip(plain_out));
    let seeing_idx: Vec<usize> = seeing.iter().map(|(i, _)| *i).collect();
    let seeing_out = m
        .act(
            seeing
                .into_iter()
                .map(|(_, p)| p)
                .zip(imagined.into_iter().map(Some))
                .collect(),
        )
        .unwrap();
    staged.extend(seeing_idx.into_iter().zip(seeing_out));
    staged.sort_by_key(|(i, _)| *i);
    for ((i, s), r) in staged.iter().zip(&reference) {
        let d = max_abs_diff(&s.chunk.actions, &r.chunk.actions);
        assert!(d <= BATCH_TOLERANCE, "row {i}: {d}");
        assert_eq!(s.chunk.subtask, r.chunk.subtask);
        assert_eq!(s.chunk.router.visual, r.chunk.router.visual);
        assert_eq!(s.chunk.dreams.len(), r.chunk.dreams.len());
        assert_eq!(s.episode.step, 1);
    }
}

#[test]
fn an_episode_restored_from_its_snapshot_continues_bit_for_bit() {
    let m = model();
    let mode = [ReasoningMode::Forced {
        text: true,
        visual: true,
    }];
    let mut ep = m.new_episode(TASKS[1], 42).unwrap();
    for v in 0..3 {
        ep = run(&m, &[ep], &[observation(&m, v)], &mode, false)
            .remove(0)
            .episode;
    }
    let bytes = ep.to_snapshot().unwrap();
    let restored = m.restore_episode(&bytes).unwrap();
    assert_eq!(
        (
            &restored.task,
            &restored.subtask,
            restored.step,
            restored.seed
        ),
        (&ep.task, &ep.subtask, ep.step, ep.seed)
    );
    assert_eq!(restored.history().len(), ep.history().len());
    assert_eq!(
        restored.to_snapshot().unwrap(),
        bytes,
        "a snapshot round-trips byte for byte"
    );
    let a = run(&m, &[ep], &[observation(&m, 7)], &mode, false).remove(0);
    let b = run(&m, &[restored], &[observation(&m, 7)], &mode, false).remove(0);
    assert_eq!(a.chunk.actions, b.chunk.actions);
    assert_eq!(a.chunk.subtask, b.chunk.subtask);

    // Damaged or foreign snapshots are refused with the field named.
    let err = m.restore_episode(&bytes[..bytes.len() / 2]).unwrap_err();
    assert!(err.to_string().starts_with("episode snapshot:"), "{err}");
    let mut shape = adawam_models::episode::SnapshotShape::of(m.config());
    shape.history_frames += 1;
    let err = adawam_models::EpisodeState::from_snapshot(&bytes, &shape, m.device(), m.kind())
        .unwrap_err();
    assert!(err.to_string().contains("history_capacity"), "{err}");
    let mut shape = adawam_models::episode::SnapshotShape::of(m.config());
    shape.text_dim += 1;
    let err = adawam_models::EpisodeState::from_snapshot(&bytes, &shape, m.device(), m.kind())
        .unwrap_err();
    assert!(err.to_string().contains("task_embedding.tokens"), "{err}");
}

#[test]
fn a_video_dit_pass_run_one_flow_step_at_a_time_equals_one_pass() {
    let m = model();
    let eps: Vec<_> = (0..3)
        .map(|i| m.new_episode(TASKS[i], 70 + i as u64).unwrap())
        .collect();
    let obs: Vec<_> = (0..3).map(|i| observation(&m, i)).collect();
    let perceive = || {
        let reqs: Vec<StepRequest<'_>> = (0..3)
            .map(|i| StepRequest {
                episode: &eps[i],
                observation: &obs[i],
                mode: ReasoningMode::Forced {
                    text: false,
                    visual: true,
                },
                return_dreams: true,
            })
            .collect();
        m.perceive(&reqs).unwrap()
    };
    let act = |p: Vec<adawam_models::Perception>, f: Vec<adawam_models::Foresight>| {
        m.act(p.into_iter().zip(f.into_iter().map(Some)).collect())
            .unwrap()
    };

    let p1 = perceive();
    let whole = imagine(&m, &p1.iter().collect::<Vec<_>>());
    let out1 = act(p1, whole);

    let p2 = perceive();
    let refs: Vec<_> = p2.iter().collect();
    let early = m.imagine_begin(&refs).unwrap();
    assert!(!early.done());
    assert!(
        m.imagine_finish(early, &refs).is_err(),
        "an unfinished pass is refused"
    );
    let mut pass = m.imagine_begin(&refs).unwrap();
    let mut steps = 0;
    while !pass.done() {
        m.imagine_advance(&mut pass, 1).unwrap();
        steps += 1;
    }
    assert_eq!(steps, m.config().video_dit.flow.steps);
    let stepped = m.imagine_finish(pass, &refs).unwrap();
    drop(refs);
    let out2 = act(p2, stepped);
    for (a, b) in out1.iter().zip(&out2) {
        assert_eq!(a.chunk.actions, b.chunk.actions, "bit for bit");
        assert_eq!(a.chunk.dreams, b.chunk.dreams);
    }
}

#[test]
fn a_config_without_keypoints_builds_the_earlier_architecture_and_steps() {
    // Model directories written before the keypoint readout have none of its
    // fields (nor the later real-time chunking ones); they must still parse,
    // build without its tensors, and run.
    let src = ModelSource::embedded();
    let mut cfg: serde_json::Value = serde_json::from_str(&src.config_json).unwrap();
    for f in [
        "keypoints",
        "subtask_keypoints",
        "global_condition",
        "max_prefix_delay",
        "prefix_summary",
    ] {
        cfg["action_dit"].as_object_mut().unwrap().remove(f);
    }
    cfg["visual_encoder"]
        .as_object_mut()
        .unwrap()
        .remove("keypoint_stage");
    let cfg: adawam_models::ModelConfig = serde_json::from_value(cfg).unwrap();
    assert_eq!(cfg.keypoints_per_frame(), 0);
    assert!(!cfg.action_dit.global_condition);
    let plain = AdaWam::seeded(cfg, &src.tokenizer_json, 5).unwrap();
    let names: Vec<String> = plain.var_store().variables().into_keys().collect();
    assert!(
        !names
            .iter()
            .any(|n| n.starts_with("action_dit.keypoints") || n.starts_with("action_dit.global")),
        "{names:?}"
    );
    // The embedded default has them.
    let with = model();
    assert!(with.config().keypoints_per_frame() > 0);
    assert!(with
        .var_store()
        .variables()
        .contains_key("action_dit.keypoints.subtask_query.weight"));
    let eps = vec![plain.new_episode(TASKS[0], 3).unwrap()];
    let obs = vec![observation(&plain, 1)];
    for mode in [ReasoningMode::ActionOnly, ReasoningMode::AlwaysVisual] {
        let out = run(&plain, &eps, &obs, &[mode], false);
        assert!(out[0].chunk.actions.iter().all(|v| v.is_finite()));
    }
}

/// One uninterrupted VideoDiT pass over `rows`.
fn imagine(m: &AdaWam, rows: &[&adawam_models::Perception]) -> Vec<adawam_models::Foresight> {
    let mut pass = m.imagine_begin(rows).unwrap();
    m.imagine_advance(&mut pass, usize::MAX).unwrap();
    m.imagine_finish(pass, rows).unwrap()
}

#[test]
fn rows_joining_a_decode_between_tokens_write_what_they_write_alone() {
    // Continuous batching of the text stage: rows join a decode in flight
    // after 0, 2 and 3 tokens, and each leaves when it is done. Every row's
    // subtask (and so its chunk) equals its own step alone.
    use adawam_models::Decoding;
    let m = model();
    let forced = ReasoningMode::Forced {
        text: true,
        visual: false,
    };
    let n = 5;
    let eps: Vec<_> = (0..n)
        .map(|i| m.new_episode(TASKS[i % 3], 70 + i as u64).unwrap())
        .collect();
    let obs: Vec<_> = (0..n).map(|i| observation(&m, 20 + i)).collect();
    let alone: Vec<StepOutput> = (0..n)
        .map(|i| run(&m, &eps[i..=i], &obs[i..=i], &[forced], false).remove(0))
        .collect();
    let requests: Vec<_> = (0..n)
        .map(|i| StepRequest {
            episode: &eps[i],
            observation: &obs[i],
            mode: forced,
            return_dreams: false,
        })
        .collect();
    let mut rows = m.perceive(&requests).unwrap();
    let mut finished = Vec::new();
    let mut decode = {
        let first: Vec<_> = rows[..2].iter().collect();
        m.reason_begin(&first).unwrap()
    };
    let mut tokens = 0;
    let mut longest_at_join = 0;
    while decode.active() > 0 || finished.len() < n {
        if tokens == 2 || tokens == 3 {
            let (from, to) = if tokens == 2 { (2, 4) } else { (4, 5) };
            longest_at_join = longest_at_join.max(decode.active());
            let join: Vec<_> = rows[from..to].iter().collect();
            m.reason_join(&mut decode, &join).unwrap();
        }
        finished.extend(m.reason_advance(&mut decode).unwrap());
        tokens += 1;
        assert!(tokens < 100, "the decode ends");
    }
    assert!(
        longest_at_join > 0,
        "rows joined while others were still decoding"
    );
    let mut sorted = finished.clone();
    sorted.sort_unstable();
    assert_eq!(sorted, (0..n).collect::<Vec<_>>(), "each row finished once");
    {
        let mut by_index: Vec<(usize, &mut adawam_models::Perception)> =
            rows.iter_mut().enumerate().collect();
        m.reason_finish(&mut decode, &mut by_index).unwrap();
    }
    let out = m
        .act(rows.into_iter().map(|p| (p, None)).collect())
        .unwrap();
    let mut changed = 0;
    for (i, (o, a)) in out.iter().zip(&alone).enumerate() {
        assert_eq!(o.chunk.subtask, a.chunk.subtask, "row {i}");
        changed += usize::from(o.chunk.subtask != TASKS[i % 3]);
        let d = max_abs_diff(&o.chunk.actions, &a.chunk.actions);
        assert!(d <= BATCH_TOLERANCE, "row {i}: {d}");
        assert!(o.chunk.timings.text_reasoner > std::time::Duration::ZERO);
    }
    assert!(changed > 0, "the reasoner wrote new subtasks");
}

#[test]
fn real_time_chunking_guidance_follows_the_prefix_and_leaves_other_rows_unchanged() {
    use adawam_models::realtime_chunking::ActionPrefix;
    // Not trained to condition on a prefix: every delay is guided.
    let m = model_with_prefix_delay(0);
    let (h, a) = (m.config().action.chunk_len, m.config().action.action_dim);
    let modes = [ReasoningMode::ActionOnly, ReasoningMode::AlwaysVisual];
    let eps: Vec<_> = (0..2)
        .map(|i| m.new_episode(TASKS[i], 70 + i as u64).unwrap())
        .collect();
    let first = run(
        &m,
        &eps,
        &[observation(&m, 1), observation(&m, 2)],
        &modes,
        false,
    );
    let next: Vec<_> = first.iter().map(|o| o.episode.clone()).collect();
    // Each robot will still execute the second half of its chunk while the
    // next one is computed, 3 control steps of it before that one arrives.
    let prefix = |o: &StepOutput| ActionPrefix {
        actions: o.chunk.actions[(h / 2) * a..].to_vec(),
        rows: h - h / 2,
        delay: 3,
    };
    for row in 0..2 {
        // The scene as the robot sees it one chunk on, where the prefix is
        // what its policy would still do (in closed loop the view changes
        // little between chunks; against an unrelated view, guidance
        // towards a prefix the policy finds implausible can fail).
        let obs = [observation(&m, 1), observation(&m, 2)];
        let plain = run(&m, &next, &obs, &modes, false);
        let p = prefix(&first[row]);
        let guided_obs: Vec<_> = obs
            .iter()
            .enumerate()
            .map(|(i, o)| {
                let o = o.shallow_clone();
                if i == row {
                    o.with_prefix(Some(p.clone()))
                } else {
                    o
                }
            })
            .collect();
        let guided = run(&m, &next, &guided_obs, &modes, false);
        let (g, u) = (&guided[row].chunk, &plain[row].chunk);
        let follow = g
            .prefix_follow
            .expect("the guided row reports how it followed");
        // In the model's normalized units, as the server reports it.
        let norm =
            |x: &[f32]| adawam_models::postprocess::normalize_actions(x, &m.config().normalization);
        let target = p.normalized(norm);
        let unguided = target.follow(&norm(&u.actions), a);
        let recomputed = target.follow(&norm(&g.actions), a);
        assert!((follow.delay_max_error - recomputed.delay_max_error).abs() < 1e-3);
        assert!((follow.overlap_rms_error - recomputed.overlap_rms_error).abs() < 1e-3);
        assert!(
            follow.delay_max_error < 0.5 * unguided.delay_max_error,
            "row {row}: {follow:?} guided vs {unguided:?} unguided"
        );
        assert!(
            follow.overlap_rms_error < unguided.overlap_rms_error,
            "row {row}"
        );
        // The other row is sampled apart, unguided: the same chunk.
        let other = 1 - row;
        assert!(guided[other].chunk.prefix_follow.is_none());
        assert!(
            max_abs_diff(&guided[other].chunk.actions, &plain[other].chunk.actions)
                <= BATCH_TOLERANCE
        );
        assert!(g.actions.iter().all(|x| x.is_finite()));
    }
}

#[test]
fn a_trained_prefix_is_given_exactly_a_longer_one_is_guided_and_delay_zero_is_plain() {
    use adawam_models::realtime_chunking::ActionPrefix;
    let (h, a) = {
        let c = model().config().clone();
        (c.action.chunk_len, c.action.action_dim)
    };
    let modes = [ReasoningMode::ActionOnly, ReasoningMode::AlwaysVisual];
    let step = |m: &AdaWam, prefix: Option<&ActionPrefix>| {
        let eps: Vec<_> = (0..2)
            .map(|i| m.new_episode(TASKS[i], 90 + i as u64).unwrap())
            .collect();
        let obs = [observation(m, 3), observation(m, 4)];
        let first = run(m, &eps, &obs, &modes, false);
        let next: Vec<_> = first.iter().map(|o| o.episode.clone()).collect();
        let obs: Vec<_> = [observation(m, 5), observation(m, 6)]
            .into_iter()
            .enumerate()
            .map(|(i, o)| o.with_prefix(prefix.filter(|_| i == 0).cloned()))
            .collect();
        run(m, &next, &obs, &modes, false)
    };
    let prefix = |delay: usize| ActionPrefix {
        actions: (0..(h / 2) * a)
            .map(|e| ((e * 13 % 7) as f32 - 3.0) * 0.01)
            .collect(),
        rows: h / 2,
        delay,
    };
    let trained = model_with_prefix_delay(4);
    let plain = step(&trained, None);

    // d = 3 <= 4: the first 3 actions are the prefix (to float rounding of
    // the normalization's round trip), reported as followed exactly.
    let p = prefix(3);
    let given = step(&trained, Some(&p));
    let g = &given[0].chunk;
    assert!(max_abs_diff(&g.actions[..3 * a], &p.actions[..3 * a]) < 1e-5);
    let follow = g.prefix_follow.expect("a prefixed row reports its follow");
    assert_eq!(follow.delay_max_error, 0.0);
    assert!(max_abs_diff(&g.actions[3 * a..], &plain[0].chunk.actions[3 * a..]) > 1e-4);
    assert!(g.actions.iter().all(|x| x.is_finite()));
    // The row without a prefix is sampled apart: unchanged.
    assert!(given[1].chunk.prefix_follow.is_none());
    assert!(max_abs_diff(&given[1].chunk.actions, &plain[1].chunk.actions) <= BATCH_TOLERANCE);

    // d = 6 > 4: guided, so followed only approximately.
    let guided = step(&trained, Some(&prefix(6)));
    let follow = guided[0].chunk.prefix_follow.unwrap();
    assert!(follow.delay_max_error > 1e-4, "{follow:?}");

    // d = 0: nothing is given; the chunk is the plain one.
    let zero = step(&trained, Some(&prefix(0)));
    assert!(max_abs_diff(&zero[0].chunk.actions, &plain[0].chunk.actions) <= BATCH_TOLERANCE);
}
