//! Test fixtures for the pipeline machinery: `stub-plant`, a linearised inverted pendulum on a
//! ball (the clock master, 1 kHz), and `stub-controller`, a PD balancing it (500 Hz, triggered by
//! the plant's state). They use the real topics (`robot/state`, `robot/ball_torque`), so every
//! mechanism (lockstep, staleness, health, restart) is exercised with real processes.

pub mod controller;
pub mod plant;

/// Small deterministic RNG (splitmix64) so a seed gives the same noise on every run.
#[derive(Debug, Clone)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}
