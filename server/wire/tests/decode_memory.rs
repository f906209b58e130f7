//! Decoding a body never costs more than about 3× its size: the peak heap
//! while decoding, on top of the body itself, is at most twice the body.
//! (Before the bounded decoders, a msgpack array of small integers cost ~40×
//! and a JSON list of pixels 16–32×; `docs/performance.md` has the figures
//! from `cargo bench -p adawam-wire --bench decode_memory`.)

#[path = "../benches/bodies.rs"]
mod bodies;

use peak_alloc::PeakAlloc;

#[global_allocator]
static HEAP: PeakAlloc = PeakAlloc;

#[test]
fn decoding_a_16_mib_body_allocates_at_most_twice_its_size_on_top_of_it() {
    for bodies::Case {
        name,
        build,
        decode,
        accepted,
    } in bodies::cases()
    {
        let body = build();
        let base = HEAP.current_usage();
        HEAP.reset_peak_usage();
        let out = decode(&body);
        let peak = HEAP.peak_usage().saturating_sub(base);
        assert_eq!(out.is_ok(), accepted, "{name}: {:?}", out.err());
        drop(out);
        assert!(
            peak <= 2 * body.len(),
            "{name}: decoding {} bytes peaked at {} bytes more ({:.2}x)",
            body.len(),
            peak,
            peak as f64 / body.len() as f64
        );
    }
}
