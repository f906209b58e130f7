//! How many chunk boundaries the `<VR>` label marks, for several label
//! windows (`data.visual_window`): on seen demonstrations of the training
//! config, with a chunk boundary every `STRIDE` frames (default 4, the
//! served stride), the fraction of boundaries t whose frames t..t+window
//! hold an annotated fine-manipulation frame, and the fraction of frames
//! annotated fine.
//!
//!     cargo run --release -p adawam-training --example visual_label_rate -- [EPISODES]
//!
//! Default: 100 episodes (world seeds 0.., the first training demos).

use adawam_training::data::{episodes, visual_label};
use adawam_training::TrainConfig;
use adawam_world::task::Split;
use anyhow::Context as _;

fn main() -> anyhow::Result<()> {
    let n: u64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()
        .context("EPISODES must be a number")?
        .unwrap_or(100);
    let stride: usize = match std::env::var("STRIDE") {
        Ok(s) => s.parse().context("STRIDE must be a number")?,
        Err(_) => 4,
    };
    anyhow::ensure!(stride > 0, "STRIDE must be at least 1");
    let train = TrainConfig::from_toml(include_str!("../tiny.toml"))?;
    let eps = episodes(
        0..n,
        Split::Seen,
        &train.data,
        &adawam_models::presets::tiny(),
    );
    let frames: usize = eps.iter().map(|e| e.labels.len()).sum();
    let fine: usize = eps
        .iter()
        .map(|e| e.labels.iter().filter(|l| l.visual).count())
        .sum();
    println!(
        "{n} demonstrations, {frames} frames, {:.1}% annotated fine; a boundary every {stride} frames",
        100.0 * fine as f64 / frames.max(1) as f64
    );
    println!("| window (frames) | boundaries labelled <VR> |");
    println!("|---|---|");
    for window in [1usize, 2, 4, 8] {
        let (mut pos, mut total) = (0usize, 0usize);
        for e in &eps {
            for t in (0..e.labels.len()).step_by(stride) {
                pos += usize::from(visual_label(&e.labels, t, window));
                total += 1;
            }
        }
        println!(
            "| {window} | {:.1}% |",
            100.0 * pos as f64 / total.max(1) as f64
        );
    }
    Ok(())
}
