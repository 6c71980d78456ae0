//! Dynamics: the mass matrix (CRBA) against RNEA and the kinetic energy, SPD over random
//! configurations; energy conservation of the free arm; inverse against forward dynamics; gravity
//! against the static moments of the link masses; the base reaction and the moving-base joint
//! torques against the momentum change of the links (all computed independently of RNEA).

// Joint-index loops mirror the equations.
#![allow(clippy::needless_range_loop)]

mod common;

use armdyn::{
    ArmModel, BaseMotion, DOF, JointFriction, JointVector, Kinematics, TaskVector, Wrench,
};
use common::{Rng, State, arms, rk4_step};
use nalgebra::{Matrix3, Rotation3, Vector3};

const G: Vector3<f64> = Vector3::new(0.0, 0.0, -9.81);

#[test]
fn mass_matrix_is_spd_and_agrees_with_rnea_and_the_kinetic_energy() {
    let a = arms();
    let mut rng = Rng::new(10);
    let (mut worst_rnea, mut worst_ke, mut min_eig) = (0.0f64, 0.0f64, f64::INFINITY);
    for arm in [&a.right, &a.left] {
        for _ in 0..200 {
            let q = rng.joints_within_limits(arm);
            let k = arm.kinematics(&q);
            let m = arm.mass_matrix(&k);
            assert!((m - m.transpose()).norm() == 0.0, "M not symmetric");
            // Column i of M: RNEA with qdd = e_i, no velocity, no gravity (independent of CRBA).
            for i in 0..DOF {
                let mut e = JointVector::zeros();
                e[i] = 1.0;
                let col = arm
                    .inverse_dynamics(
                        &k,
                        &JointVector::zeros(),
                        &e,
                        &BaseMotion::free(),
                        &Wrench::ZERO,
                    )
                    .torque_nm;
                worst_rnea = worst_rnea.max((col - m.column(i)).norm());
            }
            let qd = rng.joint_vector(1.0);
            let t_m = 0.5 * qd.dot(&(m * qd));
            let t_bodies = arm.kinetic_energy(&k, &qd);
            worst_ke = worst_ke.max((t_m - t_bodies).abs() / t_bodies);
            let eig = m.symmetric_eigenvalues().min();
            min_eig = min_eig.min(eig);
            assert!(m.cholesky().is_some(), "M not positive definite at {q:?}");
        }
    }
    eprintln!(
        "M over 400 configurations: |CRBA - RNEA columns| <= {worst_rnea:.2e}, kinetic energy rel. error <= {worst_ke:.2e}, smallest eigenvalue {min_eig:.2e} kg m^2"
    );
    assert!(worst_rnea < 1e-12);
    assert!(worst_ke < 1e-12);
    assert!(min_eig > 0.0);
}

/// Integrates the free arm (zero torque, no friction) and returns the largest |E - E0| over the
/// largest kinetic energy seen.
fn energy_drift(arm: &ArmModel, gravity: Vector3<f64>, seconds: f64, dt: f64) -> (f64, f64) {
    let mut free = arm.clone();
    free.friction = JointFriction::none();
    let base = BaseMotion::at_rest(gravity);
    let mut s = State {
        q: free.mid_range(),
        qd: JointVector::from([0.8, -0.6, 0.9, 0.7, -1.0, 0.8, -0.9]),
    };
    let energy = |s: &State| {
        let k = free.kinematics(&s.q);
        (
            free.kinetic_energy(&k, &s.qd),
            free.potential_energy(&k, &gravity),
        )
    };
    let (t0, v0) = energy(&s);
    let e0 = t0 + v0;
    let (mut drift, mut t_max) = (0.0f64, t0);
    let steps = (seconds / dt).round() as usize;
    for _ in 0..steps {
        s = rk4_step(&free, &s, &JointVector::zeros(), &base, &Wrench::ZERO, dt);
        let (t, v) = energy(&s);
        drift = drift.max((t + v - e0).abs());
        t_max = t_max.max(t);
    }
    (drift / t_max, t_max)
}

#[test]
fn the_free_arm_conserves_energy() {
    let a = arms();
    let (no_g, t1) = energy_drift(&a.right, Vector3::zeros(), 3.0, 2e-4);
    let (with_g, t2) = energy_drift(&a.right, G, 3.0, 2e-4);
    eprintln!(
        "free right arm, 3 s, RK4 at 0.2 ms, no friction: energy drift / max kinetic energy = {no_g:.2e} without gravity (T up to {t1:.2} J), {with_g:.2e} with gravity (T up to {t2:.2} J)"
    );
    assert!(t1 > 0.05 && t2 > 0.5, "the test motions hardly move");
    assert!(no_g < 1e-6, "kinetic energy drifts by {no_g:.3e}");
    assert!(with_g < 1e-6, "total energy drifts by {with_g:.3e}");
    // The integration is not trivially exact: at a coarse step the drift grows (so the check
    // above measures the dynamics, not a tautology).
    let (coarse, _) = energy_drift(&a.right, G, 3.0, 5e-3);
    assert!(
        coarse > 10.0 * with_g,
        "coarse {coarse:.3e} vs fine {with_g:.3e}"
    );
}

#[test]
fn friction_dissipates_and_opposes_the_motion() {
    let a = arms();
    let arm = &a.right;
    let qd = JointVector::from([0.5, -0.5, 1e-3, -1e-3, 0.0, 2.0, -2.0]);
    let f = arm.friction_torque(&qd);
    for i in 0..DOF {
        assert!(
            f[i] * qd[i] >= 0.0,
            "joint {i}: friction {} at qd {}",
            f[i],
            qd[i]
        );
    }
    assert_eq!(f[4], 0.0);
    // 0.7 N m s/rad viscous + 0.5 N m Coulomb (the file's): at 2 rad/s, 1.4 + 0.5 tanh(40).
    assert!((f[5] - (1.4 + 0.5 * (2.0f64 / 0.05).tanh())).abs() < 1e-12);
    let base = BaseMotion::upright(9.81);
    let mut s = State {
        q: arm.mid_range(),
        qd: JointVector::from_element(0.5),
    };
    let e = |s: &State| {
        let k = arm.kinematics(&s.q);
        arm.kinetic_energy(&k, &s.qd) + arm.potential_energy(&k, &G)
    };
    let mut last = e(&s);
    for _ in 0..2000 {
        s = rk4_step(arm, &s, &JointVector::zeros(), &base, &Wrench::ZERO, 2e-4);
        let now = e(&s);
        assert!(now <= last + 1e-9, "energy rose from {last} to {now}");
        last = now;
    }
}

#[test]
fn inverse_and_forward_dynamics_round_trip() {
    let a = arms();
    let mut rng = Rng::new(11);
    let mut worst = 0.0f64;
    for arm in [&a.right, &a.left] {
        for _ in 0..200 {
            let q = rng.joints_within_limits(arm);
            let qd = rng.joint_vector(1.0);
            let tau = rng.joint_vector(20.0);
            let base = BaseMotion {
                angular_velocity_radps: Vector3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                ),
                angular_acceleration_radps2: Vector3::new(
                    rng.range(-5.0, 5.0),
                    rng.range(-5.0, 5.0),
                    rng.range(-5.0, 5.0),
                ),
                linear_acceleration_mps2: Vector3::new(
                    rng.range(-3.0, 3.0),
                    rng.range(-3.0, 3.0),
                    rng.range(-3.0, 3.0),
                ),
                gravity_mps2: Rotation3::from_euler_angles(
                    rng.range(-0.3, 0.3),
                    rng.range(-0.3, 0.3),
                    0.0,
                ) * G,
            };
            let ext = Wrench {
                force_n: Vector3::new(
                    rng.range(-30.0, 30.0),
                    rng.range(-30.0, 30.0),
                    rng.range(-30.0, 30.0),
                ),
                moment_nm: Vector3::new(
                    rng.range(-2.0, 2.0),
                    rng.range(-2.0, 2.0),
                    rng.range(-2.0, 2.0),
                ),
            };
            let k = arm.kinematics(&q);
            let fd = arm.forward_dynamics(&k, &qd, &tau, &base, &ext).unwrap();
            let id = arm.inverse_dynamics(&k, &qd, &fd.qdd_radps2, &base, &ext);
            worst = worst.max((id.torque_nm - tau).norm());
            assert_eq!(id.wrench_on_base, fd.wrench_on_base);
            // The external wrench enters as J^T F_ext.
            let j = k.tool_jacobian();
            let w = TaskVector::new(
                ext.force_n.x,
                ext.force_n.y,
                ext.force_n.z,
                ext.moment_nm.x,
                ext.moment_nm.y,
                ext.moment_nm.z,
            );
            let id0 = arm.inverse_dynamics(&k, &qd, &fd.qdd_radps2, &base, &Wrench::ZERO);
            worst = worst.max((id0.torque_nm - id.torque_nm - j.transpose() * w).norm());
        }
    }
    eprintln!(
        "tau -> qdd -> tau over 400 random states (moving base, external wrench): max error {worst:.2e} N m"
    );
    assert!(worst < 1e-9, "round trip off by {worst:.3e}");
}

#[test]
fn gravity_torque_is_the_static_moment_of_the_link_masses() {
    let a = arms();
    let mut rng = Rng::new(12);
    let (mut worst_moment, mut worst_energy, mut largest) = (0.0f64, 0.0f64, 0.0f64);
    for arm in [&a.right, &a.left] {
        for _ in 0..100 {
            let q = rng.joints_within_limits(arm);
            let g =
                Rotation3::from_euler_angles(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3), 0.0) * G;
            let k = arm.kinematics(&q);
            let tau_g = arm.gravity_torque(&k, &g);
            for i in 0..DOF {
                // The torque that holds bodies i.. against their weights, about joint i's axis.
                let mut moment = Vector3::zeros();
                for j in i..DOF {
                    moment += (k.com_m[j] - k.pos_m[i]).cross(&(g * k.mass_kg[j]));
                }
                let hold = -k.axis[i].dot(&moment);
                worst_moment = worst_moment.max((hold - tau_g[i]).abs());
                largest = largest.max(hold.abs());
                // And dV/dq_i by central differences.
                let h = 1e-6;
                let (mut qp, mut qm) = (q, q);
                qp[i] += h;
                qm[i] -= h;
                let dv = (arm.potential_energy(&arm.kinematics(&qp), &g)
                    - arm.potential_energy(&arm.kinematics(&qm), &g))
                    / (2.0 * h);
                worst_energy = worst_energy.max((dv - tau_g[i]).abs());
            }
        }
    }
    eprintln!(
        "g(q) vs static moments: {worst_moment:.2e} N m, vs dV/dq: {worst_energy:.2e} N m (largest gravity torque {largest:.1} N m)"
    );
    assert!(largest > 10.0);
    assert!(worst_moment < 1e-10);
    assert!(worst_energy < 1e-6);
}

/// A base that leans, yaws and accelerates, and an arm that moves: smooth functions of time.
struct Motion;

impl Motion {
    fn base_rot(t: f64) -> Matrix3<f64> {
        Rotation3::from_euler_angles(
            0.15 * (1.3 * t).sin(),
            0.12 * (1.7 * t + 0.4).sin(),
            0.8 * (0.9 * t).sin(),
        )
        .into_inner()
    }
    fn base_pos(t: f64) -> Vector3<f64> {
        Vector3::new(
            0.4 * (1.1 * t).sin(),
            0.3 * (0.7 * t).cos(),
            0.105 + 0.01 * (2.0 * t).sin(),
        )
    }
    fn base_acc(t: f64) -> Vector3<f64> {
        Vector3::new(
            -0.4 * 1.21 * (1.1 * t).sin(),
            -0.3 * 0.49 * (0.7 * t).cos(),
            -0.01 * 4.0 * (2.0 * t).sin(),
        )
    }
    fn q(arm: &ArmModel, t: f64) -> (JointVector, JointVector, JointVector) {
        let mid = arm.mid_range();
        let mut q = mid;
        let mut qd = JointVector::zeros();
        let mut qdd = JointVector::zeros();
        for i in 0..DOF {
            let (amp, w, ph) = (0.4, 1.0 + 0.3 * i as f64, 0.5 * i as f64);
            q[i] += amp * (w * t + ph).sin();
            qd[i] = amp * w * (w * t + ph).cos();
            qdd[i] = -amp * w * w * (w * t + ph).sin();
        }
        (q, qd, qdd)
    }
}

/// Inertial CoM positions and orientations of the mounted part and of bodies 0..7 at time t.
fn inertial_bodies(arm: &ArmModel, t: f64) -> (Vec<Vector3<f64>>, Vec<Matrix3<f64>>, Kinematics) {
    let (r, p) = (Motion::base_rot(t), Motion::base_pos(t));
    let k = arm.kinematics(&Motion::q(arm, t).0);
    let mut c = vec![p + r * arm.mounted().com_m];
    let mut rot = vec![r];
    for i in 0..DOF {
        c.push(p + r * k.com_m[i]);
        rot.push(r * k.rot[i]);
    }
    (c, rot, k)
}

/// Linear and angular momentum (about the inertial origin) of bodies `from..` (index 0: the
/// mounted part) at time t, velocities by central differences of the poses.
fn momentum(arm: &ArmModel, t: f64, from: usize, h: f64) -> (Vector3<f64>, Vector3<f64>) {
    let (cp, rp, _) = inertial_bodies(arm, t + h);
    let (cm, rm, _) = inertial_bodies(arm, t - h);
    let (c, rot, k) = inertial_bodies(arm, t);
    let r = Motion::base_rot(t);
    let mut p = Vector3::zeros();
    let mut l = Vector3::zeros();
    for b in from..=DOF {
        let (m, inertia_local) = if b == 0 {
            (arm.mounted().mass_kg, arm.mounted().inertia_com_kgm2)
        } else {
            // Body inertia about its CoM in its own frame, from the {A}-frame one.
            let i = b - 1;
            (
                k.mass_kg[i],
                k.rot[i].transpose() * k.inertia_kgm2[i] * k.rot[i],
            )
        };
        let v = (cp[b] - cm[b]) / (2.0 * h);
        let d = rp[b] * rm[b].transpose();
        let s = (d - d.transpose()) * (0.5 / (2.0 * h));
        let w = Vector3::new(s[(2, 1)], s[(0, 2)], s[(1, 0)]);
        let i_inertial = rot[b] * inertia_local * rot[b].transpose();
        p += v * m;
        l += c[b].cross(&(v * m)) + i_inertial * w;
    }
    let _ = r;
    (p, l)
}

/// The wrench that the base (or the parent body) exerts on bodies `from..`, from the rate of
/// change of their momentum and their weight: inertial frame, moment about the inertial origin.
fn wrench_from_momentum(arm: &ArmModel, t: f64, from: usize) -> (Vector3<f64>, Vector3<f64>) {
    let (h_out, h_in) = (1e-4, 1e-5);
    let (pp, lp) = momentum(arm, t + h_out, from, h_in);
    let (pm, lm) = momentum(arm, t - h_out, from, h_in);
    let (c, _, k) = inertial_bodies(arm, t);
    let mut f = (pp - pm) / (2.0 * h_out);
    let mut n = (lp - lm) / (2.0 * h_out);
    for b in from..=DOF {
        let m = if b == 0 {
            arm.mounted().mass_kg
        } else {
            k.mass_kg[b - 1]
        };
        f -= G * m;
        n -= c[b].cross(&(G * m));
    }
    (f, n)
}

/// RNEA's inputs at time t: the base motion in {A} coordinates (angular velocity by differences of
/// the base orientation).
fn base_motion(t: f64) -> BaseMotion {
    let r = Motion::base_rot(t);
    let w_a = |t: f64| {
        let h = 1e-5;
        let d = Motion::base_rot(t + h) * Motion::base_rot(t - h).transpose();
        let s = (d - d.transpose()) * (0.5 / (2.0 * h));
        Motion::base_rot(t).transpose() * Vector3::new(s[(2, 1)], s[(0, 2)], s[(1, 0)])
    };
    let h = 1e-4;
    BaseMotion {
        angular_velocity_radps: w_a(t),
        angular_acceleration_radps2: (w_a(t + h) - w_a(t - h)) / (2.0 * h),
        linear_acceleration_mps2: r.transpose() * Motion::base_acc(t),
        gravity_mps2: r.transpose() * G,
    }
}

#[test]
fn base_reaction_and_moving_base_torques_match_the_momentum_change_of_the_links() {
    let a = arms();
    let (mut worst_f, mut worst_n, mut worst_tau) = (0.0f64, 0.0f64, 0.0f64);
    let (mut scale_f, mut scale_n, mut scale_tau) = (0.0f64, 0.0f64, 0.0f64);
    for arm in [&a.right, &a.left] {
        for step in 0..20 {
            let t = 0.37 * step as f64;
            let (q, qd, qdd) = Motion::q(arm, t);
            let k = arm.kinematics(&q);
            let base = base_motion(t);
            let id = arm.inverse_dynamics(&k, &qd, &qdd, &base, &Wrench::ZERO);
            let (r, p) = (Motion::base_rot(t), Motion::base_pos(t));
            // RNEA's wrench on the base, in the inertial frame about the inertial origin.
            let f_rnea = r * id.wrench_on_base.force_n;
            let n_rnea = r * id.wrench_on_base.moment_nm + p.cross(&f_rnea);
            let (f_mom, n_mom) = wrench_from_momentum(arm, t, 0);
            // The arm pushes on the base with minus what the base supplies.
            worst_f = worst_f.max((f_rnea + f_mom).norm());
            worst_n = worst_n.max((n_rnea + n_mom).norm());
            scale_f = scale_f.max(f_mom.norm());
            scale_n = scale_n.max(n_mom.norm());
            // Joint i carries the wrench that moves bodies i.. .
            for i in 0..DOF {
                let (f, n) = wrench_from_momentum(arm, t, i + 1);
                let z = r * k.axis[i];
                let o = p + r * k.pos_m[i];
                let tau = z.dot(&(n - o.cross(&f)));
                worst_tau = worst_tau.max((tau - id.torque_nm[i]).abs());
                scale_tau = scale_tau.max(tau.abs());
            }
        }
    }
    eprintln!(
        "moving base, 40 instants: base force {worst_f:.2e} N (of {scale_f:.0}), moment {worst_n:.2e} N m (of {scale_n:.0}), joint torques {worst_tau:.2e} N m (of {scale_tau:.1}) vs momentum change"
    );
    assert!(worst_f < 1e-4 * scale_f, "base force off by {worst_f:.3e}");
    assert!(worst_n < 1e-4 * scale_n, "base moment off by {worst_n:.3e}");
    assert!(
        worst_tau < 1e-4 * scale_tau,
        "joint torques off by {worst_tau:.3e}"
    );
    // The check sees the base motion: leaving out the base's rotation misses by far more.
    let arm = &a.right;
    let t = 1.1;
    let (q, qd, qdd) = Motion::q(arm, t);
    let k = arm.kinematics(&q);
    let base = BaseMotion {
        angular_velocity_radps: Vector3::zeros(),
        angular_acceleration_radps2: Vector3::zeros(),
        ..base_motion(t)
    };
    let id = arm.inverse_dynamics(&k, &qd, &qdd, &base, &Wrench::ZERO);
    let (r, p) = (Motion::base_rot(t), Motion::base_pos(t));
    let miss = (0..DOF)
        .map(|i| {
            let (f, n) = wrench_from_momentum(arm, t, i + 1);
            let tau = (r * k.axis[i]).dot(&(n - (p + r * k.pos_m[i]).cross(&f)));
            (tau - id.torque_nm[i]).abs()
        })
        .fold(0.0, f64::max);
    assert!(
        miss > 1e3 * worst_tau.max(1e-6),
        "without the base rotation: {miss:.3e}"
    );
}
