//! cargo-fuzz target: [`adawam_fuzz_harness::image_decode`] (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| adawam_fuzz_harness::image_decode(data));
