//! Balancing controller (500 Hz): PID on the CoM offset cascaded with PD, CoM compensation for the arms.
//!
//! Per world plane (x-z and y-z; model notes section 1):
//! - CoM lean estimate phi_CoM = phi + atan2(x_c, z_c), with (x_c, z_c) the lumped body+arms CoM computed
//!   from the measured hand positions ("CoM compensation"; can be switched off).
//! - Inner PID on the horizontal CoM offset error e = x_CoM - x_CoM_des = L_c (sin phi_CoM - sin phi_des):
//!   tau = Kp e + Ki ∫e + Kd de/dt + K_ff sin(phi_des), derivative on the measurement (no kick on steps)
//!   plus, per body axis, `com_setpoint_rate_weight` c times the commanded lean's (low-passed) rate: a
//!   2-DOF PID. With c = 0 the lean lags a moving command by about 0.3 s (poles -3.4 +- 2.7j, no zero),
//!   which the pusher's velocity loop must then lead; the weight acts on the setpoint only, so the
//!   loop's poles and its disturbance response are unchanged.
//! - Desired lean phi_des: the commanded CoM lean when a fresh lean command is given (rate limited), or,
//!   standing still, an outer PD on ball position/velocity around a latched hold point, limited to
//!   `standing_lean_limit_rad`. When the command goes stale the desired lean returns smoothly (rate
//!   limited) from the last command to the standing PD.
//! - Yaw: PD tracking the commanded yaw and yaw rate, tau_z = kp (yaw_sp - yaw) + kd (yaw_rate_sp - yaw_rate)
//!   (the rate setpoint is the feedforward, so a constant commanded turn is followed with no rate
//!   error; damping the absolute yaw rate instead would resist every chair turn through the arms).
//!   Without a (fresh) setpoint: the yaw latched from the last setpoint is held at zero rate.
//!   The yaw PD must be stiff against the arms: a lateral handle force F acts (D - d), about 0.35 m,
//!   ahead of the body axis, and the hands' x forces give a couple of 2 K_x (l_h / 2)^2, about
//!   40 N m/rad, per radian of body yaw relative to the chair. A PD of stiffness kp lets the body
//!   yield by (D - d) F / (kp + 40) and that couple adds 40 / (kp + 40) (D - d) F to the chair's
//!   torque about O, on top of the d F = 0.15 F the pusher's lean model expects: 1.6 times more at
//!   kp = 20 (measured: the loaded chair got about 5 N m for 2 asked and its omega rang, 34 %
//!   overshoot), 0.2 times more at kp = 400. Test `tests/coupled.rs`.
//!
//! Why the feedforward K_ff: holding a constant lean needs a constant motor torque (the ball accelerates
//! at about 8.6 m/s^2 per rad, and a = alpha theta_dd needs tau = alpha m_b g L / (alpha + beta) per rad,
//! about 86 N m/rad for the default robot; leaning against the chair needs r m_b g L / h_f, about
//! 82 N m/rad). With the notes' Kp = 250 N m/m (200 N m/rad at L = 0.8 m) alone, the lean would settle at
//! 200 / (200 - 86) = 1.76 times the command and the notes' Ki = 10 would take about 15 s to remove the
//! error. The feedforward makes the steady state exact in the model; the integrator removes the rest.
//!
//! Gains (defaults), chosen on the linearised discrete closed loop (plant RK4 1 kHz, controller 500 Hz;
//! test `closed_loop_linearisation_is_stable`): Kp 250 N m/m (notes), Kd 45 N m s/m (notes: 10 rings,
//! 60 damps the lean poles but slows the lean response; 45 gives lean poles about -3.4 +- 2.7j),
//! Ki 60 N m/(m s) (the notes' 10 leaves a 14 s integrator mode, -0.07 1/s; 60 gives -0.45 1/s),
//! outer PD 0.08 rad/m and 0.12 rad/(m/s): the ball position responds to lean through a right-half-plane
//! zero at about 3 rad/s, so the outer loop must stay well below it (0.15 / 0.25 was unstable,
//! Kd_pos above about 0.19 destabilises a 6 rad/s mode). Drive friction on theta is compensated from
//! theta_dot = v_ball / r - phi_dot: uncompensated, it is negative ball-velocity feedback and, with the
//! Coulomb term's slope at rest, made the standing loop unstable (poles +1.8, +0.35 1/s).
//!
//! Frames: measurements are world-plane leans and world-frame ball motion (what the sim publishes); lean
//! commands are in the body frame {B} (x forward along the body heading), rotated by the measured yaw;
//! output ball torques are per world plane. Hand positions are in {B} relative to the shoulder centre.

// Per-axis / per-arm index loops mirror the equations (x, y, z components) more clearly than
// iterator chains.
#![allow(clippy::needless_range_loop)]

pub mod node;

use std::fmt;

use serde::{Deserialize, Serialize};

/// Why the balancer refused an input or a config.
#[derive(Debug, Clone, PartialEq)]
pub enum BalancerError {
    /// An input value was NaN or infinite.
    NonFinite { field: &'static str },
    /// A config value is out of range.
    InvalidConfig {
        name: &'static str,
        value: f64,
        reason: &'static str,
    },
    /// The time step is not in (0, max_dt_s].
    InvalidDt { dt_s: f64, max_s: f64 },
}

impl fmt::Display for BalancerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BalancerError::NonFinite { field } => write!(f, "non-finite balancer input: {field}"),
            BalancerError::InvalidConfig {
                name,
                value,
                reason,
            } => write!(f, "invalid balancer config {name} = {value}: {reason}"),
            BalancerError::InvalidDt { dt_s, max_s } => {
                write!(
                    f,
                    "invalid balancer time step {dt_s} s (must be in (0, {max_s}])"
                )
            }
        }
    }
}

impl std::error::Error for BalancerError {}

/// The controller's model of the lumped body + arms CoM (same construction as the simulator's, but its
/// own values: the controller only knows nominal numbers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ComModelConfig {
    pub body_mass_without_arms_kg: f64,
    pub arm_mass_kg: f64,
    /// Lumped CoM height above the ball centre with the arms hanging (*estimate*).
    pub body_com_height_m: f64,
    pub shoulder_lateral_m: f64,
    /// Arm CoM position along shoulder→hand (*estimate*).
    pub arm_com_fraction: f64,
    /// Arm CoM below the shoulder in the hanging pose (*estimate*).
    pub arm_nominal_com_below_shoulder_m: f64,
}

impl Default for ComModelConfig {
    fn default() -> Self {
        Self {
            body_mass_without_arms_kg: 64.86,
            arm_mass_kg: 12.9,
            body_com_height_m: 0.80,
            shoulder_lateral_m: 0.123,
            arm_com_fraction: 0.5,
            arm_nominal_com_below_shoulder_m: 0.30,
        }
    }
}

/// Gains and limits. Defaults are the notes' inner PID (Kp 250, Ki 10) with Kd and the outer PD tuned
/// on the linearised closed loop (see the crate docs and tests).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BalancerConfig {
    /// Inner PID proportional gain on the CoM offset error.
    pub com_kp_nm_per_m: f64,
    /// Inner PID integral gain.
    pub com_ki_nm_per_ms: f64,
    /// Inner PID derivative gain (on the measured CoM offset rate).
    pub com_kd_nms_per_m: f64,
    /// Weight c [forward, lateral] (body axes) of the desired lean's rate in the derivative term
    /// (2-DOF PID): the derivative acts on c x setpoint rate - measured rate. 0 is derivative on
    /// the measurement alone (no kick, but the lean lags a moving command: poles -3.4 +- 2.7j and
    /// no zero); with c > 0 a commanded lean trajectory is followed sooner. Only a commanded lean's
    /// rate enters (the standing PD's lean moves with the ball, and its loop was designed without
    /// it).
    pub com_setpoint_rate_weight: [f64; 2],
    /// Time constant of the low-pass on that rate: the command arrives at the pusher's 100 Hz and
    /// is rate limited here, so its raw rate comes in bursts.
    pub com_setpoint_rate_filter_s: f64,
    /// Limit of the integral term's torque.
    pub com_integral_limit_nm: f64,

    /// Torque per rad of desired lean that holds that lean in steady state (0 = pure PID).
    pub lean_feedforward_nm_per_rad: f64,
    /// Ball radius, to get the motor rate theta_dot = v_ball / r - phi_dot for friction compensation.
    /// From the nominal `[robot]` table, not a key of this one.
    #[serde(skip)]
    pub ball_radius_m: f64,
    /// Compensated viscous drive friction (*estimate*, the controller's model of the drive).
    pub friction_comp_viscous_nms_per_rad: f64,
    /// Compensated Coulomb drive friction (*estimate*).
    pub friction_comp_coulomb_nm: f64,
    /// Smoothing rate of the compensated Coulomb term, tanh(theta_dot / this).
    pub friction_comp_smoothing_radps: f64,
    /// Outer PD: desired lean per metre of ball position error (standing).
    pub pos_kp_rad_per_m: f64,
    /// Outer PD: desired lean per m/s of ball velocity (standing).
    pub pos_kd_rad_per_mps: f64,
    /// Learning rate of the CoM lean bias, rad per (m s) of ball position error while standing
    /// (0: off). The CoM model is an estimate (arm CoM, body CoM height): a whole-robot CoM a
    /// centimetre off its model needs a lean the model does not know of, which the PD alone
    /// holds only with the ball standing off its hold point (1 cm at L 0.8 m: ~15 cm at kp 0.08).
    /// Integrating the ball's offset learns that bias, as a lean added to every desired lean
    /// (commanded ones too), kept in body axes because the error rides with the body. Stable for
    /// g ki < g^2 kp kd (Routh on x''' + g kd x'' + g kp x' + g ki x = 0): ki < 0.09 at the gains
    /// here; 0.03 puts its pole near 0.4 /s, well below the PD's 0.9 rad/s.
    pub com_bias_learning_rad_per_ms: f64,
    /// Limit of the learnt CoM lean bias per body axis, rad.
    pub com_bias_limit_rad: f64,
    /// Ball offsets below this teach the bias nothing, m: holding the chair, the arms hold the
    /// ball a few mm off its hold point, and learning from that would lean into the chair
    /// without end.
    pub com_bias_deadband_m: f64,
    /// Take the bias from the first state with the whole CoM model if the robot is at rest then
    /// (ball below 5 cm/s, lean rate below 1.7 deg/s: the few ms before the arm state arrives
    /// may have set it moving slightly): a robot placed standing still is balanced, its true CoM over the
    /// ball, so what the model calls its CoM lean is the model's error (a balance-point
    /// calibration at start-up). The node turns it off for a restarted instance.
    pub com_bias_calibrate_at_start: bool,
    /// Cut-off of the first-order low-pass on the ball velocity used by the outer PD.
    pub ball_vel_filter_hz: f64,
    /// Desired-lean limit of the outer PD while standing.
    pub standing_lean_limit_rad: f64,
    /// Limit of a commanded CoM lean.
    pub command_lean_limit_rad: f64,
    /// Rate limit of the desired lean while following commands.
    pub lean_command_rate_limit_radps: f64,
    /// Rate at which the desired lean returns to the standing PD after the command goes stale.
    pub upright_return_rate_radps: f64,
    /// Ball torque limit per plane.
    pub torque_limit_nm: f64,
    /// Yaw PD (see the crate docs for why it is stiff): about 10x the arms' yaw couple, so the
    /// body holds its yaw relative to the chair; kd gives damping ratio about 0.8 on the body's
    /// 2.2 kg m^2 plus the arms' couple.
    pub yaw_kp_nm_per_rad: f64,
    pub yaw_kd_nms_per_rad: f64,
    pub yaw_torque_limit_nm: f64,
    /// Balance on the whole-robot CoM lean (true) or on the body lean (false).
    pub compensate_arm_com: bool,
    /// From the nominal `[robot]` table (the one description every service reads).
    #[serde(skip)]
    pub com_model: ComModelConfig,
    /// Largest accepted time step (guards against a stalled clock).
    pub max_dt_s: f64,
}

impl Default for BalancerConfig {
    fn default() -> Self {
        Self {
            com_kp_nm_per_m: 250.0,
            com_ki_nm_per_ms: 60.0,
            com_kd_nms_per_m: 45.0,
            com_setpoint_rate_weight: [0.0, 0.0],
            com_setpoint_rate_filter_s: 0.05,
            com_integral_limit_nm: 20.0,
            lean_feedforward_nm_per_rad: 86.0,
            ball_radius_m: 0.1058,
            friction_comp_viscous_nms_per_rad: 0.5,
            friction_comp_coulomb_nm: 0.5,
            friction_comp_smoothing_radps: 0.1,
            pos_kp_rad_per_m: 0.08,
            pos_kd_rad_per_mps: 0.12,
            com_bias_learning_rad_per_ms: 0.03,
            com_bias_limit_rad: 3.0_f64.to_radians(),
            com_bias_deadband_m: 0.02,
            com_bias_calibrate_at_start: true,
            ball_vel_filter_hz: 5.0,
            standing_lean_limit_rad: 5.5_f64.to_radians(),
            command_lean_limit_rad: 10.0_f64.to_radians(),
            lean_command_rate_limit_radps: 1.0,
            upright_return_rate_radps: 3.0_f64.to_radians(),
            torque_limit_nm: 100.0,
            yaw_kp_nm_per_rad: 400.0,
            yaw_kd_nms_per_rad: 45.0,
            yaw_torque_limit_nm: 20.0,
            compensate_arm_com: true,
            com_model: ComModelConfig::default(),
            max_dt_s: 0.05,
        }
    }
}

impl BalancerConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), BalancerError> {
        for (name, value) in self.non_negative_values() {
            if !(value.is_finite() && value >= 0.0) {
                return Err(BalancerError::InvalidConfig {
                    name,
                    value,
                    reason: "must be finite and >= 0",
                });
            }
        }
        for (name, value) in self.positive_values() {
            if !(value.is_finite() && value > 0.0) {
                return Err(BalancerError::InvalidConfig {
                    name,
                    value,
                    reason: "must be finite and > 0",
                });
            }
        }
        for c in self.com_setpoint_rate_weight {
            if !(0.0..=1.0).contains(&c) {
                return Err(BalancerError::InvalidConfig {
                    name: "com_setpoint_rate_weight",
                    value: c,
                    reason: "must be in [0, 1]",
                });
            }
        }
        if self.command_lean_limit_rad > 20.0_f64.to_radians() {
            return Err(BalancerError::InvalidConfig {
                name: "command_lean_limit_rad",
                value: self.command_lean_limit_rad,
                reason: "must stay below the 20 deg fall limit",
            });
        }
        if !(0.0..=1.0).contains(&self.com_model.arm_com_fraction) {
            return Err(BalancerError::InvalidConfig {
                name: "arm_com_fraction",
                value: self.com_model.arm_com_fraction,
                reason: "must be in [0, 1]",
            });
        }
        Ok(())
    }

    /// The values that must be finite and >= 0, with their names.
    fn non_negative_values(&self) -> [(&'static str, f64); 18] {
        [
            ("com_kp_nm_per_m", self.com_kp_nm_per_m),
            (
                "com_setpoint_rate_filter_s",
                self.com_setpoint_rate_filter_s,
            ),
            ("com_ki_nm_per_ms", self.com_ki_nm_per_ms),
            ("com_kd_nms_per_m", self.com_kd_nms_per_m),
            ("com_integral_limit_nm", self.com_integral_limit_nm),
            (
                "lean_feedforward_nm_per_rad",
                self.lean_feedforward_nm_per_rad,
            ),
            (
                "friction_comp_viscous_nms_per_rad",
                self.friction_comp_viscous_nms_per_rad,
            ),
            ("friction_comp_coulomb_nm", self.friction_comp_coulomb_nm),
            ("pos_kp_rad_per_m", self.pos_kp_rad_per_m),
            ("pos_kd_rad_per_mps", self.pos_kd_rad_per_mps),
            (
                "com_bias_learning_rad_per_ms",
                self.com_bias_learning_rad_per_ms,
            ),
            ("com_bias_limit_rad", self.com_bias_limit_rad),
            ("com_bias_deadband_m", self.com_bias_deadband_m),
            ("yaw_kp_nm_per_rad", self.yaw_kp_nm_per_rad),
            ("yaw_kd_nms_per_rad", self.yaw_kd_nms_per_rad),
            ("arm_mass_kg", self.com_model.arm_mass_kg),
            ("shoulder_lateral_m", self.com_model.shoulder_lateral_m),
            (
                "arm_nominal_com_below_shoulder_m",
                self.com_model.arm_nominal_com_below_shoulder_m,
            ),
        ]
    }

    /// The values that must be finite and > 0, with their names.
    fn positive_values(&self) -> [(&'static str, f64); 12] {
        [
            ("ball_vel_filter_hz", self.ball_vel_filter_hz),
            ("ball_radius_m", self.ball_radius_m),
            (
                "friction_comp_smoothing_radps",
                self.friction_comp_smoothing_radps,
            ),
            ("standing_lean_limit_rad", self.standing_lean_limit_rad),
            ("command_lean_limit_rad", self.command_lean_limit_rad),
            (
                "lean_command_rate_limit_radps",
                self.lean_command_rate_limit_radps,
            ),
            ("upright_return_rate_radps", self.upright_return_rate_radps),
            ("torque_limit_nm", self.torque_limit_nm),
            ("yaw_torque_limit_nm", self.yaw_torque_limit_nm),
            (
                "body_mass_without_arms_kg",
                self.com_model.body_mass_without_arms_kg,
            ),
            ("body_com_height_m", self.com_model.body_com_height_m),
            ("max_dt_s", self.max_dt_s),
        ]
    }
}

/// Measured robot state (the sim's `BallbotMeasurement` plus the hand positions).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BalancerInput {
    /// Body lean per world plane.
    pub lean_x_rad: f64,
    pub lean_y_rad: f64,
    pub lean_rate_x_radps: f64,
    pub lean_rate_y_radps: f64,
    /// Ball position and velocity, world frame.
    pub ball_pos_x_m: f64,
    pub ball_pos_y_m: f64,
    pub ball_vel_x_mps: f64,
    pub ball_vel_y_mps: f64,
    pub yaw_rad: f64,
    pub yaw_rate_radps: f64,
    /// Hand positions relative to the shoulder centre in {B}, `[left, right]`; `None` = arms hanging.
    pub hand_pos_body_m: Option<[[f64; 3]; 2]>,
}

/// A commanded whole-robot CoM lean in the body frame {B}.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LeanCommand {
    /// CoM lean towards the body's +x (forward).
    pub com_lean_x_rad: f64,
    /// CoM lean towards the body's +y (left).
    pub com_lean_y_rad: f64,
}

/// Commands for one step. `lean: None` means no command or a stale one: stand still upright.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BalancerCommand {
    pub lean: Option<LeanCommand>,
    /// Yaw setpoint; `None` holds the yaw latched when the setpoint was last lost (at zero rate).
    pub yaw_setpoint_rad: Option<f64>,
    /// Yaw-rate setpoint (feedforward of the yaw PD's derivative term); used only together with
    /// `yaw_setpoint_rad` (ignored, i.e. zero, when that is `None`).
    #[serde(default)]
    pub yaw_rate_setpoint_radps: f64,
}

/// What the desired lean follows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum BalancerMode {
    /// Outer PD holding the ball position (no fresh lean command).
    #[default]
    Standing,
    /// Tracking a lean command.
    Commanded,
}

/// Output of one step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BalancerOutput {
    pub ball_torque_x_nm: f64,
    pub ball_torque_y_nm: f64,
    pub yaw_torque_nm: f64,
    /// Estimated whole-robot CoM lean per world plane.
    pub com_lean_x_rad: f64,
    pub com_lean_y_rad: f64,
    /// Desired CoM lean per world plane.
    pub com_lean_des_x_rad: f64,
    pub com_lean_des_y_rad: f64,
    pub mode: BalancerMode,
    /// A torque hit its limit this step.
    pub saturated: bool,
}

/// Controller state: everything a hot-swapped successor needs to continue seamlessly.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BalancerState {
    pub initialized: bool,
    pub mode: BalancerMode,
    /// Desired CoM lean per world plane (after rate limits).
    pub com_lean_des_world_rad: [f64; 2],
    /// Offset that fades out after a command goes stale, so the desired lean is continuous.
    pub upright_blend_world_rad: [f64; 2],
    /// Integral of the CoM offset error.
    pub integral_world_ms: [f64; 2],
    /// Ball position held while standing.
    pub hold_ball_pos_world_m: [f64; 2],
    /// Yaw held when no setpoint is given.
    pub hold_yaw_rad: f64,
    /// Low-passed ball velocity for the outer PD.
    pub ball_vel_filtered_world_mps: [f64; 2],
    /// Learnt CoM lean bias, body axes (see `com_bias_learning_rad_per_ms`).
    #[serde(default)]
    pub com_bias_body_rad: [f64; 2],
    /// The start-up calibration has been done (or found the robot moving and skipped).
    #[serde(default)]
    pub com_bias_calibrated: bool,
    /// Low-passed rate of a commanded desired lean (zero without a command).
    #[serde(default)]
    pub com_lean_des_rate_world_radps: [f64; 2],
}

/// Ball speed below which an offset from the hold point teaches the CoM lean bias, m/s. The
/// creep a 1 cm CoM error causes under the PD stays below 2 cm/s.
const BIAS_LEARNING_MAX_SPEED_MPS: f64 = 0.03;

/// Rotates a horizontal vector by `yaw` (body axes to world axes).
fn rotate_z(yaw: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

fn step_towards(current: f64, target: f64, max_step: f64) -> f64 {
    current + (target - current).clamp(-max_step, max_step)
}

/// Whole-robot CoM offset from the ball centre, body-fixed axes: (x_c, y_c, z_c).
///
/// Hand positions in {B} (heading frame, not tilted) are first un-tilted by the lean (world-plane leans,
/// exact for a lean in one plane), matching the simulator's construction.
pub fn com_offset_body_m(
    model: &ComModelConfig,
    hands_body_m: &[[f64; 3]; 2],
    lean_world_rad: [f64; 2],
    yaw_rad: f64,
) -> [f64; 3] {
    let m_b = model.body_mass_without_arms_kg + 2.0 * model.arm_mass_kg;
    let w = model.arm_mass_kg / m_b;
    let f = model.arm_com_fraction;
    let (sx, cx) = lean_world_rad[0].sin_cos();
    let (sy, cy) = lean_world_rad[1].sin_cos();
    let mut d = [0.0; 3];
    for (i, hand) in hands_body_m.iter().enumerate() {
        // {B} → world axes, un-tilt in the world planes, back to body axes.
        let [xw, yw] = rotate_z(yaw_rad, [hand[0], hand[1]]);
        let z = hand[2];
        let aw = xw * cx - z * sx;
        let bw = yw * cy - z * sy;
        let h = xw * sx + yw * sy + z * cx * cy;
        let [a, b] = rotate_z(-yaw_rad, [aw, bw]);
        let shoulder_y = if i == 0 {
            model.shoulder_lateral_m
        } else {
            -model.shoulder_lateral_m
        };
        let com = [f * a, shoulder_y + f * (b - shoulder_y), f * h];
        let nominal = [0.0, shoulder_y, -model.arm_nominal_com_below_shoulder_m];
        for k in 0..3 {
            d[k] += w * (com[k] - nominal[k]);
        }
    }
    [d[0], d[1], model.body_com_height_m + d[2]]
}

/// The balancing controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Balancer {
    config: BalancerConfig,
    state: BalancerState,
}

impl Balancer {
    /// New controller; it initialises (latches hold point and yaw) on its first step.
    pub fn new(config: BalancerConfig) -> Result<Self, BalancerError> {
        config.validate()?;
        Ok(Self {
            config,
            state: BalancerState::default(),
        })
    }

    /// Continues from a predecessor's state (hot-swap).
    pub fn with_state(config: BalancerConfig, state: BalancerState) -> Result<Self, BalancerError> {
        let mut b = Self::new(config)?;
        let all = [
            state.com_lean_des_world_rad[0],
            state.com_lean_des_world_rad[1],
            state.upright_blend_world_rad[0],
            state.upright_blend_world_rad[1],
            state.integral_world_ms[0],
            state.integral_world_ms[1],
            state.hold_ball_pos_world_m[0],
            state.hold_ball_pos_world_m[1],
            state.hold_yaw_rad,
            state.ball_vel_filtered_world_mps[0],
            state.ball_vel_filtered_world_mps[1],
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(BalancerError::NonFinite {
                field: "handed-over state",
            });
        }
        b.state = state;
        Ok(b)
    }

    pub fn config(&self) -> &BalancerConfig {
        &self.config
    }

    /// The state to hand over on hot-swap.
    pub fn state(&self) -> &BalancerState {
        &self.state
    }

    /// Replaces the gains (parameter hot-swap) keeping the state.
    pub fn set_config(&mut self, config: BalancerConfig) -> Result<(), BalancerError> {
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// One control step of length `dt_s`: ball-velocity filter, CoM estimate, outer PD (the
    /// desired lean), CoM lean bias, inner PID on the CoM offset, yaw PD.
    pub fn step(
        &mut self,
        input: &BalancerInput,
        command: &BalancerCommand,
        dt_s: f64,
    ) -> Result<BalancerOutput, BalancerError> {
        validate_input(input, command)?;
        if !(dt_s > 0.0 && dt_s <= self.config.max_dt_s) {
            return Err(BalancerError::InvalidDt {
                dt_s,
                max_s: self.config.max_dt_s,
            });
        }
        let cfg = &self.config;
        let st = &mut self.state;
        let m = PlaneMeasurement::of(input);
        if !st.initialized {
            st.initialize(&m);
        }
        st.filter_ball_velocity(cfg, m.ball_vel, dt_s);
        let com = ComEstimate::of(cfg, input, &m);
        st.track_desired_lean(cfg, command, &m, dt_s);
        let bias_world = st.learn_com_bias(cfg, input, &m, &com, dt_s);
        let (torque, ball_saturated) = st.inner_pid(cfg, &m, &com, bias_world, dt_s);
        let (yaw_torque, yaw_saturated) = st.yaw_pd(cfg, command, input);
        let saturated = ball_saturated | yaw_saturated;

        Ok(BalancerOutput {
            ball_torque_x_nm: torque[0],
            ball_torque_y_nm: torque[1],
            yaw_torque_nm: yaw_torque,
            com_lean_x_rad: com.lean_rad[0],
            com_lean_y_rad: com.lean_rad[1],
            com_lean_des_x_rad: st.com_lean_des_world_rad[0],
            com_lean_des_y_rad: st.com_lean_des_world_rad[1],
            mode: st.mode,
            saturated,
        })
    }
}

/// One step's measurements per world plane.
#[derive(Debug, Clone, Copy)]
struct PlaneMeasurement {
    ball_pos: [f64; 2],
    ball_vel: [f64; 2],
    lean: [f64; 2],
    lean_rate: [f64; 2],
    yaw_rad: f64,
}

impl PlaneMeasurement {
    fn of(input: &BalancerInput) -> Self {
        Self {
            ball_pos: [input.ball_pos_x_m, input.ball_pos_y_m],
            ball_vel: [input.ball_vel_x_mps, input.ball_vel_y_mps],
            lean: [input.lean_x_rad, input.lean_y_rad],
            lean_rate: [input.lean_rate_x_radps, input.lean_rate_y_radps],
            yaw_rad: input.yaw_rad,
        }
    }
}

/// The whole robot's CoM as the controller estimates it, per world plane.
#[derive(Debug, Clone, Copy)]
struct ComEstimate {
    /// Its lean from the ball centre [rad].
    lean_rad: [f64; 2],
    /// Its distance from the ball centre in that plane [m].
    len_m: [f64; 2],
}

impl ComEstimate {
    /// From the body lean and (when compensated) the arms' CoM shift.
    fn of(cfg: &BalancerConfig, input: &BalancerInput, m: &PlaneMeasurement) -> Self {
        let lean = m.lean;
        let com = match (cfg.compensate_arm_com, input.hand_pos_body_m) {
            (true, Some(h)) => com_offset_body_m(&cfg.com_model, &h, lean, m.yaw_rad),
            _ => [0.0, 0.0, cfg.com_model.body_com_height_m],
        };
        let com_h_world = rotate_z(m.yaw_rad, [com[0], com[1]]);
        Self {
            lean_rad: [
                lean[0] + com_h_world[0].atan2(com[2]),
                lean[1] + com_h_world[1].atan2(com[2]),
            ],
            len_m: [com_h_world[0].hypot(com[2]), com_h_world[1].hypot(com[2])],
        }
    }
}

/// The standing outer PD: the lean that brings the ball back to the hold point, in plane `k`.
fn standing_pd(cfg: &BalancerConfig, st: &BalancerState, ball_pos: [f64; 2], k: usize) -> f64 {
    (-cfg.pos_kp_rad_per_m * (ball_pos[k] - st.hold_ball_pos_world_m[k])
        - cfg.pos_kd_rad_per_mps * st.ball_vel_filtered_world_mps[k])
        .clamp(-cfg.standing_lean_limit_rad, cfg.standing_lean_limit_rad)
}

impl BalancerState {
    /// First step: latch the hold point and yaw, start at rest.
    fn initialize(&mut self, m: &PlaneMeasurement) {
        self.initialized = true;
        self.mode = BalancerMode::Standing;
        self.hold_ball_pos_world_m = m.ball_pos;
        self.hold_yaw_rad = m.yaw_rad;
        self.ball_vel_filtered_world_mps = m.ball_vel;
        self.com_lean_des_world_rad = [0.0; 2];
        self.upright_blend_world_rad = [0.0; 2];
        self.integral_world_ms = [0.0; 2];
        self.com_lean_des_rate_world_radps = [0.0; 2];
    }

    /// Ball velocity low-pass (exact discretisation of a first-order lag).
    fn filter_ball_velocity(&mut self, cfg: &BalancerConfig, ball_vel: [f64; 2], dt_s: f64) {
        let a = 1.0 - (-std::f64::consts::TAU * cfg.ball_vel_filter_hz * dt_s).exp();
        for k in 0..2 {
            self.ball_vel_filtered_world_mps[k] +=
                a * (ball_vel[k] - self.ball_vel_filtered_world_mps[k]);
        }
    }

    /// Desired lean: the command's, rate limited; without one, the standing PD plus a blend that
    /// fades from the last commanded lean.
    fn track_desired_lean(
        &mut self,
        cfg: &BalancerConfig,
        command: &BalancerCommand,
        m: &PlaneMeasurement,
        dt_s: f64,
    ) {
        match command.lean {
            Some(cmd) => {
                let lim = cfg.command_lean_limit_rad;
                let target = rotate_z(
                    m.yaw_rad,
                    [
                        cmd.com_lean_x_rad.clamp(-lim, lim),
                        cmd.com_lean_y_rad.clamp(-lim, lim),
                    ],
                );
                self.mode = BalancerMode::Commanded;
                self.upright_blend_world_rad = [0.0; 2];
                let max_step = cfg.lean_command_rate_limit_radps * dt_s;
                for (k, t) in target.iter().enumerate() {
                    let previous = self.com_lean_des_world_rad[k];
                    self.com_lean_des_world_rad[k] =
                        step_towards(previous, t.clamp(-lim, lim), max_step);
                    let raw_rate = (self.com_lean_des_world_rad[k] - previous) / dt_s;
                    self.filter_setpoint_rate(cfg, k, raw_rate, dt_s);
                }
            }
            None => {
                if self.mode == BalancerMode::Commanded {
                    // Command lost: hold where we are and fade from the last desired lean.
                    self.mode = BalancerMode::Standing;
                    self.hold_ball_pos_world_m = m.ball_pos;
                    for k in 0..2 {
                        self.upright_blend_world_rad[k] =
                            self.com_lean_des_world_rad[k] - standing_pd(cfg, self, m.ball_pos, k);
                    }
                }
                let max_step = cfg.upright_return_rate_radps * dt_s;
                for k in 0..2 {
                    self.filter_setpoint_rate(cfg, k, 0.0, dt_s);
                    self.upright_blend_world_rad[k] =
                        step_towards(self.upright_blend_world_rad[k], 0.0, max_step);
                    self.com_lean_des_world_rad[k] =
                        standing_pd(cfg, self, m.ball_pos, k) + self.upright_blend_world_rad[k];
                }
            }
        }
    }

    /// The desired lean's rate through its low-pass (exact first-order step).
    fn filter_setpoint_rate(&mut self, cfg: &BalancerConfig, k: usize, raw: f64, dt_s: f64) {
        let tau = cfg.com_setpoint_rate_filter_s;
        let r = &mut self.com_lean_des_rate_world_radps[k];
        *r = if tau > 0.0 {
            *r + (raw - *r) * (1.0 - (-dt_s / tau).exp())
        } else {
            raw
        };
    }

    /// CoM lean bias: learnt while standing at the hold point's PD (not while a command or the
    /// fade after one moves the ball on purpose). Returns it in world axes.
    fn learn_com_bias(
        &mut self,
        cfg: &BalancerConfig,
        input: &BalancerInput,
        m: &PlaneMeasurement,
        com: &ComEstimate,
        dt_s: f64,
    ) -> [f64; 2] {
        // The first state with the whole CoM model (hand positions in) calibrates, or nothing.
        let model_complete = !cfg.compensate_arm_com || input.hand_pos_body_m.is_some();
        if cfg.com_bias_calibrate_at_start && !self.com_bias_calibrated && model_complete {
            self.com_bias_calibrated = true;
            let at_rest = m.ball_vel.iter().all(|v| v.abs() < 0.05)
                && m.lean_rate.iter().all(|r| r.abs() < 0.03);
            if at_rest {
                let lim = cfg.com_bias_limit_rad;
                let body = rotate_z(-m.yaw_rad, com.lean_rad);
                self.com_bias_body_rad = [body[0].clamp(-lim, lim), body[1].clamp(-lim, lim)];
            }
        }
        let mut bias_world = rotate_z(m.yaw_rad, self.com_bias_body_rad);
        // Only while the ball creeps: a CoM error shows as a slow creep off the hold point, a
        // ball rolling faster is the PD's transient (after a push, a stale command), which would
        // wind the bias up.
        let creeping = self
            .ball_vel_filtered_world_mps
            .iter()
            .all(|v| v.abs() < BIAS_LEARNING_MAX_SPEED_MPS);
        if self.mode == BalancerMode::Standing
            && self.upright_blend_world_rad == [0.0; 2]
            && creeping
            && cfg.com_bias_learning_rad_per_ms > 0.0
        {
            for (k, b) in bias_world.iter_mut().enumerate() {
                let e = m.ball_pos[k] - self.hold_ball_pos_world_m[k];
                let e = e.signum() * (e.abs() - cfg.com_bias_deadband_m).max(0.0);
                *b -= cfg.com_bias_learning_rad_per_ms * e * dt_s;
            }
            let body = rotate_z(-m.yaw_rad, bias_world);
            let lim = cfg.com_bias_limit_rad;
            self.com_bias_body_rad = [body[0].clamp(-lim, lim), body[1].clamp(-lim, lim)];
            bias_world = rotate_z(m.yaw_rad, self.com_bias_body_rad);
        }
        bias_world
    }

    /// Inner PID on the CoM offset: the ball torques per world plane and whether one saturated.
    fn inner_pid(
        &mut self,
        cfg: &BalancerConfig,
        m: &PlaneMeasurement,
        com: &ComEstimate,
        bias_world: [f64; 2],
        dt_s: f64,
    ) -> ([f64; 2], bool) {
        let mut torque = [0.0; 2];
        let mut saturated = false;
        let rate_body = rotate_z(-m.yaw_rad, self.com_lean_des_rate_world_radps);
        let c = cfg.com_setpoint_rate_weight;
        let setpoint_rate_world = rotate_z(m.yaw_rad, [c[0] * rate_body[0], c[1] * rate_body[1]]);
        for k in 0..2 {
            let des = self.com_lean_des_world_rad[k] + bias_world[k];
            let e = com.len_m[k] * (com.lean_rad[k].sin() - des.sin());
            // Measured part first, in the order it always had: with c = 0 the step is
            // bit-identical to the derivative on the measurement alone.
            let e_rate = com.len_m[k] * com.lean_rad[k].cos() * m.lean_rate[k]
                - com.len_m[k] * des.cos() * setpoint_rate_world[k];
            // Drive friction acts on the motor angle; cancel the modelled part so that it does not act
            // as negative ball-velocity feedback (which destabilises the slow position mode).
            let motor_rate = m.ball_vel[k] / cfg.ball_radius_m - m.lean_rate[k];
            let friction_comp = cfg.friction_comp_viscous_nms_per_rad * motor_rate
                + cfg.friction_comp_coulomb_nm
                    * (motor_rate / cfg.friction_comp_smoothing_radps).tanh();
            let unsat = friction_comp
                + cfg.com_kp_nm_per_m * e
                + cfg.com_ki_nm_per_ms * self.integral_world_ms[k]
                + cfg.com_kd_nms_per_m * e_rate
                // The torque that holds a lean: the commanded one; the bias is the model's
                // error, not a lean of the true CoM.
                + cfg.lean_feedforward_nm_per_rad * self.com_lean_des_world_rad[k].sin();
            let lim = cfg.torque_limit_nm;
            torque[k] = unsat.clamp(-lim, lim);
            let sat = unsat.abs() > lim;
            saturated |= sat;
            // Conditional integration: do not wind up into the limit.
            if !sat || unsat.signum() != e.signum() {
                self.integral_world_ms[k] += e * dt_s;
            }
            if cfg.com_ki_nm_per_ms > 0.0 {
                let i_lim = cfg.com_integral_limit_nm / cfg.com_ki_nm_per_ms;
                self.integral_world_ms[k] = self.integral_world_ms[k].clamp(-i_lim, i_lim);
            } else {
                self.integral_world_ms[k] = 0.0;
            }
        }
        (torque, saturated)
    }

    /// Yaw PD on the setpoint (held when none is given): the yaw torque and whether it saturated.
    fn yaw_pd(
        &mut self,
        cfg: &BalancerConfig,
        command: &BalancerCommand,
        input: &BalancerInput,
    ) -> (f64, bool) {
        let (yaw_sp, yaw_rate_sp) = match command.yaw_setpoint_rad {
            Some(y) => {
                self.hold_yaw_rad = y;
                (y, command.yaw_rate_setpoint_radps)
            }
            None => (self.hold_yaw_rad, 0.0),
        };
        let yaw_err = wrap_angle(yaw_sp - input.yaw_rad);
        let yaw_unsat = cfg.yaw_kp_nm_per_rad * yaw_err
            + cfg.yaw_kd_nms_per_rad * (yaw_rate_sp - input.yaw_rate_radps);
        let yaw_torque = yaw_unsat.clamp(-cfg.yaw_torque_limit_nm, cfg.yaw_torque_limit_nm);
        (yaw_torque, yaw_unsat.abs() > cfg.yaw_torque_limit_nm)
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let mut w = a.rem_euclid(tau);
    if w > std::f64::consts::PI {
        w -= tau;
    }
    w
}

fn validate_input(input: &BalancerInput, command: &BalancerCommand) -> Result<(), BalancerError> {
    let fields = [
        ("lean_x_rad", input.lean_x_rad),
        ("lean_y_rad", input.lean_y_rad),
        ("lean_rate_x_radps", input.lean_rate_x_radps),
        ("lean_rate_y_radps", input.lean_rate_y_radps),
        ("ball_pos_x_m", input.ball_pos_x_m),
        ("ball_pos_y_m", input.ball_pos_y_m),
        ("ball_vel_x_mps", input.ball_vel_x_mps),
        ("ball_vel_y_mps", input.ball_vel_y_mps),
        ("yaw_rad", input.yaw_rad),
        ("yaw_rate_radps", input.yaw_rate_radps),
    ];
    for (field, v) in fields {
        if !v.is_finite() {
            return Err(BalancerError::NonFinite { field });
        }
    }
    if let Some(h) = input.hand_pos_body_m
        && h.iter().flatten().any(|v| !v.is_finite())
    {
        return Err(BalancerError::NonFinite {
            field: "hand_pos_body_m",
        });
    }
    if let Some(c) = command.lean
        && !(c.com_lean_x_rad.is_finite() && c.com_lean_y_rad.is_finite())
    {
        return Err(BalancerError::NonFinite {
            field: "lean command",
        });
    }
    if let Some(y) = command.yaw_setpoint_rad
        && !y.is_finite()
    {
        return Err(BalancerError::NonFinite {
            field: "yaw_setpoint_rad",
        });
    }
    if !command.yaw_rate_setpoint_radps.is_finite() {
        return Err(BalancerError::NonFinite {
            field: "yaw_rate_setpoint_radps",
        });
    }
    Ok(())
}
