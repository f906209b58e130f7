//! Criterion benchmark of the batched adaptive step on the embedded default
//! model: B = 1, 4, 16, 32 sessions per step, for
//!
//! * `action_only`: neither reasoning module runs;
//! * `adaptive_vr25`: exactly one row in four fires `<VR>` (rotating across
//!   iterations, so B = 1 also averages 25%); `<TR>` is off so the case
//!   isolates visual reasoning;
//! * `always_visual`: every row fires `<VR>`.
//!
//! Run: `cargo bench -p adawam-models --bench adaptive_step`
//! (thread count: `ADAWAM_TORCH_THREADS`, default libtorch's).

#![allow(clippy::unwrap_used, clippy::expect_used)]
// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::cell::Cell;

use adawam_models::{AdaWam, Observation, ReasoningMode, RuntimeOptions, StagedModel, StepRequest};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

const BATCHES: [usize; 4] = [1, 4, 16, 32];

fn bench(c: &mut Criterion) {
    if let Some(n) = std::env::var("ADAWAM_TORCH_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        adawam_models::runtime::set_threads(n);
    }
    let model = AdaWam::load_embedded(&RuntimeOptions::default()).expect("embedded model");
    let spec = model.config().observation.clone();
    let obs: Vec<_> = (0..32)
        .map(|v| {
            model
                .prepare(&Observation::synthetic(&spec, v))
                .expect("observation")
        })
        .collect();
    let episodes: Vec<_> = (0..32)
        .map(|i| {
            model
                .new_episode(
                    "put both the red cube and the blue cylinder in the basket",
                    i,
                )
                .expect("episode")
        })
        .collect();

    let mut group = c.benchmark_group("adaptive_step");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_millis(500));
    group.measurement_time(std::time::Duration::from_secs(3));
    type ModeOf = fn(usize, usize) -> ReasoningMode;
    let cases: [(&str, ModeOf); 3] = [
        ("action_only", |_, _| ReasoningMode::ActionOnly),
        ("adaptive_vr25", |row, iter| ReasoningMode::Forced {
            text: false,
            visual: (row + iter) % 4 == 0,
        }),
        ("always_visual", |_, _| ReasoningMode::Forced {
            text: false,
            visual: true,
        }),
    ];
    for (name, mode_of) in cases {
        for b in BATCHES {
            group.throughput(Throughput::Elements(b as u64));
            let iter = Cell::new(0usize);
            group.bench_with_input(BenchmarkId::new(name, b), &b, |bench, &b| {
                bench.iter(|| {
                    let j = iter.get();
                    iter.set(j + 1);
                    let batch: Vec<StepRequest<'_>> = (0..b)
                        .map(|i| StepRequest {
                            episode: &episodes[i],
                            observation: &obs[i],
                            mode: mode_of(i, j),
                            return_dreams: false,
                        })
                        .collect();
                    model.step(&batch).expect("step")
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
