//! `adawam-load fastwam`: the Fast-WAM experts in process, with random
//! weights of a chosen architecture (the released LIBERO one, or tiny).
//!
//! Measures per module (video prefill, the 10 action steps, the IDM dream)
//! at each batch size, chunks/s at each `<VR>` fraction (a chunk mix of
//! `first_frame` and `idm` rows, as the scheduler would batch them), and
//! each module's achieved TFLOP/s beside a roofline given by `--peak-tflops`
//! and `--bandwidth-gbs`. With `--compare-reference`, also the action
//! sampling as the reference computes it (the context's cross-attention
//! K/V recomputed, and `[video K/V ‖ action K/V]` concatenated, at every
//! step), against the cached and preallocated one.

use std::time::Instant;

use adawam_models::fastwam::flow::FlowSchedule;
use adawam_models::fastwam::mot::{action_velocity, ActionContext, VideoCache};
use adawam_models::fastwam::{ChunkMode, FastWam, FastWamConfig};
use adawam_models::tensor_source::TensorSource;
use adawam_models::{DType, RuntimeOptions};
use anyhow::{bail, Context, Result};
use serde::Serialize;
use tch::{Kind, Tensor};

/// Where and how an in-process benchmark runs (shared by `fastwam` and
/// `qwen3vl`).
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_parser = adawam_models::runtime::parse_device)]
    pub device: tch::Device,
    /// f32, bf16 or f16.
    #[arg(long, default_value = "f32")]
    pub dtype: DType,
    /// Batch sizes.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub batch: Vec<i64>,
    /// Timed repetitions of each measurement (after one warm-up).
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    /// Peak dense TFLOP/s of the device at this dtype, for the roofline.
    #[arg(long, default_value_t = 0.0)]
    pub peak_tflops: f64,
    /// Memory bandwidth in GB/s, for the roofline.
    #[arg(long, default_value_t = 0.0)]
    pub bandwidth_gbs: f64,
    /// libtorch threads (0: libtorch's default).
    #[arg(long, default_value_t = 0)]
    pub torch_threads: i32,
}

/// Options.
#[derive(clap::Args, Debug)]
pub struct FastWamArgs {
    #[command(flatten)]
    bench: BenchArgs,
    /// libero (the released architecture: 5B video + 1B action expert) or tiny.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Keep only this many layers of each expert (0 = all); per-layer
    /// costs scale linearly, the report scales them back.
    #[arg(long, default_value_t = 0)]
    layers: i64,
    /// `<VR>` fractions for the chunk mix.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    vr_fraction: Vec<f64>,
    /// Also time the action steps the reference's way (context K/V per step).
    #[arg(long)]
    compare_reference: bool,
    /// Skip the IDM modules (a dream at full scale is ~30 TFLOP: minutes on a CPU).
    #[arg(long)]
    skip_dream: bool,
    /// Write the random weights as a model directory of the experts
    /// (`config.json`, `model.safetensors`) and stop: a checkpoint of the
    /// real size and layout to time `--model-dir` on.
    #[arg(long)]
    save: Option<std::path::PathBuf>,
    /// Load the experts from this directory (strict, read tensor by tensor) instead
    /// of building random weights; `build_s` is then the load time.
    #[arg(long)]
    model_dir: Option<std::path::PathBuf>,
    /// Stop after building or loading the weights (time and peak RSS only).
    #[arg(long)]
    load_only: bool,
}

/// One module at one batch size.
#[derive(Debug, Serialize)]
pub struct ModuleTime {
    /// Module.
    pub module: String,
    /// Rows in the batch.
    pub batch: i64,
    /// Median ms per call (scaled to the full depth).
    pub ms: f64,
    /// Dense FLOPs per call (full depth).
    pub gflop: f64,
    /// Achieved TFLOP/s.
    pub tflops: f64,
    /// max(compute, weight-read) time at the given peak and bandwidth, ms (0 if not given).
    pub roofline_ms: f64,
}

/// The whole report.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Architecture name.
    pub config: String,
    /// Device and dtype.
    pub device: String,
    /// Parameters of the two experts (full depth).
    pub parameters: f64,
    /// Seconds to build the random weights, or to load `--model-dir`.
    pub build_s: f64,
    /// Where the weights came from.
    pub weights: String,
    /// Peak resident memory after building or loading, MiB (Linux).
    pub peak_rss_mib: f64,
    /// Seconds to write `--save` (0 without).
    pub save_s: f64,
    /// Per module.
    pub modules: Vec<ModuleTime>,
    /// Chunks/s per (batch, `<VR>` fraction).
    pub chunks_per_s: Vec<(i64, f64, f64)>,
    /// Cached action sampling ms / reference-style action sampling ms, per batch.
    pub cache_ratio: Vec<(i64, f64)>,
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn median_ms(iters: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut v: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Dense FLOPs of one Wan block over `s` query tokens attending `kv` keys
/// and `lc` context tokens, width `d`, attention width `w`, FFN `f`.
fn block_flops(s: f64, kv: f64, lc: f64, d: f64, w: f64, f: f64) -> f64 {
    // The context's cross-attention K/V is cached per chunk, so not counted.
    let proj = 2.0 * s * d * w * 4.0 + 2.0 * s * d * w * 2.0; // self q,k,v,o + cross q,o
    let attn = 4.0 * s * kv * w + 4.0 * s * lc * w;
    proj + attn + 2.0 * s * d * f * 2.0
}

fn sync(device: tch::Device) {
    if let tch::Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Runs the benchmark.
pub fn run(a: &FastWamArgs) -> Result<Report> {
    if a.bench.torch_threads > 0 {
        tch::set_num_threads(a.bench.torch_threads);
    }
    let mut cfg = match a.config.as_str() {
        "libero" => FastWamConfig::libero(),
        "tiny" => {
            let mut c = FastWamConfig::libero();
            c.video_dit.hidden_dim = 96;
            c.video_dit.ffn_dim = 256;
            c.video_dit.freq_dim = 32;
            c.video_dit.num_heads = 4;
            c.video_dit.attn_head_dim = 24;
            c.video_dit.num_layers = 4;
            c.action_dit.hidden_dim = 64;
            c.action_dit.ffn_dim = 256;
            c.action_dit.freq_dim = 32;
            c.action_dit.num_heads = 4;
            c.action_dit.attn_head_dim = 24;
            c.action_dit.num_layers = 4;
            c.text_dim = 128;
            c
        }
        other => bail!("--config {other}: expected libero or tiny"),
    };
    let full_layers = cfg.video_dit.num_layers as f64;
    if a.layers > 0 {
        cfg.video_dit.num_layers = a.layers.min(cfg.video_dit.num_layers);
        cfg.action_dit.num_layers = cfg.video_dit.num_layers;
    }
    let depth_scale = full_layers / cfg.video_dit.num_layers as f64;
    let opts = RuntimeOptions {
        device: a.bench.device,
        dtype: a.bench.dtype,
    };
    let t0 = Instant::now();
    let (m, weights, recorded) = match &a.model_dir {
        Some(dir) => {
            let m =
                FastWam::load(dir, &opts).with_context(|| format!("loading {}", dir.display()))?;
            cfg = m.config().clone();
            (m, dir.display().to_string(), None)
        }
        None if a.save.is_some() => {
            let (src, recorded) = TensorSource::random_recorded(7, opts.device, opts.dtype.kind());
            let m = tch::no_grad(|| FastWam::from_source(cfg.clone(), src))
                .context("building random weights")?;
            (m, "random (seed 7)".to_string(), Some(recorded))
        }
        None => {
            let m = FastWam::random(cfg.clone(), 7, &opts).context("building random weights")?;
            (m, "random (seed 7)".to_string(), None)
        }
    };
    let build_s = t0.elapsed().as_secs_f64();
    let peak = peak_rss_mib();
    let (mut save_s, mut saved) = (0.0, 0.0);
    if let (Some(dir), Some(recorded)) = (&a.save, recorded) {
        let t = Instant::now();
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(
            dir.join(adawam_models::model::CONFIG_FILE),
            serde_json::to_string_pretty(&cfg)?,
        )?;
        let tensors = recorded.borrow();
        saved = tensors.iter().map(|(_, t)| t.numel() as f64).sum();
        Tensor::write_safetensors(&tensors, dir.join(adawam_models::model::WEIGHTS_FILE))
            .context("writing model.safetensors")?;
        save_s = t.elapsed().as_secs_f64();
    }
    if a.save.is_some() || a.load_only {
        // Every tensor of the file (or drawn), embeddings and norms included.
        let tensors: f64 = match &a.model_dir {
            Some(dir) => TensorSource::shapes(&dir.join(adawam_models::model::WEIGHTS_FILE))?
                .iter()
                .map(|(_, s)| s.iter().product::<i64>() as f64)
                .sum(),
            None => saved,
        };
        return Ok(Report {
            config: a.config.clone(),
            device: format!("{:?} {}", a.bench.device, a.bench.dtype),
            parameters: tensors,
            build_s,
            weights,
            peak_rss_mib: peak,
            save_s,
            modules: Vec::new(),
            chunks_per_s: Vec::new(),
            cache_ratio: Vec::new(),
        });
    }
    let (v, ac) = (&cfg.video_dit, &cfg.action_dit);
    let (h, adim) = (cfg.action_horizon, ac.action_dim);
    let (lat_h, lat_w) = (14, 28); // LIBERO: 224x448 through the VAE's stride 16
    let tpf = (lat_h / 2 * lat_w / 2) as f64;
    let lc = 129.0; // 128 text tokens + the proprio token
    let w = (v.num_heads * v.attn_head_dim) as f64;
    let kind = a.bench.dtype.kind();
    // Per block: self q, k, v, o and cross q, k, v, o (d·w each), the FFN (2·d·f).
    let per_layer = |d: i64, f: i64| 8.0 * d as f64 * w + 2.0 * d as f64 * f as f64;
    let params =
        full_layers * (per_layer(v.hidden_dim, v.ffn_dim) + per_layer(ac.hidden_dim, ac.ffn_dim));
    let elem = if a.bench.dtype == DType::F32 {
        4.0
    } else {
        2.0
    };
    let roof = |gflop: f64, weight_params: f64| {
        if a.bench.peak_tflops <= 0.0 || a.bench.bandwidth_gbs <= 0.0 {
            return 0.0;
        }
        let compute = gflop / (a.bench.peak_tflops * 1e3) * 1e3;
        let read = weight_params * elem / (a.bench.bandwidth_gbs * 1e9) * 1e3;
        compute.max(read)
    };
    let video_params = full_layers * per_layer(v.hidden_dim, v.ffn_dim);
    let action_params = full_layers * per_layer(ac.hidden_dim, ac.ffn_dim);

    let mut modules = Vec::new();
    let mut chunks = Vec::new();
    let mut ratios = Vec::new();
    for &b in &a.bench.batch {
        let rand = |shape: &[i64]| Tensor::randn(shape, (Kind::Float, tch::Device::Cpu));
        let text = rand(&[b, 128, cfg.text_dim]);
        let state = rand(&[b, cfg.proprio_dim]);
        let first = rand(&[b, v.in_dim, 1, lat_h, lat_w]);
        let noise = rand(&[b, h, adim]);
        let vnoise = rand(&[b, v.in_dim, 3, lat_h, lat_w]);
        let ctx = m.chunk_context(&text, &state)?;
        let mut record = |name: &str, ms: f64, gflop: f64, wparams: f64| {
            let ms = ms * depth_scale;
            modules.push(ModuleTime {
                module: name.into(),
                batch: b,
                ms,
                gflop,
                tflops: gflop / ms,
                roofline_ms: roof(gflop, wparams),
            });
        };
        let bf = b as f64;
        let steps = cfg.flow.steps as f64;
        let hf = h as f64;
        // GFLOP of one pass of an expert over the batch, at full depth: the
        // video expert over `tokens` clean or noisy tokens, the action
        // expert over its H tokens attending `video_keys` video tokens.
        let video_pass = |tokens: f64| {
            bf * full_layers
                * block_flops(tokens, tokens, lc, v.hidden_dim as f64, w, v.ffn_dim as f64)
                / 1e9
        };
        let action_pass = |video_keys: f64| {
            bf * full_layers
                * block_flops(
                    hf,
                    video_keys + hf,
                    lc,
                    ac.hidden_dim as f64,
                    w,
                    ac.ffn_dim as f64,
                )
                / 1e9
        };
        let prefill_gflop = video_pass(tpf);
        let ms = median_ms(a.bench.iters, || {
            let _ = tch::no_grad(|| m.prefill(&first, &ctx, ChunkMode::FirstFrame));
            sync(a.bench.device);
        });
        record("video_prefill", ms, prefill_gflop, video_params);
        let cache = m.prefill(&first, &ctx, ChunkMode::FirstFrame)?;
        let act_gflop = steps * action_pass(tpf);
        let cached_ms = median_ms(a.bench.iters, || {
            let _ = m.sample_actions(&cache, &ctx, &noise, None);
            sync(a.bench.device);
        });
        record("action_steps", cached_ms, act_gflop, steps * action_params);
        if a.compare_reference {
            let sched = FlowSchedule::new(&cfg.flow);
            // As the reference: no room for the actions in the video K/V,
            // so every step of every layer concatenates [video ‖ action].
            let ref_cache = tch::no_grad(|| {
                VideoCache::prefill(
                    m.video(),
                    &first.to_device(a.bench.device).to_kind(kind),
                    &ctx.video,
                    false,
                    None,
                )
            });
            let ref_ms = median_ms(a.bench.iters, || {
                tch::no_grad(|| {
                    let mut x = noise.to_device(a.bench.device).to_kind(kind);
                    for i in 0..sched.steps() {
                        // As the reference: the context's embedding and
                        // cross-attention K/V at every step.
                        let actx = ActionContext::new(m.action(), &ctx.context, h);
                        let t = sched.timestep(i, b, kind, a.bench.device);
                        let vel = action_velocity(m.action(), &ref_cache, &actx, &x, &t);
                        x = sched.euler(i, &x, &vel);
                    }
                });
                sync(a.bench.device);
            });
            ratios.push((b, cached_ms / ref_ms));
        }
        if a.skip_dream {
            let chunk_ff = (ms + cached_ms) * depth_scale;
            chunks.push((b, 0.0, bf / chunk_ff * 1e3));
            continue;
        }
        let dream_gflop = steps * video_pass(3.0 * tpf);
        let dream_ms = median_ms(a.bench.iters.min(2), || {
            let _ = m.dream(&first, &vnoise, &ctx);
            sync(a.bench.device);
        });
        record("idm_dream", dream_ms, dream_gflop, steps * video_params);
        let video = m.dream(&first, &vnoise, &ctx)?;
        let idm_prefill_ms = median_ms(a.bench.iters, || {
            let _ = m.prefill(&video, &ctx, ChunkMode::Idm);
            sync(a.bench.device);
        });
        let idm_prefill_gflop = video_pass(3.0 * tpf);
        record(
            "idm_prefill",
            idm_prefill_ms,
            idm_prefill_gflop,
            video_params,
        );
        let idm_cache = m.prefill(&video, &ctx, ChunkMode::Idm)?;
        let idm_act_ms = median_ms(a.bench.iters, || {
            let _ = m.sample_actions(&idm_cache, &ctx, &noise, None);
            sync(a.bench.device);
        });
        let idm_act_gflop = steps * action_pass(3.0 * tpf);
        record(
            "idm_action_steps",
            idm_act_ms,
            idm_act_gflop,
            steps * action_params,
        );
        let chunk_ff = (ms + cached_ms) * depth_scale;
        let chunk_idm = (dream_ms + idm_prefill_ms + idm_act_ms) * depth_scale;
        for &f in &a.vr_fraction {
            let per_chunk_ms = (1.0 - f) * chunk_ff + f * chunk_idm;
            chunks.push((b, f, bf / per_chunk_ms * 1e3));
        }
    }
    Ok(Report {
        config: a.config.clone(),
        device: format!("{:?} {}", a.bench.device, a.bench.dtype),
        parameters: params,
        build_s,
        weights,
        peak_rss_mib: peak,
        save_s,
        modules,
        chunks_per_s: chunks,
        cache_ratio: ratios,
    })
}
