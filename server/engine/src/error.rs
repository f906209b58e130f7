//! The engine's one error type, free of any transport: every API maps it
//! to its own statuses (the API crate's `status` module: HTTP status, gRPC
//! code). Each variant names what went wrong and for which field, session
//! or limit.

use thiserror::Error;

/// An error answered to a client.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum EngineError {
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
    #[error(
        "the server holds its maximum of {max} sessions ({bound}); close idle ones or retry later"
    )]
    TooManySessions {
        /// The limit.
        max: usize,
        /// What sets it (the flag, or the device memory plan).
        bound: String,
    },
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

impl EngineError {
    /// A stable machine-readable name (the gRPC code's name where one fits),
    /// used in JSON error bodies, in the `adawam-error-code` gRPC metadata and
    /// as the `outcome` label of the request metrics.
    pub fn code_name(&self) -> &'static str {
        match self {
            EngineError::InvalidArgument(_) => "INVALID_ARGUMENT",
            EngineError::UnsupportedMediaType(_) => "UNSUPPORTED_MEDIA_TYPE",
            EngineError::SessionNotFound(_) => "NOT_FOUND",
            EngineError::Busy(_) => "FAILED_PRECONDITION",
            EngineError::StepMismatch { .. } => "STEP_MISMATCH",
            EngineError::TooManySessions { .. }
            | EngineError::TooManySessionsForKey { .. }
            | EngineError::RateLimited { .. }
            | EngineError::QueueFull(_)
            | EngineError::KeyQueueFull { .. }
            | EngineError::VisualBacklogFull(_)
            | EngineError::TextBacklogFull(_)
            | EngineError::PayloadTooLarge(_) => "RESOURCE_EXHAUSTED",
            EngineError::Unauthenticated(_) => "UNAUTHENTICATED",
            EngineError::DeadlineExceeded(_) => "DEADLINE_EXCEEDED",
            EngineError::ShuttingDown
            | EngineError::WarmingUp
            | EngineError::StoreUnavailable(_) => "UNAVAILABLE",
            EngineError::Conflict { .. } => "ABORTED",
            EngineError::Internal(_) => "INTERNAL",
        }
    }

    /// Seconds a client should wait before retrying, for 429 / 503 answers.
    pub fn retry_after_secs(&self) -> Option<u64> {
        match self {
            EngineError::QueueFull(_)
            | EngineError::KeyQueueFull { .. }
            | EngineError::VisualBacklogFull(_)
            | EngineError::TextBacklogFull(_)
            | EngineError::TooManySessions { .. }
            | EngineError::TooManySessionsForKey { .. }
            | EngineError::StoreUnavailable(_)
            | EngineError::WarmingUp => Some(1),
            EngineError::RateLimited { retry_after, .. } => {
                Some(retry_after.as_secs() + u64::from(retry_after.subsec_nanos() > 0))
                    .map(|s| s.max(1))
            }
            EngineError::ShuttingDown => Some(5),
            _ => None,
        }
    }
}

impl From<adawam_wire::WireError> for EngineError {
    fn from(e: adawam_wire::WireError) -> Self {
        match e {
            adawam_wire::WireError::Invalid(m) => EngineError::InvalidArgument(m),
            adawam_wire::WireError::Encode(m) => EngineError::Internal(m),
        }
    }
}

impl From<adawam_models::ModelError> for EngineError {
    fn from(e: adawam_models::ModelError) -> Self {
        use adawam_models::ModelError as M;
        match e {
            M::Observation(_) | M::Text(_) | M::InvalidRequest(_) => {
                EngineError::InvalidArgument(e.to_string())
            }
            other => EngineError::Internal(other.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_hints_round_up_to_whole_seconds() {
        assert_eq!(EngineError::QueueFull(1).retry_after_secs(), Some(1));
        let limited = |ms| EngineError::RateLimited {
            tenant: "a".into(),
            retry_after: std::time::Duration::from_millis(ms),
        };
        assert_eq!(limited(1500).retry_after_secs(), Some(2));
        assert_eq!(limited(3).retry_after_secs(), Some(1));
        assert_eq!(
            EngineError::InvalidArgument("x".into()).retry_after_secs(),
            None
        );
        assert_eq!(
            EngineError::Unauthenticated("k".into()).code_name(),
            "UNAUTHENTICATED"
        );
    }
}
