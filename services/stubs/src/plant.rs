//! `stub-plant`: phi'' = w0^2 phi - k tau (+ noise), ball x'' = c tau, integrated at 1 kHz.

use crate::SplitMix;
use clap::Parser;
use runtime::context::RuntimeArgs;
use runtime::{Context, LoopSpec};
use shared_types::BallbotState;
use shared_types::topics::{BALL_TORQUE, ROBOT_STATE};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "stub-plant",
    about = "Linearised inverted-pendulum plant (test fixture)"
)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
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

pub fn main() -> std::process::ExitCode {
    let args = Args::parse();
    runtime::logging::init("stub-plant");
    crate::exit_on(run(args), "stub-plant")
}

fn run(args: Args) -> runtime::Result<runtime::RunOutcome> {
    let ctx = Context::new("stub-plant", &args.rt)?;
    let mut state_out = ctx.publisher(&ROBOT_STATE)?;
    let mut torque_in = ctx.input(&BALL_TORQUE, Duration::from_millis(args.torque_max_age_ms))?;
    let mut rng = SplitMix::new(ctx.seed());
    let mut p = Pendulum {
        lean_rad: args.initial_lean_rad,
        lean_rate_radps: 0.0,
        ball_pos_m: 0.0,
        ball_vel_mps: 0.0,
    };
    tracing::info!(
        "stub-plant up in domain '{}' ({})",
        ctx.domain().name(),
        ctx.mode()
    );
    ctx.run(LoopSpec::periodic(1000.0), |tick| {
        // Watchdog as a motor driver would do: a stale command is not applied.
        let torque = torque_in
            .fresh(tick)?
            .map(|t| t.torque_nm[0])
            .unwrap_or(0.0);
        p.step(torque, tick.dt_s());
        let mut s = BallbotState::default();
        s.lean_rad[0] = p.lean_rad + args.noise_rad * rng.normal();
        s.lean_rate_radps[0] = p.lean_rate_radps;
        s.ball_pos_m[0] = p.ball_pos_m;
        s.ball_vel_mps[0] = p.ball_vel_mps;
        state_out.publish(tick, s)
    })
}
