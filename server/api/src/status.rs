//! The one error-to-status map: every API answers an engine error with the
//! HTTP status or gRPC code of this table, and gRPC errors carry the
//! error's code name in metadata.

use adawam_engine::error::EngineError;
use axum::http::StatusCode;

/// The HTTP status of an error: the one its code name (the engine's
/// grouping of errors) names; an oversized body is 413 rather than 429.
pub fn http_status(e: &EngineError) -> StatusCode {
    if let EngineError::PayloadTooLarge(_) = e {
        return StatusCode::PAYLOAD_TOO_LARGE;
    }
    match e.code_name() {
        "INVALID_ARGUMENT" => StatusCode::BAD_REQUEST,
        "UNSUPPORTED_MEDIA_TYPE" => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "NOT_FOUND" => StatusCode::NOT_FOUND,
        "FAILED_PRECONDITION" | "STEP_MISMATCH" | "ABORTED" => StatusCode::CONFLICT,
        "RESOURCE_EXHAUSTED" => StatusCode::TOO_MANY_REQUESTS,
        "UNAUTHENTICATED" => StatusCode::UNAUTHORIZED,
        "DEADLINE_EXCEEDED" => StatusCode::GATEWAY_TIMEOUT,
        "UNAVAILABLE" => StatusCode::SERVICE_UNAVAILABLE,
        _ => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// The gRPC code of an error: the one its code name (the engine's
/// grouping of errors) names.
pub fn grpc_code(e: &EngineError) -> tonic::Code {
    match e.code_name() {
        "INVALID_ARGUMENT" | "UNSUPPORTED_MEDIA_TYPE" => tonic::Code::InvalidArgument,
        "NOT_FOUND" => tonic::Code::NotFound,
        "FAILED_PRECONDITION" | "STEP_MISMATCH" => tonic::Code::FailedPrecondition,
        "RESOURCE_EXHAUSTED" => tonic::Code::ResourceExhausted,
        "UNAUTHENTICATED" => tonic::Code::Unauthenticated,
        "DEADLINE_EXCEEDED" => tonic::Code::DeadlineExceeded,
        "UNAVAILABLE" => tonic::Code::Unavailable,
        "ABORTED" => tonic::Code::Aborted,
        _ => tonic::Code::Internal,
    }
}

/// gRPC metadata key of every error's [`EngineError::code_name`], which
/// tells apart errors that share a gRPC code (`STEP_MISMATCH` and a busy
/// session are both FAILED_PRECONDITION).
pub const ERROR_CODE_METADATA: &str = "adawam-error-code";

/// The gRPC status of an error: its code, its message, its code name in
/// [`ERROR_CODE_METADATA`] and, for 429 / 503 kinds, `retry-after`.
pub fn grpc_status(e: EngineError) -> tonic::Status {
    let mut status = tonic::Status::new(grpc_code(&e), e.to_string());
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_maps_consistently() {
        let cases = [
            (
                EngineError::InvalidArgument("x".into()),
                400,
                tonic::Code::InvalidArgument,
            ),
            (
                EngineError::SessionNotFound("s".into()),
                404,
                tonic::Code::NotFound,
            ),
            (
                EngineError::Busy("s".into()),
                409,
                tonic::Code::FailedPrecondition,
            ),
            (
                EngineError::StepMismatch {
                    session: "s".into(),
                    requested: 3,
                    current: 1,
                },
                409,
                tonic::Code::FailedPrecondition,
            ),
            (
                EngineError::TooManySessions {
                    max: 3,
                    bound: "--max-sessions".into(),
                },
                429,
                tonic::Code::ResourceExhausted,
            ),
            (
                EngineError::QueueFull(3),
                429,
                tonic::Code::ResourceExhausted,
            ),
            (
                EngineError::DeadlineExceeded(5),
                504,
                tonic::Code::DeadlineExceeded,
            ),
            (EngineError::ShuttingDown, 503, tonic::Code::Unavailable),
            (EngineError::WarmingUp, 503, tonic::Code::Unavailable),
            (
                EngineError::PayloadTooLarge("b".into()),
                413,
                tonic::Code::ResourceExhausted,
            ),
            (
                EngineError::UnsupportedMediaType("t".into()),
                415,
                tonic::Code::InvalidArgument,
            ),
            (
                EngineError::Conflict {
                    session: "s".into(),
                    stored: Some(4),
                    expected: Some(3),
                },
                409,
                tonic::Code::Aborted,
            ),
            (
                EngineError::StoreUnavailable("down".into()),
                503,
                tonic::Code::Unavailable,
            ),
            (
                EngineError::Internal("i".into()),
                500,
                tonic::Code::Internal,
            ),
            (
                EngineError::Unauthenticated("k".into()),
                401,
                tonic::Code::Unauthenticated,
            ),
            (
                EngineError::TooManySessionsForKey {
                    tenant: "a".into(),
                    max: 2,
                },
                429,
                tonic::Code::ResourceExhausted,
            ),
            (
                EngineError::RateLimited {
                    tenant: "a".into(),
                    retry_after: std::time::Duration::from_millis(1500),
                },
                429,
                tonic::Code::ResourceExhausted,
            ),
        ];
        for (e, http, grpc) in cases {
            assert_eq!(http_status(&e).as_u16(), http, "{e}");
            assert_eq!(grpc_code(&e), grpc, "{e}");
        }
        let s = grpc_status(EngineError::QueueFull(1));
        assert_eq!(
            s.metadata()
                .get("retry-after")
                .and_then(|v| v.to_str().ok()),
            Some("1")
        );
        assert_eq!(
            s.metadata()
                .get(ERROR_CODE_METADATA)
                .and_then(|v| v.to_str().ok()),
            Some("RESOURCE_EXHAUSTED")
        );
    }
}
