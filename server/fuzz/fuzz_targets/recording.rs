//! Session recordings read from arbitrary bytes (raw, or as blocks framed with the right
//! checksums): an error or a clean stop, never a panic; what reads writes back the same.
//! The body is `exbody_fuzz_targets::recording` (the stable smoke runs it too).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| exbody_fuzz_targets::recording(data));
