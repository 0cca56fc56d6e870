//! Motion references: the built-in procedural program now; importers and retargeting later.
//! No I/O: sources hand in text or bytes.

pub mod builtin;

pub use builtin::{BuiltinProgram, BUILTIN_MOTIONS_TOML};

#[derive(Debug, thiserror::Error)]
pub enum MotionError {
    #[error("built-in motions: {0}")]
    Builtin(String),
}
