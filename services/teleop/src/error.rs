//! Error type of the teleop crate.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum TeleopError {
    /// A command, axis or time value is NaN or infinite.
    NonFinite { what: &'static str, value: f64 },
    /// A file could not be read.
    Io { file: String, message: String },
    /// A TOML file does not parse (the message carries line and column).
    Parse { file: String, message: String },
    /// A profile segment is invalid.
    Segment {
        file: String,
        index: usize,
        field: &'static str,
        reason: String,
    },
    /// The profile as a whole is invalid (e.g. empty, or does not end at rest).
    Profile { file: String, reason: String },
    /// A limits or mapping config value is invalid.
    BadConfig { field: &'static str, reason: String },
}

impl fmt::Display for TeleopError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TeleopError::NonFinite { what, value } => {
                write!(f, "teleop: {what} = {value} is not a finite number")
            }
            TeleopError::Io { file, message } => write!(f, "{file}: {message}"),
            TeleopError::Parse { file, message } => write!(f, "{file}: {message}"),
            TeleopError::Segment {
                file,
                index,
                field,
                reason,
            } => write!(f, "{file}: segment {index}, field `{field}`: {reason}"),
            TeleopError::Profile { file, reason } => write!(f, "{file}: {reason}"),
            TeleopError::BadConfig { field, reason } => {
                write!(f, "teleop config: `{field}` {reason}")
            }
        }
    }
}

impl std::error::Error for TeleopError {}
