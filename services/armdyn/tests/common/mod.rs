//! Shared by the integration tests: the shipped arms, seeded random configurations, and the
//! integrators that stand in for the simulator.
#![allow(dead_code)]

use armdyn::{ArmModel, ArmPair, BaseMotion, DOF, JointVector, Wrench, load_arms};
use std::path::PathBuf;

pub fn workspace_file(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(rel)
}

pub fn arms() -> ArmPair {
    load_arms(&workspace_file("config/arms.toml")).expect("config/arms.toml loads")
}

/// splitmix64: seeded, dependency-free.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    pub fn joints_within_limits(&mut self, arm: &ArmModel) -> JointVector {
        let mut q = JointVector::zeros();
        for i in 0..DOF {
            q[i] = self.range(arm.limits.lower_rad[i], arm.limits.upper_rad[i]);
        }
        q
    }
    pub fn joint_vector(&mut self, scale: f64) -> JointVector {
        let mut v = JointVector::zeros();
        for i in 0..DOF {
            v[i] = self.range(-scale, scale);
        }
        v
    }
}

/// Plant state of one arm.
#[derive(Clone, Copy, Debug)]
pub struct State {
    pub q: JointVector,
    pub qd: JointVector,
}

/// One RK4 step of the rigid arm with friction (the model's own), motor torque `tau` held, an
/// external wrench on the hand, a base at rest seeing `base`.
pub fn rk4_step(
    arm: &ArmModel,
    s: &State,
    tau: &JointVector,
    base: &BaseMotion,
    ext: &Wrench,
    dt: f64,
) -> State {
    let f = |q: &JointVector, qd: &JointVector| -> JointVector {
        let k = arm.kinematics(q);
        let net = tau - arm.friction_torque(qd);
        arm.joint_acceleration(&k, qd, &net, base, ext)
            .expect("mass matrix positive definite")
    };
    let (q, qd) = (s.q, s.qd);
    let k1v = qd;
    let k1a = f(&q, &qd);
    let k2v = qd + k1a * (dt / 2.0);
    let k2a = f(&(q + k1v * (dt / 2.0)), &k2v);
    let k3v = qd + k2a * (dt / 2.0);
    let k3a = f(&(q + k2v * (dt / 2.0)), &k3v);
    let k4v = qd + k3a * dt;
    let k4a = f(&(q + k3v * dt), &k4v);
    State {
        q: q + (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * (dt / 6.0),
        qd: qd + (k1a + k2a * 2.0 + k3a * 2.0 + k4a) * (dt / 6.0),
    }
}
