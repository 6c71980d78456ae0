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

/// The controller's nominal model in these tests: the paper's 12.9 kg arm (the file's masses
/// scaled down by 4.4 %), a forearm CoM 5 mm off, and a friction model that underestimates the
/// file's (0.5 instead of 0.7 N m s/rad, 0.35 instead of 0.5 N m, smoothed over 0.1 rad/s).
pub fn nominal_of(truth: &ArmModel) -> ArmModel {
    let mut m = truth.clone();
    m.scale_mass(12.9 / truth.total_mass_kg());
    m.shift_com(3, nalgebra::Vector3::new(0.005, 0.0, 0.0));
    m.friction = armdyn::JointFriction {
        viscous_nms_per_rad: JointVector::from_element(0.5),
        coulomb_nm: JointVector::from_element(0.35),
        smoothing_radps: 0.1,
    };
    m
}

/// K and zeta of `config/robot.toml` [arm.impedance] (what the arm service is configured with).
pub fn configured_impedance() -> ([f64; 3], f64) {
    let src = std::fs::read_to_string(workspace_file("config/robot.toml")).unwrap();
    let t: toml::Table = toml::from_str(&src).unwrap();
    let imp = t["arm"]["impedance"].as_table().unwrap();
    let k: Vec<f64> = imp["stiffness_n_per_m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_float().unwrap())
        .collect();
    ([k[0], k[1], k[2]], imp["damping_ratio"].as_float().unwrap())
}

/// Unit step response of a second-order system.
pub fn second_order_step(zeta: f64, wn: f64, t: f64) -> f64 {
    if t <= 0.0 {
        return 0.0;
    }
    if (zeta - 1.0).abs() < 1e-9 {
        1.0 - (-wn * t).exp() * (1.0 + wn * t)
    } else if zeta < 1.0 {
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        1.0 - (-zeta * wn * t).exp()
            * ((wd * t).cos() + zeta / (1.0 - zeta * zeta).sqrt() * (wd * t).sin())
    } else {
        let r = (zeta * zeta - 1.0).sqrt();
        let (s1, s2) = (-wn * (zeta - r), -wn * (zeta + r));
        1.0 + (s2 * (s1 * t).exp() - s1 * (s2 * t).exp()) / (s1 - s2)
    }
}

/// Least-squares (zeta, wn) of a step response `y` (samples at `t`, normalised by its final value):
/// a grid, then a finer grid around the best point.
pub fn fit_second_order(t: &[f64], y: &[f64]) -> (f64, f64, f64) {
    let sse = |z: f64, w: f64| -> f64 {
        t.iter()
            .zip(y)
            .map(|(t, y)| (y - second_order_step(z, w, *t)).powi(2))
            .sum()
    };
    let (mut best, mut bz, mut bw) = (f64::INFINITY, 0.0, 0.0);
    let mut search = |z0: f64, z1: f64, nz: usize, w0: f64, w1: f64, nw: usize| {
        for i in 0..=nz {
            let z = z0 + (z1 - z0) * i as f64 / nz as f64;
            for k in 0..=nw {
                let w = w0 + (w1 - w0) * k as f64 / nw as f64;
                let e = sse(z, w);
                if e < best {
                    (best, bz, bw) = (e, z, w);
                }
            }
        }
        (bz, bw)
    };
    let (z, w) = search(0.2, 2.0, 90, 1.0, 60.0, 118);
    let (z, w) = search(z - 0.03, z + 0.03, 60, w - 0.6, w + 0.6, 60);
    let rms = (sse(z, w) / t.len() as f64).sqrt();
    (z, w, rms)
}
