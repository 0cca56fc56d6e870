//! Integration tests of the server crate, one test binary, a file per concept: the loop, its
//! inputs and the bus (`bus.rs`), controllers in the loop (`controllers.rs`), recordings and
//! replays (`recording.rs`), the fidelity harness and observations (`fidelity.rs`), the trackers
//! following motion sources (`mimicry.rs`); shared helpers in `support.rs`.

#[path = "../common/mod.rs"]
mod common;
use common::{needed, repo_root};

mod bus;
mod controllers;
mod fidelity;
mod mimicry;
mod recording;
mod support;

// The helpers each file defines, for the others.
#[allow(unused_imports)]
use {bus::*, controllers::*, fidelity::*, mimicry::*, recording::*, support::*};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use exbody::rt::{Inputs, LiveInputs, RtLoop, SimClock, SinkQueue};
use exbody_motion::BuiltinProgram;
use exbody_schema::{
    Control, ControlCommand, HumanPoseFrame, MotionFrame, SessionInfo, TwinState, VelocityCommand, decode, encode, samples,
};
use exbody_twin::{Controller, ReferencePd, Twin, TwinConfig};
use zenoh::Wait;
