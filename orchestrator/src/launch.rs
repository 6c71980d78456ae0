//! Starting, watching and stopping service processes.

use crate::config::{Mode, PipelineConfig, ServiceConfig};
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where the orchestrator looks for service executables first: its own directory (cargo puts
/// every bin of the workspace there).
pub fn bin_dir() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Resolves a service's `bin`: a path if it contains '/', else next to the orchestrator, else PATH.
pub fn resolve_bin(bin: &str) -> Result<PathBuf> {
    if bin.contains('/') {
        let p = PathBuf::from(bin);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(Error::invalid(format!("executable '{bin}' does not exist")))
        };
    }
    let local = bin_dir().join(bin);
    if local.is_file() {
        return Ok(local);
    }
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let p = dir.join(bin);
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    Err(Error::invalid(format!(
        "executable '{bin}' not found next to {} nor on PATH (build the workspace: cargo build --release)",
        bin_dir().display()
    )))
}

/// Starts this build's `orchestrator` with `args` (a bench's own pipeline), its output in
/// `log_path`; the caller stops it by pid.
pub fn spawn_orchestrator(args: &[&str], env: &[(&str, &str)], log_path: &Path) -> Result<Child> {
    let exe = bin_dir().join("orchestrator");
    let log = File::create(log_path).map_err(Error::io("creating", log_path))?;
    Command::new(&exe)
        .args(args)
        .envs(env.iter().copied())
        .stdin(Stdio::null())
        .stdout(log.try_clone().map_err(Error::io("sharing", log_path))?)
        .stderr(log)
        .spawn()
        .map_err(Error::service(
            "orchestrator",
            format!("starting {}", exe.display()),
        ))
}

/// Environment for one service process.
pub fn service_env(
    cfg: &PipelineConfig,
    svc: &ServiceConfig,
    domain: &str,
    generation: u32,
    participants: &[String],
) -> Vec<(String, String)> {
    let mut env = vec![
        ("BALLBOT_DOMAIN".into(), domain.to_string()),
        ("BALLBOT_SERVICE".into(), svc.name.clone()),
        ("BALLBOT_CLOCK".into(), cfg.mode.as_str().to_string()),
        ("BALLBOT_GENERATION".into(), generation.to_string()),
        ("BALLBOT_SEED".into(), cfg.seed.to_string()),
        ("BALLBOT_RATE_HZ".into(), svc.rate_hz.to_string()),
        ("BALLBOT_BASE_RATE_HZ".into(), cfg.base_rate_hz.to_string()),
        (
            "BALLBOT_LOCKSTEP_TIMEOUT_MS".into(),
            cfg.lockstep_timeout_ms.to_string(),
        ),
        (
            "BALLBOT_LOCKSTEP_SPIN_US".into(),
            cfg.lockstep_spin_us.to_string(),
        ),
    ];
    if cfg.mode == Mode::Lockstep && svc.name == cfg.clock_master {
        env.push(("BALLBOT_LOCKSTEP_MASTER".into(), "1".into()));
        env.push((
            "BALLBOT_LOCKSTEP_PARTICIPANTS".into(),
            participants.join(","),
        ));
        env.push(("BALLBOT_DURATION_S".into(), cfg.duration_s.to_string()));
    }
    if cfg.mode == Mode::Realtime
        && let Some(p) = svc.rt_priority
    {
        env.push(("BALLBOT_RT_PRIORITY".into(), p.to_string()));
    }
    env.extend(svc.env.iter().cloned());
    env
}

/// A running service process: our own child, or one a predecessor orchestrator started and this
/// one adopted (watched through a pidfd, since only its parent could reap it).
pub struct Managed {
    pub name: String,
    process: Process,
    pub started: Instant,
    pub generation: u32,
    pub exit: Option<ExitStatus>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

enum Process {
    Child(Child),
    Adopted { pid: u32, pidfd: OwnedFd },
}

/// The wait status an adopted process is given when it ends: its real one went to its new parent.
/// Reported as a failure (exit code 1), since nothing says it ended cleanly.
fn unknown_exit() -> ExitStatus {
    use std::os::unix::process::ExitStatusExt;
    ExitStatus::from_raw(1 << 8)
}

impl Managed {
    /// Takes over a live service process another orchestrator started (it was reparented when
    /// that one died). Its logs are not ours: they went to the dead orchestrator's pipes.
    pub fn adopt(name: &str, pid: u32, generation: u32) -> Result<Self> {
        // SAFETY: pidfd_open(2) takes a pid and flags and returns a new descriptor or -1.
        let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, pid as libc::pid_t, 0) };
        if fd < 0 {
            return Err(Error::Service {
                service: name.to_string(),
                what: format!("adopting its live process {pid}"),
                source: Some(Box::new(std::io::Error::last_os_error())),
            });
        }
        // SAFETY: a descriptor pidfd_open just returned, owned by nobody else.
        let pidfd = unsafe { OwnedFd::from_raw_fd(fd as i32) };
        Ok(Self {
            name: name.to_string(),
            process: Process::Adopted { pid, pidfd },
            started: Instant::now(),
            generation,
            exit: None,
            threads: Vec::new(),
        })
    }

    pub fn pid(&self) -> u32 {
        match &self.process {
            Process::Child(c) => c.id(),
            Process::Adopted { pid, .. } => *pid,
        }
    }

    /// Whether this instance was adopted from a predecessor orchestrator.
    pub fn adopted(&self) -> bool {
        matches!(self.process, Process::Adopted { .. })
    }

    /// Non-blocking: records and returns the exit status once the process ended.
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.exit.is_none() {
            self.exit = match &mut self.process {
                Process::Child(c) => c.try_wait().ok().flatten(),
                Process::Adopted { pidfd, .. } => pidfd_ended(pidfd).then(unknown_exit),
            };
        }
        self.exit
    }

    pub fn signal(&self, sig: i32) {
        if self.exit.is_some() {
            return;
        }
        match &self.process {
            // SAFETY: kill(2) on the pid of our own un-reaped child.
            Process::Child(c) => unsafe {
                libc::kill(c.id() as i32, sig);
            },
            // SAFETY: pidfd_send_signal(2) reaches exactly the process the pidfd was opened on,
            // never a later process that reused its pid.
            Process::Adopted { pidfd, .. } => unsafe {
                libc::syscall(
                    libc::SYS_pidfd_send_signal,
                    pidfd.as_raw_fd(),
                    sig,
                    std::ptr::null::<libc::siginfo_t>(),
                    0,
                );
            },
        }
    }

    /// SIGTERM, then SIGKILL after `grace`; always reaps (our own children).
    pub fn stop(&mut self, grace: Duration) -> ExitStatus {
        if let Some(s) = self.poll() {
            return s;
        }
        self.signal(libc::SIGTERM);
        let t0 = Instant::now();
        while t0.elapsed() < grace {
            if let Some(s) = self.poll() {
                if self.adopted() {
                    // It ended on our SIGTERM, within the grace: as a clean stop does.
                    use std::os::unix::process::ExitStatusExt;
                    self.exit = Some(ExitStatus::from_raw(0));
                    return ExitStatus::from_raw(0);
                }
                return s;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        tracing::warn!("{} did not stop within {grace:?}: killing it", self.name);
        self.signal(libc::SIGKILL);
        let s = match &mut self.process {
            Process::Child(c) => c.wait().expect("waiting for a killed child"),
            Process::Adopted { pidfd, .. } => {
                while !pidfd_ended(pidfd) && t0.elapsed() < grace * 2 + Duration::from_secs(1) {
                    std::thread::sleep(Duration::from_millis(2));
                }
                use std::os::unix::process::ExitStatusExt;
                ExitStatus::from_raw(libc::SIGKILL)
            }
        };
        self.exit = Some(s);
        s
    }

    /// Waits for the log forwarders to finish (after the process ended).
    pub fn join_logs(&mut self) {
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Where log lines go.
#[derive(Clone)]
pub struct LogSink {
    pub dir: PathBuf,
    /// Echo every line to the orchestrator's stdout with a `[service]` prefix.
    pub echo: bool,
}

impl LogSink {
    /// The log file of `service` (its instances append to it, and so does the service itself
    /// once its stderr pipe is gone).
    pub fn path_of(&self, service: &str) -> PathBuf {
        self.dir.join(format!("{service}.log"))
    }
}

fn forward(
    name: String,
    stream: impl std::io::Read + Send + 'static,
    file: Arc<Mutex<File>>,
    echo: bool,
) -> Option<std::thread::JoinHandle<()>> {
    // Two per service instance (stdout, stderr), about 30 in the main job: a small stack each
    // (a line buffer and a write; the 2 MiB default is address space, but touched pages add up).
    let spawned = std::thread::Builder::new()
        .name(format!("log-{name}"))
        .stack_size(128 * 1024)
        .spawn(move || forward_lines(&name, stream, &file, echo));
    match spawned {
        Ok(h) => Some(h),
        Err(e) => {
            tracing::warn!("no log forwarder ({e}): that instance's output is lost");
            None
        }
    }
}

fn forward_lines(name: &str, stream: impl std::io::Read, file: &Mutex<File>, echo: bool) {
    let mut r = BufReader::new(stream);
    let mut buf = Vec::new();
    loop {
        buf.clear();
        match r.read_until(b'\n', &mut buf) {
            Ok(0) | Err(_) => break,
            Ok(_) => {
                let line = String::from_utf8_lossy(&buf);
                let line = line.trim_end();
                if let Ok(mut f) = file.lock() {
                    let _ = writeln!(f, "{line}");
                }
                if echo {
                    println!("[{name}] {line}");
                }
            }
        }
    }
}

/// Starts one service process in its own process group (so a terminal Ctrl-C reaches only the
/// orchestrator, which then stops the services in order).
pub fn spawn(
    svc: &ServiceConfig,
    bin: &Path,
    env: &[(String, String)],
    logs: &LogSink,
    generation: u32,
) -> Result<Managed> {
    std::fs::create_dir_all(&logs.dir).map_err(Error::io("creating", &logs.dir))?;
    let log_path = logs.path_of(&svc.name);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(Error::io("opening", &log_path))?;
    // The command line heads each instance's log: what exactly ran (a run's files, its seed).
    let mut file = file;
    let _ = writeln!(
        file,
        "# generation {generation}: {} {}",
        bin.display(),
        svc.args.join(" ")
    );
    let file = Arc::new(Mutex::new(file));
    let mut cmd = Command::new(bin);
    cmd.args(&svc.args)
        .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0);
    let mut child = cmd.spawn().map_err(Error::service(
        &svc.name,
        format!("starting {}", bin.display()),
    ))?;
    let out = child.stdout.take().expect("piped stdout");
    let err = child.stderr.take().expect("piped stderr");
    let threads = [
        forward(svc.name.clone(), out, file.clone(), logs.echo),
        forward(svc.name.clone(), err, file, logs.echo),
    ]
    .into_iter()
    .flatten()
    .collect();
    Ok(Managed {
        name: svc.name.clone(),
        process: Process::Child(child),
        started: Instant::now(),
        generation,
        exit: None,
        threads,
    })
}

/// SIGKILLs every process still alive on `domain` but this one (services an orchestrator left
/// behind when it died and nobody adopted), through pidfds, so only those very processes are
/// hit; returns how many.
pub fn kill_orphans(domain: &runtime::Domain) -> usize {
    let _ = domain.cleanup_dead_nodes();
    let Ok(alive) = domain.alive_nodes() else {
        return 0;
    };
    let mut n = 0;
    for (name, pid) in alive {
        if pid as u32 == std::process::id() {
            continue;
        }
        if let Ok(m) = Managed::adopt(&name, pid as u32, 0) {
            m.signal(libc::SIGKILL);
            n += 1;
        }
    }
    let t0 = Instant::now();
    while n > 0
        && t0.elapsed() < Duration::from_secs(3)
        && domain
            .alive_nodes()
            .is_ok_and(|a| a.iter().any(|(_, p)| *p as u32 != std::process::id()))
    {
        std::thread::sleep(Duration::from_millis(20));
        let _ = domain.cleanup_dead_nodes();
    }
    n
}

/// Whether the process behind `pidfd` has ended (its pidfd is readable).
fn pidfd_ended(pidfd: &OwnedFd) -> bool {
    let mut p = libc::pollfd {
        fd: pidfd.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd, zero timeout.
    let n = unsafe { libc::poll(&mut p, 1, 0) };
    n > 0 && p.revents != 0
}

/// Describes an exit status for people.
pub fn describe(s: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit status {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        _ => "unknown status".into(),
    }
}
