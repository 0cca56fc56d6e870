//! The exbody server: the real-time loop and its I/O (zenoh bus, rerun viewer, recordings).
//! The core crates (`exbody-twin`, `exbody-motion`, `exbody-schema`) do no I/O; this one wires them.

pub mod assets;
pub mod bench;
pub mod bus;
pub mod cli;
pub mod eval;
pub mod feasibility;
pub mod fidelity;
pub mod motion_cli;
pub mod recording;
pub mod recordings_cli;
pub mod replay;
pub mod rt;
pub mod session;
pub mod viewer;
