//! Object renaming for stage 2 (`stage2.rename_objects`): a sample's task
//! and target subtask get the same consistent substitution of object names,
//! drawn from colour and shape words of the vocabulary.
//!
//! Why: the seen pairs always name an object with the same colour and shape
//! (the red cube, the blue cylinder, the green ball), so a reasoner can
//! score well on them by recalling which shape goes with which colour. On
//! the unseen pair that recall writes "the red ball" (a colour copied from
//! one object and a shape from the other). Under renaming, the only way to
//! write the target is to copy the whole name from where it stands in the
//! instruction, which is what the copy head (and its copy-next bonus) is
//! for. The phase (pick or place, first or second object) still comes from
//! the frames: the renaming keeps the order in which the instruction names
//! the objects.
//!
//! Held out: a renamed instruction never names the unseen split's pair
//! (`task::pairs(Split::Unseen)` of [`ITEMS`]), so the held-out pair's
//! text stays out of training as its worlds do.

use adawam_world::task::{pairs, Split, ITEMS};
use rand::seq::IndexedRandom;
use rand::Rng;

/// Colour words a renamed object may get (all in the default vocabulary).
pub const COLOURS: &[&str] = &[
    "red", "green", "blue", "yellow", "purple", "orange", "white", "black",
];

/// Shape words a renamed object may get (all in the default vocabulary).
pub const SHAPES: &[&str] = &["cube", "block", "cylinder", "sphere", "ball", "peg"];

/// A task object's name, `(colour, shape)`.
type Name = (&'static str, &'static str);

/// The task objects' names, in [`ITEMS`] order.
fn item_names() -> Vec<Name> {
    ITEMS.iter().map(|(c, s)| (c.word(), s.word())).collect()
}

/// The names of the held-out pair(s): a renaming never produces them.
fn held_out() -> Vec<[Name; 2]> {
    let n = item_names();
    pairs(Split::Unseen)
        .iter()
        .map(|&(a, b)| [n[a], n[b]])
        .collect()
}

/// A word split into its stem and its trailing punctuation ("basket," →
/// "basket", ",").
fn stem_and_tail(word: &str) -> (&str, &str) {
    let stem = word.trim_end_matches(|c: char| c.is_ascii_punctuation());
    (stem, &word[stem.len()..])
}

/// Where the task objects stand in `text`: `(word index, item)` of each
/// colour word that is followed by its item's shape word (trailing
/// punctuation allowed).
fn occurrences(words: &[&str], items: &[Name]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for i in 0..words.len().saturating_sub(1) {
        let (shape, _) = stem_and_tail(words[i + 1]);
        if let Some(k) = items.iter().position(|&(c, s)| c == words[i] && s == shape) {
            out.push((i, k));
        }
    }
    out
}

/// Rewrites `text` with item `k`'s name replaced by `new[k]` wherever the
/// item is named.
fn apply(text: &str, items: &[Name], new: &[Option<Name>]) -> String {
    let view: Vec<&str> = text.split(' ').collect();
    let mut words: Vec<String> = view.iter().map(|w| w.to_string()).collect();
    for (i, k) in occurrences(&view, items) {
        if let Some((c, s)) = new[k] {
            let (_, tail) = stem_and_tail(view[i + 1]);
            words[i] = c.to_string();
            words[i + 1] = format!("{s}{tail}");
        }
    }
    words.join(" ")
}

/// `task` and `target` with every task object renamed, consistently: the
/// objects the task names get distinct colours and distinct shapes drawn
/// from [`COLOURS`] and [`SHAPES`], never the held-out pair's names. Text
/// that names no task object comes back unchanged.
pub fn rename_objects(task: &str, target: &str, rng: &mut impl Rng) -> (String, String) {
    let items = item_names();
    let words: Vec<&str> = task.split(' ').collect();
    let mut named: Vec<usize> = Vec::new();
    for (_, k) in occurrences(&words, &items) {
        if !named.contains(&k) {
            named.push(k);
        }
    }
    if named.is_empty() {
        return (task.to_string(), target.to_string());
    }
    let forbidden = held_out();
    let new = loop {
        let colours: Vec<&str> = COLOURS.choose_multiple(rng, named.len()).copied().collect();
        let shapes: Vec<&str> = SHAPES.choose_multiple(rng, named.len()).copied().collect();
        let drawn: Vec<Name> = colours.into_iter().zip(shapes).collect();
        let unseen = drawn.len() == 2
            && forbidden
                .iter()
                .any(|p| p.contains(&drawn[0]) && p.contains(&drawn[1]));
        if !unseen {
            let mut new = vec![None; items.len()];
            for (&k, n) in named.iter().zip(drawn) {
                new[k] = Some(n);
            }
            break new;
        }
    };
    (apply(task, &items, &new), apply(target, &items, &new))
}

#[cfg(test)]
mod tests {
    use super::*;
    use adawam_world::World;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Every task object named in `text`, as `(colour, shape)` words.
    fn names_in(text: &str) -> Vec<(String, String)> {
        let w: Vec<&str> = text.split(' ').collect();
        (0..w.len().saturating_sub(1))
            .filter(|&i| COLOURS.contains(&w[i]))
            .map(|i| (w[i].to_string(), stem_and_tail(w[i + 1]).0.to_string()))
            .collect()
    }

    #[test]
    fn renaming_is_one_consistent_substitution_that_never_names_the_held_out_pair() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut outside_the_world = 0;
        let mut draws = 0;
        for seed in 0..40 {
            let w = World::new(seed, Split::Seen);
            let task = w.instruction();
            let before = names_in(&task);
            for i in 0..=w.subtasks.len() {
                let target = w.subtask_text(i);
                let (t2, g2) = rename_objects(&task, &target, &mut rng);
                draws += 1;
                // Only the names change: same words elsewhere, same count.
                let (a, b): (Vec<&str>, Vec<&str>) =
                    (task.split(' ').collect(), t2.split(' ').collect());
                assert_eq!(a.len(), b.len(), "{task} -> {t2}");
                let after = names_in(&t2);
                assert_eq!(after.len(), before.len(), "{task} -> {t2}");
                for (x, y) in a.iter().zip(&b) {
                    if !COLOURS.contains(x) && !SHAPES.iter().any(|s| x.starts_with(s)) {
                        assert_eq!(x, y);
                    }
                }
                // A bijection between the old names and the new ones, and
                // distinct colours and shapes for distinct objects.
                for (p, q) in before.iter().zip(&after) {
                    for (r, s) in before.iter().zip(&after) {
                        assert_eq!(p == r, q == s, "{task} -> {t2}");
                        assert_eq!(p == r, q.0 == s.0 && q.1 == s.1);
                        if p != r {
                            assert!(q.0 != s.0 && q.1 != s.1, "{t2}");
                        }
                    }
                }
                // The target names, after renaming, exactly the objects the
                // renamed task names at the same places.
                for (o, n) in names_in(&target).iter().zip(names_in(&g2)) {
                    let k = before.iter().position(|b| b == o).unwrap();
                    assert_eq!(after[k], n, "{target} -> {g2} for {t2}");
                }
                // Never the unseen pair.
                let held = held_out();
                let has = |n: Name| after.iter().any(|(c, s)| c == n.0 && s == n.1);
                assert!(!held.iter().any(|p| has(p[0]) && has(p[1])), "{t2}");
                outside_the_world += after
                    .iter()
                    .filter(|(c, s)| !item_names().iter().any(|n| n.0 == c && n.1 == s))
                    .count()
                    .min(1);
            }
        }
        // It really renames: most draws use names no world object has.
        assert!(
            outside_the_world * 2 > draws,
            "{outside_the_world} of {draws}"
        );
    }

    #[test]
    fn the_rename_words_are_in_the_default_vocabulary() {
        let cfg = adawam_models::presets::tiny();
        let tok = crate::data::test_tokenizer(&cfg);
        for w in COLOURS.iter().chain(SHAPES) {
            let ids = tok.encode("word", w).unwrap();
            assert_eq!(ids.len(), 1, "{w}");
            // [UNK] is special and decodes to nothing.
            assert_eq!(tok.decode(&ids), *w);
        }
    }

    #[test]
    fn text_without_a_task_object_is_unchanged() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (t, g) = rename_objects("put it in the basket", "done", &mut rng);
        assert_eq!((t.as_str(), g.as_str()), ("put it in the basket", "done"));
    }
}
