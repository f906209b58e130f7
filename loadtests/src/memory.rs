//! Memory per session: the server's resident set size (from
//! `/proc/PID/status`) before and after creating sessions, active (stepped
//! once, so they hold latent history) and idle (created only).

use std::time::Duration;

use adawam_client::{Client, SessionConfig};
use anyhow::{bail, Context};
use serde::Serialize;

use crate::workload::{self, Encoding};

/// `adawam-load memory`.
#[derive(clap::Args, Debug, Clone)]
pub struct MemoryArgs {
    /// The server's HTTP base URL.
    #[arg(long)]
    pub url: String,
    /// The server's process id (its RSS is read from /proc).
    #[arg(long)]
    pub pid: u32,
    /// Sessions created and stepped.
    #[arg(long, default_value_t = 200)]
    pub active: usize,
    /// Steps of each active session (past `--inspector-steps`, the
    /// inspector's rings are full).
    #[arg(long, default_value_t = 3)]
    pub steps: u64,
    /// Sessions created and left idle (the server needs --max-sessions above active + idle).
    #[arg(long, default_value_t = 10_000)]
    pub idle: usize,
    /// Write the result as JSON here.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
}

/// The measurement, in MiB and KiB.
#[derive(Debug, Clone, Serialize)]
pub struct Memory {
    /// RSS before, MiB.
    pub baseline_mib: f64,
    /// RSS after the active sessions, MiB.
    pub with_active_mib: f64,
    /// RSS after the idle sessions too, MiB.
    pub with_idle_mib: f64,
    /// Active sessions.
    pub active: usize,
    /// Idle sessions.
    pub idle: usize,
    /// Steps of each active session.
    pub steps: u64,
    /// The server's `adawam_inspector_bytes` with the active sessions (0
    /// with the inspector off; absent from a server that does not export it).
    pub inspector_bytes: Option<f64>,
    /// (with_active - baseline) / active, KiB.
    pub per_active_kib: f64,
    /// (with_idle - with_active) / idle, KiB.
    pub per_idle_kib: f64,
}

/// VmRSS of `pid`, KiB.
pub fn rss_kib(pid: u32) -> anyhow::Result<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .with_context(|| format!("reading /proc/{pid}/status"))?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .context("no VmRSS line")
}

async fn settle(pid: u32) -> anyhow::Result<f64> {
    tokio::time::sleep(Duration::from_millis(500)).await;
    rss_kib(pid)
}

/// Runs the measurement; closes every session it made.
pub async fn run(args: &MemoryArgs) -> anyhow::Result<Memory> {
    if args.active == 0 {
        bail!("--active must be at least 1");
    }
    let c = Client::http(args.url.clone());
    let cams = vec!["front".to_string(), "wrist".to_string()];
    let base = settle(args.pid).await?;
    let mut sessions = Vec::new();
    for i in 0..args.active {
        let s = c
            .create_session(SessionConfig {
                task: "put both the red cube and the blue cylinder in the basket".into(),
                mode: "forced:tr=1,vr=1".into(),
                seed: i as u64,
            })
            .await
            .map_err(|e| anyhow::anyhow!("creating session {i}: {e}"))?;
        for t in 0..args.steps {
            let obs = workload::observation(&cams, 8, 64, Encoding::Raw, i as u64, t)?;
            s.act(&obs)
                .await
                .map_err(|e| anyhow::anyhow!("stepping session {i}: {e}"))?;
        }
        sessions.push(s);
    }
    let active = settle(args.pid).await?;
    let inspector_bytes = crate::report::scrape(&args.url)
        .await?
        .get("adawam_inspector_bytes")
        .copied();
    let idle_batch = 64;
    let mut created = 0;
    while created < args.idle {
        let n = idle_batch.min(args.idle - created);
        let made = futures::future::join_all((0..n).map(|k| {
            c.create_session(SessionConfig {
                task: "put the red cube in the basket".into(),
                mode: "adaptive".into(),
                seed: (created + k) as u64,
            })
        }))
        .await;
        for s in made {
            sessions.push(s.map_err(|e| anyhow::anyhow!("creating an idle session: {e}"))?);
        }
        created += n;
    }
    let idle = settle(args.pid).await?;
    for chunk in sessions.chunks(64) {
        futures::future::join_all(chunk.iter().map(|s| s.clone().close())).await;
    }
    let m = Memory {
        baseline_mib: base / 1024.0,
        with_active_mib: active / 1024.0,
        with_idle_mib: idle / 1024.0,
        active: args.active,
        idle: args.idle,
        steps: args.steps,
        inspector_bytes,
        per_active_kib: (active - base) / args.active as f64,
        per_idle_kib: if args.idle > 0 {
            (idle - active) / args.idle as f64
        } else {
            0.0
        },
    };
    if let Some(p) = &args.out {
        std::fs::write(p, serde_json::to_string_pretty(&m)?)?;
    }
    Ok(m)
}
