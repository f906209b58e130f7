//! The Fast-WAM commands of the `adawam` binary: `adawam convert-fastwam`
//! (the released files into a model directory) and the Fast-WAM path of
//! `adawam run` (one or more chunks in process, every stage's output
//! optionally written to a safetensors file).

use std::path::PathBuf;
use std::time::Instant;

use adawam_models::fastwam::convert::{convert, AdaWamSources, Sources};
use adawam_models::fastwam::layout::Layout;
use adawam_models::fastwam::policy::write_stages;
use adawam_models::fastwam::text_reasoner::TextReasonerConfig;
use adawam_models::fastwam::{ChunkMode, NoiseSpec, PolicyInput, PolicyOutput};
use adawam_models::{ImageU8, ReasoningMode};
use anyhow::{bail, Context, Result};

use crate::RunArgs;

/// `adawam convert-fastwam`.
#[derive(clap::Args, Debug)]
pub struct ConvertArgs {
    /// The Fast-WAM checkpoint, e.g. `libero_uncond_2cam224.pt`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Its normalization statistics, e.g. `libero_uncond_2cam224_dataset_stats.json`.
    #[arg(long)]
    stats: PathBuf,
    /// The Wan2.2 VAE: `Wan2.2_VAE.pth` or `.safetensors`.
    #[arg(long)]
    vae: PathBuf,
    /// The umT5 encoder: `models_t5_umt5-xxl-enc-bf16.pth` or `.safetensors`.
    #[arg(long)]
    text_encoder: PathBuf,
    /// umT5's `tokenizer.json`, or the folder holding it (`google/umt5-xxl`).
    #[arg(long)]
    tokenizer: PathBuf,
    /// The embodiment the checkpoint was trained on: libero or robotwin.
    #[arg(long, value_parser = parse_layout)]
    layout: Layout,
    /// Width of one attention head (128 for every Wan2.2 model).
    #[arg(long, default_value_t = 128)]
    attn_head_dim: i64,
    /// AdaWAM: the Qwen3-VL text reasoner in the hub's layout
    /// (`Qwen/Qwen3-VL-4B-Instruct`, or a fine-tuned one saved by
    /// `save_pretrained`). With it the checkpoint must also hold a `router`
    /// entry, and the output is an `adawam` model directory.
    #[arg(long)]
    text_reasoner: Option<PathBuf>,
    /// AdaWAM: the router's `<TR>` and `<VR>` thresholds.
    #[arg(long, num_args = 2, value_names = ["TR", "VR"], default_values_t = [0.5, 0.5])]
    router_thresholds: Vec<f32>,
    /// Output model directory.
    #[arg(long)]
    out: PathBuf,
}

fn parse_layout(s: &str) -> Result<Layout, String> {
    match s {
        "libero" => Ok(Layout::Libero),
        "robotwin" => Ok(Layout::Robotwin),
        other => Err(format!("layout `{other}`: expected libero or robotwin")),
    }
}

/// Converts and prints what was written.
pub fn convert_cmd(a: ConvertArgs) -> Result<()> {
    let t0 = Instant::now();
    let src = Sources {
        checkpoint: a.checkpoint,
        dataset_stats: a.stats,
        vae: a.vae,
        text_encoder: a.text_encoder,
        tokenizer: a.tokenizer,
        layout: a.layout,
        attn_head_dim: a.attn_head_dim,
        latents_stats: None,
        adawam: a.text_reasoner.map(|dir| AdaWamSources {
            thresholds: (
                a.router_thresholds.first().copied().unwrap_or(0.5),
                a.router_thresholds.get(1).copied().unwrap_or(0.5),
            ),
            text_reasoner: dir,
            reasoner: TextReasonerConfig::default(),
        }),
    };
    let report = convert(&src, &a.out).context("converting the Fast-WAM release")?;
    let c = &report.config;
    out!(
        "wrote {} in {:.1} s: video expert {} layers x {} wide, action expert {} x {}, {}-D actions, {}-D state",
        a.out.display(),
        t0.elapsed().as_secs_f64(),
        c.video_dit.num_layers,
        c.video_dit.hidden_dim,
        c.action_dit.num_layers,
        c.action_dit.hidden_dim,
        c.action_dit.action_dim,
        c.proprio_dim
    )?;
    for (file, n) in &report.tensors {
        out!("  {file}: {n} tensors")?;
    }
    if report.dropped > 0 {
        out!(
            "  ({} VAE decoder tensors not used by the policy were left out)",
            report.dropped
        )?;
    }
    Ok(())
}

fn chunk_mode(mode: ReasoningMode) -> Result<ChunkMode> {
    match mode {
        ReasoningMode::ActionOnly => Ok(ChunkMode::FirstFrame),
        ReasoningMode::AlwaysVisual => Ok(ChunkMode::Idm),
        other => bail!(
            "--mode {other}: `adawam run` has no router: it runs the backbone's two inference modes; use action_only (first-frame inference) or always_visual (IDM). An AdaWAM directory's router and text reasoner run under `adawam serve`"
        ),
    }
}

fn images(args: &RunArgs, layout: Layout, step: usize) -> Result<Vec<(String, ImageU8)>> {
    let mut out = Vec::new();
    for (cam, path) in crate::camera_files(&args.images)? {
        out.push((cam, crate::to_image_u8(crate::read_rgb(&path)?)));
    }
    for (i, view) in layout.views().iter().enumerate() {
        if !out.iter().any(|(c, _)| c == view.camera) {
            let (h, w) = view.size;
            out.push((
                view.camera.to_string(),
                crate::scene::render(h as usize, w as usize, i, step),
            ));
        }
    }
    Ok(out)
}

/// Writes decoded dream frames as `s{sample}_step{step}_f{t}.png` (frame 0
/// is the current view, reconstructed).
fn write_frames(
    dir: &std::path::Path,
    step: usize,
    sample: usize,
    frames: &[ImageU8],
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (t, f) in frames.iter().enumerate() {
        crate::save_png(&dir.join(format!("s{sample}_step{step}_f{t}.png")), f)?;
    }
    Ok(())
}

/// `adawam run` on a Fast-WAM model directory.
pub fn run(args: &RunArgs) -> Result<()> {
    let t0 = Instant::now();
    let policy = args.model.load_fastwam()?;
    let dir = std::path::Path::new(policy.origin());
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mode = chunk_mode(args.mode)?;
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let cfg = policy.config();
    if !args.json {
        out!(
            "Fast-WAM ({:?}, {:?}) from {}: {}-layer experts, {:?} on {:?}, loaded in {load_ms:.0} ms",
            policy.layout(),
            mode,
            dir.display(),
            cfg.video_dit.num_layers,
            policy.core().kind(),
            policy.core().device()
        )?;
    }
    let given = args
        .noise_file
        .as_ref()
        .map(|p| NoiseSpec::from_file(p))
        .transpose()
        .context("--noise-file")?;
    let state = match &args.state {
        Some(s) => s.clone(),
        None => vec![0.0; cfg.proprio_dim as usize],
    };
    let mut dump: Vec<(String, PolicyOutput)> = Vec::new();
    for step in 0..args.steps {
        let imgs = images(args, policy.layout(), step)?;
        let batch: Vec<PolicyInput<'_>> = (0..args.batch)
            .map(|i| PolicyInput {
                images: &imgs,
                state: &state,
                task: &args.task,
                noise: match (&given, args.reference_noise) {
                    (Some(g), _) => g.clone(),
                    (None, true) => NoiseSpec::Reference {
                        seed: args.seed + i as u64,
                    },
                    (None, false) => NoiseSpec::Seeded {
                        seed: args.seed + i as u64,
                        step: step as u64,
                    },
                },
            })
            .collect();
        let t = Instant::now();
        let outs = policy.act(&batch, mode).context("Fast-WAM chunk")?;
        let wall_ms = t.elapsed().as_secs_f64() * 1e3;
        for (i, o) in outs.iter().enumerate() {
            let rows: Vec<&[f32]> = o.actions.chunks(o.action_dim).collect();
            if args.json {
                out!(
                    "{}",
                    serde_json::json!({"sample": i, "step": step, "actions": rows, "chunk_wall_ms": wall_ms})
                )?;
            } else {
                out!(
                    "\nstep {step} sample {i}: {} x {} actions in {wall_ms:.1} ms (whole batch)",
                    o.horizon,
                    o.action_dim
                )?;
                for r in rows.iter().take(4) {
                    let cells: Vec<String> = r.iter().map(|v| format!("{v:+.4}")).collect();
                    out!("  [{}]", cells.join(", "))?;
                }
                if o.horizon > 4 {
                    out!("  ... {} more rows", o.horizon - 4)?;
                }
            }
        }
        if let Some(dir) = &args.dreams_dir {
            for (i, o) in outs.iter().enumerate() {
                if let Some(video) = &o.stages.video {
                    write_frames(
                        dir,
                        step,
                        i,
                        &policy.decode_dreams(video).context("decoding the dream")?,
                    )?;
                }
            }
        }
        if args.dump.is_some() {
            dump.extend(
                outs.into_iter()
                    .enumerate()
                    .map(|(i, o)| (format!("step{step}.sample{i}"), o)),
            );
        }
    }
    if let Some(path) = &args.dump {
        let refs: Vec<(String, &PolicyOutput)> = dump.iter().map(|(p, o)| (p.clone(), o)).collect();
        let n = write_stages(path, &refs).with_context(|| format!("writing {}", path.display()))?;
        if !args.json {
            out!("\nwrote {n} stage tensors to {}", path.display())?;
        }
    }
    Ok(())
}

/// `adawam inspect` on a Fast-WAM model directory: loads it strictly, then
/// prints the config summary and every file's tensor names and shapes.
pub fn inspect(model: &crate::config::ModelArgs, markdown: bool) -> Result<()> {
    use adawam_models::fastwam::policy::{TEXT_ENCODER_FILE, VAE_FILE};
    use adawam_models::model::WEIGHTS_FILE;
    use adawam_models::tensor_source::TensorSource;
    let policy = model.load_fastwam()?;
    let dir = std::path::Path::new(policy.origin());
    let c = policy.config();
    if !markdown {
        out!("Fast-WAM ({:?}) from {}", policy.layout(), dir.display())?;
        out!(
            "video expert: {} layers x {} (FFN {}), {} heads x {}; action expert: {} layers x {} (FFN {}); {}-D actions x {}, {}-D state",
            c.video_dit.num_layers,
            c.video_dit.hidden_dim,
            c.video_dit.ffn_dim,
            c.video_dit.num_heads,
            c.video_dit.attn_head_dim,
            c.action_dit.num_layers,
            c.action_dit.hidden_dim,
            c.action_dit.ffn_dim,
            c.action_dit.action_dim,
            c.action_horizon,
            c.proprio_dim
        )?;
    }
    for file in [WEIGHTS_FILE, VAE_FILE, TEXT_ENCODER_FILE] {
        let shapes = TensorSource::shapes(&dir.join(file))?;
        let params: i64 = shapes.iter().map(|(_, s)| s.iter().product::<i64>()).sum();
        if markdown {
            out!("\n`{file}`\n\n| tensor | shape |\n|---|---|")?;
        } else {
            out!(
                "\n{file}: {} tensors, {:.2}M parameters",
                shapes.len(),
                params as f64 / 1e6
            )?;
        }
        for (name, shape) in &shapes {
            let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
            if markdown {
                out!("| `{name}` | [{}] |", dims.join(", "))?;
            } else {
                out!("  {name} [{}]", dims.join(", "))?;
            }
        }
    }
    Ok(())
}
