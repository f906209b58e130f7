//! Episode boundaries for clients that never say an episode ended.
//!
//! An openpi connection is one robot, but not one episode: openpi's LIBERO
//! script runs every trial of a task over one connection with the same
//! prompt, and `openpi-client`'s `reset()` sends nothing. Without a
//! boundary, trial 2 would continue trial 1's episode (its step counter,
//! subtask and latent history). [`EpisodeTrack::boundary`] decides, per
//! observation, whether a new episode starts, and why:
//!
//! - an explicit reset message (`"endpoint": "reset"`);
//! - a change of prompt, or of the client's `session_id`;
//! - an idle gap: the client sent nothing for longer than
//!   [`BoundaryConfig::idle_gap`] after its last reply;
//! - a state discontinuity: the state jumped by more than
//!   [`BoundaryConfig::state_jump`] (largest change of one value, in the
//!   client's units) *back to the episode's first state* (the new state is
//!   within half the threshold of it, value by value), as when the arm is
//!   reset to its initial pose. A fast move elsewhere, an angle that wraps,
//!   or a client that sends random states is not a boundary.
//!
//! Pure and synchronous: the caller passes the clock.

use std::time::{Duration, Instant};

/// When a new episode is detected (each check can be turned off).
#[derive(Debug, Clone, PartialEq)]
pub struct BoundaryConfig {
    /// Largest change of one state value between two observations that is
    /// still the same episode (`0`: the check is off).
    pub state_jump: f32,
    /// Longest pause after a reply that is still the same episode
    /// (`None`: the check is off).
    pub idle_gap: Option<Duration>,
}

impl Default for BoundaryConfig {
    fn default() -> Self {
        BoundaryConfig {
            state_jump: 0.1,
            idle_gap: Some(Duration::from_secs(10)),
        }
    }
}

/// Why a new episode started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Boundary {
    /// The connection's first observation.
    First,
    /// An explicit reset message.
    Reset,
    /// The prompt changed.
    Prompt,
    /// The client's `session_id` changed.
    SessionId,
    /// The client was idle longer than the idle gap.
    IdleGap,
    /// The state jumped back to the episode's first state.
    StateJump,
}

impl Boundary {
    /// Every reason, in the order of the metric's labels.
    pub const ALL: [Boundary; 6] = [
        Boundary::First,
        Boundary::Reset,
        Boundary::Prompt,
        Boundary::SessionId,
        Boundary::IdleGap,
        Boundary::StateJump,
    ];

    /// The label of the metric and the log.
    pub fn as_str(self) -> &'static str {
        match self {
            Boundary::First => "first",
            Boundary::Reset => "reset",
            Boundary::Prompt => "prompt",
            Boundary::SessionId => "session_id",
            Boundary::IdleGap => "idle_gap",
            Boundary::StateJump => "state_jump",
        }
    }
}

/// What one connection's current episode looks like to the detector.
#[derive(Debug, Clone)]
pub struct EpisodeTrack {
    prompt: String,
    client_key: Option<String>,
    first_state: Vec<f32>,
    last_state: Vec<f32>,
    last_reply: Option<Instant>,
}

impl EpisodeTrack {
    /// A new episode, started by an observation with `state`.
    pub fn new(prompt: String, client_key: Option<String>, state: &[f32]) -> Self {
        EpisodeTrack {
            prompt,
            client_key,
            first_state: state.to_vec(),
            last_state: state.to_vec(),
            last_reply: None,
        }
    }

    /// The episode's prompt.
    pub fn prompt(&self) -> &str {
        &self.prompt
    }

    /// Whether an observation arriving at `now` with this prompt, client
    /// key and state starts a new episode, and why. Checked in order:
    /// prompt, session id, idle gap, state jump.
    pub fn boundary(
        &self,
        cfg: &BoundaryConfig,
        prompt: &str,
        client_key: Option<&str>,
        state: &[f32],
        now: Instant,
    ) -> Option<Boundary> {
        if self.prompt != prompt {
            return Some(Boundary::Prompt);
        }
        if client_key.is_some() && self.client_key.as_deref() != client_key {
            return Some(Boundary::SessionId);
        }
        if let (Some(gap), Some(last)) = (cfg.idle_gap, self.last_reply) {
            if now.saturating_duration_since(last) > gap {
                return Some(Boundary::IdleGap);
            }
        }
        if cfg.state_jump > 0.0 && state.len() == self.last_state.len() {
            let jump = linf(state, &self.last_state);
            if jump > cfg.state_jump && linf(state, &self.first_state) <= 0.5 * cfg.state_jump {
                return Some(Boundary::StateJump);
            }
        }
        None
    }

    /// Records an observation of this episode that was answered at `now`.
    pub fn answered(&mut self, state: &[f32], now: Instant) {
        self.last_state.clear();
        self.last_state.extend_from_slice(state);
        self.last_reply = Some(now);
    }
}

/// The largest absolute difference of two equally long vectors (NaN counts
/// as no change: the observation's own checks reject it).
fn linf(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .filter(|d| !d.is_nan())
        .fold(0.0, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(state: &[f32]) -> (EpisodeTrack, Instant) {
        let t0 = Instant::now();
        let mut t = EpisodeTrack::new("pick".into(), None, state);
        t.answered(state, t0);
        (t, t0)
    }

    #[test]
    fn a_drifting_state_stays_one_episode() {
        let cfg = BoundaryConfig::default();
        let (mut t, t0) = track(&[0.0, 0.0, 0.0]);
        let mut s = [0.0f32; 3];
        for i in 1..200 {
            s[0] += 0.05;
            s[1] = (i as f32 * 0.1).sin() * 0.3;
            let now = t0 + Duration::from_millis(100 * i);
            assert_eq!(t.boundary(&cfg, "pick", None, &s, now), None, "step {i}");
            t.answered(&s, now);
        }
    }

    #[test]
    fn random_states_are_not_taken_for_resets() {
        use rand::{Rng, SeedableRng};
        let cfg = BoundaryConfig::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut draw = || {
            (0..8)
                .map(|_| rng.random_range(-2.0..2.0))
                .collect::<Vec<f32>>()
        };
        let (mut t, t0) = track(&draw());
        for _ in 0..2000 {
            let s = draw();
            assert_eq!(t.boundary(&cfg, "pick", None, &s, t0), None);
            t.answered(&s, t0);
        }
    }

    #[test]
    fn a_jump_back_to_the_first_state_is_a_boundary() {
        let cfg = BoundaryConfig::default();
        let (mut t, t0) = track(&[0.0, 0.5, 1.0]);
        let now = t0 + Duration::from_millis(100);
        t.answered(&[0.4, 0.7, 1.0], now);
        // Back to within 0.01 of the start: a jump of 0.4.
        assert_eq!(
            t.boundary(&cfg, "pick", None, &[0.01, 0.5, 1.0], now),
            Some(Boundary::StateJump)
        );
        // The same jump, away from the start: an angle wrapping, not a reset.
        assert_eq!(t.boundary(&cfg, "pick", None, &[0.8, 0.7, 1.0], now), None);
        // A big jump towards the start that does not reach it.
        assert_eq!(t.boundary(&cfg, "pick", None, &[0.1, 0.5, 1.0], now), None);
        // A jump below the threshold is never a boundary.
        let (mut near, t1) = track(&[0.0]);
        near.answered(&[0.09], t1);
        assert_eq!(near.boundary(&cfg, "pick", None, &[0.0], t1), None);
        let off = BoundaryConfig {
            state_jump: 0.0,
            ..cfg
        };
        assert_eq!(t.boundary(&off, "pick", None, &[0.01, 0.5, 1.0], now), None);
    }

    #[test]
    fn an_idle_gap_a_prompt_and_a_session_id_are_boundaries() {
        let cfg = BoundaryConfig {
            state_jump: 0.1,
            idle_gap: Some(Duration::from_secs(2)),
        };
        let (t, t0) = track(&[0.0]);
        let later = t0 + Duration::from_millis(2500);
        assert_eq!(
            t.boundary(&cfg, "pick", None, &[0.0], later),
            Some(Boundary::IdleGap)
        );
        let no_gap = BoundaryConfig {
            idle_gap: None,
            ..cfg.clone()
        };
        assert_eq!(t.boundary(&no_gap, "pick", None, &[0.0], later), None);
        assert_eq!(
            t.boundary(&cfg, "place", None, &[0.0], t0),
            Some(Boundary::Prompt)
        );
        assert_eq!(
            t.boundary(&cfg, "pick", Some("robot-2"), &[0.0], t0),
            Some(Boundary::SessionId)
        );
        // A state of another length is left to the observation's checks.
        assert_eq!(t.boundary(&cfg, "pick", None, &[9.0, 9.0], t0), None);
    }
}
