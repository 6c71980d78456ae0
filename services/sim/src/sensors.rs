//! Sensor models with seeded Gaussian noise. Each sensor group has its own RNG stream derived from
//! the seed, so the sequence of one group does not depend on how often another is sampled.
//! All noise levels are *estimates* (config values).

use serde::{Deserialize, Serialize};

use crate::ballbot::BallbotTruth;
use crate::rng::Rng;

/// Noise levels (one standard deviation) and the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorNoiseConfig {
    /// Seed of all sensor streams; the same seed gives the same noise on every run.
    pub seed: u64,
    /// IMU lean estimate.
    pub lean_std_rad: f64,
    /// IMU lean rate.
    pub lean_rate_std_radps: f64,
    /// Ball position from the motor encoders.
    pub ball_pos_std_m: f64,
    /// Ball velocity from the motor encoders.
    pub ball_vel_std_mps: f64,
    /// Yaw (IMU heading).
    pub yaw_std_rad: f64,
    /// Yaw rate.
    pub yaw_rate_std_radps: f64,
    /// Hand position from the arm joint encoders (body frame).
    pub hand_pos_std_m: f64,
    /// Hand velocity (body frame).
    pub hand_vel_std_mps: f64,
    /// White noise of the hand force estimated from the joint torque sensors.
    pub hand_force_std_n: f64,
    /// Standard deviation of a per-run constant bias of each hand force component.
    pub hand_force_bias_std_n: f64,
    /// Chair odometry (T265 on the chair): position.
    pub odom_pos_std_m: f64,
    /// Chair odometry: heading.
    pub odom_heading_std_rad: f64,
    /// Chair odometry: forward speed (model notes: R about 0.01^2).
    pub odom_v_std_mps: f64,
    /// Chair odometry: yaw rate.
    pub odom_omega_std_radps: f64,
}

impl Default for SensorNoiseConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            lean_std_rad: 0.0005,
            lean_rate_std_radps: 0.005,
            ball_pos_std_m: 0.0005,
            ball_vel_std_mps: 0.005,
            yaw_std_rad: 0.002,
            yaw_rate_std_radps: 0.005,
            hand_pos_std_m: 0.0005,
            hand_vel_std_mps: 0.005,
            hand_force_std_n: 0.5,
            hand_force_bias_std_n: 0.3,
            odom_pos_std_m: 0.005,
            odom_heading_std_rad: 0.005,
            odom_v_std_mps: 0.01,
            odom_omega_std_radps: 0.01,
        }
    }
}

impl SensorNoiseConfig {
    /// The same config with every noise level zero (for noise-free checks).
    pub fn noiseless(seed: u64) -> Self {
        Self {
            seed,
            lean_std_rad: 0.0,
            lean_rate_std_radps: 0.0,
            ball_pos_std_m: 0.0,
            ball_vel_std_mps: 0.0,
            yaw_std_rad: 0.0,
            yaw_rate_std_radps: 0.0,
            hand_pos_std_m: 0.0,
            hand_vel_std_mps: 0.0,
            hand_force_std_n: 0.0,
            hand_force_bias_std_n: 0.0,
            odom_pos_std_m: 0.0,
            odom_heading_std_rad: 0.0,
            odom_v_std_mps: 0.0,
            odom_omega_std_radps: 0.0,
        }
    }
}

/// What the robot's IMU and ball encoders report (world-plane leans, world-frame ball motion).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BallbotMeasurement {
    pub lean_x_rad: f64,
    pub lean_y_rad: f64,
    pub lean_rate_x_radps: f64,
    pub lean_rate_y_radps: f64,
    pub ball_pos_x_m: f64,
    pub ball_pos_y_m: f64,
    pub ball_vel_x_mps: f64,
    pub ball_vel_y_mps: f64,
    pub yaw_rad: f64,
    pub yaw_rate_radps: f64,
}

/// True arm quantities in the body frame {B} (origin at the shoulder centre, axes yawed with the body,
/// z vertical, as in the paper), `[left, right]`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmTruth {
    pub hand_pos_body_m: [[f64; 3]; 2],
    pub hand_vel_body_mps: [[f64; 3]; 2],
    /// Force each hand exerts on its handle, body frame.
    pub hand_force_body_n: [[f64; 3]; 2],
}

/// Measured arm quantities (same frames as [`ArmTruth`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmMeasurement {
    pub hand_pos_body_m: [[f64; 3]; 2],
    pub hand_vel_body_mps: [[f64; 3]; 2],
    /// Hand force as the joint torque sensors estimate it (bias + noise).
    pub hand_force_body_n: [[f64; 3]; 2],
}

/// Chair pose and velocity in the world frame (truth or a T265 on the chair).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ChairOdometry {
    /// Rear-axle centre O.
    pub pos_x_m: f64,
    pub pos_y_m: f64,
    pub heading_rad: f64,
    /// Forward speed of O.
    pub v_mps: f64,
    pub omega_radps: f64,
}

/// Noisy sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sensors {
    config: SensorNoiseConfig,
    rng_ballbot: Rng,
    rng_arms: Rng,
    rng_odom: Rng,
    hand_force_bias_n: [[f64; 3]; 2],
}

impl Sensors {
    /// Sensors for `config`; the force biases are drawn here, once per run.
    pub fn new(config: SensorNoiseConfig) -> Self {
        let mut root = Rng::new(config.seed);
        let rng_ballbot = root.fork();
        let rng_arms = root.fork();
        let rng_odom = root.fork();
        let mut bias_rng = root.fork();
        let mut hand_force_bias_n = [[0.0; 3]; 2];
        for hand in hand_force_bias_n.iter_mut() {
            for c in hand.iter_mut() {
                *c = bias_rng.normal(config.hand_force_bias_std_n);
            }
        }
        Self {
            config,
            rng_ballbot,
            rng_arms,
            rng_odom,
            hand_force_bias_n,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &SensorNoiseConfig {
        &self.config
    }

    /// IMU + encoder measurement of the robot.
    pub fn ballbot(&mut self, t: &BallbotTruth) -> BallbotMeasurement {
        let c = &self.config;
        let r = &mut self.rng_ballbot;
        BallbotMeasurement {
            lean_x_rad: t.lean_x_rad + r.normal(c.lean_std_rad),
            lean_y_rad: t.lean_y_rad + r.normal(c.lean_std_rad),
            lean_rate_x_radps: t.lean_rate_x_radps + r.normal(c.lean_rate_std_radps),
            lean_rate_y_radps: t.lean_rate_y_radps + r.normal(c.lean_rate_std_radps),
            ball_pos_x_m: t.ball_pos_x_m + r.normal(c.ball_pos_std_m),
            ball_pos_y_m: t.ball_pos_y_m + r.normal(c.ball_pos_std_m),
            ball_vel_x_mps: t.ball_vel_x_mps + r.normal(c.ball_vel_std_mps),
            ball_vel_y_mps: t.ball_vel_y_mps + r.normal(c.ball_vel_std_mps),
            yaw_rad: t.yaw_rad + r.normal(c.yaw_std_rad),
            yaw_rate_radps: t.yaw_rate_radps + r.normal(c.yaw_rate_std_radps),
        }
    }

    /// Arm encoders and joint torque sensors.
    pub fn arms(&mut self, t: &ArmTruth) -> ArmMeasurement {
        let c = &self.config;
        let r = &mut self.rng_arms;
        let mut m = ArmMeasurement::default();
        for i in 0..2 {
            for k in 0..3 {
                m.hand_pos_body_m[i][k] = t.hand_pos_body_m[i][k] + r.normal(c.hand_pos_std_m);
                m.hand_vel_body_mps[i][k] =
                    t.hand_vel_body_mps[i][k] + r.normal(c.hand_vel_std_mps);
                m.hand_force_body_n[i][k] = t.hand_force_body_n[i][k]
                    + self.hand_force_bias_n[i][k]
                    + r.normal(c.hand_force_std_n);
            }
        }
        m
    }

    /// T265-style chair odometry.
    pub fn odometry(&mut self, t: &ChairOdometry) -> ChairOdometry {
        let c = &self.config;
        let r = &mut self.rng_odom;
        ChairOdometry {
            pos_x_m: t.pos_x_m + r.normal(c.odom_pos_std_m),
            pos_y_m: t.pos_y_m + r.normal(c.odom_pos_std_m),
            heading_rad: t.heading_rad + r.normal(c.odom_heading_std_rad),
            v_mps: t.v_mps + r.normal(c.odom_v_std_mps),
            omega_radps: t.omega_radps + r.normal(c.odom_omega_std_radps),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth() -> BallbotTruth {
        BallbotTruth {
            lean_x_rad: 0.01,
            lean_y_rad: -0.02,
            lean_rate_x_radps: 0.0,
            lean_rate_y_radps: 0.0,
            com_lean_x_rad: 0.0,
            com_lean_y_rad: 0.0,
            ball_pos_x_m: 1.0,
            ball_pos_y_m: 2.0,
            ball_vel_x_mps: 0.0,
            ball_vel_y_mps: 0.0,
            yaw_rad: 0.3,
            yaw_rate_radps: 0.0,
        }
    }

    #[test]
    fn deterministic_per_seed_and_independent_streams() {
        let mut a = Sensors::new(SensorNoiseConfig::default());
        let mut b = Sensors::new(SensorNoiseConfig::default());
        let odo = ChairOdometry::default();
        // Sampling odometry on `b` only must not change its ballbot stream.
        for _ in 0..10 {
            b.odometry(&odo);
        }
        for _ in 0..100 {
            assert_eq!(a.ballbot(&truth()), b.ballbot(&truth()));
        }
        let mut c = Sensors::new(SensorNoiseConfig {
            seed: 2,
            ..Default::default()
        });
        assert_ne!(a.ballbot(&truth()), c.ballbot(&truth()));
    }

    #[test]
    fn noise_level_and_bias() {
        let cfg = SensorNoiseConfig::default();
        let mut s = Sensors::new(cfg.clone());
        let n = 20_000;
        let mut sq = 0.0;
        for _ in 0..n {
            let m = s.ballbot(&truth());
            sq += (m.lean_x_rad - 0.01).powi(2);
        }
        let std = (sq / n as f64).sqrt();
        assert!((std / cfg.lean_std_rad - 1.0).abs() < 0.05, "std {std}");
        let mut q = Sensors::new(SensorNoiseConfig::noiseless(3));
        let at = ArmTruth {
            hand_force_body_n: [[5.0, 1.0, 0.0], [4.0, -1.0, 0.0]],
            ..Default::default()
        };
        assert_eq!(q.arms(&at).hand_force_body_n, at.hand_force_body_n);
        assert_eq!(q.ballbot(&truth()), {
            let t = truth();
            BallbotMeasurement {
                lean_x_rad: t.lean_x_rad,
                lean_y_rad: t.lean_y_rad,
                lean_rate_x_radps: 0.0,
                lean_rate_y_radps: 0.0,
                ball_pos_x_m: 1.0,
                ball_pos_y_m: 2.0,
                ball_vel_x_mps: 0.0,
                ball_vel_y_mps: 0.0,
                yaw_rad: 0.3,
                yaw_rate_radps: 0.0,
            }
        });
    }
}
