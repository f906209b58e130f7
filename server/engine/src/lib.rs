//! # adawam-engine: the serving engine, free of any transport
//!
//! Sessions, the shared store, admission and the scheduler around any
//! model that implements `adawam_models::StagedModel`, and the one request
//! lifecycle every API calls ([`core::PolicyCore`]). No sockets, no HTTP or
//! gRPC types: the API crate (`adawam-server`) translates to and from these
//! calls and maps [`error::EngineError`] to its statuses.
//!
//! ## Layout, in the order a request flows
//!
//! | module | role |
//! |---|---|
//! | [`auth`] | API keys (who a request acts for, from an `Authorization` value) and the per-key rate limit |
//! | [`core`] | the lifecycle: authorize → drain → admission → checkout → exactly-once check → structural checks → decode on the blocking pool → compute → encode dreams → commit → reply |
//! | [`episode_boundary`] | when a connection that never says so (openpi) starts a new episode: reset, prompt, idle gap, state jump |
//! | [`session`] | per-session state in a dashmap, one step in flight per session, TTL, limits, ownership by API key, the last reply |
//! | [`store`] | the optional shared session store: versioned snapshots in Redis, compare-and-set, for failover across replicas |
//! | [`scheduler`] | the executor thread that owns the model (any `StagedModel`): bounded queue, cross-session batching, weighted fair turns per key, the text stage, staged visual reasoning, the `<TR>` / `<VR>` backlogs |
//! | [`inspector`] | the live session inspector's state: a bounded ring of recent steps per session, sampled camera and dream frames, a bounded event channel per session |
//! | [`response`] | what it answers: a session's state, an action chunk |
//! | [`metrics`] | the metric catalogue: names, descriptions, registration |
//! | [`error`] | [`error::EngineError`] |
//!
//! Observations arrive already decoded from their wire format by
//! `adawam-wire`; the engine runs its structural checks and image decoding.

pub mod auth;
pub mod core;
pub mod episode_boundary;
pub mod error;
pub mod inspector;
pub mod metrics;
pub mod response;
pub mod scheduler;
pub mod session;
pub mod store;
