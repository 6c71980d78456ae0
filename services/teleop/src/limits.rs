//! Command limits, validation and clamping.

use crate::error::TeleopError;
use serde::{Deserialize, Serialize};

/// A velocity command at the chair's rear-axle centre O.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Command {
    pub v_mps: f64,
    pub omega_radps: f64,
}

impl Command {
    pub const ZERO: Command = Command {
        v_mps: 0.0,
        omega_radps: 0.0,
    };
    pub fn new(v_mps: f64, omega_radps: f64) -> Self {
        Self { v_mps, omega_radps }
    }
}

/// Limits on teleop commands. Defaults: the paper's maximum tracked speeds (0.45 m/s, 0.3 rad/s, with a
/// 34.6 kg load); slow reversing (pulling the chair back) allowed down to -0.2 m/s; no acceleration limit
/// (the pusher has its own), set `accel_*` to rate-limit here too.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    pub v_max_mps: f64,
    /// Most negative forward speed allowed (<= 0; 0 forbids reversing).
    pub v_min_mps: f64,
    pub omega_max_radps: f64,
    pub accel_v_mps2: Option<f64>,
    pub accel_omega_radps2: Option<f64>,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            v_max_mps: 0.45,
            v_min_mps: -0.2,
            omega_max_radps: 0.3,
            accel_v_mps2: None,
            accel_omega_radps2: None,
        }
    }
}

fn bad(field: &'static str, reason: String) -> TeleopError {
    TeleopError::BadConfig { field, reason }
}

impl Limits {
    pub fn validate(&self) -> Result<(), TeleopError> {
        if !(self.v_max_mps.is_finite() && self.v_max_mps > 0.0) {
            return Err(bad(
                "v_max_mps",
                format!("= {} must be > 0", self.v_max_mps),
            ));
        }
        if !(self.v_min_mps.is_finite() && self.v_min_mps <= 0.0) {
            return Err(bad(
                "v_min_mps",
                format!("= {} must be <= 0", self.v_min_mps),
            ));
        }
        if !(self.omega_max_radps.is_finite() && self.omega_max_radps > 0.0) {
            return Err(bad(
                "omega_max_radps",
                format!("= {} must be > 0", self.omega_max_radps),
            ));
        }
        for (field, a) in [
            ("accel_v_mps2", self.accel_v_mps2),
            ("accel_omega_radps2", self.accel_omega_radps2),
        ] {
            if let Some(a) = a
                && !(a.is_finite() && a > 0.0)
            {
                return Err(bad(field, format!("= {a} must be > 0 (or absent)")));
            }
        }
        Ok(())
    }
}

/// Result of [`clamp_command`]: the command within limits and which parts were cut.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clamped {
    pub command: Command,
    pub v_clamped: bool,
    pub omega_clamped: bool,
}

impl Clamped {
    pub fn was_clamped(&self) -> bool {
        self.v_clamped || self.omega_clamped
    }
}

/// Rejects NaN/inf, clamps out-of-range values into the limits and reports what was clamped.
pub fn clamp_command(
    v_mps: f64,
    omega_radps: f64,
    limits: &Limits,
) -> Result<Clamped, TeleopError> {
    limits.validate()?;
    if !v_mps.is_finite() {
        return Err(TeleopError::NonFinite {
            what: "v_mps",
            value: v_mps,
        });
    }
    if !omega_radps.is_finite() {
        return Err(TeleopError::NonFinite {
            what: "omega_radps",
            value: omega_radps,
        });
    }
    let v = v_mps.clamp(limits.v_min_mps, limits.v_max_mps);
    let w = omega_radps.clamp(-limits.omega_max_radps, limits.omega_max_radps);
    Ok(Clamped {
        command: Command::new(v, w),
        v_clamped: v != v_mps,
        omega_clamped: w != omega_radps,
    })
}

/// Optional acceleration limiting of a command stream (only where `Limits` sets `accel_*`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RateLimiter {
    last: Command,
}

impl RateLimiter {
    pub fn new(start: Command) -> Self {
        Self { last: start }
    }

    pub fn last(&self) -> Command {
        self.last
    }

    /// Moves from the last output toward `target` by at most `accel * dt_s` per channel.
    pub fn apply(
        &mut self,
        target: Command,
        dt_s: f64,
        limits: &Limits,
    ) -> Result<Command, TeleopError> {
        if !(dt_s.is_finite() && dt_s >= 0.0) {
            return Err(TeleopError::NonFinite {
                what: "dt_s",
                value: dt_s,
            });
        }
        let step = |from: f64, to: f64, a: Option<f64>| match a {
            Some(a) => from + (to - from).clamp(-a * dt_s, a * dt_s),
            None => to,
        };
        self.last = Command::new(
            step(self.last.v_mps, target.v_mps, limits.accel_v_mps2),
            step(
                self.last.omega_radps,
                target.omega_radps,
                limits.accel_omega_radps2,
            ),
        );
        Ok(self.last)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_range_passes_unchanged() {
        let c = clamp_command(0.2, -0.1, &Limits::default()).unwrap();
        assert_eq!(c.command, Command::new(0.2, -0.1));
        assert!(!c.was_clamped());
    }

    #[test]
    fn out_of_range_is_clamped_and_reported() {
        let l = Limits::default();
        let c = clamp_command(1.0, -2.0, &l).unwrap();
        assert_eq!(c.command, Command::new(0.45, -0.3));
        assert!(c.v_clamped && c.omega_clamped);
        let c = clamp_command(-1.0, 0.0, &l).unwrap();
        assert_eq!(c.command.v_mps, -0.2);
        assert!(c.v_clamped && !c.omega_clamped);
        let no_reverse = Limits {
            v_min_mps: 0.0,
            ..l
        };
        assert_eq!(
            clamp_command(-0.1, 0.0, &no_reverse).unwrap().command.v_mps,
            0.0
        );
    }

    #[test]
    fn non_finite_is_an_error() {
        let l = Limits::default();
        let e = clamp_command(f64::NAN, 0.0, &l).unwrap_err();
        assert!(matches!(e, TeleopError::NonFinite { what: "v_mps", .. }));
        assert!(e.to_string().contains("v_mps"));
        assert!(clamp_command(0.0, f64::INFINITY, &l).is_err());
        assert!(clamp_command(0.0, f64::NEG_INFINITY, &l).is_err());
    }

    #[test]
    fn bad_limits_are_rejected() {
        for l in [
            Limits {
                v_max_mps: 0.0,
                ..Default::default()
            },
            Limits {
                v_min_mps: 0.1,
                ..Default::default()
            },
            Limits {
                omega_max_radps: f64::NAN,
                ..Default::default()
            },
            Limits {
                accel_v_mps2: Some(-1.0),
                ..Default::default()
            },
        ] {
            assert!(clamp_command(0.0, 0.0, &l).is_err(), "{l:?}");
        }
    }

    #[test]
    fn limits_from_toml_use_defaults_and_reject_typos() {
        let l: Limits = toml::from_str("v_max_mps = 0.3\naccel_v_mps2 = 0.2\n").unwrap();
        assert_eq!(l.v_max_mps, 0.3);
        assert_eq!(l.omega_max_radps, 0.3);
        assert_eq!(l.accel_v_mps2, Some(0.2));
        assert!(toml::from_str::<Limits>("vmax = 1\n").is_err());
    }

    #[test]
    fn rate_limiter_bounds_the_change_per_tick() {
        let l = Limits {
            accel_v_mps2: Some(0.2),
            ..Default::default()
        };
        let mut r = RateLimiter::default();
        let c = r.apply(Command::new(0.4, 0.3), 0.02, &l).unwrap();
        assert!((c.v_mps - 0.004).abs() < 1e-12);
        assert_eq!(c.omega_radps, 0.3, "no omega limit configured");
        for _ in 0..200 {
            r.apply(Command::new(0.4, 0.3), 0.02, &l).unwrap();
        }
        assert!((r.last().v_mps - 0.4).abs() < 1e-12);
        assert!(r.apply(Command::ZERO, f64::NAN, &l).is_err());
    }
}
