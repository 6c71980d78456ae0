//! The Eq. 4 law on its nominal model, against the truth model integrated here (no IPC): a known
//! constant force at the hand gives the displacement F/K, the step response has the configured
//! damping ratio, the posture task moves the redundant joint without moving the hand, joint limits
//! hold, and with M_d != Lambda the steady displacement is off unless F_ext is fed back (erratum 7).

// Joint-index loops mirror the equations.
#![allow(clippy::needless_range_loop)]

mod common;

use armdyn::{
    ArmModel, BaseMotion, DOF, ImpedanceInput, ImpedanceLaw, ImpedanceLawConfig, JointFriction,
    JointVector, Wrench, WrenchEstimator, WrenchEstimatorConfig,
};
use common::{State, arms, configured_impedance, fit_second_order, nominal_of, rk4_step};
use nalgebra::{Matrix3, SMatrix, Vector3};

/// Plant step (s): the file's Coulomb smoothing makes the wrist joint stiff (10 N m s/rad on
/// 5e-4 kg m^2): RK4 needs < 0.13 ms.
const DT: f64 = 1e-4;
/// Controller period: 500 Hz, torques held between ticks.
const CTRL_EVERY: usize = 20;
const G: f64 = 9.81;

/// Where the tests hold the right hand ({A}): forward, out and down from the shoulder.
fn hand_target() -> Vector3<f64> {
    Vector3::new(0.30, -0.25, 0.845)
}

fn start_pose(arm: &ArmModel) -> JointVector {
    let (q, err) = arm.inverse_kinematics_position(&hand_target(), &arm.mid_range(), 200);
    assert!(err < 1e-9, "IK: {err}");
    q
}

struct Run {
    t: Vec<f64>,
    hand: Vec<Vector3<f64>>,
    q: Vec<JointVector>,
    saturated_ticks: usize,
    max_abs_tau_over_effort: f64,
}

/// Runs the closed loop for `seconds`: the truth plant (`truth`, its own friction) with the
/// force `force(t)` ON the hand, `law` at 500 Hz on the measured (exact) joint state. With an
/// estimator, the law gets its F_ext estimate (from the commanded torques as the sensed ones).
fn run(
    truth: &ArmModel,
    law: &ImpedanceLaw,
    estimator: Option<&WrenchEstimator>,
    q0: JointVector,
    target: Vector3<f64>,
    seconds: f64,
    force: impl Fn(f64) -> Vector3<f64>,
) -> Run {
    let base = BaseMotion::upright(G);
    let mut s = State {
        q: q0,
        qd: JointVector::zeros(),
    };
    let mut tau = JointVector::zeros();
    let mut out = Run {
        t: vec![],
        hand: vec![],
        q: vec![],
        saturated_ticks: 0,
        max_abs_tau_over_effort: 0.0,
    };
    let mut f_hat = None;
    let mut qd_prev = s.qd;
    let steps = (seconds / DT).round() as usize;
    for step in 0..steps {
        let t = step as f64 * DT;
        if step % CTRL_EVERY == 0 {
            if let Some(est) = estimator
                && step > 0
            {
                // The sensed torque is the one held over the last tick; the joint acceleration
                // over it by differences of the encoder velocities.
                let qdd = (s.qd - qd_prev) / (CTRL_EVERY as f64 * DT);
                let e = est
                    .estimate(&s.q, &s.qd, Some(&qdd), &tau, &base)
                    .expect("estimate");
                // The estimate is the force the hand applies; F_ext is its opposite.
                f_hat = Some(-e.hand.force_n);
            }
            qd_prev = s.qd;
            let mut inp = ImpedanceInput::hold(s.q, s.qd, target, G);
            inp.external_force_on_hand_n = f_hat;
            let o = law.torque(&inp).expect("the law runs");
            tau = o.torque_nm;
            if o.saturated.iter().any(|x| *x) {
                out.saturated_ticks += 1;
            }
            for i in 0..DOF {
                out.max_abs_tau_over_effort = out
                    .max_abs_tau_over_effort
                    .max(tau[i].abs() / truth.limits.effort_nm[i]);
            }
            out.t.push(t);
            out.hand.push(truth.kinematics(&s.q).tool_pos_m);
            out.q.push(s.q);
        }
        s = rk4_step(truth, &s, &tau, &base, &Wrench::force(force(t)), DT);
    }
    out
}

fn mean_over(run: &Run, from_s: f64, to_s: f64) -> Vector3<f64> {
    let v: Vec<_> = run
        .t
        .iter()
        .zip(&run.hand)
        .filter(|(t, _)| **t >= from_s && **t < to_s)
        .map(|(_, h)| *h)
        .collect();
    v.iter().sum::<Vector3<f64>>() / v.len() as f64
}

fn law_for(nominal: ArmModel, k: [f64; 3], zeta: f64, posture: JointVector) -> ImpedanceLaw {
    law_with(nominal, k, zeta, posture, None)
}

fn law_with(
    nominal: ArmModel,
    k: [f64; 3],
    zeta: f64,
    posture: JointVector,
    desired_inertia_kg: Option<[f64; 3]>,
) -> ImpedanceLaw {
    let cfg = ImpedanceLawConfig {
        stiffness_n_per_m: k,
        damping_ratio: [zeta; 3],
        desired_inertia_kg,
        posture_rad: Some(posture.into()),
        ..ImpedanceLawConfig::default()
    };
    ImpedanceLaw::new(nominal, cfg).unwrap()
}

const T_STEP: f64 = 1.5;

/// A step of `f` ON the hand at T_STEP after settling: the run, the settled position before the
/// step and the steady displacement (mean over the last second of 6 s).
fn step(
    truth: &ArmModel,
    law: &ImpedanceLaw,
    estimator: Option<&WrenchEstimator>,
    f: Vector3<f64>,
) -> (Run, Vector3<f64>, Vector3<f64>) {
    let q0 = start_pose(truth);
    let r = run(truth, law, estimator, q0, hand_target(), 6.0, |t| {
        if t >= T_STEP { f } else { Vector3::zeros() }
    });
    assert_eq!(r.saturated_ticks, 0, "torques saturated");
    let x0 = mean_over(&r, 1.0, T_STEP);
    let d = mean_over(&r, 5.0, 6.0) - x0;
    (r, x0, d)
}

/// zeta and wn fitted to the response `coord(hand - x0)` over 2 s after the step, normalised by
/// its final value.
fn fit_step(
    r: &Run,
    x0: Vector3<f64>,
    coord: impl Fn(Vector3<f64>) -> f64,
    final_value: f64,
) -> (f64, f64, f64) {
    let (mut ts, mut ys) = (vec![], vec![]);
    for (t, h) in r.t.iter().zip(&r.hand) {
        if *t >= T_STEP && *t < T_STEP + 2.0 {
            ts.push(t - T_STEP);
            ys.push(coord(h - x0) / final_value);
        }
    }
    fit_second_order(&ts, &ys)
}

fn nominals(truth: &ArmModel) -> [(&'static str, ArmModel); 2] {
    [
        ("nominal = truth", truth.clone()),
        ("nominal != truth", nominal_of(truth)),
    ]
}

#[test]
fn a_constant_hand_force_gives_f_over_k() {
    let a = arms();
    let (k, zeta) = configured_impedance();
    let truth = &a.right;
    let q0 = start_pose(truth);
    for (name, nominal) in nominals(truth) {
        let law = law_for(nominal, k, zeta, q0);
        for (axis, force) in [(0usize, 8.0), (1, -8.0), (2, 10.0)] {
            let mut f = Vector3::zeros();
            f[axis] = force;
            let (_, _, d) = step(truth, &law, None, f);
            let ratio = d[axis] / (force / k[axis]);
            let off = (0..3)
                .filter(|i| *i != axis)
                .map(|i| d[i].abs())
                .fold(0.0, f64::max)
                / d[axis].abs();
            eprintln!(
                "{name}: {force:+} N along {}: steady displacement / (F/K) = {ratio:.3}, off-axis {:.2} % of it",
                ["x", "y", "z"][axis],
                off * 100.0
            );
            assert!(
                (ratio - 1.0).abs() <= 0.10,
                "{name}, axis {axis}: F/K ratio {ratio:.3}"
            );
            assert!(off < 0.10, "{name}, axis {axis}: off-axis {off:.3}");
        }
    }
}

/// The three modes of Lambda_v e_dd + K e = 0 at the start pose, slowest first: (designed wn,
/// mode shape phi, Lambda_v). A force along Lambda_v phi excites only that mode.
fn modes(
    law: &ImpedanceLaw,
    q0: JointVector,
    k: [f64; 3],
) -> (Vec<(f64, Vector3<f64>)>, Matrix3<f64>) {
    let lv = law
        .torque(&ImpedanceInput::hold(
            q0,
            JointVector::zeros(),
            hand_target(),
            G,
        ))
        .unwrap()
        .lambda_translational_kg;
    let e = lv.symmetric_eigen();
    let isq = e.eigenvectors
        * Matrix3::from_diagonal(&e.eigenvalues.map(|x| 1.0 / x.sqrt()))
        * e.eigenvectors.transpose();
    let m = (isq * Matrix3::from_diagonal(&Vector3::from(k)) * isq).symmetric_eigen();
    let mut out: Vec<_> = (0..3)
        .map(|i| (m.eigenvalues[i].sqrt(), isq * m.eigenvectors.column(i)))
        .collect();
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    (out, lv)
}

/// Fitted (zeta, wn, rms) of each mode's response to an 8 N step along Lambda_v phi.
fn modal_damping(
    truth: &ArmModel,
    law: &ImpedanceLaw,
    name: &str,
    zeta: f64,
) -> Vec<(f64, f64, f64)> {
    let (k, _) = configured_impedance();
    let q0 = start_pose(truth);
    let (ms, lv) = modes(law, q0, k);
    ms.iter()
        .enumerate()
        .map(|(i, (w_design, phi))| {
            let (r, x0, d) = step(truth, law, None, (lv * phi).normalize() * 8.0);
            let coord = |x: Vector3<f64>| phi.dot(&(lv * x)) / phi.dot(&(lv * phi));
            let (z, wn, rms) = fit_step(&r, x0, coord, coord(d));
            eprintln!(
                "{name}: mode {i} (designed wn {w_design:.1} rad/s): fitted zeta {z:.3} (configured {zeta}), wn {wn:.1} rad/s, fit rms {rms:.4}"
            );
            (z, wn, rms)
        })
        .collect()
}

#[test]
fn each_closed_loop_mode_has_the_configured_damping_ratio() {
    let a = arms();
    let (k, zeta) = configured_impedance();
    let q0 = start_pose(&a.right);
    // The law on its own model without friction: every mode as designed.
    let mut frictionless = a.right.clone();
    frictionless.friction = JointFriction::none();
    let law = law_for(frictionless.clone(), k, zeta, q0);
    for (i, (z, _, rms)) in
        modal_damping(&frictionless, &law, "frictionless, nominal = truth", zeta)
            .into_iter()
            .enumerate()
    {
        assert!(
            (z - zeta).abs() <= 0.10,
            "frictionless mode {i}: zeta {z:.3} vs {zeta}"
        );
        assert!(
            rms < 0.01,
            "frictionless mode {i}: not a second-order response (rms {rms:.3})"
        );
    }
    // With the file's friction, compensated exactly at 500 Hz: the dominant (slowest) mode as
    // designed; the two fast ones, which move the light wrist, are slowed by the held friction
    // compensation (see the control module's docs) and only reported.
    let truth = &a.right;
    let law = law_for(truth.clone(), k, zeta, q0);
    let m = modal_damping(truth, &law, "file's friction, nominal = truth", zeta);
    assert!(
        (m[0].0 - zeta).abs() <= 0.10,
        "dominant mode: zeta {:.3} vs {zeta}",
        m[0].0
    );
    // With the nominal model of the tests (12.9 kg, friction 30 % low), the residual Coulomb
    // friction overdamps the dominant mode: never less damped than configured.
    let law = law_for(nominal_of(truth), k, zeta, q0);
    let m = modal_damping(truth, &law, "file's friction, nominal != truth", zeta);
    assert!(
        m[0].0 >= zeta - 0.10,
        "dominant mode underdamped: zeta {:.3}",
        m[0].0
    );
    // For the record: a force along x excites all three modes; one second-order fit of that
    // mixture is not a damping ratio.
    let law = law_for(frictionless.clone(), k, zeta, q0);
    let (r, x0, d) = step(&frictionless, &law, None, Vector3::new(8.0, 0.0, 0.0));
    let (z, wn, rms) = fit_step(&r, x0, |x| x.x, d.x);
    eprintln!(
        "frictionless: 8 N along x, one-mode fit of the mixed response: zeta {z:.3}, wn {wn:.1} rad/s, rms {rms:.4}"
    );
}

/// M_d != Lambda with F_ext from the joint torques (erratum 7's general form): each axis its own
/// second-order system on the frictionless arm. With the file's friction the estimate carries the
/// friction residual and its lag into the loop (reported, not asserted: M_d = Lambda is the
/// default).
#[test]
fn with_a_desired_inertia_and_the_force_estimate_each_axis_is_eq_3() {
    let a = arms();
    let (k, zeta) = configured_impedance();
    let truth = &a.right;
    let q0 = start_pose(truth);
    let md = [4.0, 4.0, 4.0];
    let mut frictionless = truth.clone();
    frictionless.friction = JointFriction::none();
    for (name, truth, nominal) in [
        (
            "frictionless, nominal = truth",
            &frictionless,
            frictionless.clone(),
        ),
        ("file's friction, nominal = truth", truth, truth.clone()),
    ] {
        let law = law_with(nominal.clone(), k, zeta, q0, Some(md));
        let estimator = WrenchEstimator::new(nominal, WrenchEstimatorConfig::default()).unwrap();
        for (axis, force) in [(0usize, 8.0), (1, -8.0), (2, 10.0)] {
            let mut f = Vector3::zeros();
            f[axis] = force;
            let (r, x0, d) = step(truth, &law, Some(&estimator), f);
            let ratio = d[axis] / (force / k[axis]);
            let (z, wn, rms) = fit_step(&r, x0, |x| x[axis], d[axis]);
            eprintln!(
                "{name}, M_d = 4 kg with F_ext from joint torques: {force:+} N along {}: displacement / (F/K) = {ratio:.3}, fitted zeta {z:.3} (configured {zeta}), wn {wn:.1} rad/s (designed {:.1}), rms {rms:.4}",
                ["x", "y", "z"][axis],
                (k[axis] / md[axis]).sqrt()
            );
            if truth.friction == JointFriction::none() {
                // The estimate lags a tick (qdd by differences): zeta within 0.2, not 0.1.
                assert!(
                    (ratio - 1.0).abs() <= 0.10,
                    "{name}, axis {axis}: F/K ratio {ratio:.3}"
                );
                assert!(
                    (z - zeta).abs() <= 0.20,
                    "{name}, axis {axis}: zeta {z:.3} vs {zeta}"
                );
                assert!(rms < 0.02, "{name}, axis {axis}: rms {rms:.3}");
            }
        }
    }
}

/// Unit vector of J's null space (right singular vector of its smallest singular value).
fn null_direction(arm: &ArmModel, q: &JointVector) -> JointVector {
    let j = arm.kinematics(q).tool_jacobian();
    let jtj: SMatrix<f64, DOF, DOF> = j.transpose() * j;
    let e = jtj.symmetric_eigen();
    let i = e.eigenvalues.imin();
    e.eigenvectors.column(i).into_owned()
}

#[test]
fn the_posture_task_moves_the_redundant_joint_without_moving_the_hand() {
    let a = arms();
    let truth = &a.right;
    let (k, zeta) = configured_impedance();
    let q0 = start_pose(truth);
    let n = null_direction(truth, &q0);
    let posture = q0 + n * 0.3;
    assert!(truth.check_limits(&posture).is_ok());
    for (name, nominal) in [
        ("nominal = truth", truth.clone()),
        ("nominal != truth", nominal_of(truth)),
    ] {
        let law = law_for(nominal, k, zeta, posture);
        let r = run(truth, &law, None, q0, hand_target(), 4.0, |_| {
            Vector3::zeros()
        });
        let swivel = |q: &JointVector| (q - q0).dot(&n);
        let final_swivel = swivel(r.q.last().unwrap());
        let hand_dev = r
            .hand
            .iter()
            .map(|h| (h - hand_target()).norm())
            .fold(0.0, f64::max);
        // The hand's deviation from the posture's motion alone: compared with a run whose posture
        // target is where the arm starts.
        let still = run(
            truth,
            &law_for(nominal_of(truth), k, zeta, q0),
            None,
            q0,
            hand_target(),
            4.0,
            |_| Vector3::zeros(),
        );
        let still_dev = still
            .hand
            .iter()
            .map(|h| (h - hand_target()).norm())
            .fold(0.0, f64::max);
        eprintln!(
            "{name}: null-space motion {final_swivel:.3} rad of 0.300 towards the posture; hand moved at most {:.2} mm (held posture: {:.2} mm)",
            hand_dev * 1e3,
            still_dev * 1e3
        );
        // It settles: the null-space motion over the last second.
        let n_ticks = r.q.len();
        let last_second = (swivel(&r.q[n_ticks - 1]) - swivel(&r.q[n_ticks - 500])).abs();
        eprintln!("{name}: null-space motion over the last second {last_second:.4} rad");
        assert!(last_second < 0.01, "{name}: the redundant joint drifts");
        if name == "nominal = truth" {
            assert!(
                final_swivel > 0.28,
                "{name}: the redundant joint did not follow the posture: {final_swivel:.3}"
            );
            assert!(hand_dev < 1.5e-3, "{name}: the hand moved {hand_dev:.4} m");
        } else {
            // The residual friction and gravity of the mismatched model hold the elbow short of
            // its posture target.
            assert!(
                final_swivel > 0.1,
                "{name}: the redundant joint did not follow the posture: {final_swivel:.3}"
            );
            assert!(hand_dev < 3e-3, "{name}: the hand moved {hand_dev:.4} m");
        }
    }
}

#[test]
fn joint_limits_hold_against_a_target_beyond_them() {
    let a = arms();
    let truth = &a.right;
    let (k, zeta) = configured_impedance();
    let q0 = start_pose(truth);
    // A target across the body: the arm would have to adduct past JRA2's lower limit (0 rad).
    let target = Vector3::new(0.30, 0.05, 0.845);
    let worst = |law: &ImpedanceLaw| {
        let r = run(truth, law, None, q0, target, 4.0, |_| Vector3::zeros());
        let mut worst = 0.0f64;
        for q in &r.q {
            for i in 0..DOF {
                worst = worst
                    .max(truth.limits.lower_rad[i] - q[i])
                    .max(q[i] - truth.limits.upper_rad[i]);
            }
        }
        (worst, r.max_abs_tau_over_effort)
    };
    let with = law_for(nominal_of(truth), k, zeta, q0);
    let mut cfg = with.config().clone();
    cfg.limit_frequency_radps = 0.0;
    let without = ImpedanceLaw::new(nominal_of(truth), cfg).unwrap();
    let (over_with, tau_with) = worst(&with);
    let (over_without, _) = worst(&without);
    eprintln!(
        "target across the body: worst excursion past a limit {:.3} rad with the limit task, {:.3} rad without; largest |tau|/effort {tau_with:.2}",
        over_with.max(0.0),
        over_without.max(0.0)
    );
    assert!(
        over_without > 0.05,
        "the target does not challenge the limits ({over_without:.3} rad)"
    );
    assert!(
        over_with < 0.01,
        "a joint left its range by {over_with:.3} rad"
    );
    assert!(tau_with <= 1.0 + 1e-12, "torque beyond its effort limit");
}

#[test]
fn with_md_not_lambda_and_no_force_estimate_the_displacement_is_off_erratum_7() {
    let a = arms();
    let (k, zeta) = configured_impedance();
    let mut truth = a.right.clone();
    truth.friction = JointFriction::none();
    let q0 = start_pose(&truth);
    let law = law_with(truth.clone(), k, zeta, q0, Some([4.0, 4.0, 4.0]));
    let f = Vector3::new(2.0, 0.0, 0.0);
    let (r, _, d) = step(&truth, &law, None, f);
    // Steady state without F_ext: K e = M_d Lambda_v^-1 F, Lambda_v where the arm came to rest.
    let q_end = *r.q.last().unwrap();
    let lambda_v = law
        .torque(&ImpedanceInput::hold(
            q_end,
            JointVector::zeros(),
            hand_target(),
            G,
        ))
        .unwrap()
        .lambda_translational_kg;
    let predicted = Matrix3::from_diagonal(&Vector3::from(k))
        .try_inverse()
        .unwrap()
        * (4.0 * lambda_v.try_inverse().unwrap() * f);
    let ratio = d.x / (f.x / k[0]);
    eprintln!(
        "M_d = 4 kg, no F_ext, 2 N along x: displacement {:.2?} mm, predicted K^-1 M_d Lambda_v^-1 F = {:.2?} mm; along x {ratio:.2} x F/K",
        (d * 1e3).as_slice(),
        (predicted * 1e3).as_slice()
    );
    assert!(
        (d - predicted).norm() < 0.05 * predicted.norm(),
        "not the erratum's steady state"
    );
    assert!(
        (ratio - 1.0).abs() > 0.5,
        "M_d too close to Lambda_v to show the erratum"
    );
}

#[test]
fn bad_inputs_and_configs_are_refused_by_name() {
    let a = arms();
    let law = ImpedanceLaw::new(a.right.clone(), ImpedanceLawConfig::default()).unwrap();
    let q = a.right.mid_range();
    let mut inp = ImpedanceInput::hold(q, JointVector::zeros(), hand_target(), G);
    inp.qd_radps[3] = f64::NAN;
    assert_eq!(
        law.torque(&inp).unwrap_err().to_string(),
        "impedance law: qd_radps is not finite"
    );
    let mut inp = ImpedanceInput::hold(q, JointVector::zeros(), hand_target(), G);
    inp.target_pos_m.y = f64::INFINITY;
    assert!(law.torque(&inp).unwrap_err().to_string().contains("target"));
    let cfg = ImpedanceLawConfig {
        damping_ratio: [0.8, -0.1, 0.8],
        ..ImpedanceLawConfig::default()
    };
    assert!(
        ImpedanceLaw::new(a.right.clone(), cfg)
            .unwrap_err()
            .to_string()
            .contains("damping_ratio")
    );
    let mut p = [0.0; DOF];
    p[3] = 3.0;
    let cfg = ImpedanceLawConfig {
        posture_rad: Some(p),
        ..ImpedanceLawConfig::default()
    };
    let e = ImpedanceLaw::new(a.right.clone(), cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("posture_rad") && e.contains("joint 3"), "{e}");
}

/// The damping floor (`damping_inertia_floor_kg`): along each eigen-direction of Lambda_v the
/// damper is 2 zeta sqrt(K max(lambda_i, floor)) (isotropic K), so the arm's heavy direction keeps
/// the configured zeta and only its light ones (0.15 and 0.55 kg here) are damped as a 4 kg mass.
#[test]
fn the_damping_floor_raises_only_the_light_directions() {
    let a = arms();
    let arm = &a.right;
    let q = start_pose(arm);
    let k = 400.0;
    let zeta = 0.8;
    let floor = 4.0;
    let law = |floor_kg: f64| {
        let cfg = ImpedanceLawConfig {
            stiffness_n_per_m: [k; 3],
            damping_ratio: [zeta; 3],
            damping_inertia_floor_kg: floor_kg,
            ..ImpedanceLawConfig::default()
        };
        ImpedanceLaw::new(arm.clone(), cfg).unwrap()
    };
    let (plain, floored) = (law(0.0), law(floor));
    let kin = arm.kinematics(&q);
    let jv: SMatrix<f64, 3, DOF> = kin.tool_jacobian().fixed_rows::<3>(0).into_owned();
    let at_rest = ImpedanceInput::hold(q, JointVector::zeros(), kin.tool_pos_m, G);
    let lambda_v = plain.torque(&at_rest).unwrap().lambda_translational_kg;
    let eig = nalgebra::SymmetricEigen::new(lambda_v);
    let (mut light, mut heavy) = (0, 0);
    for i in 0..3 {
        let u: Vector3<f64> = eig.eigenvectors.column(i).into_owned();
        let lam = eig.eigenvalues[i];
        // Joint rates that move the hand at 1 cm/s along u (target held at the hand: e = 0).
        let qd = jv.transpose() * (jv * jv.transpose()).try_inverse().unwrap() * (u * 0.01);
        let inp = ImpedanceInput {
            qd_radps: qd,
            ..at_rest
        };
        let f_plain = plain.torque(&inp).unwrap().impedance_force_n.dot(&u);
        let f_floor = floored.torque(&inp).unwrap().impedance_force_n.dot(&u);
        let want = |m: f64| -2.0 * zeta * (k * m).sqrt() * 0.01;
        assert!(
            (f_plain - want(lam)).abs() < 1e-6 * (1.0 + f_plain.abs()),
            "{f_plain} vs {}",
            want(lam)
        );
        assert!(
            (f_floor - want(lam.max(floor))).abs() < 1e-6 * (1.0 + f_floor.abs()),
            "lambda {lam:.3} kg: {f_floor} vs {}",
            want(lam.max(floor))
        );
        if lam < floor {
            light += 1;
            assert!(
                f_floor.abs() > f_plain.abs() * 1.5,
                "lambda {lam:.3}: {f_floor} vs {f_plain}"
            );
        } else {
            heavy += 1;
        }
    }
    assert!(
        light >= 1 && heavy >= 1,
        "the pose has light {light} and heavy {heavy} directions"
    );
}

/// A per-axis damping ratio scales only its own axis's damping: D = Z^1/2 D_0 Z^1/2, so for a
/// velocity error along y the y force scales by zeta_y / zeta_0 and the coupling into x by the
/// square root of it (the design inertia is not diagonal in the impedance frame); with M_d given,
/// each axis is 2 zeta_i sqrt(k_i m_i) exactly.
#[test]
fn a_lateral_damping_ratio_scales_the_lateral_damping_only() {
    let a = arms();
    let q0 = start_pose(&a.right);
    let x = a.right.kinematics(&q0).tool_pos_m;
    let mut inp = ImpedanceInput::hold(q0, JointVector::zeros(), x, 9.81);
    inp.target_vel_mps = Vector3::new(0.0, 0.1, 0.0); // the hand lags its target along y
    let force = |zeta: [f64; 3], md: Option<[f64; 3]>| {
        let cfg = ImpedanceLawConfig {
            damping_ratio: zeta,
            desired_inertia_kg: md,
            posture_rad: Some(q0.into()),
            damping_inertia_floor_kg: 4.0,
            ..ImpedanceLawConfig::default()
        };
        let law = ImpedanceLaw::new(a.right.clone(), cfg).unwrap();
        law.torque(&inp).unwrap().impedance_force_n
    };
    let (uniform, lateral) = (force([0.8; 3], None), force([0.8, 1.2, 0.8], None));
    assert!(uniform.y > 1.0, "{uniform}");
    assert!(
        (lateral.y / uniform.y - 1.5).abs() < 1e-9,
        "{lateral} vs {uniform}"
    );
    assert!(
        (lateral.x - uniform.x * 1.5f64.sqrt()).abs() < 1e-9,
        "{lateral} vs {uniform}"
    );
    assert!((lateral.z - uniform.z * 1.5f64.sqrt()).abs() < 1e-9);
    let f = force([0.8, 1.2, 0.8], Some([4.0; 3]));
    assert!(
        (f.y - 2.0 * 1.2 * (400.0f64 * 4.0).sqrt() * 0.1).abs() < 1e-9,
        "{f}"
    );
    assert!(f.x.abs() < 1e-12 && f.z.abs() < 1e-12, "{f}");
}

/// A body that accelerates (the base of {A} at 1.5 m/s^2 forward and turning at 1 rad/s^2 about
/// its y axis, as at the start of a push): the law told the base's accelerations holds the hand
/// on its target; told only its rates (a base at constant rates), the arm's own inertia pulls the
/// hand off by about Lambda a / K.
#[test]
fn the_base_acceleration_in_the_model_keeps_the_hand_on_target() {
    let a = arms();
    let (k, zeta) = configured_impedance();
    let truth = &a.right;
    let q0 = start_pose(truth);
    let mut base = BaseMotion::upright(G);
    base.linear_acceleration_mps2 = Vector3::new(1.5, 0.0, 0.0);
    base.angular_acceleration_radps2 = Vector3::new(0.0, 1.0, 0.0);
    let offset = |told: &BaseMotion, nominal: ArmModel| {
        let law = law_for(nominal, k, zeta, q0);
        let mut s = State {
            q: q0,
            qd: JointVector::zeros(),
        };
        let mut tau = JointVector::zeros();
        let steps = (2.0 / DT).round() as usize;
        let mut sum = Vector3::zeros();
        let mut n = 0;
        for step in 0..steps {
            if step % CTRL_EVERY == 0 {
                let mut inp = ImpedanceInput::hold(s.q, s.qd, hand_target(), G);
                inp.base = *told;
                tau = law.torque(&inp).expect("the law runs").torque_nm;
                if step as f64 * DT >= 1.5 {
                    sum += truth.kinematics(&s.q).tool_pos_m - hand_target();
                    n += 1;
                }
            }
            s = rk4_step(truth, &s, &tau, &base, &Wrench::ZERO, DT);
        }
        (sum / n as f64).norm()
    };
    for (name, nominal) in nominals(truth) {
        let told = offset(&base, nominal.clone());
        let untold = offset(&BaseMotion::upright(G), nominal);
        eprintln!(
            "{name}: steady hand offset {:.2} mm told the base's accelerations, {:.2} mm not",
            told * 1e3,
            untold * 1e3
        );
        assert!(untold > 3e-3, "{name}: untold {untold}");
        assert!(
            told < 0.3 * untold,
            "{name}: told {told} vs untold {untold}"
        );
    }
}
