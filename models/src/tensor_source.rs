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
//! Two backends: a safetensors file, memory-mapped ([`TensorSource::open`]),
//! and seeded random tensors of the real shapes ([`TensorSource::random`]),
//! for benchmarks at real scale without a checkpoint.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorInfo};
use safetensors::SafeTensors;
use tch::{Device, Kind, Tensor};

use crate::error::{ModelError, WeightError};

enum Backend {
    File {
        map: memmap2::Mmap,
        data_start: usize,
        /// The header, by name (built once: `Metadata::tensors` makes a
        /// new map on every call).
        index: BTreeMap<String, TensorInfo>,
    },
    Random {
        seed: i64,
    },
}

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
    /// Memory-maps a safetensors file. Tensors are copied out of the map
    /// into `kind` on `device` as modules take them.
    pub fn open(path: &Path, device: Device, kind: Kind) -> Result<Self, ModelError> {
        let file = File::open(path).map_err(|e| ModelError::io(path, e))?;
        // SAFETY: the map is read-only and lives as long as this source; the
        // file is a checkpoint that nothing in this process writes. A file
        // truncated by another process while mapped would fault, as it would
        // for any reader of a memory-mapped checkpoint (safetensors, candle).
        #[allow(unsafe_code)]
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| ModelError::io(path, e))?;
        let (header_len, header) = SafeTensors::read_metadata(&map)
            .map_err(|e| WeightError::Format(format!("{}: {e:?}", path.display())))?;
        let index = header
            .tensors()
            .into_iter()
            .map(|(name, info)| (name, info.clone()))
            .collect();
        let backend = Backend::File {
            map,
            data_start: 8 + header_len,
            index,
        };
        Ok(Self::with_backend(
            backend,
            path.display().to_string(),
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
            Backend::Random { seed },
            format!("random(seed {seed})"),
            device,
            kind,
        )
    }

    /// The tensor names and shapes of a safetensors file, sorted by name
    /// (read from its header only).
    pub fn shapes(path: &Path) -> Result<Vec<(String, Vec<i64>)>, ModelError> {
        let src = Self::open(path, Device::Cpu, Kind::Float)?;
        let v: Vec<(String, Vec<i64>)> = match &src.backend {
            Backend::File { index, .. } => {
                index.iter().map(|(n, i)| (n.clone(), dims(i))).collect()
            }
            Backend::Random { .. } => Vec::new(),
        };
        Ok(v)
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
            Backend::File {
                map,
                data_start,
                index,
            } => {
                let info = index.get(full).ok_or_else(|| WeightError::Missing {
                    name: full.to_string(),
                    expected: shape.to_vec(),
                })?;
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
                let (a, b) = info.data_offsets;
                let bytes = map.get(data_start + a..data_start + b).ok_or_else(|| {
                    WeightError::Format(format!("tensor `{full}` lies outside the file"))
                })?;
                let t = Tensor::f_from_data_size(bytes, shape, kind)
                    .map_err(|e| WeightError::Format(format!("tensor `{full}`: {e}")))?;
                Ok(t.to_device(self.device).to_kind(self.kind))
            }
            Backend::Random { seed } => {
                let mut drawn = self.drawn.borrow_mut();
                *drawn += 1;
                let t = random_tensor(seed.wrapping_mul(1_000_003).wrapping_add(*drawn), shape);
                Ok(t.to_device(self.device).to_kind(self.kind))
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
                |(name, info)| WeightError::Unexpected {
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
