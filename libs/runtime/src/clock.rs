//! The two clocks and the tick a step function sees.

use crate::error::{Error, Result};

/// How simulated time advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockMode {
    /// Each service runs at its rate against CLOCK_MONOTONIC; overruns are counted.
    Realtime,
    /// Simulated time announced by the clock master, as fast as the slowest participant allows.
    Lockstep,
}

impl std::str::FromStr for ClockMode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "realtime" | "real-time" => Ok(ClockMode::Realtime),
            "lockstep" => Ok(ClockMode::Lockstep),
            other => Err(Error::Setting(format!(
                "unknown clock mode '{other}': expected 'realtime' or 'lockstep'"
            ))),
        }
    }
}

impl std::fmt::Display for ClockMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ClockMode::Realtime => "realtime",
            ClockMode::Lockstep => "lockstep",
        })
    }
}

/// One cycle of a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Base-tick index (base rate is the pipeline's, 1 kHz by default).
    pub index: u64,
    /// Simulated time of this tick in ns; outputs of the cycle carry it.
    pub stamp_ns: i64,
    /// The service's period in ns.
    pub period_ns: i64,
    /// Cycle number of this instance, from 0.
    pub cycle: u64,
    pub mode: ClockMode,
}

impl Tick {
    /// Period in seconds, for integrators.
    pub fn dt_s(&self) -> f64 {
        self.period_ns as f64 * 1e-9
    }
    pub fn time_s(&self) -> f64 {
        self.stamp_ns as f64 * 1e-9
    }
}

/// CLOCK_MONOTONIC in ns: the shared simulated-time base in real-time mode (system-wide, so all
/// processes agree without exchanging an epoch).
pub fn monotonic_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes into the provided timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec * 1_000_000_000 + ts.tv_nsec
}

/// CLOCK_REALTIME in ns since the Unix epoch: the header's wall-clock publish time.
pub fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_advances() {
        let a = monotonic_ns();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = monotonic_ns();
        assert!(b - a >= 2_000_000, "{a} {b}");
    }

    #[test]
    fn parses_modes() {
        assert_eq!(
            "lockstep".parse::<ClockMode>().unwrap(),
            ClockMode::Lockstep
        );
        assert!("fast".parse::<ClockMode>().is_err());
    }
}
