//! Results: per-request records, the summary (throughput, latency
//! percentiles, errors by code, fire rates, queue against compute time),
//! the server's own counters from `/metrics`, JSON and PNG plots.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::Serialize;

/// One request as the generator saw it.
#[derive(Debug, Clone)]
pub struct Record {
    /// Seconds since the run started, at send.
    pub at_s: f64,
    /// Round trip, ms.
    pub latency_ms: f64,
    /// `OK` or an error code name.
    pub outcome: String,
    /// Index into the run's mode mix.
    pub mode: usize,
    /// `<TR>` fired (gRPC/HTTP replies say so; openpi replies do not).
    pub text: bool,
    /// `<VR>` fired.
    pub visual: bool,
    /// Server queue time, ms (0 when the API does not report it).
    pub queue_ms: f64,
    /// Server compute time, ms (0 when the API does not report it).
    pub compute_ms: f64,
}

/// p50, p90, p99, max and mean of a sample, ms.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Percentiles {
    /// Samples.
    pub count: usize,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

/// Nearest-rank percentiles.
pub fn percentiles(mut v: Vec<f64>) -> Percentiles {
    if v.is_empty() {
        return Percentiles::default();
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Percentiles {
        count: v.len(),
        p50: at(0.50),
        p90: at(0.90),
        p99: at(0.99),
        max: v[v.len() - 1],
        mean: v.iter().sum::<f64>() / v.len() as f64,
    }
}

/// Counters read from the server's `/metrics` before and after the run.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ServerSide {
    /// Chunks produced during the run.
    pub chunks: f64,
    /// `<TR>` fires ÷ chunks.
    pub text_fire_rate: f64,
    /// `<VR>` fires ÷ chunks.
    pub visual_fire_rate: f64,
    /// Mean rows per batched call, by stage (perceive, imagine, act).
    pub mean_batch: BTreeMap<String, f64>,
    /// Module compute time per chunk, ms, by module (batched call time ÷
    /// chunks, so a batch's time is shared by its rows).
    pub module_ms_per_chunk: BTreeMap<String, f64>,
    /// The time the server added per step, from its own histogram
    /// (`adawam_request_overhead_seconds`): the median (interpolated within
    /// its bucket) and the mean, ms; absent when no step was counted.
    pub added_ms: Option<AddedTime>,
}

/// The server's added time per step, ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AddedTime {
    /// Median, linearly interpolated within its histogram bucket.
    pub p50: f64,
    /// Mean (the histogram's sum ÷ count).
    pub mean: f64,
    /// Steps counted.
    pub steps: f64,
}

/// The median of a cumulative Prometheus histogram given as `(le, count)`
/// deltas, interpolated within the bucket that holds it.
fn histogram_median(mut buckets: Vec<(f64, f64)>) -> Option<f64> {
    buckets.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total = buckets.last()?.1;
    if total <= 0.0 {
        return None;
    }
    let half = total / 2.0;
    let (mut lo, mut below) = (0.0, 0.0);
    for (le, count) in buckets {
        if count >= half {
            if !le.is_finite() {
                return Some(lo);
            }
            let inside = count - below;
            let frac = if inside > 0.0 {
                (half - below) / inside
            } else {
                0.0
            };
            return Some(lo + frac * (le - lo));
        }
        (lo, below) = (le, count);
    }
    None
}

/// A parsed Prometheus text exposition: `name{labels}` → value.
pub type Scrape = BTreeMap<String, f64>;

/// Reads `/metrics`.
pub async fn scrape(base: &str) -> anyhow::Result<Scrape> {
    let text = reqwest::get(format!("{base}/metrics"))
        .await
        .with_context(|| format!("GET {base}/metrics"))?
        .text()
        .await?;
    Ok(parse_metrics(&text))
}

/// Parses the exposition format's sample lines.
pub fn parse_metrics(text: &str) -> Scrape {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (k, v) = l.rsplit_once(' ')?;
            Some((k.to_string(), v.parse().ok()?))
        })
        .collect()
}

fn sum_where(s: &Scrape, name: &str, label: Option<&str>) -> f64 {
    s.iter()
        .filter(|(k, _)| {
            let (n, rest) = k.split_once('{').unwrap_or((k.as_str(), ""));
            n == name && label.is_none_or(|l| rest.contains(l))
        })
        .map(|(_, v)| v)
        .sum()
}

/// The run's server-side figures from two scrapes.
pub fn server_side(before: &Scrape, after: &Scrape) -> ServerSide {
    let d = |name: &str, label: Option<&str>| {
        sum_where(after, name, label) - sum_where(before, name, label)
    };
    let chunks = d("adawam_chunks_total", None);
    let per = |x: f64| if chunks > 0.0 { x / chunks } else { 0.0 };
    let mut mean_batch = BTreeMap::new();
    for stage in ["perceive", "imagine", "act"] {
        let l = format!("stage=\"{stage}\"");
        let n = d("adawam_batch_size_count", Some(&l));
        if n > 0.0 {
            mean_batch.insert(stage.to_string(), d("adawam_batch_size_sum", Some(&l)) / n);
        }
    }
    let mut module_ms_per_chunk = BTreeMap::new();
    for m in [
        "encoder",
        "router",
        "text_reasoner",
        "video_dit",
        "action_dit",
    ] {
        let l = format!("module=\"{m}\"");
        module_ms_per_chunk.insert(
            m.to_string(),
            per(d("adawam_module_seconds_sum", Some(&l)) * 1e3),
        );
    }
    let name = "adawam_request_overhead_seconds";
    let steps = d(&format!("{name}_count"), None);
    let mut les: BTreeMap<String, f64> = BTreeMap::new();
    for k in after.keys() {
        if let Some(rest) = k.strip_prefix(&format!("{name}_bucket{{")) {
            if let Some(le) = rest.split("le=\"").nth(1).and_then(|x| x.split('"').next()) {
                les.insert(le.to_string(), 0.0);
            }
        }
    }
    let buckets: Vec<(f64, f64)> = les
        .keys()
        .filter_map(|le| {
            let v: f64 = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().ok()?
            };
            Some((
                v,
                d(&format!("{name}_bucket"), Some(&format!("le=\"{le}\""))),
            ))
        })
        .collect();
    let added_ms = (steps > 0.0).then(|| AddedTime {
        p50: histogram_median(buckets).unwrap_or(0.0) * 1e3,
        mean: d(&format!("{name}_sum"), None) / steps * 1e3,
        steps,
    });
    ServerSide {
        chunks,
        added_ms,
        text_fire_rate: per(d("adawam_router_fires_total", Some("bit=\"text\""))),
        visual_fire_rate: per(d("adawam_router_fires_total", Some("bit=\"visual\""))),
        mean_batch,
        module_ms_per_chunk,
    }
}

/// The run's summary, as written to `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Free-form label (`--label`).
    pub label: String,
    /// grpc, http or openpi.
    pub target: String,
    /// closed or open.
    pub pattern: String,
    /// Simulated robots.
    pub sessions: usize,
    /// Mode of each share and how many sessions got it.
    pub modes: Vec<(String, usize)>,
    /// Offered arrival rate (open loop), per second.
    pub offered_rate: Option<f64>,
    /// Measured span, seconds.
    pub duration_s: f64,
    /// Requests sent (after warm-up).
    pub requests: usize,
    /// Successful chunks.
    pub ok: usize,
    /// Successful chunks per second.
    pub throughput: f64,
    /// Round-trip latency of successful requests.
    pub latency_ms: Percentiles,
    /// Latency by mode.
    pub latency_by_mode_ms: BTreeMap<String, Percentiles>,
    /// Failures by code.
    pub errors: BTreeMap<String, usize>,
    /// `<TR>` fires ÷ chunks, from the replies (gRPC/HTTP).
    pub text_fire_rate: f64,
    /// `<VR>` fires ÷ chunks, from the replies (gRPC/HTTP).
    pub visual_fire_rate: f64,
    /// Server queue time (gRPC/HTTP).
    pub queue_ms: Percentiles,
    /// Server compute time (gRPC/HTTP).
    pub compute_ms: Percentiles,
    /// Latency − queue − compute: transport, decoding, scheduling (gRPC/HTTP).
    pub overhead_ms: Percentiles,
    /// The server's counters over the run, when `/metrics` was reachable.
    pub server: Option<ServerSide>,
}

/// Builds the summary.
#[allow(clippy::too_many_arguments)]
pub fn summarize(
    label: &str,
    target: &str,
    pattern: &str,
    modes: &[(String, usize)],
    offered_rate: Option<f64>,
    duration_s: f64,
    records: &[Record],
    server: Option<ServerSide>,
) -> Summary {
    let ok: Vec<&Record> = records.iter().filter(|r| r.outcome == "OK").collect();
    let mut errors = BTreeMap::new();
    for r in records.iter().filter(|r| r.outcome != "OK") {
        *errors.entry(r.outcome.clone()).or_insert(0) += 1;
    }
    let mut latency_by_mode_ms = BTreeMap::new();
    for (j, (mode, _)) in modes.iter().enumerate() {
        latency_by_mode_ms.insert(
            mode.clone(),
            percentiles(
                ok.iter()
                    .filter(|r| r.mode == j)
                    .map(|r| r.latency_ms)
                    .collect(),
            ),
        );
    }
    let frac = |f: fn(&Record) -> bool| {
        if ok.is_empty() {
            0.0
        } else {
            ok.iter().filter(|r| f(r)).count() as f64 / ok.len() as f64
        }
    };
    let timed: Vec<&&Record> = ok.iter().filter(|r| r.compute_ms > 0.0).collect();
    Summary {
        label: label.to_string(),
        target: target.to_string(),
        pattern: pattern.to_string(),
        sessions: modes.iter().map(|m| m.1).sum(),
        modes: modes.to_vec(),
        offered_rate,
        duration_s,
        requests: records.len(),
        ok: ok.len(),
        throughput: if duration_s > 0.0 {
            ok.len() as f64 / duration_s
        } else {
            0.0
        },
        latency_ms: percentiles(ok.iter().map(|r| r.latency_ms).collect()),
        latency_by_mode_ms,
        errors,
        text_fire_rate: frac(|r| r.text),
        visual_fire_rate: frac(|r| r.visual),
        queue_ms: percentiles(timed.iter().map(|r| r.queue_ms).collect()),
        compute_ms: percentiles(timed.iter().map(|r| r.compute_ms).collect()),
        overhead_ms: percentiles(
            timed
                .iter()
                .map(|r| (r.latency_ms - r.queue_ms - r.compute_ms).max(0.0))
                .collect(),
        ),
        server,
    }
}

/// Prints the summary as a few readable lines.
pub fn print(s: &Summary) {
    let p = |x: &Percentiles| {
        format!(
            "p50 {:.2}  p90 {:.2}  p99 {:.2}  max {:.2} ms",
            x.p50, x.p90, x.p99, x.max
        )
    };
    println!(
        "{} {} {} sessions={} requests={} ok={} in {:.1} s: {:.1} chunks/s",
        s.label, s.target, s.pattern, s.sessions, s.requests, s.ok, s.duration_s, s.throughput
    );
    println!("  latency   {}", p(&s.latency_ms));
    for (mode, l) in &s.latency_by_mode_ms {
        if l.count > 0 && s.latency_by_mode_ms.len() > 1 {
            println!("  {mode:<22}{}", p(l));
        }
    }
    if s.compute_ms.count > 0 {
        println!(
            "  queue p50 {:.2} ms, compute p50 {:.2} ms, other p50 {:.2} ms",
            s.queue_ms.p50, s.compute_ms.p50, s.overhead_ms.p50
        );
    }
    println!(
        "  fire rates (replies): <TR> {:.3}  <VR> {:.3}",
        s.text_fire_rate, s.visual_fire_rate
    );
    if let Some(srv) = &s.server {
        println!(
            "  server: {} chunks, <TR> {:.3}, <VR> {:.3}, mean batch {:?}",
            srv.chunks, srv.text_fire_rate, srv.visual_fire_rate, srv.mean_batch
        );
        if let Some(a) = srv.added_ms {
            println!(
                "  added by the server (its histogram): p50 {:.3} ms, mean {:.3} ms",
                a.p50, a.mean
            );
        }
    }
    if !s.errors.is_empty() {
        println!("  errors: {:?}", s.errors);
    }
}

/// Writes `summary.json`, `latency_cdf.png` and `timeline.png` into `dir`.
pub fn write(dir: &Path, summary: &Summary, records: &[Record]) -> anyhow::Result<()> {
    use adawam_plot::plotters::prelude::*;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(summary)?,
    )?;
    adawam_plot::register_font()?;

    // Latency CDF by mode.
    let ok: Vec<&Record> = records.iter().filter(|r| r.outcome == "OK").collect();
    let series = summary
        .modes
        .iter()
        .enumerate()
        .filter_map(|(j, (mode, _))| {
            let mut v: Vec<f64> = ok
                .iter()
                .filter(|r| r.mode == j)
                .map(|r| r.latency_ms)
                .collect();
            v.sort_by(f64::total_cmp);
            let n = v.len() as f64;
            (!v.is_empty()).then(|| adawam_plot::Series {
                name: mode.clone(),
                points: v
                    .iter()
                    .enumerate()
                    .map(|(i, &x)| (x, (i + 1) as f64 / n))
                    .collect(),
            })
        })
        .collect();
    adawam_plot::line_chart(
        &dir.join("latency_cdf.png"),
        &adawam_plot::LineChart {
            title: format!(
                "{}: latency CDF ({} {})",
                summary.label, summary.target, summary.pattern
            ),
            x_label: "round-trip latency (ms)".into(),
            y_label: "fraction of requests".into(),
            log_y: false,
            series,
            legend: adawam_plot::Corner::LowerRight,
        },
    )?;
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("plotting: {e}");

    // Throughput and p50 latency per second.
    let path = dir.join("timeline.png");
    let root = BitMapBackend::new(&path, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let secs = summary.duration_s.ceil().max(1.0) as usize;
    let mut per_sec: Vec<Vec<f64>> = vec![Vec::new(); secs];
    for r in &ok {
        let i = (r.at_s.max(0.0) as usize).min(secs - 1);
        per_sec[i].push(r.latency_ms);
    }
    let tput: Vec<(f64, f64)> = per_sec
        .iter()
        .enumerate()
        .map(|(i, v)| (i as f64 + 0.5, v.len() as f64))
        .collect();
    let ymax = tput.iter().map(|p| p.1).fold(1.0, f64::max) * 1.1;
    let (top, bottom) = root.split_vertically(260);
    let mut c1 = ChartBuilder::on(&top)
        .caption(
            format!("{}: chunks per second", summary.label),
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..secs as f64, 0.0..ymax)
        .map_err(|e| err(&e))?;
    c1.configure_mesh()
        .y_desc("chunks/s")
        .draw()
        .map_err(|e| err(&e))?;
    c1.draw_series(LineSeries::new(tput, BLUE.stroke_width(2)))
        .map_err(|e| err(&e))?;
    let p50: Vec<(f64, f64)> = per_sec
        .iter()
        .enumerate()
        .filter(|(_, v)| !v.is_empty())
        .map(|(i, v)| (i as f64 + 0.5, percentiles(v.clone()).p50))
        .collect();
    let lmax = p50.iter().map(|p| p.1).fold(1.0, f64::max) * 1.1;
    let mut c2 = ChartBuilder::on(&bottom)
        .caption("p50 latency per second", ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..secs as f64, 0.0..lmax)
        .map_err(|e| err(&e))?;
    c2.configure_mesh()
        .x_desc("seconds into the run")
        .y_desc("ms")
        .draw()
        .map_err(|e| err(&e))?;
    c2.draw_series(LineSeries::new(p50, RED.stroke_width(2)))
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let p = percentiles((1..=100).map(f64::from).collect());
        assert_eq!(
            (p.p50, p.p90, p.p99, p.max, p.count),
            (50.0, 90.0, 99.0, 100.0, 100)
        );
        assert_eq!(percentiles(vec![]), Percentiles::default());
    }

    #[test]
    fn server_side_figures_come_from_scrape_deltas() {
        let before = parse_metrics(
            "# TYPE adawam_chunks_total counter\nadawam_chunks_total 10\n\
             adawam_router_fires_total{bit=\"visual\"} 2\n\
             adawam_batch_size_sum{stage=\"perceive\"} 10\nadawam_batch_size_count{stage=\"perceive\"} 5\n",
        );
        let after = parse_metrics(
            "adawam_chunks_total 30\nadawam_router_fires_total{bit=\"visual\"} 7\n\
             adawam_batch_size_sum{stage=\"perceive\"} 50\nadawam_batch_size_count{stage=\"perceive\"} 10\n\
             adawam_module_seconds_sum{module=\"action_dit\"} 0.2\n",
        );
        let s = server_side(&before, &after);
        assert_eq!(s.chunks, 20.0);
        assert!((s.visual_fire_rate - 0.25).abs() < 1e-12);
        assert_eq!(s.mean_batch["perceive"], 8.0);
        assert!((s.module_ms_per_chunk["action_dit"] - 10.0).abs() < 1e-9);
        assert_eq!(
            s.added_ms, None,
            "no step counted in the added-time histogram"
        );
    }

    #[test]
    fn the_added_time_median_is_read_from_the_histogram_deltas() {
        let h = |counts: [u64; 4], sum: f64| {
            parse_metrics(&format!(
                "adawam_request_overhead_seconds_bucket{{api=\"grpc\",le=\"0.00025\"}} {}\n\
                 adawam_request_overhead_seconds_bucket{{api=\"grpc\",le=\"0.0005\"}} {}\n\
                 adawam_request_overhead_seconds_bucket{{api=\"grpc\",le=\"0.001\"}} {}\n\
                 adawam_request_overhead_seconds_bucket{{api=\"grpc\",le=\"+Inf\"}} {}\n\
                 adawam_request_overhead_seconds_sum{{api=\"grpc\"}} {sum}\n\
                 adawam_request_overhead_seconds_count{{api=\"grpc\"}} {}\n",
                counts[0], counts[1], counts[2], counts[3], counts[3]
            ))
        };
        // During the run: 10 steps <= 0.25 ms, 30 in (0.25, 0.5], 60 in (0.5, 1].
        let before = h([5, 5, 5, 5], 0.001);
        let after = h([15, 45, 105, 105], 0.001 + 0.065);
        let a = server_side(&before, &after).added_ms.unwrap();
        assert_eq!(a.steps, 100.0);
        // The 50th of 100 lies 10/60 into the (0.5, 1] ms bucket.
        assert!((a.p50 - (0.5 + 0.5 * 10.0 / 60.0)).abs() < 1e-9, "{a:?}");
        assert!((a.mean - 0.65).abs() < 1e-9, "{a:?}");
    }
}
