//! Helpers shared by the model tests that run a Python reference (each
//! test binary uses a subset).

#![allow(dead_code)]

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

use adawam_models::ImageU8;
use tch::{Kind, Tensor};

/// The project's Python (the virtual environment of `scripts/env.sh`).
pub fn python() -> PathBuf {
    match std::env::var_os("VIRTUAL_ENV") {
        Some(venv) => Path::new(&venv).join("bin").join("python"),
        None => PathBuf::from("python3"),
    }
}

/// Runs `models/tests/SCRIPT ARGS...` with the project's Python; fails the
/// test with the script's stderr when it fails.
pub fn run_script<A: AsRef<OsStr>>(script: &str, args: &[A]) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join(script);
    let out = Command::new(python())
        .arg(&path)
        .args(args)
        .output()
        .expect("run the Python reference (source scripts/env.sh first)");
    assert!(
        out.status.success(),
        "{} failed:\n{}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The largest absolute difference of two tensors of one shape.
pub fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    f64::try_from(
        (a.to_kind(Kind::Double) - b.to_kind(Kind::Double))
            .abs()
            .max(),
    )
    .unwrap()
}

/// An `[H, W, C]` uint8 tensor as an image.
pub fn image(t: &Tensor) -> ImageU8 {
    let (h, w, c) = t.size3().unwrap();
    ImageU8 {
        height: h as usize,
        width: w as usize,
        channels: c as usize,
        data: Vec::<u8>::try_from(t.flatten(0, -1)).unwrap(),
    }
}
