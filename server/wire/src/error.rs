//! The one error type of the wire crate.

/// Why a request body or an observation in it is unusable, or why a reply
/// could not be encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The input is malformed or out of bounds; the message names the field.
    /// The API answers 400 (gRPC `INVALID_ARGUMENT`).
    #[error("{0}")]
    Invalid(String),
    /// Encoding a reply failed: a defect on the server's side (500).
    #[error("{0}")]
    Encode(String),
}

/// A [`WireError::Invalid`] with this message.
pub(crate) fn invalid(msg: impl Into<String>) -> WireError {
    WireError::Invalid(msg.into())
}
