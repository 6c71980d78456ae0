//! The hand forces from the joint torque sensors (multibody arms, `--source joints`): per arm,
//! external torque = sensed - modelled (nominal RNEA with the base's and the joints'
//! accelerations as the node estimates them from the measured rates, or quasi-static without),
//! mapped through the damped pseudo-inverse of J^T
//! ([`armdyn::WrenchEstimator`]); then into {B} with the measured body lean and yaw, as a
//! [`HandSample`] for the moving average. The sensors sit on the link side of the joint friction
//! (the sim's model), so no friction model is subtracted.

use crate::HandSample;
use armdyn::frames::{BodyPose, Frames};
use armdyn::{ArmModel, DOF, JointVector, WrenchEstimator, WrenchEstimatorConfig};

/// Both arms' estimators on the nominal model.
#[derive(Debug, Clone)]
pub struct JointWrench {
    est: [WrenchEstimator; 2],
    shoulder_height_m: f64,
    gravity_mps2: f64,
}

impl JointWrench {
    /// `nominal` `[left, right]`.
    pub fn new(
        nominal: [ArmModel; 2],
        shoulder_height_m: f64,
        gravity_mps2: f64,
    ) -> Result<Self, String> {
        let cfg = WrenchEstimatorConfig {
            sensed_includes_friction: false,
            ..Default::default()
        };
        let [l, r] = nominal;
        Ok(Self {
            est: [
                WrenchEstimator::new(l, cfg.clone()).map_err(|e| e.to_string())?,
                WrenchEstimator::new(r, cfg).map_err(|e| e.to_string())?,
            ],
            shoulder_height_m,
            gravity_mps2,
        })
    }

    /// The force each hand applies on its handle and the hand positions, in {B}. `qdd`: the
    /// joints' accelerations (None: quasi-static); the base's are `pose`'s.
    pub fn sample(
        &self,
        q: &[[f64; DOF]; 2],
        qd: &[[f64; DOF]; 2],
        qdd: Option<&[[f64; DOF]; 2]>,
        tau_sensed: &[[f64; DOF]; 2],
        pose: &BodyPose,
    ) -> Result<HandSample, String> {
        let frames = Frames::new(pose, self.shoulder_height_m, self.gravity_mps2);
        let mut force = [[0.0; 3]; 2];
        let mut pos = [[0.0; 3]; 2];
        for i in 0..2 {
            let qi = JointVector::from(q[i]);
            let qddi = qdd.map(|a| JointVector::from(a[i]));
            let e = self.est[i]
                .estimate(
                    &qi,
                    &JointVector::from(qd[i]),
                    qddi.as_ref(),
                    &JointVector::from(tau_sensed[i]),
                    &frames.base,
                )
                .map_err(|e| e.to_string())?;
            force[i] = frames.vec_to_b(&e.hand.force_n);
            let k = self.est[i].model().kinematics(&qi);
            pos[i] = frames.pos_to_b(&k.tool_pos_m);
        }
        Ok(HandSample {
            left_force_n: force[0],
            right_force_n: force[1],
            left_position_m: pos[0],
            right_position_m: pos[1],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use armdyn::{BaseMotion, Wrench};
    use nalgebra::Vector3;

    /// Arm `i` (0 left) with its hand forward, out and down from the shoulder, as when pushing.
    fn pushing_pose(model: &ArmModel, i: usize) -> JointVector {
        let side = if i == 0 { 1.0 } else { -1.0 };
        let (q, err) = model.inverse_kinematics_position(
            &Vector3::new(0.30, 0.25 * side, 0.845),
            &model.mid_range(),
            300,
        );
        assert!(err < 1e-9);
        q
    }

    /// Sensed torques of an arm at rest holding `force_on_handle` (link side: rigid-body torque
    /// with the handle's reaction on the hand), with the lean's gravity.
    #[test]
    fn a_static_hand_force_is_recovered_in_body_axes() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/arms.toml");
        let pair = armdyn::load_arms(&path).unwrap();
        let models = [pair.left.clone(), pair.right.clone()];
        let jw = JointWrench::new(models.clone(), 1.224, 9.81).unwrap();
        let pose = BodyPose {
            lean_rad: [0.04, -0.01],
            yaw_rad: 0.3,
            ..Default::default()
        };
        let frames = Frames::new(&pose, 1.224, 9.81);
        let f_b = [[12.0, -3.0, 2.0], [8.0, 4.0, -1.0]];
        let mut q = [[0.0; DOF]; 2];
        let mut tau = [[0.0; DOF]; 2];
        for i in 0..2 {
            let qi = pushing_pose(&models[i], i);
            q[i].copy_from_slice(qi.as_slice());
            // The handle pushes back on the hand: F_ext = -F_on_handle.
            let f_a = frames.a_from_b * Vector3::from(f_b[i]);
            let t = models[i]
                .inverse_dynamics(
                    &models[i].kinematics(&qi),
                    &JointVector::zeros(),
                    &JointVector::zeros(),
                    &BaseMotion::at_rest(frames.base.gravity_mps2),
                    &Wrench::force(-f_a),
                )
                .torque_nm;
            tau[i].copy_from_slice(t.as_slice());
        }
        let s = jw.sample(&q, &[[0.0; DOF]; 2], None, &tau, &pose).unwrap();
        for (got, want) in [(s.left_force_n, f_b[0]), (s.right_force_n, f_b[1])] {
            for k in 0..3 {
                assert!((got[k] - want[k]).abs() < 0.05, "{got:?} vs {want:?}");
            }
        }
        assert!(s.left_position_m[1] > 0.0 && s.right_position_m[1] < 0.0);
    }

    /// The arms' links carried along by a leaning, rolling body and moved by their joints: with
    /// the accelerations given (the node's slopes of the measured rates) the torques that move
    /// the links are not read as hand force; quasi-static, they are (several N).
    #[test]
    fn the_links_accelerating_with_the_body_do_not_read_as_hand_force() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/arms.toml");
        let pair = armdyn::load_arms(&path).unwrap();
        let models = [pair.left.clone(), pair.right.clone()];
        let jw = JointWrench::new(models.clone(), 1.224, 9.81).unwrap();
        let moving = BodyPose {
            lean_rad: [0.05, -0.01],
            lean_rate_radps: [0.1, 0.02],
            yaw_rad: 0.3,
            yaw_rate_radps: 0.05,
            // A forward lean braked as the ball speeds up: the start of a push (step-empty).
            lean_accel_radps2: [-1.9, 0.3],
            yaw_accel_radps2: 0.2,
            ball_accel_mps2: [2.4, -0.2],
        };
        let frames = Frames::new(&moving, 1.224, 9.81);
        let f_b = [[9.0, -1.0, 4.0], [7.0, 1.5, 3.0]];
        let mut q = [[0.0; DOF]; 2];
        let mut qd = [[0.0; DOF]; 2];
        let mut qdd = [[0.0; DOF]; 2];
        let mut tau = [[0.0; DOF]; 2];
        for i in 0..2 {
            let qi = pushing_pose(&models[i], i);
            q[i].copy_from_slice(qi.as_slice());
            for k in 0..DOF {
                qd[i][k] = 0.05 * (k as f64 - 3.0);
                qdd[i][k] = 0.4 * ((k as f64) * 1.3).sin();
            }
            let f_a = frames.a_from_b * Vector3::from(f_b[i]);
            let t = models[i]
                .inverse_dynamics(
                    &models[i].kinematics(&qi),
                    &JointVector::from(qd[i]),
                    &JointVector::from(qdd[i]),
                    &frames.base,
                    &Wrench::force(-f_a),
                )
                .torque_nm;
            tau[i].copy_from_slice(t.as_slice());
        }
        let err = |s: &HandSample| {
            let mut worst = 0.0f64;
            for (got, want) in [(s.left_force_n, f_b[0]), (s.right_force_n, f_b[1])] {
                let d: f64 = (0..3).map(|k| (got[k] - want[k]).powi(2)).sum();
                worst = worst.max(d.sqrt());
            }
            worst
        };
        let with = jw.sample(&q, &qd, Some(&qdd), &tau, &moving).unwrap();
        assert!(err(&with) < 0.05, "with the accelerations: {with:?}");
        let still = BodyPose {
            lean_accel_radps2: [0.0; 2],
            yaw_accel_radps2: 0.0,
            ball_accel_mps2: [0.0; 2],
            ..moving
        };
        let without = jw.sample(&q, &qd, None, &tau, &still).unwrap();
        assert!(err(&without) > 2.0, "quasi-static: {without:?}");
    }
}
