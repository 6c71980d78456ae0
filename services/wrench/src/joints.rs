//! The hand forces from the joint torque sensors (multibody arms, `--source joints`): per arm,
//! external torque = sensed - modelled (nominal RNEA, quasi-static: the arms move slowly while
//! pushing, and a joint acceleration from differenced encoder velocities adds more noise than the
//! inertial term it models), mapped through the damped pseudo-inverse of J^T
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

    /// The force each hand applies on its handle and the hand positions, in {B}.
    pub fn sample(
        &self,
        q: &[[f64; DOF]; 2],
        qd: &[[f64; DOF]; 2],
        tau_sensed: &[[f64; DOF]; 2],
        pose: &BodyPose,
    ) -> Result<HandSample, String> {
        let frames = Frames::new(pose, self.shoulder_height_m, self.gravity_mps2);
        let mut force = [[0.0; 3]; 2];
        let mut pos = [[0.0; 3]; 2];
        for i in 0..2 {
            let qi = JointVector::from(q[i]);
            let e = self.est[i]
                .estimate(
                    &qi,
                    &JointVector::from(qd[i]),
                    None,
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
            let side = if i == 0 { 1.0 } else { -1.0 };
            let (qi, err) = models[i].inverse_kinematics_position(
                &Vector3::new(0.30, 0.25 * side, 0.845),
                &models[i].mid_range(),
                300,
            );
            assert!(err < 1e-9);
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
        let s = jw.sample(&q, &[[0.0; DOF]; 2], &tau, &pose).unwrap();
        for (got, want) in [(s.left_force_n, f_b[0]), (s.right_force_n, f_b[1])] {
            for k in 0..3 {
                assert!((got[k] - want[k]).abs() < 0.05, "{got:?} vs {want:?}");
            }
        }
        assert!(s.left_position_m[1] > 0.0 && s.right_position_m[1] < 0.0);
    }
}
