//! Error types of the planner crate.

use std::fmt;

/// Errors while reading, parsing or writing a map (PGM image + YAML sidecar).
///
/// Every variant names the file so that a user with several maps sees which one is broken.
#[derive(Debug, Clone, PartialEq)]
pub enum MapError {
    /// The file could not be read or written.
    Io { file: String, message: String },
    /// The PGM image is malformed (bad magic, bad header field, truncated data, ...).
    Pgm { file: String, reason: String },
    /// A line of the YAML sidecar is outside the supported subset or malformed.
    Yaml {
        file: String,
        line: usize,
        reason: String,
    },
    /// A required YAML key is missing.
    MissingKey { file: String, key: &'static str },
    /// A YAML key has a value of the wrong type or out of range.
    BadValue {
        file: String,
        key: String,
        reason: String,
    },
    /// A grid built in memory is inconsistent (e.g. cell count does not match width x height).
    InvalidGrid { reason: String },
}

impl fmt::Display for MapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MapError::Io { file, message } => write!(f, "map file {file}: {message}"),
            MapError::Pgm { file, reason } => write!(f, "PGM image {file}: {reason}"),
            MapError::Yaml { file, line, reason } => {
                write!(f, "map YAML {file}, line {line}: {reason}")
            }
            MapError::MissingKey { file, key } => {
                write!(f, "map YAML {file}: missing required key `{key}`")
            }
            MapError::BadValue { file, key, reason } => {
                write!(f, "map YAML {file}: key `{key}`: {reason}")
            }
            MapError::InvalidGrid { reason } => write!(f, "invalid grid: {reason}"),
        }
    }
}

impl std::error::Error for MapError {}

/// Errors of the planning layer (configuration, global planning).
#[derive(Debug, Clone, PartialEq)]
pub enum PlanError {
    /// A configuration value is out of range or not finite.
    BadConfig { field: &'static str, reason: String },
    /// An input pose or velocity is NaN or infinite.
    NonFinite { what: &'static str },
    /// The start pose is outside the map or inside an obstacle.
    StartInvalid { reason: String },
    /// The goal pose is outside the map, or the footprint at the goal collides.
    GoalInvalid { reason: String },
    /// A* exhausted the reachable space without reaching the goal.
    NoPath,
    /// A scenario file (start/goal poses) could not be read or parsed.
    Scenario { file: String, reason: String },
    /// A map error surfaced through the planning layer.
    Map(MapError),
}

impl fmt::Display for PlanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PlanError::BadConfig { field, reason } => {
                write!(f, "planner config: `{field}` {reason}")
            }
            PlanError::NonFinite { what } => write!(f, "planner: {what} is not finite"),
            PlanError::StartInvalid { reason } => write!(f, "planner: invalid start: {reason}"),
            PlanError::GoalInvalid { reason } => write!(f, "planner: invalid goal: {reason}"),
            PlanError::NoPath => write!(f, "planner: no collision-free path to the goal"),
            PlanError::Scenario { file, reason } => write!(f, "scenario {file}: {reason}"),
            PlanError::Map(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for PlanError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            PlanError::Map(e) => Some(e),
            _ => None,
        }
    }
}

impl From<MapError> for PlanError {
    fn from(e: MapError) -> Self {
        PlanError::Map(e)
    }
}
