//! Numerical linearisation of the ballbot dynamics (central differences) and eigenvalues.

use nalgebra::{Complex, SMatrix};

use crate::ballbot::{
    BALLBOT_STATE_LEN, BallbotInputs, BallbotState, ComOffset, PointForce, ballbot_derivative,
};
use crate::params::BallbotParams;

/// Linearised ballbot: x_dot = A dx + B du with u = [ball_torque_x, ball_torque_y, yaw_torque].
pub type BallbotA = SMatrix<f64, BALLBOT_STATE_LEN, BALLBOT_STATE_LEN>;
/// Input matrix of the linearised ballbot.
pub type BallbotB = SMatrix<f64, BALLBOT_STATE_LEN, 3>;

/// Jacobians of [`ballbot_derivative`] at (`s`, `u`) by central differences with step `eps`.
pub fn linearize(
    params: &BallbotParams,
    s: &BallbotState,
    u: &BallbotInputs,
    com: &ComOffset,
    forces: &[PointForce],
    eps: f64,
) -> (BallbotA, BallbotB) {
    let x0 = s.to_array();
    let f = |x: &[f64; BALLBOT_STATE_LEN], u: &BallbotInputs| {
        ballbot_derivative(params, &BallbotState::from_slice(x), u, com, forces)
    };
    let mut a = BallbotA::zeros();
    for j in 0..BALLBOT_STATE_LEN {
        let mut xp = x0;
        let mut xm = x0;
        xp[j] += eps;
        xm[j] -= eps;
        let (fp, fm) = (f(&xp, u), f(&xm, u));
        for i in 0..BALLBOT_STATE_LEN {
            a[(i, j)] = (fp[i] - fm[i]) / (2.0 * eps);
        }
    }
    let mut b = BallbotB::zeros();
    for j in 0..3 {
        let mut up = *u;
        let mut um = *u;
        match j {
            0 => {
                up.ball_torque_x_nm += eps;
                um.ball_torque_x_nm -= eps;
            }
            1 => {
                up.ball_torque_y_nm += eps;
                um.ball_torque_y_nm -= eps;
            }
            _ => {
                up.yaw_torque_nm += eps;
                um.yaw_torque_nm -= eps;
            }
        }
        let (fp, fm) = (f(&x0, &up), f(&x0, &um));
        for i in 0..BALLBOT_STATE_LEN {
            b[(i, j)] = (fp[i] - fm[i]) / (2.0 * eps);
        }
    }
    (a, b)
}

/// The 4x4 block of the x-z plane (theta, phi, theta_dot, phi_dot) and its torque column.
pub fn x_plane_block(a: &BallbotA, b: &BallbotB) -> (SMatrix<f64, 4, 4>, SMatrix<f64, 4, 1>) {
    (
        a.fixed_view::<4, 4>(0, 0).into_owned(),
        b.fixed_view::<4, 1>(0, 0).into_owned(),
    )
}

/// Eigenvalues of the x-z plane at its upright equilibrium (phi = -delta) for the given CoM offset,
/// with friction as configured in `params`.
pub fn x_plane_upright_eigenvalues(params: &BallbotParams, com: &ComOffset) -> Vec<Complex<f64>> {
    let delta = com.lean_offset_world_rad(0.0)[0];
    let mut s = BallbotState::default();
    s.x.lean_rad = -delta;
    s.x.ball_angle_rel_rad = delta;
    let (a, b) = linearize(params, &s, &BallbotInputs::default(), com, &[], 1e-6);
    let (ax, _) = x_plane_block(&a, &b);
    ax.complex_eigenvalues().iter().copied().collect()
}
