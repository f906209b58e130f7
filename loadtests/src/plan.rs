//! `adawam-load plan`: the whole real AdaWAM configuration built at once
//! with seeded random weights — Fast-WAM's video and action experts and
//! proprio encoder, the Dynamic Router, the Wan2.2 VAE (encoder and
//! decoder), umT5-XXL's encoder and Qwen3-VL-4B (vision tower and language
//! model) — its parameters counted, and the device memory plan the server
//! derives from it (`adawam_models::fastwam::memory`, the same code `adawam
//! serve` runs at start-up) on a device of `--device-memory-gb`.
//!
//! With `--layers N` each layer stack keeps N layers (the VAE and the
//! router are always whole); the parameter counts scale each stack's layers
//! back to full depth, and the plan is of the full-depth configuration.

use std::time::Instant;

use adawam_models::fastwam::layout::Layout;
use adawam_models::fastwam::memory::{plan, PipelineShapes, ReasonerShapes};
use adawam_models::fastwam::router::{DynamicRouter, RouterConfig};
use adawam_models::fastwam::text_encoder::{TextEncoderConfig, UmT5Encoder};
use adawam_models::fastwam::text_reasoner::TextReasonerConfig;
use adawam_models::fastwam::vae::{VaeConfig, WanVaeDecoder, WanVaeEncoder};
use adawam_models::fastwam::{FastWam, FastWamConfig};
use adawam_models::memory_plan::{DeviceBudget, MemoryPlan, GB};
use adawam_models::qwen3_vl::{ImageProcessorConfig, Qwen3VlConfig};
use adawam_models::tensor_source::TensorSource;
use adawam_models::DType;
use anyhow::{bail, Context, Result};
use serde::Serialize;

/// Options.
#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_parser = adawam_models::runtime::parse_device)]
    device: tch::Device,
    /// f32, bf16 or f16.
    #[arg(long, default_value = "bf16")]
    dtype: DType,
    /// Keep only this many layers of each stack (0 = all).
    #[arg(long, default_value_t = 0)]
    layers: i64,
    /// libero or robotwin.
    #[arg(long, default_value = "libero")]
    layout: String,
    /// Width of the router's hidden layers.
    #[arg(long, default_value_t = 1024)]
    router_hidden: i64,
    /// The device's memory, GB.
    #[arg(long, default_value_t = 80.0)]
    device_memory_gb: f64,
    /// The share of it the plan may fill.
    #[arg(long, default_value_t = 0.9)]
    utilization: f64,
    /// Rows per stage call (`adawam serve --max-batch`).
    #[arg(long, default_value_t = 32)]
    max_batch: usize,
    /// The reasoner's KV rows (`adawam.text_reasoner.decode_slots`).
    #[arg(long, default_value_t = 32)]
    decode_slots: usize,
}

/// One module's parameters at full depth, and how long its random build took.
#[derive(Debug, Serialize)]
pub struct Part {
    /// What it is.
    pub name: &'static str,
    /// Parameters at full depth.
    pub parameters: f64,
    /// GB in the run's dtype.
    pub gb: f64,
    /// Seconds to build (at the built depth).
    pub build_s: f64,
}

/// The plan in GB.
#[derive(Debug, Serialize)]
pub struct PlanGb {
    /// Every weight.
    pub weights: f64,
    /// Preallocated buffers.
    pub reserved: f64,
    /// One fast-path row at its peak.
    pub fast_row: f64,
    /// One visual-pass row.
    pub visual_row: f64,
    /// One text-stage row.
    pub text_row: f64,
    /// One session.
    pub per_session: f64,
}

impl From<&MemoryPlan> for PlanGb {
    fn from(p: &MemoryPlan) -> Self {
        let g = |b: u64| b as f64 / GB;
        PlanGb {
            weights: g(p.weights),
            reserved: g(p.reserved),
            fast_row: g(p.fast_row),
            visual_row: g(p.visual_row),
            text_row: g(p.text_row),
            per_session: g(p.per_session),
        }
    }
}

/// The report.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Device and dtype.
    pub device: String,
    /// Layers built per stack (0: all).
    pub layers: i64,
    /// Every module.
    pub parts: Vec<Part>,
    /// All parameters at full depth.
    pub parameters: f64,
    /// Seconds to build everything.
    pub build_s: f64,
    /// Peak resident memory of this process, GB (the host's; on a CUDA
    /// device the weights are on the device).
    pub peak_rss_gb: f64,
    /// The device memory plan.
    pub plan: PlanGb,
    /// The device.
    pub device_memory_gb: f64,
    /// The share planned.
    pub utilization: f64,
    /// The batch.
    pub max_batch: usize,
    /// One full batch of every stage, GB.
    pub batch_gb: f64,
    /// The most sessions beside it all.
    pub sessions: Option<usize>,
}

/// A part built since `t0`, of `parameters` elements of `elt` bytes.
fn part(name: &'static str, parameters: f64, elt: f64, t0: Instant) -> Part {
    Part {
        name,
        parameters,
        gb: parameters * elt / GB,
        build_s: t0.elapsed().as_secs_f64(),
    }
}

/// Peak resident set of this process, in GB (Linux `VmHWM`).
fn peak_rss_gb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb * 1024.0 / GB)
}

/// Elements drawn under `prefix` (all, and those under `prefix{layers}`).
fn count(rec: &adawam_models::tensor_source::Recorded, prefix: &str, layers: &str) -> (f64, f64) {
    let t = rec.borrow();
    let sum = |p: &str| crate::qwen3_vl::elements(&t, p);
    (sum(prefix), sum(&format!("{prefix}{layers}")))
}

/// Builds everything and plans.
pub fn run(a: &PlanArgs) -> Result<Report> {
    let layout = match a.layout.as_str() {
        "libero" => Layout::Libero,
        "robotwin" => Layout::Robotwin,
        other => bail!("--layout: `{other}` is not libero or robotwin"),
    };
    let (dev, kind) = (a.device, a.dtype.kind());
    let keep = |full: i64| {
        if a.layers > 0 {
            a.layers.min(full)
        } else {
            full
        }
    };
    let elt = kind.elt_size_in_bytes() as f64;
    let mut parts = Vec::new();
    let t_all = Instant::now();

    // Fast-WAM's experts (the released LIBERO or RoboTwin architecture).
    let full = match layout {
        Layout::Libero => FastWamConfig::libero(),
        Layout::Robotwin => FastWamConfig::robotwin(),
    };
    let mut cfg = full.clone();
    cfg.video_dit.num_layers = keep(full.video_dit.num_layers);
    cfg.action_dit.num_layers = cfg.video_dit.num_layers;
    let scale = full.video_dit.num_layers as f64 / cfg.video_dit.num_layers as f64;
    let t0 = Instant::now();
    let (src, rec) = TensorSource::random_recorded(1, dev, kind);
    let experts =
        tch::no_grad(|| FastWam::from_source(cfg.clone(), src)).context("building the experts")?;
    let (everything, _) = count(&rec, "", "");
    let (_, video_blocks) = count(&rec, "mot.mixtures.video.", "blocks.");
    let (_, action_blocks) = count(&rec, "mot.mixtures.action.", "blocks.");
    let experts_params = everything + (video_blocks + action_blocks) * (scale - 1.0);
    drop(rec);
    parts.push(part(
        "video + action experts, proprio encoder",
        experts_params,
        elt,
        t0,
    ));

    // The Dynamic Router on [pooled z ‖ e_l ‖ e_c].
    let vae_cfg = VaeConfig::wan22();
    let router_cfg = RouterConfig {
        hidden: a.router_hidden,
        text_threshold: 0.5,
        visual_threshold: 0.5,
    };
    router_cfg.validate().context("--router-hidden")?;
    let t0 = Instant::now();
    let (mut src, rec) = TensorSource::random_recorded(2, dev, kind);
    let router = tch::no_grad(|| {
        src.scoped("router", |s| {
            DynamicRouter::take(s, &router_cfg, vae_cfg.z_dim, full.text_dim)
        })
    });
    let (router_params, _) = count(&rec, "", "");
    drop(rec);
    parts.push(part("Dynamic Router", router_params, elt, t0));

    // The Wan2.2 VAE, encoder and decoder.
    let t0 = Instant::now();
    let (mut src, rec) = TensorSource::random_recorded(3, dev, kind);
    let (encoder, decoder) = tch::no_grad(|| {
        let e = WanVaeEncoder::take(&mut src, &vae_cfg);
        let d = WanVaeDecoder::take(&mut src, &vae_cfg);
        (e, d)
    });
    let decoder = decoder.context("the VAE decoder")?;
    let (vae_params, _) = count(&rec, "", "");
    drop(rec);
    parts.push(part(
        "Wan2.2 VAE (encoder and decoder)",
        vae_params,
        elt,
        t0,
    ));

    // umT5-XXL's encoder.
    let te_full = TextEncoderConfig::umt5_xxl();
    let mut te = te_full.clone();
    te.num_layers = keep(te_full.num_layers);
    let t0 = Instant::now();
    let (mut src, rec) = TensorSource::random_recorded(4, dev, kind);
    let umt5 = tch::no_grad(|| UmT5Encoder::take(&mut src, &te));
    let (all, blocks) = count(&rec, "", "blocks.");
    let umt5_params = all + blocks * (te_full.num_layers as f64 / te.num_layers as f64 - 1.0);
    drop(rec);
    parts.push(part("umT5-XXL encoder", umt5_params, elt, t0));

    // Qwen3-VL-4B.
    let q_full = Qwen3VlConfig::qwen3_vl_4b();
    let mut q = q_full.clone();
    q.text_config.num_hidden_layers = keep(q_full.text_config.num_hidden_layers).max(3);
    // At least as many vision blocks as deepstack mergers, so that every
    // merger is built (and counted).
    let mergers = q_full.vision_config.deepstack_visual_indexes.len() as i64;
    q.vision_config.depth = keep(q_full.vision_config.depth).max(mergers).max(1);
    if q.vision_config.depth < q_full.vision_config.depth {
        q.vision_config.deepstack_visual_indexes = (0..mergers).collect();
    }
    q.validate().context("the reasoner's config")?;
    let t0 = Instant::now();
    let (vision, text, rec) = crate::qwen3_vl::random_model(&q, 5, dev, kind);
    let (_, vis_blocks) = count(&rec, "model.visual.", "blocks.");
    let (_, txt_layers) = count(&rec, "model.language_model.", "layers.");
    let (everything, _) = count(&rec, "", "");
    let vis_scale = q_full.vision_config.depth as f64 / q.vision_config.depth as f64;
    let txt_scale =
        q_full.text_config.num_hidden_layers as f64 / q.text_config.num_hidden_layers as f64;
    let qwen_params = everything + vis_blocks * (vis_scale - 1.0) + txt_layers * (txt_scale - 1.0);
    drop(rec);
    parts.push(part(
        "Qwen3-VL-4B (vision tower and language model)",
        qwen_params,
        elt,
        t0,
    ));
    let build_s = t_all.elapsed().as_secs_f64();
    let peak = peak_rss_gb();
    // Everything was resident together until here.
    drop((experts, router, encoder, decoder, umt5, vision, text));

    let parameters: f64 = parts.iter().map(|p| p.parameters).sum();
    let reasoner = TextReasonerConfig {
        decode_slots: a.decode_slots,
        ..TextReasonerConfig::default()
    };
    reasoner.validate().context("--decode-slots")?;
    let image = ImageProcessorConfig::qwen3_vl();
    let p = plan(
        &full,
        PipelineShapes {
            layout,
            text_encoder: &te_full,
            vae: &vae_cfg,
        },
        Some(ReasonerShapes::for_layout(
            &q_full, &reasoner, &image, layout,
        )),
        (parameters * elt) as u64,
        kind,
    );
    let cap = p
        .capacity(&DeviceBudget {
            bytes: (a.device_memory_gb * GB) as u64,
            utilization: a.utilization,
            max_batch: a.max_batch,
        })
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(Report {
        device: format!("{dev:?} {kind:?}"),
        layers: a.layers,
        parts,
        parameters,
        build_s,
        peak_rss_gb: peak,
        plan: PlanGb::from(&p),
        device_memory_gb: a.device_memory_gb,
        utilization: a.utilization,
        max_batch: a.max_batch,
        batch_gb: cap.batch as f64 / GB,
        sessions: cap.sessions,
    })
}
