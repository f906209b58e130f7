//! The device memory plan: what a loaded model holds on its device, and how
//! many sessions a device of a given size holds beside it.
//!
//! A model describes itself in bytes ([`MemoryPlan`]): its weights, the
//! buffers it preallocates whatever the load, the peak transient bytes of
//! one row of each kind of batch the scheduler runs, and what one session
//! keeps on the device between its steps. [`MemoryPlan::capacity`] puts that
//! against a device ([`DeviceBudget`]): of `utilization ×` the device's
//! bytes, the weights, the buffers and one full batch of every stage at
//! once (the scheduler may hold a fast-path batch, a dream in progress and
//! a text decode together) come first; what is left, divided by a
//! session's bytes, is the session limit the server enforces.
//!
//! The transient terms are upper estimates from the shapes (every
//! attention's scores materialized, as libtorch's math kernel does; the
//! fused kernels need less), not measurements: the headroom `1 −
//! utilization` is for the CUDA context, the allocator's fragmentation and
//! libraries' workspaces.

use thiserror::Error;

/// Bytes per gigabyte (10⁹), the unit of the flags and the log.
pub const GB: f64 = 1e9;

/// What one loaded model holds on its device, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MemoryPlan {
    /// Every weight on the device.
    pub weights: u64,
    /// Buffers held whatever the load (AdaWAM: one text-decode KV-cache
    /// group; one prompt's text-encoder pass).
    pub reserved: u64,
    /// Peak transient bytes of one row of the fast path (the visual
    /// encoder, then an action-only chunk).
    pub fast_row: u64,
    /// Peak transient bytes of one row of a visual pass (the dream and the
    /// chunk that reads it).
    pub visual_row: u64,
    /// Peak transient bytes of one row of the text stage (its prefill).
    pub text_row: u64,
    /// The most rows the text stage holds at once, when the model bounds
    /// it (else the batch size bounds it).
    pub text_rows: Option<usize>,
    /// Device bytes one session keeps between its steps.
    pub per_session: u64,
}

/// The device a plan is put against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceBudget {
    /// The device's memory, in bytes.
    pub bytes: u64,
    /// The share of it the server may plan for, in (0, 1].
    pub utilization: f64,
    /// Most rows per stage call (the scheduler's `max_batch`).
    pub max_batch: usize,
}

/// What fits: the result of [`MemoryPlan::capacity`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capacity {
    /// `utilization ×` the device's bytes.
    pub usable: u64,
    /// One full batch of every stage at once.
    pub batch: u64,
    /// Weights, reserved buffers and the batch.
    pub fixed: u64,
    /// The most sessions that fit beside them (`None`: sessions hold
    /// nothing on the device, so memory does not bound them).
    pub sessions: Option<usize>,
}

/// Why a plan does not fit its device.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PlanError {
    /// The utilization is outside (0, 1].
    #[error("the device memory utilization {0} is not in (0, 1]")]
    Utilization(f64),
    /// The fixed part alone exceeds the usable memory.
    #[error(
        "the device memory plan does not fit: {usable:.2} GB usable ({device:.2} GB × {utilization}) \
         cannot hold the weights ({weights:.2} GB), the preallocated buffers ({reserved:.2} GB) and \
         one full batch of every stage ({batch:.2} GB at a batch of {max_batch}) with room for one \
         session ({per_session:.3} GB){hint}"
    )]
    DoesNotFit {
        /// Usable GB.
        usable: f64,
        /// The device's GB.
        device: f64,
        /// The utilization.
        utilization: f64,
        /// Weight GB.
        weights: f64,
        /// Reserved GB.
        reserved: f64,
        /// The batch's GB.
        batch: f64,
        /// The batch size.
        max_batch: usize,
        /// One session's GB.
        per_session: f64,
        /// The largest batch that fits, when one does.
        hint: String,
    },
}

fn gb(bytes: u64) -> f64 {
    bytes as f64 / GB
}

impl MemoryPlan {
    /// The transient bytes of one full batch of every stage held at once:
    /// a fast-path batch, a visual pass and a text prefill of `max_batch`
    /// rows each (the text stage at most its own row bound).
    pub fn batch_bytes(&self, max_batch: usize) -> u64 {
        let b = max_batch as u64;
        let text = self.text_rows.map_or(max_batch, |t| t.min(max_batch)) as u64;
        b.saturating_mul(self.fast_row.saturating_add(self.visual_row))
            .saturating_add(text.saturating_mul(self.text_row))
    }

    /// The fixed part and the session limit on `budget`; an error naming
    /// every part when the fixed part and one session do not fit.
    pub fn capacity(&self, budget: &DeviceBudget) -> Result<Capacity, PlanError> {
        let u = budget.utilization;
        if !(u > 0.0 && u <= 1.0) {
            return Err(PlanError::Utilization(u));
        }
        let usable = (budget.bytes as f64 * u) as u64;
        let max_batch = budget.max_batch.max(1);
        // The weights, buffers and one batch of `b` rows, and whether they
        // leave room for one session.
        let fixed_at = |b: usize| {
            self.weights
                .saturating_add(self.reserved)
                .saturating_add(self.batch_bytes(b))
        };
        let fits = |b: usize| fixed_at(b).saturating_add(self.per_session) <= usable;
        let (batch, fixed) = (self.batch_bytes(max_batch), fixed_at(max_batch));
        if !fits(max_batch) {
            let largest = (1..max_batch).rev().find(|&b| fits(b));
            return Err(PlanError::DoesNotFit {
                usable: gb(usable),
                device: gb(budget.bytes),
                utilization: u,
                weights: gb(self.weights),
                reserved: gb(self.reserved),
                batch: gb(batch),
                max_batch,
                per_session: gb(self.per_session),
                hint: match largest {
                    Some(b) => format!("; a batch of at most {b} (--max-batch) fits"),
                    None => "; no batch size fits: use a larger device".into(),
                },
            });
        }
        let room = usable - fixed;
        let sessions = (self.per_session > 0)
            .then(|| usize::try_from(room / self.per_session).unwrap_or(usize::MAX));
        Ok(Capacity {
            usable,
            batch,
            fixed,
            sessions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> MemoryPlan {
        MemoryPlan {
            weights: 1_000,
            reserved: 100,
            fast_row: 10,
            visual_row: 20,
            text_row: 5,
            text_rows: Some(4),
            per_session: 7,
        }
    }

    fn budget(bytes: u64, max_batch: usize) -> DeviceBudget {
        DeviceBudget {
            bytes,
            utilization: 0.5,
            max_batch,
        }
    }

    #[test]
    fn the_sessions_are_what_is_left_after_the_weights_buffers_and_one_batch() {
        let c = plan().capacity(&budget(4_000, 8)).expect("fits");
        // 8 × (10 + 20) + min(4, 8) × 5 = 260.
        assert_eq!(c.batch, 260);
        assert_eq!(c.usable, 2_000);
        assert_eq!(c.fixed, 1_360);
        assert_eq!(c.sessions, Some((2_000 - 1_360) / 7));
        // The text stage below its own bound counts its rows.
        assert_eq!(plan().batch_bytes(2), 2 * 30 + 2 * 5);
    }

    #[test]
    fn a_plan_that_does_not_fit_names_every_part_and_the_batch_that_would() {
        // 2 × 1_200 × 0.5 = 1_200 usable: 1_100 fixed besides the batch.
        let e = plan().capacity(&budget(2_400, 8)).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("weights") && text.contains("a batch of 8"),
            "{text}"
        );
        // b rows cost 30b + 5·min(b, 4); 1_100 + that + 7 ≤ 1_200 holds up to b = 2.
        assert!(
            text.contains("a batch of at most 2 (--max-batch) fits"),
            "{text}"
        );
        let e = plan().capacity(&budget(1_000, 8)).unwrap_err();
        assert!(e.to_string().contains("no batch size fits"), "{e}");
    }

    #[test]
    fn sessions_that_hold_nothing_on_the_device_are_not_bounded_by_it() {
        let p = MemoryPlan {
            per_session: 0,
            ..plan()
        };
        assert_eq!(p.capacity(&budget(4_000, 8)).expect("fits").sessions, None);
    }

    #[test]
    fn a_utilization_outside_zero_to_one_is_refused() {
        for u in [0.0, -0.1, 1.5, f64::NAN] {
            let b = DeviceBudget {
                utilization: u,
                ..budget(4_000, 8)
            };
            assert!(matches!(
                plan().capacity(&b),
                Err(PlanError::Utilization(_))
            ));
        }
    }
}
