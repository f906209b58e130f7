//! The tabletop: a gripper, objects of distinct colours and shapes, and
//! receptacles, with the few physics rules manipulation needs.
//!
//! Coordinates: the table is the unit square in `x` (left to right) and `y`
//! (far to near); `z` is height above the table, in the same unit. An
//! action moves the gripper by at most [`MAX_STEP`] per axis and opens or
//! closes it. Closing grasps the object under the gripper only within
//! [`Tolerances::grasp`] of its centre and near its top; opening over a
//! receptacle places the held object in it only within
//! [`Tolerances::place`] of the receptacle's centre and low enough;
//! anywhere else the object drops onto the table. These two tolerances are
//! the world's fine-manipulation phases.

use serde::{Deserialize, Serialize};

/// Largest gripper move per step and axis.
pub const MAX_STEP: f32 = 0.04;
/// Highest the gripper can go.
pub const MAX_Z: f32 = 0.3;

/// An object's colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Color {
    /// Red.
    Red,
    /// Blue.
    Blue,
    /// Green.
    Green,
    /// Yellow.
    Yellow,
}

impl Color {
    /// The word used in instructions.
    pub fn word(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Blue => "blue",
            Color::Green => "green",
            Color::Yellow => "yellow",
        }
    }

    /// Its RGB.
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Color::Red => [220, 40, 40],
            Color::Blue => [40, 70, 220],
            Color::Green => [40, 180, 60],
            Color::Yellow => [230, 200, 40],
        }
    }
}

/// An object's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// Drawn as a square.
    Cube,
    /// Drawn as a disc.
    Cylinder,
    /// Drawn as a disc with a highlight.
    Sphere,
}

impl Shape {
    /// The word used in instructions.
    pub fn word(self) -> &'static str {
        match self {
            Shape::Cube => "cube",
            Shape::Cylinder => "cylinder",
            Shape::Sphere => "ball",
        }
    }
}

/// A kind of receptacle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReceptacleKind {
    /// A wide basket.
    Basket,
    /// A small bowl: a tighter placement.
    Bowl,
}

impl ReceptacleKind {
    /// The word used in instructions.
    pub fn word(self) -> &'static str {
        match self {
            ReceptacleKind::Basket => "basket",
            ReceptacleKind::Bowl => "bowl",
        }
    }
}

/// One graspable object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Object {
    /// Colour.
    pub color: Color,
    /// Shape.
    pub shape: Shape,
    /// Centre `[x, y, z]`.
    pub pos: [f32; 3],
    /// Half its side (or radius).
    pub half: f32,
    /// The receptacle it rests in, if any.
    pub inside: Option<usize>,
}

impl Object {
    /// "the red cube".
    pub fn name(&self) -> String {
        format!("the {} {}", self.color.word(), self.shape.word())
    }
}

/// A receptacle on the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Receptacle {
    /// Kind.
    pub kind: ReceptacleKind,
    /// Centre `[x, y]`.
    pub pos: [f32; 2],
    /// Radius as drawn.
    pub radius: f32,
}

impl Receptacle {
    /// "the basket".
    pub fn name(&self) -> String {
        format!("the {}", self.kind.word())
    }
}

/// How precise grasps and placements must be.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Tolerances {
    /// Largest horizontal distance from an object's centre for a grasp.
    pub grasp: f32,
    /// Largest horizontal distance from a receptacle's centre for a placement.
    pub place: f32,
    /// Largest gripper height above an object's top for a grasp, and above
    /// a receptacle's floor for a placement.
    pub height: f32,
}

impl Default for Tolerances {
    fn default() -> Self {
        Tolerances {
            grasp: 0.03,
            place: 0.05,
            height: 0.04,
        }
    }
}

/// The gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gripper {
    /// Position `[x, y, z]` of its fingertips.
    pub pos: [f32; 3],
    /// Closed or open.
    pub closed: bool,
    /// The object it holds, if any.
    pub holding: Option<usize>,
}

/// The whole scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// The gripper.
    pub gripper: Gripper,
    /// Objects.
    pub objects: Vec<Object>,
    /// Receptacles.
    pub receptacles: Vec<Receptacle>,
    /// Precision required.
    pub tol: Tolerances,
}

/// What an action did, beyond moving.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Event {
    /// Nothing but motion.
    None,
    /// The gripper closed on object `i`.
    Grasped(usize),
    /// The gripper closed on nothing (outside the tolerance).
    MissedGrasp,
    /// Object `i` was placed in receptacle `r`.
    Placed(usize, usize),
    /// Object `i` was released outside any receptacle.
    Dropped(usize),
}

fn dist2(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl Scene {
    /// The proprio state: gripper `x, y, z`, closed (0/1), holding (0/1),
    /// and the gripper's offset to the table centre `x, y`, and its height
    /// fraction. Eight values, the tiny model's `state_dim`.
    pub fn state(&self) -> Vec<f32> {
        let g = &self.gripper;
        vec![
            g.pos[0],
            g.pos[1],
            g.pos[2],
            f32::from(u8::from(g.closed)),
            f32::from(u8::from(g.holding.is_some())),
            g.pos[0] - 0.5,
            g.pos[1] - 0.5,
            g.pos[2] / MAX_Z,
        ]
    }

    /// Applies one action `[dx, dy, dz, _, _, _, grip]` (the model's 7
    /// action dimensions; the three rotations are unused by this world):
    /// moves by the first three (clipped to [`MAX_STEP`]), then closes the
    /// gripper if `grip > 0` and opens it otherwise.
    pub fn apply(&mut self, action: &[f32]) -> Event {
        let get = |i: usize| {
            action
                .get(i)
                .copied()
                .filter(|v| v.is_finite())
                .unwrap_or(0.0)
        };
        let g = &mut self.gripper;
        for (axis, d) in [(0, get(0)), (1, get(1)), (2, get(2))] {
            let hi = if axis == 2 { MAX_Z } else { 1.0 };
            g.pos[axis] = (g.pos[axis] + d.clamp(-MAX_STEP, MAX_STEP)).clamp(0.0, hi);
        }
        if let Some(i) = g.holding {
            let o = &mut self.objects[i];
            o.pos = [g.pos[0], g.pos[1], (g.pos[2] - o.half).max(o.half)];
        }
        let close = get(6) > 0.0;
        let g = &mut self.gripper;
        match (g.closed, close) {
            (false, true) => {
                g.closed = true;
                let tip = g.pos;
                let tol = self.tol;
                let hit = self.objects.iter().enumerate().find(|(_, o)| {
                    let top = o.pos[2] + o.half;
                    dist2([tip[0], tip[1]], [o.pos[0], o.pos[1]]) <= tol.grasp
                        && tip[2] >= top - o.half
                        && tip[2] <= top + tol.height
                });
                match hit {
                    Some((i, _)) => {
                        self.gripper.holding = Some(i);
                        self.objects[i].inside = None;
                        Event::Grasped(i)
                    }
                    None => Event::MissedGrasp,
                }
            }
            (true, false) => {
                g.closed = false;
                let Some(i) = g.holding.take() else {
                    return Event::None;
                };
                let tip = g.pos;
                let tol = self.tol;
                let o = &mut self.objects[i];
                let into = self.receptacles.iter().position(|r| {
                    dist2([tip[0], tip[1]], r.pos) <= tol.place && o.pos[2] - o.half <= tol.height
                });
                o.pos[2] = o.half;
                o.inside = into;
                match into {
                    Some(r) => Event::Placed(i, r),
                    None => Event::Dropped(i),
                }
            }
            _ => Event::None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        Scene {
            gripper: Gripper {
                pos: [0.5, 0.5, 0.2],
                closed: false,
                holding: None,
            },
            objects: vec![Object {
                color: Color::Red,
                shape: Shape::Cube,
                pos: [0.3, 0.3, 0.03],
                half: 0.03,
                inside: None,
            }],
            receptacles: vec![Receptacle {
                kind: ReceptacleKind::Basket,
                pos: [0.7, 0.7],
                radius: 0.09,
            }],
            tol: Tolerances::default(),
        }
    }

    fn go(s: &mut Scene, to: [f32; 3], grip: f32) {
        for _ in 0..100 {
            let p = s.gripper.pos;
            let d = [to[0] - p[0], to[1] - p[1], to[2] - p[2]];
            if d.iter().all(|v| v.abs() < 1e-4) {
                break;
            }
            s.apply(&[d[0], d[1], d[2], 0.0, 0.0, 0.0, grip]);
        }
    }

    #[test]
    fn grasps_and_placements_succeed_only_within_tolerance() {
        let mut s = scene();
        // Off by 0.04 > grasp tolerance 0.03: the grasp misses.
        go(&mut s, [0.34, 0.3, 0.07], -1.0);
        assert_eq!(
            s.apply(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            Event::MissedGrasp
        );
        s.apply(&[0.0; 7]);
        go(&mut s, [0.3, 0.3, 0.07], -1.0);
        assert_eq!(
            s.apply(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            Event::Grasped(0)
        );
        go(&mut s, [0.7, 0.7, 0.2], 1.0);
        assert!(
            (s.objects[0].pos[0] - 0.7).abs() < 1e-4,
            "the object moves with the gripper"
        );
        // Released high above the basket: it drops, not placed.
        assert_eq!(s.apply(&[0.0; 7]), Event::Dropped(0));
        assert_eq!(s.objects[0].inside, None);
        go(&mut s, [0.7, 0.7, 0.07], -1.0);
        assert_eq!(
            s.apply(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            Event::Grasped(0)
        );
        go(&mut s, [0.72, 0.69, 0.08], 1.0);
        assert_eq!(s.apply(&[0.0; 7]), Event::Placed(0, 0));
        assert_eq!(s.objects[0].inside, Some(0));
    }

    #[test]
    fn actions_are_clipped_and_bad_values_ignored() {
        let mut s = scene();
        s.apply(&[9.0, f32::NAN, -9.0, 0.0, 0.0, 0.0, f32::INFINITY]);
        assert_eq!(s.gripper.pos, [0.5 + MAX_STEP, 0.5, 0.2 - MAX_STEP]);
        assert!(!s.gripper.closed, "a non-finite grip is treated as 0: open");
        assert_eq!(s.state().len(), 8);
    }
}
