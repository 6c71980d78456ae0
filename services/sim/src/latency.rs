//! Sensor-to-torque latency (real time only): the wall-clock time at which each `robot/state` was
//! published is kept by sequence number; `robot/ball_torque` names the state it was computed from,
//! so its publication time (its header's `wall_ns`) minus that state's is the latency: the time
//! until the torque is in shared memory, where a motor driver's servo loop would see it. The sim
//! itself reads it at its next tick (one tick of actuation delay) and need not be awake when it
//! arrives: it used to poll for it after each state only to time its arrival (about 1 % of a core
//! in `pipeline-bench`). p50/p99 over the last `sim.latency_window` samples go on `health/sim`; the log has them every 10 s, with the whole
//! run's p50/p99/p99.9/max from a histogram (again when the sim stops).

use runtime::health::LatencyReport;
use shared_types::BallTorque;
use std::collections::VecDeque;

/// The sim's latency bookkeeping.
pub struct SensorToTorque {
    /// State published -> torque published.
    total: LatencyStats,
    /// The first leg: state published -> the balancer received it.
    to_balancer: LatencyStats,
    published: PublishTimes,
    report: LatencyReport,
}

impl SensorToTorque {
    pub fn new(window: usize, report: LatencyReport) -> Self {
        Self {
            total: LatencyStats::new(window, runtime::clock::wall_ns()),
            to_balancer: LatencyStats::new(window, 0),
            published: PublishTimes([(0, 0); 256]),
            report,
        }
    }

    /// A state went out at `wall_ns`.
    pub fn state_published(&mut self, seq: u64, wall_ns: u64) {
        self.published.set(seq, wall_ns);
    }

    /// A torque was read (whenever): its publication time is in its header.
    pub fn torque_read(&mut self, t: &BallTorque) {
        if let Some(pub_wall) = self.published.get(t.state_seq) {
            self.total.push(t.header.wall_ns.saturating_sub(pub_wall));
            self.to_balancer
                .push(t.state_recv_wall_ns.saturating_sub(pub_wall));
        }
    }

    /// The health topic's figures every 100 ms, the log's every 10 s.
    pub fn report(&mut self) {
        let stats = &mut self.total;
        if stats.samples.is_empty() {
            return;
        }
        let now = runtime::clock::wall_ns();
        if now.saturating_sub(stats.last_report_ns) <= 100_000_000 {
            return;
        }
        stats.last_report_ns = now;
        let (p50, p99) = stats.percentiles();
        self.report.set(p50, p99, stats.run.count);
        // Also in the log every 10 s, for runs without a health reader.
        if now.saturating_sub(stats.last_log_ns) >= 10_000_000_000 {
            stats.last_log_ns = now;
            let (b50, b99) = self.to_balancer.percentiles();
            tracing::info!(
                "sensor-to-torque latency p50 {:.1} us, p99 {:.1} us (last {} of {} samples); \
                 of it state -> balancer p50 {:.1} us, p99 {:.1} us",
                p50 as f64 * 1e-3,
                p99 as f64 * 1e-3,
                stats.samples.len(),
                stats.run.count,
                b50 as f64 * 1e-3,
                b99 as f64 * 1e-3
            );
            tracing::info!(
                "sensor-to-torque latency, whole run: {}",
                stats.run.summary()
            );
        }
    }

    /// The whole run's figures, in the log.
    pub fn finish(&self) {
        if self.total.run.count > 0 {
            tracing::info!(
                "sensor-to-torque latency, whole run: {}; state -> balancer {}",
                self.total.run.summary(),
                self.to_balancer.run.summary()
            );
        }
    }
}

/// Sliding-window percentiles of the sensor-to-torque latency.
struct LatencyStats {
    window: usize,
    samples: VecDeque<u64>,
    last_report_ns: u64,
    last_log_ns: u64,
    /// Every sample since the start: the window shows the recent state, this the run's figure.
    run: RunHistogram,
}

impl LatencyStats {
    fn new(window: usize, last_log_ns: u64) -> Self {
        Self {
            window,
            samples: VecDeque::with_capacity(window),
            last_report_ns: 0,
            last_log_ns,
            run: RunHistogram::default(),
        }
    }

    fn push(&mut self, ns: u64) {
        if self.samples.len() == self.window {
            self.samples.pop_front();
        }
        self.samples.push_back(ns);
        self.run.push(ns);
    }

    /// (p50, p99) of the window.
    fn percentiles(&self) -> (u64, u64) {
        let mut v: Vec<u64> = self.samples.iter().copied().collect();
        v.sort_unstable();
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        (at(0.5), at(0.99))
    }
}

/// Latency histogram of a whole run without storing the samples: 1 us bins below 1 ms, 10 us bins
/// below 10 ms, one bin above. Quantiles are the upper edge of their bin.
struct RunHistogram {
    bins: Vec<u64>,
    count: u64,
    max_ns: u64,
}

impl Default for RunHistogram {
    fn default() -> Self {
        Self {
            bins: vec![0; Self::BINS],
            count: 0,
            max_ns: 0,
        }
    }
}

impl RunHistogram {
    const BINS: usize = 1000 + 900 + 1;

    fn bin(ns: u64) -> usize {
        if ns < 1_000_000 {
            (ns / 1_000) as usize
        } else if ns < 10_000_000 {
            1000 + ((ns - 1_000_000) / 10_000) as usize
        } else {
            Self::BINS - 1
        }
    }

    fn upper_edge_ns(bin: usize) -> u64 {
        if bin < 1000 {
            (bin as u64 + 1) * 1_000
        } else {
            1_000_000 + (bin as u64 - 999) * 10_000
        }
    }

    fn push(&mut self, ns: u64) {
        self.bins[Self::bin(ns)] += 1;
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    /// The q-quantile (upper bin edge; the maximum in the overflow bin); None without samples.
    fn quantile_ns(&self, q: f64) -> Option<u64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((self.count as f64 * q).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (b, n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(if b == Self::BINS - 1 {
                    self.max_ns
                } else {
                    Self::upper_edge_ns(b).min(self.max_ns.max(1))
                });
            }
        }
        Some(self.max_ns)
    }

    fn summary(&self) -> String {
        let us = |q: f64| self.quantile_ns(q).map_or(0.0, |n| n as f64 * 1e-3);
        format!(
            "p50 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.1} us over {} samples",
            us(0.5),
            us(0.99),
            us(0.999),
            self.max_ns as f64 * 1e-3,
            self.count
        )
    }
}

/// Wall-clock publish times of recent states, by sequence number.
struct PublishTimes([(u64, u64); 256]);

impl PublishTimes {
    fn set(&mut self, seq: u64, wall_ns: u64) {
        self.0[(seq % 256) as usize] = (seq, wall_ns);
    }
    fn get(&self, seq: u64) -> Option<u64> {
        let (s, w) = self.0[(seq % 256) as usize];
        (s == seq && seq != 0).then_some(w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_histogram_quantiles_are_bin_edges_and_the_overflow_is_the_maximum() {
        let mut h = RunHistogram::default();
        assert_eq!(h.quantile_ns(0.99), None);
        for i in 0..990 {
            h.push(20_000 + i); // 20.0-20.99 us: bin 20, upper edge 21 us
        }
        for _ in 0..9 {
            h.push(2_345_000); // 2.345 ms: the 10 us bin up to 2.35 ms
        }
        h.push(25_000_000); // above 10 ms
        assert_eq!(h.quantile_ns(0.5), Some(21_000));
        assert_eq!(h.quantile_ns(0.99), Some(21_000));
        assert_eq!(h.quantile_ns(0.995), Some(2_350_000));
        assert_eq!(h.quantile_ns(1.0), Some(25_000_000));
        assert_eq!(h.max_ns, 25_000_000);
        assert!(h.summary().contains("p99 21 us"), "{}", h.summary());
    }

    #[test]
    fn latency_percentiles_over_the_window() {
        let mut s = LatencyStats::new(100, 0);
        for i in 0..1000u64 {
            s.push(i);
        }
        assert_eq!(s.samples.len(), 100);
        assert_eq!(
            s.run.count, 1000,
            "every sample is counted, not only the window"
        );
        assert_eq!(s.percentiles(), (950, 998));
        let mut p = PublishTimes([(0, 0); 256]);
        p.set(5, 123);
        p.set(261, 456);
        assert_eq!(p.get(5), None, "overwritten by seq 261");
        assert_eq!(p.get(261), Some(456));
    }
}
