//! Logs go to stderr as plain lines; the orchestrator prefixes them with the service name and
//! stores them. `BALLBOT_LOG` (or `RUST_LOG`) sets the filter, default `info`.
//!
//! When the orchestrator dies its end of the pipe goes with it, and a write to stderr fails
//! (EPIPE; SIGPIPE is ignored). The service then goes on logging into its log file
//! (`BALLBOT_LOG_FILE`, set by the orchestrator), so what it says while unsupervised is kept, and
//! never panics on a log line (tracing's own fallback would `eprintln!` the error, which panics
//! on that same broken stderr).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// Where a service logs when its stderr is gone.
pub const LOG_FILE_ENV: &str = "BALLBOT_LOG_FILE";

pub fn init(service: &str) {
    use tracing_subscriber::EnvFilter;
    let filter = std::env::var("BALLBOT_LOG")
        .or_else(|_| std::env::var("RUST_LOG"))
        .unwrap_or_else(|_| "info".into());
    let _ = FALLBACK.set(std::env::var_os(LOG_FILE_ENV).map(PathBuf::from));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::new(filter))
        .with_writer(|| LogWriter)
        .log_internal_errors(false)
        .with_target(false)
        .without_time()
        .with_ansi(false)
        .try_init();
    // iceoryx2 logs through its own logger: keep it to warnings so it does not drown ours.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);
    tracing::debug!(service, "logging initialised");
}

static FALLBACK: std::sync::OnceLock<Option<PathBuf>> = std::sync::OnceLock::new();
static STDERR_BROKEN: AtomicBool = AtomicBool::new(false);
static FILE: Mutex<Option<std::fs::File>> = Mutex::new(None);

/// stderr while it works, then the log file.
struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.write_all(buf).map(|_| buf.len())
    }

    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        if !STDERR_BROKEN.load(Ordering::Relaxed) {
            match std::io::stderr().write_all(buf) {
                Ok(()) => return Ok(()),
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
                    STDERR_BROKEN.store(true, Ordering::Relaxed);
                }
                Err(e) => return Err(e),
            }
        }
        to_file(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

fn to_file(buf: &[u8]) -> std::io::Result<()> {
    let Some(Some(path)) = FALLBACK.get() else {
        return Ok(());
    };
    let mut file = FILE.lock().unwrap_or_else(|p| p.into_inner());
    if file.is_none() {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)?;
        let _ = writeln!(
            f,
            "# pid {}: stderr is gone (the orchestrator died): logging here",
            std::process::id()
        );
        *file = Some(f);
    }
    file.as_mut().map_or(Ok(()), |f| f.write_all(buf))
}
