//! Pushing pose optimizer and steering controller (pure algorithms, 100 Hz).
//!
//! # Conventions (defined once, used everywhere in this crate)
//!
//! - Body frame {B}: origin at the shoulder centre, x forward, z up. Chair frame {W}: origin O at the
//!   rear-axle midpoint, x forward.
//! - Steering angle `beta`: `R_WB = R_z(beta)`, i.e. {B} is rotated by `beta` about z relative to {W};
//!   a body-frame vector maps to the chair frame as `v_W = R_z(beta) v_B`. Positive `beta` = the body is
//!   yawed to the left of the chair's heading.
//! - Lean: `lean_x_rad > 0` tilts the body towards +x_B and makes each arm push with
//!   `F_B = k [lean_x, lean_y, 0]`, `k = m_b g L / (2 h_f)` (erratum 4; linearised statics, the paper's
//!   `2 F r_z = m g l sin(phi)` with `r_z` from the floor). `lean_y_rad > 0` gives +y_B force.
//!
//! # Errata of the paper corrected here
//! 4. `A` carries the factor `1/(2 h_f)` through `k`; the QP is over the lean `Phi` (not `f`); the
//!    unused third column is dropped and a 2x2 system is solved in closed form.
//! 5. The steering angle is the dimensionless quasi-static balance
//!    `beta = -atan(f_omega / (d f_v))`, `f_v = sigma_v v - phi2 omega^2`,
//!    `f_omega = (phi2 v + sigma_omega) omega`, saturated at +-35 deg, faded to 0 near v = 0.
//! 6. End-effector targets `r_{L,R} = [D, 0, h_f - h_sh] + R_z(beta)^T [-d, +-l_h/2, 0]` (opposite
//!    lateral signs, `l_h` not `l_w`).
//!
//! # Improved mode (2-DOF)
//! Feedforward on the rate-limited reference r: `f = C qd + N + (M(phi) + diag(m_x, I_x)) rd`, where
//! `m_x`, `I_x` ([`FeedbackConfig::extra_forward_mass_kg`], `extra_yaw_inertia_kgm2`) are what the
//! lean must accelerate besides the chair (the balancing robot itself). Feedback: PI on
//! `r_m - qd_measured`, scaled by the same inertia, where `r_m` is r through a first-order reference
//! model ([`FeedbackConfig::reference_model_time_constant_s`]) of the lean's lag, so that the
//! integrator only sees model error, not the lag of every ramp.
//! Steering: the improved mode saturates beta at [`SteeringConfig::improved_limit_rad`]; the shipped
//! config sets 0, so it does not steer and turns the chair by the lateral lean (the optimizer gets
//! any (F_x, tau_O) at any beta). Beta changes are yaw motions forced on the chair through the stiff
//! arms, and the quasi-static beta follows the EKF's phi2, whose sign can be wrong on the empty chair.

/// The pipeline node (the only part that touches IPC).
pub mod node;

use nalgebra::{Matrix2, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;
use wheelchair::{
    ChairGeometry, ChairVelocity, ChairWrench, GRAVITY_MPS2, ModelError, Phi, ProjectionLimits,
    controller_friction, coriolis_times_qd, mass_matrix,
};

/// Errors of the pushing controller.
#[derive(Debug, Clone, PartialEq)]
pub enum PusherError {
    /// An input is NaN or infinite.
    NonFinite { what: &'static str },
    /// An input or config value is outside its valid range.
    OutOfRange {
        what: &'static str,
        value: f64,
        limit: f64,
    },
    /// The parameter estimate could not be used (from the wheelchair model).
    Model(ModelError),
    /// The optimizer's normal matrix is singular (only with R = 0 and degenerate geometry).
    SingularOptimizer,
}

impl fmt::Display for PusherError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PusherError::NonFinite { what } => write!(f, "pusher: {what} is not finite"),
            PusherError::OutOfRange { what, value, limit } => {
                write!(
                    f,
                    "pusher: {what} = {value} is out of range (limit {limit})"
                )
            }
            PusherError::Model(e) => write!(f, "pusher: {e}"),
            PusherError::SingularOptimizer => write!(
                f,
                "pusher: lean optimizer normal matrix is singular (set a positive lean regularisation)"
            ),
        }
    }
}

impl std::error::Error for PusherError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            PusherError::Model(e) => Some(e),
            _ => None,
        }
    }
}

impl From<ModelError> for PusherError {
    fn from(e: ModelError) -> Self {
        PusherError::Model(e)
    }
}

fn finite(what: &'static str, values: &[f64]) -> Result<(), PusherError> {
    if values.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(PusherError::NonFinite { what })
    }
}

fn positive(what: &'static str, value: f64) -> Result<(), PusherError> {
    finite(what, &[value])?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(PusherError::OutOfRange {
            what,
            value,
            limit: 0.0,
        })
    }
}

fn non_negative(what: &'static str, value: f64) -> Result<(), PusherError> {
    finite(what, &[value])?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(PusherError::OutOfRange {
            what,
            value,
            limit: 0.0,
        })
    }
}

/// Rotation about z by `angle_rad` (2x2).
pub fn rot_z(angle_rad: f64) -> Matrix2<f64> {
    let (s, c) = angle_rad.sin_cos();
    Matrix2::new(c, -s, s, c)
}

/// Robot statics for the lean-to-force map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotLeanConfig {
    /// Mass above the ball m_b: body 64.86 kg + two 12.9 kg arms (model notes).
    pub body_mass_kg: f64,
    /// CoM height above the ball centre L, arms lumped (estimate 0.80 m).
    pub com_height_m: f64,
    pub gravity_mps2: f64,
}

impl Default for RobotLeanConfig {
    fn default() -> Self {
        Self {
            body_mass_kg: 64.86 + 2.0 * 12.9,
            com_height_m: 0.80,
            gravity_mps2: GRAVITY_MPS2,
        }
    }
}

impl RobotLeanConfig {
    /// Per-arm force per radian of lean, k = m_b g L / (2 h_f) (erratum 4). About 6.7 N/deg by default.
    pub fn k_n_per_rad(&self, handle_height_m: f64) -> f64 {
        self.body_mass_kg * self.gravity_mps2 * self.com_height_m / (2.0 * handle_height_m)
    }
}

/// Weights and limits of the lean optimizer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LeanOptimizerConfig {
    /// Q_11 = 1 / force_scale^2 (notes: 10 N).
    pub force_scale_n: f64,
    /// Q_22 = 1 / torque_scale^2 (notes: 2 N m).
    pub torque_scale_nm: f64,
    /// R = diag(r, r), 1/rad^2. Small (our choice: 1.0, about 1e-4 of A^T Q A) so that the force error
    /// dominates; it keeps the solve well posed.
    pub lean_regularization_per_rad2: f64,
    /// Limit on the combined lean |[lean_x, lean_y]| (notes: keep within 10 deg; 20 deg is a fall).
    pub lean_limit_rad: f64,
}

impl Default for LeanOptimizerConfig {
    fn default() -> Self {
        Self {
            force_scale_n: 10.0,
            torque_scale_nm: 2.0,
            lean_regularization_per_rad2: 1.0,
            lean_limit_rad: 10f64.to_radians(),
        }
    }
}

/// Result of the lean optimizer.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LeanSolution {
    pub lean_x_rad: f64,
    pub lean_y_rad: f64,
    /// True when the unconstrained optimum exceeded the lean limit and was scaled back.
    pub saturated: bool,
    /// The wrench A Phi that the (clamped) lean produces on the chair.
    pub achieved: ChairWrench,
}

/// A(beta) = 2k [[cos b, -sin b], [-d sin b, -d cos b]]: chair wrench (F_x, tau_O) per lean (x, y),
/// for equal per-arm body forces k [lean_x, lean_y] at handles d behind O (errata 4).
pub fn lean_matrix(
    k_n_per_rad: f64,
    handle_offset_m: f64,
    steering_angle_rad: f64,
) -> Matrix2<f64> {
    let (s, c) = steering_angle_rad.sin_cos();
    let d = handle_offset_m;
    2.0 * k_n_per_rad * Matrix2::new(c, -s, -d * s, -d * c)
}

/// Closed-form weighted least squares Phi = (A^T Q A + R)^-1 A^T Q f, then the combined lean is clamped
/// to the limit by scaling (which keeps the F_x : tau_O ratio).
pub fn optimize_lean(
    cfg: &LeanOptimizerConfig,
    k_n_per_rad: f64,
    handle_offset_m: f64,
    steering_angle_rad: f64,
    demanded: ChairWrench,
) -> Result<LeanSolution, PusherError> {
    finite(
        "lean optimizer input",
        &[
            k_n_per_rad,
            handle_offset_m,
            steering_angle_rad,
            demanded.force_x_n,
            demanded.torque_z_nm,
        ],
    )?;
    let a = lean_matrix(k_n_per_rad, handle_offset_m, steering_angle_rad);
    let q = Matrix2::new(
        1.0 / (cfg.force_scale_n * cfg.force_scale_n),
        0.0,
        0.0,
        1.0 / (cfg.torque_scale_nm * cfg.torque_scale_nm),
    );
    let r = Matrix2::identity() * cfg.lean_regularization_per_rad2;
    let h = a.transpose() * q * a + r;
    let g = a.transpose() * q * demanded.to_vector();
    let det = h.determinant();
    if det.abs() <= f64::EPSILON * h.norm_squared() {
        return Err(PusherError::SingularOptimizer);
    }
    // Explicit 2x2 inverse: the closed form the paper states.
    let h_inv = Matrix2::new(h[(1, 1)], -h[(0, 1)], -h[(1, 0)], h[(0, 0)]) / det;
    let mut lean = h_inv * g;
    let norm = lean.norm();
    let saturated = norm > cfg.lean_limit_rad;
    if saturated {
        lean *= cfg.lean_limit_rad / norm;
    }
    Ok(LeanSolution {
        lean_x_rad: lean.x,
        lean_y_rad: lean.y,
        saturated,
        achieved: ChairWrench::from_vector(a * lean),
    })
}

/// Steering heuristic settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SteeringConfig {
    /// false: no steering controller in either mode (beta = 0, the body stays aligned with the
    /// chair and the lateral lean supplies the torque about O): the paper's Fig. 7 ablation.
    /// Default true; the node's `--steering off|on` overrides it.
    pub enabled: bool,
    /// |beta| limit from the arms' workspace (paper: 35 deg).
    pub limit_rad: f64,
    /// Below this |v| the steering fades to 0 (smoothstep), so turning in place uses lean_y.
    /// Our choice (estimate): 0.05 m/s.
    pub blend_speed_mps: f64,
    /// Below this |f_v| the steering fades to 0: the ratio f_omega / f_v is singular where f_v crosses 0
    /// (a slow turn needs a pull, f_v = sigma v - phi2 omega^2 < 0). Our choice (estimate): 1 N.
    pub blend_force_n: f64,
    /// Rate limit on beta applied by [`Pusher`] (the arms track the moving handles). Our choice: 1 rad/s.
    pub rate_limit_radps: f64,
    /// Improved mode: |beta| limit, rad (at most `limit_rad`). 0 = the improved mode does not steer
    /// (beta = 0, body aligned with the chair) and turns the chair by the lateral lean alone, as the
    /// paper's scheme does when turning in place. Why: the arms hold the handles stiffly, so every
    /// change of beta is a yaw motion imposed on the chair, and on the empty chair an EKF estimate
    /// phi2 < -sigma_omega / v flipped beta's sign mid-turn. Measured (3 seeds, yaw fix in place):
    /// a 10 deg limit gave omega overshoot 55 % (empty) / 49 % (loaded), 0 gave 11 % / 34 %
    /// (balancer yaw kp 20); with the stiff yaw PD (kp 400) 10 deg gave 61 % / 13 %, 0 gave 4 % / 5 %.
    /// Default: 35 deg (the same as `limit_rad`).
    #[serde(default = "default_improved_limit_rad")]
    pub improved_limit_rad: f64,
}

impl Default for SteeringConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            limit_rad: 35f64.to_radians(),
            blend_speed_mps: 0.05,
            blend_force_n: 1.0,
            rate_limit_radps: 1.0,
            improved_limit_rad: default_improved_limit_rad(),
        }
    }
}

fn default_improved_limit_rad() -> f64 {
    35f64.to_radians()
}

/// C^1 smoothstep on [0, 1]: 0 at x <= 0, 1 at x >= 1.
fn smoothstep(x: f64) -> f64 {
    let t = x.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Quasi-static wrench needed to hold the chair at `qd`: f = C_w(qd) qd + N_w(qd).
pub fn quasi_static_wrench(phi: &Phi, geometry: &ChairGeometry, qd: ChairVelocity) -> ChairWrench {
    ChairWrench::from_vector(
        coriolis_times_qd(phi, qd.v_mps, qd.omega_radps)
            + controller_friction(phi, geometry, qd.v_mps, qd.omega_radps),
    )
}

/// Steering angle beta for the velocity `qd` (erratum 5), in the convention R_WB = R_z(beta).
///
/// With lean_y = 0 the arms give F_x = 2k cos(beta) lean_x, tau_O = -2k d sin(beta) lean_x, so
/// tan(beta) = -f_omega / (d f_v). `atan` of the ratio (not `atan2`) keeps |beta| < 90 deg when
/// f_v < 0 (pulling, lean_x < 0). The result is saturated and then multiplied by
/// smoothstep(|v|/v_blend) smoothstep(|f_v|/f_blend), so beta is continuous in (v, omega, phi), is
/// exactly 0 at v = 0 (turn in place: lean_y supplies the torque) and where f_v changes sign.
pub fn steering_angle_rad(
    cfg: &SteeringConfig,
    phi: &Phi,
    geometry: &ChairGeometry,
    qd: ChairVelocity,
) -> f64 {
    let f = quasi_static_wrench(phi, geometry, qd);
    let (f_v, f_omega) = (f.force_x_n, f.torque_z_nm);
    let d = geometry.handle_offset_m;
    let weight = smoothstep(qd.v_mps.abs() / cfg.blend_speed_mps)
        * smoothstep(f_v.abs() / cfg.blend_force_n);
    if weight == 0.0 {
        return 0.0;
    }
    let raw = -(f_omega * f_v.signum()).atan2(d * f_v.abs());
    weight * raw.clamp(-cfg.limit_rad, cfg.limit_rad)
}

/// End-effector target placement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TargetConfig {
    /// D: shoulder centre to rear-axle centre along x_B (estimate 0.5 m).
    pub shoulder_to_axle_m: f64,
    /// h_sh: shoulder height above the floor (1.224 m above the ball centre + r 0.1058 m = 1.3298 m);
    /// from the nominal robot description, not a key of `[pusher.targets]`.
    #[serde(skip)]
    pub shoulder_height_m: f64,
}

impl Default for TargetConfig {
    fn default() -> Self {
        Self {
            shoulder_to_axle_m: 0.5,
            shoulder_height_m: 1.3298,
        }
    }
}

/// Hand targets in {B} (relative to the shoulder centre), m.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct HandTargets {
    pub left_m: [f64; 3],
    pub right_m: [f64; 3],
}

/// r_{L,R} = [D, 0, h_f - h_sh] + R_z(beta)^T [-d, +-l_h/2, 0] (erratum 6).
pub fn hand_targets(
    cfg: &TargetConfig,
    geometry: &ChairGeometry,
    steering_angle_rad: f64,
) -> HandTargets {
    let origin = Vector3::new(
        cfg.shoulder_to_axle_m,
        0.0,
        geometry.handle_height_m - cfg.shoulder_height_m,
    );
    let r_bw = rot_z(steering_angle_rad).transpose();
    let place = |handle_w: Vector2<f64>| {
        let h = r_bw * handle_w;
        let p = origin + Vector3::new(h.x, h.y, 0.0);
        [p.x, p.y, p.z]
    };
    HandTargets {
        left_m: place(geometry.left_handle_m()),
        right_m: place(geometry.right_handle_m()),
    }
}

/// Which controller to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PushMode {
    /// As published: quasi-static, f from the desired velocity only.
    Paper,
    /// Inertial feedforward M(phi) qdd_ref on a rate-limited reference plus PI velocity feedback.
    #[default]
    Improved,
}

/// Velocity reference shaping and command safety.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReferenceConfig {
    /// Improved mode: rate limit of the reference towards a fresh command (estimate 0.25 m/s^2).
    pub accel_limit_mps2: f64,
    /// Improved mode: yaw rate limit (estimate 0.4 rad/s^2).
    pub yaw_accel_limit_radps2: f64,
    /// Both modes: deceleration of the reference to rest when the command is stale or absent.
    pub stop_decel_mps2: f64,
    pub stop_yaw_decel_radps2: f64,
    /// A command older than this is stale (estimate: 0.25 s, five 20 Hz planner periods).
    pub command_timeout_s: f64,
    /// Commands beyond these are rejected as out of range (paper's max: 0.45 m/s, 0.3 rad/s).
    pub max_speed_mps: f64,
    pub max_yaw_rate_radps: f64,
    /// Improved mode: natural frequencies [v, omega] of a critically damped second-order filter on
    /// the rate-limited reference, rad/s (0: none). The lean reaches the handles through the
    /// balancer's lag (about 0.36 s): a ramp shorter than that is delivered after it ends, the robot
    /// is still leaning forward when the chair should stop accelerating, and the chair overshoots.
    /// The smooth reference has a continuous acceleration that the lean can follow.
    #[serde(default)]
    pub smoothing_natural_freq_radps: [f64; 2],
    /// Improved mode, after [`Pusher::start_at`] (a restarted pusher) until the reference first
    /// reaches the command: the reference leads the measured velocity by at most this [m/s,
    /// rad/s] (0: no bound). The restart can find the robot braking the chair (the balancer
    /// brought a stale lean upright): the reference ramping on from the chair's speed ran
    /// 0.14 m/s ahead of it while the lean swung forward, and the full ramp's demand on top of
    /// that feedback carried a 79 kg chair to 0.51 m/s on a 0.4 m/s command.
    #[serde(default)]
    pub restart_lead: [f64; 2],
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            accel_limit_mps2: 0.25,
            yaw_accel_limit_radps2: 0.4,
            stop_decel_mps2: 0.25,
            stop_yaw_decel_radps2: 0.4,
            command_timeout_s: 0.25,
            max_speed_mps: 0.6,
            max_yaw_rate_radps: 0.6,
            smoothing_natural_freq_radps: [0.0, 0.0],
            restart_lead: [0.0, 0.0],
        }
    }
}

/// Improved mode: an observer of the forward force the chair model lacks (a rough floor's rolling
/// force, a heavy load's), from the measured handle force: residual = F_measured - m a - model(v),
/// taken as an amplitude of the model's own Coulomb shape tanh(v / eps) and fed forward at the
/// reference. The integral alone learns such a force at ki x the velocity error it leaves: a
/// 130 kg chair on carpet sat at 85-90 % of its step for 2-3 s. While the chair accelerates the
/// residual holds (true - estimated mass) x a, so each tick's weight falls with the mass
/// estimate's variance times a^2 (a Kalman gain): during a ramp with the mass still unknown the
/// observer hardly moves, at a steady speed it converges in `time_constant_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RollingObserverConfig {
    /// Convergence time at a steady speed, s (0: off).
    pub time_constant_s: f64,
    /// Standard deviation of one tick's residual from the sensing alone, N (handle force and
    /// the camera's acceleration times the mass).
    pub residual_noise_n: f64,
    /// Below this speed the residual is not read: a chair at rest holds against its breakaway
    /// force, which is not the rolling force it meets once moving, m/s.
    pub min_speed_mps: f64,
    /// eps of the tanh(v / eps) shape, m/s.
    pub smoothing_mps: f64,
    /// |amplitude| limit, N.
    pub limit_n: f64,
    /// Time constant with which the force the lean delivers beyond its demand is learned at a
    /// steady speed, s (0: not learned). The residual is physical (measured force), but the
    /// demand must make up for the lean's own errors too (its constant k, the balancer's CoM
    /// model): 8-10 N more than demanded reached a 42 kg chair whose rolling force was 24 N, and
    /// without this term the observer's demand overshot every step by that much.
    pub bias_time_constant_s: f64,
    /// ... and the |acceleration| below which the speed counts as steady, m/s^2.
    pub bias_max_accel_mps2: f64,
    /// While the chair breaks away from rest (the reference has left rest, the chair is not yet
    /// at `min_speed_mps`), the residual is read from this speed on, m/s.
    pub breakaway_min_speed_mps: f64,
    /// The residual's inertial term m a takes the mass estimate this many standard deviations
    /// to the side that reads less force (0: the estimate itself).
    pub inertia_sigmas: f64,
}

impl Default for RollingObserverConfig {
    fn default() -> Self {
        Self {
            time_constant_s: 0.0,
            residual_noise_n: 3.0,
            min_speed_mps: 0.05,
            smoothing_mps: 0.02,
            limit_n: 100.0,
            bias_time_constant_s: 0.5,
            bias_max_accel_mps2: 0.1,
            inertia_sigmas: 0.0,
            breakaway_min_speed_mps: 0.05,
        }
    }
}

impl RollingObserverConfig {
    fn validate(&self) -> Result<(), PusherError> {
        non_negative(
            "feedback.rolling_observer.time_constant_s",
            self.time_constant_s,
        )?;
        positive(
            "feedback.rolling_observer.residual_noise_n",
            self.residual_noise_n,
        )?;
        non_negative(
            "feedback.rolling_observer.min_speed_mps",
            self.min_speed_mps,
        )?;
        positive(
            "feedback.rolling_observer.smoothing_mps",
            self.smoothing_mps,
        )?;
        non_negative("feedback.rolling_observer.limit_n", self.limit_n)?;
        non_negative(
            "feedback.rolling_observer.bias_time_constant_s",
            self.bias_time_constant_s,
        )?;
        non_negative(
            "feedback.rolling_observer.bias_max_accel_mps2",
            self.bias_max_accel_mps2,
        )?;
        non_negative(
            "feedback.rolling_observer.breakaway_min_speed_mps",
            self.breakaway_min_speed_mps,
        )?;
        non_negative(
            "feedback.rolling_observer.inertia_sigmas",
            self.inertia_sigmas,
        )?;
        Ok(())
    }

    fn enabled(&self) -> bool {
        self.time_constant_s > 0.0
    }

    /// The shape the amplitude acts through at speed `v_mps`.
    fn shape(&self, v_mps: f64) -> f64 {
        (v_mps / self.smoothing_mps).tanh()
    }
}

/// Improved mode: PI on the chair's velocity error, scaled by M(phi) so the gains are bandwidths.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeedbackConfig {
    /// [v, omega] proportional gains, 1/s (estimate: 2 rad/s bandwidth).
    pub kp_per_s: [f64; 2],
    /// [v, omega] integral gains, 1/s^2.
    pub ki_per_s2: [f64; 2],
    /// Rate gain of v, s: on the reference model's acceleration minus the camera's measured one.
    /// The lean reaches the handles through the
    /// balancer's lag (-43 deg at 2 rad/s), which left the PI loop about 25 deg of phase margin:
    /// the chair rang at about 2.5 rad/s even in steady tracking, and after a push for 4 s. The
    /// rate term is the phase lead the loop lacks.
    #[serde(default)]
    pub kd_v_s: f64,
    /// Rate gain of omega, s: the same on the yaw acceleration. The lateral lean turns the chair
    /// only once the robot behind it has been pushed sideways, a further lag: a heavy chair on a
    /// slippery floor rang at ~2.5 rad/s around a yaw-rate step, its torque 0.7 s behind the
    /// demand.
    #[serde(default)]
    pub kd_omega_s: f64,
    /// Time constants [v s, omega s] of a first-order low-pass on the rate terms' acceleration
    /// error (0: unfiltered). The camera's yaw acceleration is a differenced gyro rate: fed back
    /// raw through kd_omega, its noise shook the lateral lean and the hand forces the EKF reads,
    /// and the empty chair's mass estimate wandered by 10-20 % while it turned.
    #[serde(default)]
    pub rate_filter_time_constant_s: [f64; 2],
    /// |integral of the velocity error| limit, [m, rad].
    pub integral_limit: [f64; 2],
    /// Time constant with which the integral decays while stopped on a stale command, s.
    pub stopped_integral_decay_s: f64,
    /// Extra mass fed forward on qdd_ref along x, kg (e.g. the robot's own m_robot h_c / h_f when the
    /// plant is a real balancing robot). 0 for the quasi-static robot of the notes' 1-D check.
    /// It also scales the v feedback, so that `kp_per_s` stays a bandwidth of chair + robot.
    pub extra_forward_mass_kg: f64,
    /// Extra yaw inertia about O fed forward on the yaw acceleration, kg m^2. A balancing robot
    /// L behind O must be accelerated sideways (L omega_dot) by its own lateral lean while the chair
    /// turns, and that lean acts on the chair through the handle lever d: about
    /// m_robot (h_c / h_f) L d, 90 kg x 0.45 m x 0.15 m = 6 kg m^2. 0 for the quasi-static robot.
    /// Scales the omega feedback like `extra_forward_mass_kg`. This holds only while the body
    /// holds its yaw relative to the chair (the balancer's stiff yaw PD): with a soft one the arms'
    /// yaw couple also turned the chair and 7 kg m^2 raised the loaded omega overshoot to 76 %.
    #[serde(default)]
    pub extra_yaw_inertia_kgm2: f64,
    /// The handle offset d at which `extra_yaw_inertia_kgm2` holds, m: the extra inertia is
    /// scaled by the chair's d over this (it is proportional to the lever d). 0: not scaled.
    /// With a constant figure a chair with short handles (d 0.10 m) was turned with 1.5x the
    /// yaw feedforward it needed and overshot its yaw-rate step by 30-50 %.
    #[serde(default)]
    pub extra_yaw_inertia_at_offset_m: f64,
    /// Time constants [v s, omega s] of the first-order reference model that the feedback
    /// compares the measurement with (2-DOF): the feedforward acts on the rate-limited reference,
    /// but the lean reaches the handles only after the balancer's lag, so the chair can at best
    /// follow the reference through that lag. Comparing with the raw reference winds the
    /// integrator up during every ramp and overshoots. 0 = compare with the reference itself.
    #[serde(default)]
    pub reference_model_time_constant_s: [f64; 2],
    /// Natural frequencies [v, omega] of a second-order reference model, rad/s (0: the first-order
    /// model above). The lean reaches the handles through the balancer's closed loop, a
    /// second-order lag (lean poles about -3.4 +- 2.7j: 4.3 rad/s, damping 0.78): a first-order
    /// model of the same mean delay leads the chair during the first tenths of a second of every
    /// ramp, the integrator winds up on that phantom error, and the chair overshoots.
    #[serde(default)]
    pub reference_model_natural_freq_radps: [f64; 2],
    /// Damping ratios of the second-order reference model.
    #[serde(default = "default_reference_model_damping")]
    pub reference_model_damping: [f64; 2],
    /// Inner force loop: time constants [F_x s, tau_O s] with which the lean is corrected until
    /// the measured handle wrench (the arms' torque sensing) equals the wrench meant for the chair
    /// (0: off). The lean-to-force constant k, the balancer's CoM model and the IMU's tilt bias
    /// are the robot's estimates; the handle force is measured. Without the loop a 1 deg CoM
    /// error pulled a held chair back at 3 cm/s, and a 10 % error of k overshot every step by 10 %.
    #[serde(default)]
    pub force_loop_time_constant_s: [f64; 2],
    /// Integrate the velocity error only while the reference model is within this of the command
    /// it approaches [m/s, rad/s] (0: always).
    #[serde(default)]
    pub integrate_when_settled: [f64; 2],
    /// Lead [v s, omega s] of the feedforward over the smooth reference: the inertial force is fed
    /// forward at accel + lead x jerk, a first-order inverse of the lean's lag (2 zeta / w_n of the
    /// balancer's closed loop, about 0.36 s), so that the lean arrives when the chair needs it.
    #[serde(default)]
    pub feedforward_lead_s: [f64; 2],
    /// |correction| limit of the force loop [N, N m].
    #[serde(default = "default_force_loop_limit")]
    pub force_loop_limit: [f64; 2],
    /// The force loop compares the measurement with the demand passed through the lean's own lag
    /// (the balancer's closed loop, second order: natural frequency rad/s, damping), so that it
    /// integrates model error only, not the lag of every transient (0: compare with the demand).
    #[serde(default = "default_force_loop_lag")]
    pub force_loop_lag: [f64; 2],
    /// The forward force observer (off by default).
    #[serde(default)]
    pub rolling_observer: RollingObserverConfig,
}

fn default_force_loop_lag() -> [f64; 2] {
    [4.3, 0.8]
}

fn default_force_loop_limit() -> [f64; 2] {
    [40.0, 10.0]
}

fn default_reference_model_damping() -> [f64; 2] {
    [0.8, 0.8]
}

impl Default for FeedbackConfig {
    fn default() -> Self {
        Self {
            kp_per_s: [2.0, 2.0],
            ki_per_s2: [1.0, 1.0],
            kd_v_s: 0.0,
            kd_omega_s: 0.0,
            rate_filter_time_constant_s: [0.0, 0.0],
            integral_limit: [0.2, 0.3],
            stopped_integral_decay_s: 1.0,
            extra_forward_mass_kg: 0.0,
            extra_yaw_inertia_kgm2: 0.0,
            extra_yaw_inertia_at_offset_m: 0.0,
            reference_model_time_constant_s: [0.0, 0.0],
            reference_model_natural_freq_radps: [0.0, 0.0],
            reference_model_damping: default_reference_model_damping(),
            force_loop_time_constant_s: [0.0, 0.0],
            feedforward_lead_s: [0.0, 0.0],
            integrate_when_settled: [0.0, 0.0],
            force_loop_limit: default_force_loop_limit(),
            force_loop_lag: default_force_loop_lag(),
            rolling_observer: RollingObserverConfig::default(),
        }
    }
}

/// All tunables of the pushing controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct PusherConfig {
    pub mode: PushMode,
    /// The chair as measured (the nominal chair file's `[geometry]`), not a key of `[pusher]`.
    #[serde(skip)]
    pub geometry: ChairGeometry,
    /// From the nominal robot description (`[robot]`), not a key of `[pusher]`.
    #[serde(skip)]
    pub robot: RobotLeanConfig,
    pub optimizer: LeanOptimizerConfig,
    pub steering: SteeringConfig,
    pub targets: TargetConfig,
    pub reference: ReferenceConfig,
    pub feedback: FeedbackConfig,
    pub projection: ProjectionLimits,
}

impl PusherConfig {
    /// Checks every parameter, group by group in the file's order; the first bad one is named.
    pub fn validate(&self) -> Result<(), PusherError> {
        self.geometry.validate()?;
        positive("robot.body_mass_kg", self.robot.body_mass_kg)?;
        positive("robot.com_height_m", self.robot.com_height_m)?;
        positive("robot.gravity_mps2", self.robot.gravity_mps2)?;
        self.optimizer.validate()?;
        self.steering.validate()?;
        positive(
            "targets.shoulder_to_axle_m",
            self.targets.shoulder_to_axle_m,
        )?;
        finite("targets", &[self.targets.shoulder_height_m])?;
        self.reference.validate()?;
        self.feedback.validate()
    }
}

impl LeanOptimizerConfig {
    fn validate(&self) -> Result<(), PusherError> {
        positive("optimizer.force_scale_n", self.force_scale_n)?;
        positive("optimizer.torque_scale_nm", self.torque_scale_nm)?;
        non_negative(
            "optimizer.lean_regularization_per_rad2",
            self.lean_regularization_per_rad2,
        )?;
        positive("optimizer.lean_limit_rad", self.lean_limit_rad)?;
        Ok(())
    }
}

impl SteeringConfig {
    fn validate(&self) -> Result<(), PusherError> {
        positive("steering.limit_rad", self.limit_rad)?;
        if self.limit_rad >= std::f64::consts::FRAC_PI_2 {
            return Err(PusherError::OutOfRange {
                what: "steering.limit_rad",
                value: self.limit_rad,
                limit: std::f64::consts::FRAC_PI_2,
            });
        }
        positive("steering.blend_speed_mps", self.blend_speed_mps)?;
        positive("steering.blend_force_n", self.blend_force_n)?;
        positive("steering.rate_limit_radps", self.rate_limit_radps)?;
        non_negative("steering.improved_limit_rad", self.improved_limit_rad)?;
        Ok(())
    }
}

impl ReferenceConfig {
    fn validate(&self) -> Result<(), PusherError> {
        positive("reference.accel_limit_mps2", self.accel_limit_mps2)?;
        positive(
            "reference.yaw_accel_limit_radps2",
            self.yaw_accel_limit_radps2,
        )?;
        positive("reference.stop_decel_mps2", self.stop_decel_mps2)?;
        positive(
            "reference.stop_yaw_decel_radps2",
            self.stop_yaw_decel_radps2,
        )?;
        positive("reference.command_timeout_s", self.command_timeout_s)?;
        positive("reference.max_speed_mps", self.max_speed_mps)?;
        positive("reference.max_yaw_rate_radps", self.max_yaw_rate_radps)?;
        for w in self.smoothing_natural_freq_radps {
            non_negative("reference.smoothing_natural_freq_radps", w)?;
        }
        for l in self.restart_lead {
            non_negative("reference.restart_lead", l)?;
        }
        Ok(())
    }
}

impl FeedbackConfig {
    fn validate(&self) -> Result<(), PusherError> {
        for i in 0..2 {
            non_negative("feedback.kp_per_s", self.kp_per_s[i])?;
            non_negative("feedback.ki_per_s2", self.ki_per_s2[i])?;
            non_negative("feedback.integral_limit", self.integral_limit[i])?;
        }
        positive(
            "feedback.stopped_integral_decay_s",
            self.stopped_integral_decay_s,
        )?;
        non_negative("feedback.kd_v_s", self.kd_v_s)?;
        non_negative("feedback.kd_omega_s", self.kd_omega_s)?;
        for tau in self.rate_filter_time_constant_s {
            non_negative("feedback.rate_filter_time_constant_s", tau)?;
        }
        non_negative("feedback.extra_forward_mass_kg", self.extra_forward_mass_kg)?;
        non_negative(
            "feedback.extra_yaw_inertia_kgm2",
            self.extra_yaw_inertia_kgm2,
        )?;
        non_negative(
            "feedback.extra_yaw_inertia_at_offset_m",
            self.extra_yaw_inertia_at_offset_m,
        )?;
        for i in 0..2 {
            non_negative("feedback.feedforward_lead_s", self.feedforward_lead_s[i])?;
            non_negative(
                "feedback.integrate_when_settled",
                self.integrate_when_settled[i],
            )?;
            non_negative(
                "feedback.force_loop_time_constant_s",
                self.force_loop_time_constant_s[i],
            )?;
            non_negative("feedback.force_loop_limit", self.force_loop_limit[i])?;
        }
        for w in self.reference_model_natural_freq_radps {
            non_negative("feedback.reference_model_natural_freq_radps", w)?;
        }
        for z in self.reference_model_damping {
            positive("feedback.reference_model_damping", z)?;
        }
        for tau in self.reference_model_time_constant_s {
            non_negative("feedback.reference_model_time_constant_s", tau)?;
        }
        self.rolling_observer.validate()?;
        Ok(())
    }
}

/// Friction beyond the paper's viscous model, as the improved EKF estimates it (zero: the paper's
/// model): a Coulomb rolling force and a scrub torque with the EKF's own smoothing, and its own
/// yaw viscous coefficient.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ExtraFriction {
    /// F_c tanh(v / eps_v), N.
    pub coulomb_force_n: f64,
    /// tau_s tanh(omega / eps_omega), N m.
    pub scrub_torque_nm: f64,
    /// [eps_v m/s, eps_omega rad/s]; 0 disables the term.
    pub smoothing: [f64; 2],
    /// sigma_omega, N m s/rad; None: sigma_v l_w^2 / 4.
    pub sigma_omega_nmsprad: Option<f64>,
}

impl ExtraFriction {
    /// The extra terms at `qd`: [N_v, N_omega] on top of the viscous model (which it replaces in yaw
    /// when sigma_omega is given).
    fn at(&self, phi: &Phi, geometry: &ChairGeometry, qd: ChairVelocity) -> Vector2<f64> {
        let sign = |x: f64, eps: f64| if eps > 0.0 { (x / eps).tanh() } else { 0.0 };
        let yaw_viscous = self.sigma_omega_nmsprad.map_or(0.0, |s| {
            (s - geometry.sigma_omega(phi.0[4])) * qd.omega_radps
        });
        Vector2::new(
            self.coulomb_force_n * sign(qd.v_mps, self.smoothing[0]),
            self.scrub_torque_nm * sign(qd.omega_radps, self.smoothing[1]) + yaw_viscous,
        )
    }
}

/// Inputs of one controller tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PusherInput {
    /// Latest velocity command, `None` when none has arrived.
    pub command: Option<ChairVelocity>,
    /// Age of that command, s (stale beyond `reference.command_timeout_s`).
    pub command_age_s: f64,
    /// Measured chair velocity (odometry); `None` when stale. Used by the improved mode only.
    pub measured: Option<ChairVelocity>,
    /// Live parameter estimate (projected onto the physical limits before use).
    pub phi: Phi,
    /// Tick period, s (0.01 at 100 Hz).
    pub dt_s: f64,
    /// Improved mode: friction terms beyond the viscous model (the improved EKF's).
    pub friction: ExtraFriction,
    /// Improved mode: the inertial parameters the feedforward accelerates (a cautious estimate
    /// while the chair is still unknown); None: `phi`.
    pub feedforward_phi: Option<Phi>,
    /// Improved mode, force loop: the measured chair wrench (the wrench estimator's filtered
    /// output, in {W}) and the delay of its filter, s. None: the loop holds its correction.
    pub measured_wrench: Option<(ChairWrench, f64)>,
    /// Improved mode: the chair's measured forward acceleration (the camera's, in {W}), m/s^2,
    /// for the feedback's rate term; `None`: no rate term this tick.
    pub measured_accel_mps2: Option<f64>,
    /// Improved mode: the chair's measured yaw acceleration (the camera's), rad/s^2; `None`: no
    /// omega rate term this tick.
    pub measured_yaw_accel_radps2: Option<f64>,
    /// Improved mode: standard deviation of the chair mass estimate, kg, for the rolling force
    /// observer's weighting (0: the estimate is taken as exact).
    pub chair_mass_std_kg: f64,
}

impl Default for PusherInput {
    /// No command, no measurement, a 60 kg guess of the chair, 100 Hz.
    fn default() -> Self {
        Self {
            command: None,
            command_age_s: 0.0,
            measured: None,
            phi: Phi([60.0, 12.0, 0.0, 6.0, 30.0]),
            dt_s: 0.01,
            friction: ExtraFriction::default(),
            feedforward_phi: None,
            measured_wrench: None,
            measured_accel_mps2: None,
            measured_yaw_accel_radps2: None,
            chair_mass_std_kg: 0.0,
        }
    }
}

/// Outputs of one controller tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PusherOutput {
    pub lean_x_rad: f64,
    pub lean_y_rad: f64,
    pub steering_angle_rad: f64,
    pub hand_targets: HandTargets,
    /// Reference velocity the controller tracks this tick.
    pub reference: ChairVelocity,
    /// Reference acceleration [vd, omd] (improved mode feedforward).
    pub reference_accel: [f64; 2],
    /// What the feedback compares the measurement with (improved mode: the reference model's
    /// output; paper mode: the reference).
    pub model_reference: ChairVelocity,
    /// Wrench the controller asked for, and the one the clamped lean produces.
    pub demanded: ChairWrench,
    pub achieved: ChairWrench,
    pub lean_saturated: bool,
    /// The command was absent or stale: the reference is ramping to rest.
    pub command_stale: bool,
}

fn rate_limit(current: f64, target: f64, max_step: f64) -> f64 {
    current + (target - current).clamp(-max_step, max_step)
}

/// One exact step of the first-order lag `tau x' = target - x`; `tau_s = 0` passes the target.
fn first_order_lag(current: f64, target: f64, tau_s: f64, dt_s: f64) -> f64 {
    if tau_s > 0.0 {
        current + (target - current) * (1.0 - (-dt_s / tau_s).exp())
    } else {
        target
    }
}

/// One step of the second-order model `x'' = w^2 (target - x) - 2 z w x'` (semi-implicit Euler,
/// stable for w dt << 1: 0.05 at 5 rad/s and 100 Hz). Returns (x, x').
fn second_order_lag(x: f64, rate: f64, target: f64, w: f64, z: f64, dt: f64) -> (f64, f64) {
    let rate = rate + dt * (w * w * (target - x) - 2.0 * z * w * rate);
    (x + dt * rate, rate)
}

/// The sample `delay_s` before the newest of a per-tick history (newest last), or the oldest
/// one if the history is shorter; None when it is empty.
fn delayed<T: Copy>(history: &std::collections::VecDeque<T>, delay_s: f64, dt_s: f64) -> Option<T> {
    let back = ((delay_s.max(0.0) / dt_s).round() as usize).min(history.len().checked_sub(1)?);
    history.get(history.len() - 1 - back).copied()
}

/// Mean of the samples of `history` (newest last, one per `dt_s`) in the window centred
/// `delay_s` back that reaches the newest: what a moving average of `2 delay_s` reports now.
fn windowed_mean<const N: usize>(
    history: &std::collections::VecDeque<[f64; N]>,
    delay_s: f64,
    dt_s: f64,
) -> Option<[f64; N]> {
    let back = ((delay_s.max(0.0) / dt_s).round() as usize).min(history.len().checked_sub(1)?);
    let n = (2 * back + 1).min(history.len());
    let mut mean = [0.0; N];
    for sample in history.iter().rev().take(n) {
        for (m, x) in mean.iter_mut().zip(sample) {
            *m += x / n as f64;
        }
    }
    Some(mean)
}

/// The reference stage of one tick.
#[derive(Debug, Clone, Copy)]
struct ReferenceStage {
    /// The rate-limited command (the next tick ramps from it).
    raw: ChairVelocity,
    /// The reference the wrench is computed at: `raw`, smoothed in the improved mode.
    smooth: ChairVelocity,
    /// Its acceleration per channel [m/s^2, rad/s^2].
    accel: [f64; 2],
    /// Its jerk per channel [m/s^3, rad/s^3] (improved mode's smoothing; else 0).
    jerk: [f64; 2],
    /// The smoothing filter's next state: [velocity, acceleration] per channel.
    filter: [[f64; 2]; 2],
    /// The next tick's [`Pusher::catching_up`].
    catching_up: [bool; 2],
}

/// The wrench stage of one tick; the improved mode's quantities are at rest in the paper mode.
#[derive(Debug, Clone, Copy)]
struct WrenchStage {
    /// The wrench the lean must produce [N, N m].
    demanded: Vector2<f64>,
    /// The reference model's velocity error [m/s, rad/s] (0 without a measurement).
    error: [f64; 2],
    /// The reference model's output and its rate.
    model_reference: ChairVelocity,
    model_rate: [f64; 2],
    /// The velocity-error integral after the bumpless handover, before this tick's integration.
    integral: [f64; 2],
    /// The inertia the feedback scaled by this tick (chair + robot's share).
    inertia: Matrix2<f64>,
    /// What the chair itself should receive (improved mode), for the force loop.
    chair_demand: Option<Vector2<f64>>,
    /// The rate terms' filtered acceleration error [m/s^2, rad/s^2].
    rate_error: [f64; 2],
    /// The rolling force observer's amplitude after this tick's model handover, N.
    rolling_force_n: f64,
}

/// The stateful 100 Hz pushing controller. Serde-serialisable for hot-swap handover.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pusher {
    cfg: PusherConfig,
    reference: ChairVelocity,
    steering_angle_rad: f64,
    /// Integral of the velocity error [m, rad] (improved mode).
    integral: [f64; 2],
    /// Output of the reference model (improved mode).
    #[serde(default)]
    model_reference: ChairVelocity,
    /// Its rate, for the second-order model [m/s^2, rad/s^2].
    #[serde(default)]
    model_reference_rate: [f64; 2],
    /// The chair model of the last tick (improved mode), for the integrator's bumpless handover.
    #[serde(default)]
    last_model: Option<(Phi, ExtraFriction)>,
    /// The inertia the feedback scaled by last tick, for the same handover.
    #[serde(default)]
    last_inertia: Option<Matrix2<f64>>,
    /// The force loop's correction of the wrench [N, N m].
    #[serde(default)]
    force_correction: [f64; 2],
    /// The wrench meant for the chair through the lean's lag, over the last ticks (newest last),
    /// to compare with the measurement's delayed view of it.
    #[serde(default)]
    chair_demand_history: std::collections::VecDeque<[f64; 2]>,
    /// State of that lag: [value, rate] per channel.
    #[serde(default)]
    expected_wrench: [[f64; 2]; 2],
    /// The smooth reference: [velocity, acceleration] per channel.
    #[serde(default)]
    smooth_reference: [[f64; 2]; 2],
    /// Per channel: restarted ([`Pusher::start_at`]) and the reference has not yet reached the
    /// command, so it is held within `reference.restart_lead` of the measured velocity.
    #[serde(default)]
    catching_up: [bool; 2],
    /// The rate terms' low-passed acceleration error [m/s^2, rad/s^2].
    #[serde(default)]
    rate_error: [f64; 2],
    /// The rolling force observer's amplitude: the forward force the model lacks, N.
    #[serde(default)]
    rolling_force_n: f64,
    /// The force the lean delivers beyond its demand, N (measured residual).
    #[serde(default)]
    lean_force_bias_n: f64,
    /// The rolling observer reads from its breakaway speed (see the config).
    #[serde(default)]
    breaking_away: bool,
    /// The camera's [v, omega, forward acceleration] over the last ticks (newest last), to read
    /// at the handle force filter's delay.
    #[serde(default)]
    measured_history: std::collections::VecDeque<[f64; 3]>,
}

impl Pusher {
    pub fn new(cfg: PusherConfig) -> Result<Self, PusherError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            reference: ChairVelocity::default(),
            steering_angle_rad: 0.0,
            integral: [0.0; 2],
            model_reference: ChairVelocity::default(),
            model_reference_rate: [0.0; 2],
            last_model: None,
            last_inertia: None,
            force_correction: [0.0; 2],
            chair_demand_history: std::collections::VecDeque::new(),
            expected_wrench: [[0.0; 2]; 2],
            smooth_reference: [[0.0; 2]; 2],
            catching_up: [false; 2],
            rate_error: [0.0; 2],
            rolling_force_n: 0.0,
            lean_force_bias_n: 0.0,
            breaking_away: true,
            measured_history: std::collections::VecDeque::new(),
        })
    }

    pub fn config(&self) -> &PusherConfig {
        &self.cfg
    }

    /// The same controller state (reference, steering angle, integrators) under new tunables: a
    /// hot-swapped successor continues its predecessor's state with its own configuration.
    pub fn reconfigured(mut self, cfg: PusherConfig) -> Result<Self, PusherError> {
        cfg.validate()?;
        self.cfg = cfg;
        Ok(self)
    }

    /// A restarted controller takes over a chair in motion: the reference (rate-limited, smooth
    /// and model) starts at the measured velocity, so the command is approached from there. From
    /// rest, a restart under a chair rolling at 0.4 m/s braked it towards zero and then pushed
    /// it back up, and the robot's lean swung with it. Non-finite measurements are ignored.
    pub fn start_at(&mut self, measured: ChairVelocity) {
        let r = &self.cfg.reference;
        if !(measured.v_mps.is_finite() && measured.omega_radps.is_finite()) {
            return;
        }
        let v = measured.v_mps.clamp(-r.max_speed_mps, r.max_speed_mps);
        let w = measured
            .omega_radps
            .clamp(-r.max_yaw_rate_radps, r.max_yaw_rate_radps);
        self.reference = ChairVelocity::new(v, w);
        self.smooth_reference = [[v, 0.0], [w, 0.0]];
        self.catching_up = [true; 2];
        self.model_reference = self.reference;
        self.model_reference_rate = [0.0; 2];
        self.rate_error = [0.0; 2];
    }

    /// Current reference velocity.
    pub fn reference(&self) -> ChairVelocity {
        self.reference
    }

    /// Per-arm force per radian of lean k, N/rad.
    pub fn k_n_per_rad(&self) -> f64 {
        self.cfg
            .robot
            .k_n_per_rad(self.cfg.geometry.handle_height_m)
    }

    /// The force loop: integrate (wrench meant for the chair, as it was when the measurement's
    /// filter saw it) - measured wrench. Held while the lean saturates or nothing is measured.
    fn update_force_loop(&mut self, chair_demand: [f64; 2], input: &PusherInput, saturated: bool) {
        let fb = self.cfg.feedback;
        let [w, z] = fb.force_loop_lag;
        let expected = std::array::from_fn(|i| {
            if w > 0.0 {
                let [x, rate] = self.expected_wrench[i];
                let (x, rate) = second_order_lag(x, rate, chair_demand[i], w, z, input.dt_s);
                self.expected_wrench[i] = [x, rate];
                x
            } else {
                chair_demand[i]
            }
        });
        self.chair_demand_history.push_back(expected);
        while self.chair_demand_history.len() > 64 {
            self.chair_demand_history.pop_front();
        }
        let Some((w, delay_s)) = input.measured_wrench else {
            return;
        };
        let meas = [w.force_x_n, w.torque_z_nm];
        if saturated || !meas.iter().all(|x| x.is_finite()) || !delay_s.is_finite() {
            return;
        }
        let Some(seen) = delayed(&self.chair_demand_history, delay_s, input.dt_s) else {
            return;
        };
        for i in 0..2 {
            let tau = fb.force_loop_time_constant_s[i];
            if tau > 0.0 {
                let lim = fb.force_loop_limit[i];
                self.force_correction[i] = (self.force_correction[i]
                    + (seen[i] - meas[i]) * input.dt_s / tau)
                    .clamp(-lim, lim);
            }
        }
    }

    /// The rolling force observer, committing the tick: the residual of the chair's forward
    /// equation at the measurement's time, weighted against the mass estimate's error times the
    /// acceleration. What it learns anew it takes over from a velocity integral that holds force
    /// of the same sign, so that the two never supply the same force twice.
    fn update_rolling_observer(
        &mut self,
        input: &PusherInput,
        phi: &Phi,
        wrench: &WrenchStage,
        reference: ChairVelocity,
    ) {
        let cfg = self.cfg;
        let observer = cfg.feedback.rolling_observer;
        if !observer.enabled() {
            return;
        }
        match (input.measured, input.measured_accel_mps2) {
            (Some(v), Some(a)) if a.is_finite() => {
                self.measured_history.push_back([v.v_mps, v.omega_radps, a]);
                while self.measured_history.len() > 64 {
                    self.measured_history.pop_front();
                }
            }
            _ => return,
        }
        let Some((w, delay_s)) = input.measured_wrench else {
            return;
        };
        let force_n = w.force_x_n;
        if !(force_n.is_finite() && delay_s.is_finite()) {
            return;
        }
        // The wrench is a moving average whose window is twice its delay: the chair's velocity
        // and acceleration are read through the same window, so that all three describe the
        // same instant, and the camera's noise does not open the speed gate of a chair at rest.
        let Some([v, omega, a]) = windowed_mean(&self.measured_history, delay_s, input.dt_s) else {
            return;
        };
        if observer.bias_time_constant_s > 0.0
            && a.abs() < observer.bias_max_accel_mps2
            && v.abs() >= observer.min_speed_mps
            && let Some([seen, _]) = delayed(&self.chair_demand_history, delay_s, input.dt_s)
        {
            let gain = (input.dt_s / observer.bias_time_constant_s).min(1.0);
            self.lean_force_bias_n = (self.lean_force_bias_n
                + gain * (force_n - seen - self.lean_force_bias_n))
                .clamp(-observer.limit_n, observer.limit_n);
        }
        // Breaking away from rest (the reference has left rest and the chair has not yet reached
        // the gate's speed), the residual is read from a lower speed on: the force the chair
        // took to start is learned as it starts, not 0.3-0.5 s later. Held at rest, never.
        let at_rest = self.reference.v_mps == 0.0;
        if at_rest {
            self.breaking_away = true;
        }
        let gate = if self.breaking_away && !at_rest {
            observer.breakaway_min_speed_mps.min(observer.min_speed_mps)
        } else {
            observer.min_speed_mps
        };
        if v.abs() >= observer.min_speed_mps {
            self.breaking_away = false;
        }
        if v.abs() < gate {
            return;
        }
        let at = ChairVelocity::new(v, omega);
        let model = quasi_static_wrench(phi, &cfg.geometry, at).force_x_n
            + input.friction.at(phi, &cfg.geometry, at).x;
        let shape = observer.shape(v);
        let mass_std = if input.chair_mass_std_kg.is_finite() {
            input.chair_mass_std_kg
        } else {
            0.0
        };
        // The mass the residual takes off as m a errs to the side that reads less rolling force
        // (heavier while speeding up, lighter while slowing down): a chair's mass still near the
        // prior otherwise leaks into the observer as force, which the chair then overshoots by.
        let inertial_mass = phi.0[0] + observer.inertia_sigmas * mass_std * (a * v).signum();
        let residual = (force_n - inertial_mass * a - model) / shape;
        let noise = observer.residual_noise_n.powi(2);
        let weight = noise / (noise + (mass_std * a).powi(2));
        let gain = (input.dt_s / observer.time_constant_s).min(1.0) * weight;
        let before = self.rolling_force_n;
        self.rolling_force_n =
            (before + gain * (residual - before)).clamp(-observer.limit_n, observer.limit_n);
        // Hand the new force over from the integral where it holds the same.
        let applied = (self.rolling_force_n - before) * observer.shape(reference.v_mps);
        let per_integral = wrench.inertia[(0, 0)] * cfg.feedback.ki_per_s2[0];
        if per_integral > 0.0 {
            let held = per_integral * self.integral[0];
            if applied * held > 0.0 {
                let taken = applied.signum() * applied.abs().min(held.abs());
                self.integral[0] -= taken / per_integral;
            }
        }
    }

    /// The force loop's present correction of the wrench [N, N m].
    pub fn force_correction(&self) -> [f64; 2] {
        self.force_correction
    }

    /// One tick: input checks, reference model, feedforward and feedback wrench, steering, lean
    /// optimizer, end-effector targets. On error the state is unchanged (the caller keeps its last
    /// output or stops).
    pub fn step(&mut self, input: &PusherInput) -> Result<PusherOutput, PusherError> {
        let cfg = self.cfg;
        let (phi, fresh_command) = self.checked_input(input)?;
        let dt = input.dt_s;
        let reference = self.reference_stage(fresh_command, input.measured, dt);
        let wrench = self.wrench_stage(input, &phi, &reference)?;
        let demanded = ChairWrench::from_vector(wrench.demanded);
        let steering = self.steering_stage(&phi, reference.smooth, dt);
        let lean = optimize_lean(
            &cfg.optimizer,
            self.k_n_per_rad(),
            cfg.geometry.handle_offset_m,
            steering,
            demanded,
        )?;

        // Commit state only after every fallible step succeeded.
        if cfg.mode == PushMode::Improved {
            self.integrate_velocity_error(
                input,
                fresh_command,
                &reference,
                &wrench,
                lean.saturated,
            );
        }
        self.reference = reference.raw;
        self.smooth_reference = reference.filter;
        self.catching_up = reference.catching_up;
        self.model_reference = wrench.model_reference;
        self.model_reference_rate = wrench.model_rate;
        self.rate_error = wrench.rate_error;
        if cfg.mode == PushMode::Improved {
            self.rolling_force_n = wrench.rolling_force_n;
            self.last_model = Some((phi, input.friction));
            self.last_inertia = Some(wrench.inertia);
            if let Some(d) = wrench.chair_demand {
                self.update_force_loop([d.x, d.y], input, lean.saturated);
            }
            if !lean.saturated {
                self.update_rolling_observer(input, &phi, &wrench, reference.smooth);
            }
        }
        self.steering_angle_rad = steering;

        Ok(PusherOutput {
            lean_x_rad: lean.lean_x_rad,
            lean_y_rad: lean.lean_y_rad,
            steering_angle_rad: steering,
            hand_targets: hand_targets(&cfg.targets, &cfg.geometry, steering),
            reference: reference.smooth,
            reference_accel: reference.accel,
            model_reference: wrench.model_reference,
            demanded,
            achieved: lean.achieved,
            lean_saturated: lean.saturated,
            command_stale: fresh_command.is_none(),
        })
    }

    /// Checks the tick's inputs; returns the projected chair parameters and the command if it is
    /// fresh.
    fn checked_input(
        &self,
        input: &PusherInput,
    ) -> Result<(Phi, Option<ChairVelocity>), PusherError> {
        let cfg = &self.cfg;
        positive("dt_s", input.dt_s)?;
        finite("command_age_s", &[input.command_age_s])?;
        let phi = input.phi.project(&cfg.projection)?;
        let fresh_command = match input.command {
            Some(c) if input.command_age_s <= cfg.reference.command_timeout_s => {
                finite("velocity command", &[c.v_mps, c.omega_radps])?;
                if c.v_mps.abs() > cfg.reference.max_speed_mps {
                    return Err(PusherError::OutOfRange {
                        what: "command v_mps",
                        value: c.v_mps,
                        limit: cfg.reference.max_speed_mps,
                    });
                }
                if c.omega_radps.abs() > cfg.reference.max_yaw_rate_radps {
                    return Err(PusherError::OutOfRange {
                        what: "command omega_radps",
                        value: c.omega_radps,
                        limit: cfg.reference.max_yaw_rate_radps,
                    });
                }
                Some(c)
            }
            _ => None,
        };
        if let Some(m) = input.measured {
            finite("measured velocity", &[m.v_mps, m.omega_radps])?;
        }
        Ok((phi, fresh_command))
    }

    /// Reference: the paper mode follows a fresh command directly; everything else is rate limited,
    /// and a stale command always ramps to rest (never a jump). The improved mode then smooths it
    /// by a second-order lag, whose rate is the reference's acceleration.
    fn reference_stage(
        &self,
        fresh_command: Option<ChairVelocity>,
        measured: Option<ChairVelocity>,
        dt: f64,
    ) -> ReferenceStage {
        let cfg = &self.cfg;
        let previous = self.reference;
        let mut catching_up = [false; 2];
        let raw = match (fresh_command, cfg.mode) {
            (Some(c), PushMode::Paper) => c,
            (Some(c), PushMode::Improved) => {
                let mut next = [
                    rate_limit(previous.v_mps, c.v_mps, cfg.reference.accel_limit_mps2 * dt),
                    rate_limit(
                        previous.omega_radps,
                        c.omega_radps,
                        cfg.reference.yaw_accel_limit_radps2 * dt,
                    ),
                ];
                let (prev, cmd) = (
                    [previous.v_mps, previous.omega_radps],
                    [c.v_mps, c.omega_radps],
                );
                for i in 0..2 {
                    let lead = cfg.reference.restart_lead[i];
                    if !self.catching_up[i] || lead <= 0.0 {
                        continue;
                    }
                    if let Some(m) = measured {
                        let m = [m.v_mps, m.omega_radps][i];
                        // With the chair, never beyond the command.
                        let with_chair = next[i].clamp(m - lead, m + lead);
                        next[i] = if cmd[i] >= prev[i] {
                            with_chair.min(cmd[i])
                        } else {
                            with_chair.max(cmd[i])
                        };
                    }
                    catching_up[i] = next[i] != cmd[i];
                }
                ChairVelocity::new(next[0], next[1])
            }
            (None, _) => ChairVelocity::new(
                rate_limit(previous.v_mps, 0.0, cfg.reference.stop_decel_mps2 * dt),
                rate_limit(
                    previous.omega_radps,
                    0.0,
                    cfg.reference.stop_yaw_decel_radps2 * dt,
                ),
            ),
        };
        let mut accel = [
            (raw.v_mps - previous.v_mps) / dt,
            (raw.omega_radps - previous.omega_radps) / dt,
        ];
        let mut jerk = [0.0; 2];
        let mut filter = self.smooth_reference;
        let mut smooth = raw;
        if cfg.mode == PushMode::Improved {
            let raw = [raw.v_mps, raw.omega_radps];
            let mut out = raw;
            for i in 0..2 {
                let w = cfg.reference.smoothing_natural_freq_radps[i];
                if w > 0.0 {
                    let [x, xd] = filter[i];
                    let (x, xd_new) = second_order_lag(x, xd, raw[i], w, 1.0, dt);
                    jerk[i] = (xd_new - xd) / dt;
                    filter[i] = [x, xd_new];
                    out[i] = x;
                    accel[i] = xd_new;
                } else {
                    filter[i] = [raw[i], accel[i]];
                }
            }
            smooth = ChairVelocity::new(out[0], out[1]);
        }
        ReferenceStage {
            raw,
            smooth,
            accel,
            jerk,
            filter,
            catching_up,
        }
    }

    /// The wrench the lean must produce: the quasi-static wrench at the reference (the paper's
    /// controller); the improved mode adds the estimated extra friction and its feedback stage.
    fn wrench_stage(
        &self,
        input: &PusherInput,
        phi: &Phi,
        reference: &ReferenceStage,
    ) -> Result<WrenchStage, PusherError> {
        let cfg = &self.cfg;
        let quasi_static = quasi_static_wrench(phi, &cfg.geometry, reference.smooth).to_vector();
        if cfg.mode != PushMode::Improved {
            return Ok(WrenchStage {
                demanded: quasi_static,
                error: [0.0; 2],
                model_reference: reference.smooth,
                model_rate: [0.0; 2],
                integral: self.integral,
                inertia: Matrix2::zeros(),
                chair_demand: None,
                rate_error: [0.0; 2],
                rolling_force_n: self.rolling_force_n,
            });
        }
        finite(
            "friction estimate",
            &[
                input.friction.coulomb_force_n,
                input.friction.scrub_torque_nm,
            ],
        )?;
        let demanded = quasi_static + input.friction.at(phi, &cfg.geometry, reference.smooth);
        self.feedback_stage(input, phi, reference, demanded)
    }

    /// Improved mode: inertial feedforward of the reference's acceleration (and lead on its jerk),
    /// PI feedback of the reference model's velocity error through the same inertia, and the force
    /// loop's correction.
    fn feedback_stage(
        &self,
        input: &PusherInput,
        phi: &Phi,
        reference: &ReferenceStage,
        mut demanded: Vector2<f64>,
    ) -> Result<WrenchStage, PusherError> {
        let cfg = &self.cfg;
        let fb = &cfg.feedback;
        let ff_phi = match input.feedforward_phi {
            Some(p) => p.project(&cfg.projection)?,
            None => *phi,
        };
        let (m_chair, m) = self.lean_inertia(&ff_phi);
        let accel = Vector2::new(reference.accel[0], reference.accel[1]);
        let lead = fb.feedforward_lead_s;
        demanded +=
            m * (accel + Vector2::new(lead[0] * reference.jerk[0], lead[1] * reference.jerk[1]));
        let (model_reference, model_rate) = self.reference_model(reference.smooth, input.dt_s);
        let error = match input.measured {
            Some(meas) => [
                model_reference.v_mps - meas.v_mps,
                model_reference.omega_radps - meas.omega_radps,
            ],
            None => [0.0; 2],
        };
        let (integral, rolling_force_n) =
            self.handed_over_integral(m, phi, &input.friction, reference.smooth);
        let observer = &fb.rolling_observer;
        if observer.enabled() {
            demanded.x +=
                rolling_force_n * observer.shape(reference.smooth.v_mps) - self.lean_force_bias_n;
        }
        // The rate terms: the model's acceleration this tick against the camera's.
        let rate_error =
            |model: f64, previous: f64, measured: Option<f64>| match (input.measured, measured) {
                (Some(_), Some(a)) if input.dt_s > 0.0 => (model - previous) / input.dt_s - a,
                _ => 0.0,
            };
        let raw = [
            rate_error(
                model_reference.v_mps,
                self.model_reference.v_mps,
                input.measured_accel_mps2,
            ),
            rate_error(
                model_reference.omega_radps,
                self.model_reference.omega_radps,
                input.measured_yaw_accel_radps2,
            ),
        ];
        let mut rate_error = [0.0; 2];
        for i in 0..2 {
            let tau = fb.rate_filter_time_constant_s[i];
            rate_error[i] = first_order_lag(self.rate_error[i], raw[i], tau, input.dt_s);
        }
        let correction = Vector2::new(
            fb.kp_per_s[0] * error[0] + fb.ki_per_s2[0] * integral[0] + fb.kd_v_s * rate_error[0],
            fb.kp_per_s[1] * error[1]
                + fb.ki_per_s2[1] * integral[1]
                + fb.kd_omega_s * rate_error[1],
        );
        demanded += m * correction;
        // What the chair itself should receive: the demand without the robot's own share.
        let chair_demand = Some(demanded - (m - m_chair) * (accel + correction));
        demanded += Vector2::new(self.force_correction[0], self.force_correction[1]);
        Ok(WrenchStage {
            demanded,
            error,
            model_reference,
            model_rate,
            integral,
            inertia: m,
            chair_demand,
            rate_error,
            rolling_force_n,
        })
    }

    /// Inertia of everything the lean accelerates: the chair's mass matrix, and that plus the
    /// robot's own share.
    fn lean_inertia(&self, ff_phi: &Phi) -> (Matrix2<f64>, Matrix2<f64>) {
        let fb = &self.cfg.feedback;
        let m_chair = mass_matrix(ff_phi);
        let mut m = m_chair;
        m[(0, 0)] += fb.extra_forward_mass_kg;
        m[(1, 1)] += fb.extra_yaw_inertia_kgm2
            * if fb.extra_yaw_inertia_at_offset_m > 0.0 {
                self.cfg.geometry.handle_offset_m / fb.extra_yaw_inertia_at_offset_m
            } else {
                1.0
            };
        (m_chair, m)
    }

    /// The reference model's next output and rate: per channel a second-order lag of the
    /// reference, or a first-order one where no natural frequency is set.
    fn reference_model(&self, reference: ChairVelocity, dt: f64) -> (ChairVelocity, [f64; 2]) {
        let fb = &self.cfg.feedback;
        let tau = fb.reference_model_time_constant_s;
        let prev = [self.model_reference.v_mps, self.model_reference.omega_radps];
        let target = [reference.v_mps, reference.omega_radps];
        let mut next = [0.0; 2];
        let mut rate = [0.0; 2];
        for i in 0..2 {
            let w = fb.reference_model_natural_freq_radps[i];
            (next[i], rate[i]) = if w > 0.0 {
                let z = fb.reference_model_damping[i];
                second_order_lag(prev[i], self.model_reference_rate[i], target[i], w, z, dt)
            } else {
                (first_order_lag(prev[i], target[i], tau[i], dt), 0.0)
            };
        }
        (ChairVelocity::new(next[0], next[1]), rate)
    }

    /// The integrator holds the force the model lacks. When the model's estimate of the force at
    /// the reference changes (the EKF learns the friction), the integrator hands the same amount
    /// over (bumpless): otherwise both supply it until the integrator unwinds, and the chair
    /// overshoots. The force it holds is M ki x integral, so a change of the estimated inertia M
    /// must not rescale it either: when the EKF's first yaw inertia estimate replaced the prior's
    /// (27 -> 2 kg m^2 within 0.2 s) the integral's torque, the scrub torque it had learned,
    /// dropped six-fold and the chair's yaw rate fell from 0.18 to 0.09 rad/s mid-turn.
    ///
    /// With the rolling force observer on, the forward change goes to the observer instead: it
    /// holds the force the model lacks, which is exactly what a change of the model changes.
    fn handed_over_integral(
        &self,
        m: Matrix2<f64>,
        phi: &Phi,
        friction: &ExtraFriction,
        reference: ChairVelocity,
    ) -> ([f64; 2], f64) {
        let cfg = &self.cfg;
        let fb = &cfg.feedback;
        let mut integral = self.integral;
        let mut rolling_force_n = self.rolling_force_n;
        let model_force = |p: &Phi, f: &ExtraFriction| {
            quasi_static_wrench(p, &cfg.geometry, reference).to_vector()
                + f.at(p, &cfg.geometry, reference)
        };
        if let Some((p_old, f_old)) = &self.last_model
            && let Some(m_inv) = m.try_inverse()
        {
            let ki = Vector2::new(fb.ki_per_s2[0], fb.ki_per_s2[1]);
            let m_old = self.last_inertia.unwrap_or(m);
            let held = m_old * ki.component_mul(&Vector2::new(integral[0], integral[1]));
            let mut change = model_force(phi, friction) - model_force(p_old, f_old);
            let observer = &fb.rolling_observer;
            let shape = observer.shape(reference.v_mps);
            // Near rest the shape is too small to carry the change; the model's forward force
            // is small there too, and the integral takes it.
            if observer.enabled() && shape.abs() > 0.5 {
                rolling_force_n =
                    (rolling_force_n - change.x / shape).clamp(-observer.limit_n, observer.limit_n);
                change.x = 0.0;
            }
            let handed = held - change;
            let per_gain = m_inv * handed;
            for i in 0..2 {
                if fb.ki_per_s2[i] > 0.0 {
                    integral[i] = (per_gain[i] / fb.ki_per_s2[i])
                        .clamp(-fb.integral_limit[i], fb.integral_limit[i]);
                }
            }
        }
        (integral, rolling_force_n)
    }

    /// Steering from the quasi-static wrench at the (smooth) reference, rate limited; the improved
    /// mode saturates it at its own limit (0 by the shipped config: no steering).
    fn steering_stage(&self, phi: &Phi, reference: ChairVelocity, dt: f64) -> f64 {
        let cfg = &self.cfg;
        let mut steering_cfg = cfg.steering;
        if cfg.mode == PushMode::Improved {
            steering_cfg.limit_rad = steering_cfg.limit_rad.min(steering_cfg.improved_limit_rad);
        }
        let beta_target = if steering_cfg.enabled && steering_cfg.limit_rad > 0.0 {
            steering_angle_rad(&steering_cfg, phi, &cfg.geometry, reference)
        } else {
            0.0
        };
        rate_limit(
            self.steering_angle_rad,
            beta_target,
            cfg.steering.rate_limit_radps * dt,
        )
    }

    /// Improved mode, committing the tick: the velocity-error integral after the handover, with
    /// this tick's error integrated when allowed.
    fn integrate_velocity_error(
        &mut self,
        input: &PusherInput,
        fresh_command: Option<ChairVelocity>,
        reference: &ReferenceStage,
        wrench: &WrenchStage,
        lean_saturated: bool,
    ) {
        let fb = &self.cfg.feedback;
        let dt = input.dt_s;
        // Holding still (no command, or a zero one, and the reference at rest): the velocity
        // integral decays. Against a breakaway force the chair creeps or sticks at rest, and an
        // integral learned there pre-loads the next push, which then breaks free and overshoots.
        let holding = fresh_command.is_none_or(|c| c == ChairVelocity::default());
        let stopped = holding && reference.raw == ChairVelocity::default();
        let raw = [reference.raw.v_mps, reference.raw.omega_radps];
        let model = [
            wrench.model_reference.v_mps,
            wrench.model_reference.omega_radps,
        ];
        for (i, e) in wrench.error.iter().enumerate() {
            // Conditional integration (anti-windup): hold the integral while the lean saturates,
            // and (with `integrate_when_settled`) while the reference model is still moving: a
            // transient is the feedforward's, and an integrator that learns from the mismatch of
            // a transient winds up and overshoots after it.
            self.integral[i] = wrench.integral[i];
            let settled = fb.integrate_when_settled[i] <= 0.0
                || (raw[i] - model[i]).abs() <= fb.integrate_when_settled[i];
            if !lean_saturated && input.measured.is_some() && settled {
                self.integral[i] =
                    (self.integral[i] + e * dt).clamp(-fb.integral_limit[i], fb.integral_limit[i]);
            }
            if stopped {
                self.integral[i] *= (-dt / fb.stopped_integral_decay_s).exp();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use wheelchair::{ChairState, TruthModel, TruthParams};

    fn loaded_phi() -> Phi {
        TruthParams::loaded_chair().equivalent_phi(0.2).unwrap()
    }

    /// The chair wrench that the lean produces through the wheelchair crate's handle-force mapping
    /// (independent of `lean_matrix`): per-arm F_B = k lean, F_W = R_z(beta) F_B.
    fn applied_wrench(pusher_cfg: &PusherConfig, lean: &LeanSolution, beta: f64) -> ChairWrench {
        let k = pusher_cfg
            .robot
            .k_n_per_rad(pusher_cfg.geometry.handle_height_m);
        let f_w = rot_z(beta) * Vector2::new(k * lean.lean_x_rad, k * lean.lean_y_rad);
        pusher_cfg.geometry.handle_forces_to_wrench(f_w, f_w)
    }

    #[test]
    fn closed_form_matches_numeric_least_squares() {
        let cfg = LeanOptimizerConfig {
            lean_limit_rad: 10.0, // no clamping in this test
            lean_regularization_per_rad2: 50.0,
            ..Default::default()
        };
        let k = RobotLeanConfig::default().k_n_per_rad(0.92);
        for (beta, fx, tau) in [
            (0.0, 10.0, 0.0),
            (0.3, 20.0, -3.0),
            (-0.5, -5.0, 4.0),
            (0.6, 40.0, 10.0),
        ] {
            let sol = optimize_lean(&cfg, k, 0.15, beta, ChairWrench::new(fx, tau)).unwrap();
            // Stack [Q^1/2 A; R^1/2] x = [Q^1/2 f; 0] and solve by SVD.
            let a = lean_matrix(k, 0.15, beta);
            let qs = [1.0 / cfg.force_scale_n, 1.0 / cfg.torque_scale_nm];
            let rs = cfg.lean_regularization_per_rad2.sqrt();
            let mut big = DMatrix::zeros(4, 2);
            let mut rhs = DVector::zeros(4);
            for i in 0..2 {
                for j in 0..2 {
                    big[(i, j)] = qs[i] * a[(i, j)];
                }
                big[(2 + i, i)] = rs;
            }
            rhs[0] = qs[0] * fx;
            rhs[1] = qs[1] * tau;
            let x = big.svd(true, true).solve(&rhs, 1e-14).unwrap();
            assert!((x[0] - sol.lean_x_rad).abs() < 1e-10, "{x} vs {sol:?}");
            assert!((x[1] - sol.lean_y_rad).abs() < 1e-10);
            assert!(!sol.saturated);
        }
    }

    #[test]
    fn lean_matrix_matches_handle_mapping_and_force_scale() {
        let pcfg = PusherConfig::default();
        let k = pcfg.robot.k_n_per_rad(pcfg.geometry.handle_height_m);
        // Notes: 2k is about 13.5 N per degree at h_f = 0.92 m.
        assert!((2.0 * k * 1f64.to_radians() - 13.5).abs() < 0.2);
        for beta in [-0.5, 0.0, 0.2] {
            let lean = LeanSolution {
                lean_x_rad: 0.03,
                lean_y_rad: -0.02,
                ..Default::default()
            };
            let a = lean_matrix(k, pcfg.geometry.handle_offset_m, beta) * Vector2::new(0.03, -0.02);
            let w = applied_wrench(&pcfg, &lean, beta);
            assert!((a.x - w.force_x_n).abs() < 1e-9 && (a.y - w.torque_z_nm).abs() < 1e-9);
        }
    }

    #[test]
    fn lean_is_clamped_to_limit() {
        let cfg = LeanOptimizerConfig::default();
        let sol = optimize_lean(&cfg, 385.0, 0.15, 0.0, ChairWrench::new(1000.0, 50.0)).unwrap();
        assert!(sol.saturated);
        let norm = sol.lean_x_rad.hypot(sol.lean_y_rad);
        assert!((norm - cfg.lean_limit_rad).abs() < 1e-12);
        assert!(optimize_lean(&cfg, 385.0, 0.15, 0.0, ChairWrench::new(f64::NAN, 0.0)).is_err());
    }

    #[test]
    fn steering_sign_turns_chair_positively() {
        let cfg = PusherConfig::default();
        let phi = loaded_phi();
        let k = cfg.robot.k_n_per_rad(cfg.geometry.handle_height_m);
        for omega in [0.05, 0.15, 0.3] {
            let qd = ChairVelocity::new(0.3, omega);
            let beta = steering_angle_rad(&cfg.steering, &phi, &cfg.geometry, qd);
            // Convention: a left turn needs the body yawed right of the chair (negative beta).
            assert!(beta < 0.0, "omega {omega}: beta {beta}");
            let f = quasi_static_wrench(&phi, &cfg.geometry, qd);
            let lean =
                optimize_lean(&cfg.optimizer, k, cfg.geometry.handle_offset_m, beta, f).unwrap();
            let w = applied_wrench(&cfg, &lean, beta);
            assert!(w.torque_z_nm > 0.0 && w.force_x_n > 0.0);
            assert!((w.torque_z_nm - f.torque_z_nm).abs() < 0.01 * f.torque_z_nm);
            // Unsaturated steering makes the lateral lean (nearly) unnecessary.
            if beta.abs() < cfg.steering.limit_rad - 1e-6 {
                assert!(lean.lean_y_rad.abs() < 1e-3 * lean.lean_x_rad.abs());
            }
        }
        // Notes' check for p_x about 0: |beta| = atan(omega l_w^2 / (4 v d)).
        let p0 = Phi([79.4, 0.0, 0.0, 6.0, 40.0]);
        let (v, w) = (0.3, 0.1);
        let beta = steering_angle_rad(&cfg.steering, &p0, &cfg.geometry, ChairVelocity::new(v, w));
        let expect = (w * 0.55 * 0.55 / (4.0 * v * 0.15)).atan();
        assert!((beta + expect).abs() < 1e-12);
    }

    #[test]
    fn steering_saturates_and_is_zero_at_standstill() {
        let cfg = PusherConfig::default();
        let phi = loaded_phi();
        let beta = steering_angle_rad(
            &cfg.steering,
            &phi,
            &cfg.geometry,
            ChairVelocity::new(0.1, 0.6),
        );
        assert!((beta + 35f64.to_radians()).abs() < 1e-12, "beta {beta}");
        let beta = steering_angle_rad(
            &cfg.steering,
            &phi,
            &cfg.geometry,
            ChairVelocity::new(0.1, -0.6),
        );
        assert!((beta - 35f64.to_radians()).abs() < 1e-12);
        // Turn in place: beta = 0 and lean_y supplies the torque.
        let qd = ChairVelocity::new(0.0, 0.3);
        assert_eq!(
            steering_angle_rad(&cfg.steering, &phi, &cfg.geometry, qd),
            0.0
        );
        let k = cfg.robot.k_n_per_rad(cfg.geometry.handle_height_m);
        let f = quasi_static_wrench(&phi, &cfg.geometry, qd);
        let lean = optimize_lean(&cfg.optimizer, k, cfg.geometry.handle_offset_m, 0.0, f).unwrap();
        assert!(lean.lean_y_rad < 0.0);
        let w = applied_wrench(&cfg, &lean, 0.0);
        assert!((w.torque_z_nm - f.torque_z_nm).abs() < 0.01 * f.torque_z_nm);
    }

    #[test]
    fn steering_is_continuous_through_zero_speed() {
        let cfg = PusherConfig::default();
        let phi = loaded_phi();
        // Largest change of beta between neighbouring speeds in [-0.1, 0.3] m/s with spacing h.
        let max_jump = |omega: f64, h: f64| {
            let n = (0.4 / h).round() as usize;
            let beta = |i: usize| {
                let v = -0.1 + h * i as f64;
                steering_angle_rad(
                    &cfg.steering,
                    &phi,
                    &cfg.geometry,
                    ChairVelocity::new(v, omega),
                )
            };
            (0..n)
                .map(|i| (beta(i + 1) - beta(i)).abs())
                .fold(0.0, f64::max)
        };
        for omega in [0.3, 0.1, -0.2] {
            let coarse = max_jump(omega, 1e-4);
            let fine = max_jump(omega, 1e-5);
            // A jump would stay the same size on the finer grid; a continuous beta shrinks with h.
            assert!(fine < 0.2 * coarse, "omega {omega}: {coarse} -> {fine}");
            assert!(coarse < 1f64.to_radians(), "omega {omega}: jump {coarse}");
        }
    }

    #[test]
    fn hand_targets_symmetric_and_rotated() {
        let cfg = PusherConfig::default();
        let t = hand_targets(&cfg.targets, &cfg.geometry, 0.0);
        assert_eq!(t.left_m[0], t.right_m[0]);
        assert_eq!(t.left_m[1], -t.right_m[1]);
        assert!((t.left_m[0] - (0.5 - 0.15)).abs() < 1e-12);
        assert!((t.left_m[1] - 0.225).abs() < 1e-12);
        assert!((t.left_m[2] - (0.92 - 1.3298)).abs() < 1e-12);
        // beta > 0: body yawed left of the chair, so in {B} the handles appear rotated by -beta about O.
        let beta = 0.3;
        let t = hand_targets(&cfg.targets, &cfg.geometry, beta);
        let mid = [
            0.5 * (t.left_m[0] + t.right_m[0]),
            0.5 * (t.left_m[1] + t.right_m[1]),
        ];
        assert!((mid[0] - (0.5 - 0.15 * beta.cos())).abs() < 1e-12);
        assert!((mid[1] - 0.15 * beta.sin()).abs() < 1e-12);
        // The chair's +y axis (right hand to left hand) seen in {B} is R_z(-beta) y.
        let dir = [t.left_m[0] - t.right_m[0], t.left_m[1] - t.right_m[1]];
        assert!((dir[1].atan2(dir[0]) - (std::f64::consts::FRAC_PI_2 - beta)).abs() < 1e-12);
    }

    fn run_step_response(mode: PushMode, truth: TruthParams, seconds: f64) -> Vec<(f64, f64, f64)> {
        let cfg = PusherConfig {
            mode,
            ..Default::default()
        };
        let mut pusher = Pusher::new(cfg).unwrap();
        let model = TruthModel::new(truth, cfg.geometry).unwrap();
        let phi = truth.equivalent_phi(0.2).unwrap();
        let k = pusher.k_n_per_rad();
        let mut state = ChairState::default();
        let mut log = Vec::new();
        let ticks = (seconds * 100.0) as usize;
        for tick in 0..ticks {
            let out = pusher
                .step(&PusherInput {
                    command: Some(ChairVelocity::new(0.2, 0.0)),
                    command_age_s: 0.0,
                    measured: Some(state.velocity()),
                    phi,
                    dt_s: 0.01,
                    ..Default::default()
                })
                .unwrap();
            // Quasi-static robot: both arms push with k lean each, rotated by beta into {W}.
            let f_w = rot_z(out.steering_angle_rad)
                * Vector2::new(k * out.lean_x_rad, k * out.lean_y_rad);
            let wrench = cfg.geometry.handle_forces_to_wrench(f_w, f_w);
            for _ in 0..10 {
                state = model.step_rk4(&state, wrench, 1e-3).unwrap();
            }
            log.push(((tick + 1) as f64 * 0.01, state.v_mps, out.lean_x_rad));
        }
        log
    }

    fn t90(log: &[(f64, f64, f64)], target: f64) -> Option<f64> {
        log.iter().find(|s| s.1 >= 0.9 * target).map(|s| s.0)
    }

    #[test]
    fn improved_mode_reaches_step_much_faster_than_paper_mode() {
        for truth in [TruthParams::loaded_chair(), TruthParams::empty_chair()] {
            let paper = run_step_response(PushMode::Paper, truth, 20.0);
            let improved = run_step_response(PushMode::Improved, truth, 20.0);
            let tp = t90(&paper, 0.2).unwrap_or(f64::INFINITY);
            let ti = t90(&improved, 0.2).expect("improved mode must reach 90 %");
            eprintln!(
                "mass {} kg: t90 paper {tp:.2} s, improved {ti:.2} s",
                truth.mass_kg
            );
            assert!(ti < 1.5, "improved t90 {ti}");
            assert!(tp > 2.5 * ti, "paper {tp} vs improved {ti}");
            // Improved mode settles on the command (PI removes the model mismatch) without big overshoot.
            let peak = improved.iter().map(|s| s.1).fold(0.0, f64::max);
            assert!(peak < 0.2 * 1.1, "overshoot: peak {peak}");
            let last = improved.last().unwrap().1;
            assert!((last - 0.2).abs() < 0.004, "final {last}");
            let max_lean = improved.iter().map(|s| s.2.abs()).fold(0.0, f64::max);
            assert!(max_lean <= 10f64.to_radians() + 1e-12);
        }
    }

    /// A restarted controller under a chair rolling at the commanded 0.4 m/s keeps pushing it;
    /// one started from rest brakes it (its reference ramps up from zero).
    #[test]
    fn a_restart_starts_the_reference_at_the_measured_velocity() {
        let cfg = PusherConfig {
            mode: PushMode::Improved,
            feedback: FeedbackConfig {
                extra_forward_mass_kg: 90.0,
                ..Default::default()
            },
            ..Default::default()
        };
        let rolling = ChairVelocity::new(0.4, 0.1);
        let input = PusherInput {
            command: Some(rolling),
            measured: Some(rolling),
            phi: loaded_phi(),
            ..Default::default()
        };
        let mut from_rest = Pusher::new(cfg).unwrap();
        let mut resumed = Pusher::new(cfg).unwrap();
        resumed.start_at(ChairVelocity::new(f64::NAN, 0.0));
        assert_eq!(resumed, from_rest, "a NaN measurement is ignored");
        resumed.start_at(rolling);
        let (a, b) = (
            from_rest.step(&input).unwrap(),
            resumed.step(&input).unwrap(),
        );
        assert!(a.reference.v_mps < 0.05, "{:?}", a.reference);
        assert!((b.reference.v_mps - 0.4).abs() < 1e-9, "{:?}", b.reference);
        assert!(
            (b.reference.omega_radps - 0.1).abs() < 1e-9,
            "{:?}",
            b.reference
        );
        // From rest the feedback pulls the rolling chair back; resumed, it pushes it on.
        assert!(a.demanded.force_x_n < 0.0, "{:?}", a.demanded);
        assert!(b.demanded.force_x_n > 0.0, "{:?}", b.demanded);
    }

    /// After a restart the reference stays within `restart_lead` of a chair that the robot is
    /// still braking, and follows it back up to the command, after which the bound is gone; a
    /// controller that never restarted is not bounded.
    #[test]
    fn a_restarted_reference_waits_for_the_chair_until_it_reaches_the_command() {
        let mut cfg = PusherConfig {
            mode: PushMode::Improved,
            ..Default::default()
        };
        cfg.reference.accel_limit_mps2 = 0.5;
        cfg.reference.restart_lead = [0.05, 0.1];
        let command = ChairVelocity::new(0.4, 0.0);
        let step = |p: &mut Pusher, v: f64| {
            p.step(&PusherInput {
                command: Some(command),
                measured: Some(ChairVelocity::new(v, 0.0)),
                phi: loaded_phi(),
                dt_s: 0.01,
                ..Default::default()
            })
            .unwrap()
            .reference
            .v_mps
        };
        let mut p = Pusher::new(cfg).unwrap();
        p.start_at(ChairVelocity::new(0.25, 0.0));
        let mut fresh = Pusher::new(cfg).unwrap();
        // The robot brakes the chair from 0.25 to 0.15 m/s over 0.5 s, then it speeds up again.
        let mut v: f64 = 0.25;
        for k in 0..300 {
            v = if k < 50 {
                v - 0.002
            } else {
                (v + 0.004).min(0.4)
            };
            let r = step(&mut p, v);
            assert!(r <= v + 0.05 + 1e-9, "tick {k}: reference {r}, chair {v}");
            step(&mut fresh, 0.0);
        }
        assert_eq!(p.reference().v_mps, 0.4, "reached the command");
        assert_eq!(p.catching_up, [false; 2]);
        // Bound gone: the reference ramps on ahead of a chair that lags.
        let mut q = p.clone();
        q.reference = ChairVelocity::new(0.2, 0.0);
        assert!(step(&mut q, 0.1) > 0.2 + 0.004, "unbounded once reached");
        // Never restarted: ramps freely from rest ahead of a chair at rest.
        assert!(fresh.reference().v_mps > 0.39, "{:?}", fresh.reference());
    }

    /// The rate term: a chair measured to accelerate faster than the reference model gets less
    /// force, one lagging it more, by kd M (a_model - a_measured); without a measured
    /// acceleration (or with kd 0) there is no such term.
    #[test]
    fn the_rate_term_feeds_back_the_acceleration_error_through_the_inertia() {
        let cfg = |kd| PusherConfig {
            mode: PushMode::Improved,
            feedback: FeedbackConfig {
                extra_forward_mass_kg: 90.0,
                kd_v_s: kd,
                ..Default::default()
            },
            ..Default::default()
        };
        let cruising = ChairVelocity::new(0.2, 0.0);
        let force = |kd: f64, accel: Option<f64>| {
            let mut p = Pusher::new(cfg(kd)).unwrap();
            p.start_at(cruising);
            let input = PusherInput {
                command: Some(cruising),
                measured: Some(cruising),
                measured_accel_mps2: accel,
                phi: loaded_phi(),
                ..Default::default()
            };
            p.step(&input).unwrap().demanded.force_x_n
        };
        let base = force(0.3, None);
        assert_eq!(force(0.0, Some(0.5)), base, "kd 0: no rate term");
        let surging = force(0.3, Some(0.5));
        let lagging = force(0.3, Some(-0.5));
        // At a steady reference the model's acceleration is 0: the term is -kd M a.
        let m = mass_matrix(&loaded_phi())[(0, 0)] + 90.0;
        assert!(
            (base - surging - 0.3 * m * 0.5).abs() < 1e-6,
            "{base} {surging}"
        );
        assert!(
            (lagging - base - 0.3 * m * 0.5).abs() < 1e-6,
            "{base} {lagging}"
        );
        let bad = FeedbackConfig {
            kd_v_s: -0.1,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("kd_v_s"));
    }

    /// A chair whose floor resists with 30 N the model lacks, pushed by a lean that delivers
    /// `bias_n` beyond its demand: (t90 s, peak m/s, last m/s, the observer's amplitude and
    /// lean-delivery estimate).
    fn push_against_unmodelled_rolling(
        observer: RollingObserverConfig,
        bias_n: f64,
    ) -> (Option<f64>, f64, f64, f64, f64) {
        let cfg = PusherConfig {
            mode: PushMode::Improved,
            feedback: FeedbackConfig {
                rolling_observer: observer,
                ..Default::default()
            },
            ..Default::default()
        };
        let mut pusher = Pusher::new(cfg).unwrap();
        let phi = loaded_phi();
        let (mass_kg, viscous) = (phi.0[0], phi.0[4]);
        let k = pusher.k_n_per_rad();
        let (mut v, mut a, mut force_n) = (0.0f64, 0.0, 0.0);
        let (mut t90, mut peak) = (None, 0.0f64);
        for tick in 0..1500 {
            let out = pusher
                .step(&PusherInput {
                    command: Some(ChairVelocity::new(0.2, 0.0)),
                    measured: Some(ChairVelocity::new(v, 0.0)),
                    phi,
                    dt_s: 0.01,
                    measured_wrench: Some((ChairWrench::new(force_n, 0.0), 0.0)),
                    measured_accel_mps2: Some(a),
                    ..Default::default()
                })
                .unwrap();
            let f = Vector2::new(k * out.lean_x_rad, 0.0);
            force_n = cfg.geometry.handle_forces_to_wrench(f, f).force_x_n + bias_n;
            for _ in 0..10 {
                a = (force_n - 30.0 * (v / 0.01).tanh() - viscous * v) / mass_kg;
                v += a * 1e-3;
            }
            peak = peak.max(v);
            if t90.is_none() && v >= 0.18 {
                t90 = Some((tick + 1) as f64 * 0.01);
            }
        }
        (
            t90,
            peak,
            v,
            pusher.rolling_force_n,
            pusher.lean_force_bias_n,
        )
    }

    #[test]
    fn a_bad_rolling_observer_setting_is_refused_by_name() {
        let mut cfg = PusherConfig::default();
        cfg.feedback.rolling_observer.bias_time_constant_s = f64::NAN;
        let e = Pusher::new(cfg).unwrap_err().to_string();
        assert!(e.contains("rolling_observer.bias_time_constant_s"), "{e}");
        cfg.feedback.rolling_observer = RollingObserverConfig {
            residual_noise_n: 0.0,
            ..Default::default()
        };
        let e = Pusher::new(cfg).unwrap_err().to_string();
        assert!(e.contains("rolling_observer.residual_noise_n"), "{e}");
    }

    #[test]
    fn the_rolling_observer_supplies_a_force_the_model_lacks() {
        let off = RollingObserverConfig::default();
        let on = RollingObserverConfig {
            time_constant_s: 0.3,
            ..off
        };
        let (t90_off, _, last_off, ..) = push_against_unmodelled_rolling(off, 0.0);
        let (t90_on, peak, last, rolling_n, _) = push_against_unmodelled_rolling(on, 0.0);
        eprintln!("t90 without {t90_off:?}, with {t90_on:?}; peak {peak:.3}, last {last:.3}");
        // The integral alone (limit 0.2 m x ki x M: about 16 N) cannot supply 30 N.
        assert!(
            t90_off.is_none() && last_off < 0.17,
            "without: {t90_off:?} {last_off}"
        );
        assert!(t90_on.is_some_and(|t| t < 2.0), "with: {t90_on:?}");
        assert!(peak < 0.22, "overshoot: peak {peak}");
        assert!((last - 0.2).abs() < 0.004, "final {last}");
        assert!(
            (rolling_n - 30.0).abs() < 3.0,
            "learned {rolling_n} N of 30"
        );
    }

    #[test]
    fn the_rolling_observer_learns_what_the_lean_delivers_beyond_its_demand() {
        let on = RollingObserverConfig {
            time_constant_s: 0.3,
            ..Default::default()
        };
        let without = RollingObserverConfig {
            bias_time_constant_s: 0.0,
            ..on
        };
        let (_, peak_without, ..) = push_against_unmodelled_rolling(without, 8.0);
        let (t90, peak, last, _, bias_n) = push_against_unmodelled_rolling(on, 8.0);
        eprintln!("peak without the term {peak_without:.3}, with {peak:.3}; bias {bias_n:.2} N");
        assert!(t90.is_some_and(|t| t < 2.0), "{t90:?}");
        assert!((bias_n - 8.0).abs() < 1.0, "learned {bias_n} N of 8");
        assert!((last - 0.2).abs() < 0.004, "final {last}");
        assert!(
            peak < peak_without,
            "peak {peak} vs {peak_without} without the term"
        );
    }

    /// Ticks of a chair at `v_mps` and `accel_mps2` whose handles measure `force_n`, on a 0.2 m/s
    /// command (after the reference has ramped to rest if `from_rest`): the observer's amplitude
    /// after them.
    fn observe(
        pusher: &mut Pusher,
        from_rest: bool,
        v_mps: f64,
        accel_mps2: f64,
        force_n: f64,
        mass_std_kg: f64,
    ) -> f64 {
        let tick = |p: &mut Pusher, command: f64| {
            p.step(&PusherInput {
                command: Some(ChairVelocity::new(command, 0.0)),
                measured: Some(ChairVelocity::new(v_mps, 0.0)),
                phi: loaded_phi(),
                dt_s: 0.01,
                measured_wrench: Some((ChairWrench::new(force_n, 0.0), 0.0)),
                measured_accel_mps2: Some(accel_mps2),
                chair_mass_std_kg: mass_std_kg,
                ..Default::default()
            })
            .unwrap();
        };
        if from_rest {
            // Long enough for the reference to ramp down to rest.
            for _ in 0..100 {
                tick(pusher, 0.0);
            }
        }
        for _ in 0..20 {
            tick(pusher, 0.2);
        }
        pusher.rolling_force_n
    }

    fn observing_pusher(observer: RollingObserverConfig) -> Pusher {
        Pusher::new(PusherConfig {
            mode: PushMode::Improved,
            feedback: FeedbackConfig {
                rolling_observer: observer,
                ..Default::default()
            },
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn a_chair_breaking_away_is_read_below_the_observers_gate_and_only_then() {
        let gate_only = RollingObserverConfig {
            time_constant_s: 0.3,
            bias_time_constant_s: 0.0,
            min_speed_mps: 0.05,
            ..Default::default()
        };
        let breakaway = RollingObserverConfig {
            breakaway_min_speed_mps: 0.01,
            ..gate_only
        };
        // Just broken away from rest at 0.02 m/s, 30 N at the handles.
        let read = observe(&mut observing_pusher(breakaway), true, 0.02, 0.0, 30.0, 0.0);
        let unread = observe(&mut observing_pusher(gate_only), true, 0.02, 0.0, 30.0, 0.0);
        assert!(read > 5.0, "breaking away: learned {read} N");
        assert_eq!(unread, 0.0, "below the gate without the breakaway speed");
        // Once the chair has been at the gate's speed, a slow chair is not read any more
        // (a push on the robot that slows a moving chair is no breakaway).
        let mut p = observing_pusher(breakaway);
        let moving = observe(&mut p, true, 0.1, 0.0, 30.0, 0.0);
        let slowed = observe(&mut p, false, 0.02, 0.0, 60.0, 0.0);
        assert_eq!(slowed, moving, "read a slowed chair as breaking away");
        // At rest again, the next start is a breakaway.
        let restarted = observe(&mut p, true, 0.02, 0.0, 60.0, 0.0);
        assert!(restarted > moving + 1.0, "{restarted} after {moving}");
    }

    #[test]
    fn an_uncertain_mass_errs_to_less_rolling_force_while_the_chair_speeds_up() {
        let observer = RollingObserverConfig {
            time_constant_s: 0.3,
            bias_time_constant_s: 0.0,
            ..Default::default()
        };
        let cautious = RollingObserverConfig {
            inertia_sigmas: 2.0,
            ..observer
        };
        // The chair is 20 kg heavier than estimated (std 30 kg) and speeds up at 0.3 m/s^2: the
        // residual holds 6 N that are no rolling force.
        let phi = loaded_phi();
        let model = quasi_static_wrench(
            &phi,
            &PusherConfig::default().geometry,
            ChairVelocity::new(0.1, 0.0),
        )
        .force_x_n;
        let force_n = (phi.0[0] + 20.0) * 0.3 + model;
        let plain = observe(
            &mut observing_pusher(observer),
            true,
            0.1,
            0.3,
            force_n,
            30.0,
        );
        let careful = observe(
            &mut observing_pusher(cautious),
            true,
            0.1,
            0.3,
            force_n,
            30.0,
        );
        assert!(
            plain > 0.1,
            "the estimate itself reads the mass error as force: {plain}"
        );
        assert!(careful < 0.0, "2 sigma heavier reads less: {careful}");
        let bad = RollingObserverConfig {
            inertia_sigmas: -1.0,
            ..observer
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("rolling_observer.inertia_sigmas"), "{e}");
    }

    /// The integral holds a force (M ki x integral): a new inertia estimate must not rescale it.
    /// Before, the EKF's first yaw inertia estimate cut the learned scrub torque six-fold
    /// mid-turn; here the chair's mass doubles and its yaw inertia grows five-fold at once.
    #[test]
    fn a_new_inertia_estimate_leaves_the_integral_force_unchanged() {
        let cfg = PusherConfig {
            mode: PushMode::Improved,
            feedback: FeedbackConfig {
                extra_forward_mass_kg: 90.0,
                extra_yaw_inertia_kgm2: 4.0,
                ..Default::default()
            },
            ..Default::default()
        };
        let cruising = ChairVelocity::new(0.2, 0.1);
        let mut p = Pusher::new(cfg).unwrap();
        p.start_at(cruising);
        let phi = loaded_phi();
        let tick = |p: &mut Pusher, measured: ChairVelocity, phi: Phi| {
            p.step(&PusherInput {
                command: Some(cruising),
                measured: Some(measured),
                phi,
                ..Default::default()
            })
            .unwrap()
            .demanded
        };
        // A chair lagging the command: the integral learns a force.
        for _ in 0..100 {
            tick(&mut p, ChairVelocity::new(0.15, 0.05), phi);
        }
        let before = tick(&mut p, cruising, phi);
        let mut heavier = phi;
        heavier.0[0] *= 2.0;
        heavier.0[3] *= 5.0;
        let after = tick(&mut p, cruising, heavier);
        let learned = tick(&mut p, cruising, heavier);
        assert!(
            before.force_x_n > 5.0 && before.torque_z_nm > 0.5,
            "{before:?}"
        );
        assert!(
            (after.force_x_n - before.force_x_n).abs() < 1e-6
                && (after.torque_z_nm - before.torque_z_nm).abs() < 1e-6,
            "{before:?} -> {after:?}"
        );
        assert_eq!(after, learned, "no error, no change");
    }

    /// The omega rate term: the same law on the yaw acceleration through the yaw row of the
    /// inertia (and the coupling m p_y into the force), independent of the v term's gain.
    #[test]
    fn the_omega_rate_term_feeds_back_the_yaw_acceleration_error() {
        let cfg = |kd_omega, filter_tau_s| PusherConfig {
            mode: PushMode::Improved,
            feedback: FeedbackConfig {
                extra_yaw_inertia_kgm2: 4.0,
                kd_v_s: 0.3,
                kd_omega_s: kd_omega,
                rate_filter_time_constant_s: [0.0, filter_tau_s],
                ..Default::default()
            },
            ..Default::default()
        };
        let turning = ChairVelocity::new(0.2, 0.1);
        // The first tick's demand (filter state at rest).
        let wrench_filtered = |kd_omega: f64, filter_tau_s: f64, yaw_accel: Option<f64>| {
            let mut p = Pusher::new(cfg(kd_omega, filter_tau_s)).unwrap();
            p.start_at(turning);
            let input = PusherInput {
                command: Some(turning),
                measured: Some(turning),
                measured_accel_mps2: Some(0.0),
                measured_yaw_accel_radps2: yaw_accel,
                phi: loaded_phi(),
                ..Default::default()
            };
            p.step(&input).unwrap().demanded
        };
        let wrench =
            |kd_omega: f64, yaw_accel: Option<f64>| wrench_filtered(kd_omega, 0.0, yaw_accel);
        let base = wrench(1.0, None);
        assert_eq!(
            wrench(0.0, Some(0.4)),
            base,
            "kd_omega 0: no omega rate term"
        );
        let spinning_up = wrench(1.0, Some(0.4));
        let mut m = mass_matrix(&loaded_phi());
        m[(1, 1)] += 4.0;
        let d_torque = base.torque_z_nm - spinning_up.torque_z_nm;
        let d_force = base.force_x_n - spinning_up.force_x_n;
        assert!((d_torque - m[(1, 1)] * 0.4).abs() < 1e-6, "{d_torque}");
        assert!((d_force - m[(0, 1)] * 0.4).abs() < 1e-6, "{d_force}");
        // Low-passed, the first tick passes the step's share 1 - exp(-dt / tau) of it.
        let first = wrench_filtered(1.0, 0.05, Some(0.4));
        let share = 1.0 - (-0.01_f64 / 0.05).exp();
        let d_first = base.torque_z_nm - first.torque_z_nm;
        assert!(
            (d_first - m[(1, 1)] * 0.4 * share).abs() < 1e-6,
            "{d_first}"
        );
        let bad = FeedbackConfig {
            kd_omega_s: -0.1,
            ..Default::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("kd_omega_s")
        );
    }

    #[test]
    fn reference_model_lags_the_reference_and_feeds_back_only_the_model_error() {
        let tau = [0.3, 0.4];
        let cfg = PusherConfig {
            feedback: FeedbackConfig {
                extra_forward_mass_kg: 90.0,
                reference_model_time_constant_s: tau,
                ..Default::default()
            },
            ..Default::default()
        };
        let mut p = Pusher::new(cfg).unwrap();
        let mut no_model_cfg = cfg;
        no_model_cfg.feedback.reference_model_time_constant_s = [0.0, 0.0];
        let mut no_model = Pusher::new(no_model_cfg).unwrap();
        let mut model = ChairVelocity::default();
        let mut input = PusherInput {
            command: Some(ChairVelocity::new(0.2, 0.15)),
            command_age_s: 0.0,
            measured: Some(ChairVelocity::default()),
            phi: loaded_phi(),
            dt_s: 0.01,
            ..Default::default()
        };
        for _ in 0..100 {
            // A chair that follows the model leaves (nearly) no error to integrate.
            input.measured = Some(model);
            let out = p.step(&input).unwrap();
            no_model.step(&input).unwrap();
            let a = 1.0 - (-0.01 / tau[0]).exp();
            let expect_v = model.v_mps + (out.reference.v_mps - model.v_mps) * a;
            assert!((out.model_reference.v_mps - expect_v).abs() < 1e-12);
            assert!(out.model_reference.v_mps <= out.reference.v_mps);
            assert!(out.model_reference.omega_radps <= out.reference.omega_radps);
            model = out.model_reference;
        }
        for i in 0..2 {
            // Only the one-tick lag of the measurement remains.
            assert!(
                p.integral[i] < 0.05 * no_model.integral[i],
                "{:?} vs {:?}",
                p.integral,
                no_model.integral
            );
        }
        // The feedforward includes the robot's own mass: 0.25 m/s^2 on (m + 90 kg) while ramping.
        let mut q = Pusher::new(cfg).unwrap();
        let out = q
            .step(&PusherInput {
                measured: None,
                command: Some(ChairVelocity::new(0.2, 0.0)),
                ..input
            })
            .unwrap();
        let qs = quasi_static_wrench(&loaded_phi(), &cfg.geometry, out.reference);
        let m = loaded_phi().0[0] + 90.0;
        assert!((out.demanded.force_x_n - qs.force_x_n - m * 0.25).abs() < 1e-9);
        // Negative time constants are refused.
        let mut bad = cfg;
        bad.feedback.reference_model_time_constant_s = [-0.1, 0.0];
        assert!(Pusher::new(bad).is_err());
    }

    #[test]
    fn improved_limit_zero_turns_by_lateral_lean_and_leaves_paper_steering() {
        let phi = loaded_phi();
        let mut cfg = PusherConfig::default();
        cfg.steering.improved_limit_rad = 0.0;
        let run = |mode: PushMode| {
            let mut p = Pusher::new(PusherConfig { mode, ..cfg }).unwrap();
            let mut out = PusherOutput::default();
            for _ in 0..200 {
                out = p
                    .step(&PusherInput {
                        command: Some(ChairVelocity::new(0.2, 0.15)),
                        command_age_s: 0.0,
                        measured: Some(ChairVelocity::new(0.2, 0.15)),
                        phi,
                        dt_s: 0.01,
                        ..Default::default()
                    })
                    .unwrap();
            }
            out
        };
        let improved = run(PushMode::Improved);
        assert_eq!(improved.steering_angle_rad, 0.0);
        // The torque about O comes from the lateral lean (tau_O = -2 k d lean_y at beta = 0).
        assert!(improved.demanded.torque_z_nm > 0.0);
        assert!(improved.lean_y_rad < 0.0, "{improved:?}");
        let rel = (improved.achieved.torque_z_nm - improved.demanded.torque_z_nm).abs()
            / improved.demanded.torque_z_nm;
        assert!(rel < 0.05, "{improved:?}");
        // The paper mode keeps the published steering law.
        let paper = run(PushMode::Paper);
        assert!(paper.steering_angle_rad < -0.05, "{paper:?}");
        let mut bad = cfg;
        bad.steering.improved_limit_rad = -0.1;
        assert!(bad.validate().is_err());
    }

    #[test]
    fn steering_switch_off_keeps_beta_zero_in_both_modes() {
        let phi = loaded_phi();
        assert!(SteeringConfig::default().enabled);
        let run = |mode: PushMode, enabled: bool| {
            let mut cfg = PusherConfig {
                mode,
                ..Default::default()
            };
            // The library default lets the improved mode steer too, so both modes show the switch.
            cfg.steering.enabled = enabled;
            let mut p = Pusher::new(cfg).unwrap();
            let mut out = PusherOutput::default();
            for _ in 0..200 {
                out = p
                    .step(&PusherInput {
                        command: Some(ChairVelocity::new(0.2, 0.15)),
                        command_age_s: 0.0,
                        measured: Some(ChairVelocity::new(0.2, 0.15)),
                        phi,
                        dt_s: 0.01,
                        ..Default::default()
                    })
                    .unwrap();
            }
            out
        };
        for mode in [PushMode::Paper, PushMode::Improved] {
            let on = run(mode, true);
            let off = run(mode, false);
            assert!(on.steering_angle_rad < -0.05, "{mode:?}: {on:?}");
            assert_eq!(off.steering_angle_rad, 0.0, "{mode:?}");
            // Without steering the lateral lean turns the chair, and it must lean further sideways.
            assert!(off.lean_y_rad < 0.0, "{mode:?}: {off:?}");
            assert!(
                off.lean_y_rad.abs() > on.lean_y_rad.abs(),
                "{mode:?}: {off:?} vs {on:?}"
            );
        }
        let cfg: PusherConfig = toml::from_str("[steering]\nenabled = false\n").unwrap();
        assert!(!cfg.steering.enabled);
    }

    #[test]
    fn stale_command_ramps_reference_to_rest() {
        for mode in [PushMode::Paper, PushMode::Improved] {
            let cfg = PusherConfig {
                mode,
                ..Default::default()
            };
            let mut p = Pusher::new(cfg).unwrap();
            let cmd = ChairVelocity::new(0.3, 0.2);
            let mut input = PusherInput {
                command: Some(cmd),
                command_age_s: 0.0,
                measured: None,
                phi: loaded_phi(),
                dt_s: 0.01,
                ..Default::default()
            };
            for _ in 0..300 {
                p.step(&input).unwrap();
            }
            assert!((p.reference().v_mps - 0.3).abs() < 1e-12);
            // Command goes stale (too old), then disappears.
            input.command_age_s = 1.0;
            let mut prev = p.reference();
            let mut ticks = 0;
            while p.reference() != ChairVelocity::default() {
                if ticks == 50 {
                    input.command = None;
                }
                let out = p.step(&input).unwrap();
                assert!(out.command_stale);
                let dv = (out.reference.v_mps - prev.v_mps).abs();
                let dw = (out.reference.omega_radps - prev.omega_radps).abs();
                assert!(dv <= cfg.reference.stop_decel_mps2 * 0.01 + 1e-12);
                assert!(dw <= cfg.reference.stop_yaw_decel_radps2 * 0.01 + 1e-12);
                assert!(out.reference.v_mps <= prev.v_mps);
                prev = out.reference;
                ticks += 1;
                assert!(ticks < 1000);
            }
            // 0.3 m/s at 0.25 m/s^2 takes 1.2 s.
            assert!((115..=125).contains(&ticks), "ticks {ticks}");
            let out = p.step(&input).unwrap();
            assert_eq!(out.reference, ChairVelocity::default());
        }
    }

    #[test]
    fn bad_input_is_rejected_without_changing_state() {
        let mut p = Pusher::new(PusherConfig::default()).unwrap();
        let good = PusherInput {
            command: Some(ChairVelocity::new(0.2, 0.1)),
            command_age_s: 0.0,
            measured: Some(ChairVelocity::new(0.0, 0.0)),
            phi: loaded_phi(),
            dt_s: 0.01,
            ..Default::default()
        };
        p.step(&good).unwrap();
        let before = p.clone();
        let cases = [
            PusherInput {
                command: Some(ChairVelocity::new(f64::NAN, 0.0)),
                ..good
            },
            PusherInput {
                command: Some(ChairVelocity::new(5.0, 0.0)),
                ..good
            },
            PusherInput {
                measured: Some(ChairVelocity::new(0.0, f64::INFINITY)),
                ..good
            },
            PusherInput {
                phi: Phi([f64::NAN, 0.0, 0.0, 1.0, 1.0]),
                ..good
            },
            PusherInput { dt_s: 0.0, ..good },
        ];
        for c in cases {
            let e = p.step(&c).unwrap_err();
            assert!(!e.to_string().is_empty());
            assert_eq!(p, before);
        }
        // Unphysical (but finite) estimates are projected, not rejected.
        assert!(
            p.step(&PusherInput {
                phi: Phi([-3.0, 5.0, 0.0, 0.0, -1.0]),
                ..good
            })
            .is_ok()
        );
    }

    #[test]
    fn config_and_state_round_trip() {
        let cfg: PusherConfig =
            serde_json::from_str(r#"{"mode": "paper", "optimizer": {"lean_limit_rad": 0.1}}"#)
                .unwrap();
        // The geometry is the measured chair's (the nominal chair file), not a pusher setting.
        assert!(
            serde_json::from_str::<PusherConfig>(r#"{"geometry": {"handle_offset_m": 0.2}}"#)
                .is_err()
        );
        assert_eq!(cfg.mode, PushMode::Paper);
        assert_eq!(cfg.optimizer.lean_limit_rad, 0.1);
        assert_eq!(cfg.optimizer.force_scale_n, 10.0);
        assert!(serde_json::from_str::<PusherConfig>(r#"{"mode": "fast"}"#).is_err());
        let bad = PusherConfig {
            steering: SteeringConfig {
                limit_rad: 2.0,
                ..Default::default()
            },
            ..Default::default()
        };
        assert!(Pusher::new(bad).is_err());
        let mut p = Pusher::new(cfg).unwrap();
        p.step(&PusherInput {
            command: Some(ChairVelocity::new(0.2, 0.1)),
            command_age_s: 0.0,
            measured: None,
            phi: loaded_phi(),
            dt_s: 0.01,
            ..Default::default()
        })
        .unwrap();
        let bytes = bincode::serialize(&p).unwrap();
        let back: Pusher = bincode::deserialize(&bytes).unwrap();
        assert_eq!(back, p);
    }
}
