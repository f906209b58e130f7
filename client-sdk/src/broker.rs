//! The action-chunk broker: one action per control tick from the current
//! chunk, an early request for the next chunk once the actions left fall to
//! a threshold (as LeRobot's `chunk_size_threshold`), and merging of the
//! overlap between the old chunk's tail and the new chunk.
//!
//! A chunk requested at tick t arrives some ticks later; its first actions
//! are then already in the past, so [`ActionChunkBroker::receive`] drops as
//! many as the ticks elapsed since the request and aligns the rest with the
//! actions still queued.

use std::collections::VecDeque;

use tokio::task::JoinHandle;

use crate::client::{ActionChunk, Observation, Session};
use crate::error::ClientError;

/// How a new chunk is combined with the actions still queued.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Merge {
    /// The new chunk replaces the queue.
    LatestOnly,
    /// Overlapping actions become `(1 - w) * old + w * new`.
    WeightedAverage {
        /// Weight of the new chunk, in [0, 1].
        new_weight: f32,
    },
}

/// The synchronous core: a queue of actions and the merge rule.
#[derive(Debug, Clone)]
pub struct ActionChunkBroker {
    queue: VecDeque<Vec<f32>>,
    threshold: usize,
    merge: Merge,
    ticks_since_request: Option<usize>,
}

impl ActionChunkBroker {
    /// Asks for the next chunk when at most `threshold` actions are left.
    pub fn new(threshold: usize, merge: Merge) -> Self {
        ActionChunkBroker {
            queue: VecDeque::new(),
            threshold,
            merge,
            ticks_since_request: None,
        }
    }

    /// Actions still queued.
    pub fn remaining(&self) -> usize {
        self.queue.len()
    }

    /// Whether a new chunk should be requested now (none is pending and the
    /// queue is at or below the threshold).
    pub fn wants_chunk(&self) -> bool {
        self.ticks_since_request.is_none() && self.queue.len() <= self.threshold
    }

    /// Records that an observation was just sent for the next chunk.
    pub fn requested(&mut self) {
        self.ticks_since_request = Some(0);
    }

    /// The action for this tick, if any is queued.
    pub fn next_action(&mut self) -> Option<Vec<f32>> {
        let a = self.queue.pop_front()?;
        if let Some(t) = &mut self.ticks_since_request {
            *t += 1;
        }
        Some(a)
    }

    /// Merges a chunk that answers the last request.
    pub fn receive(&mut self, chunk: &ActionChunk) {
        let skip = self.ticks_since_request.take().unwrap_or(0);
        let fresh: Vec<Vec<f32>> = (skip..chunk.horizon)
            .map(|i| chunk.action(i).to_vec())
            .collect();
        match self.merge {
            Merge::LatestOnly => self.queue = fresh.into(),
            Merge::WeightedAverage { new_weight } => {
                let w = new_weight.clamp(0.0, 1.0);
                let overlap = self.queue.len().min(fresh.len());
                for (old, new) in self.queue.iter_mut().zip(&fresh).take(overlap) {
                    for (o, n) in old.iter_mut().zip(new) {
                        *o = (1.0 - w) * *o + w * n;
                    }
                }
                self.queue.truncate(overlap);
                self.queue.extend(fresh.into_iter().skip(overlap));
            }
        }
    }
}

/// The one chunk request a background executor has in flight.
#[derive(Debug, Default)]
pub(crate) struct InFlight(Option<JoinHandle<Result<ActionChunk, ClientError>>>);

impl InFlight {
    /// Sends `obs` on `session` in the background.
    pub(crate) fn start(&mut self, session: &Session, obs: Observation) {
        let session = session.clone();
        self.0 = Some(tokio::spawn(async move { session.act(&obs).await }));
    }

    /// No request is in flight.
    pub(crate) fn is_idle(&self) -> bool {
        self.0.is_none()
    }

    /// The request in flight has its answer.
    pub(crate) fn is_finished(&self) -> bool {
        self.0.as_ref().is_some_and(|h| h.is_finished())
    }

    /// Waits for the request in flight, if any, and returns its chunk.
    pub(crate) async fn take(&mut self) -> Result<Option<ActionChunk>, ClientError> {
        match self.0.take() {
            None => Ok(None),
            Some(h) => h
                .await
                .map_err(|e| ClientError::Internal(format!("request task failed: {e}")))?
                .map(Some),
        }
    }
}

/// A session driven through a broker: [`tick`](Self::tick) once per control
/// step. The next chunk is fetched in the background while queued actions
/// are still being executed.
#[derive(Debug)]
pub struct BrokeredSession {
    session: Session,
    broker: ActionChunkBroker,
    pending: InFlight,
}

impl BrokeredSession {
    /// Wraps `session` with `broker`.
    pub fn new(session: Session, broker: ActionChunkBroker) -> Self {
        BrokeredSession {
            session,
            broker,
            pending: InFlight::default(),
        }
    }

    async fn collect(&mut self) -> Result<(), ClientError> {
        if let Some(chunk) = self.pending.take().await? {
            self.broker.receive(&chunk);
        }
        Ok(())
    }

    /// The action for this tick. `observe` is called only when a new chunk
    /// is requested.
    pub async fn tick(
        &mut self,
        observe: impl FnOnce() -> Observation,
    ) -> Result<Vec<f32>, ClientError> {
        if self.pending.is_finished() {
            self.collect().await?;
        }
        if self.broker.wants_chunk() && self.pending.is_idle() {
            let obs = observe();
            self.broker.requested();
            self.pending.start(&self.session, obs);
        }
        if self.broker.remaining() == 0 {
            self.collect().await?;
        }
        self.broker
            .next_action()
            .ok_or_else(|| ClientError::Protocol("the server returned an empty chunk".into()))
    }

    /// The underlying session.
    pub fn session(&self) -> &Session {
        &self.session
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(values: &[f32]) -> ActionChunk {
        ActionChunk {
            horizon: values.len(),
            action_dim: 1,
            actions: values.to_vec(),
            ..Default::default()
        }
    }

    #[test]
    fn hands_out_one_action_per_tick_and_asks_early() {
        let mut b = ActionChunkBroker::new(2, Merge::LatestOnly);
        assert!(b.wants_chunk());
        b.requested();
        b.receive(&chunk(&[0.0, 1.0, 2.0, 3.0, 4.0]));
        let mut got = Vec::new();
        while b.remaining() > 2 {
            assert!(!b.wants_chunk());
            got.push(b.next_action().unwrap()[0]);
        }
        assert_eq!(got, vec![0.0, 1.0, 2.0]);
        assert!(b.wants_chunk(), "two actions left: time to ask");
    }

    #[test]
    fn a_late_chunk_skips_the_ticks_already_spent() {
        let mut b = ActionChunkBroker::new(2, Merge::LatestOnly);
        b.receive(&chunk(&[0.0, 1.0, 2.0]));
        b.requested();
        b.next_action(); // one tick passes while the request is out
        b.receive(&chunk(&[10.0, 11.0, 12.0, 13.0]));
        let rest: Vec<f32> = std::iter::from_fn(|| b.next_action())
            .map(|a| a[0])
            .collect();
        assert_eq!(rest, vec![11.0, 12.0, 13.0]);
    }

    #[test]
    fn weighted_average_blends_the_overlap() {
        let mut b = ActionChunkBroker::new(2, Merge::WeightedAverage { new_weight: 0.5 });
        b.receive(&chunk(&[0.0, 0.0, 0.0, 0.0]));
        b.next_action();
        b.requested();
        b.receive(&chunk(&[2.0, 2.0, 2.0, 2.0, 2.0]));
        let rest: Vec<f32> = std::iter::from_fn(|| b.next_action())
            .map(|a| a[0])
            .collect();
        assert_eq!(rest, vec![1.0, 1.0, 1.0, 2.0, 2.0]);
    }
}
