//! # adawam-server: AdaWAM Serve
//!
//! The serving layer: I/O, sessions and scheduling around the model runtime
//! of `adawam-models`. No tensor math lives here beyond moving tensors.
//!
//! ## Layout, in the order a request flows
//!
//! | module | role |
//! |---|---|
//! | [`grpc`], [`http`], [`openpi`] | the front ends: `adawam.v1.PolicyService` (tonic, with health and reflection), the HTTP API (axum, JSON or msgpack), and the openpi WebSocket protocol |
//! | `adawam-wire` (`server/wire`) | wire decoding, pure and fuzzed: JSON, msgpack-numpy, protobuf and openpi frames into one observation; PNG/JPEG/raw images under limits, resizing |
//! | [`auth`], [`tls`], [`listener`] | API keys (who a request acts for), the per-key rate limit, rustls, and the connection and read-time limits of every listener |
//! | [`core`] | the API-agnostic service both front ends call: one code path |
//! | [`response`] | what it answers: a session's state, an action chunk (kept per session for exactly-once retries) |
//! | [`session`] | per-session state in a dashmap, one step in flight per session, TTL, limits, ownership by API key |
//! | [`store`] | the optional shared session store: versioned snapshots in Redis, compare-and-set, for failover across replicas |
//! | [`scheduler`] | the executor thread that owns the model (any `StagedModel`): bounded queue, cross-session batching, the text stage, staged visual reasoning, the `<VR>` backlog |
//! | [`metrics`] | Prometheus names and recording |
//! | [`error`] | [`error::ServeError`] and its HTTP / gRPC mapping |
//! | [`config`], [`serve`] | command-line flags (also `ADAWAM_*` env vars), start-up, warm-up, graceful shutdown |
//!
//! The model runs on one thread ([`scheduler::Scheduler`]); API handlers run
//! on tokio and talk to it through a bounded channel and one-shot replies.

pub mod auth;
pub mod config;
pub mod core;
pub mod error;
pub mod grpc;
pub mod http;
pub mod listener;
pub mod metrics;
pub mod openpi;
pub mod response;
pub mod scheduler;
pub mod serve;
pub mod session;
pub mod store;
pub mod tls;
