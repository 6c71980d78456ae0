//! `sim`: the plant as a service, the pipeline's clock master at the base rate (1 kHz).
//!
//! Every tick it applies the newest inputs and integrates one fixed RK4 step of [`Plant`]:
//! - `robot/ball_torque` through the motor-driver watchdog ([`crate::MotorWatchdog`]: a command is
//!   held while at most `watchdog.hold_s` (20 ms) old, then the drive applies zero), saturated at
//!   `sim.ball_torque_limit_nm`;
//! - `robot/arm_cmd` (held; zero force or torque once older than `sim.arm_command_max_age_s`, the
//!   arm drivers' own watchdog): hand forces for the force-source arms, joint torques for the
//!   multibody arms (`--arm-model multibody`); a command of the other kind is not executed (zero,
//!   with a warning): the arm drivers of one robot take one kind;
//! - `sim/disturbance`, applied while fresher than `sim.disturbance_max_age_s`.
//!
//! It publishes what the robot's own sensors measure (noisy, seeded by the run's seed):
//! `robot/state` and `robot/arm_state` at `sim.state_rate_hz` (500 Hz; the arm state half a
//! period later, so the balancer and the arm services wake in different base ticks; with the
//! multibody arms `robot/arm_joints` beside it, the encoders and joint torque sensors), `chair/odom` at
//! `sim.odometry_rate_hz` (a T265 on the chair), and the ground truth on `truth/robot` and
//! `truth/chair` at `sim.truth_rate_hz`, which no controller reads (tests/tests/plant.rs checks
//! the subscribers of the truth topics at run time).
//!
//! Outputs of tick k describe the plant at time k; inputs stamped k act from tick k+1 on, so the
//! lockstep pipeline has one base tick of actuation delay, like the real-time one (where the
//! torque arrives some tens of microseconds after the state and waits for the next tick).
//!
//! Sensor-to-torque latency (real time only, [`crate::latency`]): from the state's publication to
//! the torque's, read from the torque's header at the next tick.
//!
//! A tick is four named steps: [`SimNode::inputs`], [`SimNode::integrate`], the publishing of
//! each output topic due at this tick, and the latency report. Its settings (the truth files
//! resolved) are in [`crate::settings`].

use crate::ballbot::rotate_z;
use crate::latency::SensorToTorque;
use crate::resume::{CHECKPOINT_VERSION, SimCheckpoint, SimCheckpointRef};
use crate::settings::{SimSection, SimSettings, TruthFiles};
use crate::{
    ArmModelKind, ExternalBodyForce, Plant, PlantConfig, PlantInputs, PlantTruth, TorqueCommand,
};
use clap::Parser;
use nalgebra::Vector2;
use nodekit::{NodeArgs, Ports, Throttle};
use runtime::checkpoint::Checkpoint;
use runtime::{ClockMode, Context, Input, Launch, LoopSpec, Publisher, Tick};
use shared_types::topics::{
    ARM_COMMAND, ARM_JOINTS, ARM_STATE, BALL_TORQUE, BODY_DISTURBANCE, CHAIR_ODOMETRY, CHAIR_TRUTH,
    ROBOT_STATE, ROBOT_TRUTH,
};
use shared_types::{
    ArmCommand, ArmJoints, ArmState, BallTorque, BallbotState, BallbotTruth, BodyDisturbance,
    ChairOdometry, ChairTruth,
};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser, Debug, Clone)]
#[command(
    name = "sim",
    about = "The plant: ballbot + arms + wheelchair at 1 kHz (clock master)"
)]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Truth robot file: tables [ballbot], [noise], [watchdog], [sim] [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Truth chair file: tables [geometry], [friction] [default: built-in values]
    #[arg(long)]
    pub chair: Option<PathBuf>,
    /// Floor file: a [friction] table replacing the chair file's
    #[arg(long)]
    pub floor: Option<PathBuf>,
    /// Load file: table [load] (mass, CoM, inertia of chair + occupant) [default: 79.4 kg]
    #[arg(long)]
    pub load: Option<PathBuf>,
    /// Plant overlay: any of [ballbot], [noise], [geometry], [friction], [load], [arms], whose keys
    /// replace those of the files above (the experiment runner's randomized plant)
    #[arg(long)]
    pub plant: Option<PathBuf>,
    /// The arm model, replacing the robot file's `[arms] model`: `force-source` (massless, the
    /// task force at the handle) or `multibody` (7-DoF chains driven by joint torques)
    #[arg(long, value_enum)]
    pub arm_model: Option<ArmModelArg>,
    /// D: the shoulder centre's start behind the chair's rear axle, replacing the robot file's
    /// `[sim.initial] shoulder_behind_axle_m` (the multibody arms reach about 0.31 m ahead of the
    /// shoulder at handle height: 0.40 with them)
    #[arg(long)]
    pub shoulder_behind_axle_m: Option<f64>,
    /// The arm description for the multibody arms [default: the robot file's `[arms] description`,
    /// else config/arms.toml]
    #[arg(long)]
    pub arms: Option<PathBuf>,
    /// Write the sensor errors this run drew (scales, biases) to this JSON file at start-up (the
    /// experiment runner's per-seed record of what the sensors got wrong)
    #[arg(long)]
    pub sensor_errors_out: Option<PathBuf>,
}

/// `--arm-model`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmModelArg {
    ForceSource,
    Multibody,
}

impl Args {
    /// The truth files it names.
    pub fn truth_files(&self) -> TruthFiles<'_> {
        TruthFiles {
            robot: self.config.as_deref(),
            chair: self.chair.as_deref(),
            floor: self.floor.as_deref(),
            load: self.load.as_deref(),
            plant: self.plant.as_deref(),
        }
    }
}

/// Base ticks per period of an output at `rate_hz` (a `[sim]` setting).
fn ticks_per(launch: &Launch, rate_hz: f64, what: &str) -> runtime::Result<u64> {
    launch.ticks_per(rate_hz).map_err(|_| {
        runtime::Error::Setting(format!(
            "sim.{what} = {rate_hz} Hz does not divide the base rate {} Hz",
            launch.base_rate_hz()
        ))
    })
}

/// The publishers.
struct Outputs {
    state: Publisher<BallbotState>,
    arm: Publisher<ArmState>,
    /// Multibody arms only.
    arm_joints: Option<Publisher<ArmJoints>>,
    odom: Publisher<ChairOdometry>,
    robot_truth: Publisher<BallbotTruth>,
    chair_truth: Publisher<ChairTruth>,
}

/// Throttled warnings about bad inputs.
#[derive(Default)]
struct Warnings {
    torque: Throttle,
    disturbance: Throttle,
    gap: Throttle,
    checkpoint: Throttle,
    arm_command: Throttle,
}

/// The simulator service: the plant, its inputs and outputs.
pub struct SimNode {
    cfg: PlantConfig,
    s: SimSection,
    plant: Plant,
    /// Base ticks per period of `robot/state` (and `robot/arm_state`), `chair/odom`, the truth.
    every_state: u64,
    every_odom: u64,
    every_truth: u64,
    out: Outputs,
    torque_in: Input<BallTorque>,
    arm_cmd_in: Input<ArmCommand>,
    dist_in: Input<BodyDisturbance>,
    realtime: bool,
    latency: SensorToTorque,
    rate_hz: f64,
    base_ns: i64,
    dt_s: f64,
    /// Stamp of the first tick (plant time 0).
    t0_ns: Option<i64>,
    last_stamp_ns: Option<i64>,
    arm_was_fresh: bool,
    /// Commands that arrived on a tick without integration (the first) act from the next step.
    carry: PlantInputs,
    warn: Warnings,
    /// Real time: the world's state, written every tick, for a restarted sim to resume from.
    checkpoint: Option<Checkpoint>,
    /// Of the run's resolved plant settings: a checkpoint of another plant is not resumed.
    fingerprint: u64,
    /// The encoded checkpoint, kept between ticks.
    checkpoint_buf: Vec<u8>,
    /// Most base ticks the next tick integrates (more after a resume: the outage elapses).
    catch_up_steps: i64,
}

/// An overrun integrates at most this many missed base ticks (a stall is not replayed).
const MAX_CATCH_UP_STEPS: i64 = 100;
/// After a restart the outage elapses physically, up to this long [s].
const MAX_OUTAGE_S: f64 = 5.0;

impl SimNode {
    /// The state between two ticks (the checkpoint and the hot-swap snapshot).
    fn checkpoint_state(&self) -> SimCheckpointRef<'_> {
        SimCheckpointRef {
            version: CHECKPOINT_VERSION,
            fingerprint: self.fingerprint,
            t0_ns: self.t0_ns,
            last_stamp_ns: self.last_stamp_ns,
            carry: self.carry,
            arm_was_fresh: self.arm_was_fresh,
            plant: self.plant.snapshot(),
        }
    }

    /// Continues from a checkpoint's bytes; on an error nothing changed.
    fn resume_from(&mut self, bytes: &[u8]) -> Result<(), String> {
        let c = SimCheckpoint::decode(bytes, self.fingerprint)?;
        self.plant.restore(c.plant).map_err(|e| e.to_string())?;
        self.t0_ns = c.t0_ns;
        self.last_stamp_ns = c.last_stamp_ns;
        self.carry = c.carry;
        self.arm_was_fresh = c.arm_was_fresh;
        Ok(())
    }

    /// A restarted sim: the world where the killed one left it, if its checkpoint is valid.
    fn resume_after_restart(&mut self) {
        let Some(newest) = self.checkpoint.as_ref().and_then(Checkpoint::newest) else {
            tracing::warn!("restarted without a checkpoint: the world starts afresh");
            return;
        };
        match self.resume_from(&newest.1) {
            Ok(()) => {
                self.catch_up_steps = (MAX_OUTAGE_S / self.dt_s) as i64;
                let c = self.plant.truth().chair;
                tracing::info!(
                    "resumed the world from the checkpoint at plant time {:.3} s (chair at {:.2}, {:.2} m); the outage elapses on the next tick, without torque",
                    self.plant.time_s(),
                    c.pos_x_m,
                    c.pos_y_m
                );
            }
            Err(why) => tracing::warn!("checkpoint not used: {why}; the world starts afresh"),
        }
    }

    /// Real time: the world's state after this tick, for a successor (encoded into a kept
    /// buffer, borrowed from the plant: no allocation per tick).
    fn write_checkpoint(&mut self) {
        if self.checkpoint.is_none() {
            return;
        }
        let mut buf = std::mem::take(&mut self.checkpoint_buf);
        let written = self
            .checkpoint_state()
            .encode_into(&mut buf)
            .and_then(|()| {
                let c = self.checkpoint.as_mut().expect("checked above");
                c.write(&buf).map_err(|e| e.to_string())
            });
        self.checkpoint_buf = buf;
        if let Err(e) = written {
            self.warn
                .checkpoint
                .warn(|| format!("checkpoint not written: {e}"));
        }
    }

    /// Base ticks to integrate: one per tick; real time may have skipped some (overrun).
    fn steps_due(&mut self, tick: &Tick) -> i64 {
        let steps = match self.last_stamp_ns {
            None => 0,
            Some(l) => ((tick.stamp_ns - l) / self.base_ns).max(0),
        };
        self.last_stamp_ns = Some(tick.stamp_ns);
        let limit = std::mem::replace(&mut self.catch_up_steps, MAX_CATCH_UP_STEPS);
        if steps > limit {
            self.warn.gap.warn(|| {
                format!("the sim fell {steps} ticks behind; integrating only {limit} of them")
            });
            limit
        } else {
            steps
        }
    }

    /// The newest commands and disturbance; the disturbance force for the truth topic.
    fn inputs(&mut self, tick: &Tick) -> runtime::Result<(PlantInputs, [f64; 3])> {
        let t0 = *self.t0_ns.get_or_insert(tick.stamp_ns);
        let mut inputs = PlantInputs::default();
        for (t, _) in self.torque_in.take_all(tick)? {
            if self.realtime {
                self.latency.torque_read(&t);
            }
            inputs.torque = Some(self.torque_command(&t, t0));
        }
        let multibody = self.cfg.arms.model == ArmModelKind::Multibody;
        match self.arm_cmd_in.fresh(tick)? {
            Some(c) => {
                match (multibody, c.joint_torques == 1) {
                    (false, false) => inputs.arm_force_body_n = Some(c.force_body_n),
                    (true, true) => inputs.arm_torque_nm = Some(c.joint_torque_nm),
                    // The arm drivers cannot execute a command of the other kind: none.
                    (true, false) => {
                        self.warn.arm_command.warn(|| {
                            "arm command of hand forces, but the arms are multibody (joint torques): zero torque; run the arm service with --law joint".to_string()
                        });
                        inputs.arm_torque_nm = Some([[0.0; 7]; 2]);
                    }
                    (false, true) => {
                        self.warn.arm_command.warn(|| {
                            "arm command of joint torques, but the arms are force sources: zero force; run the sim with --arm-model multibody".to_string()
                        });
                        inputs.arm_force_body_n = Some([[0.0; 3]; 2]);
                    }
                }
                self.arm_was_fresh = true;
            }
            None if self.arm_was_fresh => {
                tracing::warn!("arm command stale: the arm drivers stop applying force");
                inputs.arm_force_body_n = Some([[0.0; 3]; 2]);
                inputs.arm_torque_nm = Some([[0.0; 7]; 2]);
                self.arm_was_fresh = false;
            }
            None => {}
        }
        let mut body_force = [0.0; 3];
        if let Some(d) = self.dist_in.fresh(tick)? {
            if (0.0..=3.0).contains(&d.height_m) {
                inputs.external_force = Some(ExternalBodyForce {
                    force_world_n: d.force_n,
                    height_above_floor_m: d.height_m,
                });
                body_force = d.force_n;
            } else {
                self.warn.disturbance.warn(|| {
                    format!(
                        "body disturbance at height {} m ignored: must be within [0, 3] m",
                        d.height_m
                    )
                });
            }
        }
        Ok((inputs, body_force))
    }

    /// A torque message through the motor driver's saturation, in plant time.
    fn torque_command(&mut self, t: &BallTorque, t0_ns: i64) -> TorqueCommand {
        let lim = self.s.ball_torque_limit_nm;
        let ylim = self.s.yaw_torque_limit_nm;
        if t.torque_nm.iter().any(|v| v.abs() > lim) || t.yaw_torque_nm.abs() > ylim {
            self.warn.torque.warn(|| {
                format!(
                    "ball torque command {:?} N m / yaw {} N m exceeds the drive limit {lim} / {ylim} N m: saturated",
                    t.torque_nm, t.yaw_torque_nm
                )
            });
        }
        TorqueCommand {
            stamp_s: (t.header.stamp_ns - t0_ns) as f64 * 1e-9,
            ball_torque_x_nm: t.torque_nm[0].clamp(-lim, lim),
            ball_torque_y_nm: t.torque_nm[1].clamp(-lim, lim),
            yaw_torque_nm: t.yaw_torque_nm.clamp(-ylim, ylim),
        }
    }

    /// Physics: commands act from the first step after they arrived, held over the step.
    fn integrate(&mut self, mut inputs: PlantInputs, steps: i64) -> runtime::Result<()> {
        inputs.torque = inputs.torque.or(self.carry.torque);
        inputs.arm_force_body_n = inputs.arm_force_body_n.or(self.carry.arm_force_body_n);
        inputs.arm_torque_nm = inputs.arm_torque_nm.or(self.carry.arm_torque_nm);
        self.carry = if steps == 0 {
            inputs
        } else {
            PlantInputs::default()
        };
        for i in 0..steps {
            let step_inputs = if i == 0 {
                inputs
            } else {
                PlantInputs {
                    external_force: inputs.external_force,
                    ..Default::default()
                }
            };
            let plant = &mut self.plant;
            plant.step(&step_inputs, self.dt_s).map_err(|e| {
                runtime::Error::step(format!("plant at t = {:.3} s", plant.time_s()), e)
            })?;
        }
        Ok(())
    }

    /// `chair/odom`: what the chair's tracking camera measures.
    fn publish_odometry(&mut self, tick: &Tick) -> runtime::Result<()> {
        let Some(o) = self.plant.measure_odometry() else {
            return Ok(());
        };
        // The camera's sample describes the chair `age` ago; its stamp says when.
        let age_ns = ((self.plant.time_s() - o.sample_time_s) * 1e9).round() as i64;
        self.out.odom.publish(
            tick,
            ChairOdometry {
                pose: [o.pos_x_m, o.pos_y_m, o.heading_rad],
                v_mps: o.v_mps,
                omega_radps: o.omega_radps,
                accel_w_mps2: o.accel_w_mps2,
                yaw_accel_radps2: o.yaw_accel_radps2,
                sample_stamp_ns: tick.stamp_ns - age_ns.max(0),
                ..Default::default()
            },
        )
    }

    /// `truth/robot` and `truth/chair` (evaluation only).
    fn publish_truth(
        &mut self,
        tick: &Tick,
        truth: &PlantTruth,
        body_force: [f64; 3],
    ) -> runtime::Result<()> {
        let r = &truth.robot;
        let yaw = r.yaw_rad;
        let hand_world = truth.arms.hand_force_body_n.map(|f| {
            let [x, y] = rotate_z(yaw, [f[0], f[1]]);
            [x, y, f[2]]
        });
        self.out.robot_truth.publish(
            tick,
            BallbotTruth {
                lean_rad: [r.lean_x_rad, r.lean_y_rad],
                lean_rate_radps: [r.lean_rate_x_radps, r.lean_rate_y_radps],
                com_lean_rad: [r.com_lean_x_rad, r.com_lean_y_rad],
                ball_pos_m: [r.ball_pos_x_m, r.ball_pos_y_m],
                ball_vel_mps: [r.ball_vel_x_mps, r.ball_vel_y_mps],
                yaw_rad: yaw,
                yaw_rate_radps: r.yaw_rate_radps,
                ball_torque_nm: [truth.applied_torque_nm[0], truth.applied_torque_nm[1]],
                hand_force_n: hand_world,
                body_force_n: body_force,
                ..Default::default()
            },
        )?;
        let c = &truth.chair;
        let (sh, ch) = c.heading_rad.sin_cos();
        let to_chair = |f: &[f64; 3]| Vector2::new(ch * f[0] + sh * f[1], -sh * f[0] + ch * f[1]);
        let w = self
            .cfg
            .geometry
            .handle_forces_to_wrench(to_chair(&hand_world[0]), to_chair(&hand_world[1]));
        self.out.chair_truth.publish(
            tick,
            ChairTruth {
                pose: [c.pos_x_m, c.pos_y_m, c.heading_rad],
                v_mps: c.v_mps,
                omega_radps: c.omega_radps,
                accel_w_mps2: truth.chair.accel_w_mps2,
                force_x_n: w.force_x_n,
                torque_o_nm: w.torque_z_nm,
                mass_kg: self.cfg.chair.mass_kg,
                com_w_m: [self.cfg.chair.com_x_m, self.cfg.chair.com_y_m],
                inertia_kgm2: self.cfg.chair.inertia_com_kgm2,
                ..Default::default()
            },
        )
    }

    /// `robot/arm_state`: the arms' joint encoders and torque sensors.
    fn publish_arm_state(&mut self, tick: &Tick) -> runtime::Result<()> {
        let arms = self.plant.measure_arms();
        self.out.arm.publish(
            tick,
            ArmState {
                hand_pos_body_m: arms.hand_pos_body_m,
                hand_vel_body_mps: arms.hand_vel_body_mps,
                hand_force_body_n: arms.hand_force_body_n,
                // The model's grasp holds: the hands never let go.
                grasping: 1,
                ..Default::default()
            },
        )?;
        if let (Some(j), Some(out)) = (self.plant.measure_arm_joints(), &mut self.out.arm_joints) {
            out.publish(
                tick,
                ArmJoints {
                    q_rad: j.q_rad,
                    qd_radps: j.qd_radps,
                    tau_sensed_nm: j.tau_sensed_nm,
                    ..Default::default()
                },
            )?;
        }
        Ok(())
    }

    /// `robot/state`: the IMU and the ball encoders.
    fn publish_robot_state(&mut self, tick: &Tick) -> runtime::Result<()> {
        let m = self.plant.measure_ballbot();
        let msg = BallbotState {
            lean_rad: [m.lean_x_rad, m.lean_y_rad],
            lean_rate_radps: [m.lean_rate_x_radps, m.lean_rate_y_radps],
            ball_pos_m: [m.ball_pos_x_m, m.ball_pos_y_m],
            ball_vel_mps: [m.ball_vel_x_mps, m.ball_vel_y_mps],
            yaw_rad: m.yaw_rad,
            yaw_rate_radps: m.yaw_rate_radps,
            ..Default::default()
        };
        let wall = runtime::clock::wall_ns();
        self.out.state.publish(tick, msg)?;
        self.latency
            .state_published(self.out.state.last_seq(), wall);
        Ok(())
    }
}

/// What the sim runs with: the run's truth ([`SimSettings`], what the metrics read) and its loop.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimRun {
    #[serde(flatten)]
    pub truth: SimSettings,
    /// The loop rate: the pipeline's base rate.
    pub rate_hz: f64,
    /// Base ticks per period of `robot/state` (and `robot/arm_state`), `chair/odom`, the truth.
    pub every_state: u64,
    pub every_odom: u64,
    pub every_truth: u64,
    /// `--sensor-errors-out`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_errors_out: Option<PathBuf>,
}

impl nodekit::Node for SimNode {
    const NAME: &'static str = "sim";
    type Args = Args;
    type Settings = SimRun;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<SimRun> {
        let mut truth = crate::settings::load_settings(args.truth_files(), launch.seed)?;
        if let Some(m) = args.arm_model {
            truth.plant.arms.model = match m {
                ArmModelArg::ForceSource => ArmModelKind::ForceSource,
                ArmModelArg::Multibody => ArmModelKind::Multibody,
            };
        }
        if let Some(p) = &args.arms {
            truth.plant.arms.description = Some(p.clone());
        }
        if let Some(d) = args.shoulder_behind_axle_m {
            if !(d.is_finite() && (0.0..=2.0).contains(&d)) {
                return Err(runtime::Error::Setting(format!(
                    "--shoulder-behind-axle-m {d}: must be within [0, 2] m"
                )));
            }
            truth.plant.initial.shoulder_behind_axle_m = d;
            truth.sim.initial.shoulder_behind_axle_m = d;
        }
        if truth.plant.arms.model == ArmModelKind::Multibody {
            // The arms' description and reach are checked here, before any port opens.
            Plant::new(truth.plant.clone())
                .map_err(|e| runtime::Error::Setting(format!("multibody arms: {e}")))?;
        }
        let base = launch.base_rate_hz();
        let rate = launch.rate_hz(base);
        if (rate * launch.base_period_ns as f64 - 1e9).abs() > 1e-3 {
            return Err(runtime::Error::Setting(format!(
                "the sim integrates at the base rate {base} Hz, not at {rate} Hz"
            )));
        }
        let s = &truth.sim;
        Ok(SimRun {
            every_state: ticks_per(launch, s.state_rate_hz, "state_rate_hz")?,
            every_odom: ticks_per(launch, s.odometry_rate_hz, "odometry_rate_hz")?,
            every_truth: ticks_per(launch, s.truth_rate_hz, "truth_rate_hz")?,
            rate_hz: rate,
            truth,
            sensor_errors_out: args.sensor_errors_out,
        })
    }

    fn ports(run: &SimRun) -> Ports {
        let s = &run.truth.sim;
        let p = Ports::new(run.rate_hz)
            .input(&BALL_TORQUE)
            .optional_input(&ARM_COMMAND)
            .optional_input(&BODY_DISTURBANCE)
            .output_at(&ROBOT_STATE, s.state_rate_hz)
            .output_at(&ARM_STATE, s.state_rate_hz)
            .output_at(&CHAIR_ODOMETRY, s.odometry_rate_hz)
            .output_at(&ROBOT_TRUTH, s.truth_rate_hz)
            .output_at(&CHAIR_TRUTH, s.truth_rate_hz);
        match run.truth.plant.arms.model {
            ArmModelKind::Multibody => p.output_at(&ARM_JOINTS, s.state_rate_hz),
            ArmModelKind::ForceSource => p,
        }
    }

    fn open(ctx: &Context, run: SimRun) -> runtime::Result<Self> {
        let cfg = run.truth.plant;
        let s = run.truth.sim;
        let plant = Plant::new(cfg.clone()).map_err(runtime::Error::config)?;
        let out = Outputs {
            state: ctx.publisher(&ROBOT_STATE)?,
            arm: ctx.publisher(&ARM_STATE)?,
            arm_joints: match cfg.arms.model {
                ArmModelKind::Multibody => Some(ctx.publisher(&ARM_JOINTS)?),
                ArmModelKind::ForceSource => None,
            },
            odom: ctx.publisher(&CHAIR_ODOMETRY)?,
            robot_truth: ctx.publisher(&ROBOT_TRUTH)?,
            chair_truth: ctx.publisher(&CHAIR_TRUTH)?,
        };
        // The watchdog judges the torque's age itself (hold, then zero), so the input never drops
        // it.
        let torque_in = ctx.input(&BALL_TORQUE, Duration::MAX)?;
        let arm_cmd_in = ctx.input(
            &ARM_COMMAND,
            Duration::from_secs_f64(s.arm_command_max_age_s),
        )?;
        let dist_in = ctx.input(
            &BODY_DISTURBANCE,
            Duration::from_secs_f64(s.disturbance_max_age_s),
        )?;
        tracing::info!(
            "sim up in domain '{}' ({}): load {} kg, ball torque limit {} N m, watchdog hold {} s",
            ctx.domain().name(),
            ctx.mode(),
            cfg.chair.mass_kg,
            s.ball_torque_limit_nm,
            cfg.watchdog.hold_s
        );
        let drawn = plant.sensors().drawn_errors_json();
        tracing::info!("sensor errors drawn for this run: {drawn}");
        if let Some(path) = &run.sensor_errors_out {
            write_sensor_errors(path, &drawn)?;
        }
        let base_ns = ctx.base_period_ns();
        let realtime = ctx.mode() == ClockMode::Realtime;
        // In lockstep the clock master's restart restarts the clock: nothing to resume.
        let checkpoint = realtime
            .then(|| Checkpoint::open(ctx.domain(), "sim"))
            .transpose()?;
        let fingerprint = crate::resume::fingerprint(&(&cfg, &s));
        let mut node = Self {
            latency: SensorToTorque::new(s.latency_window, ctx.latency_report()),
            realtime,
            rate_hz: run.rate_hz,
            every_state: run.every_state,
            every_odom: run.every_odom,
            every_truth: run.every_truth,
            base_ns,
            dt_s: base_ns as f64 * 1e-9,
            cfg,
            s,
            plant,
            out,
            torque_in,
            arm_cmd_in,
            dist_in,
            t0_ns: None,
            last_stamp_ns: None,
            arm_was_fresh: false,
            carry: PlantInputs::default(),
            warn: Warnings::default(),
            checkpoint,
            fingerprint,
            catch_up_steps: MAX_CATCH_UP_STEPS,
            checkpoint_buf: Vec::new(),
        };
        // A spare resumes when it takes over: the checkpoint of now is stale by then.
        if ctx.generation() > 0 && !ctx.is_spare() {
            node.resume_after_restart();
        }
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        Ok(LoopSpec::periodic(self.rate_hz))
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        let steps = self.steps_due(tick);
        let (inputs, body_force) = self.inputs(tick)?;
        self.integrate(inputs, steps)?;
        let k = tick.index;
        let truth = self.plant.truth();
        if k.is_multiple_of(self.every_odom) {
            self.publish_odometry(tick)?;
        }
        if k.is_multiple_of(self.every_truth) {
            self.publish_truth(tick, &truth, body_force)?;
        }
        // The hands at half a state period from the robot state (odd ticks at 500 Hz): the arm
        // and wrench services then wake in the other millisecond than the balancer, which keeps
        // the balancer's sensor-to-torque path free of contention on a 2-core machine.
        if (k + self.every_state / 2).is_multiple_of(self.every_state) {
            self.publish_arm_state(tick)?;
        }
        // The robot state last: nothing of this tick delays the balancer's wake-up after it.
        if k.is_multiple_of(self.every_state) {
            self.publish_robot_state(tick)?;
        }
        if self.realtime {
            self.latency.report();
        }
        self.write_checkpoint();
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, String> {
        let mut buf = Vec::new();
        self.checkpoint_state().encode_into(&mut buf)?;
        Ok(buf)
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        self.resume_from(snapshot)
    }

    /// A spare sim whose primary died: the world where the primary left it, as a restarted sim.
    fn took_over(&mut self) {
        if let Some(c) = self.checkpoint.as_mut() {
            c.continue_sequence();
        }
        self.resume_after_restart();
    }

    fn stopped(&mut self) {
        if self.realtime {
            self.latency.finish();
        }
        // A clean stop: nobody resumes this world.
        if let Some(c) = self.checkpoint.take() {
            c.remove();
        }
    }
}

/// Writes the drawn sensor errors whole (a temporary file renamed into place: a reader never
/// sees half a file).
fn write_sensor_errors(path: &std::path::Path, errors: &serde_json::Value) -> runtime::Result<()> {
    let text = serde_json::to_string_pretty(errors)
        .map_err(|e| runtime::Error::Setting(format!("encoding the sensor errors: {e}")))?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| {
            runtime::Error::Setting(format!(
                "--sensor-errors-out {}: cannot write it: {e}",
                path.display()
            ))
        })
}
