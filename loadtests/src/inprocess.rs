//! The in-process reference: `AdaWam::step` on batches of B sessions in a
//! loop, without any server, so serving overhead can be read as a ratio.

use std::time::{Duration, Instant};

use adawam_models::{AdaWam, Observation, ReasoningMode, RuntimeOptions, StagedModel, StepRequest};
use anyhow::Context;
use serde::Serialize;

/// `adawam-load in-process`.
#[derive(clap::Args, Debug, Clone)]
pub struct InProcessArgs {
    /// Rows per step.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Fraction of rows that fire `<VR>` (exact over the run; `<TR>` off).
    #[arg(long, default_value_t = 0.0)]
    pub vr_fraction: f64,
    /// Seconds to measure (after a warm-up of 3 steps).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Steps per second, like a robot's control rate (0 = back to back). A
    /// robot leaves the CPU idle between its requests, and a step after an
    /// idle gap runs slower than one in a tight loop (cold caches, a sleeping
    /// core), so the low-load reference is paced like the robot.
    #[arg(long, default_value_t = 0.0)]
    pub control_hz: f64,
    /// libtorch intra-op threads (0 = libtorch's default).
    #[arg(long, default_value_t = 0)]
    pub torch_threads: i32,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_parser = adawam_models::runtime::parse_device)]
    pub device: adawam_models::runtime::Device,
    /// f32, bf16 or f16.
    #[arg(long, default_value = "f32")]
    pub dtype: adawam_models::DType,
    /// Write the result as JSON here.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
}

/// The measurement.
#[derive(Debug, Clone, Serialize)]
pub struct InProcess {
    /// Rows per step.
    pub batch: usize,
    /// `<VR>` fraction asked for.
    pub vr_fraction: f64,
    /// `<VR>` fraction run.
    pub vr_fired: f64,
    /// Steps measured.
    pub steps: usize,
    /// Median step, ms.
    pub median_step_ms: f64,
    /// Median of the step's module times (what the server reports as a
    /// chunk's compute), ms; the rest of a step is glue between modules.
    pub median_module_ms: f64,
    /// Steps per second asked for (0 = back to back).
    pub control_hz: f64,
    /// Chunks per second (rows × steps ÷ time; when paced, the idle time counts).
    pub chunks_per_s: f64,
    /// libtorch threads in use.
    pub torch_threads: i32,
    /// Device, e.g. `Cpu` or `Cuda(0)`.
    pub device: String,
}

/// Whether global row `k` fires `<VR>`: exactly `floor(k f)` of the first `k`.
fn fires(k: u64, f: f64) -> bool {
    ((k + 1) as f64 * f).floor() > (k as f64 * f).floor()
}

/// Runs the loop.
pub fn run(args: &InProcessArgs) -> anyhow::Result<InProcess> {
    if args.torch_threads > 0 {
        adawam_models::runtime::set_threads(args.torch_threads);
    }
    let model = AdaWam::load_embedded(&RuntimeOptions {
        device: args.device,
        dtype: args.dtype,
    })
    .context("loading the embedded model")?;
    let spec = model.config().observation.clone();
    let b = args.batch.max(1);
    let obs = (0..b)
        .map(|v| model.prepare(&Observation::synthetic(&spec, v)))
        .collect::<Result<Vec<_>, _>>()?;
    let episodes = (0..b)
        .map(|i| {
            model.new_episode(
                "put both the red cube and the blue cylinder in the basket",
                i as u64,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut fired = 0u64;
    // Row k of the run (k counts rows over all steps) fires <VR> by `fires`.
    let step = |k: &mut u64, fired: &mut u64| -> anyhow::Result<(Duration, Duration)> {
        let modes: Vec<ReasoningMode> = (0..b)
            .map(|_| {
                let v = fires(*k, args.vr_fraction);
                *k += 1;
                if v {
                    *fired += 1;
                }
                ReasoningMode::Forced {
                    text: false,
                    visual: v,
                }
            })
            .collect();
        let reqs: Vec<StepRequest<'_>> = (0..b)
            .map(|i| StepRequest {
                episode: &episodes[i],
                observation: &obs[i],
                mode: modes[i],
                return_dreams: false,
            })
            .collect();
        let t = Instant::now();
        // The step returns host values (actions are copied out), so on a
        // GPU the time includes the device's work.
        let out = model.step(&reqs)?;
        let wall = t.elapsed();
        let modules = out
            .first()
            .map_or(Duration::ZERO, |o| o.chunk.timings.total());
        Ok((wall, modules))
    };
    let (mut k, mut ignored) = (0u64, 0u64);
    for _ in 0..3 {
        step(&mut k, &mut ignored)?;
    }
    k = 0;
    let mut times = Vec::new();
    let mut modules = Vec::new();
    let start = Instant::now();
    let period = (args.control_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / args.control_hz));
    while start.elapsed().as_secs_f64() < args.seconds || times.len() < 3 {
        if let Some(p) = period {
            // The next tick of the control clock, as the robot's loop keeps it.
            let due = start + p * times.len() as u32;
            std::thread::sleep(due.saturating_duration_since(Instant::now()));
        }
        let (wall, m) = step(&mut k, &mut fired)?;
        times.push(wall.as_secs_f64());
        modules.push(m.as_secs_f64());
    }
    let total = start.elapsed().as_secs_f64();
    times.sort_by(f64::total_cmp);
    modules.sort_by(f64::total_cmp);
    let r = InProcess {
        batch: b,
        vr_fraction: args.vr_fraction,
        vr_fired: fired as f64 / (times.len() * b) as f64,
        steps: times.len(),
        median_step_ms: times[times.len() / 2] * 1e3,
        median_module_ms: modules[modules.len() / 2] * 1e3,
        control_hz: args.control_hz,
        chunks_per_s: (times.len() * b) as f64 / total,
        torch_threads: adawam_models::runtime::threads(),
        device: format!("{:?}", args.device),
    };
    if let Some(p) = &args.out {
        std::fs::write(p, serde_json::to_string_pretty(&r)?)?;
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    #[test]
    fn vr_rows_follow_the_fraction_exactly() {
        for f in [0.0, 0.1, 0.25, 1.0] {
            let n = (0..400).filter(|&k| super::fires(k, f)).count();
            assert_eq!(n, (400.0 * f) as usize, "{f}");
        }
    }
}
