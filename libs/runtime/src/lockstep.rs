//! The lockstep protocol.
//!
//! The clock master (the simulator) runs its own step for tick k, publishes `LockstepClock{k}`
//! and wakes the participants due at k (those whose period divides k) through their own event
//! `lockstep/wake/<name>`, so a 20 Hz planner is not woken 1000 times a simulated second. Each
//! due participant reads its inputs as visible at k (see `Input`), publishes outputs stamped k and
//! acknowledges on `lockstep/ack`. The master starts tick k+1 once every due participant has
//! acknowledged k, or after the wall-clock timeout, when it drops the silent participant with a
//! warning so a dead process cannot freeze the run. Participants (re)join at any time; a
//! participant that has not seen a tick yet repeats its join, so the start order does not matter.
//!
//! Savings ([`Economy`], all on by default; `BALLBOT_LOCKSTEP_PLAIN=1` is the plain protocol the
//! benchmark and `tests/tests/lockstep_economy.rs` compare with): a tick no participant is due
//! at is not announced (the master only runs its own step: the plant sub-steps), and a
//! participant that found its tick by polling leaves the wake-up notification pending, so the
//! master's next notification costs no syscall. Neither changes what any step sees.

use crate::clock::wall_ns;
use crate::error::{Error, Result};
use crate::pubsub::{Publisher, Stamping, Subscriber, open_event};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use shared_types::messages::ack_kind;
use shared_types::topics::{LOCKSTEP_ACK, LOCKSTEP_CLOCK, LOCKSTEP_WAKE_PREFIX};
use shared_types::{FixedStr, LockstepAck, LockstepClock, Qos};
use std::time::{Duration, Instant};

const WAKE_QOS: Qos = Qos {
    history: 0,
    max_buffer: 1,
    buffer: 1,
    max_publishers: 4,
    max_subscribers: 4,
    max_nodes: 8,
};

/// Settings of the lockstep run (from the orchestrator's environment).
#[derive(Debug, Clone)]
pub struct LockstepSettings {
    pub master: bool,
    /// Participants the master waits for before tick 0.
    pub expected: Vec<String>,
    /// How long the master waits for one participant's acknowledgement.
    pub ack_timeout: Duration,
    /// How long the master waits for the expected participants to join.
    pub join_timeout: Duration,
    /// Ticks to run (master); None: until stopped.
    pub duration_ticks: Option<u64>,
    /// How long the master polls for acknowledgements, and a participant for its next tick,
    /// before blocking. Waking a process on an idle vCPU costs tens of microseconds on a VM,
    /// and every tick has two such wake-ups in series; polling for a moment avoids most.
    pub spin: Duration,
    /// The ways this protocol saves work over the plain one (each only changes how fast a run
    /// goes, never what it computes: recordings stay byte-identical).
    pub economy: Economy,
}

/// Savings of the lockstep protocol, each switchable so that the benchmark and the identity
/// test can compare against the plain protocol (`BALLBOT_LOCKSTEP_PLAIN=1` turns all off).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Economy {
    /// The master does not announce a tick at which no participant is due: it runs its own
    /// step for it (the plant's physics sub-step) and goes on. Nobody could observe it: a
    /// participant only acts on ticks it is due at, and inputs are judged by their stamps.
    pub skip_idle_ticks: bool,
    /// A participant that found its tick by polling leaves the wake-up notification pending
    /// instead of consuming it (two receive syscalls), so that the master's next notification
    /// finds it pending and costs nothing (no send syscall); pending notifications are consumed
    /// only right before the participant blocks.
    pub lazy_wake: bool,
    /// Polling yields the core between looks (`sched_yield`); without it, a pure spin.
    pub yield_while_polling: bool,
}

impl Economy {
    pub const ALL: Economy = Economy {
        skip_idle_ticks: true,
        lazy_wake: true,
        yield_while_polling: true,
    };
    pub const PLAIN: Economy = Economy {
        skip_idle_ticks: false,
        lazy_wake: false,
        yield_while_polling: true,
    };
}

/// One pass of a bounded poll: let a runnable process on this core go first (the pipeline has
/// more processes than cores), then look again.
fn spin_pause(yield_core: bool) {
    std::hint::spin_loop();
    if yield_core {
        // SAFETY: sched_yield takes no arguments and only affects scheduling.
        unsafe { libc::sched_yield() };
    }
}

struct Participant {
    name: String,
    period: u64,
    /// Due at the tick being run, and acknowledged it (kept here, not in per-tick sets: the
    /// master's bookkeeping is on the critical path of every tick and allocates nothing).
    due: bool,
    done: bool,
    /// Its process (0: unknown): a participant whose process is gone is dropped at once rather
    /// than after the ack timeout, so a crashing service does not stall the run.
    pid: u32,
    notifier: Notifier<ipc::Service>,
    _ev: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

pub(crate) struct Master {
    clock: Publisher<LockstepClock>,
    acks: Subscriber<LockstepAck>,
    ack_listener: std::rc::Rc<Listener<ipc::Service>>,
    parts: Vec<Participant>,
    settings: LockstepSettings,
    /// Participants dropped so far (announced with every tick).
    dropped: u32,
    /// Ticks run and ticks announced (fewer with `skip_idle_ticks`), logged at the end.
    ticks_run: u64,
    ticks_announced: u64,
}

impl Master {
    pub fn new(
        node: &Node<ipc::Service>,
        settings: LockstepSettings,
        stamping: Stamping,
    ) -> Result<Self> {
        let clock = Publisher::new(
            node,
            LOCKSTEP_CLOCK.name(),
            &LOCKSTEP_CLOCK.spec.qos,
            stamping,
        )?;
        let acks = Subscriber::new(
            node,
            LOCKSTEP_ACK.name(),
            &LOCKSTEP_ACK.spec.qos,
            LOCKSTEP_ACK.spec.qos.max_buffer,
            true,
        )?;
        let ack_listener = acks.listener().expect("created with a listener");
        Ok(Self {
            clock,
            acks,
            ack_listener,
            parts: Vec::new(),
            settings,
            dropped: 0,
            ticks_run: 0,
            ticks_announced: 0,
        })
    }

    fn find(&self, name: &str) -> Option<usize> {
        self.parts.iter().position(|p| p.name == name)
    }

    fn add(&mut self, node: &Node<ipc::Service>, name: &str, period: u64, pid: u32) -> Result<()> {
        if self.find(name).is_some() {
            return Ok(());
        }
        let ev = open_event(node, &format!("{LOCKSTEP_WAKE_PREFIX}{name}"), &WAKE_QOS)?;
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(crate::error::ipc(format!(
                "creating the wake notifier of '{name}'"
            )))?;
        tracing::info!("lockstep: participant '{name}' joined (period {period} ticks)");
        self.parts.push(Participant {
            name: name.to_string(),
            period: period.max(1),
            // Joined while a tick runs: not due at it.
            due: false,
            done: false,
            pid,
            notifier,
            _ev: ev,
        });
        Ok(())
    }

    /// Processes queued acknowledgements: marks the participants that completed `tick`, adds
    /// the ones that joined, removes the ones that left.
    fn drain(&mut self, node: &Node<ipc::Service>, tick: Option<u64>) -> Result<()> {
        while let Some(s) = self.acks.receive()? {
            let a = *s.payload();
            drop(s);
            let name = a.participant.as_str();
            match a.kind {
                ack_kind::JOIN => self.add(node, name, a.period_ticks, a.pid)?,
                ack_kind::DONE if Some(a.tick) == tick => {
                    if let Some(i) = self.find(name) {
                        self.parts[i].done = true;
                    }
                }
                ack_kind::LEAVE => {
                    if let Some(i) = self.find(name) {
                        self.parts.remove(i);
                        tracing::info!("lockstep: participant '{name}' left");
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Whether a due participant has not acknowledged the tick yet.
    fn waiting(&self) -> bool {
        self.parts.iter().any(|p| p.due && !p.done)
    }

    fn wait_acks(&self, timeout: Duration) {
        let _ = self.ack_listener.timed_wait(|_| {}, timeout);
        let _ = self.ack_listener.try_wait(|_| {});
    }

    /// Waits until the expected participants joined (or the join timeout passed). `keepalive`
    /// runs between waits: the master's health must not go silent while it waits, or the
    /// supervisor takes the waiting master for a hung one.
    pub fn wait_for_joins(
        &mut self,
        node: &Node<ipc::Service>,
        shutdown: &crate::signals::ShutdownFlag,
        keepalive: &mut dyn FnMut() -> Result<()>,
    ) -> Result<()> {
        let start = Instant::now();
        loop {
            self.drain(node, None)?;
            let missing: Vec<_> = self
                .settings
                .expected
                .iter()
                // A restarted participant joins as `name@generation`.
                .filter(|e| {
                    !self
                        .parts
                        .iter()
                        .any(|p| p.name == **e || p.name.split('@').next() == Some(e.as_str()))
                })
                .cloned()
                .collect();
            if missing.is_empty() || shutdown.requested() {
                return Ok(());
            }
            if start.elapsed() > self.settings.join_timeout {
                tracing::warn!(
                    "lockstep: starting without {missing:?}: not joined within {:?}",
                    self.settings.join_timeout
                );
                return Ok(());
            }
            self.wait_acks(Duration::from_millis(20));
            keepalive()?;
        }
    }

    pub fn duration_ticks(&self) -> Option<u64> {
        self.settings.duration_ticks
    }

    /// Announces `tick` to the due participants and waits for all of them; `keepalive` runs
    /// between blocking waits (see [`Master::wait_for_joins`]): waiting up to the ack timeout
    /// for a dead participant is not a hang of the master. Returns whether the tick was
    /// announced (with `skip_idle_ticks`, a tick nobody is due at is not).
    pub fn run_tick(
        &mut self,
        node: &Node<ipc::Service>,
        tick: u64,
        stamp_ns: i64,
        keepalive: &mut dyn FnMut() -> Result<()>,
    ) -> Result<bool> {
        self.ticks_run += 1;
        let mut any_due = false;
        for p in &mut self.parts {
            p.due = tick.is_multiple_of(p.period);
            p.done = false;
            any_due |= p.due;
        }
        if !any_due && self.settings.economy.skip_idle_ticks {
            // Joins and leaves are still taken, so a participant that joins now is due from the
            // next tick on, as with an announced tick.
            self.drain(node, None)?;
            return Ok(false);
        }
        self.ticks_announced += 1;
        self.clock.publish_at(
            stamp_ns,
            LockstepClock {
                tick,
                end: 0,
                dropped: self.dropped,
                ..Default::default()
            },
        )?;
        for p in self.parts.iter().filter(|p| p.due) {
            let _ = p.notifier.notify();
        }
        let mut last_progress = Instant::now();
        let spin_until = last_progress + self.settings.spin;
        let yield_core = self.settings.economy.yield_while_polling;
        loop {
            self.drain(node, Some(tick))?;
            if !self.waiting() {
                return Ok(true);
            }
            if last_progress.elapsed() > self.settings.ack_timeout {
                let timeout = self.settings.ack_timeout;
                let before = self.parts.len();
                self.parts.retain(|p| {
                    let silent = p.due && !p.done;
                    if silent {
                        tracing::warn!(
                            "lockstep: '{}' did not finish tick {tick} within {timeout:?}; continuing without it",
                            p.name
                        );
                    }
                    !silent
                });
                self.dropped += (before - self.parts.len()) as u32;
                return Ok(true);
            }
            if Instant::now() < spin_until {
                spin_pause(yield_core);
                continue;
            }
            let before = self.parts.iter().filter(|p| p.done).count();
            self.wait_acks(Duration::from_millis(50));
            self.drain(node, Some(tick))?;
            if self.parts.iter().filter(|p| p.done).count() != before {
                last_progress = Instant::now();
            }
            // Off the spinning path: one syscall per waiting participant per blocking wait.
            self.drop_exited();
            keepalive()?;
        }
    }

    /// Drops the due participants not done whose process no longer exists.
    fn drop_exited(&mut self) {
        let before = self.parts.len();
        self.parts.retain(|p| {
            // SAFETY: kill with signal 0 sends nothing; it only checks that the pid exists.
            if !p.due || p.done || p.pid == 0 || unsafe { libc::kill(p.pid as i32, 0) } == 0 {
                return true;
            }
            if std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH) {
                tracing::warn!(
                    "lockstep: '{}' exited (pid {}); continuing without it",
                    p.name,
                    p.pid
                );
                return false;
            }
            true
        });
        self.dropped += (before - self.parts.len()) as u32;
    }

    /// Tells every participant the run is over.
    pub fn finish(&mut self, stamp_ns: i64, tick: u64) -> Result<()> {
        tracing::info!(
            "lockstep: {} ticks run, {} announced ({:?})",
            self.ticks_run,
            self.ticks_announced,
            self.settings.economy
        );
        self.clock.publish_at(
            stamp_ns,
            LockstepClock {
                tick,
                end: 1,
                dropped: self.dropped,
                ..Default::default()
            },
        )?;
        for p in &self.parts {
            let _ = p.notifier.notify();
        }
        Ok(())
    }
}

pub(crate) struct ParticipantPort {
    name: String,
    period: u64,
    clock: Subscriber<LockstepClock>,
    wake: Listener<ipc::Service>,
    _wake_ev: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    acks: Publisher<LockstepAck>,
    joined_seen_tick: bool,
    last_join_wall: u64,
    /// Wall time of the last clock message of any tick (0: none yet).
    last_clock_wall: u64,
    last_tick: Option<u64>,
    spin: Duration,
    economy: Economy,
    /// Wall time at which `last_tick` arrived, and the moving average of the wall time per tick:
    /// together they predict when this participant's next tick comes.
    last_tick_wall: Option<Instant>,
    wall_per_tick_s: f64,
    /// The master's count of dropped participants, as last announced.
    master_dropped: u32,
}

/// What a participant's wait produced.
pub(crate) enum Wake {
    Tick(u64, i64),
    End,
    Nothing,
}

impl ParticipantPort {
    pub fn new(
        node: &Node<ipc::Service>,
        name: &str,
        period: u64,
        spin: Duration,
        economy: Economy,
        stamping: Stamping,
    ) -> Result<Self> {
        let clock = Subscriber::new(
            node,
            LOCKSTEP_CLOCK.name(),
            &LOCKSTEP_CLOCK.spec.qos,
            LOCKSTEP_CLOCK.spec.qos.max_buffer,
            false,
        )?;
        let wake_ev = open_event(node, &format!("{LOCKSTEP_WAKE_PREFIX}{name}"), &WAKE_QOS)?;
        let wake = wake_ev
            .listener_builder()
            .create()
            .map_err(crate::error::ipc(format!(
                "creating the lockstep wake listener of '{name}'"
            )))?;
        let acks = Publisher::new(node, LOCKSTEP_ACK.name(), &LOCKSTEP_ACK.spec.qos, stamping)?;
        let mut p = Self {
            name: name.to_string(),
            period: period.max(1),
            clock,
            wake,
            _wake_ev: wake_ev,
            acks,
            joined_seen_tick: false,
            last_join_wall: 0,
            last_clock_wall: 0,
            last_tick: None,
            spin,
            economy,
            last_tick_wall: None,
            wall_per_tick_s: 0.0,
            master_dropped: 0,
        };
        p.send(ack_kind::JOIN, 0)?;
        Ok(p)
    }

    fn send(&mut self, kind: u32, tick: u64) -> Result<()> {
        let msg = LockstepAck {
            participant: FixedStr::new(&self.name),
            kind,
            pid: std::process::id(),
            tick,
            period_ticks: self.period,
            ..Default::default()
        };
        if kind == ack_kind::JOIN {
            self.last_join_wall = wall_ns();
        }
        self.acks.publish_at(0, msg)
    }

    /// How many participants the master has dropped so far (0 in a healthy run).
    pub fn master_dropped(&self) -> u32 {
        self.master_dropped
    }

    pub fn done(&mut self, tick: u64) -> Result<()> {
        self.send(ack_kind::DONE, tick)
    }

    pub fn leave(&mut self) -> Result<()> {
        self.send(ack_kind::LEAVE, self.last_tick.unwrap_or(0))
    }

    /// Waits up to `timeout` for the master to announce a tick this participant is due at.
    pub fn wait(&mut self, timeout: Duration) -> Result<Wake> {
        // Until the first tick arrives the master may not have subscribed yet: repeat the join.
        // Once the clock has gone silent, the master may have died and a new one be waiting for
        // its participants: join again (a master that knows us ignores it).
        let now = wall_ns();
        let since_join = now.saturating_sub(self.last_join_wall);
        let clock_silent = now.saturating_sub(self.last_clock_wall) > REJOIN_AFTER_NS;
        if (!self.joined_seen_tick && since_join > 100_000_000)
            || (self.joined_seen_tick && clock_silent && since_join > REJOIN_AFTER_NS)
        {
            self.send(ack_kind::JOIN, 0)?;
        }
        // The master publishes the clock before it notifies: polling the clock for a moment
        // finds the next tick without a wake-up. A participant whose next tick is still far off
        // (a 100 Hz or 20 Hz service between its ticks) first sleeps until shortly before it is
        // expected: spinning all the while would take the cores from the processes that have work,
        // and the pipeline has more processes than cores.
        let lazy = self.economy.lazy_wake;
        let yield_core = self.economy.yield_while_polling;
        if let Some(early) = self
            .time_until_expected()
            .and_then(|t| t.checked_sub(self.spin))
        {
            if lazy && let Some(w) = self.consume_then_poll()? {
                return Ok(w);
            }
            let _ = self.wake.timed_wait(|_| {}, early);
            let w = self.poll_clock()?;
            if let Some(w) = self.found(w, lazy) {
                return Ok(w);
            }
        }
        let spin_until = Instant::now() + self.spin;
        loop {
            match self.poll_clock()? {
                Wake::Nothing if Instant::now() < spin_until => spin_pause(yield_core),
                Wake::Nothing => break,
                w => return Ok(self.found(w, lazy).unwrap_or(Wake::Nothing)),
            }
        }
        if lazy && let Some(w) = self.consume_then_poll()? {
            return Ok(w);
        }
        let _ = self.wake.timed_wait(|_| {}, timeout);
        if !lazy {
            let _ = self.wake.try_wait(|_| {});
        }
        self.poll_clock()
    }

    /// A tick or the end found by polling (None: nothing); without `lazy_wake` its notification
    /// is consumed at once.
    fn found(&mut self, w: Wake, lazy: bool) -> Option<Wake> {
        match w {
            Wake::Nothing => None,
            w => {
                if !lazy {
                    let _ = self.wake.try_wait(|_| {});
                }
                Some(w)
            }
        }
    }

    /// Before blocking (`lazy_wake`): consumes the notifications left pending, then looks at the
    /// clock once more. The master publishes before it notifies, so a tick announced before the
    /// consumption is seen by this look, and one announced after it notifies anew: no wake-up is
    /// lost.
    fn consume_then_poll(&mut self) -> Result<Option<Wake>> {
        let _ = self.wake.try_wait(|_| {});
        Ok(match self.poll_clock()? {
            Wake::Nothing => None,
            w => Some(w),
        })
    }

    /// Wall time left until this participant's next tick is expected (None: no estimate yet).
    fn time_until_expected(&self) -> Option<Duration> {
        let last = self.last_tick_wall?;
        if self.wall_per_tick_s <= 0.0 {
            return None;
        }
        let expected = last + Duration::from_secs_f64(self.period as f64 * self.wall_per_tick_s);
        expected.checked_duration_since(Instant::now())
    }

    /// The newest clock message: a tick this participant is due at and has not run, the end of
    /// the run, or nothing new.
    fn poll_clock(&mut self) -> Result<Wake> {
        let mut latest = None;
        while let Some(s) = self.clock.receive()? {
            self.last_clock_wall = wall_ns();
            self.master_dropped = self.master_dropped.max(s.payload().dropped);
            latest = Some((
                s.payload().tick,
                s.payload().end,
                s.payload().header.stamp_ns,
            ));
        }
        match latest {
            Some((_, 1, _)) => Ok(Wake::End),
            Some((tick, _, stamp)) => {
                self.joined_seen_tick = true;
                if tick % self.period != 0 || self.last_tick == Some(tick) {
                    return Ok(Wake::Nothing);
                }
                let now = Instant::now();
                if let (Some(prev), Some(prev_wall)) = (self.last_tick, self.last_tick_wall)
                    && tick > prev
                {
                    // Capped so that a pause (a stopped master, a slow participant) does not make
                    // the next waits sleep through their ticks for long.
                    let per = ((now - prev_wall).as_secs_f64() / (tick - prev) as f64).min(1e-3);
                    self.wall_per_tick_s = if self.wall_per_tick_s > 0.0 {
                        0.9 * self.wall_per_tick_s + 0.1 * per
                    } else {
                        per
                    };
                }
                self.last_tick = Some(tick);
                self.last_tick_wall = Some(now);
                Ok(Wake::Tick(tick, stamp))
            }
            None => Ok(Wake::Nothing),
        }
    }
}

/// A participant that has seen no clock message for this long joins again (ns): a restarted
/// master knows nobody. Far above a healthy run's gaps between ticks (microseconds to a few ms),
/// below the supervisor's health deadline (1 s), so a new master has its participants back
/// before it could be taken for hung.
const REJOIN_AFTER_NS: u64 = 500_000_000;

/// Default of [`LockstepSettings::spin`].
pub const DEFAULT_SPIN_US: u64 = 200;

/// Reads the lockstep settings from the orchestrator's environment.
pub fn settings_from_env(base_period_ns: i64) -> Result<LockstepSettings> {
    let master = std::env::var("BALLBOT_LOCKSTEP_MASTER")
        .map(|v| v == "1")
        .unwrap_or(false);
    let expected = std::env::var("BALLBOT_LOCKSTEP_PARTICIPANTS")
        .map(|v| {
            v.split(',')
                .filter(|s| !s.is_empty())
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default();
    let ms = |var: &str, default: u64| -> Result<Duration> {
        match std::env::var(var) {
            Ok(v) => v.parse::<u64>().map(Duration::from_millis).map_err(|_| {
                Error::Setting(format!("{var}='{v}' is not a number of milliseconds"))
            }),
            Err(_) => Ok(Duration::from_millis(default)),
        }
    };
    let duration_ticks = match std::env::var("BALLBOT_DURATION_S") {
        Ok(v) => {
            let s: f64 = v.parse().map_err(|_| {
                Error::Setting(format!(
                    "BALLBOT_DURATION_S='{v}' is not a number of seconds"
                ))
            })?;
            if !(s.is_finite() && s >= 0.0) {
                return Err(Error::Setting(format!(
                    "BALLBOT_DURATION_S='{v}' must be >= 0"
                )));
            }
            if s == 0.0 {
                None
            } else {
                Some((s * 1e9 / base_period_ns as f64).round() as u64)
            }
        }
        Err(_) => None,
    };
    Ok(LockstepSettings {
        master,
        expected,
        ack_timeout: ms("BALLBOT_LOCKSTEP_TIMEOUT_MS", 2000)?,
        join_timeout: ms("BALLBOT_LOCKSTEP_JOIN_TIMEOUT_MS", 30000)?,
        duration_ticks,
        spin: Duration::from_micros(match std::env::var("BALLBOT_LOCKSTEP_SPIN_US") {
            Ok(v) => v.parse::<u64>().map_err(|_| {
                Error::Setting(format!(
                    "BALLBOT_LOCKSTEP_SPIN_US='{v}' is not a number of microseconds"
                ))
            })?,
            Err(_) => DEFAULT_SPIN_US,
        }),
        economy: economy_from_env()?,
    })
}

/// `BALLBOT_LOCKSTEP_PLAIN=1`: the plain protocol (the benchmark's and the identity test's
/// baseline); `BALLBOT_LOCKSTEP_{SKIP_IDLE,LAZY_WAKE,YIELD}=0|1` switch one saving each.
fn economy_from_env() -> Result<Economy> {
    let flag = |var: &str, default: bool| -> Result<bool> {
        match std::env::var(var).as_deref() {
            Ok("1") => Ok(true),
            Ok("0") => Ok(false),
            Ok(v) => Err(Error::Setting(format!("{var}='{v}' must be 0 or 1"))),
            Err(_) => Ok(default),
        }
    };
    let base = if flag("BALLBOT_LOCKSTEP_PLAIN", false)? {
        Economy::PLAIN
    } else {
        Economy::ALL
    };
    Ok(Economy {
        skip_idle_ticks: flag("BALLBOT_LOCKSTEP_SKIP_IDLE", base.skip_idle_ticks)?,
        lazy_wake: flag("BALLBOT_LOCKSTEP_LAZY_WAKE", base.lazy_wake)?,
        yield_while_polling: flag("BALLBOT_LOCKSTEP_YIELD", base.yield_while_polling)?,
    })
}
