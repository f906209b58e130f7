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
//!    [`AdaWam::perceive`] on them together (visual encoder, router, text
//!    reasoner for the `<TR>` rows). The rows whose `<VR>` did not fire go
//!    straight to [`AdaWam::act`] and are answered; they never wait for a
//!    VideoDiT pass. The `<VR>` rows join the *visual queue*.
//! 2. **Visual reasoning.** The visual queue is run as one batch — the
//!    VideoDiT pass, then [`AdaWam::act`] with foresight — when no new
//!    request is waiting, when it holds `max_batch` rows, or when its oldest
//!    row has waited `video_max_wait`. So `<VR>` rows from several stage-1
//!    batches share one VideoDiT call, action-only rows get priority, and the
//!    bound keeps visual rows from starving under load.
//! 3. **Preemption.** The VideoDiT pass runs one flow step at a time
//!    ([`AdaWam::imagine_begin`], [`AdaWam::imagine_advance`],
//!    [`AdaWam::imagine_finish`]). Between two steps, requests that arrived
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
//! Admission is `try_send` on the bounded queue: past `queue_capacity` a
//! request gets [`ServeError::QueueFull`] at once. A request whose deadline
//! has passed, or whose client went away (its reply channel is closed), is
//! dropped before each stage instead of being computed.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use adawam_models::{
    AdaWam, EpisodeState, Foresight, Perception, PreparedObservation, ReasoningMode, StepOutput,
    StepRequest,
};
use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};
use tokio::sync::oneshot;

use crate::error::ServeError;
use crate::metrics as m;

/// Batching limits.
#[derive(Debug, Clone, Copy)]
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
    /// How much fast-path time a VideoDiT pass may give away, as a multiple
    /// of its own compute time: a dream takes at most about `1 + share`
    /// times its compute, and action-only rows wait for it only past that.
    pub video_yield_share: f64,
}

/// A finished step.
#[derive(Debug)]
pub struct StepResult {
    /// The chunk and the next episode state.
    pub output: StepOutput,
    /// Time from admission to the start of the first stage.
    pub queue: Duration,
}

struct StepJob {
    episode: EpisodeState,
    observation: PreparedObservation,
    mode: ReasoningMode,
    return_dreams: bool,
    deadline: Option<Instant>,
    admitted: Instant,
    reply: oneshot::Sender<Result<StepResult, ServeError>>,
    span: tracing::Span,
}

/// A stage-1 row waiting for visual reasoning.
struct VisualRow {
    perception: Perception,
    job: StepMeta,
}

/// What a job needs after stage 1.
struct StepMeta {
    deadline: Option<Instant>,
    admitted: Instant,
    queue: Duration,
    reply: oneshot::Sender<Result<StepResult, ServeError>>,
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
                let _ = self.reply.send(Err(ServeError::DeadlineExceeded(ms)));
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
        reply: oneshot::Sender<Result<EpisodeState, ServeError>>,
    },
    RestoreEpisode {
        snapshot: Vec<u8>,
        reply: oneshot::Sender<Result<EpisodeState, ServeError>>,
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
    pub fn start(model: AdaWam, cfg: SchedulerConfig) -> std::io::Result<(Scheduler, Executor)> {
        let (tx, rx) = crossbeam_channel::bounded(cfg.queue_capacity.max(1));
        let depth = Arc::new(AtomicUsize::new(0));
        let d = Arc::clone(&depth);
        let thread = std::thread::Builder::new()
            .name("adawam-executor".into())
            .spawn(move || ExecutorLoop::new(model, rx, cfg, d).run())?;
        Ok((
            Scheduler {
                tx,
                depth,
                capacity: cfg.queue_capacity,
            },
            Executor {
                thread: Some(thread),
            },
        ))
    }

    /// Requests waiting in the queue.
    pub fn depth(&self) -> usize {
        self.depth.load(Ordering::Relaxed)
    }

    /// Refuses at once when the queue is full, so that a request that would
    /// be refused costs no decoding: under overload, refusals stay cheap
    /// and the admitted requests keep the CPU. (Advisory: the queue itself
    /// is the bound; a request admitted here may still be refused there.)
    pub fn check_room(&self) -> Result<(), ServeError> {
        if self.tx.is_full() {
            return Err(ServeError::QueueFull(self.capacity));
        }
        Ok(())
    }

    fn submit(&self, job: Job) -> Result<(), ServeError> {
        self.depth.fetch_add(1, Ordering::Relaxed);
        match self.tx.try_send(job) {
            Ok(()) => {
                metrics::gauge!(m::QUEUE_DEPTH).set(self.depth() as f64);
                Ok(())
            }
            Err(e) => {
                self.depth.fetch_sub(1, Ordering::Relaxed);
                Err(match e {
                    TrySendError::Full(_) => ServeError::QueueFull(self.capacity),
                    TrySendError::Disconnected(_) => ServeError::ShuttingDown,
                })
            }
        }
    }

    /// Runs one step. Returns when its chunk is ready, its deadline passes, or
    /// the queue refuses it. Dropping the future (client gone) drops the work.
    pub async fn step(
        &self,
        episode: EpisodeState,
        observation: PreparedObservation,
        mode: ReasoningMode,
        return_dreams: bool,
        deadline: Option<Instant>,
    ) -> Result<StepResult, ServeError> {
        let (reply, rx) = oneshot::channel();
        let admitted = Instant::now();
        self.submit(Job::Step(Box::new(StepJob {
            episode,
            observation,
            mode,
            return_dreams,
            deadline,
            admitted,
            reply,
            span: tracing::Span::current(),
        })))?;
        let wait = async { rx.await.unwrap_or(Err(ServeError::ShuttingDown)) };
        match deadline {
            Some(d) => match tokio::time::timeout_at(d.into(), wait).await {
                Ok(r) => r,
                Err(_) => Err(ServeError::DeadlineExceeded(
                    admitted.elapsed().as_millis() as u64
                )),
            },
            None => wait.await,
        }
    }

    /// Asks the executor to finish the queued work and exit.
    pub fn close(&self) {
        let _ = self.tx.send_timeout(Job::Shutdown, Duration::from_secs(5));
    }

    /// Starts an episode (embeds the task on the executor).
    pub async fn new_episode(&self, task: String, seed: u64) -> Result<EpisodeState, ServeError> {
        let (reply, rx) = oneshot::channel();
        self.submit(Job::NewEpisode { task, seed, reply })?;
        rx.await.unwrap_or(Err(ServeError::ShuttingDown))
    }

    /// Restores an episode from its snapshot onto the model's device.
    pub async fn restore_episode(&self, snapshot: Vec<u8>) -> Result<EpisodeState, ServeError> {
        let (reply, rx) = oneshot::channel();
        self.submit(Job::RestoreEpisode { snapshot, reply })?;
        rx.await.unwrap_or(Err(ServeError::ShuttingDown))
    }
}

struct ExecutorLoop {
    model: AdaWam,
    rx: Receiver<Job>,
    cfg: SchedulerConfig,
    depth: Arc<AtomicUsize>,
    visual: Vec<VisualRow>,
    visual_since: Option<Instant>,
    /// Rows of the last fast-path batch (0 before the first): more than one
    /// means sessions are arriving together, so the next batch waits
    /// `max_wait` for company.
    last_batch: usize,
    closing: bool,
}

fn record_stage(stage: &'static str, rows: usize) {
    metrics::histogram!(m::BATCH_SIZE, "stage" => stage).record(rows as f64);
}

fn record_module(module: &'static str, d: Duration, rows: usize) {
    metrics::histogram!(m::MODULE_SECONDS, "module" => module).record(d.as_secs_f64());
    metrics::counter!(m::MODULE_SAMPLES, "module" => module).increment(rows as u64);
}

impl ExecutorLoop {
    fn new(
        model: AdaWam,
        rx: Receiver<Job>,
        cfg: SchedulerConfig,
        depth: Arc<AtomicUsize>,
    ) -> Self {
        ExecutorLoop {
            model,
            rx,
            cfg,
            depth,
            visual: Vec::new(),
            visual_since: None,
            last_batch: 0,
            closing: false,
        }
    }

    fn dequeued(&self) {
        let d = self.depth.fetch_sub(1, Ordering::Relaxed).saturating_sub(1);
        metrics::gauge!(m::QUEUE_DEPTH).set(d as f64);
    }

    fn run(mut self) {
        loop {
            // Block for work only when no visual rows wait.
            let first = if self.visual.is_empty() {
                match self.recv_by(None) {
                    Some(j) => Some(j),
                    None => break, // every handle dropped and the queue drained
                }
            } else {
                self.rx.try_recv().ok()
            };
            if let Some(first) = first {
                self.dequeued();
                let batch = self.gather(first);
                self.fast_path(batch);
            }
            if self.visual_due() {
                self.visual_path();
            }
            if self.closing {
                break;
            }
        }
        // Drain: any visual rows left are computed before exiting.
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

    /// The first job plus whatever is queued, up to `max_batch` steps; when
    /// the last batch had more than one row, also whatever arrives within
    /// `max_wait`.
    fn gather(&mut self, first: Job) -> Vec<StepJob> {
        let mut steps = Vec::with_capacity(self.cfg.max_batch);
        self.accept(first, &mut steps);
        // Only a step waits for company; a session being created does not.
        let wait = if self.last_batch > 1 && !steps.is_empty() {
            self.cfg.max_wait
        } else {
            Duration::ZERO
        };
        let until = Instant::now() + wait;
        while steps.len() < self.cfg.max_batch {
            match self.recv_by(Some(until)) {
                Some(j) => {
                    self.dequeued();
                    self.accept(j, &mut steps);
                }
                None => break,
            }
        }
        if !steps.is_empty() {
            self.last_batch = steps.len();
        }
        steps
    }

    fn accept(&mut self, job: Job, steps: &mut Vec<StepJob>) {
        match job {
            Job::Step(s) => steps.push(*s),
            Job::NewEpisode { task, seed, reply } => {
                let r = self
                    .model
                    .new_episode(&task, seed)
                    .map_err(ServeError::from);
                let _ = reply.send(r);
            }
            Job::RestoreEpisode { snapshot, reply } => {
                // A snapshot this model cannot continue is a deployment
                // problem (another model version wrote it), not the client's.
                let r = self
                    .model
                    .restore_episode(&snapshot)
                    .map_err(|e| ServeError::Internal(format!("restoring a stored session: {e}")));
                let _ = reply.send(r);
            }
            Job::Shutdown => self.closing = true,
        }
    }

    fn visual_due(&self) -> bool {
        match self.visual_since {
            None => false,
            Some(since) => {
                self.rx.is_empty()
                    || self.visual.len() >= self.cfg.max_batch
                    || since.elapsed() >= self.cfg.video_max_wait
            }
        }
    }

    fn fast_path(&mut self, jobs: Vec<StepJob>) {
        let start = Instant::now();
        let mut live = Vec::with_capacity(jobs.len());
        let mut inputs = Vec::with_capacity(jobs.len());
        for j in jobs {
            let meta = StepMeta {
                deadline: j.deadline,
                admitted: j.admitted,
                queue: start.saturating_duration_since(j.admitted),
                reply: j.reply,
                span: j.span,
            };
            if let Some(meta) = meta.still_wanted() {
                live.push(meta);
                inputs.push((j.episode, j.observation, j.mode, j.return_dreams));
            }
        }
        if live.is_empty() {
            return;
        }
        let requests: Vec<StepRequest<'_>> = inputs
            .iter()
            .map(|(e, o, mode, dreams)| StepRequest {
                episode: e,
                observation: o,
                mode: *mode,
                return_dreams: *dreams,
            })
            .collect();
        record_stage("perceive", requests.len());
        let perceptions = match self.model.perceive(&requests) {
            Ok(p) => p,
            Err(e) => return fail_all(live, e.into()),
        };
        drop(requests);
        if let Some(p) = perceptions.first() {
            let t = p.timings();
            record_module("encoder", t.encoder, perceptions.len());
            record_module("router", t.router, perceptions.len());
        }
        let text_rows = perceptions.iter().filter(|p| p.router().text).count();
        if text_rows > 0 {
            if let Some(p) = perceptions.iter().find(|p| p.router().text) {
                record_module("text_reasoner", p.timings().text_reasoner, text_rows);
            }
            metrics::counter!(m::ROUTER_FIRES, "bit" => "text").increment(text_rows as u64);
        }
        let mut plain = Vec::new();
        let mut plain_meta = Vec::new();
        for (p, meta) in perceptions.into_iter().zip(live) {
            if p.wants_foresight() {
                self.visual_since.get_or_insert_with(Instant::now);
                self.visual.push(VisualRow {
                    perception: p,
                    job: meta,
                });
            } else {
                plain.push((p, None));
                plain_meta.push(meta);
            }
        }
        self.act_and_reply(plain, plain_meta);
    }

    fn visual_path(&mut self) {
        let take = self.visual.len().min(self.cfg.max_batch);
        let rows: Vec<VisualRow> = self.visual.drain(..take).collect();
        self.visual_since = if self.visual.is_empty() {
            None
        } else {
            Some(Instant::now())
        };
        let mut perceptions = Vec::with_capacity(rows.len());
        let mut metas = Vec::with_capacity(rows.len());
        for r in rows {
            if let Some(meta) = r.job.still_wanted() {
                perceptions.push(r.perception);
                metas.push(meta);
            }
        }
        if perceptions.is_empty() {
            return;
        }
        record_stage("imagine", perceptions.len());
        metrics::counter!(m::ROUTER_FIRES, "bit" => "visual").increment(perceptions.len() as u64);
        let foresight: Vec<Foresight> = match self.imagine_preemptibly(&perceptions) {
            Ok(f) => f,
            Err(e) => return fail_all(metas, e.into()),
        };
        if let Some(f) = foresight.first() {
            record_module("video_dit", f.time(), foresight.len());
        }
        let rows = perceptions
            .into_iter()
            .zip(foresight.into_iter().map(Some))
            .collect();
        self.act_and_reply(rows, metas);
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
        rows: &[Perception],
    ) -> Result<Vec<Foresight>, adawam_models::ModelError> {
        let refs: Vec<&Perception> = rows.iter().collect();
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
            if let Ok(job) = self.rx.try_recv() {
                let t = Instant::now();
                self.dequeued();
                let batch = self.gather(job);
                self.fast_path(batch);
                yielded += t.elapsed();
                metrics::counter!(m::PREEMPTIONS).increment(1);
            }
        }
        self.model.imagine_finish(pass, &refs)
    }

    fn act_and_reply(&self, rows: Vec<(Perception, Option<Foresight>)>, metas: Vec<StepMeta>) {
        if rows.is_empty() {
            return;
        }
        record_stage("act", rows.len());
        let n = rows.len();
        let outputs = match self.model.act(rows) {
            Ok(o) => o,
            Err(e) => return fail_all(metas, e.into()),
        };
        if let Some(o) = outputs.first() {
            record_module("action_dit", o.chunk.timings.action_dit, n);
        }
        metrics::counter!(m::CHUNKS).increment(n as u64);
        for (output, meta) in outputs.into_iter().zip(metas) {
            let _enter = meta.span.enter();
            tracing::debug!(
                step = output.chunk.step,
                text = output.chunk.router.text,
                visual = output.chunk.router.visual,
                "chunk ready"
            );
            metrics::histogram!(m::QUEUE_SECONDS).record(meta.queue.as_secs_f64());
            let _ = meta.reply.send(Ok(StepResult {
                output,
                queue: meta.queue,
            }));
        }
    }
}

fn fail_all(metas: Vec<StepMeta>, e: ServeError) {
    tracing::error!(error = %e, rows = metas.len(), "stage failed");
    for meta in metas {
        let _ = meta.reply.send(Err(e.clone()));
    }
}
