//! An absolute CLOCK_MONOTONIC deadline that a WaitSet can wait on.
//!
//! iceoryx2's WaitSet sleeps in epoll, whose timeout is whole milliseconds (rounded up), so a
//! 1 kHz loop that also waits for inputs woke up to a millisecond late and ran at ~855 Hz. A
//! timerfd armed at the absolute deadline is an ordinary readable descriptor in the same epoll
//! set, and the kernel's hrtimer fires it with microsecond precision.

use std::fmt;

use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;

use crate::error::{Error, Result};

pub struct DeadlineTimer {
    fd: FileDescriptor,
}

impl fmt::Debug for DeadlineTimer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DeadlineTimer").finish_non_exhaustive()
    }
}

fn os_error(what: &str) -> Error {
    Error::io(what)(std::io::Error::last_os_error())
}

impl DeadlineTimer {
    pub fn new() -> Result<Self> {
        // SAFETY: timerfd_create takes no pointers; the result is checked before use.
        let raw = unsafe {
            libc::timerfd_create(
                libc::CLOCK_MONOTONIC,
                libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(os_error("creating the loop's deadline timer"));
        }
        let fd = FileDescriptor::new(raw).ok_or_else(|| {
            crate::error::ipc_detail(
                "creating the loop's deadline timer",
                format!("timerfd_create returned an unusable descriptor {raw}"),
            )
        })?;
        Ok(Self { fd })
    }

    /// Fires once at `deadline_ns` on CLOCK_MONOTONIC (see `clock::monotonic_ns`); a deadline in
    /// the past fires at once. Re-arming replaces the previous deadline.
    pub fn arm_at(&self, deadline_ns: i64) -> Result<()> {
        // A zero it_value would disarm the timer; the earliest representable instant fires at once.
        let deadline_ns = deadline_ns.max(1);
        let spec = libc::itimerspec {
            it_interval: libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            },
            it_value: libc::timespec {
                tv_sec: deadline_ns / 1_000_000_000,
                tv_nsec: deadline_ns % 1_000_000_000,
            },
        };
        // SAFETY: the descriptor is a live timerfd owned by self; spec outlives the call.
        let r = unsafe {
            libc::timerfd_settime(
                self.raw(),
                libc::TFD_TIMER_ABSTIME,
                &spec,
                std::ptr::null_mut(),
            )
        };
        if r < 0 {
            return Err(os_error("arming the loop's deadline timer"));
        }
        Ok(())
    }

    /// Clears a fired expiry so the descriptor stops being readable. Returns whether it had fired.
    pub fn clear(&self) -> bool {
        let mut expirations = 0u64;
        // SAFETY: reads 8 bytes into a u64 from our own non-blocking timerfd.
        let n = unsafe {
            libc::read(
                self.raw(),
                (&mut expirations as *mut u64).cast(),
                std::mem::size_of::<u64>(),
            )
        };
        n == std::mem::size_of::<u64>() as isize && expirations > 0
    }

    fn raw(&self) -> i32 {
        // SAFETY: the value is only passed to syscalls while self (the owner) is alive.
        unsafe { self.fd.native_handle() }
    }
}

impl FileDescriptorBased for DeadlineTimer {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for DeadlineTimer {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::monotonic_ns;

    #[test]
    fn fires_at_the_absolute_deadline_not_before() {
        let t = DeadlineTimer::new().unwrap();
        let deadline = monotonic_ns() + 300_000;
        t.arm_at(deadline).unwrap();
        assert!(!t.clear(), "fired before its deadline");
        while monotonic_ns() < deadline + 200_000 {
            std::hint::spin_loop();
        }
        assert!(t.clear(), "did not fire after its deadline");
        assert!(!t.clear(), "clear did not reset the expiry");
    }

    #[test]
    fn a_deadline_in_the_past_fires_at_once() {
        let t = DeadlineTimer::new().unwrap();
        t.arm_at(monotonic_ns() - 5_000_000).unwrap();
        std::thread::sleep(std::time::Duration::from_micros(50));
        assert!(t.clear());
    }
}
