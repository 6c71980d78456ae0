//! The supervisor: watches every service process of a run, restarts on fault with backoff and
//! intensity limits, detects hangs by missed health deadlines, escalates (critical: safe stop of
//! the pipeline; non-critical: marked failed, the rest runs on), serves the control channel
//! (status, stop, swap) and performs hot-swaps, make-before-break.

use crate::config::{Group, Mode, PipelineConfig, Restart, ServiceConfig, Standby};
use crate::error::{Error, Result};
use crate::launch::{self, LogSink, Managed};
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use runtime::{Context, Domain};
use shared_types::control::{
    ControlReply, ControlRequest, PipelineStatus, ServiceState, ServiceStatus,
};
use shared_types::messages::{control_command, health_state};
use shared_types::topics::{
    CHAIR_ODOMETRY, SAFETY_COMMAND, SERVICE_CONTROL_PREFIX, SUPERVISOR_HEARTBEAT, SWAP_QOS,
    health_topic,
};
use shared_types::{
    ChairOdometry, FixedStr, Health, SafetyCommand, ServiceControl, SupervisorHeartbeat,
};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// How long a swap's new instance may take to come up in standby.
const SWAP_START_TIMEOUT: Duration = Duration::from_secs(10);
/// Standby time before the switch: a replacement that crashes here is rolled back untouched.
const SWAP_WARMUP: Duration = Duration::from_millis(500);
const SWAP_HANDOVER_TIMEOUT: Duration = Duration::from_secs(2);
/// After the switch: a replacement that crashes here hands control back to the old instance.
const SWAP_PROBATION: Duration = Duration::from_millis(500);

#[derive(Debug, Clone, PartialEq)]
pub enum SlotState {
    Running,
    /// Waiting for the backoff to expire.
    Restarting {
        at: Instant,
    },
    /// Past its restart intensity (non-critical) or exited with restart = never.
    Failed(String),
    /// Exited cleanly and is not restarted.
    Finished,
    Stopped,
}

impl SlotState {
    /// As the control protocol reports it.
    fn public(&self) -> ServiceState {
        match self {
            SlotState::Running => ServiceState::Running,
            SlotState::Restarting { .. } => ServiceState::Restarting,
            SlotState::Failed(_) => ServiceState::Failed,
            SlotState::Finished => ServiceState::Finished,
            SlotState::Stopped => ServiceState::Stopped,
        }
    }

    fn name(&self) -> &'static str {
        self.public().as_str()
    }
}

/// One supervised service.
pub struct Slot {
    pub cfg: ServiceConfig,
    pub bin: PathBuf,
    pub instance: Option<Managed>,
    pub generation: u32,
    pub state: SlotState,
    restart_times: VecDeque<Instant>,
    pub restarts: u32,
    last_health: Option<(Instant, Health)>,
    spawned_at: Instant,
    killed_for_hang: bool,
    /// The instance that just exited was adopted (its exit status is unknown).
    instance_was_adopted: bool,
    pub last_exit: Option<String>,
    /// The hot standby (`standby = true`, real time).
    pub standby: Option<Managed>,
    standby_generation: u32,
    /// When to start a (new) standby; None: one runs, or none is wanted now.
    standby_due: Option<Instant>,
    /// Delay before restarting a standby that died: doubles per death, reset by a takeover.
    standby_backoff: Duration,
    /// The standby's last health message (a hung standby is killed and restarted).
    standby_health: Option<Instant>,
    /// Highest generation handed to any instance of this slot (primary, standby, swap).
    max_generation: u32,
    /// How often a hot standby took over.
    pub takeovers: u32,
}

impl Slot {
    /// Drops the restarts older than the intensity window.
    fn forget_restarts_before(&mut self, now: Instant, window: Duration) {
        while self
            .restart_times
            .front()
            .is_some_and(|t| now.duration_since(*t) > window)
        {
            self.restart_times.pop_front();
        }
    }

    /// A generation no instance of this service has had.
    fn next_generation(&mut self) -> u32 {
        self.max_generation += 1;
        self.max_generation
    }
}

/// First delay before restarting a hot standby that died; doubles up to the maximum.
const STANDBY_BACKOFF_INITIAL: Duration = Duration::from_millis(100);
const STANDBY_BACKOFF_MAX: Duration = Duration::from_secs(5);

/// A hot-swap in progress.
struct Swap {
    id: u64,
    slot: usize,
    new: Managed,
    generation: u32,
    started: Instant,
    phase: SwapPhase,
    new_cfg: ServiceConfig,
    new_bin: PathBuf,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum SwapPhase {
    Starting,
    WarmingUp(Instant),
    HandingOver(Instant),
    Probation(Instant),
}

/// Why the supervisor stopped the run.
#[derive(Debug, Clone, PartialEq)]
pub enum StopReason {
    Signal,
    Requested,
    Duration,
    LockstepEnded,
    AllExited,
    /// A critical service went past its restart intensity.
    Escalation(String),
}

pub struct Supervisor<'a> {
    pub cfg: &'a PipelineConfig,
    pub domain: Domain,
    ctx: Context,
    pub slots: Vec<Slot>,
    health: Vec<runtime::Subscriber<Health>>,
    ctl: Vec<runtime::Publisher<ServiceControl>>,
    safety: runtime::Publisher<SafetyCommand>,
    heartbeat: runtime::Publisher<SupervisorHeartbeat>,
    last_heartbeat: Option<Instant>,
    /// This supervisor took over services a predecessor started.
    pub adopted: bool,
    odom: runtime::Subscriber<ChairOdometry>,
    logs: LogSink,
    /// Where the services write their resolved settings (the run folder's `settings/`).
    settings_dir: PathBuf,
    participants: Vec<String>,
    swaps: Vec<Swap>,
    finished_swaps: Vec<(u64, SwapOutcome)>,
    next_swap_id: u64,
    stop_requested: bool,
    pub failures: Vec<(String, String)>,
    pub started: Instant,
}

/// How a swap ended, as the control channel reports it: the message of a success or of the
/// rollback.
type SwapOutcome = std::result::Result<String, String>;

fn now_stamp(mode: Mode) -> i64 {
    match mode {
        Mode::Realtime => runtime::clock::monotonic_ns(),
        // In lockstep the orchestrator does not know the simulated time; 0 is visible to every
        // tick, which is what a latched command needs.
        Mode::Lockstep => 0,
    }
}

impl<'a> Supervisor<'a> {
    pub fn new(
        cfg: &'a PipelineConfig,
        domain: Domain,
        logs: LogSink,
        settings_dir: PathBuf,
        participants: Vec<String>,
        shutdown: &ShutdownFlag,
    ) -> Result<Self> {
        let args = RuntimeArgs {
            domain: Some(domain.name().into()),
            name: Some("orchestrator".into()),
            ..Default::default()
        };
        let ctx = Context::with_shutdown("orchestrator", &args, shutdown.clone())
            .map_err(Error::runtime("opening the supervisor's node"))?;
        let mut slots = Vec::new();
        let mut health = Vec::new();
        let mut ctl = Vec::new();
        for s in &cfg.services {
            let bin =
                launch::resolve_bin(&s.bin).map_err(Error::service(&s.name, "its executable"))?;
            let (hname, hqos) = health_topic(&s.name);
            health.push(
                ctx.subscriber_named::<Health>(&hname, &hqos, 16)
                    .map_err(Error::runtime(format!("subscribing to {hname}")))?,
            );
            ctl.push(
                ctx.publisher_named::<ServiceControl>(
                    &format!("{SERVICE_CONTROL_PREFIX}{}", s.name),
                    &SWAP_QOS,
                )
                .map_err(Error::runtime(format!(
                    "opening the control topic of '{}'",
                    s.name
                )))?,
            );
            slots.push(Slot {
                cfg: s.clone(),
                bin,
                instance: None,
                generation: 0,
                state: SlotState::Stopped,
                restart_times: VecDeque::new(),
                restarts: 0,
                last_health: None,
                spawned_at: Instant::now(),
                killed_for_hang: false,
                instance_was_adopted: false,
                last_exit: None,
                standby: None,
                standby_generation: 0,
                standby_due: None,
                standby_backoff: STANDBY_BACKOFF_INITIAL,
                standby_health: None,
                max_generation: 0,
                takeovers: 0,
            });
        }
        let safety = ctx
            .publisher(&SAFETY_COMMAND)
            .map_err(Error::runtime("opening the safety stop"))?;
        let heartbeat = ctx
            .publisher(&SUPERVISOR_HEARTBEAT)
            .map_err(Error::runtime("opening the supervisor heartbeat"))?;
        let odom = ctx
            .subscriber(&CHAIR_ODOMETRY, 8)
            .map_err(Error::runtime("subscribing to the chair odometry"))?;
        Ok(Self {
            cfg,
            domain,
            ctx,
            slots,
            health,
            ctl,
            safety,
            heartbeat,
            last_heartbeat: None,
            adopted: false,
            odom,
            logs,
            settings_dir,
            participants,
            swaps: Vec::new(),
            finished_swaps: Vec::new(),
            next_swap_id: 1,
            stop_requested: false,
            failures: Vec::new(),
            started: Instant::now(),
        })
    }

    /// The environment of one instance: the pipeline's, and where it writes its settings.
    fn service_env(&self, svc: &ServiceConfig, generation: u32) -> Vec<(String, String)> {
        let mut env = launch::service_env(
            self.cfg,
            svc,
            self.domain.name(),
            generation,
            &self.participants,
        );
        env.push((
            nodekit::node::SETTINGS_DIR_ENV.into(),
            self.settings_dir.display().to_string(),
        ));
        // A short hang deadline needs health messages more often than the default 10 Hz.
        let deadline_ms = svc.policy.health_deadline_ms(self.cfg.mode);
        if deadline_ms > 0 && deadline_ms < 500 {
            env.push((
                runtime::health::HEALTH_INTERVAL_ENV.into(),
                (deadline_ms / 5).clamp(5, 100).to_string(),
            ));
        }
        // It will hear this supervisor's heartbeat, and know when it stops; and it logs into its
        // log file itself once our pipes are gone with us.
        env.push(("BALLBOT_SUPERVISED".into(), "1".into()));
        env.push((
            runtime::logging::LOG_FILE_ENV.into(),
            std::path::absolute(self.logs.path_of(&svc.name))
                .unwrap_or_default()
                .display()
                .to_string(),
        ));
        if self.wants_standby(svc) && svc.standby == Standby::Hot {
            // Every instance of the service syncs its standby while it is the primary.
            env.push((
                "BALLBOT_STANDBY_SYNC_TICKS".into(),
                svc.standby_sync_ticks.to_string(),
            ));
        }
        env
    }

    /// Does this service run with a hot standby? In lockstep never: the clock waits for a
    /// restarted participant's step, so there is no physical outage to bridge (ARCHITECTURE.md).
    fn wants_standby(&self, svc: &ServiceConfig) -> bool {
        svc.standby != Standby::Off && self.cfg.mode == Mode::Realtime
    }

    /// Starts slot `i`'s hot standby for its running primary: muted, on the primary's pid.
    fn spawn_standby(&mut self, i: usize) -> Result<()> {
        let Some(primary) = self.slots[i].instance.as_ref() else {
            return Ok(());
        };
        let (pid, of) = (primary.pid(), self.slots[i].generation);
        let generation = self.slots[i].next_generation();
        let mut env = self.service_env(&self.slots[i].cfg, generation);
        env.push(("BALLBOT_HOT_STANDBY_PID".into(), pid.to_string()));
        env.push(("BALLBOT_HOT_STANDBY_OF".into(), of.to_string()));
        if self.slots[i].cfg.standby == Standby::Spare {
            env.push(("BALLBOT_HOT_STANDBY_SPARE".into(), "1".into()));
        }
        let slot = &mut self.slots[i];
        let m = launch::spawn(&slot.cfg, &slot.bin, &env, &self.logs, generation)?;
        tracing::info!(
            "started {}'s {} (pid {}, generation {generation}) for its primary (pid {pid}, generation {of})",
            slot.cfg.name,
            slot.cfg.standby.as_str(),
            m.pid()
        );
        slot.standby = Some(m);
        slot.standby_generation = generation;
        slot.standby_due = None;
        slot.standby_health = None;
        Ok(())
    }

    /// Stops slot `i`'s standby (before its primary, so it does not take over).
    fn stop_standby(&mut self, i: usize) {
        if let Some(mut m) = self.slots[i].standby.take() {
            m.stop(Duration::from_secs(2));
            m.join_logs();
        }
        self.slots[i].standby_due = None;
    }

    /// The primary of slot `i` exited and its standby still runs: the standby has taken over by
    /// itself at its next tick (it watches the primary's pidfd); make it the primary (generation,
    /// health, pid) and start a new standby. False when the restart intensity forbids it (the
    /// caller then handles the exit as without a standby).
    fn promote_standby(&mut self, i: usize, status: std::process::ExitStatus) -> bool {
        let now = Instant::now();
        let policy = self.slots[i].cfg.policy.clone();
        let window = Duration::from_secs_f64(policy.restart_window_s);
        let slot = &mut self.slots[i];
        slot.forget_restarts_before(now, window);
        if slot.restart_times.len() as u32 >= policy.max_restarts {
            return false;
        }
        slot.restart_times.push_back(now);
        let Some(standby) = slot.standby.take() else {
            return false;
        };
        let desc = launch::describe(&status);
        let desc = if slot.killed_for_hang {
            format!("hung (missed its health deadline), {desc}")
        } else {
            desc
        };
        tracing::warn!(
            "{} failed ({desc}): its {} (pid {}, generation {}) took over",
            slot.cfg.name,
            slot.cfg.standby.as_str(),
            standby.pid(),
            slot.standby_generation
        );
        slot.last_exit = Some(format!(
            "{desc}; its {} took over",
            slot.cfg.standby.as_str()
        ));
        slot.instance = Some(standby);
        slot.generation = slot.standby_generation;
        slot.restarts += 1;
        slot.takeovers += 1;
        slot.state = SlotState::Running;
        slot.spawned_at = now;
        slot.last_health = None;
        slot.killed_for_hang = false;
        slot.standby_backoff = STANDBY_BACKOFF_INITIAL;
        // Off the critical path: the standby already publishes.
        if let Err(e) = self.domain.cleanup_dead_nodes() {
            tracing::warn!("cleaning dead nodes: {e}");
        }
        if let Err(e) = self.spawn_standby(i) {
            tracing::warn!("{}: no new hot standby: {e}", self.slots[i].cfg.name);
            self.slots[i].standby_due = Some(now + STANDBY_BACKOFF_MAX);
        }
        true
    }

    /// Standby upkeep of slot `i`: a dead or hung standby is restarted (with backoff), a due one
    /// started.
    fn poll_standby(&mut self, i: usize) {
        if !self.wants_standby(&self.slots[i].cfg) {
            return;
        }
        let now = Instant::now();
        let dl = Duration::from_millis(self.slots[i].cfg.policy.health_deadline_ms(self.cfg.mode));
        let slot = &mut self.slots[i];
        if let Some(m) = slot.standby.as_mut() {
            if let Some(status) = m.poll() {
                m.join_logs();
                let delay = slot.standby_backoff;
                tracing::warn!(
                    "{}'s hot standby (generation {}) ended ({}): restarting it as standby in {delay:?}",
                    slot.cfg.name,
                    slot.standby_generation,
                    launch::describe(&status)
                );
                slot.standby = None;
                slot.standby_due = Some(now + delay);
                slot.standby_backoff = (delay * 2).min(STANDBY_BACKOFF_MAX);
            } else {
                let silent = match slot.standby_health {
                    Some(t) => t.elapsed() > dl,
                    None => m.started.elapsed() > dl * 2 + Duration::from_secs(2),
                };
                if !dl.is_zero() && silent {
                    tracing::error!(
                        "{}'s hot standby missed its health deadline: killing it",
                        slot.cfg.name
                    );
                    m.signal(libc::SIGKILL);
                    // Seen as ended on a later pass.
                    slot.standby_health = Some(now + Duration::from_secs(3600));
                }
            }
        } else if slot.standby_due.is_none()
            && slot.state == SlotState::Running
            && slot.instance.is_some()
            && !self.swaps.iter().any(|sw| sw.slot == i)
        {
            // A primary without a standby and none scheduled (it was cold-restarted).
            slot.standby_due = Some(now);
        }
        let slot = &self.slots[i];
        if slot.standby.is_none()
            && slot.standby_due.is_some_and(|t| now >= t)
            && slot.state == SlotState::Running
            && slot.instance.is_some()
            && !self.swaps.iter().any(|sw| sw.slot == i)
            && let Err(e) = self.spawn_standby(i)
        {
            tracing::warn!(
                "{}: hot standby failed to start: {e}",
                self.slots[i].cfg.name
            );
            let slot = &mut self.slots[i];
            slot.standby_due = Some(now + slot.standby_backoff);
            slot.standby_backoff = (slot.standby_backoff * 2).min(STANDBY_BACKOFF_MAX);
        }
    }

    fn spawn_slot(&mut self, i: usize) -> Result<()> {
        let env = self.service_env(&self.slots[i].cfg, self.slots[i].generation);
        let slot = &mut self.slots[i];
        slot.max_generation = slot.max_generation.max(slot.generation);
        let t0 = Instant::now();
        let m = launch::spawn(&slot.cfg, &slot.bin, &env, &self.logs, slot.generation)?;
        tracing::debug!("spawned {} in {:?}", slot.cfg.name, t0.elapsed());
        tracing::info!(
            "started {} (pid {}, generation {})",
            slot.cfg.name,
            m.pid(),
            slot.generation
        );
        slot.instance = Some(m);
        slot.state = SlotState::Running;
        slot.spawned_at = Instant::now();
        slot.last_health = None;
        slot.killed_for_hang = false;
        Ok(())
    }

    /// Starts every service in order (but those adopted from a predecessor).
    pub fn start_all(&mut self) -> Result<()> {
        for i in 0..self.slots.len() {
            if self.slots[i].instance.is_none() {
                self.spawn_slot(i)?;
            }
        }
        // The standbys last: the primaries' start-up is not slowed by them.
        for i in 0..self.slots.len() {
            if self.wants_standby(&self.slots[i].cfg) && self.slots[i].standby.is_none() {
                self.spawn_standby(i)?;
            }
        }
        Ok(())
    }

    /// Takes over the live services a dead predecessor left on the domain, as if this supervisor
    /// had started them: their pids (through pidfds), generations and health from their health
    /// messages (up to 1 s to hear each). Of two live instances of one service the one that says
    /// it is running is kept; the other is kept as its hot standby if it says it is one and the
    /// service has one, else stopped (a swap caught mid-way). A
    /// service found dead is started afterwards by `start_all`, one generation past any seen, so
    /// that it knows it is a restart (the simulator then resumes its world).
    pub fn adopt(&mut self, alive: &[(String, i32)]) {
        self.adopted = true;
        let t0 = Instant::now();
        let mut heard: Vec<Option<Health>> = vec![None; alive.len()];
        while t0.elapsed() < Duration::from_secs(1) && heard.iter().any(Option::is_none) {
            for sub in &self.health {
                while let Ok(Some(h)) = sub.receive() {
                    let h = *h.payload();
                    if let Some(k) = alive.iter().position(|(_, p)| *p as u32 == h.pid) {
                        heard[k] = Some(h);
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let max_gen = heard
            .iter()
            .flatten()
            .map(|h| h.header.generation)
            .max()
            .unwrap_or(0);
        for i in 0..self.slots.len() {
            let name = self.slots[i].cfg.name.clone();
            let mut mine: Vec<(u32, Option<Health>)> = alive
                .iter()
                .zip(&heard)
                .filter(|((n, _), _)| *n == name)
                .map(|((_, p), h)| (*p as u32, *h))
                .collect();
            // The running instance first, then the most recently heard.
            mine.sort_by_key(|(_, h)| {
                std::cmp::Reverse(h.map(|h| (h.state == health_state::RUNNING, h.header.stamp_ns)))
            });
            self.slots[i].generation = max_gen + 1;
            self.slots[i].max_generation = self.slots[i].max_generation.max(max_gen + 1);
            for (k, (pid, h)) in mine.into_iter().enumerate() {
                let generation = h.map_or(max_gen + 1, |h| h.header.generation);
                let m = match Managed::adopt(&name, pid, generation) {
                    Ok(m) => m,
                    Err(e) => {
                        tracing::warn!("{e}: it is started anew");
                        continue;
                    }
                };
                if k > 0 {
                    let is_standby = h.is_some_and(|h| h.state == health_state::STANDBY);
                    if k == 1 && is_standby && self.wants_standby(&self.slots[i].cfg) {
                        tracing::info!(
                            "adopted {name}'s standby (pid {pid}, generation {generation})"
                        );
                        let slot = &mut self.slots[i];
                        slot.standby = Some(m);
                        slot.standby_generation = generation;
                        slot.standby_due = None;
                        slot.standby_health = Some(Instant::now());
                        continue;
                    }
                    tracing::warn!(
                        "adoption: a second live instance of {name} (pid {pid}): stopping it"
                    );
                    let mut m = m;
                    m.stop(Duration::from_secs(1));
                    continue;
                }
                tracing::info!(
                    "adopted {name} (pid {pid}, generation {generation}{})",
                    if h.is_none() { ", not heard yet" } else { "" }
                );
                let slot = &mut self.slots[i];
                slot.generation = generation;
                slot.instance = Some(m);
                slot.state = SlotState::Running;
                slot.spawned_at = Instant::now();
                slot.last_health = h.map(|h| (Instant::now(), h));
                slot.killed_for_hang = false;
            }
        }
    }

    fn drain_health(&mut self) {
        for (i, sub) in self.health.iter().enumerate() {
            while let Ok(Some(s)) = sub.receive() {
                let h = *s.payload();
                let slot = &mut self.slots[i];
                if h.header.generation == slot.generation {
                    slot.last_health = Some((Instant::now(), h));
                } else if slot.standby.is_some() && h.header.generation == slot.standby_generation {
                    slot.standby_health = Some(Instant::now());
                }
                for sw in self
                    .swaps
                    .iter_mut()
                    .filter(|sw| sw.slot == i && sw.generation == h.header.generation)
                {
                    if h.state == health_state::STANDBY && sw.phase == SwapPhase::Starting {
                        sw.phase = SwapPhase::WarmingUp(Instant::now());
                    }
                    if h.state == health_state::RUNNING
                        && let SwapPhase::HandingOver(_) = sw.phase
                    {
                        sw.phase = SwapPhase::Probation(Instant::now());
                    }
                }
            }
        }
    }

    /// The heartbeat, at its topic's rate: the services' proof that they are supervised.
    fn beat(&mut self) {
        let due = self
            .last_heartbeat
            .is_none_or(|t| t.elapsed() >= Duration::from_millis(100));
        if !due || self.cfg.mode != Mode::Realtime {
            return;
        }
        self.last_heartbeat = Some(Instant::now());
        let msg = SupervisorHeartbeat {
            orchestrator_pid: std::process::id(),
            adopted: self.adopted as u32,
            uptime_s: self.started.elapsed().as_secs_f64(),
            ..Default::default()
        };
        if let Err(e) = self.heartbeat.publish_at(now_stamp(self.cfg.mode), msg) {
            tracing::warn!("publishing the supervisor heartbeat: {e}");
        }
    }

    /// Dependents of slot `i` (transitively), for rest_for_one restarts.
    fn dependents(&self, i: usize) -> Vec<usize> {
        let mut out = Vec::new();
        let mut frontier = vec![self.slots[i].cfg.name.clone()];
        while let Some(n) = frontier.pop() {
            for (j, s) in self.slots.iter().enumerate() {
                if s.cfg.after.contains(&n) && !out.contains(&j) && j != i {
                    out.push(j);
                    frontier.push(s.cfg.name.clone());
                }
            }
        }
        out
    }

    /// Decides what to do after slot `i`'s instance exited (or was killed).
    fn on_exit(&mut self, i: usize, status: std::process::ExitStatus) -> Option<StopReason> {
        let mut desc = launch::describe(&status);
        if self.slots[i].instance_was_adopted {
            desc = "ended (adopted from a predecessor orchestrator: its exit status went to its new parent)".into();
        }
        let name = self.slots[i].cfg.name.clone();
        let hang = self.slots[i].killed_for_hang;
        let desc = if hang {
            format!("hung (missed its health deadline), {desc}")
        } else {
            desc
        };
        self.slots[i].last_exit = Some(desc.clone());
        if self.cfg.mode == Mode::Lockstep && name == self.cfg.clock_master && status.success() {
            return Some(StopReason::LockstepEnded);
        }
        let policy = self.slots[i].cfg.policy.clone();
        let failed = !status.success() || hang;
        let restart = match policy.restart {
            Restart::Always => true,
            Restart::OnFailure => failed,
            Restart::Never => false,
        };
        if failed {
            tracing::error!("{name} failed: {desc}");
        } else {
            tracing::info!("{name} exited: {desc}");
        }
        if !restart {
            self.slots[i].state = if failed {
                SlotState::Failed(desc.clone())
            } else {
                SlotState::Finished
            };
            if failed {
                self.failures.push((name.clone(), desc.clone()));
                if policy.critical {
                    return Some(StopReason::Escalation(format!(
                        "critical service '{name}' failed ({desc}) and its policy is restart = never"
                    )));
                }
            }
            return None;
        }
        self.schedule_restart(i, &name, &desc, &policy)
    }

    /// Restarts slot `i` after its backoff, unless it went past its restart intensity (at most
    /// max_restarts within the window): then it is failed, and a critical one stops the pipeline.
    fn schedule_restart(
        &mut self,
        i: usize,
        name: &str,
        desc: &str,
        policy: &crate::config::Policy,
    ) -> Option<StopReason> {
        let now = Instant::now();
        let window = Duration::from_secs_f64(policy.restart_window_s);
        let slot = &mut self.slots[i];
        slot.forget_restarts_before(now, window);
        if slot.restart_times.len() as u32 >= policy.max_restarts {
            let why = format!(
                "'{name}' exceeded its restart intensity ({} restarts within {:.1} s); last failure: {desc}",
                policy.max_restarts, policy.restart_window_s
            );
            self.failures.push((name.to_string(), why.clone()));
            if policy.critical {
                slot.state = SlotState::Failed(why.clone());
                return Some(StopReason::Escalation(format!("critical service {why}")));
            }
            tracing::error!("{why}: marked failed, the rest of the pipeline runs on");
            slot.state = SlotState::Failed(why);
            return None;
        }
        let n = slot.restart_times.len() as u32;
        let delay_ms = if n == 0 {
            0
        } else {
            (policy.backoff_initial_ms << (n - 1).min(20)).min(policy.backoff_max_ms)
        };
        slot.restart_times.push_back(now);
        slot.state = SlotState::Restarting {
            at: now + Duration::from_millis(delay_ms),
        };
        tracing::warn!(
            "restarting {name} in {delay_ms} ms (restart {} in the window)",
            n + 1
        );
        if policy.group == Group::RestForOne {
            self.restart_dependents(i, now + Duration::from_millis(delay_ms));
        }
        None
    }

    /// rest_for_one: the services started after slot `i` that depend on it restart with it.
    fn restart_dependents(&mut self, i: usize, at: Instant) {
        let name = self.slots[i].cfg.name.clone();
        for j in self.dependents(i) {
            let dep = self.slots[j].cfg.name.clone();
            // Its standby's state derives from the same inputs: it restarts too.
            self.stop_standby(j);
            if let Some(m) = self.slots[j].instance.as_mut() {
                tracing::warn!("rest_for_one: restarting {dep} with {name}");
                m.stop(Duration::from_secs(2));
                m.join_logs();
            }
            self.slots[j].instance = None;
            self.slots[j].state = SlotState::Restarting { at };
        }
    }

    /// One supervision step: exits, hangs, restarts, swaps. Returns a reason to stop, if any.
    pub fn poll(&mut self) -> Option<StopReason> {
        self.beat();
        self.drain_health();
        let mut stop = None;
        for i in 0..self.slots.len() {
            let exited = match self.slots[i].instance.as_mut() {
                Some(m) => m.poll(),
                None => None,
            };
            if let Some(status) = exited {
                let mut m = self.slots[i].instance.take().expect("instance");
                m.join_logs();
                self.slots[i].instance_was_adopted = m.adopted();
                let standby_alive = self.slots[i]
                    .standby
                    .as_mut()
                    .is_some_and(|s| s.poll().is_none());
                if standby_alive && self.promote_standby(i, status) {
                    continue;
                }
                // Without a (living) standby, or past the restart intensity: as a cold restart.
                self.stop_standby(i);
                if let Some(r) = self.on_exit(i, status) {
                    stop.get_or_insert(r);
                }
                continue;
            }
            // Health again before judging silence: promoting a standby or restarting a slot
            // above (the dead node's cleanup after a sim kill takes 100-300 ms) leaves the first
            // drain stale, and the balancer and the arm, primary and standby, were then killed
            // for a silence that was ours.
            self.drain_health();
            self.poll_standby(i);
            // Hang: no health within the deadline (a grace period covers start-up).
            let dl = self.slots[i].cfg.policy.health_deadline_ms(self.cfg.mode);
            if dl > 0 && self.slots[i].state == SlotState::Running && !self.slots[i].killed_for_hang
            {
                let slot = &self.slots[i];
                let deadline = Duration::from_millis(dl);
                let silent = match &slot.last_health {
                    Some((t, _)) => t.elapsed() > deadline,
                    None => slot.spawned_at.elapsed() > deadline * 2 + Duration::from_secs(2),
                };
                if silent {
                    tracing::error!(
                        "{} missed its health deadline of {dl} ms: killing it",
                        slot.cfg.name
                    );
                    if let Some(m) = self.slots[i].instance.as_ref() {
                        m.signal(libc::SIGKILL);
                    }
                    self.slots[i].killed_for_hang = true;
                }
            }
            if let SlotState::Restarting { at } = self.slots[i].state
                && Instant::now() >= at
            {
                self.slots[i].generation = self.slots[i].next_generation();
                self.slots[i].restarts += 1;
                let spawned = self.spawn_slot(i);
                // The dead instance's resources are removed through the API while the new one
                // starts (10-35 ms here: off the critical path). Its ports keep a slot until then;
                // the catalogue gives every topic room for two publishers.
                let t0 = Instant::now();
                match self.domain.cleanup_dead_nodes() {
                    Ok(n) => tracing::debug!("cleaned {n} dead node(s) in {:?}", t0.elapsed()),
                    Err(e) => tracing::warn!("cleaning dead nodes: {e}"),
                }
                if let Err(e) = spawned {
                    let name = self.slots[i].cfg.name.clone();
                    self.failures.push((name.clone(), e.to_string()));
                    self.slots[i].state = SlotState::Failed(e.to_string());
                    if self.slots[i].cfg.policy.critical {
                        stop.get_or_insert(StopReason::Escalation(format!(
                            "critical service '{name}' could not be restarted: {e}"
                        )));
                    }
                }
            }
        }
        self.poll_swaps();
        if self
            .slots
            .iter()
            .all(|s| s.instance.is_none() && !matches!(s.state, SlotState::Restarting { .. }))
        {
            stop.get_or_insert(StopReason::AllExited);
        }
        if self.stop_requested {
            stop.get_or_insert(StopReason::Requested);
        }
        stop
    }

    /// Brings the chair to rest (as long as the pipeline can), then stops every service in
    /// reverse start order and reaps it.
    pub fn safe_stop(&mut self, reason: &str, wait_for_rest: bool) {
        for sw in std::mem::take(&mut self.swaps) {
            let mut new = sw.new;
            new.stop(Duration::from_secs(2));
            new.join_logs();
        }
        if wait_for_rest {
            let t0 = Instant::now();
            let mut at_rest_since: Option<Instant> = None;
            let mut saw_odom = false;
            let mut last_pub = Instant::now() - Duration::from_secs(1);
            while t0.elapsed() < Duration::from_secs(8) {
                // Still supervising while the chair comes to rest: without the heartbeat the
                // pusher took the stop for a lost supervisor (an error at every clean stop).
                self.beat();
                if last_pub.elapsed() > Duration::from_millis(50) {
                    last_pub = Instant::now();
                    let msg = SafetyCommand {
                        stop: 1,
                        reason: FixedStr::new(reason),
                        ..Default::default()
                    };
                    let _ = self.safety.publish_at(now_stamp(self.cfg.mode), msg);
                }
                while let Ok(Some(s)) = self.odom.receive() {
                    saw_odom = true;
                    let o = s.payload();
                    if o.v_mps.abs() < 0.02 && o.omega_radps.abs() < 0.02 {
                        at_rest_since.get_or_insert(Instant::now());
                    } else {
                        at_rest_since = None;
                    }
                }
                if at_rest_since.is_some_and(|t| t.elapsed() > Duration::from_millis(300)) {
                    tracing::info!("chair at rest");
                    break;
                }
                // Nothing to bring to rest (no chair in this pipeline, or the sim is gone).
                if !saw_odom && t0.elapsed() > Duration::from_millis(300) {
                    break;
                }
                if self.slots.iter().all(|s| s.instance.is_none()) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        // The standbys first, so that none takes over from a primary being stopped.
        for i in 0..self.slots.len() {
            self.stop_standby(i);
        }
        for slot in self.slots.iter_mut().rev() {
            if let Some(mut m) = slot.instance.take() {
                let s = m.stop(Duration::from_secs(3));
                m.join_logs();
                if !s.success() {
                    // SIGTERM is a clean stop; anything else is a failure of the service.
                    self.failures.push((
                        slot.cfg.name.clone(),
                        format!("on stop: {}", launch::describe(&s)),
                    ));
                }
                slot.state = SlotState::Stopped;
            }
        }
    }

    pub fn status(&self) -> PipelineStatus {
        let services = self
            .slots
            .iter()
            .map(|s| {
                let (rate, overruns, hstate) = s
                    .last_health
                    .as_ref()
                    .map(|(_, h)| (h.rate_hz, h.overruns, h.state))
                    .unwrap_or((0.0, 0, health_state::STARTING));
                let state = match (&s.state, hstate) {
                    (SlotState::Running, health_state::STANDBY) => ServiceState::Standby,
                    (SlotState::Running, health_state::STARTING) => ServiceState::Starting,
                    (st, _) => st.public(),
                };
                ServiceStatus {
                    name: s.cfg.name.clone(),
                    pid: s.instance.as_ref().map(|m| m.pid()),
                    state,
                    restarts: s.restarts,
                    generation: s.generation,
                    uptime_s: s
                        .instance
                        .as_ref()
                        .map(|m| m.started.elapsed().as_secs_f64())
                        .unwrap_or(0.0),
                    rate_hz: rate,
                    overruns,
                    critical: s.cfg.policy.critical,
                    last_exit: s.last_exit.clone(),
                    failure: match &s.state {
                        SlotState::Failed(w) => Some(w.clone()),
                        _ => None,
                    },
                    standby_pid: s.standby.as_ref().map(|m| m.pid()),
                }
            })
            .collect();
        PipelineStatus {
            pipeline: self.cfg.name.clone(),
            domain: self.domain.name().to_string(),
            mode: self.cfg.mode.as_str().to_string(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            services,
        }
    }

    /// Answers one control-channel request.
    pub fn handle_request(&mut self, req: ControlRequest) -> ControlReply {
        match req {
            ControlRequest::Status => ControlReply::Status {
                status: self.status(),
            },
            ControlRequest::Stop => {
                self.stop_requested = true;
                ControlReply::Stopping
            }
            ControlRequest::Swap { service, bin, set } => {
                match self.begin_swap(&service, bin.as_deref(), &set) {
                    Ok(swap_id) => ControlReply::SwapStarted { swap_id },
                    Err(e) => ControlReply::Refused {
                        error: e.to_string(),
                    },
                }
            }
            ControlRequest::SwapStatus { swap_id } => {
                if self.swaps.iter().any(|s| s.id == swap_id) {
                    return ControlReply::SwapPending { swap_id };
                }
                match self.finished_swaps.iter().find(|(i, _)| *i == swap_id) {
                    Some((_, r)) => ControlReply::SwapDone {
                        swap_id,
                        swapped: r.is_ok(),
                        message: match r {
                            Ok(m) | Err(m) => m.clone(),
                        },
                    },
                    None => ControlReply::Refused {
                        error: format!("no swap {swap_id}"),
                    },
                }
            }
        }
    }

    fn begin_swap(&mut self, name: &str, bin: Option<&str>, set: &[String]) -> Result<u64> {
        let i = self
            .slots
            .iter()
            .position(|s| s.cfg.name == name)
            .ok_or_else(|| {
                Error::invalid(format!(
                    "unknown service '{name}' (known: {})",
                    self.slots
                        .iter()
                        .map(|s| s.cfg.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })?;
        if self.swaps.iter().any(|s| s.slot == i) {
            return Err(Error::invalid(format!(
                "a swap of '{name}' is already in progress"
            )));
        }
        if self.slots[i].state != SlotState::Running || self.slots[i].instance.is_none() {
            return Err(Error::invalid(format!(
                "'{name}' is not running ({})",
                self.slots[i].state.name()
            )));
        }
        let mut new_cfg = self.slots[i].cfg.clone();
        let new_bin = match bin {
            Some(b) => {
                launch::resolve_bin(b).map_err(Error::service(name, "its replacement binary"))?
            }
            None => self.slots[i].bin.clone(),
        };
        for kv in set {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| Error::invalid(format!("--set '{kv}' is not key=value")))?;
            new_cfg.args.push(format!("--{k}"));
            new_cfg.args.push(v.to_string());
        }
        // A swap of a service with a hot standby: the standby goes first (it would otherwise take
        // over when the old instance is stopped) and a new one is started for whichever instance
        // is the primary once the swap is over.
        if self.slots[i].standby.is_some() {
            tracing::info!("swap of '{name}': stopping its hot standby for the swap");
        }
        self.stop_standby(i);
        let generation = self.slots[i].next_generation();
        let mut env = self.service_env(&new_cfg, generation);
        env.push(("BALLBOT_STANDBY".into(), "1".into()));
        let new = launch::spawn(&new_cfg, &new_bin, &env, &self.logs, generation)
            .map_err(Error::service(name, "its replacement failed to start"))?;
        let id = self.next_swap_id;
        self.next_swap_id += 1;
        tracing::info!(
            "swap {id}: started {name} generation {generation} (pid {}) in standby",
            new.pid()
        );
        self.swaps.push(Swap {
            id,
            slot: i,
            new,
            generation,
            started: Instant::now(),
            phase: SwapPhase::Starting,
            new_cfg,
            new_bin,
        });
        Ok(id)
    }

    fn send_ctl(&mut self, slot: usize, command: u32, generation: u32) {
        let msg = ServiceControl {
            command,
            generation,
            ..Default::default()
        };
        let _ = self.ctl[slot].publish_at(0, msg);
    }

    fn poll_swaps(&mut self) {
        let mut i = 0;
        while i < self.swaps.len() {
            match self.swap_verdict(i) {
                Some(r) => {
                    let sw = self.swaps.remove(i);
                    let id = sw.id;
                    let r = self.finish_swap(sw, r);
                    self.finished_swaps.push((id, r));
                }
                None => i += 1,
            }
        }
    }

    /// The last three lines of a service's log, for a rollback message.
    fn log_tail(&self, name: &str) -> String {
        let p = self.logs.dir.join(format!("{name}.log"));
        std::fs::read_to_string(&p)
            .map(|t| {
                let mut last: Vec<&str> = t.lines().rev().take(3).collect();
                last.reverse();
                last.join(" | ")
            })
            .unwrap_or_default()
    }

    /// Moves swap `i` through its phases (start-up, warm-up, handover, probation); its outcome
    /// once it is over.
    fn swap_verdict(&mut self, i: usize) -> Option<SwapOutcome> {
        let (slot, generation, phase) = (
            self.swaps[i].slot,
            self.swaps[i].generation,
            self.swaps[i].phase,
        );
        let exited = self.swaps[i].new.poll();
        if exited.is_some() {
            // Its last lines (why it failed) must be in the log before the tail is read.
            self.swaps[i].new.join_logs();
        }
        let name = self.slots[slot].cfg.name.clone();
        let log_tail = || self.log_tail(&name);
        let mut result: Option<SwapOutcome> = None;
        match phase {
            SwapPhase::Starting | SwapPhase::WarmingUp(_) => {
                if let Some(s) = exited {
                    result = Some(Err(format!(
                        "rolled back: the replacement {} during {} ({}); the old instance keeps running. Log: {}",
                        if s.success() { "exited" } else { "crashed" },
                        if phase == SwapPhase::Starting {
                            "start-up"
                        } else {
                            "warm-up"
                        },
                        launch::describe(&s),
                        log_tail()
                    )));
                } else if phase == SwapPhase::Starting
                    && self.swaps[i].started.elapsed() > SWAP_START_TIMEOUT
                {
                    result = Some(Err(format!(
                        "rolled back: the replacement did not come up in standby within {SWAP_START_TIMEOUT:?}"
                    )));
                } else if let SwapPhase::WarmingUp(t) = phase
                    && t.elapsed() > SWAP_WARMUP
                {
                    self.send_ctl(slot, control_command::HANDOVER, generation);
                    self.swaps[i].phase = SwapPhase::HandingOver(Instant::now());
                }
            }
            SwapPhase::HandingOver(t) => {
                if let Some(s) = exited {
                    self.send_ctl(slot, control_command::RESUME, self.slots[slot].generation);
                    result = Some(Err(format!(
                        "rolled back: the replacement crashed during the handover ({}); the old instance resumed",
                        launch::describe(&s)
                    )));
                } else if t.elapsed() > SWAP_HANDOVER_TIMEOUT {
                    self.send_ctl(slot, control_command::RESUME, self.slots[slot].generation);
                    result = Some(Err("rolled back: the replacement did not take over within the handover timeout; the old instance resumed".into()));
                }
            }
            SwapPhase::Probation(t) => {
                if let Some(s) = exited {
                    self.send_ctl(slot, control_command::RESUME, self.slots[slot].generation);
                    result = Some(Err(format!(
                        "rolled back: the replacement crashed right after the switch ({}); the old instance resumed",
                        launch::describe(&s)
                    )));
                } else if t.elapsed() > SWAP_PROBATION {
                    result = Some(Ok(String::new()));
                }
            }
        }
        result
    }

    /// Ends a swap: on success the old instance goes and the new one is the service (make before
    /// break); on a rollback the replacement goes.
    fn finish_swap(&mut self, sw: Swap, r: SwapOutcome) -> SwapOutcome {
        let (slot, id) = (sw.slot, sw.id);
        let name = self.slots[slot].cfg.name.clone();
        match r {
            Ok(_) => {
                // Make-before-break done: the old instance goes, the new one is the service.
                if let Some(mut old) = self.slots[slot].instance.take() {
                    old.stop(Duration::from_secs(3));
                    old.join_logs();
                }
                let s = &mut self.slots[slot];
                s.instance = Some(sw.new);
                s.generation = sw.generation;
                s.cfg = sw.new_cfg.clone();
                s.bin = sw.new_bin.clone();
                s.last_health = None;
                s.spawned_at = Instant::now();
                let m = format!("swapped '{name}' to generation {}", sw.generation);
                tracing::info!("swap {}: {m}", sw.id);
                Ok(m)
            }
            Err(e) => {
                let mut new = sw.new;
                new.stop(Duration::from_secs(2));
                new.join_logs();
                tracing::warn!("swap {id} of {name}: {e}");
                Err(e)
            }
        }
    }

    /// The services restarted during the run, with how often.
    pub fn restarts(&self) -> Vec<(String, u32)> {
        self.slots
            .iter()
            .filter(|s| s.restarts > 0)
            .map(|s| (s.cfg.name.clone(), s.restarts))
            .collect()
    }

    pub fn context(&self) -> &Context {
        &self.ctx
    }
}
