//! The Prometheus exporter of the catalogue in `adawam_engine::metrics`,
//! the request metrics every API records, and the gauges read off the core.

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use std::time::Duration;

use adawam_engine::metrics::{
    describe, register, ACTIVE_SESSIONS, BATCH_SIZE, INPUT_NOVELTY, QUEUE_DEPTH, REQUESTS,
    REQUEST_DURATION, REQUEST_OVERHEAD, SESSION_LIMIT,
};
use adawam_engine::response::ChunkView;

const SECONDS_BUCKETS: &[f64] = &[
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5,
    5.0, 10.0,
];
/// The added time is a fraction of a millisecond: buckets fine enough for
/// its median to be read off within 50 µs around the 0.5 ms goal.
const OVERHEAD_BUCKETS: &[f64] = &[
    0.00005, 0.0001, 0.00015, 0.0002, 0.00025, 0.0003, 0.00035, 0.0004, 0.00045, 0.0005, 0.00055,
    0.0006, 0.0007, 0.0008, 0.001, 0.0015, 0.0025, 0.005, 0.01, 0.1, 1.0,
];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];
/// Input novelty: 1 is the training frames' 99th percentile.
const NOVELTY_BUCKETS: &[f64] = &[0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0];

/// Installs the global Prometheus recorder and describes and registers
/// every metric.
pub fn install() -> Result<PrometheusHandle, metrics_exporter_prometheus::BuildError> {
    let handle = PrometheusBuilder::new()
        .set_buckets_for_metric(Matcher::Full(REQUEST_OVERHEAD.into()), OVERHEAD_BUCKETS)?
        .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), SECONDS_BUCKETS)?
        .set_buckets_for_metric(Matcher::Full(BATCH_SIZE.into()), BATCH_BUCKETS)?
        .set_buckets_for_metric(Matcher::Full(INPUT_NOVELTY.into()), NOVELTY_BUCKETS)?
        .install_recorder()?;
    describe();
    register();
    Ok(handle)
}

/// Records one finished request.
pub fn request(api: &'static str, method: &'static str, outcome: &'static str, seconds: f64) {
    metrics::counter!(REQUESTS, "api" => api, "method" => method, "outcome" => outcome)
        .increment(1);
    metrics::histogram!(REQUEST_DURATION, "api" => api, "method" => method).record(seconds);
}

/// Sets the gauges that are read off the core: sessions held, their
/// limit, and steps queued.
pub fn record_gauges(sessions: usize, limit: usize, queue_depth: usize) {
    metrics::gauge!(ACTIVE_SESSIONS).set(sessions as f64);
    metrics::gauge!(SESSION_LIMIT).set(limit as f64);
    metrics::gauge!(QUEUE_DEPTH).set(queue_depth as f64);
}

/// The scheduler queue and model compute a chunk accounts for (its module
/// timings and the staged model's own work around them); `None` for a
/// replayed step, which computed nothing.
pub fn accounted(chunk: &ChunkView) -> Option<Duration> {
    (!chunk.replayed).then(|| chunk.queue + chunk.compute.total() + chunk.staging)
}

/// Records the time the server added to one answered step: the handler's
/// wall time `elapsed` less what the chunk [`accounted`] for.
pub fn overhead(api: &'static str, elapsed: Duration, accounted: Option<Duration>) {
    if let Some(a) = accounted {
        let added = elapsed.saturating_sub(a);
        metrics::histogram!(REQUEST_OVERHEAD, "api" => api).record(added.as_secs_f64());
    }
}
