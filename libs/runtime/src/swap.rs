//! Hot-swap, make-before-break, on the service side.
//!
//! The new instance starts in standby (`BALLBOT_STANDBY=1`): it opens every port and runs its loop
//! with all publishers muted. On the orchestrator's `HANDOVER` command the old instance, right
//! after finishing a tick, publishes a snapshot of its state (serde + bincode) stamped with that
//! tick and mutes itself (it keeps computing, so it can resume if the swap is rolled back). The
//! new instance restores the snapshot before its next tick, skips any tick the old one already
//! published, and unmutes: every tick gets exactly one output on each topic.
//!
//! Hot standby (`standby = true` in the pipeline, real time): a second instance runs its loop
//! muted on the same inputs, told its primary's pid and generation (`BALLBOT_HOT_STANDBY_PID`,
//! `BALLBOT_HOT_STANDBY_OF`). The primary publishes its snapshot every `BALLBOT_STANDBY_SYNC_TICKS`
//! cycles on the same `handover/<svc>` topic, addressed to [`STANDBY_SYNC_GENERATION`]; the
//! standby restores it before its next tick, and at every tick boundary looks at a pidfd of its
//! primary (one non-blocking poll(2)): once the primary is gone it unmutes before that tick's
//! step, with no word from the orchestrator.

use crate::error::Result;
use crate::pubsub::{MuteSwitch, Publisher, Stamping, Subscriber};
use iceoryx2::prelude::*;
use shared_types::messages::{HANDOVER_CAPACITY, control_command};
use shared_types::topics::{HANDOVER_PREFIX, SERVICE_CONTROL_PREFIX, SWAP_QOS};
use shared_types::{HandoverState, ServiceControl};

/// `to_generation` of a periodic snapshot for the hot standby (no instance has this generation).
pub const STANDBY_SYNC_GENERATION: u32 = u32::MAX;

/// Who a hot standby stands in for (from its environment).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HotStandbyOf {
    pub primary_pid: i32,
    pub primary_generation: u32,
    /// A pre-started spare (`BALLBOT_HOT_STANDBY_SPARE=1`): blocks on the pidfd before its loop
    /// and starts from its own fresh state, as a cold restart would, minus the start-up.
    pub spare: bool,
}

/// A pidfd of the primary: readable once the process has exited (even before it is reaped, so a
/// zombie counts as gone, unlike `kill(pid, 0)`), and immune to the pid being reused. The pidfd
/// only fires at the end of the process's teardown, 0.7-4.4 ms after a SIGKILL here (unmapping
/// its shared memory): too late for a 2 ms tick. So the watch also reads the primary's
/// `/proc/<pid>/stat`: a pending SIGKILL from the instant of the kill, PF_EXITING from the first
/// instant of any exit.
pub(crate) struct PrimaryWatch {
    /// None: the primary was already gone when the standby started.
    fd: Option<std::os::fd::OwnedFd>,
    /// `/proc/<pid>/stat`, kept open and re-read in place (no allocation per tick).
    stat: Option<std::fs::File>,
}

/// PF_EXITING of the kernel's task flags (include/linux/sched.h): set as the exit begins.
const PF_EXITING: u64 = 0x4;

/// SIGKILL in a pending-signal bitmap (bit signo - 1).
const SIGKILL_PENDING: u64 = 1 << (libc::SIGKILL - 1);

/// Whether a `/proc/<pid>/stat` line says the process is exiting (PF_EXITING in its flags, the
/// 9th field, or state Z / X) or will: a SIGKILL pending (the 31st field), which the kernel adds
/// to every thread the instant kill(2) returns, before the victim has run again to begin its
/// exit (on 2 busy cores that took long enough for a standby to miss a tick). None when it
/// cannot be parsed.
pub(crate) fn stat_says_exiting(stat: &[u8]) -> Option<bool> {
    // The command name (field 2) is in parentheses and may hold spaces: fields after the last ')'.
    let close = stat.iter().rposition(|&b| b == b')')?;
    let rest = std::str::from_utf8(&stat[close + 1..]).ok()?;
    let mut f = rest.split_ascii_whitespace();
    let state = f.next()?;
    let flags: u64 = f.nth(5)?.parse().ok()?;
    let killed = f
        .nth(21)
        .and_then(|p| p.parse::<u64>().ok())
        .is_some_and(|p| p & SIGKILL_PENDING != 0);
    Some(flags & PF_EXITING != 0 || state == "Z" || state == "X" || killed)
}

impl PrimaryWatch {
    pub fn open(pid: i32) -> Result<Self> {
        // SAFETY: pidfd_open takes a pid and flags and returns a new fd or -1.
        let r = unsafe { libc::syscall(libc::SYS_pidfd_open, pid, 0) };
        if r < 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::ESRCH) {
                return Ok(Self {
                    fd: None,
                    stat: None,
                });
            }
            return Err(crate::Error::io(format!(
                "watching the primary (pid {pid}) with pidfd_open"
            ))(e));
        }
        // SAFETY: a fresh fd that nothing else owns.
        let fd = unsafe { <std::os::fd::OwnedFd as std::os::fd::FromRawFd>::from_raw_fd(r as i32) };
        // Opened after the pidfd: if the pid was reused in between, the pidfd has fired already.
        let stat = std::fs::File::open(format!("/proc/{pid}/stat")).ok();
        Ok(Self { fd: Some(fd), stat })
    }

    /// Has the primary exited, or begun to? One poll(2) with a zero timeout and one pread(2).
    pub fn gone(&self) -> bool {
        if self.wait(0) {
            return true;
        }
        let Some(f) = &self.stat else { return false };
        let mut buf = [0u8; 1024];
        match std::os::unix::fs::FileExt::read_at(f, &mut buf, 0) {
            Ok(n) => stat_says_exiting(&buf[..n]).unwrap_or(false),
            // Reaped between the two looks.
            Err(_) => true,
        }
    }

    /// Waits up to `timeout_ms` for the primary to exit; whether it has.
    pub fn wait(&self, timeout_ms: i32) -> bool {
        let Some(fd) = &self.fd else { return true };
        let mut p = libc::pollfd {
            fd: std::os::fd::AsRawFd::as_raw_fd(fd),
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let n = unsafe { libc::poll(&mut p, 1, timeout_ms) };
        n > 0 && p.revents != 0
    }
}

/// A running hot standby.
pub(crate) struct HotStandby {
    pub of: HotStandbyOf,
    pub watch: PrimaryWatch,
}

pub(crate) enum Event {
    /// Old instance: hand the state over to this generation now.
    Handover(u32),
    /// Rolled back: publish again.
    Resume,
}

pub(crate) struct SwapPort {
    generation: u32,
    ctl: Subscriber<ServiceControl>,
    handover_pub: Publisher<HandoverState>,
    handover_sub: Subscriber<HandoverState>,
    pub mute: MuteSwitch,
    /// Waiting for a snapshot (new instance).
    pub standby: bool,
    /// Handed over, computing without publishing (old instance).
    pub shadow: bool,
    /// Hot standby: muted until the primary is gone.
    pub hot: Option<HotStandby>,
    /// As the primary of a service with a hot standby: a snapshot every this many cycles (0: none).
    pub sync_every: u64,
    /// The bytes of the newest periodic snapshot received (kept: no allocation per sync).
    pub sync_buf: Vec<u8>,
}

impl SwapPort {
    pub fn new(
        node: &Node<ipc::Service>,
        service: &str,
        generation: u32,
        standby: bool,
        hot: Option<HotStandbyOf>,
        sync_every: u64,
        mute: MuteSwitch,
    ) -> Result<Self> {
        let stamping = Stamping {
            generation,
            flags: 0,
        };
        let ctl = Subscriber::new(
            node,
            &format!("{SERVICE_CONTROL_PREFIX}{service}"),
            &SWAP_QOS,
            SWAP_QOS.buffer,
            false,
        )?;
        let topic = format!("{HANDOVER_PREFIX}{service}");
        let handover_pub = Publisher::new(node, &topic, &SWAP_QOS, stamping)?;
        let handover_sub = Subscriber::new(node, &topic, &SWAP_QOS, SWAP_QOS.buffer, false)?;
        let hot = match hot {
            Some(of) => Some(HotStandby {
                of,
                watch: PrimaryWatch::open(of.primary_pid)?,
            }),
            None => None,
        };
        mute.set(standby || hot.is_some());
        Ok(Self {
            generation,
            ctl,
            handover_pub,
            handover_sub,
            mute,
            standby,
            shadow: false,
            hot,
            sync_every,
            sync_buf: Vec::new(),
        })
    }

    /// Orchestrator commands addressed to this instance.
    pub fn poll_commands(&mut self) -> Result<Vec<Event>> {
        let mut out = Vec::new();
        while let Some(s) = self.ctl.receive()? {
            let c = *s.payload();
            if self.hot.is_some() {
                // A hot standby takes no part in a swap (the supervisor stops it first).
                continue;
            }
            match c.command {
                control_command::HANDOVER
                    if !self.standby && !self.shadow && c.generation != self.generation =>
                {
                    out.push(Event::Handover(c.generation))
                }
                control_command::RESUME if c.generation == self.generation && self.shadow => {
                    out.push(Event::Resume)
                }
                _ => {}
            }
        }
        Ok(out)
    }

    /// A snapshot addressed to this (standby) instance: (stamp of the last published tick, bytes).
    pub fn poll_snapshot(&mut self) -> Result<Option<(i64, Vec<u8>)>> {
        let mut found = None;
        while let Some(s) = self.handover_sub.receive()? {
            let h = s.payload();
            if self.standby && h.to_generation == self.generation {
                let n = (h.len as usize).min(HANDOVER_CAPACITY);
                found = Some((h.last_tick_stamp_ns, h.state[..n].to_vec()));
            }
        }
        Ok(found)
    }

    /// Hot standby: the stamp of the newest periodic snapshot of its primary since the last call
    /// (its bytes in `sync_buf`), if any.
    pub fn poll_sync(&mut self) -> Result<Option<i64>> {
        let Some(hot) = &self.hot else {
            return Ok(None);
        };
        let from = hot.of.primary_generation;
        let mut found = None;
        while let Some(s) = self.handover_sub.receive()? {
            let h = s.payload();
            if h.to_generation == STANDBY_SYNC_GENERATION && h.from_generation == from {
                let n = (h.len as usize).min(HANDOVER_CAPACITY);
                self.sync_buf.clear();
                self.sync_buf.extend_from_slice(&h.state[..n]);
                found = Some(h.last_tick_stamp_ns);
            }
        }
        Ok(found)
    }

    pub fn send_snapshot(
        &mut self,
        last_tick_stamp_ns: i64,
        to_generation: u32,
        bytes: &[u8],
    ) -> Result<()> {
        if bytes.len() > HANDOVER_CAPACITY {
            return Err(crate::Error::step(
                "sending the state for a hot-swap",
                format!(
                    "its snapshot of {} bytes exceeds the handover capacity of {HANDOVER_CAPACITY}",
                    bytes.len()
                ),
            ));
        }
        let from_generation = self.generation;
        // Written in shared memory: a periodic sync then costs a copy of the snapshot's bytes and
        // a memset of the rest, not three passes over 64 KiB through the stack.
        // SAFETY: every field but the header is written below (the unused tail zeroed).
        unsafe {
            self.handover_pub.publish_in_place(last_tick_stamp_ns, |m| {
                let p = m.as_mut_ptr();
                std::ptr::addr_of_mut!((*p).last_tick_stamp_ns).write(last_tick_stamp_ns);
                std::ptr::addr_of_mut!((*p).from_generation).write(from_generation);
                std::ptr::addr_of_mut!((*p).to_generation).write(to_generation);
                std::ptr::addr_of_mut!((*p).len).write(bytes.len() as u32);
                let state = std::ptr::addr_of_mut!((*p).state) as *mut u8;
                std::ptr::copy_nonoverlapping(bytes.as_ptr(), state, bytes.len());
                std::ptr::write_bytes(state.add(bytes.len()), 0, HANDOVER_CAPACITY - bytes.len());
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stat_line_says_whether_the_process_exits() {
        // state R, flags 0x400140 (no PF_EXITING); a name with spaces and parentheses.
        let running = b"4242 (stub (x) y) R 1 4242 4242 0 -1 4194624 10 0 0 0 5 1 0 0 20 0 1 0";
        assert_eq!(stat_says_exiting(running), Some(false));
        // The same with PF_EXITING (0x4) set: the exit has begun.
        let exiting = b"4242 (stub (x) y) R 1 4242 4242 0 -1 4194628 10 0 0 0 5 1 0 0 20 0 1 0";
        assert_eq!(stat_says_exiting(exiting), Some(true));
        let zombie = b"4242 (stub) Z 1 4242 4242 0 -1 4194624 10 0 0 0 5 1 0 0 20 0 1 0";
        assert_eq!(stat_says_exiting(zombie), Some(true));
        // A full line (52 fields) of a running process, then with SIGKILL (bit 8) pending.
        let full = |pending: u64| {
            let mut fields: Vec<String> = "4242 (stub) S 1 4242 4242 0 -1 4194624"
                .split(' ')
                .map(String::from)
                .collect();
            fields.resize(52, "0".into());
            fields[30] = pending.to_string();
            fields.join(" ").into_bytes()
        };
        assert_eq!(stat_says_exiting(&full(0)), Some(false));
        // SIGTERM (bit 14) pending: the process may still handle it and live on.
        assert_eq!(stat_says_exiting(&full(1 << 14)), Some(false));
        assert_eq!(stat_says_exiting(&full(1 << 8)), Some(true));
        assert_eq!(stat_says_exiting(b"garbage"), None);
        assert_eq!(stat_says_exiting(b"1 (x) R 1 2"), None);
    }

    #[test]
    fn this_process_is_not_exiting_and_a_reaped_child_is_gone() {
        let me = std::fs::read(format!("/proc/{}/stat", std::process::id())).unwrap();
        assert_eq!(stat_says_exiting(&me), Some(false));
        let mut child = std::process::Command::new("sleep")
            .arg("5")
            .spawn()
            .unwrap();
        let w = PrimaryWatch::open(child.id() as i32).unwrap();
        assert!(!w.gone());
        child.kill().unwrap();
        child.wait().unwrap();
        assert!(w.gone());
        // A pid that does not exist: gone from the start.
        assert!(PrimaryWatch::open(i32::MAX - 1).unwrap().gone());
    }
}
