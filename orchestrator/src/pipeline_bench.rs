//! `pipeline-bench`: what the pipeline costs, in both clocks, in one invocation (issue 19).
//!
//! (a) The navigate pipeline (`config/pipelines/navigate.toml`) in lockstep for 60 simulated
//!     seconds: realtime factor, wake-ups per simulated second and the wall time per tick by
//!     participant, alternately with the plain protocol (`BALLBOT_LOCKSTEP_PLAIN=1`, the
//!     baseline, same binaries) and with the protocol's savings (`runtime::lockstep::Economy`),
//!     `--repeat` times each; the figures are the median run's. (b) The main job (`config/pipeline.toml`) in real time for 30 s: CPU per
//!     service from `/proc/<pid>/stat` (utime + stime over the window, % of one core, the
//!     orchestrator included) and resident memory (`VmRSS`, `VmHWM`). With `--pairs N` it also
//!     runs N navigate pipelines side by side on distinct domains (the cost of N simulated robots).
//!     Writes `target/bench/pipeline.json`.
//!
//! The real-time figures depend on the host as much as on the code: on this shared VM the same
//! build measured 10-12 % and 29-43 % of a core on different days. So the window also runs a
//! baseline beside the job ([`HostBaseline`]): a bare 1 kHz loop in the bench that does nothing
//! but wake up on time. Its CPU per wake-up and its lateness are what a wake-up costs on the host
//! right now, and the job's CPU is also given in those units.
//!
//! Everything is measured from outside the pipeline: a probe in the pipeline's domain reads the
//! services' health topics (their pids, ticks run, compute and lockstep wait times) and the
//! clock master's `lockstep/clock` (its sequence number counts the clock rounds), and the
//! kernel's per-process counters in `/proc`. Each pipeline runs in its own domain, removed at the
//! end; only the orchestrators this bench started are signalled, by pid.

use crate::error::{Error, Result};
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use runtime::{Context, Domain, Subscriber};
use shared_types::messages::health_state;
use shared_types::topics::LOCKSTEP_CLOCK;
use shared_types::{Health, LockstepClock};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

const LOCKSTEP_PIPELINE: &str = "config/pipelines/navigate.toml";
const REALTIME_PIPELINE: &str = "config/pipeline.toml";
/// Simulated time before the lockstep window opens (processes started, clock running).
const LOCKSTEP_WARMUP_S: f64 = 2.0;
/// Real time after every service runs before the CPU window opens.
const REALTIME_WARMUP_S: f64 = 3.0;
const RECORDER: &str = crate::recorder::RECORDER_NAME;

/// Command line of `pipeline-bench`.
#[derive(Debug, Clone)]
struct Options {
    lockstep_s: f64,
    realtime_s: f64,
    pairs: Vec<usize>,
    /// Lockstep runs per protocol (plain and with savings), alternating.
    repeat: usize,
    lockstep: bool,
    realtime: bool,
    out: PathBuf,
    /// `--overlay`: per-service overrides on both pipelines (as `orchestrator run --overlay`).
    overlay: Option<PathBuf>,
}

const USAGE: &str = "usage: pipeline-bench [--lockstep-s S (60)] [--realtime-s S (30)] [--repeat N (3)] [--pairs N[,N..]] [--no-lockstep] [--no-realtime] [--overlay FILE] [--out FILE (target/bench/pipeline.json)]
Run from the repository root after `cargo build --release`.";

fn parse_args(args: &[String]) -> std::result::Result<Options, String> {
    let mut o = Options {
        lockstep_s: 60.0,
        realtime_s: 30.0,
        pairs: Vec::new(),
        repeat: 3,
        lockstep: true,
        realtime: true,
        out: PathBuf::from("target/bench/pipeline.json"),
        overlay: None,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = |name: &str| {
            it.next()
                .cloned()
                .ok_or_else(|| format!("{name} needs a value\n{USAGE}"))
        };
        let seconds = |name: &str, v: String| -> std::result::Result<f64, String> {
            match v.parse::<f64>() {
                Ok(s) if s.is_finite() && s >= 5.0 => Ok(s),
                _ => Err(format!("{name} '{v}' must be a number of seconds >= 5")),
            }
        };
        match a.as_str() {
            "--lockstep-s" => o.lockstep_s = seconds(a, value(a)?)?,
            "--realtime-s" => o.realtime_s = seconds(a, value(a)?)?,
            "--pairs" => {
                for p in value(a)?.split(',') {
                    match p.trim().parse::<usize>() {
                        Ok(n) if (1..=8).contains(&n) => o.pairs.push(n),
                        _ => return Err(format!("--pairs: '{p}' is not a count from 1 to 8")),
                    }
                }
            }
            "--repeat" => {
                let v = value(a)?;
                o.repeat = match v.parse::<usize>() {
                    Ok(n) if (1..=20).contains(&n) => n,
                    _ => return Err(format!("--repeat '{v}' must be a count from 1 to 20")),
                }
            }
            "--no-lockstep" => o.lockstep = false,
            "--no-realtime" => o.realtime = false,
            "--out" => o.out = PathBuf::from(value(a)?),
            "--overlay" => o.overlay = Some(PathBuf::from(value(a)?)),
            "-h" | "--help" => return Err(USAGE.into()),
            other => return Err(format!("unknown argument '{other}'\n{USAGE}")),
        }
    }
    Ok(o)
}

pub fn pipeline_main() -> std::process::ExitCode {
    runtime::logging::init("pipeline-bench");
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = parse_args(&args)
        .map_err(Error::Invalid)
        .and_then(|o| run(&o));
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("pipeline-bench: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Kernel counters of one process (all its threads).
#[derive(Debug, Clone, Copy, Default)]
struct ProcSample {
    /// utime + stime in clock ticks (`/proc/<pid>/stat`; includes exited threads).
    cpu_ticks: u64,
    /// Time runnable but not running, ns (`/proc/<pid>/task/*/schedstat`, live threads).
    runq_ns: u64,
    /// Voluntary context switches (blocked, then woken) of the live threads.
    voluntary: u64,
    involuntary: u64,
    rss_kb: u64,
    hwm_kb: u64,
}

fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf takes an integer name and returns a value.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as f64 } else { 100.0 }
}

fn status_kb(status: &str, key: &str) -> u64 {
    status
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// Reads the counters of `pid`; None once the process is gone.
fn read_proc(pid: u32) -> Option<ProcSample> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which may contain spaces) start at "state" (field 3);
    // utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: u64 = f.get(11)?.parse().ok()?;
    let stime: u64 = f.get(12)?.parse().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let mut s = ProcSample {
        cpu_ticks: utime + stime,
        rss_kb: status_kb(&status, "VmRSS:"),
        hwm_kb: status_kb(&status, "VmHWM:"),
        ..Default::default()
    };
    if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
        for t in tasks.flatten() {
            let dir = t.path();
            if let Ok(ss) = std::fs::read_to_string(dir.join("schedstat")) {
                s.runq_ns += ss
                    .split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<u64>().ok())
                    .unwrap_or(0);
            }
            if let Ok(st) = std::fs::read_to_string(dir.join("status")) {
                s.voluntary += status_kb(&st, "voluntary_ctxt_switches:");
                s.involuntary += status_kb(&st, "nonvoluntary_ctxt_switches:");
            }
        }
    }
    Some(s)
}

/// One pipeline started by the bench: its orchestrator, domain and the probe watching it.
struct Pipeline {
    child: Child,
    domain: Domain,
    services: Vec<String>,
    master: String,
    probe: Probe,
}

impl Pipeline {
    fn start(
        config: &str,
        mode: &str,
        duration_s: f64,
        tag: &str,
        out: &Path,
        env: &[(&str, &str)],
        overlay: Option<&Path>,
    ) -> Result<Self> {
        let cfg = crate::config::PipelineConfig::load(Path::new(config)).map_err(Error::from)?;
        for s in &cfg.services {
            crate::launch::resolve_bin(&s.bin)?;
        }
        let exe = crate::launch::bin_dir().join("orchestrator");
        if !exe.is_file() {
            return Err(Error::invalid(format!(
                "{} is missing: build the workspace (cargo build --release)",
                exe.display()
            )));
        }
        let name = format!("pb{}{tag}", std::process::id());
        let domain = Domain::new(&name).map_err(Error::runtime("the bench's domain"))?;
        crate::run::check_domain_free(&domain)?;
        std::fs::create_dir_all(out).map_err(Error::io("creating", out))?;
        let mut services: Vec<String> = cfg.services.iter().map(|s| s.name.clone()).collect();
        if !cfg.record.is_empty() {
            services.push(RECORDER.into());
        }
        // The probe subscribes before anything starts, so it sees the first health messages.
        let probe = Probe::new(&domain, &services)?;
        let duration = duration_s.to_string();
        let out_arg = out.to_string_lossy();
        let mut args = vec![
            "run",
            config,
            mode,
            "--duration",
            &duration,
            "--quiet",
            "--domain",
            &name,
            "--out",
            &out_arg,
        ];
        let overlay_arg = overlay.map(|p| p.to_string_lossy().to_string());
        if let Some(o) = &overlay_arg {
            args.extend(["--overlay", o.as_str()]);
        }
        let child = crate::launch::spawn_orchestrator(&args, env, &out.join("orchestrator.log"))?;
        Ok(Self {
            child,
            domain,
            services,
            master: cfg.clock_master.clone(),
            probe,
        })
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn exited(&mut self) -> Result<Option<std::process::ExitStatus>> {
        self.child
            .try_wait()
            .map_err(Error::service("orchestrator", "waiting for it"))
    }

    /// SIGTERM (the orchestrator stops its services in order), then waits; SIGKILL after 20 s.
    fn stop(mut self) -> Result<std::process::ExitStatus> {
        if self.exited()?.is_none() {
            // SAFETY: our own child's pid; SIGTERM asks it to stop the pipeline.
            unsafe { libc::kill(self.pid() as i32, libc::SIGTERM) };
        }
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = self.exited()? {
                break s;
            }
            if t0.elapsed() > Duration::from_secs(20) {
                // SAFETY: as above; it did not stop in time.
                unsafe { libc::kill(self.pid() as i32, libc::SIGKILL) };
                break self
                    .child
                    .wait()
                    .map_err(Error::service("orchestrator", "waiting for it"))?;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        drop(self.probe);
        let _ = self.domain.remove_all();
        Ok(status)
    }
}

/// Reads the health of every service and the lockstep clock, from outside the pipeline.
struct Probe {
    _ctx: Context,
    health: Vec<(String, Subscriber<Health>)>,
    clock: Subscriber<LockstepClock>,
    /// Latest health per service (its running instance's, once one runs), and the first one
    /// seen after the window opened. A hot standby or spare publishes on the same topic.
    latest: BTreeMap<String, Health>,
    /// Latest health per instance (pid) of each service: primary, hot standby, spare.
    instances: BTreeMap<String, BTreeMap<u32, Health>>,
    at_open: BTreeMap<String, Health>,
    /// Latest clock message: tick, sequence number (= clock rounds so far), end flag.
    clock_tick: Option<u64>,
    clock_seq: u64,
    clock_end: bool,
}

impl Probe {
    fn new(domain: &Domain, services: &[String]) -> Result<Self> {
        let args = RuntimeArgs {
            domain: Some(domain.name().into()),
            // A tool's node name: the orchestrator's "domain in use" check ignores it.
            name: Some("probe".into()),
            ..Default::default()
        };
        let ctx = Context::with_shutdown("probe", &args, ShutdownFlag::manual())
            .map_err(Error::runtime("the bench's probe node"))?;
        let mut health = Vec::new();
        for s in services {
            let (topic, qos) = shared_types::topics::health_topic(s);
            let sub = ctx
                .subscriber_named::<Health>(&topic, &qos, qos.max_buffer)
                .map_err(Error::runtime(format!("subscribing to {topic}")))?;
            health.push((s.clone(), sub));
        }
        let clock = ctx
            .subscriber(&LOCKSTEP_CLOCK, LOCKSTEP_CLOCK.spec.qos.max_buffer)
            .map_err(Error::runtime("subscribing to lockstep/clock"))?;
        Ok(Self {
            _ctx: ctx,
            health,
            clock,
            latest: BTreeMap::new(),
            instances: BTreeMap::new(),
            at_open: BTreeMap::new(),
            clock_tick: None,
            clock_seq: 0,
            clock_end: false,
        })
    }

    /// Takes what arrived; `window_open` marks the first health of each service from now on as
    /// the start of its window.
    fn poll(&mut self, window_open: bool) -> Result<()> {
        for (name, sub) in &self.health {
            while let Some(s) = sub
                .receive()
                .map_err(Error::runtime(format!("receiving the health of '{name}'")))?
            {
                let h = *s.payload();
                if window_open && h.state == health_state::RUNNING {
                    self.at_open.entry(name.clone()).or_insert(h);
                }
                self.instances
                    .entry(name.clone())
                    .or_default()
                    .insert(h.pid, h);
                let running = self
                    .latest
                    .get(name)
                    .is_some_and(|l| l.state == health_state::RUNNING);
                // A standby's or spare's health does not stand for the service once one runs.
                if h.state == health_state::RUNNING || !running {
                    self.latest.insert(name.clone(), h);
                }
            }
        }
        while let Some(s) = self
            .clock
            .receive()
            .map_err(Error::runtime("receiving lockstep/clock"))?
        {
            let c = *s.payload();
            self.clock_seq = c.header.seq;
            if c.end == 1 {
                self.clock_end = true;
            } else {
                self.clock_tick = Some(c.tick);
            }
        }
        Ok(())
    }

    /// Every instance's pid under the service's name, a hot standby or spare as "NAME (standby)":
    /// they cost CPU and memory too.
    fn pids(&self) -> BTreeMap<String, u32> {
        let mut out = BTreeMap::new();
        for (n, by_pid) in &self.instances {
            let primary = self.latest.get(n).map(|h| h.pid);
            for (pid, h) in by_pid {
                if Some(*pid) == primary {
                    out.insert(n.clone(), *pid);
                } else if h.state == health_state::STANDBY {
                    out.insert(format!("{n} (standby)"), *pid);
                }
            }
        }
        out
    }

    fn all_running(&self, services: &[String]) -> bool {
        services.iter().all(|s| {
            self.latest
                .get(s)
                .is_some_and(|h| h.state == health_state::RUNNING)
        })
    }
}

/// A moment of a lockstep run as seen from outside.
#[derive(Clone)]
struct Mark {
    wall: Instant,
    tick: u64,
    rounds: u64,
    procs: BTreeMap<String, ProcSample>,
}

fn mark(p: &Probe, pids: &BTreeMap<String, u32>) -> Option<Mark> {
    let mut procs = BTreeMap::new();
    for (n, pid) in pids {
        procs.insert(n.clone(), read_proc(*pid)?);
    }
    Some(Mark {
        wall: Instant::now(),
        tick: p.clock_tick?,
        rounds: p.clock_seq,
        procs,
    })
}

/// Per participant over the window of a lockstep run.
#[derive(Debug, Clone, serde::Serialize)]
struct ParticipantCost {
    /// Ticks it ran over the whole run, per simulated second.
    ticks_per_sim_s: f64,
    /// Its step (compute) per tick it ran, us.
    step_us: f64,
    /// In the lockstep protocol per tick it ran, us (master: announcing the tick and waiting for
    /// the acknowledgements; participant: waiting for its tick, including while others compute).
    protocol_us: f64,
    /// CPU (utime + stime) per base tick of the run, us, and per tick it ran.
    cpu_us_per_base_tick: f64,
    cpu_us_per_own_tick: f64,
    /// Runnable but waiting for a core, per base tick, us (contention for the two cores).
    runq_us_per_base_tick: f64,
    /// Times it blocked and was woken, per simulated second (voluntary context switches).
    os_wakeups_per_sim_s: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
struct LockstepResult {
    realtime_factor: f64,
    sim_s: f64,
    wall_s: f64,
    clock_rounds_per_sim_s: f64,
    participant_ticks_per_sim_s: f64,
    /// Clock rounds plus the ticks every participant ran, per simulated second.
    wakeups_per_sim_s: f64,
    os_wakeups_per_sim_s: f64,
    /// Mean wall time per base tick, us.
    wall_us_per_tick: f64,
    by_participant: BTreeMap<String, ParticipantCost>,
}

/// The plain lockstep protocol, the baseline of the same binaries (runtime::lockstep::Economy).
const PLAIN: &[(&str, &str)] = &[("BALLBOT_LOCKSTEP_PLAIN", "1")];

/// Runs `n` navigate pipelines side by side; returns each one's figures over its window.
fn lockstep_runs(opts: &Options, n: usize, env: &[(&str, &str)]) -> Result<Vec<LockstepResult>> {
    let mut runs = Vec::new();
    let kind = if env.is_empty() { "" } else { "plain-" };
    for i in 0..n {
        let out = PathBuf::from(format!("target/bench/pipeline-run/lockstep-{kind}{n}x-{i}"));
        let p = Pipeline::start(
            LOCKSTEP_PIPELINE,
            "--lockstep",
            opts.lockstep_s,
            &format!("l{n}{i}"),
            &out,
            env,
            opts.overlay.as_deref(),
        );
        match p {
            Ok(p) => runs.push(p),
            Err(e) => {
                for r in runs {
                    let _ = r.stop();
                }
                return Err(e);
            }
        }
    }
    let measured = measure_lockstep(opts, &mut runs);
    let mut statuses = Vec::new();
    for r in runs {
        statuses.push(r.stop());
    }
    let results = measured?;
    for s in statuses {
        let s = s?;
        if !s.success() {
            return Err(Error::invalid(format!(
                "a lockstep run's orchestrator exited with {s} (logs in target/bench/pipeline-run/)"
            )));
        }
    }
    Ok(results)
}

fn measure_lockstep(opts: &Options, runs: &mut [Pipeline]) -> Result<Vec<LockstepResult>> {
    let base_s = 1e-3;
    let open_tick = (LOCKSTEP_WARMUP_S / base_s) as u64;
    let t0 = Instant::now();
    let mut first: Vec<Option<Mark>> = vec![None; runs.len()];
    let mut last: Vec<Option<Mark>> = vec![None; runs.len()];
    let mut done = vec![false; runs.len()];
    while done.iter().any(|d| !d) {
        if t0.elapsed() > Duration::from_secs_f64(60.0 + opts.lockstep_s * 2.0) {
            return Err(Error::invalid("the lockstep runs did not finish in time"));
        }
        for (i, r) in runs.iter_mut().enumerate() {
            if done[i] {
                continue;
            }
            let open = r.probe.clock_tick.is_some_and(|t| t >= open_tick);
            r.probe.poll(open)?;
            if r.exited()?.is_some() || r.probe.clock_end {
                done[i] = true;
                continue;
            }
            if !open || !r.probe.all_running(&r.services) {
                continue;
            }
            // Every process must still be there for a mark to count.
            if let Some(m) = mark(&r.probe, &r.probe.pids()) {
                if first[i].is_none() {
                    first[i] = Some(m);
                } else {
                    last[i] = Some(m);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    // The final health (state stopping) of every service carries its totals.
    std::thread::sleep(Duration::from_millis(300));
    let mut results = Vec::new();
    for (i, r) in runs.iter_mut().enumerate() {
        r.probe.poll(true)?;
        let (Some(a), Some(b)) = (&first[i], &last[i]) else {
            return Err(Error::invalid(format!(
                "lockstep run {i}: no measurement window (did the pipeline start? logs in target/bench/pipeline-run/)"
            )));
        };
        results.push(lockstep_figures(&r.probe, &r.services, &r.master, a, b)?);
    }
    Ok(results)
}

fn lockstep_figures(
    probe: &Probe,
    services: &[String],
    master: &str,
    a: &Mark,
    b: &Mark,
) -> Result<LockstepResult> {
    let ticks = b.tick.saturating_sub(a.tick);
    let sim_s = ticks as f64 * 1e-3;
    let wall_s = (b.wall - a.wall).as_secs_f64();
    if ticks == 0 || wall_s <= 0.0 {
        return Err(Error::invalid("empty measurement window"));
    }
    let hz = clock_ticks_per_s();
    // The run's simulated time from the master's total ticks: each participant's count of
    // ticks run over it is a measurement (a participant dropped or late shows fewer).
    let run_sim_s = probe
        .latest
        .get(master)
        .map(|h| h.loop_count as f64 * h.period_ns as f64 * 1e-9)
        .filter(|s| *s > 0.0)
        .ok_or_else(|| Error::invalid("no final health from the clock master"))?;
    let mut by = BTreeMap::new();
    let mut participant_ticks = 0.0;
    let mut os_wakeups = 0.0;
    for s in services {
        let (Some(h0), Some(h1)) = (probe.at_open.get(s), probe.latest.get(s)) else {
            return Err(Error::invalid(format!(
                "no health from '{s}' over the window"
            )));
        };
        let (Some(p0), Some(p1)) = (a.procs.get(s), b.procs.get(s)) else {
            return Err(Error::invalid(format!("no /proc counters of '{s}'")));
        };
        // Health totals between the first message of the window and the final one.
        let loops = h1.loop_count.saturating_sub(h0.loop_count).max(1) as f64;
        let cpu_ns = p1.cpu_ticks.saturating_sub(p0.cpu_ticks) as f64 * 1e9 / hz;
        let own_ticks = sim_s * 1e9 / h1.period_ns.max(1) as f64;
        let cost = ParticipantCost {
            ticks_per_sim_s: h1.loop_count as f64 / run_sim_s,
            step_us: h1.busy_ns.saturating_sub(h0.busy_ns) as f64 / loops * 1e-3,
            protocol_us: h1.lockstep_wait_ns.saturating_sub(h0.lockstep_wait_ns) as f64 / loops
                * 1e-3,
            cpu_us_per_base_tick: cpu_ns / ticks as f64 * 1e-3,
            cpu_us_per_own_tick: cpu_ns / own_ticks * 1e-3,
            runq_us_per_base_tick: p1.runq_ns.saturating_sub(p0.runq_ns) as f64 / ticks as f64
                * 1e-3,
            os_wakeups_per_sim_s: p1.voluntary.saturating_sub(p0.voluntary) as f64 / sim_s,
        };
        // The recorder is a thread of the orchestrator: its /proc counters are the
        // orchestrator's, counted once.
        if s != RECORDER {
            os_wakeups += cost.os_wakeups_per_sim_s;
        }
        // The clock master's own ticks are its clock rounds, counted below.
        if s != master {
            participant_ticks += cost.ticks_per_sim_s;
        }
        by.insert(s.clone(), cost);
    }
    let rounds = b.rounds.saturating_sub(a.rounds) as f64 / sim_s;
    Ok(LockstepResult {
        realtime_factor: sim_s / wall_s,
        sim_s,
        wall_s,
        clock_rounds_per_sim_s: rounds,
        participant_ticks_per_sim_s: participant_ticks,
        wakeups_per_sim_s: rounds + participant_ticks,
        os_wakeups_per_sim_s: os_wakeups,
        wall_us_per_tick: wall_s / ticks as f64 * 1e6,
        by_participant: by,
    })
}

/// A bare loop that wakes at every millisecond (absolute deadlines, as the services' loops do)
/// and does nothing else, measured over the same window as the job: the host's price of a
/// wake-up at that moment.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
struct HostBaseline {
    wakeups: u64,
    /// CPU time (user + system, this thread's) per wake-up.
    cpu_us_per_wakeup: f64,
    /// The loop's CPU, % of one core.
    cpu_pct: f64,
    /// How late it woke after its deadline.
    late_p50_us: f64,
    late_p99_us: f64,
}

/// This thread's CPU time (CLOCK_THREAD_CPUTIME_ID), ns.
fn thread_cpu_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given; the clock id is a constant.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    ts.tv_sec * 1_000_000_000 + ts.tv_nsec
}

/// Runs the bare 1 kHz loop until `stop` is set (see [`HostBaseline`]).
fn host_baseline(stop: &std::sync::atomic::AtomicBool) -> HostBaseline {
    use std::sync::atomic::Ordering;
    const PERIOD: Duration = Duration::from_millis(1);
    // The services ask for 1 us of timer slack (runtime::context); so does the baseline.
    // SAFETY: PR_SET_TIMERSLACK takes a plain integer; it affects this thread only.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
    let cpu0 = thread_cpu_ns();
    let start = Instant::now();
    let mut late_us = Vec::with_capacity(64 * 1024);
    let mut next = start + PERIOD;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
        late_us.push(Instant::now().saturating_duration_since(next).as_secs_f64() * 1e6);
        next += PERIOD;
    }
    let wall = start.elapsed().as_secs_f64();
    let cpu_ns = (thread_cpu_ns() - cpu0).max(0) as f64;
    let n = late_us.len();
    HostBaseline {
        wakeups: n as u64,
        cpu_us_per_wakeup: if n > 0 {
            cpu_ns / n as f64 * 1e-3
        } else {
            f64::NAN
        },
        cpu_pct: if wall > 0.0 {
            cpu_ns / wall * 1e-7
        } else {
            f64::NAN
        },
        late_p50_us: stats::quantile(&late_us, 0.5),
        late_p99_us: stats::quantile(&late_us, 0.99),
    }
}

#[derive(Debug, Clone, serde::Serialize)]
struct RealtimeResult {
    window_s: f64,
    cpu_pct: BTreeMap<String, f64>,
    cpu_pct_total: f64,
    /// Voluntary context switches per second (blocked, then woken: the wake-ups it paid for).
    wakeups_per_s: BTreeMap<String, f64>,
    rss_mb: BTreeMap<String, f64>,
    hwm_mb: BTreeMap<String, f64>,
    rate_hz: BTreeMap<String, f64>,
    overruns: BTreeMap<String, u64>,
    sensor_to_torque_p50_us: f64,
    sensor_to_torque_p99_us: f64,
    /// The bare loop beside the job over the same window.
    host_baseline: HostBaseline,
    /// The job's CPU in units of the bare loop's (how many such 1 kHz loops it costs).
    cpu_in_bare_1khz_loops: f64,
}

fn realtime_run(opts: &Options) -> Result<RealtimeResult> {
    let out = PathBuf::from("target/bench/pipeline-run/realtime");
    // Long enough for start-up, the warm-up and the window; stopped by the bench after it.
    let duration = opts.realtime_s + REALTIME_WARMUP_S + 30.0;
    let mut p = Pipeline::start(
        REALTIME_PIPELINE,
        "--realtime",
        duration,
        "rt",
        &out,
        &[],
        opts.overlay.as_deref(),
    )?;
    let measured = measure_realtime(opts, &mut p);
    let status = p.stop()?;
    let r = measured?;
    if !status.success() {
        return Err(Error::invalid(format!(
            "the real-time run's orchestrator exited with {status} (log in {})",
            out.display()
        )));
    }
    Ok(r)
}

fn measure_realtime(opts: &Options, p: &mut Pipeline) -> Result<RealtimeResult> {
    let t0 = Instant::now();
    while !p.probe.all_running(&p.services) {
        p.probe.poll(false)?;
        if p.exited()?.is_some() {
            return Err(Error::invalid(
                "the real-time pipeline exited during start-up (log in target/bench/pipeline-run/realtime)",
            ));
        }
        if t0.elapsed() > Duration::from_secs(30) {
            return Err(Error::invalid(
                "the real-time pipeline did not come up within 30 s",
            ));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs_f64(REALTIME_WARMUP_S));
    p.probe.poll(false)?;
    // The orchestrator itself (and its recorder thread) under its own name.
    let mut pids = p.probe.pids();
    pids.remove(RECORDER);
    pids.insert("orchestrator".into(), p.pid());
    let read_all = |pids: &BTreeMap<String, u32>| -> Result<BTreeMap<String, ProcSample>> {
        pids.iter()
            .map(|(n, pid)| {
                read_proc(*pid).map(|s| (n.clone(), s)).ok_or_else(|| {
                    Error::invalid(format!("'{n}' (pid {pid}) exited during the window"))
                })
            })
            .collect()
    };
    let stop_baseline = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let baseline = {
        let stop = stop_baseline.clone();
        std::thread::Builder::new()
            .name("host-baseline".into())
            .spawn(move || host_baseline(&stop))
            .map_err(|e| Error::invalid(format!("starting the host baseline thread: {e}")))?
    };
    let a = read_all(&pids)?;
    // Loop rates over the window from the loop counters (one health interval of 10 ms holds 5
    // or 6 ticks of a 500 Hz loop: its own rate_hz reads 500 or 600).
    let loops_at_start: BTreeMap<String, u64> = p
        .probe
        .latest
        .iter()
        .map(|(n, h)| (n.clone(), h.loop_count))
        .collect();
    let wa = Instant::now();
    let mut hwm: BTreeMap<String, u64> = BTreeMap::new();
    let mut window_result = Ok(());
    while wa.elapsed() < Duration::from_secs_f64(opts.realtime_s) {
        std::thread::sleep(Duration::from_millis(500));
        if let Err(e) = p.probe.poll(false) {
            window_result = Err(e);
            break;
        }
        match p.exited() {
            Ok(None) => {}
            Ok(Some(_)) => {
                window_result = Err(Error::invalid(
                    "the real-time pipeline stopped during the window",
                ));
                break;
            }
            Err(e) => {
                window_result = Err(e);
                break;
            }
        }
    }
    let b = read_all(&pids);
    let window = wa.elapsed().as_secs_f64();
    stop_baseline.store(true, std::sync::atomic::Ordering::Relaxed);
    let host = baseline
        .join()
        .map_err(|_| Error::invalid("the host baseline thread panicked"))?;
    window_result?;
    let b = b?;
    p.probe.poll(false)?;
    let hz = clock_ticks_per_s();
    let mut cpu = BTreeMap::new();
    let mut wakeups = BTreeMap::new();
    let mut rss = BTreeMap::new();
    for (n, s1) in &b {
        let s0 = &a[n];
        let pct = s1.cpu_ticks.saturating_sub(s0.cpu_ticks) as f64 / hz / window * 100.0;
        cpu.insert(n.clone(), pct);
        wakeups.insert(
            n.clone(),
            s1.voluntary.saturating_sub(s0.voluntary) as f64 / window,
        );
        rss.insert(n.clone(), s1.rss_kb as f64 / 1024.0);
        hwm.insert(n.clone(), s1.hwm_kb);
    }
    let total = cpu.values().sum();
    let mut rate = BTreeMap::new();
    let mut overruns = BTreeMap::new();
    for (n, h) in &p.probe.latest {
        let r = match loops_at_start.get(n) {
            Some(l0) => h.loop_count.saturating_sub(*l0) as f64 / window,
            None => h.rate_hz,
        };
        rate.insert(n.clone(), r);
        overruns.insert(n.clone(), h.overruns);
    }
    let sim = p.probe.latest.get(&p.master).copied().unwrap_or_default();
    Ok(RealtimeResult {
        window_s: window,
        cpu_pct: cpu,
        cpu_pct_total: total,
        wakeups_per_s: wakeups,
        rss_mb: rss,
        hwm_mb: hwm
            .into_iter()
            .map(|(n, kb)| (n, kb as f64 / 1024.0))
            .collect(),
        rate_hz: rate,
        overruns,
        sensor_to_torque_p50_us: sim.latency_p50_ns as f64 * 1e-3,
        sensor_to_torque_p99_us: sim.latency_p99_ns as f64 * 1e-3,
        host_baseline: host,
        cpu_in_bare_1khz_loops: total / host.cpu_pct,
    })
}

/// The run with the median realtime factor (runs sorted by it).
fn median_run(runs: &mut [LockstepResult]) -> LockstepResult {
    runs.sort_by(|a, b| a.realtime_factor.total_cmp(&b.realtime_factor));
    runs[runs.len() / 2].clone()
}

fn print_lockstep(r: &LockstepResult) {
    println!(
        "lockstep {LOCKSTEP_PIPELINE}: x{:.1} real time ({:.1} s simulated in {:.2} s wall, {:.1} us per base tick)",
        r.realtime_factor, r.sim_s, r.wall_s, r.wall_us_per_tick
    );
    println!(
        "  wake-ups per simulated s: {:.0} = {:.0} clock rounds + {:.0} participant ticks; {:.0} OS wake-ups (voluntary context switches)",
        r.wakeups_per_sim_s,
        r.clock_rounds_per_sim_s,
        r.participant_ticks_per_sim_s,
        r.os_wakeups_per_sim_s
    );
    println!(
        "  {:<13} {:>9} {:>9} {:>11} {:>10} {:>10} {:>11} {:>11}",
        "participant",
        "ticks/s",
        "step us",
        "protocol us",
        "cpu us/bt",
        "cpu us/ot",
        "runq us/bt",
        "OS wake/s"
    );
    for (n, c) in &r.by_participant {
        println!(
            "  {:<13} {:>9.0} {:>9.1} {:>11.1} {:>10.2} {:>10.1} {:>11.2} {:>11.0}",
            n,
            c.ticks_per_sim_s,
            c.step_us,
            c.protocol_us,
            c.cpu_us_per_base_tick,
            c.cpu_us_per_own_tick,
            c.runq_us_per_base_tick,
            c.os_wakeups_per_sim_s
        );
    }
    println!(
        "  (bt: per base tick of the run, ot: per tick the participant ran; protocol: master announcing + waiting for acks, participant waiting for its tick)"
    );
}

fn print_realtime(r: &RealtimeResult) {
    println!(
        "real time {REALTIME_PIPELINE}: {:.1} s window, CPU {:.1} % of one core in total (target <= 15 %)",
        r.window_s, r.cpu_pct_total
    );
    println!(
        "  {:<18} {:>7} {:>8} {:>8} {:>8} {:>9} {:>9}",
        "service", "cpu %", "wake/s", "RSS MB", "HWM MB", "rate Hz", "overruns"
    );
    for (n, c) in &r.cpu_pct {
        println!(
            "  {:<18} {:>7.2} {:>8.0} {:>8.1} {:>8.1} {:>9.1} {:>9}",
            n,
            c,
            r.wakeups_per_s.get(n).copied().unwrap_or(f64::NAN),
            r.rss_mb.get(n).copied().unwrap_or(0.0),
            r.hwm_mb.get(n).copied().unwrap_or(0.0),
            r.rate_hz.get(n).copied().unwrap_or(f64::NAN),
            r.overruns
                .get(n)
                .map(|o| o.to_string())
                .unwrap_or_else(|| "-".into())
        );
    }
    println!(
        "  sensor-to-torque latency (sim's health): p50 {:.1} us, p99 {:.1} us (target p99 <= 50 us on a quiet machine)",
        r.sensor_to_torque_p50_us, r.sensor_to_torque_p99_us
    );
    let h = &r.host_baseline;
    println!(
        "  host baseline (a bare 1 kHz loop in the bench, same window): {:.2} % of a core, {:.1} us CPU per wake-up, woke late p50 {:.1} us, p99 {:.1} us; the job costs {:.1} such loops",
        h.cpu_pct, h.cpu_us_per_wakeup, h.late_p50_us, h.late_p99_us, r.cpu_in_bare_1khz_loops
    );
}

fn run(opts: &Options) -> Result<()> {
    if !Path::new(LOCKSTEP_PIPELINE).is_file() || !Path::new(REALTIME_PIPELINE).is_file() {
        return Err(Error::invalid(format!(
            "{LOCKSTEP_PIPELINE} or {REALTIME_PIPELINE} not found: run pipeline-bench from the repository root"
        )));
    }
    let mut json = serde_json::Map::new();
    if let Some(o) = &opts.overlay {
        // Refused here, with the file's name, rather than by each pipeline's orchestrator.
        let overlay = crate::experiment::Overlay::load(o)?;
        json.insert("overlay".into(), overlay.provenance());
    }
    let ls = if opts.lockstep {
        Some(lockstep_part(opts, &mut json)?)
    } else {
        None
    };
    if opts.realtime {
        let r = realtime_run(opts)?;
        print_realtime(&r);
        let max = r.rss_mb.values().cloned().fold(0.0, f64::max);
        json.insert(
            "realtime_cpu_pct_total".into(),
            serde_json::json!(r.cpu_pct_total),
        );
        json.insert("realtime_cpu_pct".into(), serde_json::json!(r.cpu_pct));
        json.insert("rss_mb".into(), serde_json::json!(r.rss_mb));
        json.insert("rss_mb_max".into(), serde_json::json!(max));
        json.insert(
            "realtime_cpu_in_bare_1khz_loops".into(),
            serde_json::json!(r.cpu_in_bare_1khz_loops),
        );
        json.insert("realtime".into(), serde_json::json!(r));
    }
    if let Some(r) = ls {
        json.insert("lockstep".into(), serde_json::json!(r));
    }
    let pairs = pairs_part(opts)?;
    if !pairs.is_empty() {
        json.insert("lockstep_pairs".into(), serde_json::Value::Array(pairs));
    }
    if let Some(dir) = opts.out.parent() {
        std::fs::create_dir_all(dir).map_err(Error::io("creating", dir))?;
    }
    std::fs::write(
        &opts.out,
        serde_json::to_string_pretty(&serde_json::Value::Object(json)).expect("json"),
    )
    .map_err(Error::io("writing", &opts.out))?;
    println!("wrote {}", opts.out.display());
    Ok(())
}

/// Navigate in lockstep, plain protocol and savings alternating; their figures into `json`.
fn lockstep_part(
    opts: &Options,
    json: &mut serde_json::Map<String, serde_json::Value>,
) -> Result<LockstepResult> {
    // Alternating, so that load from elsewhere on the machine hits both alike.
    let (mut fast, mut plain) = (Vec::new(), Vec::new());
    for _ in 0..opts.repeat {
        fast.push(lockstep_runs(opts, 1, &[])?.remove(0));
        plain.push(lockstep_runs(opts, 1, PLAIN)?.remove(0));
    }
    let r = median_run(&mut fast);
    let p = median_run(&mut plain);
    println!(
        "-- plain protocol (BALLBOT_LOCKSTEP_PLAIN=1), the median of {} runs:",
        opts.repeat
    );
    print_lockstep(&p);
    println!(
        "-- with the protocol's savings (default), the median of {} runs:",
        opts.repeat
    );
    print_lockstep(&r);
    let ratio = r.realtime_factor / p.realtime_factor;
    println!(
        "lockstep realtime factor: x{:.1} vs x{:.1} plain, ratio {ratio:.2} (runs: {:?} vs {:?}); target x50",
        r.realtime_factor,
        p.realtime_factor,
        fast.iter()
            .map(|r| (r.realtime_factor * 10.0).round() / 10.0)
            .collect::<Vec<_>>(),
        plain
            .iter()
            .map(|r| (r.realtime_factor * 10.0).round() / 10.0)
            .collect::<Vec<_>>()
    );
    json.insert(
        "lockstep_realtime_factor".into(),
        serde_json::json!(r.realtime_factor),
    );
    json.insert(
        "lockstep_wakeups_per_sim_s".into(),
        serde_json::json!(r.wakeups_per_sim_s),
    );
    json.insert(
        "lockstep_plain_realtime_factor".into(),
        serde_json::json!(p.realtime_factor),
    );
    json.insert(
        "lockstep_plain_wakeups_per_sim_s".into(),
        serde_json::json!(p.wakeups_per_sim_s),
    );
    json.insert("lockstep_speedup_vs_plain".into(), serde_json::json!(ratio));
    json.insert("lockstep_plain".into(), serde_json::json!(p));
    Ok(r)
}

/// 1, 2, 4 ... navigate pipelines side by side.
fn pairs_part(opts: &Options) -> Result<Vec<serde_json::Value>> {
    let mut pairs = Vec::new();
    for &n in &opts.pairs {
        let rs = lockstep_runs(opts, n, &[])?;
        let factors: Vec<f64> = rs.iter().map(|r| r.realtime_factor).collect();
        let min = factors.iter().cloned().fold(f64::INFINITY, f64::min);
        println!(
            "{n} navigate pipeline(s) side by side: realtime factor each {:?}, slowest x{min:.1}, {:.1} simulated robot-seconds per wall second in total",
            factors
                .iter()
                .map(|f| format!("x{f:.1}"))
                .collect::<Vec<_>>(),
            factors.iter().sum::<f64>()
        );
        pairs.push(serde_json::json!({
            "pipelines": n,
            "realtime_factor_each": factors,
            "realtime_factor_min": min,
            "robot_sim_s_per_wall_s": factors.iter().sum::<f64>(),
        }));
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn parses_options_and_rejects_bad_ones() {
        let o = parse_args(&args(&["--pairs", "1,2,4", "--realtime-s", "10"])).unwrap();
        assert_eq!(o.pairs, vec![1, 2, 4]);
        assert_eq!(o.overlay, None);
        assert_eq!(o.realtime_s, 10.0);
        let with =
            parse_args(&args(&["--overlay", "config/overlays/multibody-arms.toml"])).unwrap();
        assert_eq!(
            with.overlay.as_deref(),
            Some(Path::new("config/overlays/multibody-arms.toml"))
        );
        assert!(parse_args(&args(&["--pairs", "0"])).is_err());
        assert!(parse_args(&args(&["--lockstep-s", "x"])).is_err());
        assert!(parse_args(&args(&["--bogus"])).is_err());
    }

    #[test]
    fn the_host_baseline_wakes_once_a_millisecond_and_measures_its_cost() {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let t = {
            let stop = stop.clone();
            std::thread::spawn(move || host_baseline(&stop))
        };
        std::thread::sleep(Duration::from_millis(300));
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let h = t.join().unwrap();
        // About 300 wake-ups; a loop that did not sleep would count millions, one that slept
        // a scheduler tick each time far fewer.
        assert!((150..=400).contains(&h.wakeups), "{h:?}");
        assert!(
            h.cpu_us_per_wakeup > 0.0 && h.cpu_us_per_wakeup < 1000.0,
            "{h:?}"
        );
        assert!(h.cpu_pct > 0.0 && h.cpu_pct < 100.0, "{h:?}");
        assert!(
            h.late_p99_us >= h.late_p50_us && h.late_p50_us >= 0.0,
            "{h:?}"
        );
    }

    #[test]
    fn reads_this_process_counters() {
        let s = read_proc(std::process::id()).expect("own /proc entry");
        assert!(s.rss_kb > 0 && s.hwm_kb >= s.rss_kb);
        assert!(read_proc(u32::MAX).is_none());
    }
}
