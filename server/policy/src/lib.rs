//! Policy runtime: ONNX policies described by a manifest, behind the twin's `Controller` trait.
//!
//! No I/O: callers hand in the ONNX bytes and the manifest text (see `policies/README.md` for
//! the manifest format and `policies/*.toml` for the shipped manifests).
//!
//! - [`Manifest`]: the TOML beside each `.onnx`: joints (order, gains, default pose), action
//!   scale/clip, control rate, model tensor names and sizes, and the observation spec (an
//!   ordered list of terms with scale, clip and history, plus the history order).
//! - [`ObservationBuilder`]: one engine that builds every observation layout from the spec.
//! - [`OnnxPolicy`]: tract-onnx inference, action sanitising (non-finite / out-of-range values
//!   clamped and counted) and a [`PolicyHealth`] the loop reads to fall back to a standing
//!   controller.

pub mod joints;
pub mod manifest;
mod math;
mod metadata;
pub mod observation;
pub mod policy;
pub mod recogniser;
pub mod selection;

pub use joints::{G1_JOINTS_29, G1_WRIST_JOINTS, JointMap};
pub use manifest::{
    ActionSpec, AnchorSpec, HistoryInit, HistoryOrder, JointSpec, Manifest, ModelLocation, ModelSpec, ObsTerm,
    OtherJoints, OtherJointsMode, PhaseEncoding, PhaseSpec, PolicyKind, ReferenceSource, TermKind, WristHandling, YawAlignment,
};
pub use observation::{ModelReference, ObservationBuilder, ObservationInput, ObservationStats, ReferenceInput};
pub use policy::{FailReason, HealthMonitor, KeypointProvider, OnnxPolicy, PolicyHealth, PolicyStatus, ReferenceKeypointProvider};
pub use recogniser::{Pose as RecogniserPose, Recogniser, RecogniserManifest, RecogniserState, Recognition};
pub use selection::{Decision, Registry, RegistryEntry, Role, Selector, SelectorConfig};

/// Why a manifest or a policy was refused.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("manifest does not parse: {0}")]
    ManifestSyntax(String),
    #[error("manifest `{name}`: {reason}")]
    Manifest { name: String, reason: String },
    #[error("policy `{name}`: the ONNX model does not load: {reason}")]
    Onnx { name: String, reason: String },
    #[error("policy `{name}` does not match its manifest: {reason}")]
    Mismatch { name: String, reason: String },
    #[error("policy `{name}`: ONNX metadata `{key}` disagrees with the manifest: {reason}")]
    Metadata { name: String, key: String, reason: String },
}

#[cfg(test)]
mod tests;
