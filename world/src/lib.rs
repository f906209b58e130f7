//! # adawam-world: a small, deterministic manipulation world
//!
//! The benchmark world the project trains and evaluates AdaWAM in, since no
//! simulator assets or weights can be downloaded here (issue #5).
//!
//! | module | what |
//! |---|---|
//! | [`scene`] | the tabletop: gripper, objects (colours, shapes), receptacles, grasp and placement tolerances |
//! | [`task`] | language tasks of 2-4 ordered subtasks; the seen / unseen split of object pairs |
//! | [`render`] | RGB renders of the front and wrist cameras |
//! | [`expert`] | the scripted expert, with noise, for demonstrations |
//!
//! A [`World`] is one episode: drawn entirely from its seed (layout, task,
//! gripper start), stepped by 7-D actions, rendered at any resolution, and
//! scored by [`World::success`]. It also reports its ground-truth phase
//! ([`World::phase`]) — which subtask is in progress and whether the
//! gripper is in a fine-manipulation phase — against which the annotation
//! pipeline's labels are scored.

pub mod expert;
pub mod render;
pub mod scene;
pub mod task;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use scene::{Event, Gripper, Object, Receptacle, ReceptacleKind, Scene, Tolerances};
use task::{Family, Split, Subtask, DISTRACTOR, ITEMS};

/// Steps an episode may take before it counts as failed.
pub const MAX_STEPS: usize = 240;

/// The ground truth at one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Phase {
    /// Index of the subtask in progress (= the number completed).
    pub subtask: usize,
    /// Whether the gripper is aligning for a grasp or a placement: near its
    /// target and low, where the tolerances bite.
    pub fine: bool,
}

/// One observation: the two camera images and the proprio state.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// `front` camera, HWC RGB.
    pub front: Vec<u8>,
    /// `wrist` camera, HWC RGB.
    pub wrist: Vec<u8>,
    /// Image side.
    pub size: usize,
    /// Proprio state ([`Scene::state`]).
    pub state: Vec<f32>,
}

/// One episode of the world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    /// The seed everything was drawn from.
    pub seed: u64,
    /// The split the task came from.
    pub split: Split,
    /// The task's shape.
    pub family: Family,
    /// The scene now.
    pub scene: Scene,
    /// The subtasks, in order.
    pub subtasks: Vec<Subtask>,
    /// Subtasks completed.
    pub done: usize,
    /// Steps taken.
    pub steps: usize,
}

fn far_enough(p: [f32; 2], taken: &[([f32; 2], f32)], r: f32) -> bool {
    taken
        .iter()
        .all(|(q, rq)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() >= r + rq + 0.04)
}

impl World {
    /// The episode of `seed` in `split`, with the default tolerances.
    pub fn new(seed: u64, split: Split) -> World {
        Self::with_tolerances(seed, split, Tolerances::default())
    }

    /// The episode of `seed` in `split`, with `tol`.
    pub fn with_tolerances(seed: u64, split: Split, tol: Tolerances) -> World {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ada0_u64);
        let family = match (split, rng.random_range(0..3u32)) {
            // Single-object tasks exist only in the seen split.
            (Split::Seen, 0) => Family::Single,
            (_, 1) => Family::PlaceThenPick,
            _ => Family::Both,
        };
        let pairs = task::pairs(split);
        let (a, b) = pairs[rng.random_range(0..pairs.len())];
        let mut items = vec![ITEMS[a], ITEMS[b]];
        if family == Family::Single {
            items.truncate(1);
            // Its distractors: the other task items.
            items.extend(
                ITEMS
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != a)
                    .map(|(_, it)| *it),
            );
        } else {
            let third = (0..3).find(|i| *i != a && *i != b).unwrap_or(0);
            items.push(ITEMS[third]);
        }
        items.push(DISTRACTOR);
        let mut taken: Vec<([f32; 2], f32)> = Vec::new();
        let mut spot = |rng: &mut ChaCha8Rng, r: f32| -> [f32; 2] {
            for _ in 0..200 {
                let p = [
                    rng.random_range(0.12..0.88f32),
                    rng.random_range(0.12..0.88f32),
                ];
                if far_enough(p, &taken, r) {
                    taken.push((p, r));
                    return p;
                }
            }
            // Crowded: accept the last draw (the expert still copes).
            let p = [
                rng.random_range(0.12..0.88f32),
                rng.random_range(0.12..0.88f32),
            ];
            taken.push((p, r));
            p
        };
        let kind = if rng.random_bool(0.5) {
            ReceptacleKind::Basket
        } else {
            ReceptacleKind::Bowl
        };
        let other = match kind {
            ReceptacleKind::Basket => ReceptacleKind::Bowl,
            ReceptacleKind::Bowl => ReceptacleKind::Basket,
        };
        let radius = |k: ReceptacleKind| match k {
            ReceptacleKind::Basket => 0.1,
            ReceptacleKind::Bowl => 0.07,
        };
        let receptacles: Vec<Receptacle> = [kind, other]
            .into_iter()
            .map(|k| Receptacle {
                kind: k,
                pos: spot(&mut rng, radius(k)),
                radius: radius(k),
            })
            .collect();
        let objects: Vec<Object> = items
            .iter()
            .map(|&(color, shape)| {
                let half = 0.03;
                let p = spot(&mut rng, half);
                Object {
                    color,
                    shape,
                    pos: [p[0], p[1], half],
                    half,
                    inside: None,
                }
            })
            .collect();
        let subtasks = match family {
            Family::Single => vec![Subtask::Pick(0), Subtask::Place(0, 0)],
            Family::PlaceThenPick => {
                vec![Subtask::Pick(0), Subtask::Place(0, 0), Subtask::Pick(1)]
            }
            Family::Both => vec![
                Subtask::Pick(0),
                Subtask::Place(0, 0),
                Subtask::Pick(1),
                Subtask::Place(1, 0),
            ],
        };
        let gripper = Gripper {
            pos: [
                rng.random_range(0.3..0.7f32),
                rng.random_range(0.3..0.7f32),
                0.2,
            ],
            closed: false,
            holding: None,
        };
        World {
            seed,
            split,
            family,
            scene: Scene {
                gripper,
                objects,
                receptacles,
                tol,
            },
            subtasks,
            done: 0,
            steps: 0,
        }
    }

    /// The task instruction, e.g. "put both the red cube and the blue
    /// cylinder in the bowl".
    pub fn instruction(&self) -> String {
        let s = &self.scene;
        let (o, r) = (|i: usize| s.objects[i].name(), s.receptacles[0].name());
        match self.family {
            Family::Single => format!("put {} in {r}", o(0)),
            Family::PlaceThenPick => format!("put {} in {r}, then pick up {}", o(0), o(1)),
            Family::Both => format!("put both {} and {} in {r}", o(0), o(1)),
        }
    }

    /// The instruction of subtask `i`, e.g. "pick up the red cube".
    pub fn subtask_text(&self, i: usize) -> String {
        let s = &self.scene;
        match self.subtasks.get(i) {
            Some(Subtask::Pick(o)) => format!("pick up {}", s.objects[*o].name()),
            Some(Subtask::Place(o, r)) => format!(
                "put {} in {}",
                s.objects[*o].name(),
                s.receptacles[*r].name()
            ),
            None => "done".into(),
        }
    }

    /// Whether subtask `i` is achieved in the scene now.
    fn achieved(&self, i: usize) -> bool {
        let s = &self.scene;
        match self.subtasks[i] {
            Subtask::Pick(o) => s.gripper.holding == Some(o) && s.objects[o].pos[2] > 0.1,
            Subtask::Place(o, r) => s.objects[o].inside == Some(r) && s.gripper.holding != Some(o),
        }
    }

    /// Applies one action and advances the subtask count, in order.
    pub fn step(&mut self, action: &[f32]) -> Event {
        let ev = self.scene.apply(action);
        self.steps += 1;
        while self.done < self.subtasks.len() && self.achieved(self.done) {
            self.done += 1;
        }
        ev
    }

    /// Every subtask done, in order. (A placed object that is picked out
    /// again does not undo the count: progress is what was achieved.)
    pub fn success(&self) -> bool {
        self.done == self.subtasks.len()
    }

    /// Out of time or done.
    pub fn finished(&self) -> bool {
        self.success() || self.steps >= MAX_STEPS
    }

    /// The xy position the current subtask aims the gripper at: the object
    /// to pick, or the receptacle to place in. `None` once every subtask is done.
    pub fn target_xy(&self) -> Option<[f32; 2]> {
        let s = &self.scene;
        match self.subtasks.get(self.done)? {
            Subtask::Pick(o) => Some([s.objects[*o].pos[0], s.objects[*o].pos[1]]),
            Subtask::Place(_, r) => Some(s.receptacles[*r].pos),
        }
    }

    /// The gripper's horizontal distance to [`target_xy`](Self::target_xy).
    pub fn target_distance(&self) -> Option<f32> {
        let g = self.scene.gripper.pos;
        self.target_xy()
            .map(|p| ((g[0] - p[0]).powi(2) + (g[1] - p[1]).powi(2)).sqrt())
    }

    /// The ground truth now.
    pub fn phase(&self) -> Phase {
        let s = &self.scene;
        let g = s.gripper.pos;
        let d = self.target_distance().unwrap_or(f32::INFINITY);
        let fine = match self.subtasks.get(self.done) {
            Some(Subtask::Pick(_)) => d <= 2.0 * s.tol.grasp && g[2] < 0.12,
            Some(Subtask::Place(..)) => d <= 2.0 * s.tol.place && g[2] < 0.14,
            None => false,
        };
        Phase {
            subtask: self.done,
            fine,
        }
    }

    /// Renders both cameras at `size` x `size` and reads the state.
    pub fn observe(&self, size: usize) -> Observation {
        Observation {
            front: render::render(&self.scene, render::View::front(), size),
            wrist: render::render(&self.scene, render::View::wrist(&self.scene), size),
            size,
            state: self.scene.state(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn everything_follows_from_the_seed() {
        let a = World::new(7, Split::Seen);
        assert_eq!(a, World::new(7, Split::Seen));
        assert_ne!(a.scene, World::new(8, Split::Seen).scene);
        assert_eq!(a.observe(64), World::new(7, Split::Seen).observe(64));
        let o = a.observe(64);
        assert_eq!(
            (o.front.len(), o.wrist.len(), o.state.len()),
            (64 * 64 * 3, 64 * 64 * 3, 8)
        );
        assert_ne!(o.front, o.wrist);
    }

    #[test]
    fn tasks_have_two_to_four_subtasks_and_splits_hold_their_pairs() {
        let mut families = std::collections::HashSet::new();
        for seed in 0..200 {
            for split in [Split::Seen, Split::Unseen] {
                let w = World::new(seed, split);
                assert!((2..=4).contains(&w.subtasks.len()));
                families.insert(w.family);
                let text = w.instruction();
                if w.family != Family::Single {
                    let red_and_green = text.contains("red cube") && text.contains("green ball");
                    assert_eq!(red_and_green, split == Split::Unseen, "{split:?}: {text}");
                } else {
                    assert_eq!(split, Split::Seen);
                }
            }
        }
        assert_eq!(families.len(), 3);
    }

    #[test]
    fn the_subtask_count_advances_in_order() {
        let mut w = World::new(3, Split::Seen);
        assert_eq!(
            (w.phase().subtask, w.subtask_text(0).starts_with("pick up")),
            (0, true)
        );
        // Teleport the object into the receptacle: placing out of order
        // (before the pick) does not count.
        let r = w.scene.receptacles[0].pos;
        w.scene.objects[0].pos = [r[0], r[1], 0.03];
        w.scene.objects[0].inside = Some(0);
        w.step(&[0.0; 7]);
        assert_eq!(w.done, 0);
        assert!(!w.success());
        assert_eq!(w.subtask_text(9), "done");
    }
}
