//! A service's runtime context and its loop.

use crate::clock::{ClockMode, Tick, monotonic_ns};
use crate::domain::Domain;
use crate::error::{Error, Result};
use crate::health::{self, HealthState, LatencyReport};
use crate::lockstep::{self, LockstepSettings, Master, ParticipantPort, Wake};
use crate::pubsub::{Input, MuteSwitch, Publisher, StaleSlot, Stamping, Subscriber, WakeHandle};
use crate::signals::ShutdownFlag;
use crate::swap::{HotStandbyOf, SwapPort};
use iceoryx2::prelude::*;
use serde::{Serialize, de::DeserializeOwned};
use shared_types::header::FLAG_CLOCK_SOURCE;
use shared_types::messages::health_state;
use shared_types::{Health, Message, Qos, Topic};
use std::cell::RefCell;
use std::rc::Rc;
use std::time::Duration;

/// A muted hot standby looks at its primary this long before each tick it expects (plus the
/// trigger's spin lead): one found gone unmutes there and spins into that tick, so its first
/// output comes when the primary's would have rather than one timer or event wake-up later
/// (50-300 us on this 2-core VM). Costs the standby one extra wake-up per tick.
const STANDBY_LOOK_AHEAD_NS: i64 = 300_000;

/// Command-line settings every service binary accepts (flattened into its own clap parser).
/// Each falls back to the environment the orchestrator sets, then to a default.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RuntimeArgs {
    /// iceoryx2 domain (prefix) to join [env: BALLBOT_DOMAIN, default: ballbot]
    #[arg(long)]
    pub domain: Option<String>,
    /// Run on the lockstep clock [env: BALLBOT_CLOCK=lockstep]
    #[arg(long, conflicts_with = "realtime")]
    pub lockstep: bool,
    /// Run in real time (default) [env: BALLBOT_CLOCK=realtime]
    #[arg(long)]
    pub realtime: bool,
    /// Instance name (default: the service's own) [env: BALLBOT_SERVICE]
    #[arg(long)]
    pub name: Option<String>,
    /// Generation stamped into every header [env: BALLBOT_GENERATION, default 0]
    #[arg(long)]
    pub generation: Option<u32>,
    /// Noise seed [env: BALLBOT_SEED, default 1]
    #[arg(long)]
    pub seed: Option<u64>,
    /// Base tick rate of the pipeline [env: BALLBOT_BASE_RATE_HZ, default 1000]
    #[arg(long)]
    pub base_rate_hz: Option<f64>,
}

/// How a loop ended. Both mean a clean exit (status 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunOutcome {
    /// SIGINT/SIGTERM.
    Shutdown,
    /// The lockstep run reached its duration.
    Completed,
}

/// When a loop's step runs.
pub struct LoopSpec {
    rate_hz: f64,
    trigger: Option<WakeHandle>,
    watch: Vec<WakeHandle>,
    spin_ns: Option<i64>,
}

impl LoopSpec {
    /// A fixed-rate loop.
    pub fn periodic(rate_hz: f64) -> Self {
        Self {
            rate_hz,
            trigger: None,
            watch: Vec::new(),
            spin_ns: None,
        }
    }

    /// Real time, with a trigger: poll the trigger input instead of sleeping from `lead` before
    /// its next expected arrival (the last arrival plus one period) until `2 lead` after it, then
    /// sleep again. An event wake-up costs tens of microseconds on a virtual machine; polling
    /// sees the message within a microsecond, at the price of about lead / period of a core.
    pub fn spin_before_trigger(mut self, lead: Duration) -> Self {
        self.spin_ns = Some(lead.as_nanos().min(i64::MAX as u128) as i64);
        self
    }

    /// Real time: run the step as soon as `input` receives a message (lowest latency), at most
    /// at `rate_hz`. Lockstep: run at `rate_hz` like a periodic loop. The input must have been
    /// opened with [`Context::trigger_input`].
    pub fn trigger_on<T: Message>(mut self, input: &Input<T>) -> Result<Self> {
        self.trigger = Some(input.wake_handle().ok_or_else(|| {
            Error::Setting(format!(
                "input '{}' was not opened with trigger_input",
                input.topic()
            ))
        })?);
        Ok(self)
    }

    /// Real time: drain `input` the moment it receives (accurate receive timestamps) without
    /// running the step. The input must have been opened with [`Context::trigger_input`].
    pub fn watch<T: Message>(mut self, input: &Input<T>) -> Result<Self> {
        self.watch.push(input.wake_handle().ok_or_else(|| {
            Error::Setting(format!(
                "input '{}' was not opened with trigger_input",
                input.topic()
            ))
        })?);
        Ok(self)
    }
}

/// What one service instance is told when it starts: its command line, else the environment
/// the orchestrator sets (`BALLBOT_*`), else defaults. Resolved without touching iceoryx2, so a
/// service can resolve its settings (and print what it would open, `--describe`) before, or
/// without, joining its domain.
#[derive(Debug, Clone)]
pub struct Launch {
    pub service: String,
    pub domain: Domain,
    pub mode: ClockMode,
    pub generation: u32,
    pub seed: u64,
    pub base_period_ns: i64,
    /// The loop rate the orchestrator configured (`BALLBOT_RATE_HZ`).
    rate_hz: Option<f64>,
    lockstep: LockstepSettings,
    rt_priority: Option<i32>,
    /// Started as the standby half of a hot-swap (`BALLBOT_STANDBY=1`).
    standby: bool,
    /// Started by an orchestrator that supervises it (`BALLBOT_SUPERVISED=1`): it expects the
    /// supervisor's heartbeat and knows when it lost it.
    pub supervised: bool,
    /// Started as a hot standby of this primary (`BALLBOT_HOT_STANDBY_PID` / `_OF`).
    hot_standby: Option<HotStandbyOf>,
    /// A service with a hot standby: the primary's snapshot every this many cycles
    /// (`BALLBOT_STANDBY_SYNC_TICKS`; 0 or unset: none).
    standby_sync_ticks: u64,
}

/// The hot standby's primary from the environment: both variables or neither.
fn hot_standby_from_env(mode: ClockMode) -> Result<Option<HotStandbyOf>> {
    let pid = env_parse::<i32>("BALLBOT_HOT_STANDBY_PID")?;
    let of = env_parse::<u32>("BALLBOT_HOT_STANDBY_OF")?;
    match (pid, of) {
        (None, None) => Ok(None),
        (Some(pid), Some(g)) if pid > 0 => {
            if mode != ClockMode::Realtime {
                return Err(Error::Setting(
                    "a hot standby (BALLBOT_HOT_STANDBY_PID) runs in real time only".into(),
                ));
            }
            Ok(Some(HotStandbyOf {
                primary_pid: pid,
                primary_generation: g,
                spare: std::env::var("BALLBOT_HOT_STANDBY_SPARE").is_ok_and(|v| v == "1"),
            }))
        }
        (Some(pid), Some(_)) => Err(Error::Setting(format!(
            "BALLBOT_HOT_STANDBY_PID={pid} is not a process id"
        ))),
        _ => Err(Error::Setting(
            "a hot standby needs both BALLBOT_HOT_STANDBY_PID and BALLBOT_HOT_STANDBY_OF".into(),
        )),
    }
}

impl Launch {
    /// The launch of service `default_name` (`--name` or `BALLBOT_SERVICE` rename the instance).
    pub fn resolve(default_name: &str, args: &RuntimeArgs) -> Result<Self> {
        let service = match &args.name {
            Some(n) => n.clone(),
            None => std::env::var("BALLBOT_SERVICE").unwrap_or_else(|_| default_name.to_string()),
        };
        let domain = Domain::resolve(args.domain.as_deref())?;
        let mode = if args.lockstep {
            ClockMode::Lockstep
        } else if args.realtime {
            ClockMode::Realtime
        } else {
            env_parse::<ClockMode>("BALLBOT_CLOCK")?.unwrap_or(ClockMode::Realtime)
        };
        let generation = match args.generation {
            Some(g) => g,
            None => env_parse("BALLBOT_GENERATION")?.unwrap_or(0),
        };
        let seed = match args.seed {
            Some(s) => s,
            None => env_parse("BALLBOT_SEED")?.unwrap_or(1),
        };
        let base_rate: f64 = match args.base_rate_hz {
            Some(r) => r,
            None => env_parse("BALLBOT_BASE_RATE_HZ")?.unwrap_or(1000.0),
        };
        if !(base_rate.is_finite() && base_rate > 0.0 && base_rate <= 100_000.0) {
            return Err(Error::Setting(format!(
                "BALLBOT_BASE_RATE_HZ={base_rate} is out of range"
            )));
        }
        let base_period_ns = (1e9 / base_rate).round() as i64;
        Ok(Self {
            service,
            domain,
            mode,
            generation,
            seed,
            base_period_ns,
            rate_hz: env_parse("BALLBOT_RATE_HZ")?,
            lockstep: lockstep::settings_from_env(base_period_ns)?,
            rt_priority: env_parse::<i32>("BALLBOT_RT_PRIORITY")?,
            standby: std::env::var("BALLBOT_STANDBY")
                .map(|v| v == "1")
                .unwrap_or(false),
            supervised: std::env::var("BALLBOT_SUPERVISED")
                .map(|v| v == "1")
                .unwrap_or(false),
            hot_standby: hot_standby_from_env(mode)?,
            standby_sync_ticks: env_parse("BALLBOT_STANDBY_SYNC_TICKS")?.unwrap_or(0),
        })
    }

    /// Started as a hot standby (muted until its primary is gone).
    pub fn is_hot_standby(&self) -> bool {
        self.hot_standby.is_some()
    }

    /// The loop rate the orchestrator configured, else `default`.
    pub fn rate_hz(&self, default: f64) -> f64 {
        self.rate_hz.unwrap_or(default)
    }

    /// The pipeline's base rate.
    pub fn base_rate_hz(&self) -> f64 {
        1e9 / self.base_period_ns as f64
    }

    /// Base ticks per period of something at `rate_hz`: an error unless the rate divides the base
    /// rate by a whole number.
    pub fn ticks_per(&self, rate_hz: f64) -> Result<u64> {
        ticks_per(self.base_period_ns, rate_hz)
    }
}

fn ticks_per(base_period_ns: i64, rate_hz: f64) -> Result<u64> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Setting(format!("{rate_hz} Hz must be positive")));
    }
    let p = 1e9 / rate_hz / base_period_ns as f64;
    let r = p.round();
    if r < 1.0 || (p - r).abs() > 1e-6 {
        return Err(Error::Setting(format!(
            "{rate_hz} Hz is not the base rate {} Hz divided by a whole number",
            1e9 / base_period_ns as f64
        )));
    }
    Ok(r as u64)
}

/// A topic a service opened, as its context saw it (checked against what it declared).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OpenedPort {
    pub topic: String,
    pub type_name: &'static str,
    /// A publisher (else an input or subscriber).
    pub output: bool,
}

/// Everything a service needs from the runtime.
pub struct Context {
    service: String,
    domain: Domain,
    node: Node<ipc::Service>,
    mode: ClockMode,
    generation: u32,
    seed: u64,
    base_period_ns: i64,
    rate_hz: Option<f64>,
    shutdown: ShutdownFlag,
    lockstep: LockstepSettings,
    stale: Rc<RefCell<Vec<bool>>>,
    latency: LatencyReport,
    /// Started as the standby half of a hot-swap (`BALLBOT_STANDBY=1`).
    standby: bool,
    /// Started by a supervising orchestrator (`BALLBOT_SUPERVISED=1`).
    supervised: bool,
    hot_standby: Option<HotStandbyOf>,
    standby_sync_ticks: u64,
    mute: MuteSwitch,
    /// Lockstep: the master's count of dropped participants, as last announced.
    lockstep_dropped: std::cell::Cell<u32>,
    opened: RefCell<Vec<OpenedPort>>,
}

fn env_parse<T: std::str::FromStr>(var: &str) -> Result<Option<T>> {
    match std::env::var(var) {
        Ok(v) => v
            .parse()
            .map(Some)
            .map_err(|_| Error::Setting(format!("{var}='{v}' cannot be parsed"))),
        Err(_) => Ok(None),
    }
}

impl Context {
    /// Builds the context of service `default_name`: installs the signal handlers, joins the
    /// domain, reads the clock mode and generation.
    pub fn new(default_name: &str, args: &RuntimeArgs) -> Result<Self> {
        Self::launch(Launch::resolve(default_name, args)?)
    }

    /// The context of a resolved launch, with the signal handlers installed.
    pub fn launch(launch: Launch) -> Result<Self> {
        let shutdown = ShutdownFlag::install().map_err(Error::io("installing signal handlers"))?;
        Self::launch_with_shutdown(launch, shutdown)
    }

    /// As `new`, with a caller-owned shutdown flag (embedding a participant in another process).
    pub fn with_shutdown(
        default_name: &str,
        args: &RuntimeArgs,
        shutdown: ShutdownFlag,
    ) -> Result<Self> {
        Self::launch_with_shutdown(Launch::resolve(default_name, args)?, shutdown)
    }

    fn launch_with_shutdown(l: Launch, shutdown: ShutdownFlag) -> Result<Self> {
        if l.mode == ClockMode::Realtime
            && let Some(p) = l.rt_priority
        {
            set_fifo_priority(check_fifo_priority(p)?);
        }
        let node = l.domain.node(&l.service)?;
        Ok(Self {
            service: l.service,
            domain: l.domain,
            node,
            mode: l.mode,
            generation: l.generation,
            seed: l.seed,
            base_period_ns: l.base_period_ns,
            rate_hz: l.rate_hz,
            shutdown,
            lockstep: l.lockstep,
            stale: Rc::new(RefCell::new(Vec::new())),
            latency: LatencyReport::default(),
            standby: l.standby,
            supervised: l.supervised,
            mute: Rc::new(std::cell::Cell::new(l.standby || l.hot_standby.is_some())),
            hot_standby: l.hot_standby,
            standby_sync_ticks: l.standby_sync_ticks,
            lockstep_dropped: std::cell::Cell::new(0),
            opened: RefCell::new(Vec::new()),
        })
    }

    /// Whether this instance's outputs are published now (false while it is a muted hot standby
    /// or the new half of a hot-swap; true again once it took over).
    pub fn publishing(&self) -> bool {
        !self.mute.get()
    }

    /// The topics this context opened so far.
    pub fn opened_ports(&self) -> Vec<OpenedPort> {
        self.opened.borrow().clone()
    }

    fn note_opened<T: Message>(&self, topic: &str, output: bool) {
        self.opened.borrow_mut().push(OpenedPort {
            topic: topic.to_string(),
            type_name: T::TYPE_NAME,
            output,
        });
    }

    pub fn service_name(&self) -> &str {
        &self.service
    }
    pub fn domain(&self) -> &Domain {
        &self.domain
    }
    pub fn mode(&self) -> ClockMode {
        self.mode
    }
    /// Whether an orchestrator started this instance and supervises it (it then publishes
    /// `supervisor/heartbeat`; a service that stops hearing it knows it lost its supervisor).
    pub fn supervised(&self) -> bool {
        self.supervised
    }
    pub fn generation(&self) -> u32 {
        self.generation
    }
    /// Started as a pre-started spare (`standby = "spare"`): it runs only once its primary is
    /// gone, and [`Handover::took_over`] tells its state when that was.
    pub fn is_spare(&self) -> bool {
        self.hot_standby.as_ref().is_some_and(|h| h.spare)
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn base_period_ns(&self) -> i64 {
        self.base_period_ns
    }
    pub fn shutdown_flag(&self) -> ShutdownFlag {
        self.shutdown.clone()
    }
    /// The loop rate the orchestrator configured (`BALLBOT_RATE_HZ`), else `default`.
    pub fn rate_hz(&self, default: f64) -> Result<f64> {
        Ok(self.rate_hz.unwrap_or(default))
    }

    /// Lets the service report a latency figure on its health topic.
    pub fn latency_report(&self) -> LatencyReport {
        self.latency.clone()
    }

    fn is_master(&self) -> bool {
        self.mode == ClockMode::Lockstep && self.lockstep.master
    }

    fn stamping(&self) -> Stamping {
        Stamping {
            generation: self.generation,
            flags: if self.is_master() {
                FLAG_CLOCK_SOURCE
            } else {
                0
            },
        }
    }

    /// A publisher on a catalogue topic.
    pub fn publisher<T: Message>(&self, topic: &Topic<T>) -> Result<Publisher<T>> {
        self.publisher_named(topic.spec.name, &topic.spec.qos)
    }

    /// A publisher on a topic named at run time (tools).
    pub fn publisher_named<T: Message>(&self, name: &str, qos: &Qos) -> Result<Publisher<T>> {
        let p = Publisher::new(&self.node, name, qos, self.stamping())?;
        self.note_opened::<T>(name, true);
        Ok(p.with_switch(self.mute.clone()))
    }

    /// A streaming subscriber (every message, zero-copy) with a listener to wait on.
    pub fn subscriber_named<T: Message>(
        &self,
        name: &str,
        qos: &Qos,
        buffer: usize,
    ) -> Result<Subscriber<T>> {
        let sub = Subscriber::new(&self.node, name, qos, buffer, true)?;
        self.note_opened::<T>(name, false);
        Ok(sub)
    }

    pub fn subscriber<T: Message>(&self, topic: &Topic<T>, buffer: usize) -> Result<Subscriber<T>> {
        self.subscriber_named(topic.spec.name, &topic.spec.qos, buffer)
    }

    fn make_input<T: Message>(
        &self,
        topic: &Topic<T>,
        max_age: Duration,
        listen: bool,
    ) -> Result<Input<T>> {
        self.make_input_named(
            topic.spec.name,
            &topic.spec.qos,
            topic.spec.qos.buffer,
            max_age,
            listen,
        )
    }

    /// An input on a topic named at run time with its own queue depth (the recorder).
    pub fn input_named<T: Message>(
        &self,
        name: &str,
        qos: &Qos,
        buffer: usize,
        max_age: Duration,
    ) -> Result<Input<T>> {
        self.make_input_named(name, qos, buffer, max_age, false)
    }

    fn make_input_named<T: Message>(
        &self,
        name: &str,
        qos: &Qos,
        buffer: usize,
        max_age: Duration,
        listen: bool,
    ) -> Result<Input<T>> {
        let sub = Subscriber::new(&self.node, name, qos, buffer, listen)?;
        self.note_opened::<T>(name, false);
        let mut input = Input::new(sub, self.mode, max_age);
        let mut table = self.stale.borrow_mut();
        table.push(true);
        input.set_stale_slot(StaleSlot {
            table: self.stale.clone(),
            index: table.len() - 1,
        });
        Ok(input)
    }

    /// The latest value of `topic`, judged against `max_age` of simulated time.
    pub fn input<T: Message>(&self, topic: &Topic<T>, max_age: Duration) -> Result<Input<T>> {
        self.make_input(topic, max_age, false)
    }

    /// An input that can trigger or be watched by the loop (it owns an event listener).
    pub fn trigger_input<T: Message>(
        &self,
        topic: &Topic<T>,
        max_age: Duration,
    ) -> Result<Input<T>> {
        self.make_input(topic, max_age, true)
    }

    fn period_ticks(&self, rate_hz: f64) -> Result<u64> {
        ticks_per(self.base_period_ns, rate_hz).map_err(|e| match e {
            Error::Setting(m) => Error::Setting(format!("loop rate {m}")),
            other => other,
        })
    }

    /// Runs `step` until shutdown (or the end of a lockstep run). The same step code runs on
    /// both clocks; outputs published in a step must be stamped with its tick. A service without
    /// state to hand over in a hot-swap uses this; one with state uses [`Context::run_stateful`].
    pub fn run<F>(&self, spec: LoopSpec, mut step: F) -> Result<RunOutcome>
    where
        F: FnMut(&Tick) -> Result<()>,
    {
        let mut unit = ();
        self.run_stateful(spec, &mut unit, |_, t| step(t))
    }

    /// Like [`Context::run`], with the service's state kept in `state`: in a hot-swap it is
    /// serialized by the old instance and restored, whole, into the new one at a tick boundary.
    pub fn run_stateful<S, F>(
        &self,
        spec: LoopSpec,
        state: &mut S,
        mut step: F,
    ) -> Result<RunOutcome>
    where
        S: Serialize + DeserializeOwned,
        F: FnMut(&mut S, &Tick) -> Result<()>,
    {
        let mut whole = Whole(state);
        self.run_handover(spec, &mut whole, |w, t| step(w.0, t))
    }

    /// Like [`Context::run_stateful`], for state that is not replaced whole in a hot-swap: the
    /// old instance sends [`Handover::snapshot`] (e.g. an EKF's estimate and covariance) and the
    /// new one merges it with what it built itself ([`Handover::restore`]: its own configuration
    /// wins, so `swap --set` takes effect while the estimate continues).
    pub fn run_handover<S, F>(
        &self,
        spec: LoopSpec,
        state: &mut S,
        mut step: F,
    ) -> Result<RunOutcome>
    where
        S: Handover,
        F: FnMut(&mut S, &Tick) -> Result<()>,
    {
        let period_ticks = self.period_ticks(spec.rate_hz)?;
        let period_ns = period_ticks as i64 * self.base_period_ns;
        let (hname, hqos) = shared_types::topics::health_topic(&self.service);
        let mut cycler = Cycler {
            health: HealthState {
                publisher: Publisher::<Health>::new(&self.node, &hname, &hqos, self.stamping())?,
                msg: health::initial(&self.service, period_ns as u64),
                last_pub_wall: 0,
                loops_at_last_pub: 0,
                interval_ns: health::interval_ns_from_env()?,
                stale: self.stale.clone(),
                latency: self.latency.clone(),
                state_changed: false,
            },
            swap: SwapPort::new(
                &self.node,
                &self.service,
                self.generation,
                self.standby,
                self.hot_standby,
                self.standby_sync_ticks,
                self.mute.clone(),
            )?,
            publish_after: None,
            realtime: self.mode == ClockMode::Realtime,
            pending: Vec::new(),
            last_stepped_stamp: None,
            since_sync: 0,
            took_over: None,
            primary_seen_gone: false,
        };
        cycler
            .health
            .set_state(if self.standby || self.hot_standby.is_some() {
                health_state::STANDBY
            } else {
                health_state::STARTING
            });
        cycler.health.maybe_publish(0, true)?;
        if cycler.swap.hot.as_ref().is_some_and(|h| h.of.spare) {
            if !self.wait_as_spare(&mut cycler)? {
                return Ok(RunOutcome::Shutdown);
            }
            state.took_over();
        }
        let mut body = |t: &Tick, c: &mut Cycler| c.cycle(t, state, &mut step);
        let outcome = match self.mode {
            ClockMode::Realtime => self.run_realtime(&spec, period_ticks, &mut cycler, &mut body),
            ClockMode::Lockstep if self.lockstep.master => {
                self.run_master(period_ticks, &mut cycler, &mut body)
            }
            ClockMode::Lockstep => self.run_participant(period_ticks, &mut cycler, &mut body),
        };
        cycler.health.set_state(health_state::STOPPING);
        let _ = cycler.health.maybe_publish(0, true);
        outcome
    }

    /// A pre-started spare: ports open, no loop, blocked on its primary's pidfd (health at 10 Hz)
    /// until the primary is gone; then it runs as a fresh instance. False on shutdown.
    fn wait_as_spare(&self, cyc: &mut Cycler) -> Result<bool> {
        loop {
            if self.shutdown.requested() {
                return Ok(false);
            }
            // Wake at least as often as its health is due: a spare of a service with a short
            // health deadline (the sim's 50 ms) that reported at 10 Hz was killed as hung.
            let wait_ms = (cyc.health.interval_ns / 1_000_000).clamp(1, 100) as i32;
            let gone = cyc.swap.hot.as_ref().is_none_or(|h| h.watch.wait(wait_ms));
            if gone {
                let of = cyc.swap.hot.take().map(|h| h.of);
                cyc.swap.mute.set(false);
                tracing::warn!("spare: primary {of:?} is gone, taking over as a fresh instance");
                return Ok(true);
            }
            cyc.health.maybe_publish(0, false)?;
        }
    }

    /// Lockstep participants: how many participants the clock master has dropped so far (a run
    /// that lost one is not a result). 0 in real time and for the master itself.
    pub fn lockstep_dropped(&self) -> u32 {
        self.lockstep_dropped.get()
    }

    fn tick(&self, index: u64, stamp_ns: i64, period_ticks: u64, cycle: u64) -> Tick {
        Tick {
            index,
            stamp_ns,
            period_ns: period_ticks as i64 * self.base_period_ns,
            cycle,
            mode: self.mode,
        }
    }

    // Long: one real-time loop. The waitset's attachment guards borrow the waitset and the
    // trigger's spin-window state lives across passes; split up, they would travel as a dozen
    // borrowed arguments through the path the sensor-to-torque latency budget is measured on.
    fn run_realtime(
        &self,
        spec: &LoopSpec,
        period_ticks: u64,
        cyc: &mut Cycler,
        body: &mut dyn FnMut(&Tick, &mut Cycler) -> Result<()>,
    ) -> Result<RunOutcome> {
        let ws = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(crate::error::ipc("creating a waitset"))?;
        let trigger = match &spec.trigger {
            Some((_, l)) => Some(
                ws.attach_notification(&**l)
                    .map_err(crate::error::ipc("attaching the trigger"))?,
            ),
            None => None,
        };
        let mut watch_guards = Vec::new();
        for (_, l) in &spec.watch {
            watch_guards.push(
                ws.attach_notification(&**l)
                    .map_err(crate::error::ipc("attaching a watched input"))?,
            );
        }
        // A periodic loop that also waits for inputs wakes on a timerfd at its deadline (the
        // WaitSet's own timeout has millisecond resolution); a plain periodic loop just sleeps.
        let spin_ns = spec.spin_ns.filter(|_| spec.trigger.is_some());
        let deadline_timer = if (spec.trigger.is_none() && !ws.is_empty()) || spin_ns.is_some() {
            Some(crate::timer::DeadlineTimer::new()?)
        } else {
            None
        };
        let timer_guard = match &deadline_timer {
            Some(t) => Some(
                ws.attach_notification(t)
                    .map_err(crate::error::ipc("attaching the deadline timer"))?,
            ),
            None => None,
        };
        let mut armed_deadline: Option<i64> = None;
        // The default 50 us timer slack lets the kernel batch our wake-ups late; a control loop
        // wants them on time. Failure only costs precision, so it is not an error.
        // SAFETY: PR_SET_TIMERSLACK takes a plain integer argument.
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
        cyc.running();
        // Running is announced as the loop starts, not at its first tick: a spare of a 20 Hz
        // service that took over waited up to 50 ms for that tick, and its supervisor with it.
        cyc.health
            .maybe_publish(crate::clock::monotonic_ns(), false)?;
        let base = self.base_period_ns;
        let period_ns = period_ticks as i64 * base;
        let mut last_index: Option<u64> = None;
        let mut cycle = 0u64;
        let mut last_trigger_stamp: Option<i64> = None;
        // The tick (its expected time) a muted hot standby has looked at its primary for.
        let mut looked_ahead_for: Option<i64> = None;
        // Periodic loops wake at absolute multiples of their period (an interval timer re-armed
        // after each wake drifts: 1 ms became about 1.2 ms under load).
        let mut next_deadline = (monotonic_ns() / period_ns + 1) * period_ns;
        // For spin_before_trigger: the stamp of the trigger's last message and how long after
        // its stamp a message usually arrives (EWMA). The next is expected one period after the
        // last stamp plus that offset: anchored to the publisher's clock, one late arrival does
        // not shift the next window past the next message.
        let mut last_seen_stamp: Option<i64> = None;
        let mut arrival_offset_ns: Option<i64> = None;
        // A loop waiting for its trigger still reports that it lives, at its health interval:
        // with a 100 ms wait the balancer and the arm (50 ms deadlines) waiting for a sim that
        // was starting or being replaced were killed as hung, primary and standby together.
        let idle_wait = Duration::from_nanos(cyc.health.interval_ns.clamp(1_000_000, 100_000_000));
        loop {
            if self.shutdown.requested() {
                return Ok(RunOutcome::Shutdown);
            }
            let mut due = false;
            let mut trigger_stamp: Option<i64> = None;
            let mut err = None;
            let now = monotonic_ns();
            // Where this pass waits: the periodic deadline, the start of the trigger's spin
            // window, a hot standby's look ahead, or (None) only events.
            let mut wake_at = spec.trigger.is_none().then_some(next_deadline);
            let mut polled = false;
            // A hot standby that found its primary gone ahead of a periodic tick spins to it.
            let mut spin_to_deadline = false;
            let expected_tick = match (&spec.trigger, spin_ns, last_seen_stamp) {
                (None, _, _) => Some(next_deadline),
                (Some(_), Some(_), Some(last)) => {
                    Some(last + period_ns + arrival_offset_ns.unwrap_or(0))
                }
                _ => None,
            };
            if let (Some(hot), Some(expected)) = (&cyc.swap.hot, expected_tick)
                && cyc.swap.mute.get()
                && looked_ahead_for != Some(expected)
            {
                let at = expected - spin_ns.unwrap_or(0) - STANDBY_LOOK_AHEAD_NS;
                if now < at {
                    wake_at = Some(at);
                } else {
                    looked_ahead_for = Some(expected);
                    // The takeover itself (state, health, log) stays at the tick boundary.
                    if hot.watch.gone() {
                        cyc.primary_seen_gone = true;
                        cyc.swap.mute.set(false);
                        spin_to_deadline = spec.trigger.is_none();
                    }
                }
            }
            let timeout = match (&spec.trigger, wake_at) {
                (Some(_), _) => idle_wait,
                (None, at) => Duration::from_nanos(
                    (at.unwrap_or(next_deadline) - now).clamp(0, 100_000_000) as u64,
                ),
            };
            // Found by polling: its event is consumed after the step, off the critical path.
            let mut clear_trigger_event = false;
            // A muted instance (hot standby, swap standby) waits on the event: its output is not
            // published, and a spinning standby of the balancer cost 11 % of a core. It spins
            // again from the tick it unmutes.
            let spin_now = spin_ns.filter(|_| !cyc.swap.mute.get());
            if let (Some(lead), Some(last), Some((d, _))) =
                (spin_now, last_seen_stamp, &spec.trigger)
            {
                let expected = last + period_ns + arrival_offset_ns.unwrap_or(0);
                if now < expected - lead {
                    wake_at = Some(expected - lead);
                } else if now <= expected + 2 * lead {
                    polled = true;
                    if let Some(stamp) = d.drain_now()? {
                        clear_trigger_event = true;
                        due = true;
                        trigger_stamp = Some(stamp);
                    } else {
                        std::hint::spin_loop();
                    }
                }
            }
            if let (Some(t), Some(at)) = (&deadline_timer, wake_at)
                && armed_deadline != Some(at)
                && !polled
            {
                t.arm_at(at)?;
                armed_deadline = Some(at);
            }
            if spin_to_deadline {
                while monotonic_ns() < next_deadline {
                    std::hint::spin_loop();
                }
            } else if polled {
                // Spinning: no wait this pass.
            } else if ws.is_empty() {
                std::thread::sleep(timeout);
            } else {
                let timeout = if deadline_timer.is_some() {
                    idle_wait
                } else {
                    timeout
                };
                let r = ws.wait_and_process_once_with_timeout(
                    |id| {
                        if let (Some(g), Some(t)) = (&timer_guard, &deadline_timer)
                            && id.has_event_from(g)
                        {
                            t.clear();
                        }
                        if let (Some(g), Some((d, l))) = (&trigger, &spec.trigger)
                            && id.has_event_from(g)
                        {
                            let _ = l.try_wait(|_| {});
                            match d.drain_now() {
                                Ok(Some(stamp)) => {
                                    due = true;
                                    trigger_stamp = Some(stamp);
                                }
                                Ok(None) => {}
                                Err(e) => err = Some(e),
                            }
                        }
                        for (g, (d, l)) in watch_guards.iter().zip(&spec.watch) {
                            if id.has_event_from(g) {
                                let _ = l.try_wait(|_| {});
                                if let Err(e) = d.drain_now() {
                                    err = Some(e);
                                }
                            }
                        }
                        CallbackProgression::Continue
                    },
                    timeout,
                );
                r.map_err(crate::error::ipc("waiting in the loop"))?;
            }
            if let Some(e) = err {
                return Err(e);
            }
            if spec.trigger.is_none() && monotonic_ns() >= next_deadline {
                due = true;
            }
            if let Some(stamp) = trigger_stamp {
                let offset = (monotonic_ns() - stamp).clamp(0, period_ns);
                arrival_offset_ns = Some(match arrival_offset_ns {
                    // Bounded steps: a single late message barely moves the window.
                    Some(o) => o + ((offset - o) / 8).clamp(-10_000, 10_000),
                    None => offset,
                });
                last_seen_stamp = Some(stamp);
            }
            if !due {
                cyc.idle(monotonic_ns())?;
                continue;
            }
            let tick = if let Some(stamp) = trigger_stamp {
                // The trigger's stamp names the tick, so a hot-swap's old and new instance agree
                // on it. Inputs faster than the rate (1 kHz state, 500 Hz loop) run every other one.
                if last_trigger_stamp.is_some_and(|l| stamp - l < period_ns * 3 / 4) {
                    continue;
                }
                last_trigger_stamp = Some(stamp);
                self.tick((stamp.max(0) / base) as u64, stamp, period_ticks, cycle)
            } else {
                let now = monotonic_ns();
                let index = (now / base) as u64 / period_ticks * period_ticks;
                next_deadline = (index as i64 + period_ticks as i64) * base;
                if last_index == Some(index) {
                    continue;
                }
                if let Some(l) = last_index {
                    let missed = (index - l) / period_ticks;
                    if missed > 1 {
                        cyc.health.add_overruns(missed - 1);
                    }
                }
                last_index = Some(index);
                self.tick(index, index as i64 * base, period_ticks, cycle)
            };
            body(&tick, cyc)?;
            cycle += 1;
            if clear_trigger_event && let Some((_, l)) = &spec.trigger {
                let _ = l.try_wait(|_| {});
            }
        }
    }

    fn run_master(
        &self,
        period_ticks: u64,
        cyc: &mut Cycler,
        body: &mut dyn FnMut(&Tick, &mut Cycler) -> Result<()>,
    ) -> Result<RunOutcome> {
        if period_ticks != 1 {
            return Err(Error::Setting(format!(
                "the lockstep clock master must run at the base rate, not every {period_ticks} ticks"
            )));
        }
        let mut master = Master::new(&self.node, self.lockstep.clone(), self.stamping())?;
        master.wait_for_joins(&self.node, &self.shutdown, &mut || cyc.idle(0))?;
        cyc.running();
        let base = self.base_period_ns;
        let mut k = 0u64;
        loop {
            let stamp = k as i64 * base;
            if self.shutdown.requested() {
                master.finish(stamp, k)?;
                return Ok(RunOutcome::Shutdown);
            }
            if master.duration_ticks().is_some_and(|d| k > d) {
                master.finish(stamp, k)?;
                return Ok(RunOutcome::Completed);
            }
            let tick = self.tick(k, stamp, 1, k);
            body(&tick, cyc)?;
            let t0 = monotonic_ns();
            master.run_tick(&self.node, k, stamp, &mut || cyc.idle(stamp))?;
            cyc.health
                .add_lockstep_wait((monotonic_ns() - t0).max(0) as u64);
            k += 1;
        }
    }

    fn run_participant(
        &self,
        period_ticks: u64,
        cyc: &mut Cycler,
        body: &mut dyn FnMut(&Tick, &mut Cycler) -> Result<()>,
    ) -> Result<RunOutcome> {
        // A restarted or swapped-in instance joins under its own name, next to the old one.
        let participant = if self.generation == 0 {
            self.service.clone()
        } else {
            format!("{}@{}", self.service, self.generation)
        };
        let mut port = ParticipantPort::new(
            &self.node,
            &participant,
            period_ticks,
            self.lockstep.spin,
            self.lockstep.economy,
            self.stamping(),
        )?;
        cyc.running();
        let mut cycle = 0u64;
        loop {
            if self.shutdown.requested() {
                let _ = port.leave();
                return Ok(RunOutcome::Shutdown);
            }
            let t0 = monotonic_ns();
            let wake = port.wait(Duration::from_millis(100))?;
            cyc.health
                .add_lockstep_wait((monotonic_ns() - t0).max(0) as u64);
            self.lockstep_dropped.set(port.master_dropped());
            match wake {
                Wake::End => return Ok(RunOutcome::Completed),
                Wake::Nothing => cyc.idle(0)?,
                Wake::Tick(k, stamp) => {
                    let tick = self.tick(k, stamp, period_ticks, cycle);
                    body(&tick, cyc)?;
                    cycle += 1;
                    port.done(k)?;
                }
            }
        }
    }
}

/// SCHED_FIFO at `priority` for this (single-threaded) service. Without the privilege the
/// service runs on with normal scheduling and says so: a laptop without CAP_SYS_NICE still runs.
fn check_fifo_priority(priority: i32) -> Result<i32> {
    if !(1..=99).contains(&priority) {
        return Err(Error::Setting(format!(
            "BALLBOT_RT_PRIORITY={priority} is not a SCHED_FIFO priority (1-99)"
        )));
    }
    Ok(priority)
}

/// Applies a checked priority to this thread (a warning if not permitted).
fn set_fifo_priority(priority: i32) {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sched_setscheduler reads the param struct only; pid 0 is this thread.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if r != 0 {
        tracing::warn!(
            "could not run under SCHED_FIFO priority {priority} ({}): normal scheduling",
            std::io::Error::last_os_error()
        );
    }
}

/// What a hot-swapped service hands its successor, and how the successor takes it.
pub trait Handover {
    /// The encoded snapshot the old instance sends right after its last published tick.
    fn snapshot(&self) -> std::result::Result<Vec<u8>, String>;
    /// Continue from a predecessor's snapshot. An error leaves `self` as it was; the new
    /// instance then fails and the swap is rolled back.
    fn restore(&mut self, snapshot: &[u8]) -> std::result::Result<(), String>;
    /// A pre-started spare's primary is gone and it runs from now on: state that lives outside
    /// the process (the simulator's world checkpoint) is read now, not when the spare started.
    fn took_over(&mut self) {}
}

/// Encodes `value` for a snapshot (the pipeline's one codec).
pub fn encode_snapshot<T: Serialize>(value: &T) -> std::result::Result<Vec<u8>, String> {
    shared_types::codec::encode(value).map_err(|e| e.to_string())
}

/// Decodes a snapshot made by [`encode_snapshot`].
pub fn decode_snapshot<T: DeserializeOwned>(bytes: &[u8]) -> std::result::Result<T, String> {
    shared_types::codec::decode(bytes).map_err(|e| e.to_string())
}

/// State handed over whole (`run_stateful`).
struct Whole<'a, S>(&'a mut S);

impl<S: Serialize + DeserializeOwned> Handover for Whole<'_, S> {
    fn snapshot(&self) -> std::result::Result<Vec<u8>, String> {
        encode_snapshot(&*self.0)
    }
    fn restore(&mut self, snapshot: &[u8]) -> std::result::Result<(), String> {
        *self.0 = decode_snapshot(snapshot)?;
        Ok(())
    }
}

/// Per-cycle bookkeeping shared by the three loops: hot-swap, timing, health.
struct Cycler {
    health: HealthState,
    swap: SwapPort,
    /// After a restore: ticks up to this stamp were published by the old instance.
    publish_after: Option<i64>,
    realtime: bool,
    pending: Vec<crate::swap::Event>,
    /// Stamp of the last tick stepped (a hot standby restores no snapshot older than that).
    last_stepped_stamp: Option<i64>,
    /// Cycles since the last periodic snapshot (primary of a service with a hot standby).
    since_sync: u64,
    /// A hot standby that took over at this tick boundary, to be logged after the tick.
    took_over: Option<(HotStandbyOf, i64)>,
    /// A hot standby's look ahead found the primary gone (no second look at the tick).
    primary_seen_gone: bool,
}

impl Cycler {
    fn running(&mut self) {
        if !self.swap.standby && self.swap.hot.is_none() {
            self.health.set_state(health_state::RUNNING);
        }
    }

    fn idle(&mut self, stamp_ns: i64) -> Result<()> {
        self.commands()?;
        self.health.maybe_publish(stamp_ns, false)
    }

    fn commands(&mut self) -> Result<()> {
        let events = self.swap.poll_commands()?;
        self.pending.extend(events);
        Ok(())
    }

    /// Hot standby, at a tick boundary: restore the primary's newest snapshot (unless it is older
    /// than the tick stepped last: that one is already in our state), then take over if the
    /// primary is gone.
    fn hot_standby<S: Handover>(&mut self, state: &mut S) -> Result<()> {
        if let Some(stamp) = self.swap.poll_sync()?
            && self.last_stepped_stamp.is_none_or(|l| stamp >= l)
        {
            state
                .restore(&self.swap.sync_buf)
                .map_err(|e| Error::step("restoring the primary's periodic snapshot", e))?;
        }
        if let Some(hot) = &self.swap.hot
            && (self.primary_seen_gone || hot.watch.gone())
        {
            let of = hot.of;
            self.swap.hot = None;
            self.swap.mute.set(false);
            self.health.set_state(health_state::RUNNING);
            // Logged after this tick's output: formatting and writing the line cost 30-80 us,
            // which put the first output of a takeover that much later than the next ones.
            self.took_over = Some((of, self.last_stepped_stamp.unwrap_or(0)));
        }
        Ok(())
    }

    /// Primary of a service with a hot standby: the periodic snapshot, right after a published
    /// tick (off the input-to-output path).
    fn sync_standby<S: Handover>(&mut self, tick: &Tick, state: &S) -> Result<()> {
        if self.swap.sync_every == 0
            || self.swap.standby
            || self.swap.shadow
            || self.swap.hot.is_some()
        {
            return Ok(());
        }
        self.since_sync += 1;
        if self.since_sync < self.swap.sync_every {
            return Ok(());
        }
        self.since_sync = 0;
        let bytes = state
            .snapshot()
            .map_err(|e| Error::step("serializing the state for the hot standby", e))?;
        self.swap
            .send_snapshot(tick.stamp_ns, crate::swap::STANDBY_SYNC_GENERATION, &bytes)
    }

    // Long: the one per-tick sequence of a hot-swap's and a hot standby's both halves, kept in
    // one place so their order (restore, take over, skip, step, hand over) reads top to bottom.
    fn cycle<S, F>(&mut self, tick: &Tick, state: &mut S, step: &mut F) -> Result<()>
    where
        S: Handover,
        F: FnMut(&mut S, &Tick) -> Result<()>,
    {
        if self.swap.hot.is_some() {
            self.hot_standby(state)?;
        }
        // New instance: take over before this tick if the snapshot is here.
        if self.swap.standby
            && let Some((last, bytes)) = self.swap.poll_snapshot()?
        {
            state
                .restore(&bytes)
                .map_err(|e| Error::step("restoring the handed-over state", e))?;
            self.swap.standby = false;
            self.publish_after = Some(last);
            tracing::info!("hot-swap: state restored, publishing after tick stamp {last}");
        }
        if let Some(after) = self.publish_after {
            if tick.stamp_ns <= after {
                // The old instance already published this tick.
                return self.health.maybe_publish(tick.stamp_ns, false);
            }
            self.publish_after = None;
            self.swap.mute.set(false);
            self.health.set_state(health_state::RUNNING);
        }
        let t0 = monotonic_ns();
        step(state, tick)?;
        let dt = (monotonic_ns() - t0).max(0) as u64;
        self.last_stepped_stamp = Some(tick.stamp_ns);
        self.health.record_cycle(dt);
        if self.realtime && dt as i64 > tick.period_ns {
            self.health.add_overruns(1);
        }
        if let Some((of, stamp)) = self.took_over.take() {
            tracing::warn!(
                "hot standby: primary (pid {}, generation {}) is gone, took over after tick stamp {stamp}",
                of.primary_pid,
                of.primary_generation,
            );
        }
        self.sync_standby(tick, state)?;
        // Old instance: hand over right after a finished tick, so the new one has the snapshot
        // well before the next tick.
        self.commands()?;
        for e in std::mem::take(&mut self.pending) {
            match e {
                crate::swap::Event::Handover(to) => {
                    let bytes = state
                        .snapshot()
                        .map_err(|e| Error::step("serializing the state for a hot-swap", e))?;
                    self.swap.send_snapshot(tick.stamp_ns, to, &bytes)?;
                    self.swap.mute.set(true);
                    self.swap.shadow = true;
                    self.health.set_state(health_state::STANDBY);
                    tracing::info!(
                        "hot-swap: handed over to generation {to} after tick stamp {}",
                        tick.stamp_ns
                    );
                }
                crate::swap::Event::Resume => {
                    self.swap.mute.set(false);
                    self.swap.shadow = false;
                    self.health.set_state(health_state::RUNNING);
                    tracing::warn!("hot-swap rolled back: publishing again");
                }
            }
        }
        self.health.maybe_publish(tick.stamp_ns, false)
    }
}
