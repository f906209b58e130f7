//! `adawam-eval`: closed-loop evaluation of a running AdaWAM Serve over its
//! HTTP API (see the crate docs and docs/evaluation.md).

use std::path::PathBuf;

use anyhow::Context as _;
use clap::Parser;

/// Evaluate the reasoning variants of a served model in adawam-world.
#[derive(Debug, Parser)]
#[command(name = "adawam-eval", version)]
struct Args {
    /// The server's HTTP base URL.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    /// The API key to send, when the server requires one.
    #[arg(long, env = "ADAWAM_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Episodes per split and variant.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Comma-separated session modes.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "adaptive,no_text_reasoning,no_visual_reasoning,always_visual,action_only"
    )]
    variants: Vec<String>,
    /// Comma-separated splits each variant runs on: seen, unseen.
    #[arg(long, value_delimiter = ',', default_value = "seen,unseen")]
    splits: Vec<String>,
    /// Actions executed from each chunk. Default: the stride the served
    /// model was trained for (its `action.execute_len`, 4 for the embedded
    /// default), or the whole chunk when the model does not state one.
    #[arg(long)]
    stride: Option<usize>,
    /// Camera resolution (the model's).
    #[arg(long, default_value_t = 64)]
    image_size: usize,
    /// Episodes run at once.
    #[arg(long, default_value_t = 1)]
    concurrency: usize,
    /// Largest horizontal distance from an object's centre for a grasp
    /// (default: the world's).
    #[arg(long)]
    grasp_tolerance: Option<f32>,
    /// Largest horizontal distance from a receptacle's centre for a placement.
    #[arg(long)]
    place_tolerance: Option<f32>,
    /// Largest gripper height above an object's top (or a receptacle's floor).
    #[arg(long)]
    height_tolerance: Option<f32>,
    /// Where to write the results.
    #[arg(long, default_value = "target/eval")]
    out: PathBuf,
    /// Instead of the variants: compare ways of executing chunks (sync,
    /// naive asynchronous, real-time chunking) under simulated inference
    /// delays, with the first of --variants as the session mode.
    #[arg(long)]
    realtime: bool,
    /// Simulated inference delays, in control steps (with --realtime).
    #[arg(long, value_delimiter = ',', default_value = "0,2,4,6")]
    delays: Vec<usize>,
    /// Executions to compare (with --realtime): sync, naive, rtc.
    #[arg(long, value_delimiter = ',', default_value = "sync,naive,rtc")]
    executions: Vec<String>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    anyhow::ensure!(a.episodes > 0, "--episodes must be at least 1");
    anyhow::ensure!(a.stride != Some(0), "--stride must be at least 1");
    let tolerances = {
        let d = adawam_world::scene::Tolerances::default();
        adawam_world::scene::Tolerances {
            grasp: a.grasp_tolerance.unwrap_or(d.grasp),
            place: a.place_tolerance.unwrap_or(d.place),
            height: a.height_tolerance.unwrap_or(d.height),
        }
    };
    let mut opts = adawam_client::ConnectOptions::default();
    if let Some(k) = &a.api_key {
        opts = opts.api_key(k.clone());
    }
    let client = adawam_client::Client::http_with(&a.url, opts)
        .with_context(|| format!("connecting to {}", a.url))?;
    let stride = match a.stride {
        Some(n) => n,
        None => {
            let m = client
                .model_info()
                .await
                .with_context(|| format!("reading the model info of {}", a.url))?;
            let n = m.execute_len.unwrap_or(m.chunk_len);
            eprintln!(
                "executing {n} actions per chunk ({})",
                if m.execute_len.is_some() {
                    "the model's execute_len"
                } else {
                    "the model states no execute_len: the whole chunk"
                }
            );
            n
        }
    };
    let splits = a
        .splits
        .iter()
        .map(|s| {
            adawam_eval::parse_split(s)
                .with_context(|| format!("--splits: unknown split {s:?} (seen, unseen)"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let plan = adawam_eval::Plan {
        variants: a.variants,
        splits,
        episodes: a.episodes,
        stride,
        image_size: a.image_size,
        concurrency: a.concurrency,
        tolerances,
    };
    if a.realtime {
        let plan = adawam_eval::realtime::RealtimePlan {
            executions: a
                .executions
                .iter()
                .map(|e| adawam_eval::realtime::Execution::parse(e))
                .collect::<anyhow::Result<_>>()?,
            delays: a.delays,
            base: plan,
        };
        let results = adawam_eval::realtime::run(&client, &plan, |done, total| {
            if done % 20 == 0 || done == total {
                eprintln!("adawam-eval: {done}/{total} episodes");
            }
        })
        .await
        .with_context(|| format!("evaluating real-time chunking against {}", a.url))?;
        print!("{}", adawam_eval::realtime::write(&a.out, &plan, &results)?);
        eprintln!("adawam-eval: results in {}", a.out.display());
        return Ok(());
    }
    let results = adawam_eval::run(&client, &plan, |done, total| {
        if done % 10 == 0 || done == total {
            eprintln!("adawam-eval: {done}/{total} episodes");
        }
    })
    .await
    .with_context(|| format!("evaluating against {}", a.url))?;
    let summaries = adawam_eval::write(&a.out, &plan, &results)?;
    print!("{}", adawam_eval::markdown(&summaries));
    eprintln!("adawam-eval: results in {}", a.out.display());
    Ok(())
}
