//! `orchestrator run`: start every service of a pipeline as its own process, record, stop on
//! Ctrl-C / SIGTERM or at the end of the duration, reap every child, clean the domain.

use crate::config::{Mode, PipelineConfig};
use crate::error::{Error, Result};
use crate::launch::LogSink;
use crate::recorder::{self, Progress, RecorderSpec};
use crate::supervisor::{StopReason, Supervisor};
use runtime::control::ControlServer;
use runtime::signals::ShutdownFlag;
use runtime::{ClockMode, Domain};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Command-line overrides of a pipeline file.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub domain: Option<String>,
    pub mode: Option<Mode>,
    pub duration_s: Option<f64>,
    pub seed: Option<u64>,
}

impl Overrides {
    pub fn apply(&self, cfg: &mut PipelineConfig) {
        if let Some(m) = self.mode {
            cfg.mode = m;
        }
        if let Some(d) = self.duration_s {
            cfg.duration_s = d;
        }
        if let Some(s) = self.seed {
            cfg.seed = s;
        }
        if self.domain.is_some() {
            cfg.domain = self.domain.clone();
        }
    }
}

/// Options of one run.
pub struct RunOptions {
    /// Directory for logs and the recording.
    pub out_dir: PathBuf,
    /// Echo service logs to stdout.
    pub echo_logs: bool,
    /// Called about 10 times a second with the recorder's progress (sim seconds).
    pub on_progress: Option<Box<dyn FnMut(f64)>>,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub domain: String,
    pub wall_s: f64,
    /// Simulated seconds covered by the recording (0 without a recorder).
    pub sim_s: f64,
    pub recording: Option<PathBuf>,
    pub recorded_messages: u64,
    /// Services that did not exit cleanly: (name, description).
    pub failures: Vec<(String, String)>,
    pub interrupted: bool,
    /// Simulated seconds per wall-clock second while the pipeline ran (start-up excluded).
    pub realtime_factor: f64,
    /// A critical service went past its restart intensity: the pipeline was stopped safely.
    pub escalation: Option<String>,
    /// Services the supervisor restarted, with how often.
    pub restarts: Vec<(String, u32)>,
    /// Lockstep: participants the clock master dropped (silent past the timeout).
    pub lockstep_dropped: u32,
}

fn to_clock(m: Mode) -> ClockMode {
    match m {
        Mode::Realtime => ClockMode::Realtime,
        Mode::Lockstep => ClockMode::Lockstep,
    }
}

/// Nodes of tools that may watch a domain before and while a pipeline runs.
const TOOL_NODES: &[&str] = &["tap", "orchestrator-client", "probe"];

/// Refuses a domain that another pipeline uses: two pipelines on one domain would mix their
/// topics. Tools (tap, status queries) do not count.
pub fn check_domain_free(domain: &Domain) -> Result<()> {
    let alive = live_nodes(domain)?;
    refuse_other_orchestrator(domain, &alive)?;
    if alive.is_empty() {
        return Ok(());
    }
    Err(in_use(
        domain,
        &alive,
        "stop that pipeline or pick another --domain",
    ))
}

/// The domain's live processes that `refused` picks, as an error naming them and `why`.
fn refuse_those(
    domain: &Domain,
    alive: &[(String, i32)],
    refused: impl Fn(&(String, i32)) -> bool,
    why: &str,
) -> Result<()> {
    let those: Vec<(String, i32)> = alive.iter().filter(|p| refused(p)).cloned().collect();
    if those.is_empty() {
        Ok(())
    } else {
        Err(in_use(domain, &those, why))
    }
}

/// The live services of a domain that this pipeline can adopt: left running by an orchestrator
/// that died (SIGKILL, crash), each named as one of this pipeline's services. Refuses a domain
/// another orchestrator still supervises, one used by processes that are not this pipeline's
/// services, and adoption in lockstep (a lockstep run does not outlive its clock's pacing).
pub fn adoptable_services(domain: &Domain, cfg: &PipelineConfig) -> Result<Vec<(String, i32)>> {
    let alive = live_nodes(domain)?;
    refuse_other_orchestrator(domain, &alive)?;
    if alive.is_empty() {
        return Ok(alive);
    }
    refuse_those(
        domain,
        &alive,
        |(n, _)| !cfg.services.iter().any(|s| &s.name == n),
        "they are not services of this pipeline, so they cannot be adopted; stop that pipeline or pick another --domain",
    )?;
    // Only what an orchestrator started (it tells each instance so in its environment): a
    // process started by hand under a service's name is not ours to adopt.
    refuse_those(
        domain,
        &alive,
        |(_, pid)| !started_by_an_orchestrator(*pid, domain.name()),
        "no orchestrator started them, so they cannot be adopted; stop them or pick another --domain",
    )?;
    if cfg.mode != Mode::Realtime {
        return Err(in_use(
            domain,
            &alive,
            "a lockstep pipeline does not adopt running services; stop them (orchestrator clean --domain, after they exit) or pick another --domain",
        ));
    }
    Ok(alive)
}

/// Whether process `pid` was started by an orchestrator on `domain` (its environment says
/// `BALLBOT_SUPERVISED=1` and `BALLBOT_DOMAIN=<domain>`).
fn started_by_an_orchestrator(pid: i32, domain: &str) -> bool {
    let Ok(env) = std::fs::read(format!("/proc/{pid}/environ")) else {
        return false;
    };
    let vars: Vec<&[u8]> = env.split(|b| *b == 0).collect();
    let domain_var = format!("BALLBOT_DOMAIN={domain}");
    vars.contains(&&b"BALLBOT_SUPERVISED=1"[..]) && vars.contains(&domain_var.as_bytes())
}

fn live_nodes(domain: &Domain) -> Result<Vec<(String, i32)>> {
    let listing = || format!("listing the nodes of domain '{}'", domain.name());
    domain
        .cleanup_dead_nodes()
        .map_err(Error::runtime(listing()))?;
    Ok(domain
        .alive_nodes()
        .map_err(Error::runtime(listing()))?
        .into_iter()
        .filter(|(n, _)| !TOOL_NODES.contains(&n.as_str()))
        .collect())
}

fn refuse_other_orchestrator(domain: &Domain, alive: &[(String, i32)]) -> Result<()> {
    match alive.iter().find(|(n, _)| n.starts_with("orchestrator")) {
        Some((_, pid)) => Err(Error::invalid(format!(
            "domain '{}' is already in use by another orchestrator (pid {pid}); stop it (orchestrator stop --domain {}) or pick another --domain",
            domain.name(),
            domain.name()
        ))),
        None => Ok(()),
    }
}

fn in_use(domain: &Domain, alive: &[(String, i32)], advice: &str) -> Error {
    let who: Vec<String> = alive
        .iter()
        .map(|(n, p)| format!("{n} (pid {p})"))
        .collect();
    Error::invalid(format!(
        "domain '{}' is already in use by {} live process(es): {}; {advice}",
        domain.name(),
        alive.len(),
        who.join(", ")
    ))
}

// Long (about 100 lines): the run's resources are made and released in one order (control
// channel, supervisor, status line, recorder, then the same backwards, the domain last); the
// steps between are the helpers below.
pub fn run(
    cfg: &PipelineConfig,
    shutdown: &ShutdownFlag,
    mut opts: RunOptions,
) -> Result<RunReport> {
    let domain = Domain::resolve(cfg.domain.as_deref())
        .map_err(Error::runtime("resolving the pipeline's domain"))?;
    check_wiring(cfg)?;
    let adoptable = adoptable_services(&domain, cfg)?;
    std::fs::create_dir_all(&opts.out_dir).map_err(Error::io("creating", &opts.out_dir))?;
    let logs = LogSink {
        dir: opts.out_dir.join("logs"),
        echo: opts.echo_logs,
    };
    // A successor never writes over its predecessor's recording.
    let recording = (!cfg.record.is_empty()).then(|| {
        if adoptable.is_empty() {
            opts.out_dir.join("record.jsonl")
        } else {
            free_recording_path(&opts.out_dir)
        }
    });
    // The control channel doubles as the "one orchestrator per domain" lock.
    let control = ControlServer::new(&domain).map_err(Error::runtime(format!(
        "opening the control channel of domain '{}'",
        domain.name()
    )))?;
    // Resolves every binary before starting anything, so a typo does not leave half a pipeline.
    // Each service writes its resolved settings here, for the metrics; none of an earlier run
    // may pass for this run's.
    let settings_dir = opts.out_dir.join(crate::recording::SETTINGS_DIR);
    if adoptable.is_empty() {
        let _ = std::fs::remove_dir_all(&settings_dir);
    }
    let mut sup = Supervisor::new(
        cfg,
        domain.clone(),
        logs,
        settings_dir,
        participants(cfg, recording.is_some()),
        shutdown,
    )?;
    let mut status_line = (cfg.mode == Mode::Realtime)
        .then(|| crate::status_line::StatusLine::new(sup.context()))
        .transpose()?;
    let t0 = Instant::now();
    let progress = Arc::new(Progress::default());
    let rec_shutdown = ShutdownFlag::manual();
    let rec_thread = recording
        .as_ref()
        .map(|path| spawn_recorder(cfg, &domain, path, &rec_shutdown, &progress));
    if !adoptable.is_empty() {
        sup.adopt(&adoptable);
    }
    let start_error = sup.start_all().err();
    let reason = match start_error {
        None => {
            let mut watch = Watch {
                control: &control,
                shutdown,
                progress: &progress,
                status_line: status_line.as_mut(),
                on_progress: opts.on_progress.as_mut(),
                child_exit: ChildExitWake::new(),
            };
            let deadline = (cfg.mode == Mode::Realtime && cfg.duration_s > 0.0)
                .then(|| t0 + Duration::from_secs_f64(cfg.duration_s));
            watch.until_stop(&mut sup, deadline)
        }
        Some(_) => StopReason::AllExited,
    };
    if reason == StopReason::LockstepEnded {
        settle_participants(&mut sup);
    }
    // Dropped here: its ports must go before the domain is cleaned.
    if let Some(mut l) = status_line.take() {
        l.finish();
    }
    let escalation = match &reason {
        StopReason::Escalation(m) => {
            tracing::error!("{m}: bringing the pipeline to a safe stop");
            eprintln!("orchestrator: {m}: bringing the pipeline to a safe stop");
            Some(m.clone())
        }
        _ => None,
    };
    let reason_text = escalation.clone().unwrap_or_else(|| format!("{reason:?}"));
    // In real time the chair is brought to rest before the services go; a finished lockstep run
    // has nothing left to move.
    let wait_for_rest = cfg.mode == Mode::Realtime && !matches!(reason, StopReason::AllExited);
    sup.safe_stop(&reason_text, wait_for_rest);
    rec_shutdown.request();
    let mut failures = std::mem::take(&mut sup.failures);
    let restarts = sup.restarts();
    let recorded = rec_thread.map_or(0, |t| join_recorder(t, &mut failures));
    let wall_s = t0.elapsed().as_secs_f64();
    drop(sup);
    drop(control);
    if let Err(e) = domain.remove_all() {
        tracing::warn!("domain '{}' not fully cleaned: {e}", domain.name());
    }
    if let Some(e) = start_error {
        return Err(e);
    }
    let sim_s = progress.elapsed_sim_ns().max(0) as f64 * 1e-9;
    Ok(RunReport {
        domain: domain.name().to_string(),
        wall_s,
        sim_s,
        recording,
        recorded_messages: recorded,
        failures,
        interrupted: reason == StopReason::Signal || reason == StopReason::Requested,
        realtime_factor: progress.realtime_factor(),
        escalation,
        restarts,
        lockstep_dropped: progress
            .lockstep_dropped
            .load(std::sync::atomic::Ordering::Relaxed),
    })
}

/// `record.jsonl` in `dir`, or, when an earlier run (a predecessor this run adopts from) left
/// one there, the first free `record-N.jsonl`.
fn free_recording_path(dir: &std::path::Path) -> std::path::PathBuf {
    let first = dir.join("record.jsonl");
    if !first.exists() {
        return first;
    }
    (1..)
        .map(|n| dir.join(format!("record-{n}.jsonl")))
        .find(|p| !p.exists())
        .expect("a free recording name")
}

/// What every service reads and writes, from its binary, checked before anything starts.
fn check_wiring(cfg: &PipelineConfig) -> Result<()> {
    let flow = crate::wiring::dataflow(cfg)?;
    crate::wiring::check(&flow).map_err(|problems| Error::Wiring {
        file: cfg.file.clone(),
        problems,
    })
}

/// The lockstep participants besides the clock master: the services, and the recorder.
fn participants(cfg: &PipelineConfig, recording: bool) -> Vec<String> {
    let mut out: Vec<String> = cfg
        .services
        .iter()
        .filter(|s| s.name != cfg.clock_master)
        .map(|s| s.name.clone())
        .collect();
    if recording {
        out.push(recorder::RECORDER_NAME.into());
    }
    out
}

/// The recorder runs in a thread of the orchestrator (a lockstep participant of its own).
fn spawn_recorder(
    cfg: &PipelineConfig,
    domain: &Domain,
    path: &std::path::Path,
    shutdown: &ShutdownFlag,
    progress: &Arc<Progress>,
) -> std::thread::JoinHandle<Result<u64>> {
    let spec = RecorderSpec {
        domain: domain.name().to_string(),
        mode: to_clock(cfg.mode),
        base_rate_hz: cfg.base_rate_hz,
        topics: cfg.record.clone(),
        out: path.to_path_buf(),
    };
    let (flag, prog) = (shutdown.clone(), progress.clone());
    std::thread::spawn(move || recorder::run(spec, flag, prog))
}

/// Messages the recorder wrote; its failure joins the run's failures.
fn join_recorder(
    t: std::thread::JoinHandle<Result<u64>>,
    failures: &mut Vec<(String, String)>,
) -> u64 {
    match t.join() {
        Ok(Ok(n)) => n,
        Ok(Err(e)) => {
            failures.push(("recorder".into(), e.to_string()));
            0
        }
        Err(_) => {
            failures.push(("recorder".into(), "panicked".into()));
            0
        }
    }
}

/// Participants leave on their own after the master's end-of-run message: give them 5 s.
fn settle_participants(sup: &mut Supervisor) {
    let settle = Instant::now();
    while settle.elapsed() < Duration::from_secs(5)
        && sup
            .slots
            .iter_mut()
            .any(|s| s.instance.as_mut().is_some_and(|m| m.poll().is_none()))
    {
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// What the orchestrator's main loop watches while the pipeline runs.
struct Watch<'a> {
    control: &'a ControlServer,
    shutdown: &'a ShutdownFlag,
    progress: &'a Progress,
    status_line: Option<&'a mut crate::status_line::StatusLine>,
    on_progress: Option<&'a mut Box<dyn FnMut(f64)>>,
    child_exit: ChildExitWake,
}

impl Watch<'_> {
    /// Supervises until a signal, the deadline, the end of the run or an escalation.
    fn until_stop(&mut self, sup: &mut Supervisor, deadline: Option<Instant>) -> StopReason {
        let mut last_progress = Instant::now();
        let mut last_child_exit: Option<Instant> = None;
        loop {
            if self.shutdown.requested() {
                return StopReason::Signal;
            }
            if deadline.is_some_and(|d| Instant::now() >= d) {
                return StopReason::Duration;
            }
            if let Some(r) = sup.poll() {
                return r;
            }
            if let Err(e) = self.control.poll(|req| sup.handle_request(req)) {
                tracing::warn!("control channel: {e}");
            }
            if let Some(f) = self.on_progress.as_mut()
                && last_progress.elapsed() > Duration::from_millis(100)
            {
                last_progress = Instant::now();
                f(self.progress.elapsed_sim_ns().max(0) as f64 * 1e-9);
            }
            if let Some(l) = self.status_line.as_mut() {
                l.poll(&sup.slots);
            }
            // A child's exit wakes the loop at once (SIGCHLD), and the restart that follows (a
            // few loop passes: schedule, spawn, watch it come up) runs at 1 ms for half a second;
            // otherwise (health deadlines, control requests, the status line) 5 ms is enough.
            // Polling every 1 ms all the time cost the orchestrator 2.3 % of a core in the main
            // job; a restart takes a few passes, each up to one period late at 5 ms.
            let restarting = last_child_exit.is_some_and(|t| t.elapsed() < FAST_POLL_AFTER_EXIT);
            let period = if restarting { 1 } else { 5 };
            if self.child_exit.wait(Duration::from_millis(period)) {
                last_child_exit = Some(Instant::now());
            }
        }
    }
}

/// After a child's exit the supervisor polls at 1 ms this long (its restart's few steps).
const FAST_POLL_AFTER_EXIT: Duration = Duration::from_millis(500);

/// Wakes the supervisor's loop when a child exits: SIGCHLD written into a socket pair by
/// signal-hook, read with a timeout. Without it (registration failed) the wait is a plain sleep.
struct ChildExitWake {
    /// The socket's read end and the handler's id; None if registration failed.
    registered: Option<(std::os::unix::net::UnixStream, signal_hook::SigId)>,
}

impl ChildExitWake {
    fn new() -> Self {
        let registered = std::os::unix::net::UnixStream::pair().and_then(|(rx, tx)| {
            let id = signal_hook::low_level::pipe::register(signal_hook::consts::SIGCHLD, tx)?;
            Ok((rx, id))
        });
        if let Err(e) = &registered {
            tracing::warn!(
                "SIGCHLD wake-up unavailable ({e}): the supervisor polls every 5 ms instead"
            );
        }
        Self {
            registered: registered.ok(),
        }
    }

    /// Returns after `timeout`, or as soon as a child has exited since the last call (true).
    fn wait(&self, timeout: Duration) -> bool {
        let Some((rx, _)) = &self.registered else {
            std::thread::sleep(timeout);
            return false;
        };
        if rx.set_read_timeout(Some(timeout)).is_err() {
            std::thread::sleep(timeout);
            return false;
        }
        let mut buf = [0u8; 64];
        // Data: one or more exits (drained in one read); an error: the timeout.
        matches!(std::io::Read::read(&mut &*rx, &mut buf), Ok(n) if n > 0)
    }
}

impl Drop for ChildExitWake {
    fn drop(&mut self) {
        if let Some((_, id)) = self.registered.take() {
            signal_hook::low_level::unregister(id);
        }
    }
}
