//! The CMU ballbot's 7-DoF arms as pure code: the description (`config/arms.toml`, the left arm
//! derived as the mirror image of the right), forward kinematics, the tool Jacobian and J-dot q-dot,
//! rigid-body dynamics on a moving base (RNEA with the reaction on the base, CRBA, forward dynamics
//! by Cholesky), joint friction and limits, the paper's Eq. 4 task-space impedance law on a nominal
//! model ([`control`]), and the hand wrench from joint torques ([`wrench`]). No IPC, no allocation
//! in the per-tick functions (fixed-size nalgebra types).
//!
//! # Frames
//!
//! * {A}, the arm base frame: fixed to the robot body (it leans and yaws with it), origin at the
//!   ball centre, x forward, y left, z up the body axis. The description's `base_link` sits on the
//!   z axis of {A}, `base_link_above_ball_centre_m` above the origin (0 by default). Every vector
//!   the crate takes or returns is in {A} coordinates unless its name says otherwise. This is not
//!   the project's {B} (origin at the shoulder centre, yawed with the body but not leaning): a node
//!   converts with the body lean.
//! * Link frame i (i = 0..7, the joints JRA1..JRA7 of the right arm): the URDF's child frame of
//!   joint i; joint i turns about its axis (`Kinematics::axis[i]` in {A}) through its origin
//!   (`Kinematics::pos_m[i]`).
//! * The tool frame: the URDF's `toolR` / `toolL`, fixed on the last link: the hand point that holds
//!   the handle. Task-space quantities (Jacobian, hand wrench, impedance) are at its origin.
//!
//! # Sign conventions
//!
//! * Equation of motion: `M(q) qdd + h(q, qd, base) + tau_f(qd) = tau + J^T F_ext`, with tau the
//!   motor torque, tau_f the joint friction (the torque the joint loses, `viscous qd + coulomb
//!   tanh(qd / smoothing)`), h the Coriolis, centrifugal, gravity and base-motion terms, and F_ext
//!   the wrench applied ON the hand by the environment (force, then moment about the tool point).
//! * Jacobian rows: [linear velocity of the tool point; angular velocity of the tool], relative to
//!   the base, in {A}: `[v; w] = J qd`. Task vectors (`TaskVector`) use the same order.
//! * The wrench estimate of [`wrench`] is the force the hand applies ON the handle, -F_ext (the
//!   project's convention, as in the `wrench` service).
//! * [`BaseMotion`]: the base's angular velocity and acceleration, the inertial acceleration of the
//!   origin of {A}, and gravity, all in {A} coordinates. [`InverseDynamics::wrench_on_base`] is the
//!   wrench the arm exerts on the body, moment about the origin of {A}.
//! * Left arm: the mirror image about the x-z plane of {A}. The same joint angles give mirrored
//!   poses (the mirrored joint axes are -S a, S = diag(1, -1, 1)), and the joint limits are the
//!   right arm's.

// Per-joint / per-axis index loops mirror the equations more clearly than iterator chains.
#![allow(clippy::needless_range_loop)]

pub mod control;
pub mod description;
pub mod differentiate;
pub mod dynamics;
pub mod frames;
pub mod model;
pub mod wrench;

pub use control::{
    ControlError, ImpedanceInput, ImpedanceLaw, ImpedanceLawConfig, ImpedanceOutput,
};
pub use description::{
    ArmDescription, ArmPair, ArmsFile, DescriptionError, Invalid, Location, Mount, load_arms,
    load_arms_at,
};
pub use differentiate::{MeasuredAccelerations, SlopeWindow};
pub use dynamics::{BaseMotion, DynamicsError, ForwardDynamics, InverseDynamics, Wrench};
pub use model::{ArmModel, JointFriction, JointLimits, Kinematics, LimitViolation, RigidBody};
pub use wrench::{WrenchEstimate, WrenchEstimator, WrenchEstimatorConfig};

use nalgebra::{SMatrix, SVector};

/// Joints per arm.
pub const DOF: usize = 7;
/// A vector over the joints (angles, velocities, torques).
pub type JointVector = SVector<f64, DOF>;
/// A joint-space matrix (the mass matrix).
pub type JointMatrix = SMatrix<f64, DOF, DOF>;
/// The tool Jacobian, rows [linear; angular].
pub type TaskJacobian = SMatrix<f64, 6, DOF>;
/// A task-space vector [linear; angular] (velocity, acceleration or wrench).
pub type TaskVector = SVector<f64, 6>;
/// A task-space matrix (the operational-space inertia Lambda).
pub type TaskMatrix = SMatrix<f64, 6, 6>;
