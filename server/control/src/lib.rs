//! What controllers, references and simulators share, without a physics engine: the twin
//! config, the G1 model prepared from its URDF and its forward kinematics, the sensors a
//! controller reads, the `Controller` trait and the reference PD. The twin crate simulates
//! with these; the policy runtime and the retargeter use them without building rapier.
//!
//! No I/O: callers hand in the URDF text and the config text. See `server/config/g1_twin.toml`.

pub mod config;
pub mod control;
pub mod kinematics;
pub mod model;
pub mod sensors;

pub use config::{AnkleBalanceConfig, Gains, TwinConfig};
pub use control::{ControlInput, Controller, ReferencePd, WristCommand};
pub use kinematics::{Kinematics, KeypointFk, heading_yaw};
pub use model::G1Model;
pub use sensors::{RawState, Sensors, WristState};

/// The default twin configuration shipped with the project.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../config/g1_twin.toml");

#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    #[error("twin config: {0}")]
    Config(String),
    #[error("G1 model: {0}")]
    Model(String),
    #[error("URDF does not parse: {0}")]
    Urdf(String),
}

/// Parses a URDF and prepares it for the twin.
pub fn prepare_model(urdf_text: &str, config: &TwinConfig) -> Result<G1Model, TwinError> {
    let robot = urdf_rs::read_from_string(urdf_text).map_err(|e| TwinError::Urdf(e.to_string()))?;
    G1Model::prepare(robot, config)
}
