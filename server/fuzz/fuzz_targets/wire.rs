//! Every wire message kind decoded (and validated) from arbitrary bytes: an error, never a panic.
//! The body is `exbody_fuzz_targets::wire` (the stable smoke runs it too).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| exbody_fuzz_targets::wire(data));
