//! Metric sets of the plant and balancing experiments (`balance-hold`, `lean-step`).
//!
//! Measured figures come from the run's recording (the truth topics, which only evaluation
//! reads). Predictions come from the configuration the experiment ran with: the experiment file
//! names the pipeline, whose `sim` and `scripted` arguments name the robot, chair, floor, load
//! and profile files; those are read with the services' own loaders.

use super::{Evaluated, MetricSet, Sense};
use crate::error::{Error, Result};
use crate::plot::{Panel, Series};
use crate::recording::Recording;
use sim::PlantConfig;

pub const SETS: &[MetricSet] = &[
    MetricSet {
        name: "balance_hold",
        rows: &[
            (
                "max_lean_deg",
                "-",
                "max over the run of |whole-robot CoM lean| (both planes, truth/robot at 100 Hz); goal <= 0.5 deg",
            ),
            ("rms_lean_deg", "-", "RMS of |CoM lean| over the run"),
            (
                "max_ball_drift_m",
                "-",
                "max distance of the ball centre from its start position (truth); goal <= 0.05 m",
            ),
            (
                "max_torque_nm",
                "-",
                "max |ball torque| the motor driver applied (truth)",
            ),
            (
                "chair_drift_m",
                "-",
                "distance the chair's rear-axle centre moved (truth, end of run)",
            ),
        ],
        optional_rows: &[],
        notes: "Standing still with sensor noise (seeded), no lean command: the balancer's outer PD holds the ball, the arms hold the hands on the handles where they start. The paper reports no standing figure.",
        senses: &[],
        why_nan: &[],
        compute: balance_hold,
    },
    MetricSet {
        name: "lean_step",
        rows: &[
            (
                "t90_lean_s",
                "-",
                "first time after the command edge at which the CoM lean (truth, x-z plane) reaches 90 % of the step",
            ),
            (
                "overshoot_lean_pct",
                "-",
                "(peak CoM lean after the edge - command) / step, in % (0 if it never exceeds the command)",
            ),
            (
                "lean_ss_error_deg",
                "-",
                "mean CoM lean over the last 3 s minus the command",
            ),
            (
                "chair_speed_mps",
                "-",
                "mean chair forward speed over the last 3 s of the run (truth/chair)",
            ),
            (
                "chair_speed_predicted_mps",
                "-",
                "speed where the chair's friction law equals the statics force F = m_b g L' sin(phi) / h_f (config values; L' = lumped CoM distance with the hands on the handles)",
            ),
            (
                "chair_speed_error_pct",
                "-",
                "(chair_speed - predicted) / predicted, in %; goal within +-10 %",
            ),
            (
                "hand_force_n",
                "-",
                "mean total hand force along x on the chair over the last 3 s (truth/chair force_x_n)",
            ),
            ("hand_force_predicted_n", "-", "the statics force F above"),
        ],
        optional_rows: &[],
        notes: "Stand 2 s holding the empty chair, then a 3 deg forward CoM lean command held to the end (config/profiles/lean-step.toml), on a high-resistance floor (config/floors/carpet.toml). At constant speed the CoM lean holds the handle force, F h_f = m_b g L' sin(phi); the chair rolls where its truth friction C_rr m g tanh(v / eps) + sigma_v v equals F. The approach to that speed has a time constant of about (m_chair + m_robot h_c / h_f) / sigma_v.",
        // Signed errors and the model's predictions describe the run; their size is judged in the
        // report, not ranked.
        senses: &[
            ("lean_ss_error_deg", Sense::Descriptive),
            ("chair_speed_mps", Sense::Descriptive),
            ("chair_speed_predicted_mps", Sense::Descriptive),
            ("chair_speed_error_pct", Sense::Descriptive),
            ("hand_force_n", Sense::Descriptive),
            ("hand_force_predicted_n", Sense::Descriptive),
        ],
        why_nan: &[("t90_lean_s", "never reached 90 % of the lean step")],
        compute: lean_step,
    },
];

fn deg(v: &[(f64, f64)]) -> Vec<(f64, f64)> {
    v.iter().map(|(t, x)| (*t, x.to_degrees())).collect()
}

/// Pairs two series recorded with the same stamps.
fn zip(a: &[(f64, f64)], b: &[(f64, f64)]) -> Vec<(f64, f64, f64)> {
    a.iter()
        .zip(b)
        .map(|((t, x), (_, y))| (*t, *x, *y))
        .collect()
}

fn mean_after(v: &[(f64, f64)], t_from: f64) -> Option<f64> {
    let w: Vec<f64> = v
        .iter()
        .filter(|(t, _)| *t >= t_from)
        .map(|(_, x)| *x)
        .collect();
    (!w.is_empty()).then(|| w.iter().sum::<f64>() / w.len() as f64)
}

fn line(label: &str, points: Vec<(f64, f64)>, reference: bool) -> Series {
    Series {
        label: label.into(),
        points,
        reference,
    }
}

fn balance_hold(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let lx = rec.series("truth/robot", "/com_lean_rad/0");
    let ly = rec.series("truth/robot", "/com_lean_rad/1");
    let bx = rec.series("truth/robot", "/ball_pos_m/0");
    let by = rec.series("truth/robot", "/ball_pos_m/1");
    if lx.is_empty() || lx.len() != ly.len() || bx.len() != lx.len() || by.len() != lx.len() {
        return Err(Error::recording(
            "truth/robot missing or incomplete in the recording",
        ));
    }
    let lean: Vec<(f64, f64)> = zip(&lx, &ly)
        .iter()
        .map(|(t, x, y)| (*t, x.hypot(*y).to_degrees()))
        .collect();
    let max_lean = lean.iter().map(|(_, v)| *v).fold(0.0, f64::max);
    let rms = (lean.iter().map(|(_, v)| v * v).sum::<f64>() / lean.len() as f64).sqrt();
    let (x0, y0) = (bx[0].1, by[0].1);
    let drift: Vec<(f64, f64)> = zip(&bx, &by)
        .iter()
        .map(|(t, x, y)| (*t, (x - x0).hypot(y - y0)))
        .collect();
    let max_drift = drift.iter().map(|(_, v)| *v).fold(0.0, f64::max);
    let tx = rec.series("truth/robot", "/ball_torque_nm/0");
    let ty = rec.series("truth/robot", "/ball_torque_nm/1");
    let max_torque = tx
        .iter()
        .chain(&ty)
        .map(|(_, v)| v.abs())
        .fold(0.0, f64::max);
    let cx = rec.series("truth/chair", "/pose/0");
    let cy = rec.series("truth/chair", "/pose/1");
    let chair_drift = match (cx.first(), cx.last(), cy.first(), cy.last()) {
        (Some(a), Some(b), Some(c), Some(d)) => (b.1 - a.1).hypot(d.1 - c.1),
        _ => return Err(Error::recording("truth/chair missing in the recording")),
    };
    let mut ev = Evaluated::default();
    ev.metrics.insert("max_lean_deg".into(), max_lean);
    ev.metrics.insert("rms_lean_deg".into(), rms);
    ev.metrics.insert("max_ball_drift_m".into(), max_drift);
    ev.metrics.insert("max_torque_nm".into(), max_torque);
    ev.metrics.insert("chair_drift_m".into(), chair_drift);
    let t_end = lx.last().map(|p| p.0).unwrap_or(0.0);
    ev.plots.push((
        "balance".into(),
        vec![
            Panel {
                title: "Whole-robot CoM lean (truth)".into(),
                x_label: "time [s]".into(),
                y_label: "lean [deg]".into(),
                series: vec![
                    line("x-z plane", deg(&lx), false),
                    line("y-z plane", deg(&ly), false),
                    line("+0.5 deg goal", vec![(0.0, 0.5), (t_end, 0.5)], true),
                    line("-0.5 deg goal", vec![(0.0, -0.5), (t_end, -0.5)], true),
                ],
            },
            Panel {
                title: "Ball drift from the start (truth)".into(),
                x_label: "time [s]".into(),
                y_label: "drift [m]".into(),
                series: vec![
                    line("|ball - start|", drift, false),
                    line("0.05 m goal", vec![(0.0, 0.05), (t_end, 0.05)], true),
                ],
            },
            Panel {
                title: "Ball torque applied by the motor driver".into(),
                x_label: "time [s]".into(),
                y_label: "torque [N m]".into(),
                series: vec![line("x-z plane", tx, false), line("y-z plane", ty, false)],
            },
        ],
    ));
    Ok(ev)
}

/// Statics of a CoM lean against the handles: the handle force F = m_b g L' sin(phi) / h_f
/// and the chair speed where the truth friction equals it (bisection: the friction law is
/// monotonic in v). Returns (F [N], v [m/s]).
pub fn predicted_chair_speed(cfg: &PlantConfig, com_lean_rad: f64) -> (f64, f64) {
    let p = &cfg.robot;
    let com = sim::settings::com_offset_hands_on_handles(cfg);
    let l = com.forward_m.hypot(com.height_m);
    let force =
        p.body_mass_kg() * p.gravity_mps2 * l * com_lean_rad.sin() / cfg.geometry.handle_height_m;
    let c = &cfg.chair;
    let friction = |v: f64| {
        c.viscous_nspm * v
            + c.rolling_resistance_coeff
                * c.mass_kg
                * c.gravity_mps2
                * (v / c.rolling_smoothing_mps).tanh()
    };
    if force <= 0.0 {
        return (force, 0.0);
    }
    let (mut lo, mut hi) = (0.0, 1.0);
    while friction(hi) < force && hi < 1e6 {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if friction(mid) < force {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (force, 0.5 * (lo + hi))
}

/// What an experiment's configuration sets: the plant and the lean step (edge time, size).
pub struct LeanStepSetup {
    pub plant: PlantConfig,
    pub edge_s: f64,
    pub lean_rad: f64,
}

/// The set-up of a lean-step run, from the settings its services wrote into the run folder: the
/// sim's plant and the scripted profile's lean step.
pub fn lean_step_setup(rec: &Recording) -> Result<LeanStepSetup> {
    let plant = rec.sim_settings()?.plant;
    let profile = rec
        .settings::<scripted::node::ScriptedSettings>("scripted")?
        .profile;
    let step = profile
        .lean
        .as_ref()
        .and_then(|l| {
            l.segment
                .iter()
                .find(|g| !g.hold_position && g.com_lean_forward_deg != 0.0)
        })
        .ok_or_else(|| {
            Error::recording("the scripted profile of the run has no forward lean segment")
        })?;
    Ok(LeanStepSetup {
        plant,
        edge_s: step.start_s,
        lean_rad: step.com_lean_forward_deg.to_radians(),
    })
}

fn lean_step(rec: &Recording, duration_s: f64) -> Result<Evaluated> {
    evaluate_lean_step(rec, duration_s, &lean_step_setup(rec)?)
}

/// The lean-step figures of a recording for a given set-up (tests run shorter recordings).
pub fn evaluate_lean_step(
    rec: &Recording,
    duration_s: f64,
    setup: &LeanStepSetup,
) -> Result<Evaluated> {
    let lean = rec.series("truth/robot", "/com_lean_rad/0");
    let v = rec.series("truth/chair", "/v_mps");
    let fx = rec.series("truth/chair", "/force_x_n");
    if lean.is_empty() || v.is_empty() {
        return Err(Error::recording(
            "truth/robot or truth/chair missing in the recording",
        ));
    }
    let edge = setup.edge_s;
    let cmd = setup.lean_rad;
    let (t90, overshoot) = lean_step_response(&lean, edge, cmd);
    let t_end = lean.last().map(|p| p.0).unwrap_or(duration_s);
    let window = t_end - 3.0;
    let lean_ss = mean_after(&lean, window).unwrap_or(f64::NAN);
    let speed = mean_after(&v, window).unwrap_or(f64::NAN);
    let force = mean_after(&fx, window).unwrap_or(f64::NAN);
    let (force_pred, speed_pred) = predicted_chair_speed(&setup.plant, cmd);
    let mut ev = Evaluated::default();
    for (k, val) in [
        ("t90_lean_s", t90),
        ("overshoot_lean_pct", overshoot),
        ("lean_ss_error_deg", (lean_ss - cmd).to_degrees()),
        ("chair_speed_mps", speed),
        ("chair_speed_predicted_mps", speed_pred),
        (
            "chair_speed_error_pct",
            (speed - speed_pred) / speed_pred * 100.0,
        ),
        ("hand_force_n", force),
        ("hand_force_predicted_n", force_pred),
    ] {
        ev.metrics.insert(k.into(), val);
    }
    let predicted = (force_pred, speed_pred);
    ev.plots.push((
        "lean_step".into(),
        lean_step_panels(&lean, v, fx, setup, t_end, predicted),
    ));
    Ok(ev)
}

/// Rise time to 90 % [s] and overshoot [%] of the lean after the step at `edge` to `cmd`,
/// from the mean lean over the 0.5 s before it.
fn lean_step_response(lean: &[(f64, f64)], edge: f64, cmd: f64) -> (f64, f64) {
    let before: Vec<f64> = lean
        .iter()
        .filter(|(t, _)| *t < edge && *t >= edge - 0.5)
        .map(|(_, x)| *x)
        .collect();
    let init = if before.is_empty() {
        0.0
    } else {
        before.iter().sum::<f64>() / before.len() as f64
    };
    let step = cmd - init;
    let t90 = lean
        .iter()
        .find(|(t, x)| *t >= edge && (x - init) >= 0.9 * step)
        .map(|(t, _)| t - edge)
        .unwrap_or(f64::NAN);
    let peak = lean
        .iter()
        .filter(|(t, _)| *t >= edge)
        .map(|(_, x)| *x)
        .fold(f64::MIN, f64::max);
    (t90, ((peak - cmd) / step * 100.0).max(0.0))
}

/// The lean step's response, the chair's speed and the hands' force against the statics'
/// predictions `(force, speed)`.
fn lean_step_panels(
    lean: &[(f64, f64)],
    v: Vec<(f64, f64)>,
    fx: Vec<(f64, f64)>,
    setup: &LeanStepSetup,
    t_end: f64,
    (force_pred, speed_pred): (f64, f64),
) -> Vec<Panel> {
    let (edge, cmd) = (setup.edge_s, setup.lean_rad);
    let cmd_line = vec![
        (0.0, 0.0),
        (edge, 0.0),
        (edge, cmd.to_degrees()),
        (t_end, cmd.to_degrees()),
    ];
    vec![
        Panel {
            title: "CoM lean: command and response (truth, x-z plane)".into(),
            x_label: "time [s]".into(),
            y_label: "lean [deg]".into(),
            series: vec![
                line("CoM lean", deg(lean), false),
                line("command", cmd_line, true),
            ],
        },
        Panel {
            title: "Chair forward speed".into(),
            x_label: "time [s]".into(),
            y_label: "speed [m/s]".into(),
            series: vec![
                line("chair (truth)", v, false),
                line(
                    "statics + friction",
                    vec![(edge, speed_pred), (t_end, speed_pred)],
                    true,
                ),
            ],
        },
        Panel {
            title: "Force of the hands on the chair along its x axis".into(),
            x_label: "time [s]".into(),
            y_label: "force [N]".into(),
            series: vec![
                line("F_x (truth)", fx, false),
                line(
                    "statics m_b g L' sin(phi) / h_f",
                    vec![(edge, force_pred), (t_end, force_pred)],
                    true,
                ),
            ],
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prediction_matches_hand_computation() {
        // Empty chair on tile: F = 90.66 * 9.81 * L' * sin(3 deg) / 0.92 with L' about 0.828 m (the
        // arms reaching from shoulders 1.224 m above the ball centre to the handles);
        // friction 5.79 v + 1.158 tanh(v / 0.01) = F.
        let cfg = PlantConfig {
            chair: sim::TruthParams::empty_chair(),
            ..Default::default()
        };
        let (f, v) = predicted_chair_speed(&cfg, 3f64.to_radians());
        assert!((f - 41.9).abs() < 0.3, "{f}");
        let c = &cfg.chair;
        let expected =
            (f - c.rolling_resistance_coeff * c.mass_kg * c.gravity_mps2) / c.viscous_nspm;
        assert!((v - expected).abs() < 1e-6, "{v} vs {expected}");
        assert_eq!(predicted_chair_speed(&cfg, 0.0).1, 0.0);
    }
}
