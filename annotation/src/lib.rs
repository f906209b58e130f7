//! # adawam-annotation: the paper's annotation pipeline (section 3.1)
//!
//! Turns a demonstration (states, rendered frames, the task's predefined
//! subtasks) into per-frame labels: the subtask text in force, `<TR>` where
//! a new subtask begins, `<VR>` in fine-manipulation phases.
//!
//! **Subtask boundaries** ([`boundaries`]):
//! 1. *Trajectory cues* ([`cues`]): gripper transitions and end-effector
//!    motion give a candidate window per subtask — a pick completes after a
//!    close and the lift that follows it, a placement after an open.
//! 2. *Verification* ([`Verifier`]): within each window a verifier names the
//!    earliest frame where the subtask is visibly and stably complete. It is
//!    an interface, so a VLM-backed verifier can replace
//!    [`RenderVerifier`], which checks the rendered front frame and the
//!    state.
//! 3. *Fusion*: the verified boundaries are made strictly increasing with a
//!    minimum segment length; a window the verifier rejects falls back to
//!    its cue.
//!
//! **Fine-manipulation labels** ([`fine_phases`]): end-effector
//! displacement, vertical motion, local motion variation and gripper
//! activity mark candidate frames; temporal refinement drops isolated
//! frames and fills short gaps, keeping continuous segments.
//!
//! [`score`] compares the labels with the world's ground-truth phases.

pub mod dataset;

use std::ops::Range;

use adawam_world::render::{receptacle_colors, render, View};
use adawam_world::scene::{Color, Scene};
use adawam_world::task::Subtask;
use adawam_world::World;
use serde::{Deserialize, Serialize};

/// The pipeline's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    /// Frames a candidate window extends past its cue.
    pub window: usize,
    /// Consecutive frames a completion must hold to count as stable.
    pub stable: usize,
    /// Shortest segment fusion allows.
    pub min_segment: usize,
    /// Frames around a gripper transition that count as gripper activity.
    pub gripper_radius: usize,
    /// Largest per-frame displacement of a fine phase, in table units.
    pub fine_speed: f32,
    /// Highest end-effector z of a fine phase.
    pub fine_height: f32,
    /// Runs of candidate fine frames shorter than this are dropped; gaps
    /// shorter than this inside a fine run are filled.
    pub min_run: usize,
    /// Resolution the verifier renders at.
    pub render_size: usize,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            window: 12,
            stable: 2,
            min_segment: 3,
            gripper_radius: 2,
            fine_speed: 0.03,
            fine_height: 0.12,
            min_run: 3,
            render_size: 64,
        }
    }
}

/// What the pipeline reads of one demonstration.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstration {
    /// The episode as it started (task, subtasks).
    pub world: World,
    /// The scene at every frame (for rendering), the final one included.
    pub scenes: Vec<Scene>,
    /// The proprio state at every frame ([`Scene::state`]).
    pub states: Vec<Vec<f32>>,
}

impl Demonstration {
    /// From an expert demonstration of the world.
    pub fn from_demo(d: &adawam_world::expert::Demo) -> Demonstration {
        let scenes = d.scenes();
        Demonstration {
            world: d.start.clone(),
            states: scenes.iter().map(Scene::state).collect(),
            scenes,
        }
    }

    fn len(&self) -> usize {
        self.states.len()
    }
}

/// A gripper transition found in the states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Cue {
    /// Closed at this frame, and lifted afterwards.
    CloseThenLift(usize),
    /// Opened at this frame.
    Open(usize),
}

const CLOSED: usize = 3;

/// The trajectory cues: each close that is followed by a lift, and each open.
pub fn cues(demo: &Demonstration) -> Vec<Cue> {
    let s = &demo.states;
    let mut out = Vec::new();
    for t in 1..s.len() {
        let (was, is) = (s[t - 1][CLOSED] > 0.5, s[t][CLOSED] > 0.5);
        if !was && is {
            // A real grasp lifts the end effector while staying closed.
            let lifted = (t..s.len())
                .take_while(|&u| s[u][CLOSED] > 0.5)
                .any(|u| s[u][2] > s[t][2] + 0.04);
            if lifted {
                out.push(Cue::CloseThenLift(t));
            }
        } else if was && !is {
            out.push(Cue::Open(t));
        }
    }
    out
}

/// What a verifier is told about one subtask.
#[derive(Debug, Clone, PartialEq)]
pub struct SubtaskQuery<'a> {
    /// Its instruction, e.g. "pick up the red cube".
    pub text: String,
    /// The subtask.
    pub subtask: Subtask,
    /// The demonstration.
    pub demo: &'a Demonstration,
    /// Frames to look in.
    pub window: Range<usize>,
    /// Frames it must stay complete.
    pub stable: usize,
}

/// Names the earliest frame of a window where a subtask is complete and
/// stays so. [`RenderVerifier`] checks renders and states; a VLM-backed
/// verifier would send sampled frames, the description and the completion
/// criterion to the model.
pub trait Verifier {
    /// The completion frame, or `None` if the subtask does not complete in
    /// the window.
    fn completion(&self, q: &SubtaskQuery<'_>) -> Option<usize>;
}

/// Checks the rendered front frame and the state: a pick is complete when
/// the state says the gripper holds something above the table and the
/// object's colour is drawn at the gripper; a placement when the gripper
/// holds nothing and the object's colour is drawn inside the receptacle's
/// floor, as found in the image by its colour.
#[derive(Debug, Clone, Copy)]
pub struct RenderVerifier {
    /// Render resolution.
    pub size: usize,
}

/// Pixels of `rgb` in an HWC image, as `(row, col)`.
fn pixels_of(img: &[u8], size: usize, rgb: [u8; 3]) -> Vec<(usize, usize)> {
    (0..size * size)
        .filter(|i| img[i * 3..i * 3 + 3] == rgb)
        .map(|i| (i / size, i % size))
        .collect()
}

impl RenderVerifier {
    fn complete_at(&self, q: &SubtaskQuery<'_>, t: usize) -> bool {
        let state = &q.demo.states[t];
        let color = |o: usize| -> [u8; 3] { Color::rgb(q.demo.world.scene.objects[o].color) };
        let holding = state[4] > 0.5;
        // The state rules a frame out first; only then is it rendered.
        let img = || render(&q.demo.scenes[t], View::front(), self.size);
        match q.subtask {
            Subtask::Pick(o) => {
                if !holding || state[2] < 0.12 {
                    return false;
                }
                let img = img();
                let g = (
                    (state[1] * self.size as f32) as isize,
                    (state[0] * self.size as f32) as isize,
                );
                let reach = (self.size / 16).max(2) as isize;
                pixels_of(&img, self.size, color(o)).iter().any(|&(r, c)| {
                    (r as isize - g.0).abs() <= reach && (c as isize - g.1).abs() <= reach
                })
            }
            Subtask::Place(o, r) => {
                if holding {
                    return false;
                }
                let img = img();
                let kind = q.demo.world.scene.receptacles[r].kind;
                let floor = pixels_of(&img, self.size, receptacle_colors(kind).1);
                if floor.is_empty() {
                    return false;
                }
                let (r0, r1) = (
                    floor.iter().map(|p| p.0).min(),
                    floor.iter().map(|p| p.0).max(),
                );
                let (c0, c1) = (
                    floor.iter().map(|p| p.1).min(),
                    floor.iter().map(|p| p.1).max(),
                );
                let (Some(r0), Some(r1), Some(c0), Some(c1)) = (r0, r1, c0, c1) else {
                    return false;
                };
                pixels_of(&img, self.size, color(o))
                    .iter()
                    .any(|&(r, c)| (r0..=r1).contains(&r) && (c0..=c1).contains(&c))
            }
        }
    }
}

impl Verifier for RenderVerifier {
    fn completion(&self, q: &SubtaskQuery<'_>) -> Option<usize> {
        let n = q.demo.len();
        let end = q.window.end.min(n);
        // Each frame is checked once; a completion at t needs the frames
        // t..t+stable (cut at the demonstration's end) complete.
        let last = (end + q.stable.saturating_sub(1))
            .min(n)
            .max(q.window.start);
        let done: Vec<bool> = (q.window.start..last)
            .map(|t| self.complete_at(q, t))
            .collect();
        (q.window.start..end).find(|&t| {
            let i = t - q.window.start;
            done[i..(i + q.stable).min(done.len())].iter().all(|&d| d)
        })
    }
}

/// Subtask boundaries: frame `b[i]` is the first frame at which subtask
/// `i` is complete; strictly increasing.
pub fn boundaries(demo: &Demonstration, verifier: &dyn Verifier, s: &Settings) -> Vec<usize> {
    let n = demo.len();
    let cues = cues(demo);
    let mut out: Vec<usize> = Vec::new();
    for (i, &sub) in demo.world.subtasks.iter().enumerate() {
        // Cues after the previous boundary; a boundary min_segment past it.
        let from = out.last().map_or(0, |b| b + 1);
        let after = out.last().map_or(0, |b| b + s.min_segment);
        // The first matching cue at or after the previous boundary.
        let cue = cues.iter().copied().find_map(|c| match (sub, c) {
            (Subtask::Pick(_), Cue::CloseThenLift(t)) if t >= from => Some(t),
            (Subtask::Place(..), Cue::Open(t)) if t >= from => Some(t),
            _ => None,
        });
        let start = cue.unwrap_or(from).max(after).min(n.saturating_sub(1));
        let window = start..(start + s.window).min(n);
        let q = SubtaskQuery {
            text: demo.world.subtask_text(i),
            subtask: sub,
            demo,
            window: window.clone(),
            stable: s.stable,
        };
        let b = verifier
            .completion(&q)
            .unwrap_or(window.end.saturating_sub(1))
            .max(after)
            .min(n.saturating_sub(1));
        out.push(b);
    }
    out
}

/// Per-frame fine-manipulation labels from motion patterns, refined.
pub fn fine_phases(demo: &Demonstration, s: &Settings) -> Vec<bool> {
    let st = &demo.states;
    let n = st.len();
    let speed: Vec<f32> = (0..n)
        .map(|t| match t {
            0 => 0.0,
            _ => (0..3)
                .map(|k| (st[t][k] - st[t - 1][k]).powi(2))
                .sum::<f32>()
                .sqrt(),
        })
        .collect();
    let transitions: Vec<usize> = (1..n)
        .filter(|&t| (st[t][CLOSED] > 0.5) != (st[t - 1][CLOSED] > 0.5))
        .collect();
    let mut cand: Vec<bool> = (0..n)
        .map(|t| {
            let gripper_active = transitions
                .iter()
                .any(|&u| u.abs_diff(t) <= s.gripper_radius);
            // Local motion variation: the spread of speeds around t.
            let lo = t.saturating_sub(2);
            let hi = (t + 3).min(n);
            let mean = speed[lo..hi].iter().sum::<f32>() / (hi - lo) as f32;
            let slow = mean <= s.fine_speed;
            let low = st[t][2] <= s.fine_height;
            gripper_active || (slow && low)
        })
        .collect();
    // Temporal refinement: fill short gaps, then drop short runs.
    let runs = |v: &[bool], value: bool| -> Vec<Range<usize>> {
        let mut out = Vec::new();
        let mut t = 0;
        while t < v.len() {
            if v[t] == value {
                let s0 = t;
                while t < v.len() && v[t] == value {
                    t += 1;
                }
                out.push(s0..t);
            } else {
                t += 1;
            }
        }
        out
    };
    for gap in runs(&cand, false) {
        if gap.start > 0 && gap.end < n && gap.len() < s.min_run {
            cand[gap].iter_mut().for_each(|v| *v = true);
        }
    }
    for run in runs(&cand, true) {
        if run.len() < s.min_run {
            cand[run].iter_mut().for_each(|v| *v = false);
        }
    }
    cand
}

/// One frame's labels, as the dataset stores them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameLabel {
    /// Frame index.
    pub t: usize,
    /// Subtask index in force.
    pub subtask: usize,
    /// Its instruction.
    pub subtask_text: String,
    /// `<TR>`: a new subtask begins here (and at frame 0): the previous
    /// one is complete, and the text reasoner writes the next.
    pub text: bool,
    /// `<VR>`: a fine-manipulation phase.
    pub visual: bool,
}

/// Runs the whole pipeline.
pub fn annotate(demo: &Demonstration, verifier: &dyn Verifier, s: &Settings) -> Vec<FrameLabel> {
    let b = boundaries(demo, verifier, s);
    let fine = fine_phases(demo, s);
    (0..demo.len())
        .map(|t| {
            // Subtask i is in progress until b[i], its first complete frame.
            let subtask = b.iter().filter(|&&bi| bi <= t).count();
            FrameLabel {
                t,
                subtask,
                subtask_text: demo.world.subtask_text(subtask),
                text: t == 0 || b.contains(&t),
                visual: fine[t],
            }
        })
        .collect()
}

/// Agreement with the ground truth, over many demonstrations.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Score {
    /// Frames whose subtask index matches.
    pub subtask_accuracy: f64,
    /// `<TR>` precision and recall, a label within `tolerance` frames of a
    /// true transition counting as a hit. Lenient: frame 0 (always a label
    /// and always a true transition) counts, and several labels may hit
    /// one transition.
    pub text_precision: f64,
    /// See `text_precision`.
    pub text_recall: f64,
    /// `<TR>` precision with frame 0 left out and each true transition
    /// matched to at most one label (within `tolerance` frames).
    #[serde(default)]
    pub text_precision_strict: f64,
    /// `<TR>` recall, as `text_precision_strict`.
    #[serde(default)]
    pub text_recall_strict: f64,
    /// `<VR>` per-frame precision.
    pub visual_precision: f64,
    /// `<VR>` per-frame recall.
    pub visual_recall: f64,
    /// Mean absolute boundary error, frames.
    pub boundary_error: f64,
}

/// One episode's labels beside its per-frame ground truth.
pub type Labelled = (Vec<FrameLabel>, Vec<adawam_world::Phase>);

/// Scores labels against the ground truth (per frame: the world's phase)
/// with a `<TR>` tolerance of `tolerance` frames.
pub fn score(runs: &[Labelled], tolerance: usize) -> Score {
    let (mut frames, mut same) = (0usize, 0usize);
    let (mut tp_t, mut fp_t, mut fn_t) = (0usize, 0usize, 0usize);
    let (mut tp_v, mut fp_v, mut fn_v) = (0usize, 0usize, 0usize);
    let (mut berr, mut bn) = (0usize, 0usize);
    let (mut matched, mut labelled, mut transitions) = (0usize, 0usize, 0usize);
    for (labels, truth) in runs {
        let true_tr: Vec<usize> = (0..truth.len())
            .filter(|&t| t == 0 || truth[t].subtask != truth[t - 1].subtask)
            .collect();
        let got_tr: Vec<usize> = labels.iter().filter(|l| l.text).map(|l| l.t).collect();
        for &g in &got_tr {
            if true_tr.iter().any(|&u| u.abs_diff(g) <= tolerance) {
                tp_t += 1;
            } else {
                fp_t += 1;
            }
        }
        fn_t += true_tr
            .iter()
            .filter(|&&u| !got_tr.iter().any(|&g| g.abs_diff(u) <= tolerance))
            .count();
        let (true_inner, got_inner): (Vec<usize>, Vec<usize>) = (
            true_tr.iter().copied().filter(|&t| t > 0).collect(),
            got_tr.iter().copied().filter(|&t| t > 0).collect(),
        );
        matched += one_to_one(&true_inner, &got_inner, tolerance);
        labelled += got_inner.len();
        transitions += true_inner.len();
        for (&u, &g) in true_tr.iter().skip(1).zip(got_tr.iter().skip(1)) {
            berr += u.abs_diff(g);
            bn += 1;
        }
        for (l, p) in labels.iter().zip(truth) {
            frames += 1;
            same += usize::from(l.subtask == p.subtask);
            match (l.visual, p.fine) {
                (true, true) => tp_v += 1,
                (true, false) => fp_v += 1,
                (false, true) => fn_v += 1,
                _ => {}
            }
        }
    }
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    Score {
        subtask_accuracy: ratio(same, frames),
        text_precision: ratio(tp_t, tp_t + fp_t),
        text_recall: ratio(tp_t, tp_t + fn_t),
        text_precision_strict: ratio(matched, labelled),
        text_recall_strict: ratio(matched, transitions),
        visual_precision: ratio(tp_v, tp_v + fp_v),
        visual_recall: ratio(tp_v, tp_v + fn_v),
        boundary_error: ratio(berr, bn),
    }
}

/// The most pairs of a true transition and a label at most `tolerance`
/// frames apart, each used once: both sorted, two pointers (optimal for
/// windows of one width on a line).
fn one_to_one(truth: &[usize], labels: &[usize], tolerance: usize) -> usize {
    let (mut i, mut j, mut n) = (0, 0, 0);
    while i < truth.len() && j < labels.len() {
        let (u, g) = (truth[i], labels[j]);
        if g + tolerance < u {
            j += 1;
        } else if u + tolerance < g {
            i += 1;
        } else {
            n += 1;
            i += 1;
            j += 1;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use adawam_world::expert::{demonstrate, Noise};
    use adawam_world::task::Split;

    fn run(seeds: std::ops::Range<u64>) -> Score {
        let s = Settings::default();
        let v = RenderVerifier {
            size: s.render_size,
        };
        let runs: Vec<_> = seeds
            .map(|seed| {
                let d = demonstrate(World::new(seed, Split::Seen), Noise::default());
                let demo = Demonstration::from_demo(&d);
                let truth = d.phases();
                (annotate(&demo, &v, &s), truth)
            })
            .collect();
        score(&runs, 2)
    }

    #[test]
    fn strict_matching_uses_each_transition_once_and_skips_frame_zero() {
        assert_eq!(one_to_one(&[10, 20], &[9, 11, 21], 2), 2);
        assert_eq!(one_to_one(&[10], &[9, 10, 11], 2), 1);
        assert_eq!(one_to_one(&[10, 14], &[12], 2), 1);
        assert_eq!(one_to_one(&[10], &[13], 2), 0);
        // Frame 0 and a doubled label: lenient counts 3 hits of 3 labels,
        // strict 1 of 2 labels and 1 of 1 transition.
        let truth: Vec<adawam_world::Phase> = (0..20)
            .map(|t| adawam_world::Phase {
                subtask: usize::from(t >= 10),
                fine: false,
            })
            .collect();
        let labels: Vec<FrameLabel> = (0..20)
            .map(|t| FrameLabel {
                t,
                subtask: usize::from(t >= 10),
                subtask_text: String::new(),
                text: t == 0 || t == 9 || t == 11,
                visual: false,
            })
            .collect();
        let sc = score(&[(labels, truth)], 2);
        assert_eq!((sc.text_precision, sc.text_recall), (1.0, 1.0));
        assert_eq!(
            (sc.text_precision_strict, sc.text_recall_strict),
            (0.5, 1.0)
        );
    }

    #[test]
    fn labels_agree_with_the_worlds_ground_truth() {
        let sc = run(0..40);
        assert!(sc.subtask_accuracy > 0.9, "{sc:?}");
        // On the strict scores: frame 0 out, each transition matched once
        // (the lenient ones are higher by construction).
        assert!(
            sc.text_precision_strict > 0.85 && sc.text_recall_strict > 0.85,
            "{sc:?}"
        );
        assert!(sc.text_precision >= sc.text_precision_strict, "{sc:?}");
        assert!(
            sc.visual_precision > 0.6 && sc.visual_recall > 0.6,
            "{sc:?}"
        );
    }

    #[test]
    fn boundaries_are_monotonic_and_labels_cover_every_frame() {
        let s = Settings::default();
        let v = RenderVerifier { size: 64 };
        for seed in 0..20 {
            let d = demonstrate(World::new(seed, Split::Unseen), Noise::default());
            let demo = Demonstration::from_demo(&d);
            let b = boundaries(&demo, &v, &s);
            assert_eq!(b.len(), demo.world.subtasks.len());
            assert!(b.windows(2).all(|w| w[0] + s.min_segment <= w[1]), "{b:?}");
            let labels = annotate(&demo, &v, &s);
            assert_eq!(labels.len(), demo.len());
            assert!(labels[0].text);
            assert!(labels.windows(2).all(|w| w[0].subtask <= w[1].subtask));
        }
    }

    /// A verifier that never confirms: fusion falls back to the cues.
    struct Never;
    impl Verifier for Never {
        fn completion(&self, _q: &SubtaskQuery<'_>) -> Option<usize> {
            None
        }
    }

    #[test]
    fn a_verifier_that_rejects_everything_leaves_cue_based_monotonic_boundaries() {
        let s = Settings::default();
        let d = demonstrate(World::new(2, Split::Seen), Noise::default());
        let demo = Demonstration::from_demo(&d);
        let b = boundaries(&demo, &Never, &s);
        assert!(b.windows(2).all(|w| w[0] < w[1]), "{b:?}");
        assert!(b.iter().all(|&t| t < demo.len()));
    }
}
