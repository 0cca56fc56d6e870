//! The one error type of the crate. Every importer error names the source (the `name` the
//! caller passed, e.g. a file name) and where in it: a line (text formats), a frame index, or
//! an array (`.npz`).

/// Why motion data was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    /// The built-in motion program (`builtin_motions.toml`).
    #[error("built-in motions: {0}")]
    Builtin(String),
    /// A text format, at a 1-based line.
    #[error("{source_name} line {line}: {msg}")]
    Line { source_name: String, line: usize, msg: String },
    /// A frame (0-based index) of a source without useful line numbers (JSON frames).
    #[error("{source_name} frame {frame}: {msg}")]
    Frame { source_name: String, frame: usize, msg: String },
    /// An array of a `.npz` archive (the message says which frame or element where it matters).
    #[error("{source_name} array `{array}`: {msg}")]
    Array { source_name: String, array: String, msg: String },
    /// The input as a whole: empty, not the expected container, a missing section or array.
    #[error("{source_name}: {msg}")]
    Invalid { source_name: String, msg: String },
}

impl MotionError {
    pub(crate) fn line(source_name: &str, line: usize, msg: impl Into<String>) -> Self {
        Self::Line { source_name: source_name.to_owned(), line, msg: msg.into() }
    }

    pub(crate) fn frame(source_name: &str, frame: usize, msg: impl Into<String>) -> Self {
        Self::Frame { source_name: source_name.to_owned(), frame, msg: msg.into() }
    }

    pub(crate) fn array(source_name: &str, array: &str, msg: impl Into<String>) -> Self {
        Self::Array { source_name: source_name.to_owned(), array: array.to_owned(), msg: msg.into() }
    }

    pub(crate) fn invalid(source_name: &str, msg: impl Into<String>) -> Self {
        Self::Invalid { source_name: source_name.to_owned(), msg: msg.into() }
    }
}
