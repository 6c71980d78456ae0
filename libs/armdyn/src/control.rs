//! The paper's Eq. 4: task-space impedance control in joint torques, on a NOMINAL model (what the
//! controller believes the arm is, never the simulator's truth).
//!
//! The desired behaviour (Eq. 3) is `M_d e_dd + D e_d + K e = F_ext` with e = x - x_d the hand's
//! position error. Eq. 4 realises it as
//!
//! ```text
//! tau = J^T [ Lambda (xdd_d - Jdot qd) + mu + p + F_imp ] + N^T (tau_0 + h + tau_f)
//! Lambda = (J M^-1 J^T)^-1,   mu + p = Lambda J M^-1 (h + tau_f)   (h: Coriolis + gravity + base)
//! F_imp = -K e - D e_d        (translation)
//! N^T = I - J^T Lambda J M^-1 (the dynamically consistent null-space projector)
//! tau_0 = M [w_p^2 (q_0 - q) - 2 zeta_p w_p qd]   (posture for the redundant joint)
//! ```
//!
//! Rotation has zero stiffness (model notes); its task acceleration is `-kappa w` (the hand's
//! angular velocity decays at the rate kappa instead of drifting), so xdd_d above is
//! `[xdd_d; -kappa w]`.
//!
//! With the nominal model exact, the translation closes to `Lambda_v e_dd + D e_d + K e = F_ext`
//! with `Lambda_v = (J_v M^-1 J_v^T)^-1`: the law is Eq. 3 with M_d = Lambda, the only case in
//! which Eq. 4 as printed is exact (model notes, erratum 7). D is designed on Lambda_v for the
//! configured damping ratio, `D = zeta (Lambda_v^1/2 K^1/2 + K^1/2 Lambda_v^1/2)` (exact per axis
//! when Lambda_v and K commute), with Lambda_v's eigenvalues raised to
//! [`ImpedanceLawConfig::damping_inertia_floor_kg`] (0 by default; see
//! [`damping_design_inertia`]). With a configured M_d != Lambda
//! ([`ImpedanceLawConfig::desired_inertia_kg`]) the law takes the general form, with Lambda_v for
//! the translation: `F = Lambda (xdd_d - Jdot qd) + [Lambda_v M_d^-1 F_imp + (Lambda_v M_d^-1 - I)
//! F_ext_hat; 0] + mu + p`, which needs an estimate of F_ext (the wrench estimator's); without one
//! the steady displacement is `K^-1 M_d Lambda_v^-1 F_ext`, not `K^-1 F_ext`. Fed from the joint
//! torques (qdd by differences, a tick late) it holds F/K and zeta within 0.2 on a frictionless
//! arm; with joint friction the estimate carries the friction residual into the loop and the
//! response is no longer second-order: M_d = Lambda is the default.
//!
//! Damping ratio: with M_d = Lambda the closed loop is a coupled 3-DoF system (Lambda_v is far from
//! diagonal: a force along x moves the hand along y and z too, and excites all three modes); the
//! design above gives each of its modes the configured zeta. With M_d diagonal and F_ext fed back,
//! each axis of the impedance frame is its own second-order system with the configured zeta.
//!
//! The posture torque carries the model's bias into the null space too (`N^T (h + tau_f)`), so that
//! gravity does not drag the redundant joint; the sum is the same as compensating h + tau_f in joint
//! space. Joint limits: within `limit_margin_rad` of a position limit a joint is given the
//! acceleration `w_l^2 (edge - q) - 2 zeta_l w_l qd` (torque M a, added unprojected: the limits
//! come before the task), beyond its velocity limit `-rate (qd - v_max)`; the torques are then
//! clamped to the effort limits.
//!
//! Why accelerations and not joint gains in N m/rad: the wrist joint's inertia is about
//! 5e-4 kg m^2, so a joint damper of even 1 N m s/rad acting through a 500 Hz zero-order hold
//! (2 ms) exceeds I / dt and is stable only thanks to the plant's friction. Gains scaled by the
//! nominal M set rates (1/s), which stay far below 1/dt whatever the joint.
//!
//! Friction compensation is a positive velocity feedback through the same hold: a slope b
//! (viscous + Coulomb / smoothing) delayed by half a period acts like an added inertia of about
//! b dt / 2, twenty times the wrist's own at the file's friction. It leaves the dominant (slow)
//! impedance mode alone but slows and underdamps the two fast ones, which move the light wrist;
//! compensating less does not help (the passive friction then locks the wrist at that time scale).
//! A nominal friction above the true one would make the wrist unstable: estimate it low.

use crate::dynamics::BaseMotion;
use crate::model::{ArmModel, Kinematics};
use crate::{DOF, JointMatrix, JointVector, TaskJacobian, TaskMatrix, TaskVector};
use nalgebra::{Cholesky, Const, Matrix3, SMatrix, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Gains and limits of the law. Translational gains are diagonal in the impedance frame
/// ([`ImpedanceInput::impedance_frame`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImpedanceLawConfig {
    /// K per axis (config/robot.toml [arm.impedance]: Kx = Ky 300-500, Kz about 1000 N/m).
    pub stiffness_n_per_m: [f64; 3],
    /// zeta of the closed loop per axis of the impedance frame (the project's: the lateral axis
    /// damped harder than the others, config/robot.toml `lateral_damping_ratio`).
    pub damping_ratio: [f64; 3],
    /// M_d per axis; None: M_d = Lambda (Eq. 4 as printed).
    pub desired_inertia_kg: Option<[f64; 3]>,
    /// Saturation of the spring-damper force per axis.
    pub force_limit_n: [f64; 3],
    /// Rotation: zero stiffness in the model notes (the hand's orientation is left free). As an
    /// angular acceleration per rad of orientation error, used only with a target orientation.
    pub rotational_stiffness_per_s2: f64,
    /// kappa: the hand's angular velocity decays at this rate (0: undamped, it drifts).
    pub rotational_damping_per_s: f64,
    /// q_0 of the posture task; None: the middle of each joint's range.
    pub posture_rad: Option<[f64; DOF]>,
    /// w_p and zeta_p of the posture task (in the null space).
    pub posture_frequency_radps: f64,
    pub posture_damping_ratio: f64,
    /// Width of the zone inside each position limit where the limit spring acts.
    pub limit_margin_rad: f64,
    /// w_l and zeta_l of the limit spring.
    pub limit_frequency_radps: f64,
    pub limit_damping_ratio: f64,
    /// Rate at which a joint's speed beyond its velocity limit is damped.
    pub velocity_limit_rate_per_s: f64,
    /// Added to J M^-1 J^T (times its largest diagonal entry) before inverting: bounds Lambda
    /// near singular configurations.
    pub lambda_regularization: f64,
    /// With M_d = Lambda: the inertia the damping is designed on is Lambda_v with its eigenvalues
    /// raised to at least this, kg (0: Lambda_v itself). See [`damping_design_inertia`] for why.
    pub damping_inertia_floor_kg: f64,
}

impl Default for ImpedanceLawConfig {
    fn default() -> Self {
        Self {
            stiffness_n_per_m: [400.0, 400.0, 1000.0],
            damping_ratio: [0.8; 3],
            desired_inertia_kg: None,
            force_limit_n: [60.0, 60.0, 80.0],
            rotational_stiffness_per_s2: 0.0,
            rotational_damping_per_s: 20.0,
            posture_rad: None,
            posture_frequency_radps: 8.0,
            posture_damping_ratio: 1.0,
            limit_margin_rad: 0.1,
            limit_frequency_radps: 30.0,
            limit_damping_ratio: 1.0,
            velocity_limit_rate_per_s: 50.0,
            lambda_regularization: 1e-6,
            damping_inertia_floor_kg: 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum ControlError {
    NonFinite {
        field: &'static str,
    },
    InvalidConfig {
        field: &'static str,
        reason: String,
    },
    /// The nominal mass matrix or J M^-1 J^T failed its factorisation.
    Singular {
        what: &'static str,
    },
}

impl fmt::Display for ControlError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ControlError::NonFinite { field } => write!(f, "impedance law: {field} is not finite"),
            ControlError::InvalidConfig { field, reason } => {
                write!(f, "impedance law config: {field}: {reason}")
            }
            ControlError::Singular { what } => write!(f, "impedance law: {what} is singular"),
        }
    }
}

impl std::error::Error for ControlError {}

/// One tick's measurements and targets, in {A}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpedanceInput {
    pub q_rad: JointVector,
    pub qd_radps: JointVector,
    /// The body's motion as the robot estimates it (gravity at least).
    pub base: BaseMotion,
    pub target_pos_m: Vector3<f64>,
    pub target_vel_mps: Vector3<f64>,
    pub target_acc_mps2: Vector3<f64>,
    /// Orientation of the impedance frame in {A}: K, D and the force limits are per axis of it
    /// (the project's {B}, z vertical, is {A} turned back by the lean).
    pub impedance_frame: Matrix3<f64>,
    /// Target hand orientation, used only with a rotational stiffness.
    pub target_rot: Option<Matrix3<f64>>,
    /// Estimated force ON the hand, F_ext (used only with a configured M_d; None: zero).
    pub external_force_on_hand_n: Option<Vector3<f64>>,
}

impl ImpedanceInput {
    /// A fixed target at `target_pos_m`, upright base at rest.
    pub fn hold(q: JointVector, qd: JointVector, target_pos_m: Vector3<f64>, g_mps2: f64) -> Self {
        Self {
            q_rad: q,
            qd_radps: qd,
            base: BaseMotion::upright(g_mps2),
            target_pos_m,
            target_vel_mps: Vector3::zeros(),
            target_acc_mps2: Vector3::zeros(),
            impedance_frame: Matrix3::identity(),
            target_rot: None,
            external_force_on_hand_n: None,
        }
    }
}

/// The commanded torques and what went into them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpedanceOutput {
    /// Joint torques to command, within the effort limits.
    pub torque_nm: JointVector,
    /// Joints whose torque was clamped.
    pub saturated: [bool; DOF],
    /// Joints whose position-limit zone or velocity limit was active.
    pub limit_active: [bool; DOF],
    /// Hand position and velocity per the nominal model.
    pub hand_pos_m: Vector3<f64>,
    pub hand_vel_mps: Vector3<f64>,
    /// The translational spring-damper force F_imp (after its limit) in {A}.
    pub impedance_force_n: Vector3<f64>,
    pub force_limited: bool,
    /// The task-space force mapped by J^T.
    pub task_force: TaskVector,
    /// Lambda_v = (J_v M^-1 J_v^T)^-1: the translational inertia the damping is designed on.
    pub lambda_translational_kg: Matrix3<f64>,
}

/// The law with its nominal model.
#[derive(Debug, Clone, PartialEq)]
pub struct ImpedanceLaw {
    model: ArmModel,
    config: ImpedanceLawConfig,
    posture: JointVector,
}

fn check_nonneg(field: &'static str, v: f64) -> Result<(), ControlError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ControlError::InvalidConfig {
            field,
            reason: format!("{v} must be finite and >= 0"),
        })
    }
}

/// The square root of the inertia the damping is designed on: Lambda_v (symmetric positive
/// semi-definite) with its eigenvalues raised to at least `floor_kg`.
///
/// Why a floor: the URDF arm's Lambda_v has light directions (0.15 and 0.55 kg at the handles,
/// 6-8 kg along the third), so a damper designed on it is 12-24 N s/m there, while the hand drives
/// a handle that the whole robot (about 93 kg, on the arms' 2 x 400 N/m lateral spring: a 2.9 rad/s
/// mode) pushes through it. That mode then had far less damping than with the force-source arms'
/// law (64 N s/m from a 4 kg effective mass) and, with the multibody arms, the pushing loop grew a
/// sideways lean oscillation in every turn. The floor leaves the arm's heavy modes at the
/// configured zeta and overdamps its light, fast ones (their rate D / lambda stays below 1/dt).
pub fn damping_design_inertia(lambda_v: &Matrix3<f64>, floor_kg: f64) -> Matrix3<f64> {
    let e = SymmetricEigen::new(*lambda_v);
    let d = Matrix3::from_diagonal(&e.eigenvalues.map(|x| x.max(floor_kg).max(0.0).sqrt()));
    e.eigenvectors * d * e.eigenvectors.transpose()
}

fn finite<const R: usize>(v: &nalgebra::SVector<f64, R>) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn stack(a: &Vector3<f64>, b: &Vector3<f64>) -> TaskVector {
    TaskVector::new(a.x, a.y, a.z, b.x, b.y, b.z)
}

impl ImpedanceLaw {
    /// `model` is the controller's nominal model.
    pub fn new(model: ArmModel, config: ImpedanceLawConfig) -> Result<Self, ControlError> {
        for v in config.stiffness_n_per_m {
            check_nonneg("stiffness_n_per_m", v)?;
        }
        for v in config.force_limit_n {
            check_nonneg("force_limit_n", v)?;
        }
        if let Some(md) = config.desired_inertia_kg {
            for v in md {
                if !(v.is_finite() && v > 0.0) {
                    return Err(ControlError::InvalidConfig {
                        field: "desired_inertia_kg",
                        reason: format!("{v} must be finite and > 0"),
                    });
                }
            }
        }
        for v in config.damping_ratio {
            check_nonneg("damping_ratio", v)?;
        }
        for (field, v) in [
            (
                "rotational_stiffness_per_s2",
                config.rotational_stiffness_per_s2,
            ),
            ("rotational_damping_per_s", config.rotational_damping_per_s),
            ("posture_frequency_radps", config.posture_frequency_radps),
            ("posture_damping_ratio", config.posture_damping_ratio),
            ("limit_margin_rad", config.limit_margin_rad),
            ("limit_frequency_radps", config.limit_frequency_radps),
            ("limit_damping_ratio", config.limit_damping_ratio),
            (
                "velocity_limit_rate_per_s",
                config.velocity_limit_rate_per_s,
            ),
            ("lambda_regularization", config.lambda_regularization),
            ("damping_inertia_floor_kg", config.damping_inertia_floor_kg),
        ] {
            check_nonneg(field, v)?;
        }
        let posture = match config.posture_rad {
            Some(p) => {
                let p = JointVector::from(p);
                Self::check_posture(&model, &p)?;
                p
            }
            None => model.mid_range(),
        };
        Ok(Self {
            model,
            config,
            posture,
        })
    }

    fn check_posture(model: &ArmModel, p: &JointVector) -> Result<(), ControlError> {
        if !finite(p) {
            return Err(ControlError::InvalidConfig {
                field: "posture_rad",
                reason: "not finite".into(),
            });
        }
        model
            .check_limits(p)
            .map_err(|v| ControlError::InvalidConfig {
                field: "posture_rad",
                reason: format!(
                    "joint {} at {} rad is outside [{}, {}]",
                    v.joint, v.value_rad, v.lower_rad, v.upper_rad
                ),
            })
    }

    pub fn model(&self) -> &ArmModel {
        &self.model
    }

    pub fn config(&self) -> &ImpedanceLawConfig {
        &self.config
    }

    /// Changes the posture target q_0 (e.g. to the pose the arm starts in).
    pub fn set_posture(&mut self, q0: JointVector) -> Result<(), ControlError> {
        Self::check_posture(&self.model, &q0)?;
        self.posture = q0;
        Ok(())
    }

    pub fn posture(&self) -> &JointVector {
        &self.posture
    }

    /// The joint torques of one tick (Eq. 4): the task-space quantities, the translational
    /// impedance force, the rotation's damping, the task force, the posture in the null space and
    /// the joint limits.
    pub fn torque(&self, inp: &ImpedanceInput) -> Result<ImpedanceOutput, ControlError> {
        check_input(inp)?;
        let (q, qd) = (&inp.q_rad, &inp.qd_radps);
        let ts = self.task_space(q, qd, &inp.base)?;
        let imp = self.impedance_force(inp, &ts);
        let acc_rot = self.rotation_acceleration(inp, &ts);
        let task_force = self.task_force(inp, &ts, &imp, acc_rot);
        let tau_task = ts.j.transpose() * task_force;
        let tau_null = self.null_space_posture(q, qd, &ts);
        let (acc_lim, limit_active) = self.limit_acceleration(q, qd);
        let tau_lim = ts.mass * acc_lim;

        let (torque_nm, saturated) = self.model.clamp_torque(&(tau_task + tau_null + tau_lim));
        Ok(ImpedanceOutput {
            torque_nm,
            saturated,
            limit_active,
            hand_pos_m: ts.x,
            hand_vel_mps: ts.v,
            impedance_force_n: imp.f_imp,
            force_limited: imp.force_limited,
            task_force,
            lambda_translational_kg: ts.lambda_v,
        })
    }

    /// The model's quantities at (q, qd): Jacobian, mass matrix, operational-space inertia, bias,
    /// and the hand's pose and velocity.
    fn task_space(
        &self,
        q: &JointVector,
        qd: &JointVector,
        base: &BaseMotion,
    ) -> Result<TaskSpace, ControlError> {
        let cfg = &self.config;
        let m = &self.model;
        let k = m.kinematics(q);
        let j = k.tool_jacobian();
        let mass = m.mass_matrix(&k);
        let chol = Cholesky::<f64, Const<DOF>>::new(mass).ok_or(ControlError::Singular {
            what: "the mass matrix",
        })?;
        let y = chol.solve(&j.transpose()); // M^-1 J^T
        let mut a = j * y; // Lambda^-1
        let reg = cfg.lambda_regularization * a.diagonal().max();
        for i in 0..6 {
            a[(i, i)] += reg;
        }
        let lambda: TaskMatrix = Cholesky::<f64, Const<6>>::new(a)
            .ok_or(ControlError::Singular { what: "J M^-1 J^T" })?
            .inverse();
        let lambda_v = a
            .fixed_view::<3, 3>(0, 0)
            .into_owned()
            .try_inverse()
            .ok_or(ControlError::Singular {
                what: "J_v M^-1 J_v^T",
            })?;
        let h = m.bias_torque(&k, qd, base);
        let tau_f = m.friction_torque(qd);
        let bias = h + tau_f;
        let jdqd = k.tool_jdot_qdot(qd);
        let xd = j * qd;
        let x = k.tool_pos_m;
        let v = xd.fixed_rows::<3>(0).into_owned();
        let w = xd.fixed_rows::<3>(3).into_owned();
        Ok(TaskSpace {
            k,
            j,
            mass,
            y,
            lambda,
            lambda_v,
            bias,
            jdqd,
            x,
            v,
            w,
        })
    }

    /// Translational spring-damper in the impedance frame, force limited per axis.
    fn impedance_force(&self, inp: &ImpedanceInput, ts: &TaskSpace) -> ImpedanceForce {
        let cfg = &self.config;
        let r = inp.impedance_frame;
        let e = r.transpose() * (ts.x - inp.target_pos_m);
        let ed = r.transpose() * (ts.v - inp.target_vel_mps);
        let kdiag = Vector3::from(cfg.stiffness_n_per_m);
        let mut f_local = match cfg.desired_inertia_kg {
            None => {
                let sl = damping_design_inertia(
                    &(r.transpose() * ts.lambda_v * r),
                    cfg.damping_inertia_floor_kg,
                );
                let sk = Matrix3::from_diagonal(&kdiag.map(f64::sqrt));
                // sqrt(zeta) on both sides: symmetric, and 2 zeta_i sqrt(k_i lambda_i) on a
                // diagonal design inertia.
                let sz = Matrix3::from_diagonal(&Vector3::from(cfg.damping_ratio).map(f64::sqrt));
                let d = sz * (sl * sk + sk * sl) * sz;
                -kdiag.component_mul(&e) - d * ed
            }
            Some(md) => {
                let d =
                    Vector3::from_fn(|i, _| 2.0 * cfg.damping_ratio[i] * (kdiag[i] * md[i]).sqrt());
                -kdiag.component_mul(&e) - d.component_mul(&ed)
            }
        };
        let mut force_limited = false;
        for i in 0..3 {
            let lim = cfg.force_limit_n[i];
            if f_local[i].abs() > lim {
                f_local[i] = f_local[i].clamp(-lim, lim);
                force_limited = true;
            }
        }
        ImpedanceForce {
            f_local,
            f_imp: r * f_local,
            force_limited,
        }
    }

    /// Rotation: zero stiffness by default, the angular velocity decays at kappa.
    fn rotation_acceleration(&self, inp: &ImpedanceInput, ts: &TaskSpace) -> Vector3<f64> {
        let cfg = &self.config;
        let mut acc_rot = -ts.w * cfg.rotational_damping_per_s;
        if cfg.rotational_stiffness_per_s2 > 0.0
            && let Some(rd) = inp.target_rot
        {
            let err = nalgebra::Rotation3::from_matrix(&(rd * ts.k.tool_rot.transpose()));
            acc_rot += err.scaled_axis() * cfg.rotational_stiffness_per_s2;
        }
        acc_rot
    }

    /// The task-space force: Lambda (xdd_d - Jdot qd) + mu + p + the translational force.
    fn task_force(
        &self,
        inp: &ImpedanceInput,
        ts: &TaskSpace,
        imp: &ImpedanceForce,
        acc_rot: Vector3<f64>,
    ) -> TaskVector {
        // mu + p: the bias seen in the task space, Lambda J M^-1 (h + tau_f).
        let mu_p = ts.lambda * (ts.y.transpose() * ts.bias);
        let translational = match self.config.desired_inertia_kg {
            None => imp.f_imp,
            Some(md) => {
                // The translational force Lambda_v M_d^-1 (F_imp + F_ext_hat) - F_ext_hat closes
                // the translation to M_d e_dd + D e_d + K e = F_ext + M_d Lambda_v^-1 (F_ext -
                // F_ext_hat), and vanishes with F_imp + F_ext at rest, so that it never drives
                // the free rotation (shaping the 6-D acceleration instead would).
                let r = inp.impedance_frame;
                let fe = inp.external_force_on_hand_n.unwrap_or_else(Vector3::zeros);
                ts.lambda_v
                    * (r * (imp.f_local + r.transpose() * fe).component_div(&Vector3::from(md)))
                    - fe
            }
        };
        let acc = stack(&inp.target_acc_mps2, &acc_rot) - ts.jdqd;
        ts.lambda * acc + mu_p + stack(&translational, &Vector3::zeros())
    }

    /// Posture in the null space, with the bias's null-space part.
    fn null_space_posture(&self, q: &JointVector, qd: &JointVector, ts: &TaskSpace) -> JointVector {
        let cfg = &self.config;
        let (wp, zp) = (cfg.posture_frequency_radps, cfg.posture_damping_ratio);
        let tau0 = ts.mass * ((self.posture - q) * (wp * wp) - qd * (2.0 * zp * wp)) + ts.bias;
        tau0 - ts.j.transpose() * (ts.lambda * (ts.y.transpose() * tau0))
    }

    /// Limits, as joint accelerations (to be applied unprojected), and which joints they hold.
    fn limit_acceleration(&self, q: &JointVector, qd: &JointVector) -> (JointVector, [bool; DOF]) {
        let cfg = &self.config;
        let mut acc_lim = JointVector::zeros();
        let mut limit_active = [false; DOF];
        let lim = &self.model.limits;
        let (wl, zl) = (cfg.limit_frequency_radps, cfg.limit_damping_ratio);
        for i in 0..DOF {
            let lo = lim.lower_rad[i] + cfg.limit_margin_rad;
            let hi = lim.upper_rad[i] - cfg.limit_margin_rad;
            let edge = if q[i] < lo {
                Some(lo)
            } else if q[i] > hi {
                Some(hi)
            } else {
                None
            };
            if let Some(edge) = edge {
                acc_lim[i] += wl * wl * (edge - q[i]) - 2.0 * zl * wl * qd[i];
                limit_active[i] = true;
            }
            let vmax = lim.velocity_radps[i];
            if qd[i].abs() > vmax {
                acc_lim[i] -= cfg.velocity_limit_rate_per_s * (qd[i] - vmax * qd[i].signum());
                limit_active[i] = true;
            }
        }
        (acc_lim, limit_active)
    }
}

/// Checks that every input is finite, naming the first that is not.
fn check_input(inp: &ImpedanceInput) -> Result<(), ControlError> {
    let nf = |field| Err(ControlError::NonFinite { field });
    if !finite(&inp.q_rad) {
        return nf("q_rad");
    }
    if !finite(&inp.qd_radps) {
        return nf("qd_radps");
    }
    if !inp.base.is_finite() {
        return nf("base");
    }
    if !(finite(&inp.target_pos_m) && finite(&inp.target_vel_mps) && finite(&inp.target_acc_mps2)) {
        return nf("target");
    }
    if inp.impedance_frame.iter().any(|x| !x.is_finite()) {
        return nf("impedance_frame");
    }
    if inp
        .target_rot
        .is_some_and(|r| r.iter().any(|x| !x.is_finite()))
    {
        return nf("target_rot");
    }
    if let Some(f) = inp.external_force_on_hand_n
        && !finite(&f)
    {
        return nf("external_force_on_hand_n");
    }
    Ok(())
}

/// The nominal model's quantities at one tick's state.
struct TaskSpace {
    k: Kinematics,
    /// Tool Jacobian [linear; angular].
    j: TaskJacobian,
    /// Mass matrix M.
    mass: JointMatrix,
    /// M^-1 J^T.
    y: SMatrix<f64, DOF, 6>,
    /// Lambda = (J M^-1 J^T)^-1 (regularised).
    lambda: TaskMatrix,
    /// Lambda_v = (J_v M^-1 J_v^T)^-1.
    lambda_v: Matrix3<f64>,
    /// h + tau_f (Coriolis, gravity, base motion and friction).
    bias: JointVector,
    /// Jdot qd.
    jdqd: TaskVector,
    /// Hand position, linear and angular velocity.
    x: Vector3<f64>,
    v: Vector3<f64>,
    w: Vector3<f64>,
}

/// The translational impedance force.
struct ImpedanceForce {
    /// In the impedance frame, after the force limit.
    f_local: Vector3<f64>,
    /// In {A}.
    f_imp: Vector3<f64>,
    force_limited: bool,
}
