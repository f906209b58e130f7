//! # adawam-load: the load generator of AdaWAM Serve
//!
//! Simulates robot sessions against a running `adawam serve` and measures
//! it. Every run is bounded by a request count and a time and stops by
//! itself.
//!
//! | subcommand | what |
//! |---|---|
//! | `run` | N robots over gRPC, HTTP or the openpi WebSocket, closed loop at a control rate or open loop with Poisson arrivals, with a mix of reasoning modes and image sizes; reports throughput, latency p50/p90/p99/max, errors by code, `<TR>`/`<VR>` fire rates, queue against compute time; writes `summary.json`, `latency_cdf.png`, `timeline.png` ([`run`], [`report`]) |
//! | `in-process` | the same model's batched step without a server, the reference for serving overhead ([`inprocess`]) |
//! | `memory` | the server's RSS per active and per idle session ([`memory`]) |
//! | `fastwam`, `qwen3vl` | the real-scale modules in process with random weights, against the roofline ([`fastwam`], [`qwen3_vl`]) |
//! | `plan` | the whole real AdaWAM configuration built with random weights, and its device memory plan ([`plan`]) |
//!
//! `docs/performance.md` lists the exact commands behind each figure
//! (`loadtests/figures.sh` runs them all).

mod fastwam;
mod inprocess;
mod memory;
mod openpi;
mod plan;
mod qwen3_vl;
mod report;
mod run;
mod workload;

use clap::Parser;

#[derive(Parser)]
#[command(
    name = "adawam-load",
    version,
    about = "Load generator for AdaWAM Serve"
)]
enum Cmd {
    /// Drive a running server with simulated robots.
    Run(Box<run::RunArgs>),
    /// Measure the batched step in process (no server).
    InProcess(inprocess::InProcessArgs),
    /// Measure the server's memory per session.
    Memory(memory::MemoryArgs),
    /// Measure the Fast-WAM experts in process, with random weights.
    Fastwam(fastwam::FastWamArgs),
    /// Measure the Qwen3-VL text reasoner in process (vision, prefill,
    /// batched decode), with random weights of Qwen3-VL-4B's shapes.
    Qwen3vl(qwen3_vl::Qwen3VlArgs),
    /// Build the whole real AdaWAM configuration with random weights and
    /// print its device memory plan.
    Plan(plan::PlanArgs),
}

fn main() -> anyhow::Result<()> {
    match Cmd::parse() {
        Cmd::Run(args) => {
            let rt = tokio::runtime::Runtime::new()?;
            let json = args.out.is_none() && args.quiet;
            let s = rt.block_on(run::run(*args))?;
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                report::print(&s);
            }
        }
        Cmd::Fastwam(args) => {
            let r = fastwam::run(&args)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Cmd::Qwen3vl(args) => {
            let r = qwen3_vl::run(&args)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Cmd::Plan(args) => {
            let r = plan::run(&args)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Cmd::InProcess(args) => {
            let r = inprocess::run(&args)?;
            println!("{}", serde_json::to_string(&r)?);
        }
        Cmd::Memory(args) => {
            let rt = tokio::runtime::Runtime::new()?;
            let m = rt.block_on(memory::run(&args))?;
            println!("{}", serde_json::to_string(&m)?);
        }
    }
    Ok(())
}
