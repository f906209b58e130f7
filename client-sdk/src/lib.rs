//! # adawam-client: the Rust client of AdaWAM Serve
//!
//! - [`Client`] talks to one server over gRPC ([`Client::grpc`]) or HTTP
//!   ([`Client::http`]); connecting is retried, a request that reached the
//!   server never is.
//! - [`Session`] is a handle on one server-side session: `act`, `reset`, `close`.
//! - [`ClientError`] mirrors the server's statuses.
//! - [`ActionChunkBroker`] / [`BrokeredSession`] hand out one action per
//!   control tick and fetch the next chunk early.
//! - [`RealtimeExecutor`] executes at the control rate with real-time
//!   chunking: the next chunk is computed while the robot moves, and
//!   continues from the actions executed meanwhile ([`realtime`]).
//!
//! ```no_run
//! # async fn demo() -> Result<(), adawam_client::ClientError> {
//! use adawam_client::{Client, Image, Observation, SessionConfig};
//! let client = Client::grpc("http://127.0.0.1:50051").await?;
//! let session = client.create_session(SessionConfig::new("put the red cube in the basket")).await?;
//! let frame = Image::Raw { height: 64, width: 64, channels: 3, data: vec![0; 64 * 64 * 3] };
//! let obs = Observation {
//!     images: vec![("front".into(), frame.clone()), ("wrist".into(), frame)],
//!     state: vec![0.0; 8],
//!     client_timestamp: None,
//!     prefix: None,
//! };
//! let chunk = session.act(&obs).await?;
//! println!("{} actions, first {:?}", chunk.horizon, chunk.action(0));
//! session.close().await?;
//! # Ok(()) }
//! ```
//!
//! This crate depends on the wire types (`adawam-proto`) only, never on the server.

pub mod broker;
pub mod client;
pub mod error;
pub mod realtime;

pub use broker::{ActionChunkBroker, BrokeredSession, Merge};
pub use client::{
    ActionChunk, Client, ConnectOptions, Image, ModelInfo, Observation, Prefix, PrefixFollow,
    Retry, Router, Session, SessionConfig,
};
pub use error::ClientError;
pub use realtime::{RealtimeChunker, RealtimeConfig, RealtimeExecutor, RealtimeStats};
