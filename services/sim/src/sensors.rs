//! Sensor models: what the robot's IMU, encoders, joint torque sensors and the chair's tracking camera
//! report. Each sensor group has its own seeded RNG stream, so the sequence of one group does not
//! depend on how often another is sampled.
//!
//! The error model of each sensor, and why (levels are config values, `[noise]` of the truth robot
//! file; sources and reasoning beside each field of [`SensorNoiseConfig`]):
//! - IMU: white noise on lean, lean rate and yaw rate; a per-run constant lean bias (tilt residual
//!   after calibration) and lean-rate bias; the yaw is the integrated gyro, so a yaw-rate bias makes
//!   the measured heading drift.
//! - Ball encoders: the ball position is quantized to the encoder resolution, velocity noise.
//! - Hand force (joint torque sensing mapped through the arm Jacobian): per-run scale error per axis,
//!   a bias that starts at a per-run offset and drifts as a random walk (thermal drift of strain
//!   gauges), a first-order lag (the sensors' filtering), white noise.
//! - Chair odometry (a tracking camera, Intel T265, on the chair): the camera samples at its own rate
//!   (200 Hz); each sample reaches the robot after a latency plus jitter; the velocity has a per-run
//!   scale error and noise; the pose integrates the camera's own motion estimate, so it drifts with
//!   the distance travelled (scale error and a heading random walk per metre) rather than having
//!   independent noise per sample. The message carries the sample's own time (the camera's device
//!   timestamp), so consumers can align it.
//!
//! The sensors evolve with simulated time: [`Sensors::advance`] (once per plant step) drifts the
//! biases, runs the force lag and takes camera samples.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

use crate::ballbot::BallbotTruth;
use crate::rng::Rng;

/// Error levels (one standard deviation unless the name says otherwise) and the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorNoiseConfig {
    /// Seed of all sensor streams; the same seed gives the same errors on every run.
    pub seed: u64,
    /// IMU lean estimate, white.
    pub lean_std_rad: f64,
    /// IMU lean rate, white.
    pub lean_rate_std_radps: f64,
    /// Per-run constant lean bias per plane: tilt residual after a level-floor calibration plus
    /// mounting misalignment, about 0.1 deg (estimate; MEMS accelerometer-referenced tilt).
    pub lean_bias_std_rad: f64,
    /// Per-run constant lean-rate bias: a MEMS gyro's residual after its power-on calibration,
    /// about 0.05 deg/s (estimate).
    pub lean_rate_bias_std_radps: f64,
    /// Ball position from the motor encoders, white.
    pub ball_pos_std_m: f64,
    /// Resolution of the ball position (encoder counts at the ball): r 2 pi / 8192 is about
    /// 0.08 mm (estimate). 0 disables the quantization.
    pub ball_encoder_resolution_m: f64,
    /// Ball velocity from the motor encoders, white.
    pub ball_vel_std_mps: f64,
    /// Yaw (IMU heading), white.
    pub yaw_std_rad: f64,
    /// Yaw rate, white.
    pub yaw_rate_std_radps: f64,
    /// Per-run yaw-rate bias; the measured yaw integrates it (heading drift). 0.0005 rad/s is
    /// 1.7 deg/min, a calibrated MEMS gyro without magnetometer (estimate).
    pub yaw_rate_bias_std_radps: f64,
    /// Hand position from the arm joint encoders (body frame).
    pub hand_pos_std_m: f64,
    /// Hand velocity (body frame).
    pub hand_vel_std_mps: f64,
    /// White noise of the hand force estimated from the joint torque sensors.
    pub hand_force_std_n: f64,
    /// Per-run initial bias of each hand force component.
    pub hand_force_bias_std_n: f64,
    /// Random-walk drift of that bias, N per sqrt(s): 0.02 gives about 0.1 N over a 30 s run and
    /// 0.5 N over 10 min, the order of strain-gauge thermal drift (estimate).
    pub hand_force_bias_drift_n_per_sqrt_s: f64,
    /// Per-run scale error of each hand force component (torque-sensor calibration and the arm
    /// model's Jacobian): 2 % (estimate; calibrated strain-gauge sensors are within 1-2 %). It
    /// scales the estimated chair mass one to one: it bounds how well any estimator can do.
    pub hand_force_scale_std: f64,
    /// First-order lag of the sensed force (the torque sensors' filtering), s (estimate).
    pub hand_force_lag_s: f64,
    /// Chair odometry: white position noise on top of the drift.
    pub odom_pos_std_m: f64,
    /// Chair odometry: white heading noise on top of the drift.
    pub odom_heading_std_rad: f64,
    /// Chair odometry: forward speed (model notes: R about 0.01^2).
    pub odom_v_std_mps: f64,
    /// Chair odometry: yaw rate (the camera's gyro).
    pub odom_omega_std_radps: f64,
    /// Chair odometry: acceleration (the camera's accelerometer), white.
    pub odom_accel_std_mps2: f64,
    /// Chair odometry: yaw acceleration, white. The T265 reports angular acceleration beside the
    /// pose; Intel publishes no noise figure for it. It is the gyro's rate differenced inside the
    /// device: 0.01 rad/s of rate noise over a ~10 ms difference window, smoothed, gives about
    /// 0.1 rad/s^2 (estimate).
    pub odom_yaw_accel_std_radps2: f64,
    /// Camera pose rate: the T265 reports 6-DoF pose at 200 Hz (Intel's T265 documentation).
    pub odom_sample_rate_hz: f64,
    /// Sample-to-robot latency (USB, driver, host), s (estimate: 10 ms).
    pub odom_latency_s: f64,
    /// Extra latency, uniform in [0, this], per sample (host scheduling), s (estimate).
    pub odom_jitter_s: f64,
    /// Per-run scale error of the camera's motion estimate (velocity and displacement). Intel
    /// quotes below 1 % drift of the distance in a closed loop; independent tests on ground robots
    /// report more; 1 % (estimate).
    pub odom_scale_std: f64,
    /// Heading random walk per sqrt(metre travelled), rad (estimate: 0.3 deg after 1 m).
    pub odom_heading_drift_rad_per_sqrt_m: f64,
}

impl Default for SensorNoiseConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            lean_std_rad: 0.0005,
            lean_rate_std_radps: 0.005,
            lean_bias_std_rad: 0.0017,
            lean_rate_bias_std_radps: 0.0009,
            ball_pos_std_m: 0.0005,
            ball_encoder_resolution_m: 8.1e-5,
            ball_vel_std_mps: 0.005,
            yaw_std_rad: 0.002,
            yaw_rate_std_radps: 0.005,
            yaw_rate_bias_std_radps: 0.0005,
            hand_pos_std_m: 0.0005,
            hand_vel_std_mps: 0.005,
            hand_force_std_n: 0.5,
            hand_force_bias_std_n: 0.3,
            hand_force_bias_drift_n_per_sqrt_s: 0.02,
            hand_force_scale_std: 0.02,
            hand_force_lag_s: 0.005,
            odom_pos_std_m: 0.002,
            odom_heading_std_rad: 0.002,
            odom_v_std_mps: 0.01,
            odom_omega_std_radps: 0.01,
            odom_accel_std_mps2: 0.05,
            odom_yaw_accel_std_radps2: 0.1,
            odom_sample_rate_hz: 200.0,
            odom_latency_s: 0.010,
            odom_jitter_s: 0.002,
            odom_scale_std: 0.01,
            odom_heading_drift_rad_per_sqrt_m: 0.005,
        }
    }
}

impl SensorNoiseConfig {
    /// Perfect sensors: every error zero, no latency, a camera sample every step.
    pub fn noiseless(seed: u64) -> Self {
        Self {
            seed,
            lean_std_rad: 0.0,
            lean_rate_std_radps: 0.0,
            lean_bias_std_rad: 0.0,
            lean_rate_bias_std_radps: 0.0,
            ball_pos_std_m: 0.0,
            ball_encoder_resolution_m: 0.0,
            ball_vel_std_mps: 0.0,
            yaw_std_rad: 0.0,
            yaw_rate_std_radps: 0.0,
            yaw_rate_bias_std_radps: 0.0,
            hand_pos_std_m: 0.0,
            hand_vel_std_mps: 0.0,
            hand_force_std_n: 0.0,
            hand_force_bias_std_n: 0.0,
            hand_force_bias_drift_n_per_sqrt_s: 0.0,
            hand_force_scale_std: 0.0,
            hand_force_lag_s: 0.0,
            odom_pos_std_m: 0.0,
            odom_heading_std_rad: 0.0,
            odom_v_std_mps: 0.0,
            odom_omega_std_radps: 0.0,
            odom_accel_std_mps2: 0.0,
            odom_yaw_accel_std_radps2: 0.0,
            odom_sample_rate_hz: 1000.0,
            odom_latency_s: 0.0,
            odom_jitter_s: 0.0,
            odom_scale_std: 0.0,
            odom_heading_drift_rad_per_sqrt_m: 0.0,
        }
    }

    /// Every level as (key, value), for range checks that name the key.
    pub fn levels(&self) -> [(&'static str, f64); 28] {
        [
            ("lean_std_rad", self.lean_std_rad),
            ("lean_rate_std_radps", self.lean_rate_std_radps),
            ("lean_bias_std_rad", self.lean_bias_std_rad),
            ("lean_rate_bias_std_radps", self.lean_rate_bias_std_radps),
            ("ball_pos_std_m", self.ball_pos_std_m),
            ("ball_encoder_resolution_m", self.ball_encoder_resolution_m),
            ("ball_vel_std_mps", self.ball_vel_std_mps),
            ("yaw_std_rad", self.yaw_std_rad),
            ("yaw_rate_std_radps", self.yaw_rate_std_radps),
            ("yaw_rate_bias_std_radps", self.yaw_rate_bias_std_radps),
            ("hand_pos_std_m", self.hand_pos_std_m),
            ("hand_vel_std_mps", self.hand_vel_std_mps),
            ("hand_force_std_n", self.hand_force_std_n),
            ("hand_force_bias_std_n", self.hand_force_bias_std_n),
            (
                "hand_force_bias_drift_n_per_sqrt_s",
                self.hand_force_bias_drift_n_per_sqrt_s,
            ),
            ("hand_force_scale_std", self.hand_force_scale_std),
            ("hand_force_lag_s", self.hand_force_lag_s),
            ("odom_pos_std_m", self.odom_pos_std_m),
            ("odom_heading_std_rad", self.odom_heading_std_rad),
            ("odom_v_std_mps", self.odom_v_std_mps),
            ("odom_omega_std_radps", self.odom_omega_std_radps),
            ("odom_accel_std_mps2", self.odom_accel_std_mps2),
            ("odom_yaw_accel_std_radps2", self.odom_yaw_accel_std_radps2),
            ("odom_sample_rate_hz", self.odom_sample_rate_hz),
            ("odom_latency_s", self.odom_latency_s),
            ("odom_jitter_s", self.odom_jitter_s),
            ("odom_scale_std", self.odom_scale_std),
            (
                "odom_heading_drift_rad_per_sqrt_m",
                self.odom_heading_drift_rad_per_sqrt_m,
            ),
        ]
    }

    /// Checks every level: finite, >= 0, the camera rate positive, scale errors below 50 %.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        for (k, v) in self.levels() {
            if !(v.is_finite() && v >= 0.0) {
                return Err((k, format!("{v} must be finite and >= 0")));
            }
        }
        if self.odom_sample_rate_hz <= 0.0 {
            return Err(("odom_sample_rate_hz", "must be > 0".into()));
        }
        for (k, v) in [
            ("hand_force_scale_std", self.hand_force_scale_std),
            ("odom_scale_std", self.odom_scale_std),
        ] {
            if v > 0.2 {
                return Err((k, format!("{v} is above 0.2 (a 20 % scale error)")));
            }
        }
        if self.odom_latency_s + self.odom_jitter_s > 0.5 {
            return Err((
                "odom_latency_s",
                "latency + jitter above 0.5 s is not a tracking camera".into(),
            ));
        }
        Ok(())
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
    /// Hand force as the joint torque sensors estimate it (scale, bias, lag, noise).
    pub hand_force_body_n: [[f64; 3]; 2],
}

/// Chair pose and velocity in the world frame (truth, or what the chair's camera reports).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ChairOdometry {
    /// Rear-axle centre O.
    pub pos_x_m: f64,
    pub pos_y_m: f64,
    pub heading_rad: f64,
    /// Forward speed of O.
    pub v_mps: f64,
    pub omega_radps: f64,
    /// Acceleration of O in {W} [forward, lateral].
    pub accel_w_mps2: [f64; 2],
    /// Yaw acceleration.
    pub yaw_accel_radps2: f64,
    /// Simulated time the sample describes (the camera's timestamp).
    pub sample_time_s: f64,
}

/// The camera's integrated motion estimate (drifts with distance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct CameraTrack {
    scale: f64,
    heading_err_rad: f64,
    pos_m: [f64; 2],
    last_truth: Option<ChairOdometry>,
    next_sample_s: f64,
    /// Samples taken and not yet delivered: (arrival time, sample).
    in_flight: VecDeque<(f64, ChairOdometry)>,
    /// The newest delivered sample.
    delivered: Option<ChairOdometry>,
}

/// Sensors with their per-run errors and their state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sensors {
    config: SensorNoiseConfig,
    rng_ballbot: Rng,
    rng_arms: Rng,
    rng_odom: Rng,
    rng_drift: Rng,
    lean_bias_rad: [f64; 2],
    lean_rate_bias_radps: [f64; 2],
    yaw_rate_bias_radps: f64,
    /// Integrated yaw-rate bias.
    yaw_drift_rad: f64,
    hand_force_bias_n: [[f64; 3]; 2],
    hand_force_scale: [[f64; 3]; 2],
    /// The lagged true force; None until the first sample (starts at the truth).
    hand_force_lagged_n: Option<[[f64; 3]; 2]>,
    camera: CameraTrack,
    time_s: f64,
}

impl Sensors {
    /// Sensors for `config`; the per-run errors (biases, scales) are drawn here.
    pub fn new(config: SensorNoiseConfig) -> Self {
        let mut root = Rng::new(config.seed);
        let rng_ballbot = root.fork();
        let rng_arms = root.fork();
        let rng_odom = root.fork();
        let mut bias_rng = root.fork();
        let rng_drift = root.fork();
        let mut hand_force_bias_n = [[0.0; 3]; 2];
        let mut hand_force_scale = [[1.0; 3]; 2];
        for (hand, scale) in hand_force_bias_n.iter_mut().zip(&mut hand_force_scale) {
            for (c, s) in hand.iter_mut().zip(scale.iter_mut()) {
                *c = bias_rng.normal(config.hand_force_bias_std_n);
                *s = 1.0 + bias_rng.normal(config.hand_force_scale_std);
            }
        }
        let lean_bias_rad = [
            bias_rng.normal(config.lean_bias_std_rad),
            bias_rng.normal(config.lean_bias_std_rad),
        ];
        let lean_rate_bias_radps = [
            bias_rng.normal(config.lean_rate_bias_std_radps),
            bias_rng.normal(config.lean_rate_bias_std_radps),
        ];
        let yaw_rate_bias_radps = bias_rng.normal(config.yaw_rate_bias_std_radps);
        let camera = CameraTrack {
            scale: 1.0 + bias_rng.normal(config.odom_scale_std),
            heading_err_rad: 0.0,
            pos_m: [0.0; 2],
            last_truth: None,
            next_sample_s: 0.0,
            in_flight: VecDeque::new(),
            delivered: None,
        };
        Self {
            config,
            rng_ballbot,
            rng_arms,
            rng_odom,
            rng_drift,
            lean_bias_rad,
            lean_rate_bias_radps,
            yaw_rate_bias_radps,
            yaw_drift_rad: 0.0,
            hand_force_bias_n,
            hand_force_scale,
            hand_force_lagged_n: None,
            camera,
            time_s: 0.0,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &SensorNoiseConfig {
        &self.config
    }

    /// The per-run hand force scale factors (for tests and reports).
    pub fn hand_force_scale(&self) -> [[f64; 3]; 2] {
        self.hand_force_scale
    }

    /// The per-run errors this run drew, for the log and the run's folder
    /// (`--sensor-errors-out`): an experiment's figures (the estimated mass above all, which the
    /// force and camera scale errors bias one to one) can only be judged against what the
    /// sensors got wrong. Scales as fractions (+0.02: reads 2 % high), biases in their units.
    pub fn drawn_errors_json(&self) -> serde_json::Value {
        let scale = |hand: &[f64; 3]| hand.map(|k| k - 1.0);
        serde_json::json!({
            "hand_force_scale": [scale(&self.hand_force_scale[0]), scale(&self.hand_force_scale[1])],
            "hand_force_bias_x_n": [self.hand_force_bias_n[0][0], self.hand_force_bias_n[1][0]],
            "camera_scale": self.camera.scale - 1.0,
            "lean_bias_rad": self.lean_bias_rad,
            "yaw_rate_bias_radps": self.yaw_rate_bias_radps,
        })
    }

    /// Advances the sensors' own dynamics to `time_s` (bias drift, force lag, camera samples),
    /// given the true hand forces and chair motion at that time.
    pub fn advance(&mut self, time_s: f64, hand_force_n: &[[f64; 3]; 2], chair: &ChairOdometry) {
        let dt = (time_s - self.time_s).max(0.0);
        self.time_s = time_s;
        let c = &self.config;
        self.yaw_drift_rad += self.yaw_rate_bias_radps * dt;
        let walk = c.hand_force_bias_drift_n_per_sqrt_s * dt.sqrt();
        for hand in self.hand_force_bias_n.iter_mut() {
            for b in hand.iter_mut() {
                *b += self.rng_drift.normal(walk);
            }
        }
        let lagged = self.hand_force_lagged_n.get_or_insert(*hand_force_n);
        let a = if c.hand_force_lag_s > 0.0 {
            1.0 - (-dt / c.hand_force_lag_s).exp()
        } else {
            1.0
        };
        for (l, f) in lagged.iter_mut().zip(hand_force_n) {
            for (lk, fk) in l.iter_mut().zip(f) {
                *lk += a * (fk - *lk);
            }
        }
        self.track_chair(chair);
    }

    /// The camera integrates the chair's motion and takes samples at its rate.
    fn track_chair(&mut self, truth: &ChairOdometry) {
        let c = self.config.clone();
        let cam = &mut self.camera;
        if let Some(last) = cam.last_truth {
            let (dx, dy) = (truth.pos_x_m - last.pos_x_m, truth.pos_y_m - last.pos_y_m);
            let ds = dx.hypot(dy);
            cam.heading_err_rad += self
                .rng_odom
                .normal(c.odom_heading_drift_rad_per_sqrt_m * ds.sqrt());
            let (s, co) = cam.heading_err_rad.sin_cos();
            cam.pos_m[0] += cam.scale * (co * dx - s * dy);
            cam.pos_m[1] += cam.scale * (s * dx + co * dy);
        } else {
            cam.pos_m = [truth.pos_x_m, truth.pos_y_m];
        }
        cam.last_truth = Some(*truth);
        let t = self.time_s;
        if t + 1e-9 >= cam.next_sample_s {
            cam.next_sample_s = t + 1.0 / c.odom_sample_rate_hz;
            let r = &mut self.rng_odom;
            let sample = ChairOdometry {
                pos_x_m: cam.pos_m[0] + r.normal(c.odom_pos_std_m),
                pos_y_m: cam.pos_m[1] + r.normal(c.odom_pos_std_m),
                heading_rad: truth.heading_rad
                    + cam.heading_err_rad
                    + r.normal(c.odom_heading_std_rad),
                v_mps: cam.scale * truth.v_mps + r.normal(c.odom_v_std_mps),
                omega_radps: truth.omega_radps + r.normal(c.odom_omega_std_radps),
                accel_w_mps2: [
                    cam.scale * truth.accel_w_mps2[0] + r.normal(c.odom_accel_std_mps2),
                    cam.scale * truth.accel_w_mps2[1] + r.normal(c.odom_accel_std_mps2),
                ],
                yaw_accel_radps2: truth.yaw_accel_radps2 + r.normal(c.odom_yaw_accel_std_radps2),
                sample_time_s: t,
            };
            let arrival = t + c.odom_latency_s + c.odom_jitter_s * r.uniform();
            // Deliveries stay in sample order (one USB stream).
            let arrival = cam
                .in_flight
                .back()
                .map_or(arrival, |(a, _)| arrival.max(*a));
            cam.in_flight.push_back((arrival, sample));
        }
        while cam.in_flight.front().is_some_and(|(a, _)| *a <= t + 1e-9) {
            cam.delivered = cam.in_flight.pop_front().map(|(_, s)| s);
        }
    }

    /// IMU + encoder measurement of the robot.
    pub fn ballbot(&mut self, t: &BallbotTruth) -> BallbotMeasurement {
        let c = &self.config;
        let r = &mut self.rng_ballbot;
        let q = |x: f64| {
            if c.ball_encoder_resolution_m > 0.0 {
                (x / c.ball_encoder_resolution_m).round() * c.ball_encoder_resolution_m
            } else {
                x
            }
        };
        BallbotMeasurement {
            lean_x_rad: t.lean_x_rad + self.lean_bias_rad[0] + r.normal(c.lean_std_rad),
            lean_y_rad: t.lean_y_rad + self.lean_bias_rad[1] + r.normal(c.lean_std_rad),
            lean_rate_x_radps: t.lean_rate_x_radps
                + self.lean_rate_bias_radps[0]
                + r.normal(c.lean_rate_std_radps),
            lean_rate_y_radps: t.lean_rate_y_radps
                + self.lean_rate_bias_radps[1]
                + r.normal(c.lean_rate_std_radps),
            ball_pos_x_m: q(t.ball_pos_x_m + r.normal(c.ball_pos_std_m)),
            ball_pos_y_m: q(t.ball_pos_y_m + r.normal(c.ball_pos_std_m)),
            ball_vel_x_mps: t.ball_vel_x_mps + r.normal(c.ball_vel_std_mps),
            ball_vel_y_mps: t.ball_vel_y_mps + r.normal(c.ball_vel_std_mps),
            yaw_rad: t.yaw_rad + self.yaw_drift_rad + r.normal(c.yaw_std_rad),
            yaw_rate_radps: t.yaw_rate_radps
                + self.yaw_rate_bias_radps
                + r.normal(c.yaw_rate_std_radps),
        }
    }

    /// Arm encoders and joint torque sensors.
    pub fn arms(&mut self, t: &ArmTruth) -> ArmMeasurement {
        let c = &self.config;
        let r = &mut self.rng_arms;
        let force = self.hand_force_lagged_n.unwrap_or(t.hand_force_body_n);
        let mut m = ArmMeasurement::default();
        for i in 0..2 {
            for k in 0..3 {
                m.hand_pos_body_m[i][k] = t.hand_pos_body_m[i][k] + r.normal(c.hand_pos_std_m);
                m.hand_vel_body_mps[i][k] =
                    t.hand_vel_body_mps[i][k] + r.normal(c.hand_vel_std_mps);
                m.hand_force_body_n[i][k] = self.hand_force_scale[i][k] * force[i][k]
                    + self.hand_force_bias_n[i][k]
                    + r.normal(c.hand_force_std_n);
            }
        }
        m
    }

    /// The newest camera sample that has reached the robot (None before the first arrives).
    pub fn odometry(&self) -> Option<ChairOdometry> {
        self.camera.delivered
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

    /// A chair driving straight along x at `v` from the origin, at time `t`.
    fn chair_at(t: f64, v: f64) -> ChairOdometry {
        ChairOdometry {
            pos_x_m: v * t,
            v_mps: v,
            ..Default::default()
        }
    }

    /// The record names the errors this seed drew (the mass estimate's error is judged against
    /// them), and a noiseless run says so with zeros.
    #[test]
    fn the_drawn_errors_are_reported_as_drawn() {
        let s = Sensors::new(SensorNoiseConfig {
            seed: 7,
            ..Default::default()
        });
        let e = s.drawn_errors_json();
        let left_x = s.hand_force_scale()[0][0] - 1.0;
        assert!(left_x != 0.0);
        assert_eq!(e["hand_force_scale"][0][0].as_f64(), Some(left_x), "{e}");
        let quiet = Sensors::new(SensorNoiseConfig::noiseless(7)).drawn_errors_json();
        assert_eq!(quiet["camera_scale"].as_f64(), Some(0.0), "{quiet}");
    }

    #[test]
    fn deterministic_per_seed_and_independent_streams() {
        let mut a = Sensors::new(SensorNoiseConfig::default());
        let mut b = Sensors::new(SensorNoiseConfig::default());
        // Sampling the arms on `b` only must not change its ballbot stream.
        for _ in 0..10 {
            b.arms(&ArmTruth::default());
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
    fn noise_level_bias_and_quantization() {
        let cfg = SensorNoiseConfig::default();
        let mut s = Sensors::new(cfg.clone());
        let n = 20_000;
        let (mut sum, mut sq) = (0.0, 0.0);
        for _ in 0..n {
            let e = s.ballbot(&truth()).lean_x_rad - 0.01;
            sum += e;
            sq += e * e;
        }
        let mean = sum / n as f64;
        let std = (sq / n as f64 - mean * mean).sqrt();
        assert!((std / cfg.lean_std_rad - 1.0).abs() < 0.05, "std {std}");
        // The per-run bias is the mean error, within the white noise's standard error.
        assert!((mean - s.lean_bias_rad[0]).abs() < 5.0 * cfg.lean_std_rad / (n as f64).sqrt());
        let res = cfg.ball_encoder_resolution_m;
        let m = s.ballbot(&truth());
        assert!(((m.ball_pos_x_m / res) - (m.ball_pos_x_m / res).round()).abs() < 1e-6);
        let mut q = Sensors::new(SensorNoiseConfig::noiseless(3));
        let at = ArmTruth {
            hand_force_body_n: [[5.0, 1.0, 0.0], [4.0, -1.0, 0.0]],
            ..Default::default()
        };
        assert_eq!(q.arms(&at).hand_force_body_n, at.hand_force_body_n);
        let t = truth();
        let m = q.ballbot(&t);
        assert_eq!(
            (m.lean_x_rad, m.ball_pos_y_m, m.yaw_rad),
            (t.lean_x_rad, 2.0, 0.3)
        );
    }

    #[test]
    fn yaw_drifts_with_the_gyro_bias() {
        let cfg = SensorNoiseConfig {
            yaw_std_rad: 0.0,
            yaw_rate_bias_std_radps: 0.01,
            ..SensorNoiseConfig::noiseless(4)
        };
        let mut s = Sensors::new(cfg);
        let b = s.yaw_rate_bias_radps;
        assert!(b != 0.0);
        for k in 1..=1000 {
            s.advance(k as f64 * 0.01, &[[0.0; 3]; 2], &ChairOdometry::default());
        }
        let m = s.ballbot(&truth());
        assert!((m.yaw_rad - 0.3 - 10.0 * b).abs() < 1e-9, "{}", m.yaw_rad);
    }

    #[test]
    fn hand_force_has_scale_lag_and_a_drifting_bias() {
        let cfg = SensorNoiseConfig {
            hand_force_scale_std: 0.05,
            hand_force_lag_s: 0.005,
            hand_force_bias_drift_n_per_sqrt_s: 0.1,
            ..SensorNoiseConfig::noiseless(5)
        };
        let mut s = Sensors::new(cfg);
        let scale = s.hand_force_scale();
        assert!(scale.iter().flatten().any(|k| (k - 1.0).abs() > 1e-3));
        let zero = [[0.0; 3]; 2];
        let step = [[10.0; 3]; 2];
        let at = ArmTruth {
            hand_force_body_n: step,
            ..Default::default()
        };
        s.advance(0.0, &zero, &ChairOdometry::default());
        // One lag time constant after a 10 N step: 63 % of it, times the scale.
        s.advance(0.005, &step, &ChairOdometry::default());
        let f = s.arms(&at).hand_force_body_n[0][0];
        let expect = scale[0][0] * 10.0 * (1.0 - (-1.0f64).exp());
        assert!((f - expect).abs() < 0.05, "{f} vs {expect}");
        // Long after the step: scale x force + the drifted bias; the bias's spread grows as sqrt(t).
        let mut t = 0.005;
        let mut spread = Vec::new();
        for _ in 0..100 {
            t += 1.0;
            s.advance(t, &step, &ChairOdometry::default());
            spread.push(s.arms(&at).hand_force_body_n[0][0] - scale[0][0] * 10.0);
        }
        let var = spread.iter().map(|x| x * x).sum::<f64>() / spread.len() as f64;
        // E[b(t)^2] = 0.01 t: averaged over t = 1..100 s, 0.5 N^2.
        assert!(var > 0.05 && var < 3.0, "bias variance {var}");
    }

    #[test]
    fn odometry_arrives_late_at_the_camera_rate_and_is_stamped_with_its_sample_time() {
        let cfg = SensorNoiseConfig {
            odom_sample_rate_hz: 200.0,
            odom_latency_s: 0.010,
            odom_jitter_s: 0.0,
            ..SensorNoiseConfig::noiseless(6)
        };
        let mut s = Sensors::new(cfg);
        let mut seen = Vec::new();
        for k in 0..=100 {
            let t = k as f64 * 0.001;
            s.advance(t, &[[0.0; 3]; 2], &chair_at(t, 0.5));
            if let Some(o) = s.odometry() {
                assert!((t - o.sample_time_s - 0.010).abs() < 0.0051, "age at {t}");
                assert!((o.pos_x_m - 0.5 * o.sample_time_s).abs() < 1e-12);
                seen.push(o.sample_time_s);
            } else {
                assert!(t < 0.010 - 1e-9, "no sample delivered by {t}");
            }
        }
        seen.dedup();
        // Samples every 5 ms: 0, 5, ..., 90 ms delivered by 100 ms.
        assert_eq!(seen.len(), 19, "{seen:?}");
        assert!(seen.windows(2).all(|w| (w[1] - w[0] - 0.005).abs() < 1e-9));
    }

    #[test]
    fn odometry_scale_error_and_heading_drift_grow_with_distance() {
        let cfg = SensorNoiseConfig {
            odom_scale_std: 0.02,
            odom_heading_drift_rad_per_sqrt_m: 0.01,
            odom_latency_s: 0.0,
            ..SensorNoiseConfig::noiseless(8)
        };
        let mut s = Sensors::new(cfg);
        let scale = s.camera.scale;
        for k in 0..=10_000 {
            let t = k as f64 * 0.001;
            s.advance(t, &[[0.0; 3]; 2], &chair_at(t, 1.0));
        }
        let o = s.odometry().unwrap();
        assert!((o.v_mps - scale).abs() < 1e-12, "velocity scaled");
        // 10 m driven: the position is off by the scale error and the heading drift, not by noise.
        let err = (o.pos_x_m - 10.0).hypot(o.pos_y_m);
        assert!(err > 1e-3 && err < 1.0, "pose error {err} m");
        assert!(
            o.heading_rad.abs() > 1e-4,
            "heading drift {}",
            o.heading_rad
        );
    }

    #[test]
    fn validation_names_the_bad_level() {
        let bad = SensorNoiseConfig {
            odom_jitter_s: f64::NAN,
            ..Default::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "odom_jitter_s");
        let bad = SensorNoiseConfig {
            odom_scale_std: 0.5,
            ..Default::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "odom_scale_std");
        assert!(SensorNoiseConfig::default().validate().is_ok());
        assert!(SensorNoiseConfig::noiseless(1).validate().is_ok());
    }
}
