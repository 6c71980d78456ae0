//! SIGINT/SIGTERM through signal-hook. iceoryx2 would install its own handlers on the first wait
//! and does not chain them, which silently disables signal-hook's; every Node and WaitSet of the
//! runtime is therefore created with `SignalHandlingMode::Disabled` and this flag is the only
//! source of truth. A wait interrupted by a signal just means "check the flag".

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Clone)]
pub struct ShutdownFlag(Arc<AtomicBool>);

impl ShutdownFlag {
    /// Registers SIGINT and SIGTERM. A second signal while shutting down exits at once with 130,
    /// so a wedged process can still be stopped from the terminal.
    pub fn install() -> std::io::Result<Self> {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register_conditional_shutdown(sig, 130, Arc::clone(&flag))?;
            signal_hook::flag::register(sig, Arc::clone(&flag))?;
        }
        Ok(Self(flag))
    }

    /// A flag not connected to signals (tests, embedded use).
    pub fn manual() -> Self {
        Self(Arc::new(AtomicBool::new(false)))
    }

    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    pub fn request(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
}
