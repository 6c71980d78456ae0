//! Rigid-body dynamics of an arm on a moving base: inverse dynamics (recursive Newton-Euler) with
//! the wrench the arm exerts on its base, the joint-space mass matrix (composite rigid bodies), the
//! bias h (Coriolis, centrifugal, gravity and base-motion terms), forward dynamics by Cholesky, and
//! the energies used to check them.
//!
//! Everything here is the rigid chain only: joint friction ([`ArmModel::friction_torque`]) is the
//! caller's to add or subtract, so that the equation of motion reads
//! `M(q) qdd + h(q, qd, base) + tau_f(qd) = tau + J^T F_ext`.
//!
//! All vectors are in {A} coordinates (see the crate docs); the recursions run in {A} too, which is
//! valid for a rotating {A} because each vector is the inertial quantity expressed in {A} at the
//! instant.

use crate::model::{ArmModel, Kinematics};
use crate::{DOF, JointMatrix, JointVector};
use nalgebra::{Cholesky, Const, Matrix3, Vector3};
use std::fmt;

/// The motion of the base frame {A} (the robot body), as inertial quantities in {A} coordinates.
/// The base's linear velocity does not enter the arm's dynamics (Galilean invariance) and is not
/// asked for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseMotion {
    /// Angular velocity of {A}.
    pub angular_velocity_radps: Vector3<f64>,
    /// Its time derivative (the same in inertial and {A} coordinates).
    pub angular_acceleration_radps2: Vector3<f64>,
    /// Inertial acceleration of the origin of {A} (the ball centre).
    pub linear_acceleration_mps2: Vector3<f64>,
    /// Gravity (upright base: [0, 0, -g]; a leaning base sees it tilted).
    pub gravity_mps2: Vector3<f64>,
}

impl BaseMotion {
    /// A base at rest that sees `gravity_mps2`.
    pub fn at_rest(gravity_mps2: Vector3<f64>) -> Self {
        Self {
            angular_velocity_radps: Vector3::zeros(),
            angular_acceleration_radps2: Vector3::zeros(),
            linear_acceleration_mps2: Vector3::zeros(),
            gravity_mps2,
        }
    }

    /// An upright base at rest, gravity `g_mps2` down its z axis.
    pub fn upright(g_mps2: f64) -> Self {
        Self::at_rest(Vector3::new(0.0, 0.0, -g_mps2))
    }

    /// A base at rest without gravity.
    pub fn free() -> Self {
        Self::at_rest(Vector3::zeros())
    }

    pub fn is_finite(&self) -> bool {
        [
            self.angular_velocity_radps,
            self.angular_acceleration_radps2,
            self.linear_acceleration_mps2,
            self.gravity_mps2,
        ]
        .iter()
        .all(|v| v.iter().all(|x| x.is_finite()))
    }
}

/// A force and a moment, in {A} coordinates; the point the moment is taken about is stated where a
/// wrench is used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wrench {
    pub force_n: Vector3<f64>,
    pub moment_nm: Vector3<f64>,
}

impl Wrench {
    pub const ZERO: Wrench = Wrench {
        force_n: Vector3::new(0.0, 0.0, 0.0),
        moment_nm: Vector3::new(0.0, 0.0, 0.0),
    };

    /// A pure force.
    pub fn force(force_n: Vector3<f64>) -> Self {
        Self {
            force_n,
            moment_nm: Vector3::zeros(),
        }
    }
}

/// Result of inverse dynamics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InverseDynamics {
    /// Joint torques that produce the given motion (rigid chain; no friction).
    pub torque_nm: JointVector,
    /// The wrench the arm (moving bodies and mounted links) exerts on the base, moment about the
    /// origin of {A}: minus the wrench the base must supply for the arm's motion and weight.
    pub wrench_on_base: Wrench,
}

/// Result of forward dynamics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForwardDynamics {
    pub qdd_radps2: JointVector,
    /// As [`InverseDynamics::wrench_on_base`], for the motion that results.
    pub wrench_on_base: Wrench,
}

#[derive(Debug, Clone, PartialEq)]
pub enum DynamicsError {
    /// The mass matrix failed its Cholesky factorisation (bad mass properties or NaN angles).
    MassMatrixNotPositiveDefinite,
}

impl fmt::Display for DynamicsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DynamicsError::MassMatrixNotPositiveDefinite => {
                write!(f, "the arm's mass matrix is not positive definite")
            }
        }
    }
}

impl std::error::Error for DynamicsError {}

impl ArmModel {
    /// Recursive Newton-Euler: the joint torques for `qdd` at (q, qd) on a base moving as `base`,
    /// with the wrench `ext` applied ON the tool by the environment (moment about the tool point),
    /// and the wrench the arm then exerts on its base.
    ///
    /// Gravity enters as an upward acceleration of the base (a_0 = a_base - g).
    pub fn inverse_dynamics(
        &self,
        k: &Kinematics,
        qd: &JointVector,
        qdd: &JointVector,
        base: &BaseMotion,
        ext: &Wrench,
    ) -> InverseDynamics {
        let w0 = base.angular_velocity_radps;
        let wd0 = base.angular_acceleration_radps2;
        let a0 = base.linear_acceleration_mps2 - base.gravity_mps2;
        let (mut w, mut wd, mut a, mut o) = (w0, wd0, a0, Vector3::zeros());
        // Per body: F = m a_c and its moment about the origin of {A}, N + c x F.
        let mut force = [Vector3::zeros(); DOF];
        let mut moment = [Vector3::zeros(); DOF];
        for i in 0..DOF {
            let r = k.pos_m[i] - o;
            a += wd.cross(&r) + w.cross(&w.cross(&r));
            let s = k.axis[i] * qd[i];
            wd += w.cross(&s) + k.axis[i] * qdd[i];
            w += s;
            o = k.pos_m[i];
            let rc = k.com_m[i] - o;
            let ac = a + wd.cross(&rc) + w.cross(&w.cross(&rc));
            let f = ac * k.mass_kg[i];
            let n = k.inertia_kgm2[i] * wd + w.cross(&(k.inertia_kgm2[i] * w));
            force[i] = f;
            moment[i] = n + k.com_m[i].cross(&f);
        }
        // Backward: the wrench body i-1 exerts on bodies i.. is the sum of their inertial wrenches
        // less the external one; joint i takes its component about its axis, through its origin.
        let mut f = -ext.force_n;
        let mut n = -(ext.moment_nm + k.tool_pos_m.cross(&ext.force_n));
        let mut tau = JointVector::zeros();
        for i in (0..DOF).rev() {
            f += force[i];
            n += moment[i];
            tau[i] = k.axis[i].dot(&(n - k.pos_m[i].cross(&f)));
        }
        let mb = self.mounted();
        if mb.mass_kg > 0.0 {
            let c = mb.com_m;
            let ac = a0 + wd0.cross(&c) + w0.cross(&w0.cross(&c));
            let fm = ac * mb.mass_kg;
            let i = mb.inertia_com_kgm2;
            f += fm;
            n += i * wd0 + w0.cross(&(i * w0)) + c.cross(&fm);
        }
        InverseDynamics {
            torque_nm: tau,
            wrench_on_base: Wrench {
                force_n: -f,
                moment_nm: -n,
            },
        }
    }

    /// h(q, qd, base): Coriolis, centrifugal, gravity and base-motion torques (inverse dynamics at
    /// zero joint acceleration).
    pub fn bias_torque(&self, k: &Kinematics, qd: &JointVector, base: &BaseMotion) -> JointVector {
        self.inverse_dynamics(k, qd, &JointVector::zeros(), base, &Wrench::ZERO)
            .torque_nm
    }

    /// g(q): the torques that hold the arm still against `gravity_mps2` ({A}).
    pub fn gravity_torque(&self, k: &Kinematics, gravity_mps2: &Vector3<f64>) -> JointVector {
        self.bias_torque(
            k,
            &JointVector::zeros(),
            &BaseMotion::at_rest(*gravity_mps2),
        )
    }

    /// Joint friction at `qd` (the model's own [`crate::JointFriction`]).
    pub fn friction_torque(&self, qd: &JointVector) -> JointVector {
        self.friction.torque(qd)
    }

    /// M(q) by the composite-rigid-body algorithm: the composite of bodies i.. (mass, first
    /// moment, inertia about the origin of {A}) given a unit acceleration about joint i, seen by
    /// joints j <= i.
    pub fn mass_matrix(&self, k: &Kinematics) -> JointMatrix {
        let mut h = JointMatrix::zeros();
        let mut m = 0.0;
        let mut mc = Vector3::zeros();
        let mut io = Matrix3::zeros();
        for i in (0..DOF).rev() {
            let c = k.com_m[i];
            let mi = k.mass_kg[i];
            m += mi;
            mc += c * mi;
            io += k.inertia_kgm2[i]
                + (Matrix3::identity() * c.norm_squared() - c * c.transpose()) * mi;
            let z = k.axis[i];
            let o = k.pos_m[i];
            let f = z.cross(&(mc - o * m));
            let n = io * z - mc.cross(&z.cross(&o));
            for j in 0..=i {
                let v = k.axis[j].dot(&(n - k.pos_m[j].cross(&f)));
                h[(i, j)] = v;
                h[(j, i)] = v;
            }
        }
        h
    }

    /// qdd = M^-1 (tau - h + J^T F_ext) by Cholesky: `tau` is the net joint torque on the rigid
    /// chain (for the plant: motor torque minus [`ArmModel::friction_torque`]).
    pub fn joint_acceleration(
        &self,
        k: &Kinematics,
        qd: &JointVector,
        tau: &JointVector,
        base: &BaseMotion,
        ext: &Wrench,
    ) -> Result<JointVector, DynamicsError> {
        let h = self
            .inverse_dynamics(k, qd, &JointVector::zeros(), base, ext)
            .torque_nm;
        let chol = Cholesky::<f64, Const<DOF>>::new(self.mass_matrix(k))
            .ok_or(DynamicsError::MassMatrixNotPositiveDefinite)?;
        Ok(chol.solve(&(tau - h)))
    }

    /// [`ArmModel::joint_acceleration`] and the wrench the arm then exerts on its base.
    pub fn forward_dynamics(
        &self,
        k: &Kinematics,
        qd: &JointVector,
        tau: &JointVector,
        base: &BaseMotion,
        ext: &Wrench,
    ) -> Result<ForwardDynamics, DynamicsError> {
        let qdd = self.joint_acceleration(k, qd, tau, base, ext)?;
        let id = self.inverse_dynamics(k, qd, &qdd, base, ext);
        Ok(ForwardDynamics {
            qdd_radps2: qdd,
            wrench_on_base: id.wrench_on_base,
        })
    }

    /// Velocity of each body's CoM and its angular velocity, relative to the base, in {A}.
    pub fn body_velocities(
        &self,
        k: &Kinematics,
        qd: &JointVector,
    ) -> ([Vector3<f64>; DOF], [Vector3<f64>; DOF]) {
        let mut vc = [Vector3::zeros(); DOF];
        let mut wb = [Vector3::zeros(); DOF];
        let (mut w, mut v, mut o) = (Vector3::zeros(), Vector3::zeros(), Vector3::zeros());
        for i in 0..DOF {
            v += w.cross(&(k.pos_m[i] - o));
            w += k.axis[i] * qd[i];
            o = k.pos_m[i];
            vc[i] = v + w.cross(&(k.com_m[i] - o));
            wb[i] = w;
        }
        (vc, wb)
    }

    /// Kinetic energy relative to the base, summed over the bodies (not through M: the tests
    /// compare the two).
    pub fn kinetic_energy(&self, k: &Kinematics, qd: &JointVector) -> f64 {
        let (vc, wb) = self.body_velocities(k, qd);
        (0..DOF)
            .map(|i| {
                0.5 * k.mass_kg[i] * vc[i].norm_squared()
                    + 0.5 * wb[i].dot(&(k.inertia_kgm2[i] * wb[i]))
            })
            .sum()
    }

    /// Potential energy of the moving bodies in `gravity_mps2` ({A}), zero at the origin of {A}.
    pub fn potential_energy(&self, k: &Kinematics, gravity_mps2: &Vector3<f64>) -> f64 {
        -(0..DOF)
            .map(|i| k.mass_kg[i] * gravity_mps2.dot(&k.com_m[i]))
            .sum::<f64>()
    }

    /// CoM of the whole arm (moving bodies and mounted links) in {A}.
    pub fn arm_com_m(&self, k: &Kinematics) -> Vector3<f64> {
        let mb = self.mounted();
        let mut m = mb.mass_kg;
        let mut mc = mb.com_m * mb.mass_kg;
        for i in 0..DOF {
            m += k.mass_kg[i];
            mc += k.com_m[i] * k.mass_kg[i];
        }
        mc / m
    }
}
