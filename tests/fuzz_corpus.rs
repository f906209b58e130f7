//! Replays every committed fuzz input through its target's harness
//! (`fuzz-harness/`): the seed corpora of `fuzz/corpus/` and the inputs of
//! fixed crashes in `fuzz/regressions/`. So the test suite re-checks what
//! the fuzzers found, without building the cargo-fuzz targets.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

#[test]
fn every_committed_fuzz_input_decodes_without_panicking() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    for (name, run) in adawam_fuzz_harness::TARGETS {
        let mut seen = 0;
        for kind in ["corpus", "regressions"] {
            let Ok(dir) = std::fs::read_dir(root.join(kind).join(name)) else {
                continue;
            };
            for entry in dir {
                let path = entry.unwrap().path();
                let data = std::fs::read(&path).unwrap();
                let r = std::panic::catch_unwind(|| run(&data));
                assert!(r.is_ok(), "{name}: {} panicked", path.display());
                seen += 1;
            }
        }
        assert!(seen > 0, "no committed inputs for the fuzz target {name}");
    }
}
