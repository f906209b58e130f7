//! Scores the annotation pipeline's labels against the world's ground
//! truth over 200 expert demonstrations per split:
//! `cargo run --release -p adawam-annotation --example score`.

use adawam_annotation::{annotate, score, Demonstration, RenderVerifier, Settings};
use adawam_world::expert::{demonstrate, Noise};
use adawam_world::task::Split;
use adawam_world::World;

fn main() {
    let s = Settings::default();
    let v = RenderVerifier {
        size: s.render_size,
    };
    for split in [Split::Seen, Split::Unseen] {
        let runs: Vec<_> = (0..200)
            .map(|seed| {
                let d = demonstrate(World::new(seed, split), Noise::default());
                (annotate(&Demonstration::from_demo(&d), &v, &s), d.phases())
            })
            .collect();
        let sc = score(&runs, 2);
        println!(
            "{split:?}: subtask accuracy {:.3}; <TR> precision {:.3} recall {:.3} (±2 frames), \
             strict (frame 0 out, one-to-one) {:.3} / {:.3}; \
             <VR> precision {:.3} recall {:.3}; boundary error {:.2} frames",
            sc.subtask_accuracy,
            sc.text_precision,
            sc.text_recall,
            sc.text_precision_strict,
            sc.text_recall_strict,
            sc.visual_precision,
            sc.visual_recall,
            sc.boundary_error
        );
    }
}
