//! Gamepad mapping as a pure function: stick axes in [-1, 1] -> (v, omega), with a deadzone and an
//! enable (dead-man) button like ROS `teleop_twist_joy`. Reading the device (gilrs) is the binary's job.

use crate::error::TeleopError;
use crate::limits::{Command, Limits, clamp_command};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GamepadConfig {
    /// Axis magnitude below which the stick reads as centred (worn sticks rarely rest at 0).
    pub deadzone: f64,
    /// Exponent of the response curve after the deadzone (1 = linear, 2 = finer control near centre).
    pub expo: f64,
    /// Full-stick speeds (clamped again by the limits).
    pub v_full_mps: f64,
    pub omega_full_radps: f64,
    /// Full-stick back speed (magnitude).
    pub v_back_full_mps: f64,
    /// Require the enable button (zero command without it).
    pub require_enable: bool,
    /// Flip axes whose hardware sign is opposite (forward = +1, left = +1 expected).
    pub invert_v: bool,
    pub invert_omega: bool,
}

impl Default for GamepadConfig {
    fn default() -> Self {
        Self {
            deadzone: 0.1,
            expo: 1.0,
            v_full_mps: 0.45,
            omega_full_radps: 0.3,
            v_back_full_mps: 0.2,
            require_enable: true,
            invert_v: false,
            invert_omega: false,
        }
    }
}

impl GamepadConfig {
    pub fn validate(&self) -> Result<(), TeleopError> {
        if !(self.deadzone >= 0.0 && self.deadzone < 1.0) {
            return Err(TeleopError::BadConfig {
                field: "deadzone",
                reason: format!("= {} must be in [0, 1)", self.deadzone),
            });
        }
        if !(self.expo.is_finite() && self.expo >= 1.0) {
            return Err(TeleopError::BadConfig {
                field: "expo",
                reason: format!("= {} must be >= 1", self.expo),
            });
        }
        for (field, v) in [
            ("v_full_mps", self.v_full_mps),
            ("omega_full_radps", self.omega_full_radps),
            ("v_back_full_mps", self.v_back_full_mps),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(TeleopError::BadConfig {
                    field,
                    reason: format!("= {v} must be >= 0"),
                });
            }
        }
        Ok(())
    }
}

/// Deadzone with rescaling (so the output is continuous at the deadzone edge and reaches +-1), then expo.
pub fn shape_axis(a: f64, deadzone: f64, expo: f64) -> f64 {
    let a = a.clamp(-1.0, 1.0);
    if a.abs() <= deadzone {
        return 0.0;
    }
    let x = (a.abs() - deadzone) / (1.0 - deadzone);
    a.signum() * x.powf(expo)
}

/// Maps the stick axes (forward, left) to a command. NaN/inf axes are an error (a glitching driver must
/// not move the chair); axes beyond [-1, 1] are clamped.
pub fn gamepad_command(
    axis_v: f64,
    axis_omega: f64,
    enable: bool,
    cfg: &GamepadConfig,
    limits: &Limits,
) -> Result<Command, TeleopError> {
    cfg.validate()?;
    if !axis_v.is_finite() {
        return Err(TeleopError::NonFinite {
            what: "axis_v",
            value: axis_v,
        });
    }
    if !axis_omega.is_finite() {
        return Err(TeleopError::NonFinite {
            what: "axis_omega",
            value: axis_omega,
        });
    }
    if cfg.require_enable && !enable {
        return Ok(Command::ZERO);
    }
    let sv = if cfg.invert_v { -1.0 } else { 1.0 };
    let sw = if cfg.invert_omega { -1.0 } else { 1.0 };
    let a = sv * shape_axis(axis_v, cfg.deadzone, cfg.expo);
    let b = sw * shape_axis(axis_omega, cfg.deadzone, cfg.expo);
    let v = if a >= 0.0 {
        a * cfg.v_full_mps
    } else {
        a * cfg.v_back_full_mps
    };
    Ok(clamp_command(v, b * cfg.omega_full_radps, limits)?.command)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(v: f64, w: f64) -> Command {
        gamepad_command(v, w, true, &GamepadConfig::default(), &Limits::default()).unwrap()
    }

    #[test]
    fn deadzone_and_full_stick() {
        assert_eq!(cmd(0.05, -0.09), Command::ZERO);
        assert_eq!(cmd(1.0, 0.0), Command::new(0.45, 0.0));
        assert_eq!(cmd(0.0, -1.0), Command::new(0.0, -0.3));
        assert_eq!(cmd(-1.0, 0.0).v_mps, -0.2);
        // Continuous at the deadzone edge, linear after it.
        assert!(cmd(0.1000001, 0.0).v_mps < 1e-6);
        assert!((cmd(0.55, 0.0).v_mps - 0.225).abs() < 1e-12);
        // Out-of-range axes are clamped, not extrapolated.
        assert_eq!(cmd(3.0, 0.0), Command::new(0.45, 0.0));
    }

    #[test]
    fn enable_button_and_limits() {
        let cfg = GamepadConfig::default();
        assert_eq!(
            gamepad_command(1.0, 1.0, false, &cfg, &Limits::default()).unwrap(),
            Command::ZERO
        );
        let tight = Limits {
            v_max_mps: 0.2,
            ..Default::default()
        };
        assert_eq!(
            gamepad_command(1.0, 0.0, true, &cfg, &tight).unwrap().v_mps,
            0.2
        );
        let no_enable = GamepadConfig {
            require_enable: false,
            invert_omega: true,
            ..cfg
        };
        assert_eq!(
            gamepad_command(0.0, 1.0, false, &no_enable, &Limits::default()).unwrap(),
            Command::new(0.0, -0.3)
        );
    }

    #[test]
    fn expo_softens_the_centre() {
        let soft = GamepadConfig {
            expo: 2.0,
            ..Default::default()
        };
        let c = gamepad_command(0.55, 0.0, true, &soft, &Limits::default()).unwrap();
        assert!((c.v_mps - 0.45 * 0.25).abs() < 1e-12);
    }

    #[test]
    fn non_finite_axes_are_errors() {
        let cfg = GamepadConfig::default();
        let l = Limits::default();
        assert!(matches!(
            gamepad_command(f64::NAN, 0.0, true, &cfg, &l),
            Err(TeleopError::NonFinite { what: "axis_v", .. })
        ));
        assert!(gamepad_command(0.0, f64::INFINITY, false, &cfg, &l).is_err());
        let bad = GamepadConfig {
            deadzone: 1.0,
            ..cfg
        };
        assert!(gamepad_command(0.0, 0.0, true, &bad, &l).is_err());
    }
}
