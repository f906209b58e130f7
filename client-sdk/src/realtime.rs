//! Real-time chunking on the robot's side: execute actions at the control
//! rate while the next chunk is computed, and tell the server what will be
//! executed meanwhile, so that the new chunk continues from it with no
//! pause and no jump (Black, Galliker and Levine, 2025).
//!
//! - [`RealtimeChunker`] is the synchronous core, with no clock: the chunk
//!   being executed, when to ask for the next one, the [`Prefix`] to send
//!   (the actions still queued and the delay measured on earlier chunks),
//!   and where to join the new chunk when it arrives. An evaluator that
//!   simulates the delay drives it directly.
//! - [`RealtimeExecutor`] runs it against a [`Session`] at a control rate,
//!   with the request in the background.
//!
//! When a chunk comes later than the queued actions last, the robot holds
//! (a *stall*: the tick gets no action) and the new chunk is joined after
//! the actions the robot did execute, so nothing is skipped or repeated.

use std::collections::VecDeque;
use std::time::Duration;

use tokio::time::MissedTickBehavior;

use crate::broker::InFlight;
use crate::client::{ActionChunk, Observation, Prefix, Session};
use crate::error::ClientError;

/// How the chunker runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealtimeConfig {
    /// Ask for the next chunk when at most this many actions are left
    /// (it should exceed the inference delay in control steps, or the robot
    /// stalls).
    pub request_when_left: usize,
    /// Send the prefix and the delay (real-time chunking). Off: the naive
    /// asynchronous execution, which switches to the new chunk as it is.
    pub guided: bool,
    /// The delay sent before any has been measured, in control steps.
    pub initial_delay: usize,
    /// How many recent delays the estimate is the largest of.
    pub delay_window: usize,
}

impl RealtimeConfig {
    /// Real-time chunking, asking when `request_when_left` actions are left.
    pub fn guided(request_when_left: usize) -> Self {
        RealtimeConfig {
            request_when_left,
            guided: true,
            initial_delay: 0,
            delay_window: 5,
        }
    }
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RealtimeStats {
    /// Control ticks run.
    pub ticks: usize,
    /// Chunks received.
    pub chunks: usize,
    /// Ticks with no action (the next chunk was late).
    pub stalls: usize,
    /// The largest change of one action value from the last action of a
    /// chunk to the first one executed from the next.
    pub max_boundary_jump: f32,
    /// Each chunk's delay, in control ticks from request to arrival.
    pub delays: Vec<usize>,
}

/// The synchronous core of real-time execution (no clock, no I/O).
#[derive(Debug, Clone)]
pub struct RealtimeChunker {
    cfg: RealtimeConfig,
    chunk: Vec<Vec<f32>>,
    next: usize,
    /// Since the request in flight: (ticks, actions executed).
    pending: Option<(usize, usize)>,
    recent: VecDeque<usize>,
    last_action: Option<Vec<f32>>,
    at_boundary: bool,
    stats: RealtimeStats,
}

impl RealtimeChunker {
    /// An empty chunker.
    pub fn new(cfg: RealtimeConfig) -> Self {
        RealtimeChunker {
            cfg,
            chunk: Vec::new(),
            next: 0,
            pending: None,
            recent: VecDeque::new(),
            last_action: None,
            at_boundary: false,
            stats: RealtimeStats::default(),
        }
    }

    /// Actions of the current chunk not yet executed.
    pub fn remaining(&self) -> usize {
        self.chunk.len() - self.next
    }

    /// Whether a request is in flight.
    pub fn is_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Whether the next chunk should be asked for now.
    pub fn wants_chunk(&self) -> bool {
        self.pending.is_none() && self.remaining() <= self.cfg.request_when_left
    }

    /// The delay to send: the largest of the recent measured delays.
    pub fn delay_estimate(&self) -> usize {
        self.recent
            .iter()
            .copied()
            .max()
            .unwrap_or(self.cfg.initial_delay)
    }

    /// Records that an observation is being sent now, and returns the
    /// prefix to send with it (none when not guided or nothing is queued).
    pub fn request(&mut self) -> Option<Prefix> {
        self.pending = Some((0, 0));
        let left = self.remaining();
        if !self.cfg.guided || left == 0 {
            return None;
        }
        let horizon = self.chunk.len();
        Some(Prefix {
            actions: self.chunk[self.next..].to_vec(),
            delay: self
                .delay_estimate()
                .min(left)
                .min(horizon.saturating_sub(1)),
        })
    }

    /// The action for this tick, or `None` when the chunk is used up (a
    /// stall: the robot holds).
    pub fn next_action(&mut self) -> Option<Vec<f32>> {
        self.stats.ticks += 1;
        let executed = self.next < self.chunk.len();
        if let Some((ticks, actions)) = &mut self.pending {
            *ticks += 1;
            *actions += usize::from(executed);
        }
        if !executed {
            self.stats.stalls += 1;
            return None;
        }
        let a = self.chunk[self.next].clone();
        self.next += 1;
        if self.at_boundary {
            if let Some(prev) = &self.last_action {
                let jump = prev
                    .iter()
                    .zip(&a)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max);
                self.stats.max_boundary_jump = self.stats.max_boundary_jump.max(jump);
            }
            self.at_boundary = false;
        }
        self.last_action = Some(a.clone());
        Some(a)
    }

    /// Takes in the chunk that answers the request: it is joined after the
    /// actions executed since the observation was taken. (A chunk fetched
    /// without [`request`](Self::request), e.g. before the control loop
    /// starts, measures no delay.)
    pub fn receive(&mut self, chunk: &ActionChunk) {
        let executed = match self.pending.take() {
            Some((ticks, executed)) => {
                self.recent.push_back(ticks);
                while self.recent.len() > self.cfg.delay_window.max(1) {
                    self.recent.pop_front();
                }
                self.stats.delays.push(ticks);
                executed
            }
            None => 0,
        };
        self.stats.chunks += 1;
        self.chunk = (0..chunk.horizon)
            .map(|i| chunk.action(i).to_vec())
            .collect();
        self.next = executed.min(self.chunk.len());
        self.at_boundary = true;
    }

    /// What it has done so far.
    pub fn stats(&self) -> &RealtimeStats {
        &self.stats
    }
}

/// A [`Session`] executed in real time: one action per control tick, the
/// next chunk requested in the background.
#[derive(Debug)]
pub struct RealtimeExecutor {
    session: Session,
    chunker: RealtimeChunker,
    period: Duration,
    pending: InFlight,
}

impl RealtimeExecutor {
    /// Runs `session` at `control_hz` with `cfg`.
    pub fn new(session: Session, control_hz: f64, cfg: RealtimeConfig) -> Self {
        RealtimeExecutor {
            session,
            chunker: RealtimeChunker::new(cfg),
            period: Duration::from_secs_f64(1.0 / control_hz.max(1e-3)),
            pending: InFlight::default(),
        }
    }

    /// The chunker (its stats, its delay estimate).
    pub fn chunker(&self) -> &RealtimeChunker {
        &self.chunker
    }

    fn send(&mut self, mut obs: Observation) {
        obs.prefix = self.chunker.request();
        self.pending.start(&self.session, obs);
    }

    async fn collect(&mut self) -> Result<(), ClientError> {
        if let Some(chunk) = self.pending.take().await? {
            self.chunker.receive(&chunk);
        }
        Ok(())
    }

    /// Runs `ticks` control ticks at the control rate. The first chunk is
    /// fetched before the first tick. At each tick a chunk that arrived is
    /// joined; when the chunk runs low, `observe()` is sent for the next
    /// one with the prefix; `execute` gets the tick's action, or `None`
    /// when the next chunk is late (hold still).
    pub async fn run(
        &mut self,
        ticks: usize,
        mut observe: impl FnMut() -> Observation,
        mut execute: impl FnMut(Option<&[f32]>),
    ) -> Result<RealtimeStats, ClientError> {
        if self.chunker.remaining() == 0 && self.pending.is_idle() {
            let first = self.session.act(&observe()).await?;
            self.chunker.receive(&first);
        }
        let mut clock = tokio::time::interval(self.period);
        clock.set_missed_tick_behavior(MissedTickBehavior::Delay);
        for _ in 0..ticks {
            clock.tick().await;
            if self.pending.is_finished() {
                self.collect().await?;
            }
            if self.chunker.wants_chunk() {
                self.send(observe());
            }
            let action = self.chunker.next_action();
            execute(action.as_deref());
        }
        Ok(self.chunker.stats().clone())
    }

    /// Waits for a request still in flight, and returns the session.
    pub async fn finish(mut self) -> Result<Session, ClientError> {
        self.collect().await?;
        Ok(self.session)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(first: f32, h: usize) -> ActionChunk {
        ActionChunk {
            horizon: h,
            action_dim: 1,
            actions: (0..h).map(|i| first + i as f32).collect(),
            ..ActionChunk::default()
        }
    }

    #[test]
    fn the_prefix_is_what_is_left_and_the_delay_what_was_measured() {
        let mut c = RealtimeChunker::new(RealtimeConfig::guided(4));
        assert!(c.wants_chunk());
        assert_eq!(c.request(), None, "nothing queued yet");
        c.receive(&chunk(0.0, 8));
        let executed: Vec<f32> = (0..4).map(|_| c.next_action().unwrap()[0]).collect();
        assert_eq!(executed, vec![0.0, 1.0, 2.0, 3.0]);
        assert!(c.wants_chunk());
        let p = c.request().unwrap();
        assert_eq!(p.actions, vec![vec![4.0], vec![5.0], vec![6.0], vec![7.0]]);
        assert_eq!(p.delay, 0, "no delay measured yet");
        // Two ticks pass before the answer: its actions 0 and 1 are already
        // in the past, so execution goes on from its action 2.
        assert_eq!(c.next_action(), Some(vec![4.0]));
        assert_eq!(c.next_action(), Some(vec![5.0]));
        c.receive(&chunk(100.0, 8));
        assert_eq!(c.next_action(), Some(vec![102.0]));
        assert_eq!(c.stats().max_boundary_jump, 97.0);
        assert_eq!(c.delay_estimate(), 2);
        for _ in 0..2 {
            c.next_action();
        }
        assert_eq!(c.request().unwrap().delay, 2);
    }

    #[test]
    fn a_late_chunk_stalls_and_is_joined_after_what_was_executed() {
        let mut c = RealtimeChunker::new(RealtimeConfig::guided(2));
        c.receive(&chunk(0.0, 4));
        c.next_action();
        c.next_action();
        assert_eq!(c.request().unwrap().actions.len(), 2);
        assert_eq!(c.next_action(), Some(vec![2.0]));
        assert_eq!(c.next_action(), Some(vec![3.0]));
        assert_eq!(c.next_action(), None, "stalled");
        assert_eq!(c.next_action(), None);
        c.receive(&chunk(10.0, 4));
        // Two actions were executed since the observation: join at 2.
        assert_eq!(c.next_action(), Some(vec![12.0]));
        assert_eq!(c.stats().stalls, 2);
        assert_eq!(
            c.stats().delays,
            vec![4],
            "the first chunk was not requested"
        );
        // The delay estimate never exceeds what is left to execute.
        c.next_action();
        assert_eq!(c.request(), None, "nothing left: no prefix");
    }

    #[test]
    fn naive_execution_sends_no_prefix() {
        let mut c = RealtimeChunker::new(RealtimeConfig {
            guided: false,
            ..RealtimeConfig::guided(8)
        });
        c.receive(&chunk(0.0, 8));
        assert_eq!(c.request(), None);
    }
}
