//! A strict, named source of weight tensors for modules that take their
//! parameters by name (the model families ported from PyTorch checkpoints,
//! `crate::fastwam`), in the manner of candle's `VarBuilder`.
//!
//! A module's constructor asks for each tensor by its checkpoint name and
//! shape; nothing is built at random first and then overwritten, so a
//! 12 GB checkpoint costs its own size once. The source records every
//! problem (missing, wrong shape, unsupported dtype) instead of stopping at
//! the first, and [`TensorSource::finish`] also names every tensor of the
//! file that no module took, so one load attempt reports everything that is
//! wrong with a checkpoint.
//!
//! Two backends: safetensors files (one, [`TensorSource::open`], or the
//! shards of a hub checkpoint named by its `*.safetensors.index.json`,
//! [`TensorSource::open_sharded`]), whose headers are read once and whose tensors are read one at a time with positioned
//! reads straight into their destination, so loading a checkpoint needs
//! its size in memory plus one tensor (a memory map kept every page it had
//! touched resident as well: 23 GB peak for the 12 GB LIBERO checkpoint,
//! docs/performance.md); and seeded random tensors of the real shapes
//! ([`TensorSource::random`]), for benchmarks at real scale without a
//! checkpoint.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::Path;

use std::os::unix::fs::FileExt;

use safetensors::tensor::{Dtype, Metadata, TensorInfo};

/// The largest header accepted (safetensors' own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;
use tch::{Device, Kind, Tensor};

use crate::error::{ModelError, WeightError};

/// One safetensors file of a checkpoint.
struct Shard {
    file: File,
    len: u64,
    data_start: u64,
}

enum Backend {
    File {
        shards: Vec<Shard>,
        /// Every header, by tensor name, with the shard that holds it
        /// (built once: `Metadata::tensors` makes a new map on every call).
        index: BTreeMap<String, (usize, TensorInfo)>,
    },
    Random {
        seed: i64,
        /// Where every drawn tensor is also kept, by name (to write a
        /// random checkpoint of the real layout).
        keep: Option<Recorded>,
    },
}

/// The tensors a recording random source drew, by full name.
pub type Recorded = std::rc::Rc<RefCell<Vec<(String, Tensor)>>>;

/// Tensors by name, for one model load. Not shared across threads.
pub struct TensorSource {
    backend: Backend,
    origin: String,
    device: Device,
    kind: Kind,
    prefix: Vec<String>,
    taken: RefCell<BTreeSet<String>>,
    problems: RefCell<Vec<WeightError>>,
    drawn: RefCell<i64>,
}

impl std::fmt::Debug for TensorSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensorSource")
            .field("origin", &self.origin)
            .field("device", &self.device)
            .field("kind", &self.kind)
            .finish()
    }
}

fn dims(info: &TensorInfo) -> Vec<i64> {
    info.shape.iter().map(|&d| d as i64).collect()
}

fn kind_of(dtype: Dtype) -> Option<Kind> {
    match dtype {
        Dtype::F32 => Some(Kind::Float),
        Dtype::BF16 => Some(Kind::BFloat16),
        Dtype::F16 => Some(Kind::Half),
        _ => None,
    }
}

impl TensorSource {
    /// Opens a safetensors file and reads its header. Tensors are read from
    /// the file into `kind` on `device` as modules take them.
    pub fn open(path: &Path, device: Device, kind: Kind) -> Result<Self, ModelError> {
        let mut index = BTreeMap::new();
        let shard = read_shard(path, 0, &mut index)?;
        let backend = Backend::File {
            shards: vec![shard],
            index,
        };
        Ok(Self::with_backend(
            backend,
            path.display().to_string(),
            device,
            kind,
        ))
    }

    /// Opens a sharded checkpoint: `index` is a hub `*.safetensors.index.json`
    /// whose `weight_map` names the shard (beside it) of every tensor. Each
    /// shard's header is read; a tensor that two shards hold, or that a
    /// shard holds against the index, is an error naming it.
    pub fn open_sharded(index: &Path, device: Device, kind: Kind) -> Result<Self, ModelError> {
        let bad = |what: String| WeightError::Format(format!("{}: {what}", index.display()));
        let ShardIndex {
            weight_map: map,
            files,
        } = read_shard_index(index)?;
        let dir = index.parent().unwrap_or(Path::new("."));
        let mut all = BTreeMap::new();
        let mut shards = Vec::with_capacity(files.len());
        for (i, file) in files.iter().enumerate() {
            let mut one = BTreeMap::new();
            shards.push(read_shard(&dir.join(file), i, &mut one)?);
            for (name, entry) in one {
                match map.get(&name) {
                    Some(f) if f == file => {}
                    Some(f) => {
                        return Err(bad(format!(
                            "tensor `{name}` is in `{file}`, the index says `{f}`"
                        ))
                        .into())
                    }
                    None => {
                        return Err(
                            bad(format!("tensor `{name}` of `{file}` is not in the index")).into(),
                        )
                    }
                }
                all.insert(name, entry);
            }
        }
        if let Some(name) = map.keys().find(|n| !all.contains_key(*n)) {
            return Err(bad(format!("tensor `{name}` is in the index but in no shard")).into());
        }
        Ok(Self::with_backend(
            Backend::File { shards, index: all },
            index.display().to_string(),
            device,
            kind,
        ))
    }

    fn with_backend(backend: Backend, origin: String, device: Device, kind: Kind) -> Self {
        TensorSource {
            backend,
            origin,
            device,
            kind,
            prefix: Vec::new(),
            taken: RefCell::new(BTreeSet::new()),
            problems: RefCell::new(Vec::new()),
            drawn: RefCell::new(0),
        }
    }

    /// Seeded random tensors of whatever shape is asked for: weights
    /// N(0, 1/fan_in) (fan-in = the product of all but the first dim),
    /// 1-D tensors near 1 (norm scales). For benchmarks, never for serving.
    pub fn random(seed: i64, device: Device, kind: Kind) -> Self {
        Self::with_backend(
            Backend::Random { seed, keep: None },
            format!("random(seed {seed})"),
            device,
            kind,
        )
    }

    /// [`random`](Self::random), also keeping every tensor it draws under
    /// its full name (shared with the module that took it: no copy), so a
    /// benchmark can write a random checkpoint in the real layout.
    pub fn random_recorded(seed: i64, device: Device, kind: Kind) -> (Self, Recorded) {
        let keep = Recorded::default();
        let src = Self::with_backend(
            Backend::Random {
                seed,
                keep: Some(keep.clone()),
            },
            format!("random(seed {seed})"),
            device,
            kind,
        );
        (src, keep)
    }

    /// The tensor names and shapes of a safetensors file, sorted by name
    /// (read from its header only).
    pub fn shapes(path: &Path) -> Result<Vec<(String, Vec<i64>)>, ModelError> {
        let src = Self::open(path, Device::Cpu, Kind::Float)?;
        let v: Vec<(String, Vec<i64>)> = match &src.backend {
            Backend::File { index, .. } => index
                .iter()
                .map(|(n, (_, i))| (n.clone(), dims(i)))
                .collect(),
            Backend::Random { .. } => Vec::new(),
        };
        Ok(v)
    }

    /// Elements of every tensor of the file (0 for random tensors).
    pub fn elements(&self) -> u64 {
        match &self.backend {
            Backend::File { index, .. } => index
                .values()
                .map(|(_, i)| i.shape.iter().product::<usize>() as u64)
                .sum(),
            Backend::Random { .. } => 0,
        }
    }

    /// Where the tensors come from, for messages.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// The dtype tensors are converted to.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// The device tensors are moved to.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Runs `f` with `name` appended to the key prefix (`a` then `b` → `a.b.`).
    pub fn scoped<T>(&mut self, name: impl std::fmt::Display, f: impl FnOnce(&mut Self) -> T) -> T {
        self.prefix.push(name.to_string());
        let out = f(self);
        self.prefix.pop();
        out
    }

    fn full_name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix.join("."))
        }
    }

    /// Whether the file holds `name` (under the current prefix). For
    /// optional tensors (a tied `lm_head`): a random source holds none, so
    /// a tied configuration builds tied, as its hub checkpoint is.
    pub fn contains(&self, name: &str) -> bool {
        match &self.backend {
            Backend::File { index, .. } => index.contains_key(&self.full_name(name)),
            Backend::Random { .. } => false,
        }
    }

    /// The tensor `name` (under the current prefix), which must have `shape`.
    /// A problem is recorded and a placeholder returned if it cannot be had;
    /// [`finish`](Self::finish) then fails, so no placeholder is ever used.
    pub fn take(&self, name: &str, shape: &[i64]) -> Tensor {
        let full = self.full_name(name);
        let loaded = self.load(&full, shape);
        // Asked for, so not "unexpected" even when it failed.
        self.taken.borrow_mut().insert(full);
        match loaded {
            Ok(t) => t,
            Err(e) => {
                self.problems.borrow_mut().push(e);
                Tensor::zeros([0], (Kind::Float, Device::Cpu))
            }
        }
    }

    fn load(&self, full: &str, shape: &[i64]) -> Result<Tensor, WeightError> {
        match &self.backend {
            Backend::File { shards, index } => {
                let (shard, info) = index.get(full).ok_or_else(|| WeightError::Missing {
                    name: full.to_string(),
                    expected: shape.to_vec(),
                })?;
                let Shard {
                    file,
                    len,
                    data_start,
                } = &shards[*shard];
                let found = dims(info);
                if found != shape {
                    return Err(WeightError::Shape {
                        name: full.to_string(),
                        expected: shape.to_vec(),
                        found,
                    });
                }
                let kind = kind_of(info.dtype).ok_or_else(|| WeightError::Dtype {
                    name: full.to_string(),
                    dtype: format!("{:?}", info.dtype),
                })?;
                let (a, b) = (info.data_offsets.0 as u64, info.data_offsets.1 as u64);
                let want = shape.iter().product::<i64>().max(0) as u64 * info.dtype.size() as u64;
                if b < a || b - a != want || data_start + b > *len {
                    return Err(WeightError::Format(format!(
                        "tensor `{full}`: bytes {a}..{b} of the data, expected {want} bytes within the file"
                    )));
                }
                let mut bytes = vec![0u8; want as usize];
                file.read_exact_at(&mut bytes, data_start + a)
                    .map_err(|e| WeightError::Format(format!("tensor `{full}`: {e}")))?;
                let t = Tensor::f_from_data_size(&bytes, shape, kind)
                    .map_err(|e| WeightError::Format(format!("tensor `{full}`: {e}")))?;
                Ok(t.to_device(self.device).to_kind(self.kind))
            }
            Backend::Random { seed, keep } => {
                let mut drawn = self.drawn.borrow_mut();
                *drawn += 1;
                let t = random_tensor(seed.wrapping_mul(1_000_003).wrapping_add(*drawn), shape)
                    .to_device(self.device)
                    .to_kind(self.kind);
                if let Some(keep) = keep {
                    keep.borrow_mut()
                        .push((full.to_string(), t.shallow_clone()));
                }
                Ok(t)
            }
        }
    }

    /// Fails with every recorded problem and every tensor of the file that
    /// no module took; succeeds only for an exact match.
    pub fn finish(self) -> Result<(), ModelError> {
        let mut problems = self.problems.into_inner();
        if let Backend::File { index, .. } = &self.backend {
            let taken = self.taken.into_inner();
            problems.extend(index.iter().filter(|(name, _)| !taken.contains(*name)).map(
                |(name, (_, info))| WeightError::Unexpected {
                    name: name.clone(),
                    shape: dims(info),
                },
            ));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(WeightError::Checkpoint {
                file: self.origin,
                problems,
            }
            .into())
        }
    }
}

/// A hub `*.safetensors.index.json`: which shard holds each tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardIndex {
    /// Tensor name → shard file name (beside the index).
    pub weight_map: BTreeMap<String, String>,
    /// The shard files, sorted, each once.
    pub files: Vec<String>,
}

/// Reads and checks an index: every entry names a file beside it.
pub fn read_shard_index(index: &Path) -> Result<ShardIndex, ModelError> {
    let bad = |what: String| WeightError::Format(format!("{}: {what}", index.display()));
    let text = std::fs::read_to_string(index).map_err(|e| ModelError::io(index, e))?;
    let parsed: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
    let map = parsed
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| bad("no `weight_map` object".into()))?;
    let mut weight_map = BTreeMap::new();
    for (name, file) in map {
        let file = file
            .as_str()
            .ok_or_else(|| bad(format!("`weight_map.{name}` is not a file name")))?;
        if file.contains('/') || file.contains("..") {
            return Err(bad(format!(
                "`weight_map.{name}`: `{file}` is not a file beside the index"
            ))
            .into());
        }
        weight_map.insert(name.clone(), file.to_string());
    }
    let mut files: Vec<String> = weight_map.values().cloned().collect();
    files.sort();
    files.dedup();
    Ok(ShardIndex { weight_map, files })
}

/// Reads the header of the safetensors file `path`, adding its tensors to
/// `index` as shard number `shard`.
fn read_shard(
    path: &Path,
    shard: usize,
    index: &mut BTreeMap<String, (usize, TensorInfo)>,
) -> Result<Shard, ModelError> {
    let file = File::open(path).map_err(|e| ModelError::io(path, e))?;
    let len = file.metadata().map_err(|e| ModelError::io(path, e))?.len();
    let bad = |what: String| WeightError::Format(format!("{}: {what}", path.display()));
    let mut n = [0u8; 8];
    file.read_exact_at(&mut n, 0)
        .map_err(|_| bad("too short for a safetensors header".into()))?;
    let header_len = u64::from_le_bytes(n);
    if header_len > MAX_HEADER_BYTES || 8 + header_len > len {
        return Err(bad(format!(
            "header of {header_len} bytes in a file of {len} bytes"
        ))
        .into());
    }
    let mut header = vec![0u8; header_len as usize];
    file.read_exact_at(&mut header, 8)
        .map_err(|e| ModelError::io(path, e))?;
    let metadata: Metadata =
        serde_json::from_slice(&header).map_err(|e| bad(format!("header: {e}")))?;
    for (name, info) in metadata.tensors() {
        index.insert(name, (shard, info.clone()));
    }
    Ok(Shard {
        file,
        len,
        data_start: 8 + header_len,
    })
}

/// A seeded tensor scaled as a trained one roughly is: N(0, 1/fan_in) for
/// matrices and kernels, 1 + N(0, 0.1²) for vectors.
fn random_tensor(seed: i64, shape: &[i64]) -> Tensor {
    let _guard = crate::runtime::lock_global_rng();
    tch::manual_seed(seed);
    let t = Tensor::randn(shape, (Kind::Float, Device::Cpu));
    if shape.len() <= 1 {
        t * 0.1 + 1.0
    } else {
        let fan_in: i64 = shape[1..].iter().product();
        t / (fan_in.max(1) as f64).sqrt()
    }
}
