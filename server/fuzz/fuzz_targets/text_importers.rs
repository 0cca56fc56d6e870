//! The text importers (BVH, CMU ASF + AMC, DeepMimic character + motion, G1 CSV) on arbitrary
//! text: the first byte picks the importer, a NUL splits a two-file input (skeleton, motion).
#![no_main]

use exbody_motion::{
    BvhOptions, parse_amc, parse_asf, parse_bvh, parse_deepmimic_character, parse_deepmimic_motion, parse_g1_csv,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else { return };
    let text = String::from_utf8_lossy(rest);
    let (first, second) = text.split_once('\0').unwrap_or((&text, ""));
    match which % 4 {
        0 => {
            let _ = parse_bvh(&text, "fuzz.bvh", &BvhOptions::default());
        }
        1 => {
            if let Ok(asf) = parse_asf(first, "fuzz.asf") {
                let _ = parse_amc(second, &asf, "fuzz.amc", 120.0);
            }
        }
        2 => {
            if let Ok(character) = parse_deepmimic_character(first, "fuzz_character.txt") {
                let _ = parse_deepmimic_motion(second, &character, "fuzz_motion.txt");
            }
        }
        _ => {
            let _ = parse_g1_csv(&text, "fuzz.csv", 30.0);
        }
    }
});
