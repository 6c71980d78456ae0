//! The hand wrench from joint torques: a known force is recovered from the torques that hold it;
//! sensor noise and bias give the error the pseudo-inverse predicts; in closed loop (the Eq. 4
//! law on the truth plant) a force step is tracked.

// Joint-index loops mirror the equations.
#![allow(clippy::needless_range_loop)]

mod common;

use armdyn::{
    ArmModel, BaseMotion, DOF, ImpedanceInput, ImpedanceLaw, ImpedanceLawConfig, JointVector,
    Wrench, WrenchEstimator, WrenchEstimatorConfig,
};
use common::{Rng, State, arms, configured_impedance, nominal_of, rk4_step};
use nalgebra::{Matrix3, Vector3};

const G: f64 = 9.81;

fn hand_target() -> Vector3<f64> {
    Vector3::new(0.30, -0.25, 0.845)
}

/// The motor torque that holds `truth` still at q against gravity and `f_ext` ON the hand.
fn holding_torque(truth: &ArmModel, q: &JointVector, f_ext: &Vector3<f64>) -> JointVector {
    let k = truth.kinematics(q);
    let z = JointVector::zeros();
    truth
        .inverse_dynamics(&k, &z, &z, &BaseMotion::upright(G), &Wrench::force(*f_ext))
        .torque_nm
}

#[test]
fn a_known_hand_force_is_recovered_from_the_holding_torques() {
    let a = arms();
    let truth = &a.right;
    let mut rng = Rng::new(20);
    let (mut worst_exact, mut worst_raw, mut worst_tared) = (0.0f64, 0.0f64, 0.0f64);
    for arm_truth in [&a.right, &a.left] {
        let exact =
            WrenchEstimator::new(arm_truth.clone(), WrenchEstimatorConfig::default()).unwrap();
        let nominal =
            WrenchEstimator::new(nominal_of(arm_truth), WrenchEstimatorConfig::default()).unwrap();
        let mut poses = 0;
        while poses < 100 {
            let q = rng.joints_within_limits(arm_truth);
            // Away from singular configurations, where the damped pseudo-inverse is biased.
            let sigma_min = arm_truth
                .kinematics(&q)
                .tool_jacobian()
                .svd(false, false)
                .singular_values
                .min();
            if sigma_min < 0.03 {
                continue;
            }
            poses += 1;
            let f = Vector3::new(
                rng.range(-20.0, 20.0),
                rng.range(-20.0, 20.0),
                rng.range(-20.0, 20.0),
            );
            let z = JointVector::zeros();
            let base = BaseMotion::upright(G);
            let tau = holding_torque(arm_truth, &q, &f);
            // The estimate is the force the hand applies: -F_ext.
            let e = exact.estimate(&q, &z, None, &tau, &base).unwrap();
            worst_exact = worst_exact.max((e.hand.force_n + f).norm());
            let e = nominal.estimate(&q, &z, None, &tau, &base).unwrap();
            worst_raw = worst_raw.max((e.hand.force_n + f).norm());
            // Tared: the unloaded estimate at the same pose subtracted (what a robot does at rest).
            let tare = nominal
                .estimate(
                    &q,
                    &z,
                    None,
                    &holding_torque(arm_truth, &q, &Vector3::zeros()),
                    &base,
                )
                .unwrap();
            worst_tared = worst_tared.max((e.hand.force_n - tare.hand.force_n + f).norm());
        }
    }
    eprintln!(
        "static hand force (|F| <= 35 N), 200 poses with sigma_min(J) >= 0.03: error {worst_exact:.2e} N on the exact model; on the nominal (12.9 kg, CoM 5 mm off): {worst_raw:.2} N, {worst_tared:.3} N tared"
    );
    assert!(worst_exact < 0.25, "exact model: {worst_exact:.3e} N");
    assert!(
        worst_tared < 0.25,
        "tared nominal model: {worst_tared:.3} N"
    );
    assert!(
        worst_raw > worst_tared,
        "the nominal model's gravity error should show untared"
    );
    let _ = truth;
}

#[test]
fn sensor_noise_and_bias_give_the_predicted_error() {
    let a = arms();
    let truth = &a.right;
    let est = WrenchEstimator::new(truth.clone(), WrenchEstimatorConfig::default()).unwrap();
    let (q, _) = truth.inverse_kinematics_position(&hand_target(), &truth.mid_range(), 200);
    let f = Vector3::new(10.0, -5.0, 3.0);
    let tau = holding_torque(truth, &q, &f);
    // arm-7dof.md: noise about 0.05-0.1 N m, bias a few 0.01 N m.
    let sigma = 0.08;
    let bias = JointVector::from([0.03, -0.02, 0.04, -0.03, 0.02, -0.01, 0.03]);
    let p = est.pinv_transpose(&truth.kinematics(&q)).unwrap();
    let pf = p.fixed_rows::<3>(0).into_owned();
    let predicted_cov: Matrix3<f64> = pf * pf.transpose() * (sigma * sigma);
    // The mean error: the noise-free estimate's own (the pseudo-inverse's damping) plus P b.
    let z0 = JointVector::zeros();
    let clean = est
        .estimate(&q, &z0, None, &tau, &BaseMotion::upright(G))
        .unwrap()
        .hand
        .force_n
        + f;
    let predicted_bias = clean + pf * bias;
    let mut rng = Rng::new(21);
    let n = 20000;
    let (mut sum, mut sum2) = (Vector3::zeros(), Vector3::zeros());
    let window = 50; // the wrench service's moving average (0.1 s at 500 Hz)
    let mut ring: Vec<Vector3<f64>> = Vec::new();
    let mut sum2_ma = Vector3::zeros();
    let z = JointVector::zeros();
    for i in 0..n {
        let mut noisy = tau + bias;
        for j in 0..DOF {
            noisy[j] += sigma * rng.normal();
        }
        let e = est
            .estimate(&q, &z, None, &noisy, &BaseMotion::upright(G))
            .unwrap();
        let err = e.hand.force_n + f;
        sum += err;
        sum2 += err.component_mul(&err);
        ring.push(err);
        if i + 1 >= window {
            let ma: Vector3<f64> = ring[ring.len() - window..].iter().sum::<Vector3<f64>>()
                / window as f64
                - predicted_bias;
            sum2_ma += ma.component_mul(&ma);
        }
    }
    let mean = sum / n as f64;
    let std = (sum2 / n as f64 - mean.component_mul(&mean)).map(f64::sqrt);
    let std_pred = predicted_cov.diagonal().map(f64::sqrt);
    let std_ma = (sum2_ma / (n - window + 1) as f64).map(f64::sqrt);
    eprintln!(
        "sigma 0.08 N m + bias per joint: force error std {:.3?} N (predicted {:.3?}), mean {:.3?} N (predicted bias {:.3?}); after a 50-sample moving average std {:.3?} N",
        std.as_slice(),
        std_pred.as_slice(),
        mean.as_slice(),
        predicted_bias.as_slice(),
        std_ma.as_slice()
    );
    for i in 0..3 {
        assert!(
            (std[i] / std_pred[i] - 1.0).abs() < 0.05,
            "axis {i}: std {} vs {}",
            std[i],
            std_pred[i]
        );
        let se = std_pred[i] / (n as f64).sqrt();
        assert!(
            (mean[i] - predicted_bias[i]).abs() < 4.0 * se,
            "axis {i}: mean {} vs {}",
            mean[i],
            predicted_bias[i]
        );
        assert!(
            (std_ma[i] * (window as f64).sqrt() / std_pred[i] - 1.0).abs() < 0.2,
            "axis {i}: averaged std {}",
            std_ma[i]
        );
    }
}

#[test]
fn a_force_step_is_tracked_in_closed_loop() {
    let a = arms();
    let truth = &a.right;
    let (k, zeta) = configured_impedance();
    let (q0, _) = truth.inverse_kinematics_position(&hand_target(), &truth.mid_range(), 200);
    let nominal = nominal_of(truth);
    let law = ImpedanceLaw::new(
        nominal.clone(),
        ImpedanceLawConfig {
            stiffness_n_per_m: k,
            damping_ratio: [zeta; 3],
            posture_rad: Some(q0.into()),
            ..ImpedanceLawConfig::default()
        },
    )
    .unwrap();
    let est = WrenchEstimator::new(nominal, WrenchEstimatorConfig::default()).unwrap();
    let base = BaseMotion::upright(G);
    let (dt, every) = (1e-4, 20);
    let f_step = Vector3::new(8.0, -4.0, 6.0);
    let mut s = State {
        q: q0,
        qd: JointVector::zeros(),
    };
    let mut tau = JointVector::zeros();
    let mut qd_prev = s.qd;
    let mut tare = Vector3::zeros();
    let (mut sq_dyn, mut sq_qs, mut n_err) = (0.0, 0.0, 0);
    let mut steady = Vector3::zeros();
    let mut n_steady = 0;
    for step in 0..(5.0 / dt) as usize {
        let t = step as f64 * dt;
        let f_ext = if t >= 1.5 { f_step } else { Vector3::zeros() };
        if step % every == 0 {
            if step > 0 {
                let qdd = (s.qd - qd_prev) / (every as f64 * dt);
                let dyn_e = est
                    .estimate(&s.q, &s.qd, Some(&qdd), &tau, &base)
                    .unwrap()
                    .hand
                    .force_n;
                let qs_e = est
                    .estimate(&s.q, &s.qd, None, &tau, &base)
                    .unwrap()
                    .hand
                    .force_n;
                if (1.0..1.5).contains(&t) {
                    tare += dyn_e / 250.0;
                }
                if t >= 1.5 {
                    // The force held over the last tick is the one to recover.
                    let truth_f = -f_step;
                    sq_dyn += (dyn_e - tare - truth_f).norm_squared();
                    sq_qs += (qs_e - tare - truth_f).norm_squared();
                    n_err += 1;
                }
                if t >= 4.0 {
                    steady += dyn_e - tare;
                    n_steady += 1;
                }
            }
            qd_prev = s.qd;
            tau = law
                .torque(&ImpedanceInput::hold(s.q, s.qd, hand_target(), G))
                .unwrap()
                .torque_nm;
        }
        s = rk4_step(truth, &s, &tau, &base, &Wrench::force(f_ext), dt);
    }
    let rms_dyn = (sq_dyn / n_err as f64).sqrt();
    let rms_qs = (sq_qs / n_err as f64).sqrt();
    let bias = (steady / n_steady as f64 + f_step).norm();
    eprintln!(
        "closed loop, step of |F| {:.1} N at the hand, nominal != truth, tared at rest: raw per-tick error RMS {rms_dyn:.2} N with qdd by differences, {rms_qs:.2} N quasi-static; steady bias {bias:.3} N",
        f_step.norm()
    );
    assert!(bias < 1.0, "steady bias {bias:.3} N");
    assert!(
        rms_dyn < rms_qs,
        "the acceleration term does not help: {rms_dyn:.2} vs {rms_qs:.2}"
    );
}
