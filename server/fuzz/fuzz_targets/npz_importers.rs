//! The `.npz` importers (G1 npz, SMPL / AMASS / HybrIK npz) on arbitrary bytes.
#![no_main]

use exbody_motion::{SmplOptions, parse_amass_npz, parse_g1_npz, parse_hybrik_npz, parse_smpl_npz};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let opts = SmplOptions::default();
    let _ = parse_g1_npz(data, "fuzz.npz", None);
    let _ = parse_smpl_npz(data, "fuzz.npz", &opts);
    let _ = parse_amass_npz(data, "fuzz.npz", &opts);
    let _ = parse_hybrik_npz(data, "fuzz.npz", &opts);
});
