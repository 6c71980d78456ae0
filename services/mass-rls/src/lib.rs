//! An example of adding a service: a recursive least-squares (RLS) estimate of the chair's mass
//! `m`, viscous rolling coefficient `sigma_v` and Coulomb rolling force `F_c` from the chair's
//! forward force balance while it rolls straight,
//!
//! ```text
//! F_x = m a + sigma_v v + F_c tanh(v / eps_v)
//! ```
//!
//! with `F_x` the handle force along the chair's x axis (`chair/handle_wrench`), `v` and `a`
//! the odometry's forward speed and acceleration (`chair/odom`). It publishes `chair/params`, so
//! a pipeline runs it in place of the EKF (`sysid`); it estimates neither the CoM nor the yaw
//! inertia, and says so with an unbounded variance there (the pusher then keeps its prior).
//!
//! The algorithm is plain code, testable without processes ([`MassRls`]); [`node`] wires it to
//! the topics through `nodekit`. The crate needs no edit anywhere else in the workspace: it has
//! its own executable, and a pipeline entry names it (`config/pipelines/example-mass-rls.toml`).
//!
//! ```
//! use mass_rls::{MassRls, RlsConfig, Sample};
//! let mut rls = MassRls::new(RlsConfig::default());
//! // A 90 kg chair with sigma_v = 8 N s/m and F_c = 6 N, pushed with a varying acceleration.
//! for k in 0..2000 {
//!     let t = k as f64 * 0.01;
//!     let (v, a) = (0.2 + 0.1 * (0.7 * t).sin(), 0.07 * (0.7 * t).cos());
//!     let f = 90.0 * a + 8.0 * v + 6.0 * (v / 0.02).tanh();
//!     rls.update(&Sample { force_x_n: f, v_mps: v, accel_mps2: a, omega_radps: 0.0 });
//! }
//! assert!((rls.mass_kg() - 90.0).abs() < 1.0);
//! ```

pub mod node;

use serde::Serialize;

/// The estimator's settings.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RlsConfig {
    /// The prior [m, sigma_v, F_c] and its one-sigma.
    pub prior: [f64; 3],
    pub prior_std: [f64; 3],
    /// One-sigma of the handle force's error against the model [N] (sensor noise, the CoM and
    /// yaw terms left out).
    pub force_noise_n: f64,
    /// Samples are used only while the chair rolls: |v| above this [m/s] (below it the breakaway
    /// friction is not in the model) ...
    pub min_speed_mps: f64,
    /// ... and straight: |omega| below this [rad/s] (the CoM's yaw terms are left out).
    pub max_yaw_rate_radps: f64,
    /// The tanh smoothing of the Coulomb term [m/s].
    pub coulomb_smoothing_mps: f64,
    /// Time constant of the first-order low-pass applied alike to the force and to every
    /// regressor [s] (0: none). A noisy acceleration biases least squares towards a lighter
    /// chair (errors in the regressor); the same linear filter on both sides of the model keeps
    /// the model exact and removes most of that noise.
    pub filter_tau_s: f64,
    /// The sample period the filter assumes [s].
    pub dt_s: f64,
}

impl Default for RlsConfig {
    fn default() -> Self {
        Self {
            prior: [60.0, 5.0, 5.0],
            prior_std: [30.0, 10.0, 10.0],
            force_noise_n: 2.0,
            min_speed_mps: 0.05,
            max_yaw_rate_radps: 0.05,
            coulomb_smoothing_mps: 0.02,
            filter_tau_s: 0.3,
            dt_s: 0.01,
        }
    }
}

impl RlsConfig {
    /// Every value finite and in its range; the error names the setting.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("prior mass_kg", self.prior[0]),
            ("force_noise_n", self.force_noise_n),
            ("coulomb_smoothing_mps", self.coulomb_smoothing_mps),
            ("max_yaw_rate_radps", self.max_yaw_rate_radps),
            ("dt_s", self.dt_s),
        ];
        for (name, v) in positive.into_iter().chain(
            self.prior_std
                .iter()
                .map(|&s| ("prior_std", s))
                .collect::<Vec<_>>(),
        ) {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} = {v}: must be positive and finite"));
            }
        }
        if !(self.filter_tau_s.is_finite() && self.filter_tau_s >= 0.0) {
            return Err(format!(
                "filter_tau_s = {}: must be >= 0 and finite",
                self.filter_tau_s
            ));
        }
        if !(self.min_speed_mps.is_finite() && self.min_speed_mps >= 0.0) {
            return Err(format!(
                "min_speed_mps = {}: must be >= 0 and finite",
                self.min_speed_mps
            ));
        }
        Ok(())
    }
}

/// One paired sample: the handle force and the chair's motion at the same instant.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub force_x_n: f64,
    pub v_mps: f64,
    pub accel_mps2: f64,
    pub omega_radps: f64,
}

/// Recursive least squares over theta = [m, sigma_v, F_c] with the prior as its start (a Kalman
/// filter on constant parameters: no forgetting, so the covariance does not wind up while the
/// chair cruises without acceleration).
#[derive(Debug, Clone)]
pub struct MassRls {
    cfg: RlsConfig,
    theta: [f64; 3],
    p: [[f64; 3]; 3],
    used: u64,
    /// The filtered [F_x, a, v, tanh(v / eps)], once a sample came.
    filtered: Option<[f64; 4]>,
}

impl MassRls {
    pub fn new(cfg: RlsConfig) -> Self {
        let mut p = [[0.0; 3]; 3];
        for (i, row) in p.iter_mut().enumerate() {
            row[i] = cfg.prior_std[i] * cfg.prior_std[i];
        }
        Self {
            cfg,
            theta: cfg.prior,
            p,
            used: 0,
            filtered: None,
        }
    }

    /// Takes one sample (every `dt_s`); returns whether it updated the estimate (rolling
    /// straight, finite values).
    pub fn update(&mut self, s: &Sample) -> bool {
        let finite = [s.force_x_n, s.v_mps, s.accel_mps2, s.omega_radps]
            .iter()
            .all(|x| x.is_finite());
        if !finite {
            return false;
        }
        let raw = [
            s.force_x_n,
            s.accel_mps2,
            s.v_mps,
            (s.v_mps / self.cfg.coulomb_smoothing_mps).tanh(),
        ];
        let alpha = if self.cfg.filter_tau_s > 0.0 {
            self.cfg.dt_s / (self.cfg.filter_tau_s + self.cfg.dt_s)
        } else {
            1.0
        };
        let f = match self.filtered {
            Some(f) => std::array::from_fn(|i| f[i] + alpha * (raw[i] - f[i])),
            None => raw,
        };
        self.filtered = Some(f);
        if s.v_mps.abs() < self.cfg.min_speed_mps
            || f[2].abs() < self.cfg.min_speed_mps
            || s.omega_radps.abs() > self.cfg.max_yaw_rate_radps
        {
            return false;
        }
        self.correct(f[0], [f[1], f[2], f[3]]);
        true
    }

    /// One least-squares correction with the measurement `y` and the regressors `phi`.
    fn correct(&mut self, y: f64, phi: [f64; 3]) {
        let p_phi: [f64; 3] = std::array::from_fn(|i| (0..3).map(|j| self.p[i][j] * phi[j]).sum());
        let r = self.cfg.force_noise_n * self.cfg.force_noise_n;
        let denom = r + (0..3).map(|i| phi[i] * p_phi[i]).sum::<f64>();
        let predicted: f64 = (0..3).map(|i| phi[i] * self.theta[i]).sum();
        let innovation = y - predicted;
        let gain: [f64; 3] = std::array::from_fn(|i| p_phi[i] / denom);
        for (t, k) in self.theta.iter_mut().zip(gain) {
            *t += k * innovation;
        }
        // Joseph form, P = (I - K phi^T) P (I - K phi^T)^T + K r K^T: it stays symmetric and
        // positive definite where the short form loses that over thousands of updates with
        // nearly collinear regressors (v and tanh(v / eps) while cruising).
        let a: [[f64; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| f64::from(u8::from(i == j)) - gain[i] * phi[j])
        });
        let ap: [[f64; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|k| a[i][k] * self.p[k][j]).sum())
        });
        self.p = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                (0..3).map(|k| ap[i][k] * a[j][k]).sum::<f64>() + gain[i] * r * gain[j]
            })
        });
        // No clamping of the state to physical bounds here: v and tanh(v / eps) are nearly
        // collinear while cruising, and resetting one of them at its bound lets the other run
        // away along that direction. The bounds apply to what is read out.
        self.used += 1;
    }

    /// The mass [kg], at least 1 kg.
    pub fn mass_kg(&self) -> f64 {
        self.theta[0].max(1.0)
    }

    /// [m, sigma_v, F_c] within their physical bounds (m >= 1 kg, frictions >= 0).
    pub fn theta(&self) -> [f64; 3] {
        [
            self.theta[0].max(1.0),
            self.theta[1].max(0.0),
            self.theta[2].max(0.0),
        ]
    }

    /// The variances of [m, sigma_v, F_c].
    pub fn variance(&self) -> [f64; 3] {
        [self.p[0][0], self.p[1][1], self.p[2][2]]
    }

    /// Samples used so far.
    pub fn used(&self) -> u64 {
        self.used
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chair_force(m: f64, sigma: f64, fc: f64, v: f64, a: f64) -> f64 {
        m * a + sigma * v + fc * (v / 0.02).tanh()
    }

    #[test]
    fn converges_to_the_chair_from_a_wrong_prior_with_noise() {
        for m_true in [20.0, 95.0, 140.0] {
            let mut rls = MassRls::new(RlsConfig::default());
            let mut noise = 0x2545F4914F6CDD1Du64;
            for k in 0..3000 {
                let t = k as f64 * 0.01;
                let (v, a) = (0.25 + 0.1 * (0.9 * t).sin(), 0.09 * (0.9 * t).cos());
                // A deterministic xorshift noise of about +-2 N on the force.
                noise ^= noise << 13;
                noise ^= noise >> 7;
                noise ^= noise << 17;
                let e = (noise % 4000) as f64 / 1000.0 - 2.0;
                let f = chair_force(m_true, 8.0, 6.0, v, a) + e;
                rls.update(&Sample {
                    force_x_n: f,
                    v_mps: v,
                    accel_mps2: a,
                    omega_radps: 0.0,
                });
            }
            let err = (rls.mass_kg() - m_true).abs() / m_true;
            assert!(err < 0.03, "m_true {m_true}: estimate {}", rls.mass_kg());
            assert!(rls.variance()[0] < 30.0 * 30.0 / 100.0);
        }
    }

    #[test]
    fn turning_standing_and_bad_samples_are_not_used() {
        let mut rls = MassRls::new(RlsConfig::default());
        let s = |v: f64, w: f64, f: f64| Sample {
            force_x_n: f,
            v_mps: v,
            accel_mps2: 0.1,
            omega_radps: w,
        };
        assert!(
            !rls.update(&s(0.01, 0.0, 30.0)),
            "standing: breakaway not modelled"
        );
        assert!(
            !rls.update(&s(0.2, 0.3, 30.0)),
            "turning: CoM terms not modelled"
        );
        assert!(!rls.update(&s(0.2, 0.0, f64::NAN)));
        assert_eq!(rls.theta(), RlsConfig::default().prior);
        // The first sample after standing: the filtered speed still says standing.
        assert!(!rls.update(&s(0.2, 0.0, 30.0)));
        for _ in 0..100 {
            rls.update(&s(0.2, 0.0, 30.0));
        }
        assert!(rls.used() > 50, "{} used", rls.used());
    }

    /// White noise on the measured acceleration (as a camera's differentiated velocity has)
    /// makes plain least squares see a lighter chair; the matched low-pass removes most of it.
    #[test]
    fn a_noisy_acceleration_does_not_make_the_chair_lighter() {
        let run = |tau: f64| {
            let mut rls = MassRls::new(RlsConfig {
                filter_tau_s: tau,
                ..Default::default()
            });
            let mut noise = 0x9E3779B97F4A7C15u64;
            for k in 0..4000 {
                let t = k as f64 * 0.01;
                let (v, a) = (0.25 + 0.1 * (0.6 * t).sin(), 0.06 * (0.6 * t).cos());
                noise ^= noise << 13;
                noise ^= noise >> 7;
                noise ^= noise << 17;
                let e = ((noise % 2000) as f64 / 1000.0 - 1.0) * 0.2;
                rls.update(&Sample {
                    force_x_n: chair_force(80.0, 8.0, 6.0, v, a),
                    v_mps: v,
                    accel_mps2: a + e,
                    omega_radps: 0.0,
                });
            }
            rls.mass_kg()
        };
        let (raw, filtered) = (run(0.0), run(0.3));
        assert!(raw < 60.0, "without the filter: {raw:.1} kg");
        assert!(
            (filtered - 80.0).abs() < 8.0,
            "with the filter: {filtered:.1} kg"
        );
    }

    #[test]
    fn invalid_settings_are_named() {
        let cfg = RlsConfig {
            force_noise_n: 0.0,
            ..Default::default()
        };
        assert!(cfg.validate().unwrap_err().contains("force_noise_n"));
        assert!(RlsConfig::default().validate().is_ok());
    }
}
