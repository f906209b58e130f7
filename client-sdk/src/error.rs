//! Typed errors that mirror the server's statuses (`docs/api.md`).

use thiserror::Error;

/// An error from AdaWAM Serve or from reaching it.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ClientError {
    /// 400 / INVALID_ARGUMENT: the request names its bad field.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// 404 / NOT_FOUND: unknown, closed or expired session.
    #[error("not found: {0}")]
    NotFound(String),
    /// 409 / FAILED_PRECONDITION: a step is already in flight for the session.
    #[error("busy: {0}")]
    Busy(String),
    /// 409 / FAILED_PRECONDITION with code `STEP_MISMATCH`: the step the
    /// request named is neither the session's next step nor the one just
    /// applied (the message says where the session is).
    #[error("step mismatch: {0}")]
    StepMismatch(String),
    /// 409 / ABORTED: another replica changed the session while this step
    /// ran (shared session store); the step was not applied, so resending
    /// the same observation is safe.
    #[error("conflict: {0}")]
    Conflict(String),
    /// 429 / RESOURCE_EXHAUSTED: queue full or session limit; retry after the hint.
    #[error("resource exhausted: {message}")]
    ResourceExhausted {
        /// The server's message.
        message: String,
        /// Seconds the server asked to wait.
        retry_after_secs: Option<u64>,
    },
    /// 504 / DEADLINE_EXCEEDED.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// 503 / UNAVAILABLE: the server is draining or unreachable.
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// 401 / UNAUTHENTICATED: no API key, or one the server does not know.
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    /// 413: the body is too large.
    #[error("payload too large: {0}")]
    PayloadTooLarge(String),
    /// 500 / INTERNAL, or any other server status.
    #[error("server error: {0}")]
    Internal(String),
    /// The connection could not be made (nothing was sent).
    #[error("cannot connect: {0}")]
    Connect(String),
    /// The answer could not be understood.
    #[error("unexpected answer: {0}")]
    Protocol(String),
}

impl ClientError {
    /// The server's code name for the error (`NOT_FOUND`, …), or `CONNECT`
    /// and `PROTOCOL` for failures on the client's side.
    pub fn code(&self) -> &'static str {
        match self {
            ClientError::InvalidArgument(_) => "INVALID_ARGUMENT",
            ClientError::NotFound(_) => "NOT_FOUND",
            ClientError::Busy(_) => "FAILED_PRECONDITION",
            ClientError::StepMismatch(_) => "STEP_MISMATCH",
            ClientError::Conflict(_) => "ABORTED",
            ClientError::ResourceExhausted { .. } => "RESOURCE_EXHAUSTED",
            ClientError::DeadlineExceeded(_) => "DEADLINE_EXCEEDED",
            ClientError::Unavailable(_) => "UNAVAILABLE",
            ClientError::Unauthenticated(_) => "UNAUTHENTICATED",
            ClientError::PayloadTooLarge(_) => "PAYLOAD_TOO_LARGE",
            ClientError::Internal(_) => "INTERNAL",
            ClientError::Connect(_) => "CONNECT",
            ClientError::Protocol(_) => "PROTOCOL",
        }
    }

    /// Whether retrying the same request is safe and may succeed: only when
    /// nothing reached the server (a failed connect).
    pub fn is_retryable(&self) -> bool {
        matches!(self, ClientError::Connect(_))
    }

    /// Whether resending a step that names its step index is safe and may
    /// succeed: the server either never applied it or answers a retry with
    /// the stored reply. So besides a failed connect: a lost reply or an
    /// unavailable server, the session still busy with the lost attempt,
    /// and another replica's race.
    pub fn is_retryable_step(&self) -> bool {
        matches!(
            self,
            ClientError::Connect(_)
                | ClientError::Unavailable(_)
                | ClientError::Busy(_)
                | ClientError::Conflict(_)
        )
    }
}

impl From<tonic::Status> for ClientError {
    fn from(s: tonic::Status) -> Self {
        let m = s.message().to_string();
        match s.code() {
            tonic::Code::InvalidArgument => ClientError::InvalidArgument(m),
            tonic::Code::NotFound => ClientError::NotFound(m),
            tonic::Code::FailedPrecondition
                if s.metadata()
                    .get("adawam-error-code")
                    .and_then(|v| v.to_str().ok())
                    == Some("STEP_MISMATCH") =>
            {
                ClientError::StepMismatch(m)
            }
            tonic::Code::FailedPrecondition => ClientError::Busy(m),
            tonic::Code::Aborted => ClientError::Conflict(m),
            tonic::Code::ResourceExhausted => ClientError::ResourceExhausted {
                message: m,
                retry_after_secs: s
                    .metadata()
                    .get("retry-after")
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.parse().ok()),
            },
            tonic::Code::DeadlineExceeded => ClientError::DeadlineExceeded(m),
            tonic::Code::Unavailable => ClientError::Unavailable(m),
            tonic::Code::Unauthenticated => ClientError::Unauthenticated(m),
            tonic::Code::OutOfRange => ClientError::PayloadTooLarge(m),
            _ => ClientError::Internal(format!("{:?}: {m}", s.code())),
        }
    }
}

/// Maps an HTTP error answer (`{"error": {"code", "message"}}`).
pub(crate) fn from_http(status: u16, retry_after: Option<u64>, body: &str) -> ClientError {
    let parsed = serde_json::from_str::<serde_json::Value>(body).ok();
    let field = |name: &str| {
        parsed
            .as_ref()
            .and_then(|v| v.pointer(name))
            .and_then(|m| m.as_str())
            .map(str::to_string)
    };
    let message = field("/error/message").unwrap_or_else(|| body.to_string());
    match status {
        400 | 415 => ClientError::InvalidArgument(message),
        401 => ClientError::Unauthenticated(message),
        404 => ClientError::NotFound(message),
        409 if field("/error/code").as_deref() == Some("ABORTED") => ClientError::Conflict(message),
        409 if field("/error/code").as_deref() == Some("STEP_MISMATCH") => {
            ClientError::StepMismatch(message)
        }
        409 => ClientError::Busy(message),
        413 => ClientError::PayloadTooLarge(message),
        429 => ClientError::ResourceExhausted {
            message,
            retry_after_secs: retry_after,
        },
        503 => ClientError::Unavailable(message),
        504 => ClientError::DeadlineExceeded(message),
        _ => ClientError::Internal(format!("HTTP {status}: {message}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statuses_map_to_variants() {
        assert!(matches!(
            ClientError::from(tonic::Status::not_found("x")),
            ClientError::NotFound(_)
        ));
        assert!(matches!(
            ClientError::from(tonic::Status::failed_precondition("x")),
            ClientError::Busy(_)
        ));
        let e = from_http(
            429,
            Some(1),
            r#"{"error": {"code": "RESOURCE_EXHAUSTED", "message": "full"}}"#,
        );
        assert_eq!(
            e,
            ClientError::ResourceExhausted {
                message: "full".into(),
                retry_after_secs: Some(1)
            }
        );
        assert_eq!(
            from_http(400, None, "plain"),
            ClientError::InvalidArgument("plain".into())
        );
        assert_eq!(
            from_http(
                409,
                None,
                r#"{"error": {"code": "ABORTED", "message": "raced"}}"#
            ),
            ClientError::Conflict("raced".into())
        );
        assert_eq!(
            from_http(
                409,
                None,
                r#"{"error": {"code": "STEP_MISMATCH", "message": "step 3"}}"#
            ),
            ClientError::StepMismatch("step 3".into())
        );
        let mut st = tonic::Status::failed_precondition("step 3");
        st.metadata_mut()
            .insert("adawam-error-code", "STEP_MISMATCH".parse().unwrap());
        assert_eq!(
            ClientError::from(st),
            ClientError::StepMismatch("step 3".into())
        );
        assert!(matches!(
            ClientError::from(tonic::Status::aborted("x")),
            ClientError::Conflict(_)
        ));
        assert!(matches!(
            from_http(
                401,
                None,
                r#"{"error": {"code": "UNAUTHENTICATED", "message": "k"}}"#
            ),
            ClientError::Unauthenticated(_)
        ));
        assert!(matches!(
            ClientError::from(tonic::Status::unauthenticated("x")),
            ClientError::Unauthenticated(_)
        ));
        assert!(ClientError::Connect("refused".into()).is_retryable());
        assert!(!ClientError::Unavailable("draining".into()).is_retryable());
    }
}
