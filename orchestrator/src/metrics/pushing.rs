//! Metric sets of the pushing experiments (`step-empty`, `step-loaded`, `max-speed`,
//! `turn-in-place`), computed from the run's own recording with the definitions of the model notes
//! (section 4). Metrics read the truth topics (`truth/chair`, `truth/robot`); no controller does.
//!
//! Common definitions:
//! - chair velocities: v and omega of `truth/chair` ({W} frame), smoothed with a zero-phase
//!   (centred) 0.2 s moving average;
//! - command edges and holds: from the recorded `cmd/velocity` (what the teleop profile sent);
//! - steady-state error: |mean over the last 3 s of the first 8 s of a hold - command| / |command|;
//! - lean: the whole-robot CoM lean of `truth/robot`, |[x, y]|; steering: body yaw - chair heading
//!   (truth), wrapped.

use super::{Evaluated, MetricSet, Sense};
use crate::error::{Error, Result};
use crate::plot::{Panel, Series};
use crate::recording::Recording;

const T90: &str = "first time after the command edge at which the chair's {W}-frame velocity (truth, zero-phase 0.2 s moving average) reaches 90 % of the step";
const OVERSHOOT: &str = "(peak smoothed velocity within 8 s of the edge - command) / step, in % (0 if it never exceeds the command)";
const SS: &str =
    "abs(mean smoothed velocity over the last 3 s of an 8 s hold - command) / abs(command), in %";
const MASS_CONV: &str = "time from the first motion command to the last exit of m_hat (chair/params) from its final value +-5 % (final value = mean m_hat over the final 5 s)";
const MASS_ERR: &str = "abs(mean m_hat over the final 5 s - m_true) / m_true, in %";
const LEAN: &str =
    "max norm of the whole-robot CoM lean over the run (truth/robot, both planes); limit 10 deg";
const STEER: &str =
    "max abs(body yaw - chair heading) over the run (truth; the steering angle beta); limit 35 deg";

const STEP_ROWS_EMPTY: &[(&str, &str, &str)] = &[
    ("t90_v_s", "1.6 s", T90),
    ("t90_w_s", "1.7 s", T90),
    ("overshoot_v_pct", "<= 10 %", OVERSHOOT),
    ("overshoot_w_pct", "<= 10 %", OVERSHOOT),
    ("ss_err_v_pct", "-", SS),
    ("ss_err_w_pct", "-", SS),
    (
        "mass_true_kg",
        "11.8 kg",
        "m_true of the load (truth/chair)",
    ),
    ("mass_est_kg", "-", "mean m_hat over the final 5 s"),
    ("mass_err_pct", "9.3 % (1.1 kg)", MASS_ERR),
    ("mass_conv_s", "13.4 s", MASS_CONV),
    ("max_lean_deg", "<= 10 deg", LEAN),
    ("max_steer_deg", "<= 35 deg", STEER),
];

const STEP_ROWS_LOADED: &[(&str, &str, &str)] = &[
    ("t90_v_s", "1.1 s", T90),
    ("t90_w_s", "1.8 s", T90),
    ("overshoot_v_pct", "<= 10 %", OVERSHOOT),
    ("overshoot_w_pct", "<= 10 %", OVERSHOOT),
    ("ss_err_v_pct", "-", SS),
    ("ss_err_w_pct", "-", SS),
    (
        "mass_true_kg",
        "79.4 kg",
        "m_true of the load (truth/chair)",
    ),
    ("mass_est_kg", "-", "mean m_hat over the final 5 s"),
    ("mass_err_pct", "4 % (3.2 kg)", MASS_ERR),
    ("mass_conv_s", "10.2 s", MASS_CONV),
    ("max_lean_deg", "<= 10 deg", LEAN),
    ("max_steer_deg", "<= 35 deg", STEER),
];

const STEP_NOTES: &str = "Paper mode: the published quasi-static optimizer (f = C_w qd + N_w at the commanded velocity, no feedback), fed by the paper's 5-parameter EKF. Improved mode: the same optimizer plus inertial feedforward M(phi) qdd_ref on a rate-limited reference and PI velocity feedback. The quasi-static law has no inertia and no feedback: the chair's velocity approaches the command with the time constant (m_chair + m_robot h_c / h_f) / sigma of the plant (model notes section 2), and it settles where the *estimated* friction balances the *true* one, so its t90 and steady-state error follow the EKF's friction estimate rather than the controller. The simulator's friction includes Coulomb rolling resistance and scrub torque, which the paper's viscous model cannot represent.";

const STEP_SENSES: &[(&str, Sense)] = &[
    ("mass_true_kg", Sense::Descriptive),
    ("mass_est_kg", Sense::Descriptive),
];

const STEP_WHY_NAN: &[(&str, &str)] = &[
    ("t90_v_s", "never reached 90 % of the v step"),
    ("t90_w_s", "never reached 90 % of the omega step"),
    (
        "mass_conv_s",
        "the mass estimate never settled: it still left its final value's +-5 % band in the run's last 2.5 s",
    ),
    ("mass_err_pct", "no mass estimate in the final 5 s"),
];

pub const SETS: &[MetricSet] = &[
    MetricSet {
        name: "push_step_empty",
        rows: STEP_ROWS_EMPTY,
        optional_rows: &super::arms::WRENCH_ROWS,
        notes: STEP_NOTES,
        senses: STEP_SENSES,
        why_nan: STEP_WHY_NAN,
        compute: step,
    },
    MetricSet {
        name: "push_step_loaded",
        rows: STEP_ROWS_LOADED,
        optional_rows: &super::arms::WRENCH_ROWS,
        notes: STEP_NOTES,
        senses: STEP_SENSES,
        why_nan: STEP_WHY_NAN,
        compute: step,
    },
    MetricSet {
        name: "push_max_speed",
        rows: &[
            (
                "ss_err_v_pct",
                "<= 10 % (tracked)",
                "v hold at 0.45 m/s (omega 0): abs(mean smoothed v over the last 3 s of the first 8 s of the hold - 0.45) / 0.45",
            ),
            (
                "ss_err_w_pct",
                "<= 10 % (tracked)",
                "turning hold (0.45 m/s, 0.3 rad/s): the same for omega",
            ),
            ("ss_err_v_turn_pct", "-", "turning hold: the same for v"),
            ("max_lean_deg", "<= 10 deg", LEAN),
            ("max_steer_deg", "<= 35 deg", STEER),
            (
                "max_torque_nm",
                "<= 100 N m",
                "max abs(ball torque) applied by the motor driver (truth/robot)",
            ),
        ],
        optional_rows: &super::arms::WRENCH_ROWS,
        notes: "34.6 kg load. Passes if both steady-state errors are <= 10 %, lean <= 10 deg, steering within 35 deg and torque <= 100 N m (model notes section 4).",
        senses: &[],
        why_nan: &[],
        compute: max_speed,
    },
    MetricSet {
        name: "push_turn_in_place",
        rows: &[
            (
                "yaw_rate_rms_err",
                "- (turns in place)",
                "RMS of (smoothed omega - commanded omega) over the turn hold, from 2 s after its edge to its end, rad/s",
            ),
            (
                "yaw_rate_mean",
                "-",
                "mean smoothed omega over the same window, rad/s (command 0.3)",
            ),
            (
                "turn_deg",
                "-",
                "heading change of the chair over the whole run (truth), deg",
            ),
            (
                "axle_drift_m",
                "-",
                "max distance of the rear-axle centre O from its position at the turn edge, over the rest of the run (truth)",
            ),
            ("max_lean_deg", "<= 10 deg", LEAN),
        ],
        optional_rows: &super::arms::WRENCH_ROWS,
        notes: "34.6 kg load, v = 0, omega = 0.3 rad/s for one commanded full turn (20.9 s). At v = 0 the steering angle is 0 (the ratio of erratum 5 is singular): the torque about O comes from the lateral lean alone. Paper mode: the quasi-static optimizer asks for the torque of the estimated viscous yaw friction at the commanded rate only (sigma_omega omega, well under 1 N m); the chair's scrub torque (about 2 N m in the simulator) is not in that model and there is no feedback, so the chair barely turns. With a soft balancer yaw loop it turned further, because the body's yaw lead forced a turning couple on the chair through the arms; the body now holds its yaw against the handle forces.",
        senses: &[
            ("turn_deg", Sense::HigherBetter),
            ("yaw_rate_mean", Sense::Descriptive),
        ],
        why_nan: &[],
        compute: turn_in_place,
    },
];

/// Centred moving average over `window_s` (zero phase; shorter at the ends).
pub fn smooth_zero_phase(v: &[(f64, f64)], window_s: f64) -> Vec<(f64, f64)> {
    let half = window_s / 2.0;
    let mut prefix = Vec::with_capacity(v.len() + 1);
    prefix.push(0.0);
    for (_, x) in v {
        prefix.push(prefix.last().copied().unwrap_or(0.0) + x);
    }
    let (mut lo, mut hi) = (0usize, 0usize);
    v.iter()
        .map(|(t, _)| {
            while lo < v.len() && v[lo].0 < t - half - 1e-9 {
                lo += 1;
            }
            while hi < v.len() && v[hi].0 <= t + half + 1e-9 {
                hi += 1;
            }
            (*t, (prefix[hi] - prefix[lo]) / (hi - lo).max(1) as f64)
        })
        .collect()
}

/// A step of the command in one channel: time, value before and after.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    /// When the new value is reached (a ramp's end).
    pub t_s: f64,
    /// When the change began (a ramp's start; = `t_s` for a step).
    pub start_s: f64,
    pub from: f64,
    pub to: f64,
}

/// Edges of a command series: every change larger than `tol` (consecutive changes of a ramp are
/// merged into one edge at the ramp's end, whose `from` is the value before the ramp).
pub fn edges(cmd: &[(f64, f64)], tol: f64) -> Vec<Edge> {
    let mut out: Vec<Edge> = Vec::new();
    let mut prev: Option<(f64, f64)> = None;
    for &(t, x) in cmd {
        if let Some((tp, xp)) = prev
            && (x - xp).abs() > tol
        {
            match out.last_mut() {
                // A ramp: the previous sample was also a change; extend that edge.
                Some(e)
                    if (tp - e.t_s).abs() < 1e-6
                        && (x - xp).signum() == (e.to - e.from).signum() =>
                {
                    e.t_s = t;
                    e.to = x;
                }
                _ => out.push(Edge {
                    t_s: t,
                    start_s: t,
                    from: xp,
                    to: x,
                }),
            }
        }
        prev = Some((t, x));
    }
    out
}

fn first_edge(cmd: &[(f64, f64)]) -> Option<Edge> {
    edges(cmd, 1e-9)
        .into_iter()
        .find(|e| e.from.abs() < 1e-9 && e.to.abs() > 1e-9)
}

fn window(v: &[(f64, f64)], t0: f64, t1: f64) -> Vec<f64> {
    v.iter()
        .filter(|(t, _)| *t >= t0 && *t <= t1)
        .map(|(_, x)| *x)
        .collect()
}

fn mean(x: &[f64]) -> Option<f64> {
    (!x.is_empty()).then(|| x.iter().sum::<f64>() / x.len() as f64)
}

/// t90, overshoot and steady-state error of the smoothed response `y` to `edge`, with the hold
/// ending at `hold_end_s`.
pub fn step_figures(y: &[(f64, f64)], edge: Edge, hold_end_s: f64) -> (f64, f64, f64) {
    let step = edge.to - edge.from;
    let target90 = edge.from + 0.9 * step;
    let t90 = y
        .iter()
        .find(|(t, x)| *t >= edge.t_s && (x - target90) * step.signum() >= 0.0)
        .map(|(t, _)| t - edge.t_s)
        .unwrap_or(f64::NAN);
    let horizon = (edge.t_s + 8.0).min(hold_end_s);
    let peak = window(y, edge.t_s, horizon)
        .iter()
        .map(|x| (x - edge.to) * step.signum())
        .fold(0.0, f64::max);
    let overshoot = 100.0 * peak / step.abs();
    let ss = mean(&window(y, horizon - 3.0, horizon))
        .map(|m| 100.0 * (m - edge.to).abs() / edge.to.abs().max(1e-9))
        .unwrap_or(f64::NAN);
    (t90, overshoot, ss)
}

struct Common {
    v: Vec<(f64, f64)>,
    w: Vec<(f64, f64)>,
    cmd_v: Vec<(f64, f64)>,
    cmd_w: Vec<(f64, f64)>,
    end_s: f64,
}

fn common(rec: &Recording) -> Result<Common> {
    let v = rec.series("truth/chair", "/v_mps");
    let w = rec.series("truth/chair", "/omega_radps");
    if v.len() < 10 {
        return Err(Error::recording("truth/chair missing in the recording"));
    }
    let cmd_v = rec.series("cmd/velocity", "/v_mps");
    let cmd_w = rec.series("cmd/velocity", "/omega_radps");
    if cmd_v.is_empty() {
        return Err(Error::recording(
            "cmd/velocity missing in the recording (no teleop commands)",
        ));
    }
    let end_s = v.last().map(|p| p.0).unwrap_or(0.0);
    Ok(Common {
        v: smooth_zero_phase(&v, 0.2),
        w: smooth_zero_phase(&w, 0.2),
        cmd_v,
        cmd_w,
        end_s,
    })
}

fn max_lean_deg(rec: &Recording) -> f64 {
    let lx = rec.series("truth/robot", "/com_lean_rad/0");
    let ly = rec.series("truth/robot", "/com_lean_rad/1");
    lx.iter()
        .zip(&ly)
        .map(|((_, x), (_, y))| x.hypot(*y).to_degrees())
        .fold(f64::NAN, f64::max)
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// Actual steering angle: body yaw - chair heading (truth), paired by stamp.
fn steering_deg(rec: &Recording) -> Vec<(f64, f64)> {
    let yaw = rec.series("truth/robot", "/yaw_rad");
    let heading = rec.series("truth/chair", "/pose/2");
    let mut j = 0;
    let mut out = Vec::new();
    for (t, y) in &yaw {
        while j + 1 < heading.len() && heading[j + 1].0 <= *t + 1e-9 {
            j += 1;
        }
        if let Some((th, h)) = heading.get(j)
            && (th - t).abs() < 0.02
        {
            out.push((*t, wrap(y - h).to_degrees()));
        }
    }
    out
}

fn max_abs(v: &[(f64, f64)]) -> f64 {
    v.iter().map(|(_, x)| x.abs()).fold(f64::NAN, f64::max)
}

/// (true mass, estimate, error %, convergence time, estimate series, truth series).
type MassFigures = (f64, f64, f64, f64, Vec<(f64, f64)>, Vec<(f64, f64)>);

fn mass_figures(rec: &Recording, first_motion_s: f64, end_s: f64) -> Result<MassFigures> {
    let m_hat = rec.series("chair/params", "/mass_kg");
    let m_true = rec.series("truth/chair", "/mass_kg");
    let m_true = m_true
        .last()
        .map(|p| p.1)
        .ok_or_else(|| Error::recording("truth/chair has no mass"))?;
    if m_hat.is_empty() {
        return Err(Error::recording(
            "chair/params missing in the recording (is sysid running?)",
        ));
    }
    let final_mean = mean(&window(&m_hat, end_s - 5.0, end_s + 1.0))
        .ok_or_else(|| Error::recording("no m_hat in the final 5 s"))?;
    let band = 0.05 * final_mean;
    let last_exit = m_hat
        .iter()
        .filter(|(t, m)| *t >= first_motion_s && (m - final_mean).abs() > band)
        .map(|(t, _)| *t)
        .fold(first_motion_s, f64::max);
    let truth_line = vec![(m_hat[0].0, m_true), (end_s, m_true)];
    // Still leaving the band at the end: it never settled (a failure, not a late convergence).
    let conv = if last_exit > end_s - 2.5 {
        f64::NAN
    } else {
        last_exit - first_motion_s
    };
    Ok((
        m_true,
        final_mean,
        conv,
        (final_mean - m_true).abs(),
        m_hat,
        truth_line,
    ))
}

fn line(label: &str, points: Vec<(f64, f64)>, reference: bool) -> Series {
    Series {
        label: label.into(),
        points,
        reference,
    }
}

fn tracking_panels(c: &Common) -> Vec<Panel> {
    vec![
        Panel {
            title: "Velocity tracking: forward speed".into(),
            x_label: "time [s]".into(),
            y_label: "v [m/s]".into(),
            series: vec![
                line("command", c.cmd_v.clone(), true),
                line("chair v (truth, 0.2 s MA)", c.v.clone(), false),
            ],
        },
        Panel {
            title: "Velocity tracking: yaw rate".into(),
            x_label: "time [s]".into(),
            y_label: "omega [rad/s]".into(),
            series: vec![
                line("command", c.cmd_w.clone(), true),
                line("chair omega (truth, 0.2 s MA)", c.w.clone(), false),
            ],
        },
    ]
}

fn step(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let c = common(rec)?;
    let ev_v = first_edge(&c.cmd_v).ok_or_else(|| Error::recording("no v step in cmd/velocity"))?;
    let ev_w =
        first_edge(&c.cmd_w).ok_or_else(|| Error::recording("no omega step in cmd/velocity"))?;
    // A hold ends at the next edge of either channel.
    let next_edge = |after: f64| {
        edges(&c.cmd_v, 1e-9)
            .into_iter()
            .chain(edges(&c.cmd_w, 1e-9))
            .map(|e| e.start_s)
            .filter(|t| *t > after + 1e-6)
            .fold(c.end_s, f64::min)
    };
    let (t90_v, os_v, ss_v) = step_figures(&c.v, ev_v, next_edge(ev_v.t_s));
    let (t90_w, os_w, ss_w) = step_figures(&c.w, ev_w, next_edge(ev_w.t_s));
    let first_motion = ev_v.t_s.min(ev_w.t_s);
    let (m_true, m_est, conv, err, m_hat, truth_line) = mass_figures(rec, first_motion, c.end_s)?;
    let mut ev = Evaluated::default();
    super::arms::insert_wrench_figures(rec, &mut ev.metrics);
    for (k, v) in [
        ("t90_v_s", t90_v),
        ("t90_w_s", t90_w),
        ("overshoot_v_pct", os_v),
        ("overshoot_w_pct", os_w),
        ("ss_err_v_pct", ss_v),
        ("ss_err_w_pct", ss_w),
        ("mass_true_kg", m_true),
        ("mass_est_kg", m_est),
        ("mass_err_pct", 100.0 * err / m_true),
        ("mass_conv_s", conv),
        ("max_lean_deg", max_lean_deg(rec)),
        ("max_steer_deg", max_abs(&steering_deg(rec))),
    ] {
        ev.metrics.insert(k.into(), v);
    }
    let mut panels = tracking_panels(&c);
    panels.push(Panel {
        title: "Online mass estimate".into(),
        x_label: "time [s]".into(),
        y_label: "mass [kg]".into(),
        series: vec![
            line("m_hat (EKF)", m_hat, false),
            line("true mass", truth_line, true),
        ],
    });
    ev.plots.push(("fig9".into(), panels));
    Ok(ev)
}

/// The hold that starts at the end of the first edge to a nonzero value of `cmd`, ending at the
/// next edge of either channel.
fn hold_after(c: &Common, edge: Edge) -> (f64, f64) {
    let end = edges(&c.cmd_v, 1e-9)
        .into_iter()
        .chain(edges(&c.cmd_w, 1e-9))
        .map(|e| e.start_s)
        .filter(|t| *t > edge.t_s + 1e-6)
        .fold(c.end_s, f64::min);
    (edge.t_s, end)
}

fn ss_over(y: &[(f64, f64)], start: f64, end: f64, target: f64) -> f64 {
    let horizon = (start + 8.0).min(end);
    mean(&window(y, horizon - 3.0, horizon))
        .map(|m| 100.0 * (m - target).abs() / target.abs().max(1e-9))
        .unwrap_or(f64::NAN)
}

fn max_speed(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let c = common(rec)?;
    let ev_v = first_edge(&c.cmd_v).ok_or_else(|| Error::recording("no v ramp in cmd/velocity"))?;
    let ev_w =
        first_edge(&c.cmd_w).ok_or_else(|| Error::recording("no omega ramp in cmd/velocity"))?;
    let (s_v, e_v) = hold_after(&c, ev_v);
    let (s_w, e_w) = hold_after(&c, ev_w);
    // The v command during the turning hold (the command in its steady-state window).
    let v_turn = c
        .cmd_v
        .iter()
        .rev()
        .find(|(t, _)| *t <= (s_w + 8.0).min(e_w) - 1e-6)
        .map(|p| p.1)
        .unwrap_or(ev_v.to);
    let tx = rec.series("truth/robot", "/ball_torque_nm/0");
    let ty = rec.series("truth/robot", "/ball_torque_nm/1");
    let mut ev = Evaluated::default();
    super::arms::insert_wrench_figures(rec, &mut ev.metrics);
    for (k, v) in [
        ("ss_err_v_pct", ss_over(&c.v, s_v, e_v, ev_v.to)),
        ("ss_err_w_pct", ss_over(&c.w, s_w, e_w, ev_w.to)),
        ("ss_err_v_turn_pct", ss_over(&c.v, s_w, e_w, v_turn)),
        ("max_lean_deg", max_lean_deg(rec)),
        ("max_steer_deg", max_abs(&steering_deg(rec))),
        ("max_torque_nm", max_abs(&tx).max(max_abs(&ty))),
    ] {
        ev.metrics.insert(k.into(), v);
    }
    let mut panels = tracking_panels(&c);
    panels.push(Panel {
        title: "Steering angle (body yaw - chair heading)".into(),
        x_label: "time [s]".into(),
        y_label: "beta [deg]".into(),
        series: vec![line("beta (truth)", steering_deg(rec), false)],
    });
    ev.plots.push(("tracking".into(), panels));
    Ok(ev)
}

fn turn_in_place(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let c = common(rec)?;
    let ev_w =
        first_edge(&c.cmd_w).ok_or_else(|| Error::recording("no omega step in cmd/velocity"))?;
    let (s, e) = hold_after(&c, ev_w);
    let errs: Vec<f64> =
        c.w.iter()
            .filter(|(t, _)| *t >= s + 2.0 && *t <= e)
            .map(|(_, w)| w - ev_w.to)
            .collect();
    let rms = mean(&errs.iter().map(|x| x * x).collect::<Vec<_>>())
        .map(f64::sqrt)
        .unwrap_or(f64::NAN);
    let w_mean = mean(&window(&c.w, s + 2.0, e)).unwrap_or(f64::NAN);
    let px = rec.series("truth/chair", "/pose/0");
    let py = rec.series("truth/chair", "/pose/1");
    let heading = rec.series("truth/chair", "/pose/2");
    let at = |v: &[(f64, f64)], t: f64| {
        v.iter()
            .find(|(ts, _)| *ts >= t)
            .map(|p| p.1)
            .unwrap_or(f64::NAN)
    };
    let (x0, y0) = (at(&px, s), at(&py, s));
    let drift = px
        .iter()
        .zip(&py)
        .filter(|((t, _), _)| *t >= s)
        .map(|((_, x), (_, y))| (x - x0).hypot(y - y0))
        .fold(f64::NAN, f64::max);
    // Unwrapped heading change over the run.
    let mut turn = 0.0;
    for w in heading.windows(2) {
        turn += wrap(w[1].1 - w[0].1);
    }
    let mut ev = Evaluated::default();
    super::arms::insert_wrench_figures(rec, &mut ev.metrics);
    for (k, v) in [
        ("yaw_rate_rms_err", rms),
        ("yaw_rate_mean", w_mean),
        ("turn_deg", turn.to_degrees()),
        ("axle_drift_m", drift),
        ("max_lean_deg", max_lean_deg(rec)),
    ] {
        ev.metrics.insert(k.into(), v);
    }
    let mut panels = tracking_panels(&c);
    panels.push(Panel {
        title: "Rear-axle centre O (truth)".into(),
        x_label: "x [m]".into(),
        y_label: "y [m]".into(),
        series: vec![line(
            "O",
            px.iter()
                .zip(&py)
                .map(|((_, x), (_, y))| (*x, *y))
                .collect(),
            false,
        )],
    });
    ev.plots.push(("tracking".into(), panels));
    Ok(ev)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(f: impl Fn(f64) -> f64, t1: f64) -> Vec<(f64, f64)> {
        (0..=(t1 * 100.0) as usize)
            .map(|i| i as f64 * 0.01)
            .map(|t| (t, f(t)))
            .collect()
    }

    #[test]
    fn smoothing_is_zero_phase() {
        let ramp = series(|t| t, 5.0);
        let s = smooth_zero_phase(&ramp, 0.2);
        // A centred average leaves a ramp unchanged away from the ends (a causal one lags 0.1 s).
        for (t, x) in &s[20..480] {
            assert!((x - t).abs() < 1e-9, "{t}: {x}");
        }
    }

    #[test]
    fn edges_merge_ramps_and_keep_steps() {
        let cmd = series(
            |t| {
                if t < 1.0 {
                    0.0
                } else if t < 2.0 {
                    0.3 * (t - 1.0)
                } else {
                    0.3
                }
            },
            4.0,
        );
        let e = edges(&cmd, 1e-9);
        assert_eq!(e.len(), 1, "{e:?}");
        assert!((e[0].t_s - 2.0).abs() < 0.011 && e[0].from == 0.0 && (e[0].to - 0.3).abs() < 1e-9);
        assert!((e[0].start_s - 1.01).abs() < 0.011, "{e:?}");
        let cmd = series(|t| if t < 1.0 { 0.0 } else { 0.2 }, 3.0);
        let e = first_edge(&cmd).unwrap();
        assert!((e.t_s - 1.0).abs() < 1e-9 && e.to == 0.2);
    }

    #[test]
    fn first_order_step_figures() {
        // y = 0.2 (1 - exp(-(t - 1) / tau)): t90 = tau ln 10, no overshoot, small steady-state error.
        let tau = 0.5;
        let y = series(
            |t| {
                if t < 1.0 {
                    0.0
                } else {
                    0.2 * (1.0 - (-(t - 1.0) / tau).exp())
                }
            },
            12.0,
        );
        let (t90, os, ss) = step_figures(
            &y,
            Edge {
                t_s: 1.0,
                start_s: 1.0,
                from: 0.0,
                to: 0.2,
            },
            12.0,
        );
        assert!((t90 - tau * 10f64.ln()).abs() < 0.011, "{t90}");
        assert_eq!(os, 0.0);
        assert!(ss < 0.1, "{ss}");
        // 20 % overshoot, settling 5 % low.
        let y = series(
            |t| {
                if t < 1.0 {
                    0.0
                } else if t < 2.0 {
                    0.24
                } else {
                    0.19
                }
            },
            12.0,
        );
        let (_, os, ss) = step_figures(
            &y,
            Edge {
                t_s: 1.0,
                start_s: 1.0,
                from: 0.0,
                to: 0.2,
            },
            12.0,
        );
        assert!(
            (os - 20.0).abs() < 1e-9 && (ss - 5.0).abs() < 1e-9,
            "{os} {ss}"
        );
    }
}
