//! Every wire message kind decoded (and validated) from arbitrary bytes: an error, never a panic.
#![no_main]

use exbody_schema::{Control, HumanPoseFrame, MotionFrame, SessionInfo, TwinState, VelocityCommand, decode, peek_kind};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = peek_kind(data);
    let _ = decode::<MotionFrame>(data);
    let _ = decode::<HumanPoseFrame>(data);
    let _ = decode::<VelocityCommand>(data);
    let _ = decode::<Control>(data);
    let _ = decode::<TwinState>(data);
    let _ = decode::<SessionInfo>(data);
});
