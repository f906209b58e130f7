//! Real-time chunking in the world: three ways of executing chunks, under a
//! simulated inference delay of `d` control steps (time is counted in
//! control ticks, so the run is deterministic whatever the machine):
//!
//! - **sync**: the robot waits `d` ticks for each chunk, then executes its
//!   first `stride` actions;
//! - **naive**: the next chunk is asked for when `stride` actions of the
//!   current one are executed; the robot goes on with the old chunk for the
//!   `d` ticks it takes and then switches to the new one at its action `d`
//!   (the first `d` are in the past);
//! - **rtc**: as naive, but the request carries the actions the robot will
//!   still execute (the prefix) and `d`, so the server guides the new chunk
//!   to agree with them (`adawam_models::realtime_chunking`).
//!
//! The robot side is the SDK's [`RealtimeChunker`]. Reported per execution
//! and delay ([`RealtimeSummary`]): success, the largest motion jump at a
//! chunk boundary (`max |Δa|` over the motion dimensions dx, dy, dz; the
//! gripper is a ±1 command whose flips are not jumps), the episode's length
//! in control ticks (pauses included), stalls, and how closely guided
//! chunks followed their prefix. The scripted expert's largest step-to-step
//! motion change on the same worlds is the reference.

use std::path::Path;

use adawam_client::{ActionChunk, Client, RealtimeChunker, RealtimeConfig, SessionConfig};
use adawam_plot::{line_chart, Corner, LineChart, Series};
use adawam_world::expert::{Expert, Noise};
use adawam_world::scene::{Event, Tolerances};
use adawam_world::task::Split;
use adawam_world::World;
use anyhow::Context as _;
use serde::{Deserialize, Serialize};

use crate::{observation, run_all, wilson, Plan, EVAL_SEED};

/// Action dimensions that move the gripper (dx, dy, dz).
pub const MOTION_DIMS: usize = 3;

/// How chunks are executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Execution {
    /// The robot waits for every chunk.
    Sync,
    /// Asynchronous, switching to the new chunk as it is.
    Naive,
    /// Asynchronous with real-time chunking.
    Rtc,
}

impl Execution {
    /// Every execution, in report order.
    pub const ALL: [Execution; 3] = [Execution::Sync, Execution::Naive, Execution::Rtc];

    /// Its name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Execution::Sync => "sync",
            Execution::Naive => "naive",
            Execution::Rtc => "rtc",
        }
    }

    /// Parses a name.
    pub fn parse(s: &str) -> anyhow::Result<Execution> {
        Execution::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| anyhow::anyhow!("--executions: `{s}` is not sync, naive or rtc"))
    }
}

/// What to run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RealtimePlan {
    /// Executions to compare.
    pub executions: Vec<Execution>,
    /// Simulated inference delays, in control ticks.
    pub delays: Vec<usize>,
    /// The rest, as for the variants: the session mode is the first of
    /// `variants`; `episodes` per execution and delay (seen split, seeds
    /// from [`EVAL_SEED`]: the same worlds for every cell); `stride`
    /// actions executed per chunk cycle.
    pub base: Plan,
}

impl RealtimePlan {
    /// The session mode.
    pub fn mode(&self) -> &str {
        self.base
            .variants
            .first()
            .map_or("adaptive", String::as_str)
    }
}

/// One episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RealtimeEpisode {
    /// How chunks were executed.
    pub execution: Execution,
    /// The simulated delay.
    pub delay: usize,
    /// World seed.
    pub seed: u64,
    /// Every subtask done.
    pub success: bool,
    /// Environment steps (actions executed).
    pub env_steps: usize,
    /// Control ticks, pauses and stalls included.
    pub ticks: usize,
    /// Chunks.
    pub chunks: usize,
    /// Ticks the robot had no action (late chunks; the sync pauses are not stalls).
    pub stalls: usize,
    /// The largest motion jump at a chunk boundary.
    pub max_boundary_jump: f32,
    /// Mean over guided chunks of their `delay_max_error` (0 when none).
    pub prefix_delay_max_error: f32,
    /// Subtasks done, in order.
    #[serde(default)]
    pub subtasks_done: usize,
    /// Subtasks of the task.
    #[serde(default)]
    pub subtasks: usize,
    /// Times the gripper closed on nothing (outside the grasp tolerance).
    #[serde(default)]
    pub missed_grasps: usize,
    /// Times an object was released outside every receptacle.
    #[serde(default)]
    pub drops: usize,
}

/// One execution at one delay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RealtimeSummary {
    /// How chunks were executed.
    pub execution: Execution,
    /// The simulated delay.
    pub delay: usize,
    /// Episodes.
    pub episodes: usize,
    /// Success rate.
    pub success_rate: f64,
    /// Its Wilson 95% interval.
    pub success_ci95: (f64, f64),
    /// Median over episodes of the largest boundary jump.
    pub boundary_jump_median: f64,
    /// The largest boundary jump of any episode.
    pub boundary_jump_max: f64,
    /// Mean control ticks per episode.
    pub ticks_mean: f64,
    /// Mean stalled ticks per episode.
    pub stalls_mean: f64,
    /// Mean prefix-following error over the delay (rtc only).
    pub prefix_delay_max_error: f64,
    /// Mean fraction of each episode's subtasks done.
    #[serde(default)]
    pub subtasks_done_fraction: f64,
    /// Mean missed grasps per episode.
    #[serde(default)]
    pub missed_grasps_mean: f64,
    /// Mean drops per episode.
    #[serde(default)]
    pub drops_mean: f64,
}

fn jump(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .take(MOTION_DIMS)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The scripted expert's largest step-to-step motion change on world
/// `seed`: the smoothness a policy's boundaries are compared with.
pub fn expert_max_jump(seed: u64, tolerances: Tolerances) -> f32 {
    let mut world = World::with_tolerances(seed, Split::Seen, tolerances);
    let mut expert = Expert::new(seed, Noise::default());
    let mut last: Option<[f32; 7]> = None;
    let mut max = 0.0f32;
    while !world.finished() {
        let a = expert.act(&world);
        if let Some(p) = last {
            max = max.max(jump(&p, &a));
        }
        world.step(&a);
        last = Some(a);
    }
    max
}

/// The world's failure events of one episode.
#[derive(Default)]
struct Events {
    missed_grasps: usize,
    drops: usize,
}

impl Events {
    fn count(&mut self, e: Event) {
        match e {
            Event::MissedGrasp => self.missed_grasps += 1,
            Event::Dropped(_) => self.drops += 1,
            _ => {}
        }
    }
}

struct Boundaries {
    last: Option<Vec<f32>>,
    pending: bool,
    max: f32,
}

impl Boundaries {
    fn executed(&mut self, a: &[f32]) {
        if self.pending {
            if let Some(p) = &self.last {
                self.max = self.max.max(jump(p, a));
            }
            self.pending = false;
        }
        self.last = Some(a.to_vec());
    }
}

/// Runs one episode of world `seed` with `execution` at `delay`.
pub async fn run_episode(
    client: &Client,
    execution: Execution,
    delay: usize,
    seed: u64,
    plan: &RealtimePlan,
) -> anyhow::Result<RealtimeEpisode> {
    let mut world = World::with_tolerances(seed, Split::Seen, plan.base.tolerances);
    let session = client
        .create_session(SessionConfig {
            task: world.instruction(),
            mode: plan.mode().to_string(),
            seed,
        })
        .await
        .with_context(|| format!("creating a session for world {seed}"))?;
    let what = |chunks: usize| {
        format!(
            "{}, delay {delay}, world {seed}, chunk {chunks}",
            execution.name()
        )
    };
    let mut b = Boundaries {
        last: None,
        pending: false,
        max: 0.0,
    };
    let (mut ticks, mut chunks, mut stalls) = (0usize, 0usize, 0usize);
    let mut events = Events::default();
    let mut follow: Vec<f32> = Vec::new();
    match execution {
        Execution::Sync => {
            while !world.finished() {
                let chunk = session
                    .act(&observation(&world, plan.base.image_size))
                    .await
                    .with_context(|| what(chunks))?;
                chunks += 1;
                ticks += delay;
                b.pending = true;
                for j in 0..plan.base.stride.min(chunk.horizon) {
                    let a = chunk.action(j);
                    b.executed(a);
                    events.count(world.step(a));
                    ticks += 1;
                    if world.finished() {
                        break;
                    }
                }
            }
        }
        Execution::Naive | Execution::Rtc => {
            // The first chunk: the robot waits for it, as in every execution.
            let first = session
                .act(&observation(&world, plan.base.image_size))
                .await
                .with_context(|| what(0))?;
            chunks += 1;
            ticks += delay;
            let mut c = RealtimeChunker::new(RealtimeConfig {
                request_when_left: first.horizon.saturating_sub(plan.base.stride),
                guided: execution == Execution::Rtc,
                initial_delay: delay,
                delay_window: 5,
            });
            c.receive(&first);
            // The chunk in flight and the ticks until it arrives.
            let mut inflight: Option<(ActionChunk, usize)> = None;
            while !world.finished() {
                if inflight.as_ref().is_some_and(|(_, n)| *n == 0) {
                    if let Some((chunk, _)) = inflight.take() {
                        c.receive(&chunk);
                        b.pending = true;
                    }
                }
                if c.wants_chunk() {
                    let mut obs = observation(&world, plan.base.image_size);
                    obs.prefix = c.request();
                    let chunk = session.act(&obs).await.with_context(|| what(chunks))?;
                    chunks += 1;
                    if let Some(f) = chunk.prefix_follow {
                        follow.push(f.delay_max_error);
                    }
                    if delay == 0 {
                        c.receive(&chunk);
                        b.pending = true;
                    } else {
                        inflight = Some((chunk, delay));
                    }
                }
                match c.next_action() {
                    Some(a) => {
                        b.executed(&a);
                        events.count(world.step(&a));
                    }
                    None => stalls += 1,
                }
                ticks += 1;
                if let Some((_, n)) = &mut inflight {
                    *n -= 1;
                }
            }
        }
    }
    session.close().await.ok();
    Ok(RealtimeEpisode {
        execution,
        delay,
        seed,
        success: world.success(),
        env_steps: world.steps,
        ticks,
        chunks,
        stalls,
        max_boundary_jump: b.max,
        prefix_delay_max_error: if follow.is_empty() {
            0.0
        } else {
            follow.iter().sum::<f32>() / follow.len() as f32
        },
        subtasks_done: world.done,
        subtasks: world.subtasks.len(),
        missed_grasps: events.missed_grasps,
        drops: events.drops,
    })
}

/// Runs the plan against the server `client` talks to.
pub async fn run(
    client: &Client,
    plan: &RealtimePlan,
    progress: impl FnMut(usize, usize),
) -> anyhow::Result<Vec<RealtimeEpisode>> {
    let mut jobs = Vec::new();
    for &e in &plan.executions {
        for &d in &plan.delays {
            for i in 0..plan.base.episodes as u64 {
                jobs.push((e, d, EVAL_SEED + i));
            }
        }
    }
    run_all(
        jobs,
        plan.base.concurrency,
        |(e, d, seed)| async move { run_episode(client, e, d, seed, plan).await },
        progress,
    )
    .await
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// One summary per (execution, delay), in the plan's order.
pub fn summarize(results: &[RealtimeEpisode], plan: &RealtimePlan) -> Vec<RealtimeSummary> {
    let mut out = Vec::new();
    for &e in &plan.executions {
        for &d in &plan.delays {
            let rs: Vec<&RealtimeEpisode> = results
                .iter()
                .filter(|r| r.execution == e && r.delay == d)
                .collect();
            if rs.is_empty() {
                continue;
            }
            let n = rs.len();
            let k = rs.iter().filter(|r| r.success).count();
            let mean = |f: &dyn Fn(&RealtimeEpisode) -> f64| {
                rs.iter().map(|r| f(r)).sum::<f64>() / n as f64
            };
            out.push(RealtimeSummary {
                execution: e,
                delay: d,
                episodes: n,
                success_rate: k as f64 / n as f64,
                success_ci95: wilson(k, n),
                boundary_jump_median: median(
                    rs.iter().map(|r| f64::from(r.max_boundary_jump)).collect(),
                ),
                boundary_jump_max: rs
                    .iter()
                    .map(|r| f64::from(r.max_boundary_jump))
                    .fold(0.0, f64::max),
                ticks_mean: mean(&|r| r.ticks as f64),
                stalls_mean: mean(&|r| r.stalls as f64),
                prefix_delay_max_error: mean(&|r| f64::from(r.prefix_delay_max_error)),
                subtasks_done_fraction: mean(&|r| {
                    r.subtasks_done as f64 / r.subtasks.max(1) as f64
                }),
                missed_grasps_mean: mean(&|r| r.missed_grasps as f64),
                drops_mean: mean(&|r| r.drops as f64),
            });
        }
    }
    out
}

/// The summaries as a markdown table, with the expert's reference.
pub fn markdown(summaries: &[RealtimeSummary], expert_median: f64, expert_max: f64) -> String {
    let mut s = String::from(
        "| execution | delay d | episodes | success | 95% CI | subtasks done | missed grasps/episode | drops/episode | boundary max \\|Δa\\| (median / max) | ticks/episode | stalls/episode | prefix error over d |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for m in summaries {
        s.push_str(&format!(
            "| {} | {} | {} | {:.1}% | {:.1}–{:.1}% | {:.0}% | {:.2} | {:.2} | {:.4} / {:.4} | {:.1} | {:.2} | {} |\n",
            m.execution.name(),
            m.delay,
            m.episodes,
            100.0 * m.success_rate,
            100.0 * m.success_ci95.0,
            100.0 * m.success_ci95.1,
            100.0 * m.subtasks_done_fraction,
            m.missed_grasps_mean,
            m.drops_mean,
            m.boundary_jump_median,
            m.boundary_jump_max,
            m.ticks_mean,
            m.stalls_mean,
            if m.execution == Execution::Rtc {
                format!("{:.4}", m.prefix_delay_max_error)
            } else {
                "–".into()
            },
        ));
    }
    s.push_str(&format!(
        "\nThe scripted expert's largest step-to-step motion change on the same worlds: median {expert_median:.4}, max {expert_max:.4}.\n"
    ));
    s
}

/// Writes `realtime.json`, `realtime.md` and the plots `realtime-success.png`,
/// `realtime-jump.png` and `realtime-ticks.png` into `dir`.
pub fn write(
    dir: &Path,
    plan: &RealtimePlan,
    results: &[RealtimeEpisode],
) -> anyhow::Result<String> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let summaries = summarize(results, plan);
    let expert: Vec<f64> = (0..plan.base.episodes as u64)
        .map(|i| f64::from(expert_max_jump(EVAL_SEED + i, plan.base.tolerances)))
        .collect();
    let expert_max = expert.iter().copied().fold(0.0, f64::max);
    let expert_median = median(expert);
    std::fs::write(
        dir.join("realtime.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "plan": plan,
            "summary": summaries,
            "expert_max_jump": {"median": expert_median, "max": expert_max},
            "episodes": results,
        }))?,
    )?;
    let md = markdown(&summaries, expert_median, expert_max);
    std::fs::write(dir.join("realtime.md"), &md)?;
    let lines = |f: fn(&RealtimeSummary) -> f64| -> Vec<Series> {
        plan.executions
            .iter()
            .map(|&e| Series {
                name: e.name().into(),
                points: summaries
                    .iter()
                    .filter(|s| s.execution == e)
                    .map(|s| (s.delay as f64, f(s)))
                    .collect(),
            })
            .collect()
    };
    let chart = |file: &str, title: &str, y: &str, series: Vec<Series>| {
        line_chart(
            &dir.join(file),
            &LineChart {
                title: title.into(),
                x_label: "inference delay d (control steps)".into(),
                y_label: y.into(),
                log_y: false,
                series,
                legend: Corner::UpperRight,
            },
        )
    };
    chart(
        "realtime-success.png",
        &format!("Success ({} episodes per point)", plan.base.episodes),
        "success rate (%)",
        lines(|s| 100.0 * s.success_rate),
    )?;
    let mut jumps = lines(|s| s.boundary_jump_median);
    jumps.push(Series {
        name: "expert (largest step change)".into(),
        points: plan
            .delays
            .iter()
            .map(|&d| (d as f64, expert_median))
            .collect(),
    });
    chart(
        "realtime-jump.png",
        "Largest motion jump at a chunk boundary (median over episodes)",
        "max |Δa| over dx, dy, dz",
        jumps,
    )?;
    chart(
        "realtime-ticks.png",
        "Episode length (control ticks, pauses included)",
        "ticks per episode",
        lines(|s| s.ticks_mean),
    )?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn executions_parse_by_name() {
        for e in Execution::ALL {
            assert_eq!(Execution::parse(e.name()).unwrap(), e);
        }
        assert!(Execution::parse("fast").is_err());
    }

    #[test]
    fn jumps_count_only_the_motion_dimensions() {
        assert_eq!(
            jump(
                &[0.0, 0.25, 0.0, 0.0, 0.0, 0.0, -1.0],
                &[0.0, 0.5, 0.0, 3.0, 0.0, 0.0, 1.0]
            ),
            0.25
        );
        let mut b = Boundaries {
            last: None,
            pending: true,
            max: 0.0,
        };
        b.executed(&[0.0, 0.0, 0.0]);
        b.executed(&[5.0, 0.0, 0.0]);
        assert_eq!(b.max, 0.0, "a change within a chunk is not a boundary");
        b.pending = true;
        b.executed(&[4.5, 0.0, 0.0]);
        assert_eq!(b.max, 0.5);
    }

    #[test]
    fn the_expert_moves_smoothly() {
        let j = expert_max_jump(EVAL_SEED, Tolerances::default());
        assert!(j > 0.0 && j.is_finite());
    }
}
