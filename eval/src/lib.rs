//! # adawam-eval: closed-loop evaluation over the HTTP API
//!
//! A client program, like any simulator evaluator: it never loads the model.
//! For each reasoning variant (the session `mode`) and each split of
//! `adawam-world` (seen task combinations and the held-out unseen one), it
//! runs a fixed list of episodes: render the cameras, send the observation,
//! execute the first `stride` actions of the returned chunk, repeat until
//! the world reports success or runs out of steps.
//!
//! Reported per variant and split ([`Summary`]): the success rate (with a
//! Wilson 95% interval), the round-trip time per step and the server's
//! compute time per step, the episode duration (environment steps, chunks
//! and the summed inference time of its chunks) and the router fire rates.

pub mod realtime;

use std::path::Path;
use std::time::Instant;

use adawam_client::{Client, Image, Observation, SessionConfig};
use adawam_plot::{bar_chart, BarChart};
use adawam_world::scene::Tolerances;
use adawam_world::task::Split;
use adawam_world::World;
use anyhow::Context as _;
use serde::{Deserialize, Serialize};

/// The five variants of the paper's ablation, as session modes.
pub const VARIANTS: [&str; 5] = [
    "adaptive",
    "no_text_reasoning",
    "no_visual_reasoning",
    "always_visual",
    "action_only",
];

/// Human names of [`VARIANTS`], as the paper writes them.
pub fn variant_name(mode: &str) -> &str {
    match mode {
        "adaptive" => "AdaWAM (adaptive)",
        "no_text_reasoning" => "w/o T.R.",
        "no_visual_reasoning" => "w/o V.R.",
        "always_visual" => "always-visual",
        "action_only" => "action-only",
        other => other,
    }
}

/// First world seed of the evaluation episodes: disjoint from the training
/// (`0..demos`) and validation (`1_000_000..`) demonstrations.
pub const EVAL_SEED: u64 = 2_000_000;

/// What to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Session modes.
    pub variants: Vec<String>,
    /// Splits each variant runs on (both when absent).
    #[serde(default = "both_splits")]
    pub splits: Vec<Split>,
    /// Episodes per split (world seeds `EVAL_SEED..EVAL_SEED + episodes`).
    pub episodes: usize,
    /// Actions executed from each chunk.
    pub stride: usize,
    /// Camera resolution (the model's).
    pub image_size: usize,
    /// Episodes run at once (each its own session).
    pub concurrency: usize,
    /// How precise grasps and placements must be (the world's defaults
    /// unless the evaluation relaxes or tightens them).
    pub tolerances: Tolerances,
}

/// One episode's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Session mode.
    pub variant: String,
    /// `seen` or `unseen`.
    pub split: String,
    /// World seed.
    pub seed: u64,
    /// The task instruction.
    pub task: String,
    /// Every subtask done in order.
    pub success: bool,
    /// Subtasks done, of `subtasks`.
    pub subtasks_done: usize,
    /// Subtasks of the task.
    pub subtasks: usize,
    /// Environment steps taken.
    pub env_steps: usize,
    /// Chunks requested.
    pub chunks: usize,
    /// Round-trip time of each chunk, ms.
    pub latency_ms: Vec<f64>,
    /// Server compute time of each chunk, ms.
    pub compute_ms: Vec<f64>,
    /// Chunks whose `<TR>` fired.
    pub text_fired: usize,
    /// Chunks whose `<VR>` fired.
    pub visual_fired: usize,
    /// The subtasks the server reported, in order of change.
    pub subtask_trace: Vec<String>,
    /// The gripper's closest horizontal approach to the first subtask's
    /// target (the first object to pick) while that subtask was pending, in
    /// table units: a graded signal of how well the policy localizes. A
    /// grasp needs 0.03.
    #[serde(default)]
    pub first_target_closest: f64,
}

fn both_splits() -> Vec<Split> {
    vec![Split::Seen, Split::Unseen]
}

/// The split named `name` (`seen`, `unseen`: the names the records use).
pub fn parse_split(name: &str) -> Option<Split> {
    both_splits().into_iter().find(|&s| split_name(s) == name)
}

fn split_name(s: Split) -> &'static str {
    match s {
        Split::Seen => "seen",
        Split::Unseen => "unseen",
    }
}

/// The observation of `world`: both cameras at `size` x `size`, raw RGB, and the state.
pub fn observation(world: &World, size: usize) -> Observation {
    let o = world.observe(size);
    let raw = |data: Vec<u8>| Image::Raw {
        height: size,
        width: size,
        channels: 3,
        data,
    };
    Observation {
        images: vec![
            ("front".into(), raw(o.front)),
            ("wrist".into(), raw(o.wrist)),
        ],
        state: o.state,
        client_timestamp: None,
        prefix: None,
    }
}

/// Runs one episode of `seed` in `split` as a session of `variant`.
pub async fn run_episode(
    client: &Client,
    variant: &str,
    split: Split,
    seed: u64,
    plan: &Plan,
) -> anyhow::Result<EpisodeResult> {
    let mut world = World::with_tolerances(seed, split, plan.tolerances);
    let task = world.instruction();
    let session = client
        .create_session(SessionConfig {
            task: task.clone(),
            mode: variant.into(),
            seed,
        })
        .await
        .with_context(|| format!("creating a {variant} session for world {seed}"))?;
    let mut r = EpisodeResult {
        variant: variant.into(),
        split: split_name(split).into(),
        seed,
        task,
        success: false,
        subtasks_done: 0,
        subtasks: world.subtasks.len(),
        env_steps: 0,
        chunks: 0,
        latency_ms: Vec::new(),
        compute_ms: Vec::new(),
        text_fired: 0,
        visual_fired: 0,
        subtask_trace: Vec::new(),
        first_target_closest: f64::INFINITY,
    };
    let closest = |w: &World, r: &mut EpisodeResult| {
        if w.done == 0 {
            if let Some(d) = w.target_distance() {
                r.first_target_closest = r.first_target_closest.min(f64::from(d));
            }
        }
    };
    closest(&world, &mut r);
    while !world.finished() {
        let obs = observation(&world, plan.image_size);
        let t0 = Instant::now();
        let chunk = session
            .act(&obs)
            .await
            .with_context(|| format!("{variant}, world {seed}, chunk {}", r.chunks))?;
        r.latency_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        r.compute_ms.push(chunk.compute_ms);
        r.chunks += 1;
        r.text_fired += usize::from(chunk.router.text);
        r.visual_fired += usize::from(chunk.router.visual);
        if r.subtask_trace.last() != Some(&chunk.subtask) {
            r.subtask_trace.push(chunk.subtask.clone());
        }
        for j in 0..plan.stride.min(chunk.horizon) {
            world.step(chunk.action(j));
            closest(&world, &mut r);
            if world.finished() {
                break;
            }
        }
    }
    session.close().await.ok();
    r.success = world.success();
    r.subtasks_done = world.done;
    r.env_steps = world.steps;
    Ok(r)
}

/// Runs the whole plan against the server `client` talks to. `progress` is called
/// after each episode with (done, total).
pub async fn run(
    client: &Client,
    plan: &Plan,
    progress: impl FnMut(usize, usize),
) -> anyhow::Result<Vec<EpisodeResult>> {
    let mut jobs = Vec::new();
    for v in &plan.variants {
        for &split in &plan.splits {
            for i in 0..plan.episodes as u64 {
                jobs.push((v.clone(), split, EVAL_SEED + i));
            }
        }
    }
    run_all(
        jobs,
        plan.concurrency,
        |(v, split, seed)| async move { run_episode(client, &v, split, seed, plan).await },
        progress,
    )
    .await
}

/// Runs `episode` on every job, `concurrency` at a time, and returns the
/// results in the jobs' order; `progress(done, total)` after each.
pub async fn run_all<J, R, Fut>(
    jobs: Vec<J>,
    concurrency: usize,
    episode: impl Fn(J) -> Fut,
    mut progress: impl FnMut(usize, usize),
) -> anyhow::Result<Vec<R>>
where
    Fut: std::future::Future<Output = anyhow::Result<R>>,
{
    use futures::stream::{self, StreamExt, TryStreamExt};
    let total = jobs.len();
    let mut out = Vec::with_capacity(total);
    let mut results = stream::iter(jobs).map(episode).buffered(concurrency.max(1));
    while let Some(r) = results.try_next().await? {
        out.push(r);
        progress(out.len(), total);
    }
    Ok(out)
}

/// Aggregates of one variant on one split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Session mode.
    pub variant: String,
    /// `seen` or `unseen`.
    pub split: String,
    /// Episodes.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// Success rate.
    pub success_rate: f64,
    /// Wilson 95% interval of the success rate.
    pub success_ci95: (f64, f64),
    /// Mean fraction of subtasks done.
    pub subtask_progress: f64,
    /// Median over episodes of the closest approach to the first target
    /// ([`EpisodeResult::first_target_closest`]).
    pub first_target_closest_median: f64,
    /// Mean round-trip time per chunk, ms.
    pub step_latency_ms: f64,
    /// Mean server compute time per chunk, ms.
    pub step_compute_ms: f64,
    /// Mean environment steps per episode.
    pub episode_env_steps: f64,
    /// Mean chunks per episode.
    pub episode_chunks: f64,
    /// Mean summed round-trip time of an episode's chunks, s.
    pub episode_inference_s: f64,
    /// Fraction of chunks whose `<TR>` fired.
    pub text_fire_rate: f64,
    /// Fraction of chunks whose `<VR>` fired.
    pub visual_fire_rate: f64,
}

/// The Wilson score interval of `k` successes in `n` trials at 95%.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n, z) = (k as f64, n as f64, 1.96f64);
    let p = k / n;
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * ((p * (1.0 - p) / n) + z * z / (4.0 * n * n)).sqrt() / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

/// One [`Summary`] per (variant, split), in the plan's order.
pub fn summarize(results: &[EpisodeResult], variants: &[String]) -> Vec<Summary> {
    let mut out = Vec::new();
    for v in variants {
        for split in ["seen", "unseen"] {
            let rs: Vec<&EpisodeResult> = results
                .iter()
                .filter(|r| &r.variant == v && r.split == split)
                .collect();
            if rs.is_empty() {
                continue;
            }
            let n = rs.len();
            let k = rs.iter().filter(|r| r.success).count();
            let chunks: usize = rs.iter().map(|r| r.chunks).sum();
            let mean =
                |f: &dyn Fn(&EpisodeResult) -> f64| rs.iter().map(|r| f(r)).sum::<f64>() / n as f64;
            let per_chunk = |f: &dyn Fn(&EpisodeResult) -> f64| {
                rs.iter().map(|r| f(r)).sum::<f64>() / chunks.max(1) as f64
            };
            out.push(Summary {
                variant: v.clone(),
                split: split.into(),
                episodes: n,
                successes: k,
                success_rate: k as f64 / n as f64,
                success_ci95: wilson(k, n),
                subtask_progress: mean(&|r| r.subtasks_done as f64 / r.subtasks.max(1) as f64),
                first_target_closest_median: median(
                    rs.iter().map(|r| r.first_target_closest).collect(),
                ),
                step_latency_ms: per_chunk(&|r| r.latency_ms.iter().sum()),
                step_compute_ms: per_chunk(&|r| r.compute_ms.iter().sum()),
                episode_env_steps: mean(&|r| r.env_steps as f64),
                episode_chunks: mean(&|r| r.chunks as f64),
                episode_inference_s: mean(&|r| r.latency_ms.iter().sum::<f64>() / 1e3),
                text_fire_rate: per_chunk(&|r| r.text_fired as f64),
                visual_fire_rate: per_chunk(&|r| r.visual_fired as f64),
            });
        }
    }
    out
}

/// The median of `v` (the mean of the middle two for an even count).
fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// The results as a Markdown table.
pub fn markdown(summaries: &[Summary]) -> String {
    let mut s = String::from(
        "| variant | split | success | 95% CI | subtasks done | closest to 1st target (median) | ms/step (round trip) | ms/step (server compute) | env steps/episode | chunks/episode | inference s/episode | `<TR>` rate | `<VR>` rate |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for m in summaries {
        s.push_str(&format!(
            "| {} | {} | {}/{} ({:.0}%) | {:.0}–{:.0}% | {:.0}% | {:.3} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} |\n",
            variant_name(&m.variant),
            m.split,
            m.successes,
            m.episodes,
            100.0 * m.success_rate,
            100.0 * m.success_ci95.0,
            100.0 * m.success_ci95.1,
            100.0 * m.subtask_progress,
            m.first_target_closest_median,
            m.step_latency_ms,
            m.step_compute_ms,
            m.episode_env_steps,
            m.episode_chunks,
            m.episode_inference_s,
            m.text_fire_rate,
            m.visual_fire_rate
        ));
    }
    s
}

/// Writes `episodes.json`, `summary.json`, `results.md`, `success.png`,
/// `time.png` and `fire-rates.png` into `dir`.
pub fn write(dir: &Path, plan: &Plan, results: &[EpisodeResult]) -> anyhow::Result<Vec<Summary>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let summaries = summarize(results, &plan.variants);
    std::fs::write(
        dir.join("episodes.json"),
        serde_json::to_string_pretty(results)?,
    )?;
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&serde_json::json!({ "plan": plan, "summary": summaries }))?,
    )?;
    std::fs::write(dir.join("results.md"), markdown(&summaries))?;
    let cats: Vec<String> = plan
        .variants
        .iter()
        .map(|v| variant_name(v).to_string())
        .collect();
    let by = |split: &str, f: fn(&Summary) -> f64| -> Vec<f64> {
        plan.variants
            .iter()
            .map(|v| {
                summaries
                    .iter()
                    .find(|s| &s.variant == v && s.split == split)
                    .map(f)
                    .unwrap_or(0.0)
            })
            .collect()
    };
    bar_chart(
        &dir.join("success.png"),
        &BarChart {
            title: format!("Closed-loop success ({} episodes per split)", plan.episodes),
            y_label: "success rate (%)".into(),
            categories: cats.clone(),
            series: plan
                .splits
                .iter()
                .map(|&split| {
                    let name = match split {
                        Split::Seen => "seen combinations",
                        Split::Unseen => "unseen combination",
                    };
                    (
                        name.to_string(),
                        by(split_name(split), |s| 100.0 * s.success_rate),
                    )
                })
                .collect(),
        },
    )?;
    bar_chart(
        &dir.join("time.png"),
        &BarChart {
            title: "Inference time (seen and unseen episodes together)".into(),
            y_label: "ms per step  |  s per episode x 100".into(),
            categories: cats.clone(),
            series: vec![
                (
                    "ms per step (round trip)".into(),
                    pooled(&summaries, &plan.variants, |s| s.step_latency_ms),
                ),
                (
                    "ms per step (server compute)".into(),
                    pooled(&summaries, &plan.variants, |s| s.step_compute_ms),
                ),
                (
                    "inference s per episode x 100".into(),
                    pooled(&summaries, &plan.variants, |s| {
                        100.0 * s.episode_inference_s
                    }),
                ),
            ],
        },
    )?;
    bar_chart(
        &dir.join("fire-rates.png"),
        &BarChart {
            title: "Router fire rates (fraction of chunks)".into(),
            y_label: "fraction of chunks".into(),
            categories: cats,
            series: vec![
                (
                    "<TR>".into(),
                    pooled(&summaries, &plan.variants, |s| s.text_fire_rate),
                ),
                (
                    "<VR>".into(),
                    pooled(&summaries, &plan.variants, |s| s.visual_fire_rate),
                ),
            ],
        },
    )?;
    Ok(summaries)
}

/// The mean of `f` over a variant's splits, weighted by chunks.
fn pooled(summaries: &[Summary], variants: &[String], f: fn(&Summary) -> f64) -> Vec<f64> {
    variants
        .iter()
        .map(|v| {
            let rows: Vec<&Summary> = summaries.iter().filter(|s| &s.variant == v).collect();
            let w: f64 = rows
                .iter()
                .map(|s| s.episode_chunks * s.episodes as f64)
                .sum();
            if w == 0.0 {
                return 0.0;
            }
            rows.iter()
                .map(|s| f(s) * s.episode_chunks * s.episodes as f64)
                .sum::<f64>()
                / w
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(
        variant: &str,
        split: &str,
        success: bool,
        lat: &[f64],
        tr: usize,
        vr: usize,
    ) -> EpisodeResult {
        EpisodeResult {
            variant: variant.into(),
            split: split.into(),
            seed: 1,
            task: "t".into(),
            success,
            subtasks_done: usize::from(success) * 2,
            subtasks: 2,
            env_steps: lat.len() * 8,
            chunks: lat.len(),
            latency_ms: lat.to_vec(),
            compute_ms: lat.iter().map(|l| l / 2.0).collect(),
            text_fired: tr,
            visual_fired: vr,
            subtask_trace: vec![],
            first_target_closest: if success { 0.01 } else { 0.2 },
        }
    }

    #[test]
    fn wilson_interval_brackets_the_rate() {
        let (lo, hi) = wilson(8, 10);
        assert!(lo < 0.8 && hi > 0.8 && lo > 0.4 && hi < 1.0, "{lo} {hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
        assert_eq!(wilson(0, 5).0, 0.0);
    }

    #[test]
    fn summaries_weight_time_and_rates_by_chunks() {
        let rs = vec![
            ep("adaptive", "seen", true, &[10.0, 20.0], 1, 1),
            ep("adaptive", "seen", false, &[30.0, 30.0, 30.0, 30.0], 0, 3),
            ep("adaptive", "unseen", true, &[5.0], 1, 0),
        ];
        let s = summarize(&rs, &["adaptive".into()]);
        assert_eq!(s.len(), 2);
        let seen = &s[0];
        assert_eq!((seen.successes, seen.episodes), (1, 2));
        assert!((seen.step_latency_ms - 150.0 / 6.0).abs() < 1e-9);
        assert!((seen.visual_fire_rate - 4.0 / 6.0).abs() < 1e-9);
        assert!((seen.episode_inference_s - (0.03 + 0.12) / 2.0).abs() < 1e-9);
        assert!((seen.subtask_progress - 0.5).abs() < 1e-9);
        assert!((seen.first_target_closest_median - 0.105).abs() < 1e-9);
        let md = markdown(&s);
        assert!(
            md.contains("| AdaWAM (adaptive) | seen | 1/2 (50%) |"),
            "{md}"
        );
        assert_eq!(md.lines().count(), 4);
    }
}
