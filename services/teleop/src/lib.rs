//! Teleoperation.
