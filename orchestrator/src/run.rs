//! `orchestrator run`: start every service of a pipeline as its own process, record, stop on
//! Ctrl-C / SIGTERM or at the end of the duration, reap every child, clean the domain.

use crate::config::{Mode, PipelineConfig};
use crate::launch::{self, LogSink, Managed};
use crate::recorder::{self, Progress, RecorderSpec};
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
}

fn to_clock(m: Mode) -> ClockMode {
    match m {
        Mode::Realtime => ClockMode::Realtime,
        Mode::Lockstep => ClockMode::Lockstep,
    }
}

/// Refuses a domain that live processes already use: two pipelines on one domain would mix
/// their topics.
pub fn check_domain_free(domain: &Domain) -> Result<(), String> {
    domain.cleanup_dead_nodes().map_err(|e| e.to_string())?;
    let alive = domain.alive_nodes().map_err(|e| e.to_string())?;
    if alive.is_empty() {
        return Ok(());
    }
    let who: Vec<String> = alive.iter().map(|(n, p)| format!("{n} (pid {p})")).collect();
    Err(format!(
        "domain '{}' is already in use by {} live process(es): {}; stop that pipeline or pick another --domain",
        domain.name(),
        alive.len(),
        who.join(", ")
    ))
}

pub fn run(cfg: &PipelineConfig, shutdown: &ShutdownFlag, mut opts: RunOptions) -> Result<RunReport, String> {
    let domain = Domain::resolve(cfg.domain.as_deref()).map_err(|e| e.to_string())?;
    check_domain_free(&domain)?;
    std::fs::create_dir_all(&opts.out_dir).map_err(|e| format!("creating {}: {e}", opts.out_dir.display()))?;
    let logs = LogSink {
        dir: opts.out_dir.join("logs"),
        echo: opts.echo_logs,
    };
    // Resolve every binary before starting anything, so a typo does not leave half a pipeline.
    let mut bins = Vec::new();
    for s in &cfg.services {
        bins.push(launch::resolve_bin(&s.bin).map_err(|e| format!("service '{}': {e}", s.name))?);
    }
    let recording = (!cfg.record.is_empty()).then(|| opts.out_dir.join("record.jsonl"));
    let mut participants: Vec<String> = cfg.services.iter().filter(|s| s.name != cfg.clock_master).map(|s| s.name.clone()).collect();
    if recording.is_some() {
        participants.push(recorder::RECORDER_NAME.into());
    }
    let t0 = Instant::now();
    let progress = Arc::new(Progress::default());
    let rec_shutdown = ShutdownFlag::manual();
    let rec_thread = recording.as_ref().map(|path| {
        let spec = RecorderSpec {
            domain: domain.name().to_string(),
            mode: to_clock(cfg.mode),
            base_rate_hz: cfg.base_rate_hz,
            topics: cfg.record.clone(),
            out: path.clone(),
        };
        let (flag, prog) = (rec_shutdown.clone(), progress.clone());
        std::thread::spawn(move || recorder::run(spec, flag, prog))
    });
    let mut children: Vec<Managed> = Vec::new();
    let mut failures = Vec::new();
    let mut start_error = None;
    for (svc, bin) in cfg.services.iter().zip(&bins) {
        let env = launch::service_env(cfg, svc, domain.name(), 0, &participants);
        match launch::spawn(svc, bin, &env, &logs, 0) {
            Ok(c) => {
                tracing::info!("started {} (pid {})", svc.name, c.pid());
                children.push(c);
            }
            Err(e) => {
                start_error = Some(e);
                break;
            }
        }
    }
    let mut interrupted = false;
    if start_error.is_none() {
        let deadline = (cfg.mode == Mode::Realtime && cfg.duration_s > 0.0).then(|| t0 + Duration::from_secs_f64(cfg.duration_s));
        let mut last_progress = Instant::now();
        loop {
            if shutdown.requested() {
                interrupted = true;
                break;
            }
            if deadline.is_some_and(|d| Instant::now() >= d) {
                break;
            }
            let mut exited_now = Vec::new();
            for c in children.iter_mut() {
                let was = c.exit.is_some();
                if let Some(s) = c.poll() {
                    if !was {
                        exited_now.push((c.name.clone(), s));
                    }
                }
            }
            for (name, s) in &exited_now {
                if s.success() {
                    tracing::info!("{name} finished ({})", launch::describe(s));
                } else {
                    tracing::error!("{name} failed ({})", launch::describe(s));
                    failures.push((name.clone(), launch::describe(s)));
                }
            }
            // A finished lockstep run: the master ended it and told everyone.
            if cfg.mode == Mode::Lockstep && children.iter().any(|c| c.name == cfg.clock_master && c.exit.is_some()) {
                break;
            }
            if children.iter().all(|c| c.exit.is_some()) {
                break;
            }
            if let Some(f) = opts.on_progress.as_mut() {
                if last_progress.elapsed() > Duration::from_millis(100) {
                    last_progress = Instant::now();
                    f(progress.stamp_ns.load(std::sync::atomic::Ordering::Relaxed) as f64 * 1e-9);
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    // Participants leave on their own after the master's end-of-run message; give them a moment.
    let settle = Instant::now();
    while cfg.mode == Mode::Lockstep && !interrupted && settle.elapsed() < Duration::from_secs(5) && children.iter_mut().any(|c| c.poll().is_none()) {
        std::thread::sleep(Duration::from_millis(5));
    }
    // Ordered stop: reverse start order, so consumers go before their producers.
    for c in children.iter_mut().rev() {
        let was_running = c.exit.is_none();
        let s = c.stop(Duration::from_secs(3));
        if was_running && !s.success() {
            failures.push((c.name.clone(), launch::describe(&s)));
        }
        c.join_logs();
    }
    rec_shutdown.request();
    let mut recorded = 0;
    if let Some(t) = rec_thread {
        match t.join() {
            Ok(Ok(n)) => recorded = n,
            Ok(Err(e)) => failures.push(("recorder".into(), e)),
            Err(_) => failures.push(("recorder".into(), "panicked".into())),
        }
    }
    let wall_s = t0.elapsed().as_secs_f64();
    if let Err(e) = domain.remove_all() {
        tracing::warn!("domain '{}' not fully cleaned: {e}", domain.name());
    }
    if let Some(e) = start_error {
        return Err(e);
    }
    let sim_s = progress.stamp_ns.load(std::sync::atomic::Ordering::Relaxed).max(0) as f64 * 1e-9;
    Ok(RunReport {
        domain: domain.name().to_string(),
        wall_s,
        sim_s,
        recording,
        recorded_messages: recorded,
        failures,
        interrupted,
        realtime_factor: progress.realtime_factor(),
    })
}
