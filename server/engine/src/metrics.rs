//! The metric catalogue: every name (prefixed `adawam_`), its description,
//! and its registration at zero. The engine records them once per request
//! or per batched module call, never inside the tensor math; the API crate
//! installs the Prometheus exporter and records the request metrics.
//!
//! | name | type | labels |
//! |---|---|---|
//! | `adawam_requests_total` | counter | `api` (grpc, http), `method`, `outcome` (OK or the gRPC code name) |
//! | `adawam_request_duration_seconds` | histogram | `api`, `method` |
//! | `adawam_queue_seconds` | histogram | |
//! | `adawam_module_seconds` | histogram, one sample per batched call | `module` (encoder, router, text_reasoner, video_dit, action_dit) |
//! | `adawam_module_samples_total` | counter of rows processed | `module` |
//! | `adawam_batch_size` | histogram | `stage` (perceive, imagine, act) |
//! | `adawam_router_fires_total` | counter | `bit` (text, visual) |
//! | `adawam_chunks_total` | counter | |
//! | `adawam_input_novelty` | histogram of each chunk's input novelty (models with a reference: 1 ≈ the training frames' 99th percentile) | |
//! | `adawam_active_sessions` | gauge | |
//! | `adawam_session_limit` | gauge of the most sessions this server holds (`--max-sessions`, or fewer where the device memory plan holds fewer) | |
//! | `adawam_queue_depth` | gauge | |
//! | `adawam_ready` | gauge (1 when serving) | |
//! | `adawam_video_dit_preemptions_total` | counter of fast-path batches run between the flow steps of a VideoDiT pass | |
//! | `adawam_store_ops_total` | counter of session-store (Redis) calls | `op` (version, load, put, delete), `outcome` (ok, conflict, error) |
//! | `adawam_store_seconds` | histogram of session-store call latency | `op` |
//! | `adawam_session_restores_total` | counter of sessions loaded from the store | `reason` (missing, stale) |
//! | `adawam_steps_abandoned_total` | counter of queued steps dropped uncomputed because their client went away | |
//! | `adawam_step_replays_total` | counter of resent steps answered with the stored reply | |
//! | `adawam_request_overhead_seconds` | histogram of the time the server adds to a step (handler time less queue and model compute: the module timings and the staged model's own work around them) | `api` |
//! | `adawam_inspector_bytes` | gauge of the bytes the inspector's rings of recent steps hold | |
//! | `adawam_inspector_events_dropped_total` | counter of inspector events a page fell too far behind to receive | |
//! | `adawam_inspector_pages` | gauge of inspector pages following a session | |
//! | `adawam_episode_boundaries_total` | counter of episodes started on a connection that is not told (openpi) | `reason` (first, reset, prompt, session_id, idle_gap, state_jump) |

/// Requests, by API, method and outcome.
pub const REQUESTS: &str = "adawam_requests_total";
/// End-to-end request latency.
pub const REQUEST_DURATION: &str = "adawam_request_duration_seconds";
/// Time from admission to the start of a request's first stage.
pub const QUEUE_SECONDS: &str = "adawam_queue_seconds";
/// Compute time per batched module call.
pub const MODULE_SECONDS: &str = "adawam_module_seconds";
/// Rows processed per module.
pub const MODULE_SAMPLES: &str = "adawam_module_samples_total";
/// Rows per stage call.
pub const BATCH_SIZE: &str = "adawam_batch_size";
/// `<TR>` / `<VR>` fires.
pub const ROUTER_FIRES: &str = "adawam_router_fires_total";
/// Chunks produced.
pub const CHUNKS: &str = "adawam_chunks_total";
/// Each chunk's input novelty.
pub const INPUT_NOVELTY: &str = "adawam_input_novelty";
/// Sessions held.
pub const ACTIVE_SESSIONS: &str = "adawam_active_sessions";
/// The most sessions held at once.
pub const SESSION_LIMIT: &str = "adawam_session_limit";
/// Requests waiting in the scheduler queue.
pub const QUEUE_DEPTH: &str = "adawam_queue_depth";
/// 1 when ready.
pub const READY: &str = "adawam_ready";
/// Fast-path batches run between the flow steps of a VideoDiT pass.
pub const PREEMPTIONS: &str = "adawam_video_dit_preemptions_total";
/// Session-store calls, by op and outcome.
pub const STORE_OPS: &str = "adawam_store_ops_total";
/// Session-store call latency, by op.
pub const STORE_SECONDS: &str = "adawam_store_seconds";
/// Sessions loaded from the store because this replica lacked them or held an old version.
pub const SESSION_RESTORES: &str = "adawam_session_restores_total";
/// `<TR>` rows that found the text backlog full, by decision.
pub const TEXT_OVERLOAD: &str = "adawam_text_overload_total";
/// Subtasks the text reasoner's token limit cut (no end-of-sequence token).
pub const SUBTASK_TRUNCATED: &str = "adawam_subtask_truncated_total";
/// `<VR>` rows that found the visual backlog full, by decision.
pub const VISUAL_OVERLOAD: &str = "adawam_visual_overload_total";
/// Connections closed at once because their listener was at its cap.
pub const CONNECTIONS_REFUSED: &str = "adawam_connections_refused_total";
/// Queued steps dropped before their next stage because the client went away.
pub const ABANDONED: &str = "adawam_steps_abandoned_total";
/// Retries of an applied step answered with its stored reply.
pub const STEP_REPLAYS: &str = "adawam_step_replays_total";
/// The time the server adds to an answered step, by API: the handler's
/// wall time less the scheduler queue and the model compute.
pub const REQUEST_OVERHEAD: &str = "adawam_request_overhead_seconds";
/// Episodes started on openpi connections, by why
/// ([`crate::episode_boundary::Boundary`]).
pub const EPISODE_BOUNDARIES: &str = "adawam_episode_boundaries_total";
/// Bytes the inspector's per-session rings hold.
pub const INSPECTOR_BYTES: &str = "adawam_inspector_bytes";
/// Inspector events a page fell too far behind to receive.
pub const INSPECTOR_DROPPED: &str = "adawam_inspector_events_dropped_total";
/// Inspector pages subscribed to a session's events now.
pub const INSPECTOR_PAGES: &str = "adawam_inspector_pages";

/// Registers every metric with its known label sets at zero, so that each
/// is exported from start-up (a scrape before the first request sees
/// `adawam_requests_total{...} 0`, not nothing).
pub fn register() {
    use metrics::{counter, gauge, histogram};
    for (api, method) in [("grpc", "Act"), ("http", "Act"), ("openpi", "infer")] {
        counter!(REQUESTS, "api" => api, "method" => method, "outcome" => "OK").absolute(0);
        let _ = histogram!(REQUEST_DURATION, "api" => api, "method" => method);
        let _ = histogram!(REQUEST_OVERHEAD, "api" => api);
    }
    let _ = histogram!(QUEUE_SECONDS);
    for module in [
        "encoder",
        "router",
        "text_reasoner",
        "video_dit",
        "action_dit",
    ] {
        let _ = histogram!(MODULE_SECONDS, "module" => module);
        counter!(MODULE_SAMPLES, "module" => module).absolute(0);
    }
    for stage in ["perceive", "reason", "imagine", "act"] {
        let _ = histogram!(BATCH_SIZE, "stage" => stage);
    }
    for bit in ["text", "visual"] {
        counter!(ROUTER_FIRES, "bit" => bit).absolute(0);
    }
    for op in ["version", "load", "put", "delete"] {
        counter!(STORE_OPS, "op" => op, "outcome" => "ok").absolute(0);
        let _ = histogram!(STORE_SECONDS, "op" => op);
    }
    for reason in ["missing", "stale"] {
        counter!(SESSION_RESTORES, "reason" => reason).absolute(0);
    }
    for listener in ["http", "grpc", "openpi"] {
        counter!(CONNECTIONS_REFUSED, "listener" => listener).absolute(0);
    }
    for decision in ["degrade", "refuse"] {
        counter!(VISUAL_OVERLOAD, "decision" => decision).absolute(0);
        counter!(TEXT_OVERLOAD, "decision" => decision).absolute(0);
    }
    for reason in crate::episode_boundary::Boundary::ALL {
        counter!(EPISODE_BOUNDARIES, "reason" => reason.as_str()).absolute(0);
    }
    gauge!(INSPECTOR_BYTES).set(0.0);
    gauge!(INSPECTOR_PAGES).set(0.0);
    for name in [
        CHUNKS,
        PREEMPTIONS,
        ABANDONED,
        STEP_REPLAYS,
        INSPECTOR_DROPPED,
        SUBTASK_TRUNCATED,
    ] {
        counter!(name).absolute(0);
    }
    for name in [ACTIVE_SESSIONS, SESSION_LIMIT, QUEUE_DEPTH, READY] {
        gauge!(name).set(0.0);
    }
}

/// Describes every metric (the `# HELP` lines).
pub fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_counter!(REQUESTS, "Requests by API, method and outcome.");
    describe_histogram!(
        REQUEST_DURATION,
        Unit::Seconds,
        "End-to-end request latency."
    );
    describe_histogram!(
        QUEUE_SECONDS,
        Unit::Seconds,
        "Time from admission to the first stage."
    );
    describe_histogram!(
        MODULE_SECONDS,
        Unit::Seconds,
        "Compute time per batched module call."
    );
    describe_counter!(MODULE_SAMPLES, "Rows processed per module.");
    describe_histogram!(
        BATCH_SIZE,
        "Rows per stage call (perceive, reason, imagine, act)."
    );
    describe_counter!(ROUTER_FIRES, "Chunks whose <TR> or <VR> fired.");
    describe_counter!(CHUNKS, "Action chunks produced.");
    describe_histogram!(
        INPUT_NOVELTY,
        "Each chunk's input novelty: the router's pooled visual latent against the training frames (1 = their 99th percentile)."
    );
    describe_gauge!(ACTIVE_SESSIONS, "Sessions held.");
    describe_gauge!(
        SESSION_LIMIT,
        "The most sessions held at once (--max-sessions, or fewer where the device memory plan holds fewer)."
    );
    describe_gauge!(QUEUE_DEPTH, "Requests waiting in the scheduler queue.");
    describe_counter!(
        PREEMPTIONS,
        "Fast-path batches run between the flow steps of a VideoDiT pass."
    );
    describe_counter!(
        CONNECTIONS_REFUSED,
        "Connections closed at once because their listener held --max-connections."
    );
    describe_counter!(
        SUBTASK_TRUNCATED,
        "Subtasks the text reasoner's token limit cut (no end-of-sequence token)."
    );
    describe_counter!(
        TEXT_OVERLOAD,
        "<TR> rows that found the text backlog full: answered without a new subtask, or refused."
    );
    describe_counter!(
        VISUAL_OVERLOAD,
        "<VR> rows that found the visual backlog full: degraded to action-only, or refused."
    );
    describe_counter!(STORE_OPS, "Session-store (Redis) calls by op and outcome.");
    describe_histogram!(
        STORE_SECONDS,
        Unit::Seconds,
        "Session-store (Redis) call latency."
    );
    describe_counter!(
        SESSION_RESTORES,
        "Sessions loaded from the store (missing here, or a newer version there)."
    );
    describe_counter!(
        ABANDONED,
        "Queued steps dropped uncomputed because their client went away."
    );
    describe_histogram!(
        REQUEST_OVERHEAD,
        Unit::Seconds,
        "Time the server added to an answered step: from the handler's start (body received and parsed) to the reply's end, less the scheduler queue and the model compute, i.e. the module timings and the staged model's own work around them (what remains: admission, checkout, image decoding, hand-offs, waits between stages, dream encoding, the store write, encoding)."
    );
    describe_counter!(
        STEP_REPLAYS,
        "Retries of an applied step (the request named its step) answered with the stored reply, computing nothing."
    );
    describe_counter!(
        EPISODE_BOUNDARIES,
        "Episodes started on openpi connections, by reason: the first observation, a reset message, a new prompt or session_id, an idle gap, or a state jump back towards the episode's first state."
    );
    describe_gauge!(
        INSPECTOR_BYTES,
        Unit::Bytes,
        "Bytes held by the inspector's rings of recent steps, all sessions together."
    );
    describe_counter!(
        INSPECTOR_DROPPED,
        "Inspector events not delivered because the page fell more than its buffer behind."
    );
    describe_gauge!(
        INSPECTOR_PAGES,
        "Inspector pages following a session's events now."
    );
    describe_gauge!(
        READY,
        "1 when the model is loaded, warmed up and not draining."
    );
}

/// Every metric name the server exports.
pub const ALL: &[&str] = &[
    REQUESTS,
    REQUEST_DURATION,
    QUEUE_SECONDS,
    MODULE_SECONDS,
    MODULE_SAMPLES,
    BATCH_SIZE,
    ROUTER_FIRES,
    CHUNKS,
    INPUT_NOVELTY,
    ACTIVE_SESSIONS,
    SESSION_LIMIT,
    QUEUE_DEPTH,
    READY,
    PREEMPTIONS,
    VISUAL_OVERLOAD,
    TEXT_OVERLOAD,
    SUBTASK_TRUNCATED,
    CONNECTIONS_REFUSED,
    STORE_OPS,
    STORE_SECONDS,
    SESSION_RESTORES,
    ABANDONED,
    STEP_REPLAYS,
    REQUEST_OVERHEAD,
    EPISODE_BOUNDARIES,
    INSPECTOR_BYTES,
    INSPECTOR_DROPPED,
    INSPECTOR_PAGES,
];

#[cfg(test)]
mod tests {
    #[test]
    fn the_dashboard_and_the_api_doc_cover_every_metric() {
        let dashboard = include_str!("../../../deploy/monitoring/grafana/adawam-dashboard.json");
        let api = include_str!("../../../docs/api.md");
        for name in super::ALL {
            assert!(dashboard.contains(name), "no Grafana panel for {name}");
            assert!(api.contains(name), "docs/api.md does not list {name}");
        }
    }
}
