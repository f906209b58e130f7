//! The training configuration: one TOML file holds every schedule and
//! hyperparameter of a run (`training/tiny.toml` makes the default model).

use std::path::Path;

use adawam_models::training::Stage1Weights;
use serde::{Deserialize, Serialize};

use crate::TrainError;

/// A whole training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Seeds the parameter initialization, the demonstrations and the sampling of batches.
    pub seed: u64,
    /// libtorch intra-op threads (0: libtorch's default).
    #[serde(default)]
    pub threads: usize,
    /// Which demonstrations and how samples are drawn from them.
    pub data: DataConfig,
    /// Stage 1: backbone and router.
    pub stage1: Stage1Config,
    /// Stage 2: the text reasoner.
    pub stage2: Stage2Config,
    /// DAgger rounds after stage 2 (none when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dagger: Option<DaggerConfig>,
    /// `adawam-train --refit-visual`: the router's `<VR>` logit refitted
    /// alone on a finished model. Only that run reads it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refit_visual: Option<RefitVisualConfig>,
    /// `adawam-train --action-prefix`: training-time action conditioning
    /// of a finished model's ActionDiT for real-time chunking. Only that
    /// run reads it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_prefix: Option<ActionPrefixConfig>,
    /// How the trained model samples when served, written into its
    /// `config.json` at the end of the run (absent: the model's defaults).
    /// It changes no rollout: those sample from the training prior, or a
    /// prefix pass's `rollout_noise_scale`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub serve: Option<ServeConfig>,
}

/// The served sampling settings a run writes into its model's
/// `config.json` (`[serve]`; docs/training.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeConfig {
    /// The ActionDiT's `action_dit.flow.noise_scale`: the standard
    /// deviation of the initial noise a served chunk is sampled from (1:
    /// the training prior).
    pub action_noise_scale: f64,
}

/// Training-time action conditioning (Black et al., 2025, "Training-Time
/// Action Conditioning for Efficient Real-Time Chunking") of a finished
/// model (`adawam-train --action-prefix`): only the ActionDiT trains. Each
/// round rolls the policy out (`[dagger]`'s stride, modes and batch, on
/// worlds of its own), each group of worlds at one inference delay and
/// executing chunks as a real-time chunking robot does
/// ([`crate::dagger::rollout`]), and has the expert label every boundary
/// after the actions the robot executed from its previous chunk while the
/// next was computed; the ActionDiT then learns on those and on
/// demonstrations, with a sample's first `d` actions given (clean, at flow
/// time 1, out of the loss).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionPrefixConfig {
    /// The largest delay `d` trained, in actions: the model's
    /// `action_dit.max_prefix_delay`.
    pub max_delay: usize,
    /// Give the ActionDiT the prefix's summary (where the prefix leaves the
    /// robot, the command in force, `d / H`) in its global conditioning:
    /// the model's `action_dit.prefix_summary`, its weight starting at zero
    /// on a model that lacks it. Optional, off when absent.
    #[serde(default)]
    pub prefix_summary: bool,
    /// Probability that a demonstration sample has a prefix (its own first
    /// `d` actions, `d` uniform in `1..=max_delay`); the others train the
    /// plain sampler.
    pub p_given: f64,
    /// The inference delays of the rollouts, in control ticks: each group
    /// of `dagger.rollout_batch` worlds runs at the next of the cycle, over
    /// the rounds (0: synchronous; [`crate::dagger::rollout`]). Each at most
    /// `max_delay`.
    pub rollout_delays: Vec<usize>,
    /// Rounds of rollout, labelling and fine-tuning.
    pub rounds: usize,
    /// Rollout episodes per round (seen split, world seeds from
    /// [`crate::dagger::ACTION_PREFIX_SEED`], new ones every round).
    pub episodes: usize,
    /// Probability that a step draws its batch from the demonstrations
    /// instead of the rollouts' aggregate.
    pub demo_fraction: f64,
    /// The standard deviation of the initial noise the rollouts' ActionDiT
    /// samples from (the model's `action_dit.flow.noise_scale` while the
    /// rounds roll out): set to `[serve]`'s, the rounds see the states of
    /// the policy as it is served. Optional; absent, the training prior (1).
    /// It changes no written config: that is `[serve]`'s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rollout_noise_scale: Option<f64>,
    /// Flow-matching draws (τ, x_0) per sample of the rounds' ActionDiT
    /// loss (as `stage1.action_draws`, which it is when absent). Fewer
    /// draws make a step cheaper: at 2 instead of 4 an `--action-prefix`
    /// step costs about half the time (docs/benchmarks.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_draws: Option<usize>,
    /// The optimizer schedule of each round's fine-tuning.
    #[serde(flatten)]
    pub schedule: Schedule,
    /// A second pass of rounds (`adawam-train --action-prefix-polish`) on
    /// the model these rounds made: the same rounds with these fields in
    /// place of the section's. Optional.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polish: Option<ActionPrefixPolish>,
}

/// `[action_prefix.polish]`: what a second pass of `[action_prefix]`
/// rounds changes. Its aggregate starts empty and its worlds start again
/// at [`crate::dagger::ACTION_PREFIX_SEED`] (the policy that rolls out on
/// them is the one the first pass made). The shipped recipe uses it to
/// train the plain sampler more (more synchronous rollouts, fewer given
/// prefixes, a lower learning rate), which the first pass, mostly on
/// prefixes, left weaker (docs/training.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionPrefixPolish {
    /// As `action_prefix.p_given`.
    pub p_given: f64,
    /// As `action_prefix.rollout_delays`.
    pub rollout_delays: Vec<usize>,
    /// As `action_prefix.rounds`.
    pub rounds: usize,
    /// As `action_prefix.demo_fraction`.
    pub demo_fraction: f64,
    /// As `action_prefix.rollout_noise_scale`; absent, the section's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rollout_noise_scale: Option<f64>,
    /// As `action_prefix.action_draws`; absent, the section's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_draws: Option<usize>,
    /// As `action_prefix`'s schedule.
    #[serde(flatten)]
    pub schedule: Schedule,
}

impl ActionPrefixConfig {
    /// The rounds of the polish pass: this section with
    /// `[action_prefix.polish]`'s fields in place of its own (`None`
    /// without that subsection).
    pub fn polished(&self) -> Option<ActionPrefixConfig> {
        let p = self.polish.as_ref()?;
        Some(ActionPrefixConfig {
            p_given: p.p_given,
            rollout_delays: p.rollout_delays.clone(),
            rounds: p.rounds,
            demo_fraction: p.demo_fraction,
            rollout_noise_scale: p.rollout_noise_scale.or(self.rollout_noise_scale),
            action_draws: p.action_draws.or(self.action_draws),
            schedule: p.schedule.clone(),
            polish: None,
            ..self.clone()
        })
    }

    /// The rounds' flow-matching draws per sample: `action_draws`, else
    /// stage 1's `stage1_draws`.
    pub fn draws(&self, stage1_draws: usize) -> usize {
        self.action_draws.unwrap_or(stage1_draws)
    }

    /// Checks the section's values, naming each field under `section`.
    fn check(&self, section: &str) -> Result<(), TrainError> {
        let bad = |f: &str, why: &str| Err(TrainError::Config(format!("{section}.{f}: {why}")));
        self.schedule.check(section)?;
        if self.max_delay == 0 {
            return bad("max_delay", "must be at least 1 action");
        }
        if self.rounds == 0 {
            return bad("rounds", "must be at least 1");
        }
        if self.rollout_delays.is_empty() {
            return bad("rollout_delays", "name at least one delay");
        }
        if self.rollout_delays.iter().any(|&d| d > self.max_delay) {
            return bad(
                "rollout_delays",
                "each delay must be at most action_prefix.max_delay",
            );
        }
        if self.episodes == 0 {
            return bad("episodes", "must be at least 1");
        }
        if self.action_draws == Some(0) {
            return bad("action_draws", "must be at least 1");
        }
        if let Some(k) = self.rollout_noise_scale {
            noise_scale(&format!("{section}.rollout_noise_scale"), k)?;
        }
        probabilities(
            section,
            &[
                ("p_given", self.p_given),
                ("demo_fraction", self.demo_fraction),
            ],
        )
    }
}

/// Refuses `k` as the noise scale `field` unless the model config would
/// take it ([`FlowConfig::noise_scale_problem`](adawam_models::config::FlowConfig::noise_scale_problem)).
fn noise_scale(field: &str, k: f64) -> Result<(), TrainError> {
    match adawam_models::config::FlowConfig::noise_scale_problem(k) {
        Some(why) => Err(TrainError::Config(format!("{field}: {why}"))),
        None => Ok(()),
    }
}

/// Refuses the first of `fields` (named under `section`) outside [0, 1].
fn probabilities(section: &str, fields: &[(&str, f64)]) -> Result<(), TrainError> {
    match fields.iter().find(|(_, p)| !(0.0..=1.0).contains(p)) {
        Some((f, _)) => Err(TrainError::Config(format!(
            "{section}.{f}: must be a probability in [0, 1]"
        ))),
        None => Ok(()),
    }
}

/// The `<VR>` refit of a finished model (`adawam-train --refit-visual`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefitVisualConfig {
    /// The `<VR>` label window it fits (as `data.visual_window`, which
    /// the earlier stages keep).
    pub visual_window: usize,
    /// Optimizer schedule; weight decay must be 0, so that the `<TR>` row
    /// of `router.out` stays bit for bit.
    #[serde(flatten)]
    pub schedule: Schedule,
}

/// DAgger (Ross et al., 2011) after stage 2: each round rolls the current
/// policy out in closed loop on fresh worlds, has the scripted expert
/// label every chunk boundary it visited with the chunk it would execute
/// from there, adds those samples to the aggregate, and fine-tunes the
/// backbone on demonstrations and aggregate together. Stage 2 then runs
/// again, on the fine-tuned backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaggerConfig {
    /// Rounds of rollout, labelling and fine-tuning.
    pub rounds: usize,
    /// Rollout episodes per round (seen split, world seeds from
    /// [`crate::dagger::DAGGER_SEED`], new ones every round).
    pub episodes: usize,
    /// Worlds rolled out at once (one batched step for all of them).
    pub rollout_batch: usize,
    /// Actions the policy executes per chunk from the first round on: in
    /// the rollouts, and as the spacing of the history, the foresight and
    /// the labels of every sample the DAgger rounds and the second stage 2
    /// train on. The trained model is served at this stride.
    pub stride: usize,
    /// Session modes of the rollouts, cycled over the episodes
    /// (`adaptive`, `always_visual`, ...: the API's names).
    pub modes: Vec<String>,
    /// Probability that a fine-tuning step draws its batch from the
    /// demonstrations (with the router's BCE) instead of the aggregate.
    pub demo_fraction: f64,
    /// Whether batches of the aggregate train the router's `<TR>` BCE. Its
    /// labels there come from the world, not the annotation: the subtask
    /// shown as in force is the expert's (`<TR>` = 0) or the stale one before
    /// it (`<TR>` = 1, with `data.p_stale_subtask`), so states the policy
    /// reaches and demonstrations never show (an object dropped short of
    /// its receptacle) teach the router that the subtask still holds. The
    /// `<VR>` BCE is always off there (no fine-manipulation labels). Off
    /// when absent.
    #[serde(default)]
    pub aggregate_text_bce: bool,
    /// The optimizer schedule of each round's fine-tuning.
    #[serde(flatten)]
    pub schedule: Schedule,
}

/// The demonstrations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Training demonstrations (seen split, world seeds `0..demos`).
    pub demos: usize,
    /// Validation demonstrations (seen split, seeds from [`crate::data::VALIDATION_SEED`]).
    pub validation_demos: usize,
    /// Expert noise: standard deviation of each subtask's aim.
    pub noise_aim: f32,
    /// Expert noise: standard deviation added to each motion component.
    pub noise_jitter: f32,
    /// Environment steps between two chunks: the actions a client executes
    /// from each chunk, and the spacing of the latent history and of the
    /// foresight frames.
    pub stride: usize,
    /// Probability that the router is shown the previous subtask as the one
    /// in force (a stale subtask, `<TR>` = 1) away from annotated transitions.
    pub p_stale_subtask: f64,
    /// Probability that the DiTs are conditioned on the task instead of the
    /// subtask, as when text reasoning is off ("w/o T.R.").
    pub p_task_as_subtask: f64,
    /// Probability that a row's ActionDiT sees the foresight.
    pub p_foresight: f64,
    /// Frames from a chunk boundary t whose annotated fine-manipulation
    /// labels make its `<VR>` label: 1 if any of frames t..t+window is
    /// fine. When absent, the stride (the chunk's executed actions): at the
    /// served stride of 4 that labels 47% of demonstration chunks, at 1
    /// (the boundary frame alone) 28% (docs/training.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub visual_window: Option<usize>,
}

/// An AdamW schedule: linear warm-up, then cosine decay to `min_lr`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    /// Optimizer steps.
    pub steps: usize,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Final learning rate.
    pub min_lr: f64,
    /// Warm-up steps.
    pub warmup: usize,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Gradient norm clip.
    pub grad_clip: f64,
    /// Validation every this many steps (and at the end).
    pub eval_every: usize,
}

impl Schedule {
    /// Learning rate at optimizer step `step` (0-based).
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.steps.saturating_sub(self.warmup).max(1) as f64;
        let p = ((step - self.warmup) as f64 / span).min(1.0);
        self.min_lr + 0.5 * (self.lr - self.min_lr) * (1.0 + (std::f64::consts::PI * p).cos())
    }

    fn check(&self, stage: &str) -> Result<(), TrainError> {
        let bad =
            |field: &str, why: &str| Err(TrainError::Config(format!("{stage}.{field}: {why}")));
        if self.steps == 0 {
            return bad("steps", "must be at least 1");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", "must be positive");
        }
        if !(self.min_lr >= 0.0 && self.min_lr <= self.lr) {
            return bad("min_lr", "must be in [0, lr]");
        }
        if self.eval_every == 0 {
            return bad("eval_every", "must be at least 1");
        }
        if self.grad_clip.is_nan() || self.grad_clip <= 0.0 {
            return bad("grad_clip", "must be positive");
        }
        Ok(())
    }
}

/// Stage 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Config {
    /// Optimizer schedule.
    #[serde(flatten)]
    pub schedule: Schedule,
    /// λ of the router BCE terms.
    pub bce_weight: f64,
    /// Weight of the image reconstruction.
    pub reconstruction_weight: f64,
    /// Weight of the latent-scale penalty.
    pub latent_scale_weight: f64,
    /// Flow-matching draws per sample for the ActionDiT, on one context
    /// (`Stage1Weights::action_draws`); 1 when absent.
    #[serde(default = "one")]
    pub action_draws: usize,
}

impl Stage1Config {
    /// The loss weights of a stage-1 step: every term on (the DAgger
    /// rounds' demonstration batches train with these too).
    pub fn weights(&self) -> Stage1Weights {
        Stage1Weights {
            video_fm: 1.0,
            action_fm: 1.0,
            bce_text: self.bce_weight,
            bce_visual: self.bce_weight,
            reconstruction: self.reconstruction_weight,
            latent_scale: self.latent_scale_weight,
            action_draws: self.action_draws,
        }
    }
}

fn one() -> usize {
    1
}

/// Stage 2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Config {
    /// Optimizer schedule.
    #[serde(flatten)]
    pub schedule: Schedule,
    /// Frames after an annotated transition that count as its segment.
    pub transition_window: usize,
    /// Probability that a training sample's objects are renamed, in its
    /// task and its target alike, with colour and shape words drawn from
    /// the vocabulary (never the unseen pair's names): the target can then
    /// only be written by copying the names from the instruction
    /// ([`crate::rename`] says why). Validation is never renamed. 0 when
    /// absent.
    #[serde(default)]
    pub rename_objects: f64,
}

impl DaggerConfig {
    /// `modes`, parsed (an unknown name is an error naming the field).
    pub fn session_modes(&self) -> Result<Vec<adawam_models::ReasoningMode>, TrainError> {
        self.modes
            .iter()
            .map(|m| {
                m.parse()
                    .map_err(|e: String| TrainError::Config(format!("dagger.modes: {e}")))
            })
            .collect()
    }
}

impl TrainConfig {
    /// Parses and checks TOML text.
    pub fn from_toml(text: &str) -> Result<Self, TrainError> {
        // The field's path leads the message of a bad value (the TOML
        // error's own text points at its line).
        let de = toml::Deserializer::parse(text).map_err(|e| TrainError::Config(e.to_string()))?;
        let c: TrainConfig = serde_path_to_error::deserialize(de)
            .map_err(|e| TrainError::Config(format!("{}: {}", e.path(), e.inner())))?;
        c.check()?;
        Ok(c)
    }

    /// Reads and checks a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::from_toml(&text)
    }

    /// The TOML text of this config.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    fn check(&self) -> Result<(), TrainError> {
        let bad = |f: &str, why: &str| Err(TrainError::Config(format!("{f}: {why}")));
        if self.stage1.action_draws == 0 {
            return bad("stage1.action_draws", "must be at least 1");
        }
        if let Some(s) = &self.serve {
            noise_scale("serve.action_noise_scale", s.action_noise_scale)?;
        }
        let d = &self.data;
        if d.demos == 0 {
            return bad("data.demos", "must be at least 1");
        }
        if d.validation_demos == 0 {
            return bad("data.validation_demos", "must be at least 1");
        }
        if d.stride == 0 {
            return bad("data.stride", "must be at least 1");
        }
        probabilities(
            "data",
            &[
                ("p_stale_subtask", d.p_stale_subtask),
                ("p_task_as_subtask", d.p_task_as_subtask),
                ("p_foresight", d.p_foresight),
            ],
        )?;
        probabilities("stage2", &[("rename_objects", self.stage2.rename_objects)])?;
        if d.visual_window == Some(0) {
            return bad("data.visual_window", "must be at least 1 frame");
        }
        if !(d.noise_aim >= 0.0 && d.noise_jitter >= 0.0) {
            return bad("data.noise_aim", "noise must be non-negative");
        }
        self.stage1.schedule.check("stage1")?;
        self.stage2.schedule.check("stage2")?;
        if let Some(r) = &self.refit_visual {
            r.schedule.check("refit_visual")?;
            if r.visual_window == 0 {
                return bad("refit_visual.visual_window", "must be at least 1 frame");
            }
            if r.schedule.weight_decay != 0.0 {
                return bad(
                    "refit_visual.weight_decay",
                    "must be 0: decay would move the <TR> row the refit must keep",
                );
            }
        }
        if let Some(a) = &self.action_prefix {
            a.check("action_prefix")?;
            if let Some(p) = a.polished() {
                p.check("action_prefix.polish")?;
            }
        }
        if let Some(g) = &self.dagger {
            if g.rounds == 0 {
                return bad(
                    "dagger.rounds",
                    "must be at least 1 (or leave [dagger] out)",
                );
            }
            if g.episodes == 0 {
                return bad("dagger.episodes", "must be at least 1");
            }
            if g.rollout_batch == 0 {
                return bad("dagger.rollout_batch", "must be at least 1");
            }
            if g.stride == 0 {
                return bad("dagger.stride", "must be at least 1");
            }
            if g.modes.is_empty() {
                return bad("dagger.modes", "name at least one session mode");
            }
            g.session_modes()?;
            probabilities("dagger", &[("demo_fraction", g.demo_fraction)])?;
            if g.demo_fraction == 1.0 {
                return bad(
                    "dagger.demo_fraction",
                    "1 would never train on the aggregate; leave [dagger] out instead",
                );
            }
            g.schedule.check("dagger")?;
        }
        Ok(())
    }
}

/// The committed `training/tiny.toml`, parsed: for unit tests.
#[cfg(test)]
pub(crate) fn tiny() -> TrainConfig {
    TrainConfig::from_toml(include_str!("../tiny.toml")).expect("training/tiny.toml parses")
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: &str = include_str!("../tiny.toml");

    #[test]
    fn the_default_config_parses_and_round_trips() {
        let c = TrainConfig::from_toml(TINY).unwrap();
        assert_eq!(TrainConfig::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn the_polish_pass_is_the_section_with_its_own_fields() {
        let c = TrainConfig::from_toml(TINY).unwrap();
        let a = c.action_prefix.as_ref().unwrap();
        let p = a.polished().unwrap();
        let polish = a.polish.as_ref().unwrap();
        assert_eq!(p.polish, None);
        assert_eq!(
            (p.p_given, &p.rollout_delays, p.rounds, p.demo_fraction),
            (
                polish.p_given,
                &polish.rollout_delays,
                polish.rounds,
                polish.demo_fraction
            )
        );
        assert_eq!(p.schedule, polish.schedule);
        assert_ne!(p.schedule, a.schedule);
        // The rest is the section's.
        assert_eq!(
            (p.max_delay, p.prefix_summary, p.episodes),
            (a.max_delay, a.prefix_summary, a.episodes)
        );
        let plain = ActionPrefixConfig {
            polish: None,
            ..a.clone()
        };
        assert_eq!(plain.polished(), None);
    }

    #[test]
    fn errors_name_the_field() {
        let bad = TINY.replace("p_foresight = 0.5", "p_foresight = 1.5");
        let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
        assert!(e.contains("data.p_foresight"), "{e}");
        let bad = TINY.replace("p_foresight = 0.5", "p_foresight = 0.5\nvisual_window = 0");
        let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
        assert!(e.contains("data.visual_window"), "{e}");
        let bad = TINY.replace(
            "visual_window = 1\nsteps = 1500",
            "visual_window = 1\nsteps = 0",
        );
        let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
        assert!(e.contains("refit_visual.steps"), "{e}");
        let bad = TINY.replace(
            "visual_window = 1\nsteps = 1500",
            "visual_window = 0\nsteps = 1500",
        );
        let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
        assert!(e.contains("refit_visual.visual_window"), "{e}");
        let bad = TINY.replace("weight_decay = 0.0", "weight_decay = 0.01");
        let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
        assert!(e.contains("refit_visual.weight_decay"), "{e}");
        for (from, to, field) in [
            ("max_delay = 8", "max_delay = 0", "action_prefix.max_delay"),
            ("p_given = 0.5", "p_given = 1.5", "action_prefix.p_given"),
            (
                "rollout_delays = [",
                "rollout_delays = [9, ",
                "action_prefix.rollout_delays",
            ),
            (
                "rollout_delays = [2, 4, 6, 0, 3, 5, 2, 4, 6, 1, 7, 8]",
                "rollout_delays = []",
                "action_prefix.rollout_delays",
            ),
            (
                "max_delay = 8",
                "max_delay = 8\ntrain_delay = 2",
                "train_delay",
            ),
            (
                "prefix_summary = true",
                "prefix_summary = 1",
                "action_prefix.prefix_summary",
            ),
            // [action_prefix.polish]: its own fields, and none other.
            (
                "p_given = 0.3",
                "p_given = 1.3",
                "action_prefix.polish.p_given",
            ),
            (
                "rollout_delays = [0, 4, 0, 6, 0, 2]",
                "rollout_delays = [0, 9]",
                "action_prefix.polish.rollout_delays",
            ),
            (
                "rounds = 4\n",
                "rounds = 0\n",
                "action_prefix.polish.rounds",
            ),
            (
                "demo_fraction = 0.4",
                "demo_fraction = 1.4",
                "action_prefix.polish.demo_fraction",
            ),
            ("p_given = 0.3", "p_given = 0.3\nmax_delay = 4", "max_delay"),
            // The rollouts' noise scale: a finite number >= 0, in each pass.
            (
                "max_delay = 8",
                "max_delay = 8\nrollout_noise_scale = -1",
                "action_prefix.rollout_noise_scale",
            ),
            (
                "p_given = 0.3",
                "p_given = 0.3\nrollout_noise_scale = inf",
                "action_prefix.polish.rollout_noise_scale",
            ),
            // The rounds' flow-matching draws: at least 1, in each pass.
            (
                "max_delay = 8",
                "max_delay = 8\naction_draws = 0",
                "action_prefix.action_draws",
            ),
            (
                "p_given = 0.3",
                "p_given = 0.3\naction_draws = 0",
                "action_prefix.polish.action_draws",
            ),
        ] {
            let bad = TINY.replace(from, to);
            assert_ne!(bad, TINY, "{from}");
            let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let bad = TINY.replace("rename_objects = 0.5", "rename_objects = -0.1");
        let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
        assert!(e.contains("stage2.rename_objects"), "{e}");
        // [serve]: a scale that is not a finite number >= 0, an unknown key.
        let served = TrainConfig::from_toml(TINY).unwrap().serve;
        assert!(served.is_some_and(|s| s.action_noise_scale < 1.0));
        for (to, field) in [
            ("action_noise_scale = -0.5", "serve.action_noise_scale"),
            ("action_noise_scale = nan", "serve.action_noise_scale"),
            ("temperature = 0.5", "temperature"),
        ] {
            let bad = TINY.replace("action_noise_scale = 0.25", to);
            assert_ne!(bad, TINY, "{to}");
            let e = TrainConfig::from_toml(&bad).unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let unknown = TINY.replace("[stage2]", "[stage2]\nlearning_rate = 1");
        let e = TrainConfig::from_toml(&unknown).unwrap_err().to_string();
        assert!(e.contains("learning_rate"), "{e}");
    }

    #[test]
    fn the_polish_pass_takes_its_own_noise_scale_and_draws_or_the_sections() {
        let mut a = TrainConfig::from_toml(TINY).unwrap().action_prefix.unwrap();
        let both = |a: &ActionPrefixConfig| {
            let p = a.polished().unwrap();
            (p.rollout_noise_scale, p.action_draws)
        };
        let p = a.polish.as_mut().unwrap();
        (p.rollout_noise_scale, p.action_draws) = (None, None);
        (a.rollout_noise_scale, a.action_draws) = (None, None);
        assert_eq!(both(&a), (None, None));
        (a.rollout_noise_scale, a.action_draws) = (Some(0.5), Some(2));
        assert_eq!(both(&a), (Some(0.5), Some(2)));
        let p = a.polish.as_mut().unwrap();
        (p.rollout_noise_scale, p.action_draws) = (Some(0.25), Some(4));
        assert_eq!(both(&a), (Some(0.25), Some(4)));
    }

    #[test]
    fn a_bad_dagger_section_is_refused_naming_the_field() {
        let c = TrainConfig::from_toml(TINY).unwrap();
        let Some(g) = &c.dagger else {
            panic!("tiny.toml runs DAgger rounds");
        };
        assert!(g.rounds >= 1);
        for (from, to, field) in [
            ("modes = [", "modes = [\"sometimes\", ", "dagger.modes"),
            (
                "demo_fraction = ",
                "demo_fraction = 1",
                "dagger.demo_fraction",
            ),
            ("rounds = ", "rounds = 0", "dagger.rounds"),
            (
                "rollout_batch = ",
                "rollout_batch = 0",
                "dagger.rollout_batch",
            ),
            ("stride = ", "stride = 0", "dagger.stride"),
        ] {
            let at = TINY.find("[dagger]").unwrap();
            let (head, tail) = TINY.split_at(at);
            let line_start = tail.find(from).unwrap();
            let line_end = line_start + tail[line_start..].find('\n').unwrap();
            let replaced = if from.ends_with('[') {
                tail.replacen(from, to, 1)
            } else {
                format!("{}{}{}", &tail[..line_start], to, &tail[line_end..])
            };
            let e = TrainConfig::from_toml(&format!("{head}{replaced}"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let unknown = TINY.replace("[dagger]", "[dagger]\nbeta = 0.5");
        let e = TrainConfig::from_toml(&unknown).unwrap_err().to_string();
        assert!(e.contains("beta"), "{e}");
    }

    #[test]
    fn warmup_then_cosine() {
        let s = TrainConfig::from_toml(TINY).unwrap().stage1.schedule;
        assert!(s.lr_at(0) < s.lr);
        assert!((s.lr_at(s.warmup) - s.lr).abs() < 1e-12);
        assert!((s.lr_at(s.steps) - s.min_lr).abs() < 1e-9);
        assert!(s.lr_at(s.warmup + 10) > s.lr_at(s.steps - 10));
    }
}
