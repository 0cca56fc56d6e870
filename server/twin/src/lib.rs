//! The G1 physics twin: the rapier simulation of the model `exbody-control` prepares.
//!
//! No I/O: callers hand in the URDF text and the config text. See `server/config/g1_twin.toml`.
//! What controllers share (config, model, kinematics, sensors, the `Controller` trait) lives
//! in `exbody-control` and is re-exported here for the twin's users.

pub mod twin;

pub use exbody_control::{
    AnkleBalanceConfig, ControlInput, Controller, DEFAULT_CONFIG_TOML, G1Model, Gains, KeypointFk, Kinematics, RawState,
    ReferencePd, Sensors, TwinConfig, TwinError, WristCommand, WristState, config, control, heading_yaw, kinematics, model,
    prepare_model, sensors,
};
pub use twin::Twin;

#[cfg(test)]
mod tests;
