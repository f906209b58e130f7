//! Criterion benchmark of one training step of `adawam-train` on the tiny
//! preset, batch 32, at `training/tiny.toml`'s weights: the stage-1 loss,
//! its backward pass, the clipped AdamW step. Where a step's time goes:
//!
//! * `stage1`: every term (what stage 1 and each DAgger round's
//!   fine-tuning run, nearly all of `scripts/train-default.sh`'s
//!   backbone steps);
//! * `stage1_one_draw`: the same with one ActionDiT flow-matching draw per
//!   sample instead of `stage1.action_draws`;
//! * `stage1_without_video`, `stage1_without_action`: the same without
//!   the VideoDiT's or the ActionDiT's flow matching;
//! * `action_prefix`: an `--action-prefix` step (only the ActionDiT
//!   trains; half the samples given a prefix of 1-8 actions), at the
//!   rounds' draws;
//! * `action_prefix_two_draws`: the same with two draws per sample
//!   (`action_prefix.action_draws = 2`).
//!
//! Run: `cargo bench -p adawam-training --bench training_step -- --noplot`
//! (thread count: `tiny.toml`'s `threads`). docs/benchmarks.md has a run.

#![allow(clippy::unwrap_used, clippy::expect_used)]
// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use adawam_models::presets;
use adawam_models::tokenizer::{word_level_json, DEFAULT_WORDS};
use adawam_models::training::Stage1Weights;
use adawam_models::AdaWam;
use adawam_training::config::Schedule;
use adawam_training::data::{self, Sampler};
use adawam_training::{adamw, descend, TrainConfig};
use adawam_world::task::Split;
use criterion::{criterion_group, criterion_main, Criterion};

/// Demonstrations the batches are drawn from (the step's cost does not
/// depend on how many).
const DEMOS: u64 = 16;

/// One timed step: a batch from `s`, the loss at `w`, the clipped AdamW
/// step at the schedule's batch size, learning rate and clip.
fn step(
    model: &AdaWam,
    s: &mut Sampler<'_>,
    opt: &mut tch::nn::Optimizer,
    w: &Stage1Weights,
    sch: &Schedule,
) {
    let batch = s.stage1_batch(sch.batch_size).unwrap();
    let l = model.stage1_loss(&batch, w);
    descend(opt, &l.total, sch.lr, sch.grad_clip);
}

fn bench(c: &mut Criterion) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tiny.toml");
    let cfg = TrainConfig::from_toml(&std::fs::read_to_string(path).expect("tiny.toml"))
        .expect("tiny.toml parses");
    if cfg.threads > 0 {
        tch::set_num_threads(cfg.threads as i32);
    }
    let prefix = cfg.action_prefix.as_ref().expect("[action_prefix]");
    let mut model_cfg = presets::tiny();
    model_cfg.action_dit.prefix_summary = prefix.prefix_summary;
    let tok = word_level_json(DEFAULT_WORDS);
    let mut model = AdaWam::seeded(model_cfg.clone(), tok.as_bytes(), cfg.seed as i64).unwrap();
    let eps: Vec<_> = (0..DEMOS)
        .map(|s| data::episode(s, Split::Seen, &cfg.data, &model_cfg))
        .collect();
    let norm = data::normalization(&eps);
    model.set_normalization(norm.clone());
    model.set_max_prefix_delay(prefix.max_delay);
    let window = cfg.stage2.transition_window;
    let sampler = |seed| {
        Sampler::new(
            &eps,
            &cfg.data,
            window,
            &norm,
            model.tokenizer(),
            &model_cfg,
            seed,
        )
        .unwrap()
    };
    let s1 = &cfg.stage1;
    let w = s1.weights();
    let cases: [(&str, Stage1Weights); 4] = [
        ("stage1", w),
        (
            "stage1_one_draw",
            Stage1Weights {
                action_draws: 1,
                ..w
            },
        ),
        ("stage1_without_video", Stage1Weights { video_fm: 0.0, ..w }),
        (
            "stage1_without_action",
            Stage1Weights {
                action_fm: 0.0,
                ..w
            },
        ),
    ];

    let mut group = c.benchmark_group("training_step");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_secs(2));
    group.measurement_time(std::time::Duration::from_secs(8));
    for (name, w) in cases {
        let mut s = sampler(cfg.seed);
        let mut opt = adamw(&model, &s1.schedule).unwrap();
        group.bench_function(name, |b| {
            b.iter(|| step(&model, &mut s, &mut opt, &w, &s1.schedule))
        });
    }
    model.freeze_all_but("action_dit.");
    let mut s = sampler(cfg.seed).with_action_prefix(prefix.max_delay, prefix.p_given);
    let mut opt = adamw(&model, &prefix.schedule).unwrap();
    // The rounds' draws, then two, a cheaper setting the config can choose.
    let draws = prefix.draws(s1.action_draws);
    for (name, d) in [("action_prefix", draws), ("action_prefix_two_draws", 2)] {
        let aw = Stage1Weights::action_only(d);
        group.bench_function(name, |b| {
            b.iter(|| step(&model, &mut s, &mut opt, &aw, &prefix.schedule))
        });
    }
    model.unfreeze();
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
