//! Bundles the inspector's front end (`ui/`: the page, its script and the
//! npm packages it uses) into `$OUT_DIR/ui/`, where `src/inspector.rs`
//! includes it in the binary: nothing is fetched at run time.
//!
//! The npm packages are installed once from `ui/package-lock.json`
//! (`npm ci`, into `ui/node_modules/`, which git ignores), then esbuild
//! bundles `ui/src/main.js` with them. Needs Node.js and npm at build time
//! (`scripts/system-deps.sh --build` installs them).

use std::path::{Path, PathBuf};
use std::process::Command;

type Result<T> = std::result::Result<T, String>;

fn run(cmd: &mut Command, what: &str) -> Result<()> {
    let status = cmd.status().map_err(|e| {
        format!(
            "building the inspector page: cannot run {what} ({e}); install Node.js and npm \
             (bash scripts/system-deps.sh --build)"
        )
    })?;
    if status.success() {
        Ok(())
    } else {
        Err(format!(
            "building the inspector page: {what} failed ({status})"
        ))
    }
}

fn env_path(name: &str) -> Result<PathBuf> {
    std::env::var_os(name)
        .map(PathBuf::from)
        .ok_or_else(|| format!("cargo did not set {name}"))
}

fn main() -> Result<()> {
    let ui = env_path("CARGO_MANIFEST_DIR")?.join("../../ui");
    let out = env_path("OUT_DIR")?.join("ui");
    for watched in ["src", "index.html", "package.json", "package-lock.json"] {
        println!("cargo:rerun-if-changed={}", ui.join(watched).display());
    }
    if !is_newer(
        &ui.join("node_modules/.package-lock.json"),
        &ui.join("package-lock.json"),
    ) {
        run(
            Command::new("npm")
                .args(["ci", "--no-audit", "--no-fund", "--loglevel=error"])
                .current_dir(&ui),
            "npm ci",
        )?;
    }
    std::fs::create_dir_all(&out).map_err(|e| format!("creating {}: {e}", out.display()))?;
    run(
        Command::new(ui.join("node_modules/.bin/esbuild"))
            .args([
                "src/main.js",
                "--bundle",
                "--minify",
                "--format=iife",
                "--target=es2020",
                "--log-level=warning",
                "--entry-names=app",
            ])
            .arg(format!("--outdir={}", out.display()))
            .current_dir(&ui),
        "esbuild",
    )?;
    std::fs::copy(ui.join("index.html"), out.join("index.html"))
        .map_err(|e| format!("copying ui/index.html: {e}"))?;
    Ok(())
}

/// True when `a` exists and is not older than `b`.
fn is_newer(a: &Path, b: &Path) -> bool {
    let time = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    match (time(a), time(b)) {
        (Some(a), Some(b)) => a >= b,
        (Some(_), None) => true,
        _ => false,
    }
}
