//! Open-loop check of the text reasoner on seen and unseen task
//! combinations: on every frame of a transition segment of expert
//! demonstrations (world seeds from 2 000 000, never trained on), does the
//! greedy decode equal the annotated subtask?
//!
//!     cargo run --release -p adawam-training --example reasoner_split -- [EPISODES] [MODEL_DIR]
//!
//! Defaults: 40 episodes per split, the embedded default model. The history
//! is the one a client builds that executes the model's
//! `action.execute_len` actions per chunk (4 for the default; without it
//! the config's `data.stride`); `STRIDE=8` in the environment overrides it
//! (sessions 14 to 18 measured at 8). The last column counts decodes that
//! name an object (a colour word, then a shape word) the task does not
//! name, a mixed name such as "the red ball" included (before session 19
//! it counted only the world's four object names). After the table, each
//! split's most frequent wrong decodes.

use adawam_models::{AdaWam, RuntimeOptions};
use adawam_training::data::{episodes, Sampler};
use adawam_training::rename::{COLOURS, SHAPES};
use adawam_training::TrainConfig;
use adawam_world::task::Split;
use anyhow::Context as _;

/// The object names in `text`: each colour word of the vocabulary followed
/// by a shape word ("red cube", and also a mixed "red ball").
fn names(text: &str) -> Vec<String> {
    let w: Vec<&str> = text.split(' ').collect();
    w.windows(2)
        .filter(|p| COLOURS.contains(&p[0]) && SHAPES.contains(&p[1]))
        .map(|p| p.join(" "))
        .collect()
}

fn main() -> anyhow::Result<()> {
    let n: u64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()
        .context("EPISODES must be a number")?
        .unwrap_or(40);
    let opts = RuntimeOptions::default();
    let model = match std::env::args().nth(2) {
        Some(dir) => AdaWam::load_dir(&dir, &opts)?,
        None => AdaWam::load_embedded(&opts)?,
    };
    let mut train = TrainConfig::from_toml(include_str!("../tiny.toml"))?;
    let cfg = model.config().clone();
    train.data.stride = match std::env::var("STRIDE") {
        Ok(s) => s.parse().context("STRIDE must be a number")?,
        Err(_) => cfg.action.execute_len.unwrap_or(train.data.stride),
    };
    println!("history stride {}", train.data.stride);
    println!("| split | transition frames | exact match | naming an object not in the task |");
    println!("|---|---|---|---|");
    let mut confusions = Vec::new();
    for split in [Split::Seen, Split::Unseen] {
        let eps = episodes(2_000_000..2_000_000 + n, split, &train.data, &cfg);
        let mut s = Sampler::new(
            &eps,
            &train.data,
            train.stage2.transition_window,
            &cfg.normalization,
            model.tokenizer(),
            &cfg,
            1,
        )?;
        let picks = s.fixed_stage2(usize::MAX);
        let (mut right, mut foreign) = (0usize, 0usize);
        let mut wrong: std::collections::BTreeMap<(String, String), usize> = Default::default();
        for chunk in picks.chunks(64) {
            let b = s.stage2_of(chunk)?;
            let got = model.stage2_decode(&b)?;
            let want = s.subtask_texts(chunk);
            for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                right += usize::from(g == w);
                if g != w {
                    *wrong.entry((w.clone(), g.clone())).or_default() += 1;
                }
                let task = &eps[chunk[k].0].task;
                foreign += usize::from(names(g).iter().any(|o| !task.contains(o.as_str())));
            }
        }
        let t = picks.len().max(1) as f64;
        println!(
            "| {:?} | {} | {:.3} | {:.3} |",
            split,
            picks.len(),
            right as f64 / t,
            foreign as f64 / t
        );
        let mut wrong: Vec<_> = wrong.into_iter().collect();
        wrong.sort_by_key(|w| std::cmp::Reverse(w.1));
        confusions.push((split, wrong));
    }
    for (split, wrong) in confusions {
        println!("\n{split:?}: the most frequent wrong decodes (annotated → decoded: frames)");
        for ((w, g), n) in wrong.iter().take(6) {
            println!("- \"{w}\" → \"{g}\": {n}");
        }
    }
    Ok(())
}
