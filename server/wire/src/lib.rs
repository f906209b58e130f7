//! AdaWAM Serve's wire formats: every way an observation arrives, decoded
//! into one [`WireObservation`], and then into the model's observation.
//!
//! Pure functions over bytes: no sockets, no async, no server state. Each
//! decoder is a fuzz target (`fuzz/`) and bounded in memory: the peak
//! allocation of decoding a body stays within a small multiple of its size
//! (`tests/decode_memory.rs` measures it).
//!
//! | module | format |
//! |---|---|
//! | [`json`] | the HTTP API's JSON act body |
//! | [`msgpack`] | the HTTP API's msgpack act body |
//! | [`msgpack_numpy`] | msgpack-numpy arrays, and bounded msgpack parsing |
//! | [`openpi`] | openpi WebSocket frames and their key maps |
//! | [`protobuf`] | the gRPC observation |
//! | [`observation`] | the structural checks, image decoding under limits, resizing |
//!
//! Errors are one [`WireError`]; the API crate maps it to a status.

pub mod error;
pub mod json;
pub mod msgpack;
pub mod msgpack_numpy;
pub mod observation;
pub mod openpi;
pub mod protobuf;

pub use error::WireError;
pub use observation::{WireImage, WireImageData, WireObservation};
