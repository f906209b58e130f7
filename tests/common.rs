//! Helpers shared by the end-to-end tests.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// The `adawam` binary of this workspace's target directory.
pub fn adawam_bin() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target"));
    let profile = if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    };
    let bin = target.join(profile).join("adawam");
    assert!(
        bin.exists(),
        "{} is missing: build it first (`cargo build -p adawam-server`), as scripts/test.sh does",
        bin.display()
    );
    bin
}

/// Runs `adawam` with `args` and returns its output.
pub fn adawam(args: &[&str]) -> Output {
    Command::new(adawam_bin())
        .args(args)
        .env_remove("ADAWAM_MODEL_DIR")
        .output()
        .expect("spawning adawam")
}
