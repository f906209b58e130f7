//! Helpers shared by the end-to-end tests (each test binary uses a subset).

#![allow(dead_code)]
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

/// `adawam serve` on 127.0.0.1 with free ports, then `args`: a command to
/// run (its environment without ADAWAM_MODEL_DIR and ADAWAM_API_KEYS).
pub fn serve_command(args: &[&str]) -> Command {
    let mut c = Command::new(adawam_bin());
    c.args([
        "serve",
        "--host",
        "127.0.0.1",
        "--http-port",
        "0",
        "--grpc-port",
        "0",
        "--openpi-port",
        "0",
    ])
    .args(args)
    .env_remove("ADAWAM_MODEL_DIR")
    .env_remove("ADAWAM_API_KEYS");
    c
}

/// Runs `adawam` with `args` and returns its output.
pub fn adawam(args: &[&str]) -> Output {
    Command::new(adawam_bin())
        .args(args)
        .env_remove("ADAWAM_MODEL_DIR")
        .output()
        .expect("spawning adawam")
}

/// A running `adawam serve` process on 127.0.0.1 with free ports; killed on drop.
pub struct Server {
    /// The process.
    pub child: std::process::Child,
    /// `http://127.0.0.1:PORT`.
    pub http: String,
    /// `http://127.0.0.1:PORT` for tonic.
    pub grpc: String,
    /// `ws://127.0.0.1:PORT`, the openpi WebSocket.
    pub openpi: String,
    /// stderr log file.
    pub log: PathBuf,
    _dir: tempfile::TempDir,
}

impl Server {
    /// Starts `adawam serve` with `args` and waits until it is ready.
    pub fn start(args: &[&str]) -> Server {
        Self::start_with(args, &[])
    }

    /// Starts `adawam serve` with `args` and environment variables `envs`
    /// (`RUST_LOG` defaults to `warn`). With TLS on, the URLs are `https://`
    /// and `wss://`.
    pub fn start_with(args: &[&str], envs: &[(&str, &str)]) -> Server {
        use std::io::BufRead;
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("server.log");
        let mut child = serve_command(args)
            .env("RUST_LOG", "warn")
            .envs(envs.iter().copied())
            .stdout(std::process::Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("spawning adawam serve");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                let _ = tx.send(line);
            }
        });
        let line = rx
            .recv_timeout(std::time::Duration::from_secs(60))
            .unwrap_or_else(|_| {
                panic!(
                    "server did not start; log:\n{}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                )
            });
        // "adawam: listening http=127.0.0.1:X grpc=127.0.0.1:Y"
        let addr = |key: &str| {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(key))
                .unwrap_or_else(|| panic!("no {key} in {line:?}"))
                .to_string()
        };
        let tls = line.split_whitespace().any(|w| w == "tls");
        let (http, ws) = if tls {
            ("https", "wss")
        } else {
            ("http", "ws")
        };
        Server {
            http: format!("{http}://{}", addr("http=")),
            grpc: format!("{http}://{}", addr("grpc=")),
            openpi: format!("{ws}://{}", addr("openpi=")),
            child,
            log,
            _dir: dir,
        }
    }

    /// Sends SIGTERM.
    pub fn terminate(&self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
    }

    /// The server's log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A model directory with the embedded weights and `edit` applied to its
/// config (e.g. a VideoDiT sampler of 400 flow steps, so one `<VR>` pass is
/// long enough to observe requests arriving during it).
pub fn model_dir_with(edit: impl FnOnce(&mut serde_json::Value)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let src = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default");
    for f in ["model.safetensors", "tokenizer.json"] {
        std::fs::copy(format!("{src}/{f}"), dir.path().join(f)).unwrap();
    }
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{src}/config.json")).unwrap())
            .unwrap();
    edit(&mut cfg);
    std::fs::write(dir.path().join("config.json"), cfg.to_string()).unwrap();
    dir
}

/// [`model_dir_with`] a VideoDiT of `steps` flow steps.
pub fn slow_video_model(steps: u64) -> tempfile::TempDir {
    model_dir_with(|cfg| cfg["video_dit"]["flow"]["steps"] = serde_json::json!(steps))
}

/// The server process's resident memory, in KiB (Linux).
pub fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

/// Sum of the samples of a metric whose line starts with `prefix`, in
/// Prometheus text.
pub fn metric(text: &str, prefix: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(prefix))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// The workspace binary `name` beside `adawam` (built by
/// `cargo build --workspace --bins`, as scripts/test.sh does).
pub fn workspace_bin(name: &str) -> PathBuf {
    let bin = adawam_bin().with_file_name(name);
    assert!(
        bin.exists(),
        "{} is missing: build it first (`cargo build --workspace --bins`), as scripts/test.sh does",
        bin.display()
    );
    bin
}

/// The `adawam-load` binary beside `adawam`.
pub fn load_bin() -> PathBuf {
    workspace_bin("adawam-load")
}

/// A raw `h` x `w` x `c` image of `fill` in the HTTP API's JSON form.
pub fn raw_image(h: usize, w: usize, c: usize, fill: u8) -> serde_json::Value {
    use base64::Engine;
    serde_json::json!({"shape": [h, w, c], "data": base64::engine::general_purpose::STANDARD.encode(vec![fill; h * w * c])})
}

/// A tiny random Fast-WAM release in the published file layouts
/// (`models/tests/fastwam/release.py`, run with the project's Python), in
/// `release/` of a temporary directory.
pub fn fastwam_release() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let rel = tmp.path().join("release");
    model_script("fastwam/release.py", &[&rel]);
    (tmp, rel)
}

/// Runs `models/tests/SCRIPT ARGS...` with the project's Python; fails the
/// test with the script's stderr when it fails.
pub fn model_script<A: AsRef<std::ffi::OsStr>>(script: &str, args: &[A]) {
    let python = std::env::var_os("VIRTUAL_ENV")
        .map(|v| std::path::Path::new(&v).join("bin/python"))
        .unwrap_or_else(|| "python3".into());
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/tests")
        .join(script);
    let out = Command::new(python).arg(&path).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `adawam convert-fastwam` of a [`fastwam_release`] into `rel/model`:
/// the command's output and the model directory.
pub fn convert_fastwam(rel: &std::path::Path) -> (Output, PathBuf) {
    let model = rel.join("model");
    (
        convert_fastwam_with(rel, "checkpoint.pt", &[], &model),
        model,
    )
}

/// `adawam convert-fastwam` of the release's `checkpoint` (a file of
/// `rel`) with `extra` flags into `out`.
pub fn convert_fastwam_with(
    rel: &std::path::Path,
    checkpoint: &str,
    extra: &[&str],
    out: &std::path::Path,
) -> Output {
    let p = |name: &str| rel.join(name).display().to_string();
    let out = out.display().to_string();
    let mut args = vec![
        "convert-fastwam".to_string(),
        "--checkpoint".into(),
        p(checkpoint),
        "--stats".into(),
        p("dataset_stats.json"),
        "--vae".into(),
        p("vae.pth"),
        "--text-encoder".into(),
        p("t5.pth"),
        "--tokenizer".into(),
        p("tokenizer.json"),
        "--layout".into(),
        "libero".into(),
        "--attn-head-dim".into(),
        "24".into(),
        "--out".into(),
        out,
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    adawam(&args.iter().map(String::as_str).collect::<Vec<_>>())
}
