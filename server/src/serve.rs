//! `adawam serve`: loads the model, starts the scheduler, warms up, serves
//! gRPC and HTTP, and shuts down gracefully.
//!
//! Shutdown on SIGTERM or SIGINT: readiness goes false (HTTP `/readyz` 503,
//! gRPC health NOT_SERVING), new work gets UNAVAILABLE / 503, in-flight
//! requests get up to `--shutdown-grace-secs` to finish, then the listeners
//! close, the executor drains and the process exits.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use adawam_models::memory_plan::{DeviceBudget, MemoryPlan, GB};
use adawam_models::{ObservationPreparer, ReasoningMode, StagedModel};
use adawam_proto::v1::policy_service_server::PolicyServiceServer;
use anyhow::{Context, Result};
use axum_server::accept::NoDelayAcceptor;
use axum_server::tls_rustls::{RustlsAcceptor, RustlsConfig};
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::config::{LogFormat, ServeArgs};
use adawam_api::grpc::GrpcPolicy;
use adawam_api::http::{with_routes, HttpState};
use adawam_api::listener::{grpc_incoming, ConnectionLimit, ListenerLimits};
use adawam_api::tls::{TlsIdentity, HANDSHAKE_TIMEOUT};
use adawam_engine::core::{CoreConfig, CreateSession, ModelInfo, PolicyCore};
use adawam_engine::inspector::InspectorConfig;
use adawam_engine::scheduler::{Scheduler, SchedulerConfig};
use adawam_engine::session::SessionStore;
use adawam_engine::store::{RedisStore, StoreConfig};
use adawam_wire::observation::WireObservation;

/// Sets up logging to stderr.
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Text => b.try_init(),
        LogFormat::Json => b.json().try_init(),
    };
}

/// The HTTP API's router, with the inspector's routes when it is on.
fn http_router(state: HttpState) -> axum::Router {
    let inspector = if state.core.inspector().is_some() {
        adawam_api::inspector::router(state.clone())
    } else {
        axum::Router::new()
    };
    with_routes(state, inspector)
}

/// Runs each path of the step once (action-only and with every reasoning
/// module the model has), so the first client request does not pay
/// libtorch's lazy set-up.
async fn warm_up(core: &PolicyCore) -> Result<()> {
    let caps = core.model_info().spec.capabilities;
    let mut modes = vec![ReasoningMode::ActionOnly];
    if caps.text_reasoner || caps.visual_reasoner {
        modes.push(ReasoningMode::Forced {
            text: caps.text_reasoner,
            visual: caps.visual_reasoner,
        });
    }
    for mode in modes {
        let warm = adawam_engine::auth::Tenant::warm_up();
        let s = core
            .create_session(
                &warm,
                CreateSession {
                    task: "warm up".into(),
                    mode: Some(mode),
                    seed: 0,
                    return_dreams: false,
                },
            )
            .await
            .map_err(|e| anyhow::anyhow!("warm-up session: {e}"))?;
        core.act(
            &warm,
            &s.session_id,
            WireObservation::uniform(&core.model_info().spec.observation, 128),
            None,
        )
        .await
        .map_err(|e| anyhow::anyhow!("warm-up step: {e}"))?;
        let _ = core.close_session(&warm, &s.session_id).await;
    }
    Ok(())
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Serves an axum app on `listener` with axum-server: at most
/// `limits.max_connections` open connections, the request headers within
/// `limits.header_read_timeout`, TCP_NODELAY on every connection (replies
/// are small writes that Nagle's algorithm would hold back for the client's
/// delayed ACK, ~40 ms), and TLS when `tls` is set, with handshakes run
/// concurrently under [`HANDSHAKE_TIMEOUT`]. `name` labels the metrics.
async fn serve_axum(
    listener: TcpListener,
    app: axum::Router,
    tls: Option<RustlsConfig>,
    handle: axum_server::Handle<SocketAddr>,
    limits: ListenerLimits,
    name: &'static str,
) -> std::io::Result<()> {
    let mut server = axum_server::from_tcp(listener.into_std()?)?.handle(handle);
    server
        .http_builder()
        .http1()
        .timer(hyper_util::rt::TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    let app = app.into_make_service();
    let max = limits.max_connections;
    match tls {
        Some(cfg) => {
            server
                .acceptor(ConnectionLimit::new(
                    RustlsAcceptor::new(cfg)
                        .handshake_timeout(HANDSHAKE_TIMEOUT)
                        .acceptor(NoDelayAcceptor::new()),
                    max,
                    name,
                ))
                .serve(app)
                .await
        }
        None => {
            server
                .acceptor(ConnectionLimit::new(NoDelayAcceptor::new(), max, name))
                .serve(app)
                .await
        }
    }
}

/// A model handed to its executor, and what the API layers need of it.
struct Started {
    scheduler: Scheduler,
    executor: adawam_engine::scheduler::Executor,
    info: ModelInfo,
    preparer: Arc<dyn ObservationPreparer>,
    /// The session limit, and what sets it.
    sessions: (usize, String),
}

/// The session limit: `--max-sessions`, or fewer when the model's device
/// memory plan on `--device-memory-gb` holds fewer; logs the plan. An
/// error when the weights and one full batch do not fit.
fn session_limit(
    plan: Option<&MemoryPlan>,
    args: &ServeArgs,
    max_batch: usize,
) -> Result<(usize, String)> {
    let flag = (args.max_sessions, "--max-sessions".to_string());
    let Some(plan) = plan else {
        return Ok(flag);
    };
    anyhow::ensure!(
        args.device_memory_gb.is_finite() && args.device_memory_gb > 0.0,
        "--device-memory-gb: {} is not a positive number",
        args.device_memory_gb
    );
    let budget = DeviceBudget {
        bytes: (args.device_memory_gb * GB) as u64,
        utilization: args.device_memory_utilization,
        max_batch,
    };
    let cap = plan
        .capacity(&budget)
        .map_err(|e| anyhow::anyhow!("{e} (--device-memory-gb, --device-memory-utilization)"))?;
    let gb = |b: u64| (b as f64 / GB * 1000.0).round() / 1000.0;
    let per_session_mb = gb(plan.per_session * 1000);
    let fits = cap.sessions.unwrap_or(usize::MAX);
    tracing::info!(
        device_gb = args.device_memory_gb,
        usable_gb = gb(cap.usable),
        weights_gb = gb(plan.weights),
        reserved_gb = gb(plan.reserved),
        batch_gb = gb(cap.batch),
        max_batch,
        per_session_mb,
        sessions_that_fit = cap.sessions,
        "device memory plan"
    );
    Ok(if fits < args.max_sessions {
        (
            fits,
            format!(
                "the device memory plan: {} GB × {} usable, {} GB after the weights, buffers and one full batch, {} MB per session",
                args.device_memory_gb,
                args.device_memory_utilization,
                gb(cap.usable.saturating_sub(cap.fixed)),
                per_session_mb,
            ),
        )
    } else {
        flag
    })
}

/// Starts the executor on any family's model.
fn start_model<M: StagedModel>(
    model: M,
    cfg: SchedulerConfig,
    args: &ServeArgs,
) -> Result<Started> {
    let memory = model.memory_plan();
    let sessions = session_limit(memory.as_ref(), args, cfg.max_batch)?;
    model.hold_sessions(sessions.0);
    tracing::info!(sessions = sessions.0, bound = %sessions.1, "session limit");
    let info = ModelInfo {
        spec: model.spec(),
        version: env!("CARGO_PKG_VERSION").to_string(),
        memory,
    };
    let preparer = model.preparer();
    let (scheduler, executor) =
        Scheduler::start(model, cfg).context("starting the executor thread")?;
    Ok(Started {
        scheduler,
        executor,
        info,
        preparer,
        sessions,
    })
}

/// Serves until SIGTERM/SIGINT.
pub async fn serve(args: ServeArgs) -> Result<()> {
    let keys = args.api_keys(std::env::var("ADAWAM_API_KEYS").ok().as_deref())?;
    let tls = TlsIdentity::from_flags(&args.tls_cert, &args.tls_key)?;
    if keys.enabled() {
        tracing::info!(keys = keys.len(), "API keys required");
    } else if args.host != "127.0.0.1" && args.host != "localhost" && args.host != "::1" {
        tracing::warn!(host = %args.host, "serving beyond localhost without API keys: anyone who can reach this port can drive the robot (see docs/security.md)");
    }
    let scheduling = SchedulerConfig {
        max_batch: args.max_batch.max(1),
        max_wait: Duration::from_micros(args.max_wait_us),
        idle_spin: Duration::from_micros(args.idle_spin_us),
        queue_capacity: args.queue_capacity.max(1),
        video_max_wait: Duration::from_micros(args.video_max_wait_us),
        video_yield_share: args.video_yield_share.max(0.0),
        visual_backlog: args.visual_backlog.max(1),
        visual_overload: args.visual_overload,
        text_max_wait: Duration::from_micros(args.text_max_wait_us),
        text_backlog: args.text_backlog.max(1),
        text_overload: args.text_overload,
        key_queue_share: args.key_queue_share,
        key_weights: Arc::new(args.key_weights(&keys)?),
    };
    let started = tokio::task::block_in_place(|| {
        if args.model.is_fastwam() {
            start_model(args.model.load_fastwam()?, scheduling, &args)
        } else {
            start_model(args.model.load()?, scheduling, &args)
        }
    })?;
    let Started {
        scheduler,
        executor,
        info,
        preparer,
        sessions,
    } = started;
    let openpi_mode = args
        .openpi_mode
        .unwrap_or_else(|| info.spec.capabilities.default_mode());
    info.spec
        .capabilities
        .check_mode(openpi_mode)
        .map_err(|e| anyhow::anyhow!("--openpi-mode: {e}"))?;
    tracing::info!(family = %info.spec.family, model = %info.spec.name, origin = %info.spec.origin, "model loaded");
    tracing::info!(
        "{}",
        adawam_models::mkl_dispatch::MklDispatch::current().describe()
    );
    let prometheus =
        adawam_api::metrics::install().context("installing the Prometheus recorder")?;
    let store = match &args.redis_url {
        Some(url) => {
            let store = RedisStore::connect(StoreConfig {
                url: url.clone(),
                prefix: args.redis_key_prefix.clone(),
                ttl: args.session_ttl(),
                timeout: Duration::from_millis(args.redis_timeout_ms.max(1)),
            })
            .await
            .map_err(|e| anyhow::anyhow!("the session store (--redis-url): {e}"))?;
            tracing::info!(prefix = %args.redis_key_prefix, "sessions are shared through Redis");
            Some(store)
        }
        None => None,
    };
    let core = Arc::new(PolicyCore::new(
        SessionStore::new(sessions.0, args.session_ttl())
            .with_bound(sessions.1)
            .with_tenant_limit(args.max_sessions_per_key),
        store,
        scheduler,
        info,
        preparer,
        CoreConfig {
            resize_images: !args.no_resize,
            max_image_dim: args.max_image_dim.max(1),
            max_prompt_chars: args.max_prompt_chars,
            keys,
            key_rate: args.key_rate(),
            inspector: (!args.no_inspector).then_some(InspectorConfig {
                steps: args.inspector_steps,
                events: args.inspector_events,
                dream_every: args.inspector_dream_every,
                frames: args.inspector_frames,
            }),
        },
    ));

    let http_listener = TcpListener::bind((args.host.as_str(), args.http_port))
        .await
        .with_context(|| format!("binding HTTP on {}:{}", args.host, args.http_port))?;
    let grpc_listener = TcpListener::bind((args.host.as_str(), args.grpc_port))
        .await
        .with_context(|| format!("binding gRPC on {}:{}", args.host, args.grpc_port))?;
    let openpi_listener = TcpListener::bind((args.host.as_str(), args.openpi_port))
        .await
        .with_context(|| {
            format!(
                "binding the openpi WebSocket on {}:{}",
                args.host, args.openpi_port
            )
        })?;
    let cameras = core.model_info().spec.observation.cameras.clone();
    anyhow::ensure!(
        args.openpi_state_jump.is_finite() && args.openpi_state_jump >= 0.0,
        "--openpi-state-jump: {} is not a non-negative number",
        args.openpi_state_jump
    );
    let openpi_idle_gap = match args.openpi_idle_gap_secs {
        0.0 => None,
        g => Some(Duration::try_from_secs_f64(g).map_err(|_| {
            anyhow::anyhow!("--openpi-idle-gap-secs: {g} is not a non-negative number of seconds")
        })?),
    };
    let openpi_keys = match &args.openpi_key_map {
        Some(spec) => adawam_wire::openpi::KeyMap::parse(spec, &cameras),
        None => adawam_wire::openpi::KeyMap::preset(&args.openpi_preset, cameras.len()),
    }
    .map_err(anyhow::Error::msg)?;
    let openpi_addr: SocketAddr = openpi_listener.local_addr()?;
    let http_addr: SocketAddr = http_listener.local_addr()?;
    let grpc_addr: SocketAddr = grpc_listener.local_addr()?;

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_not_serving::<PolicyServiceServer<GrpcPolicy>>()
        .await;
    // Both reflection versions: grpcurl before 1.9 asks for v1alpha.
    let reflection_builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(adawam_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = reflection_builder()
        .build_v1()
        .context("building gRPC reflection")?;
    let reflection_alpha = reflection_builder()
        .build_v1alpha()
        .context("building gRPC reflection (v1alpha)")?;

    // Listeners stop when `stop` turns true (after the drain).
    let (stop_tx, stop_rx) = watch::channel(false);
    let wait_stop = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let limits = ListenerLimits {
        max_connections: args.max_connections.max(1),
        header_read_timeout: Duration::from_millis(args.header_read_timeout_ms.max(1)),
        body_read_timeout: Duration::from_millis(args.body_read_timeout_ms.max(1)),
    };
    let http_handle = axum_server::Handle::new();
    let http = serve_axum(
        http_listener,
        http_router(HttpState {
            core: Arc::clone(&core),
            prometheus,
            max_body_bytes: args.max_body_bytes,
        })
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
            limits.body_read_timeout,
        )),
        tls.as_ref().map(TlsIdentity::http).transpose()?,
        http_handle.clone(),
        limits,
        "http",
    );
    let policy = tonic::service::interceptor::InterceptedService::new(
        PolicyServiceServer::new(GrpcPolicy::new(Arc::clone(&core)))
            .max_decoding_message_size(args.max_body_bytes)
            .max_encoding_message_size(args.max_body_bytes),
        adawam_api::grpc::authorize(Arc::clone(&core)),
    );
    // gRPC is HTTP/2: an idle or vanished peer is found by keep-alive pings
    // and its connection closed; the connection cap bounds how many exist.
    let mut grpc_builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(limits.header_read_timeout));
    if let Some(id) = &tls {
        grpc_builder = grpc_builder
            .tls_config(id.grpc())
            .context("configuring TLS for gRPC")?;
    }
    let grpc = grpc_builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_alpha)
        .add_service(policy)
        .serve_with_incoming_shutdown(
            grpc_incoming(grpc_listener, limits.max_connections),
            wait_stop(stop_rx.clone()),
        );
    let openpi_handle = axum_server::Handle::new();
    let openpi = serve_axum(
        openpi_listener,
        adawam_api::openpi::router(
            Arc::clone(&core),
            adawam_api::openpi::OpenPiConfig {
                keys: openpi_keys,
                max_message_bytes: args.max_body_bytes,
                mode: openpi_mode,
                default_prompt: args.openpi_default_prompt.clone(),
                boundaries: adawam_engine::episode_boundary::BoundaryConfig {
                    state_jump: args.openpi_state_jump,
                    idle_gap: openpi_idle_gap,
                },
            },
        ),
        tls.as_ref().map(TlsIdentity::websocket).transpose()?,
        openpi_handle.clone(),
        limits,
        "openpi",
    );
    let http_task = tokio::spawn(http);
    let openpi_task = tokio::spawn(openpi);
    let grpc_task = tokio::spawn(grpc);

    let reaper_core = Arc::clone(&core);
    let period =
        (args.session_ttl() / 4).clamp(Duration::from_millis(100), Duration::from_secs(10));
    let mut reaper_stop = stop_rx.clone();
    let reaper_task = tokio::spawn(async move {
        let mut tick = tokio::time::interval(period);
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = reaper_stop.wait_for(|s| *s) => break,
            }
            let n = reaper_core.reap();
            if n > 0 {
                tracing::info!(expired = n, "expired idle sessions");
            }
        }
    });

    let t0 = Instant::now();
    warm_up(&core).await?;
    core.set_ready(true);
    health_reporter
        .set_serving::<PolicyServiceServer<GrpcPolicy>>()
        .await;
    tracing::info!(%http_addr, %grpc_addr, %openpi_addr, warmup_ms = t0.elapsed().as_millis() as u64, "ready");
    // Tests and scripts read this line to find the ports.
    let scheme = if tls.is_some() { " tls" } else { "" };
    println!("adawam: listening http={http_addr} grpc={grpc_addr} openpi={openpi_addr}{scheme}");

    // Until SIGTERM / SIGINT, or until the executor dies: then the server
    // is no longer ready, drains like a shutdown and exits non-zero, so an
    // orchestrator restarts it.
    let died = tokio::select! {
        _ = shutdown_signal() => None,
        why = executor_death(&core) => Some(why),
    };
    if let Some(why) = &died {
        tracing::error!(panic = %why, "the model executor died: not ready, exiting");
    }
    tracing::info!(in_flight = core.in_flight(), "shutting down: draining");
    core.start_drain();
    health_reporter
        .set_not_serving::<PolicyServiceServer<GrpcPolicy>>()
        .await;
    let grace = Duration::from_secs(args.shutdown_grace_secs);
    let deadline = Instant::now() + grace;
    while core.in_flight() > 0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    if core.in_flight() > 0 {
        tracing::warn!(
            in_flight = core.in_flight(),
            "grace period over; closing with requests in flight"
        );
    }
    let _ = stop_tx.send(true);
    // Keep-alive connections close now; WebSockets get a second to see the
    // drain's refusals before they are cut.
    http_handle.graceful_shutdown(Some(Duration::from_secs(1)));
    openpi_handle.graceful_shutdown(Some(Duration::from_secs(1)));
    let _ = http_task.await;
    let _ = openpi_task.await;
    let _ = grpc_task.await;
    // The background tasks end with the listeners.
    let _ = reaper_task.await;
    core.close_scheduler();
    tokio::task::block_in_place(|| executor.join());
    tracing::info!("stopped");
    match died {
        Some(why) => anyhow::bail!("the model executor died ({why})"),
        None => Ok(()),
    }
}

/// Resolves once the model executor has died (checked every 100 ms).
async fn executor_death(core: &PolicyCore) -> String {
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    loop {
        tick.tick().await;
        if let Some(why) = core.executor_died() {
            return why;
        }
    }
}
