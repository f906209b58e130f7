//! `adawam-train`: runs the two-stage training of a config file into a model
//! directory (see the crate docs and docs/training.md).

use std::path::PathBuf;

use adawam_training::{Pass, PrefixPass};
use anyhow::Context as _;
use clap::Parser;

/// Train an AdaWAM model (stage 1, then stage 2) from a TOML config.
#[derive(Debug, Parser)]
#[command(name = "adawam-train", version)]
struct Args {
    /// The training config.
    #[arg(long, default_value = "training/tiny.toml")]
    config: PathBuf,
    /// The model directory to write (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Draw no progress bars.
    #[arg(long)]
    no_progress: bool,
    /// Do not train: fit the input-novelty reference of the trained model
    /// directory `--out` to the config's validation demonstrations and
    /// rewrite its config.json.
    #[arg(long)]
    fit_input_reference: bool,
    /// Skip stage 1 and load its weights from this model directory (a
    /// run's `checkpoints/stage1/`, or any model of the same backbone:
    /// every tensor but the text reasoner's, which keeps its
    /// initialization); stage 2 and the DAgger rounds run.
    #[arg(long, value_name = "DIR")]
    resume_stage1: Option<PathBuf>,
    /// Run only DAgger rounds FIRST to LAST of the config's (1-based,
    /// inclusive), e.g. `7-10` after `--resume-stage1` on a run that did
    /// `1-6`: each round rolls out on its own worlds; the aggregate starts
    /// empty (docs/training.md).
    #[arg(long, value_name = "FIRST-LAST", value_parser = round_range)]
    dagger_rounds: Option<std::ops::RangeInclusive<usize>>,
    /// With `--resume-stage1 DIR`: train the text reasoner alone on DIR's
    /// backbone (the stage 2 that follows the DAgger rounds, at
    /// `dagger.stride`; no round runs).
    #[arg(long, requires = "resume_stage1")]
    reasoner_only: bool,
    /// With `--resume-stage1 DIR`: refit only the router's `<VR>` logit
    /// (the `<VR>` row of `router.out`) to the labels of the config's
    /// `refit_visual.visual_window` on demonstrations, for its
    /// `[refit_visual]` schedule; every other tensor is DIR's.
    #[arg(long, requires = "resume_stage1", conflicts_with_all = ["reasoner_only", "dagger_rounds"])]
    refit_visual: bool,
    /// With `--resume-stage1 DIR`: train only the ActionDiT, on DIR's
    /// model, to condition on the actions a robot executes while the next
    /// chunk is computed (real-time chunking), for the config's
    /// `[action_prefix]` rounds; every other tensor is DIR's.
    #[arg(long, requires = "resume_stage1", conflicts_with_all = ["reasoner_only", "dagger_rounds", "refit_visual"])]
    action_prefix: bool,
    /// `--action-prefix` for the rounds of the config's
    /// `[action_prefix.polish]` pass, on a model that `--action-prefix`
    /// made (the last run of scripts/train-default.sh).
    #[arg(long, requires = "resume_stage1", conflicts_with_all = ["reasoner_only", "dagger_rounds", "refit_visual", "action_prefix"])]
    action_prefix_polish: bool,
}

impl Args {
    /// The partial run the flags ask for (clap lets at most one through).
    fn pass(&self) -> Option<Pass> {
        [
            (self.reasoner_only, Pass::ReasonerOnly),
            (self.refit_visual, Pass::RefitVisual),
            (self.action_prefix, Pass::ActionPrefix(PrefixPass::Section)),
            (
                self.action_prefix_polish,
                Pass::ActionPrefix(PrefixPass::Polish),
            ),
        ]
        .into_iter()
        .find_map(|(given, pass)| given.then_some(pass))
    }
}

/// Parses `FIRST-LAST` (or one round, `N`).
fn round_range(s: &str) -> Result<std::ops::RangeInclusive<usize>, String> {
    let (a, b) = s.split_once('-').unwrap_or((s, s));
    let n = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|e| format!("{v:?} is not a round number: {e}"))
    };
    Ok(n(a)?..=n(b)?)
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let cfg = adawam_training::TrainConfig::from_file(&args.config)
        .with_context(|| format!("reading {}", args.config.display()))?;
    if args.fit_input_reference {
        let r = adawam_training::fit_input_reference(&cfg, &args.out)
            .with_context(|| format!("fitting the input reference of {}", args.out.display()))?;
        println!(
            "input reference of {}: {} frames, novelty p99 {:.3}",
            args.out.display(),
            r.frames,
            r.novelty_p99
        );
        return Ok(());
    }
    let report = adawam_training::train(
        &cfg,
        &args.out,
        &adawam_training::TrainOptions {
            progress: !args.no_progress,
            resume_stage1: args.resume_stage1.clone(),
            dagger_rounds: args.dagger_rounds.clone(),
            pass: args.pass(),
        },
    )
    .with_context(|| format!("training into {}", args.out.display()))?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(flags: &[&str]) -> Result<Args, clap::Error> {
        let base = ["adawam-train", "--out", "o", "--resume-stage1", "m"];
        Args::try_parse_from(base.iter().chain(flags))
    }

    #[test]
    fn each_partial_run_flag_names_its_pass_and_no_two_go_together() {
        let flags = [
            ("--reasoner-only", Pass::ReasonerOnly),
            ("--refit-visual", Pass::RefitVisual),
            ("--action-prefix", Pass::ActionPrefix(PrefixPass::Section)),
            (
                "--action-prefix-polish",
                Pass::ActionPrefix(PrefixPass::Polish),
            ),
        ];
        assert_eq!(parse(&[]).unwrap().pass(), None);
        for (i, (flag, pass)) in flags.iter().enumerate() {
            assert_eq!(parse(&[flag]).unwrap().pass(), Some(*pass), "{flag}");
            assert_eq!(pass.flag(), *flag);
            for (other, _) in &flags[i + 1..] {
                let e = parse(&[flag, other]).err().map(|e| e.kind());
                assert_eq!(
                    e,
                    Some(clap::error::ErrorKind::ArgumentConflict),
                    "{flag} with {other}"
                );
            }
        }
    }
}
