//! Figures of the arms (issue 14), from a run's recording: the handle wrench estimate
//! (`chair/handle_wrench`, what the pusher and mass-rls see) against the simulator's truth
//! (`truth/robot` `hand_force_n`, the force each hand applies on its handle, world axes).
//!
//! Definition: the estimate's total hand force in {B} at each of its samples t, against the true
//! total force at `t - filter_delay_s` (the moving average's delay the message carries; truth at
//! 100 Hz, linearly interpolated), rotated into {B} with the true yaw. `wrench_rms_err_n` is the
//! RMS of the error vector's norm, `wrench_bias_n` the norm of its mean; both over the samples
//! after the first second (the average's start-up) where the truth brackets the delayed time.

use super::{Evaluated, MetricSet};
use crate::error::{Error, Result};
use crate::plot::{Panel, Series};
use crate::recording::Recording;

const DISP: &str =
    "max norm of the hand's x-y displacement in {B} (robot/arm_state) from its start";

/// The handle wrench estimate's rows: in `arm_mismatch`, and the pushing sets' optional rows
/// (shown where the run recorded `chair/handle_wrench`: [`insert_wrench_figures`]).
pub const WRENCH_ROWS: [(&str, &str, &str); 2] = [
    (
        "wrench_rms_err_n",
        "-",
        "RMS norm of (estimated - true) total hand force in {B}, truth delayed by the filter's delay (target <= 2 N)",
    ),
    (
        "wrench_bias_n",
        "-",
        "norm of the mean (estimated - true) total hand force (target <= 1 N)",
    ),
];

/// The arms' metric sets.
pub const SETS: &[MetricSet] = &[MetricSet {
    name: "arm_mismatch",
    rows: &[
        (
            "max_mismatch_x_m",
            "0.011 m",
            "max abs(left - right hand displacement along x_B) over the run; displacement: hand position in {B} (robot/arm_state) minus its start",
        ),
        (
            "max_mismatch_y_m",
            "0.052 m",
            "max abs(left - right hand displacement along y_B) over the run",
        ),
        ("max_disp_left_m", "-", DISP),
        ("max_disp_right_m", "-", DISP),
        WRENCH_ROWS[0],
        WRENCH_ROWS[1],
    ],
    optional_rows: &[],
    notes: "Paper Fig. 6: the end-effector displacement of both arms during a 1-minute push, and their mismatch. Our arms are the sim's multibody 7-DoF chains under the Eq. 4 joint law; the displacements are the hand positions of robot/arm_state (the tool points with the sensors' noise).",
    senses: &[],
    why_nan: &[
        ("max_mismatch_x_m", "no robot/arm_state in the recording"),
        (
            "wrench_rms_err_n",
            "no chair/handle_wrench or truth/robot in the recording",
        ),
    ],
    compute: arm_mismatch,
}];

/// Hand displacements from the start and their mismatch, per axis x, y of {B}.
struct Displacements {
    /// [arm][axis] series.
    disp: [[Vec<(f64, f64)>; 2]; 2],
    /// [axis] left - right.
    mismatch: [Vec<(f64, f64)>; 2],
}

fn displacements(rec: &Recording) -> Option<Displacements> {
    let pos: [[Vec<(f64, f64)>; 2]; 2] = [0, 1].map(|a| {
        [0, 1].map(|k| rec.series("robot/arm_state", &format!("/hand_pos_body_m/{a}/{k}")))
    });
    if pos[0][0].is_empty() {
        return None;
    }
    let disp = pos.map(|arm| {
        arm.map(|s| {
            let p0 = s[0].1;
            s.iter().map(|(t, v)| (*t, v - p0)).collect::<Vec<_>>()
        })
    });
    let mismatch = [0, 1].map(|k| {
        disp[0][k]
            .iter()
            .zip(&disp[1][k])
            .map(|((t, l), (_, r))| (*t, l - r))
            .collect()
    });
    Some(Displacements { disp, mismatch })
}

fn max_abs(v: &[(f64, f64)]) -> f64 {
    v.iter().map(|(_, x)| x.abs()).fold(0.0, f64::max)
}

fn arm_mismatch(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let d = displacements(rec)
        .ok_or_else(|| Error::recording("no robot/arm_state in the recording"))?;
    let mut ev = Evaluated::default();
    ev.metrics
        .insert("max_mismatch_x_m".into(), max_abs(&d.mismatch[0]));
    ev.metrics
        .insert("max_mismatch_y_m".into(), max_abs(&d.mismatch[1]));
    for (a, key) in ["max_disp_left_m", "max_disp_right_m"]
        .into_iter()
        .enumerate()
    {
        let norm = d.disp[a][0]
            .iter()
            .zip(&d.disp[a][1])
            .map(|((_, x), (_, y))| x.hypot(*y))
            .fold(0.0, f64::max);
        ev.metrics.insert(key.into(), norm);
    }
    insert_wrench_figures(rec, &mut ev.metrics);
    let s = |label: &str, points: &Vec<(f64, f64)>, reference: bool| Series {
        label: label.into(),
        points: points.clone(),
        reference,
    };
    let panel = |axis: usize, name: &str| Panel {
        title: format!("End-effector displacement along {name}_B"),
        x_label: "time [s]".into(),
        y_label: "displacement [m]".into(),
        series: vec![
            s("left hand", &d.disp[0][axis], false),
            s("right hand", &d.disp[1][axis], false),
            s("mismatch (left - right)", &d.mismatch[axis], true),
        ],
    };
    ev.plots
        .push(("fig6".into(), vec![panel(0, "x"), panel(1, "y")]));
    Ok(ev)
}

/// (time, value) linear interpolation on an increasing series; None outside it.
fn interp(v: &[(f64, f64)], t: f64) -> Option<f64> {
    let i = v.partition_point(|(s, _)| *s < t);
    if i == 0 {
        return (v.first()?.0 == t).then(|| v[0].1);
    }
    let (a, b) = (v[i - 1], *v.get(i)?);
    let w = if b.0 > a.0 {
        (t - a.0) / (b.0 - a.0)
    } else {
        0.0
    };
    Some(a.1 + w * (b.1 - a.1))
}

/// (wrench_rms_err_n, wrench_bias_n), None without both topics.
pub fn wrench_figures(rec: &Recording) -> Option<(f64, f64)> {
    let truth: Vec<[Vec<(f64, f64)>; 2]> = (0..3)
        .map(|k| [0, 1].map(|h| rec.series("truth/robot", &format!("/hand_force_n/{h}/{k}"))))
        .collect();
    let yaw = rec.series("truth/robot", "/yaw_rad");
    let est = rec.topic("chair/handle_wrench");
    if yaw.is_empty() || est.is_empty() {
        return None;
    }
    let t_start = est.first()?.0 + 1.0;
    let (mut sum_sq, mut sum, mut n) = (0.0, [0.0; 3], 0usize);
    for (t, m) in est {
        let get = |p: &str| m.pointer(p).and_then(serde_json::Value::as_f64);
        let (Some(d), Some(ex), Some(ey), Some(ez)) = (
            get("/filter_delay_s"),
            get("/total_force_body_n/0"),
            get("/total_force_body_n/1"),
            get("/total_force_body_n/2"),
        ) else {
            continue;
        };
        let tt = t - d;
        if *t < t_start {
            continue;
        }
        let total = |k: usize| Some(interp(&truth[k][0], tt)? + interp(&truth[k][1], tt)?);
        let (Some(wx), Some(wy), Some(wz), Some(psi)) =
            (total(0), total(1), total(2), interp(&yaw, tt))
        else {
            continue;
        };
        let (s, c) = psi.sin_cos();
        let true_b = [c * wx + s * wy, -s * wx + c * wy, wz];
        let e = [ex - true_b[0], ey - true_b[1], ez - true_b[2]];
        sum_sq += e.iter().map(|x| x * x).sum::<f64>();
        for k in 0..3 {
            sum[k] += e[k];
        }
        n += 1;
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let bias = (sum.iter().map(|x| (x / nf).powi(2)).sum::<f64>()).sqrt();
    Some(((sum_sq / nf).sqrt(), bias))
}

/// Adds the wrench figures to a pushing run's metrics: absent when the experiment did not record
/// both topics (a choice of the experiment file, not a failure of the run), NaN (a failed
/// figure) when they were recorded but no sample could be compared.
pub fn insert_wrench_figures(
    rec: &Recording,
    metrics: &mut std::collections::BTreeMap<String, f64>,
) {
    if rec.topic("chair/handle_wrench").is_empty() || rec.topic("truth/robot").is_empty() {
        return;
    }
    let (rms, bias) = wrench_figures(rec).unwrap_or((f64::NAN, f64::NAN));
    metrics.insert("wrench_rms_err_n".into(), rms);
    metrics.insert("wrench_bias_n".into(), bias);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_inside_and_refuses_outside() {
        let v = [(0.0, 0.0), (1.0, 10.0), (2.0, 0.0)];
        assert_eq!(interp(&v, 0.5), Some(5.0));
        assert_eq!(interp(&v, 1.5), Some(5.0));
        assert_eq!(interp(&v, 0.0), Some(0.0));
        assert_eq!(interp(&v, -0.1), None);
        assert_eq!(interp(&v, 2.1), None);
    }

    /// An estimate equal to the delayed truth plus a constant offset: RMS and bias are the
    /// offset's norm; a yawed body rotates the truth into {B}.
    #[test]
    fn error_against_delayed_truth_in_body_axes() {
        use serde_json::json;
        let mut rec = Recording::default();
        let yaw = std::f64::consts::FRAC_PI_2;
        // World force on the handles: 10 N along world y each (body x after the 90 deg yaw),
        // ramping in time so that a wrong delay would show.
        let f = |t: f64| 10.0 + 2.0 * t;
        rec.topics.insert(
            "truth/robot".into(),
            (0..400)
                .map(|i| {
                    let t = i as f64 * 0.01;
                    (t, json!({"yaw_rad": yaw, "hand_force_n": [[0.0, f(t), 0.0], [0.0, f(t), 1.0]]}))
                })
                .collect(),
        );
        let delay = 0.05;
        rec.topics.insert(
            "chair/handle_wrench".into(),
            (0..1500)
                .map(|i| {
                    let t = i as f64 * 0.002;
                    let fx = 2.0 * f(t - delay) + 0.3;
                    (
                        t,
                        json!({"filter_delay_s": delay, "total_force_body_n": [fx, -0.4, 1.0]}),
                    )
                })
                .collect(),
        );
        let (rms, bias) = wrench_figures(&rec).unwrap();
        assert!((rms - 0.5).abs() < 1e-6, "{rms}");
        assert!((bias - 0.5).abs() < 1e-6, "{bias}");
        assert!(wrench_figures(&Recording::default()).is_none());
        let mut m = std::collections::BTreeMap::new();
        insert_wrench_figures(&rec, &mut m);
        assert!((m["wrench_rms_err_n"] - 0.5).abs() < 1e-6, "{m:?}");
    }

    /// An experiment that does not record the estimate gets no wrench keys, so its seeds are not
    /// counted as failed for a figure it never asked for.
    #[test]
    fn unrecorded_topics_give_no_keys() {
        use serde_json::json;
        let mut rec = Recording::default();
        rec.topics.insert(
            "truth/robot".into(),
            vec![(
                0.0,
                json!({"yaw_rad": 0.0, "hand_force_n": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]}),
            )],
        );
        let mut m = std::collections::BTreeMap::new();
        insert_wrench_figures(&rec, &mut m);
        assert!(m.is_empty(), "{m:?}");
    }
}
