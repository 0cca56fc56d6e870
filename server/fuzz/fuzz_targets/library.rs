//! Motion library files (`.exmotion`) decoded from arbitrary bytes.
//! The body is `exbody_fuzz_targets::library` (the stable smoke runs it too).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| exbody_fuzz_targets::library(data));
