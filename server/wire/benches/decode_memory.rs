//! Peak memory of decoding the largest bodies (16 MiB each, the default
//! `--max-body-bytes`), per decoder and each in a fresh process: the heap's
//! peak on top of the body (a counting allocator), and the peak resident
//! set on top of the resident set once the body is built (VmHWM, reset
//! through `/proc/self/clear_refs`).
//!
//! `cargo bench -p adawam-wire --bench decode_memory`

mod bodies;

use std::process::Command;
use std::time::Instant;

use peak_alloc::PeakAlloc;

#[global_allocator]
static HEAP: PeakAlloc = PeakAlloc;

/// VmHWM and VmRSS in bytes (Linux).
fn rss() -> Option<(usize, usize)> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|kb| kb.parse::<usize>().ok())
            .map(|kb| kb * 1024)
    };
    Some((field("VmHWM:")?, field("VmRSS:")?))
}

fn mib(b: usize) -> f64 {
    b as f64 / f64::from(1 << 20)
}

/// Decodes case `i` and prints its row.
fn one(i: usize) {
    let cases = bodies::cases();
    let Some(case) = cases.get(i) else {
        return;
    };
    let body = (case.build)();
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let before = rss();
    let base = HEAP.current_usage();
    HEAP.reset_peak_usage();
    let t = Instant::now();
    let out = (case.decode)(&body);
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let peak = HEAP.peak_usage().saturating_sub(base);
    let rss_peak = match (before, rss()) {
        (Some((_, rss0)), Some((hwm, _))) => Some(hwm.saturating_sub(rss0)),
        _ => None,
    };
    println!(
        "| {} | {:.1} | {} | {:.1} MiB | {:.2} | {} | {} | {ms:.0} |",
        case.name,
        mib(body.len()),
        match (out.is_ok(), out.is_ok() == case.accepted) {
            (true, true) => "decoded",
            (false, true) => "refused",
            (true, false) => "decoded (expected a refusal)",
            (false, false) => "refused (expected it decoded)",
        },
        mib(peak),
        peak as f64 / body.len() as f64,
        rss_peak.map_or("n/a".into(), |r| format!("{:.1} MiB", mib(r))),
        rss_peak.map_or("n/a".into(), |r| format!(
            "{:.2}",
            r as f64 / body.len() as f64
        )),
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--case") {
        if let Some(i) = args.get(i + 1).and_then(|s| s.parse().ok()) {
            one(i);
        }
        return;
    }
    println!("| body | size (MiB) | outcome | heap peak over the body | × body | RSS peak over the RSS with the body | × body | time (ms) |");
    println!("|---|---|---|---|---|---|---|---|");
    let Ok(me) = std::env::current_exe() else {
        return;
    };
    for i in 0..bodies::cases().len() {
        match Command::new(&me).arg("--case").arg(i.to_string()).output() {
            Ok(out) => print!("{}", String::from_utf8_lossy(&out.stdout)),
            Err(e) => println!("| case {i} | cannot run: {e} |"),
        }
    }
}
