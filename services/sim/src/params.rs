//! Physical parameters of the ballbot (model notes section 1).
//!
//! Every field is in SI units, named with its unit. Values marked *estimate* are not measured on the
//! real robot; they are config values so that experiments can vary them.

use serde::{Deserialize, Serialize};

use crate::error::SimError;

/// Ballbot parameters. Defaults are the model notes' table (CMU ballbot with both arms).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BallbotParams {
    /// Ball radius r (Hollis group URDF).
    pub ball_radius_m: f64,
    /// Ball mass (URDF).
    pub ball_mass_kg: f64,
    /// Ball moment of inertia about its centre (URDF).
    pub ball_inertia_kgm2: f64,
    /// Body mass without the arms (URDF).
    pub body_mass_without_arms_kg: f64,
    /// Mass of one arm (paper: 12.9 kg each).
    pub arm_mass_kg: f64,
    /// Height L of the lumped body+arms CoM above the ball centre with the arms in their nominal pose
    /// (hanging straight down). *Estimate* (about 0.80 m).
    pub body_com_height_m: f64,
    /// Body (lumped with arms) moment of inertia about its CoM, for lean. *Estimate* (about 14 kg m^2).
    pub body_inertia_kgm2: f64,
    /// Shoulder-centre height above the ball centre.
    pub shoulder_height_m: f64,
    /// Lateral offset of each shoulder from the body axis (left +y, right -y).
    pub shoulder_lateral_m: f64,
    /// Where an arm's CoM lies on the shoulder→hand segment (0 = shoulder, 1 = hand). *Estimate* 0.5.
    pub arm_com_fraction: f64,
    /// Distance of an arm's CoM below its shoulder in the nominal (hanging) pose, the pose in which
    /// `body_com_height_m` is defined. *Estimate*.
    pub arm_nominal_com_below_shoulder_m: f64,
    /// Gravitational acceleration.
    pub gravity_mps2: f64,
    /// Yaw inertia of the body about the vertical axis (URDF, 0.66 kg m^2).
    pub yaw_inertia_body_kgm2: f64,
    /// Yaw inertia added by the arms. *Estimate* (1-2 kg m^2).
    pub yaw_inertia_arms_kgm2: f64,
    /// Viscous yaw damping. *Estimate*.
    pub yaw_damping_nms_per_rad: f64,
    /// Viscous friction b between body and ball (on the motor angle theta). *Estimate*.
    pub ball_viscous_friction_nms_per_rad: f64,
    /// Coulomb friction torque between body and ball (on theta). *Estimate*.
    pub ball_coulomb_friction_nm: f64,
    /// Rate at which the Coulomb term is smoothed: tau_c tanh(theta_dot / this).
    pub coulomb_smoothing_radps: f64,
}

impl Default for BallbotParams {
    fn default() -> Self {
        Self {
            ball_radius_m: 0.1058,
            ball_mass_kg: 2.72,
            ball_inertia_kgm2: 0.0122,
            body_mass_without_arms_kg: 64.86,
            arm_mass_kg: 12.9,
            body_com_height_m: 0.80,
            body_inertia_kgm2: 14.0,
            shoulder_height_m: 1.224,
            shoulder_lateral_m: 0.123,
            arm_com_fraction: 0.5,
            arm_nominal_com_below_shoulder_m: 0.30,
            gravity_mps2: 9.81,
            yaw_inertia_body_kgm2: 0.66,
            yaw_inertia_arms_kgm2: 1.5,
            yaw_damping_nms_per_rad: 1.0,
            ball_viscous_friction_nms_per_rad: 0.5,
            ball_coulomb_friction_nm: 0.5,
            coulomb_smoothing_radps: 0.1,
        }
    }
}

impl BallbotParams {
    /// The older 51.7 kg parameter set of the group's 2-D simulator (rshum19/ballbot_ctrl_sim,
    /// `models/get_ballbot2D_model_params.m`): body 51.663 kg, L 0.69 m, I_body 12.5905, ball 2.437 kg /
    /// 0.0174, r 0.105838. No arm mass (that file's 3 kg arm is a separate link not in the 2-D model).
    pub fn older_51_7kg() -> Self {
        Self {
            ball_radius_m: 0.105_838_037,
            ball_mass_kg: 2.437,
            ball_inertia_kgm2: 0.0174,
            body_mass_without_arms_kg: 51.663_126,
            arm_mass_kg: 0.0,
            body_com_height_m: 0.69,
            body_inertia_kgm2: 12.5905,
            ..Self::default()
        }
    }

    /// Lumped body mass m_b (body plus both arms), the pendulum mass of the planar models.
    pub fn body_mass_kg(&self) -> f64 {
        self.body_mass_without_arms_kg + 2.0 * self.arm_mass_kg
    }

    /// Whole-robot mass (ball + body + arms).
    pub fn total_mass_kg(&self) -> f64 {
        self.ball_mass_kg + self.body_mass_kg()
    }

    /// Total yaw inertia I_z.
    pub fn yaw_inertia_kgm2(&self) -> f64 {
        self.yaw_inertia_body_kgm2 + self.yaw_inertia_arms_kgm2
    }

    /// Checks that every value is finite and physically meaningful.
    pub fn validate(&self) -> Result<(), SimError> {
        let positive = [
            ("ball_radius_m", self.ball_radius_m),
            ("ball_mass_kg", self.ball_mass_kg),
            ("ball_inertia_kgm2", self.ball_inertia_kgm2),
            ("body_mass_without_arms_kg", self.body_mass_without_arms_kg),
            ("body_com_height_m", self.body_com_height_m),
            ("body_inertia_kgm2", self.body_inertia_kgm2),
            ("shoulder_height_m", self.shoulder_height_m),
            ("gravity_mps2", self.gravity_mps2),
            ("coulomb_smoothing_radps", self.coulomb_smoothing_radps),
        ];
        for (name, v) in positive {
            if !v.is_finite() || v <= 0.0 {
                return Err(SimError::InvalidParameter {
                    name,
                    value: v,
                    reason: "must be finite and > 0",
                });
            }
        }
        let non_negative = [
            ("arm_mass_kg", self.arm_mass_kg),
            ("shoulder_lateral_m", self.shoulder_lateral_m),
            (
                "arm_nominal_com_below_shoulder_m",
                self.arm_nominal_com_below_shoulder_m,
            ),
            ("yaw_inertia_body_kgm2", self.yaw_inertia_body_kgm2),
            ("yaw_inertia_arms_kgm2", self.yaw_inertia_arms_kgm2),
            ("yaw_damping_nms_per_rad", self.yaw_damping_nms_per_rad),
            (
                "ball_viscous_friction_nms_per_rad",
                self.ball_viscous_friction_nms_per_rad,
            ),
            ("ball_coulomb_friction_nm", self.ball_coulomb_friction_nm),
        ];
        for (name, v) in non_negative {
            if !v.is_finite() || v < 0.0 {
                return Err(SimError::InvalidParameter {
                    name,
                    value: v,
                    reason: "must be finite and >= 0",
                });
            }
        }
        if !(0.0..=1.0).contains(&self.arm_com_fraction) {
            return Err(SimError::InvalidParameter {
                name: "arm_com_fraction",
                value: self.arm_com_fraction,
                reason: "must be in [0, 1]",
            });
        }
        if self.yaw_inertia_kgm2() <= 0.0 {
            return Err(SimError::InvalidParameter {
                name: "yaw_inertia_body_kgm2",
                value: self.yaw_inertia_body_kgm2,
                reason: "total yaw inertia must be > 0",
            });
        }
        Ok(())
    }
}
