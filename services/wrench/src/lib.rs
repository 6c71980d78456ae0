//! Handle wrench estimator: moving-average filtered, body and chair frames.
//!
//! Per control tick (500 Hz) it takes the sensed force of each hand and the sensed hand positions, all
//! in the robot body frame {B}, and returns
//! - the moving-average filtered per-hand forces, their sum and the torque about the {B} origin, and
//! - the chair-frame wrench (F_x, F_y, tau_O) about the rear-axle midpoint O in {W}, raw and filtered.
//!
//! The chair's yaw relative to the body is recovered from the hands: the horizontal vector from the
//! right hand to the left hand is the chair's +y axis. O lies `d` (handle offset) ahead of the handle
//! midpoint along the chair's +x axis. With the pusher's convention R_WB = R_z(beta), the recovered
//! chair yaw in {B} is `-beta`.
//!
//! Force convention: `*_force_n` is the force the hand applies ON the chair handle (set
//! [`WrenchConfig::sensed_force_on_robot`] if the sensor reports the reaction on the robot).
//!
//! Filtering: a simple moving average over N samples (as in the paper) on the forces and the hand
//! positions; all filtered outputs share the group delay (N - 1) / 2 samples ([`group_delay_samples`]).
//! The raw chair wrench is also returned so that the EKF can apply its own, aligned filter.

pub mod config;
pub mod joints;
pub mod node;

use nalgebra::{Matrix2, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fmt;
use wheelchair::ChairGeometry;

/// Group delay of an N-sample moving average, in samples: (N - 1) / 2.
pub const fn group_delay_samples(window: usize) -> f64 {
    if window == 0 {
        0.0
    } else {
        (window - 1) as f64 / 2.0
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum WrenchError {
    NonFinite {
        what: &'static str,
    },
    /// The measured distance between the hands disagrees with the handle spacing: the hands are not
    /// on the handles (or the sensing is wrong), so the chair frame cannot be recovered.
    HandSpacing {
        measured_m: f64,
        expected_m: f64,
        tolerance_m: f64,
    },
    Config {
        what: &'static str,
    },
}

impl fmt::Display for WrenchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WrenchError::NonFinite { what } => write!(f, "wrench: {what} is not finite"),
            WrenchError::HandSpacing {
                measured_m,
                expected_m,
                tolerance_m,
            } => write!(
                f,
                "wrench: hands are {measured_m:.3} m apart, handles {expected_m:.3} m \
                 (tolerance {tolerance_m:.3} m): cannot recover the chair frame"
            ),
            WrenchError::Config { what } => write!(f, "wrench: invalid config: {what}"),
        }
    }
}

impl std::error::Error for WrenchError {}

/// Estimator tunables.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WrenchConfig {
    pub geometry: ChairGeometry,
    /// Moving-average window N, samples. Our choice: 50 at 500 Hz = 0.1 s (delay 49 ms).
    pub window: usize,
    /// Tick rate, Hz (for the delay in seconds only).
    pub rate_hz: f64,
    /// Allowed |measured hand distance - l_h|, m. Our choice: 0.1 m (the notes' arm mismatch is <= 5 cm).
    pub hand_spacing_tolerance_m: f64,
    /// True if the sensed forces are the chair's reaction on the robot (they are negated).
    pub sensed_force_on_robot: bool,
}

impl Default for WrenchConfig {
    fn default() -> Self {
        Self {
            geometry: ChairGeometry::default(),
            window: 50,
            rate_hz: 500.0,
            hand_spacing_tolerance_m: 0.1,
            sensed_force_on_robot: false,
        }
    }
}

/// One tick of sensed arm data, all in {B}.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct HandSample {
    pub left_force_n: [f64; 3],
    pub right_force_n: [f64; 3],
    pub left_position_m: [f64; 3],
    pub right_position_m: [f64; 3],
}

/// Wrench in the chair frame {W}: force components and yaw torque about O.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ChairFrameWrench {
    pub force_x_n: f64,
    /// Lateral force: absorbed by the wheels, reported for monitoring.
    pub force_y_n: f64,
    pub torque_o_nm: f64,
}

/// Filtered wrench in {B}.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BodyWrench {
    pub left_force_n: [f64; 3],
    pub right_force_n: [f64; 3],
    pub total_force_n: [f64; 3],
    /// Sum of p_i x F_i about the {B} origin (shoulder centre), using the filtered hand positions.
    pub total_torque_nm: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct WrenchEstimate {
    pub body: BodyWrench,
    /// From the filtered forces and positions.
    pub chair: ChairFrameWrench,
    /// From this tick's raw sample (for a consumer that filters itself).
    pub chair_raw: ChairFrameWrench,
    /// Chair yaw relative to {B} (filtered positions), rad; equals -beta in the pusher's convention.
    pub chair_yaw_in_body_rad: f64,
    /// Position of O in {B} (x, y), m.
    pub axle_centre_in_body_m: [f64; 2],
    /// Number of samples currently in the window (< N while filling).
    pub samples_in_window: usize,
}

/// Exact running moving average of a fixed-size array.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct MovingAverage<const K: usize> {
    window: usize,
    #[serde(with = "vecdeque_arrays")]
    samples: VecDeque<[f64; K]>,
}

impl<const K: usize> MovingAverage<K> {
    fn new(window: usize) -> Self {
        Self {
            window,
            samples: VecDeque::with_capacity(window),
        }
    }
    /// Summing the window each tick (N <= a few hundred, K = 12) avoids running-sum drift.
    fn push(&mut self, x: [f64; K]) -> [f64; K] {
        if self.samples.len() == self.window {
            self.samples.pop_front();
        }
        self.samples.push_back(x);
        let n = self.samples.len() as f64;
        let mut sum = [0.0; K];
        for s in &self.samples {
            for (a, b) in sum.iter_mut().zip(s) {
                *a += b;
            }
        }
        sum.map(|a| a / n)
    }
}

/// serde for VecDeque<[f64; K]> with const generic K (serde's array impls stop at 32 but need a
/// concrete length; going through Vec<Vec<f64>> keeps it simple).
mod vecdeque_arrays {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    use std::collections::VecDeque;

    pub fn serialize<S: Serializer, const K: usize>(
        v: &VecDeque<[f64; K]>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        let rows: Vec<Vec<f64>> = v.iter().map(|a| a.to_vec()).collect();
        rows.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const K: usize>(
        d: D,
    ) -> Result<VecDeque<[f64; K]>, D::Error> {
        let rows = Vec::<Vec<f64>>::deserialize(d)?;
        rows.into_iter()
            .map(|r| {
                <[f64; K]>::try_from(r.as_slice())
                    .map_err(|_| serde::de::Error::custom("wrong sample length"))
            })
            .collect()
    }
}

/// The estimator. Serde-serialisable for a hot-swap handover.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WrenchEstimator {
    cfg: WrenchConfig,
    /// [F_L(3), F_R(3), p_L(3), p_R(3)]
    filter: MovingAverage<12>,
    last: Option<WrenchEstimate>,
}

fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

fn arr3(v: Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// Chair frame from the hands: returns (yaw of {W} in {B}, O in {B}, wrench about O in {W}).
fn chair_wrench(
    cfg: &WrenchConfig,
    f_l: Vector3<f64>,
    f_r: Vector3<f64>,
    p_l: Vector3<f64>,
    p_r: Vector3<f64>,
) -> Result<(f64, Vector2<f64>, ChairFrameWrench), WrenchError> {
    let across = (p_l - p_r).xy();
    let spacing = across.norm();
    let expected = cfg.geometry.handle_spacing_m;
    if (spacing - expected).abs() > cfg.hand_spacing_tolerance_m {
        return Err(WrenchError::HandSpacing {
            measured_m: spacing,
            expected_m: expected,
            tolerance_m: cfg.hand_spacing_tolerance_m,
        });
    }
    // +y_W = across / |across|; +x_W = R_z(-90 deg) y_W.
    let yaw = across.y.atan2(across.x) - std::f64::consts::FRAC_PI_2;
    let (s, c) = yaw.sin_cos();
    let r_bw = Matrix2::new(c, -s, s, c);
    let x_w = r_bw.column(0).into_owned();
    let mid = 0.5 * (p_l + p_r).xy();
    let o = mid + cfg.geometry.handle_offset_m * x_w;
    let to_w = |v: Vector2<f64>| r_bw.transpose() * v;
    let (fl, fr) = (to_w(f_l.xy()), to_w(f_r.xy()));
    let (rl, rr) = (to_w(p_l.xy() - o), to_w(p_r.xy() - o));
    let cross = |r: Vector2<f64>, f: Vector2<f64>| r.x * f.y - r.y * f.x;
    Ok((
        yaw,
        o,
        ChairFrameWrench {
            force_x_n: fl.x + fr.x,
            force_y_n: fl.y + fr.y,
            torque_o_nm: cross(rl, fl) + cross(rr, fr),
        },
    ))
}

impl WrenchEstimator {
    pub fn new(cfg: WrenchConfig) -> Result<Self, WrenchError> {
        cfg.geometry.validate().map_err(|_| WrenchError::Config {
            what: "geometry must be finite and positive",
        })?;
        if cfg.window == 0 {
            return Err(WrenchError::Config {
                what: "window must be >= 1",
            });
        }
        if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
            return Err(WrenchError::Config {
                what: "rate_hz must be positive",
            });
        }
        if !(cfg.hand_spacing_tolerance_m.is_finite() && cfg.hand_spacing_tolerance_m > 0.0) {
            return Err(WrenchError::Config {
                what: "hand_spacing_tolerance_m must be positive",
            });
        }
        Ok(Self {
            cfg,
            filter: MovingAverage::new(cfg.window),
            last: None,
        })
    }

    pub fn config(&self) -> &WrenchConfig {
        &self.cfg
    }

    /// Group delay of the filtered outputs, samples: (N - 1) / 2.
    pub fn group_delay_samples(&self) -> f64 {
        group_delay_samples(self.cfg.window)
    }

    /// Group delay of the filtered outputs, s.
    pub fn group_delay_s(&self) -> f64 {
        self.group_delay_samples() / self.cfg.rate_hz
    }

    /// Last good estimate (None before the first good sample).
    pub fn last(&self) -> Option<&WrenchEstimate> {
        self.last.as_ref()
    }

    /// One tick. A non-finite sample or hands off the handles gives an error and leaves the filter
    /// unchanged (the last good estimate stays available through [`WrenchEstimator::last`]).
    pub fn update(&mut self, sample: &HandSample) -> Result<WrenchEstimate, WrenchError> {
        let all = [
            sample.left_force_n,
            sample.right_force_n,
            sample.left_position_m,
            sample.right_position_m,
        ];
        if !all.iter().flatten().all(|x| x.is_finite()) {
            return Err(WrenchError::NonFinite {
                what: "hand sample",
            });
        }
        let sign = if self.cfg.sensed_force_on_robot {
            -1.0
        } else {
            1.0
        };
        let (f_l, f_r) = (
            sign * v3(sample.left_force_n),
            sign * v3(sample.right_force_n),
        );
        let (p_l, p_r) = (v3(sample.left_position_m), v3(sample.right_position_m));
        let (_, _, chair_raw) = chair_wrench(&self.cfg, f_l, f_r, p_l, p_r)?;

        let mut packed = [0.0; 12];
        for (i, v) in [f_l, f_r, p_l, p_r].iter().enumerate() {
            packed[3 * i..3 * i + 3].copy_from_slice(v.as_slice());
        }
        let mut filter = self.filter.clone();
        let avg = filter.push(packed);
        let part = |i: usize| Vector3::new(avg[3 * i], avg[3 * i + 1], avg[3 * i + 2]);
        let (fl, fr, pl, pr) = (part(0), part(1), part(2), part(3));
        // Filtered positions are an average of valid ones; the spacing check still guards the
        // (theoretical) case of a window that mixes very different grasps.
        let (yaw, o, chair) = chair_wrench(&self.cfg, fl, fr, pl, pr)?;
        let estimate = WrenchEstimate {
            body: BodyWrench {
                left_force_n: arr3(fl),
                right_force_n: arr3(fr),
                total_force_n: arr3(fl + fr),
                total_torque_nm: arr3(pl.cross(&fl) + pr.cross(&fr)),
            },
            chair,
            chair_raw,
            chair_yaw_in_body_rad: yaw,
            axle_centre_in_body_m: [o.x, o.y],
            samples_in_window: filter.samples.len(),
        };
        self.filter = filter;
        self.last = Some(estimate);
        Ok(estimate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand sample for a chair whose frame is yawed by `yaw` in {B} with O at `o`, given the forces on
    /// the handles in {W}.
    fn sample_for(
        cfg: &WrenchConfig,
        yaw: f64,
        o: Vector2<f64>,
        f_l_w: Vector2<f64>,
        f_r_w: Vector2<f64>,
        z: f64,
    ) -> HandSample {
        let (s, c) = yaw.sin_cos();
        let r = Matrix2::new(c, -s, s, c);
        let g = &cfg.geometry;
        let pl = o + r * g.left_handle_m();
        let pr = o + r * g.right_handle_m();
        let fl = r * f_l_w;
        let fr = r * f_r_w;
        HandSample {
            left_force_n: [fl.x, fl.y, 1.5],
            right_force_n: [fr.x, fr.y, -0.5],
            left_position_m: [pl.x, pl.y, z],
            right_position_m: [pr.x, pr.y, z],
        }
    }

    #[test]
    fn constant_input_passes_through_exactly() {
        let cfg = WrenchConfig {
            window: 7,
            ..Default::default()
        };
        let mut est = WrenchEstimator::new(cfg).unwrap();
        let s = sample_for(
            &cfg,
            0.0,
            Vector2::new(0.5, 0.0),
            Vector2::new(10.0, 2.0),
            Vector2::new(12.0, -1.0),
            -0.515,
        );
        let mut last = None;
        for _ in 0..20 {
            last = Some(est.update(&s).unwrap());
        }
        let e = last.unwrap();
        for i in 0..3 {
            assert!((e.body.left_force_n[i] - s.left_force_n[i]).abs() < 1e-12);
            assert!((e.body.right_force_n[i] - s.right_force_n[i]).abs() < 1e-12);
        }
        assert!((e.chair.force_x_n - 22.0).abs() < 1e-12);
        assert!((e.chair.force_y_n - 1.0).abs() < 1e-12);
        assert!((e.chair.torque_o_nm - e.chair_raw.torque_o_nm).abs() < 1e-12);
        // Exactly representable values pass bit-exactly.
        let mut est = WrenchEstimator::new(cfg).unwrap();
        let exact = HandSample {
            left_force_n: [8.0, 0.5, 0.25],
            right_force_n: [4.0, -0.5, 0.0],
            left_position_m: [0.375, 0.25, -0.5],
            right_position_m: [0.375, -0.25, -0.5],
        };
        for _ in 0..20 {
            let e = est.update(&exact).unwrap();
            assert_eq!(e.body.left_force_n, exact.left_force_n);
            assert_eq!(e.body.total_force_n, [12.0, 0.0, 0.25]);
        }
    }

    #[test]
    fn step_reaches_half_after_documented_delay() {
        for window in [1, 4, 7, 50] {
            let cfg = WrenchConfig {
                window,
                ..Default::default()
            };
            let mut est = WrenchEstimator::new(cfg).unwrap();
            let o = Vector2::new(0.5, 0.0);
            let zero = sample_for(&cfg, 0.0, o, Vector2::zeros(), Vector2::zeros(), -0.5);
            let step = sample_for(
                &cfg,
                0.0,
                o,
                Vector2::new(10.0, 0.0),
                Vector2::new(10.0, 0.0),
                -0.5,
            );
            let k0 = 100;
            let out: Vec<f64> = (0..k0 + 2 * window + 2)
                .map(|k| {
                    let s = if k < k0 { &zero } else { &step };
                    est.update(s).unwrap().chair.force_x_n / 20.0
                })
                .collect();
            // 50 % crossing by linear interpolation; the input's crossing is at k0 - 0.5.
            let j = out.iter().position(|y| *y >= 0.5).unwrap();
            let crossing = if j == 0 || out[j] == 0.5 {
                j as f64
            } else {
                (j - 1) as f64 + (0.5 - out[j - 1]) / (out[j] - out[j - 1])
            };
            let delay = crossing - (k0 as f64 - 0.5);
            assert!(
                (delay - group_delay_samples(window)).abs() < 1e-9,
                "N {window}: delay {delay}"
            );
            assert!((est.group_delay_s() - group_delay_samples(window) / 500.0).abs() < 1e-15);
        }
    }

    #[test]
    fn rotated_configuration_is_transformed_to_chair_frame() {
        let cfg = WrenchConfig::default();
        let geom = cfg.geometry;
        let mut est = WrenchEstimator::new(cfg).unwrap();
        let yaw = 0.4; // chair yawed left in {B}: beta = -0.4 in the pusher's convention
        let o = Vector2::new(0.52, 0.07);
        let (fl, fr) = (Vector2::new(14.0, 3.0), Vector2::new(6.0, -2.0));
        let s = sample_for(&cfg, yaw, o, fl, fr, -0.5);
        let e = est.update(&s).unwrap();
        assert!((e.chair_yaw_in_body_rad - yaw).abs() < 1e-12);
        assert!((e.axle_centre_in_body_m[0] - o.x).abs() < 1e-12);
        assert!((e.axle_centre_in_body_m[1] - o.y).abs() < 1e-12);
        // Same (F_x, tau_O) as the wheelchair crate's handle mapping, applied in {W}.
        let expect = geom.handle_forces_to_wrench(fl, fr);
        assert!((e.chair.force_x_n - expect.force_x_n).abs() < 1e-12);
        assert!((e.chair.torque_o_nm - expect.torque_z_nm).abs() < 1e-12);
        assert!((e.chair.force_y_n - 1.0).abs() < 1e-12);
        // Body-frame totals: sum of forces and torque about the {B} origin.
        let total = Vector3::from(e.body.total_force_n);
        let fsum = v3(s.left_force_n) + v3(s.right_force_n);
        assert!((total - fsum).norm() < 1e-12);
        let tau = v3(s.left_position_m).cross(&v3(s.left_force_n))
            + v3(s.right_position_m).cross(&v3(s.right_force_n));
        assert!((Vector3::from(e.body.total_torque_nm) - tau).norm() < 1e-12);
    }

    #[test]
    fn reaction_sign_option_negates() {
        let cfg = WrenchConfig {
            sensed_force_on_robot: true,
            window: 1,
            ..Default::default()
        };
        let mut est = WrenchEstimator::new(cfg).unwrap();
        let s = sample_for(
            &cfg,
            0.0,
            Vector2::new(0.5, 0.0),
            Vector2::new(-5.0, 0.0),
            Vector2::new(-5.0, 0.0),
            -0.5,
        );
        assert!((est.update(&s).unwrap().chair.force_x_n - 10.0).abs() < 1e-12);
    }

    #[test]
    fn nan_and_bad_grasp_rejected_keeping_last_good() {
        let cfg = WrenchConfig {
            window: 5,
            ..Default::default()
        };
        let mut est = WrenchEstimator::new(cfg).unwrap();
        let good = sample_for(
            &cfg,
            0.1,
            Vector2::new(0.5, 0.0),
            Vector2::new(5.0, 0.0),
            Vector2::new(5.0, 0.0),
            -0.5,
        );
        for _ in 0..3 {
            est.update(&good).unwrap();
        }
        let before = est.clone();
        let mut nan = good;
        nan.left_force_n[1] = f64::NAN;
        assert!(matches!(
            est.update(&nan),
            Err(WrenchError::NonFinite { .. })
        ));
        let mut apart = good;
        apart.left_position_m[1] += 0.3;
        let err = est.update(&apart).unwrap_err();
        assert!(matches!(err, WrenchError::HandSpacing { .. }));
        assert!(err.to_string().contains("apart"));
        assert_eq!(est, before);
        assert!(est.last().is_some());
        // bincode handover keeps the filter contents.
        let bytes = bincode::serialize(&est).unwrap();
        let mut back: WrenchEstimator = bincode::deserialize(&bytes).unwrap();
        assert_eq!(back.update(&good).unwrap(), est.update(&good).unwrap());
        assert!(
            WrenchEstimator::new(WrenchConfig {
                window: 0,
                ..Default::default()
            })
            .is_err()
        );
    }
}
