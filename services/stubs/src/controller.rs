//! `stub-controller`: tau = Kp phi + Kd phi' + Ki integral(phi) on the latest fresh state; zero
//! torque when stale. The integral is the state handed over in a hot-swap. Fault-injection flags
//! exercise the supervisor (crash after a while, hang, open a topic with the wrong type).

use clap::Parser;
use runtime::context::RuntimeArgs;
use runtime::{Context, LoopSpec};
use serde::{Deserialize, Serialize};
use shared_types::topics::{BALL_TORQUE, ROBOT_STATE};
use shared_types::{BallTorque, BallbotState, Qos};
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
#[command(
    name = "stub-controller",
    about = "PD(I) controller for the stub plant (test fixture)"
)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    #[arg(long, default_value_t = 200.0)]
    pub kp: f64,
    #[arg(long, default_value_t = 20.0)]
    pub kd: f64,
    #[arg(long, default_value_t = 0.0)]
    pub ki: f64,
    /// Loop rate [Hz]
    #[arg(long = "rate-hz", default_value_t = 500.0)]
    pub rate_hz: f64,
    /// Run on a fixed-rate clock instead of on each state's arrival
    #[arg(long)]
    pub periodic: bool,
    /// Fault injection: exit with status 3 after this many milliseconds
    #[arg(long)]
    pub crash_after_ms: Option<u64>,
    /// Fault injection: stop cycling (hang) after this many milliseconds
    #[arg(long)]
    pub hang_after_ms: Option<u64>,
    /// Fault injection: open robot/ball_torque with a wrong payload type (`--wrong-type true`)
    #[arg(long, action = clap::ArgAction::Set, default_value_t = false)]
    pub wrong_type: bool,
}

/// What a hot-swap hands over.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct ControllerState {
    pub integral: f64,
    pub cycles: u64,
}

pub fn main() -> std::process::ExitCode {
    let args = Args::parse();
    runtime::logging::init("stub-controller");
    crate::exit_on(run(args), "stub-controller")
}

fn run(args: Args) -> runtime::Result<runtime::RunOutcome> {
    let ctx = Context::new("stub-controller", &args.rt)?;
    if args.wrong_type {
        // A "new binary" whose message layout changed: opening must fail with a clear error.
        let _p = ctx.publisher_named::<BallbotState>(BALL_TORQUE.name(), &Qos::CONTROL)?;
    }
    let rate = ctx.rate_hz(args.rate_hz)?;
    let mut state_in = ctx.trigger_input(&ROBOT_STATE, Duration::from_millis(10))?;
    let mut torque_out = ctx.publisher(&BALL_TORQUE)?;
    let spec = if args.periodic {
        LoopSpec::periodic(rate)
    } else {
        LoopSpec::periodic(rate).trigger_on(&state_in)?
    };
    tracing::info!(
        "stub-controller up in domain '{}' ({})",
        ctx.domain().name(),
        ctx.mode()
    );
    let t0 = Instant::now();
    let mut st = ControllerState::default();
    ctx.run_stateful(spec, &mut st, |st, tick| {
        if args
            .crash_after_ms
            .is_some_and(|ms| t0.elapsed() > Duration::from_millis(ms))
        {
            eprintln!("stub-controller: injected crash");
            std::process::exit(3);
        }
        if args
            .hang_after_ms
            .is_some_and(|ms| t0.elapsed() > Duration::from_millis(ms))
        {
            eprintln!("stub-controller: injected hang");
            loop {
                std::thread::sleep(Duration::from_secs(1));
            }
        }
        let Some(s) = state_in.fresh(tick)? else {
            return Ok(());
        };
        st.integral += s.lean_rad[0] * tick.dt_s();
        st.cycles += 1;
        let t = BallTorque {
            torque_nm: [
                args.kp * s.lean_rad[0] + args.kd * s.lean_rate_radps[0] + args.ki * st.integral,
                0.0,
            ],
            // Carries the handed-over state so tests can see it continue across a swap.
            yaw_torque_nm: st.cycles as f64,
            state_seq: s.header.seq,
            state_stamp_ns: s.header.stamp_ns,
            state_recv_wall_ns: state_in.latest_recv_wall_ns().unwrap_or(0),
            ..Default::default()
        };
        torque_out.publish(tick, t)
    })
}
