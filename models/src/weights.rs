//! Safetensors weights: strict loading into a built model, and saving.
//!
//! Loading checks the file against the parameters the architecture created:
//! every parameter must be present with its exact shape, and the file may hold
//! nothing else. Tensors may be stored as F32, BF16 or F16; they are converted
//! to the model's dtype.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use tch::nn::VarStore;
use tch::Tensor;

use crate::error::{ModelError, WeightError};

/// Parameter names and shapes of a built model, sorted by name.
pub fn parameter_shapes(vs: &VarStore) -> Vec<(String, Vec<i64>)> {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    vars.into_iter().map(|(k, v)| (k, v.size())).collect()
}

/// Copies the tensors of a safetensors buffer into `vs`, strictly.
pub fn load_into(vs: &VarStore, bytes: &[u8]) -> Result<(), ModelError> {
    load_into_except(vs, bytes, |_| false)
}

/// [`load_into`] for every parameter and file tensor whose name is not
/// `skipped`, as strictly; the skipped parameters keep their values and
/// the skipped file tensors are ignored.
pub fn load_into_except(
    vs: &VarStore,
    bytes: &[u8],
    skipped: impl Fn(&str) -> bool,
) -> Result<(), ModelError> {
    load_strictly(vs, bytes, skipped, &[]).map(|_| ())
}

/// [`load_into`], except that the parameters named in `gained` may be
/// missing from the file (a model gaining a tensor loads one without it):
/// those keep their values. Returns the gained names the file lacked.
pub fn load_into_gaining(
    vs: &VarStore,
    bytes: &[u8],
    gained: &[&str],
) -> Result<Vec<String>, ModelError> {
    load_strictly(vs, bytes, |_| false, gained)
}

/// The strict load behind [`load_into_except`] and [`load_into_gaining`].
fn load_strictly(
    vs: &VarStore,
    bytes: &[u8],
    skipped: impl Fn(&str) -> bool,
    gained: &[&str],
) -> Result<Vec<String>, ModelError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| WeightError::Format(e.to_string()))?;
    let vars: BTreeMap<String, Tensor> = vs
        .variables()
        .into_iter()
        .filter(|(n, _)| !skipped(n))
        .collect();
    let mut file: BTreeMap<String, safetensors::tensor::TensorView<'_>> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| !skipped(n))
        .collect();
    let mut lacked = Vec::new();
    for (name, var) in &vars {
        let expected = var.size();
        let Some(view) = file.remove(name) else {
            if gained.contains(&name.as_str()) {
                lacked.push(name.clone());
                continue;
            }
            return Err(WeightError::Missing {
                name: name.clone(),
                expected,
            }
            .into());
        };
        let found: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        if found != expected {
            return Err(WeightError::Shape {
                name: name.clone(),
                expected,
                found,
            }
            .into());
        }
        if !matches!(view.dtype(), Dtype::F32 | Dtype::BF16 | Dtype::F16) {
            return Err(WeightError::Dtype {
                name: name.clone(),
                dtype: format!("{:?}", view.dtype()),
            }
            .into());
        }
        let src = Tensor::try_from(view)?;
        let mut dst = var.shallow_clone();
        tch::no_grad(|| dst.f_copy_(&src.to_kind(dst.kind()).to_device(dst.device())))?;
    }
    if let Some((name, view)) = file.into_iter().next() {
        return Err(WeightError::Unexpected {
            name,
            shape: view.shape().iter().map(|&d| d as i64).collect(),
        }
        .into());
    }
    Ok(lacked)
}

/// Writes every parameter of `vs` as F32 safetensors.
pub fn save(vs: &VarStore, path: &Path) -> Result<(), ModelError> {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let tensors: Vec<(String, Tensor)> = vars
        .into_iter()
        .map(|(k, v)| {
            (
                k,
                v.detach()
                    .to_kind(tch::Kind::Float)
                    .to_device(tch::Device::Cpu)
                    .contiguous(),
            )
        })
        .collect();
    Tensor::write_safetensors(&tensors, path)?;
    Ok(())
}
