//! Online EKF identifying the wheelchair's mass, CoM, inertia and friction (model notes section 3).
//!
//! State `x = [v, omega, phi1..phi5]`, prediction at 100 Hz
//! `x+ = x + dt [M(phi)^-1 (Gamma - C(phi, qd) qd - N(phi, qd)); 0]` with the corrected, linear-in-phi
//! model of the `wheelchair` crate (errata 1-3); the parameters are a random walk. Measurement
//! `z = [v, omega]` (chair odometry). Analytic Jacobian (checked against finite differences in tests).
//!
//! Safeguards:
//! - **Aligned filtering**: the filter takes the *raw* wrench Gamma and the *raw* odometry z and applies
//!   the same moving average to both ([`EkfConfig::filter_window`]). For a (near) linear plant the
//!   filtered input then drives the filtered output, so the model stays consistent; filtering only Gamma
//!   delays the input against z and biased a 79.4 kg estimate to 18 kg (model notes). If the caller can
//!   only supply a pre-filtered Gamma, set the Gamma window to 1 and the z window to the same length as
//!   the upstream filter (same rate), see [`EkfConfig::gamma_window`]. Which Gamma sample drives
//!   the step into tick k (the previous one, or with [`EkfConfig::gamma_interval_mean`] the one
//!   stamped k) is a config choice: the sim's dynamics follow the force stamped k more closely,
//!   but on the step experiments that alignment left one loaded seed's mass 6 % low until the
//!   stop, so the shipped config keeps the previous sample.
//! - **Longer windows against input noise**: at constant speed the wrench noise is an error in
//!   the input variable that attenuates the estimated 1/m (the mass drifts up during a hold even
//!   with the simulator's true wrench as input). The shipped config averages over 0.4 s.
//! - **Projection** of phi onto the physical limits after every update; optionally
//!   ([`EkfConfig::weighted_projection`]) the lower bounds by a covariance-weighted projection,
//!   so that the states correlated with a clamped one move with it.
//! - **Excitation gating**: parameter rows of the Kalman gain are zeroed (and their random walk paused)
//!   while excitation is low: the chair must move and be pushed or accelerate; phi2 (m p_x) only while
//!   turning and moving; phi3, phi4 (yaw terms) only while turning; optionally
//!   ([`EkfConfig::mass_needs_rolling`]) phi1 only while rolling.
//! - **Input rejection**: NaN/inf or non-positive dt give an error and leave the state untouched.
//!
//! Optional extension, off by default ([`EkfConfig::estimate_coulomb`]): two more states, the
//! amplitude of a Coulomb rolling resistance F_c tanh(v / eps_v) and of a turning scrub torque
//! tau_s tanh(omega / eps_omega), estimated with the other parameters (projected to >= 0 and gated
//! like phi5 and phi4). Unlike the known-friction extension it needs no coefficient from outside:
//! a real chair's rolling resistance is not viscous, and the paper's viscous-only model makes the
//! mass absorb it. Off, both states stay exactly 0 with zero covariance and zero gain, so the filter
//! is the paper's. With [`EkfConfig::coulomb_yaw_viscous`] the yaw viscous coefficient is a third
//! extra state instead of sigma_v l_w^2 / 4, so that the yaw channel cannot pull sigma_v (and
//! through it the mass).
//!
//! Improved model only (issue 13: plants nobody tuned for), each switched by its own key and
//! argued in its field's docs: the forward channel as 1/m, sigma_v/m, F_c/m
//! ([`EkfConfig::inverse_mass_states`]: linear in the states, so a far prior does not bend the
//! Jacobian); a breakaway (Stribeck) excess F_s of the rolling force at standstill
//! ([`EkfConfig::estimate_breakaway`]: every push starts there); the forward channel learns only
//! above the breakaway regime ([`EkfConfig::forward_min_speed_mps`]: not from the settling creep);
//! and `[ekf.improved]` overrides of shared keys ([`EkfConfig::resolved`]) so that the paper
//! model keeps its published tuning.
//!
//! The whole filter (config, state, covariance, filter buffers) is serde-serialisable for a hot-swap.

/// The pipeline node (the only part that touches IPC).
pub mod node;

use nalgebra::{Matrix2, SMatrix, SVector, Vector2};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fmt;
use wheelchair::{
    ChairGeometry, ChairVelocity, ChairWrench, GRAVITY_MPS2, ModelError, Phi, PhysicalParams,
    ProjectionLimits, controller_friction, coriolis_times_qd, mass_matrix, solve_mass_matrix,
};

/// Number of EKF states: [v, omega, phi1..phi5, F_c, tau_s, sigma_omega, F_s] (the last four only
/// with [`EkfConfig::estimate_coulomb`], sigma_omega only with [`EkfConfig::coulomb_yaw_viscous`],
/// F_s only with [`EkfConfig::estimate_breakaway`]; otherwise they stay 0).
pub const STATE_DIM: usize = 11;
/// Index of the estimated Coulomb rolling force amplitude F_c, N.
pub const COULOMB_FORCE: usize = 7;
/// Index of the estimated scrub torque amplitude tau_s, N m.
pub const SCRUB_TORQUE: usize = 8;
/// Index of the separately estimated yaw viscous coefficient sigma_omega, N m s/rad.
pub const YAW_VISCOUS: usize = 9;
/// Index of the estimated breakaway excess F_s (static over rolling force at standstill), N.
pub const BREAKAWAY_FORCE: usize = 10;
pub type StateVector = SVector<f64, STATE_DIM>;
pub type StateMatrix = SMatrix<f64, STATE_DIM, STATE_DIM>;

/// Errors of the EKF.
#[derive(Debug, Clone, PartialEq)]
pub enum SysidError {
    NonFinite {
        what: &'static str,
    },
    OutOfRange {
        what: &'static str,
        value: f64,
        limit: f64,
    },
    Model(ModelError),
    /// The innovation covariance could not be inverted (should not happen with R > 0).
    SingularInnovation,
}

impl fmt::Display for SysidError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SysidError::NonFinite { what } => write!(f, "sysid: {what} is not finite"),
            SysidError::OutOfRange { what, value, limit } => {
                write!(f, "sysid: {what} = {value} is out of range (limit {limit})")
            }
            SysidError::Model(e) => write!(f, "sysid: {e}"),
            SysidError::SingularInnovation => write!(f, "sysid: innovation covariance is singular"),
        }
    }
}

impl std::error::Error for SysidError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SysidError::Model(e) => Some(e),
            _ => None,
        }
    }
}

impl From<ModelError> for SysidError {
    fn from(e: ModelError) -> Self {
        SysidError::Model(e)
    }
}

fn finite(what: &'static str, values: &[f64]) -> Result<(), SysidError> {
    if values.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(SysidError::NonFinite { what })
    }
}

/// A finite value above 0, or at 0 too when `zero_ok`.
fn above_zero(what: &'static str, value: f64, zero_ok: bool) -> Result<(), SysidError> {
    finite(what, &[value])?;
    if value > 0.0 || (zero_ok && value == 0.0) {
        Ok(())
    } else {
        Err(SysidError::OutOfRange {
            what,
            value,
            limit: 0.0,
        })
    }
}

fn non_negative(what: &'static str, value: f64) -> Result<(), SysidError> {
    above_zero(what, value, true)
}

fn positive(what: &'static str, value: f64) -> Result<(), SysidError> {
    above_zero(what, value, false)
}

/// Thresholds of the excitation gate. Our choices (estimates), tuned on synthetic data.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GatingConfig {
    /// The chair counts as moving above this |v| (filtered).
    pub min_speed_mps: f64,
    /// ... or above this |omega|; also the "turning" threshold for phi2, phi3, phi4.
    pub min_yaw_rate_radps: f64,
    /// Excited if |F_x| exceeds this while moving ...
    pub min_force_n: f64,
    /// ... or |tau_O| exceeds this ...
    pub min_torque_nm: f64,
    /// ... or the filtered acceleration (difference over one window) exceeds this.
    pub min_accel_mps2: f64,
    /// Moving-average window (samples) of the odometry the gate decides on, and over which it
    /// differences the acceleration; 0: the EKF's `measurement_window`. The gate needs a
    /// smoothed speed even when the filter's own window is short: on the raw camera speed
    /// (0.01 m/s noise) a 5 cm/s threshold flickers.
    #[serde(default)]
    pub window: usize,
}

impl GatingConfig {
    /// The gate's window for an EKF whose odometry window is `measurement_window`.
    pub fn window_for(&self, measurement_window: usize) -> usize {
        if self.window == 0 {
            measurement_window
        } else {
            self.window
        }
    }
}

impl Default for GatingConfig {
    fn default() -> Self {
        Self {
            min_speed_mps: 0.03,
            min_yaw_rate_radps: 0.05,
            min_force_n: 2.0,
            min_torque_nm: 0.5,
            min_accel_mps2: 0.1,
            window: 0,
        }
    }
}

/// EKF tunables. Defaults from the model notes (phi0, P0, R); process noise and windows are our
/// estimates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EkfConfig {
    pub geometry: ChairGeometry,
    /// Paper: [60, 0, 0, 30, 0.001].
    pub initial_phi: [f64; 5],
    /// Notes: (40 kg, 10 kg m, 10 kg m, 30 kg m^2, 50 N s/m).
    pub initial_phi_std: [f64; 5],
    pub initial_velocity_std: [f64; 2],
    /// R = diag(std^2); notes: about 0.01.
    pub measurement_std: [f64; 2],
    /// Velocity process noise, [m/s, rad/s] per sqrt(s) (absorbs model error such as Coulomb friction).
    pub velocity_process_std: [f64; 2],
    /// Random walk of phi per sqrt(s): lets the estimate follow a passenger change.
    pub phi_process_std: [f64; 5],
    /// Moving-average window (samples at the EKF rate) applied to Gamma.
    pub gamma_window: usize,
    /// Moving-average window applied to z; keep equal to `gamma_window` (aligned filtering).
    pub measurement_window: usize,
    pub gating: GatingConfig,
    pub projection: ProjectionLimits,
    /// Optional extension (0 = the paper's viscous-only model): a Coulomb rolling resistance
    /// C_rr g phi1 tanh(v / eps) added to N_v. It stays linear in phi (normal load = m g), so only C_rr
    /// must be known (coast-down test, or the sim's config). Without it a Coulomb-dominated chair
    /// biases the mass (measured +34 % on synthetic data).
    pub rolling_resistance_coeff: f64,
    /// eps of the tanh above, m/s.
    pub rolling_smoothing_mps: f64,
    /// Optional extension (0 = paper): a known turning scrub torque tau_s tanh(omega / eps) in N_omega.
    /// Unmodelled, a 2 N m scrub biased the mass by about 11 % on synthetic data.
    pub scrub_torque_nm: f64,
    /// eps of that tanh, rad/s.
    pub scrub_smoothing_radps: f64,
    /// Optional extension (false = paper): estimate the Coulomb rolling force F_c and the scrub
    /// torque tau_s as two more states (no outside coefficient needed).
    pub estimate_coulomb: bool,
    /// Initial [F_c, tau_s], [N, N m].
    pub coulomb_initial: [f64; 2],
    /// Their initial std, [N, N m]. Our choice: 5 N (C_rr 0.01 at 50 kg), 2 N m (notes: 1-5 N m).
    pub coulomb_initial_std: [f64; 2],
    /// Their random walk per sqrt(s).
    pub coulomb_process_std: [f64; 2],
    /// Smoothing [eps_v m/s, eps_omega rad/s] of the estimated terms' sign functions. Wider than a
    /// real wheel's so that the prediction stays well conditioned at rest (our choice).
    pub coulomb_smoothing: [f64; 2],
    /// Bounds (phi1 >= min mass, phi5 >= min sigma_v, F_c, tau_s >= 0) are enforced by a
    /// covariance-weighted projection of the updated states (the constraint as a perfect
    /// measurement, covariance kept) instead of clamping the violating state alone. A lone clamp
    /// leaves the correlated states where the unconstrained update put them; repeated every
    /// tick it let the empty chair's mass and sigma_v run away together (11 -> 130 kg).
    pub weighted_projection: bool,
    /// With `estimate_coulomb`: estimate the yaw viscous coefficient sigma_omega as its own state
    /// instead of sigma_v l_w^2 / 4 (erratum 3 counts two coefficients). Tied to sigma_v, the yaw
    /// channel (where phi2 v and sigma_omega are collinear at constant v and omega) pulled sigma_v
    /// during a turn, and through the x channel's sigma_v / F_c / m correlation the mass: loaded
    /// step +7 % during the omega hold.
    pub coulomb_yaw_viscous: bool,
    /// Initial std of that state, N m s/rad (its mean starts at sigma_v0 l_w^2 / 4). Our choice:
    /// the notes' sigma_v std 50 N s/m times l_w^2 / 4 is 3.8.
    pub yaw_viscous_initial_std: f64,
    /// Its random walk per sqrt(s).
    pub yaw_viscous_process_std: f64,
    /// The Gamma sample of tick k is the mean over (k-1, k] (the node's arm-state path averages
    /// the 500 Hz samples up to the odometry stamp), so it drives the prediction into tick k.
    /// False: the previous tick's Gamma does (an input sampled at the start of the interval).
    /// Measured on the sim: v[k] - v[k-1] follows the force stamped k (residual 0.43 N rms)
    /// better than the one stamped k-1 (0.56 N).
    #[serde(default)]
    pub gamma_interval_mean: bool,
    /// phi1 (the mass) updates only while the chair rolls (|v| above the gate's speed), not
    /// while it only turns in place. False: the paper's gate (any excitation).
    #[serde(default)]
    pub mass_needs_rolling: bool,
    /// Coulomb model only: the forward channel's parameters (m, sigma_v, F_c) update only while
    /// |v| is above this speed (0: the gate's `min_speed_mps`). Below a few cm/s a real chair's
    /// resistance is not the model's F_c tanh(v / eps): the casters' swivel and the tyres' flat
    /// spots add a breakaway force (up to 1.8x the rolling one) that decays over a few cm/s
    /// (Stribeck), and the chair creeps against it while the robot settles. Learnt there, the
    /// excess went into F_c and, through the F_c / m correlation, into the mass (loaded chairs
    /// 10-15 % low). At twice a Stribeck speed of 5 cm/s the excess is below 2 % of itself.
    #[serde(default)]
    pub forward_min_speed_mps: f64,
    /// Coulomb model only: the mass (1/m) updates only while the gate's |acceleration| exceeds
    /// this, m/s^2 (0: no such gate). The mass enters the dynamics only through m vd; at
    /// constant speed its regressor is the sensed wrench's noise, which as an error in the input
    /// variable attenuates 1/m: the mass drifted up through every hold (115 kg chair: to 470 kg
    /// over the 10 s turn with raw, unaveraged inputs). The friction terms keep learning there.
    #[serde(default)]
    pub mass_min_accel_mps2: f64,
    /// Coulomb model only: also estimate the breakaway excess F_s of the rolling resistance at
    /// standstill, N_v += F_s exp(-(v / v_s)^2) tanh(v / eps_v) (a Stribeck term). A chair's
    /// casters must swivel and its tyres roll out of their flat spots before it rolls: the force
    /// to start it is up to twice the rolling one (static over rolling friction of rubber on
    /// floors), and the excess fades within a few cm/s. The start of every push, where the
    /// chair accelerates hardest and the mass is identified, is exactly there; a model without
    /// it puts the excess into F_c and the mass.
    #[serde(default)]
    pub estimate_breakaway: bool,
    /// v_s of that term, m/s (our estimate: the excess fades over 5 cm/s, a caster's swivel
    /// over its trail of ~5 cm at walking-start speeds).
    #[serde(default = "default_breakaway_speed_mps")]
    pub breakaway_speed_mps: f64,
    /// Initial std of F_s, N (mean 0; our choice: 0.8 x a C_rr 0.04 rolling force of 60 kg).
    #[serde(default = "default_breakaway_initial_std")]
    pub breakaway_initial_std: f64,
    /// Coulomb model only: the forward channel's parameters are estimated as 1/m, sigma_v/m and
    /// F_c/m (the chair's response to a unit force, its viscous decay rate, its rolling-resistance
    /// deceleration C_rr g) instead of m, sigma_v, F_c. The forward dynamics vd = F/m - F_c/m
    /// tanh(v/eps) - sigma_v/m v (+ small yaw couplings) are linear in those, so the EKF's
    /// Jacobian does not depend on the estimate it is evaluated at: with m, the sensitivity
    /// d vd / d m = -(F - N)/m^2 was evaluated at the prior's friction (0), the whole push looked
    /// like acceleration, and the covariance of m collapsed within 0.5 s around a wrong value
    /// (replay with the true wrench and speed: 10 % error from the paper's prior, 0.5 % from the
    /// truth). Estimates and covariances are reported in the paper's phi all the same.
    #[serde(default)]
    pub inverse_mass_states: bool,
    /// Initial std of 1/m, 1/kg, with `inverse_mass_states` (the prior mean is 1/phi1_0). The
    /// linearised 40 kg at 60 kg (0.011/kg) would put a 10 kg chair (0.1/kg) 7 std away; 0.03
    /// puts it within 3 and a 130 kg one (0.0077/kg) within 0.3 (our choice).
    #[serde(default = "default_inverse_mass_initial_std")]
    pub inverse_mass_initial_std: f64,
    /// With `inverse_mass_states`: the largest mass the estimate may take, kg (keeps 1/m above
    /// 0). A chair + occupant of 500 kg is far beyond what the robot can push.
    #[serde(default = "default_max_mass_kg")]
    pub max_mass_kg: f64,
    /// Values the Coulomb (improved) model uses instead of the keys above that both models share
    /// (`[ekf.improved]`); the paper model ignores them. See [`EkfConfig::resolved`].
    #[serde(default)]
    pub improved: ImprovedOverrides,
}

/// Keys both models share that the Coulomb (improved) model may set apart, so that the paper
/// model keeps its published tuning. `None`: the shared value.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImprovedOverrides {
    pub gamma_window: Option<usize>,
    pub measurement_window: Option<usize>,
    pub gamma_interval_mean: Option<bool>,
    pub velocity_process_std: Option<[f64; 2]>,
    pub measurement_std: Option<[f64; 2]>,
    pub gating_window: Option<usize>,
}

fn default_inverse_mass_initial_std() -> f64 {
    0.03
}

fn default_max_mass_kg() -> f64 {
    500.0
}

fn default_breakaway_speed_mps() -> f64 {
    0.05
}

fn default_breakaway_initial_std() -> f64 {
    20.0
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            geometry: ChairGeometry::default(),
            initial_phi: Phi::PAPER_INITIAL.0,
            initial_phi_std: [40.0, 10.0, 10.0, 30.0, 50.0],
            initial_velocity_std: [0.05, 0.05],
            measurement_std: [0.01, 0.01],
            velocity_process_std: [0.02, 0.02],
            phi_process_std: [0.05, 0.01, 0.005, 0.02, 0.05],
            gamma_window: 10,
            measurement_window: 10,
            gating: GatingConfig::default(),
            projection: ProjectionLimits::default(),
            rolling_resistance_coeff: 0.0,
            rolling_smoothing_mps: 0.01,
            scrub_torque_nm: 0.0,
            scrub_smoothing_radps: 0.02,
            estimate_coulomb: false,
            coulomb_initial: [0.0, 0.0],
            coulomb_initial_std: [5.0, 2.0],
            coulomb_process_std: [0.05, 0.01],
            coulomb_smoothing: [0.03, 0.05],
            weighted_projection: false,
            coulomb_yaw_viscous: false,
            yaw_viscous_initial_std: 4.0,
            yaw_viscous_process_std: 0.005,
            gamma_interval_mean: false,
            mass_needs_rolling: false,
            forward_min_speed_mps: 0.0,
            mass_min_accel_mps2: 0.0,
            estimate_breakaway: false,
            breakaway_speed_mps: default_breakaway_speed_mps(),
            breakaway_initial_std: default_breakaway_initial_std(),
            inverse_mass_states: false,
            inverse_mass_initial_std: default_inverse_mass_initial_std(),
            max_mass_kg: default_max_mass_kg(),
            improved: ImprovedOverrides::default(),
        }
    }
}

impl EkfConfig {
    /// True when sigma_omega is its own state (it needs the Coulomb model).
    pub fn yaw_viscous_estimated(&self) -> bool {
        self.estimate_coulomb && self.coulomb_yaw_viscous
    }

    /// True when the breakaway excess F_s is estimated (Coulomb model).
    pub fn breakaway_estimated(&self) -> bool {
        self.estimate_coulomb && self.estimate_breakaway
    }

    /// True when the forward channel's parameters are 1/m, sigma_v/m, F_c/m (Coulomb model).
    pub fn inverse_mass_estimated(&self) -> bool {
        self.estimate_coulomb && self.inverse_mass_states
    }

    /// The config the filter runs: with the Coulomb model, [`EkfConfig::improved`]'s values
    /// replace the shared ones (and are cleared); the paper model's config is returned as is.
    pub fn resolved(mut self) -> Self {
        if !self.estimate_coulomb {
            return self;
        }
        let o = std::mem::take(&mut self.improved);
        if let Some(v) = o.gamma_window {
            self.gamma_window = v;
        }
        if let Some(v) = o.measurement_window {
            self.measurement_window = v;
        }
        if let Some(v) = o.gamma_interval_mean {
            self.gamma_interval_mean = v;
        }
        if let Some(v) = o.velocity_process_std {
            self.velocity_process_std = v;
        }
        if let Some(v) = o.measurement_std {
            self.measurement_std = v;
        }
        if let Some(v) = o.gating_window {
            self.gating.window = v;
        }
        self
    }

    /// Sets both windows to `n` (the aligned default).
    pub fn with_filter_window(mut self, n: usize) -> Self {
        self.gamma_window = n;
        self.measurement_window = n;
        self
    }

    /// Group delay of the moving average over `n` samples, in samples: (n - 1) / 2.
    pub fn filter_delay_samples(n: usize) -> f64 {
        (n.max(1) - 1) as f64 / 2.0
    }

    /// Checks every value, group by group; the first bad one is named.
    pub fn validate(&self) -> Result<(), SysidError> {
        self.geometry.validate()?;
        self.validate_filter()?;
        self.validate_friction_model()?;
        self.validate_improved_overrides()?;
        self.validate_mass_and_breakaway()?;
        self.validate_gating()
    }

    /// The EKF's initial state, its noise and the moving-average windows.
    fn validate_filter(&self) -> Result<(), SysidError> {
        finite("initial_phi", &self.initial_phi)?;
        for s in self
            .initial_phi_std
            .iter()
            .chain(&self.initial_velocity_std)
            .chain(&self.measurement_std)
        {
            positive("initial/measurement std", *s)?;
        }
        for s in self
            .velocity_process_std
            .iter()
            .chain(&self.phi_process_std)
        {
            non_negative("process std", *s)?;
        }
        for (what, n) in [
            ("gamma_window", self.gamma_window),
            ("measurement_window", self.measurement_window),
        ] {
            if n == 0 {
                return Err(SysidError::OutOfRange {
                    what,
                    value: 0.0,
                    limit: 1.0,
                });
            }
        }
        Ok(())
    }

    /// The friction model of the paper and the improved EKF.
    fn validate_friction_model(&self) -> Result<(), SysidError> {
        non_negative("rolling_resistance_coeff", self.rolling_resistance_coeff)?;
        positive("rolling_smoothing_mps", self.rolling_smoothing_mps)?;
        non_negative("scrub_torque_nm", self.scrub_torque_nm)?;
        positive("scrub_smoothing_radps", self.scrub_smoothing_radps)?;
        finite("coulomb_initial", &self.coulomb_initial)?;
        for (what, v) in [
            ("coulomb_initial", self.coulomb_initial[0]),
            ("coulomb_initial", self.coulomb_initial[1]),
            ("coulomb_process_std", self.coulomb_process_std[0]),
            ("coulomb_process_std", self.coulomb_process_std[1]),
        ] {
            non_negative(what, v)?;
        }
        positive("yaw_viscous_initial_std", self.yaw_viscous_initial_std)?;
        non_negative("forward_min_speed_mps", self.forward_min_speed_mps)?;
        Ok(())
    }

    /// The improved EKF's overrides of the windows and noise.
    fn validate_improved_overrides(&self) -> Result<(), SysidError> {
        let o = &self.improved;
        for (what, n) in [
            ("improved.gamma_window", o.gamma_window),
            ("improved.measurement_window", o.measurement_window),
        ] {
            if n == Some(0) {
                return Err(SysidError::OutOfRange {
                    what,
                    value: 0.0,
                    limit: 1.0,
                });
            }
        }
        for s in o.velocity_process_std.iter().flatten() {
            non_negative("improved.velocity_process_std", *s)?;
        }
        for s in o.measurement_std.iter().flatten() {
            positive("improved.measurement_std", *s)?;
        }
        Ok(())
    }

    /// The online mass estimate and the breakaway (Coulomb) states.
    fn validate_mass_and_breakaway(&self) -> Result<(), SysidError> {
        non_negative("mass_min_accel_mps2", self.mass_min_accel_mps2)?;
        positive("breakaway_speed_mps", self.breakaway_speed_mps)?;
        positive("breakaway_initial_std", self.breakaway_initial_std)?;
        positive("inverse_mass_initial_std", self.inverse_mass_initial_std)?;
        positive("max_mass_kg", self.max_mass_kg)?;
        self.projection.validate().map_err(SysidError::Model)?;
        if self.max_mass_kg <= self.projection.min_mass_kg {
            return Err(SysidError::OutOfRange {
                what: "max_mass_kg",
                value: self.max_mass_kg,
                limit: self.projection.min_mass_kg,
            });
        }
        non_negative("yaw_viscous_process_std", self.yaw_viscous_process_std)?;
        for v in self
            .coulomb_initial_std
            .iter()
            .chain(&self.coulomb_smoothing)
        {
            positive("coulomb_initial_std / coulomb_smoothing", *v)?;
        }
        Ok(())
    }

    /// The excitation gating of the updates.
    fn validate_gating(&self) -> Result<(), SysidError> {
        let g = &self.gating;
        for (what, v) in [
            ("gating.min_speed_mps", g.min_speed_mps),
            ("gating.min_yaw_rate_radps", g.min_yaw_rate_radps),
            ("gating.min_force_n", g.min_force_n),
            ("gating.min_torque_nm", g.min_torque_nm),
            ("gating.min_accel_mps2", g.min_accel_mps2),
        ] {
            positive(what, v)?;
        }
        Ok(())
    }
}

/// Moving average over the last `window` 2-vectors (fewer while filling up).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct MovingAverage2 {
    window: usize,
    samples: VecDeque<[f64; 2]>,
    sum: [f64; 2],
    pushes_since_resum: usize,
}

impl MovingAverage2 {
    fn new(window: usize) -> Self {
        Self {
            window,
            samples: VecDeque::with_capacity(window),
            sum: [0.0; 2],
            pushes_since_resum: 0,
        }
    }

    fn push(&mut self, x: [f64; 2]) -> [f64; 2] {
        if self.samples.len() == self.window
            && let Some(old) = self.samples.pop_front()
        {
            self.sum[0] -= old[0];
            self.sum[1] -= old[1];
        }
        self.samples.push_back(x);
        self.sum[0] += x[0];
        self.sum[1] += x[1];
        // Re-sum once per window so rounding errors of the running sum cannot accumulate.
        self.pushes_since_resum += 1;
        if self.pushes_since_resum >= self.window {
            self.pushes_since_resum = 0;
            self.sum = self
                .samples
                .iter()
                .fold([0.0; 2], |s, v| [s[0] + v[0], s[1] + v[1]]);
        }
        let n = self.samples.len() as f64;
        [self.sum[0] / n, self.sum[1] / n]
    }
}

/// Which parameters were allowed to update on the last tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct GateState {
    pub excited: bool,
    /// Per parameter phi1..phi5.
    pub phi_updated: [bool; 5],
    /// [F_c, tau_s] (always false unless `estimate_coulomb`).
    #[serde(default)]
    pub coulomb_updated: [bool; 2],
    /// sigma_omega (always false unless it is estimated on its own).
    #[serde(default)]
    pub yaw_viscous_updated: bool,
    /// F_s (always false unless it is estimated).
    #[serde(default)]
    pub breakaway_updated: bool,
}

/// The current estimate with derived physical parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub phi: Phi,
    /// Mass, CoM, inertia about the CoM, sigma_v derived from phi.
    pub physical: PhysicalParams,
    /// sigma_omega, N m s/rad: sigma_v l_w^2 / 4, or its own state with `coulomb_yaw_viscous`.
    pub sigma_omega_nmsprad: f64,
    /// Filtered chair velocity estimate.
    pub velocity: ChairVelocity,
    /// One-sigma of phi1..phi5 (sqrt of the covariance diagonal).
    pub phi_std: [f64; 5],
    /// Full covariance of the state (see [`STATE_DIM`]), row major.
    pub covariance: [[f64; STATE_DIM]; STATE_DIM],
    /// Estimated [F_c N, tau_s N m] (0 unless `estimate_coulomb`).
    pub coulomb: [f64; 2],
    pub coulomb_std: [f64; 2],
    /// Estimated breakaway excess F_s, N (0 unless `estimate_breakaway`), and its std.
    #[serde(default)]
    pub breakaway_force_n: f64,
    #[serde(default)]
    pub breakaway_force_std_n: f64,
    pub gate: GateState,
    /// Number of accepted ticks.
    pub ticks: u64,
}

/// The online EKF.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ekf {
    cfg: EkfConfig,
    x: StateVector,
    p: StateMatrix,
    gamma_filter: MovingAverage2,
    z_filter: MovingAverage2,
    /// Filtered Gamma of the previous tick: it acts over [k-1, k] (unless
    /// [`EkfConfig::gamma_interval_mean`]).
    last_gamma: Option<[f64; 2]>,
    /// The gate's own moving average of z ([`GatingConfig::window`]).
    gate_filter: MovingAverage2,
    /// History of the gate's z (one window) for the excitation acceleration.
    z_history: VecDeque<[f64; 2]>,
    gate: GateState,
    ticks: u64,
}

/// Optional known friction terms on top of the paper's viscous model (all zero = paper).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct KnownFriction {
    /// C_rr g: the Coulomb rolling force is C_rr g phi1 tanh(v / eps_v).
    pub rolling_coeff_g_mps2: f64,
    pub rolling_smoothing_mps: f64,
    /// Scrub torque tau_s tanh(omega / eps_omega).
    pub scrub_torque_nm: f64,
    pub scrub_smoothing_radps: f64,
    /// Smoothing [eps_v, eps_omega] of the *estimated* Coulomb states x[7], x[8] (their amplitudes
    /// are states, not known); 0 disables them.
    pub estimated_smoothing: [f64; 2],
    /// The yaw viscous term is x[9] omega (a state) instead of sigma_v l_w^2 / 4 omega.
    #[serde(default)]
    pub estimated_yaw_viscous: bool,
    /// Stribeck speed v_s of the estimated breakaway excess x[10] exp(-(v/v_s)^2) tanh(v/eps_v)
    /// in N_v, m/s; 0 disables it.
    #[serde(default)]
    pub estimated_breakaway_speed_mps: f64,
}

/// Continuous-time dynamics f(x, Gamma) = [M^-1 (Gamma - C qd - N); 0] and its Jacobian df/dx.
pub fn dynamics_and_jacobian(
    x: &StateVector,
    gamma: Vector2<f64>,
    geometry: &ChairGeometry,
    known: &KnownFriction,
) -> Result<(StateVector, StateMatrix), SysidError> {
    let (v, w) = (x[0], x[1]);
    let phi = Phi([x[2], x[3], x[4], x[5], x[6]]);
    let s = geometry.track_width_m * geometry.track_width_m / 4.0;
    let sw = FrictionSwitches::at(v, w, known);
    let (f_c, tau_s, f_s) = (x[COULOMB_FORCE], x[SCRUB_TORQUE], x[BREAKAWAY_FORCE]);
    let coulomb = Vector2::new(
        known.rolling_coeff_g_mps2 * phi.0[0] * sw.th_v + f_c * sw.th_ev + f_s * sw.st,
        known.scrub_torque_nm * sw.th_w + tau_s * sw.th_ew,
    );
    let (sigma_w, viscous) = if known.estimated_yaw_viscous {
        (
            x[YAW_VISCOUS],
            Vector2::new(phi.0[4] * v, x[YAW_VISCOUS] * w),
        )
    } else {
        (s * phi.0[4], controller_friction(&phi, geometry, v, w))
    };
    let r = gamma - coriolis_times_qd(&phi, v, w) - viscous - coulomb;
    let a = solve_mass_matrix(&phi, r)?;
    let m = mass_matrix(&phi);
    let m_inv = m.try_inverse().ok_or(SysidError::Model(
        ModelError::MassMatrixNotPositiveDefinite {
            det: m.determinant(),
            phi1: phi.0[0],
        },
    ))?;
    let dr = ResidualJacobian::at(x, &phi, s, sigma_w, &sw, known);
    let mut f = StateVector::zeros();
    f[0] = a.x;
    f[1] = a.y;
    Ok((f, acceleration_jacobian(&m_inv, a, &dr, w, &sw, known)))
}

/// The smoothed switches of the friction terms at (v, omega): tanh(v / eps) per term, the
/// breakaway's exp(-(v/v_s)^2) tanh(v/eps_v) and its derivative in v (0 where disabled).
#[derive(Debug, Clone, Copy)]
struct FrictionSwitches {
    /// Known rolling and scrub terms.
    th_v: f64,
    th_w: f64,
    /// Estimated Coulomb and scrub states.
    th_ev: f64,
    th_ew: f64,
    /// Breakaway excess, per unit F_s, and d/dv of it.
    st: f64,
    dst_dv: f64,
}

impl FrictionSwitches {
    fn at(v: f64, w: f64, known: &KnownFriction) -> Self {
        let th_v = if known.rolling_coeff_g_mps2 != 0.0 {
            (v / known.rolling_smoothing_mps).tanh()
        } else {
            0.0
        };
        let th_w = if known.scrub_torque_nm != 0.0 {
            (w / known.scrub_smoothing_radps).tanh()
        } else {
            0.0
        };
        let [eps_ev, eps_ew] = known.estimated_smoothing;
        let th_ev = if eps_ev > 0.0 {
            (v / eps_ev).tanh()
        } else {
            0.0
        };
        let th_ew = if eps_ew > 0.0 {
            (w / eps_ew).tanh()
        } else {
            0.0
        };
        // Breakaway excess F_s exp(-(v/v_s)^2) tanh(v/eps_v) and its derivative in v.
        let v_s = known.estimated_breakaway_speed_mps;
        let (st, dst_dv) = if v_s > 0.0 && eps_ev > 0.0 {
            let e = (-(v / v_s).powi(2)).exp();
            (
                e * th_ev,
                e * ((1.0 - th_ev * th_ev) / eps_ev - 2.0 * v / (v_s * v_s) * th_ev),
            )
        } else {
            (0.0, 0.0)
        };
        Self {
            th_v,
            th_w,
            th_ev,
            th_ew,
            st,
            dst_dv,
        }
    }
}

/// Derivatives of the residual r = Gamma - C qd - N: by [v, omega], and by each phi_i.
#[derive(Debug, Clone, Copy)]
struct ResidualJacobian {
    dqd: Matrix2<f64>,
    dphi: [Vector2<f64>; 5],
}

impl ResidualJacobian {
    fn at(
        x: &StateVector,
        phi: &Phi,
        s: f64,
        sigma_w: f64,
        sw: &FrictionSwitches,
        known: &KnownFriction,
    ) -> Self {
        let (v, w) = (x[0], x[1]);
        let (f_c, tau_s, f_s) = (x[COULOMB_FORCE], x[SCRUB_TORQUE], x[BREAKAWAY_FORCE]);
        let [eps_ev, eps_ew] = known.estimated_smoothing;
        let FrictionSwitches {
            th_v,
            th_w,
            th_ev,
            th_ew,
            ..
        } = *sw;
        let (p2, p5) = (phi.0[1], phi.0[4]);
        let dcoulomb_dv = if known.rolling_coeff_g_mps2 != 0.0 {
            known.rolling_coeff_g_mps2 * phi.0[0] * (1.0 - th_v * th_v)
                / known.rolling_smoothing_mps
        } else {
            0.0
        };
        let dscrub_dw = if known.scrub_torque_nm != 0.0 {
            known.scrub_torque_nm * (1.0 - th_w * th_w) / known.scrub_smoothing_radps
        } else {
            0.0
        };
        let dest_dv = if eps_ev > 0.0 {
            f_c * (1.0 - th_ev * th_ev) / eps_ev + f_s * sw.dst_dv
        } else {
            0.0
        };
        let dest_dw = if eps_ew > 0.0 {
            tau_s * (1.0 - th_ew * th_ew) / eps_ew
        } else {
            0.0
        };
        Self {
            dqd: Matrix2::new(
                -p5 - dcoulomb_dv - dest_dv,
                2.0 * p2 * w,
                -p2 * w,
                -p2 * v - sigma_w - dscrub_dw - dest_dw,
            ),
            dphi: [
                Vector2::new(-known.rolling_coeff_g_mps2 * th_v, 0.0),
                Vector2::new(w * w, -w * v),
                Vector2::zeros(),
                Vector2::zeros(),
                if known.estimated_yaw_viscous {
                    Vector2::new(-v, 0.0)
                } else {
                    Vector2::new(-v, -s * w)
                },
            ],
        }
    }
}

/// df/dx of the accelerations a = M^-1 r (the rows of v and omega; the parameters' rows are 0).
fn acceleration_jacobian(
    m_inv: &Matrix2<f64>,
    a: Vector2<f64>,
    dr: &ResidualJacobian,
    w: f64,
    sw: &FrictionSwitches,
    known: &KnownFriction,
) -> StateMatrix {
    // dM/dphi_i
    let dm_dphi = [
        Matrix2::new(1.0, 0.0, 0.0, 0.0),
        Matrix2::zeros(),
        Matrix2::new(0.0, -1.0, -1.0, 0.0),
        Matrix2::new(0.0, 0.0, 0.0, 1.0),
        Matrix2::zeros(),
    ];
    let mut jac = StateMatrix::zeros();
    let da_dqd = m_inv * dr.dqd;
    jac.fixed_view_mut::<2, 2>(0, 0).copy_from(&da_dqd);
    for i in 0..5 {
        // d(M^-1 r)/dphi = M^-1 (dr/dphi - dM/dphi M^-1 r)
        let col = m_inv * (dr.dphi[i] - dm_dphi[i] * a);
        jac[(0, 2 + i)] = col.x;
        jac[(1, 2 + i)] = col.y;
    }
    // d(M^-1 r)/d[F_c, tau_s] = M^-1 dr/d[.], M does not depend on them.
    let col_fc = m_inv * Vector2::new(-sw.th_ev, 0.0);
    let col_ts = m_inv * Vector2::new(0.0, -sw.th_ew);
    jac[(0, COULOMB_FORCE)] = col_fc.x;
    jac[(1, COULOMB_FORCE)] = col_fc.y;
    jac[(0, SCRUB_TORQUE)] = col_ts.x;
    jac[(1, SCRUB_TORQUE)] = col_ts.y;
    let col_fs = m_inv * Vector2::new(-sw.st, 0.0);
    jac[(0, BREAKAWAY_FORCE)] = col_fs.x;
    jac[(1, BREAKAWAY_FORCE)] = col_fs.y;
    if known.estimated_yaw_viscous {
        let col_sw = m_inv * Vector2::new(0.0, -w);
        jac[(0, YAW_VISCOUS)] = col_sw.x;
        jac[(1, YAW_VISCOUS)] = col_sw.y;
    }
    jac
}

/// States that the inverse-mass coordinates hold per unit mass: sigma_v, F_c, F_s.
const PER_MASS: [usize; 3] = [6, COULOMB_FORCE, BREAKAWAY_FORCE];

/// The state in the model's coordinates ([v, omega, phi1..phi5, F_c, tau_s, sigma_omega, F_s])
/// and T = d x_model / d x at `x`. The identity unless [`EkfConfig::inverse_mass_estimated`],
/// where the filter's state 2 is 1/m and states 6, 7, 10 are sigma_v/m, F_c/m, F_s/m.
fn to_model(cfg: &EkfConfig, x: &StateVector) -> (StateVector, StateMatrix) {
    let mut t = StateMatrix::identity();
    if !cfg.inverse_mass_estimated() {
        return (*x, t);
    }
    let a = x[2];
    let mut m = *x;
    m[2] = 1.0 / a;
    t[(2, 2)] = -1.0 / (a * a);
    for i in PER_MASS {
        m[i] = x[i] / a;
        t[(i, 2)] = -x[i] / (a * a);
        t[(i, i)] = 1.0 / a;
    }
    (m, t)
}

/// The filter's state of a model-coordinates state, and d x / d x_model there.
fn from_model(cfg: &EkfConfig, xm: &StateVector) -> (StateVector, StateMatrix) {
    let mut t = StateMatrix::identity();
    if !cfg.inverse_mass_estimated() {
        return (*xm, t);
    }
    let m = xm[2];
    let mut x = *xm;
    x[2] = 1.0 / m;
    t[(2, 2)] = -1.0 / (m * m);
    for i in PER_MASS {
        x[i] = xm[i] / m;
        t[(i, 2)] = -xm[i] / (m * m);
        t[(i, i)] = 1.0 / m;
    }
    (x, t)
}

impl Ekf {
    pub fn new(cfg: EkfConfig) -> Result<Self, SysidError> {
        cfg.validate()?;
        let phi = Phi(cfg.initial_phi).project(&cfg.projection)?;
        let mut x = StateVector::zeros();
        for i in 0..5 {
            x[2 + i] = phi.0[i];
        }
        let mut p = StateMatrix::zeros();
        for i in 0..2 {
            p[(i, i)] = cfg.initial_velocity_std[i].powi(2);
        }
        for i in 0..5 {
            p[(2 + i, 2 + i)] = cfg.initial_phi_std[i].powi(2);
        }
        if cfg.estimate_coulomb {
            // Off, these rows stay exactly zero: the filter is the paper's.
            for (j, idx) in [COULOMB_FORCE, SCRUB_TORQUE].into_iter().enumerate() {
                x[idx] = cfg.coulomb_initial[j];
                p[(idx, idx)] = cfg.coulomb_initial_std[j].powi(2);
            }
            if cfg.coulomb_yaw_viscous {
                x[YAW_VISCOUS] = cfg.geometry.sigma_omega(phi.0[4]);
                p[(YAW_VISCOUS, YAW_VISCOUS)] = cfg.yaw_viscous_initial_std.powi(2);
            }
        }
        if cfg.breakaway_estimated() {
            p[(BREAKAWAY_FORCE, BREAKAWAY_FORCE)] = cfg.breakaway_initial_std.powi(2);
        }
        let (x, p) = if cfg.inverse_mass_estimated() {
            // The prior of sigma_v/m and F_c/m is the linearised one of sigma_v and F_c (their
            // means are ~0, so they are uncorrelated with 1/m); 1/m gets its own std.
            let (x, t) = from_model(&cfg, &x);
            let mut p = t * p * t.transpose();
            for k in 0..STATE_DIM {
                p[(2, k)] = 0.0;
                p[(k, 2)] = 0.0;
            }
            p[(2, 2)] = cfg.inverse_mass_initial_std.powi(2);
            (x, p)
        } else {
            (x, p)
        };
        Ok(Self {
            cfg,
            x,
            p,
            gamma_filter: MovingAverage2::new(cfg.gamma_window),
            z_filter: MovingAverage2::new(cfg.measurement_window),
            last_gamma: None,
            gate_filter: MovingAverage2::new(cfg.gating.window_for(cfg.measurement_window)),
            z_history: VecDeque::with_capacity(cfg.gating.window_for(cfg.measurement_window) + 1),
            gate: GateState::default(),
            ticks: 0,
        })
    }

    pub fn config(&self) -> &EkfConfig {
        &self.cfg
    }

    /// The same estimate (state, covariance) under new tunables: a hot-swapped successor keeps
    /// its predecessor's estimate and its own configuration. Filters whose window changed restart
    /// empty (they refill within one window); Coulomb states switched on start at their prior.
    pub fn reconfigured(mut self, cfg: EkfConfig) -> Result<Self, SysidError> {
        cfg.validate()?;
        // Work in the model's coordinates; the new config's own ones at the end.
        if self.cfg.inverse_mass_estimated() {
            let (xm, t) = to_model(&self.cfg, &self.x);
            self.p = t * self.p * t.transpose();
            self.x = xm;
            self.cfg.inverse_mass_states = false;
        }
        if cfg.gamma_window != self.cfg.gamma_window {
            self.gamma_filter = MovingAverage2::new(cfg.gamma_window);
            self.last_gamma = None;
        }
        if cfg.measurement_window != self.cfg.measurement_window {
            self.z_filter = MovingAverage2::new(cfg.measurement_window);
            self.last_gamma = None;
        }
        let gate_window = cfg.gating.window_for(cfg.measurement_window);
        if gate_window != self.cfg.gating.window_for(self.cfg.measurement_window) {
            self.gate_filter = MovingAverage2::new(gate_window);
            self.z_history.clear();
        }
        if cfg.yaw_viscous_estimated() != self.cfg.yaw_viscous_estimated() {
            for k in 0..self.p.nrows() {
                self.p[(YAW_VISCOUS, k)] = 0.0;
                self.p[(k, YAW_VISCOUS)] = 0.0;
            }
            self.x[YAW_VISCOUS] = 0.0;
            if cfg.yaw_viscous_estimated() {
                self.x[YAW_VISCOUS] = cfg.geometry.sigma_omega(self.x[6]);
                self.p[(YAW_VISCOUS, YAW_VISCOUS)] = cfg.yaw_viscous_initial_std.powi(2);
            }
        }
        if cfg.estimate_coulomb != self.cfg.estimate_coulomb {
            for (j, idx) in [COULOMB_FORCE, SCRUB_TORQUE].into_iter().enumerate() {
                for k in 0..self.p.nrows() {
                    self.p[(idx, k)] = 0.0;
                    self.p[(k, idx)] = 0.0;
                }
                if cfg.estimate_coulomb {
                    self.x[idx] = cfg.coulomb_initial[j];
                    self.p[(idx, idx)] = cfg.coulomb_initial_std[j].powi(2);
                } else {
                    self.x[idx] = 0.0;
                }
            }
        }
        if cfg.breakaway_estimated() != self.cfg.breakaway_estimated() {
            for k in 0..self.p.nrows() {
                self.p[(BREAKAWAY_FORCE, k)] = 0.0;
                self.p[(k, BREAKAWAY_FORCE)] = 0.0;
            }
            self.x[BREAKAWAY_FORCE] = 0.0;
            if cfg.breakaway_estimated() {
                self.p[(BREAKAWAY_FORCE, BREAKAWAY_FORCE)] = cfg.breakaway_initial_std.powi(2);
            }
        }
        if cfg.inverse_mass_estimated() {
            let (x, t) = from_model(&cfg, &self.x);
            self.p = t * self.p * t.transpose();
            self.x = x;
        }
        self.cfg = cfg;
        Ok(self)
    }

    /// Group delay of the EKF's own moving averages, s, for a tick period `dt_s`.
    pub fn filter_delay_s(&self, dt_s: f64) -> f64 {
        EkfConfig::filter_delay_samples(self.cfg.measurement_window) * dt_s
    }

    pub fn phi(&self) -> Phi {
        let x = self.state();
        Phi([x[2], x[3], x[4], x[5], x[6]])
    }

    /// The state in the model's coordinates ([v, omega, phi1..phi5, F_c, tau_s, sigma_omega]),
    /// whatever the filter's own ([`EkfConfig::inverse_mass_states`]).
    pub fn state(&self) -> StateVector {
        to_model(&self.cfg, &self.x).0
    }

    /// The covariance of [`Ekf::state`] (linearised where the filter's coordinates differ).
    pub fn covariance(&self) -> StateMatrix {
        if !self.cfg.inverse_mass_estimated() {
            return self.p;
        }
        let (_, t) = to_model(&self.cfg, &self.x);
        t * self.p * t.transpose()
    }

    /// The known (non-estimated) friction terms of the config.
    pub fn known_friction(&self) -> KnownFriction {
        KnownFriction {
            rolling_coeff_g_mps2: self.cfg.rolling_resistance_coeff * GRAVITY_MPS2,
            rolling_smoothing_mps: self.cfg.rolling_smoothing_mps,
            scrub_torque_nm: self.cfg.scrub_torque_nm,
            scrub_smoothing_radps: self.cfg.scrub_smoothing_radps,
            estimated_smoothing: if self.cfg.estimate_coulomb {
                self.cfg.coulomb_smoothing
            } else {
                [0.0, 0.0]
            },
            estimated_yaw_viscous: self.yaw_viscous_estimated(),
            estimated_breakaway_speed_mps: if self.cfg.breakaway_estimated() {
                self.cfg.breakaway_speed_mps
            } else {
                0.0
            },
        }
    }

    /// True when sigma_omega is its own state.
    pub fn yaw_viscous_estimated(&self) -> bool {
        self.cfg.yaw_viscous_estimated()
    }

    /// The 5x5 parameter block of the covariance.
    pub fn phi_covariance(&self) -> SMatrix<f64, 5, 5> {
        self.covariance().fixed_view::<5, 5>(2, 2).into_owned()
    }

    /// Estimate with derived physical parameters.
    pub fn estimate(&self) -> Estimate {
        let x = self.state();
        let p = self.covariance();
        let phi = self.phi();
        // phi is kept projected (phi1 >= 1 kg), so to_physical cannot fail; fall back defensively.
        let physical = phi.to_physical().unwrap_or(PhysicalParams {
            mass_kg: phi.0[0],
            com_x_m: 0.0,
            com_y_m: 0.0,
            inertia_com_kgm2: phi.0[3],
            sigma_v_nspm: phi.0[4],
        });
        let mut covariance = [[0.0; STATE_DIM]; STATE_DIM];
        for (i, row) in covariance.iter_mut().enumerate() {
            for (j, c) in row.iter_mut().enumerate() {
                *c = p[(i, j)];
            }
        }
        Estimate {
            phi,
            physical,
            sigma_omega_nmsprad: if self.yaw_viscous_estimated() {
                x[YAW_VISCOUS]
            } else {
                self.cfg.geometry.sigma_omega(phi.0[4])
            },
            velocity: ChairVelocity::new(x[0], x[1]),
            phi_std: std::array::from_fn(|i| p[(2 + i, 2 + i)].max(0.0).sqrt()),
            covariance,
            coulomb: [x[COULOMB_FORCE], x[SCRUB_TORQUE]],
            coulomb_std: [
                p[(COULOMB_FORCE, COULOMB_FORCE)].max(0.0).sqrt(),
                p[(SCRUB_TORQUE, SCRUB_TORQUE)].max(0.0).sqrt(),
            ],
            breakaway_force_n: x[BREAKAWAY_FORCE],
            breakaway_force_std_n: p[(BREAKAWAY_FORCE, BREAKAWAY_FORCE)].max(0.0).sqrt(),
            gate: self.gate,
            ticks: self.ticks,
        }
    }

    /// One 100 Hz tick with the raw handle wrench Gamma in {W} and the raw chair odometry z.
    /// On error the filter is unchanged (a NaN never reaches the state or the filter buffers).
    pub fn step(
        &mut self,
        gamma_raw: ChairWrench,
        z_raw: ChairVelocity,
        dt_s: f64,
    ) -> Result<Estimate, SysidError> {
        positive("dt_s", dt_s)?;
        finite("wrench", &[gamma_raw.force_x_n, gamma_raw.torque_z_nm])?;
        finite("odometry", &[z_raw.v_mps, z_raw.omega_radps])?;
        let mut next = self.clone();
        next.step_unchecked(gamma_raw, z_raw, dt_s)?;
        if next.x.iter().chain(next.p.iter()).any(|v| !v.is_finite()) {
            return Err(SysidError::NonFinite {
                what: "updated state",
            });
        }
        *self = next;
        Ok(self.estimate())
    }

    fn step_unchecked(
        &mut self,
        gamma_raw: ChairWrench,
        z_raw: ChairVelocity,
        dt: f64,
    ) -> Result<(), SysidError> {
        let gamma_f = self
            .gamma_filter
            .push([gamma_raw.force_x_n, gamma_raw.torque_z_nm]);
        let z_f = self.z_filter.push([z_raw.v_mps, z_raw.omega_radps]);
        let z_g = self.gate_filter.push([z_raw.v_mps, z_raw.omega_radps]);
        self.z_history.push_back(z_g);
        if self.z_history.len() > self.cfg.gating.window_for(self.cfg.measurement_window) + 1 {
            self.z_history.pop_front();
        }

        let gate = self.gate_for(z_g, gamma_f, dt);
        self.gate = gate;

        match self.last_gamma {
            None => {
                // First sample: start the velocity states at the measurement.
                self.x[0] = z_f[0];
                self.x[1] = z_f[1];
            }
            Some(g) => {
                let g = if self.cfg.gamma_interval_mean {
                    gamma_f
                } else {
                    g
                };
                self.predict(Vector2::new(g[0], g[1]), dt, &gate)?;
                self.update(Vector2::new(z_f[0], z_f[1]), &gate)?;
            }
        }
        self.last_gamma = Some(gamma_f);
        self.ticks += 1;
        Ok(())
    }

    fn gate_for(&self, z_f: [f64; 2], gamma_f: [f64; 2], dt: f64) -> GateState {
        let g = &self.cfg.gating;
        let (v, w) = (z_f[0].abs(), z_f[1].abs());
        let accel = match (self.z_history.front(), self.z_history.len()) {
            (Some(old), n) if n > 1 => {
                let span = (n - 1) as f64 * dt;
                ((z_f[0] - old[0]) / span).abs()
            }
            _ => 0.0,
        };
        let moving = v > g.min_speed_mps || w > g.min_yaw_rate_radps;
        let pushed = gamma_f[0].abs() > g.min_force_n || gamma_f[1].abs() > g.min_torque_nm;
        let excited = moving && (pushed || accel > g.min_accel_mps2);
        let turning = w > g.min_yaw_rate_radps;
        let rolling = v > g.min_speed_mps;
        // Forward channel (m, sigma_v, F_c) of the Coulomb model with a breakaway gate or
        // inverse-mass states: the three update together, only above the breakaway regime (see
        // `forward_min_speed_mps`); in 1/m coordinates a frozen F_c/m beside a moving 1/m would
        // drag F_c with m.
        let c = &self.cfg;
        let forward_gated =
            c.estimate_coulomb && (c.forward_min_speed_mps > 0.0 || c.inverse_mass_states);
        let forward = excited && v > g.min_speed_mps.max(c.forward_min_speed_mps);
        let mass_excited =
            !c.estimate_coulomb || c.mass_min_accel_mps2 <= 0.0 || accel > c.mass_min_accel_mps2;
        GateState {
            excited,
            phi_updated: [
                // m multiplies only vd (the x channel's phi2 omega^2 and phi3 omd are their own
                // parameters): without rolling it is unobservable, and a turn in place let it
                // wander (34.6 kg chair: 73-84 kg).
                if forward_gated {
                    forward && mass_excited
                } else {
                    excited && (rolling || !c.mass_needs_rolling) && mass_excited
                },
                excited && turning && rolling,
                excited && turning,
                excited && turning,
                // sigma_v acts in the forward channel only when the yaw viscous term is its own.
                if forward_gated && c.yaw_viscous_estimated() {
                    forward
                } else {
                    excited
                },
            ],
            coulomb_updated: [
                if forward_gated {
                    forward
                } else {
                    c.estimate_coulomb && excited && rolling
                },
                c.estimate_coulomb && excited && turning,
            ],
            yaw_viscous_updated: self.yaw_viscous_estimated() && excited && turning,
            breakaway_updated: c.breakaway_estimated() && forward,
        }
    }

    fn predict(
        &mut self,
        gamma: Vector2<f64>,
        dt: f64,
        gate: &GateState,
    ) -> Result<(), SysidError> {
        let inverse = self.cfg.inverse_mass_estimated();
        let (xm, t) = to_model(&self.cfg, &self.x);
        let (f, jac) =
            dynamics_and_jacobian(&xm, gamma, &self.cfg.geometry, &self.known_friction())?;
        // Chain rule into the filter's coordinates (f has no parameter rows: constants in both).
        let jac = if inverse { jac * t } else { jac };
        let phi_jac = StateMatrix::identity() + jac * dt;
        self.x += f * dt;
        let mut q = StateMatrix::zeros();
        for i in 0..2 {
            q[(i, i)] = self.cfg.velocity_process_std[i].powi(2) * dt;
        }
        for i in 0..5 {
            // A frozen parameter does not random-walk, so its variance does not grow while unobservable.
            if gate.phi_updated[i] {
                q[(2 + i, 2 + i)] = self.cfg.phi_process_std[i].powi(2) * dt;
            }
        }
        for (j, idx) in [COULOMB_FORCE, SCRUB_TORQUE].into_iter().enumerate() {
            if gate.coulomb_updated[j] {
                q[(idx, idx)] = self.cfg.coulomb_process_std[j].powi(2) * dt;
            }
        }
        if gate.yaw_viscous_updated {
            q[(YAW_VISCOUS, YAW_VISCOUS)] = self.cfg.yaw_viscous_process_std.powi(2) * dt;
        }
        if inverse {
            // The random walks are configured in the model's units.
            let (_, t_inv) = from_model(&self.cfg, &xm);
            q = t_inv * q * t_inv.transpose();
        }
        self.p = phi_jac * self.p * phi_jac.transpose() + q;
        Ok(())
    }

    fn update(&mut self, z: Vector2<f64>, gate: &GateState) -> Result<(), SysidError> {
        let mut h = SMatrix::<f64, 2, STATE_DIM>::zeros();
        h[(0, 0)] = 1.0;
        h[(1, 1)] = 1.0;
        let r = Matrix2::new(
            self.cfg.measurement_std[0].powi(2),
            0.0,
            0.0,
            self.cfg.measurement_std[1].powi(2),
        );
        let innovation = z - h * self.x;
        let s = h * self.p * h.transpose() + r;
        let s_inv = s.try_inverse().ok_or(SysidError::SingularInnovation)?;
        let mut k = self.p * h.transpose() * s_inv;
        for i in 0..5 {
            if !gate.phi_updated[i] {
                k.row_mut(2 + i).fill(0.0);
            }
        }
        for (j, idx) in [COULOMB_FORCE, SCRUB_TORQUE].into_iter().enumerate() {
            if !gate.coulomb_updated[j] {
                k.row_mut(idx).fill(0.0);
            }
        }
        if !gate.yaw_viscous_updated {
            k.row_mut(YAW_VISCOUS).fill(0.0);
        }
        if !gate.breakaway_updated {
            k.row_mut(BREAKAWAY_FORCE).fill(0.0);
        }
        self.x += k * innovation;
        // Joseph form: valid for the suboptimal (gated) gain and keeps P symmetric PSD.
        let i_kh = StateMatrix::identity() - k * h;
        self.p = i_kh * self.p * i_kh.transpose() + k * r * k.transpose();
        self.p = 0.5 * (self.p + self.p.transpose());

        if self.cfg.weighted_projection {
            self.project_bounds(gate);
        }
        if self.cfg.inverse_mass_estimated() {
            // 1/m within [1/max_mass, 1/min_mass] (never 0: m finite), the rates >= 0, before
            // the model's coordinates are taken.
            let lim = &self.cfg.projection;
            self.x[2] = self.x[2].clamp(1.0 / self.cfg.max_mass_kg, 1.0 / lim.min_mass_kg);
            self.x[6] = self.x[6].max(lim.min_sigma_v_nspm * self.x[2]);
            self.x[COULOMB_FORCE] = self.x[COULOMB_FORCE].max(0.0);
            let (mut xm, _) = to_model(&self.cfg, &self.x);
            let phi = Phi([xm[2], xm[3], xm[4], xm[5], xm[6]]).project(lim)?;
            for i in 0..5 {
                xm[2 + i] = phi.0[i];
            }
            xm[SCRUB_TORQUE] = xm[SCRUB_TORQUE].max(0.0);
            xm[YAW_VISCOUS] = xm[YAW_VISCOUS].max(0.0);
            xm[BREAKAWAY_FORCE] = xm[BREAKAWAY_FORCE].max(0.0);
            self.x = from_model(&self.cfg, &xm).0;
            return Ok(());
        }
        let phi = self.phi().project(&self.cfg.projection)?;
        for i in 0..5 {
            self.x[2 + i] = phi.0[i];
        }
        // Resistances cannot push the chair.
        self.x[COULOMB_FORCE] = self.x[COULOMB_FORCE].max(0.0);
        self.x[SCRUB_TORQUE] = self.x[SCRUB_TORQUE].max(0.0);
        self.x[YAW_VISCOUS] = self.x[YAW_VISCOUS].max(0.0);
        self.x[BREAKAWAY_FORCE] = self.x[BREAKAWAY_FORCE].max(0.0);
        Ok(())
    }
}

impl Ekf {
    /// Covariance-weighted projection onto the active bounds: x <- x - P_FA P_AA^-1 (x_A - b_A)
    /// over the states F updated this tick (a frozen parameter is not moved). Active set grown
    /// until no updated state violates its bound (at most one pass per bound).
    fn project_bounds(&mut self, gate: &GateState) {
        let lim = &self.cfg.projection;
        // (state, bound, true for an upper bound)
        let mut bounds = if self.cfg.inverse_mass_estimated() {
            vec![
                (2, 1.0 / self.cfg.max_mass_kg, false),
                (2, 1.0 / lim.min_mass_kg, true),
                (6, lim.min_sigma_v_nspm * self.x[2], false),
            ]
        } else {
            vec![
                (2, lim.min_mass_kg, false),
                (6, lim.min_sigma_v_nspm, false),
            ]
        };
        if self.cfg.estimate_coulomb {
            bounds.extend([(COULOMB_FORCE, 0.0, false), (SCRUB_TORQUE, 0.0, false)]);
        }
        if self.yaw_viscous_estimated() {
            bounds.push((YAW_VISCOUS, 0.0, false));
        }
        if self.cfg.breakaway_estimated() {
            bounds.push((BREAKAWAY_FORCE, 0.0, false));
        }
        let mut free = vec![0, 1];
        free.extend((0..5).filter(|&i| gate.phi_updated[i]).map(|i| 2 + i));
        for (j, idx) in [COULOMB_FORCE, SCRUB_TORQUE].into_iter().enumerate() {
            if gate.coulomb_updated[j] {
                free.push(idx);
            }
        }
        if gate.yaw_viscous_updated {
            free.push(YAW_VISCOUS);
        }
        if gate.breakaway_updated {
            free.push(BREAKAWAY_FORCE);
        }
        let unconstrained = self.x;
        let mut active: Vec<(usize, f64)> = vec![];
        for _ in 0..bounds.len() {
            let newly: Vec<(usize, f64)> = bounds
                .iter()
                .copied()
                .filter(|(i, b, upper)| {
                    let violated = if *upper {
                        self.x[*i] > *b
                    } else {
                        self.x[*i] < *b
                    };
                    free.contains(i) && violated && !active.iter().any(|(a, _)| a == i)
                })
                .map(|(i, b, _)| (i, b))
                .collect();
            if newly.is_empty() {
                break;
            }
            active.extend(newly);
            let n = active.len();
            let p_aa = nalgebra::DMatrix::from_fn(n, n, |r, c| self.p[(active[r].0, active[c].0)]);
            let delta =
                nalgebra::DVector::from_fn(n, |r, _| unconstrained[active[r].0] - active[r].1);
            let Some(w) = p_aa.try_inverse().map(|inv| inv * delta) else {
                break;
            };
            self.x = unconstrained;
            for &i in &free {
                let corr: f64 = (0..n).map(|r| self.p[(i, active[r].0)] * w[r]).sum();
                self.x[i] -= corr;
            }
            for &(i, b) in &active {
                self.x[i] = b;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheelchair::{TruthModel, TruthParams, forward_dynamics};

    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        }
        /// Standard normal by Box-Muller.
        fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let geom = ChairGeometry::default();
        let gamma = Vector2::new(25.0, -3.0);
        // Paper model, and the Coulomb extension (v inside the tanh's steep region, 0.05 m/s).
        for (v, crr_g, eps) in [(0.3, 0.0, 0.01), (0.05, 0.1, 0.1), (-0.2, 0.2, 0.05)] {
            let known = KnownFriction {
                rolling_coeff_g_mps2: crr_g,
                rolling_smoothing_mps: eps,
                scrub_torque_nm: 20.0 * crr_g,
                scrub_smoothing_radps: 2.0 * eps,
                // Estimated Coulomb states (x[7] = 8 N, x[8] = 1.5 N m) in their steep region too.
                estimated_smoothing: [1.5 * eps, 3.0 * eps],
                // sigma_omega as its own state (x[9] = 2.5) in one case.
                estimated_yaw_viscous: crr_g > 0.15,
                // The breakaway excess (x[10] = 6 N) near its Stribeck speed in one case.
                estimated_breakaway_speed_mps: if crr_g > 0.05 && crr_g < 0.15 {
                    0.06
                } else {
                    0.0
                },
            };
            let x = StateVector::from_column_slice(&[
                v, -0.05, 70.0, 14.0, 1.5, 9.0, 35.0, 8.0, 1.5, 2.5, 6.0,
            ]);
            let (_, jac) = dynamics_and_jacobian(&x, gamma, &geom, &known).unwrap();
            for j in 0..STATE_DIM {
                let h = 1e-6 * x[j].abs().max(1.0);
                let mut xp = x;
                let mut xm = x;
                xp[j] += h;
                xm[j] -= h;
                let fp = dynamics_and_jacobian(&xp, gamma, &geom, &known).unwrap().0;
                let fm = dynamics_and_jacobian(&xm, gamma, &geom, &known).unwrap().0;
                let num = (fp - fm) / (2.0 * h);
                for i in 0..STATE_DIM {
                    assert!(
                        (num[i] - jac[(i, j)]).abs() < 1e-6 * (1.0 + jac[(i, j)].abs()),
                        "d f{i}/d x{j}: numeric {} analytic {}",
                        num[i],
                        jac[(i, j)]
                    );
                }
            }
        }
        let x = StateVector::from_column_slice(&[
            0.3, -0.2, 70.0, 14.0, 1.5, 9.0, 35.0, 0.0, 0.0, 0.0, 0.0,
        ]);
        let (f0, _) = dynamics_and_jacobian(&x, gamma, &geom, &KnownFriction::default()).unwrap();
        // f agrees with the wheelchair crate's forward dynamics.
        let phi = Phi([x[2], x[3], x[4], x[5], x[6]]);
        let a = forward_dynamics(
            &phi,
            &geom,
            ChairVelocity::new(x[0], x[1]),
            ChairWrench::from_vector(gamma),
        )
        .unwrap();
        assert!((a.x - f0[0]).abs() < 1e-12 && (a.y - f0[1]).abs() < 1e-12);
    }

    /// Synthetic run: a PI velocity controller on the plant tracks velocity steps with turning;
    /// returns (time, m_hat) and the final filter.
    struct Run {
        times_s: Vec<f64>,
        mass_kg: Vec<f64>,
        ekf: Ekf,
        first_motion_s: f64,
    }

    enum Plant {
        Corrected(Phi),
        Truth(TruthModel),
    }

    fn synthetic_run(plant: &Plant, cfg: EkfConfig, seconds: f64, seed: u64) -> Run {
        synthetic_run_with(plant, cfg, seconds, seed, (3.0, 2.0), |t| {
            // Velocity steps with turning, repeating every 16 s, starting after 1 s at rest.
            let phase = (t - 1.0).rem_euclid(16.0);
            if t < 1.0 {
                Vector2::zeros()
            } else if phase < 4.0 {
                Vector2::new(0.2, 0.0)
            } else if phase < 8.0 {
                Vector2::new(0.3, 0.18)
            } else if phase < 12.0 {
                Vector2::new(0.1, -0.15)
            } else {
                Vector2::new(0.35, 0.1)
            }
        })
    }

    /// [`synthetic_run`] with its own velocity command profile `cmd(t)` and the forward PI
    /// gains `(kp, ki)` per kg (1/s, 1/s^2).
    fn synthetic_run_with(
        plant: &Plant,
        cfg: EkfConfig,
        seconds: f64,
        seed: u64,
        (kp, ki): (f64, f64),
        cmd: impl Fn(f64) -> Vector2<f64>,
    ) -> Run {
        let geom = cfg.geometry;
        let mut ekf = Ekf::new(cfg).unwrap();
        let mut rng = Rng(seed);
        let mut qd = Vector2::zeros();
        let mass_true = match plant {
            Plant::Corrected(p) => p.0[0],
            Plant::Truth(t) => t.params.mass_kg,
        };
        let accel = |qd: Vector2<f64>, g: Vector2<f64>| match plant {
            Plant::Corrected(phi) => forward_dynamics(
                phi,
                &geom,
                ChairVelocity::from_vector(qd),
                ChairWrench::from_vector(g),
            )
            .unwrap(),
            Plant::Truth(t) => t
                .acceleration(ChairVelocity::from_vector(qd), ChairWrench::from_vector(g))
                .unwrap(),
        };
        let mut integ = Vector2::zeros();
        let interval_mean = cfg.gamma_interval_mean;
        let mut last_gamma_meas = Vector2::zeros();
        let mut run = Run {
            times_s: vec![],
            mass_kg: vec![],
            ekf: ekf.clone(),
            first_motion_s: 1.0,
        };
        let ticks = (seconds * 100.0) as usize;
        for k in 0..ticks {
            let t = k as f64 * 0.01;
            let err = cmd(t) - qd;
            integ += err * 0.01;
            // Gains scale with the true mass: a human-like pusher, about 1 s response.
            let gamma = Vector2::new(
                mass_true * (kp * err.x + ki * integ.x),
                mass_true * 0.08 * (3.0 * err.y + 2.0 * integ.y),
            );
            // Sensor noise: 1 N / 0.3 N m on the wrench, 0.01 on the odometry.
            let gamma_meas = gamma + Vector2::new(rng.normal(), 0.3 * rng.normal());
            let z = qd + 0.01 * Vector2::new(rng.normal(), rng.normal());
            // With `gamma_interval_mean` the wrench given with z_k is the one that acted over
            // [k-1, k] (the node's average over the camera sample's interval): the previous one.
            let gamma_in = if interval_mean {
                std::mem::replace(&mut last_gamma_meas, gamma_meas)
            } else {
                gamma_meas
            };
            ekf.step(
                ChairWrench::from_vector(gamma_in),
                ChairVelocity::from_vector(z),
                0.01,
            )
            .unwrap();
            run.times_s.push(t);
            run.mass_kg.push(ekf.phi().mass_kg());
            // Plant at 1 kHz with the wrench held (RK4).
            for _ in 0..10 {
                let h = 1e-3;
                let k1 = accel(qd, gamma);
                let k2 = accel(qd + 0.5 * h * k1, gamma);
                let k3 = accel(qd + 0.5 * h * k2, gamma);
                let k4 = accel(qd + h * k3, gamma);
                qd += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
            }
        }
        run.ekf = ekf;
        run
    }

    /// Notes' metrics: convergence = last exit from final +-5 % after the first motion command;
    /// error = |mean over the final 5 s - m_true|.
    fn mass_metrics(run: &Run, m_true: f64) -> (f64, f64) {
        let n = run.mass_kg.len();
        let tail = &run.mass_kg[n - 500..];
        let mean = tail.iter().sum::<f64>() / tail.len() as f64;
        let band = 0.05 * mean;
        let last_out = run
            .times_s
            .iter()
            .zip(&run.mass_kg)
            .filter(|(_, m)| (*m - mean).abs() > band)
            .map(|(t, _)| *t)
            .fold(run.first_motion_s, f64::max);
        (last_out - run.first_motion_s, (mean - m_true).abs())
    }

    #[test]
    fn converges_on_corrected_model_loaded_and_empty() {
        // The empty chair has a poor signal-to-noise ratio (1 N wrench noise against m a of about 1 N),
        // so it converges more slowly, as in the paper (13.4 s, 9.3 %).
        for (truth, tol, t_max, sigma_tol) in [
            (TruthParams::loaded_chair(), 0.03, 15.0, 0.05),
            (TruthParams::empty_chair(), 0.05, 40.0, 0.15),
        ] {
            let phi_true = Phi::from_physical(&truth.physical()).unwrap();
            let run = synthetic_run(&Plant::Corrected(phi_true), EkfConfig::default(), 60.0, 7);
            let (t_conv, err) = mass_metrics(&run, truth.mass_kg);
            let est = run.ekf.estimate();
            eprintln!(
                "corrected model, m {} kg: mass error {err:.2} kg ({:.1} %), convergence {t_conv:.1} s; \
                 p_x {:.3} m (true {}), I {:.2} (true {}), sigma_v {:.1} (true {:.1}), std m {:.2}",
                truth.mass_kg,
                100.0 * err / truth.mass_kg,
                est.physical.com_x_m,
                truth.com_x_m,
                est.physical.inertia_com_kgm2,
                truth.inertia_com_kgm2,
                est.physical.sigma_v_nspm,
                truth.viscous_nspm,
                est.phi_std[0],
            );
            assert!(err < tol * truth.mass_kg, "mass error {err}");
            assert!(t_conv < t_max, "convergence {t_conv}");
            assert!(
                (est.physical.sigma_v_nspm - truth.viscous_nspm).abs()
                    < sigma_tol * truth.viscous_nspm
            );
            assert!(est.phi.is_physical(&run.ekf.config().projection));
        }
    }

    #[test]
    fn truth_model_with_coulomb_friction_is_reported() {
        // Model mismatch (Coulomb rolling resistance, scrub torque) with the paper's model: it cannot
        // represent a speed-independent resistance, and the mass absorbs part of it (measured: about
        // +34 % on this excitation). This guards the size of that known bias and that phi stays physical;
        // `coulomb_extension_removes_the_truth_model_bias` shows the fix.
        let truth = TruthParams::loaded_chair();
        let model = TruthModel::new(truth, ChairGeometry::default()).unwrap();
        let run = synthetic_run(&Plant::Truth(model), EkfConfig::default(), 60.0, 11);
        let (t_conv, err) = mass_metrics(&run, truth.mass_kg);
        eprintln!(
            "truth model, m {} kg: mass error {err:.2} kg ({:.1} %), convergence {t_conv:.1} s, est {:?}",
            truth.mass_kg,
            100.0 * err / truth.mass_kg,
            run.ekf.estimate().physical
        );
        assert!(err < 0.45 * truth.mass_kg, "mass error {err}");
        assert!(run.ekf.phi().is_physical(&run.ekf.config().projection));
    }

    #[test]
    fn coulomb_extension_removes_the_truth_model_bias() {
        let truth = TruthParams::loaded_chair();
        let model = TruthModel::new(truth, ChairGeometry::default()).unwrap();
        let cfg = EkfConfig {
            rolling_resistance_coeff: truth.rolling_resistance_coeff,
            rolling_smoothing_mps: truth.rolling_smoothing_mps,
            scrub_torque_nm: truth.scrub_torque_nm,
            scrub_smoothing_radps: truth.scrub_smoothing_radps,
            ..Default::default()
        };
        let run = synthetic_run(&Plant::Truth(model), cfg, 60.0, 11);
        let (t_conv, err) = mass_metrics(&run, truth.mass_kg);
        eprintln!(
            "truth model + Coulomb extension, m {} kg: mass error {err:.2} kg ({:.1} %), \
             convergence {t_conv:.1} s, sigma_v {:.1} (true {:.1})",
            truth.mass_kg,
            100.0 * err / truth.mass_kg,
            run.ekf.phi().sigma_v_nspm(),
            truth.viscous_nspm
        );
        assert!(err < 0.05 * truth.mass_kg, "mass error {err}");
    }

    #[test]
    fn estimated_coulomb_terms_remove_the_truth_model_bias_without_knowing_them() {
        // Same truth plant and excitation as `truth_model_with_coulomb_friction_is_reported`, but the
        // filter estimates F_c and tau_s itself: no coefficient of the truth model is given to it.
        // Loaded chair only: on the empty chair (11.8 kg, 1.2 N rolling force against 2 N m of
        // scrub and 1 N of wrench noise) the extra states are not separable from the mass on this
        // excitation and the estimate is worse than the paper model's (measured 136 % vs 18 %), so
        // the node keeps the paper model as its default.
        let truth = TruthParams::loaded_chair();
        let model = TruthModel::new(truth, ChairGeometry::default()).unwrap();
        let paper = synthetic_run(&Plant::Truth(model), EkfConfig::default(), 60.0, 11);
        let cfg = EkfConfig {
            estimate_coulomb: true,
            ..Default::default()
        };
        let run = synthetic_run(&Plant::Truth(model), cfg, 60.0, 11);
        let (_, err_paper) = mass_metrics(&paper, truth.mass_kg);
        let (t_conv, err) = mass_metrics(&run, truth.mass_kg);
        let est = run.ekf.estimate();
        eprintln!(
            "truth model, m {} kg: paper model error {:.1} %, estimated Coulomb error {:.1} %, \
             convergence {t_conv:.1} s, F_c {:.1} N (true {:.1}), tau_s {:.2} N m (true {}), sigma_v {:.1} (true {:.1})",
            truth.mass_kg,
            100.0 * err_paper / truth.mass_kg,
            100.0 * err / truth.mass_kg,
            est.coulomb[0],
            truth.rolling_force_n(),
            est.coulomb[1],
            truth.scrub_torque_nm,
            est.physical.sigma_v_nspm,
            truth.viscous_nspm
        );
        assert!(err < 0.25 * err_paper, "{err} vs paper {err_paper}");
        assert!(err < 0.06 * truth.mass_kg, "mass error {err}");
        assert!((est.coulomb[0] - truth.rolling_force_n()).abs() < 0.2 * truth.rolling_force_n());
        assert!((est.coulomb[1] - truth.scrub_torque_nm).abs() < 0.25 * truth.scrub_torque_nm);
    }

    #[test]
    fn coulomb_states_stay_zero_when_not_estimated() {
        let truth = TruthParams::loaded_chair();
        let model = TruthModel::new(truth, ChairGeometry::default()).unwrap();
        let run = synthetic_run(&Plant::Truth(model), EkfConfig::default(), 20.0, 3);
        let est = run.ekf.estimate();
        assert_eq!(est.coulomb, [0.0, 0.0]);
        assert_eq!(est.coulomb_std, [0.0, 0.0]);
        for i in 0..STATE_DIM {
            assert_eq!(run.ekf.covariance()[(i, COULOMB_FORCE)], 0.0);
            assert_eq!(run.ekf.covariance()[(SCRUB_TORQUE, i)], 0.0);
            assert_eq!(run.ekf.covariance()[(YAW_VISCOUS, i)], 0.0);
        }
    }

    #[test]
    fn filtering_only_gamma_biases_the_mass() {
        // Reproduces the notes' failure mode: Gamma filtered, z not. Aligned filtering must do better.
        let truth = TruthParams::loaded_chair();
        let phi_true = Phi::from_physical(&truth.physical()).unwrap();
        let misaligned = EkfConfig {
            gamma_window: 25,
            measurement_window: 1,
            ..Default::default()
        };
        let aligned = EkfConfig::default().with_filter_window(25);
        let bad = synthetic_run(&Plant::Corrected(phi_true), misaligned, 60.0, 3);
        let good = synthetic_run(&Plant::Corrected(phi_true), aligned, 60.0, 3);
        let (_, err_bad) = mass_metrics(&bad, truth.mass_kg);
        let (_, err_good) = mass_metrics(&good, truth.mass_kg);
        eprintln!("window 25: misaligned error {err_bad:.2} kg, aligned {err_good:.2} kg");
        assert!(err_good < 0.05 * truth.mass_kg);
        assert!(err_bad > 2.0 * err_good);
    }

    #[test]
    fn projection_keeps_phi_physical() {
        let cfg = EkfConfig {
            initial_phi: [-10.0, 5.0, 3.0, 0.0, -2.0],
            ..Default::default()
        };
        let mut ekf = Ekf::new(cfg).unwrap();
        assert!(ekf.phi().is_physical(&cfg.projection));
        // Adversarial data: large pushes with no motion response drive the raw update unphysical.
        let mut rng = Rng(5);
        for k in 0..2000 {
            let sign = if (k / 50) % 2 == 0 { 1.0 } else { -1.0 };
            let est = ekf
                .step(
                    ChairWrench::new(sign * 80.0, -sign * 20.0),
                    ChairVelocity::new(0.2 + 0.05 * rng.normal(), 0.2 * rng.normal()),
                    0.01,
                )
                .unwrap();
            assert!(
                est.phi.is_physical(&cfg.projection),
                "tick {k}: {:?}",
                est.phi
            );
            assert!(est.physical.mass_kg >= 1.0 && est.physical.inertia_com_kgm2 > 0.0);
        }
    }

    #[test]
    fn nan_input_is_rejected_without_corrupting_state() {
        let mut ekf = Ekf::new(EkfConfig::default()).unwrap();
        for _ in 0..20 {
            ekf.step(
                ChairWrench::new(10.0, 1.0),
                ChairVelocity::new(0.1, 0.1),
                0.01,
            )
            .unwrap();
        }
        let before = ekf.clone();
        let bad = [
            (
                ChairWrench::new(f64::NAN, 0.0),
                ChairVelocity::new(0.1, 0.1),
                0.01,
            ),
            (
                ChairWrench::new(1.0, 0.0),
                ChairVelocity::new(0.1, f64::INFINITY),
                0.01,
            ),
            (
                ChairWrench::new(1.0, 0.0),
                ChairVelocity::new(0.1, 0.1),
                f64::NAN,
            ),
            (
                ChairWrench::new(1.0, 0.0),
                ChairVelocity::new(0.1, 0.1),
                0.0,
            ),
        ];
        for (g, z, dt) in bad {
            let e = ekf.step(g, z, dt).unwrap_err();
            assert!(!e.to_string().is_empty());
            assert_eq!(ekf, before);
        }
        // Still works afterwards, and the next good step equals the one without the bad inputs.
        let mut reference = before.clone();
        let a = ekf
            .step(
                ChairWrench::new(10.0, 1.0),
                ChairVelocity::new(0.1, 0.1),
                0.01,
            )
            .unwrap();
        let b = reference
            .step(
                ChairWrench::new(10.0, 1.0),
                ChairVelocity::new(0.1, 0.1),
                0.01,
            )
            .unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn parameters_frozen_at_rest() {
        let mut ekf = Ekf::new(EkfConfig::default()).unwrap();
        let phi0 = ekf.phi();
        let p0 = ekf.phi_covariance();
        let mut rng = Rng(9);
        // Pushing against static friction: force without motion must not move the parameters.
        for _ in 0..500 {
            let est = ekf
                .step(
                    ChairWrench::new(15.0, 0.0),
                    ChairVelocity::new(0.005 * rng.normal(), 0.005 * rng.normal()),
                    0.01,
                )
                .unwrap();
            assert!(!est.gate.excited);
        }
        assert_eq!(ekf.phi(), phi0);
        assert!((ekf.phi_covariance() - p0).norm() < 1e-9 * p0.norm());
    }

    #[test]
    fn state_round_trips_through_bincode_and_continues_identically() {
        let truth = TruthParams::loaded_chair();
        let phi_true = Phi::from_physical(&truth.physical()).unwrap();
        let run = synthetic_run(&Plant::Corrected(phi_true), EkfConfig::default(), 5.0, 1);
        let mut a = run.ekf;
        let bytes = bincode::serialize(&a).unwrap();
        let mut b: Ekf = bincode::deserialize(&bytes).unwrap();
        assert_eq!(a, b);
        for _ in 0..10 {
            let ea = a
                .step(
                    ChairWrench::new(20.0, 2.0),
                    ChairVelocity::new(0.2, 0.1),
                    0.01,
                )
                .unwrap();
            let eb = b
                .step(
                    ChairWrench::new(20.0, 2.0),
                    ChairVelocity::new(0.2, 0.1),
                    0.01,
                )
                .unwrap();
            assert_eq!(ea, eb);
        }
        let json = serde_json::to_string(&a.estimate()).unwrap();
        assert!(json.contains("mass_kg"));
    }

    #[test]
    fn weighted_projection_moves_correlated_states_with_the_bound() {
        // F_c pushed below 0 by an update while strongly anti-correlated with sigma_v: the weighted
        // projection puts F_c on its bound and corrects sigma_v by P_sf / P_ff * (0 - F_c); the lone
        // clamp leaves sigma_v where it was (the runaway on the empty chair).
        let cfg = EkfConfig {
            estimate_coulomb: true,
            weighted_projection: true,
            ..Default::default()
        };
        let mut ekf = Ekf::new(cfg).unwrap();
        ekf.x[6] = 10.0;
        ekf.x[COULOMB_FORCE] = -2.0;
        ekf.p[(6, 6)] = 100.0;
        ekf.p[(COULOMB_FORCE, COULOMB_FORCE)] = 25.0;
        ekf.p[(6, COULOMB_FORCE)] = -40.0;
        ekf.p[(COULOMB_FORCE, 6)] = -40.0;
        let gate = GateState {
            excited: true,
            phi_updated: [true; 5],
            coulomb_updated: [true, true],
            yaw_viscous_updated: false,
            breakaway_updated: false,
        };
        let mut frozen = ekf.clone();
        ekf.project_bounds(&gate);
        assert_eq!(ekf.x[COULOMB_FORCE], 0.0);
        assert!((ekf.x[6] - (10.0 - (-40.0 / 25.0) * -2.0)).abs() < 1e-12);
        // A parameter frozen this tick is not moved.
        let mut g = gate;
        g.phi_updated[4] = false;
        frozen.project_bounds(&g);
        assert_eq!(frozen.x[6], 10.0);
        assert_eq!(frozen.x[COULOMB_FORCE], 0.0);
    }

    #[test]
    fn interval_mean_gamma_drives_the_prediction_into_its_own_tick() {
        // One tick at rest, then a push: with `gamma_interval_mean` the push already drives the
        // prediction into its own tick; without, only the next one (sample-and-hold).
        let run = |interval_mean: bool| {
            let cfg = EkfConfig {
                gamma_interval_mean: interval_mean,
                ..EkfConfig::default().with_filter_window(1)
            };
            let mut ekf = Ekf::new(cfg).unwrap();
            ekf.step(
                ChairWrench::new(0.0, 0.0),
                ChairVelocity::new(0.0, 0.0),
                0.01,
            )
            .unwrap();
            ekf.step(
                ChairWrench::new(60.0, 0.0),
                ChairVelocity::new(0.0, 0.0),
                0.01,
            )
            .unwrap()
            .velocity
            .v_mps
        };
        assert_eq!(run(false), 0.0);
        // 60 N on the prior's 60 kg for 10 ms predicts 0.01 m/s, pulled back towards z = 0.
        let v = run(true);
        assert!(v > 1e-4 && v < 0.01, "{v}");
    }

    #[test]
    fn mass_needs_rolling_freezes_it_during_a_turn_in_place() {
        // Turning in place (v = 0) with a varying torque: m multiplies only vd, so it is not
        // observable; with the flag it stays exactly at its prior, without it moves.
        let run = |mass_needs_rolling: bool| {
            let cfg = EkfConfig {
                mass_needs_rolling,
                estimate_coulomb: true,
                coulomb_yaw_viscous: true,
                ..Default::default()
            };
            let mut ekf = Ekf::new(cfg).unwrap();
            let mut rng = Rng(21);
            for k in 0..500 {
                let w = 0.3 + 0.1 * (k as f64 * 0.05).sin();
                ekf.step(
                    ChairWrench::new(0.5 * rng.normal(), 4.0 + 2.0 * (k as f64 * 0.05).cos()),
                    ChairVelocity::new(0.005 * rng.normal(), w + 0.01 * rng.normal()),
                    0.01,
                )
                .unwrap();
            }
            ekf.phi().mass_kg()
        };
        assert_eq!(run(true), Phi::PAPER_INITIAL.0[0]);
        assert_ne!(run(false), Phi::PAPER_INITIAL.0[0]);
    }

    /// The shipped improved model (`config/sysid.toml`, `--model coulomb`).
    fn shipped_improved() -> EkfConfig {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sysid.toml");
        crate::node::load_config(Some(&path), Some(crate::node::ModelArg::Coulomb)).unwrap()
    }

    /// A carpet-like floor (C_rr 0.03) whose casters stick at rest: breakaway 1.8x the rolling
    /// force, fading over 5 cm/s (the experiment's harshest draw).
    fn sticky_plant(mass_kg: f64) -> TruthModel {
        let mut t = TruthParams::loaded_chair();
        t.mass_kg = mass_kg;
        t.inertia_com_kgm2 = 0.08 * mass_kg;
        t.rolling_resistance_coeff = 0.03;
        t.viscous_nspm = 0.05 * mass_kg;
        t.breakaway_ratio = 1.8;
        TruthModel::new(t, ChairGeometry::default()).unwrap()
    }

    /// Three pushes from rest (0.2 m/s for 3 s from 1, 6, 11 s, stops between), then 5 s at
    /// rest: every start crosses the breakaway regime.
    fn stop_and_go(t: f64) -> Vector2<f64> {
        let c = (t - 1.0).rem_euclid(5.0);
        if !(1.0..16.0).contains(&t) || c >= 3.0 {
            Vector2::zeros()
        } else {
            Vector2::new(0.2, 0.0)
        }
    }

    #[test]
    fn creep_at_rest_does_not_move_the_mass() {
        // The settling robot drags the chair backward at 3 cm/s (a stiff velocity loop, as through
        // the arms' impedance) against the casters' breakaway before any push. Below the forward
        // gate's speed the model's rolling force is not the plant's, so nothing of the forward
        // channel may be learnt there.
        let plant = Plant::Truth(sticky_plant(79.4));
        let creep = |t: f64| {
            if t < 1.0 {
                Vector2::zeros()
            } else {
                Vector2::new(-0.03, 0.0)
            }
        };
        let cfg = shipped_improved();
        assert!(
            cfg.forward_min_speed_mps >= 0.05,
            "shipped gate {}",
            cfg.forward_min_speed_mps
        );
        let prior = cfg.initial_phi[0];
        let gated = synthetic_run_with(&plant, cfg, 5.0, 5, (10.0, 30.0), creep);
        let ungated = synthetic_run_with(
            &plant,
            EkfConfig {
                forward_min_speed_mps: 0.0,
                ..cfg
            },
            5.0,
            5,
            (10.0, 30.0),
            creep,
        );
        let moved = |r: &Run| {
            r.mass_kg
                .iter()
                .map(|m| (m - prior).abs())
                .fold(0.0, f64::max)
        };
        let est = gated.ekf.estimate();
        eprintln!(
            "creep: mass moved by {:.3} kg gated, {:.3} kg ungated (F_c {:.2} N gated, {:.2} N ungated)",
            moved(&gated),
            moved(&ungated),
            est.coulomb[0],
            ungated.ekf.estimate().coulomb[0]
        );
        assert!(moved(&gated) < 1e-9, "gated: {}", moved(&gated));
        assert_eq!(est.coulomb[0], 0.0);
        assert_eq!(est.breakaway_force_n, 0.0);
        // The mechanism the gate removes (measured: the mass to its 500 kg limit, F_c 36 N for
        // a 23 N rolling force): without it the creep moves the mass.
        assert!(
            moved(&ungated) > 0.05 * prior,
            "ungated: {}",
            moved(&ungated)
        );
    }

    #[test]
    fn breakaway_start_gives_the_mass() {
        // Pushes from rest on the sticky floor: the chair accelerates hardest exactly where the
        // breakaway excess acts. With it modelled the mass comes out within 3 % (measured 0.1-2.4
        // %); without it (`estimate_breakaway = false`) 10.2-10.6 % high at every mass.
        for m_true in [12.0, 30.0, 79.4, 120.0] {
            let plant = Plant::Truth(sticky_plant(m_true));
            let cfg = shipped_improved();
            assert!(cfg.estimate_breakaway);
            let with = synthetic_run_with(&plant, cfg, 21.0, 9, (3.0, 2.0), stop_and_go);
            let without = synthetic_run_with(
                &plant,
                EkfConfig {
                    estimate_breakaway: false,
                    ..cfg
                },
                21.0,
                9,
                (3.0, 2.0),
                stop_and_go,
            );
            let (conv, err) = mass_metrics(&with, m_true);
            let (conv_wo, err_wo) = mass_metrics(&without, m_true);
            eprintln!(
                "breakaway start {m_true} kg: with F_s {:.2} % (conv {conv:.2} s, F_s {:.1} N), \
                 without {:.2} % (conv {conv_wo:.2} s)",
                100.0 * err / m_true,
                with.ekf.estimate().breakaway_force_n,
                100.0 * err_wo / m_true
            );
            assert!(err < 0.03 * m_true, "{m_true} kg: error {err}");
            assert!(conv < 5.0, "{m_true} kg: convergence {conv}");
        }
    }

    #[test]
    fn inverse_mass_states_converge_from_a_far_prior() {
        // A 12 kg chair from the 60 kg prior: in 1/m the forward dynamics are linear in the
        // states, so the Jacobian does not depend on the (wrong) prior it is evaluated at.
        // Measured: 2.4 %, 3.3 s; in m (`inverse_mass_states = false`) 0.2 % but 8.4 s.
        let m_true = 12.0;
        let plant = Plant::Truth(sticky_plant(m_true));
        let cfg = shipped_improved();
        assert!(cfg.inverse_mass_states);
        assert_eq!(cfg.initial_phi[0], 60.0);
        let inv = synthetic_run_with(&plant, cfg, 21.0, 9, (3.0, 2.0), stop_and_go);
        let direct = synthetic_run_with(
            &plant,
            EkfConfig {
                inverse_mass_states: false,
                ..cfg
            },
            21.0,
            9,
            (3.0, 2.0),
            stop_and_go,
        );
        let (conv, err) = mass_metrics(&inv, m_true);
        let (conv_d, err_d) = mass_metrics(&direct, m_true);
        eprintln!(
            "12 kg from 60 kg: 1/m states {:.2} % conv {conv:.2} s; m states {:.2} % conv {conv_d:.2} s",
            100.0 * err / m_true,
            100.0 * err_d / m_true
        );
        assert!(err < 0.05 * m_true, "error {err}");
        assert!(conv < 5.0, "convergence {conv}");
    }

    #[test]
    fn improved_overrides_leave_the_paper_model_as_published() {
        let cfg = EkfConfig {
            improved: ImprovedOverrides {
                gamma_window: Some(7),
                gamma_interval_mean: Some(true),
                velocity_process_std: Some([0.002, 0.003]),
                gating_window: Some(9),
                ..Default::default()
            },
            inverse_mass_states: true,
            estimate_breakaway: true,
            ..Default::default()
        };
        let paper = cfg.resolved();
        assert_eq!(paper, cfg);
        assert!(!paper.inverse_mass_estimated() && !paper.breakaway_estimated());
        let improved = EkfConfig {
            estimate_coulomb: true,
            ..cfg
        }
        .resolved();
        assert_eq!(improved.gamma_window, 7);
        assert_eq!(
            improved.measurement_window,
            EkfConfig::default().measurement_window
        );
        assert!(improved.gamma_interval_mean);
        assert_eq!(improved.velocity_process_std, [0.002, 0.003]);
        assert_eq!(improved.gating.window, 9);
        assert_eq!(improved.improved, ImprovedOverrides::default());
        assert!(improved.inverse_mass_estimated() && improved.breakaway_estimated());
        // The shipped file: the paper model keeps its shared values.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sysid.toml");
        let paper =
            crate::node::load_config(Some(&path), Some(crate::node::ModelArg::Paper)).unwrap();
        assert!(!paper.gamma_interval_mean);
        assert_eq!(
            paper.velocity_process_std,
            EkfConfig::default().velocity_process_std
        );
    }

    #[test]
    fn moving_average_is_exact() {
        let mut f = MovingAverage2::new(4);
        assert_eq!(f.push([4.0, 0.0]), [4.0, 0.0]);
        assert_eq!(f.push([0.0, 4.0]), [2.0, 2.0]);
        f.push([1.0, 1.0]);
        assert_eq!(f.push([3.0, 3.0]), [2.0, 2.0]);
        assert_eq!(f.push([4.0, 0.0]), [2.0, 2.0]);
        assert_eq!(EkfConfig::filter_delay_samples(10), 4.5);
    }
}
