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
use adawam_models::realtime_chunking::ActionPrefix;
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

/// First world seed of the `--action-prefix` rollouts (seen split), past
/// every DAgger round's.
pub const ACTION_PREFIX_SEED: u64 = 3_500_000;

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
/// whose frame now is `now`: one sample (see the module docs). With a
/// `prefix` (real-time chunking: the actions the robot executes while the
/// next chunk is computed, [`rollout`]), the robot first executes those
/// actions and the expert continues from where they leave it; the sample's
/// chunk is the prefix, then the expert's actions, and its first
/// `prefix.len()` actions are given, not learned.
#[allow(clippy::too_many_arguments)]
fn label(
    world: &World,
    k: usize,
    past: &[Vec<u8>],
    now: Vec<u8>,
    noise: Noise,
    data: &DataConfig,
    model: &ModelConfig,
    prefix: &[[f32; 7]],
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
        let a = match prefix.get(h - 1) {
            Some(&a) => a,
            None => expert.act(&w),
        };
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
        given: prefix.len(),
    })
}

/// One world of a rollout group: its episode, what it executes and what
/// it has seen.
struct Robot {
    world: World,
    episode: adawam_models::EpisodeState,
    mode: ReasoningMode,
    /// The chunk it executes (row-major, robot units); empty before the first.
    chunk: Vec<f32>,
    /// The next action of `chunk` to execute.
    next: usize,
    /// The chunk being computed and the control ticks until it arrives.
    inflight: Option<(Vec<f32>, usize)>,
    /// The frames of its earlier chunk boundaries, oldest first.
    past: Vec<Vec<u8>>,
}

/// Rolls `model` out on the seen-split worlds `seeds`, `batch` at a time,
/// episode i in `modes[i % modes.len()]`, and labels every chunk boundary
/// with the expert (its noise from `data`). Group `g` of `batch` worlds
/// runs at the inference delay `delays[g % delays.len()]` (in control
/// ticks):
///
/// - `d = 0`: the robot waits for each chunk and executes its first
///   `data.stride` actions (synchronous, as a DAgger round runs);
/// - `d > 0`: asynchronous, as real-time chunking runs on a robot (the
///   SDK's `RealtimeChunker`): after the first chunk (waited for), the next
///   is asked for when `data.stride` actions of the current one are
///   executed, with the rest of it as the prefix and `d` as the delay; the
///   robot executes the next `d` of those while it is computed, then
///   switches to the new chunk at its action `d`. The boundary's label is
///   those `d` actions, then the expert's from where they leave the robot
///   (their first `d` actions given to the ActionDiT, [`label`]).
pub fn rollout(
    model: &AdaWam,
    seeds: std::ops::Range<u64>,
    modes: &[ReasoningMode],
    batch: usize,
    data: &DataConfig,
    delays: &[usize],
) -> Result<Rollouts, TrainError> {
    let cfg = model.config().clone();
    let noise = Noise {
        aim: data.noise_aim,
        jitter: data.noise_jitter,
    };
    let (horizon, a) = (cfg.action.chunk_len, cfg.action.action_dim);
    let mut out = Rollouts::default();
    let all: Vec<u64> = seeds.collect();
    for (g, group) in all.chunks(batch.max(1)).enumerate() {
        let delay = delays.get(g % delays.len().max(1)).copied().unwrap_or(0);
        let mut robots = Vec::with_capacity(group.len());
        for (i, &seed) in group.iter().enumerate() {
            let world = World::new(seed, Split::Seen);
            robots.push(Robot {
                episode: model
                    .new_episode(&world.instruction(), seed)
                    .map_err(|e| failed(seed, e))?,
                world,
                mode: modes[(g * batch + i) % modes.len()],
                chunk: Vec::new(),
                next: 0,
                inflight: None,
                past: Vec::new(),
            });
        }
        let mut k = 0usize;
        loop {
            // A chunk that arrives this tick replaces the one executing; its
            // first `delay` actions are in the past.
            if robots.iter().all(|r| r.world.finished()) {
                break;
            }
            for r in robots.iter_mut() {
                if matches!(r.inflight, Some((_, 0))) {
                    if let Some((chunk, _)) = r.inflight.take() {
                        r.chunk = chunk;
                        r.next = delay;
                    }
                }
            }
            let asking: Vec<usize> = (0..robots.len())
                .filter(|&i| {
                    let r = &robots[i];
                    !r.world.finished()
                        && r.inflight.is_none()
                        && (r.chunk.is_empty() || r.next >= data.stride)
                })
                .collect();
            if !asking.is_empty() {
                let mut frames = Vec::with_capacity(asking.len());
                let mut prepared = Vec::with_capacity(asking.len());
                let mut executed: Vec<Vec<[f32; 7]>> = Vec::with_capacity(asking.len());
                for &i in &asking {
                    let r = &robots[i];
                    let px = render_frame(&r.world.scene, &cfg);
                    let obs = observation(&px, r.world.scene.state(), &cfg);
                    let obs = model.prepare(&obs).map_err(|e| failed(r.world.seed, e))?;
                    // The actions the robot executes before the new chunk
                    // arrives (none for the first, which it waits for).
                    let rest = &r.chunk[(r.next * a).min(r.chunk.len())..];
                    let d = if r.chunk.is_empty() {
                        0
                    } else {
                        delay.min(rest.len() / a)
                    };
                    executed.push(
                        rest.chunks_exact(a)
                            .take(d)
                            .map(|row| std::array::from_fn(|j| row.get(j).copied().unwrap_or(0.0)))
                            .collect(),
                    );
                    let prefix = (d > 0).then(|| ActionPrefix {
                        actions: rest.to_vec(),
                        rows: rest.len() / a,
                        delay: d,
                    });
                    prepared.push(obs.with_prefix(prefix));
                    frames.push(px);
                }
                let requests: Vec<StepRequest<'_>> = asking
                    .iter()
                    .zip(&prepared)
                    .map(|(&i, o)| StepRequest {
                        episode: &robots[i].episode,
                        observation: o,
                        mode: robots[i].mode,
                        return_dreams: false,
                    })
                    .collect();
                let outs = model.step(&requests).map_err(|e| {
                    let seeds: Vec<u64> = asking.iter().map(|&i| robots[i].world.seed).collect();
                    TrainError::Data(format!(
                        "DAgger rollout step {k} of worlds {seeds:?} (seen split): {e}"
                    ))
                })?;
                drop(requests);
                for (((&i, px), o), executed) in asking.iter().zip(frames).zip(outs).zip(executed) {
                    let r = &mut robots[i];
                    let kb = r.past.len();
                    out.samples.push(label(
                        &r.world,
                        kb,
                        &r.past,
                        px.clone(),
                        noise,
                        data,
                        &cfg,
                        &executed,
                    )?);
                    out.chunks += 1;
                    out.text_fired += usize::from(o.chunk.router.text);
                    out.visual_fired += usize::from(o.chunk.router.visual);
                    if let Some(row) = o
                        .chunk
                        .actions
                        .chunks(a)
                        .find(|row| row.iter().any(|v| !v.is_finite()))
                    {
                        return Err(failed(r.world.seed, format!("the policy's action {row:?}")));
                    }
                    r.past.push(px);
                    r.episode = o.episode;
                    if r.chunk.is_empty() || delay == 0 {
                        r.chunk = o.chunk.actions;
                        r.next = 0;
                    } else {
                        r.inflight = Some((o.chunk.actions, delay));
                    }
                }
                k += 1;
            }
            // One control tick: every robot executes its next action (or
            // stalls when its chunk ran out before the next arrived).
            for r in robots.iter_mut() {
                if r.world.finished() {
                    continue;
                }
                if r.next < horizon {
                    let row = &r.chunk[r.next * a..(r.next + 1) * a];
                    r.world.step(row);
                    r.next += 1;
                }
                if let Some((_, n)) = &mut r.inflight {
                    *n = n.saturating_sub(1);
                }
            }
        }
        for r in &robots {
            out.episodes += 1;
            out.solved += usize::from(r.world.success());
            out.subtasks_done += r.world.done;
            out.subtasks += r.world.subtasks.len();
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
            &[],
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
        let ep = label(&w, 1, &[f0], f1, Noise::default(), &d, &cfg, &[]).unwrap();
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
    fn a_label_after_a_prefix_is_the_prefix_then_the_experts_continuation_from_there() {
        let cfg = presets::tiny();
        let d = data();
        let w = World::new(5, Split::Seen);
        let f0 = render_frame(&w.scene, &cfg);
        let prefix = [
            [0.03, -0.02, 0.0, 0.0, 0.0, 0.0, -1.0],
            [0.03, -0.02, 0.01, 0.0, 0.0, 0.0, -1.0],
        ];
        let ep = label(&w, 0, &[], f0, Noise::default(), &d, &cfg, &prefix).unwrap();
        assert_eq!(ep.given, 2);
        assert_eq!(ep.actions[..2], prefix[..]);
        // From where the prefix leaves the robot, the expert of this
        // boundary's seed writes the rest.
        let mut c = w.clone();
        for a in &prefix {
            c.step(a);
        }
        let mut ex = Expert::new(expert_seed(w.seed, 0), Noise::default());
        let want: Vec<[f32; 7]> = (2..cfg.action.chunk_len)
            .map(|_| {
                let a = ex.act(&c);
                c.step(&a);
                a
            })
            .collect();
        assert_eq!(ep.actions[2..], want[..]);
        // Without a prefix, nothing is given and the expert starts at once.
        let plain = label(
            &w,
            0,
            &[],
            ep.frame(0).to_vec(),
            Noise::default(),
            &d,
            &cfg,
            &[],
        )
        .unwrap();
        assert_eq!(plain.given, 0);
        assert_ne!(plain.actions[..2], prefix[..]);
    }

    #[test]
    fn an_asynchronous_rollout_gives_every_boundary_after_the_first_its_delay() {
        let mut cfg = presets::tiny();
        cfg.action_dit.max_prefix_delay = 3;
        let tok =
            adawam_models::tokenizer::word_level_json(adawam_models::tokenizer::DEFAULT_WORDS);
        let model = AdaWam::seeded(cfg, tok.as_bytes(), 3).unwrap();
        let d = data();
        let run = |delay: usize| {
            tch::no_grad(|| {
                rollout(
                    &model,
                    11..12,
                    &[ReasoningMode::ActionOnly],
                    1,
                    &d,
                    &[delay],
                )
                .unwrap()
            })
        };
        let r = run(3);
        assert_eq!(r.episodes, 1);
        assert_eq!(r.samples.len(), r.chunks);
        assert!(r.chunks > 2, "{} chunks", r.chunks);
        assert_eq!(r.samples[0].given, 0, "the first chunk is waited for");
        assert!(r.samples[1..].iter().all(|s| s.given == 3));
        // Synchronous: nothing given, and a request every `stride` actions
        // (the world runs to its step limit unsolved or stops when solved).
        let s = run(0);
        assert!(s.samples.iter().all(|s| s.given == 0));
        assert!(s.chunks > 2);
    }

    #[test]
    fn the_first_boundary_has_no_history() {
        let cfg = presets::tiny();
        let d = data();
        let w = World::new(4, Split::Seen);
        let f0 = render_frame(&w.scene, &cfg);
        let ep = label(&w, 0, &[], f0.clone(), Noise::default(), &d, &cfg, &[]).unwrap();
        assert_eq!(ep.positions, 0..1);
        assert_eq!(ep.frame(0), f0.as_slice());
    }
}
