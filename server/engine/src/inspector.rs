//! The live session inspector's state: a bounded ring of recent steps per
//! session, and a bounded event channel that pages subscribe to.
//!
//! Each session that the inspector sees gets a [`SessionTrace`], kept in
//! the session itself (so it goes when the session goes). After every
//! committed step the core pushes one [`StepRecord`]: the router's
//! probabilities and bits, the subtask, the actions, queue and compute per
//! module, and, on sampled steps, the camera frames that came in and the
//! dream frames the VideoDiT decoded. The ring holds the last
//! [`InspectorConfig::steps`] records; a page that subscribes gets the ring
//! and then each new record through a `tokio::sync::broadcast` channel of
//! [`InspectorConfig::events`] slots. A page that falls behind loses the
//! oldest events (counted in `adawam_inspector_events_dropped_total`), so
//! a slow or vanished page never holds more than that buffer.
//!
//! Sampling: every `dream_every`-th `<VR>` chunk of a session has its dream
//! frames decoded for the inspector (always, for a session that asked for
//! dreams), with the camera frames of that step and of the steps after it,
//! one per dreamed future, so that the page can put what was dreamed beside
//! what came. The rest of the steps carry no images.
//!
//! With the inspector off (`--no-inspector`) the core holds no
//! [`Inspector`], sessions carry no trace and no step pays for any of it.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use base64::Engine as _;
use serde::Serialize;
use tokio::sync::broadcast;

use adawam_models::RouterDecision;

use crate::metrics as m;
use crate::response::{ChunkView, DreamPng};

/// Inspector limits (`--inspector-*` flags).
#[derive(Debug, Clone, PartialEq)]
pub struct InspectorConfig {
    /// Recent steps kept per session.
    pub steps: usize,
    /// Events buffered per session for pages that have not read them yet.
    pub events: usize,
    /// Dream frames of every this-many-th `<VR>` chunk are decoded for the
    /// inspector (0: only for sessions that ask for dreams).
    pub dream_every: u64,
    /// Sampled dreams per session whose frames (and the camera frames
    /// around them) the ring keeps; older records keep their numbers only.
    pub frames: usize,
}

impl Default for InspectorConfig {
    fn default() -> Self {
        InspectorConfig {
            steps: 128,
            events: 64,
            dream_every: 10,
            frames: 4,
        }
    }
}

/// One image of a record: a camera frame that came in, or a dream frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Frame {
    /// Camera name.
    pub camera: String,
    /// For a dream frame, its 1-based future offset; absent for a camera frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub future: Option<usize>,
    /// The PNG, as a `data:` URL the page can show as it is.
    #[serde(serialize_with = "png_data_url")]
    pub png: Vec<u8>,
}

impl Frame {
    fn new(camera: String, future: Option<usize>, mut png: Vec<u8>) -> Frame {
        // An encoder's buffer grows by doubling: the ring keeps only the bytes.
        png.shrink_to_fit();
        Frame {
            camera,
            future,
            png,
        }
    }
}

fn png_data_url<S: serde::Serializer>(png: &[u8], s: S) -> Result<S::Ok, S::Error> {
    let mut url = String::from("data:image/png;base64,");
    base64::engine::general_purpose::STANDARD.encode_string(png, &mut url);
    s.serialize_str(&url)
}

/// Compute of one step, ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepTimes {
    /// Wait in the scheduler queue.
    pub queue: f64,
    /// Visual encoder.
    pub encoder: f64,
    /// Router.
    pub router: f64,
    /// Text reasoner.
    pub text_reasoner: f64,
    /// VideoDiT.
    pub video_dit: f64,
    /// ActionDiT.
    pub action_dit: f64,
    /// The staged model's own work around its modules.
    pub staging: f64,
    /// The whole step inside the server, from admission to commit.
    pub total: f64,
}

/// One committed step, as the inspector shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRecord {
    /// Step index within the episode.
    pub step: u64,
    /// When it was committed, ms since the Unix epoch.
    pub unix_ms: u64,
    /// The router's probabilities and the bits as applied (in the JSON:
    /// `text_prob`, `visual_prob`, `text`, `visual`).
    #[serde(flatten)]
    pub router: RouterDecision,
    /// `<VR>` fired but the visual backlog was full (degraded).
    pub visual_skipped: bool,
    /// `<TR>` fired but the text backlog was full (degraded).
    pub text_skipped: bool,
    /// The subtask in force after the step.
    pub subtask: String,
    /// True when the subtask differs from the one before the step.
    pub subtask_changed: bool,
    /// H.
    pub horizon: usize,
    /// A.
    pub action_dim: usize,
    /// H x A actions, row-major.
    pub actions: Vec<f32>,
    /// Queue and compute, ms.
    pub ms: StepTimes,
    /// Camera frames that came in with this step (sampled steps only).
    pub cameras: Vec<Frame>,
    /// Dream frames of this step (sampled `<VR>` steps only).
    pub dreams: Vec<Frame>,
}

impl StepRecord {
    /// The record of a committed step: `chunk` is its reply, `total` the
    /// step's time in the server, `cameras` the PNG camera frames captured
    /// for it and `dreams` its dream frames (empty unless sampled).
    /// `subtask_changed` is set when it joins a ring.
    pub fn new(
        chunk: &ChunkView,
        total: Duration,
        cameras: Vec<(String, Vec<u8>)>,
        dreams: Vec<DreamPng>,
    ) -> StepRecord {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let c = &chunk.compute;
        StepRecord {
            step: chunk.step,
            unix_ms: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_millis() as u64),
            router: chunk.router,
            visual_skipped: chunk.visual_skipped,
            text_skipped: chunk.text_skipped,
            subtask: chunk.subtask.clone(),
            subtask_changed: false,
            horizon: chunk.horizon,
            action_dim: chunk.action_dim,
            actions: chunk.actions.clone(),
            ms: StepTimes {
                queue: ms(chunk.queue),
                encoder: ms(c.encoder),
                router: ms(c.router),
                text_reasoner: ms(c.text_reasoner),
                video_dit: ms(c.video_dit),
                action_dit: ms(c.action_dit),
                staging: ms(chunk.staging),
                total: ms(total),
            },
            cameras: cameras
                .into_iter()
                .map(|(camera, png)| Frame::new(camera, None, png))
                .collect(),
            dreams: dreams
                .into_iter()
                .map(|d| Frame::new(d.camera, Some(d.future), d.png))
                .collect(),
        }
    }

    /// Bytes the record holds on the heap, roughly: what the ring's memory
    /// gauge adds up.
    pub fn heap_bytes(&self) -> usize {
        let frames = |f: &[Frame]| -> usize {
            f.iter()
                .map(|f| f.png.capacity() + f.camera.capacity() + std::mem::size_of::<Frame>())
                .sum()
        };
        std::mem::size_of::<StepRecord>()
            + self.subtask.capacity()
            + self.actions.capacity() * std::mem::size_of::<f32>()
            + frames(&self.cameras)
            + frames(&self.dreams)
    }
}

/// What one step should capture for the inspector, decided before it runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Capture {
    /// Keep the camera frames that come in, whatever the step does (the
    /// steps after a sampled dream).
    pub cameras: bool,
    /// Decode the dream frames if `<VR>` fires, and keep the camera frames
    /// if it did.
    pub dreams: bool,
}

/// What a page is sent: the ring at the time it subscribed, then each new
/// record.
#[derive(Debug)]
pub struct Subscription {
    /// The ring, oldest first.
    pub steps: Vec<Arc<StepRecord>>,
    /// New records; a receiver that falls behind gets `Lagged`.
    pub events: broadcast::Receiver<Arc<StepRecord>>,
}

/// The inspector's state of one session.
#[derive(Debug)]
pub struct SessionTrace {
    steps: VecDeque<Arc<StepRecord>>,
    max_steps: usize,
    keep_frames: usize,
    bytes: usize,
    events: broadcast::Sender<Arc<StepRecord>>,
    dream_every: u64,
    /// Chunks, `<TR>` and `<VR>` fires seen.
    chunks: u64,
    text_fires: u64,
    visual_fires: u64,
    /// Camera frames still to capture after a sampled dream.
    follow: usize,
    memory: Arc<AtomicI64>,
}

impl SessionTrace {
    /// What the next step should capture; `asked` when the session asked
    /// for dreams itself.
    pub fn capture(&self, asked: bool) -> Capture {
        let sampled = asked || (self.dream_every > 0 && self.visual_fires % self.dream_every == 0);
        Capture {
            cameras: self.follow > 0,
            dreams: sampled,
        }
    }

    /// Adds a committed step: to the ring (dropping the oldest past its
    /// size) and to every subscribed page; it notes whether the subtask
    /// changed since the ring's last record.
    pub fn push(&mut self, mut record: StepRecord) {
        record.subtask_changed = self
            .steps
            .back()
            .is_some_and(|last| last.subtask != record.subtask);
        self.chunks += 1;
        self.text_fires += u64::from(record.router.text);
        self.visual_fires += u64::from(record.router.visual);
        if !record.dreams.is_empty() {
            self.follow = record
                .dreams
                .iter()
                .filter_map(|d| d.future)
                .max()
                .unwrap_or(0);
        } else {
            self.follow = self.follow.saturating_sub(1);
        }
        let dreamed = !record.dreams.is_empty();
        let record = Arc::new(record);
        self.add_bytes(record.heap_bytes() as i64);
        self.steps.push_back(Arc::clone(&record));
        while self.steps.len() > self.max_steps {
            if let Some(old) = self.steps.pop_front() {
                self.add_bytes(-(old.heap_bytes() as i64));
            }
        }
        if dreamed {
            self.drop_old_frames();
        }
        metrics::gauge!(m::INSPECTOR_BYTES).set(self.memory.load(Ordering::Relaxed) as f64);
        // No page subscribed: nothing is buffered.
        let _ = self.events.send(record);
    }

    fn add_bytes(&mut self, n: i64) {
        self.bytes = (self.bytes as i64 + n).max(0) as usize;
        self.memory.fetch_add(n, Ordering::Relaxed);
    }

    /// Only the newest `keep_frames` sampled dreams keep their images (and
    /// the camera frames after them): the records before the oldest of
    /// those lose theirs.
    fn drop_old_frames(&mut self) {
        let Some(cut) = self
            .steps
            .iter()
            .rposition(|r| !r.dreams.is_empty())
            .and_then(|newest| {
                let mut seen = 0;
                (0..=newest).rev().find(|&i| {
                    seen += usize::from(!self.steps[i].dreams.is_empty());
                    seen == self.keep_frames.max(1)
                })
            })
        else {
            return;
        };
        let mut freed = 0i64;
        for r in self.steps.iter_mut().take(cut) {
            if r.cameras.is_empty() && r.dreams.is_empty() {
                continue;
            }
            let before = r.heap_bytes() as i64;
            let bare = Arc::make_mut(r);
            bare.cameras = Vec::new();
            bare.dreams = Vec::new();
            freed += before - bare.heap_bytes() as i64;
        }
        if freed > 0 {
            self.add_bytes(-freed);
        }
    }

    /// The ring and a receiver of what comes next, with nothing lost or
    /// repeated between the two (the caller holds the session's lock).
    pub fn subscribe(&self) -> Subscription {
        Subscription {
            events: self.events.subscribe(),
            steps: self.steps.iter().cloned().collect(),
        }
    }

    /// Chunks seen, and the fraction of them that fired `<TR>` and `<VR>`.
    pub fn fire_rates(&self) -> (u64, f64, f64) {
        let per = |n: u64| {
            if self.chunks == 0 {
                0.0
            } else {
                n as f64 / self.chunks as f64
            }
        };
        (self.chunks, per(self.text_fires), per(self.visual_fires))
    }

    /// The last step's time in the server, ms.
    pub fn last_latency_ms(&self) -> Option<f64> {
        self.steps.back().map(|r| r.ms.total)
    }

    /// Bytes the ring holds.
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

impl Drop for SessionTrace {
    fn drop(&mut self) {
        self.add_bytes(-(self.bytes as i64));
        metrics::gauge!(m::INSPECTOR_BYTES).set(self.memory.load(Ordering::Relaxed) as f64);
    }
}

/// The inspector: its limits and the memory all rings hold.
#[derive(Debug)]
pub struct Inspector {
    cfg: InspectorConfig,
    memory: Arc<AtomicI64>,
    pages: Arc<AtomicI64>,
    dropped: Arc<AtomicU64>,
    started: Instant,
}

/// Counts a page following a session until dropped (with its event stream).
#[derive(Debug)]
pub struct PageGuard {
    pages: Arc<AtomicI64>,
    dropped: Arc<AtomicU64>,
}

impl PageGuard {
    /// The page fell `n` events behind its buffer: they are not delivered.
    pub fn dropped(&self, n: u64) {
        self.dropped.fetch_add(n, Ordering::Relaxed);
        metrics::counter!(m::INSPECTOR_DROPPED).increment(n);
    }
}

impl Drop for PageGuard {
    fn drop(&mut self) {
        let n = self.pages.fetch_sub(1, Ordering::Relaxed) - 1;
        metrics::gauge!(m::INSPECTOR_PAGES).set(n as f64);
    }
}

impl Inspector {
    /// An inspector with `cfg`'s limits (a ring and a buffer of at least one).
    pub fn new(mut cfg: InspectorConfig) -> Inspector {
        cfg.steps = cfg.steps.max(1);
        cfg.events = cfg.events.max(1);
        Inspector {
            cfg,
            memory: Arc::new(AtomicI64::new(0)),
            pages: Arc::new(AtomicI64::new(0)),
            dropped: Arc::new(AtomicU64::new(0)),
            started: Instant::now(),
        }
    }

    /// A page starts following a session.
    pub fn page_opened(&self) -> PageGuard {
        let n = self.pages.fetch_add(1, Ordering::Relaxed) + 1;
        metrics::gauge!(m::INSPECTOR_PAGES).set(n as f64);
        PageGuard {
            pages: Arc::clone(&self.pages),
            dropped: Arc::clone(&self.dropped),
        }
    }

    /// Pages following a session now.
    pub fn pages(&self) -> u64 {
        self.pages.load(Ordering::Relaxed).max(0) as u64
    }

    /// Events not delivered to pages that fell behind, since start-up.
    pub fn events_dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Its limits.
    pub fn config(&self) -> &InspectorConfig {
        &self.cfg
    }

    /// The trace in `slot`, made there first if the session has none yet
    /// (its first step or page here).
    pub fn trace_in<'a>(&self, slot: &'a mut Option<SessionTrace>) -> &'a mut SessionTrace {
        slot.get_or_insert_with(|| self.trace())
    }

    /// A new session's trace.
    pub fn trace(&self) -> SessionTrace {
        SessionTrace {
            steps: VecDeque::with_capacity(self.cfg.steps.min(1024)),
            max_steps: self.cfg.steps,
            keep_frames: self.cfg.frames,
            bytes: 0,
            events: broadcast::channel(self.cfg.events).0,
            dream_every: self.cfg.dream_every,
            chunks: 0,
            text_fires: 0,
            visual_fires: 0,
            follow: 0,
            memory: Arc::clone(&self.memory),
        }
    }

    /// Bytes all rings hold.
    pub fn memory_bytes(&self) -> u64 {
        self.memory.load(Ordering::Relaxed).max(0) as u64
    }

    /// How long the inspector has been up.
    pub fn uptime(&self) -> Duration {
        self.started.elapsed()
    }
}

/// One session as the inspector's list shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionSummary {
    /// Session id.
    pub session_id: String,
    /// The API key's name (the tenant).
    pub tenant: String,
    /// Reasoning mode.
    pub mode: String,
    /// Task instruction.
    pub task: String,
    /// The subtask in force.
    pub subtask: String,
    /// Next step index.
    pub step: u64,
    /// Seconds since this server first held it.
    pub age_s: f64,
    /// Seconds since its last request.
    pub idle_s: f64,
    /// The last step's time in the server, ms.
    pub last_latency_ms: Option<f64>,
    /// Chunks the inspector has seen.
    pub chunks: u64,
    /// Fraction of those chunks that fired `<TR>`.
    pub text_fire_rate: f64,
    /// Fraction that fired `<VR>`.
    pub visual_fire_rate: f64,
    /// A step is being computed now.
    pub in_flight: bool,
}

#[cfg(test)]
mod tests {
    use super::*;
    use adawam_models::ModuleTimings;

    fn chunk(step: u64, visual: bool, subtask: &str) -> ChunkView {
        ChunkView {
            session_id: "s".into(),
            step,
            horizon: 2,
            action_dim: 1,
            actions: vec![0.5, -0.5],
            router: RouterDecision {
                text_prob: 0.25,
                visual_prob: if visual { 0.75 } else { 0.1 },
                text: false,
                visual,
                input_novelty: None,
            },
            visual_skipped: false,
            text_skipped: false,
            subtask: subtask.into(),
            subtask_truncated: false,
            queue: Duration::from_micros(100),
            compute: ModuleTimings {
                action_dit: Duration::from_millis(3),
                ..Default::default()
            },
            staging: Duration::ZERO,
            dreams: Vec::new(),
            client_timestamp: None,
            replayed: false,
            prefix_follow: None,
        }
    }

    /// Pushes step `s` (`<VR>` as given) with these frames.
    fn push(t: &mut SessionTrace, s: u64, visual: bool, cameras: usize, dreams: &[usize]) {
        let cams = (0..cameras)
            .map(|_| ("front".to_string(), vec![2u8; 10]))
            .collect();
        let dreams = dreams.iter().map(|&k| dream(k)).collect();
        t.push(StepRecord::new(
            &chunk(s, visual, "a"),
            Duration::ZERO,
            cams,
            dreams,
        ));
    }

    fn inspector(steps: usize, events: usize, dream_every: u64, frames: usize) -> Inspector {
        Inspector::new(InspectorConfig {
            steps,
            events,
            dream_every,
            frames,
        })
    }

    fn dream(future: usize) -> DreamPng {
        DreamPng {
            future,
            camera: "front".into(),
            png: vec![1; 100],
        }
    }

    #[test]
    fn the_ring_keeps_the_last_steps_and_its_bytes_add_up() {
        let inspector = inspector(3, 2, 0, 4);
        let mut t = inspector.trace();
        for s in 0..5 {
            push(&mut t, s, false, 0, &[]);
        }
        let sub = t.subscribe();
        assert_eq!(
            sub.steps.iter().map(|r| r.step).collect::<Vec<_>>(),
            [2, 3, 4]
        );
        let sum: usize = sub.steps.iter().map(|r| r.heap_bytes()).sum();
        assert_eq!(t.bytes(), sum);
        assert_eq!(inspector.memory_bytes(), sum as u64);
        drop(sub);
        drop(t);
        assert_eq!(
            inspector.memory_bytes(),
            0,
            "a dropped trace gives its bytes back"
        );
    }

    #[test]
    fn a_slow_page_loses_the_oldest_events_not_memory() {
        let inspector = inspector(100, 2, 0, 4);
        let mut t = inspector.trace();
        let mut sub = t.subscribe();
        for s in 0..5 {
            push(&mut t, s, false, 0, &[]);
        }
        match sub.events.try_recv() {
            Err(broadcast::error::TryRecvError::Lagged(n)) => assert_eq!(n, 3),
            other => panic!("expected a lag, got {other:?}"),
        }
        assert_eq!(sub.events.try_recv().unwrap().step, 3);
        assert_eq!(sub.events.try_recv().unwrap().step, 4);
    }

    #[test]
    fn every_nth_dream_is_sampled_with_the_camera_frames_that_follow_it() {
        let inspector = inspector(100, 4, 2, 4);
        let mut t = inspector.trace();
        let sampled = Capture {
            cameras: false,
            dreams: true,
        };
        let following = Capture {
            cameras: true,
            dreams: false,
        };
        // No <VR> seen yet: the first one is sampled.
        assert_eq!(t.capture(false), sampled);
        push(&mut t, 0, true, 1, &[1, 2]);
        // One <VR> seen: not sampled, but two futures' camera frames follow.
        assert_eq!(t.capture(false), following);
        push(&mut t, 1, false, 1, &[]);
        assert_eq!(t.capture(false), following);
        push(&mut t, 2, false, 1, &[]);
        assert_eq!(t.capture(false), Capture::default());
        // A session that asked for dreams is always sampled.
        assert_eq!(t.capture(true), sampled);
        push(&mut t, 3, true, 0, &[]);
        // Two <VR> seen: the next one is sampled.
        assert_eq!(t.capture(false), sampled);
        assert_eq!(t.fire_rates(), (4, 0.0, 0.5));
    }

    #[test]
    fn only_the_newest_sampled_dreams_keep_their_frames() {
        let inspector = inspector(100, 4, 1, 2);
        let mut t = inspector.trace();
        for s in 0..6 {
            let dreams: &[usize] = if s % 2 == 0 { &[1] } else { &[] };
            push(&mut t, s, s % 2 == 0, 1, dreams);
        }
        // Dreams at steps 0, 2, 4: the two newest (2, 4) keep their frames,
        // with the camera frames after them; steps 0 and 1 lost theirs.
        let sub = t.subscribe();
        let framed: Vec<u64> = sub
            .steps
            .iter()
            .filter(|r| !r.cameras.is_empty() || !r.dreams.is_empty())
            .map(|r| r.step)
            .collect();
        assert_eq!(framed, [2, 3, 4, 5]);
        assert_eq!(sub.steps.len(), 6, "the records themselves stay");
        let sum: usize = sub.steps.iter().map(|r| r.heap_bytes()).sum();
        assert_eq!(t.bytes(), sum);
        assert_eq!(inspector.memory_bytes(), sum as u64);
    }

    #[test]
    fn a_record_notes_a_new_subtask_and_serializes_frames_as_data_urls() {
        let mut t = inspector(100, 4, 0, 4).trace();
        t.push(StepRecord::new(
            &chunk(6, false, "grasp"),
            Duration::ZERO,
            vec![],
            vec![],
        ));
        t.push(StepRecord::new(
            &chunk(7, true, "place"),
            Duration::from_millis(4),
            vec![("front".into(), vec![0x89, b'P'])],
            vec![dream(1)],
        ));
        t.push(StepRecord::new(
            &chunk(8, false, "place"),
            Duration::ZERO,
            vec![],
            vec![],
        ));
        let steps = t.subscribe().steps;
        let (first, r, same) = (&steps[0], &steps[1], &steps[2]);
        assert!(!first.subtask_changed, "nothing before it in the ring");
        assert!(r.subtask_changed);
        let v = serde_json::to_value(&**r).unwrap();
        assert_eq!(v["cameras"][0]["png"], "data:image/png;base64,iVA=");
        assert!(v["cameras"][0].get("future").is_none());
        assert_eq!(v["dreams"][0]["future"], 1);
        assert_eq!(v["ms"]["total"], 4.0);
        assert!(!same.subtask_changed);
    }
}
