//! # adawam-training: AdaWAM's two-stage training, in Rust with tch
//!
//! The project cannot download AdaWAM weights, so it makes its own: the
//! embedded default model (`models/default/`) is the output of
//! `bash scripts/train-default.sh`, which runs this crate's `adawam-train`
//! on [`tiny.toml`](../tiny.toml).
//!
//! | step | where |
//! |---|---|
//! | expert demonstrations of the world, rendered | `adawam-world`, [`data::episode`] |
//! | subtask boundaries, `<TR>` / `<VR>` labels (§3.1) | `adawam-annotation`, [`data::episode`] |
//! | samples at chunk boundaries, batches | [`data::Sampler`] |
//! | stage 2's object renaming (`stage2.rename_objects`) | [`rename`] |
//! | the losses (§3.3) | `adawam_models::training` |
//! | stage 1 then stage 2, AdamW, schedules | [`train`], [`config`] |
//! | loss curves (CSV, PNG), the log, checkpoints | [`curves`], [`train`] |
//!
//! The output directory is a model directory (`config.json`,
//! `model.safetensors`, `tokenizer.json`) that also holds the run's
//! `training.toml`, `training-log.txt`, `loss.csv`, `loss.png` and
//! `training.json`, and the stage-1 checkpoint under `checkpoints/stage1/`.

pub mod config;
pub mod curves;
pub mod dagger;
pub mod data;
pub mod rename;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use adawam_models::action_dit::PREFIX_SUMMARY_WEIGHT;
use adawam_models::presets;
use adawam_models::tokenizer::{word_level_json, DEFAULT_WORDS};
use adawam_models::training::Stage1Weights;
use adawam_models::AdaWam;
use adawam_world::task::Split;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::{Rng as _, SeedableRng as _};
use serde::{Deserialize, Serialize};
use tch::nn::OptimizerConfig as _;

pub use config::TrainConfig;
use curves::{LossLog, Row};
use data::Sampler;

/// Why training stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The configuration is invalid (names the field).
    #[error("training config: {0}")]
    Config(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The demonstrations could not be turned into batches.
    #[error("training data: {0}")]
    Data(String),
    /// The model refused something.
    #[error(transparent)]
    Model(#[from] adawam_models::ModelError),
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] adawam_plot::PlotError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// How a run reports progress.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Draw progress bars on stderr (only where stderr is a terminal).
    pub progress: bool,
    /// Skip stage 1: load its weights from this model directory (a run's
    /// `checkpoints/stage1/`, or any model of the same backbone: every
    /// tensor but the text reasoner's, which keeps its initialization, as
    /// after stage 1), then run stage 2 and the DAgger rounds.
    pub resume_stage1: Option<PathBuf>,
    /// Run only these DAgger rounds of the config's (1-based, inclusive:
    /// `7..=10`); `None` runs all of them. A round's rollout worlds depend
    /// on its number alone, so a run resumed (`resume_stage1`) from one
    /// that ran rounds 1 to 6, told to run 7 to 10, rolls out on the worlds
    /// of those rounds; its aggregate starts empty.
    pub dagger_rounds: Option<std::ops::RangeInclusive<usize>>,
    /// A partial run on the finished model of `resume_stage1`: which part
    /// alone trains (`None`: a full run).
    pub pass: Option<Pass>,
}

impl TrainOptions {
    fn reasoner_only(&self) -> bool {
        self.pass == Some(Pass::ReasonerOnly)
    }

    fn refit_visual(&self) -> bool {
        self.pass == Some(Pass::RefitVisual)
    }

    /// The `[action_prefix]` pass of an action-prefix run.
    fn prefix_pass(&self) -> Option<PrefixPass> {
        match self.pass {
            Some(Pass::ActionPrefix(p)) => Some(p),
            _ => None,
        }
    }
}

/// What a partial run ([`TrainOptions::pass`]) trains, on the model of
/// `resume_stage1`; one at most, so no two can be asked for together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    /// Train the text reasoner alone on the backbone of `resume_stage1`:
    /// no DAgger round and, with a `[dagger]` section, only the stage 2
    /// that follows the rounds (at `dagger.stride`), with the reasoner
    /// from its seed (in a full run that stage 2 continues the reasoner of
    /// the stage 2 before the rounds, trained on the backbone the rounds
    /// then changed). For a reasoner change on a finished model without
    /// rerunning its rounds (`--reasoner-only`).
    ReasonerOnly,
    /// Refit the router's `<VR>` logit alone: only the `<VR>` row of the
    /// router's output layer (`router.out`) trains, on the `<VR>` BCE of
    /// demonstration batches at `dagger.stride` with the labels of
    /// `refit_visual.visual_window`, for its schedule (no weight decay),
    /// so every other tensor (the text reasoner's included: all are loaded
    /// from the directory) and the `<TR>` logit stay bit for bit. No stage
    /// 2, no round (`--refit-visual`).
    RefitVisual,
    /// Train the ActionDiT alone for real-time chunking (training-time
    /// action conditioning, the config's `[action_prefix]` rounds, or its
    /// polish pass's): every other tensor is loaded from the directory and
    /// stays bit for bit. No stage 2, no DAgger round.
    ActionPrefix(PrefixPass),
}

impl Pass {
    /// The command-line flag that asks for this run.
    pub fn flag(self) -> &'static str {
        match self {
            Pass::ReasonerOnly => "--reasoner-only",
            Pass::RefitVisual => "--refit-visual",
            Pass::ActionPrefix(p) => p.flag(),
        }
    }
}

/// Which rounds an action-prefix run ([`Pass::ActionPrefix`]) trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrefixPass {
    /// The config's `[action_prefix]` rounds (`--action-prefix`).
    Section,
    /// The rounds of its `[action_prefix.polish]` pass (see
    /// [`config::ActionPrefixConfig::polished`]), on a model the section's
    /// pass made (`--action-prefix-polish`).
    Polish,
}

impl PrefixPass {
    /// The command-line flag that asks for this pass.
    pub fn flag(self) -> &'static str {
        match self {
            PrefixPass::Section => "--action-prefix",
            PrefixPass::Polish => "--action-prefix-polish",
        }
    }
}

/// Validation results of stage 1.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stage1Validation {
    /// VideoDiT flow-matching loss.
    pub video_fm: f64,
    /// ActionDiT flow-matching loss.
    pub action_fm: f64,
    /// Router BCE, `<TR>`.
    pub router_text: f64,
    /// Router BCE, `<VR>`.
    pub router_visual: f64,
    /// Reconstruction MSE.
    pub reconstruction: f64,
    /// Fraction of samples whose `<TR>` bit matches the label.
    pub text_accuracy: f64,
    /// Fraction of samples whose `<VR>` bit matches the label.
    pub visual_accuracy: f64,
}

impl Stage1Validation {
    /// The sum of the terms at their weights in `w`; a term at weight 0 is
    /// left out, as it was not computed (NaN).
    fn weighted_total(&self, w: &Stage1Weights) -> f64 {
        [
            (w.video_fm, self.video_fm),
            (w.action_fm, self.action_fm),
            (w.bce_text, self.router_text),
            (w.bce_visual, self.router_visual),
            (w.reconstruction, self.reconstruction),
        ]
        .iter()
        .filter(|(weight, _)| *weight != 0.0)
        .map(|(weight, value)| weight * value)
        .sum()
    }

    /// These values with each term `newer` computed (finite) taken from it:
    /// a partial run computes only the terms of what it trains, and the
    /// others, of frozen modules, keep their value from before it.
    fn updated_by(&self, newer: &Stage1Validation) -> Stage1Validation {
        let pick = |old: f64, new: f64| if new.is_finite() { new } else { old };
        Stage1Validation {
            video_fm: pick(self.video_fm, newer.video_fm),
            action_fm: pick(self.action_fm, newer.action_fm),
            router_text: pick(self.router_text, newer.router_text),
            router_visual: pick(self.router_visual, newer.router_visual),
            reconstruction: pick(self.reconstruction, newer.reconstruction),
            text_accuracy: newer.text_accuracy,
            visual_accuracy: newer.visual_accuracy,
        }
    }

    /// The computed terms for the log, e.g. `action_fm 0.2410 bce tr 0.190
    /// vr 0.467` (a term that was not computed, NaN, is left out).
    fn terms(&self) -> String {
        [
            ("video_fm", self.video_fm, 4),
            ("action_fm", self.action_fm, 4),
            ("bce tr", self.router_text, 3),
            ("vr", self.router_visual, 3),
            ("recon", self.reconstruction, 4),
        ]
        .iter()
        .filter(|(_, v, _)| v.is_finite())
        .map(|(name, v, digits)| format!("{name} {v:.digits$}"))
        .collect::<Vec<_>>()
        .join(" ")
    }
}

/// Validation results of stage 2.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stage2Validation {
    /// Token NLL.
    pub nll: f64,
    /// Fraction of greedy decodes equal to the annotated subtask.
    pub subtask_accuracy: f64,
}

/// What a run did (written as `training.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Parameters of the model.
    pub parameters: usize,
    /// Training demonstrations, and the samples drawn from them.
    pub demos: usize,
    /// Stage-1 sample positions.
    pub stage1_samples: usize,
    /// Stage-2 sample positions (transition segments).
    pub stage2_samples: usize,
    /// Seconds spent making the data.
    pub data_seconds: f64,
    /// Seconds of stage 1.
    pub stage1_seconds: f64,
    /// Seconds of stage 2.
    pub stage2_seconds: f64,
    /// Seconds of the DAgger rounds (rollouts and fine-tuning; 0 without).
    #[serde(default)]
    pub dagger_seconds: f64,
    /// Seconds of the `--refit-visual` steps (0 without).
    #[serde(default)]
    pub refit_seconds: f64,
    /// Seconds of the `--action-prefix` rounds (0 without).
    #[serde(default)]
    pub action_prefix_seconds: f64,
    /// Validation at the end of stage 1 (after DAgger's fine-tuning, when it ran).
    pub stage1: Stage1Validation,
    /// Validation at the end of stage 2.
    pub stage2: Stage2Validation,
    /// Each DAgger round's rollouts.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dagger: Vec<DaggerRound>,
    /// Each `--action-prefix` round's rollouts.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_prefix: Vec<DaggerRound>,
}

/// One DAgger round's rollouts, as `training.json` records them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DaggerRound {
    /// 1-based.
    pub round: usize,
    /// Episodes rolled out.
    pub episodes: usize,
    /// Episodes the policy completed before this round's fine-tuning.
    pub solved: usize,
    /// Subtasks completed, summed.
    pub subtasks_done: usize,
    /// Subtasks of the episodes, summed.
    pub subtasks: usize,
    /// Chunks (one labelled sample each).
    pub chunks: usize,
    /// Fraction of chunks whose `<TR>` fired.
    pub text_rate: f64,
    /// Fraction of chunks whose `<VR>` fired.
    pub visual_rate: f64,
    /// Samples added to the aggregate.
    pub samples: usize,
    /// Seconds the rollouts and labelling took.
    pub rollout_seconds: f64,
}

impl DaggerRound {
    /// The summary of 0-based round `round`'s rollouts `r`, which took
    /// `rollout_seconds`.
    fn of(round: usize, r: &dagger::Rollouts, rollout_seconds: f64) -> DaggerRound {
        DaggerRound {
            round: round + 1,
            episodes: r.episodes,
            solved: r.solved,
            subtasks_done: r.subtasks_done,
            subtasks: r.subtasks,
            chunks: r.chunks,
            text_rate: r.text_fired as f64 / r.chunks.max(1) as f64,
            visual_rate: r.visual_fired as f64 / r.chunks.max(1) as f64,
            samples: r.samples.len(),
            rollout_seconds,
        }
    }
}

/// Batches for a fine-tuning step: with probability `demo_fraction` from
/// `demos` (weights `w_demo`), else from `aggregate` (`w_agg`), `bs` each,
/// the choice drawn from `seed`.
fn mixed_batches<'s, 'd: 's, 'g: 's>(
    demos: &'s mut Sampler<'d>,
    aggregate: &'s mut Sampler<'g>,
    demo_fraction: f64,
    bs: usize,
    (w_demo, w_agg): (Stage1Weights, Stage1Weights),
    seed: u64,
) -> Box<dyn FnMut(usize) -> Result<WeightedBatch, TrainError> + 's> {
    let mut pick = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    Box::new(move |_| {
        if pick.random_bool(demo_fraction) {
            Ok((demos.stage1_batch(bs)?, w_demo))
        } else {
            Ok((aggregate.stage1_batch(bs)?, w_agg))
        }
    })
}

/// The run's text log, written as it goes.
struct Log {
    file: std::fs::File,
    path: PathBuf,
    start: Instant,
}

impl Log {
    fn line(&mut self, bar: &ProgressBar, msg: &str) -> Result<(), TrainError> {
        let line = format!("[{:>7.1}s] {msg}", self.start.elapsed().as_secs_f64());
        bar.suspend(|| eprintln!("{line}"));
        writeln!(self.file, "{line}").map_err(io(&self.path))
    }
}

fn bar(steps: usize, prefix: &str, opts: &TrainOptions) -> ProgressBar {
    let target = if opts.progress {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let pb = ProgressBar::with_draw_target(Some(steps as u64), target);
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed} < {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_prefix(prefix.to_string());
    pb
}

/// A fresh AdamW over the model's parameters (those without gradient are skipped).
pub fn adamw(model: &AdaWam, sch: &config::Schedule) -> Result<tch::nn::Optimizer, TrainError> {
    Ok(tch::nn::AdamW {
        wd: sch.weight_decay,
        ..Default::default()
    }
    .build(model.var_store(), sch.lr)?)
}

/// One optimizer step on `loss` at learning rate `lr`, with the gradient norm clipped.
pub fn descend(opt: &mut tch::nn::Optimizer, loss: &tch::Tensor, lr: f64, clip: f64) {
    opt.set_lr(lr);
    opt.zero_grad();
    loss.backward();
    opt.clip_grad_norm(clip);
    opt.step();
}

/// What the training phases share: the log, the curves, the output directory.
struct Ctx<'a> {
    log: &'a mut Log,
    curves: &'a mut LossLog,
    out: &'a Path,
    opts: &'a TrainOptions,
}

/// A phase that trains the backbone on the stage-1 loss.
#[derive(Debug, Clone, Copy)]
enum Phase {
    /// Stage 1 (curve rows of stage 1).
    Stage1,
    /// A DAgger round's fine-tuning (curve rows of stage 3, steps counted
    /// on from `step0`, the steps of the earlier rounds).
    Dagger { step0: usize },
    /// `--refit-visual` (curve rows of stage 4).
    RefitVisual,
    /// An `--action-prefix` round's fine-tuning (curve rows of stage 5,
    /// steps counted on from `step0`).
    ActionPrefix { step0: usize },
}

/// A stage-1 batch and the loss weights to train it with.
type WeightedBatch = (adawam_models::training::Stage1Batch, Stage1Weights);

/// The validation a backbone phase runs: sampler, positions, weights, seed.
type Validation<'v, 's> = (
    &'v mut Sampler<'s>,
    &'v [(usize, usize)],
    &'v Stage1Weights,
    u64,
);

/// `sch.steps` optimizer steps of the stage-1 loss on the batches `next`
/// draws, with the schedule's validation; returns the last validation.
fn backbone_steps(
    ctx: &mut Ctx<'_>,
    model: &AdaWam,
    sch: &config::Schedule,
    phase: Phase,
    next: &mut dyn FnMut(usize) -> Result<WeightedBatch, TrainError>,
    val: Validation<'_, '_>,
) -> Result<Stage1Validation, TrainError> {
    let (val_s, picks, vw, seed) = val;
    let (stage, step0, name) = match phase {
        Phase::Stage1 => (1u8, 0, "stage 1"),
        Phase::Dagger { step0 } => (3u8, step0, "DAgger"),
        Phase::RefitVisual => (4u8, 0, "<VR> refit"),
        Phase::ActionPrefix { step0 } => (5u8, step0, "action prefix"),
    };
    let mut last = Stage1Validation::default();
    let mut opt = adamw(model, sch)?;
    let pb = bar(sch.steps, name, ctx.opts);
    let every = (sch.eval_every / 10).max(1);
    let mut acc = Row::default();
    let mut n = 0usize;
    for step in 0..sch.steps {
        let lr = sch.lr_at(step);
        let (batch, w) = next(step)?;
        let l = model.stage1_loss(&batch, &w);
        descend(&mut opt, &l.total, lr, sch.grad_clip);
        acc.add(&Row {
            loss: f64::try_from(l.total.detach())?,
            video_fm: l.video_fm,
            action_fm: l.action_fm,
            router_text: l.router_text,
            router_visual: l.router_visual,
            reconstruction: l.reconstruction,
            ..Row::default()
        });
        n += 1;
        pb.inc(1);
        if (step + 1) % every == 0 || step + 1 == sch.steps {
            let row = acc.mean(n, stage, step0 + step + 1, "train", lr);
            pb.set_message(format!("loss {:.4}", row.loss));
            ctx.curves.push(row);
            acc = Row::default();
            n = 0;
        }
        if (step + 1) % sch.eval_every == 0 || step + 1 == sch.steps {
            last = validate1(model, val_s, picks, vw, sch.batch_size, seed)?;
            let v = &last;
            ctx.curves.push(Row {
                stage,
                step: step0 + step + 1,
                split: "val".into(),
                lr,
                loss: v.weighted_total(vw),
                video_fm: v.video_fm,
                action_fm: v.action_fm,
                router_text: v.router_text,
                router_visual: v.router_visual,
                reconstruction: v.reconstruction,
                text_accuracy: v.text_accuracy,
                visual_accuracy: v.visual_accuracy,
                ..Row::default()
            });
            ctx.log.line(
                &pb,
                &format!(
                    "{name} step {}/{}: val {} | <TR> acc {:.3} <VR> acc {:.3} | lr {:.2e}",
                    step + 1,
                    sch.steps,
                    v.terms(),
                    v.text_accuracy,
                    v.visual_accuracy,
                    lr
                ),
            )?;
            ctx.curves.write(ctx.out)?;
        }
    }
    pb.finish_and_clear();
    Ok(last)
}

/// Stage 2: the text reasoner alone (backbone and router frozen), on
/// transition segments; every parameter trainable again afterwards.
fn stage2(
    ctx: &mut Ctx<'_>,
    model: &AdaWam,
    sch: &config::Schedule,
    train_s: &mut Sampler<'_>,
    val_s: &mut Sampler<'_>,
    picks: &[(usize, usize)],
) -> Result<Stage2Validation, TrainError> {
    let kept = model.freeze_all_but("text_reasoner.");
    ctx.log.line(
        &ProgressBar::hidden(),
        &format!("stage 2: backbone and router frozen, {kept} text-reasoner tensors train"),
    )?;
    let mut last = Stage2Validation::default();
    let mut opt = adamw(model, sch)?;
    let pb = bar(sch.steps, "stage 2", ctx.opts);
    let every = (sch.eval_every / 10).max(1);
    let (mut sum, mut n) = (0.0, 0usize);
    // A second stage 2 (after DAgger) continues the curve's step count.
    let step0 = ctx.curves.last_step(2).unwrap_or(0);
    for step in 0..sch.steps {
        let lr = sch.lr_at(step);
        let batch = train_s.stage2_batch(sch.batch_size)?;
        let l = model.stage2_loss(&batch);
        descend(&mut opt, &l, lr, sch.grad_clip);
        sum += f64::try_from(l.detach())?;
        n += 1;
        pb.inc(1);
        if (step + 1) % every == 0 || step + 1 == sch.steps {
            let nll = sum / n as f64;
            pb.set_message(format!("nll {nll:.4}"));
            ctx.curves.push(Row {
                stage: 2,
                step: step0 + step + 1,
                split: "train".into(),
                lr,
                loss: nll,
                nll,
                ..Row::default()
            });
            (sum, n) = (0.0, 0);
        }
        if (step + 1) % sch.eval_every == 0 || step + 1 == sch.steps {
            last = validate2(model, val_s, picks, sch.batch_size)?;
            ctx.curves.push(Row {
                stage: 2,
                step: step0 + step + 1,
                split: "val".into(),
                lr,
                loss: last.nll,
                nll: last.nll,
                subtask_accuracy: last.subtask_accuracy,
                ..Row::default()
            });
            ctx.log.line(
                &pb,
                &format!(
                    "stage 2 step {}/{}: val nll {:.4}, subtask exact match {:.3} | lr {:.2e}",
                    step + 1,
                    sch.steps,
                    last.nll,
                    last.subtask_accuracy,
                    lr
                ),
            )?;
            ctx.curves.write(ctx.out)?;
        }
    }
    pb.finish_and_clear();
    model.unfreeze();
    Ok(last)
}

/// What every sampler of a run shares: the transition window, the
/// normalization, the tokenizer and the model configuration.
struct Samplers<'t> {
    window: usize,
    norm: &'t adawam_models::config::Normalization,
    tokenizer: &'t adawam_models::tokenizer::TextTokenizer,
    model: &'t adawam_models::ModelConfig,
}

impl<'t> Samplers<'t> {
    /// A sampler over `eps` with `data`'s sampling settings, drawing with `seed`.
    fn over<'a>(
        &self,
        eps: &'a [data::Episode],
        data: &config::DataConfig,
        seed: u64,
    ) -> Result<Sampler<'a>, TrainError>
    where
        't: 'a,
    {
        Sampler::new(
            eps,
            data,
            self.window,
            self.norm,
            self.tokenizer,
            self.model,
            seed,
        )
    }
}

/// A partial run on a finished model (`flag`) runs no DAgger round; it
/// needs `--resume-stage1` (naming `resume_what`), no `--dagger-rounds`, and
/// each config section of `sections` (name, present, what it is read for).
fn partial_run(
    flag: &str,
    opts: &TrainOptions,
    resume_what: &str,
    sections: &[(&str, bool, &str)],
) -> Result<std::ops::Range<usize>, TrainError> {
    let refuse = |why: String| Err(TrainError::Config(format!("{flag}: {why}")));
    if opts.resume_stage1.is_none() {
        return refuse(format!("needs --resume-stage1 DIR, {resume_what}"));
    }
    if let Some(r) = &opts.dagger_rounds {
        return refuse(format!(
            "runs no DAgger round (--dagger-rounds {}-{})",
            r.start(),
            r.end()
        ));
    }
    if let Some((name, _, why)) = sections.iter().find(|&&(_, present, _)| !present) {
        return refuse(format!("needs the config's {name} section ({why})"));
    }
    Ok(0..0)
}

/// The `[action_prefix]` rounds an `--action-prefix` run trains: the
/// section's, or for [`PrefixPass::Polish`] its polish pass's (`None` for
/// any other run, and without the section, which [`dagger_rounds`]
/// refuses).
fn action_prefix_pass(
    cfg: &TrainConfig,
    opts: &TrainOptions,
) -> Result<Option<config::ActionPrefixConfig>, TrainError> {
    match (&cfg.action_prefix, opts.prefix_pass()) {
        (Some(a), Some(PrefixPass::Section)) => Ok(Some(a.clone())),
        (Some(a), Some(PrefixPass::Polish)) => a.polished().map(Some).ok_or_else(|| {
            TrainError::Config(
                "--action-prefix-polish: needs the config's [action_prefix.polish] section (its rounds)"
                    .into(),
            )
        }),
        _ => Ok(None),
    }
}

/// The DAgger rounds a run executes (0-based), checked against the config
/// before any work.
fn dagger_rounds(
    cfg: &TrainConfig,
    opts: &TrainOptions,
) -> Result<std::ops::Range<usize>, TrainError> {
    let total = cfg.dagger.as_ref().map_or(0, |g| g.rounds);
    if let Some(pass) = opts.pass {
        let (resume_what, sections) = match pass {
            Pass::ActionPrefix(_) => (
                "the model whose ActionDiT it trains",
                vec![
                    (
                        "[dagger]",
                        cfg.dagger.is_some(),
                        "its stride, modes and batch",
                    ),
                    ("[action_prefix]", cfg.action_prefix.is_some(), "its rounds"),
                ],
            ),
            Pass::RefitVisual => (
                "the model whose router it refits",
                vec![
                    ("[dagger]", cfg.dagger.is_some(), "its stride"),
                    ("[refit_visual]", cfg.refit_visual.is_some(), "its schedule"),
                ],
            ),
            Pass::ReasonerOnly => ("the backbone the reasoner is trained on", vec![]),
        };
        return partial_run(pass.flag(), opts, resume_what, &sections);
    }
    match &opts.dagger_rounds {
        None => Ok(0..total),
        Some(r) if cfg.dagger.is_none() => Err(TrainError::Config(format!(
            "--dagger-rounds {}-{}: the config has no [dagger] section",
            r.start(),
            r.end()
        ))),
        Some(r) if *r.start() == 0 || r.start() > r.end() || *r.end() > total => {
            Err(TrainError::Config(format!(
                "--dagger-rounds {}-{}: not a range of rounds within 1-{total} (dagger.rounds)",
                r.start(),
                r.end()
            )))
        }
        Some(r) => Ok(*r.start() - 1..*r.end()),
    }
}

/// Trains a model from `cfg` into the model directory `out`.
pub fn train(cfg: &TrainConfig, out: &Path, opts: &TrainOptions) -> Result<Report, TrainError> {
    let mut model_cfg = presets::tiny();
    let prefix = action_prefix_pass(cfg, opts)?;
    // An --action-prefix run may give its ActionDiT the prefix's summary.
    let gains_summary = prefix.as_ref().is_some_and(|a| a.prefix_summary);
    model_cfg.action_dit.prefix_summary = gains_summary;
    // The stride the trained policy is executed at: the DAgger rounds' (the
    // last it is trained at), or without them the data's; checked against
    // the model before any work.
    let (stride_field, execute_len) = match &cfg.dagger {
        Some(g) => ("dagger.stride", g.stride),
        None => ("data.stride", cfg.data.stride),
    };
    if execute_len > model_cfg.action.chunk_len {
        return Err(TrainError::Config(format!(
            "{stride_field}: {execute_len} is longer than the model's chunk ({} actions)",
            model_cfg.action.chunk_len
        )));
    }
    let rounds = dagger_rounds(cfg, opts)?;
    if let Some(a) = &prefix {
        if execute_len + a.max_delay > model_cfg.action.chunk_len {
            return Err(TrainError::Config(format!(
                "action_prefix.max_delay: {} after {stride_field} = {execute_len} actions does not fit in the model's chunk ({} actions)",
                a.max_delay, model_cfg.action.chunk_len
            )));
        }
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    if cfg.threads > 0 {
        tch::set_num_threads(cfg.threads as i32);
    }
    let log_path = out.join("training-log.txt");
    let mut log = Log {
        file: std::fs::File::create(&log_path).map_err(io(&log_path))?,
        path: log_path,
        start: Instant::now(),
    };
    let cfg_path = out.join("training.toml");
    std::fs::write(&cfg_path, cfg.to_toml()).map_err(io(&cfg_path))?;
    let quiet = ProgressBar::hidden();
    log.line(
        &quiet,
        &adawam_models::mkl_dispatch::MklDispatch::current().describe(),
    )?;

    let tok = word_level_json(DEFAULT_WORDS);
    let mut model = AdaWam::seeded(model_cfg.clone(), tok.as_bytes(), cfg.seed as i64)?;
    log.line(
        &quiet,
        &format!(
            "model adawam-tiny, {} parameters, seed {}",
            model.parameter_count(),
            cfg.seed
        ),
    )?;

    // Data.
    let t0 = Instant::now();
    let gen = bar(cfg.data.demos + cfg.data.validation_demos, "demos", opts);
    let mut train_eps = Vec::with_capacity(cfg.data.demos);
    for s in 0..cfg.data.demos as u64 {
        train_eps.push(data::episode(s, Split::Seen, &cfg.data, &model_cfg));
        gen.inc(1);
    }
    let mut val_eps = Vec::with_capacity(cfg.data.validation_demos);
    for s in 0..cfg.data.validation_demos as u64 {
        val_eps.push(data::episode(
            data::VALIDATION_SEED + s,
            Split::Seen,
            &cfg.data,
            &model_cfg,
        ));
        gen.inc(1);
    }
    gen.finish_and_clear();
    let norm = data::normalization(&train_eps);
    model.set_normalization(norm.clone());
    model.set_execute_len(execute_len);
    // An --action-prefix run's rollouts already sample given prefixes, and
    // from the pass's rollout noise when it names one.
    let prior_noise = model.config().action_dit.flow.noise_scale;
    if let Some(a) = &prefix {
        model.set_max_prefix_delay(a.max_delay);
        if let Some(k) = a.rollout_noise_scale {
            model.set_action_noise_scale(k)?;
        }
    }
    let window = cfg.stage2.transition_window;
    let samplers = Samplers {
        window,
        norm: &norm,
        tokenizer: model.tokenizer(),
        model: &model_cfg,
    };
    let rename = cfg.stage2.rename_objects;
    let mut train_s = samplers
        .over(&train_eps, &cfg.data, cfg.seed)?
        .with_renamed_objects(rename);
    let mut val_s = samplers.over(&val_eps, &cfg.data, cfg.seed ^ 0x7a11)?;
    let data_seconds = t0.elapsed().as_secs_f64();
    log.line(
        &quiet,
        &format!(
            "data: {} demos ({} stage-1 samples, {} in transition segments), {} validation demos, {:.1}s",
            train_eps.len(),
            train_s.stage1_len(),
            train_s.stage2_len(),
            val_eps.len(),
            data_seconds
        ),
    )?;

    let mut curves = LossLog::default();
    let mut ctx = Ctx {
        log: &mut log,
        curves: &mut curves,
        out,
        opts,
    };

    // Stage 1: everything but the text reasoner.
    let s1 = &cfg.stage1;
    let w = s1.weights();
    // (The text reasoner gets no gradient from these losses; AdamW skips it.)
    let t1 = Instant::now();
    let val1 = val_s.fixed_stage1(160);
    let mut stage1_val;
    if let Some(dir) = &opts.resume_stage1 {
        if opts.refit_visual() || opts.prefix_pass().is_some() {
            let gained: &[&str] = if gains_summary {
                &[PREFIX_SUMMARY_WEIGHT]
            } else {
                &[]
            };
            for name in model.load_all_gaining(dir, gained)? {
                ctx.log.line(
                    &quiet,
                    &format!("{name}: not in {}; starts at zero", dir.display()),
                )?;
            }
        } else {
            model.load_stage1_from(dir)?;
        }
        stage1_val = validate1(
            &model,
            &mut val_s,
            &val1,
            &w,
            s1.schedule.batch_size,
            cfg.seed,
        )?;
        ctx.log.line(
            &quiet,
            &format!(
                "stage 1 resumed from {}: val action_fm {:.4} video_fm {:.4}",
                dir.display(),
                stage1_val.action_fm,
                stage1_val.video_fm
            ),
        )?;
    } else {
        let mut next = |_: usize| Ok((train_s.stage1_batch(s1.schedule.batch_size)?, w));
        stage1_val = backbone_steps(
            &mut ctx,
            &model,
            &s1.schedule,
            Phase::Stage1,
            &mut next,
            (&mut val_s, &val1, &w, cfg.seed),
        )?;
    }
    let stage1_seconds = t1.elapsed().as_secs_f64();
    let ck = out.join("checkpoints").join("stage1");
    model.save_dir(&ck)?;
    ctx.log.line(
        &quiet,
        &format!(
            "stage 1 done in {stage1_seconds:.0}s; checkpoint {}",
            ck.display()
        ),
    )?;

    // Stage 2: the text reasoner alone, on transition segments (with
    // --reasoner-only and DAgger rounds, only the one after them).
    let t2 = Instant::now();
    let val2 = val_s.fixed_stage2(160);
    let mut stage2_val = if (opts.reasoner_only() && cfg.dagger.is_some())
        || opts.refit_visual()
        || opts.prefix_pass().is_some()
    {
        Stage2Validation::default()
    } else {
        stage2(
            &mut ctx,
            &model,
            &cfg.stage2.schedule,
            &mut train_s,
            &mut val_s,
            &val2,
        )?
    };

    // DAgger: roll out, label with the expert, fine-tune the backbone; then
    // stage 2 again on the fine-tuned backbone.
    let mut dagger_rounds = Vec::new();
    let mut dagger_seconds = 0.0;
    let mut refit_seconds = 0.0;
    let mut prefix_seconds = 0.0;
    let mut prefix_rounds = Vec::new();
    if let Some(g) = &cfg.dagger {
        let td = Instant::now();
        let modes = g.session_modes()?;
        // From here on the policy executes `dagger.stride` actions per chunk:
        // the rollouts, the aggregate's samples, the demonstration batches,
        // the validation and the second stage 2 all use that stride.
        let exec = config::DataConfig {
            stride: g.stride,
            ..cfg.data.clone()
        };
        train_s = samplers
            .over(&train_eps, &exec, cfg.seed ^ 0x5717)?
            .with_renamed_objects(rename);
        val_s = samplers.over(&val_eps, &exec, cfg.seed ^ 0x7a11)?;
        if g.stride != cfg.data.stride {
            ctx.log.line(
                &quiet,
                &format!(
                    "DAgger: from here on the policy executes {} actions per chunk (stage 1: {}); history, foresight and labels follow",
                    g.stride, cfg.data.stride
                ),
            )?;
        }
        let mut aggregate: Vec<data::Episode> = Vec::new();
        let mut step0 = rounds.start * g.schedule.steps;
        for round in rounds {
            let tr = Instant::now();
            let first = dagger::DAGGER_SEED + (round * g.episodes) as u64;
            let r = tch::no_grad(|| {
                dagger::rollout(
                    &model,
                    first..first + g.episodes as u64,
                    &modes,
                    g.rollout_batch,
                    &exec,
                    &[0],
                )
            })?;
            let rollout_seconds = tr.elapsed().as_secs_f64();
            let summary = DaggerRound::of(round, &r, rollout_seconds);
            aggregate.extend(r.samples);
            ctx.log.line(
                &quiet,
                &format!(
                    "DAgger round {}/{}: the policy solved {}/{} rollouts (worlds {}..{}, subtasks {}/{}), <TR> {:.2} <VR> {:.2} of {} chunks, {:.0}s; aggregate {} samples",
                    round + 1,
                    g.rounds,
                    summary.solved,
                    summary.episodes,
                    first,
                    first + g.episodes as u64,
                    summary.subtasks_done,
                    summary.subtasks,
                    summary.text_rate,
                    summary.visual_rate,
                    summary.chunks,
                    rollout_seconds,
                    aggregate.len()
                ),
            )?;
            dagger_rounds.push(summary);
            let mut agg_s = samplers.over(&aggregate, &exec, cfg.seed ^ (0xda66 + round as u64))?;
            let agg_w = aggregate_weights(&w, g);
            let mut next = mixed_batches(
                &mut train_s,
                &mut agg_s,
                g.demo_fraction,
                g.schedule.batch_size,
                (w, agg_w),
                cfg.seed ^ (0xd1ce + round as u64),
            );
            let reasoner = model.freeze_prefix("text_reasoner.");
            ctx.log.line(
                &quiet,
                &format!("DAgger round {}: fine-tuning all but the text reasoner ({reasoner} tensors frozen)", round + 1),
            )?;
            stage1_val = backbone_steps(
                &mut ctx,
                &model,
                &g.schedule,
                Phase::Dagger { step0 },
                &mut next,
                (&mut val_s, &val1, &w, cfg.seed),
            )?;
            model.unfreeze();
            step0 += g.schedule.steps;
        }
        dagger_seconds = td.elapsed().as_secs_f64();
        if let (true, Some(r)) = (opts.refit_visual(), &cfg.refit_visual) {
            let labels = config::DataConfig {
                visual_window: Some(r.visual_window),
                ..exec.clone()
            };
            let mut refit_s = samplers.over(&train_eps, &labels, cfg.seed ^ 0x7e57)?;
            let mut refit_val = samplers.over(&val_eps, &labels, cfg.seed ^ 0x7a11)?;
            let tr = Instant::now();
            let v = refit_visual(
                &mut ctx,
                &model,
                &r.schedule,
                &w,
                &mut refit_s,
                &mut refit_val,
                &val1,
                cfg.seed,
            )?;
            stage1_val = stage1_val.updated_by(&v);
            refit_seconds = tr.elapsed().as_secs_f64();
        } else if let Some(a) = &prefix {
            let tp = Instant::now();
            let (v, r) = action_prefix_rounds(
                &mut ctx,
                &model,
                a,
                PrefixRun {
                    dagger: g,
                    modes: &modes,
                    exec: &exec,
                    samplers: &samplers,
                    train_eps: &train_eps,
                    val_eps: &val_eps,
                    val1: &val1,
                    action_draws: a.draws(w.action_draws),
                    seed: cfg.seed,
                },
            )?;
            stage1_val = stage1_val.updated_by(&v);
            prefix_rounds = r;
            prefix_seconds = tp.elapsed().as_secs_f64();
        } else {
            stage2_val = stage2(
                &mut ctx,
                &model,
                &cfg.stage2.schedule,
                &mut train_s,
                &mut val_s,
                &val2,
            )?;
        }
    }
    let stage2_seconds =
        t2.elapsed().as_secs_f64() - dagger_seconds - refit_seconds - prefix_seconds;
    let (stage1_samples, stage2_samples) = (train_s.stage1_len(), train_s.stage2_len());
    drop((train_s, val_s, ctx));
    let reference = model.fit_input_reference(&data::frame_images(&val_eps, &model_cfg))?;
    log.line(
        &quiet,
        &format!(
            "input reference: {} validation frames, novelty p99 {:.3} (RMS z-score of the pooled latent)",
            reference.frames, reference.novelty_p99
        ),
    )?;
    // The written config serves at [serve]'s noise, or at the prior: a
    // rollout noise scale is the rounds' alone.
    let rolled_out_at = model.config().action_dit.flow.noise_scale;
    model.set_action_noise_scale(
        cfg.serve
            .as_ref()
            .map_or(prior_noise, |s| s.action_noise_scale),
    )?;
    if let Some(serve) = &cfg.serve {
        log.line(
            &quiet,
            &format!(
                "served sampling: action_dit.flow.noise_scale {} ([serve]; the rollouts above sampled at {rolled_out_at})",
                serve.action_noise_scale
            ),
        )?;
    }
    model.save_dir(out)?;
    curves.write(out)?;
    curves.plot(out)?;
    let report = Report {
        parameters: model.parameter_count(),
        demos: train_eps.len(),
        stage1_samples,
        stage2_samples,
        data_seconds,
        stage1_seconds,
        stage2_seconds,
        dagger_seconds,
        refit_seconds,
        action_prefix_seconds: prefix_seconds,
        stage1: stage1_val,
        stage2: stage2_val,
        dagger: dagger_rounds,
        action_prefix: prefix_rounds,
    };
    let p = out.join("training.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&report).unwrap_or_default() + "\n",
    )
    .map_err(io(&p))?;
    log.line(
        &quiet,
        &format!(
            "done: stage 1 {:.0}s, stage 2 {:.0}s, DAgger {:.0}s, <VR> refit {:.0}s, action prefix {:.0}s; model directory {}",
            stage1_seconds,
            stage2_seconds,
            dagger_seconds,
            refit_seconds,
            prefix_seconds,
            out.display()
        ),
    )?;
    Ok(report)
}

/// `--refit-visual`: trains the `<VR>` row of `router.out` alone
/// ([`Pass::RefitVisual`]) on demonstration batches, with only the
/// `<VR>` BCE, for the `[refit_visual]` schedule `sch` (no weight decay,
/// checked with the config); validates on the stage-1 positions.
#[allow(clippy::too_many_arguments)]
fn refit_visual(
    ctx: &mut Ctx<'_>,
    model: &AdaWam,
    sch: &config::Schedule,
    w: &Stage1Weights,
    train_s: &mut Sampler<'_>,
    val_s: &mut Sampler<'_>,
    val1: &[(usize, usize)],
    seed: u64,
) -> Result<Stage1Validation, TrainError> {
    let kept = model.freeze_all_but("router.out.");
    ctx.log.line(
        &ProgressBar::hidden(),
        &format!("refitting the router's <VR> logit: {kept} tensors of router.out train (the <TR> row gets no gradient), the rest frozen"),
    )?;
    // Only the router trains: neither DiT nor the decoder runs.
    let vw = Stage1Weights {
        video_fm: 0.0,
        action_fm: 0.0,
        bce_text: 0.0,
        bce_visual: w.bce_visual,
        reconstruction: 0.0,
        latent_scale: 0.0,
        action_draws: 1,
    };
    let bs = sch.batch_size;
    let mut next = |_: usize| Ok((train_s.stage1_batch(bs)?, vw));
    let v = backbone_steps(
        ctx,
        model,
        sch,
        Phase::RefitVisual,
        &mut next,
        (val_s, val1, w, seed),
    )?;
    model.unfreeze();
    Ok(v)
}

/// What an `--action-prefix` run's rounds read besides their config.
struct PrefixRun<'r, 'a> {
    dagger: &'r config::DaggerConfig,
    modes: &'r [adawam_models::ReasoningMode],
    exec: &'r config::DataConfig,
    samplers: &'r Samplers<'a>,
    train_eps: &'r [data::Episode],
    val_eps: &'r [data::Episode],
    val1: &'r [(usize, usize)],
    /// Stage 1's flow-matching draws per sample.
    action_draws: usize,
    seed: u64,
}

/// `--action-prefix`: the `[action_prefix]` rounds (see
/// [`config::ActionPrefixConfig`]), the ActionDiT alone training, on a
/// model whose `action_dit.max_prefix_delay` the caller already set (so
/// that the rollouts give their prefixes). Returns the last validation (on
/// demonstrations, some with a prefix) and each round's rollouts.
fn action_prefix_rounds(
    ctx: &mut Ctx<'_>,
    model: &AdaWam,
    a: &config::ActionPrefixConfig,
    run: PrefixRun<'_, '_>,
) -> Result<(Stage1Validation, Vec<DaggerRound>), TrainError> {
    let quiet = ProgressBar::hidden();
    let batch = run.dagger.rollout_batch.max(1);
    let groups = a.episodes.div_ceil(batch);
    let mut train_s = run
        .samplers
        .over(run.train_eps, run.exec, run.seed ^ 0xac71)?
        .with_action_prefix(a.max_delay, a.p_given);
    let mut val_s = run
        .samplers
        .over(run.val_eps, run.exec, run.seed ^ 0x7a11)?
        .with_action_prefix(a.max_delay, a.p_given);
    // Only the ActionDiT's flow matching trains (the rest is frozen, and
    // neither the VideoDiT nor the decoder runs).
    let aw = Stage1Weights::action_only(run.action_draws);
    let mut aggregate: Vec<data::Episode> = Vec::new();
    let mut rounds = Vec::with_capacity(a.rounds);
    let mut last = Stage1Validation::default();
    for round in 0..a.rounds {
        let tr = Instant::now();
        let first = dagger::ACTION_PREFIX_SEED + (round * a.episodes) as u64;
        // Each group of rollouts at the next delay of the cycle.
        let delays: Vec<usize> = (0..groups)
            .map(|g| a.rollout_delays[(round * groups + g) % a.rollout_delays.len()])
            .collect();
        let r = tch::no_grad(|| {
            dagger::rollout(
                model,
                first..first + a.episodes as u64,
                run.modes,
                batch,
                run.exec,
                &delays,
            )
        })?;
        let given = r.samples.iter().filter(|s| s.given > 0).count();
        let summary = DaggerRound::of(round, &r, tr.elapsed().as_secs_f64());
        aggregate.extend(r.samples);
        ctx.log.line(
            &quiet,
            &format!(
                "action prefix round {}/{}: the policy solved {}/{} rollouts (worlds {}..{}, delays {:?} by group of {batch}, initial noise {}), {} chunks labelled ({} after a prefix), {:.0}s; aggregate {} samples",
                round + 1,
                a.rounds,
                summary.solved,
                summary.episodes,
                first,
                first + a.episodes as u64,
                delays,
                model.config().action_dit.flow.noise_scale,
                summary.chunks,
                given,
                summary.rollout_seconds,
                aggregate.len()
            ),
        )?;
        rounds.push(summary);
        let mut agg_s =
            run.samplers
                .over(&aggregate, run.exec, run.seed ^ (0xac70 + round as u64))?;
        let mut next = mixed_batches(
            &mut train_s,
            &mut agg_s,
            a.demo_fraction,
            a.schedule.batch_size,
            (aw, aw),
            run.seed ^ (0xac7e + round as u64),
        );
        let kept = model.freeze_all_but("action_dit.");
        ctx.log.line(
            &quiet,
            &format!(
                "action prefix round {}: {kept} ActionDiT tensors train, the rest frozen; flow-matching draws per sample: {}",
                round + 1,
                run.action_draws
            ),
        )?;
        last = backbone_steps(
            ctx,
            model,
            &a.schedule,
            Phase::ActionPrefix {
                step0: round * a.schedule.steps,
            },
            &mut next,
            (&mut val_s, run.val1, &aw, run.seed),
        )?;
        model.unfreeze();
    }
    Ok((last, rounds))
}

/// Fits the input-novelty reference of the trained model directory `dir`
/// to the validation demonstrations `cfg` makes (as [`train`] does at its
/// end) and rewrites only its `config.json`: for a model trained before the
/// reference existed.
pub fn fit_input_reference(
    cfg: &TrainConfig,
    dir: &Path,
) -> Result<adawam_models::config::InputReference, TrainError> {
    if cfg.threads > 0 {
        tch::set_num_threads(cfg.threads as i32);
    }
    let mut model = AdaWam::load_dir(dir, &Default::default())?;
    let model_cfg = model.config().clone();
    let val_eps: Vec<_> = (0..cfg.data.validation_demos as u64)
        .map(|s| {
            data::episode(
                data::VALIDATION_SEED + s,
                Split::Seen,
                &cfg.data,
                &model_cfg,
            )
        })
        .collect();
    let reference = model.fit_input_reference(&data::frame_images(&val_eps, &model_cfg))?;
    model.save_config(dir)?;
    Ok(reference)
}

/// The loss weights of a DAgger batch drawn from the aggregate: stage 1's,
/// with the router's `<VR>` BCE off and its `<TR>` BCE on only with
/// [`config::DaggerConfig::aggregate_text_bce`] (which says why).
fn aggregate_weights(w: &Stage1Weights, g: &config::DaggerConfig) -> Stage1Weights {
    Stage1Weights {
        bce_text: if g.aggregate_text_bce {
            w.bce_text
        } else {
            0.0
        },
        bce_visual: 0.0,
        ..*w
    }
}

/// Stage-1 validation on fixed positions, with fixed noise.
fn validate1(
    model: &AdaWam,
    s: &mut Sampler<'_>,
    picks: &[(usize, usize)],
    w: &Stage1Weights,
    batch: usize,
    seed: u64,
) -> Result<Stage1Validation, TrainError> {
    let mut v = Stage1Validation::default();
    let mut total = 0usize;
    let cfg = model.config();
    for (i, chunk) in picks.chunks(batch.max(1)).enumerate() {
        tch::manual_seed(seed as i64 + 1_000 + i as i64);
        s.reseed(seed + i as u64);
        let b = s.stage1_of(chunk)?;
        let l = tch::no_grad(|| model.stage1_loss(&b, w));
        let n = chunk.len();
        let k = n as f64;
        v.video_fm += l.video_fm * k;
        v.action_fm += l.action_fm * k;
        v.router_text += l.router_text * k;
        v.router_visual += l.router_visual * k;
        v.reconstruction += l.reconstruction * k;
        let p = Vec::<f32>::try_from(l.router_logits.sigmoid().reshape([-1]))?;
        let tl = Vec::<f32>::try_from(b.text_label)?;
        let vl = Vec::<f32>::try_from(b.visual_label)?;
        for j in 0..n {
            let tr = p[2 * j] >= cfg.router.text_threshold;
            let vr = p[2 * j + 1] >= cfg.router.visual_threshold;
            v.text_accuracy += f64::from(u8::from(tr == (tl[j] > 0.5)));
            v.visual_accuracy += f64::from(u8::from(vr == (vl[j] > 0.5)));
        }
        total += n;
    }
    let t = total.max(1) as f64;
    for x in [
        &mut v.video_fm,
        &mut v.action_fm,
        &mut v.router_text,
        &mut v.router_visual,
        &mut v.reconstruction,
        &mut v.text_accuracy,
        &mut v.visual_accuracy,
    ] {
        *x /= t;
    }
    Ok(v)
}

/// Stage-2 validation: NLL and greedy exact match on fixed positions.
fn validate2(
    model: &AdaWam,
    s: &mut Sampler<'_>,
    picks: &[(usize, usize)],
    batch: usize,
) -> Result<Stage2Validation, TrainError> {
    let (mut nll, mut right, mut total) = (0.0, 0usize, 0usize);
    for chunk in picks.chunks(batch.max(1)) {
        let b = s.stage2_of(chunk)?;
        nll += f64::try_from(tch::no_grad(|| model.stage2_loss(&b)))? * chunk.len() as f64;
        let got = model.stage2_decode(&b)?;
        let want = s.subtask_texts(chunk);
        right += got.iter().zip(&want).filter(|(g, w)| g == w).count();
        total += chunk.len();
    }
    let t = total.max(1) as f64;
    Ok(Stage2Validation {
        nll: nll / t,
        subtask_accuracy: right as f64 / t,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_default_was_trained_from_the_committed_config() {
        let shipped =
            TrainConfig::from_toml(include_str!("../../models/default/training.toml")).unwrap();
        let committed = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        // The last run of scripts/train-default.sh is
        // `--action-prefix-polish`.
        assert!(shipped
            .action_prefix
            .as_ref()
            .is_some_and(|a| a.polish.is_some()));
        assert_eq!(
            shipped, committed,
            "models/default was trained with another config; rerun scripts/train-default.sh"
        );
        let report: Report =
            serde_json::from_str(include_str!("../../models/default/training.json")).unwrap();
        assert_eq!(report.demos, committed.data.demos);
        let model = AdaWam::load_embedded(&Default::default()).unwrap();
        assert_eq!(report.parameters, model.parameter_count());
    }

    #[test]
    fn a_partial_run_reports_the_terms_it_computed_and_keeps_the_frozen_ones() {
        let before = Stage1Validation {
            video_fm: 0.4,
            action_fm: 0.3,
            router_text: 0.2,
            router_visual: 0.25,
            reconstruction: 0.01,
            text_accuracy: 0.9,
            visual_accuracy: 0.8,
        };
        let action_run = Stage1Validation {
            video_fm: f64::NAN,
            action_fm: 0.24,
            reconstruction: f64::NAN,
            ..before.clone()
        };
        let after = before.updated_by(&action_run);
        assert_eq!(
            after,
            Stage1Validation {
                action_fm: 0.24,
                ..before.clone()
            }
        );
        assert_eq!(action_run.terms(), "action_fm 0.2400 bce tr 0.200 vr 0.250");
        let w = Stage1Weights::action_only(1);
        assert_eq!(action_run.weighted_total(&w), 0.24);
        let full = Stage1Weights {
            video_fm: 1.0,
            bce_text: 0.5,
            bce_visual: 0.5,
            reconstruction: 1.0,
            ..w
        };
        assert!((before.weighted_total(&full) - (0.4 + 0.3 + 0.1 + 0.125 + 0.01)).abs() < 1e-12);
    }

    #[test]
    fn the_aggregate_trains_the_text_bce_only_when_asked_and_never_the_visual() {
        let cfg = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        let mut g = cfg.dagger.clone().unwrap();
        let w = Stage1Weights {
            video_fm: 1.0,
            action_fm: 1.0,
            bce_text: 0.5,
            bce_visual: 0.5,
            reconstruction: 1.0,
            latent_scale: 0.1,
            action_draws: 4,
        };
        for on in [false, true] {
            g.aggregate_text_bce = on;
            let a = aggregate_weights(&w, &g);
            assert_eq!(a.bce_text, if on { 0.5 } else { 0.0 });
            assert_eq!(a.bce_visual, 0.0);
            assert_eq!((a.reconstruction, a.action_draws), (1.0, 4));
        }
    }

    #[test]
    fn a_range_of_dagger_rounds_outside_the_config_is_refused_before_any_work() {
        let cfg = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        let n = cfg.dagger.as_ref().unwrap().rounds;
        let run = |cfg: &TrainConfig, r: Option<std::ops::RangeInclusive<usize>>| {
            dagger_rounds(
                cfg,
                &TrainOptions {
                    dagger_rounds: r,
                    ..Default::default()
                },
            )
        };
        assert_eq!(run(&cfg, None).unwrap(), 0..n);
        assert_eq!(run(&cfg, Some(2..=n)).unwrap(), 1..n);
        for bad in [0..=1, std::ops::RangeInclusive::new(3, 2), 1..=n + 1] {
            let e = run(&cfg, Some(bad.clone())).unwrap_err().to_string();
            assert!(
                e.contains("--dagger-rounds") && e.contains("dagger.rounds"),
                "{bad:?}: {e}"
            );
        }
        let none = TrainConfig {
            dagger: None,
            ..cfg.clone()
        };
        let e = run(&none, Some(1..=1)).unwrap_err().to_string();
        assert!(e.contains("no [dagger] section"), "{e}");
        // Refused before the output directory is made.
        let out = std::env::temp_dir().join(format!("adawam-rounds-{}", std::process::id()));
        let opts = TrainOptions {
            dagger_rounds: Some(0..=1),
            ..Default::default()
        };
        assert!(train(&cfg, &out, &opts).is_err());
        assert!(!out.exists());
    }

    /// A partial run (`flag`, its options from `with(resume, rounds,
    /// other)`, where `other` sets the flag named `other_flag`) runs no
    /// round and is refused without `--resume-stage1`, with
    /// `--dagger-rounds` or `other_flag`, and with any of `sections`
    /// (`(section name, the config without it)`) missing.
    fn assert_partial_run_refusals(
        cfg: &TrainConfig,
        flag: &str,
        with: impl Fn(bool, bool) -> TrainOptions,
        sections: &[(&str, TrainConfig)],
    ) {
        assert_eq!(dagger_rounds(cfg, &with(true, false)).unwrap(), 0..0);
        for (opts, why) in [
            (with(false, false), "--resume-stage1"),
            (with(true, true), "--dagger-rounds"),
        ] {
            let e = dagger_rounds(cfg, &opts).unwrap_err().to_string();
            assert!(e.contains(flag) && e.contains(why), "{e}");
        }
        for (section, c) in sections {
            let e = dagger_rounds(c, &with(true, false))
                .unwrap_err()
                .to_string();
            assert!(e.contains(section), "{e}");
        }
    }

    /// The options of a partial run `pass`, with or without a model to
    /// resume and DAgger rounds.
    fn partial(pass: Pass) -> impl Fn(bool, bool) -> TrainOptions {
        move |resume, rounds| TrainOptions {
            resume_stage1: resume.then(|| PathBuf::from("m")),
            dagger_rounds: rounds.then_some(1..=1),
            pass: Some(pass),
            ..Default::default()
        }
    }

    #[test]
    fn refit_visual_runs_no_round_and_is_refused_without_a_model_rounds_or_dagger() {
        let cfg = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        let sections = [
            (
                "[dagger]",
                TrainConfig {
                    dagger: None,
                    ..cfg.clone()
                },
            ),
            (
                "[refit_visual]",
                TrainConfig {
                    refit_visual: None,
                    ..cfg.clone()
                },
            ),
        ];
        let with = partial(Pass::RefitVisual);
        assert_partial_run_refusals(&cfg, "--refit-visual", with, &sections);
    }

    #[test]
    fn action_prefix_runs_no_round_and_is_refused_without_a_model_or_its_sections() {
        let cfg = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        let with = partial(Pass::ActionPrefix(PrefixPass::Section));
        let sections = [
            (
                "[dagger]",
                TrainConfig {
                    dagger: None,
                    ..cfg.clone()
                },
            ),
            (
                "[action_prefix]",
                TrainConfig {
                    action_prefix: None,
                    ..cfg.clone()
                },
            ),
        ];
        assert_partial_run_refusals(&cfg, "--action-prefix", &with, &sections);
        // A delay that does not fit after the stride in the chunk is
        // refused before any work, naming the field.
        let mut long = cfg.clone();
        if let Some(a) = long.action_prefix.as_mut() {
            a.max_delay = 13;
            a.rollout_delays = vec![13];
        }
        let dir = tempfile::tempdir().unwrap();
        let e = train(&long, dir.path(), &with(true, false))
            .unwrap_err()
            .to_string();
        assert!(e.contains("action_prefix.max_delay"), "{e}");
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }

    #[test]
    fn a_polish_run_trains_the_polish_rounds_and_is_refused_without_them() {
        let cfg = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        let section = cfg.action_prefix.as_ref().unwrap();
        let polish = partial(Pass::ActionPrefix(PrefixPass::Polish))(true, false);
        let first = partial(Pass::ActionPrefix(PrefixPass::Section))(true, false);
        assert_eq!(
            action_prefix_pass(&cfg, &polish).unwrap(),
            section.polished()
        );
        assert_eq!(
            action_prefix_pass(&cfg, &first).unwrap().as_ref(),
            Some(section)
        );
        assert_eq!(
            action_prefix_pass(&cfg, &TrainOptions::default()).unwrap(),
            None
        );
        // Refusals name the pass's own flag.
        let e = train(
            &cfg,
            tempfile::tempdir().unwrap().path(),
            &TrainOptions {
                resume_stage1: None,
                ..polish.clone()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("--action-prefix-polish: needs --resume-stage1"),
            "{e}"
        );
        // Without [action_prefix.polish]: refused before any work.
        let mut bare = cfg.clone();
        bare.action_prefix.as_mut().unwrap().polish = None;
        let dir = tempfile::tempdir().unwrap();
        let e = train(&bare, dir.path(), &polish).unwrap_err().to_string();
        assert!(e.contains("[action_prefix.polish]"), "{e}");
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }

    #[test]
    fn reasoner_only_runs_no_round_and_is_refused_without_a_backbone_or_with_rounds() {
        let cfg = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        let with =
            |resume: Option<&str>, rounds: Option<std::ops::RangeInclusive<usize>>| TrainOptions {
                resume_stage1: resume.map(PathBuf::from),
                dagger_rounds: rounds,
                pass: Some(Pass::ReasonerOnly),
                ..Default::default()
            };
        assert_eq!(dagger_rounds(&cfg, &with(Some("m"), None)).unwrap(), 0..0);
        let e = dagger_rounds(&cfg, &with(None, None))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--reasoner-only") && e.contains("--resume-stage1"),
            "{e}"
        );
        let e = dagger_rounds(&cfg, &with(Some("m"), Some(1..=2)))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--dagger-rounds 1-2") && e.contains("--reasoner-only"),
            "{e}"
        );
        // Refused before the output directory is made.
        let out = std::env::temp_dir().join(format!("adawam-reasoner-only-{}", std::process::id()));
        assert!(train(&cfg, &out, &with(None, None)).is_err());
        assert!(!out.exists());
    }

    /// The novelty of each observation through the served step.
    fn novelty(model: &AdaWam, images: &[Vec<u8>], state: &[f32]) -> Vec<f32> {
        use adawam_models::{ReasoningMode, StagedModel, StepRequest};
        let ep = model.new_episode("pick up the red cube", 1).unwrap();
        images
            .iter()
            .map(|px| {
                let obs = data::observation(px, state.to_vec(), model.config());
                let prepared = model.prepare(&obs).unwrap();
                let out = model
                    .step(&[StepRequest {
                        episode: &ep,
                        observation: &prepared,
                        mode: ReasoningMode::ActionOnly,
                        return_dreams: false,
                    }])
                    .unwrap();
                out[0]
                    .chunk
                    .router
                    .input_novelty
                    .expect("the default carries a reference")
            })
            .collect()
    }

    #[test]
    fn the_default_scores_unseen_world_frames_low_and_noise_images_high() {
        let cfg = TrainConfig::from_toml(include_str!("../tiny.toml")).unwrap();
        let model = AdaWam::load_embedded(&Default::default()).unwrap();
        let mc = model.config().clone();
        // Seeds of neither the training nor the validation demonstrations.
        let eps = data::episodes(3_000_000..3_000_002, Split::Seen, &cfg.data, &mc);
        let frames: Vec<Vec<u8>> = eps
            .iter()
            .flat_map(|e| e.frames.iter().step_by(10).cloned())
            .collect();
        let state = eps[0].states[0].clone();
        let world = novelty(&model, &frames, &state);
        let mut sorted = world.clone();
        sorted.sort_by(f32::total_cmp);
        let median = sorted[sorted.len() / 2];
        assert!(
            median < 1.0,
            "world frames: median novelty {median} ({world:?})"
        );
        let mut rng = 0x9e3779b97f4a7c15u64;
        let noise: Vec<Vec<u8>> = (0..4)
            .map(|_| {
                (0..frames[0].len())
                    .map(|_| {
                        rng ^= rng << 13;
                        rng ^= rng >> 7;
                        rng ^= rng << 17;
                        (rng >> 56) as u8
                    })
                    .collect()
            })
            .collect();
        let far = novelty(&model, &noise, &state);
        assert!(
            far.iter().all(|&n| n > 3.0 * sorted[sorted.len() - 1]),
            "noise images: {far:?}; world frames at most {}",
            sorted[sorted.len() - 1]
        );
    }
}
