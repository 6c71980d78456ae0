//! {A} (the arm base frame: origin at the ball centre, leaning and yawing with the body) and the
//! project's {B} (origin at the shoulder centre, yawed with the body, z vertical), from the body's
//! lean and yaw as the IMU measures them (`robot/state`: world-plane leans). The body's orientation
//! is the sim's, `R = L(lean) Rz(yaw)` (world-plane leans after the yaw); a vector in {B} is
//! `Rz(yaw) v` in the world and `R^-1 Rz(yaw) v` in {A}; positions add the shoulder centre
//! `(0, 0, h_sh)` of {A}.

use crate::dynamics::BaseMotion;
use nalgebra::{Matrix3, Vector3};

/// The body's orientation and rates as the IMU measures them (world planes, as `robot/state`),
/// and the accelerations estimated from those rates and the ball's speed (zero: not estimated,
/// the base taken as moving at constant rates).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BodyPose {
    pub lean_rad: [f64; 2],
    pub lean_rate_radps: [f64; 2],
    pub yaw_rad: f64,
    pub yaw_rate_radps: f64,
    /// d/dt of `lean_rate_radps`.
    pub lean_accel_radps2: [f64; 2],
    /// d/dt of `yaw_rate_radps`.
    pub yaw_accel_radps2: f64,
    /// The ball centre's acceleration in the world's horizontal plane (the origin of {A}).
    pub ball_accel_mps2: [f64; 2],
}

/// {A} and {B} at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frames {
    /// A vector in {B} to {A}.
    pub a_from_b: Matrix3<f64>,
    pub b_from_a: Matrix3<f64>,
    /// The origin of {B} (shoulder centre) in {A}.
    pub shoulder_a_m: Vector3<f64>,
    pub base: BaseMotion,
}

fn rot_z(yaw: f64) -> Matrix3<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

impl Frames {
    pub fn new(pose: &BodyPose, shoulder_height_m: f64, g_mps2: f64) -> Self {
        let (sx, cx) = pose.lean_rad[0].sin_cos();
        let (sy, cy) = pose.lean_rad[1].sin_cos();
        let l = Matrix3::new(cx, 0.0, sx, 0.0, cy, sy, -sx, -sy, cx * cy);
        let rz = rot_z(pose.yaw_rad);
        let r = l * rz;
        let r_inv = r.try_inverse().unwrap_or_else(|| r.transpose());
        let a_from_b = r_inv * rz;
        let b_from_a = a_from_b
            .try_inverse()
            .unwrap_or_else(|| a_from_b.transpose());
        let omega_w = Vector3::new(
            -pose.lean_rate_radps[1],
            pose.lean_rate_radps[0],
            pose.yaw_rate_radps,
        );
        // The same world-plane convention for the rates' derivatives (to first order in the lean).
        let alpha_w = Vector3::new(
            -pose.lean_accel_radps2[1],
            pose.lean_accel_radps2[0],
            pose.yaw_accel_radps2,
        );
        let a_w = Vector3::new(pose.ball_accel_mps2[0], pose.ball_accel_mps2[1], 0.0);
        Self {
            a_from_b,
            b_from_a,
            shoulder_a_m: Vector3::new(0.0, 0.0, shoulder_height_m),
            base: BaseMotion {
                angular_velocity_radps: r_inv * omega_w,
                angular_acceleration_radps2: r_inv * alpha_w,
                linear_acceleration_mps2: r_inv * a_w,
                gravity_mps2: r_inv * Vector3::new(0.0, 0.0, -g_mps2),
            },
        }
    }

    pub fn pos_to_a(&self, p_b: &[f64; 3]) -> Vector3<f64> {
        self.shoulder_a_m + self.a_from_b * Vector3::from(*p_b)
    }

    pub fn pos_to_b(&self, p_a: &Vector3<f64>) -> [f64; 3] {
        let v = self.b_from_a * (p_a - self.shoulder_a_m);
        [v.x, v.y, v.z]
    }

    pub fn vec_to_b(&self, v_a: &Vector3<f64>) -> [f64; 3] {
        let v = self.b_from_a * v_a;
        [v.x, v.y, v.z]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_upright_is_a_shift() {
        let up = Frames::new(&BodyPose::default(), 1.224, 9.81);
        let p = up.pos_to_a(&[0.3, -0.2, -0.5]);
        assert!((p - Vector3::new(0.3, -0.2, 0.724)).norm() < 1e-12);
        assert!((up.base.gravity_mps2 - Vector3::new(0.0, 0.0, -9.81)).norm() < 1e-12);
        let pose = BodyPose {
            lean_rad: [0.05, -0.03],
            lean_rate_radps: [0.1, 0.0],
            yaw_rad: 0.7,
            yaw_rate_radps: 0.2,
            ..Default::default()
        };
        let f = Frames::new(&pose, 1.224, 9.81);
        let b = [0.25, 0.2, -0.5];
        let back = f.pos_to_b(&f.pos_to_a(&b));
        for k in 0..3 {
            assert!((back[k] - b[k]).abs() < 1e-12);
        }
        // Leaning forward: the body's x axis points forward and down, so gravity in {A} has a
        // forward part g sin(lean), and a point straight ahead in {B} lies above that axis.
        let fwd = Frames::new(
            &BodyPose {
                lean_rad: [0.05, 0.0],
                ..Default::default()
            },
            1.224,
            9.81,
        );
        assert!((fwd.base.gravity_mps2.x - 9.81 * 0.05f64.sin()).abs() < 1e-9);
        let ahead = fwd.pos_to_a(&[0.3, 0.0, 0.0]) - fwd.shoulder_a_m;
        assert!((ahead.z - 0.3 * 0.05f64.sin()).abs() < 1e-9, "{ahead}");
    }

    #[test]
    fn the_estimated_accelerations_enter_the_base_motion_in_a_axes() {
        let up = Frames::new(
            &BodyPose {
                lean_accel_radps2: [0.4, -0.2],
                yaw_accel_radps2: 0.1,
                ball_accel_mps2: [0.3, -0.5],
                ..Default::default()
            },
            1.224,
            9.81,
        );
        // Upright: {A} is the world; a forward lean (x plane) turns about +y.
        assert!((up.base.linear_acceleration_mps2 - Vector3::new(0.3, -0.5, 0.0)).norm() < 1e-12);
        assert!((up.base.angular_acceleration_radps2 - Vector3::new(0.2, 0.4, 0.1)).norm() < 1e-12);
        // Yawed by 90 deg: the world's x acceleration is along -y of {A}.
        let yawed = Frames::new(
            &BodyPose {
                yaw_rad: std::f64::consts::FRAC_PI_2,
                ball_accel_mps2: [1.0, 0.0],
                ..Default::default()
            },
            1.224,
            9.81,
        );
        assert!(
            (yawed.base.linear_acceleration_mps2 - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12
        );
        assert_eq!(
            Frames::new(&BodyPose::default(), 1.224, 9.81)
                .base
                .linear_acceleration_mps2,
            Vector3::zeros()
        );
    }
}
