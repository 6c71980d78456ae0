//! Teleoperation: velocity commands from a scripted profile, the keyboard or a gamepad, validated and
//! clamped. Pure code; the `teleop` binary does the device I/O (crossterm, gilrs) and publishing.
//!
//! - [`profile`]: TOML step / ramp / hold scripts, `Profile::command_at(t_s)`.
//! - [`limits`]: `Limits`, `clamp_command` (NaN/inf rejected, out-of-range clamped and reported),
//!   optional acceleration limiting.
//! - [`keyboard`]: `teleop_twist_keyboard`-style key state machine.
//! - [`gamepad`]: stick axes -> command with deadzone and enable button.

pub mod error;
pub mod gamepad;
pub mod keyboard;
pub mod limits;
/// The pipeline node (device I/O and publishing).
pub mod node;
pub mod profile;

pub use error::TeleopError;
pub use gamepad::{GamepadConfig, gamepad_command, shape_axis};
pub use keyboard::{KeyAction, KeyConfig, KeyTeleop};
pub use limits::{Clamped, Command, Limits, RateLimiter, clamp_command};
pub use profile::{Profile, ProfileSpec, Segment, SegmentKind, SegmentSpec};
