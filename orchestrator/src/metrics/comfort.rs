//! Metric sets of the comfort and safety experiments (`smoothness`, `compliance`,
//! `steering-ablation`: paper Sec. V-B, V-C and Fig. 7), with the model notes' definitions
//! (section 4). Metrics read the truth topics (`truth/chair`, `truth/robot`); no controller does.
//!
//! Smoothness: the chair's acceleration in its own frame {W} at O, `a_x = dv/dt` (central
//! difference of the truth v at 100 Hz) and `a_y = v omega` (the centripetal term; O has no
//! sideways velocity), each low-passed at 5 Hz with a zero-phase Butterworth, RMS over the drive
//! (first motion command to the end of the run). The human-like reference is simulated here,
//! offline: the run's truth chair ([`truth_chair`]) driven along the *commanded* path (the route
//! around the obstacle, integrated from `cmd/velocity`) with the command's speed changes replaced
//! by minimum-jerk ones over the same intervals (same speed levels, path length and duration), by
//! a stiff, well-damped computed-torque force controller; the same acceleration chain then gives
//! its RMS. The planar plant has no z acceleration.

use super::pushing::smooth_zero_phase;
use super::{Evaluated, MetricSet, Sense};
use crate::error::{Error, Result};
use crate::plot::{Panel, Series};
use crate::recording::Recording;
use std::f64::consts::{PI, TAU};
use wheelchair::{ChairGeometry, ChairState, ChairWrench, TruthModel, TruthParams};

const LEAN: &str = "max norm of the whole-robot CoM lean over the run (truth/robot, both planes); a fall is 20 deg";

pub const SETS: &[MetricSet] = &[
    MetricSet {
        name: "smoothness",
        rows: &[
            (
                "rms_accel_x_pct",
                "+25.3 %",
                "100 (robot - reference) / reference of the RMS chair acceleration along {W} x (dv/dt at O; truth, low-passed 5 Hz, first motion command to the end of the run); target <= 0 (improved)",
            ),
            (
                "rms_accel_y_pct",
                "+21.7 %",
                "the same along {W} y (v omega at O); target <= 0 (improved)",
            ),
            (
                "rms_accel_z_pct",
                "+19 %",
                "not measured: the simulated chair is planar (no vertical dynamics)",
            ),
            ("rms_accel_x_mps2", "-", "robot: RMS a_x, m/s^2"),
            ("rms_accel_y_mps2", "-", "robot: RMS a_y, m/s^2"),
            (
                "rms_accel_x_ref_mps2",
                "-",
                "human-like reference: RMS a_x (minimum-jerk speed changes v0 + dv (3 tau^2 - 2 tau^3) over the command's ramps, the commanded path, the run's truth chair, computed-torque PD at 10 rad/s, critically damped)",
            ),
            ("rms_accel_y_ref_mps2", "-", "human-like reference: RMS a_y"),
            (
                "rms_accel_x_ref_rest_to_rest_mps2",
                "-",
                "for comparison: a single rest-to-rest minimum-jerk s(t) = S (10 tau^3 - 15 tau^4 + 6 tau^5) over the same path and duration (peak speed 1.875 S/T), RMS a_x",
            ),
            (
                "rms_accel_y_ref_rest_to_rest_mps2",
                "-",
                "the same, RMS a_y",
            ),
            (
                "path_dev_max_m",
                "-",
                "max distance of the robot-pushed chair's O (truth) from the commanded path",
            ),
            (
                "ref_path_dev_max_m",
                "-",
                "the same for the reference (its tracking error; should be near 0)",
            ),
        ],
        optional_rows: &[],
        notes: "Both the robot's and the reference's figures come from the same acceleration chain on the same samples (100 Hz, the truth topic's stamps). The reference follows the commanded path (integrated from the recorded cmd/velocity from the chair's start pose), not the robot's trace, so it does not inherit the robot's wobble; `path_dev_max_m` says how far the robot strayed from that path. Its speed levels and ramp intervals are the command's, so its path length and duration are the command's; a minimum-jerk speed change has sqrt(1.2) = 1.095 times the RMS acceleration of a constant-acceleration ramp of the same duration, so a chair that followed the linear ramps exactly would be about 9 % below the reference in x. The rest-to-rest profile is shown for comparison only: it drives the middle of the path at 1.875 times the mean speed, through the curves too.",
        senses: &[
            ("rms_accel_z_pct", Sense::Descriptive),
            ("rms_accel_x_ref_mps2", Sense::Descriptive),
            ("rms_accel_x_ref_rest_to_rest_mps2", Sense::Descriptive),
            ("rms_accel_y_ref_rest_to_rest_mps2", Sense::Descriptive),
            ("ref_path_dev_max_m", Sense::Descriptive),
        ],
        why_nan: &[],
        compute: smoothness,
    },
    MetricSet {
        name: "compliance",
        rows: &[
            (
                "transmission_x",
                "about 1 (the chair mirrors the robot)",
                "40 N, 0.5 s half-sine on the body 1 m above the floor along x while tracking 0.1 m/s: peak |change| of the chair's velocity at the handle midpoint / peak |change| of the robot's (ball, truth) velocity, along the chair's axis at the push, within the push and 1.5 s after it; changes from the mean over 0.3 s before the push",
            ),
            (
                "transmission_y",
                "< 1 (attenuated)",
                "the same for the push along y (the chair's lateral axis)",
            ),
            (
                "f_min_x_n",
                "22.7 N",
                "zero command, body force ramped at 2 N/s along x: the force (truth/robot body_force_n) when the chair's O has moved 1 cm along its heading from where it was at the ramp start, beyond the drift it had over the 1 s before the ramp (extrapolated)",
            ),
            (
                "f_min_y_n",
                "12.3 N",
                "the same along y: the force when the handle midpoint has moved 1 cm sideways (chair frame at the ramp start) or the chair has yawed 1 deg, beyond the drift",
            ),
            (
                "f_min_x_statics_n",
                "-",
                "quasi-static F_min of the truth model, x: C_rr m g h_f / h_push (the held CoM lean passes the push to the handles times h_push / h_f)",
            ),
            (
                "f_min_y_statics_n",
                "-",
                "the same, y: scrub torque / d x h_f / h_push (d: handle offset behind the axle)",
            ),
            (
                "tracked_speed_mps",
                "0.1 m/s",
                "mean chair speed (truth) over the 2 s before the x push: whether the pusher was tracking the command",
            ),
            ("max_lean_deg", "- (stays up)", LEAN),
            (
                "recovery_s",
                "- (target <= 2 s)",
                "max over the two pushes of the time from the push's end to the last exit of the chair's speed (truth, 0.2 s zero-phase moving average) from the command +-0.02 m/s, before the next push or command change; the window's length if it never returns",
            ),
            ("recovery_x_s", "-", "the same for the x push alone"),
            ("recovery_y_s", "-", "the same for the y push alone"),
            (
                "robot_dv_x_mps",
                "-",
                "x push: peak robot velocity change (the denominator of transmission_x), m/s",
            ),
            (
                "chair_dv_x_mps",
                "-",
                "x push: peak chair velocity change, m/s",
            ),
            (
                "robot_dv_y_mps",
                "-",
                "y push: peak robot velocity change, m/s",
            ),
            (
                "chair_dv_y_mps",
                "-",
                "y push: peak chair velocity change, m/s",
            ),
        ],
        optional_rows: &[],
        notes: "The pushes and ramps are found in the recording (truth/robot body_force_n: the force the simulator applied; sim/disturbance for its height), not in the profile. Velocities: robot = ball centre (truth), chair = handle midpoint, v x_W - omega d y_W with d the handle offset behind the axle (the chair's O cannot move sideways; its handles can, by yawing). F_min against the statics: the truth model's Coulomb terms are smoothed, C_rr m g tanh(v / eps_v) and tau_scrub tanh(omega / eps_omega), so there is no true stiction: a force below the Coulomb level lets the chair creep at eps atanh(F / F_c), and the 1 cm / 1 deg criterion of a 2 N/s ramp trips below the static figure (in y most: 1 deg of yaw is 0.9 s at half the scrub torque with eps_omega = 0.02 rad/s). Whatever the pusher's feedback adds at a zero command comes on top. A ramp that never moves the chair gives no figure (n/a).",
        // F_min is compared with the paper's and the statics, not ranked.
        senses: &[
            ("f_min_x_n", Sense::Descriptive),
            ("f_min_y_n", Sense::Descriptive),
            ("f_min_x_statics_n", Sense::Descriptive),
            ("f_min_y_statics_n", Sense::Descriptive),
            ("tracked_speed_mps", Sense::Descriptive),
            ("robot_dv_x_mps", Sense::Descriptive),
            ("chair_dv_x_mps", Sense::Descriptive),
            ("robot_dv_y_mps", Sense::Descriptive),
            ("chair_dv_y_mps", Sense::Descriptive),
        ],
        why_nan: &[(
            "recovery_s",
            "the tracked speed did not recover within the window",
        )],
        compute: compliance,
    },
    MetricSet {
        name: "steering_ablation",
        rows: &[
            (
                "max_lateral_lean_deg",
                "smaller with steering (Fig. 7)",
                "max |whole-robot CoM lean to the body's left| (truth/robot com_lean_rad rotated into {B} by the body yaw) from the turn command's start to its end",
            ),
            (
                "max_lateral_lean_cmd_deg",
                "-",
                "the same for the pusher's commanded CoM lean (robot/lean_cmd, {B} left)",
            ),
            (
                "mean_lateral_lean_deg",
                "-",
                "mean |lateral CoM lean| (truth) over the last 5 s of the turn hold",
            ),
            (
                "max_steer_deg",
                "<= 35 deg",
                "max |body yaw - chair heading| (truth) over the run",
            ),
            (
                "omega_mean_radps",
                "-",
                "mean chair yaw rate (truth, 0.2 s zero-phase moving average) over the last 5 s of the turn hold",
            ),
            ("omega_err_pct", "-", "100 |omega_mean - command| / command"),
            ("max_lean_deg", "<= 10 deg", LEAN),
        ],
        optional_rows: &[],
        notes: "`steering` / `no-steering`: the paper's pusher (quasi-static, paper EKF) with its steering law / with `--steering off` (beta = 0: the body stays aligned with the chair and the optimizer turns the chair with the lateral lean phi_y alone). The quasi-static optimizer asks only for the viscous yaw torque of its model at the commanded rate; the chair's scrub torque (about 2 N m in the simulator) is not in that model and there is no feedback, so the paper mode hardly turns the chair and both of its leans stay small. `improved-*`: the same ablation on the improved mode, which turns the chair (`--steering on` raises its shipped steering limit of 0 to the paper's 35 deg). Fig. 7 of the paper plots the optimizer's lean; we plot both the commanded and the actual (truth) lateral lean.",
        senses: &[
            ("max_lateral_lean_cmd_deg", Sense::Descriptive),
            ("mean_lateral_lean_deg", Sense::Descriptive),
            ("omega_mean_radps", Sense::Descriptive),
        ],
        why_nan: &[],
        compute: steering_ablation,
    },
];

// ---------------------------------------------------------------------------------------------
// Signal tools

/// Rest-to-rest minimum-jerk position fraction s/S at tau = t/T (Flash and Hogan 1985):
/// 10 tau^3 - 15 tau^4 + 6 tau^5, clamped outside [0, 1].
pub fn min_jerk_position(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

/// Its speed in units of S/T: 30 tau^2 (1 - tau)^2 (peak 1.875 at tau = 1/2), 0 outside.
pub fn min_jerk_position_rate(tau: f64) -> f64 {
    if !(0.0..=1.0).contains(&tau) {
        return 0.0;
    }
    30.0 * tau * tau * (1.0 - tau) * (1.0 - tau)
}

/// Minimum-jerk speed change with zero acceleration at both ends, as a fraction of the change:
/// 3 tau^2 - 2 tau^3, clamped outside [0, 1].
pub fn min_jerk_speed_change(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Second-order Butterworth low-pass (bilinear transform, prewarped at `cutoff_hz`), one pass,
/// started at rest at the first sample's value.
pub fn butterworth_lowpass(x: &[f64], sample_hz: f64, cutoff_hz: f64) -> Vec<f64> {
    let k = (PI * cutoff_hz / sample_hz).tan();
    let norm = 1.0 / (1.0 + std::f64::consts::SQRT_2 * k + k * k);
    let b0 = k * k * norm;
    let (b1, b2) = (2.0 * b0, b0);
    let a1 = 2.0 * (k * k - 1.0) * norm;
    let a2 = (1.0 - std::f64::consts::SQRT_2 * k + k * k) * norm;
    let x0 = x.first().copied().unwrap_or(0.0);
    let (mut x1, mut x2, mut y1, mut y2) = (x0, x0, x0, x0);
    x.iter()
        .map(|&xi| {
            let y = b0 * xi + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2;
            (x2, x1, y2, y1) = (x1, xi, y1, y);
            y
        })
        .collect()
}

/// Zero-phase low-pass: the Butterworth above forward then backward, its design cutoff raised so
/// that the pair (|H|^2 of a 2nd order, i.e. 4th-order magnitude) is -3 dB at `cutoff_hz`.
pub fn zero_phase_lowpass(x: &[f64], sample_hz: f64, cutoff_hz: f64) -> Vec<f64> {
    // |H|^4 = 1/2 where (f/fc)^4 = sqrt 2 - 1.
    let design = cutoff_hz / (std::f64::consts::SQRT_2 - 1.0).powf(0.25);
    let mut y = butterworth_lowpass(x, sample_hz, design);
    y.reverse();
    let mut z = butterworth_lowpass(&y, sample_hz, design);
    z.reverse();
    z
}

/// Root mean square (NaN for an empty slice).
pub fn rms(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
}

/// The smoothness chain on one chair trace: `a_x` = central difference of v, `a_y` = v omega,
/// both low-passed (zero phase) at `cutoff_hz`. `t` must be uniformly sampled.
pub fn chair_frame_accel(t: &[f64], v: &[f64], w: &[f64], cutoff_hz: f64) -> (Vec<f64>, Vec<f64>) {
    let n = t.len().min(v.len()).min(w.len());
    if n < 3 {
        return (vec![0.0; n], vec![0.0; n]);
    }
    let dt = (t[n - 1] - t[0]) / (n - 1) as f64;
    let ax: Vec<f64> = (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            (v[b] - v[a]) / ((b - a) as f64 * dt)
        })
        .collect();
    let ay: Vec<f64> = (0..n).map(|i| v[i] * w[i]).collect();
    (
        zero_phase_lowpass(&ax, 1.0 / dt, cutoff_hz),
        zero_phase_lowpass(&ay, 1.0 / dt, cutoff_hz),
    )
}

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

/// Linear interpolation of a time series at `t` (held at the ends).
fn interp(series: &[(f64, f64)], t: f64) -> f64 {
    let i = series.partition_point(|(ts, _)| *ts <= t);
    match (i.checked_sub(1).and_then(|j| series.get(j)), series.get(i)) {
        (Some(a), Some(b)) if b.0 > a.0 => a.1 + (b.1 - a.1) * (t - a.0) / (b.0 - a.0),
        (Some(a), _) => a.1,
        (None, Some(b)) => b.1,
        (None, None) => f64::NAN,
    }
}

// ---------------------------------------------------------------------------------------------
// Truth parameters of the run

/// The run's truth chair (parameters and geometry), from the plant the sim wrote into the run
/// folder.
pub fn truth_chair(rec: &Recording) -> Result<(TruthParams, ChairGeometry)> {
    let s = rec.sim_settings()?;
    Ok((s.plant.chair, s.plant.geometry))
}

// ---------------------------------------------------------------------------------------------
// Human-like reference

/// Integration step of the reference simulation, s.
const REF_DT_S: f64 = 0.001;
/// Bandwidth of the reference's force controller (critically damped), rad/s: stiff against the
/// chair's own dynamics (its velocity time constant is seconds), below the 5 Hz metric filter.
const REF_NATURAL_RAD_S: f64 = 10.0;
/// Cross-track gain of the reference's heading correction, 1/m^2.
const REF_CROSS_TRACK_PER_M2: f64 = 4.0;
/// Below this commanded speed the path does not advance (a turn there would be a turn in place).
const STILL_MPS: f64 = 1e-3;

/// The commanded path: heading, position and curvature against arc length, on a fine grid.
#[derive(Debug, Clone)]
pub struct CommandPath {
    pub s_m: Vec<f64>,
    pub x_m: Vec<f64>,
    pub y_m: Vec<f64>,
    pub heading_rad: Vec<f64>,
    pub curvature_per_m: Vec<f64>,
}

impl CommandPath {
    /// Integrates the command (v, omega, piecewise linear between samples) from `start` pose over
    /// [t0, t1]. A yaw rate commanded at standstill is refused: the path would turn in place.
    pub fn integrate(
        cmd_v: &[(f64, f64)],
        cmd_w: &[(f64, f64)],
        start: [f64; 3],
        t0: f64,
        t1: f64,
    ) -> Result<Self> {
        let n = ((t1 - t0) / REF_DT_S).ceil().max(1.0) as usize;
        let mut p = CommandPath {
            s_m: Vec::with_capacity(n + 1),
            x_m: Vec::with_capacity(n + 1),
            y_m: Vec::with_capacity(n + 1),
            heading_rad: Vec::with_capacity(n + 1),
            curvature_per_m: Vec::with_capacity(n + 1),
        };
        let (mut s, mut x, mut y, mut th) = (0.0, start[0], start[1], start[2]);
        for k in 0..=n {
            let t = t0 + k as f64 * REF_DT_S;
            let (v, w) = (interp(cmd_v, t), interp(cmd_w, t));
            if v.abs() < STILL_MPS && w.abs() > 1e-6 {
                return Err(Error::recording(format!(
                    "cmd/velocity turns at standstill at t = {t:.2} s (omega {w} rad/s, v {v} m/s): the smoothness drive needs a path, with no turn in place"
                )));
            }
            if v < -STILL_MPS {
                return Err(Error::recording(format!(
                    "cmd/velocity reverses at t = {t:.2} s: the smoothness drive must go forward"
                )));
            }
            p.s_m.push(s);
            p.x_m.push(x);
            p.y_m.push(y);
            p.heading_rad.push(th);
            p.curvature_per_m
                .push(if v > STILL_MPS { w / v } else { 0.0 });
            let mid = th + 0.5 * w * REF_DT_S;
            s += v.max(0.0) * REF_DT_S;
            x += v * mid.cos() * REF_DT_S;
            y += v * mid.sin() * REF_DT_S;
            th += w * REF_DT_S;
        }
        Ok(p)
    }

    pub fn length_m(&self) -> f64 {
        self.s_m.last().copied().unwrap_or(0.0)
    }

    /// Index of the grid point at arc length `s` (the first one at or past it).
    fn index_at(&self, s: f64) -> usize {
        self.s_m
            .partition_point(|v| *v < s - 1e-12)
            .min(self.s_m.len() - 1)
    }

    /// Distance of a point from the path (nearest grid point; the grid is 1 ms of travel).
    pub fn distance_m(&self, x: f64, y: f64) -> f64 {
        self.x_m
            .iter()
            .zip(&self.y_m)
            .map(|(px, py)| (px - x).hypot(py - y))
            .fold(f64::INFINITY, f64::min)
    }
}

/// How the reference covers the path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SpeedProfile {
    /// The command's speed levels, each of its speed changes replaced by the minimum-jerk one over
    /// the same interval.
    MinJerkChanges,
    /// One rest-to-rest minimum-jerk movement over the commanded duration.
    RestToRest,
}

/// The reference speed on the grid t0 + k dt (k = 0..=n).
pub fn reference_speed(cmd_v: &[(f64, f64)], t0: f64, n: usize, profile: SpeedProfile) -> Vec<f64> {
    let t_at = |k: usize| t0 + k as f64 * REF_DT_S;
    match profile {
        SpeedProfile::RestToRest => {
            let moving: Vec<f64> = cmd_v
                .iter()
                .filter(|(_, v)| v.abs() > STILL_MPS)
                .map(|(t, _)| *t)
                .collect();
            let (Some(&first), Some(&last)) = (moving.first(), moving.last()) else {
                return vec![0.0; n + 1];
            };
            // The command's own extent: from the sample before the first motion to the one after
            // the last, where it is at rest.
            let before = cmd_v
                .iter()
                .rev()
                .find(|(t, _)| *t < first)
                .map_or(first, |p| p.0);
            let after = cmd_v.iter().find(|(t, _)| *t > last).map_or(last, |p| p.0);
            let length: f64 = (0..=n)
                .map(|k| interp(cmd_v, t_at(k)).max(0.0) * REF_DT_S)
                .sum();
            let dur = (after - before).max(REF_DT_S);
            (0..=n)
                .map(|k| length / dur * min_jerk_position_rate((t_at(k) - before) / dur))
                .collect()
        }
        SpeedProfile::MinJerkChanges => {
            // Intervals over which the command changes (consecutive changed samples merged).
            let mut ramps: Vec<(f64, f64, f64, f64)> = Vec::new();
            for w in cmd_v.windows(2) {
                let ((ta, va), (tb, vb)) = (w[0], w[1]);
                if (vb - va).abs() <= 1e-9 {
                    continue;
                }
                match ramps.last_mut() {
                    Some(r)
                        if (r.1 - ta).abs() < 1e-9
                            && (vb - va).signum() == (r.3 - r.2).signum() =>
                    {
                        r.1 = tb;
                        r.3 = vb;
                    }
                    _ => ramps.push((ta, tb, va, vb)),
                }
            }
            (0..=n)
                .map(|k| {
                    let t = t_at(k);
                    match ramps.iter().find(|r| t >= r.0 && t <= r.1) {
                        Some(&(ta, tb, va, vb)) => {
                            va + (vb - va) * min_jerk_speed_change((t - ta) / (tb - ta))
                        }
                        None => interp(cmd_v, t),
                    }
                })
                .collect()
        }
    }
}

/// A simulated reference trace, sampled on the grid.
#[derive(Debug, Clone)]
pub struct ReferenceRun {
    pub t_s: Vec<f64>,
    pub x_m: Vec<f64>,
    pub y_m: Vec<f64>,
    pub v_mps: Vec<f64>,
    pub omega_radps: Vec<f64>,
    /// Max distance of its O from the path.
    pub path_dev_max_m: f64,
}

impl ReferenceRun {
    /// Samples v and omega at the stamps `t` (nearest grid point; rest before the grid).
    pub fn sample(&self, t: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let t0 = self.t_s.first().copied().unwrap_or(0.0);
        let last = self.t_s.len().saturating_sub(1);
        t.iter()
            .map(|ti| {
                if *ti < t0 || self.t_s.is_empty() {
                    return (0.0, 0.0);
                }
                let k = (((ti - t0) / REF_DT_S).round() as usize).min(last);
                (self.v_mps[k], self.omega_radps[k])
            })
            .unzip()
    }
}

/// The reference's pose and yaw rate on the grid: along `path` at the speed `v_ref`.
fn reference_grid(path: &CommandPath, v_ref: &[f64]) -> (Vec<(f64, f64, f64)>, Vec<f64>) {
    let mut s = 0.0;
    let mut ref_pose = Vec::with_capacity(v_ref.len());
    let mut ref_w = Vec::with_capacity(v_ref.len());
    for (k, v) in v_ref.iter().enumerate() {
        if k > 0 {
            s += 0.5 * (v_ref[k - 1] + v).max(0.0) * REF_DT_S;
        }
        let i = path.index_at(s.min(path.length_m()));
        ref_pose.push((path.x_m[i], path.y_m[i], path.heading_rad[i]));
        ref_w.push(path.curvature_per_m[i] * v);
    }
    (ref_pose, ref_w)
}

/// Pushes the truth chair along `path` at the reference speed `v_ref` (grid from `t0`) with a
/// computed-torque PD: wrench = M(phi) [a_des, alpha_des] + C(q) q + N_truth(q), where a_des and
/// alpha_des are the reference's accelerations plus critically damped feedback on the along-track
/// position, heading (with a cross-track correction of the heading rate) and their rates.
pub fn simulate_reference(
    model: &TruthModel,
    path: &CommandPath,
    v_ref: &[f64],
    t0: f64,
) -> Result<ReferenceRun> {
    let n = v_ref.len();
    let (ref_pose, ref_w) = reference_grid(path, v_ref);
    let deriv = |x: &[f64], k: usize| {
        let (a, b) = (k.saturating_sub(1), (k + 1).min(x.len() - 1));
        if b > a {
            (x[b] - x[a]) / ((b - a) as f64 * REF_DT_S)
        } else {
            0.0
        }
    };
    let phi = model.phi();
    let m = wheelchair::mass_matrix(&phi);
    let (kp, kd) = (
        REF_NATURAL_RAD_S * REF_NATURAL_RAD_S,
        2.0 * REF_NATURAL_RAD_S,
    );
    let (x0, y0, th0) = ref_pose.first().copied().unwrap_or((0.0, 0.0, 0.0));
    let mut st = ChairState {
        x_m: x0,
        y_m: y0,
        heading_rad: th0,
        v_mps: 0.0,
        omega_radps: 0.0,
    };
    let mut out = ReferenceRun {
        t_s: Vec::with_capacity(n),
        x_m: Vec::with_capacity(n),
        y_m: Vec::with_capacity(n),
        v_mps: Vec::with_capacity(n),
        omega_radps: Vec::with_capacity(n),
        path_dev_max_m: 0.0,
    };
    for k in 0..n {
        let (xr, yr, thr) = ref_pose[k];
        let (dx, dy) = (xr - st.x_m, yr - st.y_m);
        let (sr, cr) = thr.sin_cos();
        let e_along = cr * dx + sr * dy;
        let e_cross = -sr * dx + cr * dy;
        let e_heading = wrap(thr - st.heading_rad);
        let w_des = ref_w[k] + v_ref[k] * REF_CROSS_TRACK_PER_M2 * e_cross;
        let a_des = deriv(v_ref, k) + kd * (v_ref[k] - st.v_mps) + kp * e_along;
        let alpha_des = deriv(&ref_w, k) + kd * (w_des - st.omega_radps) + kp * e_heading;
        let cq = wheelchair::coriolis_times_qd(&phi, st.v_mps, st.omega_radps);
        let fr = model.friction(st.v_mps, st.omega_radps);
        let input = ChairWrench::new(
            m[(0, 0)] * a_des + m[(0, 1)] * alpha_des + cq.x + fr.x,
            m[(1, 0)] * a_des + m[(1, 1)] * alpha_des + cq.y + fr.y,
        );
        out.t_s.push(t0 + k as f64 * REF_DT_S);
        out.x_m.push(st.x_m);
        out.y_m.push(st.y_m);
        out.v_mps.push(st.v_mps);
        out.omega_radps.push(st.omega_radps);
        st = model
            .step_rk4(&st, input, REF_DT_S)
            .map_err(Error::model("integrating the reference chair"))?;
    }
    // Deviation on a 0.1 s subsample (the path's nearest-point search is linear).
    out.path_dev_max_m = (0..n)
        .step_by(100)
        .map(|k| path.distance_m(out.x_m[k], out.y_m[k]))
        .fold(0.0, f64::max);
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Smoothness

fn line(label: &str, points: Vec<(f64, f64)>, reference: bool) -> Series {
    Series {
        label: label.into(),
        points,
        reference,
    }
}

fn pair(t: &[f64], y: &[f64]) -> Vec<(f64, f64)> {
    t.iter().copied().zip(y.iter().copied()).collect()
}

fn rms_from(t: &[f64], y: &[f64], t_from: f64) -> f64 {
    let w: Vec<f64> = t
        .iter()
        .zip(y)
        .filter(|(ti, _)| **ti >= t_from)
        .map(|(_, v)| *v)
        .collect();
    rms(&w)
}

/// Low-pass cutoff of the smoothness metric (model notes section 4), Hz.
pub const SMOOTHNESS_CUTOFF_HZ: f64 = 5.0;

fn smoothness(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let (params, geometry) = truth_chair(rec)?;
    evaluate_smoothness(rec, &params, &geometry)
}

/// The smoothness figures of a recording for a given truth chair (tests use synthetic ones).
pub fn evaluate_smoothness(
    rec: &Recording,
    params: &TruthParams,
    geometry: &ChairGeometry,
) -> Result<Evaluated> {
    let v = rec.series("truth/chair", "/v_mps");
    let w = rec.series("truth/chair", "/omega_radps");
    let px = rec.series("truth/chair", "/pose/0");
    let py = rec.series("truth/chair", "/pose/1");
    let ph = rec.series("truth/chair", "/pose/2");
    if v.len() < 10 || w.len() != v.len() || px.len() != v.len() || ph.len() != v.len() {
        return Err(Error::recording(
            "truth/chair missing or incomplete in the recording",
        ));
    }
    let cmd_v = rec.series("cmd/velocity", "/v_mps");
    let cmd_w = rec.series("cmd/velocity", "/omega_radps");
    if cmd_v.is_empty() || cmd_w.len() != cmd_v.len() {
        return Err(Error::recording(
            "cmd/velocity missing in the recording (no teleop commands)",
        ));
    }
    let t0 = drive_start(&cmd_v, &cmd_w)?;
    let t: Vec<f64> = v.iter().map(|p| p.0).collect();
    let t_end = *t.last().unwrap_or(&t0);
    if t_end <= t0 + 1.0 {
        return Err(Error::recording(format!(
            "the run ends at {t_end:.1} s, before the drive (from {t0:.1} s)"
        )));
    }
    let start = [interp(&px, t0), interp(&py, t0), interp(&ph, t0)];
    let path = CommandPath::integrate(&cmd_v, &cmd_w, start, t0, t_end)?;
    let model =
        TruthModel::new(*params, *geometry).map_err(Error::model("the run's truth chair"))?;
    let n = path.s_m.len() - 1;
    let reference =
        |profile| simulate_reference(&model, &path, &reference_speed(&cmd_v, t0, n, profile), t0);
    let mj = reference(SpeedProfile::MinJerkChanges)?;
    let r2r = reference(SpeedProfile::RestToRest)?;
    let vv: Vec<f64> = v.iter().map(|p| p.1).collect();
    let ww: Vec<f64> = w.iter().map(|p| p.1).collect();
    let (ax, ay) = chair_frame_accel(&t, &vv, &ww, SMOOTHNESS_CUTOFF_HZ);
    let (mv, mw) = mj.sample(&t);
    let (rax, ray) = chair_frame_accel(&t, &mv, &mw, SMOOTHNESS_CUTOFF_HZ);
    let (qv, qw) = r2r.sample(&t);
    let (qax, qay) = chair_frame_accel(&t, &qv, &qw, SMOOTHNESS_CUTOFF_HZ);
    let (rx, ry) = (rms_from(&t, &ax, t0), rms_from(&t, &ay, t0));
    let (refx, refy) = (rms_from(&t, &rax, t0), rms_from(&t, &ray, t0));
    let dev = px
        .iter()
        .zip(&py)
        .step_by(10)
        .filter(|(p, _)| p.0 >= t0)
        .map(|((_, x), (_, y))| path.distance_m(*x, *y))
        .fold(0.0, f64::max);
    let mut ev = Evaluated::default();
    for (k, val) in [
        ("rms_accel_x_pct", 100.0 * (rx - refx) / refx),
        ("rms_accel_y_pct", 100.0 * (ry - refy) / refy),
        ("rms_accel_x_mps2", rx),
        ("rms_accel_y_mps2", ry),
        ("rms_accel_x_ref_mps2", refx),
        ("rms_accel_y_ref_mps2", refy),
        ("rms_accel_x_ref_rest_to_rest_mps2", rms_from(&t, &qax, t0)),
        ("rms_accel_y_ref_rest_to_rest_mps2", rms_from(&t, &qay, t0)),
        ("path_dev_max_m", dev),
        ("ref_path_dev_max_m", mj.path_dev_max_m),
    ] {
        ev.metrics.insert(k.into(), val);
    }
    let accel = AccelTraces {
        t: &t,
        robot: (&ax, &ay),
        reference: (&rax, &ray),
    };
    ev.plots
        .push(("fig8b".into(), fig8b_panels(&px, &py, &mj, &path, &accel)));
    Ok(ev)
}

/// When the drive starts: the reference starts from rest at the command sample before the
/// first commanded motion.
fn drive_start(cmd_v: &[(f64, f64)], cmd_w: &[(f64, f64)]) -> Result<f64> {
    let t_motion = cmd_v
        .iter()
        .zip(cmd_w)
        .find(|((_, a), (_, b))| a.abs() > 1e-9 || b.abs() > 1e-9)
        .map(|p| p.0.0)
        .ok_or_else(|| Error::recording("cmd/velocity never commands motion"))?;
    Ok(cmd_v
        .iter()
        .rev()
        .find(|(t, _)| *t < t_motion)
        .map_or(t_motion, |p| p.0))
}

/// The chair-frame accelerations [x, y] of the robot's run and of the human-like reference.
struct AccelTraces<'a> {
    t: &'a [f64],
    robot: (&'a [f64], &'a [f64]),
    reference: (&'a [f64], &'a [f64]),
}

/// Fig. 8 (b): the chair's path and accelerations against the human-like reference.
fn fig8b_panels(
    px: &[(f64, f64)],
    py: &[(f64, f64)],
    mj: &ReferenceRun,
    path: &CommandPath,
    accel: &AccelTraces<'_>,
) -> Vec<Panel> {
    let every = |xs: &[f64], ys: &[f64]| -> Vec<(f64, f64)> {
        xs.iter()
            .zip(ys)
            .step_by(20)
            .map(|(a, b)| (*a, *b))
            .collect()
    };
    vec![
        Panel {
            title: "Chair trajectory (rear-axle centre O)".into(),
            x_label: "x [m]".into(),
            y_label: "y [m]".into(),
            series: vec![
                line(
                    "robot (truth)",
                    px.iter().zip(py).map(|(a, b)| (a.1, b.1)).collect(),
                    false,
                ),
                line("human-like reference", every(&mj.x_m, &mj.y_m), false),
                line("commanded path", every(&path.x_m, &path.y_m), true),
            ],
        },
        Panel {
            title: "Chair acceleration along {W} x (low-passed 5 Hz)".into(),
            x_label: "time [s]".into(),
            y_label: "a_x [m/s^2]".into(),
            series: vec![
                line("robot", pair(accel.t, accel.robot.0), false),
                line(
                    "human-like reference",
                    pair(accel.t, accel.reference.0),
                    false,
                ),
            ],
        },
        Panel {
            title: "Chair acceleration along {W} y (v omega, low-passed 5 Hz)".into(),
            x_label: "time [s]".into(),
            y_label: "a_y [m/s^2]".into(),
            series: vec![
                line("robot", pair(accel.t, accel.robot.1), false),
                line(
                    "human-like reference",
                    pair(accel.t, accel.reference.1),
                    false,
                ),
            ],
        },
    ]
}

// ---------------------------------------------------------------------------------------------
// Compliance

/// One push found in the recording: [start, end) of a nonzero body force, its axis (0 x, 1 y in
/// {I}) and its peak magnitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Push {
    pub start_s: f64,
    pub end_s: f64,
    pub axis: usize,
    pub peak_n: f64,
}

/// Pushes longer than this are force ramps (F_min), shorter ones impulses, s.
const RAMP_MIN_S: f64 = 3.0;

/// Intervals of nonzero body force (truth/robot body_force_n).
pub fn find_pushes(force: &[(f64, [f64; 2])]) -> Vec<Push> {
    let mut out: Vec<Push> = Vec::new();
    let mut cur: Option<Push> = None;
    for (t, f) in force {
        let mag = f[0].hypot(f[1]);
        if mag > 1e-6 {
            let p = cur.get_or_insert(Push {
                start_s: *t,
                end_s: *t,
                axis: usize::from(f[1].abs() > f[0].abs()),
                peak_n: 0.0,
            });
            p.end_s = *t;
            if mag > p.peak_n {
                p.peak_n = mag;
                p.axis = usize::from(f[1].abs() > f[0].abs());
            }
        } else if let Some(p) = cur.take() {
            out.push(Push { end_s: *t, ..p });
        }
    }
    out.extend(cur);
    out
}

/// Samples of the truth topics used by the compliance figures, paired by stamp (100 Hz).
#[derive(Debug, Clone, Default)]
pub struct ComplianceTrace {
    pub t_s: Vec<f64>,
    pub ball_vel_mps: Vec<[f64; 2]>,
    pub body_force_n: Vec<[f64; 2]>,
    pub com_lean_rad: Vec<[f64; 2]>,
    /// Chair O and heading in {I}.
    pub pose: Vec<[f64; 3]>,
    pub v_mps: Vec<f64>,
    pub omega_radps: Vec<f64>,
}

impl ComplianceTrace {
    pub fn from_recording(rec: &Recording) -> Result<Self> {
        let robot = rec.topic("truth/robot");
        let chair = rec.topic("truth/chair");
        if robot.len() < 10 || chair.len() < 10 {
            return Err(Error::recording(
                "truth/robot or truth/chair missing in the recording",
            ));
        }
        let f = |m: &serde_json::Value, p: &str| m.pointer(p).and_then(|v| v.as_f64());
        let mut tr = ComplianceTrace::default();
        let mut j = 0;
        for (t, r) in robot {
            while j + 1 < chair.len() && chair[j].0 < *t - 1e-9 {
                j += 1;
            }
            let (tc, c) = &chair[j];
            if (tc - t).abs() > 1e-6 {
                continue;
            }
            let get2 = |m: &serde_json::Value, p: &str| -> Option<[f64; 2]> {
                Some([f(m, &format!("{p}/0"))?, f(m, &format!("{p}/1"))?])
            };
            let (Some(bv), Some(bf), Some(cl), Some(x), Some(y), Some(h), Some(v), Some(w)) = (
                get2(r, "/ball_vel_mps"),
                get2(r, "/body_force_n"),
                get2(r, "/com_lean_rad"),
                f(c, "/pose/0"),
                f(c, "/pose/1"),
                f(c, "/pose/2"),
                f(c, "/v_mps"),
                f(c, "/omega_radps"),
            ) else {
                return Err(Error::recording(format!(
                    "truth/robot or truth/chair at t = {t} s lacks a field"
                )));
            };
            tr.t_s.push(*t);
            tr.ball_vel_mps.push(bv);
            tr.body_force_n.push(bf);
            tr.com_lean_rad.push(cl);
            tr.pose.push([x, y, h]);
            tr.v_mps.push(v);
            tr.omega_radps.push(w);
        }
        if tr.t_s.len() < 10 {
            return Err(Error::recording(
                "truth/robot and truth/chair share too few stamps",
            ));
        }
        Ok(tr)
    }

    fn index_at(&self, t: f64) -> usize {
        self.t_s
            .partition_point(|x| *x < t - 1e-9)
            .min(self.t_s.len() - 1)
    }

    /// Velocity of the handle midpoint (d behind O) in {I}: v x_W - omega d y_W.
    fn handle_velocity(&self, i: usize, handle_offset_m: f64) -> [f64; 2] {
        let (s, c) = self.pose[i][2].sin_cos();
        let (v, wd) = (self.v_mps[i], self.omega_radps[i] * handle_offset_m);
        [v * c + wd * s, v * s - wd * c]
    }

    /// Handle midpoint position in {I}.
    fn handle_position(&self, i: usize, handle_offset_m: f64) -> [f64; 2] {
        let [x, y, h] = self.pose[i];
        [x - handle_offset_m * h.cos(), y - handle_offset_m * h.sin()]
    }
}

/// Figures of one impulse push: (robot dv, chair dv, transmission) along the chair's axis at the
/// push (`axis` 0 forward, 1 lateral), over the push and `after_s` after it.
pub fn transmission(
    tr: &ComplianceTrace,
    push: &Push,
    handle_offset_m: f64,
    after_s: f64,
) -> (f64, f64, f64) {
    let i0 = tr.index_at(push.start_s);
    let heading = tr.pose[i0][2];
    let dir = if push.axis == 0 {
        [heading.cos(), heading.sin()]
    } else {
        [-heading.sin(), heading.cos()]
    };
    let proj = |u: [f64; 2]| u[0] * dir[0] + u[1] * dir[1];
    let base: Vec<usize> = (0..tr.t_s.len())
        .filter(|&i| tr.t_s[i] >= push.start_s - 0.3 && tr.t_s[i] < push.start_s)
        .collect();
    let mean = |f: &dyn Fn(usize) -> f64| {
        if base.is_empty() {
            f(i0)
        } else {
            base.iter().map(|&i| f(i)).sum::<f64>() / base.len() as f64
        }
    };
    let robot0 = mean(&|i| proj(tr.ball_vel_mps[i]));
    let chair0 = mean(&|i| proj(tr.handle_velocity(i, handle_offset_m)));
    let (mut dr, mut dc) = (0.0f64, 0.0f64);
    for i in i0..tr.t_s.len() {
        if tr.t_s[i] > push.end_s + after_s {
            break;
        }
        dr = dr.max((proj(tr.ball_vel_mps[i]) - robot0).abs());
        dc = dc.max((proj(tr.handle_velocity(i, handle_offset_m)) - chair0).abs());
    }
    (dr, dc, dc / dr)
}

/// Time from `from_s` to the last exit of `y` from `target +- band` before `until_s` (0 if it
/// stays inside; `until_s - from_s` if it is outside at the end).
pub fn recovery_time(y: &[(f64, f64)], target: f64, band: f64, from_s: f64, until_s: f64) -> f64 {
    let mut last_out: Option<f64> = None;
    let mut ends_outside = false;
    for (t, v) in y.iter().filter(|(t, _)| *t >= from_s && *t <= until_s) {
        let outside = (v - target).abs() > band;
        if outside {
            last_out = Some(*t);
        }
        ends_outside = outside;
    }
    match (ends_outside, last_out) {
        (true, _) => until_s - from_s,
        (false, Some(t)) => t - from_s,
        (false, None) => 0.0,
    }
}

/// Motion of the chair during a force ramp, per sample: (body force magnitude, [O's displacement
/// along the heading at the ramp start, the handle midpoint's sideways displacement in that frame,
/// yaw]) relative to the ramp start and beyond the drift it already had (its mean rates over the
/// `drift_s` before the ramp, extrapolated): the truth friction's smoothed Coulomb terms let a
/// chair held by a few newtons creep, and that creep is not the ramp's doing.
pub fn ramp_motion(
    tr: &ComplianceTrace,
    ramp: &Push,
    handle_offset_m: f64,
    drift_s: f64,
) -> Vec<(f64, [f64; 3])> {
    let i0 = tr.index_at(ramp.start_s);
    let ib = tr.index_at(ramp.start_s - drift_s);
    let [x0, y0, h0] = tr.pose[i0];
    let hp0 = tr.handle_position(i0, handle_offset_m);
    let (sh, ch) = h0.sin_cos();
    let motion = |i: usize| -> [f64; 3] {
        let hp = tr.handle_position(i, handle_offset_m);
        let (dx, dy) = (tr.pose[i][0] - x0, tr.pose[i][1] - y0);
        [
            ch * dx + sh * dy,
            -sh * (hp[0] - hp0[0]) + ch * (hp[1] - hp0[1]),
            wrap(tr.pose[i][2] - h0),
        ]
    };
    let span = tr.t_s[i0] - tr.t_s[ib];
    let before = motion(ib);
    let rate: [f64; 3] = std::array::from_fn(|k| if span > 0.0 { -before[k] / span } else { 0.0 });
    // The ramp's own samples: its end is the first sample without force.
    (i0..tr.t_s.len())
        .take_while(|&i| tr.t_s[i] < ramp.end_s)
        .map(|i| {
            let dt = tr.t_s[i] - tr.t_s[i0];
            let m = motion(i);
            let f = tr.body_force_n[i];
            (
                f[0].hypot(f[1]),
                std::array::from_fn(|k| m[k] - rate[k] * dt),
            )
        })
        .collect()
}

/// F_min of a force ramp: the body force when the chair has moved beyond its drift
/// ([`ramp_motion`]): axis 0, O by `move_m`; axis 1, the handle midpoint by `move_m` sideways or
/// the heading by `yaw_rad`. NaN if it never did during the ramp.
pub fn f_min(
    tr: &ComplianceTrace,
    ramp: &Push,
    handle_offset_m: f64,
    thresholds: (f64, f64),
    drift_s: f64,
) -> f64 {
    let (move_m, yaw_rad) = thresholds;
    ramp_motion(tr, ramp, handle_offset_m, drift_s)
        .into_iter()
        .find(|(_, m)| {
            if ramp.axis == 0 {
                m[0].abs() >= move_m
            } else {
                m[1].abs() >= move_m || m[2].abs() >= yaw_rad
            }
        })
        .map_or(f64::NAN, |(f, _)| f)
}

/// Quasi-static F_min of the truth model, (x, y) in N: with the robot's CoM lean held, the moment
/// balance about the ball's floor contact passes a body push at `push_height_m` to the handles
/// (at h_f) times h_push / h_f; the chair starts to roll when that exceeds C_rr m g, and to yaw
/// when the lateral handle force times the handle offset d exceeds the scrub torque.
pub fn f_min_statics(
    params: &TruthParams,
    geometry: &ChairGeometry,
    push_height_m: f64,
) -> (f64, f64) {
    let ratio = geometry.handle_height_m / push_height_m;
    (
        params.rolling_force_n() * ratio,
        params.scrub_torque_nm / geometry.handle_offset_m * ratio,
    )
}

fn compliance(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let (params, geometry) = truth_chair(rec)?;
    evaluate_compliance(rec, &params, &geometry)
}

/// Seconds after an impulse push over which its peak velocity changes are taken.
const AFTER_PUSH_S: f64 = 1.5;
/// Window before a force ramp over which the chair's drift is measured, s.
const F_MIN_DRIFT_S: f64 = 1.0;
/// Band around the tracked speed for the recovery time, m/s (20 % of 0.1 m/s).
const RECOVERY_BAND_MPS: f64 = 0.02;

/// The compliance figures of a recording (tests use synthetic ones).
pub fn evaluate_compliance(
    rec: &Recording,
    params: &TruthParams,
    geometry: &ChairGeometry,
) -> Result<Evaluated> {
    let d = geometry.handle_offset_m;
    let tr = ComplianceTrace::from_recording(rec)?;
    let force: Vec<(f64, [f64; 2])> = tr
        .t_s
        .iter()
        .copied()
        .zip(tr.body_force_n.iter().copied())
        .collect();
    let pushes = Pushes(find_pushes(&force));
    let mut ev = Evaluated::default();
    let recoveries = push_figures(rec, &tr, &pushes, d, &mut ev)?;
    let heights = rec.series("sim/disturbance", "/height_m");
    let push_height = pushes
        .0
        .iter()
        .find(|p| p.end_s - p.start_s >= RAMP_MIN_S)
        .map(|p| interp(&heights, p.start_s + 1.0))
        .unwrap_or(f64::NAN);
    if !push_height.is_finite() {
        return Err(Error::recording(
            "sim/disturbance (the push height) missing in the recording",
        ));
    }
    let (fx, fy) = f_min_statics(params, geometry, push_height);
    ev.metrics.insert("f_min_x_statics_n".into(), fx);
    ev.metrics.insert("f_min_y_statics_n".into(), fy);
    ev.metrics.insert(
        "recovery_s".into(),
        recoveries.iter().copied().fold(f64::NAN, f64::max),
    );
    let lean = tr
        .com_lean_rad
        .iter()
        .map(|l| l[0].hypot(l[1]).to_degrees())
        .fold(f64::NAN, f64::max);
    ev.metrics.insert("max_lean_deg".into(), lean);
    ev.plots
        .push(("fig8a".into(), fig8a_panels(rec, &tr, &pushes, d)));
    let ramp_panels = fmin_panels(&tr, &pushes, d);
    if !ramp_panels.is_empty() {
        ev.plots.push(("fmin".into(), ramp_panels));
    }
    Ok(ev)
}

/// The pushes of a compliance run: short impulses and slow force ramps, per axis.
struct Pushes(Vec<Push>);

impl Pushes {
    fn impulse(&self, axis: usize) -> Option<Push> {
        self.0
            .iter()
            .find(|p| p.axis == axis && p.end_s - p.start_s < RAMP_MIN_S)
            .copied()
    }

    fn ramp(&self, axis: usize) -> Option<Push> {
        self.0
            .iter()
            .find(|p| p.axis == axis && p.end_s - p.start_s >= RAMP_MIN_S)
            .copied()
    }
}

/// Per axis: the impulse's transmission and recovery, the ramp's F_min; the recovery times.
fn push_figures(
    rec: &Recording,
    tr: &ComplianceTrace,
    pushes: &Pushes,
    handle_offset_m: f64,
    ev: &mut Evaluated,
) -> Result<Vec<f64>> {
    let cmd_v = rec.series("cmd/velocity", "/v_mps");
    let v_smooth = smooth_zero_phase(&pair(&tr.t_s, &tr.v_mps), 0.2);
    let t_end = *tr.t_s.last().unwrap_or(&0.0);
    let mut recoveries = Vec::new();
    for (axis, name) in [(0usize, "x"), (1, "y")] {
        let Some(p) = pushes.impulse(axis) else {
            return Err(Error::recording(format!(
                "no {name} push (under {RAMP_MIN_S} s) in truth/robot body_force_n"
            )));
        };
        let (dr, dc, ratio) = transmission(tr, &p, handle_offset_m, AFTER_PUSH_S);
        // The recovery window ends at the next push (of any kind), the next change of the
        // command, or the run's end; before the first two by the moving average's half width,
        // which sees them early.
        let until = pushes
            .0
            .iter()
            .map(|q| q.start_s)
            .chain(
                cmd_v
                    .windows(2)
                    .filter(|w| (w[1].1 - w[0].1).abs() > 1e-9)
                    .map(|w| w[0].0),
            )
            .filter(|s| *s > p.end_s)
            .map(|s| s - 0.1)
            .fold(t_end, f64::min);
        let target = interp(&cmd_v, p.start_s);
        let rec_s = recovery_time(&v_smooth, target, RECOVERY_BAND_MPS, p.end_s, until);
        recoveries.push(rec_s);
        ev.metrics.insert(format!("transmission_{name}"), ratio);
        ev.metrics.insert(format!("robot_dv_{name}_mps"), dr);
        ev.metrics.insert(format!("chair_dv_{name}_mps"), dc);
        ev.metrics.insert(format!("recovery_{name}_s"), rec_s);
        let f = pushes.ramp(axis).map_or(f64::NAN, |r| {
            f_min(
                tr,
                &r,
                handle_offset_m,
                (0.01, 1f64.to_radians()),
                F_MIN_DRIFT_S,
            )
        });
        ev.metrics.insert(format!("f_min_{name}_n"), f);
        if axis == 0 {
            // Whether the robot was tracking at all when pushed: the mean chair speed over 2 s.
            let i0 = tr.index_at(p.start_s - 2.0);
            let i1 = tr.index_at(p.start_s);
            let v = tr.v_mps[i0..i1.max(i0 + 1)].iter().sum::<f64>() / (i1.max(i0 + 1) - i0) as f64;
            ev.metrics.insert("tracked_speed_mps".into(), v);
        }
    }
    Ok(recoveries)
}

// Long: one figure's four panels, each a few series of the same trace.
/// Fig. 8 (a): trajectories and velocities of robot and chair around the pushes, up to the
/// first force ramp.
fn fig8a_panels(rec: &Recording, tr: &ComplianceTrace, pushes: &Pushes, d: f64) -> Vec<Panel> {
    let t_end = *tr.t_s.last().unwrap_or(&0.0);
    let axis_series = |k: usize, f: &dyn Fn(usize) -> [f64; 2]| -> Vec<(f64, f64)> {
        (0..tr.t_s.len()).map(|i| (tr.t_s[i], f(i)[k])).collect()
    };
    let window_end = pushes
        .0
        .iter()
        .filter(|p| p.end_s - p.start_s >= RAMP_MIN_S)
        .map(|p| p.start_s)
        .fold(t_end, f64::min);
    let clip = |s: Vec<(f64, f64)>| -> Vec<(f64, f64)> {
        s.into_iter().filter(|(t, _)| *t <= window_end).collect()
    };
    vec![
        Panel {
            title: "Trajectories while tracking 0.1 m/s, pushed in x then y ({I})".into(),
            x_label: "x [m]".into(),
            y_label: "y [m]".into(),
            series: vec![
                line(
                    "robot ball (truth)",
                    rec.series("truth/robot", "/ball_pos_m/0")
                        .iter()
                        .zip(rec.series("truth/robot", "/ball_pos_m/1"))
                        .filter(|(a, _)| a.0 <= window_end)
                        .map(|(a, b)| (a.1, b.1))
                        .collect(),
                    false,
                ),
                line(
                    "chair handle midpoint (truth)",
                    (0..tr.t_s.len())
                        .filter(|&i| tr.t_s[i] <= window_end)
                        .map(|i| {
                            let h = tr.handle_position(i, d);
                            (h[0], h[1])
                        })
                        .collect(),
                    false,
                ),
            ],
        },
        Panel {
            title: "Velocity along x ({I})".into(),
            x_label: "time [s]".into(),
            y_label: "v_x [m/s]".into(),
            series: vec![
                line(
                    "robot ball",
                    clip(axis_series(0, &|i| tr.ball_vel_mps[i])),
                    false,
                ),
                line(
                    "chair handles",
                    clip(axis_series(0, &|i| tr.handle_velocity(i, d))),
                    false,
                ),
            ],
        },
        Panel {
            title: "Velocity along y ({I})".into(),
            x_label: "time [s]".into(),
            y_label: "v_y [m/s]".into(),
            series: vec![
                line(
                    "robot ball",
                    clip(axis_series(1, &|i| tr.ball_vel_mps[i])),
                    false,
                ),
                line(
                    "chair handles",
                    clip(axis_series(1, &|i| tr.handle_velocity(i, d))),
                    false,
                ),
            ],
        },
        Panel {
            title: "Body push (truth)".into(),
            x_label: "time [s]".into(),
            y_label: "force [N]".into(),
            series: vec![
                line("F_x", clip(axis_series(0, &|i| tr.body_force_n[i])), false),
                line("F_y", clip(axis_series(1, &|i| tr.body_force_n[i])), false),
            ],
        },
    ]
}

/// The force ramps: the chair's motion beyond its drift against the push force, per axis.
fn fmin_panels(tr: &ComplianceTrace, pushes: &Pushes, d: f64) -> Vec<Panel> {
    let mut ramp_panels = Vec::new();
    for (axis, name) in [(0usize, "x"), (1, "y")] {
        let Some(r) = pushes.ramp(axis) else { continue };
        let motion = ramp_motion(tr, &r, d, F_MIN_DRIFT_S);
        let of = |k: usize, scale: f64| -> Vec<(f64, f64)> {
            motion
                .iter()
                .map(|(f, m)| (*f, scale * m[k].abs()))
                .collect()
        };
        let mut series = if axis == 0 {
            vec![line("O moved along x_W [cm]", of(0, 100.0), false)]
        } else {
            vec![
                line("handles moved sideways [cm]", of(1, 100.0), false),
                line("yaw [deg]", of(2, 180.0 / PI), false),
            ]
        };
        series.push(line(
            "1 cm / 1 deg",
            vec![(0.0, 1.0), (r.peak_n, 1.0)],
            true,
        ));
        ramp_panels.push(Panel {
            title: format!(
                "Force ramp along {name} at a zero command (2 N/s): chair motion beyond its drift"
            ),
            x_label: format!("body force F_{name} [N]"),
            y_label: "displacement [cm] / yaw [deg]".into(),
            series,
        });
    }
    ramp_panels
}

// ---------------------------------------------------------------------------------------------
// Steering ablation

/// Lateral (left, {B}) component of a lean given per plane in {I}, for a body yaw.
pub fn lateral_lean(lean_i: [f64; 2], yaw_rad: f64) -> f64 {
    -yaw_rad.sin() * lean_i[0] + yaw_rad.cos() * lean_i[1]
}

fn steering_ablation(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let lx = rec.series("truth/robot", "/com_lean_rad/0");
    let ly = rec.series("truth/robot", "/com_lean_rad/1");
    let yaw = rec.series("truth/robot", "/yaw_rad");
    let heading = rec.series("truth/chair", "/pose/2");
    let w = rec.series("truth/chair", "/omega_radps");
    if lx.len() < 10 || ly.len() != lx.len() || yaw.len() != lx.len() || w.len() < 10 {
        return Err(Error::recording(
            "truth/robot or truth/chair missing in the recording",
        ));
    }
    let cmd_w = rec.series("cmd/velocity", "/omega_radps");
    let cmd_lat = rec.series("robot/lean_cmd", "/com_lean_body_rad/1");
    let beta_cmd = rec.series("pusher/status", "/steering_angle_rad");
    let Turn {
        t_on,
        t_off,
        w_hold,
        hold_end,
    } = Turn::of(&cmd_w)?;
    let lateral: Vec<(f64, f64)> = lx
        .iter()
        .zip(&ly)
        .zip(&yaw)
        .map(|(((t, a), (_, b)), (_, y))| (*t, lateral_lean([*a, *b], *y).to_degrees()))
        .collect();
    let in_turn = |s: &[(f64, f64)]| -> Vec<f64> {
        s.iter()
            .filter(|(t, _)| *t >= t_on && *t <= t_off)
            .map(|p| p.1.abs())
            .collect()
    };
    let max_of = |v: Vec<f64>| v.into_iter().fold(f64::NAN, f64::max);
    let last5 = |s: &[(f64, f64)]| -> f64 {
        let v: Vec<f64> = s
            .iter()
            .filter(|(t, _)| *t >= hold_end - 5.0 && *t <= hold_end)
            .map(|p| p.1)
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let w_smooth = smooth_zero_phase(&w, 0.2);
    let w_mean = last5(&w_smooth);
    let lat_abs: Vec<(f64, f64)> = lateral.iter().map(|(t, x)| (*t, x.abs())).collect();
    let cmd_lat_deg: Vec<(f64, f64)> = cmd_lat.iter().map(|(t, x)| (*t, x.to_degrees())).collect();
    let steer = steering_angle_deg(&yaw, &heading);
    let max_lean = lx
        .iter()
        .zip(&ly)
        .map(|((_, a), (_, b))| a.hypot(*b).to_degrees())
        .fold(f64::NAN, f64::max);
    let mut ev = Evaluated::default();
    for (k, val) in [
        ("max_lateral_lean_deg", max_of(in_turn(&lateral))),
        ("max_lateral_lean_cmd_deg", max_of(in_turn(&cmd_lat_deg))),
        ("mean_lateral_lean_deg", last5(&lat_abs)),
        (
            "max_steer_deg",
            steer.iter().map(|p| p.1.abs()).fold(f64::NAN, f64::max),
        ),
        ("omega_mean_radps", w_mean),
        (
            "omega_err_pct",
            100.0 * (w_mean - w_hold).abs() / w_hold.abs(),
        ),
        ("max_lean_deg", max_lean),
    ] {
        ev.metrics.insert(k.into(), val);
    }
    ev.plots.push((
        "fig7".into(),
        fig7_panels(lateral, cmd_lat_deg, steer, &beta_cmd, cmd_w, w_smooth),
    ));
    Ok(ev)
}

/// The turn of a steering run: from the first sample of a nonzero omega command to its last,
/// and the hold at the command's largest magnitude.
struct Turn {
    t_on: f64,
    t_off: f64,
    w_hold: f64,
    hold_end: f64,
}

impl Turn {
    fn of(cmd_w: &[(f64, f64)]) -> Result<Self> {
        let turning: Vec<&(f64, f64)> = cmd_w.iter().filter(|(_, x)| x.abs() > 1e-9).collect();
        let (Some(first), Some(last)) = (turning.first(), turning.last()) else {
            return Err(Error::recording("no turn in cmd/velocity"));
        };
        let (t_on, t_off) = (first.0, last.0);
        let w_hold = turning
            .iter()
            .map(|p| p.1)
            .fold(0.0f64, |a, b| if b.abs() > a.abs() { b } else { a });
        let hold_end = turning
            .iter()
            .filter(|p| (p.1 - w_hold).abs() < 1e-9)
            .map(|p| p.0)
            .fold(t_on, f64::max);
        Ok(Self {
            t_on,
            t_off,
            w_hold,
            hold_end,
        })
    }
}

/// The steering angle beta = body yaw - chair heading [deg], where both have a sample within
/// 20 ms.
fn steering_angle_deg(yaw: &[(f64, f64)], heading: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut j = 0;
    let mut steer = Vec::new();
    for (t, y) in yaw {
        while j + 1 < heading.len() && heading[j + 1].0 <= *t + 1e-9 {
            j += 1;
        }
        if let Some((th, h)) = heading.get(j)
            && (th - t).abs() < 0.02
        {
            steer.push((*t, wrap(y - h).to_degrees()));
        }
    }
    steer
}

/// Fig. 7: lateral lean, steering angle and yaw-rate tracking over the turn.
fn fig7_panels(
    lateral: Vec<(f64, f64)>,
    cmd_lat_deg: Vec<(f64, f64)>,
    steer: Vec<(f64, f64)>,
    beta_cmd: &[(f64, f64)],
    cmd_w: Vec<(f64, f64)>,
    w_smooth: Vec<(f64, f64)>,
) -> Vec<Panel> {
    vec![
        Panel {
            title: "Lateral CoM lean phi_y ({B} left)".into(),
            x_label: "time [s]".into(),
            y_label: "lean [deg]".into(),
            series: vec![
                line("actual (truth)", lateral, false),
                line("commanded (pusher)", cmd_lat_deg, true),
            ],
        },
        Panel {
            title: "Steering angle beta".into(),
            x_label: "time [s]".into(),
            y_label: "beta [deg]".into(),
            series: vec![
                line("actual: body yaw - chair heading (truth)", steer, false),
                line(
                    "commanded (pusher/status)",
                    beta_cmd.iter().map(|(t, x)| (*t, x.to_degrees())).collect(),
                    true,
                ),
            ],
        },
        Panel {
            title: "Yaw-rate tracking".into(),
            x_label: "time [s]".into(),
            y_label: "omega [rad/s]".into(),
            series: vec![
                line("command", cmd_w, true),
                line("chair omega (truth, 0.2 s MA)", w_smooth, false),
            ],
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A recorded command: (v, omega) series.
    type CommandSeries = (Vec<(f64, f64)>, Vec<(f64, f64)>);

    fn grid(t1: f64, hz: f64) -> Vec<f64> {
        (0..=(t1 * hz).round() as usize)
            .map(|i| i as f64 / hz)
            .collect()
    }

    #[test]
    fn min_jerk_profiles_have_their_known_shapes() {
        assert_eq!(min_jerk_position(0.0), 0.0);
        assert_eq!(min_jerk_position(1.0), 1.0);
        assert!((min_jerk_position(0.5) - 0.5).abs() < 1e-12);
        // Peak speed 1.875 S/T at mid-movement, and the rate integrates to the whole path.
        let n = 10_000;
        let rates: Vec<f64> = (0..=n)
            .map(|i| min_jerk_position_rate(i as f64 / n as f64))
            .collect();
        let peak = rates.iter().copied().fold(0.0, f64::max);
        assert!((peak - 1.875).abs() < 1e-6, "{peak}");
        assert!((min_jerk_position_rate(0.5) - 1.875).abs() < 1e-12);
        let integral: f64 = rates.windows(2).map(|w| 0.5 * (w[0] + w[1])).sum::<f64>() / n as f64;
        assert!((integral - 1.0).abs() < 1e-6, "{integral}");
        // Speed change: ends at rest acceleration, covers the change, mean value one half.
        assert_eq!(min_jerk_speed_change(0.0), 0.0);
        assert_eq!(min_jerk_speed_change(1.0), 1.0);
        assert!((min_jerk_speed_change(0.5) - 0.5).abs() < 1e-12);
        let h = 1e-6;
        assert!(min_jerk_speed_change(h) / h < 1e-5);
        assert!((1.0 - min_jerk_speed_change(1.0 - h)) / h < 1e-5);
    }

    #[test]
    fn rms_of_a_sine_and_the_low_pass_gain() {
        let fs = 100.0;
        let t = grid(60.0, fs);
        let sine = |f: f64| -> Vec<f64> { t.iter().map(|x| 2.0 * (TAU * f * x).sin()).collect() };
        // RMS of A sin is A / sqrt 2.
        assert!((rms(&sine(1.3)) - 2.0 / 2f64.sqrt()).abs() < 1e-3);
        assert!(rms(&[]).is_nan());
        // Amplitude gain in steady state (the middle of the record, away from the ends).
        let gain = |f: f64, zero_phase: bool| {
            let x = sine(f);
            let y = if zero_phase {
                zero_phase_lowpass(&x, fs, 5.0)
            } else {
                butterworth_lowpass(&x, fs, 5.0)
            };
            rms(&y[1000..5000]) / rms(&x[1000..5000])
        };
        assert!((gain(0.5, true) - 1.0).abs() < 0.01, "{}", gain(0.5, true));
        assert!(
            (gain(5.0, true) - 0.5f64.sqrt()).abs() < 0.02,
            "{}",
            gain(5.0, true)
        );
        assert!(
            (gain(5.0, false) - 0.5f64.sqrt()).abs() < 0.02,
            "{}",
            gain(5.0, false)
        );
        assert!(gain(25.0, true) < 0.01, "{}", gain(25.0, true));
        // Zero phase: a 1 Hz sine comes out in phase (scaled by the gain only).
        let x = sine(1.0);
        let y = zero_phase_lowpass(&x, fs, 5.0);
        for i in (1000..5000).step_by(37) {
            assert!((y[i] - x[i]).abs() < 0.01, "{i}: {} vs {}", y[i], x[i]);
        }
        // DC passes unchanged, from the first sample on.
        assert!(
            zero_phase_lowpass(&[3.0; 200], fs, 5.0)
                .iter()
                .all(|v| (v - 3.0).abs() < 1e-9)
        );
    }

    #[test]
    fn chair_frame_acceleration_of_a_ramp_and_a_turn() {
        let t = grid(10.0, 100.0);
        let v: Vec<f64> = t.iter().map(|x| 0.1 * x).collect();
        let w = vec![0.2; t.len()];
        let (ax, ay) = chair_frame_accel(&t, &v, &w, 5.0);
        for i in 100..900 {
            assert!((ax[i] - 0.1).abs() < 1e-6, "{i}: {}", ax[i]);
            assert!((ay[i] - 0.2 * v[i]).abs() < 1e-3, "{i}: {}", ay[i]);
        }
    }

    /// A command at 50 Hz: ramp v 0 -> 0.3 over [2, 5] s, hold, then a left turn at constant speed
    /// (omega ramps 0 -> 0.2 over [8, 9], held to 11, back to 0 by 12), hold, ramp down over
    /// [15, 18], rest to `t1`.
    fn command(turn: bool, t1: f64) -> CommandSeries {
        let ramp = |t: f64, a: f64, b: f64| ((t - a) / (b - a)).clamp(0.0, 1.0);
        let t = grid(t1, 50.0);
        let v = t
            .iter()
            .map(|&x| (x, 0.3 * (ramp(x, 2.0, 5.0) - ramp(x, 15.0, 18.0))))
            .collect();
        let w = t
            .iter()
            .map(|&x| {
                let w = 0.2 * (ramp(x, 8.0, 9.0) - ramp(x, 11.0, 12.0));
                (x, if turn { w } else { 0.0 })
            })
            .collect();
        (v, w)
    }

    fn loaded() -> TruthModel {
        TruthModel::new(TruthParams::loaded_chair(), ChairGeometry::default()).unwrap()
    }

    #[test]
    fn reference_speed_keeps_path_length_and_duration() {
        let (cmd_v, cmd_w) = command(false, 20.0);
        let path = CommandPath::integrate(&cmd_v, &cmd_w, [0.0; 3], 0.0, 20.0).unwrap();
        // 0.3 m/s for 10 s plus two 3 s ramps at half speed.
        assert!((path.length_m() - 3.9).abs() < 1e-3, "{}", path.length_m());
        let n = path.s_m.len() - 1;
        for profile in [SpeedProfile::MinJerkChanges, SpeedProfile::RestToRest] {
            let v = reference_speed(&cmd_v, 0.0, n, profile);
            let s: f64 = v.iter().sum::<f64>() * REF_DT_S;
            assert!((s - 3.9).abs() < 2e-3, "{profile:?}: {s}");
            assert!(v[0].abs() < 1e-9 && v[n].abs() < 1e-9, "{profile:?}");
        }
        // Min-jerk changes: the cruise speed is the command's, the peak acceleration 1.5 dv / T.
        let v = reference_speed(&cmd_v, 0.0, n, SpeedProfile::MinJerkChanges);
        assert!((v[10_000] - 0.3).abs() < 1e-12);
        let peak_a = v
            .windows(2)
            .map(|w| (w[1] - w[0]) / REF_DT_S)
            .fold(0.0, f64::max);
        assert!((peak_a - 1.5 * 0.3 / 3.0).abs() < 1e-3, "{peak_a}");
        // Rest to rest: one bell over the commanded extent [2, 18] s, peak 1.875 S / T.
        let v = reference_speed(&cmd_v, 0.0, n, SpeedProfile::RestToRest);
        let peak = v.iter().copied().fold(0.0, f64::max);
        assert!((peak - 1.875 * 3.9 / 16.0).abs() < 1e-3, "{peak}");
        assert!((v[10_000] - peak).abs() < 1e-6);
    }

    #[test]
    fn the_reference_chair_follows_its_path() {
        let (cmd_v, cmd_w) = command(true, 20.0);
        let path = CommandPath::integrate(&cmd_v, &cmd_w, [1.0, 2.0, 0.5], 0.0, 20.0).unwrap();
        let n = path.s_m.len() - 1;
        let v_ref = reference_speed(&cmd_v, 0.0, n, SpeedProfile::MinJerkChanges);
        let run = simulate_reference(&loaded(), &path, &v_ref, 0.0).unwrap();
        assert!(run.path_dev_max_m < 0.002, "{}", run.path_dev_max_m);
        for k in (0..=n).step_by(50) {
            assert!(
                (run.v_mps[k] - v_ref[k]).abs() < 2e-3,
                "{k}: {} vs {}",
                run.v_mps[k],
                v_ref[k]
            );
        }
        // In the turn's hold: omega = 0.2, so a_y = v omega = 0.06 m/s^2.
        let (v, w) = run.sample(&[10.0]);
        assert!(
            (w[0] - 0.2).abs() < 2e-3 && (v[0] * w[0] - 0.06).abs() < 1e-3,
            "{v:?} {w:?}"
        );
        // It ends where the commanded path ends.
        let (xe, ye) = (*run.x_m.last().unwrap(), *run.y_m.last().unwrap());
        assert!((xe - path.x_m[n]).hypot(ye - path.y_m[n]) < 0.005);
        // A turn at standstill has no path to follow.
        let still = vec![(0.0, 0.0), (10.0, 0.0)];
        let turn = vec![(0.0, 0.0), (1.0, 0.3), (10.0, 0.3)];
        let e = CommandPath::integrate(&still, &turn, [0.0; 3], 0.0, 10.0).unwrap_err();
        assert!(e.to_string().contains("turn in place"), "{e}");
    }

    /// A recording with the given chair trace at 100 Hz and the command at 50 Hz.
    fn chair_recording(cmd: &CommandSeries, t: &[f64], v: &[f64], w: &[f64]) -> Recording {
        let mut rec = Recording::default();
        let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
        let mut chair = Vec::new();
        for i in 0..t.len() {
            if i > 0 {
                let dt = t[i] - t[i - 1];
                x += v[i - 1] * h.cos() * dt;
                y += v[i - 1] * h.sin() * dt;
                h += w[i - 1] * dt;
            }
            chair.push((
                t[i],
                json!({"pose": [x, y, h], "v_mps": v[i], "omega_radps": w[i]}),
            ));
        }
        rec.topics.insert("truth/chair".into(), chair);
        rec.topics.insert(
            "cmd/velocity".into(),
            cmd.0
                .iter()
                .zip(&cmd.1)
                .map(|((t, v), (_, w))| (*t, json!({"v_mps": v, "omega_radps": w})))
                .collect(),
        );
        rec
    }

    #[test]
    fn smoothness_of_the_reference_itself_and_of_the_exact_command() {
        let cmd = command(true, 22.0);
        let t = grid(22.0, 100.0);
        let (p, g) = (TruthParams::loaded_chair(), ChairGeometry::default());
        // The first command sample before motion is t = 1.98 s: the reference starts there.
        let path = CommandPath::integrate(&cmd.0, &cmd.1, [0.0; 3], 1.98, 22.0).unwrap();
        let n = path.s_m.len() - 1;
        let v_ref = reference_speed(&cmd.0, 1.98, n, SpeedProfile::MinJerkChanges);
        let run = simulate_reference(&loaded(), &path, &v_ref, 1.98).unwrap();
        let (rv, rw) = run.sample(&t);
        let ev = evaluate_smoothness(&chair_recording(&cmd, &t, &rv, &rw), &p, &g).unwrap();
        let m = &ev.metrics;
        assert!(m["rms_accel_x_pct"].abs() < 1.0, "{m:?}");
        assert!(m["rms_accel_y_pct"].abs() < 1.0, "{m:?}");
        assert!(m["path_dev_max_m"] < 0.01, "{m:?}");
        // A chair that follows the linear ramps exactly: sqrt(1 / 1.2) - 1 = -8.7 % in x (the
        // min-jerk change has sqrt(1.2) times a ramp's RMS), the same a_y.
        let cv: Vec<f64> = t.iter().map(|x| interp(&cmd.0, *x)).collect();
        let cw: Vec<f64> = t.iter().map(|x| interp(&cmd.1, *x)).collect();
        let ev = evaluate_smoothness(&chair_recording(&cmd, &t, &cv, &cw), &p, &g).unwrap();
        let m = &ev.metrics;
        let expected = 100.0 * ((1.0f64 / 1.2).sqrt() - 1.0);
        assert!((m["rms_accel_x_pct"] - expected).abs() < 1.5, "{m:?}");
        assert!(m["rms_accel_y_pct"].abs() < 2.0, "{m:?}");
        // A wobble on top of it (2 Hz, 0.01 m/s) raises the x figure above the reference.
        let wv: Vec<f64> = cv
            .iter()
            .zip(&t)
            .map(|(v, x)| {
                v + if *v > 0.0 {
                    0.01 * (TAU * 2.0 * x).sin()
                } else {
                    0.0
                }
            })
            .collect();
        let ev = evaluate_smoothness(&chair_recording(&cmd, &t, &wv, &cw), &p, &g).unwrap();
        assert!(ev.metrics["rms_accel_x_pct"] > 50.0, "{:?}", ev.metrics);
        assert!(ev.plots.iter().any(|(n, _)| n == "fig8b"));
    }

    /// A synthetic compliance run at 100 Hz: tracking 0.1 m/s with an x push at 10 s (robot
    /// +0.2 m/s, chair +0.1 m/s over 1 s) and a y push at 16 s (robot 0.1 m/s sideways, the
    /// handles 0.02 m/s, the chair stopped until 17.5 s), command 0 from 22 s; an x ramp from 27 s (the chair, creeping at
    /// -2 mm/s before it, starts at 0.01 m/s once the force passes 20 N) and a y ramp from 55 s
    /// (the chair yaws at 1 deg/s once the force passes 12 N).
    fn compliance_recording() -> Recording {
        let t = grid(80.0, 100.0);
        let d = ChairGeometry::default().handle_offset_m;
        let bump = |x: f64, t0: f64| {
            if (t0..t0 + 1.0).contains(&x) {
                (PI * (x - t0)).sin()
            } else {
                0.0
            }
        };
        let half_sine = |x: f64, t0: f64| {
            if (t0..t0 + 0.5).contains(&x) {
                40.0 * (2.0 * PI * (x - t0)).sin()
            } else {
                0.0
            }
        };
        let ramp = |x: f64, t0: f64| {
            if (t0..t0 + 20.0).contains(&x) {
                2.0 * (x - t0)
            } else {
                0.0
            }
        };
        let (mut rec, mut robot, mut chair, mut dist) =
            (Recording::default(), Vec::new(), Vec::new(), Vec::new());
        let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
        for &ti in &t {
            let track = if ti < 22.0 { 0.1 } else { 0.0 };
            let f = [
                half_sine(ti, 10.0) + ramp(ti, 27.0),
                half_sine(ti, 16.0) + ramp(ti, 55.0),
            ];
            let mut v = track + 0.1 * bump(ti, 10.0);
            if (16.0..17.5).contains(&ti) {
                v = 0.0;
            }
            if (23.0..47.0).contains(&ti) {
                v = if f[0] > 20.0 { 0.01 } else { -0.002 };
            }
            let w = -0.02 / d * bump(ti, 16.0) + if f[1] > 12.0 { 1f64.to_radians() } else { 0.0 };
            let ball = [track + 0.2 * bump(ti, 10.0), 0.1 * bump(ti, 16.0)];
            robot.push((
                ti,
                json!({"ball_vel_mps": ball, "body_force_n": [f[0], f[1], 0.0],
                       "com_lean_rad": [0.01, -0.02], "ball_pos_m": [x, y]}),
            ));
            chair.push((ti, json!({"pose": [x, y, h], "v_mps": v, "omega_radps": w})));
            dist.push((ti, json!({"height_m": 1.0})));
            x += v * h.cos() * 0.01;
            y += v * h.sin() * 0.01;
            h += w * 0.01;
        }
        rec.topics.insert("truth/robot".into(), robot);
        rec.topics.insert("truth/chair".into(), chair);
        rec.topics.insert("sim/disturbance".into(), dist);
        rec.topics.insert(
            "cmd/velocity".into(),
            grid(80.0, 50.0)
                .into_iter()
                .map(|ti| (ti, json!({"v_mps": if ti < 22.0 { 0.1 } else { 0.0 }})))
                .collect(),
        );
        rec
    }

    #[test]
    fn compliance_figures_of_a_synthetic_run() {
        let rec = compliance_recording();
        let (p, g) = (TruthParams::loaded_chair(), ChairGeometry::default());
        let ev = evaluate_compliance(&rec, &p, &g).unwrap();
        let m = &ev.metrics;
        assert!((m["transmission_x"] - 0.5).abs() < 0.01, "{m:?}");
        assert!((m["robot_dv_x_mps"] - 0.2).abs() < 0.002, "{m:?}");
        assert!((m["transmission_y"] - 0.2).abs() < 0.01, "{m:?}");
        // The chair's speed is outside 0.1 +- 0.02 while the bump exceeds 0.2, i.e. until
        // 10 + 1 - asin(0.2) / pi = 10.936 s: 0.436 s after the push's end (the 0.2 s moving
        // average shifts it a little).
        assert!((m["recovery_x_s"] - 0.436).abs() < 0.05, "{m:?}");
        // Stopped until 17.5 s: back within 0.02 m/s of 0.1 about 0.06 s later (moving average).
        assert!((m["recovery_y_s"] - 1.06).abs() < 0.05, "{m:?}");
        assert_eq!(m["recovery_s"], m["recovery_y_s"]);
        // 20 N, then 1 cm at 0.01 m/s plus the 2 mm/s creep it no longer has: 0.833 s at 2 N/s.
        assert!((m["f_min_x_n"] - (20.0 + 2.0 / 1.2)).abs() < 0.1, "{m:?}");
        // 12 N, then 1 deg at 1 deg/s: 2 N more.
        assert!((m["f_min_y_n"] - 14.0).abs() < 0.1, "{m:?}");
        assert!((m["max_lean_deg"] - 0.01f64.hypot(0.02).to_degrees()).abs() < 1e-9);
        assert!((m["tracked_speed_mps"] - 0.1).abs() < 1e-9, "{m:?}");
        let (fx, fy) = f_min_statics(&p, &g, 1.0);
        assert_eq!(m["f_min_x_statics_n"], fx);
        assert_eq!(m["f_min_y_statics_n"], fy);
        assert!(ev.plots.iter().any(|(n, _)| n == "fig8a"));
        // Without a push there is nothing to measure, and the error says so.
        let mut quiet = compliance_recording();
        for (_, m) in quiet.topics.get_mut("truth/robot").unwrap() {
            m["body_force_n"] = json!([0.0, 0.0, 0.0]);
        }
        let e = evaluate_compliance(&quiet, &p, &g).unwrap_err();
        assert!(e.to_string().contains("no x push"), "{e}");
    }

    #[test]
    fn statics_of_f_min() {
        // Loaded chair: C_rr m g = 0.01 x 79.4 x 9.81 = 7.79 N at the handles, 7.17 N at 1 m;
        // scrub 2 N m over d = 0.15 m = 13.3 N at the handles, 12.3 N at 1 m.
        let (fx, fy) = f_min_statics(&TruthParams::loaded_chair(), &ChairGeometry::default(), 1.0);
        assert!(
            (fx - 0.01 * 79.4 * wheelchair::GRAVITY_MPS2 * 0.92).abs() < 1e-9,
            "{fx}"
        );
        assert!((fy - 2.0 / 0.15 * 0.92).abs() < 1e-9, "{fy}");
    }

    #[test]
    fn pushes_are_found_with_their_axes() {
        let f: Vec<(f64, [f64; 2])> = grid(10.0, 100.0)
            .into_iter()
            .map(|t| {
                let f = if (1.0..1.5).contains(&t) {
                    [30.0, 1.0]
                } else if (4.0..8.0).contains(&t) {
                    [0.0, -(t - 4.0)]
                } else {
                    [0.0, 0.0]
                };
                (t, f)
            })
            .collect();
        let p = find_pushes(&f);
        assert_eq!(p.len(), 2, "{p:?}");
        assert_eq!((p[0].axis, p[1].axis), (0, 1));
        assert!((p[0].start_s - 1.0).abs() < 1e-9 && (p[0].end_s - 1.5).abs() < 1e-9);
        assert!((p[1].start_s - 4.01).abs() < 1e-9 && (p[1].peak_n - 3.99).abs() < 1e-9);
    }

    #[test]
    fn lateral_lean_is_the_body_frame_left_component() {
        assert!((lateral_lean([0.0, 0.1], 0.0) - 0.1).abs() < 1e-12);
        // Body facing +y: a lean towards +x in {I} is to the body's right.
        assert!((lateral_lean([0.1, 0.0], PI / 2.0) + 0.1).abs() < 1e-12);
    }

    #[test]
    fn recovery_time_cases() {
        let y: Vec<(f64, f64)> = grid(5.0, 100.0)
            .into_iter()
            .map(|t| (t, if t < 2.0 { 0.2 } else { 0.1 }))
            .collect();
        assert!((recovery_time(&y, 0.1, 0.02, 1.0, 5.0) - 0.99).abs() < 1e-9);
        assert_eq!(recovery_time(&y, 0.1, 0.02, 3.0, 5.0), 0.0);
        assert_eq!(recovery_time(&y, 0.3, 0.02, 1.0, 5.0), 4.0);
    }

    #[test]
    fn the_shipped_files_load_and_take_three_seeds() {
        use crate::experiment::{EXPERIMENT_DIR, ExperimentFile};
        use std::path::Path;
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        for name in ["smoothness", "compliance", "steering-ablation"] {
            let p = root.join(EXPERIMENT_DIR).join(format!("{name}.toml"));
            let f = ExperimentFile::load(&p).unwrap();
            assert_eq!(f.experiment.seeds, Some(3), "{name}");
            assert!(
                SETS.iter().any(|s| s.name == f.experiment.metrics),
                "{name}"
            );
        }
        for name in ["smoothness", "compliance", "steering-ablation"] {
            let p = root.join(format!("config/profiles/{name}.toml"));
            teleop::profile::Profile::load(&p).unwrap();
        }
        let pushes =
            scripted::node::load_profile(&root.join("config/profiles/compliance-pushes.toml"))
                .unwrap();
        assert!(pushes.lean.is_none(), "the pusher owns robot/lean_cmd");
        assert_eq!(pushes.disturbance.unwrap().pulse.len(), 4);
    }
}
