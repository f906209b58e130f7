//! DAgger (Ross, Gordon and Bagnell, 2011): roll the current policy out in
//! closed loop, have the scripted expert label the states it visited, and
//! train on them.
//!
//! Demonstrations only show the expert's own states: a policy a few
//! hundredths off its target, or closed on nothing, is somewhere the
//! demonstrations never were, and nothing there tells it how to recover.
//! Here the policy itself drives the world, exactly as a client of the
//! server would (both cameras at the model's resolution, `stride` actions
//! executed per chunk, the latent history kept by the episode state), and
//! at every chunk boundary the expert, on a copy of the world, writes the
//! chunk it would execute from there: the correction, or the retry after a
//! missed grasp.
//!
//! Each labelled boundary becomes one sample, stored as a short
//! [`Episode`] that holds only what a sample reads:
//!
//! * the frames the policy saw at the previous chunk boundaries (its
//!   latent history, masked where the rollout had none);
//! * the frame at the boundary and its proprio state;
//! * the expert's next `chunk_len` actions from there, and the frames its
//!   continuation reaches every `stride` steps (the VideoDiT's target);
//! * the subtask the expert is working on, which makes the sample's `<TR>`
//!   labels the world's own (`DaggerConfig::aggregate_text_bce`); it has
//!   no fine-manipulation labels, so `<VR>`'s BCE is off on the aggregate.

use adawam_annotation::FrameLabel;
use adawam_models::{AdaWam, ModelConfig, ReasoningMode, StagedModel, StepRequest};
use adawam_world::expert::{Expert, Noise};
use adawam_world::task::Split;
use adawam_world::World;

use crate::config::DataConfig;
use crate::data::{observation, render_frame, Episode};
use crate::TrainError;

/// First world seed of the DAgger rollouts (seen split). Training
/// demonstrations use `0..demos`, validation 1 000 000…, the evaluation
/// 2 000 000…: the rollouts never touch an evaluated world.
pub const DAGGER_SEED: u64 = 3_000_000;

/// What one round of rollouts did and collected.
#[derive(Debug, Default)]
pub struct Rollouts {
    /// One sample per chunk boundary the policy reached.
    pub samples: Vec<Episode>,
    /// Episodes rolled out.
    pub episodes: usize,
    /// Episodes the policy completed (every subtask, in order).
    pub solved: usize,
    /// Subtasks the policy completed, summed over the episodes.
    pub subtasks_done: usize,
    /// Subtasks of the episodes, summed.
    pub subtasks: usize,
    /// Chunks requested.
    pub chunks: usize,
    /// Chunks whose `<TR>` fired.
    pub text_fired: usize,
    /// Chunks whose `<VR>` fired.
    pub visual_fired: usize,
}

/// The failure of one rollout, naming its world.
fn failed(seed: u64, why: impl std::fmt::Display) -> TrainError {
    TrainError::Data(format!(
        "DAgger rollout of world {seed} (seen split): {why}"
    ))
}

/// The seed of the expert that labels chunk boundary `k` of the rollout of
/// world `seed`: its noise differs per world and boundary.
fn expert_seed(seed: u64, k: usize) -> u64 {
    seed ^ (k as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

/// The expert's label of the state of `world` at chunk boundary `k` of its
/// rollout, whose earlier boundaries' frames are `past` (oldest first) and
/// whose frame now is `now`: one sample (see the module docs).
fn label(
    world: &World,
    k: usize,
    past: &[Vec<u8>],
    now: Vec<u8>,
    noise: Noise,
    data: &DataConfig,
    model: &ModelConfig,
) -> Result<Episode, TrainError> {
    let s = data.stride;
    let horizon = model.action.chunk_len;
    let history = model.video_dit.history_frames;
    let future = model.video_dit.future_frames;
    // The sample's position: room for the history it has.
    let back = k.min(history - 1);
    let p = back * s;
    let len = p + horizon.max(future * s) + 1;
    let mut frames: Vec<Vec<u8>> = Vec::with_capacity(back + 1 + future);
    let mut frame_of = vec![back; len];
    for j in (1..=back).rev() {
        frame_of[p - j * s] = frames.len();
        frames.push(past[past.len() - j].clone());
    }
    frame_of[p] = frames.len();
    frames.push(now);
    // The expert's continuation, on a copy of the world.
    let mut w = world.clone();
    let mut expert = Expert::new(expert_seed(world.seed, k), noise);
    let state = world.scene.state();
    let mut actions = vec![[0.0f32; 7]; p];
    let subtask = |t: usize, w: &World| FrameLabel {
        t,
        subtask: w.done,
        subtask_text: w.subtask_text(w.done),
        text: false,
        visual: false,
    };
    let mut labels: Vec<FrameLabel> = (0..=p).map(|t| subtask(t, world)).collect();
    for h in 1..len - p {
        let a = expert.act(&w);
        if a.iter().any(|v| !v.is_finite()) {
            return Err(failed(
                world.seed,
                format!("the expert's action at boundary {k} is not finite: {a:?}"),
            ));
        }
        if h <= horizon {
            actions.push(a);
        }
        w.step(&a);
        labels.push(subtask(p + h, &w));
        if h % s == 0 && h / s <= future {
            frame_of[p + h] = frames.len();
            frames.push(render_frame(&w.scene, model));
        }
    }
    Ok(Episode {
        task: world.instruction(),
        subtask_texts: (0..=world.subtasks.len())
            .map(|i| world.subtask_text(i))
            .collect(),
        frames,
        states: vec![state; len],
        actions,
        labels,
        frame_of: Some(frame_of),
        positions: p..p + 1,
    })
}

/// Rolls `model` out on the seen-split worlds `seeds`, `batch` at a time,
/// episode i in `modes[i % modes.len()]`, executing `data.stride` actions of
/// each chunk, and labels every chunk boundary with the expert (its noise
/// from `data`).
pub fn rollout(
    model: &AdaWam,
    seeds: std::ops::Range<u64>,
    modes: &[ReasoningMode],
    batch: usize,
    data: &DataConfig,
) -> Result<Rollouts, TrainError> {
    let cfg = model.config().clone();
    let noise = Noise {
        aim: data.noise_aim,
        jitter: data.noise_jitter,
    };
    let mut out = Rollouts::default();
    let all: Vec<u64> = seeds.collect();
    for (g, group) in all.chunks(batch.max(1)).enumerate() {
        let mut worlds: Vec<World> = group.iter().map(|&s| World::new(s, Split::Seen)).collect();
        let mut episodes = Vec::with_capacity(group.len());
        let mut mode = Vec::with_capacity(group.len());
        for (i, w) in worlds.iter().enumerate() {
            episodes.push(
                model
                    .new_episode(&w.instruction(), w.seed)
                    .map_err(|e| failed(w.seed, e))?,
            );
            mode.push(modes[(g * batch + i) % modes.len()]);
        }
        let mut past: Vec<Vec<Vec<u8>>> = vec![Vec::new(); group.len()];
        let mut k = 0usize;
        loop {
            let active: Vec<usize> = (0..worlds.len())
                .filter(|&i| !worlds[i].finished())
                .collect();
            if active.is_empty() {
                break;
            }
            let mut frames = Vec::with_capacity(active.len());
            let mut prepared = Vec::with_capacity(active.len());
            for &i in &active {
                let px = render_frame(&worlds[i].scene, &cfg);
                let obs = observation(&px, worlds[i].scene.state(), &cfg);
                prepared.push(model.prepare(&obs).map_err(|e| failed(worlds[i].seed, e))?);
                frames.push(px);
            }
            let requests: Vec<StepRequest<'_>> = active
                .iter()
                .zip(&prepared)
                .map(|(&i, o)| StepRequest {
                    episode: &episodes[i],
                    observation: o,
                    mode: mode[i],
                    return_dreams: false,
                })
                .collect();
            let outs = model.step(&requests).map_err(|e| {
                let seeds: Vec<u64> = active.iter().map(|&i| worlds[i].seed).collect();
                TrainError::Data(format!(
                    "DAgger rollout step {k} of worlds {seeds:?} (seen split): {e}"
                ))
            })?;
            drop(requests);
            for ((&i, px), o) in active.iter().zip(frames).zip(outs) {
                let w = &mut worlds[i];
                out.samples
                    .push(label(w, k, &past[i], px.clone(), noise, data, &cfg)?);
                out.chunks += 1;
                out.text_fired += usize::from(o.chunk.router.text);
                out.visual_fired += usize::from(o.chunk.router.visual);
                let a = o.chunk.action_dim;
                for row in o.chunk.actions.chunks(a).take(data.stride) {
                    if w.finished() {
                        break;
                    }
                    if row.iter().any(|v| !v.is_finite()) {
                        return Err(failed(w.seed, format!("the policy's action {row:?}")));
                    }
                    w.step(row);
                }
                past[i].push(px);
                episodes[i] = o.episode;
            }
            k += 1;
        }
        for w in &worlds {
            out.episodes += 1;
            out.solved += usize::from(w.success());
            out.subtasks_done += w.done;
            out.subtasks += w.subtasks.len();
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use adawam_models::presets;

    fn data() -> DataConfig {
        crate::config::tiny().data
    }

    #[test]
    fn a_label_holds_the_policys_history_and_the_experts_continuation() {
        let cfg = presets::tiny();
        let d = data();
        let mut w = World::new(3, Split::Seen);
        let f0 = render_frame(&w.scene, &cfg);
        // Drift away from the expert's path: eight steps of "go +x".
        for _ in 0..d.stride {
            w.step(&[0.04, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
        }
        let f1 = render_frame(&w.scene, &cfg);
        let ep = label(
            &w,
            1,
            std::slice::from_ref(&f0),
            f1.clone(),
            Noise::default(),
            &d,
            &cfg,
        )
        .unwrap();
        let p = ep.positions.start;
        assert_eq!((p, ep.positions.len()), (d.stride, 1));
        assert_eq!(ep.frame(p), f1.as_slice());
        assert_eq!(ep.frame(0), f0.as_slice());
        assert_eq!(ep.states[p], w.scene.state());
        // The chunk and the continuation's frames at +stride and +2·stride
        // are the expert's own from this state, with this boundary's seed.
        let mut c = w.clone();
        let mut ex = Expert::new(expert_seed(w.seed, 1), Noise::default());
        let mut want = Vec::new();
        for h in 1..=cfg.action.chunk_len {
            let a = ex.act(&c);
            want.push(a);
            c.step(&a);
            if h % d.stride == 0 {
                assert_eq!(ep.frame(p + h), render_frame(&c.scene, &cfg).as_slice());
            }
        }
        assert_eq!(ep.actions[p..], want[..]);
        assert!(ep.labels.iter().enumerate().all(|(t, l)| l.t == t));
        assert_ne!(ep.frame(p + d.stride), f1.as_slice());
        assert_eq!(ep.labels[p].subtask_text, w.subtask_text(w.done));
        assert!(ep.labels.iter().all(|l| !l.text && !l.visual));
    }

    #[test]
    fn an_aggregate_samples_text_label_says_whether_the_subtask_in_force_is_the_worlds() {
        let cfg = presets::tiny();
        let d = data();
        // Past the first subtask, so the stale one is a subtask, not the task.
        let mut w = World::new(6, Split::Seen);
        let mut ex = Expert::new(1, Noise::default());
        let f0 = render_frame(&w.scene, &cfg);
        for _ in 0..400 {
            if w.done >= 1 {
                break;
            }
            let a = ex.act(&w);
            w.step(&a);
        }
        assert_eq!(w.done, 1, "the expert finishes the first subtask");
        let f1 = render_frame(&w.scene, &cfg);
        let ep = label(&w, 1, &[f0], f1, Noise::default(), &d, &cfg).unwrap();
        let p = ep.positions.start;
        let eps = [ep];
        let tok = crate::data::test_tokenizer(&cfg);
        let norm = crate::data::normalization(&eps);
        let mut s = crate::data::Sampler::new(&eps, &d, 8, &norm, &tok, &cfg, 3).unwrap();
        let b = s.stage1_of(&[(0, p); 64]).unwrap();
        let ids = |t: &str| tok.padded(&tok.encode("t", t).unwrap()).0;
        let (now, stale) = (ids(&w.subtask_text(1)), ids(&w.subtask_text(0)));
        let shown = Vec::<i64>::try_from(b.subtask_in_force.ids.reshape([-1])).unwrap();
        let tr = Vec::<f32>::try_from(b.text_label).unwrap();
        let vr = Vec::<f32>::try_from(b.visual_label).unwrap();
        let mut seen = [0usize; 2];
        for (i, row) in shown.chunks(now.len()).enumerate() {
            let want = if tr[i] > 0.5 { &stale } else { &now };
            assert_eq!(row, want.as_slice(), "row {i}: <TR> {}", tr[i]);
            seen[usize::from(tr[i] > 0.5)] += 1;
        }
        // Both cases occur (p_stale_subtask of 64 draws), and no <VR> label.
        assert!(seen[0] > 0 && seen[1] > 0, "{seen:?}");
        assert!(vr.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn the_first_boundary_has_no_history() {
        let cfg = presets::tiny();
        let d = data();
        let w = World::new(4, Split::Seen);
        let f0 = render_frame(&w.scene, &cfg);
        let ep = label(&w, 0, &[], f0.clone(), Noise::default(), &d, &cfg).unwrap();
        assert_eq!(ep.positions, 0..1);
        assert_eq!(ep.frame(0), f0.as_slice());
    }
}
