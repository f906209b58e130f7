//! Language tasks made of ordered subtasks, and the seen / unseen split of
//! object combinations.
//!
//! The task objects come from three items, A = the red cube, B = the blue
//! cylinder and C = the green ball (the yellow cube is only ever a
//! distractor). Tasks with two objects are *seen* for the pairs A&B and B&C
//! and *unseen* for A&C, like the paper's soup & butter test: a policy that
//! learned the subtasks can compose them, one that memorised whole tasks
//! cannot.

use serde::{Deserialize, Serialize};

use crate::scene::{Color, Shape};

/// One step of a task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Subtask {
    /// Grasp object `i` and lift it.
    Pick(usize),
    /// Put object `i` (held) into receptacle `r`.
    Place(usize, usize),
}

/// Which combinations an episode may draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Single-object tasks and the pairs A&B, B&C.
    Seen,
    /// The pair A&C only.
    Unseen,
}

/// The three task items: `(colour, shape)` of A, B and C.
pub const ITEMS: [(Color, Shape); 3] = [
    (Color::Red, Shape::Cube),
    (Color::Blue, Shape::Cylinder),
    (Color::Green, Shape::Sphere),
];

/// The distractor item.
pub const DISTRACTOR: (Color, Shape) = (Color::Yellow, Shape::Cube);

/// The pairs of items (indices into [`ITEMS`]) in each split.
pub fn pairs(split: Split) -> &'static [(usize, usize)] {
    match split {
        Split::Seen => &[(0, 1), (1, 0), (1, 2), (2, 1)],
        Split::Unseen => &[(0, 2), (2, 0)],
    }
}

/// The shape of a task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// "put X in R": pick X, place X (2 subtasks).
    Single,
    /// "put X in R, then pick up Y": pick X, place X, pick Y (3).
    PlaceThenPick,
    /// "put both X and Y in R": pick X, place X, pick Y, place Y (4).
    Both,
}
