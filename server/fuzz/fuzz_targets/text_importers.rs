//! The text importers (BVH, CMU ASF + AMC, DeepMimic character + motion, G1 CSV) on arbitrary
//! text: the first byte picks the importer, a NUL splits a two-file input (skeleton, motion).
//! The body is `exbody_fuzz_targets::text_importers` (the stable smoke runs it too).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| exbody_fuzz_targets::text_importers(data));
