//! The joint-torque law of both arms (multibody arms, `law = "joint"`): the paper's Eq. 4
//! ([`armdyn::ImpedanceLaw`]) on the NOMINAL model (`config/arms.toml` with the controller's own
//! friction estimate), null-space posture for the redundant joint (the pose the arm starts in),
//! joint limits, torques clamped to the efforts.
//!
//! Frames: targets come in {B} (origin at the shoulder centre, yawed with the body, z vertical);
//! the law works in {A} (origin at the ball centre, leaning and yawing with the body). With R the
//! body's orientation in the world (world-plane leans after the yaw, as the sim builds it:
//! `R = L(lean) Rz(yaw)`), a vector in {B} is `Rz(yaw) v` in the world and `R^-1 Rz(yaw) v` in {A};
//! positions add the shoulder centre `(0, 0, h_sh)` of {A}. The impedance frame is {B}'s axes in
//! {A}, so K and the force limits stay per horizontal / vertical axis as in the task-space law.

pub use armdyn::frames::{BodyPose, Frames};
use armdyn::{
    ArmModel, ControlError, DOF, ImpedanceInput, ImpedanceLaw, ImpedanceLawConfig, JointVector,
};
use nalgebra::{Matrix3, Vector3};

use crate::{ArmTarget, ImpedanceConfig};

/// Both arms' laws.
#[derive(Debug, Clone)]
pub struct JointController {
    laws: [ImpedanceLaw; 2],
    postured: bool,
    /// Each hand's orientation in {B} when the law took over: the rotational target.
    hand_rot_b: [Matrix3<f64>; 2],
}

/// One tick's torques and the hands as the nominal model sees them ({B}).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointOutput {
    pub torque_nm: [[f64; DOF]; 2],
    pub hand_pos_body_m: [[f64; 3]; 2],
    pub saturated: [bool; 2],
}

/// The law's configuration from the task-space gains of `[arm.impedance]`: the same K, zeta and
/// force limits per {B} axis; M_d = Lambda (Eq. 4 as printed), its damping designed on Lambda_v
/// but never on less than the task law's effective mass (the smallest of `effective_mass_kg`),
/// so that in the arm's light directions the hand damps what it pushes as the task law does
/// (`armdyn::control::damping_design_inertia`: why); the hand's orientation held at
/// `orientation_stiffness_per_s2` (an angular acceleration per rad).
///
/// Why an orientation stiffness where the model notes have none: the grasp is a point (the sim's
/// spring at the tool point), so nothing else holds the hand's orientation, and the handle force's
/// moment about the wrist turns the light wrist until a joint limit (seen in the 1-minute push:
/// JRA5 from 0.03 rad to its -1.57 rad limit within 2 s of the first turn, then the arms beat the
/// chair sideways at +-50 N). It does not touch the translation's impedance.
pub fn law_config(imp: &ImpedanceConfig, orientation_stiffness_per_s2: f64) -> ImpedanceLawConfig {
    ImpedanceLawConfig {
        stiffness_n_per_m: imp.stiffness_n_per_m,
        damping_ratio: [
            imp.damping_ratio,
            imp.lateral_damping_ratio.unwrap_or(imp.damping_ratio),
            imp.damping_ratio,
        ],
        force_limit_n: imp.force_limit_n,
        damping_inertia_floor_kg: imp
            .effective_mass_kg
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min),
        rotational_stiffness_per_s2: orientation_stiffness_per_s2,
        ..Default::default()
    }
}

/// The nominal model of one arm: the description's figures, the joint friction scaled by
/// `friction_scale` (the control docs: estimate it low, an over-estimate destabilises the wrist).
pub fn nominal_model(described: &ArmModel, friction_scale: f64) -> ArmModel {
    let mut m = described.clone();
    m.friction.viscous_nms_per_rad *= friction_scale;
    m.friction.coulomb_nm *= friction_scale;
    m
}

impl JointController {
    /// `nominal` `[left, right]`.
    pub fn new(nominal: [ArmModel; 2], config: ImpedanceLawConfig) -> Result<Self, ControlError> {
        let [l, r] = nominal;
        Ok(Self {
            laws: [
                ImpedanceLaw::new(l, config.clone())?,
                ImpedanceLaw::new(r, config)?,
            ],
            postured: false,
            hand_rot_b: [Matrix3::identity(); 2],
        })
    }

    pub fn models(&self) -> [&ArmModel; 2] {
        [self.laws[0].model(), self.laws[1].model()]
    }

    /// The hands in {B} by the nominal forward kinematics.
    pub fn hands_body_m(&self, q: &[[f64; DOF]; 2], frames: &Frames) -> [[f64; 3]; 2] {
        [0, 1].map(|i| {
            let k = self.laws[i].model().kinematics(&JointVector::from(q[i]));
            frames.pos_to_b(&k.tool_pos_m)
        })
    }

    /// The torques of one tick (Eq. 4 per arm). The first call takes the measured pose as the
    /// posture of the null space (the redundant joint stays where the arm took the handle).
    pub fn step(
        &mut self,
        q: &[[f64; DOF]; 2],
        qd: &[[f64; DOF]; 2],
        frames: &Frames,
        target: &ArmTarget,
    ) -> Result<JointOutput, ControlError> {
        if !self.postured {
            for i in 0..2 {
                let qi = JointVector::from(q[i]);
                // A pose outside the limits (encoder noise at a stop) keeps the default posture.
                if self.laws[i].model().check_limits(&qi).is_ok() {
                    self.laws[i].set_posture(qi)?;
                }
                let k = self.laws[i].model().kinematics(&qi);
                self.hand_rot_b[i] = frames.b_from_a * k.tool_rot;
            }
            self.postured = true;
        }
        let mut out = JointOutput {
            torque_nm: [[0.0; DOF]; 2],
            hand_pos_body_m: [[0.0; 3]; 2],
            saturated: [false; 2],
        };
        for i in 0..2 {
            let vel = target.vel_body_mps.map(|v| v[i]).unwrap_or([0.0; 3]);
            let inp = ImpedanceInput {
                q_rad: JointVector::from(q[i]),
                qd_radps: JointVector::from(qd[i]),
                base: frames.base,
                target_pos_m: frames.pos_to_a(&target.pos_body_m[i]),
                target_vel_mps: frames.a_from_b * Vector3::from(vel),
                target_acc_mps2: Vector3::zeros(),
                impedance_frame: frames.a_from_b,
                target_rot: Some(frames.a_from_b * self.hand_rot_b[i]),
                external_force_on_hand_n: None,
            };
            let o = self.laws[i].torque(&inp)?;
            out.torque_nm[i].copy_from_slice(o.torque_nm.as_slice());
            out.hand_pos_body_m[i] = frames.pos_to_b(&o.hand_pos_m);
            out.saturated[i] = o.force_limited || o.saturated.iter().any(|s| *s);
        }
        Ok(out)
    }
}
