//! Motion library files (`.exmotion`) decoded from arbitrary bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = exbody_motion::library::decode(data);
});
