//! Per-service health: loop count, overruns, cycle times, measured rate, stale inputs, and a
//! service-specific latency figure, published on `health/<service>` about ten times a second
//! (wall clock, in both clock modes: the supervisor's deadline is a wall-clock one).

use crate::Result;
use crate::clock::wall_ns;
use crate::pubsub::Publisher;
use shared_types::{FixedStr, Health};
use std::cell::{Cell, RefCell};
use std::rc::Rc;

/// Default health interval.
pub const HEALTH_INTERVAL_NS: u64 = 100_000_000;
/// Set by the orchestrator for a service with a short health deadline (a fifth of it), ms.
pub const HEALTH_INTERVAL_ENV: &str = "BALLBOT_HEALTH_INTERVAL_MS";

/// The health interval the orchestrator asked for (5-1000 ms), else the default.
pub fn interval_ns_from_env() -> Result<u64> {
    match std::env::var(HEALTH_INTERVAL_ENV) {
        Err(_) => Ok(HEALTH_INTERVAL_NS),
        Ok(v) => match v.parse::<u64>() {
            Ok(ms) if (5..=1000).contains(&ms) => Ok(ms * 1_000_000),
            _ => Err(crate::Error::Setting(format!(
                "{HEALTH_INTERVAL_ENV}='{v}' must be a whole number of ms within [5, 1000]"
            ))),
        },
    }
}

/// Latency figures a service reports itself (the sim: sensor-to-torque).
#[derive(Clone, Default)]
pub struct LatencyReport(Rc<Cell<(u64, u64, u64)>>);

impl LatencyReport {
    pub fn set(&self, p50_ns: u64, p99_ns: u64, count: u64) {
        self.0.set((p50_ns, p99_ns, count));
    }
}

pub(crate) struct HealthState {
    pub publisher: Publisher<Health>,
    pub msg: Health,
    pub last_pub_wall: u64,
    pub loops_at_last_pub: u64,
    pub interval_ns: u64,
    pub stale: Rc<RefCell<Vec<bool>>>,
    pub latency: LatencyReport,
    /// The state changed since the last message: the next one goes out at once, not at the
    /// interval. A spare that took over reported it up to 100 ms late, and the supervisor and
    /// every tool read that as the restart's duration.
    pub state_changed: bool,
}

impl HealthState {
    pub fn record_cycle(&mut self, cycle_ns: u64) {
        self.msg.loop_count += 1;
        self.msg.last_cycle_ns = cycle_ns;
        self.msg.max_cycle_ns = self.msg.max_cycle_ns.max(cycle_ns);
        self.msg.busy_ns += cycle_ns;
    }

    /// Lockstep: time spent in the protocol rather than in the step.
    pub fn add_lockstep_wait(&mut self, ns: u64) {
        self.msg.lockstep_wait_ns += ns;
    }

    pub fn add_overruns(&mut self, n: u64) {
        self.msg.overruns += n;
    }

    pub fn set_state(&mut self, state: u32) {
        self.state_changed |= self.msg.state != state;
        self.msg.state = state;
    }

    /// Publishes if the interval has passed (or `force`).
    pub fn maybe_publish(&mut self, stamp_ns: i64, force: bool) -> Result<()> {
        let now = wall_ns();
        let dt = now.saturating_sub(self.last_pub_wall);
        if !force && !self.state_changed && dt < self.interval_ns {
            return Ok(());
        }
        self.state_changed = false;
        if self.last_pub_wall != 0 && dt > 0 {
            self.msg.rate_hz =
                (self.msg.loop_count - self.loops_at_last_pub) as f64 * 1e9 / dt as f64;
        }
        self.last_pub_wall = now;
        self.loops_at_last_pub = self.msg.loop_count;
        self.msg.stale_inputs = self.stale.borrow().iter().filter(|s| **s).count() as u32;
        let (p50, p99, n) = self.latency.0.get();
        self.msg.latency_p50_ns = p50;
        self.msg.latency_p99_ns = p99;
        self.msg.latency_count = n;
        let msg = self.msg;
        self.publisher.publish_at(stamp_ns, msg)
    }
}

pub(crate) fn initial(service: &str, period_ns: u64) -> Health {
    Health {
        service: FixedStr::new(service),
        pid: std::process::id(),
        period_ns,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Domain;
    use crate::pubsub::{Stamping, Subscriber};
    use shared_types::health_state;

    /// A state change (a spare taking over, a cold start's first loop) is published at once;
    /// otherwise health keeps to its interval.
    #[test]
    fn a_state_change_is_published_at_once_and_the_rest_at_the_interval() {
        let d = Domain::new(&format!("health{}", std::process::id())).unwrap();
        let node = d.node("health-test").unwrap();
        let (topic, qos) = shared_types::topics::health_topic("svc");
        let stamping = Stamping {
            generation: 0,
            flags: 0,
        };
        let sub = Subscriber::<Health>::new(&node, &topic, &qos, 8, false).unwrap();
        let mut h = HealthState {
            publisher: Publisher::new(&node, &topic, &qos, stamping).unwrap(),
            msg: initial("svc", 1_000_000),
            last_pub_wall: 0,
            loops_at_last_pub: 0,
            interval_ns: 10_000_000_000,
            stale: Rc::default(),
            latency: LatencyReport::default(),
            state_changed: false,
        };
        h.set_state(health_state::STANDBY);
        h.maybe_publish(0, true).unwrap();
        let states = || {
            let mut v = Vec::new();
            while let Some(s) = sub.receive().unwrap() {
                v.push(s.payload().state);
            }
            v
        };
        assert_eq!(states(), vec![health_state::STANDBY]);
        h.maybe_publish(1, false).unwrap();
        assert!(states().is_empty(), "within the interval: nothing");
        h.set_state(health_state::RUNNING);
        h.maybe_publish(2, false).unwrap();
        assert_eq!(states(), vec![health_state::RUNNING], "the change at once");
        h.set_state(health_state::RUNNING);
        h.maybe_publish(3, false).unwrap();
        assert!(states().is_empty(), "the same state again is no change");
        drop(sub);
        drop(h);
        drop(node);
        d.remove_all().unwrap();
    }
}
