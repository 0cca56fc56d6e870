//! Control messages from viewers (browser sessions, CLI tools) to the server.
//! They are applied between ticks and recorded.

use serde::{Deserialize, Serialize};

use crate::{Message, SchemaError};

/// One control request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Control {
    /// Who sent it (viewer session id, tool name).
    pub sender: String,
    /// Sender's own counter, so replies and logs can name the request.
    pub seq: u64,
    pub command: ControlCommand,
}

/// What a control request asks for. On the wire: `{"op": "<name>", ...fields}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum ControlCommand {
    /// Resume stepping after `Pause`.
    Resume,
    /// Hold the twin (no stepping) until `Resume`.
    Pause,
    /// Put the twin back in its default pose.
    Reset,
    /// Use the named motion source as the reference.
    SelectSource { name: String },
    /// Use the named controller/policy (empty name: automatic choice).
    SelectPolicy { name: String },
    /// Stop the session (the server shuts down cleanly).
    Shutdown,
    /// Live session: start a clip at this tick (the session's full recording runs anyway).
    StartRecording,
    /// Live session: end the clip before this tick and write it to
    /// `<recordings>/<session>-clip<N>.exrec`.
    StopRecording,
    /// Replay: show the state at this tick (clamped to the recording; forward by stepping,
    /// backward by replaying from the start: the states stay exact).
    Seek { tick: u64 },
    /// Replay: play at this many times real time, in (0, [`MAX_REPLAY_SPEED`]].
    SetSpeed { factor: f64 },
    /// Emergency stop: the twin stands (reference blended to standing, velocity zero) whatever
    /// the sources send, until `Release`.
    Estop,
    /// Ends an `Estop`: tracking resumes (blending back into the source).
    Release,
    /// Automatic selection: replace the policy registry with this text (the registry file's
    /// format). Refused with the reason when it does not parse or names a policy the session
    /// has not loaded; the running registry then stays. The server sends it itself when the
    /// registry file changes; the text is recorded, so a replay selects the same way.
    SetRegistry { toml: String },
}

/// Longest registry text a `set_registry` may carry (bytes).
pub const MAX_REGISTRY_BYTES: usize = 64 * 1024;

/// Fastest replay speed a viewer may ask for (`set_speed`).
pub const MAX_REPLAY_SPEED: f64 = 16.0;

impl Message for Control {
    const KIND: &'static str = "control";

    fn validate(&self) -> Result<(), SchemaError> {
        match &self.command {
            ControlCommand::SelectSource { name } if name.is_empty() => {
                Err(SchemaError::Invalid { field: "command.name", reason: "empty source".into() })
            }
            ControlCommand::SetSpeed { factor } if !(factor.is_finite() && *factor > 0.0 && *factor <= MAX_REPLAY_SPEED) => {
                Err(SchemaError::Invalid {
                    field: "command.factor",
                    reason: format!("speed factor {factor} is not in (0, {MAX_REPLAY_SPEED}]"),
                })
            }
            ControlCommand::SetRegistry { toml } if toml.len() > MAX_REGISTRY_BYTES => Err(SchemaError::Invalid {
                field: "command.toml",
                reason: format!("{} bytes of registry text, at most {MAX_REGISTRY_BYTES}", toml.len()),
            }),
            _ => Ok(()),
        }
    }
}
