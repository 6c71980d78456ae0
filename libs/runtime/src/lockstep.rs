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

use crate::clock::wall_ns;
use crate::error::{Error, Result};
use crate::pubsub::{Publisher, Stamping, Subscriber, open_event};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use shared_types::messages::ack_kind;
use shared_types::topics::{LOCKSTEP_ACK, LOCKSTEP_CLOCK, LOCKSTEP_WAKE_PREFIX};
use shared_types::{FixedStr, LockstepAck, LockstepClock, Qos};
use std::collections::{BTreeMap, BTreeSet};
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
}

/// One pass of a bounded poll: let a runnable process on this core go first (the pipeline has
/// more processes than cores), then look again.
fn spin_pause() {
    std::hint::spin_loop();
    // SAFETY: sched_yield takes no arguments and only affects scheduling.
    unsafe { libc::sched_yield() };
}

struct Participant {
    period: u64,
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
    parts: BTreeMap<String, Participant>,
    settings: LockstepSettings,
    /// Participants dropped so far (announced with every tick).
    dropped: u32,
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
            parts: BTreeMap::new(),
            settings,
            dropped: 0,
        })
    }

    fn add(&mut self, node: &Node<ipc::Service>, name: &str, period: u64, pid: u32) -> Result<()> {
        if self.parts.contains_key(name) {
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
        self.parts.insert(
            name.to_string(),
            Participant {
                period: period.max(1),
                pid,
                notifier,
                _ev: ev,
            },
        );
        Ok(())
    }

    /// Processes queued acknowledgements; returns the names that completed `tick`.
    fn drain(
        &mut self,
        node: &Node<ipc::Service>,
        tick: Option<u64>,
        done: &mut BTreeSet<String>,
    ) -> Result<()> {
        let mut joins = Vec::new();
        while let Some(s) = self.acks.receive()? {
            let a = *s.payload();
            let name = a.participant.as_str().to_string();
            match a.kind {
                ack_kind::JOIN => joins.push((name, a.period_ticks, a.pid)),
                ack_kind::DONE if Some(a.tick) == tick => {
                    done.insert(name);
                }
                ack_kind::LEAVE => {
                    if self.parts.remove(&name).is_some() {
                        tracing::info!("lockstep: participant '{name}' left");
                    }
                    done.insert(name);
                }
                _ => {}
            }
        }
        for (n, p, pid) in joins {
            self.add(node, &n, p, pid)?;
        }
        Ok(())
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
        let mut scratch = BTreeSet::new();
        loop {
            self.drain(node, None, &mut scratch)?;
            let missing: Vec<_> = self
                .settings
                .expected
                .iter()
                // A restarted participant joins as `name@generation`.
                .filter(|e| {
                    !self
                        .parts
                        .keys()
                        .any(|k| k == *e || k.split('@').next() == Some(e.as_str()))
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
    /// for a dead participant is not a hang of the master.
    pub fn run_tick(
        &mut self,
        node: &Node<ipc::Service>,
        tick: u64,
        stamp_ns: i64,
        keepalive: &mut dyn FnMut() -> Result<()>,
    ) -> Result<()> {
        let due: BTreeSet<String> = self
            .parts
            .iter()
            .filter(|(_, p)| tick.is_multiple_of(p.period))
            .map(|(n, _)| n.clone())
            .collect();
        self.clock.publish_at(
            stamp_ns,
            LockstepClock {
                tick,
                end: 0,
                dropped: self.dropped,
                ..Default::default()
            },
        )?;
        for n in &due {
            if let Some(p) = self.parts.get(n) {
                let _ = p.notifier.notify();
            }
        }
        let mut done = BTreeSet::new();
        let mut last_progress = Instant::now();
        let spin_until = last_progress + self.settings.spin;
        loop {
            self.drain(node, Some(tick), &mut done)?;
            // Checked on every pass of the poll: no allocation here.
            let waiting = |n: &&String| !done.contains(*n) && self.parts.contains_key(*n);
            if !due.iter().any(|n| waiting(&n)) {
                return Ok(());
            }
            if last_progress.elapsed() > self.settings.ack_timeout {
                let names: Vec<String> = due.iter().filter(waiting).cloned().collect();
                for n in &names {
                    tracing::warn!(
                        "lockstep: '{n}' did not finish tick {tick} within {:?}; continuing without it",
                        self.settings.ack_timeout
                    );
                    self.parts.remove(n);
                    self.dropped += 1;
                }
                return Ok(());
            }
            if Instant::now() < spin_until {
                spin_pause();
                continue;
            }
            let before = done.len();
            self.wait_acks(Duration::from_millis(50));
            if done.len() != before {
                last_progress = Instant::now();
            }
            // Off the spinning path: one syscall per waiting participant per blocking wait.
            self.drop_exited(&due, &done);
            keepalive()?;
        }
    }

    /// Drops the due participants not done whose process no longer exists.
    fn drop_exited(&mut self, due: &BTreeSet<String>, done: &BTreeSet<String>) {
        for n in due {
            let Some(p) = self.parts.get(n) else { continue };
            // SAFETY: kill with signal 0 sends nothing; it only checks that the pid exists.
            if done.contains(n) || p.pid == 0 || unsafe { libc::kill(p.pid as i32, 0) } == 0 {
                continue;
            }
            if std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH) {
                tracing::warn!(
                    "lockstep: '{n}' exited (pid {}); continuing without it",
                    p.pid
                );
                self.parts.remove(n);
                self.dropped += 1;
            }
        }
    }

    /// Tells every participant the run is over.
    pub fn finish(&mut self, stamp_ns: i64, tick: u64) -> Result<()> {
        self.clock.publish_at(
            stamp_ns,
            LockstepClock {
                tick,
                end: 1,
                dropped: self.dropped,
                ..Default::default()
            },
        )?;
        for p in self.parts.values() {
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
        if let Some(early) = self
            .time_until_expected()
            .and_then(|t| t.checked_sub(self.spin))
        {
            let _ = self.wake.timed_wait(|_| {}, early);
            match self.poll_clock()? {
                Wake::Nothing => {}
                w => {
                    let _ = self.wake.try_wait(|_| {});
                    return Ok(w);
                }
            }
        }
        let spin_until = Instant::now() + self.spin;
        loop {
            match self.poll_clock()? {
                Wake::Nothing if Instant::now() < spin_until => spin_pause(),
                Wake::Nothing => break,
                w => {
                    let _ = self.wake.try_wait(|_| {});
                    return Ok(w);
                }
            }
        }
        let _ = self.wake.timed_wait(|_| {}, timeout);
        let _ = self.wake.try_wait(|_| {});
        self.poll_clock()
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
    })
}
