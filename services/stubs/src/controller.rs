//! `stub-controller`: tau = Kp phi + Kd phi' on the latest fresh state; zero torque when stale.

use clap::Parser;
use runtime::context::RuntimeArgs;
use runtime::{Context, LoopSpec};
use shared_types::BallTorque;
use shared_types::topics::{BALL_TORQUE, ROBOT_STATE};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(name = "stub-controller", about = "PD controller for the stub plant (test fixture)")]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    #[arg(long, default_value_t = 200.0)]
    pub kp: f64,
    #[arg(long, default_value_t = 20.0)]
    pub kd: f64,
    /// Loop rate [Hz]
    #[arg(long, default_value_t = 500.0)]
    pub rate_hz: f64,
}

pub fn main() -> std::process::ExitCode {
    let args = Args::parse();
    runtime::logging::init("stub-controller");
    crate::exit_on(run(args), "stub-controller")
}

fn run(args: Args) -> runtime::Result<runtime::RunOutcome> {
    let ctx = Context::new("stub-controller", &args.rt)?;
    let mut state_in = ctx.trigger_input(&ROBOT_STATE, Duration::from_millis(10))?;
    let mut torque_out = ctx.publisher(&BALL_TORQUE)?;
    let spec = LoopSpec::periodic(args.rate_hz).trigger_on(&state_in)?;
    tracing::info!("stub-controller up in domain '{}' ({})", ctx.domain().name(), ctx.mode());
    ctx.run(spec, |tick| {
        let Some(s) = state_in.fresh(tick)? else {
            return Ok(());
        };
        let mut t = BallTorque::default();
        t.torque_nm[0] = args.kp * s.lean_rad[0] + args.kd * s.lean_rate_radps[0];
        t.state_seq = s.header.seq;
        t.state_stamp_ns = s.header.stamp_ns;
        t.state_recv_wall_ns = state_in.latest_recv_wall_ns().unwrap_or(0);
        torque_out.publish(tick, t)
    })
}
