//! Converts Fast-WAM's released files into a model directory.
//!
//! Inputs: the checkpoint (`libero_uncond_2cam224.pt`: a `torch.save` of
//! `{"mot": state_dict, "proprio_encoder": state_dict, "step", "torch_dtype"}`),
//! its `dataset_stats.json`, the Wan2.2 VAE (`Wan2.2_VAE.pth` or
//! `.safetensors`), the umT5 encoder (`models_t5_umt5-xxl-enc-bf16.pth` or
//! `.safetensors`) and the umT5 `tokenizer.json`. PyTorch pickles are read
//! by candle's reader (no Python needed); the architecture is read off the
//! tensor shapes, so any Fast-WAM-layout checkpoint converts.
//!
//! Output (docs/model-format.md, "Fast-WAM"): `config.json`,
//! `model.safetensors` (`mot.mixtures.*`, `proprio_encoder.*`),
//! `vae.safetensors` (`encoder.*`, `conv1.*`, and the decoder's
//! `decoder.*`, `conv2.*` when the file has it),
//! `text_encoder.safetensors`, `tokenizer.json`. Tensors keep their stored
//! dtype (bf16 for the release). Conversion holds one output file's tensors
//! in memory at a time (about 12 GB for the release's experts).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::pickle::PthTensors;

use super::action_dit::ActionDitConfig;
use super::layout::{Layout, Normalization};
use super::model::{FastWamConfig, PipelineConfig, FAMILY};
use super::policy::{TEXT_ENCODER_FILE, VAE_FILE};
use super::text_encoder::TextEncoderConfig;
use super::vae::VaeConfig;
use super::video_dit::VideoDitConfig;
use crate::config::FlowConfig;
use crate::error::{ModelError, WeightError};
use crate::model::{CONFIG_FILE, TOKENIZER_FILE, WEIGHTS_FILE};

/// The Wan2.2 VAE's per-channel latent mean (its release's `vae/config.json`).
pub const WAN22_LATENTS_MEAN: [f64; 48] = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813,
    0.0891, 0.157, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108,
    -0.2158, 0.2502, -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.123, -0.0313,
    -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.052, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944,
    0.3573, -0.0548, -0.1681, -0.0667,
];
/// The Wan2.2 VAE's per-channel latent standard deviation.
pub const WAN22_LATENTS_STD: [f64; 48] = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.499, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
    0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
    0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.06, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
];

/// The released files to convert.
#[derive(Debug, Clone)]
pub struct Sources {
    /// The Fast-WAM checkpoint (`.pt`, nested `torch.save`).
    pub checkpoint: PathBuf,
    /// Its `dataset_stats.json`.
    pub dataset_stats: PathBuf,
    /// The Wan2.2 VAE (`.pth` or `.safetensors`).
    pub vae: PathBuf,
    /// The umT5 encoder (`.pth` or `.safetensors`).
    pub text_encoder: PathBuf,
    /// umT5's `tokenizer.json`.
    pub tokenizer: PathBuf,
    /// The embodiment the checkpoint was trained on.
    pub layout: Layout,
    /// Width of one attention head (128 in every Wan2.2 model).
    pub attn_head_dim: i64,
    /// Per-channel latent statistics; `None` takes Wan2.2's.
    pub latents_stats: Option<(Vec<f64>, Vec<f64>)>,
    /// AdaWAM's additions; `None` converts plain Fast-WAM.
    pub adawam: Option<AdaWamSources>,
}

/// What an AdaWAM checkpoint adds to Fast-WAM's files.
#[derive(Debug, Clone)]
pub struct AdaWamSources {
    /// The router's thresholds (its width is read off the checkpoint's
    /// `router` entry: `fc1`, `fc2`, `out`, each `weight` and `bias`).
    pub thresholds: (f32, f32),
    /// The Qwen3-VL directory in the hub's layout (Qwen3-VL-4B-Instruct, or
    /// the fine-tuned reasoner saved with `save_pretrained`).
    pub text_reasoner: PathBuf,
    /// The reasoner's decode settings.
    pub reasoner: super::text_reasoner::TextReasonerConfig,
}

/// The files of a hub Qwen3-VL directory that a model directory keeps.
fn reasoner_files(dir: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let mut files = Vec::new();
    for name in [
        "config.json",
        "generation_config.json",
        "preprocessor_config.json",
        "tokenizer.json",
    ] {
        let p = dir.join(name);
        if !p.is_file() {
            return Err(fail(
                dir,
                format!("the text reasoner's `{name}` is missing"),
            ));
        }
        files.push(p);
    }
    let index = dir.join(crate::qwen3_vl::WEIGHTS_INDEX);
    if index.is_file() {
        let shards = crate::tensor_source::read_shard_index(&index)?.files;
        files.push(index);
        files.extend(shards.into_iter().map(|s| dir.join(s)));
    } else {
        files.push(dir.join(crate::qwen3_vl::WEIGHTS_FILE));
    }
    Ok(files)
}

/// What was written.
#[derive(Debug, Clone)]
pub struct Report {
    /// The config written.
    pub config: FastWamConfig,
    /// Tensors per output file.
    pub tensors: BTreeMap<String, usize>,
    /// Tensors of the VAE file that are neither encoder nor decoder.
    pub dropped: usize,
}

/// Raw tensors, name → (dtype, shape, little-endian bytes).
type Raw = BTreeMap<String, candle_core::Tensor>;

fn fail(path: &Path, msg: impl std::fmt::Display) -> ModelError {
    WeightError::Format(format!("{}: {msg}", path.display())).into()
}

/// Every tensor of a `.pt`/`.pth` pickle (under `key` if given) or a `.safetensors` file.
fn read_tensors(path: &Path, key: Option<&str>) -> Result<Raw, ModelError> {
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    if is_safetensors {
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .map_err(|e| fail(path, e))?;
        return Ok(map.into_iter().collect());
    }
    let pth = PthTensors::new(path, key).map_err(|e| fail(path, e))?;
    let mut out = BTreeMap::new();
    let names: Vec<String> = pth.tensor_infos().keys().cloned().collect();
    for name in names {
        let t = pth
            .get(&name)
            .map_err(|e| fail(path, format!("tensor `{name}`: {e}")))?
            .ok_or_else(|| fail(path, format!("tensor `{name}` vanished")))?;
        out.insert(name, t);
    }
    if out.is_empty() {
        let what = key.map_or(String::new(), |k| format!(" under key `{k}`"));
        return Err(fail(path, format!("no tensors found{what}")));
    }
    Ok(out)
}

fn shape(raw: &Raw, path: &Path, name: &str) -> Result<Vec<i64>, ModelError> {
    raw.get(name)
        .map(|t| t.dims().iter().map(|&d| d as i64).collect())
        .ok_or_else(|| fail(path, format!("missing tensor `{name}`")))
}

fn count_blocks(raw: &Raw, prefix: &str) -> i64 {
    (0..)
        .take_while(|i| raw.keys().any(|k| k.starts_with(&format!("{prefix}{i}."))))
        .count() as i64
}

fn write(path: &Path, tensors: &Raw) -> Result<(), ModelError> {
    let map: HashMap<String, candle_core::Tensor> = tensors
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    candle_core::safetensors::save(&map, path).map_err(|e| fail(path, e))
}

/// The experts' configs, read off the checkpoint's shapes.
fn expert_configs(
    mot: &Raw,
    path: &Path,
    head_dim: i64,
) -> Result<(VideoDitConfig, ActionDitConfig, i64), ModelError> {
    let v = "mixtures.video.";
    let a = "mixtures.action.";
    let patch = shape(mot, path, &format!("{v}patch_embedding.weight"))?;
    let q = shape(mot, path, &format!("{v}blocks.0.self_attn.q.weight"))?;
    if patch.len() != 5 || q[0] % head_dim != 0 {
        return Err(fail(path, format!("`{v}patch_embedding.weight` {patch:?} / attention width {} do not fit a Wan DiT with head width {head_dim}", q[0])));
    }
    let text_dim = shape(mot, path, &format!("{v}text_embedding.0.weight"))?[1];
    let head = shape(mot, path, &format!("{v}head.head.weight"))?;
    let p = patch[2] * patch[3] * patch[4];
    let video = VideoDitConfig {
        in_dim: patch[1],
        out_dim: head[0] / p,
        hidden_dim: patch[0],
        ffn_dim: shape(mot, path, &format!("{v}blocks.0.ffn.0.weight"))?[0],
        freq_dim: shape(mot, path, &format!("{v}time_embedding.0.weight"))?[1],
        num_heads: q[0] / head_dim,
        attn_head_dim: head_dim,
        num_layers: count_blocks(mot, &format!("{v}blocks.")),
        patch_size: [patch[2], patch[3], patch[4]],
        eps: 1e-6,
    };
    let enc = shape(mot, path, &format!("{a}action_encoder.weight"))?;
    let action = ActionDitConfig {
        action_dim: enc[1],
        hidden_dim: enc[0],
        ffn_dim: shape(mot, path, &format!("{a}blocks.0.ffn.0.weight"))?[0],
        freq_dim: shape(mot, path, &format!("{a}time_embedding.0.weight"))?[1],
        num_heads: video.num_heads,
        attn_head_dim: head_dim,
        num_layers: count_blocks(mot, &format!("{a}blocks.")),
        eps: 1e-6,
    };
    Ok((video, action, text_dim))
}

/// The VAE file's encoder and decoder tensors (an optional `model.` prefix
/// or `model_state` wrapper removed), its config, and how many other
/// tensors were left out.
fn vae_part(
    path: &Path,
    stats: Option<(Vec<f64>, Vec<f64>)>,
) -> Result<(Raw, VaeConfig, usize), ModelError> {
    // Some releases wrap the state dict as `{"model_state": ...}`; when
    // neither form reads, the plain form's error is the one reported.
    let raw = match read_tensors(path, None) {
        Ok(r) => r,
        Err(plain) => read_tensors(path, Some("model_state")).map_err(|_| plain)?,
    };
    let total = raw.len();
    let kept: Raw = raw
        .into_iter()
        .map(|(k, t)| (k.strip_prefix("model.").map(str::to_string).unwrap_or(k), t))
        .filter(|(k, _)| {
            ["encoder.", "conv1.", "decoder.", "conv2."]
                .iter()
                .any(|p| k.starts_with(p))
        })
        .collect();
    let conv_in = shape(&kept, path, "encoder.conv1.weight")?;
    let quant = shape(&kept, path, "conv1.weight")?;
    let z_dim = quant[0] / 2;
    let dim = conv_in[0];
    let stages = count_blocks(&kept, "encoder.downsamples.");
    let mult: Vec<i64> = (0..stages)
        .map(|i| {
            let name = format!("encoder.downsamples.{i}.downsamples.0.residual.2.weight");
            shape(&kept, path, &name).map(|s| s[0] / dim)
        })
        .collect::<Result<_, _>>()?;
    let res_blocks = count_blocks(&kept, "encoder.downsamples.0.downsamples.") - 1;
    let temporal: Vec<bool> = (0..stages - 1)
        .map(|i| {
            kept.contains_key(&format!(
                "encoder.downsamples.{i}.downsamples.{res_blocks}.time_conv.weight"
            ))
        })
        .collect();
    let (latents_mean, latents_std) = match stats {
        Some(s) => s,
        None if z_dim == 48 => (WAN22_LATENTS_MEAN.to_vec(), WAN22_LATENTS_STD.to_vec()),
        None => {
            return Err(fail(
                path,
                format!("z_dim {z_dim} is not Wan2.2's 48: give the latent statistics"),
            ));
        }
    };
    let decoder_dim = kept
        .get("decoder.conv1.weight")
        .map(|t| t.dims()[0] as i64 / mult.last().copied().unwrap_or(1));
    let cfg = VaeConfig {
        decoder_dim,
        dim,
        z_dim,
        dim_mult: mult,
        num_res_blocks: res_blocks,
        temporal_downsample: temporal,
        patch_size: ((conv_in[1] / 3) as f64).sqrt() as i64,
        latents_mean,
        latents_std,
    };
    let dropped = total - kept.len();
    Ok((kept, cfg, dropped))
}

fn t5_config(raw: &Raw, path: &Path) -> Result<TextEncoderConfig, ModelError> {
    let emb = shape(raw, path, "token_embedding.weight")?;
    let q = shape(raw, path, "blocks.0.attn.q.weight")?;
    let pos = shape(raw, path, "blocks.0.pos_embedding.embedding.weight")?;
    Ok(TextEncoderConfig {
        vocab: emb[0],
        dim: emb[1],
        dim_attn: q[0],
        dim_ffn: shape(raw, path, "blocks.0.ffn.fc1.weight")?[0],
        num_heads: pos[1],
        num_layers: count_blocks(raw, "blocks."),
        num_buckets: pos[0],
        max_distance: 128,
        max_len: 128,
    })
}

/// Converts `src` into the model directory `out` (created if needed).
/// The result loads with [`super::FastWamPolicy::load`], strictly.
pub fn convert(src: &Sources, out: &Path) -> Result<Report, ModelError> {
    std::fs::create_dir_all(out).map_err(|e| ModelError::io(out, e))?;
    // AdaWAM's additions first: a missing reasoner file fails before the
    // experts are read.
    let (router, adawam, reasoner) = match &src.adawam {
        Some(a) => {
            let router = read_tensors(&src.checkpoint, Some("router"))?;
            let fc1 = shape(&router, &src.checkpoint, "fc1.weight")?;
            let config = super::model::AdaWamConfig {
                router: super::router::RouterConfig {
                    hidden: fc1[0],
                    text_threshold: a.thresholds.0,
                    visual_threshold: a.thresholds.1,
                },
                text_reasoner: a.reasoner.clone(),
            };
            let files = reasoner_files(&a.text_reasoner)?;
            (Some(router), Some(config), files)
        }
        None => (None, None, Vec::new()),
    };
    let mot = read_tensors(&src.checkpoint, Some("mot"))?;
    let proprio = read_tensors(&src.checkpoint, Some("proprio_encoder"))?;
    let (video, action, text_dim) = expert_configs(&mot, &src.checkpoint, src.attn_head_dim)?;
    let proprio_dim = shape(&proprio, &src.checkpoint, "weight")?[1];

    let stats_text = std::fs::read_to_string(&src.dataset_stats)
        .map_err(|e| ModelError::io(&src.dataset_stats, e))?;
    let normalization = Normalization::from_dataset_stats(&stats_text, src.layout.norm_mode())?;

    let (vae, vae_cfg, dropped) = vae_part(&src.vae, src.latents_stats.clone())?;
    let t5 = read_tensors(&src.text_encoder, None)?;
    let t5_cfg = t5_config(&t5, &src.text_encoder)?;

    let tok_path = if src.tokenizer.is_dir() {
        src.tokenizer.join(TOKENIZER_FILE)
    } else {
        src.tokenizer.clone()
    };
    let tok = std::fs::read(&tok_path).map_err(|e| ModelError::io(&tok_path, e))?;
    super::tokenizer::PromptTokenizer::from_json(&tok, t5_cfg.max_len as usize)
        .and_then(|t| t.check_vocab(t5_cfg.vocab))
        .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", tok_path.display())))?;

    let config = FastWamConfig {
        family: if adawam.is_some() {
            super::model::ADAWAM_FAMILY.into()
        } else {
            FAMILY.into()
        },
        adawam,
        video_dit: video,
        action_dit: action,
        text_dim,
        proprio_dim,
        action_horizon: 32,
        flow: FlowConfig::new(10, 5.0),
        pipeline: Some(PipelineConfig {
            layout: src.layout,
            turn_views_180: false,
            text_encoder: t5_cfg,
            vae: vae_cfg,
            normalization,
        }),
    };
    config.validate()?;

    let mut model: Raw = mot
        .into_iter()
        .map(|(k, v)| (format!("mot.{k}"), v))
        .collect();
    model.extend(
        proprio
            .into_iter()
            .map(|(k, v)| (format!("proprio_encoder.{k}"), v)),
    );
    if let Some(r) = router {
        model.extend(r.into_iter().map(|(k, v)| (format!("router.{k}"), v)));
    }
    if let Some(a) = &config.adawam {
        let dest = out.join(&a.text_reasoner.dir);
        std::fs::create_dir_all(&dest).map_err(|e| ModelError::io(&dest, e))?;
        for f in reasoner {
            let name = f.file_name().map(PathBuf::from).unwrap_or_default();
            std::fs::copy(&f, dest.join(&name)).map_err(|e| ModelError::io(&f, e))?;
        }
    }
    let mut tensors = BTreeMap::new();
    for (name, t) in [
        (WEIGHTS_FILE, &model),
        (VAE_FILE, &vae),
        (TEXT_ENCODER_FILE, &t5),
    ] {
        write(&out.join(name), t)?;
        tensors.insert(name.to_string(), t.len());
    }
    std::fs::write(out.join(TOKENIZER_FILE), &tok)
        .map_err(|e| ModelError::io(out.join(TOKENIZER_FILE), e))?;
    let json = serde_json::to_string_pretty(&config)
        .map_err(|e| ModelError::InvalidRequest(e.to_string()))?;
    std::fs::write(out.join(CONFIG_FILE), json + "\n")
        .map_err(|e| ModelError::io(out.join(CONFIG_FILE), e))?;
    Ok(Report {
        config,
        tensors,
        dropped,
    })
}
