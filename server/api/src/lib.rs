//! # adawam-api: AdaWAM Serve's APIs
//!
//! The front ends over the transport-free engine (`adawam-engine`,
//! `server/engine`), the one error-to-status map, the Prometheus exporter
//! and gauges, and the listeners. No tensor math and no session or
//! scheduling logic live here. The `adawam` binary (`server/`,
//! `adawam-server`) starts them.
//!
//! ## Layout, in the order a request flows
//!
//! | module | role |
//! |---|---|
//! | [`listener`], [`tls`] | the connection and read-time limits of every listener (slowloris), rustls |
//! | [`grpc`], [`http`], [`openpi`] | the front ends: `adawam.v1.PolicyService` (tonic, with health and reflection), the HTTP API (axum, JSON or msgpack), and the openpi WebSocket protocol |
//! | `adawam-wire` (`server/wire`) | wire decoding, pure and fuzzed: JSON, msgpack-numpy, protobuf and openpi frames into one observation |
//! | `adawam-engine` (`server/engine`) | auth, sessions, the store, admission, the scheduler, the request lifecycle |
//! | [`inspector`] | the live session inspector at `/ui`: the bundled page (`ui/`, built by `build.rs`), its JSON and server-sent-event routes |
//! | [`status`] | engine errors → HTTP statuses and gRPC codes, one table |
//! | [`metrics`] | the Prometheus exporter, the request metrics, the gauges |
//!
//! The model runs on one thread (`adawam_engine::scheduler::Scheduler`); API
//! handlers run on tokio and talk to it through a bounded channel and
//! one-shot replies.

pub mod grpc;
pub mod http;
pub mod inspector;
pub mod listener;
pub mod metrics;
pub mod openpi;
pub mod status;
pub mod tls;
