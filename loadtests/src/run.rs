//! The generator: N simulated robots against a running server, closed loop
//! (each robot waits for its chunk, executes it at its control rate, then
//! sends the next observation) or open loop (Poisson arrivals at a set rate,
//! each taken by an idle session). Bounded by a request count and a time.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use adawam_client::{Client, ClientError, Observation, SessionConfig};
use anyhow::{bail, Context};
use rand::SeedableRng;
use rand_distr::{Distribution, Exp};

use crate::openpi;
use crate::report::{self, Record};
use crate::workload::{self, Encoding, ModeShare};

/// The API the robots use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    /// `adawam.v1.PolicyService` over gRPC.
    Grpc,
    /// The HTTP JSON API.
    Http,
    /// The openpi WebSocket protocol (mode from the server's `--openpi-mode`).
    Openpi,
}

/// Arrival pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Pattern {
    /// Each robot waits for its chunk, executes it, then asks again.
    Closed,
    /// Poisson arrivals at `--rate`, each served by an idle session.
    Open,
}

/// `adawam-load run`.
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// API to drive.
    #[arg(long, value_enum, default_value = "grpc")]
    pub target: Target,
    /// Server address: http://127.0.0.1:50051 (grpc), http://127.0.0.1:8080 (http), ws://127.0.0.1:8000 (openpi).
    #[arg(long)]
    pub url: String,
    /// The server's HTTP base, to read /metrics before and after (server-side fire rates, batch sizes).
    #[arg(long)]
    pub metrics_url: Option<String>,
    /// Arrival pattern.
    #[arg(long, value_enum, default_value = "closed")]
    pub pattern: Pattern,
    /// Simulated robots (sessions).
    #[arg(long, default_value_t = 8)]
    pub sessions: usize,
    /// Closed loop: control rate at which a robot executes its actions (0 = ask again at once).
    #[arg(long, default_value_t = 0.0)]
    pub control_hz: f64,
    /// Closed loop: actions a robot executes from each chunk before it asks again.
    #[arg(long, default_value_t = 8)]
    pub execute_actions: usize,
    /// Open loop: arrivals per second.
    #[arg(long, default_value_t = 20.0)]
    pub rate: f64,
    /// Reasoning mode mix, MODE@WEIGHT, repeatable (e.g. --mode action_only@3 --mode forced:tr=0,vr=1@1).
    #[arg(long = "mode", value_parser = workload::parse_share, default_value = "adaptive")]
    pub modes: Vec<ModeShare>,
    /// What the mode mix divides: `session` gives each robot one mode;
    /// `request` gives each robot a session of every mode and spreads its
    /// own requests over them by the weights, so the share of chunks per
    /// mode is exact even where one mode is slower (a closed loop).
    #[arg(long, value_enum, default_value = "session")]
    pub mix: workload::MixBy,
    /// Task instruction of every session.
    #[arg(
        long,
        default_value = "put both the red cube and the blue cylinder in the basket"
    )]
    pub task: String,
    /// Side of the square camera images sent; a list (e.g. 64,224) gives
    /// session i the size i mod the list's length (the server resizes).
    #[arg(long = "image-size", value_delimiter = ',', default_value = "64")]
    pub image_sizes: Vec<usize>,
    /// Image encoding.
    #[arg(long, value_enum, default_value = "raw")]
    pub encoding: Encoding,
    /// Cameras to send.
    #[arg(long, value_delimiter = ',', default_value = "front,wrist")]
    pub cameras: Vec<String>,
    /// Proprio state length.
    #[arg(long, default_value_t = 8)]
    pub state_dim: usize,
    /// Stop after this many seconds of measurement.
    #[arg(long, default_value_t = 30.0)]
    pub duration_secs: f64,
    /// Stop after this many measured requests.
    #[arg(long, default_value_t = 20_000)]
    pub max_requests: usize,
    /// Unmeasured requests per session before the clock starts.
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// Client-side limit per request, ms.
    #[arg(long, default_value_t = 30_000)]
    pub timeout_ms: u64,
    /// Seed of the arrival process and the episodes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Folder for summary.json and the PNG plots.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Name of the run in reports and plots.
    #[arg(long, default_value = "run")]
    pub label: String,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// A robot's connection.
enum Robot {
    Sdk(adawam_client::Session),
    Openpi(openpi::Conn),
}

/// A simulated robot: one session per mode it uses, and the weighted
/// schedule that picks the session of its next request.
struct Member {
    sessions: Vec<(usize, Robot)>,
    schedule: workload::Schedule,
}

impl Member {
    /// The mode index and session of the next request.
    fn next(&mut self) -> (usize, &mut Robot) {
        let k = self.schedule.next();
        let (mode, robot) = &mut self.sessions[k];
        (*mode, robot)
    }

    async fn close(self) {
        for (_, r) in self.sessions {
            r.close().await;
        }
    }
}

struct Reply {
    text: bool,
    visual: bool,
    queue_ms: f64,
    compute_ms: f64,
}

fn code(e: &ClientError) -> String {
    e.code().to_string()
}

impl Robot {
    async fn step(&mut self, obs: &Observation, timeout: Duration) -> Result<Reply, String> {
        let fut = async {
            match self {
                Robot::Sdk(s) => s
                    .act(obs)
                    .await
                    .map(|c| Reply {
                        text: c.router.text,
                        visual: c.router.visual,
                        queue_ms: c.queue_ms,
                        compute_ms: c.compute_ms,
                    })
                    .map_err(|e| code(&e)),
                Robot::Openpi(c) => c
                    .step(obs)
                    .await
                    .map(|_| Reply {
                        text: false,
                        visual: false,
                        queue_ms: 0.0,
                        compute_ms: 0.0,
                    })
                    .map_err(|e| e.split(':').next().unwrap_or("ERROR").to_string()),
            }
        };
        match tokio::time::timeout(timeout, fut).await {
            Ok(r) => r,
            Err(_) => Err("CLIENT_TIMEOUT".into()),
        }
    }

    async fn close(self) {
        match self {
            Robot::Sdk(s) => {
                let _ = s.close().await;
            }
            Robot::Openpi(c) => c.close().await,
        }
    }
}

async fn connect(
    args: &RunArgs,
    client: Option<&Client>,
    mode: &str,
    seed: u64,
) -> anyhow::Result<Robot> {
    match (args.target, client) {
        (Target::Openpi, _) => Ok(Robot::Openpi(
            openpi::Conn::connect(&args.url, &args.task).await?,
        )),
        (_, Some(c)) => {
            let s = c
                .create_session(SessionConfig {
                    task: args.task.clone(),
                    mode: mode.to_string(),
                    seed,
                })
                .await
                .map_err(|e| anyhow::anyhow!("creating a session: {e}"))?;
            Ok(Robot::Sdk(s))
        }
        (_, None) => bail!("no client"),
    }
}

struct Shared {
    /// When the measured part of the run started.
    start: Instant,
    /// When it must stop at the latest.
    deadline: Instant,
    issued: AtomicUsize,
    stop: AtomicBool,
    records: Mutex<Vec<Record>>,
    max_requests: usize,
}

impl Shared {
    /// Claims one measured request; false once a bound is reached.
    fn claim(&self) -> bool {
        if self.stop.load(Ordering::Acquire) {
            return false;
        }
        if Instant::now() >= self.deadline
            || self.issued.fetch_add(1, Ordering::AcqRel) >= self.max_requests
        {
            self.stop.store(true, Ordering::Release);
            return false;
        }
        true
    }

    fn record(&self, r: Record) {
        if let Ok(mut v) = self.records.lock() {
            v.push(r);
        }
    }
}

fn record_of(at: Instant, t0: Instant, mode: usize, r: Result<Reply, String>) -> Record {
    let latency_ms = at.elapsed().as_secs_f64() * 1e3;
    let at_s = at.saturating_duration_since(t0).as_secs_f64();
    match r {
        Ok(rep) => Record {
            at_s,
            latency_ms,
            outcome: "OK".into(),
            mode,
            text: rep.text,
            visual: rep.visual,
            queue_ms: rep.queue_ms,
            compute_ms: rep.compute_ms,
        },
        Err(code) => Record {
            at_s,
            latency_ms,
            outcome: code,
            mode,
            text: false,
            visual: false,
            queue_ms: 0.0,
            compute_ms: 0.0,
        },
    }
}

/// Runs the load and returns the summary (and writes it when `--out` is set).
pub async fn run(args: RunArgs) -> anyhow::Result<report::Summary> {
    if args.sessions == 0 {
        bail!("--sessions must be at least 1");
    }
    if args.target == Target::Openpi && args.modes.len() > 1 {
        eprintln!("adawam-load: openpi sessions use the server's --openpi-mode; the --mode mix is ignored");
    }
    let client = match args.target {
        Target::Grpc => Some(
            Client::grpc(args.url.clone())
                .await
                .map_err(|e| anyhow::anyhow!("connecting to {}: {e}", args.url))?,
        ),
        Target::Http => Some(Client::http(args.url.clone())),
        Target::Openpi => None,
    };
    let per_request = args.mix == workload::MixBy::Request && args.target != Target::Openpi;
    let assignment = workload::assign_modes(&args.modes, args.sessions);
    let mut robots = Vec::with_capacity(args.sessions);
    for (i, &m) in assignment.iter().enumerate() {
        let seed = args.seed * 1000 + i as u64;
        // Per request: a session of every mode; per session: the assigned one.
        let modes: Vec<usize> = if per_request {
            (0..args.modes.len()).collect()
        } else {
            vec![m]
        };
        let mut sessions = Vec::with_capacity(modes.len());
        for &j in &modes {
            sessions.push((
                j,
                connect(&args, client.as_ref(), &args.modes[j].mode, seed).await?,
            ));
        }
        let weights: Vec<f64> = modes.iter().map(|&j| args.modes[j].weight).collect();
        let member = Member {
            sessions,
            // Robot i starts i steps into the schedule, so the fleet's modes
            // are mixed at every moment, not in lockstep.
            schedule: workload::Schedule::new(&weights, i),
        };
        robots.push(member);
    }
    if args.image_sizes.is_empty() || args.image_sizes.contains(&0) {
        bail!("--image-size: give one or more positive sizes");
    }
    let size_of = |i: usize| args.image_sizes[i % args.image_sizes.len()];
    let obs_of = |i: usize, t: u64| {
        workload::observation(
            &args.cameras,
            args.state_dim,
            size_of(i),
            args.encoding,
            i as u64,
            t,
        )
    };
    let timeout = Duration::from_millis(args.timeout_ms);
    // Warm-up, unmeasured.
    for (i, member) in robots.iter_mut().enumerate() {
        for (_, r) in member.sessions.iter_mut() {
            for t in 0..args.warmup {
                r.step(&obs_of(i, t as u64)?, timeout)
                    .await
                    .map_err(|e| anyhow::anyhow!("warm-up request failed: {e}"))?;
            }
        }
    }
    let before = match &args.metrics_url {
        Some(u) => Some(report::scrape(u).await?),
        None => None,
    };
    let shared = Arc::new(Shared {
        start: Instant::now(),
        deadline: Instant::now() + Duration::from_secs_f64(args.duration_secs),
        issued: AtomicUsize::new(0),
        stop: AtomicBool::new(false),
        records: Mutex::new(Vec::new()),
        max_requests: args.max_requests,
    });
    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(args.max_requests as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}",
        ) {
            b.set_style(style);
        }
        b.set_prefix(args.label.clone());
        b
    };
    let ticker = {
        let shared = Arc::clone(&shared);
        let bar = bar.clone();
        let limit = args.duration_secs;
        tokio::spawn(async move {
            while !shared.stop.load(Ordering::Acquire) {
                let (n, errs) = shared
                    .records
                    .lock()
                    .map(|v| (v.len(), v.iter().filter(|r| r.outcome != "OK").count()))
                    .unwrap_or((0, 0));
                bar.set_position(n as u64);
                let el = shared.start.elapsed().as_secs_f64();
                bar.set_message(format!("{el:.0}/{limit:.0} s, {errs} errors"));
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
        })
    };
    let warm = args.warmup as u64;
    let robots = match args.pattern {
        Pattern::Closed => {
            let period = (args.control_hz > 0.0)
                .then(|| Duration::from_secs_f64(args.execute_actions as f64 / args.control_hz));
            let tasks = robots.into_iter().enumerate().map(|(i, mut member)| {
                let shared = Arc::clone(&shared);
                let args = args.clone();
                let size = size_of(i);
                tokio::spawn(async move {
                    let mut t = warm;
                    while shared.claim() {
                        let obs = workload::observation(
                            &args.cameras,
                            args.state_dim,
                            size,
                            args.encoding,
                            i as u64,
                            t,
                        )?;
                        let (mode, robot) = member.next();
                        let at = Instant::now();
                        let r = robot.step(&obs, timeout).await;
                        shared.record(record_of(at, shared.start, mode, r));
                        t += 1;
                        if let Some(p) = period {
                            tokio::time::sleep(p).await;
                        }
                    }
                    anyhow::Ok(member)
                })
            });
            let mut back = Vec::new();
            for h in futures::future::join_all(tasks).await {
                back.push(h.context("a robot task panicked")??);
            }
            back
        }
        Pattern::Open => {
            if args.rate.is_nan() || args.rate <= 0.0 {
                bail!("--rate must be positive for the open loop");
            }
            let exp = Exp::new(args.rate).context("--rate")?;
            let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
            let pool: Vec<Arc<tokio::sync::Mutex<(Member, u64)>>> = robots
                .into_iter()
                .map(|r| Arc::new(tokio::sync::Mutex::new((r, warm))))
                .collect();
            let mut next = Instant::now();
            let mut cursor = 0usize;
            let mut inflight = Vec::new();
            while shared.claim() {
                next += Duration::from_secs_f64(exp.sample(&mut rng));
                tokio::time::sleep_until(next.into()).await;
                // The next idle session, round robin from the cursor.
                let mut taken = None;
                for k in 0..pool.len() {
                    let j = (cursor + k) % pool.len();
                    if let Ok(g) = Arc::clone(&pool[j]).try_lock_owned() {
                        taken = Some((j, g));
                        cursor = j + 1;
                        break;
                    }
                }
                let Some((j, mut guard)) = taken else {
                    shared.record(record_of(
                        Instant::now(),
                        shared.start,
                        0,
                        Err("NO_IDLE_SESSION".into()),
                    ));
                    continue;
                };
                let shared2 = Arc::clone(&shared);
                let obs = obs_of(j, guard.1)?;
                inflight.push(tokio::spawn(async move {
                    let (mode, robot) = guard.0.next();
                    let at = Instant::now();
                    let r = robot.step(&obs, timeout).await;
                    guard.1 += 1;
                    shared2.record(record_of(at, shared2.start, mode, r));
                }));
                inflight.retain(|h| !h.is_finished());
            }
            futures::future::join_all(inflight).await;
            let mut back = Vec::new();
            for p in pool {
                match Arc::try_unwrap(p) {
                    Ok(m) => back.push(m.into_inner().0),
                    Err(_) => bail!("a session was still in use after the run"),
                }
            }
            back
        }
    };
    shared.stop.store(true, Ordering::Release);
    let _ = ticker.await;
    let records = shared.records.lock().map(|v| v.clone()).unwrap_or_default();
    // From the clock's start to the last reply.
    let duration_s = records
        .iter()
        .map(|r| r.at_s + r.latency_ms / 1e3)
        .fold(0.0, f64::max);
    bar.set_position(records.len() as u64);
    bar.finish_and_clear();
    let server = match (&args.metrics_url, before) {
        (Some(u), Some(b)) => Some(report::server_side(&b, &report::scrape(u).await?)),
        _ => None,
    };
    for r in robots {
        r.close().await;
    }
    let modes: Vec<(String, usize)> = args
        .modes
        .iter()
        .enumerate()
        .map(|(j, m)| {
            let sessions = if per_request {
                args.sessions
            } else {
                assignment.iter().filter(|&&a| a == j).count()
            };
            (m.mode.clone(), sessions)
        })
        .collect();
    let summary = report::summarize(
        &args.label,
        &format!("{:?}", args.target).to_lowercase(),
        &format!("{:?}", args.pattern).to_lowercase(),
        &modes,
        (args.pattern == Pattern::Open).then_some(args.rate),
        duration_s,
        &records,
        server,
    );
    if let Some(dir) = &args.out {
        report::write(dir, &summary, &records)?;
    }
    Ok(summary)
}
