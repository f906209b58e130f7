//! Where and in which precision the model runs: `--device cpu|cuda|cuda:N`
//! and `--dtype f32|bf16|f16`.

use std::fmt;
use std::str::FromStr;

use tch::Kind;

pub use tch::Device;

static GLOBAL_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Holds the process-wide lock on libtorch's global CPU generator. Whoever
/// seeds it (`tch::manual_seed`) and draws from it does so under this guard,
/// so that concurrent model builds or reference-convention noise draws do
/// not interleave and each stays reproducible.
pub fn lock_global_rng() -> std::sync::MutexGuard<'static, ()> {
    GLOBAL_RNG
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Sets libtorch's intra-op thread count for this process.
pub fn set_threads(n: i32) {
    tch::set_num_threads(n);
}

/// libtorch's intra-op thread count.
pub fn threads() -> i32 {
    tch::get_num_threads()
}

/// Floating-point precision of weights and activations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DType {
    /// 32-bit float (the default; the only one that is fast on CPUs).
    #[default]
    F32,
    /// bfloat16.
    BF16,
    /// IEEE half.
    F16,
}

impl DType {
    /// The libtorch kind.
    pub fn kind(self) -> Kind {
        match self {
            DType::F32 => Kind::Float,
            DType::BF16 => Kind::BFloat16,
            DType::F16 => Kind::Half,
        }
    }
}

impl FromStr for DType {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "float32" | "fp32" => Ok(DType::F32),
            "bf16" | "bfloat16" => Ok(DType::BF16),
            "f16" | "float16" | "fp16" | "half" => Ok(DType::F16),
            other => Err(format!("dtype `{other}`: expected f32, bf16 or f16")),
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DType::F32 => "f32",
            DType::BF16 => "bf16",
            DType::F16 => "f16",
        })
    }
}

/// Parses `cpu`, `cuda` (GPU 0) or `cuda:N`.
pub fn parse_device(s: &str) -> Result<Device, String> {
    match s.to_ascii_lowercase().as_str() {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Ok(Device::Cuda(0)),
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => Ok(Device::Cuda(i)),
            _ => Err(format!("device `{other}`: expected cpu, cuda or cuda:N")),
        },
    }
}

/// Device and dtype for loading a model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RuntimeOptions {
    /// Where the weights live.
    pub device: Device,
    /// Their precision.
    pub dtype: DType,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions {
            device: Device::Cpu,
            dtype: DType::F32,
        }
    }
}

impl RuntimeOptions {
    /// Checks that the device exists (a CUDA device on a host without one is an error).
    pub fn check(&self) -> Result<(), String> {
        if let Device::Cuda(i) = self.device {
            let n = tch::Cuda::device_count() as usize;
            if i >= n {
                return Err(format!("device cuda:{i}: this host has {n} CUDA device(s)"));
            }
        }
        Ok(())
    }
}

/// Runs `f` without autograd, turning a libtorch exception (raised as a
/// panic by tch's infallible calls) into [`crate::error::ModelError::Internal`].
/// Wall time since a start, after the device's queued work is done (CUDA
/// runs asynchronously; a CPU clock alone would time the launches).
pub(crate) fn stopwatch(device: tch::Device) -> impl Fn(std::time::Instant) -> std::time::Duration {
    move |start| {
        if let tch::Device::Cuda(i) = device {
            tch::Cuda::synchronize(i as i64);
        }
        start.elapsed()
    }
}

pub(crate) fn guarded<T>(
    f: impl FnOnce() -> Result<T, crate::error::ModelError>,
) -> Result<T, crate::error::ModelError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| tch::no_grad(f))) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(crate::error::ModelError::Internal(msg))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_devices_and_dtypes() {
        assert_eq!(parse_device("cpu"), Ok(Device::Cpu));
        assert_eq!(parse_device("CUDA:2"), Ok(Device::Cuda(2)));
        assert!(parse_device("tpu").unwrap_err().contains("tpu"));
        assert_eq!("bf16".parse::<DType>(), Ok(DType::BF16));
        assert!("int8".parse::<DType>().unwrap_err().contains("int8"));
        assert_eq!(DType::F16.to_string(), "f16");
    }
}
