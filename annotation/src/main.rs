//! `adawam-annotate`: demonstrates episodes of the world with the scripted
//! expert, annotates them with the pipeline, writes the dataset
//! (`annotation/src/dataset.rs`) and prints the labels' agreement with the
//! world's ground truth.
//!
//! ```sh
//! cargo run --release -p adawam-annotation --bin adawam-annotate -- --out target/dataset --seen 400 --unseen 100
//! ```

use std::path::PathBuf;

use adawam_annotation::{dataset, score, RenderVerifier, Settings};
use adawam_world::expert::Noise;
use adawam_world::task::Split;
use anyhow::Context;
use clap::Parser;

/// Writes an annotated dataset of the benchmark world.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Output directory (added to if it holds a dataset).
    #[arg(long)]
    out: PathBuf,
    /// Episodes of the seen split.
    #[arg(long, default_value_t = 400)]
    seen: u64,
    /// Episodes of the unseen split (for evaluation; not for training).
    #[arg(long, default_value_t = 100)]
    unseen: u64,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let s = Settings::default();
    let v = RenderVerifier {
        size: s.render_size,
    };
    for (split, n) in [(Split::Seen, a.seen), (Split::Unseen, a.unseen)] {
        if n == 0 {
            continue;
        }
        let runs = dataset::write(
            &a.out,
            split,
            a.first_seed..a.first_seed + n,
            Noise::default(),
            &v,
            &s,
        )
        .with_context(|| format!("writing the {split:?} episodes to {}", a.out.display()))?;
        let sc = score(&runs, 2);
        println!(
            "{split:?}: {n} episodes; subtask accuracy {:.3}, <TR> P/R {:.3}/{:.3} (±2 frames; strict, frame 0 out and one-to-one: {:.3}/{:.3}), <VR> P/R {:.3}/{:.3}",
            sc.subtask_accuracy, sc.text_precision, sc.text_recall, sc.text_precision_strict, sc.text_recall_strict, sc.visual_precision, sc.visual_recall
        );
    }
    Ok(())
}
