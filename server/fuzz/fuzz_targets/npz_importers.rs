//! The `.npz` importers (G1 npz, SMPL / AMASS / HybrIK npz) on arbitrary bytes.
//! The body is `exbody_fuzz_targets::npz_importers` (the stable smoke runs it too).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| exbody_fuzz_targets::npz_importers(data));
