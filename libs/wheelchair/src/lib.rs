//! Wheelchair model (corrected M_w, C_w, friction), linear in the parameter vector phi.
//!
//! Planar nonholonomic chair with two fixed rear wheels (casters neglected). Frame {W}: origin O at the
//! rear-axle midpoint, x forward, heading `theta` in the world frame. Quasi-velocities: forward speed `v`
//! and yaw rate `omega`. Input: body-frame force `F_x` and torque `tau_O` about O (lateral force is
//! absorbed by the wheels' constraint).
//!
//! Corrected equations (model notes section 2):
//!
//! ```text
//!  m vd - m p_y omd - m p_x omega^2                        = F_x   - N_v
//! -m p_y vd + (I + m (p_x^2 + p_y^2)) omd + m p_x omega v  = tau_O - N_omega
//! ```
//!
//! Errata of the paper corrected here:
//! 1. `M_w` is symmetric and linear in phi: `M = [[phi1, -phi3], [-phi3, phi4]]` ([`mass_matrix`]).
//! 2. `C_w` has the (2,1) entry `m p_x omega`: `C qd = [-phi2 omega^2, phi2 omega v]`
//!    ([`coriolis_times_qd`], [`coriolis_matrix`]).
//! 3. The friction needs two coefficients: `N = [sigma_v v, sigma_omega omega]` with
//!    `sigma_omega = sigma_v l_w^2 / 4` (units: m^2 times those of sigma_v) ([`controller_friction`]).
//!    The paper's "g = 9.8 m^2/s" is m/s^2.
//!
//! Two models live here: the controllers'/EKF's model (viscous friction only, parametrised by [`Phi`])
//! and a richer [`TruthModel`] for the simulator (viscous + smoothed Coulomb rolling resistance + smoothed
//! turning scrub torque), so that controllers are never tested against their own model.

use nalgebra::{Matrix2, Vector2, Vector5};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Standard gravity, m/s^2 (the paper's "g = 9.8 m^2/s" is a typo for m/s^2, erratum 3).
pub const GRAVITY_MPS2: f64 = 9.81;

/// Errors of the wheelchair model.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelError {
    /// An input (parameter, state or wrench) is NaN or infinite.
    NonFinite { what: &'static str },
    /// The mass matrix is not positive definite (unphysical parameters), so M^-1 does not exist.
    MassMatrixNotPositiveDefinite { det: f64, phi1: f64 },
    /// A physical quantity is out of its valid range (e.g. mass <= 0).
    OutOfRange {
        what: &'static str,
        value: f64,
        limit: &'static str,
    },
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::NonFinite { what } => write!(f, "wheelchair model: {what} is not finite"),
            ModelError::MassMatrixNotPositiveDefinite { det, phi1 } => write!(
                f,
                "wheelchair model: mass matrix not positive definite (phi1 = {phi1}, det = {det}); \
                 project phi onto the physical limits first"
            ),
            ModelError::OutOfRange { what, value, limit } => {
                write!(f, "wheelchair model: {what} = {value} violates {limit}")
            }
        }
    }
}

impl std::error::Error for ModelError {}

fn check_finite(what: &'static str, values: &[f64]) -> Result<(), ModelError> {
    if values.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(ModelError::NonFinite { what })
    }
}

/// Chair geometry. Defaults from the model notes (estimates for a standard manual wheelchair).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ChairGeometry {
    /// Rear-wheel track l_w (estimate 0.55 m).
    pub track_width_m: f64,
    /// Lateral spacing of the two handles l_h (estimate 0.45 m).
    pub handle_spacing_m: f64,
    /// Handle height above the floor h_f (estimate 0.92 m).
    pub handle_height_m: f64,
    /// Distance d of the handles behind the rear axle (estimate 0.15 m).
    pub handle_offset_m: f64,
}

impl Default for ChairGeometry {
    fn default() -> Self {
        Self {
            track_width_m: 0.55,
            handle_spacing_m: 0.45,
            handle_height_m: 0.92,
            handle_offset_m: 0.15,
        }
    }
}

impl ChairGeometry {
    /// Checks that every length is finite and positive.
    pub fn validate(&self) -> Result<(), ModelError> {
        let fields = [
            ("track_width_m", self.track_width_m),
            ("handle_spacing_m", self.handle_spacing_m),
            ("handle_height_m", self.handle_height_m),
            ("handle_offset_m", self.handle_offset_m),
        ];
        for (what, value) in fields {
            if !value.is_finite() {
                return Err(ModelError::NonFinite { what });
            }
            if value <= 0.0 {
                return Err(ModelError::OutOfRange {
                    what,
                    value,
                    limit: "> 0 m",
                });
            }
        }
        Ok(())
    }

    /// Yaw friction coefficient sigma_omega = sigma_v l_w^2 / 4 (erratum 3): each rear wheel moves at
    /// +-omega l_w / 2 and resists with sigma_v / 2, giving a torque 2 (sigma_v/2)(l_w/2)^2 omega.
    pub fn sigma_omega(&self, sigma_v_nspm: f64) -> f64 {
        sigma_v_nspm * self.track_width_m * self.track_width_m / 4.0
    }

    /// Left handle position r_L = (-d, +l_h/2) in {W}.
    pub fn left_handle_m(&self) -> Vector2<f64> {
        Vector2::new(-self.handle_offset_m, 0.5 * self.handle_spacing_m)
    }

    /// Right handle position r_R = (-d, -l_h/2) in {W}.
    pub fn right_handle_m(&self) -> Vector2<f64> {
        Vector2::new(-self.handle_offset_m, -0.5 * self.handle_spacing_m)
    }

    /// Maps the two handle forces (each in {W}, N) to the effective wrench
    /// (F_x, tau_O) = (F_Lx + F_Rx, sum x_i F_iy - y_i F_ix). The lateral resultant is absorbed by the
    /// rear wheels' nonholonomic constraint and does not appear.
    pub fn handle_forces_to_wrench(
        &self,
        left_force_n: Vector2<f64>,
        right_force_n: Vector2<f64>,
    ) -> ChairWrench {
        let cross = |r: Vector2<f64>, f: Vector2<f64>| r.x * f.y - r.y * f.x;
        ChairWrench {
            force_x_n: left_force_n.x + right_force_n.x,
            torque_z_nm: cross(self.left_handle_m(), left_force_n)
                + cross(self.right_handle_m(), right_force_n),
        }
    }
}

/// Effective input wrench on the chair in {W}: forward force and yaw torque about O.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ChairWrench {
    pub force_x_n: f64,
    pub torque_z_nm: f64,
}

impl ChairWrench {
    pub fn new(force_x_n: f64, torque_z_nm: f64) -> Self {
        Self {
            force_x_n,
            torque_z_nm,
        }
    }
    /// Gamma = [F_x, tau_O].
    pub fn to_vector(self) -> Vector2<f64> {
        Vector2::new(self.force_x_n, self.torque_z_nm)
    }
    pub fn from_vector(g: Vector2<f64>) -> Self {
        Self::new(g.x, g.y)
    }
}

/// Chair quasi-velocities qd = [v, omega] in {W}.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ChairVelocity {
    pub v_mps: f64,
    pub omega_radps: f64,
}

impl ChairVelocity {
    pub fn new(v_mps: f64, omega_radps: f64) -> Self {
        Self { v_mps, omega_radps }
    }
    pub fn to_vector(self) -> Vector2<f64> {
        Vector2::new(self.v_mps, self.omega_radps)
    }
    pub fn from_vector(q: Vector2<f64>) -> Self {
        Self::new(q.x, q.y)
    }
}

/// Physical chair parameters (with occupant): mass, CoM in {W}, inertia about the CoM, viscous friction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhysicalParams {
    pub mass_kg: f64,
    /// CoM x in {W} (forward of the rear axle).
    pub com_x_m: f64,
    /// CoM y in {W} (left positive).
    pub com_y_m: f64,
    /// Yaw inertia about the CoM.
    pub inertia_com_kgm2: f64,
    /// Viscous forward friction sigma_v, N s/m.
    pub sigma_v_nspm: f64,
}

/// Physical limits used by [`Phi::project`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProjectionLimits {
    /// phi1 >= this (model notes: 1 kg).
    pub min_mass_kg: f64,
    /// phi4 >= (phi2^2 + phi3^2)/phi1 + this; a small positive margin keeps M strictly positive
    /// definite (with phi2 = 0 the bare limit makes M singular). 0.01 kg m^2 is our choice.
    pub min_inertia_com_kgm2: f64,
    /// phi5 >= this (model notes: 0).
    pub min_sigma_v_nspm: f64,
    /// p_x = phi2 / phi1 within [rear, front], m: a load's CoM lies on the chair, whose footprint
    /// the robot knows (unbounded by default). Without it an EKF that turned overconfident in a
    /// navigation run walked p_x to 9 m and the yaw inertia to 390 kg m^2, and the pusher,
    /// fed that model, wagged the chair at +-0.8 rad/s.
    #[serde(default = "unbounded_range")]
    pub com_x_range_m: [f64; 2],
    /// |p_y| = |phi3 / phi1| <= this, m (unbounded by default).
    #[serde(default = "unbounded")]
    pub max_abs_com_y_m: f64,
    /// The yaw inertia about the CoM at most phi1 r^2 for this radius of gyration r, m: a chair
    /// with its load is no wider than its footprint (unbounded by default).
    #[serde(default = "unbounded")]
    pub max_gyration_radius_m: f64,
}

fn unbounded() -> f64 {
    f64::INFINITY
}

fn unbounded_range() -> [f64; 2] {
    [f64::NEG_INFINITY, f64::INFINITY]
}

impl Default for ProjectionLimits {
    fn default() -> Self {
        Self {
            min_mass_kg: 1.0,
            min_inertia_com_kgm2: 0.01,
            min_sigma_v_nspm: 0.0,
            com_x_range_m: unbounded_range(),
            max_abs_com_y_m: unbounded(),
            max_gyration_radius_m: unbounded(),
        }
    }
}

impl ProjectionLimits {
    /// The CoM box must not be empty (NaN is refused) and the radius must be positive.
    pub fn validate(&self) -> Result<(), ModelError> {
        let [lo, hi] = self.com_x_range_m;
        let checks = [
            (
                lo <= hi,
                "projection com_x_range_m[0]",
                lo,
                "<= com_x_range_m[1]",
            ),
            (
                self.max_abs_com_y_m >= 0.0,
                "projection max_abs_com_y_m",
                self.max_abs_com_y_m,
                ">= 0",
            ),
            (
                self.max_gyration_radius_m > 0.0,
                "projection max_gyration_radius_m",
                self.max_gyration_radius_m,
                "> 0",
            ),
        ];
        match checks.into_iter().find(|c| !c.0) {
            None => Ok(()),
            Some((_, what, value, limit)) => Err(ModelError::OutOfRange { what, value, limit }),
        }
    }
}

/// The paper's parameter vector phi = [m, m p_x, m p_y, I + m (p_x^2 + p_y^2), sigma_v], in which
/// M_w, C_w and N_w are linear (corrected forms, errata 1-3). Units: kg, kg m, kg m, kg m^2, N s/m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Phi(pub [f64; 5]);

impl Phi {
    /// The paper's initial guess phi0 = [60, 0, 0, 30, 0.001].
    pub const PAPER_INITIAL: Phi = Phi([60.0, 0.0, 0.0, 30.0, 0.001]);

    /// Builds phi from physical parameters; errors on non-finite input or mass <= 0 / inertia < 0.
    pub fn from_physical(p: &PhysicalParams) -> Result<Phi, ModelError> {
        check_finite(
            "physical params",
            &[
                p.mass_kg,
                p.com_x_m,
                p.com_y_m,
                p.inertia_com_kgm2,
                p.sigma_v_nspm,
            ],
        )?;
        if p.mass_kg <= 0.0 {
            return Err(ModelError::OutOfRange {
                what: "mass_kg",
                value: p.mass_kg,
                limit: "> 0 kg",
            });
        }
        if p.inertia_com_kgm2 < 0.0 {
            return Err(ModelError::OutOfRange {
                what: "inertia_com_kgm2",
                value: p.inertia_com_kgm2,
                limit: ">= 0 kg m^2",
            });
        }
        let m = p.mass_kg;
        Ok(Phi([
            m,
            m * p.com_x_m,
            m * p.com_y_m,
            p.inertia_com_kgm2 + m * (p.com_x_m * p.com_x_m + p.com_y_m * p.com_y_m),
            p.sigma_v_nspm,
        ]))
    }

    /// Recovers the physical parameters. Errors if phi1 <= 0 or anything is non-finite. The inertia can
    /// come out negative for an unprojected estimate; call [`Phi::project`] first for a physical value.
    pub fn to_physical(&self) -> Result<PhysicalParams, ModelError> {
        self.check_finite()?;
        let [m, mpx, mpy, i_o, sigma] = self.0;
        if m <= 0.0 {
            return Err(ModelError::OutOfRange {
                what: "phi1 (mass)",
                value: m,
                limit: "> 0 kg",
            });
        }
        let px = mpx / m;
        let py = mpy / m;
        Ok(PhysicalParams {
            mass_kg: m,
            com_x_m: px,
            com_y_m: py,
            inertia_com_kgm2: i_o - m * (px * px + py * py),
            sigma_v_nspm: sigma,
        })
    }

    /// Projects phi onto the physical set: phi1 >= min mass, phi5 >= min sigma,
    /// phi4 >= (phi2^2 + phi3^2)/phi1 + min inertia. phi2, phi3 are kept (they are unconstrained).
    pub fn project(&self, limits: &ProjectionLimits) -> Result<Phi, ModelError> {
        self.check_finite()?;
        let mut p = self.0;
        p[0] = p[0].max(limits.min_mass_kg);
        p[4] = p[4].max(limits.min_sigma_v_nspm);
        let [x_lo, x_hi] = limits.com_x_range_m;
        p[1] = p[1].clamp(x_lo * p[0], x_hi * p[0]);
        let y_max = limits.max_abs_com_y_m * p[0];
        p[2] = p[2].clamp(-y_max, y_max);
        let steiner = (p[1] * p[1] + p[2] * p[2]) / p[0];
        let i_min = steiner + limits.min_inertia_com_kgm2;
        let i_max = (steiner + p[0] * limits.max_gyration_radius_m.powi(2)).max(i_min);
        p[3] = p[3].clamp(i_min, i_max);
        Ok(Phi(p))
    }

    /// True when phi satisfies the limits (up to a relative tolerance of 1e-12).
    pub fn is_physical(&self, limits: &ProjectionLimits) -> bool {
        let p = self.0;
        let tol = 1e-12;
        let eps = tol * p[0].abs().max(1.0);
        p.iter().all(|x| x.is_finite())
            && p[0] >= limits.min_mass_kg * (1.0 - tol)
            && p[4] >= limits.min_sigma_v_nspm - tol
            && p[3]
                >= ((p[1] * p[1] + p[2] * p[2]) / p[0] + limits.min_inertia_com_kgm2) * (1.0 - tol)
            && p[1] >= limits.com_x_range_m[0] * p[0] - eps
            && p[1] <= limits.com_x_range_m[1] * p[0] + eps
            && p[2].abs() <= limits.max_abs_com_y_m * p[0] + eps
            && p[3]
                <= ((p[1] * p[1] + p[2] * p[2]) / p[0]
                    + (p[0] * limits.max_gyration_radius_m.powi(2))
                        .max(limits.min_inertia_com_kgm2))
                    * (1.0 + tol)
    }

    pub fn check_finite(&self) -> Result<(), ModelError> {
        check_finite("phi", &self.0)
    }

    pub fn to_vector(&self) -> Vector5<f64> {
        Vector5::from_row_slice(&self.0)
    }
    pub fn from_vector(v: &Vector5<f64>) -> Phi {
        Phi([v[0], v[1], v[2], v[3], v[4]])
    }

    pub fn mass_kg(&self) -> f64 {
        self.0[0]
    }
    /// phi2 = m p_x, kg m.
    pub fn moment_x_kgm(&self) -> f64 {
        self.0[1]
    }
    /// phi3 = m p_y, kg m.
    pub fn moment_y_kgm(&self) -> f64 {
        self.0[2]
    }
    /// phi4 = I + m p^2 (inertia about O), kg m^2.
    pub fn inertia_o_kgm2(&self) -> f64 {
        self.0[3]
    }
    /// phi5 = sigma_v, N s/m.
    pub fn sigma_v_nspm(&self) -> f64 {
        self.0[4]
    }
}

/// M_w(phi) = [[phi1, -phi3], [-phi3, phi4]] (erratum 1: symmetric, linear in phi).
pub fn mass_matrix(phi: &Phi) -> Matrix2<f64> {
    let p = phi.0;
    Matrix2::new(p[0], -p[2], -p[2], p[3])
}

/// C_w(phi, omega) = [[0, -phi2 omega], [phi2 omega, 0]] (erratum 2: skew, with the (2,1) entry).
pub fn coriolis_matrix(phi: &Phi, omega_radps: f64) -> Matrix2<f64> {
    let c = phi.0[1] * omega_radps;
    Matrix2::new(0.0, -c, c, 0.0)
}

/// C_w qd = [-phi2 omega^2, phi2 omega v] (erratum 2).
pub fn coriolis_times_qd(phi: &Phi, v_mps: f64, omega_radps: f64) -> Vector2<f64> {
    let p2 = phi.0[1];
    Vector2::new(-p2 * omega_radps * omega_radps, p2 * omega_radps * v_mps)
}

/// Controllers'/EKF's friction N = [sigma_v v, sigma_omega omega], sigma_omega = sigma_v l_w^2/4
/// (erratum 3). Linear in phi (phi5 = sigma_v).
pub fn controller_friction(
    phi: &Phi,
    geometry: &ChairGeometry,
    v_mps: f64,
    omega_radps: f64,
) -> Vector2<f64> {
    let sigma_v = phi.0[4];
    Vector2::new(sigma_v * v_mps, geometry.sigma_omega(sigma_v) * omega_radps)
}

/// Solves M qdd = rhs for the symmetric 2x2 mass matrix, with a positive-definiteness check.
pub fn solve_mass_matrix(phi: &Phi, rhs: Vector2<f64>) -> Result<Vector2<f64>, ModelError> {
    let m = mass_matrix(phi);
    let det = m.determinant();
    // Relative threshold: det is kg^2 m^2; compare to phi1 * phi4 so the check is scale-free.
    let positive_definite =
        m[(0, 0)] > 0.0 && det.is_finite() && det > 1e-12 * (m[(0, 0)] * m[(1, 1)]).abs();
    if !positive_definite {
        return Err(ModelError::MassMatrixNotPositiveDefinite {
            det,
            phi1: m[(0, 0)],
        });
    }
    let inv = Matrix2::new(m[(1, 1)], -m[(0, 1)], -m[(1, 0)], m[(0, 0)]) / det;
    Ok(inv * rhs)
}

/// Controllers'/EKF's forward dynamics qdd = M^-1 (Gamma - C qd - N) with viscous friction.
pub fn forward_dynamics(
    phi: &Phi,
    geometry: &ChairGeometry,
    qd: ChairVelocity,
    gamma: ChairWrench,
) -> Result<Vector2<f64>, ModelError> {
    phi.check_finite()?;
    check_finite("chair velocity", &[qd.v_mps, qd.omega_radps])?;
    check_finite("input wrench", &[gamma.force_x_n, gamma.torque_z_nm])?;
    let rhs = gamma.to_vector()
        - coriolis_times_qd(phi, qd.v_mps, qd.omega_radps)
        - controller_friction(phi, geometry, qd.v_mps, qd.omega_radps);
    solve_mass_matrix(phi, rhs)
}

/// Kinetic energy 1/2 qd^T M qd, J.
pub fn kinetic_energy_j(phi: &Phi, qd: ChairVelocity) -> f64 {
    let q = qd.to_vector();
    0.5 * q.dot(&(mass_matrix(phi) * q))
}

/// Full planar chair state: pose of O in the world and quasi-velocities.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ChairState {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
    pub v_mps: f64,
    pub omega_radps: f64,
}

impl ChairState {
    pub fn to_array(&self) -> [f64; 5] {
        [
            self.x_m,
            self.y_m,
            self.heading_rad,
            self.v_mps,
            self.omega_radps,
        ]
    }
    pub fn from_array(a: [f64; 5]) -> Self {
        Self {
            x_m: a[0],
            y_m: a[1],
            heading_rad: a[2],
            v_mps: a[3],
            omega_radps: a[4],
        }
    }
    pub fn velocity(&self) -> ChairVelocity {
        ChairVelocity::new(self.v_mps, self.omega_radps)
    }
}

/// Parameters of the simulator's truth model. Defaults: the loaded chair (79.4 kg, paper); p_x, I,
/// friction coefficients are estimates from the model notes (C_rr 0.005-0.02 on tile).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TruthParams {
    pub mass_kg: f64,
    pub com_x_m: f64,
    pub com_y_m: f64,
    pub inertia_com_kgm2: f64,
    /// Viscous forward friction (bearings, tyre hysteresis, casters), N s/m. Estimate.
    pub viscous_nspm: f64,
    /// Viscous yaw friction, N m s/rad. `None`: sigma_v l_w^2 / 4 like the controllers' model.
    pub yaw_viscous_nmsprad: Option<f64>,
    /// Rolling-resistance coefficient C_rr (dimensionless). Estimate.
    pub rolling_resistance_coeff: f64,
    /// Velocity scale of the tanh smoothing of sign(v), m/s.
    pub rolling_smoothing_mps: f64,
    /// Static breakaway force over the rolling force at standstill (>= 1; 1: no breakaway). The
    /// excess decays with speed (Stribeck): casters that must swivel, tyre flat spots. Estimate.
    pub breakaway_ratio: f64,
    /// Speed scale of that decay, m/s.
    pub stribeck_speed_mps: f64,
    /// Coulomb-like turning scrub torque (casters and tyre scrub), N m (notes: 1-5). Estimate.
    pub scrub_torque_nm: f64,
    /// Yaw-rate scale of the tanh smoothing of sign(omega), rad/s.
    pub scrub_smoothing_radps: f64,
    pub gravity_mps2: f64,
}

impl Default for TruthParams {
    fn default() -> Self {
        Self::loaded_chair()
    }
}

impl TruthParams {
    /// Presets split the resistance at 0.2 m/s evenly between a Coulomb part (C_rr = 0.01, tile) and
    /// a viscous part sigma_v = C_rr m g / (0.2 m/s) (the notes' viscous-equivalent estimate). The split
    /// is an estimate: it sets how well the controllers' viscous-only model fits.
    fn preset(mass_kg: f64, com_x_m: f64, inertia_com_kgm2: f64) -> Self {
        let rolling_resistance_coeff = 0.01;
        Self {
            mass_kg,
            com_x_m,
            com_y_m: 0.0,
            inertia_com_kgm2,
            viscous_nspm: rolling_resistance_coeff * mass_kg * GRAVITY_MPS2 / 0.2,
            yaw_viscous_nmsprad: None,
            rolling_resistance_coeff,
            rolling_smoothing_mps: 0.01,
            breakaway_ratio: 1.0,
            stribeck_speed_mps: 0.05,
            scrub_torque_nm: 2.0,
            scrub_smoothing_radps: 0.02,
            gravity_mps2: GRAVITY_MPS2,
        }
    }
    /// Empty chair: 11.8 kg (paper), p_x 0.2 m, I 1.2 kg m^2 (estimates).
    pub fn empty_chair() -> Self {
        Self::preset(11.8, 0.2, 1.2)
    }
    /// Mid load: 34.6 kg (paper), p_x 0.18 m, I 3 kg m^2 (estimates).
    pub fn mid_load() -> Self {
        Self::preset(34.6, 0.18, 3.0)
    }
    /// Chair with person: 79.4 kg (paper), p_x 0.2 m, I 6 kg m^2 (estimates).
    pub fn loaded_chair() -> Self {
        Self::preset(79.4, 0.2, 6.0)
    }

    pub fn physical(&self) -> PhysicalParams {
        PhysicalParams {
            mass_kg: self.mass_kg,
            com_x_m: self.com_x_m,
            com_y_m: self.com_y_m,
            inertia_com_kgm2: self.inertia_com_kgm2,
            sigma_v_nspm: self.viscous_nspm,
        }
    }

    /// Amplitude of the rolling resistance C_rr m g, N.
    pub fn rolling_force_n(&self) -> f64 {
        self.rolling_resistance_coeff * self.mass_kg * self.gravity_mps2
    }

    /// The controllers' model parameters that best match this truth at the operating speed
    /// `v_ref_mps`: sigma_v,eq = sigma_v + C_rr m g tanh(v_ref/eps) / v_ref (the secant viscous
    /// coefficient). This is what a perfect EKF would converge to near that speed.
    pub fn equivalent_phi(&self, v_ref_mps: f64) -> Result<Phi, ModelError> {
        let mut p = self.physical();
        if v_ref_mps.abs() > 1e-9 {
            p.sigma_v_nspm += self.rolling_force_n()
                * (v_ref_mps / self.rolling_smoothing_mps).tanh()
                / v_ref_mps;
        }
        Phi::from_physical(&p)
    }
}

/// Simulator truth model: corrected M_w and C_w, and a richer friction than the controllers' model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthModel {
    pub params: TruthParams,
    pub geometry: ChairGeometry,
    phi: Phi,
}

impl TruthModel {
    /// Validates the parameters (finite, mass > 0, inertia >= 0, non-negative friction).
    pub fn new(params: TruthParams, geometry: ChairGeometry) -> Result<Self, ModelError> {
        geometry.validate()?;
        let phi = Phi::from_physical(&params.physical())?;
        let checks = [
            ("viscous_nspm", params.viscous_nspm),
            ("rolling_resistance_coeff", params.rolling_resistance_coeff),
            ("scrub_torque_nm", params.scrub_torque_nm),
            (
                "yaw_viscous_nmsprad",
                params.yaw_viscous_nmsprad.unwrap_or(0.0),
            ),
        ];
        for (what, value) in checks {
            check_finite(what, &[value])?;
            if value < 0.0 {
                return Err(ModelError::OutOfRange {
                    what,
                    value,
                    limit: ">= 0",
                });
            }
        }
        if !(params.breakaway_ratio.is_finite() && params.breakaway_ratio >= 1.0) {
            return Err(ModelError::OutOfRange {
                what: "breakaway_ratio",
                value: params.breakaway_ratio,
                limit: ">= 1 (the breakaway force is at least the rolling force)",
            });
        }
        for (what, value) in [
            ("rolling_smoothing_mps", params.rolling_smoothing_mps),
            ("stribeck_speed_mps", params.stribeck_speed_mps),
            ("scrub_smoothing_radps", params.scrub_smoothing_radps),
            ("gravity_mps2", params.gravity_mps2),
        ] {
            check_finite(what, &[value])?;
            if value <= 0.0 {
                return Err(ModelError::OutOfRange {
                    what,
                    value,
                    limit: "> 0",
                });
            }
        }
        // Zero inertia about the CoM with p = 0 would make M singular.
        solve_mass_matrix(&phi, Vector2::zeros())?;
        Ok(Self {
            params,
            geometry,
            phi,
        })
    }

    /// The true phi (with the viscous part of the friction only as phi5).
    pub fn phi(&self) -> Phi {
        self.phi
    }

    /// Yaw viscous coefficient in use, N m s/rad.
    pub fn yaw_viscous_nmsprad(&self) -> f64 {
        self.params
            .yaw_viscous_nmsprad
            .unwrap_or_else(|| self.geometry.sigma_omega(self.params.viscous_nspm))
    }

    /// Truth friction [N_v, N_omega]: viscous + C_rr m g (1 + (b - 1) exp(-(v/v_s)^2)) tanh(v/eps_v)
    /// (rolling resistance with a breakaway peak b at standstill) and
    /// sigma_omega omega + tau_scrub tanh(omega/eps_omega).
    pub fn friction(&self, v_mps: f64, omega_radps: f64) -> Vector2<f64> {
        let p = &self.params;
        let breakaway =
            1.0 + (p.breakaway_ratio - 1.0) * (-(v_mps / p.stribeck_speed_mps).powi(2)).exp();
        Vector2::new(
            p.viscous_nspm * v_mps
                + breakaway * self.rolling_force_n() * (v_mps / p.rolling_smoothing_mps).tanh(),
            self.yaw_viscous_nmsprad() * omega_radps
                + p.scrub_torque_nm * (omega_radps / p.scrub_smoothing_radps).tanh(),
        )
    }

    fn rolling_force_n(&self) -> f64 {
        self.params.rolling_force_n()
    }

    /// Accelerations [vd, omd] for a body-frame input wrench.
    pub fn acceleration(
        &self,
        qd: ChairVelocity,
        input: ChairWrench,
    ) -> Result<Vector2<f64>, ModelError> {
        check_finite("chair velocity", &[qd.v_mps, qd.omega_radps])?;
        check_finite("input wrench", &[input.force_x_n, input.torque_z_nm])?;
        let rhs = input.to_vector()
            - coriolis_times_qd(&self.phi, qd.v_mps, qd.omega_radps)
            - self.friction(qd.v_mps, qd.omega_radps);
        solve_mass_matrix(&self.phi, rhs)
    }

    /// Time derivative of the full chair state [x, y, heading, v, omega]: unicycle kinematics of O
    /// (exact at the rear-axle midpoint) and the truth dynamics.
    pub fn state_derivative(
        &self,
        state: &ChairState,
        input: ChairWrench,
    ) -> Result<[f64; 5], ModelError> {
        check_finite("chair state", &state.to_array())?;
        let acc = self.acceleration(state.velocity(), input)?;
        let (s, c) = state.heading_rad.sin_cos();
        Ok([
            state.v_mps * c,
            state.v_mps * s,
            state.omega_radps,
            acc.x,
            acc.y,
        ])
    }

    /// One classical RK4 step with the input held over dt (a convenience for tests and simple sims).
    pub fn step_rk4(
        &self,
        state: &ChairState,
        input: ChairWrench,
        dt_s: f64,
    ) -> Result<ChairState, ModelError> {
        let add = |s: &ChairState, k: &[f64; 5], h: f64| {
            let a = s.to_array();
            ChairState::from_array(std::array::from_fn(|i| a[i] + h * k[i]))
        };
        let k1 = self.state_derivative(state, input)?;
        let k2 = self.state_derivative(&add(state, &k1, 0.5 * dt_s), input)?;
        let k3 = self.state_derivative(&add(state, &k2, 0.5 * dt_s), input)?;
        let k4 = self.state_derivative(&add(state, &k3, dt_s), input)?;
        let a = state.to_array();
        Ok(ChairState::from_array(std::array::from_fn(|i| {
            a[i] + dt_s / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        })))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small deterministic PRNG (xorshift64*) so tests need no extra dependency.
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let u = (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
            lo + (hi - lo) * u
        }
        fn physical(&mut self) -> PhysicalParams {
            PhysicalParams {
                mass_kg: self.uniform(5.0, 150.0),
                com_x_m: self.uniform(-0.3, 0.6),
                com_y_m: self.uniform(-0.1, 0.1),
                inertia_com_kgm2: self.uniform(0.05, 12.0),
                sigma_v_nspm: self.uniform(0.0, 80.0),
            }
        }
    }

    #[test]
    fn mass_matrix_symmetric_positive_definite() {
        let mut rng = Rng(0x1234_5678);
        for _ in 0..1000 {
            let phi = Phi::from_physical(&rng.physical()).unwrap();
            let m = mass_matrix(&phi);
            assert_eq!(m, m.transpose());
            let eig = m.symmetric_eigenvalues();
            assert!(eig.min() > 0.0, "M not PD: {m} eig {eig}");
        }
    }

    #[test]
    fn coriolis_is_skew_and_matches_product() {
        let mut rng = Rng(42);
        for _ in 0..1000 {
            let phi = Phi::from_physical(&rng.physical()).unwrap();
            let (v, w) = (rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
            let c = coriolis_matrix(&phi, w);
            assert_eq!(c, -c.transpose());
            let qd = Vector2::new(v, w);
            assert!((qd.dot(&coriolis_times_qd(&phi, v, w))).abs() < 1e-12);
            assert!((c * qd - coriolis_times_qd(&phi, v, w)).norm() < 1e-12);
        }
    }

    #[test]
    fn model_is_linear_in_phi() {
        let mut rng = Rng(7);
        let geom = ChairGeometry::default();
        for _ in 0..200 {
            let p1 = Phi::from_physical(&rng.physical()).unwrap();
            let p2 = Phi::from_physical(&rng.physical()).unwrap();
            let (a, b) = (rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0));
            let comb = Phi::from_vector(&(a * p1.to_vector() + b * p2.to_vector()));
            let (v, w) = (rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
            let dm = mass_matrix(&comb) - (a * mass_matrix(&p1) + b * mass_matrix(&p2));
            assert!(dm.norm() < 1e-9);
            let dc = coriolis_times_qd(&comb, v, w)
                - (a * coriolis_times_qd(&p1, v, w) + b * coriolis_times_qd(&p2, v, w));
            assert!(dc.norm() < 1e-9);
            let dn = controller_friction(&comb, &geom, v, w)
                - (a * controller_friction(&p1, &geom, v, w)
                    + b * controller_friction(&p2, &geom, v, w));
            assert!(dn.norm() < 1e-9);
        }
    }

    #[test]
    fn physical_round_trip() {
        let mut rng = Rng(99);
        for _ in 0..100 {
            let p = rng.physical();
            let back = Phi::from_physical(&p).unwrap().to_physical().unwrap();
            assert!((back.mass_kg - p.mass_kg).abs() < 1e-9);
            assert!((back.com_x_m - p.com_x_m).abs() < 1e-9);
            assert!((back.com_y_m - p.com_y_m).abs() < 1e-9);
            assert!((back.inertia_com_kgm2 - p.inertia_com_kgm2).abs() < 1e-9);
            assert_eq!(back.sigma_v_nspm, p.sigma_v_nspm);
        }
    }

    #[test]
    fn projection_makes_phi_physical_and_keeps_physical_phi() {
        let limits = ProjectionLimits::default();
        let bad = Phi([-5.0, 3.0, -2.0, 0.1, -1.0]);
        assert!(!bad.is_physical(&limits));
        let p = bad.project(&limits).unwrap();
        assert!(p.is_physical(&limits));
        assert_eq!(p.0[0], 1.0);
        assert_eq!(p.0[4], 0.0);
        assert!((p.0[3] - (13.0 + 0.01)).abs() < 1e-12);
        assert!(solve_mass_matrix(&p, Vector2::new(1.0, 1.0)).is_ok());
        let good = Phi::from_physical(&TruthParams::loaded_chair().physical()).unwrap();
        assert_eq!(good.project(&limits).unwrap(), good);
        assert!(
            Phi([f64::NAN, 0.0, 0.0, 1.0, 0.0])
                .project(&limits)
                .is_err()
        );
    }

    #[test]
    fn projection_keeps_the_com_on_the_chair_and_bounds_the_inertia() {
        let limits = ProjectionLimits {
            com_x_range_m: [-0.35, 0.70],
            max_abs_com_y_m: 0.32,
            max_gyration_radius_m: 0.75,
            ..ProjectionLimits::default()
        };
        limits.validate().unwrap();
        // A runaway like the navigation run's: 25 kg with p_x 9.6 m, p_y 0.2 m, I_O 390 kg m^2.
        let runaway = Phi([25.0, 240.0, 5.0, 390.0, 30.0]);
        assert!(!runaway.is_physical(&limits));
        let p = runaway.project(&limits).unwrap();
        assert!(p.is_physical(&limits), "{p:?}");
        assert_eq!(p.0[0], 25.0);
        assert!((p.0[1] / p.0[0] - 0.70).abs() < 1e-12);
        assert!((p.0[2] / p.0[0] - 0.2).abs() < 1e-12);
        let steiner = (p.0[1].powi(2) + p.0[2].powi(2)) / p.0[0];
        assert!((p.0[3] - steiner - 25.0 * 0.75 * 0.75).abs() < 1e-9);
        // Behind the chair and to the right: the other two faces of the box.
        let q = Phi([20.0, -20.0, -20.0, 50.0, 10.0])
            .project(&limits)
            .unwrap();
        assert!((q.0[1] / q.0[0] + 0.35).abs() < 1e-12);
        assert!((q.0[2] / q.0[0] + 0.32).abs() < 1e-12);
        // A real chair is left alone, and the defaults bound nothing.
        let good = Phi::from_physical(&TruthParams::loaded_chair().physical()).unwrap();
        assert_eq!(good.project(&limits).unwrap(), good);
        let wild_but_positive = Phi([25.0, 240.0, 5.0, 2400.0, 30.0]);
        assert_eq!(
            wild_but_positive
                .project(&ProjectionLimits::default())
                .unwrap(),
            wild_but_positive
        );
        // An empty box or a zero radius is refused by name.
        let empty = ProjectionLimits {
            com_x_range_m: [0.5, 0.1],
            ..limits
        };
        assert!(
            empty
                .validate()
                .unwrap_err()
                .to_string()
                .contains("com_x_range_m")
        );
        let flat = ProjectionLimits {
            max_gyration_radius_m: 0.0,
            ..limits
        };
        assert!(
            flat.validate()
                .unwrap_err()
                .to_string()
                .contains("gyration")
        );
    }

    #[test]
    fn forward_dynamics_errors_on_bad_input() {
        let geom = ChairGeometry::default();
        let phi = Phi::PAPER_INITIAL;
        let ok = forward_dynamics(
            &phi,
            &geom,
            ChairVelocity::new(0.1, 0.1),
            ChairWrench::new(10.0, 1.0),
        );
        assert!(ok.is_ok());
        let nan = forward_dynamics(
            &phi,
            &geom,
            ChairVelocity::new(f64::NAN, 0.0),
            ChairWrench::default(),
        );
        assert!(matches!(nan, Err(ModelError::NonFinite { .. })));
        let singular = forward_dynamics(
            &Phi([1.0, 0.0, 1.0, 1.0, 0.0]),
            &geom,
            ChairVelocity::default(),
            ChairWrench::default(),
        );
        assert!(matches!(
            singular,
            Err(ModelError::MassMatrixNotPositiveDefinite { .. })
        ));
        // The error message is human readable.
        assert!(
            singular
                .unwrap_err()
                .to_string()
                .contains("positive definite")
        );
    }

    #[test]
    fn energy_conserved_without_friction_and_input() {
        let geom = ChairGeometry::default();
        let mut p = TruthParams::loaded_chair().physical();
        p.com_y_m = 0.03;
        p.sigma_v_nspm = 0.0;
        let phi = Phi::from_physical(&p).unwrap();
        let f = |q: Vector2<f64>| {
            forward_dynamics(
                &phi,
                &geom,
                ChairVelocity::from_vector(q),
                ChairWrench::default(),
            )
            .unwrap()
        };
        let mut q = Vector2::new(0.4, 0.6);
        let e0 = kinetic_energy_j(&phi, ChairVelocity::from_vector(q));
        let dt = 1e-3;
        for _ in 0..20_000 {
            let k1 = f(q);
            let k2 = f(q + 0.5 * dt * k1);
            let k3 = f(q + 0.5 * dt * k2);
            let k4 = f(q + dt * k3);
            q += dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        }
        let e1 = kinetic_energy_j(&phi, ChairVelocity::from_vector(q));
        assert!(((e1 - e0) / e0).abs() < 1e-6, "drift {}", (e1 - e0) / e0);
        // The motion is non-trivial: energy moved between v and omega.
        assert!((q - Vector2::new(0.4, 0.6)).norm() > 1e-3);
    }

    #[test]
    fn a_breakaway_peak_holds_a_push_between_the_rolling_and_the_breakaway_force() {
        let params = TruthParams {
            viscous_nspm: 5.0,
            breakaway_ratio: 1.5,
            ..TruthParams::loaded_chair()
        };
        let push = ChairWrench::new(1.2 * params.rolling_force_n(), 0.0);
        let settle = |p: TruthParams| {
            let model = TruthModel::new(p, ChairGeometry::default()).unwrap();
            let mut s = ChairState::default();
            for _ in 0..3_000 {
                s = model.step_rk4(&s, push, 1e-2).unwrap();
            }
            s.v_mps
        };
        // Below the peak the chair only creeps (the smoothed law has no true stiction).
        let held = settle(params);
        assert!(held < 0.015, "creep {held} m/s");
        let rolling = settle(TruthParams {
            breakaway_ratio: 1.0,
            ..params
        });
        assert!(rolling > 0.1, "without breakaway it rolls: {rolling} m/s");
        assert!(
            TruthModel::new(
                TruthParams {
                    breakaway_ratio: 0.9,
                    ..params
                },
                ChairGeometry::default()
            )
            .is_err()
        );
    }

    #[test]
    fn truth_steady_state_matches_friction_law() {
        // Viscous part set explicitly so that the test does not depend on the preset's estimate.
        let params = TruthParams {
            viscous_nspm: 20.0,
            ..TruthParams::loaded_chair()
        };
        let model = TruthModel::new(params, ChairGeometry::default()).unwrap();
        for force in [10.0, 20.0, 40.0] {
            let input = ChairWrench::new(force, 0.0);
            let mut s = ChairState::default();
            for _ in 0..8_000 {
                s = model.step_rk4(&s, input, 1e-2).unwrap();
            }
            // Steady state: F = sigma v + C_rr m g tanh(v/eps).
            let expected_v = (force - params.rolling_force_n()) / params.viscous_nspm;
            assert!(
                (s.v_mps - expected_v).abs() < 1e-3 * expected_v,
                "F {force}: v {} expected {expected_v}",
                s.v_mps
            );
            let law = model.friction(s.v_mps, 0.0).x;
            assert!((law - force).abs() < 1e-6);
            assert!(s.omega_radps.abs() < 1e-12 && s.y_m.abs() < 1e-9);
            assert!(s.x_m > 0.0);
        }
        // Below the rolling resistance a push barely moves the chair (smoothed Coulomb).
        let mut s = ChairState::default();
        for _ in 0..10_000 {
            s = model
                .step_rk4(
                    &s,
                    ChairWrench::new(0.5 * params.rolling_force_n(), 0.0),
                    1e-3,
                )
                .unwrap();
        }
        assert!(s.v_mps < 0.01);
    }

    #[test]
    fn truth_yaw_steady_state_and_kinematics() {
        let params = TruthParams::empty_chair();
        let geom = ChairGeometry::default();
        let model = TruthModel::new(params, geom).unwrap();
        let torque = 6.0;
        let mut s = ChairState::default();
        for _ in 0..60_000 {
            s = model
                .step_rk4(&s, ChairWrench::new(0.0, torque), 1e-3)
                .unwrap();
        }
        // The v equation couples to omega^2 through phi2 (turning in place needs a pull); with zero
        // F_x the chair creeps forward, so check the yaw balance including the gyroscopic term.
        let n = model.friction(s.v_mps, s.omega_radps);
        let c = coriolis_times_qd(&model.phi(), s.v_mps, s.omega_radps);
        assert!((c.y + n.y - torque).abs() < 1e-6);
        assert!((c.x + n.x).abs() < 1e-6);
        assert!(s.omega_radps > 0.0);
    }

    #[test]
    fn handle_force_mapping() {
        let geom = ChairGeometry::default();
        // Equal forward pushes: pure F_x.
        let w = geom.handle_forces_to_wrench(Vector2::new(10.0, 0.0), Vector2::new(10.0, 0.0));
        assert_eq!(w.force_x_n, 20.0);
        assert!(w.torque_z_nm.abs() < 1e-12);
        // Pushing the right handle more turns left (positive yaw).
        let w = geom.handle_forces_to_wrench(Vector2::new(0.0, 0.0), Vector2::new(10.0, 0.0));
        assert!((w.torque_z_nm - 10.0 * 0.225).abs() < 1e-12);
        // A leftward (+y) force at the handles (behind O) yaws the chair negatively.
        let w = geom.handle_forces_to_wrench(Vector2::new(0.0, 5.0), Vector2::new(0.0, 5.0));
        assert!((w.torque_z_nm + 2.0 * 5.0 * 0.15).abs() < 1e-12);
        assert_eq!(w.force_x_n, 0.0);
    }

    #[test]
    fn config_deserializes_with_units_in_names() {
        let g: ChairGeometry =
            serde_json::from_str(r#"{"track_width_m": 0.6, "handle_offset_m": 0.2}"#).unwrap();
        assert_eq!(g.track_width_m, 0.6);
        assert_eq!(g.handle_spacing_m, 0.45);
        assert!(serde_json::from_str::<ChairGeometry>(r#"{"track_width": 0.6}"#).is_err());
        let t: TruthParams = serde_json::from_str(r#"{"mass_kg": 11.8}"#).unwrap();
        assert_eq!(t.mass_kg, 11.8);
        assert!(TruthModel::new(t, g).is_ok());
        let mut bad = t;
        bad.rolling_resistance_coeff = -0.1;
        assert!(TruthModel::new(bad, g).is_err());
    }
}
