//! `adawam`: the AdaWAM Serve command-line tool.
//!
//! * `adawam serve` serves the model over gRPC, HTTP and openpi (`serve`, over `adawam_api` and `adawam_engine`).
//! * `adawam run` loads a model (the embedded default unless `--model-dir`),
//!   runs the batched adaptive step on an observation (PNG/JPEG files or a
//!   built-in synthetic scene), and prints the action chunk, the router
//!   decisions and the per-module timings.
//! * `adawam init-model` writes an untrained model directory whose weights
//!   come from a fixed seed (the embedded default is trained instead:
//!   `scripts/train-default.sh`).
//! * `adawam inspect` prints a model's config summary and every tensor name
//!   and shape (the table in `docs/model-format.md` is its output).
//! * `adawam convert-fastwam` turns Fast-WAM's released files into a model
//!   directory; `adawam run --model-dir` runs one (docs/models/fastwam.md).

use std::path::PathBuf;
use std::time::Instant;

use crate::config::ModelArgs;
use adawam_models::{
    presets, tokenizer, ActionChunk, AdaWam, ImageU8, ModelConfig, Observation, ReasoningMode,
    StagedModel, StepRequest,
};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

/// `println!` that returns the write error instead of panicking, so that a
/// closed stdout (`adawam run | head`) ends the command quietly.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

mod config;
mod fastwam_cmd;
mod scene;
mod serve;

/// AdaWAM Serve: adaptive multimodal reasoning for World Action Models.
#[derive(Parser, Debug)]
#[command(name = "adawam", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Serve the model over gRPC and HTTP.
    Serve(Box<config::ServeArgs>),
    /// Load a model, run the adaptive step on an observation, print the chunk.
    Run(RunArgs),
    /// Write a model directory with weights drawn from a fixed seed.
    InitModel(InitArgs),
    /// Print a model's config and its tensor names and shapes.
    Inspect(InspectArgs),
    /// Convert Fast-WAM's released checkpoint, VAE, umT5 encoder and
    /// tokenizer into a model directory.
    ConvertFastwam(fastwam_cmd::ConvertArgs),
}

#[derive(clap::Args, Debug)]
struct RunArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Task instruction l.
    #[arg(
        long,
        default_value = "put both the red cube and the blue cylinder in the basket"
    )]
    task: String,
    /// Episode seed (selects every noise draw).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// adaptive, always_visual, action_only, no_text_reasoning,
    /// no_visual_reasoning, or forced:tr=0|1,vr=0|1.
    #[arg(long, default_value = "adaptive")]
    mode: ReasoningMode,
    /// Consecutive steps (chunks) of the episode.
    #[arg(long, default_value_t = 1)]
    steps: usize,
    /// Run B copies of the session as one batch (seeds seed..seed+B).
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Camera image as CAMERA=FILE (PNG or JPEG; resized to the model's
    /// resolution). Cameras not given use the synthetic scene.
    #[arg(long = "image", value_name = "CAMERA=FILE")]
    images: Vec<String>,
    /// Proprio state, comma-separated (default: zeros).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    state: Option<Vec<f32>>,
    /// Write decoded dream frames (when <VR> fires) as PNG files here.
    #[arg(long)]
    dreams_dir: Option<PathBuf>,
    /// Print JSON (one object per chunk) instead of text.
    #[arg(long)]
    json: bool,
    /// Fast-WAM: write every stage's output (VAE latent, text embedding,
    /// first action velocity, normalized and final actions, dreamed
    /// latents) to this safetensors file (names in docs/models/fastwam.md).
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Fast-WAM: the initial noise from this safetensors file
    /// (`action_noise` [H, A], `video_noise` [C, 3, h, w] for IDM).
    #[arg(long)]
    noise_file: Option<PathBuf>,
    /// Fast-WAM: upstream's noise convention, a CPU generator seeded with
    /// --seed at every chunk (upstream's evaluation uses 42), instead of the
    /// per-session counter-based noise.
    #[arg(long)]
    reference_noise: bool,
}

#[derive(clap::Args, Debug)]
struct InitArgs {
    /// Output model directory (required: with a default, a run in a
    /// checkout overwrote the embedded, trained model).
    #[arg(long)]
    out: PathBuf,
    /// Seed of libtorch's generator for the initial weights.
    #[arg(long, default_value_t = presets::DEFAULT_SEED)]
    seed: i64,
    /// Architecture preset: tiny (the embedded default's).
    #[arg(long, default_value = "tiny")]
    preset: String,
}

#[derive(clap::Args, Debug)]
struct InspectArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Print the tensor table as Markdown rows (for docs/model-format.md).
    #[arg(long)]
    markdown: bool,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if let Command::Serve(args) = cli.command {
        serve::init_logging(args.log_format);
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .thread_name("adawam-io")
            .build()
            .context("starting the tokio runtime")?;
        return rt.block_on(serve::serve(*args));
    }
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Command::Serve(_) => Ok(()),
        Command::Run(a) => run(a),
        Command::InitModel(a) => init_model(a),
        Command::Inspect(a) => inspect(a),
        Command::ConvertFastwam(a) => fastwam_cmd::convert_cmd(a),
    };
    match result {
        // The reader went away (`| head`): not an error of ours.
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            Ok(())
        }
        other => other,
    }
}

/// The `--image CAMERA=FILE` arguments, split.
fn camera_files(specs: &[String]) -> Result<Vec<(String, String)>> {
    specs
        .iter()
        .map(|spec| {
            spec.split_once('=')
                .map(|(c, p)| (c.to_string(), p.to_string()))
                .with_context(|| format!("--image {spec}: expected CAMERA=FILE"))
        })
        .collect()
}

/// A PNG or JPEG file as RGB, at its own size.
fn read_rgb(path: &str) -> Result<image::RgbImage> {
    Ok(image::open(path)
        .with_context(|| format!("reading image {path}"))?
        .to_rgb8())
}

/// An RGB image as the models take it.
fn to_image_u8(img: image::RgbImage) -> ImageU8 {
    ImageU8 {
        height: img.height() as usize,
        width: img.width() as usize,
        channels: 3,
        data: img.into_raw(),
    }
}

/// Writes an RGB image as a PNG file.
fn save_png(path: &std::path::Path, img: &ImageU8) -> Result<()> {
    image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
        .context("image buffer")?
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}

fn load_image(path: &str, h: usize, w: usize) -> Result<ImageU8> {
    let img = read_rgb(path)?;
    let img = if img.height() as usize != h || img.width() as usize != w {
        image::imageops::resize(
            &img,
            w as u32,
            h as u32,
            image::imageops::FilterType::Triangle,
        )
    } else {
        img
    };
    Ok(to_image_u8(img))
}

fn observation(cfg: &ModelConfig, args: &RunArgs, step: usize) -> Result<Observation> {
    let spec = &cfg.observation;
    let files = camera_files(&args.images)?;
    let mut images = Vec::new();
    for (cam, path) in &files {
        images.push((
            cam.clone(),
            load_image(path, spec.image_height, spec.image_width)?,
        ));
    }
    for (ci, cam) in spec.cameras.iter().enumerate() {
        if !files.iter().any(|(c, _)| c == cam) {
            images.push((
                cam.clone(),
                scene::render(spec.image_height, spec.image_width, ci, step),
            ));
        }
    }
    let state = args
        .state
        .clone()
        .unwrap_or_else(|| vec![0.0; spec.state_dim]);
    Ok(Observation { images, state })
}

fn run(args: RunArgs) -> Result<()> {
    if args.model.is_fastwam() {
        return fastwam_cmd::run(&args);
    }
    if args.dump.is_some() || args.noise_file.is_some() || args.reference_noise {
        bail!("--dump, --noise-file and --reference-noise apply to Fast-WAM model directories");
    }
    let t_load = Instant::now();
    let model = args.model.load()?;
    let load_ms = t_load.elapsed().as_secs_f64() * 1e3;
    let cfg = model.config().clone();
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    if !args.json {
        out!(
            "model {} ({}) from {}: {:.2}M parameters on {:?} {:?}, loaded in {load_ms:.0} ms",
            cfg.name,
            args.mode,
            model.origin(),
            model.parameter_count() as f64 / 1e6,
            model.device(),
            model.kind(),
        )?;
        out!("task: {:?}", args.task)?;
    }
    let mut episodes = (0..args.batch)
        .map(|i| model.new_episode(&args.task, args.seed + i as u64))
        .collect::<Result<Vec<_>, _>>()
        .context("starting the episode")?;
    for step in 0..args.steps {
        let obs = model
            .prepare(&observation(&cfg, &args, step)?)
            .context("observation")?;
        let want_dreams = args.dreams_dir.is_some();
        let batch: Vec<StepRequest<'_>> = episodes
            .iter()
            .map(|e| StepRequest {
                episode: e,
                observation: &obs,
                mode: args.mode,
                return_dreams: want_dreams,
            })
            .collect();
        let t0 = Instant::now();
        let outputs = model.step(&batch).context("adaptive step")?;
        let wall = t0.elapsed();
        let mut next = Vec::with_capacity(outputs.len());
        for (i, out) in outputs.into_iter().enumerate() {
            if let Some(dir) = &args.dreams_dir {
                write_dreams(dir, i, &out.chunk)?;
            }
            if args.json {
                out!(
                    "{}",
                    serde_json::to_string(&chunk_json(i, &out.chunk, wall))?
                )?;
            } else {
                print_chunk(i, &out.chunk, wall, args.batch)?;
            }
            next.push(out.episode);
        }
        episodes = next;
    }
    Ok(())
}

fn chunk_json(sample: usize, c: &ActionChunk, wall: std::time::Duration) -> serde_json::Value {
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    let rows: Vec<&[f32]> = c.actions.chunks(c.action_dim).collect();
    serde_json::json!({
        "sample": sample,
        "step": c.step,
        "actions": rows,
        "router": c.router,
        "subtask": c.subtask,
        "dream_frames": c.dreams.len(),
        "timings_ms": {
            "encoder": ms(c.timings.encoder),
            "router": ms(c.timings.router),
            "text_reasoner": ms(c.timings.text_reasoner),
            "video_dit": ms(c.timings.video_dit),
            "action_dit": ms(c.timings.action_dit),
            "step_wall": ms(wall),
        }
    })
}

fn print_chunk(
    sample: usize,
    c: &ActionChunk,
    wall: std::time::Duration,
    batch: usize,
) -> Result<()> {
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    let r = &c.router;
    let who = if batch > 1 {
        format!(" sample {sample}")
    } else {
        String::new()
    };
    out!(
        "\nstep {}{who}: <TR> p={:.3} {}  <VR> p={:.3} {}",
        c.step,
        r.text_prob,
        if r.text { "FIRED" } else { "off" },
        r.visual_prob,
        if r.visual { "FIRED" } else { "off" },
    )?;
    out!("  subtask: {:?}", c.subtask)?;
    let t = &c.timings;
    out!(
        "  compute ms: encoder {:.2}  router {:.2}  text {:.2}  video {:.2}  action {:.2}  (step wall {:.2})",
        ms(t.encoder),
        ms(t.router),
        ms(t.text_reasoner),
        ms(t.video_dit),
        ms(t.action_dit),
        ms(wall)
    )?;
    if !c.dreams.is_empty() {
        out!("  dreams: {} frames", c.dreams.len())?;
    }
    out!("  actions ({} x {}):", c.horizon, c.action_dim)?;
    for (h, row) in c.actions.chunks(c.action_dim).enumerate() {
        let cells: Vec<String> = row.iter().map(|v| format!("{v:+.3}")).collect();
        out!("    {h:>2}: {}", cells.join(" "))?;
    }
    Ok(())
}

fn write_dreams(dir: &std::path::Path, sample: usize, c: &ActionChunk) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for d in &c.dreams {
        let p = dir.join(format!(
            "s{sample}_step{}_t+{}_{}.png",
            c.step, d.future, d.camera
        ));
        save_png(&p, &d.image)?;
    }
    Ok(())
}

fn init_model(a: InitArgs) -> Result<()> {
    let config = match a.preset.as_str() {
        "tiny" => presets::tiny(),
        other => bail!("--preset {other}: the only preset with a CPU-sized model is `tiny`"),
    };
    let tok = tokenizer::word_level_json(tokenizer::DEFAULT_WORDS);
    let model = AdaWam::seeded(config, tok.as_bytes(), a.seed).context("building the model")?;
    model
        .save_dir(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    out!(
        "wrote {} ({} parameters, seed {})",
        a.out.display(),
        model.parameter_count(),
        a.seed
    )?;
    Ok(())
}

fn inspect(a: InspectArgs) -> Result<()> {
    if a.model.is_fastwam() {
        return fastwam_cmd::inspect(&a.model, a.markdown);
    }
    let model = a.model.load()?;
    let shapes = adawam_models::weights::parameter_shapes(model.var_store());
    if a.markdown {
        out!("| tensor | shape |")?;
        out!("|---|---|")?;
        for (name, shape) in &shapes {
            let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
            out!("| `{name}` | [{}] |", dims.join(", "))?;
        }
        return Ok(());
    }
    let cfg = model.config();
    out!("model: {} from {}", cfg.name, model.origin())?;
    out!(
        "cameras: {:?} at {}x{}, state {}, actions {} x {}",
        cfg.observation.cameras,
        cfg.observation.image_height,
        cfg.observation.image_width,
        cfg.observation.state_dim,
        cfg.action.chunk_len,
        cfg.action.action_dim
    )?;
    out!("latent tokens per frame: {}", cfg.tokens_per_frame())?;
    for prefix in [
        "visual_encoder",
        "text_encoder",
        "router",
        "text_reasoner",
        "video_dit",
        "action_dit",
    ] {
        let n: i64 = shapes
            .iter()
            .filter(|(k, _)| k.starts_with(&format!("{prefix}.")))
            .map(|(_, s)| s.iter().product::<i64>())
            .sum();
        out!("  {prefix:<15} {n:>10} parameters")?;
    }
    out!(
        "  {:<15} {:>10} parameters",
        "total",
        model.parameter_count()
    )?;
    Ok(())
}
