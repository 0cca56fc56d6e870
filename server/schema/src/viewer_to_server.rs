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
}

impl Message for Control {
    const KIND: &'static str = "control";

    fn validate(&self) -> Result<(), SchemaError> {
        match &self.command {
            ControlCommand::SelectSource { name } if name.is_empty() => {
                Err(SchemaError::Invalid { field: "command.name", reason: "empty source".into() })
            }
            _ => Ok(()),
        }
    }
}
