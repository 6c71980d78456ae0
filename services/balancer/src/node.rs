//! `balancer`: the balancing controller as a service (500 Hz).
//!
//! Real time: the step runs the moment a new `robot/state` arrives (a trigger input), so the
//! sensor-to-torque path is one wake-up plus the controller; lockstep: every 2nd base tick.
//! Reads `robot/state` (max age `state_max_age_s`), `robot/arm_state` for the CoM compensation
//! (hand positions; without a fresh one the controller assumes hanging arms) and
//! `robot/lean_cmd` (max age `lean_command_max_age_s`). A fresh lean command is tracked (or,
//! with `hold_position = 1`, the ball is held in place); a stale or missing one returns the
//! robot upright and holds the ball where it is ([`crate::Balancer`]'s standing mode, reached
//! at `upright_return_rate_radps`). Without a fresh state nothing is published: the motor
//! driver holds the last torque for 20 ms, then zeroes it.
//!
//! Publishes `robot/ball_torque` naming the state it was computed from (`state_seq`,
//! `state_stamp_ns`, `state_recv_wall_ns`), for the sim's sensor-to-torque latency figure.

use crate::{
    Balancer, BalancerCommand, BalancerConfig, BalancerError, BalancerInput, BalancerState,
    LeanCommand,
};
use clap::Parser;
use nodekit::{ConfigError, ConfigFile, NodeArgs, Ports, Throttle, check_range};
use runtime::{Context, Freshness, Input, Launch, LoopSpec, Publisher, Tick};
use serde::{Deserialize, Serialize};
use shared_types::topics::{ARM_STATE, BALL_TORQUE, LEAN_COMMAND, ROBOT_STATE};
use shared_types::{ArmState, BallTorque, BallbotState};
use std::path::PathBuf;
use std::time::Duration;

/// Tables of the nominal robot file (`config/robot.toml`).
pub const ROBOT_TABLES: &[&str] = nodekit::nominal::ROBOT_FILE_TABLES;

#[derive(Parser, Debug)]
#[command(
    name = "balancer",
    about = "Balancing controller: tracks a CoM lean command, upright when it is stale"
)]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Nominal robot file; this service reads its [robot] and [balancer] tables [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// `[balancer]` of the robot file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BalancerSection {
    /// A state older than this is not balanced on (no torque: the motor watchdog takes over).
    pub state_max_age_s: f64,
    /// Hand positions older than this are ignored (CoM compensation assumes hanging arms).
    pub arm_state_max_age_s: f64,
    /// A lean command older than this is stale: the robot returns upright.
    pub lean_command_max_age_s: f64,
    /// Real time: poll for the next `robot/state` from this long [us] before it is due (one
    /// period after the last) instead of sleeping until its event (0: sleep). Saves the event
    /// wake-up on the sensor-to-torque path for up to 3 lead / period of a core (config/robot.toml:
    /// the measured trade).
    pub state_poll_lead_us: f64,
    /// The controller's gains (`[balancer.controller]`); its CoM model and ball radius come from the
    /// nominal `[robot]` table.
    pub controller: BalancerConfig,
}

impl Default for BalancerSection {
    fn default() -> Self {
        Self {
            state_max_age_s: 0.01,
            arm_state_max_age_s: 0.02,
            lean_command_max_age_s: 0.05,
            state_poll_lead_us: 50.0,
            controller: BalancerConfig::default(),
        }
    }
}

/// The controller's CoM model from the robot's nominal description.
pub fn com_model_of(r: &nodekit::nominal::NominalRobot) -> crate::ComModelConfig {
    crate::ComModelConfig {
        body_mass_without_arms_kg: r.body_mass_without_arms_kg,
        arm_mass_kg: r.arm_mass_kg,
        body_com_height_m: r.body_com_height_m,
        shoulder_lateral_m: r.shoulder_lateral_m,
        arm_com_fraction: r.arm_com_fraction,
        arm_nominal_com_below_shoulder_m: r.arm_nominal_com_below_shoulder_m,
    }
}

/// Reads and checks `[balancer]`, with the CoM model and ball radius of `[robot]`.
pub fn load_section(path: Option<&std::path::Path>) -> Result<BalancerSection, ConfigError> {
    let (file, robot) = nodekit::nominal::load_robot(path)?;
    let mut s: BalancerSection = nodekit::section_or_default(file.as_ref(), "balancer")?;
    s.controller.com_model = com_model_of(&robot);
    s.controller.ball_radius_m = robot.ball_radius_m;
    for (k, v) in [
        ("state_max_age_s", s.state_max_age_s),
        ("arm_state_max_age_s", s.arm_state_max_age_s),
        ("lean_command_max_age_s", s.lean_command_max_age_s),
    ] {
        check_range(file.as_ref(), "balancer", k, v, 0.0, 10.0)?;
    }
    check_range(
        file.as_ref(),
        "balancer",
        "state_poll_lead_us",
        s.state_poll_lead_us,
        0.0,
        900.0,
    )?;
    s.controller
        .validate()
        .map_err(|e| controller_error(file.as_ref(), &e))?;
    Ok(s)
}

fn controller_error(file: Option<&ConfigFile>, e: &BalancerError) -> ConfigError {
    let key = match e {
        BalancerError::InvalidConfig { name, .. } => *name,
        _ => "",
    };
    let com_model = [
        "body_mass_without_arms_kg",
        "arm_mass_kg",
        "body_com_height_m",
        "shoulder_lateral_m",
        "arm_com_fraction",
        "arm_nominal_com_below_shoulder_m",
    ];
    let table = if com_model.contains(&key) || key == "ball_radius_m" {
        "robot"
    } else {
        "balancer.controller"
    };
    nodekit::invalid_in(file, table, key, e)
}

/// Translates a lean-command message into the controller's command, or an error naming what
/// is out of range (the controller also clamps, this makes it visible).
pub fn command_from(
    msg: Option<&shared_types::LeanCommand>,
    limit_rad: f64,
) -> (BalancerCommand, Option<String>) {
    let Some(c) = msg else {
        return (BalancerCommand::default(), None);
    };
    let [fwd, left] = c.com_lean_body_rad;
    let warning = (fwd.abs() > limit_rad || left.abs() > limit_rad).then(|| {
        format!(
            "lean command [{:.2}, {:.2}] deg exceeds the limit {:.1} deg: clamped",
            fwd.to_degrees(),
            left.to_degrees(),
            limit_rad.to_degrees()
        )
    });
    let lean = (c.hold_position == 0).then_some(LeanCommand {
        com_lean_x_rad: fwd,
        com_lean_y_rad: left,
    });
    (
        BalancerCommand {
            lean,
            yaw_setpoint_rad: Some(c.yaw_rad),
            yaw_rate_setpoint_radps: c.yaw_rate_radps,
        },
        warning,
    )
}

/// What a hot-swap hands over: the controller's integrators, filters and latched hold point, and
/// which state was balanced on last (so the successor neither repeats nor skips one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BalancerSnapshot {
    pub controller: BalancerState,
    /// (sim generation, seq, stamp) of the last state balanced on.
    pub last_state: Option<(u32, u64, i64)>,
    pub was_fresh_cmd: bool,
}

/// The controller's live state (what a hot-swap hands over); its configuration is its own, not
/// the predecessor's.
pub struct BalancerLive {
    pub ctl: Balancer,
    pub last_state: Option<(u32, u64, i64)>,
    pub was_fresh_cmd: bool,
}

impl BalancerLive {
    fn snapshot(&self) -> Result<Vec<u8>, String> {
        runtime::context::encode_snapshot(&BalancerSnapshot {
            controller: self.ctl.state().clone(),
            last_state: self.last_state,
            was_fresh_cmd: self.was_fresh_cmd,
        })
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        let s: BalancerSnapshot = runtime::context::decode_snapshot(snapshot)?;
        self.ctl = Balancer::with_state(self.ctl.config().clone(), s.controller)
            .map_err(|e| e.to_string())?;
        self.last_state = s.last_state;
        self.was_fresh_cmd = s.was_fresh_cmd;
        Ok(())
    }
}

/// What the balancer runs with.
#[derive(Debug, Clone, Serialize)]
pub struct BalancerSettings {
    pub rate_hz: f64,
    pub section: BalancerSection,
}

/// The balancer service.
pub struct BalancerNode {
    pub live: BalancerLive,
    section: BalancerSection,
    rate_hz: f64,
    state_in: Input<BallbotState>,
    arm_in: Input<ArmState>,
    lean_in: Input<shared_types::LeanCommand>,
    torque_out: Publisher<BallTorque>,
    warn_cmd: Throttle,
    warn_step: Throttle,
}

impl BalancerNode {
    /// The controller's input from a state and the hands.
    fn input(s: &BallbotState, hands: Option<[[f64; 3]; 2]>) -> BalancerInput {
        BalancerInput {
            lean_x_rad: s.lean_rad[0],
            lean_y_rad: s.lean_rad[1],
            lean_rate_x_radps: s.lean_rate_radps[0],
            lean_rate_y_radps: s.lean_rate_radps[1],
            ball_pos_x_m: s.ball_pos_m[0],
            ball_pos_y_m: s.ball_pos_m[1],
            ball_vel_x_mps: s.ball_vel_mps[0],
            ball_vel_y_mps: s.ball_vel_mps[1],
            yaw_rad: s.yaw_rad,
            yaw_rate_radps: s.yaw_rate_radps,
            hand_pos_body_m: hands,
        }
    }

    /// The lean command of this tick (fresh, else upright), with its warnings.
    fn command(&mut self, tick: &Tick) -> runtime::Result<BalancerCommand> {
        let lean_msg = self.lean_in.get(tick)?;
        let fresh = matches!(lean_msg, Freshness::Fresh(_));
        if self.live.was_fresh_cmd && !fresh {
            tracing::warn!("lean command stale: returning upright and holding position");
        }
        self.live.was_fresh_cmd = fresh;
        let (cmd, warning) = command_from(
            lean_msg.fresh().as_ref(),
            self.section.controller.command_lean_limit_rad,
        );
        if let Some(w) = warning {
            self.warn_cmd.warn(|| w);
        }
        Ok(cmd)
    }
}

impl nodekit::Node for BalancerNode {
    const NAME: &'static str = "balancer";
    type Args = Args;
    type Settings = BalancerSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<BalancerSettings> {
        Ok(BalancerSettings {
            rate_hz: launch.rate_hz(500.0),
            section: load_section(args.config.as_deref())?,
        })
    }

    fn ports(s: &BalancerSettings) -> Ports {
        Ports::new(s.rate_hz)
            .input(&ROBOT_STATE)
            .optional_input(&ARM_STATE)
            .optional_input(&LEAN_COMMAND)
            .output(&BALL_TORQUE)
    }

    fn open(ctx: &Context, s: BalancerSettings) -> runtime::Result<Self> {
        let section = s.section;
        let mut controller = section.controller.clone();
        // Only a cold start finds the robot placed at rest; a restart may find it leaning on
        // purpose.
        controller.com_bias_calibrate_at_start &= ctx.generation() == 0;
        let ctl = Balancer::new(controller).map_err(runtime::Error::config)?;
        let node = Self {
            state_in: ctx.trigger_input(
                &ROBOT_STATE,
                Duration::from_secs_f64(section.state_max_age_s),
            )?,
            arm_in: ctx.input(
                &ARM_STATE,
                Duration::from_secs_f64(section.arm_state_max_age_s),
            )?,
            lean_in: ctx.input(
                &LEAN_COMMAND,
                Duration::from_secs_f64(section.lean_command_max_age_s),
            )?,
            torque_out: ctx.publisher(&BALL_TORQUE)?,
            live: BalancerLive {
                ctl,
                last_state: None,
                was_fresh_cmd: false,
            },
            section,
            rate_hz: s.rate_hz,
            warn_cmd: Throttle::default(),
            warn_step: Throttle::default(),
        };
        tracing::info!(
            "balancer up in domain '{}' ({}), generation {}",
            ctx.domain().name(),
            ctx.mode(),
            ctx.generation()
        );
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        let spec = LoopSpec::periodic(self.rate_hz).trigger_on(&self.state_in)?;
        let lead_us = self.section.state_poll_lead_us;
        Ok(if lead_us > 0.0 {
            spec.spin_before_trigger(Duration::from_secs_f64(lead_us * 1e-6))
        } else {
            spec
        })
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        let Some(s) = self.state_in.fresh(tick)? else {
            return Ok(());
        };
        let h = s.header;
        // Each state is balanced on once: repeating a torque for an old state would keep the
        // motor watchdog fed while the sensor stream is dead.
        let dt = match self.live.last_state {
            Some((g, seq, _)) if g == h.generation && seq == h.seq => return Ok(()),
            Some((g, _, stamp)) if g == h.generation => (h.stamp_ns - stamp) as f64 * 1e-9,
            _ => tick.dt_s(),
        };
        self.live.last_state = Some((h.generation, h.seq, h.stamp_ns));
        if dt <= 0.0 {
            return Ok(());
        }
        let hands = self.arm_in.fresh(tick)?.map(|a| a.hand_pos_body_m);
        let cmd = self.command(tick)?;
        let input = Self::input(&s, hands);
        // A gap longer than the controller accepts (a stalled sim) integrates as its maximum.
        let max_dt = self.section.controller.max_dt_s;
        let out = match self.live.ctl.step(&input, &cmd, dt.min(max_dt)) {
            Ok(o) => o,
            Err(e) => {
                self.warn_step
                    .warn(|| format!("state {} not balanced on: {e}", h.seq));
                return Ok(());
            }
        };
        self.torque_out.publish(
            tick,
            BallTorque {
                torque_nm: [out.ball_torque_x_nm, out.ball_torque_y_nm],
                yaw_torque_nm: out.yaw_torque_nm,
                state_seq: h.seq,
                state_stamp_ns: h.stamp_ns,
                state_recv_wall_ns: self.state_in.latest_recv_wall_ns().unwrap_or(0),
                ..Default::default()
            },
        )
    }

    fn snapshot(&self) -> Result<Vec<u8>, String> {
        self.live.snapshot()
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        self.live.restore(snapshot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leaning_input() -> BalancerInput {
        BalancerInput {
            lean_x_rad: 0.01,
            lean_y_rad: -0.005,
            lean_rate_x_radps: 0.02,
            lean_rate_y_radps: 0.0,
            ball_pos_x_m: 0.03,
            ball_pos_y_m: 0.01,
            ball_vel_x_mps: 0.05,
            ball_vel_y_mps: 0.0,
            yaw_rad: 0.1,
            yaw_rate_radps: 0.0,
            hand_pos_body_m: None,
        }
    }

    #[test]
    fn handover_continues_the_controller_under_the_successors_config() {
        let mut old = BalancerLive {
            ctl: Balancer::new(BalancerConfig::default()).unwrap(),
            last_state: Some((0, 41, 82_000_000)),
            was_fresh_cmd: true,
        };
        for _ in 0..50 {
            old.ctl
                .step(&leaning_input(), &BalancerCommand::default(), 0.002)
                .unwrap();
        }
        assert_ne!(old.ctl.state(), &BalancerState::default());
        let new_cfg = BalancerConfig {
            com_ki_nm_per_ms: 30.0,
            ..BalancerConfig::default()
        };
        let mut new = BalancerLive {
            ctl: Balancer::new(new_cfg.clone()).unwrap(),
            last_state: None,
            was_fresh_cmd: false,
        };
        new.restore(&old.snapshot().unwrap()).unwrap();
        assert_eq!(new.ctl.state(), old.ctl.state());
        assert_eq!(new.ctl.config(), &new_cfg);
        assert_eq!(new.last_state, old.last_state);
        assert!(new.was_fresh_cmd);
        // A corrupt snapshot is refused and changes nothing.
        let before = new.ctl.state().clone();
        assert!(new.restore(&[1, 2, 3]).is_err());
        assert_eq!(new.ctl.state(), &before);
    }

    #[test]
    fn commands_map_and_out_of_range_is_reported() {
        let (c, w) = command_from(None, 0.17);
        assert_eq!(c, BalancerCommand::default());
        assert!(w.is_none());
        let mut m = shared_types::LeanCommand {
            com_lean_body_rad: [0.05, -0.01],
            yaw_rad: 0.3,
            yaw_rate_radps: -0.12,
            ..Default::default()
        };
        let (c, w) = command_from(Some(&m), 0.17);
        assert_eq!(
            c.lean,
            Some(LeanCommand {
                com_lean_x_rad: 0.05,
                com_lean_y_rad: -0.01
            })
        );
        assert_eq!(c.yaw_setpoint_rad, Some(0.3));
        assert_eq!(c.yaw_rate_setpoint_radps, -0.12);
        assert!(w.is_none());
        m.hold_position = 1;
        assert_eq!(command_from(Some(&m), 0.17).0.lean, None);
        m.com_lean_body_rad = [0.5, 0.0];
        let w = command_from(Some(&m), 0.17).1.unwrap();
        assert!(w.contains("28.65") && w.contains("limit 9.7"), "{w}");
    }

    #[test]
    fn shipped_robot_file_matches_defaults_and_errors_are_located() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/robot.toml");
        assert_eq!(load_section(Some(&p)).unwrap(), BalancerSection::default());
        let dir = std::env::temp_dir().join(format!("balancer-node-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("robot.toml");
        std::fs::write(&f, "[balancer]\nlean_command_max_age_s = 0.05\n\n[balancer.controller]\ncom_kp_nm_per_m = -1.0\n").unwrap();
        let e = load_section(Some(&f)).unwrap_err().to_string();
        assert!(
            e.contains(
                "robot.toml:5: balancer.controller.com_kp_nm_per_m: invalid balancer config"
            ),
            "{e}"
        );
        std::fs::write(&f, "[robot]\narm_com_fraction = 2.0\n").unwrap();
        let e = load_section(Some(&f)).unwrap_err().to_string();
        assert!(e.contains(":2: robot.arm_com_fraction"), "{e}");
        // The CoM model is the nominal [robot] table's, not a table of the balancer's own.
        std::fs::write(&f, "[balancer.controller.com_model]\narm_mass_kg = 12.0\n").unwrap();
        assert!(load_section(Some(&f)).is_err());
        std::fs::write(&f, "[robot]\narm_mass_kg = 11.0\n").unwrap();
        assert_eq!(
            load_section(Some(&f))
                .unwrap()
                .controller
                .com_model
                .arm_mass_kg,
            11.0
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
