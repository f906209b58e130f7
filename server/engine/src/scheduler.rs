//! The scheduler: one executor thread owns the model; requests from every
//! session meet in one bounded queue and are batched.
//!
//! ## Policy
//!
//! The executor loops over two kinds of work:
//!
//! 1. **Stage 1 + action** (the fast path). It takes up to `max_batch` steps
//!    from the queue, waiting at most `max_wait` after the first one (only when
//!    the previous batch had more than one row: a lone robot is not made to
//!    wait for company that is not coming), and runs
//!    [`StagedModel::perceive`] on them together (visual encoder, router).
//!    The rows whose bits are both off go straight to [`StagedModel::act`]
//!    and are answered: they never wait for a text decode or a VideoDiT
//!    pass. The `<TR>` rows join the *text queue*: its rows decode together,
//!    batched at the level of tokens ([`StagedModel::reason_begin`],
//!    [`StagedModel::reason_advance`]): between two tokens, requests that
//!    arrived go through the fast path (within the `video_yield_share`
//!    bound of 3.), queued `<TR>` rows join the decode
//!    ([`StagedModel::reason_join`]) while it holds fewer than `max_batch`,
//!    and each row leaves when it is done ([`StagedModel::reason_finish`]);
//!    those without `<VR>` are answered then. The `<VR>` rows join the
//!    *visual queue*.
//! 2. **Visual reasoning.** The visual queue is run as one batch — the
//!    VideoDiT pass, then [`StagedModel::act`] with foresight — when no new
//!    request is waiting, when it holds `max_batch` rows, or when its oldest
//!    row has waited `video_max_wait`. So `<VR>` rows from several stage-1
//!    batches share one VideoDiT call, action-only rows get priority, and the
//!    bound keeps visual rows from starving under load.
//! 3. **Preemption.** The VideoDiT pass runs one flow step at a time
//!    ([`StagedModel::imagine_begin`], [`StagedModel::imagine_advance`],
//!    [`StagedModel::imagine_finish`]). Between two steps, requests that arrived
//!    meanwhile go through the fast path (1.), one batch per step, so an
//!    action-only request waits about one flow step for another robot's
//!    dream, not the whole pass. The pass yields only while the time given
//!    to such batches is below `video_yield_share` times its own compute
//!    time, so a dream finishes in at most about `1 + video_yield_share`
//!    times its compute time however many requests arrive.
//! 4. **Idle spin.** When the queue runs dry the executor polls it for
//!    `idle_spin` (yielding the core to any other runnable thread) before it
//!    sleeps. A closed-loop robot's next request comes one round trip after
//!    its reply, and a step that starts on a core that has just slept runs
//!    about 40% slower on the project's VM (docs/performance.md, Tuning).
//!
//! The executor is generic over the model ([`Scheduler::start`] takes any
//! [`StagedModel`]); the handle is not: episodes travel as
//! [`BoxedEpisode`]s and are turned back into the family's type on the
//! executor, so the API layers never name a model family.
//!
//! Admission is `try_send` on the bounded queue: past `queue_capacity` a
//! request gets [`EngineError::QueueFull`] at once. A request whose deadline
//! has passed, or whose client went away (its reply channel is closed), is
//! dropped before each stage instead of being computed.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use adawam_models::staged::downcast_episode;
use adawam_models::{
    BoxedEpisode, Decoding, Imagined, Perceived, PreparedObservation, ReasoningMode, StagedModel,
    StepOutput, StepRequest,
};
use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};
use tokio::sync::oneshot;

use crate::auth::Tenant;
use crate::error::EngineError;
use crate::metrics as m;

/// Batching limits.
#[derive(Debug, Clone)]
pub struct SchedulerConfig {
    /// Most rows per stage call.
    pub max_batch: usize,
    /// Longest wait for more requests after the first one of a batch.
    pub max_wait: Duration,
    /// How long the executor polls an empty queue before it sleeps.
    pub idle_spin: Duration,
    /// Requests that may wait in the queue.
    pub queue_capacity: usize,
    /// Longest a `<VR>` row waits for its VideoDiT batch while new requests keep arriving.
    pub video_max_wait: Duration,
    /// How much fast-path time a VideoDiT pass (or a text decode) may give
    /// away, as a multiple of its own compute time: a dream takes at most
    /// about `1 + share` times its compute, and action-only rows wait for it
    /// only past that.
    pub video_yield_share: f64,
    /// Most `<VR>` rows waiting for a video pass.
    pub visual_backlog: usize,
    /// What a `<VR>` row past the backlog gets.
    pub visual_overload: Overload,
    /// Longest a `<TR>` row waits for its text-stage batch while new
    /// requests keep arriving.
    pub text_max_wait: Duration,
    /// Most `<TR>` rows waiting for the text stage.
    pub text_backlog: usize,
    /// What a `<TR>` row past the text backlog gets.
    pub text_overload: Overload,
    /// The most steps one API key may have queued, as a fraction of
    /// `queue_capacity` (1: no per-key bound). Keyless requests (one
    /// tenant) are not bounded by it.
    pub key_queue_share: f64,
    /// Steps a key may put into a batch at its turn (absent: 1), so that a
    /// key of weight 2 gets twice the share of a contended executor.
    pub key_weights: Arc<HashMap<Tenant, usize>>,
}

/// What a `<VR>` (or `<TR>`) row gets when its backlog is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Overload {
    /// The chunk without that module now (its bit reported off, and
    /// `visual_skipped` / `text_skipped` on).
    Degrade,
    /// [`EngineError::VisualBacklogFull`] / [`EngineError::TextBacklogFull`] (429).
    Refuse,
}

impl Overload {
    fn name(self) -> &'static str {
        match self {
            Overload::Degrade => "degrade",
            Overload::Refuse => "refuse",
        }
    }
}

impl std::fmt::Display for Overload {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Overload {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "degrade" => Ok(Overload::Degrade),
            "refuse" => Ok(Overload::Refuse),
            other => Err(format!("`{other}`: expected degrade or refuse")),
        }
    }
}

/// A finished step.
#[derive(Debug)]
pub struct StepResult {
    /// The chunk and the next episode state.
    pub output: StepOutput<BoxedEpisode>,
    /// `<VR>` fired but the dream was skipped (visual backlog full, degrade).
    pub visual_skipped: bool,
    /// `<TR>` fired but the text stage was skipped (text backlog full,
    /// degrade): the subtask stays as it was.
    pub text_skipped: bool,
    /// Time from admission to the start of the first stage.
    pub queue: Duration,
    /// The wall time of the `perceive` and `act` calls that computed this
    /// row beyond the module timings they report (the staged model's own
    /// batching and post-processing).
    pub staging: Duration,
}

struct StepJob {
    tenant: Tenant,
    episode: BoxedEpisode,
    observation: PreparedObservation,
    mode: ReasoningMode,
    return_dreams: bool,
    deadline: Option<Instant>,
    admitted: Instant,
    reply: oneshot::Sender<Result<StepResult, EngineError>>,
    span: tracing::Span,
}

/// The stages, in the order a row meets them.
pub const STAGES: [&str; 4] = ["perceive", "reason", "imagine", "act"];

/// What the executor has done and holds, for the inspector's server view:
/// written by the executor between stage calls, read with relaxed atomics.
#[derive(Debug, Default)]
pub struct ExecutorLoad {
    calls: [AtomicU64; 4],
    rows: [AtomicU64; 4],
    /// Rows waiting for the visual (0) and text (1) stages.
    backlog: [AtomicUsize; 2],
    /// Rows past a full backlog: visual degrade, visual refuse, text
    /// degrade, text refuse.
    overloads: [AtomicU64; 4],
}

impl ExecutorLoad {
    fn stage(&self, stage: usize, rows: usize) {
        self.calls[stage].fetch_add(1, Ordering::Relaxed);
        self.rows[stage].fetch_add(rows as u64, Ordering::Relaxed);
    }
}

/// One stage's calls and rows since start-up.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct StageLoad {
    /// perceive, reason, imagine or act.
    pub stage: &'static str,
    /// Batched calls (for reason: decodes begun or joined).
    pub calls: u64,
    /// Rows over those calls.
    pub rows: u64,
}

/// The executor's load now, and its counts since start-up.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct LoadSnapshot {
    /// Steps waiting in the request queue.
    pub queue_depth: usize,
    /// `<VR>` rows waiting for a VideoDiT pass.
    pub visual_backlog: usize,
    /// `<TR>` rows waiting for the text stage.
    pub text_backlog: usize,
    /// Calls and rows per stage.
    pub stages: Vec<StageLoad>,
    /// `<VR>` rows past a full backlog that were answered without a dream.
    pub visual_degraded: u64,
    /// `<VR>` rows past a full backlog that were refused.
    pub visual_refused: u64,
    /// `<TR>` rows past a full backlog that kept their subtask.
    pub text_degraded: u64,
    /// `<TR>` rows past a full backlog that were refused.
    pub text_refused: u64,
}

/// Stage-1 rows waiting for a later stage (the text stage, or visual
/// reasoning), from any number of batches, and since when; at most
/// `backlog` of them.
struct StageQueue<M: StagedModel> {
    rows: Vec<(M::Perception, StepMeta)>,
    since: Option<Instant>,
    backlog: usize,
    overload: Overload,
    /// The overload counter, labelled by decision.
    metric: &'static str,
    /// The refusal, given the rows waiting.
    full: fn(usize) -> EngineError,
    /// Where its backlog and overloads are shown: 0 visual, 1 text.
    kind: usize,
    load: Arc<ExecutorLoad>,
}

impl<M: StagedModel> StageQueue<M> {
    fn new(
        backlog: usize,
        overload: Overload,
        metric: &'static str,
        full: fn(usize) -> EngineError,
        kind: usize,
        load: Arc<ExecutorLoad>,
    ) -> Self {
        StageQueue {
            rows: Vec::new(),
            since: None,
            backlog,
            overload,
            metric,
            full,
            kind,
            load,
        }
    }

    fn show_backlog(&self) {
        self.load.backlog[self.kind].store(self.rows.len(), Ordering::Relaxed);
    }

    /// Queues a row, unless the backlog is full: then the row is given back
    /// to go on without this stage (`Degrade`), or refused (`Refuse`: its
    /// client is answered and `None` returned).
    fn offer(
        &mut self,
        perception: M::Perception,
        job: StepMeta,
    ) -> Option<(M::Perception, StepMeta)> {
        if self.len() < self.backlog {
            self.push(perception, job);
            return None;
        }
        let decision = self.overload.name();
        metrics::counter!(self.metric, "decision" => decision).increment(1);
        let refused = usize::from(self.overload == Overload::Refuse);
        self.load.overloads[self.kind * 2 + refused].fetch_add(1, Ordering::Relaxed);
        {
            let _enter = job.span.enter();
            tracing::debug!(
                backlog = self.len(),
                decision,
                stage = self.metric,
                "backlog full"
            );
        }
        match self.overload {
            Overload::Degrade => Some((perception, job)),
            Overload::Refuse => {
                let _ = job.reply.send(Err((self.full)(self.len())));
                None
            }
        }
    }

    fn len(&self) -> usize {
        self.rows.len()
    }

    fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    fn push(&mut self, perception: M::Perception, job: StepMeta) {
        self.since.get_or_insert_with(Instant::now);
        self.rows.push((perception, job));
        self.show_backlog();
    }

    /// The stage is due when no new request waits (`idle`), when the queue
    /// holds `max_batch` rows, or when its oldest row has waited `max_wait`.
    fn due(&self, idle: bool, max_batch: usize, max_wait: Duration) -> bool {
        self.since
            .is_some_and(|since| idle || self.len() >= max_batch || since.elapsed() >= max_wait)
    }

    /// Up to `max_batch` rows whose clients still want them (the others
    /// are answered or dropped), oldest first.
    fn take(&mut self, max_batch: usize) -> (Vec<M::Perception>, Vec<StepMeta>) {
        let n = self.len().min(max_batch);
        let taken: Vec<_> = self.rows.drain(..n).collect();
        self.since = (!self.rows.is_empty()).then(Instant::now);
        self.show_backlog();
        taken
            .into_iter()
            .filter_map(|(p, job)| job.still_wanted().map(|job| (p, job)))
            .unzip()
    }
}

/// What a job needs after stage 1.
struct StepMeta {
    /// `<VR>` fired but the row was answered without foresight (backlog full).
    visual_skipped: bool,
    /// `<TR>` fired but the row skipped the text stage (backlog full).
    text_skipped: bool,
    deadline: Option<Instant>,
    admitted: Instant,
    queue: Duration,
    /// See [`StepResult::staging`].
    staging: Duration,
    reply: oneshot::Sender<Result<StepResult, EngineError>>,
    span: tracing::Span,
}

impl StepMeta {
    /// Ok if the job should still be computed; otherwise answers it (deadline) or drops it (client gone).
    fn still_wanted(self) -> Option<Self> {
        if self.reply.is_closed() {
            metrics::counter!(m::ABANDONED).increment(1);
            return None;
        }
        if let Some(d) = self.deadline {
            if Instant::now() >= d {
                let ms = self.admitted.elapsed().as_millis() as u64;
                let _ = self.reply.send(Err(EngineError::DeadlineExceeded(ms)));
                return None;
            }
        }
        Some(self)
    }
}

enum Job {
    Step(Box<StepJob>),
    NewEpisode {
        task: String,
        seed: u64,
        reply: oneshot::Sender<Result<BoxedEpisode, EngineError>>,
    },
    RestoreEpisode {
        snapshot: Vec<u8>,
        reply: oneshot::Sender<Result<BoxedEpisode, EngineError>>,
    },
    /// Finish what is queued, then exit.
    Shutdown,
}

/// The handle that API threads use; cheap to share.
#[derive(Debug)]
pub struct Scheduler {
    tx: Sender<Job>,
    depth: Arc<AtomicUsize>,
    capacity: usize,
    /// Steps queued per API key, and the most one key may have queued.
    per_key: Arc<Mutex<HashMap<Tenant, usize>>>,
    key_capacity: usize,
    died: Arc<std::sync::OnceLock<String>>,
    load: Arc<ExecutorLoad>,
}

/// The executor thread; join it after dropping every [`Scheduler`] handle.
#[derive(Debug)]
pub struct Executor {
    thread: Option<JoinHandle<()>>,
}

impl Executor {
    /// Waits for the executor to finish its queued work and exit.
    pub fn join(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Scheduler {
    /// Starts the executor thread, which takes ownership of `model`.
    pub fn start<M: StagedModel>(
        model: M,
        cfg: SchedulerConfig,
    ) -> std::io::Result<(Scheduler, Executor)> {
        let (tx, rx) = crossbeam_channel::bounded(cfg.queue_capacity.max(1));
        let capacity = cfg.queue_capacity;
        let key_capacity =
            ((capacity as f64 * cfg.key_queue_share.clamp(0.0, 1.0)).ceil() as usize).max(1);
        let depth = Arc::new(AtomicUsize::new(0));
        let d = Arc::clone(&depth);
        let per_key = Arc::new(Mutex::new(HashMap::new()));
        let pk = Arc::clone(&per_key);
        let died = Arc::new(std::sync::OnceLock::new());
        let death = Arc::clone(&died);
        let load = Arc::new(ExecutorLoad::default());
        let l = Arc::clone(&load);
        let thread = std::thread::Builder::new()
            .name("adawam-executor".into())
            .spawn(move || {
                let run = std::panic::AssertUnwindSafe(|| {
                    ExecutorLoop::new(model, rx, cfg, d, pk, l).run()
                });
                if let Err(panic) = std::panic::catch_unwind(run) {
                    let what = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "a panic".to_string());
                    tracing::error!(panic = %what, "the model executor died");
                    let _ = death.set(what);
                }
            })?;
        Ok((
            Scheduler {
                tx,
                depth,
                capacity,
                per_key,
                key_capacity,
                died,
                load,
            },
            Executor {
                thread: Some(thread),
            },
        ))
    }

    /// Why the executor died (it panicked), if it did. Nothing is computed
    /// after that: the server stops being ready and exits.
    pub fn died(&self) -> Option<&str> {
        self.died.get().map(String::as_str)
    }

    /// Requests waiting in the queue.
    pub fn depth(&self) -> usize {
        self.depth.load(Ordering::Relaxed)
    }

    /// The executor's load now and its counts since start-up.
    pub fn load(&self) -> LoadSnapshot {
        let l = &self.load;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LoadSnapshot {
            queue_depth: self.depth(),
            visual_backlog: l.backlog[0].load(Ordering::Relaxed),
            text_backlog: l.backlog[1].load(Ordering::Relaxed),
            stages: STAGES
                .iter()
                .enumerate()
                .map(|(i, &stage)| StageLoad {
                    stage,
                    calls: get(&l.calls[i]),
                    rows: get(&l.rows[i]),
                })
                .collect(),
            visual_degraded: get(&l.overloads[0]),
            visual_refused: get(&l.overloads[1]),
            text_degraded: get(&l.overloads[2]),
            text_refused: get(&l.overloads[3]),
        }
    }

    /// Refuses at once when the queue is full, so that a request that would
    /// be refused costs no decoding: under overload, refusals stay cheap
    /// and the admitted requests keep the CPU. (Advisory: the queue itself
    /// is the bound; a request admitted here may still be refused there.)
    pub fn check_room(&self, tenant: &Tenant) -> Result<(), EngineError> {
        if self.depth() >= self.capacity {
            return Err(EngineError::QueueFull(self.capacity));
        }
        self.check_key(tenant, &lock_map(&self.per_key))
    }

    /// The key's share of the queue (keyless and warm-up requests are one
    /// tenant each, not bounded by it).
    fn check_key(
        &self,
        tenant: &Tenant,
        per_key: &HashMap<Tenant, usize>,
    ) -> Result<(), EngineError> {
        let bounded = *tenant != Tenant::anonymous() && *tenant != Tenant::warm_up();
        let held = per_key.get(tenant).copied().unwrap_or(0);
        if bounded && held >= self.key_capacity {
            return Err(EngineError::KeyQueueFull {
                tenant: tenant.to_string(),
                max: self.key_capacity,
            });
        }
        Ok(())
    }

    /// Queues a job: the queue (steps waiting in the channel and in the
    /// executor's per-key lists) holds at most `queue_capacity`, and a
    /// step's key at most its share.
    fn submit(&self, job: Job) -> Result<(), EngineError> {
        if self.died().is_some() {
            return Err(self.gone());
        }
        let capacity = self.capacity;
        if self
            .depth
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |d| {
                (d < capacity).then_some(d + 1)
            })
            .is_err()
        {
            return Err(EngineError::QueueFull(capacity));
        }
        let tenant = match &job {
            Job::Step(s) => Some(s.tenant.clone()),
            _ => None,
        };
        if let Some(t) = &tenant {
            let mut per_key = lock_map(&self.per_key);
            if let Err(e) = self.check_key(t, &per_key) {
                self.depth.fetch_sub(1, Ordering::AcqRel);
                return Err(e);
            }
            *per_key.entry(t.clone()).or_insert(0) += 1;
        }
        match self.tx.try_send(job) {
            Ok(()) => {
                metrics::gauge!(m::QUEUE_DEPTH).set(self.depth() as f64);
                Ok(())
            }
            Err(e) => {
                self.depth.fetch_sub(1, Ordering::AcqRel);
                if let Some(t) = &tenant {
                    release_key(&self.per_key, t);
                }
                Err(match e {
                    TrySendError::Full(_) => EngineError::QueueFull(self.capacity),
                    TrySendError::Disconnected(_) => EngineError::ShuttingDown,
                })
            }
        }
    }

    /// Runs one step. Returns when its chunk is ready, its deadline passes, or
    /// the queue refuses it. Dropping the future (client gone) drops the work.
    pub async fn step(
        &self,
        tenant: Tenant,
        episode: BoxedEpisode,
        observation: PreparedObservation,
        mode: ReasoningMode,
        return_dreams: bool,
        deadline: Option<Instant>,
    ) -> Result<StepResult, EngineError> {
        let (reply, rx) = oneshot::channel();
        let admitted = Instant::now();
        self.submit(Job::Step(Box::new(StepJob {
            tenant,
            episode,
            observation,
            mode,
            return_dreams,
            deadline,
            admitted,
            reply,
            span: tracing::Span::current(),
        })))?;
        let wait = async { rx.await.unwrap_or_else(|_| Err(self.gone())) };
        match deadline {
            Some(d) => match tokio::time::timeout_at(d.into(), wait).await {
                Ok(r) => r,
                Err(_) => Err(EngineError::DeadlineExceeded(
                    admitted.elapsed().as_millis() as u64,
                )),
            },
            None => wait.await,
        }
    }

    /// The answer to a job the executor cannot take or never answered:
    /// 500 when it died, 503 when it is shutting down.
    fn gone(&self) -> EngineError {
        match self.died() {
            Some(why) => EngineError::Internal(format!(
                "the model executor died ({why}); this server is exiting"
            )),
            None => EngineError::ShuttingDown,
        }
    }

    /// Asks the executor to finish the queued work and exit.
    pub fn close(&self) {
        let _ = self.tx.send_timeout(Job::Shutdown, Duration::from_secs(5));
    }

    /// Starts an episode (embeds the task on the executor).
    pub async fn new_episode(&self, task: String, seed: u64) -> Result<BoxedEpisode, EngineError> {
        let (reply, rx) = oneshot::channel();
        self.submit(Job::NewEpisode { task, seed, reply })?;
        rx.await.unwrap_or_else(|_| Err(self.gone()))
    }

    /// Restores an episode from its snapshot onto the model's device.
    pub async fn restore_episode(&self, snapshot: Vec<u8>) -> Result<BoxedEpisode, EngineError> {
        let (reply, rx) = oneshot::channel();
        self.submit(Job::RestoreEpisode { snapshot, reply })?;
        rx.await.unwrap_or_else(|_| Err(self.gone()))
    }
}

struct ExecutorLoop<M: StagedModel> {
    model: M,
    rx: Receiver<Job>,
    cfg: SchedulerConfig,
    depth: Arc<AtomicUsize>,
    per_key: Arc<Mutex<HashMap<Tenant, usize>>>,
    load: Arc<ExecutorLoad>,
    /// Steps taken off the channel, per key, in the order the keys are
    /// served: a batch takes a key's weight of steps at its turn.
    waiting: VecDeque<(Tenant, VecDeque<StepJob>)>,
    /// `<VR>` rows waiting for a VideoDiT pass.
    visual: StageQueue<M>,
    /// `<TR>` rows waiting for the text stage.
    text: StageQueue<M>,
    /// Rows of the last fast-path batch (0 before the first): more than one
    /// means sessions are arriving together, so the next batch waits
    /// `max_wait` for company.
    last_batch: usize,
    closing: bool,
}

fn record_stage(load: &ExecutorLoad, stage: &'static str, rows: usize) {
    metrics::histogram!(m::BATCH_SIZE, "stage" => stage).record(rows as f64);
    if let Some(i) = STAGES.iter().position(|&s| s == stage) {
        load.stage(i, rows);
    }
}

fn record_module(module: &'static str, d: Duration, rows: usize) {
    metrics::histogram!(m::MODULE_SECONDS, "module" => module).record(d.as_secs_f64());
    metrics::counter!(m::MODULE_SAMPLES, "module" => module).increment(rows as u64);
}

impl<M: StagedModel> ExecutorLoop<M> {
    fn new(
        model: M,
        rx: Receiver<Job>,
        cfg: SchedulerConfig,
        depth: Arc<AtomicUsize>,
        per_key: Arc<Mutex<HashMap<Tenant, usize>>>,
        load: Arc<ExecutorLoad>,
    ) -> Self {
        ExecutorLoop {
            model,
            rx,
            visual: StageQueue::new(
                cfg.visual_backlog,
                cfg.visual_overload,
                m::VISUAL_OVERLOAD,
                EngineError::VisualBacklogFull,
                0,
                Arc::clone(&load),
            ),
            text: StageQueue::new(
                cfg.text_backlog,
                cfg.text_overload,
                m::TEXT_OVERLOAD,
                EngineError::TextBacklogFull,
                1,
                Arc::clone(&load),
            ),
            cfg,
            depth,
            per_key,
            load,
            waiting: VecDeque::new(),
            last_batch: 0,
            closing: false,
        }
    }

    fn dequeued(&self) {
        let d = self.depth.fetch_sub(1, Ordering::Relaxed).saturating_sub(1);
        metrics::gauge!(m::QUEUE_DEPTH).set(d as f64);
    }

    fn waiting_steps(&self) -> usize {
        self.waiting.iter().map(|(_, q)| q.len()).sum()
    }

    fn run(mut self) {
        loop {
            // Block for work only when no step and no row of a later stage waits.
            let first = if self.visual.is_empty() && self.text.is_empty() && self.waiting.is_empty()
            {
                match self.recv_by(None) {
                    Some(j) => Some(j),
                    None => break, // every handle dropped and the queue drained
                }
            } else {
                self.rx.try_recv().ok()
            };
            if first.is_some() || !self.waiting.is_empty() {
                let batch = self.gather(first);
                self.fast_path(batch);
            }
            if self.text_due() {
                self.text_path();
            }
            if self.visual_due() {
                self.visual_path();
            }
            if self.closing {
                break;
            }
        }
        // Drain: the steps and the rows of later stages left are computed
        // before exiting.
        while !self.waiting.is_empty() {
            let batch = self.gather(None);
            self.fast_path(batch);
        }
        while !self.text.is_empty() {
            self.text_path();
        }
        while !self.visual.is_empty() {
            self.visual_path();
        }
    }

    /// The next job that arrives by `until` (`None`: however long it takes),
    /// polling the queue (yielding the core) for the first `idle_spin` of the
    /// wait and sleeping on it after that. `None` when `until` passes, or
    /// once every handle is dropped and the queue is drained.
    fn recv_by(&self, until: Option<Instant>) -> Option<Job> {
        let spin_until = Instant::now() + self.cfg.idle_spin;
        loop {
            match self.rx.try_recv() {
                Ok(j) => return Some(j),
                Err(TryRecvError::Disconnected) => return None,
                Err(TryRecvError::Empty) => {}
            }
            let now = Instant::now();
            if until.is_some_and(|u| now >= u) {
                return None;
            }
            if now < spin_until {
                std::thread::yield_now();
                continue;
            }
            return match until {
                None => self.rx.recv().ok(),
                Some(u) => self.rx.recv_timeout(u - now).ok(),
            };
        }
    }

    /// The next batch: `first` and whatever is queued join the per-key
    /// lists (when the last batch had more than one row, also whatever
    /// arrives within `max_wait`), then up to `max_batch` steps are taken,
    /// one per key in turn, so a key with many queued steps cannot crowd
    /// out the others.
    fn gather(&mut self, first: Option<Job>) -> Vec<StepJob> {
        if let Some(first) = first {
            self.accept(first);
        }
        // Only a step waits for company; a session being created does not.
        let wait = if self.last_batch > 1 && !self.waiting.is_empty() {
            self.cfg.max_wait
        } else {
            Duration::ZERO
        };
        let until = Instant::now() + wait;
        while self.waiting_steps() < self.cfg.max_batch {
            match self.recv_by(Some(until)) {
                Some(j) => self.accept(j),
                None => break,
            }
        }
        // Whatever else is already queued joins its key's list, so the turn
        // order sees every key that is waiting.
        while let Ok(j) = self.rx.try_recv() {
            self.accept(j);
        }
        let mut steps = Vec::with_capacity(self.cfg.max_batch);
        while steps.len() < self.cfg.max_batch {
            let Some((tenant, mut queue)) = self.waiting.pop_front() else {
                break;
            };
            let turn = self
                .cfg
                .key_weights
                .get(&tenant)
                .copied()
                .unwrap_or(1)
                .max(1);
            for _ in 0..turn {
                if steps.len() >= self.cfg.max_batch {
                    break;
                }
                let Some(job) = queue.pop_front() else {
                    break;
                };
                release_key(&self.per_key, &tenant);
                self.dequeued();
                steps.push(job);
            }
            if !queue.is_empty() {
                self.waiting.push_back((tenant, queue));
            }
        }
        if !steps.is_empty() {
            self.last_batch = steps.len();
        }
        steps
    }

    fn accept(&mut self, job: Job) {
        if !matches!(job, Job::Step(_)) {
            self.dequeued();
        }
        match job {
            Job::Step(s) => match self.waiting.iter_mut().find(|(t, _)| *t == s.tenant) {
                Some((_, queue)) => queue.push_back(*s),
                None => {
                    let tenant = s.tenant.clone();
                    self.waiting.push_back((tenant, VecDeque::from([*s])));
                }
            },
            Job::NewEpisode { task, seed, reply } => {
                let r = self
                    .model
                    .new_episode(&task, seed)
                    .map(|e| Box::new(e) as BoxedEpisode)
                    .map_err(EngineError::from);
                let _ = reply.send(r);
            }
            Job::RestoreEpisode { snapshot, reply } => {
                // A snapshot this model cannot continue is a deployment
                // problem (another model version wrote it), not the client's.
                let r = self
                    .model
                    .restore_episode(&snapshot)
                    .map(|e| Box::new(e) as BoxedEpisode)
                    .map_err(|e| EngineError::Internal(format!("restoring a stored session: {e}")));
                let _ = reply.send(r);
            }
            Job::Shutdown => self.closing = true,
        }
    }

    fn idle(&self) -> bool {
        self.rx.is_empty() && self.waiting.is_empty()
    }

    /// `<TR>` rows of several stage-1 batches decode together.
    fn text_due(&self) -> bool {
        self.text
            .due(self.idle(), self.cfg.max_batch, self.cfg.text_max_wait)
    }

    fn visual_due(&self) -> bool {
        self.visual
            .due(self.idle(), self.cfg.max_batch, self.cfg.video_max_wait)
    }

    fn fast_path(&mut self, jobs: Vec<StepJob>) {
        let start = Instant::now();
        let mut live = Vec::with_capacity(jobs.len());
        let mut inputs = Vec::with_capacity(jobs.len());
        for j in jobs {
            let meta = StepMeta {
                visual_skipped: false,
                text_skipped: false,
                deadline: j.deadline,
                admitted: j.admitted,
                queue: start.saturating_duration_since(j.admitted),
                staging: Duration::ZERO,
                reply: j.reply,
                span: j.span,
            };
            let Some(meta) = meta.still_wanted() else {
                continue;
            };
            match downcast_episode::<M::Episode>(&j.episode) {
                Ok(e) => {
                    live.push(meta);
                    inputs.push((e.clone(), j.observation, j.mode, j.return_dreams));
                }
                Err(e) => {
                    let _ = meta.reply.send(Err(e.into()));
                }
            }
        }
        if live.is_empty() {
            return;
        }
        let requests: Vec<StepRequest<'_, M::Episode>> = inputs
            .iter()
            .map(|(e, o, mode, dreams)| StepRequest {
                episode: e,
                observation: o,
                mode: *mode,
                return_dreams: *dreams,
            })
            .collect();
        record_stage(&self.load, "perceive", requests.len());
        let called = Instant::now();
        let perceptions = match self.model.perceive(&requests) {
            Ok(p) => p,
            Err(e) => return fail_all(live, e.into()),
        };
        let wall = called.elapsed();
        drop(requests);
        for (p, meta) in perceptions.iter().zip(live.iter_mut()) {
            let t = p.timings();
            meta.staging += wall.saturating_sub(t.encoder + t.router);
        }
        if let Some(p) = perceptions.first() {
            let t = p.timings();
            record_module("encoder", t.encoder, perceptions.len());
            record_module("router", t.router, perceptions.len());
        }
        // The bits count where they are decided, whether or not the row is
        // computed to the end.
        for (bit, n) in [
            (
                "text",
                perceptions.iter().filter(|p| p.wants_text()).count(),
            ),
            (
                "visual",
                perceptions.iter().filter(|p| p.wants_foresight()).count(),
            ),
        ] {
            if n > 0 {
                metrics::counter!(m::ROUTER_FIRES, "bit" => bit).increment(n as u64);
            }
        }
        // Rows that need neither module are answered now; the <TR> rows
        // join the text queue (past its backlog: degraded or refused).
        let mut plain = Vec::new();
        for (p, meta) in perceptions.into_iter().zip(live) {
            if !p.wants_text() {
                self.route(p, meta, &mut plain);
            } else if let Some((p, mut meta)) = self.text.offer(p, meta) {
                meta.text_skipped = true;
                self.route(p, meta, &mut plain);
            }
        }
        self.act_and_reply(plain);
    }

    /// The text stage, batched at the level of tokens: one decode over up
    /// to `max_batch` queued `<TR>` rows. Between two tokens, requests that
    /// arrived meanwhile go through the fast path (so action-only rows are
    /// answered without waiting for the decode, within the same
    /// `video_yield_share` bound as a dream), queued `<TR>` rows join the
    /// decode while it holds fewer than `max_batch`, and each row leaves as
    /// soon as it is done: on to the visual queue, or answered.
    fn text_path(&mut self) {
        let cap = self
            .model
            .max_text_rows()
            .map_or(self.cfg.max_batch, |n| n.clamp(1, self.cfg.max_batch));
        let (rows, metas) = self.text.take(cap);
        if rows.is_empty() {
            return;
        }
        record_stage(&self.load, "reason", rows.len());
        let begun = {
            let refs: Vec<&M::Perception> = rows.iter().collect();
            self.model.reason_begin(&refs)
        };
        let mut decode = match begun {
            Ok(d) => d,
            Err(e) => return fail_all(metas, e.into()),
        };
        // Row i of the decode, until it leaves.
        let mut slots: Vec<Option<(M::Perception, StepMeta)>> =
            rows.into_iter().zip(metas).map(Some).collect();
        let (mut decoding, mut yielded) = (Duration::ZERO, Duration::ZERO);
        while decode.active() > 0 {
            let t = Instant::now();
            let finished = match self.model.reason_advance(&mut decode) {
                Ok(f) => f,
                Err(e) => {
                    let left = slots.into_iter().flatten().map(|(_, m)| m).collect();
                    return fail_all(left, e.into());
                }
            };
            decoding += t.elapsed();
            self.leave_decode(&mut decode, &mut slots, &finished);
            // After a shutdown job, the queue is left for the drain.
            if decode.active() == 0 || self.closing {
                continue;
            }
            if yielded < decoding.mul_f64(self.cfg.video_yield_share) {
                let job = self.rx.try_recv().ok();
                if job.is_some() || !self.waiting.is_empty() {
                    let t = Instant::now();
                    let batch = self.gather(job);
                    self.fast_path(batch);
                    yielded += t.elapsed();
                }
            }
            let room = cap.saturating_sub(decode.active());
            if room > 0 && !self.text.is_empty() {
                let (rows, metas) = self.text.take(room);
                record_stage(&self.load, "reason", rows.len());
                let joined = {
                    let refs: Vec<&M::Perception> = rows.iter().collect();
                    self.model.reason_join(&mut decode, &refs)
                };
                match joined {
                    Ok(()) => slots.extend(rows.into_iter().zip(metas).map(Some)),
                    Err(e) => fail_all(metas, e.into()),
                }
            }
        }
    }

    /// The rows that finished with the last token leave the decode: their
    /// subtasks are written, and each goes on to the visual queue or is
    /// answered.
    #[allow(clippy::type_complexity)]
    fn leave_decode(
        &mut self,
        decode: &mut M::Decode,
        slots: &mut [Option<(M::Perception, StepMeta)>],
        finished: &[usize],
    ) {
        let mut done: Vec<(usize, M::Perception, StepMeta)> = finished
            .iter()
            .filter_map(|&i| slots.get_mut(i)?.take().map(|(p, m)| (i, p, m)))
            .collect();
        if done.is_empty() {
            return;
        }
        let written = {
            let mut refs: Vec<(usize, &mut M::Perception)> =
                done.iter_mut().map(|(i, p, _)| (*i, p)).collect();
            self.model.reason_finish(decode, &mut refs)
        };
        if let Err(e) = written {
            return fail_all(done.into_iter().map(|(_, _, m)| m).collect(), e.into());
        }
        // One sample per group leaving together: the decode time of its
        // longest-running row.
        let longest = done
            .iter()
            .map(|(_, p, _)| p.timings().text_reasoner)
            .max()
            .unwrap_or_default();
        record_module("text_reasoner", longest, done.len());
        let mut plain = Vec::new();
        for (_, p, meta) in done {
            self.route(p, meta, &mut plain);
        }
        self.act_and_reply(plain);
    }

    /// Sends a row whose text stage is done to the visual queue (`<VR>`)
    /// or to `plain`. Past the visual backlog a `<VR>` row is degraded to
    /// `plain` (its chunk reports `visual` off) or refused.
    #[allow(clippy::type_complexity)]
    fn route(
        &mut self,
        p: M::Perception,
        meta: StepMeta,
        plain: &mut Vec<((M::Perception, Option<M::Foresight>), StepMeta)>,
    ) {
        if !p.wants_foresight() {
            plain.push(((p, None), meta));
        } else if let Some((p, mut meta)) = self.visual.offer(p, meta) {
            meta.visual_skipped = true;
            plain.push(((p, None), meta));
        }
    }

    fn visual_path(&mut self) {
        let (perceptions, metas) = self.visual.take(self.cfg.max_batch);
        if perceptions.is_empty() {
            return;
        }
        record_stage(&self.load, "imagine", perceptions.len());
        let foresight = match self.imagine_preemptibly(&perceptions) {
            Ok(f) => f,
            Err(e) => return fail_all(metas, e.into()),
        };
        let rows = perceptions
            .into_iter()
            .zip(foresight.into_iter().map(Some))
            .zip(metas)
            .collect();
        self.act_and_reply(rows);
    }

    /// The VideoDiT pass over `rows`, one flow step at a time. Between two
    /// steps, if requests arrived meanwhile, one batch of them goes through
    /// the fast path, so action-only rows are answered without waiting for
    /// the whole pass (their `<VR>` rows join the visual queue for a later
    /// pass). Bounded share: the pass yields only while the time spent on
    /// such batches is below `video_yield_share` times the time the pass
    /// itself has computed, so under a steady stream of action-only requests
    /// a dream takes at most about `1 + video_yield_share` times its compute
    /// time and never starves. The foresight equals one uninterrupted pass.
    fn imagine_preemptibly(
        &mut self,
        rows: &[M::Perception],
    ) -> Result<Vec<M::Foresight>, adawam_models::ModelError> {
        let refs: Vec<&M::Perception> = rows.iter().collect();
        let started = Instant::now();
        let mut pass = self.model.imagine_begin(&refs)?;
        let (mut dreaming, mut yielded) = (Duration::ZERO, Duration::ZERO);
        while !pass.done() {
            let t = Instant::now();
            self.model.imagine_advance(&mut pass, 1)?;
            dreaming += t.elapsed();
            // After a shutdown job, the queue is left for the drain.
            if pass.done()
                || self.closing
                || yielded >= dreaming.mul_f64(self.cfg.video_yield_share)
            {
                continue;
            }
            let job = self.rx.try_recv().ok();
            if job.is_some() || !self.waiting.is_empty() {
                let t = Instant::now();
                let batch = self.gather(job);
                self.fast_path(batch);
                if self.text_due() {
                    self.text_path();
                }
                yielded += t.elapsed();
                metrics::counter!(m::PREEMPTIONS).increment(1);
            }
        }
        let foresight = self.model.imagine_finish(pass, &refs)?;
        // The pass's own compute: its wall time less what it yielded.
        record_module(
            "video_dit",
            started.elapsed().saturating_sub(yielded),
            rows.len(),
        );
        Ok(foresight)
    }

    #[allow(clippy::type_complexity)]
    fn act_and_reply(&self, rows: Vec<((M::Perception, Option<M::Foresight>), StepMeta)>) {
        if rows.is_empty() {
            return;
        }
        let (rows, metas): (Vec<_>, Vec<_>) = rows.into_iter().unzip();
        record_stage(&self.load, "act", rows.len());
        let n = rows.len();
        let called = Instant::now();
        let outputs = match self.model.act(rows) {
            Ok(o) => o,
            Err(e) => return fail_all(metas, e.into()),
        };
        let wall = called.elapsed();
        if let Some(o) = outputs.first() {
            record_module("action_dit", o.chunk.timings.action_dit, n);
        }
        metrics::counter!(m::CHUNKS).increment(n as u64);
        let cut = outputs.iter().filter(|o| o.chunk.subtask_truncated).count();
        if cut > 0 {
            metrics::counter!(m::SUBTASK_TRUNCATED).increment(cut as u64);
        }
        for (output, meta) in outputs.into_iter().zip(metas) {
            let _enter = meta.span.enter();
            tracing::debug!(
                step = output.chunk.step,
                text = output.chunk.router.text,
                visual = output.chunk.router.visual,
                "chunk ready"
            );
            metrics::histogram!(m::QUEUE_SECONDS).record(meta.queue.as_secs_f64());
            let mut chunk = output.chunk;
            let chunk_action_dit = chunk.timings.action_dit;
            // The applied bits: no foresight or no new subtask was computed.
            if meta.visual_skipped {
                chunk.router.visual = false;
            }
            if meta.text_skipped {
                chunk.router.text = false;
            }
            let output = StepOutput {
                chunk,
                episode: Box::new(output.episode) as BoxedEpisode,
            };
            let _ = meta.reply.send(Ok(StepResult {
                output,
                visual_skipped: meta.visual_skipped,
                text_skipped: meta.text_skipped,
                queue: meta.queue,
                staging: meta.staging + wall.saturating_sub(chunk_action_dit),
            }));
        }
    }
}

fn lock_map(
    m: &Mutex<HashMap<Tenant, usize>>,
) -> std::sync::MutexGuard<'_, HashMap<Tenant, usize>> {
    // Counters only: a panic elsewhere cannot leave one half-updated.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// One queued step of `tenant` left the queue.
fn release_key(m: &Mutex<HashMap<Tenant, usize>>, tenant: &Tenant) {
    let mut per_key = lock_map(m);
    if let Some(n) = per_key.get_mut(tenant) {
        *n = n.saturating_sub(1);
        if *n == 0 {
            per_key.remove(tenant);
        }
    }
}

fn fail_all(metas: Vec<StepMeta>, e: EngineError) {
    tracing::error!(error = %e, rows = metas.len(), "stage failed");
    for meta in metas {
        let _ = meta.reply.send(Err(e.clone()));
    }
}

/// The scheduling policy on a fake model: every stage logs its call and
/// computes nothing, gates block the executor at chosen points, so the
/// tests fix which jobs share a batch and check the order of the stages
/// (no sleeps, no timing).
#[cfg(test)]
mod tests {
    use std::sync::mpsc;
    use std::sync::Mutex;

    use adawam_models::config::{ActionSpec, ObservationSpec};
    use adawam_models::{ActionChunk, ModuleTimings, RouterDecision};
    use adawam_models::{
        Capabilities, Episode, ModelError, ModelSpec, Observation, ObservationPreparer,
    };

    use super::*;

    #[derive(Debug, Clone)]
    struct FakeEpisode {
        task: String,
        step: u64,
    }

    impl Episode for FakeEpisode {
        fn task(&self) -> &str {
            &self.task
        }
        fn subtask(&self) -> &str {
            &self.task
        }
        fn step(&self) -> u64 {
            self.step
        }
        fn seed(&self) -> u64 {
            0
        }
        fn history_frames(&self) -> usize {
            0
        }
        fn to_snapshot(&self) -> Result<Vec<u8>, ModelError> {
            Ok(self.task.clone().into_bytes())
        }
        fn restart(&self) -> BoxedEpisode {
            Box::new(FakeEpisode {
                step: 0,
                ..self.clone()
            })
        }
        fn clone_boxed(&self) -> BoxedEpisode {
            Box::new(self.clone())
        }
        fn as_any(&self) -> &dyn std::any::Any {
            self
        }
    }

    struct FakePerception {
        episode: FakeEpisode,
        router: RouterDecision,
        subtask: String,
    }

    impl Perceived for FakePerception {
        fn router(&self) -> RouterDecision {
            self.router
        }
        fn timings(&self) -> ModuleTimings {
            ModuleTimings::default()
        }
    }

    struct FakePass {
        rows: usize,
        left: usize,
    }

    /// Tokens left per row of a decode (0: done).
    #[derive(Default)]
    struct FakeDecode {
        left: Vec<usize>,
    }

    impl Decoding for FakeDecode {
        fn active(&self) -> usize {
            self.left.iter().filter(|&&l| l > 0).count()
        }
    }

    impl Imagined for FakePass {
        fn steps_left(&self) -> usize {
            self.left
        }
    }

    #[derive(Debug)]
    struct NoPreparer;

    impl ObservationPreparer for NoPreparer {
        fn prepare(&self, _: &Observation) -> Result<PreparedObservation, ModelError> {
            Err(ModelError::InvalidRequest("unused".into()))
        }
    }

    /// Logs every stage call; `new_episode` waits for `episode_gate` once,
    /// the first flow step of a pass waits for `dream_gate` once, the first
    /// token of a decode for `token_gate` once. Every subtask takes
    /// `text_tokens` tokens. `perceive` and `act` each keep the thread busy
    /// for `busy` outside any module they report.
    struct FakeModel {
        log: Arc<Mutex<Vec<String>>>,
        episode_gate: Mutex<Option<mpsc::Receiver<()>>>,
        dream_gate: Mutex<Option<mpsc::Receiver<()>>>,
        token_gate: Mutex<Option<mpsc::Receiver<()>>>,
        flow_steps: usize,
        text_tokens: usize,
        busy: Duration,
        /// The model's own bound on a decode's rows (its KV cache).
        text_rows: Option<usize>,
    }

    impl FakeModel {
        fn note(&self, s: String) {
            self.log.lock().unwrap().push(s);
        }

        /// The model's own work between modules: stacking rows, updating
        /// histories (here: a busy wait).
        fn stage_work(&self) {
            let until = Instant::now() + self.busy;
            while Instant::now() < until {
                std::hint::spin_loop();
            }
        }
    }

    fn wait(gate: &Mutex<Option<mpsc::Receiver<()>>>) {
        let rx = gate.lock().unwrap().take();
        if let Some(rx) = rx {
            let _ = rx.recv_timeout(Duration::from_secs(30));
        }
    }

    impl StagedModel for FakeModel {
        type Episode = FakeEpisode;
        type Perception = FakePerception;
        type Decode = FakeDecode;
        type Imagining = FakePass;
        type Foresight = ();

        fn max_text_rows(&self) -> Option<usize> {
            self.text_rows
        }

        fn spec(&self) -> ModelSpec {
            ModelSpec {
                family: "fake".into(),
                name: "fake".into(),
                observation: ObservationSpec {
                    cameras: vec![],
                    image_height: 1,
                    image_width: 1,
                    state_dim: 0,
                    camera_sizes: None,
                },
                action: ActionSpec {
                    action_dim: 1,
                    chunk_len: 1,
                    execute_len: None,
                },
                capabilities: Capabilities {
                    router: true,
                    text_reasoner: true,
                    visual_reasoner: true,
                },
                config: serde_json::Value::Null,
                origin: String::new(),
                parameters: 0,
                device: String::new(),
                dtype: String::new(),
            }
        }
        fn preparer(&self) -> Arc<dyn ObservationPreparer> {
            Arc::new(NoPreparer)
        }
        fn new_episode(&self, task: &str, _seed: u64) -> Result<FakeEpisode, ModelError> {
            self.note("new_episode".into());
            wait(&self.episode_gate);
            Ok(FakeEpisode {
                task: task.into(),
                step: 0,
            })
        }
        fn restore_episode(&self, _: &[u8]) -> Result<FakeEpisode, ModelError> {
            Err(ModelError::InvalidRequest("unused".into()))
        }
        fn perceive(
            &self,
            batch: &[StepRequest<'_, FakeEpisode>],
        ) -> Result<Vec<FakePerception>, ModelError> {
            self.note(format!("perceive:{}", batch.len()));
            self.stage_work();
            let tasks: Vec<&str> = batch.iter().map(|r| r.episode.task.as_str()).collect();
            self.note(format!("tasks:{}", tasks.join(",")));
            Ok(batch
                .iter()
                .map(|r| {
                    let (text, visual) = r.mode.decide(false, false);
                    FakePerception {
                        episode: r.episode.clone(),
                        router: RouterDecision {
                            text_prob: 0.0,
                            visual_prob: 0.0,
                            text,
                            visual,
                            input_novelty: None,
                        },
                        subtask: r.episode.task.clone(),
                    }
                })
                .collect())
        }
        fn reason_begin(&self, rows: &[&FakePerception]) -> Result<FakeDecode, ModelError> {
            self.note(format!("reason:{}", rows.len()));
            Ok(FakeDecode {
                left: vec![self.text_tokens; rows.len()],
            })
        }
        fn reason_join(
            &self,
            decode: &mut FakeDecode,
            rows: &[&FakePerception],
        ) -> Result<(), ModelError> {
            self.note(format!("join:{}", rows.len()));
            decode
                .left
                .extend(std::iter::repeat_n(self.text_tokens, rows.len()));
            Ok(())
        }
        fn reason_advance(&self, decode: &mut FakeDecode) -> Result<Vec<usize>, ModelError> {
            wait(&self.token_gate);
            self.note("token".into());
            let mut finished = Vec::new();
            for (i, l) in decode.left.iter_mut().enumerate() {
                if *l > 0 {
                    *l -= 1;
                    if *l == 0 {
                        finished.push(i);
                    }
                }
            }
            Ok(finished)
        }
        fn reason_finish(
            &self,
            decode: &mut FakeDecode,
            rows: &mut [(usize, &mut FakePerception)],
        ) -> Result<(), ModelError> {
            for (i, p) in rows.iter_mut() {
                assert_eq!(decode.left[*i], 0, "only finished rows are written");
                p.subtask = format!("{} (reasoned)", p.episode.task);
            }
            Ok(())
        }
        fn imagine_begin(&self, rows: &[&FakePerception]) -> Result<FakePass, ModelError> {
            self.note(format!("imagine:{}", rows.len()));
            Ok(FakePass {
                rows: rows.len(),
                left: self.flow_steps,
            })
        }
        fn imagine_advance(&self, pass: &mut FakePass, steps: usize) -> Result<(), ModelError> {
            wait(&self.dream_gate);
            self.note("advance".into());
            pass.left = pass.left.saturating_sub(steps);
            Ok(())
        }
        fn imagine_finish(
            &self,
            pass: FakePass,
            rows: &[&FakePerception],
        ) -> Result<Vec<()>, ModelError> {
            assert_eq!(pass.rows, rows.len());
            Ok(vec![(); rows.len()])
        }
        fn act(
            &self,
            rows: Vec<(FakePerception, Option<()>)>,
        ) -> Result<Vec<StepOutput<FakeEpisode>>, ModelError> {
            self.note(format!("act:{}", rows.len()));
            self.stage_work();
            if rows.iter().any(|(p, _)| p.episode.task == "boom") {
                panic!("boom: a model bug");
            }
            Ok(rows
                .into_iter()
                .map(|(p, f)| {
                    // Foresight only where <VR> fired (a degraded row has none).
                    assert!(f.is_none() || p.router.visual);
                    let router = p.router;
                    StepOutput {
                        chunk: ActionChunk {
                            step: p.episode.step,
                            horizon: 1,
                            action_dim: 1,
                            actions: vec![p.episode.step as f32],
                            router,
                            subtask: p.subtask,
                            subtask_truncated: false,
                            dreams: Vec::new(),
                            timings: ModuleTimings::default(),
                            prefix_follow: None,
                        },
                        episode: FakeEpisode {
                            step: p.episode.step + 1,
                            ..p.episode
                        },
                    }
                })
                .collect())
        }
    }

    struct Harness {
        scheduler: Arc<Scheduler>,
        log: Arc<Mutex<Vec<String>>>,
        episode_gate: mpsc::Sender<()>,
        dream_gate: mpsc::Sender<()>,
        token_gate: mpsc::Sender<()>,
        _executor: Executor,
    }

    fn harness(cfg: SchedulerConfig, flow_steps: usize) -> Harness {
        harness_with_tokens(cfg, flow_steps, 1, false)
    }

    /// A harness whose subtasks take `text_tokens` tokens; with `gated`,
    /// the first token waits for `token_gate`.
    fn harness_with_tokens(
        cfg: SchedulerConfig,
        flow_steps: usize,
        text_tokens: usize,
        gated: bool,
    ) -> Harness {
        build_harness(cfg, flow_steps, text_tokens, gated, Duration::ZERO, None)
    }

    fn build_harness(
        cfg: SchedulerConfig,
        flow_steps: usize,
        text_tokens: usize,
        gated: bool,
        busy: Duration,
        text_rows: Option<usize>,
    ) -> Harness {
        let log = Arc::new(Mutex::new(Vec::new()));
        let (episode_gate, erx) = mpsc::channel();
        let (dream_gate, drx) = mpsc::channel();
        let (token_gate, trx) = mpsc::channel();
        let model = FakeModel {
            log: Arc::clone(&log),
            episode_gate: Mutex::new(Some(erx)),
            dream_gate: Mutex::new(Some(drx)),
            token_gate: Mutex::new(gated.then_some(trx)),
            flow_steps,
            text_tokens,
            busy,
            text_rows,
        };
        let (scheduler, executor) = Scheduler::start(model, cfg).unwrap();
        Harness {
            scheduler: Arc::new(scheduler),
            log,
            episode_gate,
            dream_gate,
            token_gate,
            _executor: executor,
        }
    }

    fn config() -> SchedulerConfig {
        SchedulerConfig {
            max_batch: 8,
            max_wait: Duration::ZERO,
            idle_spin: Duration::ZERO,
            queue_capacity: 16,
            video_max_wait: Duration::from_secs(60),
            video_yield_share: 4.0,
            visual_backlog: 8,
            visual_overload: Overload::Degrade,
            text_max_wait: Duration::from_secs(60),
            text_backlog: 8,
            text_overload: Overload::Degrade,
            key_queue_share: 1.0,
            key_weights: Default::default(),
        }
    }

    const PLAIN: ReasoningMode = ReasoningMode::Forced {
        text: false,
        visual: false,
    };
    const TEXT: ReasoningMode = ReasoningMode::Forced {
        text: true,
        visual: false,
    };
    const VISUAL: ReasoningMode = ReasoningMode::Forced {
        text: false,
        visual: true,
    };
    const BOTH: ReasoningMode = ReasoningMode::Forced {
        text: true,
        visual: true,
    };

    impl Harness {
        async fn until_depth(&self, n: usize) {
            for _ in 0..5000 {
                if self.scheduler.depth() == n {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
            panic!("the queue never held {n} jobs");
        }

        /// Blocks the executor on a session creation, queues `modes` as one
        /// step each behind it, then lets it go: the steps form one batch.
        async fn one_batch(
            &self,
            modes: &[ReasoningMode],
        ) -> Vec<tokio::task::JoinHandle<Result<StepResult, EngineError>>> {
            let s = Arc::clone(&self.scheduler);
            let creating = tokio::spawn(async move { s.new_episode("gate".into(), 0).await });
            self.until_logged("new_episode").await;
            let steps = self.submit(modes);
            self.until_depth(modes.len()).await;
            self.episode_gate.send(()).unwrap();
            creating.await.unwrap().unwrap();
            steps
        }

        fn submit(
            &self,
            modes: &[ReasoningMode],
        ) -> Vec<tokio::task::JoinHandle<Result<StepResult, EngineError>>> {
            let rows: Vec<(String, ReasoningMode)> = modes
                .iter()
                .enumerate()
                .map(|(i, &m)| (format!("row {i}"), m))
                .collect();
            self.submit_as(&Tenant::anonymous(), &rows)
        }

        /// Steps of `tenant`, each `(task, mode)`, queued in order.
        fn submit_as(
            &self,
            tenant: &Tenant,
            rows: &[(String, ReasoningMode)],
        ) -> Vec<tokio::task::JoinHandle<Result<StepResult, EngineError>>> {
            rows.iter()
                .enumerate()
                .map(|(i, (task, mode))| {
                    let s = Arc::clone(&self.scheduler);
                    let o = observation(i);
                    let (tenant, task, mode) = (tenant.clone(), task.clone(), *mode);
                    tokio::spawn(async move {
                        let e: BoxedEpisode = Box::new(FakeEpisode { task, step: 0 });
                        s.step(tenant, e, o, mode, false, None).await
                    })
                })
                .collect()
        }

        /// The stage calls so far (session creations and tokens left out).
        fn log(&self) -> Vec<String> {
            self.full_log()
                .into_iter()
                .filter(|l| l != "token")
                .collect()
        }

        /// The stage calls so far, tokens too.
        fn full_log(&self) -> Vec<String> {
            let log = self.log.lock().unwrap();
            log.iter()
                .filter(|l| *l != "new_episode" && !l.starts_with("tasks:"))
                .cloned()
                .collect()
        }

        async fn until_logged(&self, entry: &str) {
            for _ in 0..5000 {
                if self.log.lock().unwrap().iter().any(|l| l == entry) {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
            panic!("`{entry}` never happened");
        }
    }

    fn observation(variant: usize) -> PreparedObservation {
        let tiny = adawam_models::presets::tiny();
        adawam_models::observation::prepare(
            &tiny,
            &Observation::synthetic(&tiny.observation, variant),
        )
        .unwrap()
    }

    async fn chunks(
        steps: Vec<tokio::task::JoinHandle<Result<StepResult, EngineError>>>,
    ) -> Vec<Result<ActionChunk, EngineError>> {
        results(steps).await.0
    }

    /// The chunks, and whether each skipped its dream.
    async fn results(
        steps: Vec<tokio::task::JoinHandle<Result<StepResult, EngineError>>>,
    ) -> (Vec<Result<ActionChunk, EngineError>>, Vec<bool>) {
        let (mut out, mut skipped) = (Vec::new(), Vec::new());
        for s in steps {
            let r = s.await.unwrap();
            skipped.push(r.as_ref().is_ok_and(|r| r.visual_skipped));
            out.push(r.map(|r| r.output.chunk));
        }
        (out, skipped)
    }

    #[tokio::test]
    async fn action_only_rows_are_answered_before_the_text_stage_and_the_dream() {
        let h = harness(config(), 3);
        h.dream_gate.send(()).unwrap();
        let steps = h.one_batch(&[PLAIN, TEXT, VISUAL, BOTH]).await;
        let got = chunks(steps).await;
        assert_eq!(
            h.log(),
            [
                "perceive:4",
                "act:1",     // the plain row, before any other stage
                "reason:2",  // the two <TR> rows in one decode
                "act:1",     // the <TR>-only row
                "imagine:2", // the two <VR> rows in one pass
                "advance",
                "advance",
                "advance",
                "act:2",
            ]
        );
        let sub: Vec<String> = got.iter().map(|c| c.clone().unwrap().subtask).collect();
        assert_eq!(
            sub,
            ["row 0", "row 1 (reasoned)", "row 2", "row 3 (reasoned)"]
        );
        let visual: Vec<bool> = got
            .iter()
            .map(|c| c.clone().unwrap().router.visual)
            .collect();
        assert_eq!(visual, [false, false, true, true]);
    }

    #[tokio::test]
    async fn the_models_own_work_around_its_modules_is_counted_as_staging() {
        // The fake reports no module time, so what its perceive and act
        // calls took is all staging: at least their busy waits, at most the
        // step's whole round trip.
        let busy = Duration::from_millis(3);
        let h = build_harness(config(), 1, 1, false, busy, None);
        let sent = Instant::now();
        let steps = h.one_batch(&[PLAIN, PLAIN]).await;
        for s in steps {
            let r = s.await.unwrap().unwrap();
            assert!(r.staging >= busy * 2, "staging {:?}", r.staging);
            assert!(r.queue + r.staging <= sent.elapsed());
            assert_eq!(r.output.chunk.timings.total(), Duration::ZERO);
        }
    }

    #[tokio::test]
    async fn a_dream_yields_to_action_only_rows_between_its_flow_steps() {
        let h = harness(config(), 4);
        let dreaming = h.submit(&[VISUAL]);
        // The pass is stopped in its first flow step; a plain row arrives.
        h.until_logged("imagine:1").await;
        let plain = h.submit(&[PLAIN]);
        h.until_depth(1).await;
        h.dream_gate.send(()).unwrap();
        let plain = chunks(plain).await;
        let dreaming = chunks(dreaming).await;
        assert!(plain[0].is_ok() && dreaming[0].is_ok());
        assert_eq!(
            h.log(),
            [
                "perceive:1",
                "imagine:1",
                "advance",
                "perceive:1", // the plain row, between two flow steps
                "act:1",
                "advance",
                "advance",
                "advance",
                "act:1",
            ]
        );
    }

    #[tokio::test]
    async fn a_full_visual_backlog_degrades_the_rows_past_it() {
        let h = harness(
            SchedulerConfig {
                visual_backlog: 1,
                ..config()
            },
            1,
        );
        h.dream_gate.send(()).unwrap();
        let (got, skipped) = results(h.one_batch(&[VISUAL, VISUAL, VISUAL]).await).await;
        assert_eq!(
            h.log(),
            ["perceive:3", "act:2", "imagine:1", "advance", "act:1"]
        );
        let visual: Vec<bool> = got
            .iter()
            .map(|c| c.clone().unwrap().router.visual)
            .collect();
        assert_eq!(
            visual,
            [true, false, false],
            "degraded rows report the applied bit"
        );
        assert_eq!(
            skipped,
            [false, true, true],
            "and that the dream was skipped"
        );
    }

    #[tokio::test]
    async fn a_full_visual_backlog_refuses_the_rows_past_it_when_asked() {
        let h = harness(
            SchedulerConfig {
                visual_backlog: 1,
                visual_overload: Overload::Refuse,
                ..config()
            },
            1,
        );
        h.dream_gate.send(()).unwrap();
        let got = chunks(h.one_batch(&[VISUAL, VISUAL, PLAIN]).await).await;
        assert!(got[0].as_ref().is_ok_and(|c| c.router.visual));
        assert_eq!(got[1], Err(EngineError::VisualBacklogFull(1)));
        assert_eq!(
            got[1].as_ref().unwrap_err().code_name(),
            "RESOURCE_EXHAUSTED"
        );
        assert!(got[2].is_ok());
        assert_eq!(
            h.log(),
            ["perceive:3", "act:1", "imagine:1", "advance", "act:1"]
        );
    }

    #[tokio::test]
    async fn a_panicking_model_marks_the_executor_dead_and_refuses_new_work() {
        let h = harness(config(), 1);
        assert_eq!(h.scheduler.died(), None);
        let boom: BoxedEpisode = Box::new(FakeEpisode {
            task: "boom".into(),
            step: 0,
        });
        let first = h
            .scheduler
            .step(
                Tenant::anonymous(),
                boom,
                observation(0),
                PLAIN,
                false,
                None,
            )
            .await;
        assert!(
            first.is_err(),
            "the step in flight gets an error, not a hang"
        );
        for _ in 0..5000 {
            if h.scheduler.died().is_some() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        assert!(h.scheduler.died().unwrap().contains("boom"));
        let later = chunks(h.submit(&[PLAIN])).await;
        match &later[0] {
            Err(EngineError::Internal(m)) => assert!(m.contains("executor died"), "{m}"),
            other => panic!("{other:?}"),
        }
    }

    fn rows(prefix: &str, n: usize) -> Vec<(String, ReasoningMode)> {
        (0..n).map(|i| (format!("{prefix}{i}"), PLAIN)).collect()
    }

    impl Harness {
        /// Queues `n` plain steps of each key in order behind the gate, lets
        /// them go, and returns each stage-1 batch's tasks.
        async fn batches_of(&self, keys: &[(&Tenant, &str, usize)]) -> Vec<String> {
            let s = Arc::clone(&self.scheduler);
            let creating = tokio::spawn(async move { s.new_episode("gate".into(), 0).await });
            self.until_logged("new_episode").await;
            let (mut steps, mut queued) = (Vec::new(), 0);
            for (tenant, prefix, n) in keys {
                steps.extend(self.submit_as(tenant, &rows(prefix, *n)));
                queued += n;
                self.until_depth(queued).await;
            }
            self.episode_gate.send(()).unwrap();
            creating.await.unwrap().unwrap();
            assert!(chunks(steps).await.iter().all(|c| c.is_ok()));
            let log = self.log.lock().unwrap();
            log.iter()
                .filter_map(|l| l.strip_prefix("tasks:").map(str::to_string))
                .collect()
        }
    }

    #[tokio::test]
    async fn batches_take_one_step_of_each_key_in_turn() {
        let h = harness(
            SchedulerConfig {
                max_batch: 4,
                ..config()
            },
            1,
        );
        let (a, b) = (Tenant::named("lab-a"), Tenant::named("lab-b"));
        // Behind the gate: six steps of one key, then two of another.
        let batches = h.batches_of(&[(&a, "a", 6), (&b, "b", 2)]).await;
        assert_eq!(batches, ["a0,b0,a1,b1", "a2,a3,a4,a5"]);
    }

    #[tokio::test]
    async fn one_key_cannot_fill_the_queue() {
        let h = harness(
            SchedulerConfig {
                queue_capacity: 8,
                key_queue_share: 0.5,
                ..config()
            },
            1,
        );
        let (a, b) = (Tenant::named("lab-a"), Tenant::named("lab-b"));
        let s = Arc::clone(&h.scheduler);
        let creating = tokio::spawn(async move { s.new_episode("gate".into(), 0).await });
        h.until_logged("new_episode").await;
        let first = h.submit_as(&a, &rows("a", 4));
        h.until_depth(4).await;
        // The key holds its share (4 of 8): its next step is refused at once,
        // another key's is queued, and keyless requests are not bounded.
        assert_eq!(
            h.scheduler.check_room(&a),
            Err(EngineError::KeyQueueFull {
                tenant: "lab-a".into(),
                max: 4
            })
        );
        let fifth = chunks(h.submit_as(&a, &rows("a-extra", 1))).await;
        assert!(matches!(
            fifth[0],
            Err(EngineError::KeyQueueFull { max: 4, .. })
        ));
        assert_eq!(
            fifth[0].as_ref().unwrap_err().code_name(),
            "RESOURCE_EXHAUSTED"
        );
        assert!(h.scheduler.check_room(&b).is_ok());
        let other = h.submit_as(&b, &rows("b", 2));
        let keyless = h.submit(&[PLAIN, PLAIN]);
        h.until_depth(8).await;
        // The whole queue is full now, for every key.
        assert_eq!(
            h.scheduler.check_room(&Tenant::anonymous()),
            Err(EngineError::QueueFull(8))
        );
        h.episode_gate.send(()).unwrap();
        creating.await.unwrap().unwrap();
        for c in [
            chunks(first).await,
            chunks(other).await,
            chunks(keyless).await,
        ]
        .concat()
        {
            assert!(c.is_ok(), "{c:?}");
        }
        // Served and released: the key may queue again.
        assert!(h.scheduler.check_room(&a).is_ok());
    }

    #[tokio::test]
    async fn text_rows_of_several_batches_decode_together() {
        let h = harness(
            SchedulerConfig {
                max_batch: 2,
                ..config()
            },
            1,
        );
        let got = chunks(h.one_batch(&[TEXT, PLAIN, TEXT, PLAIN]).await).await;
        // Two stage-1 batches answer their plain rows; the <TR> rows wait
        // while requests are queued, then share one decode.
        assert_eq!(
            h.log(),
            [
                "perceive:2",
                "act:1",
                "perceive:2",
                "act:1",
                "reason:2",
                "act:2"
            ]
        );
        let sub: Vec<String> = got.iter().map(|c| c.clone().unwrap().subtask).collect();
        assert_eq!(
            sub,
            ["row 0 (reasoned)", "row 1", "row 2 (reasoned)", "row 3"]
        );
    }

    #[tokio::test]
    async fn text_rows_join_a_decode_between_tokens_and_action_only_rows_never_wait_for_it() {
        // Subtasks of 3 tokens; the first token waits until two more steps
        // are queued: one action-only, one <TR>.
        let h = harness_with_tokens(config(), 1, 3, true);
        let first = h.submit_as(&Tenant::anonymous(), &[("a".into(), TEXT)]);
        h.until_logged("reason:1").await;
        let later = h.submit_as(
            &Tenant::anonymous(),
            &[("b".into(), PLAIN), ("c".into(), TEXT)],
        );
        h.until_depth(2).await;
        h.token_gate.send(()).unwrap();
        let got = [chunks(first).await, chunks(later).await].concat();
        assert_eq!(
            h.full_log(),
            [
                "perceive:1",
                "reason:1",
                "token",
                // Between a's first and second token: b is answered, c joins.
                "perceive:2",
                "act:1",
                "join:1",
                "token",
                "token",
                // a leaves with its third token; c goes on without it.
                "act:1",
                "token",
                "act:1",
            ]
        );
        let sub: Vec<String> = got.iter().map(|c| c.clone().unwrap().subtask).collect();
        assert_eq!(sub, ["a (reasoned)", "b", "c (reasoned)"]);
    }

    #[tokio::test]
    async fn a_decode_holds_at_most_max_batch_rows_and_the_rest_wait_their_turn() {
        let h = harness_with_tokens(
            SchedulerConfig {
                max_batch: 2,
                ..config()
            },
            1,
            2,
            true,
        );
        // Both queued before the executor looks (it waits on a session
        // creation meanwhile), so they form one batch.
        let first = h.one_batch(&[TEXT, TEXT]).await;
        h.until_logged("reason:2").await;
        let later = h.submit_as(&Tenant::anonymous(), &[("c".into(), TEXT)]);
        h.until_depth(1).await;
        h.token_gate.send(()).unwrap();
        let got = [chunks(first).await, chunks(later).await].concat();
        assert!(got.iter().all(|c| c.is_ok()));
        // c is perceived between tokens but joins only when a and b have left.
        assert_eq!(
            h.full_log(),
            [
                "perceive:2",
                "reason:2",
                "token",
                "perceive:1",
                "token",
                "act:2",
                "reason:1",
                "token",
                "token",
                "act:1"
            ]
        );
    }

    #[tokio::test]
    async fn a_decode_holds_at_most_the_models_own_row_limit() {
        // max_batch allows 32 rows; the model's KV cache holds 2.
        let h = build_harness(config(), 1, 2, true, Duration::ZERO, Some(2));
        let first = h.one_batch(&[TEXT, TEXT, TEXT]).await;
        h.until_logged("reason:2").await;
        h.token_gate.send(()).unwrap();
        let got = chunks(first).await;
        assert!(got.iter().all(|c| c.is_ok()));
        // The third row decodes once the first two have left.
        assert_eq!(
            h.full_log(),
            [
                "perceive:3",
                "reason:2",
                "token",
                "token",
                "act:2",
                "reason:1",
                "token",
                "token",
                "act:1"
            ]
        );
    }

    #[tokio::test]
    async fn a_full_text_backlog_skips_the_text_stage_or_refuses() {
        for policy in [Overload::Degrade, Overload::Refuse] {
            let h = harness(
                SchedulerConfig {
                    text_backlog: 1,
                    text_overload: policy,
                    ..config()
                },
                1,
            );
            let steps = h.one_batch(&[TEXT, TEXT]).await;
            let mut results = Vec::new();
            for s in steps {
                results.push(s.await.unwrap());
            }
            let first = results[0].as_ref().unwrap();
            assert!(first.output.chunk.router.text && !first.text_skipped);
            assert_eq!(first.output.chunk.subtask, "row 0 (reasoned)");
            match policy {
                Overload::Degrade => {
                    let second = results[1].as_ref().unwrap();
                    assert!(!second.output.chunk.router.text && second.text_skipped);
                    assert_eq!(second.output.chunk.subtask, "row 1", "the subtask in force");
                    assert_eq!(h.log(), ["perceive:2", "act:1", "reason:1", "act:1"]);
                }
                Overload::Refuse => {
                    assert_eq!(
                        results[1].as_ref().unwrap_err(),
                        &EngineError::TextBacklogFull(1)
                    );
                    assert_eq!(h.log(), ["perceive:2", "reason:1", "act:1"]);
                }
            }
        }
    }

    #[tokio::test]
    async fn a_key_of_weight_two_gets_two_steps_per_turn() {
        let (a, b) = (Tenant::named("lab-a"), Tenant::named("lab-b"));
        let h = harness(
            SchedulerConfig {
                max_batch: 6,
                key_weights: Arc::new(HashMap::from([(a.clone(), 2)])),
                ..config()
            },
            1,
        );
        let batches = h.batches_of(&[(&a, "a", 6), (&b, "b", 3)]).await;
        assert_eq!(batches, ["a0,a1,b0,a2,a3,b1", "a4,a5,b2"]);
    }
}
