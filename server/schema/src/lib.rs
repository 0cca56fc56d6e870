//! The wire schema of exbody, defined once and versioned.
//!
//! Every message on the bus is a CBOR array `[schema_version, kind, body]`, where `kind`
//! names the message type and `body` is a CBOR map of its fields. The Python mirror in
//! `motion_sources/exbody_msgs.py` encodes the same layout; a cross-language round-trip test
//! keeps the two from drifting.
//!
//! Modules are named by direction (`source_to_server`, `viewer_to_server`,
//! `server_to_viewer`). Decoding is strict: a wrong version, an unknown kind, a missing field,
//! a wrong length or a non-finite number is a [`SchemaError`], never a panic.

pub mod joints;
pub mod keys;
pub mod samples;
pub mod server_to_viewer;
pub mod source_to_server;
pub mod viewer_to_server;

use serde::{Serialize, de::DeserializeOwned};

pub use joints::{ACTION_DIM, EXBODY2_JOINTS, G1_JOINTS_29, G1_WRIST_JOINTS, KEY_BODIES, NUM_KEY_BODIES, NUM_WRISTS};
pub use server_to_viewer::{LinkPoses, ReplayStatus, SessionInfo, SourceHealthSeen, TwinState};
pub use source_to_server::{
    HUMAN_POSE_JOINTS, HumanPoseFrame, LookaheadFrame, MAX_LOOKAHEAD_FRAMES, MAX_LOOKAHEAD_SECS, MotionFrame, SourceHealth, VelocityCommand,
    VrPoseFrame, XrPose,
};
pub use viewer_to_server::{Control, ControlCommand, MAX_REPLAY_SPEED};

/// The schema version written by this build. Decoders refuse any other.
pub const SCHEMA_VERSION: u16 = 1;

/// Largest absolute value accepted for any physical quantity (m, rad, m/s, N·m).
pub const MAX_ABS_VALUE: f64 = 1.0e4;

/// Why a payload was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SchemaError {
    #[error("payload is not valid CBOR or does not match `{kind}`: {reason}")]
    Malformed { kind: String, reason: String },
    #[error("schema version {got} is not supported (this build speaks {SCHEMA_VERSION})")]
    Version { got: u64 },
    #[error("unknown message kind `{0}`")]
    UnknownKind(String),
    #[error("message kind `{got}` where `{expected}` was expected")]
    WrongKind { expected: &'static str, got: String },
    #[error("`{field}` has {got} values, expected {expected}")]
    WrongLength { field: &'static str, expected: usize, got: usize },
    #[error("`{field}`[{index}] is not finite or out of range: {value}")]
    BadValue { field: &'static str, index: usize, value: f64 },
    #[error("`{field}`: {reason}")]
    Invalid { field: &'static str, reason: String },
}

/// A message type of the schema.
pub trait Message: Serialize + DeserializeOwned {
    /// The `kind` tag on the wire.
    const KIND: &'static str;
    /// Semantic checks after decoding (lengths, finiteness, ranges).
    fn validate(&self) -> Result<(), SchemaError>;
}

/// Every kind this schema defines, for tools that list or route messages.
pub const ALL_KINDS: [&str; 9] = [
    MotionFrame::KIND,
    HumanPoseFrame::KIND,
    VelocityCommand::KIND,
    VrPoseFrame::KIND,
    SourceHealth::KIND,
    Control::KIND,
    TwinState::KIND,
    LinkPoses::KIND,
    SessionInfo::KIND,
];

/// Encodes a message as `[version, kind, body]`.
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(256);
    // Writing into a Vec cannot fail and every schema type serialises.
    let envelope = (SCHEMA_VERSION, M::KIND, msg);
    if let Err(e) = ciborium::into_writer(&envelope, &mut out) {
        // Serialising plain structs into memory has no failure mode; keep the payload empty
        // so a decoder reports it rather than crashing the sender.
        debug_assert!(false, "CBOR encoding failed: {e}");
        out.clear();
    }
    out
}

/// Reads the envelope only: `(version, kind)`.
pub fn peek_kind(payload: &[u8]) -> Result<String, SchemaError> {
    let (version, kind, _body): (u64, String, ciborium::Value) = ciborium::from_reader(payload)
        .map_err(|e| SchemaError::Malformed { kind: "envelope".into(), reason: e.to_string() })?;
    if version != u64::from(SCHEMA_VERSION) {
        return Err(SchemaError::Version { got: version });
    }
    if !ALL_KINDS.contains(&kind.as_str()) {
        return Err(SchemaError::UnknownKind(kind));
    }
    Ok(kind)
}

/// Decodes and validates a message of type `M`.
pub fn decode<M: Message>(payload: &[u8]) -> Result<M, SchemaError> {
    let (version, kind, body): (u64, String, ciborium::Value) = ciborium::from_reader(payload)
        .map_err(|e| SchemaError::Malformed { kind: M::KIND.into(), reason: e.to_string() })?;
    if version != u64::from(SCHEMA_VERSION) {
        return Err(SchemaError::Version { got: version });
    }
    if kind != M::KIND {
        return if ALL_KINDS.contains(&kind.as_str()) {
            Err(SchemaError::WrongKind { expected: M::KIND, got: kind })
        } else {
            Err(SchemaError::UnknownKind(kind))
        };
    }
    let msg: M = body
        .deserialized()
        .map_err(|e| SchemaError::Malformed { kind: M::KIND.into(), reason: e.to_string() })?;
    msg.validate()?;
    Ok(msg)
}

/// Checks a vector field: exact length (when given) and every value finite and in range.
pub fn check_values(
    field: &'static str,
    values: &[f64],
    expected_len: Option<usize>,
) -> Result<(), SchemaError> {
    if let Some(expected) = expected_len {
        if values.len() != expected {
            return Err(SchemaError::WrongLength { field, expected, got: values.len() });
        }
    }
    for (index, &value) in values.iter().enumerate() {
        if !value.is_finite() || value.abs() > MAX_ABS_VALUE {
            return Err(SchemaError::BadValue { field, index, value });
        }
    }
    Ok(())
}

/// Checks a unit quaternion (w, x, y, z): finite and of norm within 1 ± 1e-3.
pub fn check_quat(field: &'static str, q: &[f64; 4]) -> Result<(), SchemaError> {
    check_values(field, q, Some(4))?;
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > 1.0e-3 {
        return Err(SchemaError::Invalid {
            field,
            reason: format!("quaternion norm {norm:.6} is not 1"),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests;
