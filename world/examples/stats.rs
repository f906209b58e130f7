//! Prints the scripted expert's success rate and episode lengths per split
//! and task family: `cargo run -p adawam-world --example stats`.

use adawam_world::expert::{demonstrate, Noise};
use adawam_world::task::Split;
use adawam_world::World;

fn main() {
    for split in [Split::Seen, Split::Unseen] {
        let mut by_family = std::collections::BTreeMap::new();
        for seed in 0..500 {
            let d = demonstrate(World::new(seed, split), Noise::default());
            let e = by_family
                .entry(format!("{:?}", d.start.family))
                .or_insert((0usize, 0usize, 0usize, 0usize));
            e.0 += 1;
            e.1 += usize::from(d.success);
            e.2 += d.frames.len();
            e.3 += d.frames.iter().filter(|f| f.phase.fine).count();
        }
        for (family, (n, ok, steps, fine)) in by_family {
            println!(
                "{split:?} {family}: {ok}/{n} solved, {:.1} steps on average, {:.0}% of them fine",
                steps as f64 / n as f64,
                100.0 * fine as f64 / steps as f64
            );
        }
    }
}
