//! Kinematics: the tool Jacobian and J-dot q-dot against finite differences of the forward
//! kinematics; the left arm as the mirror image of the right.

// Joint-index loops mirror the equations.
#![allow(clippy::needless_range_loop)]

mod common;

use armdyn::{DOF, JointVector, Kinematics};
use common::{Rng, arms};
use nalgebra::{Matrix3, Vector3};

/// Rotation vector of `a b^T` (the rotation from b to a, in the base frame) for a small rotation:
/// the skew part, accurate to O(angle^3) (the acos of `scaled_axis` loses digits at 1e-6 rad).
fn rot_diff(a: &Matrix3<f64>, b: &Matrix3<f64>) -> Vector3<f64> {
    let d = a * b.transpose();
    let s = (d - d.transpose()) * 0.5;
    Vector3::new(s[(2, 1)], s[(0, 2)], s[(1, 0)])
}

#[test]
fn jacobian_matches_finite_differences_of_the_forward_kinematics() {
    let a = arms();
    let mut rng = Rng::new(1);
    let h = 1e-6;
    let (mut worst_pos, mut worst_rot) = (0.0f64, 0.0f64);
    for arm in [&a.right, &a.left] {
        for _ in 0..100 {
            let q = rng.joints_within_limits(arm);
            let j = arm.kinematics(&q).tool_jacobian();
            for i in 0..DOF {
                let mut qp = q;
                let mut qm = q;
                qp[i] += h;
                qm[i] -= h;
                let (kp, km) = (arm.kinematics(&qp), arm.kinematics(&qm));
                let dp = (kp.tool_pos_m - km.tool_pos_m) / (2.0 * h);
                let dr = rot_diff(&kp.tool_rot, &km.tool_rot) / (2.0 * h);
                worst_pos = worst_pos.max((dp - j.fixed_view::<3, 1>(0, i)).norm());
                worst_rot = worst_rot.max((dr - j.fixed_view::<3, 1>(3, i)).norm());
            }
        }
    }
    eprintln!(
        "Jacobian vs central differences (h = 1e-6), 200 configurations: position {worst_pos:.2e} m/rad, orientation {worst_rot:.2e} rad/rad"
    );
    assert!(worst_pos < 1e-8, "position columns off by {worst_pos:.3e}");
    assert!(
        worst_rot < 1e-8,
        "orientation columns off by {worst_rot:.3e}"
    );
}

#[test]
fn jdot_qdot_matches_finite_differences() {
    let a = arms();
    let mut rng = Rng::new(2);
    let h = 1e-6;
    let mut worst = 0.0f64;
    let mut scale = 0.0f64;
    for arm in [&a.right, &a.left] {
        for _ in 0..100 {
            let q = rng.joints_within_limits(arm);
            let qd = rng.joint_vector(1.0);
            let jdqd = arm.kinematics(&q).tool_jdot_qdot(&qd);
            // With qdd = 0 the task acceleration is Jdot qd = d/dt (J(q + qd t) qd).
            let jp = arm.kinematics(&(q + qd * h)).tool_jacobian();
            let jm = arm.kinematics(&(q - qd * h)).tool_jacobian();
            let fd = (jp - jm) * qd / (2.0 * h);
            worst = worst.max((fd - jdqd).norm());
            scale = scale.max(jdqd.norm());
        }
    }
    eprintln!(
        "Jdot qd vs central differences: max error {worst:.2e} (largest |Jdot qd| {scale:.2})"
    );
    assert!(scale > 0.1, "the test motions produce no task acceleration");
    assert!(worst < 1e-7, "Jdot qd off by {worst:.3e}");
}

#[test]
fn the_left_arm_is_the_mirror_image_of_the_right() {
    let a = arms();
    let s = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
    let mut rng = Rng::new(3);
    assert_eq!(
        a.left.limits, a.right.limits,
        "mirrored joint angles are the same angles"
    );
    let mut worst = 0.0f64;
    for _ in 0..50 {
        let q = rng.joints_within_limits(&a.right);
        let (r, l): (Kinematics, Kinematics) = (a.right.kinematics(&q), a.left.kinematics(&q));
        for i in 0..DOF {
            worst = worst.max((l.pos_m[i] - s * r.pos_m[i]).norm());
            worst = worst.max((l.com_m[i] - s * r.com_m[i]).norm());
            worst = worst.max((l.rot[i] - s * r.rot[i] * s).norm());
            worst = worst.max((l.axis[i] + s * r.axis[i]).norm());
        }
        worst = worst.max((l.tool_pos_m - s * r.tool_pos_m).norm());
        worst = worst.max((l.tool_rot - s * r.tool_rot * s).norm());
        // Mirror symmetry keeps the energies: the same M(q) and g(q).
        let g = Vector3::new(0.0, 0.0, -9.81);
        let dm = (a.left.mass_matrix(&l) - a.right.mass_matrix(&r)).norm();
        let dg = (a.left.gravity_torque(&l, &g) - a.right.gravity_torque(&r, &g)).norm();
        worst = worst.max(dm).max(dg);
    }
    eprintln!("left vs mirrored right (FK, CoMs, axes, M, g): max difference {worst:.2e}");
    assert!(
        worst < 1e-9,
        "left arm is not the mirror image: {worst:.3e}"
    );
    // And it is a different arm: the right hand is on the right.
    let q = a.right.mid_range();
    assert!(a.right.kinematics(&q).tool_pos_m.y < -0.2);
    assert!(a.left.kinematics(&q).tool_pos_m.y > 0.2);
}

#[test]
fn inverse_kinematics_reaches_a_pushing_hand_position() {
    let a = arms();
    let q0 = a.right.mid_range();
    // About where the hands hold the handles with the body close to the chair.
    let target = Vector3::new(0.30, -0.25, 0.845);
    let (q, err) = a.right.inverse_kinematics_position(&target, &q0, 200);
    assert!(err < 1e-6, "IK left {err} m");
    assert!(a.right.check_limits(&q).is_ok());
    let k = a.right.kinematics(&q);
    assert!((k.tool_pos_m - target).norm() < 1e-6);
    let _: JointVector = q;
}
