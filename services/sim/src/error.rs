//! Errors of the simulator library.

use std::fmt;

/// Why a simulator call was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum SimError {
    /// An input value was NaN or infinite.
    NonFinite { what: &'static str },
    /// A parameter is outside its physical range.
    InvalidParameter {
        name: &'static str,
        value: f64,
        reason: &'static str,
    },
    /// The integration step is not in (0, max].
    InvalidStep { dt_s: f64, max_s: f64 },
    /// The state became non-finite (the integrator diverged).
    Diverged { time_s: f64 },
    /// The wheelchair model rejected an input or parameter.
    Wheelchair(String),
    /// The multibody arms: their description, reach or integration.
    Arms(String),
}

impl fmt::Display for SimError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SimError::NonFinite { what } => write!(f, "non-finite input: {what}"),
            SimError::InvalidParameter {
                name,
                value,
                reason,
            } => write!(f, "invalid parameter {name} = {value}: {reason}"),
            SimError::InvalidStep { dt_s, max_s } => {
                write!(f, "invalid step dt = {dt_s} s (must be in (0, {max_s}])")
            }
            SimError::Diverged { time_s } => {
                write!(f, "simulation state became non-finite at t = {time_s} s")
            }
            SimError::Wheelchair(msg) => write!(f, "wheelchair model: {msg}"),
            SimError::Arms(msg) => write!(f, "arms: {msg}"),
        }
    }
}

impl std::error::Error for SimError {}

/// Returns `Err(NonFinite)` unless every value is finite.
pub(crate) fn check_finite(what: &'static str, values: &[f64]) -> Result<(), SimError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(SimError::NonFinite { what })
    }
}
