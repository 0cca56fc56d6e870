//! The TOML a user hands the server: policy manifests (with observation specs), the policy
//! registry, the recogniser manifest and the twin config; the first byte picks which.
//! The body is `exbody_fuzz_targets::manifests` (the stable smoke runs it too).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| exbody_fuzz_targets::manifests(data));
