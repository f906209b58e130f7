//! The policy service itself, independent of any wire format: create, act,
//! get, reset and close sessions, and describe the model. The gRPC and HTTP
//! front ends (and later the openpi WebSocket) translate to and from these
//! calls, so every API shares one path through sessions and the scheduler.
//!
//! With a shared store ([`crate::store`]) the core also keeps each session's
//! snapshot current in Redis: it writes one after every create, step and
//! reset, compare-and-set on the version the step started from, and before
//! a step it loads the session from the store when this replica lacks it or
//! holds an older version. So a session continues on any replica.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use adawam_models::{BoxedEpisode, ModelSpec, ObservationPreparer, ReasoningMode};

use crate::auth::{ApiKeys, RateLimit, Tenant};
use crate::error::EngineError;
use crate::inspector::{
    Capture, Inspector, InspectorConfig, SessionSummary, StepRecord, Subscription,
};
use crate::metrics as m;
use crate::response::{ChunkView, DreamPng, SessionView};
use crate::scheduler::{LoadSnapshot, Scheduler};
use crate::session::{Session, SessionOptions, SessionStore, StepPermit, StepStart};
use crate::store::{RedisStore, SessionSnapshot};
use adawam_wire::observation::{
    check_cameras, check_prefix, decode_checked, encode_png, WireObservation,
};

/// A duration in milliseconds, as the APIs report times.
pub fn millis(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// What a step holds until it commits: the permit, and the options and
/// version it started from.
struct Held {
    permit: StepPermit,
    options: SessionOptions,
    version: u64,
}

/// PNGs of the camera frames that came in, for the inspector; a frame
/// that cannot be encoded is left out (the step goes on).
fn camera_pngs(images: &[(String, adawam_models::ImageU8)]) -> Vec<(String, Vec<u8>)> {
    images
        .iter()
        .filter_map(|(camera, img)| match encode_png(img) {
            Ok(png) => Some((camera.clone(), png)),
            Err(e) => {
                tracing::debug!(camera, error = %e, "inspector: camera frame not encoded");
                None
            }
        })
        .collect()
}

/// One session as the inspector lists it.
fn summary(s: &Session) -> SessionSummary {
    let (chunks, text_fire_rate, visual_fire_rate) =
        s.trace.as_ref().map_or((0, 0.0, 0.0), |t| t.fire_rates());
    SessionSummary {
        session_id: s.id.clone(),
        tenant: s.options.owner.name().to_string(),
        mode: s.options.mode.to_string(),
        task: s.episode.task().to_string(),
        subtask: s.episode.subtask().to_string(),
        step: s.episode.step(),
        age_s: s.held_since.elapsed().as_secs_f64(),
        idle_s: s.last_active.elapsed().as_secs_f64(),
        last_latency_ms: s.trace.as_ref().and_then(|t| t.last_latency_ms()),
        chunks,
        text_fire_rate,
        visual_fire_rate,
        in_flight: s.in_flight(),
    }
}

/// Parameters of a new session.
#[derive(Debug, Clone, PartialEq)]
pub struct CreateSession {
    /// Task instruction l.
    pub task: String,
    /// How the bits are decided (`None`: the model's default, adaptive
    /// where it has a router, action-only where not).
    pub mode: Option<ReasoningMode>,
    /// Episode seed.
    pub seed: u64,
    /// Return dream frames when `<VR>` fires.
    pub return_dreams: bool,
}

/// What the model-info API reports.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// The model: family, name, observation and action specs, stages,
    /// config, origin, size, device and dtype.
    pub spec: ModelSpec,
    /// Server version.
    pub version: String,
    /// What the model holds on its device, when its family describes it
    /// (the session limit derives from it).
    pub memory: Option<adawam_models::memory_plan::MemoryPlan>,
}

/// Limits and switches of the core.
#[derive(Debug, Clone)]
pub struct CoreConfig {
    /// Resize images of another resolution (else reject them).
    pub resize_images: bool,
    /// Longest image side accepted, in pixels (checked before decoding).
    pub max_image_dim: u32,
    /// Longest task instruction accepted, in characters.
    pub max_prompt_chars: usize,
    /// API keys (empty: no authentication).
    pub keys: ApiKeys,
    /// Requests per second per key (0: no limit) and the burst allowed.
    pub key_rate: (f64, u32),
    /// The live session inspector's limits (`None`: off, and free).
    pub inspector: Option<InspectorConfig>,
}

impl Default for CoreConfig {
    fn default() -> Self {
        CoreConfig {
            resize_images: true,
            max_image_dim: adawam_wire::observation::DEFAULT_MAX_IMAGE_DIM,
            max_prompt_chars: DEFAULT_MAX_PROMPT_CHARS,
            keys: ApiKeys::none(),
            key_rate: (0.0, 0),
            inspector: None,
        }
    }
}

/// Default of `--max-prompt-chars`.
pub const DEFAULT_MAX_PROMPT_CHARS: usize = 2000;

/// The service.
#[derive(Debug)]
pub struct PolicyCore {
    sessions: SessionStore,
    store: Option<RedisStore>,
    scheduler: Scheduler,
    info: Arc<ModelInfo>,
    preparer: Arc<dyn ObservationPreparer>,
    decode_permits: tokio::sync::Semaphore,
    cfg: CoreConfig,
    rate: Option<RateLimit>,
    ready: AtomicBool,
    draining: AtomicBool,
    in_flight: Arc<AtomicUsize>,
    inspector: Option<Inspector>,
}

/// Counts a request as in flight until dropped (for the shutdown drain).
struct InFlight(Arc<AtomicUsize>);

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl PolicyCore {
    /// A core over a started scheduler, with a shared store or without;
    /// `preparer` is the model's observation converter.
    pub fn new(
        sessions: SessionStore,
        store: Option<RedisStore>,
        scheduler: Scheduler,
        info: ModelInfo,
        preparer: Arc<dyn ObservationPreparer>,
        cfg: CoreConfig,
    ) -> Self {
        PolicyCore {
            sessions,
            store,
            scheduler,
            info: Arc::new(info),
            preparer,
            decode_permits: tokio::sync::Semaphore::new(
                std::thread::available_parallelism().map_or(1, |n| n.get()),
            ),
            rate: RateLimit::new(cfg.key_rate.0, cfg.key_rate.1),
            inspector: cfg.inspector.clone().map(Inspector::new),
            cfg,
            ready: AtomicBool::new(false),
            draining: AtomicBool::new(false),
            in_flight: Arc::new(AtomicUsize::new(0)),
        }
    }

    /// The model description.
    pub fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    /// Marks the core ready (after warm-up).
    pub fn set_ready(&self, ready: bool) {
        self.ready.store(ready, Ordering::Release);
        metrics::gauge!(m::READY).set(if ready { 1.0 } else { 0.0 });
    }

    /// Ready: loaded, warmed up, not draining, and its executor alive.
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
            && !self.draining.load(Ordering::Acquire)
            && self.scheduler.died().is_none()
    }

    /// Stops accepting work; in-flight requests continue.
    pub fn start_drain(&self) {
        self.draining.store(true, Ordering::Release);
        self.set_ready(false);
    }

    /// Requests still running.
    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::Acquire)
    }

    /// The session store.
    pub fn sessions(&self) -> &SessionStore {
        &self.sessions
    }

    /// The caller of a request with this `Authorization` header value: its
    /// key is checked and one request is counted against its rate limit.
    /// Every session call starts here.
    pub fn authorize(&self, authorization: Option<&str>) -> Result<Tenant, EngineError> {
        // Every API route answers 503 until the warm-up is done (it calls
        // the core directly, without authorizing).
        if !self.ready.load(Ordering::Acquire) && !self.draining.load(Ordering::Acquire) {
            return Err(EngineError::WarmingUp);
        }
        let tenant = self.cfg.keys.authenticate(authorization)?;
        self.rate_limit(&tenant)?;
        Ok(tenant)
    }

    /// Counts one more request of an authorized caller against its rate
    /// limit (the openpi endpoint: one per message on a connection).
    pub fn rate_limit(&self, tenant: &Tenant) -> Result<(), EngineError> {
        match &self.rate {
            Some(rl) => rl.check(tenant),
            None => Ok(()),
        }
    }

    /// Refuses a mode that forces a stage the model lacks (e.g. `<TR>` on a
    /// model without a text reasoner).
    pub fn check_mode(&self, mode: ReasoningMode) -> Result<(), EngineError> {
        self.info
            .spec
            .capabilities
            .check_mode(mode)
            .map_err(EngineError::InvalidArgument)
    }

    /// Checks a task instruction against the prompt limit; `field` names it.
    pub fn check_prompt(&self, field: &str, prompt: &str) -> Result<(), EngineError> {
        let n = prompt.chars().count();
        if n > self.cfg.max_prompt_chars {
            return Err(EngineError::InvalidArgument(format!(
                "{field}: {n} characters, longer than the limit of {} (--max-prompt-chars)",
                self.cfg.max_prompt_chars
            )));
        }
        Ok(())
    }

    fn admit(&self) -> Result<InFlight, EngineError> {
        self.in_flight.fetch_add(1, Ordering::AcqRel);
        let guard = InFlight(Arc::clone(&self.in_flight));
        if self.draining.load(Ordering::Acquire) {
            return Err(EngineError::ShuttingDown);
        }
        Ok(guard)
    }

    fn view(s: &Session) -> SessionView {
        SessionView {
            session_id: s.id.clone(),
            task: s.episode.task().to_string(),
            subtask: s.episode.subtask().to_string(),
            step: s.episode.step(),
            seed: s.episode.seed(),
            mode: s.options.mode,
            return_dreams: s.options.return_dreams,
            history_frames: s.episode.history_frames(),
            idle_seconds: s.last_active.elapsed().as_secs_f64(),
        }
    }

    fn set_sessions_gauge(&self) {
        metrics::gauge!(m::ACTIVE_SESSIONS).set(self.sessions.len() as f64);
    }

    /// The episode snapshot to persist, when a shared store is configured.
    /// (Encoded before any await: an episode's tensors are not `Sync`.)
    fn snapshot_of(&self, episode: &BoxedEpisode) -> Result<Option<Vec<u8>>, EngineError> {
        match &self.store {
            Some(_) => Ok(Some(episode.to_snapshot()?)),
            None => Ok(None),
        }
    }

    /// Writes a session's next state to the shared store, compare-and-set
    /// on `from` (`None`: a new session). Without a store it does nothing.
    /// On a conflict this replica's copy is dropped, so the retry loads the
    /// stored one.
    async fn persist(
        &self,
        session_id: &str,
        from: Option<u64>,
        options: SessionOptions,
        episode: Option<Vec<u8>>,
        last_reply: Option<Arc<ChunkView>>,
    ) -> Result<(), EngineError> {
        let (Some(store), Some(episode)) = (&self.store, episode) else {
            return Ok(());
        };
        let snap = SessionSnapshot {
            version: from.map_or(1, |v| v + 1),
            options,
            episode,
            last_reply,
        };
        match store.put(session_id, from, &snap).await {
            Err(EngineError::Conflict { stored, .. }) if from.is_some() => {
                if self.sessions.remove(session_id) {
                    self.set_sessions_gauge();
                }
                match stored {
                    // Closed (or expired) elsewhere while this step ran.
                    None => Err(EngineError::SessionNotFound(session_id.to_string())),
                    Some(_) => {
                        tracing::warn!(
                            session_id,
                            "session changed by another replica; dropping the local copy"
                        );
                        Err(EngineError::Conflict {
                            session: session_id.to_string(),
                            stored,
                            expected: from,
                        })
                    }
                }
            }
            r => r,
        }
    }

    /// `caller`'s session as the shared store holds it, with its episode
    /// restored on the model (another key's session is not found).
    async fn load_stored(
        &self,
        store: &RedisStore,
        session_id: &str,
        caller: &Tenant,
    ) -> Result<(SessionSnapshot, BoxedEpisode), EngineError> {
        let mut snap = store
            .load(session_id)
            .await?
            .filter(|s| s.options.owner == *caller)
            .ok_or_else(|| EngineError::SessionNotFound(session_id.to_string()))?;
        let bytes = std::mem::take(&mut snap.episode);
        let episode = self.scheduler.restore_episode(bytes).await?;
        Ok((snap, episode))
    }

    /// Loads a session from the shared store into this replica.
    async fn adopt(
        &self,
        store: &RedisStore,
        session_id: &str,
        caller: &Tenant,
    ) -> Result<(), EngineError> {
        let (snap, episode) = self.load_stored(store, session_id, caller).await?;
        self.sessions.adopt(Session::restored(
            session_id.to_string(),
            snap.options,
            episode,
            snap.version,
            snap.last_reply,
        ))?;
        metrics::counter!(m::SESSION_RESTORES, "reason" => "missing").increment(1);
        self.set_sessions_gauge();
        tracing::info!(
            session_id,
            version = snap.version,
            "session loaded from the store"
        );
        Ok(())
    }

    /// Marks a step (or reset) in flight and returns the current state: the
    /// local copy, or with a shared store the stored version when this
    /// replica lacks the session or holds an older one.
    async fn checkout(&self, session_id: &str, caller: &Tenant) -> Result<StepStart, EngineError> {
        let Some(store) = &self.store else {
            return self.sessions.begin_step(session_id, caller);
        };
        let start = match self.sessions.begin_step(session_id, caller) {
            Err(EngineError::SessionNotFound(_)) => {
                self.adopt(store, session_id, caller).await?;
                self.sessions.begin_step(session_id, caller)?
            }
            r => r?,
        };
        match store.version(session_id).await? {
            Some(v) if v == start.version => Ok(start),
            None => {
                drop(start);
                if self.sessions.remove(session_id) {
                    self.set_sessions_gauge();
                }
                Err(EngineError::SessionNotFound(session_id.to_string()))
            }
            Some(_) => {
                let (snap, episode) = self.load_stored(store, session_id, caller).await?;
                metrics::counter!(m::SESSION_RESTORES, "reason" => "stale").increment(1);
                tracing::info!(
                    session_id,
                    local = start.version,
                    stored = snap.version,
                    "newer session version in the store"
                );
                Ok(StepStart {
                    episode,
                    options: snap.options,
                    version: snap.version,
                    last_reply: snap.last_reply,
                    ..start
                })
            }
        }
    }

    /// Commits a step's (or reset's) next episode state with the step's
    /// reply (`None` for a reset): to the shared store first,
    /// compare-and-set on the version the step started from, then here, at
    /// version + 1.
    async fn commit(
        &self,
        session_id: &str,
        held: Held,
        next: BoxedEpisode,
        reply: Option<Arc<ChunkView>>,
        then: impl FnOnce(&mut Session),
    ) -> Result<(), EngineError> {
        let Held {
            permit,
            options,
            version,
        } = held;
        let snapshot = self.snapshot_of(&next)?;
        self.persist(
            session_id,
            Some(version),
            options.clone(),
            snapshot,
            reply.clone(),
        )
        .await?;
        permit.commit_and(next, options, version + 1, reply, then);
        Ok(())
    }

    /// Exactly-once steps: a request that names the step it is for is
    /// computed when that is the session's next step; a retry of the step
    /// just applied gets the stored reply again (`Some`), with nothing
    /// computed or changed; any other step is refused.
    fn replay(
        session_id: &str,
        start: &StepStart,
        requested: Option<u64>,
    ) -> Result<Option<ChunkView>, EngineError> {
        let Some(requested) = requested else {
            return Ok(None);
        };
        let current = start.episode.step();
        if requested == current {
            return Ok(None);
        }
        match &start.last_reply {
            Some(last) if last.step == requested => {
                metrics::counter!(m::STEP_REPLAYS).increment(1);
                tracing::info!(
                    session_id,
                    step = requested,
                    "retry answered with the stored reply"
                );
                Ok(Some(ChunkView {
                    replayed: true,
                    ..(**last).clone()
                }))
            }
            _ => Err(EngineError::StepMismatch {
                session: session_id.to_string(),
                requested,
                current,
            }),
        }
    }

    /// Starts a session owned by `caller`.
    pub async fn create_session(
        &self,
        caller: &Tenant,
        req: CreateSession,
    ) -> Result<SessionView, EngineError> {
        let _g = self.admit()?;
        self.check_prompt("task", &req.task)?;
        let mode = req
            .mode
            .unwrap_or_else(|| self.info.spec.capabilities.default_mode());
        self.check_mode(mode)?;
        let slot = self.sessions.reserve(caller)?;
        let episode = self.scheduler.new_episode(req.task, req.seed).await?;
        let id = uuid::Uuid::new_v4().simple().to_string();
        let options = SessionOptions {
            owner: caller.clone(),
            mode,
            return_dreams: req.return_dreams,
        };
        let snapshot = self.snapshot_of(&episode)?;
        self.persist(&id, None, options.clone(), snapshot, None)
            .await?;
        let session = Session::new(id, options, episode);
        let view = Self::view(&session);
        slot.insert(session);
        self.set_sessions_gauge();
        tracing::info!(session_id = %view.session_id, tenant = %caller, mode = %view.mode, "session created");
        Ok(view)
    }

    /// One step: validates the observation, runs it through the scheduler and
    /// commits the session's next state with the reply (to the shared store
    /// first, when one is configured). On any error the session is
    /// unchanged. An observation that names its step is exactly-once: a
    /// retry of the step just applied is answered from the stored reply.
    pub async fn act(
        &self,
        caller: &Tenant,
        session_id: &str,
        obs: WireObservation,
        deadline: Option<Instant>,
    ) -> Result<ChunkView, EngineError> {
        let began = Instant::now();
        let _g = self.admit()?;
        self.scheduler.check_room(caller)?;
        let start = self.checkout(session_id, caller).await?;
        if let Some(again) = Self::replay(session_id, &start, obs.step)? {
            return Ok(again);
        }
        let capture = self.capture(session_id, caller)?;
        let client_timestamp = obs.client_timestamp;
        // The cheap structural checks on this worker; decoding, resizing and
        // preparing on the blocking pool, a bounded number at a time.
        check_cameras(&obs, &self.info.spec.observation)?;
        let prefix = obs
            .prefix
            .as_ref()
            .map(|p| check_prefix(p, &self.info.spec.action))
            .transpose()?;
        let _decoding = self
            .decode_permits
            .acquire()
            .await
            .map_err(|_| EngineError::ShuttingDown)?;
        let info = Arc::clone(&self.info);
        let (resize, max_dim) = (self.cfg.resize_images, self.cfg.max_image_dim);
        let preparer = Arc::clone(&self.preparer);
        let (prepared, camera_frames) = tokio::task::spawn_blocking(move || {
            let observation = decode_checked(obs, &info.spec.observation, resize, max_dim)?;
            let prepared = preparer
                .prepare(&observation)
                .map(|p| p.with_prefix(prefix))
                .map_err(|e| EngineError::InvalidArgument(e.to_string()))?;
            // The frames as decoded, for the inspector: encoded only if the
            // step turns out to need them.
            let frames = if capture.cameras || capture.dreams {
                observation.images
            } else {
                Vec::new()
            };
            Ok::<_, EngineError>((prepared, frames))
        })
        .await
        .map_err(|e| EngineError::Internal(format!("observation decoding: {e}")))??;
        drop(_decoding);
        let result = self
            .scheduler
            .step(
                caller.clone(),
                start.episode,
                prepared,
                start.options.mode,
                start.options.return_dreams || capture.dreams,
                deadline,
            )
            .await?;
        let mut chunk = result.output.chunk;
        // The reply is made in full before anything is committed, so a
        // failed dream encoding leaves the session as it was. PNG encoding
        // is CPU work: off the async workers.
        let frames = std::mem::take(&mut chunk.dreams);
        // The inspector keeps the camera frames of a sampled step that
        // dreamed, and of the steps after it.
        let camera_frames = if capture.cameras || (capture.dreams && !frames.is_empty()) {
            camera_frames
        } else {
            Vec::new()
        };
        // Most chunks have nothing to encode: no hop to the blocking pool.
        let (dreams, cameras) = if frames.is_empty() && camera_frames.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            tokio::task::spawn_blocking(move || {
                let dreams = frames
                    .iter()
                    .map(|d| {
                        Ok(DreamPng {
                            future: d.future,
                            camera: d.camera.clone(),
                            png: encode_png(&d.image)?,
                        })
                    })
                    .collect::<Result<Vec<_>, EngineError>>()?;
                Ok::<_, EngineError>((dreams, camera_pngs(&camera_frames)))
            })
            .await
            .map_err(|e| EngineError::Internal(format!("dream encoding: {e}")))??
        };
        // Dreams decoded only for the inspector stay out of the reply.
        let (dreams, inspected) = match (start.options.return_dreams, capture.dreams) {
            (true, true) => (dreams.clone(), dreams),
            (true, false) => (dreams, Vec::new()),
            (false, _) => (Vec::new(), dreams),
        };
        if let Some(n) = chunk.router.input_novelty {
            metrics::histogram!(m::INPUT_NOVELTY).record(f64::from(n));
        }
        let reply = ChunkView {
            session_id: session_id.to_string(),
            step: chunk.step,
            horizon: chunk.horizon,
            action_dim: chunk.action_dim,
            actions: chunk.actions,
            router: chunk.router,
            visual_skipped: result.visual_skipped,
            text_skipped: result.text_skipped,
            subtask: chunk.subtask,
            subtask_truncated: chunk.subtask_truncated,
            queue: result.queue,
            compute: chunk.timings,
            staging: result.staging,
            dreams,
            client_timestamp,
            replayed: false,
            prefix_follow: chunk.prefix_follow,
        };
        self.commit(
            session_id,
            Held {
                permit: start.permit,
                options: start.options,
                version: start.version,
            },
            result.output.episode,
            Some(Arc::new(reply.clone())),
            |s| {
                if let Some(trace) = s.trace.as_mut() {
                    trace.push(StepRecord::new(&reply, began.elapsed(), cameras, inspected));
                }
            },
        )
        .await?;
        Ok(reply)
    }

    /// The session's state (with a shared store: the stored version, when
    /// this replica's copy is missing or older).
    pub async fn get_session(
        &self,
        caller: &Tenant,
        session_id: &str,
    ) -> Result<SessionView, EngineError> {
        let Some(store) = &self.store else {
            return self.sessions.with(session_id, caller, |s| Self::view(s));
        };
        let local = self
            .sessions
            .with(session_id, caller, |s| (s.version, Self::view(s)))
            .ok();
        let stored = store.version(session_id).await?;
        match (local, stored) {
            (Some((v, view)), Some(sv)) if v == sv => Ok(view),
            (local, None) => {
                if local.is_some() && self.sessions.remove(session_id) {
                    self.set_sessions_gauge();
                }
                Err(EngineError::SessionNotFound(session_id.to_string()))
            }
            (_, Some(_)) => {
                // Load (or refresh) through a checkout, so that a step in
                // flight here is not overwritten, and keep what it loaded.
                let start = self.checkout(session_id, caller).await?;
                start.permit.commit(
                    start.episode,
                    start.options,
                    start.version,
                    start.last_reply,
                );
                let view = self.sessions.with(session_id, caller, |s| Self::view(s))?;
                Ok(view)
            }
        }
    }

    /// A new episode: step 0, history cleared, subtask back to the task.
    pub async fn reset_session(
        &self,
        caller: &Tenant,
        session_id: &str,
    ) -> Result<SessionView, EngineError> {
        let _g = self.admit()?;
        let start = self.checkout(session_id, caller).await?;
        let next = start.episode.restart();
        self.commit(
            session_id,
            Held {
                permit: start.permit,
                options: start.options,
                version: start.version,
            },
            next,
            None,
            |_| (),
        )
        .await?;
        self.sessions.with(session_id, caller, |s| Self::view(s))
    }

    /// Frees `caller`'s session (here and in the shared store).
    pub async fn close_session(
        &self,
        caller: &Tenant,
        session_id: &str,
    ) -> Result<(), EngineError> {
        let local = self.sessions.with(session_id, caller, |_| ()).is_ok();
        let stored = match &self.store {
            Some(store) => {
                // Another tenant's stored session is not found, like a missing one.
                if !local && store.owner(session_id).await?.as_ref() != Some(caller) {
                    return Err(EngineError::SessionNotFound(session_id.to_string()));
                }
                store.delete(session_id).await?
            }
            None => false,
        };
        let local = local && self.sessions.remove(session_id);
        if !local && !stored {
            return Err(EngineError::SessionNotFound(session_id.to_string()));
        }
        self.set_sessions_gauge();
        Ok(())
    }

    /// What the step about to run should capture for the inspector (the
    /// session gets its trace here if it has none yet); nothing with the
    /// inspector off.
    fn capture(&self, session_id: &str, caller: &Tenant) -> Result<Capture, EngineError> {
        let Some(inspector) = &self.inspector else {
            return Ok(Capture::default());
        };
        self.sessions.with(session_id, caller, |s| {
            let asked = s.options.return_dreams;
            inspector.trace_in(&mut s.trace).capture(asked)
        })
    }

    /// The inspector, when it is on.
    pub fn inspector(&self) -> Option<&Inspector> {
        self.inspector.as_ref()
    }

    /// `caller`'s sessions on this server, as the inspector lists them.
    pub fn inspect_sessions(&self, caller: &Tenant) -> Vec<SessionSummary> {
        let mut list = self.sessions.list(caller, summary);
        list.sort_by(|a, b| a.idle_s.total_cmp(&b.idle_s));
        list
    }

    /// One of `caller`'s sessions for the inspector: its summary, the ring
    /// of recent steps, and a receiver of the steps to come. Another key's
    /// session, or none, is [`EngineError::SessionNotFound`], as in the API.
    pub fn inspect_session(
        &self,
        caller: &Tenant,
        session_id: &str,
    ) -> Result<(SessionSummary, Subscription), EngineError> {
        let Some(inspector) = &self.inspector else {
            return Err(EngineError::SessionNotFound(session_id.to_string()));
        };
        self.sessions.with(session_id, caller, |s| {
            let sub = inspector.trace_in(&mut s.trace).subscribe();
            (summary(s), sub)
        })
    }

    /// The executor's load now, and its counts since start-up.
    pub fn executor_load(&self) -> LoadSnapshot {
        self.scheduler.load()
    }

    /// Expires idle sessions; returns how many.
    pub fn reap(&self) -> usize {
        if let Some(rl) = &self.rate {
            rl.shrink();
        }
        let n = self.sessions.reap_expired();
        if n > 0 {
            metrics::gauge!(m::ACTIVE_SESSIONS).set(self.sessions.len() as f64);
        }
        n
    }

    /// Stops the executor after its queued work.
    pub fn close_scheduler(&self) {
        self.scheduler.close();
    }

    /// Why the model executor died, if it did (see [`Scheduler::died`]).
    pub fn executor_died(&self) -> Option<String> {
        self.scheduler.died().map(str::to_string)
    }

    /// Queue depth now.
    pub fn queue_depth(&self) -> usize {
        self.scheduler.depth()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use adawam_models::{AdaWam, RuntimeOptions, StagedModel};

    #[test]
    fn api_calls_are_refused_until_the_warm_up_is_done() {
        let model = AdaWam::load_embedded(&RuntimeOptions::default()).unwrap();
        let info = ModelInfo {
            spec: model.spec(),
            version: String::new(),
            memory: None,
        };
        let preparer = model.preparer();
        let (scheduler, _executor) = crate::scheduler::Scheduler::start(
            model,
            crate::scheduler::SchedulerConfig {
                max_batch: 1,
                max_wait: Duration::ZERO,
                idle_spin: Duration::ZERO,
                queue_capacity: 1,
                video_max_wait: Duration::ZERO,
                video_yield_share: 0.0,
                visual_backlog: 1,
                visual_overload: crate::scheduler::Overload::Degrade,
                text_max_wait: Duration::ZERO,
                text_backlog: 1,
                text_overload: crate::scheduler::Overload::Degrade,
                key_queue_share: 1.0,
                key_weights: Default::default(),
            },
        )
        .unwrap();
        let core = PolicyCore::new(
            SessionStore::new(4, Duration::from_secs(60)),
            None,
            scheduler,
            info,
            preparer,
            CoreConfig::default(),
        );
        let e = core.authorize(None).unwrap_err();
        assert!(matches!(e, EngineError::WarmingUp));
        assert_eq!(e.code_name(), "UNAVAILABLE");
        assert_eq!(e.retry_after_secs(), Some(1));
        core.set_ready(true);
        assert!(core.authorize(None).is_ok());
    }
}
