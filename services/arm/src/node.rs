//! `arm`: the task-space impedance controller of both arms as a service (500 Hz, real time:
//! woken by each `robot/arm_state`).
//!
//! Reads `robot/arm_state` (max age `arm_state_max_age_s`) and `robot/ee_targets` (max age
//! `targets_max_age_s`), publishes `robot/arm_cmd`. Targets: fresh end-effector targets are
//! tracked. Without them (no pusher in the pipeline, or a stale one) the hands hold the
//! positions measured when the targets were lost, or at start-up, with zero velocity: the robot
//! keeps holding the chair where it is, and a pusher that dies stops pushing (the arm springs
//! relax to where the hands are). A target outside the workspace is rejected the same way.

use crate::joint::{BodyPose, Frames, JointController, law_config, nominal_model};
use crate::{ArmError, ArmInput, ArmOutput, ArmTarget, ImpedanceConfig, ImpedanceController};
use clap::Parser;
use nodekit::{ConfigError, NodeArgs, Ports, Throttle, check_range};
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
use serde::{Deserialize, Serialize};
use shared_types::topics::{ARM_COMMAND, ARM_JOINTS, ARM_STATE, EE_TARGETS, ROBOT_STATE};
use shared_types::{ArmCommand, ArmJoints, ArmState, BallbotState, EeTargets};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Tables of the nominal robot file (`config/robot.toml`).
pub const ROBOT_TABLES: &[&str] = nodekit::nominal::ROBOT_FILE_TABLES;

#[derive(Parser, Debug)]
#[command(name = "arm", about = "Task-space impedance controller of both arms")]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Robot file; this service reads its [arm] table [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The law, replacing `[arm] law`: `task` (hand forces, for force-source arms) or `joint`
    /// (Eq. 4 in joint torques, for multibody arms)
    #[arg(long, value_enum)]
    pub law: Option<Law>,
    /// The arm description of the nominal model [default: config/arms.toml]
    #[arg(long)]
    pub arms: Option<PathBuf>,
}

/// Which command the service computes.
#[derive(clap::ValueEnum, Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Law {
    /// Task-space hand forces from `robot/arm_state` (force-source arms).
    #[default]
    Task,
    /// Eq. 4: joint torques from `robot/arm_joints` and `robot/state` (multibody arms).
    Joint,
}

/// `[arm]` of the robot file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArmSection {
    /// Older hand measurements are not acted on (no command: the arm drivers' watchdog in the
    /// sim releases the force).
    pub arm_state_max_age_s: f64,
    /// Older targets are stale: hold the hands where they are.
    pub targets_max_age_s: f64,
    /// Gains (`[arm.impedance]`): stiffness per {B} axis, damping ratio, zero rotational stiffness.
    pub impedance: ImpedanceConfig,
    /// `task` (hand forces) or `joint` (Eq. 4 in joint torques).
    pub law: Law,
    /// Joint law: the nominal joint friction relative to the description's (estimated low).
    pub nominal_friction_scale: f64,
    /// Joint law: older body lean measurements are not acted on.
    pub robot_state_max_age_s: f64,
    /// Joint law: the hand's orientation is held at its start with this angular acceleration per
    /// rad (`joint::law_config`: why, where the model notes have none).
    pub hand_orientation_stiffness_per_s2: f64,
    /// Joint law: the base's and the joints' accelerations in the model's h and M terms, as the
    /// least-squares slope of this many samples of the measured rates (the IMU's, the ball's,
    /// the encoders'); 0: the base taken as moving at constant rates, the joints as not
    /// accelerating.
    pub accel_window_samples: usize,
}

impl Default for ArmSection {
    fn default() -> Self {
        Self {
            arm_state_max_age_s: 0.01,
            targets_max_age_s: 0.05,
            impedance: ImpedanceConfig::default(),
            law: Law::Task,
            nominal_friction_scale: 0.7,
            robot_state_max_age_s: 0.01,
            hand_orientation_stiffness_per_s2: 100.0,
            accel_window_samples: 25,
        }
    }
}

/// Reads and checks `[arm]`.
pub fn load_section(path: Option<&Path>) -> Result<ArmSection, ConfigError> {
    let file = nodekit::load_optional(path, ROBOT_TABLES)?;
    let s: ArmSection = nodekit::section_or_default(file.as_ref(), "arm")?;
    for (k, v) in [
        ("arm_state_max_age_s", s.arm_state_max_age_s),
        ("targets_max_age_s", s.targets_max_age_s),
        ("robot_state_max_age_s", s.robot_state_max_age_s),
    ] {
        check_range(file.as_ref(), "arm", k, v, 0.0, 10.0)?;
    }
    check_range(
        file.as_ref(),
        "arm",
        "hand_orientation_stiffness_per_s2",
        s.hand_orientation_stiffness_per_s2,
        0.0,
        10_000.0,
    )?;
    if let Some(why) = armdyn::differentiate::window_samples_error(s.accel_window_samples) {
        return Err(nodekit::invalid_in(
            file.as_ref(),
            "arm",
            "accel_window_samples",
            why,
        ));
    }
    check_range(
        file.as_ref(),
        "arm",
        "nominal_friction_scale",
        s.nominal_friction_scale,
        0.0,
        1.0,
    )?;
    s.impedance.validate().map_err(|e| {
        let key = match &e {
            ArmError::InvalidConfig { name, .. } => *name,
            _ => "",
        };
        nodekit::invalid_in(file.as_ref(), "arm.impedance", key, &e)
    })?;
    Ok(s)
}

/// Where the hands go: tracked targets, or a held pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TargetMode {
    Tracking,
    Holding([[f64; 3]; 2]),
}

/// The target for this cycle and the new mode: fresh targets are tracked; otherwise the pose
/// held is latched from the hands' measured positions the first time targets are missing.
pub fn choose_target(
    mode: &mut TargetMode,
    fresh: Option<&shared_types::EeTargets>,
    hands_m: [[f64; 3]; 2],
) -> ArmTarget {
    match fresh {
        Some(t) => {
            *mode = TargetMode::Tracking;
            ArmTarget {
                pos_body_m: t.pos_body_m,
                vel_body_mps: Some(t.vel_body_mps),
            }
        }
        None => {
            let held = match *mode {
                TargetMode::Holding(p) => p,
                TargetMode::Tracking => {
                    *mode = TargetMode::Holding(hands_m);
                    hands_m
                }
            };
            ArmTarget {
                pos_body_m: held,
                vel_body_mps: None,
            }
        }
    }
}

/// What the arm service runs with.
#[derive(Debug, Clone, Serialize)]
pub struct ArmSettings {
    pub rate_hz: f64,
    pub section: ArmSection,
    /// Joint law: the description of the nominal model, the shoulder height and gravity.
    pub arms_description: PathBuf,
    pub shoulder_height_m: f64,
    pub gravity_mps2: f64,
}

/// The default arm description.
pub fn default_arms_description() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/arms.toml"
    ))
}

/// The joint law's inputs and controller.
struct JointMode {
    ctl: JointController,
    joints_in: Input<ArmJoints>,
    state_in: Input<BallbotState>,
    shoulder_height_m: f64,
    gravity_mps2: f64,
    /// Slopes of the measured rates (None: constant rates).
    rates: Option<Box<armdyn::MeasuredAccelerations>>,
}

/// The arm service.
pub struct ArmNode {
    rate_hz: f64,
    ctl: ImpedanceController,
    /// Task law only.
    arm_in: Option<Input<ArmState>>,
    /// Joint law only.
    joint: Option<JointMode>,
    targets_in: Input<EeTargets>,
    cmd_out: Publisher<ArmCommand>,
    /// Starts "tracking" with nothing latched: the first measurement without targets is latched.
    mode: TargetMode,
    started: bool,
    warn: Throttle,
}

impl ArmNode {
    /// The command for one arm sample: tracks the target; a bad target (outside the workspace,
    /// non-finite) holds the hands where they are; a bad hand state gives no command.
    fn command(
        &mut self,
        input: &ArmInput,
        target: &ArmTarget,
        hands: [[f64; 3]; 2],
    ) -> Option<ArmOutput> {
        match self.ctl.step(input, target) {
            Ok(o) => Some(o),
            Err(
                e @ (ArmError::OutOfWorkspace {
                    field: "target position",
                    ..
                }
                | ArmError::NonFinite {
                    field: "target position" | "target velocity",
                    ..
                }),
            ) => {
                self.warn
                    .warn(|| format!("end-effector target rejected ({e}): holding the hands"));
                let mut hold = TargetMode::Tracking;
                let t = choose_target(&mut hold, None, hands);
                match self.ctl.step(input, &t) {
                    Ok(o) => Some(o),
                    Err(e) => {
                        self.warn.warn(|| format!("hand state rejected: {e}"));
                        None
                    }
                }
            }
            Err(e) => {
                self.warn.warn(|| format!("hand state rejected: {e}"));
                None
            }
        }
    }
}

impl nodekit::Node for ArmNode {
    const NAME: &'static str = "arm";
    type Args = Args;
    type Settings = ArmSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<ArmSettings> {
        let mut section = load_section(args.config.as_deref())?;
        if let Some(l) = args.law {
            section.law = l;
        }
        let (_, robot) = nodekit::nominal::load_robot(args.config.as_deref())?;
        let arms_description = args.arms.unwrap_or_else(default_arms_description);
        if section.law == Law::Joint {
            armdyn::load_arms_at(&arms_description, robot.shoulder_height_m)
                .map_err(runtime::Error::Setting)?;
        }
        Ok(ArmSettings {
            rate_hz: launch.rate_hz(500.0),
            section,
            arms_description,
            shoulder_height_m: robot.shoulder_height_m,
            gravity_mps2: robot.gravity_mps2,
        })
    }

    fn ports(s: &ArmSettings) -> Ports {
        let p = Ports::new(s.rate_hz);
        let p = match s.section.law {
            Law::Task => p.input(&ARM_STATE),
            Law::Joint => p.input(&ARM_JOINTS).input(&ROBOT_STATE),
        };
        p.optional_input(&EE_TARGETS).output(&ARM_COMMAND)
    }

    fn open(ctx: &Context, s: ArmSettings) -> runtime::Result<Self> {
        let ctl = ImpedanceController::new(s.section.impedance.clone())
            .map_err(runtime::Error::config)?;
        let max_age = Duration::from_secs_f64(s.section.arm_state_max_age_s);
        let (arm_in, joint) = match s.section.law {
            Law::Task => (Some(ctx.trigger_input(&ARM_STATE, max_age)?), None),
            Law::Joint => {
                let pair = armdyn::load_arms(&s.arms_description)
                    .map_err(|e| runtime::Error::Setting(format!("arm description: {e}")))?;
                let f = s.section.nominal_friction_scale;
                let nominal = [nominal_model(&pair.left, f), nominal_model(&pair.right, f)];
                let ctl = JointController::new(
                    nominal,
                    law_config(
                        &s.section.impedance,
                        s.section.hand_orientation_stiffness_per_s2,
                    ),
                )
                .map_err(runtime::Error::config)?;
                let joint = JointMode {
                    ctl,
                    joints_in: ctx.trigger_input(&ARM_JOINTS, max_age)?,
                    state_in: ctx.input(
                        &ROBOT_STATE,
                        Duration::from_secs_f64(s.section.robot_state_max_age_s),
                    )?,
                    shoulder_height_m: s.shoulder_height_m,
                    gravity_mps2: s.gravity_mps2,
                    rates: (s.section.accel_window_samples > 0).then(|| {
                        Box::new(armdyn::MeasuredAccelerations::new(
                            s.section.accel_window_samples,
                        ))
                    }),
                };
                (None, Some(joint))
            }
        };
        let node = Self {
            rate_hz: s.rate_hz,
            ctl,
            arm_in,
            joint,
            targets_in: ctx.input(
                &EE_TARGETS,
                Duration::from_secs_f64(s.section.targets_max_age_s),
            )?,
            cmd_out: ctx.publisher(&ARM_COMMAND)?,
            mode: TargetMode::Tracking,
            started: false,
            warn: Throttle::default(),
        };
        tracing::info!(
            "arm up in domain '{}' ({})",
            ctx.domain().name(),
            ctx.mode()
        );
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        let l = LoopSpec::periodic(self.rate_hz);
        match (&self.arm_in, &self.joint) {
            (Some(a), _) => l.trigger_on(a),
            (None, Some(j)) => l.trigger_on(&j.joints_in),
            (None, None) => Ok(l),
        }
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        if self.joint.is_some() {
            return self.step_joint(tick);
        }
        let Some(arm_in) = self.arm_in.as_mut() else {
            return Ok(());
        };
        let Some(a) = arm_in.fresh(tick)? else {
            return Ok(());
        };
        let input = ArmInput {
            hand_pos_body_m: a.hand_pos_body_m,
            hand_vel_body_mps: a.hand_vel_body_mps,
        };
        let fresh = self.targets_in.fresh(tick)?;
        let before = self.mode;
        let target = choose_target(&mut self.mode, fresh.as_ref(), a.hand_pos_body_m);
        if let (TargetMode::Holding(p), TargetMode::Tracking) = (self.mode, before) {
            if self.started {
                tracing::warn!("end-effector targets stale: holding the hands at {p:?} m");
            } else {
                tracing::info!(
                    "no end-effector targets: holding the hands where they start, {p:?} m"
                );
            }
        }
        self.started = true;
        let Some(out) = self.command(&input, &target, a.hand_pos_body_m) else {
            return Ok(());
        };
        self.cmd_out.publish(
            tick,
            ArmCommand {
                force_body_n: out.force_body_n,
                ..Default::default()
            },
        )
    }
}

impl ArmNode {
    /// The joint law's tick: joints and lean fresh, the targets (or the held hands), Eq. 4.
    fn step_joint(&mut self, tick: &Tick) -> runtime::Result<()> {
        let Some(j) = self.joint.as_mut() else {
            return Ok(());
        };
        let Some(joints) = j.joints_in.fresh(tick)? else {
            return Ok(());
        };
        let Some(state) = j.state_in.fresh(tick)? else {
            self.warn
                .warn(|| "no fresh robot/state (body lean): no arm torque".to_string());
            return Ok(());
        };
        let mut pose = BodyPose {
            lean_rad: state.lean_rad,
            lean_rate_radps: state.lean_rate_radps,
            yaw_rad: state.yaw_rad,
            yaw_rate_radps: state.yaw_rate_radps,
            ..Default::default()
        };
        if let Some(r) = j.rates.as_mut() {
            r.update_body(&mut pose, state.header.stamp_s(), state.ball_vel_mps);
        }
        let frames = Frames::new(&pose, j.shoulder_height_m, j.gravity_mps2);
        let hands = j.ctl.hands_body_m(&joints.q_rad, &frames);
        let fresh = self.targets_in.fresh(tick)?;
        let before = self.mode;
        let mut target = choose_target(&mut self.mode, fresh.as_ref(), hands);
        if let (TargetMode::Holding(p), TargetMode::Tracking) = (self.mode, before) {
            tracing::info!("no fresh end-effector targets: holding the hands at {p:?} m");
        }
        self.started = true;
        let radius = self.ctl.config().workspace_radius_m;
        let bad = target.pos_body_m.iter().flatten().any(|v| !v.is_finite())
            || target
                .pos_body_m
                .iter()
                .any(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() > radius);
        if bad {
            self.warn.warn(|| {
                format!(
                    "end-effector target {:?} rejected (non-finite or beyond {radius} m): holding the hands",
                    target.pos_body_m
                )
            });
            target = ArmTarget {
                pos_body_m: hands,
                vel_body_mps: None,
            };
        }
        let out = match j
            .ctl
            .step(&joints.q_rad, &joints.qd_radps, &frames, &target)
        {
            Ok(o) => o,
            Err(e) => {
                self.warn.warn(|| format!("joint state rejected: {e}"));
                return Ok(());
            }
        };
        self.cmd_out.publish(
            tick,
            ArmCommand {
                joint_torque_nm: out.torque_nm,
                joint_torques: 1,
                ..Default::default()
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_start_pose_then_tracks_then_relatches() {
        let start = [[0.35, 0.225, -0.515], [0.35, -0.225, -0.515]];
        let mut mode = TargetMode::Tracking;
        let t = choose_target(&mut mode, None, start);
        assert_eq!(t.pos_body_m, start);
        // Held pose does not follow the hands while still holding.
        let moved = [[0.30, 0.225, -0.515], [0.30, -0.225, -0.515]];
        assert_eq!(choose_target(&mut mode, None, moved).pos_body_m, start);
        let ee = shared_types::EeTargets {
            pos_body_m: moved,
            ..Default::default()
        };
        assert_eq!(choose_target(&mut mode, Some(&ee), start).pos_body_m, moved);
        assert_eq!(mode, TargetMode::Tracking);
        // Targets lost: latch where the hands are now.
        let now = [[0.32, 0.2, -0.5], [0.32, -0.2, -0.5]];
        assert_eq!(choose_target(&mut mode, None, now).pos_body_m, now);
        assert_eq!(mode, TargetMode::Holding(now));
    }

    #[test]
    fn shipped_robot_file_matches_defaults() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/robot.toml");
        assert_eq!(load_section(Some(&p)).unwrap(), ArmSection::default());
    }
}
