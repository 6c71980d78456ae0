//! `stub-plant`: phi'' = w0^2 phi - k tau (+ noise), ball x'' = c tau, integrated at 1 kHz.

use crate::SplitMix;
use clap::Parser;
use nodekit::{NodeArgs, Ports};
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
use serde::Serialize;
use shared_types::topics::{BALL_TORQUE, ROBOT_STATE};
use shared_types::{BallTorque, BallbotState};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "stub-plant",
    about = "Linearised inverted-pendulum plant (test fixture)"
)]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Initial lean [rad]
    #[arg(long, default_value_t = 0.02)]
    pub initial_lean_rad: f64,
    /// Standard deviation of the lean sensor noise [rad]
    #[arg(long, default_value_t = 0.001)]
    pub noise_rad: f64,
    /// Torque commands older than this are zeroed [ms]
    #[arg(long, default_value_t = 20)]
    pub torque_max_age_ms: u64,
}

/// Plant state and parameters.
#[derive(Debug, Clone)]
pub struct Pendulum {
    pub lean_rad: f64,
    pub lean_rate_radps: f64,
    pub ball_pos_m: f64,
    pub ball_vel_mps: f64,
}

pub const W0_SQ: f64 = 43.6;
pub const K_TORQUE: f64 = 0.5;
pub const C_BALL: f64 = 0.05;

impl Pendulum {
    pub fn step(&mut self, torque_nm: f64, dt: f64) {
        let acc = W0_SQ * self.lean_rad - K_TORQUE * torque_nm;
        self.lean_rate_radps += acc * dt;
        self.lean_rad += self.lean_rate_radps * dt;
        self.ball_vel_mps += C_BALL * torque_nm * dt;
        self.ball_pos_m += self.ball_vel_mps * dt;
    }
}

/// What the stub plant runs with.
#[derive(Debug, Clone, Serialize)]
pub struct PlantSettings {
    pub initial_lean_rad: f64,
    pub noise_rad: f64,
    pub torque_max_age_ms: u64,
    pub seed: u64,
}

/// The stub plant, clock master at a fixed 1 kHz.
pub struct StubPlant {
    p: Pendulum,
    noise_rad: f64,
    rng: SplitMix,
    state_out: Publisher<BallbotState>,
    torque_in: Input<BallTorque>,
}

/// The plant's fixed loop rate.
const RATE_HZ: f64 = 1000.0;

impl nodekit::Node for StubPlant {
    const NAME: &'static str = "stub-plant";
    type Args = Args;
    type Settings = PlantSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(a: Args, launch: &Launch) -> runtime::Result<PlantSettings> {
        Ok(PlantSettings {
            initial_lean_rad: a.initial_lean_rad,
            noise_rad: a.noise_rad,
            torque_max_age_ms: a.torque_max_age_ms,
            seed: launch.seed,
        })
    }

    fn ports(_: &PlantSettings) -> Ports {
        Ports::new(RATE_HZ)
            .optional_input(&BALL_TORQUE)
            .output(&ROBOT_STATE)
    }

    fn open(ctx: &Context, s: PlantSettings) -> runtime::Result<Self> {
        let node = Self {
            state_out: ctx.publisher(&ROBOT_STATE)?,
            torque_in: ctx.input(&BALL_TORQUE, Duration::from_millis(s.torque_max_age_ms))?,
            rng: SplitMix::new(s.seed),
            noise_rad: s.noise_rad,
            p: Pendulum {
                lean_rad: s.initial_lean_rad,
                lean_rate_radps: 0.0,
                ball_pos_m: 0.0,
                ball_vel_mps: 0.0,
            },
        };
        tracing::info!(
            "stub-plant up in domain '{}' ({})",
            ctx.domain().name(),
            ctx.mode()
        );
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        Ok(LoopSpec::periodic(RATE_HZ))
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        // Watchdog as a motor driver would do: a stale command is not applied.
        let torque = self
            .torque_in
            .fresh(tick)?
            .map(|t| t.torque_nm[0])
            .unwrap_or(0.0);
        let p = &mut self.p;
        p.step(torque, tick.dt_s());
        let mut s = BallbotState::default();
        s.lean_rad[0] = p.lean_rad + self.noise_rad * self.rng.normal();
        s.lean_rate_radps[0] = p.lean_rate_radps;
        s.ball_pos_m[0] = p.ball_pos_m;
        s.ball_vel_mps[0] = p.ball_vel_mps;
        self.state_out.publish(tick, s)
    }
}
