//! `pusher` node (100 Hz): wires [`crate::Pusher`] to the pipeline.
//!
//! Reads the velocity command (teleop or planner), the EKF's live parameter estimate, the chair
//! odometry and the supervisor's safety command; publishes the CoM lean command (with the body yaw
//! setpoint), the end-effector targets and a status message. It never reads a truth topic.
//!
//! Safety: a missing, stale (older than `reference.command_timeout_s`), out-of-range or NaN command,
//! and a safety stop, all take the same path: the controller's reference ramps to rest at the
//! configured deceleration, so the chair is brought to rest smoothly and held there.
//!
//! Parameters: the controller uses the EKF's estimate fused, parameter by parameter, with a
//! configured prior by inverse-variance weighting. Why: the paper's initial estimate has
//! sigma_v = 0.001 N s/m, and the quasi-static law f = C qd + N then asks for no force at all, so a
//! chair at rest would never move and the EKF would never be excited. As the EKF's covariance
//! shrinks its estimate takes over; with a stale or absent estimate the last one (or the prior) is
//! kept, since the chair's parameters change slowly.
//!
//! Conventions (see the crate docs and the sim/balancer docs): R_WB = R_z(beta), so the body yaw in
//! {I} that makes the steering angle beta is the chair heading + beta; the lean command is the
//! whole-robot CoM lean in {B} [forward, left].

// Messages are built from their zeroed Default (header included) and filled field by field.
#![allow(clippy::field_reassign_with_default)]

use crate::{PushMode, Pusher, PusherConfig, PusherInput, PusherOutput};
use clap::Parser;
use nodekit::{NodeArgs, Ports, Throttle};
use runtime::pubsub::Freshness;
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
use serde::{Deserialize, Serialize};
use shared_types::topics::{
    CHAIR_ODOMETRY, CHAIR_PARAMS, EE_TARGETS, HANDLE_WRENCH, LEAN_COMMAND, PUSHER_STATUS,
    SAFETY_COMMAND, SUPERVISOR_HEARTBEAT, VELOCITY_COMMAND,
};
use shared_types::{
    ChairOdometry, ChairParams, EeTargets, HandleWrench, LeanCommand, PusherStatus, SafetyCommand,
    SupervisorHeartbeat, VelocityCommand,
};
use std::path::PathBuf;
use std::time::Duration;
use wheelchair::{ChairVelocity, Phi};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    Paper,
    Improved,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SteeringArg {
    On,
    Off,
}

/// Applies `--steering` to the loaded configuration.
pub fn apply_steering(cfg: &mut PusherConfig, arg: Option<SteeringArg>) {
    match arg {
        Some(SteeringArg::Off) => cfg.steering.enabled = false,
        Some(SteeringArg::On) => {
            cfg.steering.enabled = true;
            cfg.steering.improved_limit_rad = cfg.steering.limit_rad;
        }
        None => {}
    }
}

#[derive(Parser, Debug)]
#[command(
    name = "pusher",
    about = "Pushing pose optimizer and steering controller (100 Hz): velocity command -> CoM lean, yaw and hand targets"
)]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Parameter file with a [pusher] table (the controller's tunables) and an optional
    /// [pusher_node] table (prior, input ages); missing keys take the defaults
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Nominal robot file: its [robot] table (mass, CoM height, shoulder height) [default: built-in]
    #[arg(long)]
    pub robot: Option<PathBuf>,
    /// Nominal chair file (the chair as measured): its [geometry] table [default: built-in]
    #[arg(long)]
    pub chair: Option<PathBuf>,
    /// Controller mode (overrides the file): paper = quasi-static as published, improved =
    /// inertial feedforward + PI velocity feedback
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
    /// Steering controller (overrides the file), for the paper's Fig. 7 ablation: off = beta 0 in
    /// either mode; on = the steering law in either mode (the improved mode's limit raised to
    /// `steering.limit_rad`)
    #[arg(long, value_enum)]
    pub steering: Option<SteeringArg>,
    /// Standing distance D, shoulder centre to the chair's rear axle along x_B, m (overrides
    /// `[pusher.targets] shoulder_to_axle_m`): the multibody arms reach 0.40 m, not the 0.5 m
    /// the force-source arms are placed at
    #[arg(long)]
    pub shoulder_to_axle_m: Option<f64>,
    /// Loop rate [Hz] (the orchestrator's rate_hz wins)
    #[arg(long, default_value_t = 100.0)]
    pub rate_hz: f64,
}

/// Node-level settings (the `[pusher_node]` table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NodeConfig {
    /// Prior phi = [m, m p_x, m p_y, I + m p^2, sigma_v] used until the EKF's covariance is small.
    /// Our guess for an unknown chair: 60 kg, CoM 0.2 m ahead of the axle, sigma_v of C_rr 0.02 at
    /// 60 kg over 0.2 m/s (model notes' rule of thumb, halved).
    pub prior_phi: [f64; 5],
    /// Standard deviation of that prior (kg, kg m, kg m, kg m^2, N s/m).
    pub prior_phi_std: [f64; 5],
    /// Scale the prior of the mass-proportional parameters (m p_x, m p_y, I + m p^2, sigma_v)
    /// with the fused mass over the prior's: the prior describes a 60 kg chair, and for the same
    /// geometry and floor each of them grows with the mass (sigma_v with the weight). Before the
    /// first turn the EKF knows the mass but not the yaw inertia, and the 60 kg chair's inertia
    /// turned a 14 kg chair with 3x its inertia's feedforward (yaw overshoot 40 %).
    pub prior_scales_with_mass: bool,
    /// Chair odometry older than this is not used for feedback, ms.
    pub odometry_max_age_ms: u64,
    /// A parameter estimate older than this is not fused (the last fused value is kept), ms.
    pub params_max_age_ms: u64,
    /// Improved mode: the feedforward accelerates the chair's mass and yaw inertia this many
    /// standard deviations below their fused estimate (not below 20 % of it): an unknown chair is
    /// never pushed as if it were heavy. Before the EKF has seen the chair accelerate, the prior
    /// (60 +- 30 kg) would push an empty 12 kg chair with 50 % too much force during the first
    /// ramp; a heavy chair pushed too gently only lags until the estimate converges.
    /// [mass, yaw inertia].
    pub feedforward_inertia_sigmas: [f64; 2],
    /// Improved mode: feed forward the improved EKF's Coulomb rolling force and scrub torque
    /// (false: the integrator alone supplies what the viscous model lacks).
    pub coulomb_feedforward: bool,
    /// ... this many of their standard deviations below the estimate (not below 0): at the start
    /// the estimate is still uncertain, and a chair pushed with more than its friction breaks away
    /// and overshoots, while one pushed with less only waits for the integrator.
    pub coulomb_feedforward_sigmas: f64,
    /// ... but never less scrub torque than this, N m: the casters of every chair resist a turn
    /// (model notes: 1-5 N m), and before its first turn the EKF knows nothing of it.
    pub scrub_torque_floor_nm: f64,
    /// Real time, when started by an orchestrator: without its heartbeat for this long the pusher
    /// brings the chair to rest (the robot upright) and holds it until a supervisor is back, ms.
    /// Long enough for a restarted orchestrator to adopt the services (about 0.3 s), short
    /// enough that the chair is not driven unsupervised for long.
    pub supervisor_grace_ms: u64,
    /// The body's yaw setpoint is the chair's heading from its camera plus beta, and the balancer
    /// tracks it with the body's IMU yaw: two frames that drift apart (gyro bias, the camera's
    /// heading drift with distance). An offset of a few centi-radians between them holds the
    /// body that far off the chair, and the arms' yaw couple (about 40 N m/rad) then turns a
    /// chair at rest without end. This integral (1/s; 0: off) moves the setpoint until the
    /// steering angle the hands measure (`chair/handle_wrench`) is the one asked for.
    pub relative_yaw_integral_per_s: f64,
    /// ... only while the chair's reference and measured yaw rates are both below this, rad/s
    /// (in a turn the arms carry a couple on purpose, and the camera lags the hands).
    pub relative_yaw_gate_radps: f64,
    /// ... and never beyond this correction, rad (two sensors' drift, not a steering command).
    pub relative_yaw_limit_rad: f64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        Self {
            prior_phi: [60.0, 12.0, 0.0, 6.0, 30.0],
            prior_phi_std: [30.0, 10.0, 5.0, 10.0, 20.0],
            prior_scales_with_mass: false,
            odometry_max_age_ms: 50,
            params_max_age_ms: 500,
            feedforward_inertia_sigmas: [0.0, 0.0],
            coulomb_feedforward: true,
            coulomb_feedforward_sigmas: 0.0,
            scrub_torque_floor_nm: 0.0,
            supervisor_grace_ms: 1000,
            relative_yaw_integral_per_s: 0.0,
            relative_yaw_gate_radps: 0.05,
            relative_yaw_limit_rad: 0.2,
        }
    }
}

impl NodeConfig {
    fn validate(&self) -> Result<(), String> {
        if !self.prior_phi.iter().all(|v| v.is_finite()) {
            return Err("pusher_node.prior_phi must be finite".into());
        }
        if !self.prior_phi_std.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err("pusher_node.prior_phi_std must be positive".into());
        }
        if !self
            .feedforward_inertia_sigmas
            .iter()
            .all(|s| s.is_finite() && (0.0..=5.0).contains(s))
        {
            return Err("pusher_node.feedforward_inertia_sigmas must be within [0, 5]".into());
        }
        if !(100..=60_000).contains(&self.supervisor_grace_ms) {
            return Err("pusher_node.supervisor_grace_ms must be within [100, 60000]".into());
        }
        if !(self.scrub_torque_floor_nm.is_finite()
            && (0.0..=20.0).contains(&self.scrub_torque_floor_nm))
        {
            return Err("pusher_node.scrub_torque_floor_nm must be within [0, 20] N m".into());
        }
        if !(self.coulomb_feedforward_sigmas.is_finite()
            && (0.0..=5.0).contains(&self.coulomb_feedforward_sigmas))
        {
            return Err("pusher_node.coulomb_feedforward_sigmas must be within [0, 5]".into());
        }
        for (name, v, max) in [
            (
                "relative_yaw_integral_per_s",
                self.relative_yaw_integral_per_s,
                10.0,
            ),
            ("relative_yaw_gate_radps", self.relative_yaw_gate_radps, 1.0),
            ("relative_yaw_limit_rad", self.relative_yaw_limit_rad, 0.5),
        ] {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return Err(format!("pusher_node.{name} must be within [0, {max}]"));
            }
        }
        Ok(())
    }
}

/// Inverse-variance fusion of the prior with the EKF's estimate, per parameter (diagonal).
pub fn fuse_with_prior(
    prior: &[f64; 5],
    prior_std: &[f64; 5],
    est: &[f64; 5],
    est_cov: &[f64; 25],
) -> Phi {
    fuse_with_prior_std(prior, prior_std, est, est_cov).0
}

/// As [`fuse_with_prior`], with the fused standard deviations.
pub fn fuse_with_prior_std(
    prior: &[f64; 5],
    prior_std: &[f64; 5],
    est: &[f64; 5],
    est_cov: &[f64; 25],
) -> (Phi, [f64; 5]) {
    let mut std = *prior_std;
    let phi = Phi(std::array::from_fn(|i| {
        let var_est = est_cov[i * 5 + i];
        if !(var_est.is_finite() && var_est >= 0.0) {
            return prior[i];
        }
        let w_prior = 1.0 / (prior_std[i] * prior_std[i]);
        let w_est = 1.0 / var_est.max(1e-12);
        std[i] = (1.0 / (w_prior + w_est)).sqrt();
        (w_prior * prior[i] + w_est * est[i]) / (w_prior + w_est)
    }));
    (phi, std)
}

/// The prior with its mass-proportional entries (1..5) scaled by the mass fused from the prior
/// and the estimate over the prior's mass (kept within 0.1-5x).
pub fn mass_scaled_prior(
    prior: &[f64; 5],
    prior_std: &[f64; 5],
    est: &[f64; 5],
    est_cov: &[f64; 25],
) -> ([f64; 5], [f64; 5]) {
    let (fused, _) = fuse_with_prior_std(prior, prior_std, est, est_cov);
    let scale = if prior[0] > 0.0 && fused.0[0].is_finite() {
        (fused.0[0] / prior[0]).clamp(0.1, 5.0)
    } else {
        1.0
    };
    let mut p = *prior;
    let mut s = *prior_std;
    for i in 1..5 {
        p[i] *= scale;
        s[i] *= scale;
    }
    (p, s)
}

/// The cautious inertial parameters of the feedforward: mass and yaw inertia `sigmas` [mass, yaw]
/// standard deviations below the estimate, but not below 20 % of it.
pub fn cautious_inertia(phi: &Phi, std: &[f64; 5], sigmas: [f64; 2]) -> Phi {
    let mut p = *phi;
    for (i, k) in [(0, sigmas[0]), (3, sigmas[1])] {
        p.0[i] = (phi.0[i] - k * std[i]).max(0.2 * phi.0[i]);
    }
    p
}

/// The improved EKF's friction terms of a parameter message.
pub fn extra_friction(p: &shared_types::ChairParams) -> crate::ExtraFriction {
    let ok = |x: f64| x.is_finite();
    if !(ok(p.coulomb[0]) && ok(p.coulomb[1]) && ok(p.sigma_omega)) {
        return crate::ExtraFriction::default();
    }
    crate::ExtraFriction {
        coulomb_force_n: p.coulomb[0].max(0.0),
        scrub_torque_nm: p.coulomb[1].max(0.0),
        smoothing: p.coulomb_smoothing,
        sigma_omega_nmsprad: (p.coulomb_smoothing[0] > 0.0 && p.sigma_omega > 0.0)
            .then_some(p.sigma_omega),
    }
}

/// Body yaw and yaw-rate setpoints for the balancer, (rad, rad/s).
///
/// Body yaw = chair heading + beta (R_WB = R_z(beta)), plus the offset between the camera's and
/// the IMU's yaw frames ([`relative_yaw_offset`]); before any odometry, heading 0 (the sim's
/// start). The rate is what the chair is expected to do, the reference model's omega, not the
/// rate-limited reference that the chair lags: a rate setpoint ahead of the chair drives the body
/// ahead of it, and through the arms' yaw couple the chair then gets more torque than the lean
/// asked for. The paper mode's model reference is its reference.
pub fn body_yaw_setpoint(
    heading_rad: Option<f64>,
    yaw_offset_rad: f64,
    out: &PusherOutput,
    beta_rate: f64,
) -> (f64, f64) {
    (
        heading_rad.unwrap_or(0.0) + yaw_offset_rad + out.steering_angle_rad,
        out.model_reference.omega_radps + beta_rate,
    )
}

/// One step of the yaw-frame offset (see `NodeConfig::relative_yaw_integral_per_s`): the error
/// is the steering angle asked for less the one the hands measure (beta = -chair yaw in {B}).
/// Held while the chair turns or the hands' measurement is missing.
pub fn relative_yaw_offset(
    offset_rad: f64,
    cfg: &NodeConfig,
    beta_rad: f64,
    chair_yaw_in_body_rad: Option<f64>,
    yaw_rates_radps: [f64; 2],
    dt_s: f64,
) -> f64 {
    let Some(rel) = chair_yaw_in_body_rad.filter(|r| r.is_finite()) else {
        return offset_rad;
    };
    if cfg.relative_yaw_integral_per_s <= 0.0
        || yaw_rates_radps
            .iter()
            .any(|w| !w.is_finite() || w.abs() >= cfg.relative_yaw_gate_radps)
    {
        return offset_rad;
    }
    let error = beta_rad + rel;
    (offset_rad + cfg.relative_yaw_integral_per_s * error * dt_s)
        .clamp(-cfg.relative_yaw_limit_rad, cfg.relative_yaw_limit_rad)
}

/// The pusher's robot model from the nominal description.
pub fn robot_of(r: &nodekit::nominal::NominalRobot) -> crate::RobotLeanConfig {
    crate::RobotLeanConfig {
        body_mass_kg: r.body_mass_kg(),
        com_height_m: r.body_com_height_m,
        gravity_mps2: r.gravity_mps2,
    }
}

/// Loads `[pusher]` and `[pusher_node]` from the file (or the defaults), the robot's nominal
/// description and the measured chair geometry, and applies `--mode`.
pub fn load_config(
    path: Option<&std::path::Path>,
    mode: Option<ModeArg>,
    robot: Option<&std::path::Path>,
    chair: Option<&std::path::Path>,
) -> runtime::Result<(PusherConfig, NodeConfig)> {
    let file = nodekit::load_optional(path, &["pusher", "pusher_node"])?;
    let mut cfg: PusherConfig = nodekit::section_or_default(file.as_ref(), "pusher")?;
    let (_, nominal) = nodekit::nominal::load_robot(robot)?;
    cfg.robot = robot_of(&nominal);
    cfg.targets.shoulder_height_m = nominal.shoulder_height_above_floor_m();
    cfg.geometry = nodekit::nominal::load_chair_geometry(chair)?;
    let node: NodeConfig = nodekit::section_or_default(file.as_ref(), "pusher_node")?;
    if let Some(m) = mode {
        cfg.mode = match m {
            ModeArg::Paper => PushMode::Paper,
            ModeArg::Improved => PushMode::Improved,
        };
    }
    cfg.validate().map_err(nodekit::in_file(path))?;
    node.validate().map_err(|e| {
        runtime::Error::config(nodekit::FileError {
            file: path.map(std::path::Path::to_path_buf),
            source: e.into(),
        })
    })?;
    Ok((cfg, node))
}

/// The node's live state, all of it handed over in a hot-swap except the configuration: the
/// successor continues the controller (reference, steering angle, integrators), the fused
/// parameter estimate and its last output under its own tunables (`swap pusher --set ...`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PusherLive {
    pub pusher: Pusher,
    pub phi: Phi,
    /// Standard deviations of the fused `phi`.
    #[serde(default)]
    pub phi_std: [f64; 5],
    /// The improved EKF's friction terms beyond the viscous model.
    #[serde(default)]
    pub friction: crate::ExtraFriction,
    pub heading_rad: Option<f64>,
    /// Offset between the camera's and the IMU's yaw frames, rad ([`relative_yaw_offset`]).
    #[serde(default)]
    pub yaw_offset_rad: f64,
    pub last_out: Option<PusherOutput>,
    pub was_stale: bool,
}

impl PusherLive {
    pub fn snapshot(&self) -> Result<Vec<u8>, String> {
        runtime::context::encode_snapshot(self)
    }

    pub fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        let old: PusherLive = runtime::context::decode_snapshot(snapshot)?;
        let cfg = *self.pusher.config();
        *self = PusherLive {
            pusher: old.pusher.reconfigured(cfg).map_err(|e| e.to_string())?,
            ..old
        };
        Ok(())
    }
}

/// What the pusher runs with.
#[derive(Debug, Clone, Serialize)]
pub struct PusherSettings {
    pub rate_hz: f64,
    pub controller: PusherConfig,
    pub node: NodeConfig,
}

/// Whether the orchestrator that started this instance still supervises it, from the age of its
/// heartbeat. Never lost for an instance nobody supervises (started by hand, lockstep).
#[derive(Debug, Clone)]
pub struct Supervision {
    supervised: bool,
    grace_ns: i64,
    first_tick_ns: Option<i64>,
    lost: bool,
}

impl Supervision {
    pub fn new(supervised: bool, grace_ms: u64) -> Self {
        Self {
            supervised,
            grace_ns: grace_ms as i64 * 1_000_000,
            first_tick_ns: None,
            lost: false,
        }
    }

    /// At tick `now_ns`, with the heartbeat last heard `heartbeat_age_ns` ago (None: never).
    /// A heartbeat never heard counts from the first tick: the orchestrator may have died
    /// before it beat once.
    pub fn lost(&mut self, now_ns: i64, heartbeat_age_ns: Option<i64>) -> bool {
        if !self.supervised {
            return false;
        }
        let first = *self.first_tick_ns.get_or_insert(now_ns);
        let silent_ns = heartbeat_age_ns.unwrap_or(now_ns - first);
        let lost = silent_ns > self.grace_ns;
        if lost != self.lost {
            if lost {
                tracing::error!(
                    "no supervisor heartbeat for {:.1} s: bringing the chair to rest and waiting for a supervisor",
                    silent_ns as f64 * 1e-9
                );
            } else {
                tracing::info!("supervisor heartbeat back: resuming");
            }
            self.lost = lost;
        }
        lost
    }
}

/// The pusher service.
pub struct PusherNode {
    pub live: PusherLive,
    /// A restarted instance (generation > 0) without a predecessor's snapshot: its reference
    /// starts at the chair's measured velocity on the first odometry (`Pusher::start_at`).
    bumpless_start: bool,
    rate_hz: f64,
    node_cfg: NodeConfig,
    cmd_in: Input<VelocityCommand>,
    params_in: Input<ChairParams>,
    odom_in: Input<ChairOdometry>,
    safety_in: Input<SafetyCommand>,
    heartbeat_in: Input<SupervisorHeartbeat>,
    supervision: Supervision,
    wrench_in: Input<HandleWrench>,
    lean_out: Publisher<LeanCommand>,
    ee_out: Publisher<EeTargets>,
    status_out: Publisher<PusherStatus>,
    mode_code: u32,
    warn_cmd: Throttle,
    warn_step: Throttle,
}

impl PusherNode {
    /// The velocity command and its age; None when missing or overridden by a safety stop.
    fn command(&mut self, tick: &Tick) -> runtime::Result<(Option<VelocityCommand>, f64, bool)> {
        let (mut command, command_age_s) = match self.cmd_in.get(tick)? {
            Freshness::Fresh(m) => (Some(m), (tick.stamp_ns - m.header.stamp_ns) as f64 * 1e-9),
            Freshness::Stale { msg, age_ns } => (Some(msg), age_ns as f64 * 1e-9),
            Freshness::Missing => (None, 0.0),
        };
        let heartbeat_age_ns = match self.heartbeat_in.get(tick)? {
            Freshness::Fresh(m) => Some((tick.stamp_ns - m.header.stamp_ns).max(0)),
            Freshness::Stale { age_ns, .. } => Some(age_ns),
            Freshness::Missing => None,
        };
        let lost = self.supervision.lost(tick.stamp_ns, heartbeat_age_ns);
        let safety_stop = lost || self.safety_in.get(tick)?.any().is_some_and(|s| s.stop != 0);
        if safety_stop {
            command = None;
        }
        Ok((command, command_age_s, safety_stop))
    }

    /// Fuses a fresh parameter estimate with the prior; updates the heading from the odometry.
    fn estimates(&mut self, tick: &Tick) -> runtime::Result<Option<ChairOdometry>> {
        let (cfg, live) = (&self.node_cfg, &mut self.live);
        if let Some(p) = self.params_in.fresh(tick)? {
            let (prior, prior_std) = if cfg.prior_scales_with_mass {
                mass_scaled_prior(&cfg.prior_phi, &cfg.prior_phi_std, &p.phi, &p.phi_cov)
            } else {
                (cfg.prior_phi, cfg.prior_phi_std)
            };
            (live.phi, live.phi_std) = fuse_with_prior_std(&prior, &prior_std, &p.phi, &p.phi_cov);
            live.friction = if cfg.coulomb_feedforward {
                let mut p = p;
                for i in 0..2 {
                    p.coulomb[i] -= cfg.coulomb_feedforward_sigmas * p.coulomb_std[i];
                }
                let mut f = extra_friction(&p);
                if f.smoothing[1] > 0.0 {
                    f.scrub_torque_nm = f.scrub_torque_nm.max(cfg.scrub_torque_floor_nm);
                }
                f
            } else {
                Default::default()
            };
        }
        let odom = self.odom_in.fresh(tick)?;
        if let Some(o) = odom {
            live.heading_rad = Some(o.pose[2]);
        }
        Ok(odom)
    }

    /// The controller's output: a refused input (NaN, beyond the limits) stops as if the command
    /// were stale; a failing step keeps the last output (None before the first).
    fn output(&mut self, input: &mut PusherInput) -> Option<PusherOutput> {
        match self.live.pusher.step(input) {
            Ok(o) => Some(o),
            Err(e) => {
                self.warn_cmd
                    .warn(|| format!("input refused, bringing the chair to rest: {e}"));
                input.command = None;
                match self.live.pusher.step(input) {
                    Ok(o) => Some(o),
                    Err(e) => {
                        // Only a bad estimate or dt gets here: keep the last output.
                        self.warn_step.warn(|| {
                            format!("controller step failed, holding the last output: {e}")
                        });
                        self.live.last_out
                    }
                }
            }
        }
    }

    /// Lean command (with the body yaw), hand targets and status of one output.
    fn publish(&mut self, tick: &Tick, out: &PusherOutput, dt_s: f64) -> runtime::Result<()> {
        let live = &self.live;
        let beta_rate = live
            .last_out
            .map(|l| (out.steering_angle_rad - l.steering_angle_rad) / dt_s)
            .unwrap_or(0.0);
        let mut lean = LeanCommand::default();
        lean.com_lean_body_rad = [out.lean_x_rad, out.lean_y_rad];
        (lean.yaw_rad, lean.yaw_rate_radps) =
            body_yaw_setpoint(live.heading_rad, live.yaw_offset_rad, out, beta_rate);
        lean.hold_position = 0;
        self.lean_out.publish(tick, lean)?;

        let mut ee = EeTargets::default();
        ee.pos_body_m = [out.hand_targets.left_m, out.hand_targets.right_m];
        if let Some(l) = live.last_out {
            for (arm, (now, before)) in [
                (out.hand_targets.left_m, l.hand_targets.left_m),
                (out.hand_targets.right_m, l.hand_targets.right_m),
            ]
            .into_iter()
            .enumerate()
            {
                for k in 0..3 {
                    ee.vel_body_mps[arm][k] = (now[k] - before[k]) / dt_s;
                }
            }
        }
        self.ee_out.publish(tick, ee)?;

        let mut st = PusherStatus::default();
        st.steering_angle_rad = out.steering_angle_rad;
        st.com_lean_body_rad = [out.lean_x_rad, out.lean_y_rad];
        st.ref_v_mps = out.reference.v_mps;
        st.ref_omega_radps = out.reference.omega_radps;
        st.wrench_des = [out.demanded.force_x_n, out.demanded.torque_z_nm];
        st.mode = self.mode_code;
        st.cmd_stale = out.command_stale as u32;
        self.status_out.publish(tick, st)
    }
}

impl nodekit::Node for PusherNode {
    const NAME: &'static str = "pusher";
    type Args = Args;
    type Settings = PusherSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<PusherSettings> {
        let (mut controller, node) = load_config(
            args.config.as_deref(),
            args.mode,
            args.robot.as_deref(),
            args.chair.as_deref(),
        )?;
        apply_steering(&mut controller, args.steering);
        if let Some(d) = args.shoulder_to_axle_m {
            controller.targets.shoulder_to_axle_m = d;
            controller
                .validate()
                .map_err(|e| runtime::Error::config(format!("--shoulder-to-axle-m {d}: {e}")))?;
        }
        Ok(PusherSettings {
            rate_hz: launch.rate_hz(args.rate_hz),
            controller,
            node,
        })
    }

    fn ports(s: &PusherSettings) -> Ports {
        Ports::new(s.rate_hz)
            .input(&VELOCITY_COMMAND)
            .optional_input(&CHAIR_PARAMS)
            .input(&CHAIR_ODOMETRY)
            .optional_input(&SAFETY_COMMAND)
            .optional_input(&SUPERVISOR_HEARTBEAT)
            .optional_input(&HANDLE_WRENCH)
            .output(&LEAN_COMMAND)
            .output(&EE_TARGETS)
            .output(&PUSHER_STATUS)
    }

    fn open(ctx: &Context, s: PusherSettings) -> runtime::Result<Self> {
        let (cfg, node_cfg) = (s.controller, s.node);
        let pusher = Pusher::new(cfg).map_err(runtime::Error::config)?;
        let timeout = Duration::from_secs_f64(cfg.reference.command_timeout_s);
        let odometry_age = Duration::from_millis(node_cfg.odometry_max_age_ms);
        let node = Self {
            bumpless_start: ctx.generation() > 0,
            cmd_in: ctx.input(&VELOCITY_COMMAND, timeout)?,
            params_in: ctx.input(
                &CHAIR_PARAMS,
                Duration::from_millis(node_cfg.params_max_age_ms),
            )?,
            odom_in: ctx.input(&CHAIR_ODOMETRY, odometry_age)?,
            // The safety command is event-like: its latest value holds whatever its age.
            safety_in: ctx.input(&SAFETY_COMMAND, Duration::from_secs(3600))?,
            heartbeat_in: ctx.input(
                &SUPERVISOR_HEARTBEAT,
                Duration::from_millis(node_cfg.supervisor_grace_ms),
            )?,
            // Lockstep has no heartbeat: its clock stops with the pipeline.
            supervision: Supervision::new(
                ctx.supervised() && ctx.mode() == runtime::ClockMode::Realtime,
                node_cfg.supervisor_grace_ms,
            ),
            // The force loop closes on the measured handle wrench (the arms' torque sensing).
            wrench_in: ctx.input(&HANDLE_WRENCH, odometry_age)?,
            lean_out: ctx.publisher(&LEAN_COMMAND)?,
            ee_out: ctx.publisher(&EE_TARGETS)?,
            status_out: ctx.publisher(&PUSHER_STATUS)?,
            mode_code: match cfg.mode {
                PushMode::Paper => 0,
                PushMode::Improved => 1,
            },
            live: PusherLive {
                pusher,
                phi: Phi(node_cfg.prior_phi),
                phi_std: node_cfg.prior_phi_std,
                friction: Default::default(),
                heading_rad: None,
                yaw_offset_rad: 0.0,
                last_out: None,
                was_stale: true,
            },
            rate_hz: s.rate_hz,
            node_cfg,
            warn_cmd: Throttle::default(),
            warn_step: Throttle::default(),
        };
        tracing::info!(
            "pusher up in domain '{}' ({}), mode {:?}, steering {}, {} Hz",
            ctx.domain().name(),
            ctx.mode(),
            cfg.mode,
            if cfg.steering.enabled { "on" } else { "off" },
            s.rate_hz
        );
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        Ok(LoopSpec::periodic(self.rate_hz))
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        let dt_s = tick.dt_s();
        let (command, command_age_s, safety_stop) = self.command(tick)?;
        let odom = self.estimates(tick)?;
        let measured = odom.map(|o| ChairVelocity::new(o.v_mps, o.omega_radps));
        if self.bumpless_start
            && let Some(m) = measured
        {
            self.bumpless_start = false;
            self.live.pusher.start_at(m);
            tracing::info!(
                "restarted: the reference starts at the chair's measured {:.3} m/s, {:.3} rad/s",
                m.v_mps,
                m.omega_radps
            );
        }
        let wrench = self.wrench_in.fresh(tick)?;
        let live = &self.live;
        let mut input = PusherInput {
            command: command.map(|c| ChairVelocity::new(c.v_mps, c.omega_radps)),
            command_age_s: command_age_s.max(0.0),
            measured,
            phi: live.phi,
            dt_s,
            friction: live.friction,
            feedforward_phi: Some(cautious_inertia(
                &live.phi,
                &live.phi_std,
                self.node_cfg.feedforward_inertia_sigmas,
            )),
            measured_wrench: wrench.map(|w| {
                (
                    wheelchair::ChairWrench::new(w.chair_force_n[0], w.chair_torque_o_nm),
                    w.filter_delay_s,
                )
            }),
            measured_accel_mps2: odom.map(|o| o.accel_w_mps2[0]),
            measured_yaw_accel_radps2: odom.map(|o| o.yaw_accel_radps2),
            chair_mass_std_kg: live.phi_std[0],
        };
        let Some(out) = self.output(&mut input) else {
            return Ok(());
        };
        if out.command_stale != self.live.was_stale {
            if out.command_stale {
                tracing::warn!(
                    "velocity command {}: bringing the chair to rest",
                    if safety_stop {
                        "overridden by a safety stop"
                    } else {
                        "stale or missing"
                    }
                );
            } else {
                tracing::info!("velocity command fresh");
            }
            self.live.was_stale = out.command_stale;
        }
        self.live.yaw_offset_rad = relative_yaw_offset(
            self.live.yaw_offset_rad,
            &self.node_cfg,
            out.steering_angle_rad,
            wrench.map(|w| w.chair_rel_yaw_rad),
            [
                out.model_reference.omega_radps,
                measured.map_or(f64::NAN, |m| m.omega_radps),
            ],
            dt_s,
        );
        self.publish(tick, &out, dt_s)?;
        self.live.last_out = Some(out);
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, String> {
        self.live.snapshot()
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        self.live.restore(snapshot)?;
        // The predecessor's reference is better than a measurement.
        self.bumpless_start = false;
        Ok(())
    }

    /// A restart keeps what the killed pusher had learned (its integrators, the rolling force,
    /// the fused estimate, the yaw frames' offset): a fresh one pushed a rolling 79 kg chair
    /// with the prior's force and none of the friction it had learned.
    const RESUMES: bool = true;

    /// ... but its reference is as old as its last tick (a hung pusher's: as old as the hang,
    /// while the robot braked), so it starts again at the chair's measured velocity.
    fn resume(&mut self, state: &[u8]) -> Result<(), String> {
        self.live.restore(state)?;
        self.bumpless_start = true;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_supervised_pusher_stops_after_the_grace_without_heartbeat_and_resumes_with_it() {
        let ms = 1_000_000;
        let mut s = Supervision::new(true, 1000);
        assert!(
            !s.lost(0, None),
            "never heard yet, within the grace from the start"
        );
        assert!(!s.lost(900 * ms, None));
        assert!(s.lost(1100 * ms, None), "an orchestrator that never beat");
        assert!(!s.lost(1200 * ms, Some(50 * ms)), "heartbeat back");
        assert!(!s.lost(2000 * ms, Some(999 * ms)));
        assert!(
            s.lost(2100 * ms, Some(1001 * ms)),
            "heartbeat gone past the grace"
        );
        let mut alone = Supervision::new(false, 1000);
        assert!(
            !alone.lost(60_000 * ms, None),
            "nobody supervises it: never lost"
        );
    }

    #[test]
    fn handover_continues_the_controller_under_the_successors_config() {
        let cfg = PusherConfig {
            mode: PushMode::Improved,
            ..PusherConfig::default()
        };
        let phi = Phi([70.0, 14.0, 0.0, 12.0, 30.0]);
        let mut old = PusherLive {
            pusher: Pusher::new(cfg).unwrap(),
            phi,
            phi_std: [1.0; 5],
            friction: Default::default(),
            heading_rad: Some(0.4),
            yaw_offset_rad: 0.03,
            last_out: None,
            was_stale: false,
        };
        for _ in 0..100 {
            let out = old
                .pusher
                .step(&PusherInput {
                    command: Some(ChairVelocity::new(0.2, 0.1)),
                    command_age_s: 0.0,
                    measured: Some(ChairVelocity::new(0.05, 0.0)),
                    phi,
                    dt_s: 0.01,
                    ..Default::default()
                })
                .unwrap();
            old.last_out = Some(out);
        }
        let mut new_cfg = cfg;
        new_cfg.feedback.kp_per_s[0] = cfg.feedback.kp_per_s[0] * 0.5;
        let mut new = PusherLive {
            pusher: Pusher::new(new_cfg).unwrap(),
            phi: Phi([60.0, 0.0, 0.0, 30.0, 0.001]),
            phi_std: [1.0; 5],
            friction: Default::default(),
            heading_rad: None,
            yaw_offset_rad: 0.0,
            last_out: None,
            was_stale: true,
        };
        new.restore(&old.snapshot().unwrap()).unwrap();
        assert_eq!(new.pusher.config(), &new_cfg);
        assert_eq!(new.pusher.reference(), old.pusher.reference());
        assert_eq!(
            new.pusher.clone().reconfigured(cfg).unwrap(),
            old.pusher,
            "controller state (reference, steering, integrators) handed over"
        );
        assert_eq!(new.phi, phi);
        assert_eq!(new.heading_rad, Some(0.4));
        assert_eq!(
            new.yaw_offset_rad, 0.03,
            "the yaw frames' offset is handed over"
        );
        assert_eq!(new.last_out, old.last_out);
        assert!(!new.was_stale);
        assert!(new.restore(&[0xff; 4]).is_err());
        assert_eq!(new.pusher.config(), &new_cfg);
    }

    #[test]
    fn body_yaw_follows_the_chair_not_the_reference_it_lags() {
        let mut cfg = PusherConfig {
            mode: PushMode::Improved,
            ..PusherConfig::default()
        };
        cfg.feedback.reference_model_time_constant_s = [0.4, 0.4];
        let mut p = Pusher::new(cfg).unwrap();
        let phi = Phi([70.0, 14.0, 0.0, 12.0, 30.0]);
        let mut out = PusherOutput::default();
        for _ in 0..30 {
            out = p
                .step(&PusherInput {
                    command: Some(ChairVelocity::new(0.2, 0.18)),
                    command_age_s: 0.0,
                    measured: Some(ChairVelocity::new(0.2, 0.0)),
                    phi,
                    dt_s: 0.01,
                    ..Default::default()
                })
                .unwrap();
        }
        // 0.3 s into the turn the reference is at 0.12 rad/s, its model (what the chair can
        // follow) well behind.
        assert!(out.model_reference.omega_radps < 0.6 * out.reference.omega_radps);
        let (yaw, rate) = body_yaw_setpoint(Some(0.4), 0.0, &out, 0.01);
        assert_eq!(yaw, 0.4 + out.steering_angle_rad);
        assert_eq!(rate, out.model_reference.omega_radps + 0.01);
        assert_eq!(
            body_yaw_setpoint(None, 0.0, &out, 0.0).0,
            out.steering_angle_rad
        );
        assert_eq!(
            body_yaw_setpoint(Some(0.4), -0.02, &out, 0.0).0,
            0.4 - 0.02 + out.steering_angle_rad
        );
    }

    /// The chair at rest, held by a body whose IMU yaw and the chair camera's heading disagree by
    /// `frame_offset`: the balancer puts the body at setpoint - offset in truth, the arms turn the
    /// chair by the couple of the relative yaw unless its casters' scrub holds it. Without the
    /// integral the pair turns for as long as it is held; with it the body comes back in line.
    #[test]
    fn the_yaw_frames_offset_is_learned_and_the_chair_at_rest_stops_turning() {
        let run = |integral_per_s: f64| {
            let cfg = NodeConfig {
                relative_yaw_integral_per_s: integral_per_s,
                ..NodeConfig::default()
            };
            let (frame_offset, couple_nm_per_rad, scrub_nm, inertia) = (0.04, 40.0, 1.0, 6.0);
            let (mut chair_yaw, mut chair_rate, mut offset) = (0.0f64, 0.0f64, 0.0);
            let dt = 0.01;
            for _ in 0..6000 {
                let setpoint = chair_yaw + offset; // heading + offset + beta (0), camera frame
                let body_yaw = setpoint - frame_offset; // the balancer's stiff PD, IMU frame
                let relative = body_yaw - chair_yaw;
                let torque = couple_nm_per_rad * relative;
                let net = if chair_rate.abs() < 1e-4 && torque.abs() <= scrub_nm {
                    -chair_rate * inertia / dt
                } else {
                    torque - scrub_nm * chair_rate.signum()
                };
                chair_rate += net / inertia * dt;
                chair_yaw += chair_rate * dt;
                offset =
                    relative_yaw_offset(offset, &cfg, 0.0, Some(-relative), [0.0, chair_rate], dt);
            }
            (chair_yaw, chair_rate, offset)
        };
        let (turned, rate, offset) = run(0.0);
        assert!(
            turned.abs() > 0.5 && rate.abs() > 0.01,
            "without it: {turned} rad, {rate} rad/s"
        );
        assert_eq!(offset, 0.0);
        // It turns until the offset is learned (a time constant of 2 s), then stops.
        let (turned, rate, offset) = run(0.5);
        assert!(
            turned.abs() < 0.1 && rate == 0.0,
            "with it: {turned} rad, {rate} rad/s"
        );
        assert!((offset - 0.04).abs() < 1e-3, "offset learned: {offset}");
        // Held in a turn, with the hands' measurement missing, and bounded.
        let cfg = NodeConfig {
            relative_yaw_integral_per_s: 0.5,
            ..NodeConfig::default()
        };
        assert_eq!(
            relative_yaw_offset(0.01, &cfg, 0.0, Some(0.1), [0.18, 0.0], 0.01),
            0.01
        );
        assert_eq!(
            relative_yaw_offset(0.01, &cfg, 0.0, Some(0.1), [0.0, f64::NAN], 0.01),
            0.01
        );
        assert_eq!(
            relative_yaw_offset(0.01, &cfg, 0.0, None, [0.0; 2], 0.01),
            0.01
        );
        assert_eq!(
            relative_yaw_offset(0.199, &cfg, 0.0, Some(1.0), [0.0; 2], 0.1),
            cfg.relative_yaw_limit_rad
        );
        assert!(
            NodeConfig {
                relative_yaw_limit_rad: f64::NAN,
                ..NodeConfig::default()
            }
            .validate()
            .unwrap_err()
            .contains("relative_yaw_limit_rad")
        );
    }

    #[test]
    fn prior_follows_the_known_mass_but_not_an_unknown_one() {
        let prior = [60.0, 12.0, 0.0, 6.0, 30.0];
        let std = [30.0, 10.0, 5.0, 10.0, 20.0];
        // The EKF knows a 15 kg chair well, its yaw inertia not at all (as before a first turn).
        let est = [15.0, 3.0, 0.0, 30.0, 0.0];
        let mut cov = [0.0; 25];
        for (i, s) in [0.5f64, 30.0, 30.0, 100.0, 100.0].iter().enumerate() {
            cov[i * 5 + i] = s * s;
        }
        let (p, s) = mass_scaled_prior(&prior, &std, &est, &cov);
        let k = p[3] / prior[3];
        assert!((k - 15.0 / 60.0).abs() < 0.02, "scale {k}");
        assert!((s[3] / std[3] - k).abs() < 1e-12 && p[0] == prior[0]);
        let fused = fuse_with_prior(&p, &s, &est, &cov);
        assert!(fused.0[3] < 2.0, "{fused:?}");
        // Mass unknown too: the prior stays.
        cov[0] = 1e6;
        let (p, _) = mass_scaled_prior(&prior, &std, &est, &cov);
        assert!((p[3] / prior[3] - 1.0).abs() < 0.01, "{p:?}");
    }

    #[test]
    fn fusion_moves_from_prior_to_estimate_as_covariance_shrinks() {
        let prior = [60.0, 12.0, 0.0, 6.0, 30.0];
        let std = [30.0, 10.0, 5.0, 10.0, 20.0];
        let est = [80.0, 16.0, 1.0, 9.0, 0.001];
        let mut cov = [0.0; 25];
        for (i, s) in [40.0f64, 10.0, 10.0, 30.0, 50.0].iter().enumerate() {
            cov[i * 5 + i] = s * s;
        }
        let wide = fuse_with_prior(&prior, &std, &est, &cov);
        // The paper's sigma 0.001 with std 50 barely moves the prior's 30.
        assert!(wide.0[4] > 20.0 && wide.0[4] < 30.0, "{:?}", wide);
        for (i, s) in [0.5f64, 0.2, 0.2, 0.3, 0.5].iter().enumerate() {
            cov[i * 5 + i] = s * s;
        }
        let tight = fuse_with_prior(&prior, &std, &est, &cov);
        for i in 0..5 {
            assert!(
                (tight.0[i] - est[i]).abs() < 0.01 * (prior[i] - est[i]).abs().max(1.0),
                "{i}: {:?}",
                tight
            );
        }
        cov[0] = f64::NAN;
        assert_eq!(fuse_with_prior(&prior, &std, &est, &cov).0[0], prior[0]);
    }

    #[test]
    fn steering_flag_overrides_the_file_in_both_directions() {
        let shipped = PusherConfig {
            steering: crate::SteeringConfig {
                improved_limit_rad: 0.0,
                ..Default::default()
            },
            ..Default::default()
        };
        let mut cfg = shipped;
        apply_steering(&mut cfg, None);
        assert_eq!(cfg, shipped);
        apply_steering(&mut cfg, Some(SteeringArg::Off));
        assert!(!cfg.steering.enabled);
        apply_steering(&mut cfg, Some(SteeringArg::On));
        assert!(cfg.steering.enabled);
        assert_eq!(cfg.steering.improved_limit_rad, cfg.steering.limit_rad);
        assert!(cfg.validate().is_ok());
        let a = Args::try_parse_from(["pusher", "--steering", "off"]).unwrap();
        assert_eq!(a.steering, Some(SteeringArg::Off));
        assert!(Args::try_parse_from(["pusher", "--steering", "maybe"]).is_err());
    }

    #[test]
    fn config_file_errors_name_the_key() {
        let dir = std::env::temp_dir().join(format!("pusher_cfg_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("p.toml");
        std::fs::write(
            &p,
            "[pusher]\nmode = \"paper\"\n[pusher.steering]\nlimit_deg = 3\n",
        )
        .unwrap();
        let e = load_config(Some(&p), None, None, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.toml:4") && e.contains("limit_deg"), "{e}");
        std::fs::write(&p, "[pusher]\nmode = \"paper\"\n").unwrap();
        let (c, _) = load_config(Some(&p), None, None, None).unwrap();
        assert_eq!(c.mode, PushMode::Paper);
        let (c, _) = load_config(Some(&p), Some(ModeArg::Improved), None, None).unwrap();
        assert_eq!(c.mode, PushMode::Improved);
        std::fs::write(&p, "[pusher_node]\nprior_phi_std = [1, 1, 1, 1, 0]\n").unwrap();
        assert!(
            load_config(Some(&p), None, None, None)
                .unwrap_err()
                .to_string()
                .contains("prior_phi_std")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
