//! The serving layer's errors and their mapping to HTTP statuses and gRPC
//! codes. Every API answers from this one table.

use axum::http::StatusCode;
use thiserror::Error;

/// An error answered to a client.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ServeError {
    /// The request is malformed or does not fit the model's spec.
    #[error("{0}")]
    InvalidArgument(String),
    /// Unknown, closed or expired session.
    #[error("session `{0}` not found (unknown, closed or expired)")]
    SessionNotFound(String),
    /// A second step for a session whose step is still running.
    #[error(
        "session `{0}` already has a step in flight; send the next observation after its reply"
    )]
    Busy(String),
    /// The request names an episode step (exactly-once retries) that is
    /// neither the session's next step nor the one just applied.
    #[error("step: the request is for step {requested}, but session `{session}` is at step {current} (its next chunk is step {current}; a retry may name step {} to get the last reply again)", .current.saturating_sub(1))]
    StepMismatch {
        /// The session.
        session: String,
        /// The step the request named.
        requested: u64,
        /// The session's step (the index of its next chunk).
        current: u64,
    },
    /// The session limit is reached.
    #[error("the server holds its maximum of {0} sessions; close idle ones or retry later")]
    TooManySessions(usize),
    /// The API key's session limit is reached.
    #[error("the API key `{tenant}` holds its maximum of {max} sessions on this server; close idle ones or retry later")]
    TooManySessionsForKey {
        /// The key's name.
        tenant: String,
        /// Its limit.
        max: usize,
    },
    /// The API key sent requests faster than its rate limit.
    #[error("the API key `{tenant}` is over its request rate limit; retry in {} ms", .retry_after.as_millis())]
    RateLimited {
        /// The key's name.
        tenant: String,
        /// When the next request would be admitted.
        retry_after: std::time::Duration,
    },
    /// No valid API key (when keys are configured).
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    /// The scheduler queue is full.
    #[error("the scheduler queue is full ({0} requests waiting); retry later")]
    QueueFull(usize),
    /// The API key holds its share of the scheduler queue.
    #[error("the API key `{tenant}` holds its share of the scheduler queue ({max} steps waiting, --key-queue-share); retry later")]
    KeyQueueFull {
        /// The key's name.
        tenant: String,
        /// Its share, in steps.
        max: usize,
    },
    /// `<VR>` fired but the visual backlog is full, and the server refuses
    /// rather than degrades (`--visual-overload refuse`).
    #[error("the <VR> backlog is full ({0} rows wait for a video pass); retry later (with --visual-overload degrade the server answers such rows action-only instead)")]
    VisualBacklogFull(usize),
    /// `<TR>` fired but the text backlog is full, and the server refuses
    /// rather than degrades (`--text-overload refuse`).
    #[error("the <TR> backlog is full ({0} rows wait for the text stage); retry later (with --text-overload degrade the server answers such rows without a new subtask instead)")]
    TextBacklogFull(usize),
    /// The request's deadline passed before its chunk was ready.
    #[error("deadline exceeded after {0} ms")]
    DeadlineExceeded(u64),
    /// The server is draining for shutdown.
    #[error("the server is shutting down and accepts no new work")]
    ShuttingDown,
    /// The model is still warming up; the server is not ready yet.
    #[error("the server is warming up and not ready yet; retry shortly")]
    WarmingUp,
    /// The body is larger than the configured limit.
    #[error("payload too large: {0}")]
    PayloadTooLarge(String),
    /// The body's content type is not JSON or msgpack.
    #[error("unsupported content type `{0}`: send application/json or application/msgpack")]
    UnsupportedMediaType(String),
    /// The shared session store holds another version of the session than
    /// the one this step started from: another replica changed it meanwhile.
    #[error("session `{session}` was changed by another replica (the store holds version {}, this replica started from {}); this replica's copy is discarded: retry the request", fmt_version(.stored), fmt_version(.expected))]
    Conflict {
        /// The session.
        session: String,
        /// Version in the store (`None`: absent).
        stored: Option<u64>,
        /// Version this replica wrote from (`None`: a new session).
        expected: Option<u64>,
    },
    /// The shared session store (Redis) cannot be reached or failed.
    #[error("the session store is unavailable ({0}); the session is unchanged: retry later")]
    StoreUnavailable(String),
    /// A failure inside the server (never the client's fault).
    #[error("internal error: {0}")]
    Internal(String),
}

fn fmt_version(v: &Option<u64>) -> String {
    v.map_or_else(|| "none".to_string(), |v| v.to_string())
}

impl ServeError {
    /// The HTTP status.
    pub fn http_status(&self) -> StatusCode {
        match self {
            ServeError::InvalidArgument(_) => StatusCode::BAD_REQUEST,
            ServeError::SessionNotFound(_) => StatusCode::NOT_FOUND,
            ServeError::Busy(_) | ServeError::StepMismatch { .. } => StatusCode::CONFLICT,
            ServeError::TooManySessions(_)
            | ServeError::TooManySessionsForKey { .. }
            | ServeError::RateLimited { .. }
            | ServeError::QueueFull(_)
            | ServeError::KeyQueueFull { .. }
            | ServeError::VisualBacklogFull(_)
            | ServeError::TextBacklogFull(_) => StatusCode::TOO_MANY_REQUESTS,
            ServeError::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            ServeError::DeadlineExceeded(_) => StatusCode::GATEWAY_TIMEOUT,
            ServeError::ShuttingDown | ServeError::WarmingUp => StatusCode::SERVICE_UNAVAILABLE,
            ServeError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ServeError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ServeError::Conflict { .. } => StatusCode::CONFLICT,
            ServeError::StoreUnavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ServeError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The gRPC status code.
    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            ServeError::InvalidArgument(_) | ServeError::UnsupportedMediaType(_) => {
                tonic::Code::InvalidArgument
            }
            ServeError::SessionNotFound(_) => tonic::Code::NotFound,
            ServeError::Busy(_) | ServeError::StepMismatch { .. } => {
                tonic::Code::FailedPrecondition
            }
            ServeError::TooManySessions(_)
            | ServeError::TooManySessionsForKey { .. }
            | ServeError::RateLimited { .. }
            | ServeError::QueueFull(_)
            | ServeError::KeyQueueFull { .. }
            | ServeError::VisualBacklogFull(_)
            | ServeError::TextBacklogFull(_)
            | ServeError::PayloadTooLarge(_) => tonic::Code::ResourceExhausted,
            ServeError::Unauthenticated(_) => tonic::Code::Unauthenticated,
            ServeError::DeadlineExceeded(_) => tonic::Code::DeadlineExceeded,
            ServeError::ShuttingDown | ServeError::WarmingUp | ServeError::StoreUnavailable(_) => {
                tonic::Code::Unavailable
            }
            ServeError::Conflict { .. } => tonic::Code::Aborted,
            ServeError::Internal(_) => tonic::Code::Internal,
        }
    }

    /// A stable machine-readable name (the gRPC code's name), used in JSON
    /// error bodies and as the `outcome` label of the request metrics.
    pub fn code_name(&self) -> &'static str {
        match self {
            ServeError::UnsupportedMediaType(_) => return "UNSUPPORTED_MEDIA_TYPE",
            ServeError::StepMismatch { .. } => return "STEP_MISMATCH",
            _ => {}
        }
        match self.grpc_code() {
            tonic::Code::InvalidArgument => "INVALID_ARGUMENT",
            tonic::Code::NotFound => "NOT_FOUND",
            tonic::Code::FailedPrecondition => "FAILED_PRECONDITION",
            tonic::Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
            tonic::Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
            tonic::Code::Unavailable => "UNAVAILABLE",
            tonic::Code::Aborted => "ABORTED",
            tonic::Code::Unauthenticated => "UNAUTHENTICATED",
            _ => "INTERNAL",
        }
    }

    /// Seconds a client should wait before retrying, for 429 / 503 answers.
    pub fn retry_after_secs(&self) -> Option<u64> {
        match self {
            ServeError::QueueFull(_)
            | ServeError::KeyQueueFull { .. }
            | ServeError::VisualBacklogFull(_)
            | ServeError::TextBacklogFull(_)
            | ServeError::TooManySessions(_)
            | ServeError::TooManySessionsForKey { .. }
            | ServeError::StoreUnavailable(_)
            | ServeError::WarmingUp => Some(1),
            ServeError::RateLimited { retry_after, .. } => {
                Some(retry_after.as_secs() + u64::from(retry_after.subsec_nanos() > 0))
                    .map(|s| s.max(1))
            }
            ServeError::ShuttingDown => Some(5),
            _ => None,
        }
    }
}

impl From<adawam_wire::WireError> for ServeError {
    fn from(e: adawam_wire::WireError) -> Self {
        match e {
            adawam_wire::WireError::Invalid(m) => ServeError::InvalidArgument(m),
            adawam_wire::WireError::Encode(m) => ServeError::Internal(m),
        }
    }
}

impl From<adawam_models::ModelError> for ServeError {
    fn from(e: adawam_models::ModelError) -> Self {
        use adawam_models::ModelError as M;
        match e {
            M::Observation(_) | M::Text(_) | M::InvalidRequest(_) => {
                ServeError::InvalidArgument(e.to_string())
            }
            other => ServeError::Internal(other.to_string()),
        }
    }
}

/// gRPC metadata key of every error's [`ServeError::code_name`], which
/// tells apart errors that share a gRPC code (`STEP_MISMATCH` and a busy
/// session are both FAILED_PRECONDITION).
pub const ERROR_CODE_METADATA: &str = "adawam-error-code";

impl From<ServeError> for tonic::Status {
    fn from(e: ServeError) -> Self {
        let mut status = tonic::Status::new(e.grpc_code(), e.to_string());
        status.metadata_mut().insert(
            ERROR_CODE_METADATA,
            tonic::metadata::MetadataValue::from_static(e.code_name()),
        );
        if let Some(secs) = e.retry_after_secs() {
            if let Ok(v) = secs.to_string().parse() {
                status.metadata_mut().insert("retry-after", v);
            }
        }
        status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_maps_consistently() {
        let cases = [
            (
                ServeError::InvalidArgument("x".into()),
                400,
                tonic::Code::InvalidArgument,
            ),
            (
                ServeError::SessionNotFound("s".into()),
                404,
                tonic::Code::NotFound,
            ),
            (
                ServeError::Busy("s".into()),
                409,
                tonic::Code::FailedPrecondition,
            ),
            (
                ServeError::TooManySessions(3),
                429,
                tonic::Code::ResourceExhausted,
            ),
            (
                ServeError::QueueFull(3),
                429,
                tonic::Code::ResourceExhausted,
            ),
            (
                ServeError::DeadlineExceeded(5),
                504,
                tonic::Code::DeadlineExceeded,
            ),
            (ServeError::ShuttingDown, 503, tonic::Code::Unavailable),
            (ServeError::WarmingUp, 503, tonic::Code::Unavailable),
            (
                ServeError::PayloadTooLarge("b".into()),
                413,
                tonic::Code::ResourceExhausted,
            ),
            (
                ServeError::UnsupportedMediaType("t".into()),
                415,
                tonic::Code::InvalidArgument,
            ),
            (
                ServeError::Conflict {
                    session: "s".into(),
                    stored: Some(4),
                    expected: Some(3),
                },
                409,
                tonic::Code::Aborted,
            ),
            (
                ServeError::StoreUnavailable("down".into()),
                503,
                tonic::Code::Unavailable,
            ),
            (ServeError::Internal("i".into()), 500, tonic::Code::Internal),
            (
                ServeError::Unauthenticated("k".into()),
                401,
                tonic::Code::Unauthenticated,
            ),
            (
                ServeError::TooManySessionsForKey {
                    tenant: "a".into(),
                    max: 2,
                },
                429,
                tonic::Code::ResourceExhausted,
            ),
            (
                ServeError::RateLimited {
                    tenant: "a".into(),
                    retry_after: std::time::Duration::from_millis(1500),
                },
                429,
                tonic::Code::ResourceExhausted,
            ),
        ];
        for (e, http, grpc) in cases {
            assert_eq!(e.http_status().as_u16(), http, "{e}");
            assert_eq!(e.grpc_code(), grpc, "{e}");
        }
        assert_eq!(ServeError::QueueFull(1).retry_after_secs(), Some(1));
        let limited = |ms| ServeError::RateLimited {
            tenant: "a".into(),
            retry_after: std::time::Duration::from_millis(ms),
        };
        assert_eq!(limited(1500).retry_after_secs(), Some(2));
        assert_eq!(limited(3).retry_after_secs(), Some(1));
        assert_eq!(
            ServeError::Unauthenticated("k".into()).code_name(),
            "UNAUTHENTICATED"
        );
        let s: tonic::Status = ServeError::QueueFull(1).into();
        assert_eq!(
            s.metadata()
                .get("retry-after")
                .and_then(|v| v.to_str().ok()),
            Some("1")
        );
    }
}
