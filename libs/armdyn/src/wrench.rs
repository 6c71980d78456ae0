//! The hand wrench from joint torque readings, on the nominal model:
//!
//! ```text
//! tau_ext = tau_sensed - (M qdd + h + tau_f)        (nominal M, h, friction)
//! wrench  = (J^T)^+ tau_ext,  (J^T)^+ = (J J^T + lambda^2 I)^-1 J   (damped pseudo-inverse)
//! ```
//!
//! With `M qdd + h + tau_f = tau + J^T F_ext`, tau_ext = -J^T F_ext = J^T W where W = -F_ext is the
//! wrench the hand applies ON the handle (the project's convention). The sensed torque is taken to
//! be the motor torque; with sensors on the link side of the friction set
//! [`WrenchEstimatorConfig::sensed_includes_friction`] false. The joint acceleration is the
//! caller's estimate (or None: quasi-static, the inertial term dropped). The moving average of the
//! paper is the `wrench` service's, downstream.

use crate::dynamics::{BaseMotion, Wrench};
use crate::model::{ArmModel, Kinematics};
use crate::{DOF, JointVector, TaskJacobian, TaskVector};
use nalgebra::{Cholesky, Const, SMatrix, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WrenchEstimatorConfig {
    /// lambda of the damped pseudo-inverse, in the units of J (m): keeps the estimate bounded
    /// near singular configurations at the cost of a bias there, about (lambda / sigma_min)^2 of
    /// the wrench (sigma_min: J's smallest singular value; 0.1 in the pushing pose, where the bias
    /// is 0.1 % at 0.003).
    pub pinv_damping: f64,
    /// The sensed torque includes the joint friction (a motor-side sensor): subtract the nominal
    /// friction model. False for a link-side sensor.
    pub sensed_includes_friction: bool,
}

impl Default for WrenchEstimatorConfig {
    fn default() -> Self {
        Self {
            pinv_damping: 0.003,
            sensed_includes_friction: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum WrenchError {
    NonFinite { field: &'static str },
    InvalidConfig { reason: String },
    Singular,
}

impl fmt::Display for WrenchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WrenchError::NonFinite { field } => write!(f, "wrench estimate: {field} is not finite"),
            WrenchError::InvalidConfig { reason } => write!(f, "wrench estimator config: {reason}"),
            WrenchError::Singular => write!(f, "wrench estimate: J J^T + lambda^2 I is singular"),
        }
    }
}

impl std::error::Error for WrenchError {}

/// One estimate, in {A}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WrenchEstimate {
    /// The wrench the hand applies ON the handle (force, moment about the tool point).
    pub hand: Wrench,
    /// tau_sensed - modelled.
    pub external_torque_nm: JointVector,
}

#[derive(Debug, Clone, PartialEq)]
pub struct WrenchEstimator {
    model: ArmModel,
    config: WrenchEstimatorConfig,
}

impl WrenchEstimator {
    /// `model` is the nominal model.
    pub fn new(model: ArmModel, config: WrenchEstimatorConfig) -> Result<Self, WrenchError> {
        if !(config.pinv_damping.is_finite() && config.pinv_damping >= 0.0) {
            return Err(WrenchError::InvalidConfig {
                reason: format!(
                    "pinv_damping {} must be finite and >= 0",
                    config.pinv_damping
                ),
            });
        }
        Ok(Self { model, config })
    }

    pub fn model(&self) -> &ArmModel {
        &self.model
    }

    /// (J^T)^+ = (J J^T + lambda^2 I)^-1 J at a configuration: maps joint torques to the hand
    /// wrench (and sensor noise to its error).
    pub fn pinv_transpose(&self, k: &Kinematics) -> Result<SMatrix<f64, 6, DOF>, WrenchError> {
        pinv_transpose(&k.tool_jacobian(), self.config.pinv_damping)
    }

    /// The hand wrench from sensed joint torques at (q, qd), with the joint acceleration estimate
    /// `qdd` (None: quasi-static) and the base motion as estimated.
    pub fn estimate(
        &self,
        q: &JointVector,
        qd: &JointVector,
        qdd: Option<&JointVector>,
        tau_sensed: &JointVector,
        base: &BaseMotion,
    ) -> Result<WrenchEstimate, WrenchError> {
        let nf = |field| Err(WrenchError::NonFinite { field });
        if q.iter().any(|x| !x.is_finite()) {
            return nf("q_rad");
        }
        if qd.iter().any(|x| !x.is_finite()) {
            return nf("qd_radps");
        }
        if tau_sensed.iter().any(|x| !x.is_finite()) {
            return nf("tau_sensed_nm");
        }
        if qdd.is_some_and(|a| a.iter().any(|x| !x.is_finite())) {
            return nf("qdd_radps2");
        }
        if !base.is_finite() {
            return nf("base");
        }
        let k = self.model.kinematics(q);
        let zero = JointVector::zeros();
        let mut modelled = self
            .model
            .inverse_dynamics(&k, qd, qdd.unwrap_or(&zero), base, &Wrench::ZERO)
            .torque_nm;
        if self.config.sensed_includes_friction {
            modelled += self.model.friction_torque(qd);
        }
        let tau_ext = tau_sensed - modelled;
        let w: TaskVector = self.pinv_transpose(&k)? * tau_ext;
        Ok(WrenchEstimate {
            hand: Wrench {
                force_n: Vector3::new(w[0], w[1], w[2]),
                moment_nm: Vector3::new(w[3], w[4], w[5]),
            },
            external_torque_nm: tau_ext,
        })
    }
}

/// (J J^T + lambda^2 I)^-1 J.
pub fn pinv_transpose(j: &TaskJacobian, lambda: f64) -> Result<SMatrix<f64, 6, DOF>, WrenchError> {
    let mut a = j * j.transpose();
    for i in 0..6 {
        a[(i, i)] += lambda * lambda;
    }
    let chol = Cholesky::<f64, Const<6>>::new(a).ok_or(WrenchError::Singular)?;
    Ok(chol.solve(j))
}
