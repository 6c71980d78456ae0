//! `stub-controller`: tau = Kp phi + Kd phi' + Ki integral(phi) on the latest fresh state; zero
//! torque when stale. The integral is the state handed over in a hot-swap. Fault-injection flags
//! exercise the supervisor (crash after a while, hang, open a topic with the wrong type).

use clap::Parser;
use nodekit::{NodeArgs, Ports};
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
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
    pub node: NodeArgs,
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
    /// Fault injection: exit with status 3 after this many of this instance's own cycles (in
    /// lockstep a simulated time, however fast the machine runs the pipeline)
    #[arg(long)]
    pub crash_after_cycles: Option<u64>,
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

/// What the stub controller runs with (its flags, the loop rate resolved).
#[derive(Debug, Clone, Serialize)]
pub struct ControllerSettings {
    pub kp: f64,
    pub kd: f64,
    pub ki: f64,
    pub rate_hz: f64,
    pub periodic: bool,
    pub crash_after_ms: Option<u64>,
    pub crash_after_cycles: Option<u64>,
    pub hang_after_ms: Option<u64>,
    pub wrong_type: bool,
}

/// The stub controller.
pub struct StubController {
    s: ControllerSettings,
    state_in: Input<BallbotState>,
    torque_out: Publisher<BallTorque>,
    t0: Instant,
    st: ControllerState,
    /// Cycles of this instance (not handed over: a restarted instance counts from 0).
    own_cycles: u64,
}

impl StubController {
    /// The injected faults, due after their delay.
    fn inject_faults(&self) {
        let after =
            |ms: Option<u64>| ms.is_some_and(|ms| self.t0.elapsed() > Duration::from_millis(ms));
        let cycles_done = self
            .s
            .crash_after_cycles
            .is_some_and(|n| self.own_cycles >= n);
        if after(self.s.crash_after_ms) || cycles_done {
            eprintln!("stub-controller: injected crash");
            std::process::exit(3);
        }
        if after(self.s.hang_after_ms) {
            eprintln!("stub-controller: injected hang");
            loop {
                std::thread::sleep(Duration::from_secs(1));
            }
        }
    }
}

impl nodekit::Node for StubController {
    const NAME: &'static str = "stub-controller";
    type Args = Args;
    type Settings = ControllerSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(a: Args, launch: &Launch) -> runtime::Result<ControllerSettings> {
        Ok(ControllerSettings {
            kp: a.kp,
            kd: a.kd,
            ki: a.ki,
            rate_hz: launch.rate_hz(a.rate_hz),
            periodic: a.periodic,
            crash_after_ms: a.crash_after_ms,
            crash_after_cycles: a.crash_after_cycles,
            hang_after_ms: a.hang_after_ms,
            wrong_type: a.wrong_type,
        })
    }

    fn ports(s: &ControllerSettings) -> Ports {
        Ports::new(s.rate_hz)
            .input(&ROBOT_STATE)
            .output(&BALL_TORQUE)
    }

    fn open(ctx: &Context, s: ControllerSettings) -> runtime::Result<Self> {
        if s.wrong_type {
            // A "new binary" whose message layout changed: opening must fail with a clear error.
            let _p = ctx.publisher_named::<BallbotState>(BALL_TORQUE.name(), &Qos::CONTROL)?;
        }
        let node = Self {
            state_in: ctx.trigger_input(&ROBOT_STATE, Duration::from_millis(10))?,
            torque_out: ctx.publisher(&BALL_TORQUE)?,
            t0: Instant::now(),
            st: ControllerState::default(),
            own_cycles: 0,
            s,
        };
        tracing::info!(
            "stub-controller up in domain '{}' ({})",
            ctx.domain().name(),
            ctx.mode()
        );
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        let spec = LoopSpec::periodic(self.s.rate_hz);
        if self.s.periodic {
            Ok(spec)
        } else {
            spec.trigger_on(&self.state_in)
        }
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        self.inject_faults();
        let Some(s) = self.state_in.fresh(tick)? else {
            return Ok(());
        };
        let st = &mut self.st;
        st.integral += s.lean_rad[0] * tick.dt_s();
        st.cycles += 1;
        self.own_cycles += 1;
        let a = &self.s;
        let t = BallTorque {
            torque_nm: [
                a.kp * s.lean_rad[0] + a.kd * s.lean_rate_radps[0] + a.ki * st.integral,
                0.0,
            ],
            // Carries the handed-over state so tests can see it continue across a swap.
            yaw_torque_nm: st.cycles as f64,
            state_seq: s.header.seq,
            state_stamp_ns: s.header.stamp_ns,
            state_recv_wall_ns: self.state_in.latest_recv_wall_ns().unwrap_or(0),
            ..Default::default()
        };
        self.torque_out.publish(tick, t)
    }

    fn snapshot(&self) -> Result<Vec<u8>, String> {
        runtime::context::encode_snapshot(&self.st)
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        self.st = runtime::context::decode_snapshot(snapshot)?;
        Ok(())
    }
}
