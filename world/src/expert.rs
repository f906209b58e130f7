//! The scripted expert: a waypoint controller per subtask, with noise, for
//! demonstrations.
//!
//! Pick: rise to the travel height, fly over the object, descend to just
//! above its top, close, lift. Place: fly over the receptacle, descend until
//! the object nearly touches its floor, open, rise. The expert labels any
//! state, not only its own: after a missed grasp it opens and retries; when
//! the gripper holds the wrong object it lets it go; when a placement's
//! object is not in the gripper (dropped short of the receptacle) it picks
//! it up again and carries on placing. Each subtask aims at a
//! target offset by Gaussian noise (`aim`, well inside the tolerances) and
//! each action carries Gaussian noise (`jitter`), so demonstrations vary
//! while the expert stays closed-loop and succeeds.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::scene::{Event, MAX_STEP};
use crate::task::Subtask;
use crate::{Phase, World};

/// Height at which the expert travels.
pub const TRAVEL_Z: f32 = 0.16;

/// How noisy the expert is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Noise {
    /// Standard deviation of each subtask's target offset.
    pub aim: f32,
    /// Standard deviation added to each motion component of each action.
    pub jitter: f32,
}

impl Default for Noise {
    fn default() -> Self {
        Noise {
            aim: 0.006,
            jitter: 0.004,
        }
    }
}

/// The expert of one episode.
#[derive(Debug, Clone)]
pub struct Expert {
    rng: ChaCha8Rng,
    noise: Noise,
    aim_for: Option<(usize, [f32; 2])>,
}

impl Expert {
    /// An expert whose noise follows from `seed`.
    pub fn new(seed: u64, noise: Noise) -> Expert {
        Expert {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xe4_9e27),
            noise,
            aim_for: None,
        }
    }

    fn normal(&mut self, sd: f32) -> f32 {
        Normal::new(0.0, sd.max(1e-9))
            .map(|n| n.sample(&mut self.rng))
            .unwrap_or(0.0)
    }

    /// The next action for `world`: `[dx, dy, dz, 0, 0, 0, grip]`.
    pub fn act(&mut self, world: &World) -> [f32; 7] {
        let s = &world.scene;
        let g = s.gripper.pos;
        let Some(&sub) = world.subtasks.get(world.done) else {
            return [
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                if s.gripper.closed { 1.0 } else { -1.0 },
            ];
        };
        // The object the subtask is about, and whether the gripper must
        // (re)pick it: always for a pick, and for a placement whose object
        // is not in the gripper (it was dropped, or never held).
        let (obj, picking) = match sub {
            Subtask::Pick(o) => (o, true),
            Subtask::Place(o, _) => (o, s.gripper.holding != Some(o)),
        };
        let target = match sub {
            Subtask::Place(_, r) if !picking => s.receptacles[r].pos,
            _ => [s.objects[obj].pos[0], s.objects[obj].pos[1]],
        };
        // A fresh aim offset per subtask.
        if self.aim_for.map(|(i, _)| i) != Some(world.done) {
            let off = [self.normal(self.noise.aim), self.normal(self.noise.aim)];
            self.aim_for = Some((world.done, off));
        }
        let off = self.aim_for.map_or([0.0, 0.0], |(_, o)| o);
        let aim = [target[0] + off[0], target[1] + off[1]];
        let xy_err = ((aim[0] - g[0]).powi(2) + (aim[1] - g[1]).powi(2)).sqrt();
        let mut grip = if s.gripper.closed { 1.0 } else { -1.0 };
        let goal_z = if picking {
            let top = s.objects[obj].pos[2] + s.objects[obj].half;
            match s.gripper.holding {
                // Grasped: lift.
                Some(i) if i == obj => TRAVEL_Z,
                // Holding the wrong object: let it go, then pick.
                Some(_) => {
                    grip = -1.0;
                    TRAVEL_Z
                }
                // A missed grasp: open and retry from above.
                None if s.gripper.closed => {
                    grip = -1.0;
                    TRAVEL_Z
                }
                None if xy_err > 0.01 => {
                    if g[2] < TRAVEL_Z - 0.02 && xy_err > 0.05 {
                        g[2] + MAX_STEP // rise before travelling
                    } else {
                        TRAVEL_Z
                    }
                }
                None if g[2] > top + 0.012 => top + 0.008,
                None => {
                    grip = 1.0;
                    g[2]
                }
            }
        } else {
            // Placing the held object: fly over the receptacle, descend
            // until the object nearly touches its floor, open.
            let floor = 2.0 * s.objects[obj].half + 0.015;
            if xy_err > 0.01 {
                TRAVEL_Z
            } else if g[2] > floor + 0.005 {
                floor
            } else {
                grip = -1.0;
                g[2]
            }
        };
        let travel = |d: f32| d.clamp(-MAX_STEP, MAX_STEP);
        let (mut dx, mut dy) = (travel(aim[0] - g[0]), travel(aim[1] - g[1]));
        // Do not sweep low across the table: rise first.
        if g[2] < TRAVEL_Z - 0.03 && xy_err > 0.05 {
            dx = 0.0;
            dy = 0.0;
        }
        let dz = travel(goal_z - g[2]);
        let j = self.noise.jitter;
        [
            dx + self.normal(j),
            dy + self.normal(j),
            dz + self.normal(j),
            0.0,
            0.0,
            0.0,
            grip,
        ]
    }
}

/// One recorded step of a demonstration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// The scene before the action (renders on demand).
    pub scene: crate::scene::Scene,
    /// The action taken.
    pub action: [f32; 7],
    /// Ground truth before the action.
    pub phase: Phase,
    /// What the action did.
    pub event: Event,
}

/// A whole demonstration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Demo {
    /// The episode as it started.
    pub start: World,
    /// Every step.
    pub frames: Vec<Frame>,
    /// The episode after the last step.
    pub end: World,
    /// Whether the expert succeeded.
    pub success: bool,
}

impl Demo {
    /// Every scene: before each step, then the final one.
    pub fn scenes(&self) -> Vec<crate::scene::Scene> {
        let mut v: Vec<_> = self.frames.iter().map(|f| f.scene.clone()).collect();
        v.push(self.end.scene.clone());
        v
    }

    /// The ground truth of every scene of [`scenes`](Self::scenes).
    pub fn phases(&self) -> Vec<Phase> {
        let mut v: Vec<_> = self.frames.iter().map(|f| f.phase).collect();
        v.push(self.end.phase());
        v
    }
}

/// Runs the expert on the episode of `world` until success or time out.
pub fn demonstrate(mut world: World, noise: Noise) -> Demo {
    let start = world.clone();
    let mut expert = Expert::new(world.seed, noise);
    let mut frames = Vec::new();
    while !world.finished() {
        let scene = world.scene.clone();
        let phase = world.phase();
        let action = expert.act(&world);
        let event = world.step(&action);
        frames.push(Frame {
            scene,
            action,
            phase,
            event,
        });
    }
    Demo {
        success: world.success(),
        start,
        frames,
        end: world,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::Split;

    #[test]
    fn the_noisy_expert_solves_nearly_every_episode_in_time() {
        let mut ok = 0;
        let n = 120;
        for seed in 0..n {
            for split in [Split::Seen, Split::Unseen] {
                let d = demonstrate(World::new(seed, split), Noise::default());
                ok += usize::from(d.success);
                if d.success {
                    // Phases are monotonic, and every subtask had a fine part.
                    let subs: Vec<usize> = d.frames.iter().map(|f| f.phase.subtask).collect();
                    assert!(subs.windows(2).all(|w| w[0] <= w[1]));
                    for i in 0..d.start.subtasks.len() {
                        assert!(
                            d.frames
                                .iter()
                                .any(|f| f.phase.subtask == i && f.phase.fine),
                            "seed {seed}: subtask {i} without a fine phase"
                        );
                    }
                }
            }
        }
        assert!(
            ok >= 2 * n as usize * 95 / 100,
            "the expert solved {ok} of {}",
            2 * n
        );
    }

    /// Runs `expert` on `world` until it finishes; whether it succeeded.
    fn finish(world: &mut World, expert: &mut Expert) -> bool {
        while !world.finished() {
            let a = expert.act(world);
            world.step(&a);
        }
        world.success()
    }

    #[test]
    fn the_expert_picks_a_dropped_object_up_again_and_places_it() {
        let quiet = Noise {
            aim: 0.0,
            jitter: 0.0,
        };
        let mut recovered = 0;
        for seed in 0..10 {
            let mut w = World::new(seed, Split::Seen);
            let mut ex = Expert::new(seed, quiet);
            // The expert's pick, then a release far from any receptacle
            // (a policy opening early): the object drops on the table.
            while w.done == 0 && !w.finished() {
                let a = ex.act(&w);
                w.step(&a);
            }
            assert_eq!(w.subtasks[1], Subtask::Place(0, 0), "seed {seed}");
            let ev = w.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
            if ev != Event::Dropped(0) {
                // Released right over the receptacle: nothing to recover.
                continue;
            }
            assert_eq!(w.done, 1, "a drop completes nothing");
            assert!(finish(&mut w, &mut ex), "seed {seed}: no recovery");
            recovered += 1;
        }
        assert!(recovered >= 8, "only {recovered} of 10 drops were tried");
    }

    #[test]
    fn the_expert_lets_a_wrong_object_go_and_picks_the_right_one() {
        let quiet = Noise {
            aim: 0.0,
            jitter: 0.0,
        };
        let mut w = World::new(3, Split::Seen);
        // The gripper holds object 1 (not the one the first pick asks for).
        let wrong = w.scene.objects.len() - 1;
        assert_eq!(w.subtasks[0], Subtask::Pick(0));
        let o = w.scene.objects[wrong].pos;
        w.scene.gripper.pos = [o[0], o[1], o[2] + w.scene.objects[wrong].half];
        assert_eq!(
            w.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            Event::Grasped(wrong)
        );
        let mut ex = Expert::new(3, quiet);
        let a = ex.act(&w);
        assert!(a[6] < 0.0, "the expert keeps the wrong object: {a:?}");
        assert!(finish(&mut w, &mut ex));
    }

    #[test]
    fn demonstrations_are_deterministic_and_vary_by_seed() {
        let a = demonstrate(World::new(5, Split::Seen), Noise::default());
        assert_eq!(a, demonstrate(World::new(5, Split::Seen), Noise::default()));
        let quiet = Noise {
            aim: 0.0,
            jitter: 0.0,
        };
        assert_ne!(
            a.frames,
            demonstrate(World::new(5, Split::Seen), quiet).frames
        );
    }
}
