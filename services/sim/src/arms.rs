//! The arms as rigid multibody chains (`arm_model = "multibody"`): both 7-DoF arms of
//! `config/arms.toml` (through `armdyn`) on the leaning, yawing body, each hand held on its handle
//! by a stiff, damped grasp (a spring-damper between the tool point and the handle point).
//!
//! Truth and sensing:
//! - the file's kinematics, link masses (times `link_mass_scale`) and joint friction (times
//!   `friction_scale`) are the world's; the controllers have their own nominal model;
//! - motor torques are clamped to the file's effort limits; beyond a position limit a stiff,
//!   damped joint stop acts on the link;
//! - joint torque sensors sit on the link side of the friction (they read the motor torque minus
//!   the joint's friction), with a per-run bias and white noise; encoders are quantized with
//!   white noise on the velocity.
//!
//! Integration: linearly implicit Euler on each arm, `(M + dt B + dt J^T C J) dqd = dt (tau - h -
//! tau_f - tau_stop + J^T F)` with B the friction's and the stops' slope and C = dt K_g + D_g the
//! grasp's: the file's Coulomb smoothing gives the light wrist a friction rate of about 2e4 1/s
//! and the grasp a mode near 300 rad/s, both beyond an explicit 1 kHz step, both stable here. The
//! body's motion enters as [`BaseMotion`] (held over a step, its accelerations from the previous
//! step); what the arms add to the body's lumped model (their motion relative to the body and the
//! handle forces they transmit) is returned as a wrench at the ball centre, see
//! [`ArmsStep::wrench_on_body`].

use crate::error::SimError;
use crate::rng::Rng;
use armdyn::{ArmModel, ArmPair, BaseMotion, DOF, JointMatrix, JointVector, Kinematics, Wrench};
use nalgebra::{Cholesky, Const, Vector3};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Which arm model the plant runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArmModelKind {
    /// Massless force sources: the commanded task force acts at the handle (fast runs).
    #[default]
    ForceSource,
    /// Rigid 7-DoF chains driven by joint torques.
    Multibody,
}

/// `[arms]` of the truth robot file (and of a plant overlay).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArmPlantConfig {
    pub model: ArmModelKind,
    /// The arm description; None: the workspace's `config/arms.toml`.
    pub description: Option<PathBuf>,
    /// Truth link masses (and inertias) relative to the file's.
    pub link_mass_scale: f64,
    /// Truth joint friction (viscous and Coulomb) relative to the file's.
    pub friction_scale: f64,
    /// Grasp spring between tool point and handle point (per axis, isotropic).
    pub grasp_stiffness_n_per_m: f64,
    pub grasp_damping_ns_per_m: f64,
    /// Arm integration steps per plant step.
    pub substeps: usize,
    /// Joint stop beyond a position limit.
    pub stop_stiffness_nm_per_rad: f64,
    pub stop_damping_nms_per_rad: f64,
    /// Joint torque sensors: white noise and per-run bias per joint.
    pub torque_noise_std_nm: f64,
    pub torque_bias_std_nm: f64,
    /// Encoders: resolution (0: none) and white velocity noise.
    pub encoder_resolution_rad: f64,
    pub encoder_vel_std_radps: f64,
}

impl Default for ArmPlantConfig {
    fn default() -> Self {
        Self {
            model: ArmModelKind::ForceSource,
            description: None,
            link_mass_scale: 1.0,
            friction_scale: 1.0,
            grasp_stiffness_n_per_m: 20_000.0,
            grasp_damping_ns_per_m: 400.0,
            substeps: 1,
            stop_stiffness_nm_per_rad: 200.0,
            stop_damping_nms_per_rad: 2.0,
            torque_noise_std_nm: 0.05,
            torque_bias_std_nm: 0.03,
            // 17-bit absolute encoders.
            encoder_resolution_rad: std::f64::consts::TAU / 131_072.0,
            encoder_vel_std_radps: 0.002,
        }
    }
}

impl ArmPlantConfig {
    pub fn description_path(&self) -> PathBuf {
        self.description.clone().unwrap_or_else(|| {
            PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../config/arms.toml"
            ))
        })
    }

    pub fn validate(&self) -> Result<(), SimError> {
        for (name, v) in [
            ("link_mass_scale", self.link_mass_scale),
            ("friction_scale", self.friction_scale),
            ("grasp_stiffness_n_per_m", self.grasp_stiffness_n_per_m),
            ("grasp_damping_ns_per_m", self.grasp_damping_ns_per_m),
            ("stop_stiffness_nm_per_rad", self.stop_stiffness_nm_per_rad),
            ("stop_damping_nms_per_rad", self.stop_damping_nms_per_rad),
            ("torque_noise_std_nm", self.torque_noise_std_nm),
            ("torque_bias_std_nm", self.torque_bias_std_nm),
            ("encoder_resolution_rad", self.encoder_resolution_rad),
            ("encoder_vel_std_radps", self.encoder_vel_std_radps),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::InvalidParameter {
                    name,
                    value: v,
                    reason: "must be finite and >= 0",
                });
            }
        }
        if self.link_mass_scale <= 0.0 {
            return Err(SimError::InvalidParameter {
                name: "link_mass_scale",
                value: self.link_mass_scale,
                reason: "must be > 0",
            });
        }
        if !(1..=64).contains(&self.substeps) {
            return Err(SimError::InvalidParameter {
                name: "substeps",
                value: self.substeps as f64,
                reason: "must be within [1, 64]",
            });
        }
        Ok(())
    }

    /// The truth arms `[left, right]`: the file's, with the mass and friction scales; their
    /// shoulders must be where the robot's truth file puts them (`shoulder_height_m`).
    pub fn truth_models(&self, shoulder_height_m: f64) -> Result<[ArmModel; 2], SimError> {
        let path = self.description_path();
        let pair: ArmPair =
            armdyn::load_arms_at(&path, shoulder_height_m).map_err(SimError::Arms)?;
        Ok([pair.left, pair.right].map(|mut m| {
            m.scale_mass(self.link_mass_scale);
            m.friction.viscous_nms_per_rad *= self.friction_scale;
            m.friction.coulomb_nm *= self.friction_scale;
            m
        }))
    }
}

/// The joint state of both arms `[left, right]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmJointState {
    pub q_rad: [[f64; DOF]; 2],
    pub qd_radps: [[f64; DOF]; 2],
}

/// What the arms' sensors report, `[left, right]`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmJointMeasurement {
    pub q_rad: [[f64; DOF]; 2],
    pub qd_radps: [[f64; DOF]; 2],
    /// Link-side joint torque (motor torque minus the joint's friction), sensed.
    pub tau_sensed_nm: [[f64; DOF]; 2],
}

/// What evolves: joint states, held torques, the last grasp forces, the base's accelerations,
/// the sensors' biases and random stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmsSnapshot {
    pub joints: ArmJointState,
    pub tau_cmd_nm: [[f64; DOF]; 2],
    pub tau_applied_nm: [[f64; DOF]; 2],
    pub grasp_force_on_handle_a_n: [[f64; 3]; 2],
    pub base_accel: [[f64; 3]; 2],
    pub torque_bias_nm: [[f64; DOF]; 2],
    pub rng: Rng,
}

/// The handle as the arm sees it, relative to {A} (origin at the ball centre), in {A}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandleInA {
    pub pos_m: Vector3<f64>,
    /// Velocity relative to the (rotating) frame {A}.
    pub vel_mps: Vector3<f64>,
}

/// Result of one plant step of the arms, in {A}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmsStep {
    /// Force each hand applies on its handle, averaged over the step.
    pub force_on_handle_n: [Vector3<f64>; 2],
    /// What the arms add to the body's lumped model, moment about the ball centre: the wrench the
    /// arms exert on the body minus the wrench of the same arms locked in their pose (their weight
    /// and the base motion's inertial force are already in the lumped body, whose CoM follows the
    /// arms' CoM).
    pub wrench_on_body: Wrench,
}

/// Both arms, their grasps and their sensors.
#[derive(Debug, Clone)]
pub struct Arms {
    config: ArmPlantConfig,
    models: [ArmModel; 2],
    joints: ArmJointState,
    /// The kinematics at `joints` (kept with them): the step, the CoM, the truth and the sensors
    /// all read it, and recomputing it per reader was a third of the sim's time.
    kin: [Kinematics; 2],
    tau_cmd_nm: [JointVector; 2],
    tau_applied_nm: [JointVector; 2],
    grasp_force_on_handle_a_n: [Vector3<f64>; 2],
    /// Angular and linear acceleration of {A} (world axes) over the last step.
    base_accel: [[f64; 3]; 2],
    torque_bias_nm: [JointVector; 2],
    rng: Rng,
}

fn arr(v: &JointVector) -> [f64; DOF] {
    let mut a = [0.0; DOF];
    a.copy_from_slice(v.as_slice());
    a
}

impl Arms {
    pub fn new(
        config: ArmPlantConfig,
        shoulder_height_m: f64,
        seed: u64,
    ) -> Result<Self, SimError> {
        config.validate()?;
        let models = config.truth_models(shoulder_height_m)?;
        // Its own stream: the arms' sensors do not shift the other sensors' draws.
        let mut rng = Rng::new(seed ^ 0xA125_0000_0000_0007);
        let mut bias = [JointVector::zeros(); 2];
        for b in &mut bias {
            for j in 0..DOF {
                b[j] = rng.normal(config.torque_bias_std_nm);
            }
        }
        let mid = [models[0].mid_range(), models[1].mid_range()];
        let kin = [models[0].kinematics(&mid[0]), models[1].kinematics(&mid[1])];
        Ok(Self {
            joints: ArmJointState {
                q_rad: [arr(&mid[0]), arr(&mid[1])],
                qd_radps: [[0.0; DOF]; 2],
            },
            models,
            kin,
            config,
            tau_cmd_nm: [JointVector::zeros(); 2],
            tau_applied_nm: [JointVector::zeros(); 2],
            grasp_force_on_handle_a_n: [Vector3::zeros(); 2],
            base_accel: [[0.0; 3]; 2],
            torque_bias_nm: bias,
            rng,
        })
    }

    pub fn models(&self) -> &[ArmModel; 2] {
        &self.models
    }

    pub fn joints(&self) -> &ArmJointState {
        &self.joints
    }

    pub fn q(&self, arm: usize) -> JointVector {
        JointVector::from(self.joints.q_rad[arm])
    }

    pub fn qd(&self, arm: usize) -> JointVector {
        JointVector::from(self.joints.qd_radps[arm])
    }

    /// After every change of `joints`.
    fn refresh_kinematics(&mut self) {
        self.kin = [0, 1].map(|i| self.models[i].kinematics(&self.q(i)));
    }

    /// Places each tool point on its handle (inverse kinematics from the middle of the joint
    /// ranges), at rest, holding the grasp force at zero.
    pub fn place_on(&mut self, handles: &[Vector3<f64>; 2]) -> Result<(), SimError> {
        for (i, h) in handles.iter().enumerate() {
            let m = &self.models[i];
            // From a pose known to be reachable from the middle of the ranges (forward, out and
            // down from the shoulder), walked to the handle: IK from the middle straight to a low
            // handle ends on a joint limit.
            let side = if i == 0 { 1.0 } else { -1.0 };
            let from = Vector3::new(0.30, 0.25 * side, 0.845);
            let (mut q, _) = m.inverse_kinematics_position(&from, &m.mid_range(), 300);
            let mut err = f64::INFINITY;
            for s in 1..=20 {
                let t = from + (h - from) * (s as f64 / 20.0);
                (q, err) = m.inverse_kinematics_position(&t, &q, 300);
            }
            if err > 1e-4 {
                return Err(SimError::Arms(format!(
                    "the {} hand cannot reach its handle at {:.3?} m in {{A}} (IK error {err:.4} m)",
                    ["left", "right"][i],
                    h.as_slice()
                )));
            }
            self.joints.q_rad[i] = arr(&q);
            self.joints.qd_radps[i] = [0.0; DOF];
        }
        self.refresh_kinematics();
        Ok(())
    }

    /// Commanded joint torques `[left, right]`, held until the next; clamped to the efforts.
    pub fn command(&mut self, tau_nm: &[[f64; DOF]; 2]) -> Result<(), SimError> {
        crate::error::check_finite("arm joint torque command", tau_nm.as_flattened())?;
        for i in 0..2 {
            self.tau_cmd_nm[i] = JointVector::from(tau_nm[i]);
            self.tau_applied_nm[i] = self.models[i].clamp_torque(&self.tau_cmd_nm[i]).0;
        }
        Ok(())
    }

    /// Tool positions in {A}.
    pub fn tool_pos_a(&self) -> [Vector3<f64>; 2] {
        [0, 1].map(|i| self.kin[i].tool_pos_m)
    }

    /// Tool velocities relative to {A}.
    pub fn tool_vel_a(&self) -> [Vector3<f64>; 2] {
        [0, 1].map(|i| {
            (self.kin[i].tool_jacobian() * self.qd(i))
                .fixed_rows::<3>(0)
                .into_owned()
        })
    }

    /// CoM of each whole arm in {A}, and its mass.
    pub fn com_a(&self) -> ([Vector3<f64>; 2], f64) {
        let c = [0, 1].map(|i| self.models[i].arm_com_m(&self.kin[i]));
        (c, self.models[0].total_mass_kg())
    }

    /// Force each hand applied on its handle over the last step, {A}.
    pub fn force_on_handle_a(&self) -> [Vector3<f64>; 2] {
        self.grasp_force_on_handle_a_n
    }

    /// The base's accelerations measured over the last step: [angular, linear] in world axes.
    pub fn base_accel_world(&self) -> [[f64; 3]; 2] {
        self.base_accel
    }

    pub fn set_base_accel_world(&mut self, a: [[f64; 3]; 2]) {
        self.base_accel = a;
    }

    /// Joint stop torque (on the link) and its slope per joint, beyond the position limits.
    fn stop(&self, arm: usize, q: &JointVector, qd: &JointVector) -> (JointVector, JointVector) {
        let lim = &self.models[arm].limits;
        let (k, d) = (
            self.config.stop_stiffness_nm_per_rad,
            self.config.stop_damping_nms_per_rad,
        );
        let mut tau = JointVector::zeros();
        let mut slope = JointVector::zeros();
        for j in 0..DOF {
            let over = if q[j] > lim.upper_rad[j] {
                q[j] - lim.upper_rad[j]
            } else if q[j] < lim.lower_rad[j] {
                q[j] - lim.lower_rad[j]
            } else {
                continue;
            };
            // Resists, never pulls the joint into the stop.
            tau[j] = k * over + d * qd[j];
            if tau[j] * over < 0.0 {
                tau[j] = 0.0;
            }
            slope[j] = d;
        }
        (tau, slope)
    }

    // Long: one implicit step per arm with its grasp, the stops and the reaction on the body;
    // split, the shared Kinematics would be recomputed or passed through five signatures.
    /// Advances both arms by `dt_s` (in `substeps`) with the base moving as `base` and the
    /// handles as `handles` (both held over the step).
    pub fn step(
        &mut self,
        dt_s: f64,
        base: &BaseMotion,
        handles: &[HandleInA; 2],
    ) -> Result<ArmsStep, SimError> {
        let n = self.config.substeps;
        let h = dt_s / n as f64;
        let (kg, dg) = (
            self.config.grasp_stiffness_n_per_m,
            self.config.grasp_damping_ns_per_m,
        );
        let c = h * kg + dg;
        let mut out = ArmsStep {
            force_on_handle_n: [Vector3::zeros(); 2],
            wrench_on_body: Wrench::ZERO,
        };
        for i in 0..2 {
            let m = &self.models[i];
            let (mut q, mut qd) = (self.q(i), self.qd(i));
            let mut handle = handles[i].pos_m;
            let vh = handles[i].vel_mps;
            let mut k = self.kin[i];
            for sub in 0..n {
                if sub > 0 {
                    k = m.kinematics(&q);
                }
                let jv = k.tool_jacobian().fixed_rows::<3>(0).into_owned();
                let handle_next = handle + vh * h;
                // Grasp force ON the hand at the end of the substep, linearised in dqd.
                let f0 = -kg * (k.tool_pos_m + jv * qd * h - handle_next) - dg * (jv * qd - vh);
                let friction = m.friction_torque(&qd);
                let (stop, stop_slope) = self.stop(i, &q, &qd);
                let slope = JointVector::from_fn(|j, _| {
                    let s = m.friction.smoothing_radps.max(1e-9);
                    let x = qd[j] / s;
                    let sech2 = 1.0 / x.cosh().powi(2);
                    m.friction.viscous_nms_per_rad[j] + m.friction.coulomb_nm[j] / s * sech2
                }) + stop_slope;
                let bias = m
                    .inverse_dynamics(&k, &qd, &JointVector::zeros(), base, &Wrench::ZERO)
                    .torque_nm;
                let lhs: JointMatrix = m.mass_matrix(&k)
                    + JointMatrix::from_diagonal(&(slope * h))
                    + jv.transpose() * jv * (h * c);
                let rhs =
                    (self.tau_applied_nm[i] - bias - friction - stop + jv.transpose() * f0) * h;
                let dqd = Cholesky::<f64, Const<DOF>>::new(lhs)
                    .ok_or_else(|| {
                        SimError::Arms(format!(
                            "the {} arm's implicit step matrix is not positive definite",
                            ["left", "right"][i]
                        ))
                    })?
                    .solve(&rhs);
                let f1 = f0 - jv * dqd * c;
                let qdd = dqd / h;
                let full = m.inverse_dynamics(&k, &qd, &qdd, base, &Wrench::force(f1));
                let locked = m.inverse_dynamics(
                    &k,
                    &JointVector::zeros(),
                    &JointVector::zeros(),
                    base,
                    &Wrench::ZERO,
                );
                let w = 1.0 / n as f64;
                out.force_on_handle_n[i] -= f1 * w;
                out.wrench_on_body.force_n +=
                    (full.wrench_on_base.force_n - locked.wrench_on_base.force_n) * w;
                out.wrench_on_body.moment_nm +=
                    (full.wrench_on_base.moment_nm - locked.wrench_on_base.moment_nm) * w;
                qd += dqd;
                q += qd * h;
                handle = handle_next;
            }
            if q.iter().chain(qd.iter()).any(|v| !v.is_finite()) {
                return Err(SimError::Arms(format!(
                    "the {} arm's joint state became non-finite",
                    ["left", "right"][i]
                )));
            }
            self.joints.q_rad[i] = arr(&q);
            self.joints.qd_radps[i] = arr(&qd);
            self.kin[i] = m.kinematics(&q);
        }
        self.grasp_force_on_handle_a_n = out.force_on_handle_n;
        Ok(out)
    }

    /// The encoders and the joint torque sensors (noise drawn from the arms' own stream).
    pub fn measure(&mut self) -> ArmJointMeasurement {
        let mut m = ArmJointMeasurement::default();
        let res = self.config.encoder_resolution_rad;
        for i in 0..2 {
            let qd = self.qd(i);
            let link_side = self.tau_applied_nm[i] - self.models[i].friction_torque(&qd);
            for j in 0..DOF {
                let q = self.joints.q_rad[i][j];
                m.q_rad[i][j] = if res > 0.0 {
                    (q / res).round() * res
                } else {
                    q
                };
                m.qd_radps[i][j] = qd[j] + self.rng.normal(self.config.encoder_vel_std_radps);
                m.tau_sensed_nm[i][j] = link_side[j]
                    + self.torque_bias_nm[i][j]
                    + self.rng.normal(self.config.torque_noise_std_nm);
            }
        }
        m
    }

    pub fn snapshot(&self) -> ArmsSnapshot {
        ArmsSnapshot {
            joints: self.joints,
            tau_cmd_nm: self.tau_cmd_nm.map(|v| arr(&v)),
            tau_applied_nm: self.tau_applied_nm.map(|v| arr(&v)),
            grasp_force_on_handle_a_n: self.grasp_force_on_handle_a_n.map(|v| [v.x, v.y, v.z]),
            base_accel: self.base_accel,
            torque_bias_nm: self.torque_bias_nm.map(|v| arr(&v)),
            rng: self.rng,
        }
    }

    pub fn restore(&mut self, s: ArmsSnapshot) -> Result<(), SimError> {
        crate::error::check_finite(
            "checkpoint arm joints",
            &[
                s.joints.q_rad.as_flattened(),
                s.joints.qd_radps.as_flattened(),
                s.tau_cmd_nm.as_flattened(),
                s.tau_applied_nm.as_flattened(),
                s.grasp_force_on_handle_a_n.as_flattened(),
                s.base_accel.as_flattened(),
                s.torque_bias_nm.as_flattened(),
            ]
            .concat(),
        )?;
        self.joints = s.joints;
        self.tau_cmd_nm = s.tau_cmd_nm.map(JointVector::from);
        self.tau_applied_nm = s.tau_applied_nm.map(JointVector::from);
        self.grasp_force_on_handle_a_n = s.grasp_force_on_handle_a_n.map(Vector3::from);
        self.base_accel = s.base_accel;
        self.torque_bias_nm = s.torque_bias_nm.map(JointVector::from);
        self.rng = s.rng;
        self.refresh_kinematics();
        Ok(())
    }
}
