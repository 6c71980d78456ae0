//! Motor-driver watchdog: the drive applies the newest ball-torque command while it is fresh, holds it
//! while it is at most `hold_s` old, and applies zero torque after that (design brief: "sim motor
//! driver: hold the last torque for at most 20 ms, then zero").

use serde::{Deserialize, Serialize};

use crate::error::{SimError, check_finite};

/// Watchdog configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WatchdogConfig {
    /// Oldest command age that is still applied (held); older commands give zero torque.
    pub hold_s: f64,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self { hold_s: 0.020 }
    }
}

/// What the watchdog is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum WatchdogStatus {
    /// No command received yet: zero torque.
    NoCommand,
    /// Command age within `hold_s`: applied.
    Active,
    /// Command too old: zero torque.
    TimedOut,
}

/// Watchdog on the ball-torque command `[x, y, yaw]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotorWatchdog {
    config: WatchdogConfig,
    last: Option<(f64, [f64; 3])>,
}

impl MotorWatchdog {
    /// New watchdog with no command.
    pub fn new(config: WatchdogConfig) -> Result<Self, SimError> {
        if !(config.hold_s.is_finite() && config.hold_s >= 0.0) {
            return Err(SimError::InvalidParameter {
                name: "hold_s",
                value: config.hold_s,
                reason: "must be finite and >= 0",
            });
        }
        Ok(Self { config, last: None })
    }

    /// Records a command stamped `stamp_s`. A non-finite command is rejected and does not refresh the
    /// watchdog (so a producer of NaNs times out instead of driving the motors).
    pub fn command(&mut self, stamp_s: f64, torque_nm: [f64; 3]) -> Result<(), SimError> {
        check_finite("ball torque command", &torque_nm)?;
        check_finite("ball torque command stamp", &[stamp_s])?;
        // Out-of-order (older) commands are ignored: the newest one wins.
        if let Some((t, _)) = self.last
            && stamp_s < t
        {
            return Ok(());
        }
        self.last = Some((stamp_s, torque_nm));
        Ok(())
    }

    /// Status at time `now_s`.
    pub fn status(&self, now_s: f64) -> WatchdogStatus {
        match self.last {
            None => WatchdogStatus::NoCommand,
            Some((t, _)) if now_s - t <= self.config.hold_s + 1e-12 => WatchdogStatus::Active,
            Some(_) => WatchdogStatus::TimedOut,
        }
    }

    /// Torque to apply at time `now_s`.
    pub fn output(&self, now_s: f64) -> [f64; 3] {
        match (self.status(now_s), self.last) {
            (WatchdogStatus::Active, Some((_, tau))) => tau,
            _ => [0.0; 3],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_then_zeroes() {
        let mut w = MotorWatchdog::new(WatchdogConfig::default()).unwrap();
        assert_eq!(w.output(0.0), [0.0; 3]);
        assert_eq!(w.status(0.0), WatchdogStatus::NoCommand);
        w.command(1.0, [10.0, -5.0, 1.0]).unwrap();
        assert_eq!(w.output(1.0), [10.0, -5.0, 1.0]);
        assert_eq!(w.output(1.019), [10.0, -5.0, 1.0]);
        assert_eq!(w.output(1.020), [10.0, -5.0, 1.0]);
        assert_eq!(w.output(1.021), [0.0; 3]);
        assert_eq!(w.status(1.021), WatchdogStatus::TimedOut);
        // A fresh command re-arms it.
        w.command(1.03, [1.0, 2.0, 3.0]).unwrap();
        assert_eq!(w.output(1.04), [1.0, 2.0, 3.0]);
        // An older command does not replace the newer one.
        w.command(1.0, [9.0, 9.0, 9.0]).unwrap();
        assert_eq!(w.output(1.04), [1.0, 2.0, 3.0]);
    }

    #[test]
    fn nan_rejected_and_times_out() {
        let mut w = MotorWatchdog::new(WatchdogConfig { hold_s: 0.005 }).unwrap();
        w.command(0.0, [1.0, 1.0, 1.0]).unwrap();
        assert!(w.command(0.004, [f64::NAN, 0.0, 0.0]).is_err());
        assert_eq!(w.output(0.005), [1.0, 1.0, 1.0]);
        assert_eq!(w.output(0.006), [0.0; 3]);
        assert!(MotorWatchdog::new(WatchdogConfig { hold_s: -1.0 }).is_err());
    }
}
