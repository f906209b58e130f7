//! `adawam-load qwen3vl`: the text reasoner's cost in process, with random
//! weights of Qwen3-VL-4B's shapes (or fewer layers, scaled back): the
//! vision tower over two 256×256 views per row, the prompt prefill, and the
//! greedy decode steps over the slotted KV cache at each batch size, with
//! the decode step's weight-bandwidth roofline (`--bandwidth-gbs`) and
//! compute roofline (`--peak-tflops`).

use std::time::Instant;

use adawam_models::qwen3_vl::text::{DecodeRow, PrefillRow};
use adawam_models::qwen3_vl::{Qwen3VlConfig, TextModel, VisionTower};
use adawam_models::tensor_source::{Recorded, TensorSource};
use anyhow::{Context, Result};
use serde::Serialize;
use tch::{Kind, Tensor};

/// Options.
#[derive(clap::Args, Debug)]
pub struct Qwen3VlArgs {
    #[command(flatten)]
    bench: crate::fastwam::BenchArgs,
    /// Keep only this many language-model and vision layers (0 = all);
    /// per-layer costs scale linearly, the report scales them back.
    #[arg(long, default_value_t = 0)]
    layers: i64,
    /// Prompt tokens per row (two 256×256 views are 128 visual tokens).
    #[arg(long, default_value_t = 190)]
    prompt: i64,
    /// Decode steps timed per batch (a subtask of ~24 tokens).
    #[arg(long, default_value_t = 24)]
    tokens: i64,
}

/// One batch size.
#[derive(Debug, Serialize)]
pub struct BatchTime {
    /// Rows.
    pub batch: i64,
    /// Vision tower over the rows' two views, ms (full depth).
    pub vision_ms: f64,
    /// Prompt prefill, ms (full depth).
    pub prefill_ms: f64,
    /// One decode step, ms (full depth).
    pub decode_step_ms: f64,
    /// Generated tokens per second over all rows.
    pub tokens_per_s: f64,
    /// A whole subtask (vision, prefill, `tokens` steps), ms.
    pub subtask_ms: f64,
    /// Lower bound of a decode step: every weight read once, ms.
    pub decode_bandwidth_floor_ms: f64,
    /// Lower bound of a decode step from its FLOPs, ms.
    pub decode_compute_floor_ms: f64,
}

/// The report.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Device and dtype.
    pub device: String,
    /// Layers built (of 36 / 24).
    pub layers: (i64, i64),
    /// Language-model parameters at full depth.
    pub text_parameters: f64,
    /// Vision parameters at full depth.
    pub vision_parameters: f64,
    /// Seconds to build the random weights.
    pub build_s: f64,
    /// KV-cache bytes per row (prompt + tokens positions), full depth.
    pub kv_bytes_per_row: f64,
    /// Per batch size.
    pub batches: Vec<BatchTime>,
}

/// Elements of the drawn tensors whose names start with `prefix`.
pub(crate) fn elements(t: &[(String, Tensor)], prefix: &str) -> f64 {
    t.iter()
        .filter(|(n, _)| n.starts_with(prefix))
        .map(|(_, t)| t.numel() as f64)
        .sum()
}

fn sync(device: tch::Device) {
    if let tch::Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Qwen3-VL's vision tower and language model of `cfg` with seeded random
/// weights under the hub's names, and the tensors drawn (shared by
/// `qwen3vl` and `plan`).
pub fn random_model(
    cfg: &Qwen3VlConfig,
    seed: i64,
    dev: tch::Device,
    kind: Kind,
) -> (VisionTower, TextModel, Recorded) {
    let (mut src, rec) = TensorSource::random_recorded(seed, dev, kind);
    tch::no_grad(|| {
        let vision = src.scoped("model.visual", |s| VisionTower::take(s, &cfg.vision_config));
        let text = TextModel::take(&mut src, &cfg.text_config, cfg.tie_word_embeddings);
        (vision, text, rec)
    })
}

/// Runs the measurements.
pub fn run(a: &Qwen3VlArgs) -> Result<Report> {
    if a.bench.torch_threads > 0 {
        tch::set_num_threads(a.bench.torch_threads);
    }
    let mut cfg = Qwen3VlConfig::qwen3_vl_4b();
    let (full_text, full_vision) = (cfg.text_config.num_hidden_layers, cfg.vision_config.depth);
    if a.layers > 0 {
        cfg.text_config.num_hidden_layers = a.layers.min(full_text).max(3);
        cfg.vision_config.depth = a.layers.min(full_vision).max(1);
        cfg.vision_config.deepstack_visual_indexes = (0..cfg.vision_config.depth.min(3)).collect();
    }
    cfg.validate().context("the benchmark's config")?;
    let (dev, kind) = (a.bench.device, a.bench.dtype.kind());
    let text_scale = full_text as f64 / cfg.text_config.num_hidden_layers as f64;
    let vision_scale = full_vision as f64 / cfg.vision_config.depth as f64;
    let t0 = Instant::now();
    let (vision, text, rec) = random_model(&cfg, 7, dev, kind);
    let build_s = t0.elapsed().as_secs_f64();
    let tensors = rec.borrow();
    let per_layer = |prefix: &str| elements(&tensors, prefix);
    let vis_blocks = per_layer("model.visual.blocks.");
    let vis_other = per_layer("model.visual.") - vis_blocks;
    let txt_layers = per_layer("model.language_model.layers.");
    let txt_other = per_layer("model.language_model.") - txt_layers;
    let text_parameters = txt_layers * text_scale + txt_other;
    let vision_parameters = vis_blocks * vision_scale + vis_other;
    drop(tensors);
    let tc = &cfg.text_config;
    let positions = a.prompt + a.tokens + 1;
    let kv_bytes_per_row = (2 * full_text * tc.num_key_value_heads * tc.head_dim * positions)
        as f64
        * kind.elt_size_in_bytes() as f64;
    let elt = kind.elt_size_in_bytes() as f64;
    let mut batches = Vec::new();
    for &b in &a.bench.batch {
        let mut cache = text.new_cache(b, positions);
        let views = 2 * b;
        let patch = 3 * 2 * 16 * 16;
        let pixels = Tensor::randn([views * 256, patch], (Kind::Float, dev));
        let grids = vec![[1, 16, 16]; views as usize];
        let embeds = Tensor::randn([a.prompt, tc.hidden_size], (kind, dev)) * 0.1;
        let pos = Tensor::arange(a.prompt, (Kind::Int64, dev))
            .unsqueeze(0)
            .expand([3, a.prompt], false);
        // The decode step's layers (scaled to full depth) and its logits
        // head (151 936 × 2560, not per layer) are timed apart.
        let (mut vis, mut pre, mut step, mut head) = (0.0, 0.0, 0.0, 0.0);
        for it in 0..=a.bench.iters {
            let t = Instant::now();
            tch::no_grad(|| vision.forward(&pixels, &grids));
            sync(dev);
            let v = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let rows: Vec<PrefillRow<'_>> = (0..b)
                .map(|slot| PrefillRow {
                    slot,
                    embeds: &embeds,
                    positions: &pos,
                    visual: None,
                    deepstack: &[],
                })
                .collect();
            let hidden = tch::no_grad(|| text.prefill(&mut cache, &rows));
            let _ = tch::no_grad(|| text.logits(&hidden.narrow(1, a.prompt - 1, 1)));
            sync(dev);
            let p = t.elapsed().as_secs_f64();
            let (mut s, mut hd) = (0.0, 0.0);
            for k in 0..a.tokens {
                let decode: Vec<DecodeRow> = (0..b)
                    .map(|slot| DecodeRow {
                        slot,
                        cached: a.prompt + k,
                        token: 100 + k,
                        position: a.prompt + k,
                    })
                    .collect();
                let t = Instant::now();
                let h = tch::no_grad(|| text.decode(&mut cache, &decode));
                sync(dev);
                s += t.elapsed().as_secs_f64();
                let t = Instant::now();
                let _ = tch::no_grad(|| text.logits(&h).argmax(-1, false));
                sync(dev);
                hd += t.elapsed().as_secs_f64();
            }
            if it > 0 {
                vis += v;
                pre += p;
                step += s / a.tokens as f64;
                head += hd / a.tokens as f64;
            }
        }
        let n = a.bench.iters as f64;
        let (vision_ms, prefill_ms, decode_step_ms) = (
            1e3 * vis / n * vision_scale,
            1e3 * pre / n * text_scale,
            1e3 * (step / n * text_scale + head / n),
        );
        // A decode step reads every language-model weight once (the tied
        // head included) and does ~2 FLOPs per weight per row.
        let bw_floor = if a.bench.bandwidth_gbs > 0.0 {
            1e3 * text_parameters * elt / (a.bench.bandwidth_gbs * 1e9)
        } else {
            0.0
        };
        let flop_floor = if a.bench.peak_tflops > 0.0 {
            1e3 * 2.0 * text_parameters * b as f64 / (a.bench.peak_tflops * 1e12)
        } else {
            0.0
        };
        batches.push(BatchTime {
            batch: b,
            vision_ms,
            prefill_ms,
            decode_step_ms,
            tokens_per_s: b as f64 * 1e3 / decode_step_ms,
            subtask_ms: vision_ms + prefill_ms + a.tokens as f64 * decode_step_ms,
            decode_bandwidth_floor_ms: bw_floor,
            decode_compute_floor_ms: flop_floor,
        });
    }
    Ok(Report {
        device: format!("{:?} {}", dev, a.bench.dtype),
        layers: (tc.num_hidden_layers, cfg.vision_config.depth),
        text_parameters,
        vision_parameters,
        build_s,
        kv_bytes_per_row,
        batches,
    })
}
