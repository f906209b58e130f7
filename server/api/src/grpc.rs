//! gRPC front end: `adawam.v1.PolicyService` on tonic, plus
//! `grpc.health.v1` and server reflection (so grpcurl needs no proto file).
//!
//! With API keys configured, [`authorize`] (a tonic interceptor) checks the
//! `authorization` metadata of every PolicyService call (`Bearer <key>` or
//! `Api-Key <key>`) and answers UNAUTHENTICATED without it; health and
//! reflection stay open.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use adawam_models::ReasoningMode;
use adawam_proto::v1 as pb;
use adawam_proto::v1::policy_service_server::PolicyService;
use futures::Stream;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::metrics;
use adawam_engine::auth::Tenant;
use adawam_engine::core::{millis as ms, CreateSession, PolicyCore};
use adawam_engine::error::EngineError;
use adawam_engine::response::{ChunkView, SessionView};
use adawam_wire::protobuf::observation_from_pb;

/// The service implementation.
#[derive(Debug, Clone)]
pub struct GrpcPolicy {
    core: Arc<PolicyCore>,
}

impl GrpcPolicy {
    /// Serves `core`.
    pub fn new(core: Arc<PolicyCore>) -> Self {
        GrpcPolicy { core }
    }
}

/// The interceptor in front of PolicyService: checks the API key (and the
/// key's rate limit) and puts the caller's [`Tenant`] into the request's
/// extensions.
pub fn authorize(
    core: Arc<PolicyCore>,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |mut req: Request<()>| {
        let start = Instant::now();
        // Metadata that is not visible ASCII cannot hold a valid key.
        let header = req
            .metadata()
            .get("authorization")
            .map(|v| v.to_str().unwrap_or(""));
        match core.authorize(header) {
            Ok(tenant) => {
                req.extensions_mut().insert(tenant);
                Ok(req)
            }
            Err(e) => {
                metrics::request(
                    "grpc",
                    "authorize",
                    e.code_name(),
                    start.elapsed().as_secs_f64(),
                );
                Err(crate::status::grpc_status(e))
            }
        }
    }
}

/// The caller the interceptor authorized.
fn caller<T>(req: &Request<T>) -> Result<Tenant, Status> {
    req.extensions()
        .get::<Tenant>()
        .cloned()
        .ok_or_else(|| Status::internal("the request was not authorized"))
}

/// Parses the `grpc-timeout` header (`<digits><H|M|S|m|u|n>`).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if !v.is_ascii() {
        return None;
    }
    let (num, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = num.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

fn deadline<T>(req: &Request<T>) -> Option<Instant> {
    let v = req.metadata().get("grpc-timeout")?.to_str().ok()?;
    // A timeout past what an Instant can hold is no deadline at all.
    parse_grpc_timeout(v).and_then(|d| Instant::now().checked_add(d))
}

/// The mode a request names; `None` for `MODE_UNSPECIFIED` (the model's default).
fn mode_from_pb(
    mode: i32,
    forced: Option<pb::ForcedBits>,
) -> Result<Option<ReasoningMode>, EngineError> {
    let m = pb::Mode::try_from(mode)
        .map_err(|_| EngineError::InvalidArgument(format!("mode: unknown value {mode}")))?;
    Ok(Some(match m {
        pb::Mode::Unspecified => return Ok(None),
        pb::Mode::Adaptive => ReasoningMode::Adaptive,
        pb::Mode::AlwaysVisual => ReasoningMode::AlwaysVisual,
        pb::Mode::ActionOnly => ReasoningMode::ActionOnly,
        pb::Mode::NoTextReasoning => ReasoningMode::NoTextReasoning,
        pb::Mode::NoVisualReasoning => ReasoningMode::NoVisualReasoning,
        pb::Mode::Forced => {
            let f = forced.ok_or_else(|| {
                EngineError::InvalidArgument("forced: required when mode is MODE_FORCED".into())
            })?;
            ReasoningMode::Forced {
                text: f.text,
                visual: f.visual,
            }
        }
    }))
}

fn mode_to_pb(mode: ReasoningMode) -> (pb::Mode, Option<pb::ForcedBits>) {
    match mode {
        ReasoningMode::Adaptive => (pb::Mode::Adaptive, None),
        ReasoningMode::AlwaysVisual => (pb::Mode::AlwaysVisual, None),
        ReasoningMode::ActionOnly => (pb::Mode::ActionOnly, None),
        ReasoningMode::NoTextReasoning => (pb::Mode::NoTextReasoning, None),
        ReasoningMode::NoVisualReasoning => (pb::Mode::NoVisualReasoning, None),
        ReasoningMode::Forced { text, visual } => {
            (pb::Mode::Forced, Some(pb::ForcedBits { text, visual }))
        }
    }
}

fn session_to_pb(v: SessionView) -> pb::Session {
    let (mode, forced) = mode_to_pb(v.mode);
    pb::Session {
        session_id: v.session_id,
        task: v.task,
        subtask: v.subtask,
        step: v.step,
        seed: v.seed,
        mode: mode as i32,
        forced,
        options: Some(pb::SessionOptions {
            return_dreams: v.return_dreams,
        }),
        history_frames: v.history_frames as u32,
        idle_seconds: v.idle_seconds,
    }
}

fn chunk_to_pb(c: ChunkView) -> pb::ActionChunk {
    pb::ActionChunk {
        session_id: c.session_id,
        step: c.step,
        horizon: c.horizon as u32,
        action_dim: c.action_dim as u32,
        actions: c.actions,
        router: Some(pb::RouterDecision {
            text_prob: c.router.text_prob,
            visual_prob: c.router.visual_prob,
            text: c.router.text,
            visual: c.router.visual,
            visual_skipped: c.visual_skipped,
            text_skipped: c.text_skipped,
            subtask_truncated: c.subtask_truncated,
            input_novelty: c.router.input_novelty,
        }),
        subtask: c.subtask,
        queue_ms: ms(c.queue),
        compute: Some(pb::ModuleTimings {
            encoder_ms: ms(c.compute.encoder),
            router_ms: ms(c.compute.router),
            text_reasoner_ms: ms(c.compute.text_reasoner),
            video_dit_ms: ms(c.compute.video_dit),
            action_dit_ms: ms(c.compute.action_dit),
        }),
        dreams: c
            .dreams
            .into_iter()
            .map(|d| pb::DreamFrame {
                future: d.future as u32,
                camera: d.camera,
                png: d.png,
            })
            .collect(),
        client_timestamp: c.client_timestamp,
        replayed: c.replayed,
        prefix_follow: c.prefix_follow.map(|f| pb::PrefixFollow {
            delay_max_error: f.delay_max_error,
            overlap_rms_error: f.overlap_rms_error,
        }),
    }
}

/// Runs `f`, records the request metrics, and maps the error to a Status.
async fn observed<T>(
    method: &'static str,
    f: impl std::future::Future<Output = Result<T, EngineError>>,
) -> Result<Response<T>, Status> {
    let start = Instant::now();
    let r = f.await;
    let outcome = match &r {
        Ok(_) => "OK",
        Err(e) => e.code_name(),
    };
    metrics::request("grpc", method, outcome, start.elapsed().as_secs_f64());
    r.map(Response::new).map_err(crate::status::grpc_status)
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::ActionChunk, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for GrpcPolicy {
    async fn create_session(
        &self,
        req: Request<pb::CreateSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let caller = caller(&req)?;
        let r = req.into_inner();
        observed("CreateSession", async {
            let mode = mode_from_pb(r.mode, r.forced)?;
            let v = self
                .core
                .create_session(
                    &caller,
                    CreateSession {
                        task: r.task,
                        mode,
                        seed: r.seed,
                        return_dreams: r.options.map(|o| o.return_dreams).unwrap_or(false),
                    },
                )
                .await?;
            Ok(session_to_pb(v))
        })
        .await
    }

    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActionChunk>, Status> {
        let caller = caller(&req)?;
        let deadline = deadline(&req);
        let r = req.into_inner();
        let span =
            tracing::info_span!("act", api = "grpc", session_id = %r.session_id, tenant = %caller);
        let started = Instant::now();
        observed("Act", async {
            let obs = observation_from_pb(r.observation, r.step)?;
            let chunk = self.core.act(&caller, &r.session_id, obs, deadline).await?;
            let accounted = metrics::accounted(&chunk);
            let reply = chunk_to_pb(chunk);
            metrics::overhead("grpc", started.elapsed(), accounted);
            Ok(reply)
        })
        .instrument(span)
        .await
    }

    type ActStreamStream = ChunkStream;

    async fn act_stream(
        &self,
        req: Request<Streaming<pb::ActRequest>>,
    ) -> Result<Response<ChunkStream>, Status> {
        let caller = caller(&req)?;
        let mut inbound = req.into_inner();
        let core = Arc::clone(&self.core);
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let reply = match msg {
                    Ok(r) => {
                        let start = Instant::now();
                        let span = tracing::info_span!("act", api = "grpc-stream", session_id = %r.session_id, tenant = %caller);
                        let work = async {
                            // The stream was authorized once; each message
                            // still counts against the key's rate.
                            core.rate_limit(&caller)?;
                            let obs = observation_from_pb(r.observation, r.step)?;
                            let chunk = core.act(&caller, &r.session_id, obs, None).await?;
                            let accounted = metrics::accounted(&chunk);
                            let reply = chunk_to_pb(chunk);
                            metrics::overhead("grpc", start.elapsed(), accounted);
                            Ok::<_, EngineError>(reply)
                        }
                        .instrument(span);
                        // A client that hangs up drops its queued work (the
                        // scheduler skips a job whose reply channel closed).
                        let res = tokio::select! {
                            r = work => r,
                            _ = tx.closed() => break,
                        };
                        let outcome = res.as_ref().map(|_| "OK").unwrap_or_else(|e| e.code_name());
                        metrics::request(
                            "grpc",
                            "ActStream",
                            outcome,
                            start.elapsed().as_secs_f64(),
                        );
                        res.map_err(crate::status::grpc_status)
                    }
                    Err(status) => Err(status),
                };
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    break; // client gone, or the stream ends at its first error
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn get_session(
        &self,
        req: Request<pb::GetSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let caller = caller(&req)?;
        let id = req.into_inner().session_id;
        observed("GetSession", async {
            self.core.get_session(&caller, &id).await.map(session_to_pb)
        })
        .await
    }

    async fn reset_session(
        &self,
        req: Request<pb::ResetSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let caller = caller(&req)?;
        let id = req.into_inner().session_id;
        observed("ResetSession", async {
            self.core
                .reset_session(&caller, &id)
                .await
                .map(session_to_pb)
        })
        .await
    }

    async fn close_session(
        &self,
        req: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let caller = caller(&req)?;
        let id = req.into_inner().session_id;
        observed("CloseSession", async {
            self.core.close_session(&caller, &id).await?;
            Ok(pb::CloseSessionResponse {})
        })
        .await
    }

    async fn get_model_info(
        &self,
        _req: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        observed("GetModelInfo", async { Ok(model_info_to_pb(&self.core)) }).await
    }
}

fn model_info_to_pb(core: &adawam_engine::core::PolicyCore) -> pb::ModelInfo {
    let i = core.model_info();
    let c = &i.spec;
    pb::ModelInfo {
        name: c.name.clone(),
        version: i.version.clone(),
        origin: c.origin.clone(),
        observation: Some(pb::ObservationSpec {
            cameras: c.observation.cameras.clone(),
            image_height: c.observation.image_height as u32,
            image_width: c.observation.image_width as u32,
            state_dim: c.observation.state_dim as u32,
        }),
        action: Some(pb::ActionSpec {
            action_dim: c.action.action_dim as u32,
            chunk_len: c.action.chunk_len as u32,
            execute_len: c.action.execute_len.map(|n| n as u32),
        }),
        config_json: c.config.to_string(),
        parameters: c.parameters,
        device: c.device.clone(),
        dtype: c.dtype.clone(),
        session_limit: core.sessions().max() as u64,
        session_limit_bound: core.sessions().bound().to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("5u"), Some(Duration::from_micros(5)));
        assert_eq!(parse_grpc_timeout(""), None);
        assert_eq!(parse_grpc_timeout("12x"), None);
    }

    #[test]
    fn forced_mode_needs_its_bits() {
        assert!(mode_from_pb(pb::Mode::Forced as i32, None)
            .unwrap_err()
            .to_string()
            .contains("forced"));
        assert!(mode_from_pb(99, None)
            .unwrap_err()
            .to_string()
            .contains("mode"));
        let m = mode_from_pb(
            pb::Mode::Forced as i32,
            Some(pb::ForcedBits {
                text: true,
                visual: false,
            }),
        )
        .unwrap()
        .unwrap();
        assert_eq!(
            m,
            ReasoningMode::Forced {
                text: true,
                visual: false
            }
        );
        assert_eq!(mode_to_pb(m).0, pb::Mode::Forced);
        // An unspecified mode is the model's default, decided by the core.
        assert_eq!(
            mode_from_pb(pb::Mode::Unspecified as i32, None).unwrap(),
            None
        );
    }
}
