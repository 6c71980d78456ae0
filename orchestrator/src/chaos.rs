//! `orchestrator experiment chaos`: the main job in real time with goals sent back and forth,
//! once unperturbed and once with a seeded random fault every `fault_period_s`: SIGKILL of a
//! service (every service hit), SIGSTOP hangs, and a SIGKILL of the orchestrator itself, whose
//! successor (started here as a service unit would restart it) adopts the live services.
//!
//! This process is the harness, not the robot: it reads the truth topics (lean, chair speed,
//! chair pose) as an observer node named `probe` (a tool node, which neither blocks a domain nor
//! is adopted), and sends the goals a user would send. Per fault it measures detection (the
//! supervisor's status no longer reports the faulted pid as running), restart or takeover (the
//! first health message of a new instance), the lean excursion above the unperturbed run's
//! maximum, the chair speed surge and the recovery time; totals: falls, collisions, world
//! resets (a jump of the chair's truth pose), leftover iceoryx2 files of the domains.

use crate::error::{Error, Result};
use crate::launch;
use crate::plot::{Panel, Series, line_plot};
use crate::recording::Recording;
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use runtime::{Context, Domain, Subscriber};
use serde_json::{Value, json};
use shared_types::control::{ControlReply, ControlRequest, PipelineStatus, ServiceState};
use shared_types::messages::health_state;
use shared_types::topics::{CHAIR_TRUTH, NAV_GOAL, NAV_STATUS, ROBOT_TRUTH, health_topic};
use shared_types::{BallbotTruth, ChairTruth, Health, NavGoal, NavStatus};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// A lean above this is a fall.
pub const FALL_LEAN_DEG: f64 = 15.0;
/// The planner's speed limit plus 10 %: the chair speed target.
pub const CHAIR_SPEED_LIMIT_MPS: f64 = 0.44;
/// How often the supervisor's status is asked for while a fault is open, s.
const STATUS_POLL_S: f64 = 0.01;
/// A jump of the chair's truth pose larger than this, beyond the distance it could roll between
/// the two samples' stamps, is a world reset.
const WORLD_RESET_JUMP_M: f64 = 0.1;

/// Whether the chair's truth pose went from `last` to `next` ((x, y) [m], |v| [m/s], stamp [ns])
/// by anything but rolling. A restarted sim lets its outage elapse physically in its first tick
/// (the world goes on while no process integrates it), so after a long outage the chair is
/// legitimately further on: 0.8 s at 0.4 m/s is 0.32 m in one sample. A world that starts
/// afresh puts it back at its start pose.
fn is_world_reset(last: ([f64; 2], f64, i64), next: ([f64; 2], f64, i64)) -> bool {
    let ((p0, v0, t0), (p1, v1, t1)) = (last, next);
    let gap_s = ((t1 - t0).max(0)) as f64 * 1e-9;
    let rolled_m = v0.max(v1) * gap_s;
    (p1[0] - p0[0]).hypot(p1[1] - p0[1]) > WORLD_RESET_JUMP_M + rolled_m
}
/// The lab scenario's two ends (config/maps/lab.toml), map frame: the chair drives between them.
const GOAL_A: [f64; 3] = [8.6, 4.0, 0.0];
const GOAL_B: [f64; 3] = [1.2, 4.0, std::f64::consts::PI];

/// How the chaos run is set up.
#[derive(Debug, Clone)]
pub struct ChaosOptions {
    pub pipeline: PathBuf,
    /// Per-service overrides on the pipeline (`run --overlay`), given to every orchestrator the
    /// run starts, the one that adopts the services after the orchestrator's kill included.
    pub overlay: Option<PathBuf>,
    /// Faults are injected over this long (one every `fault_period_s`, the first after one period).
    pub duration_s: f64,
    pub fault_period_s: f64,
    /// Of the faults, this many are SIGSTOP hangs instead of SIGKILLs.
    pub hangs: usize,
    /// One of the faults is a SIGKILL of the orchestrator.
    pub kill_orchestrator: bool,
    pub seed: u64,
    /// Observed after the last fault, so that it can recover.
    pub tail_s: f64,
    pub out: PathBuf,
    pub progress: bool,
}

impl ChaosOptions {
    pub fn new(out: PathBuf) -> Self {
        Self {
            pipeline: PathBuf::from(crate::cli::DEFAULT_PIPELINE),
            overlay: None,
            duration_s: 120.0,
            fault_period_s: 2.0,
            hangs: 2,
            kill_orchestrator: true,
            seed: 1,
            tail_s: 5.0,
            out,
            progress: true,
        }
    }

    fn validate(&self) -> Result<()> {
        if !(self.duration_s.is_finite() && self.duration_s >= 4.0 * self.fault_period_s) {
            return Err(Error::invalid(format!(
                "--duration {} s must hold at least 4 fault periods of {} s",
                self.duration_s, self.fault_period_s
            )));
        }
        if !(self.fault_period_s.is_finite() && (0.5..=60.0).contains(&self.fault_period_s)) {
            return Err(Error::invalid(format!(
                "--fault-period {} s must be within [0.5, 60]",
                self.fault_period_s
            )));
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    Kill,
    Hang,
    KillOrchestrator,
}

impl FaultKind {
    fn as_str(self) -> &'static str {
        match self {
            FaultKind::Kill => "sigkill",
            FaultKind::Hang => "sigstop",
            FaultKind::KillOrchestrator => "sigkill",
        }
    }
}

/// One planned fault.
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    pub at_s: f64,
    /// A service name, or "orchestrator".
    pub target: String,
    pub kind: FaultKind,
}

/// A small seeded generator (splitmix64): the schedule must be the same for the same seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            v.swap(i, self.below(i + 1));
        }
    }
}

/// The faults of a run: rounds of a seeded shuffle of the services (so every service is hit as
/// often as the run allows, none twice before all once), `hangs` of them turned into SIGSTOPs,
/// and, if asked, one in the middle third replaced by an orchestrator kill. Neither a hang nor
/// the orchestrator kill comes right after another of them: each needs its own recovery.
pub fn schedule(
    services: &[String],
    duration_s: f64,
    period_s: f64,
    hangs: usize,
    kill_orchestrator: bool,
    seed: u64,
) -> Vec<Fault> {
    let n = (duration_s / period_s).floor() as usize;
    let mut rng = Rng(seed ^ 0xC4A0_5EED);
    let mut targets = Vec::with_capacity(n);
    while targets.len() < n {
        let mut round: Vec<String> = services.to_vec();
        rng.shuffle(&mut round);
        targets.extend(round);
    }
    targets.truncate(n);
    let mut faults: Vec<Fault> = targets
        .into_iter()
        .enumerate()
        .map(|(k, target)| Fault {
            at_s: (k + 1) as f64 * period_s,
            target,
            kind: FaultKind::Kill,
        })
        .collect();
    let mut special = Vec::new();
    if kill_orchestrator && n >= 3 {
        let k = n / 3 + rng.below((n / 3).max(1));
        faults[k].target = "orchestrator".into();
        faults[k].kind = FaultKind::KillOrchestrator;
        special.push(k);
    }
    let mut tries = 0;
    while special.len() < hangs + kill_orchestrator as usize && tries < 1000 {
        tries += 1;
        let k = rng.below(n);
        if special.iter().any(|&s: &usize| s.abs_diff(k) < 2) {
            continue;
        }
        faults[k].kind = FaultKind::Hang;
        special.push(k);
    }
    faults
}

/// A sample of what the harness observed, on the wall clock of the run (s since its start).
#[derive(Debug, Default)]
struct Observed {
    lean_deg: Vec<(f64, f64)>,
    chair_speed: Vec<(f64, f64)>,
    truth_chair: Vec<(f64, Value)>,
    /// The newest truth/chair sample as the reset check reads it: (x, y), |v|, stamp.
    last_chair: Option<([f64; 2], f64, i64)>,
    truth_robot: Vec<(f64, Value)>,
    nav_status: Vec<(f64, Value)>,
    world_resets: usize,
    goals_sent: usize,
    reached: usize,
}

/// What happened to one fault.
#[derive(Debug, Clone, Default)]
struct FaultResult {
    at_s: f64,
    target: String,
    kind: Option<FaultKind>,
    old_pid: Option<u32>,
    injected: bool,
    detection_ms: Option<f64>,
    restart_ms: Option<f64>,
    note: String,
}

/// One phase of the experiment: a pipeline on its own domain, observed.
struct Phase {
    name: &'static str,
    domain: Domain,
    services: Vec<String>,
    out: PathBuf,
    orchestrator: Child,
    successors: Vec<Child>,
    observed: Observed,
    faults: Vec<FaultResult>,
    /// Paths of this domain's iceoryx2 files still present after the phase (should be none).
    leftover_files: Vec<String>,
    /// Processes still alive on the domain after its orchestrator stopped.
    orphans: usize,
    /// When the supervisor's status was last asked for [s].
    last_status_s: f64,
    adoption_s: Option<f64>,
}

/// The run's wall time in s.
fn secs(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64()
}

fn orchestrator_args(
    pipeline: &Path,
    overlay: Option<&Path>,
    domain: &str,
    out: &Path,
) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "--domain".into(),
        domain.into(),
        "run".into(),
        pipeline.display().to_string(),
        "--realtime".into(),
        "--quiet".into(),
        "--out".into(),
        out.display().to_string(),
    ];
    if let Some(o) = overlay {
        args.extend(["--overlay".into(), o.display().to_string()]);
    }
    args
}

fn start_orchestrator(opts: &ChaosOptions, domain: &str, out: &Path, log: &str) -> Result<Child> {
    std::fs::create_dir_all(out).map_err(Error::io("creating", out))?;
    let args = orchestrator_args(&opts.pipeline, opts.overlay.as_deref(), domain, out);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    launch::spawn_orchestrator(&args, &[], &out.join(log))
}

/// The harness's ports on a phase's domain.
struct Probe {
    _ctx: Context,
    robot: Subscriber<BallbotTruth>,
    chair: Subscriber<ChairTruth>,
    status: Subscriber<NavStatus>,
    health: Vec<Subscriber<Health>>,
    goal: runtime::Publisher<NavGoal>,
}

impl Probe {
    fn open(domain: &Domain, services: &[String], shutdown: &ShutdownFlag) -> Result<Self> {
        let args = RuntimeArgs {
            domain: Some(domain.name().into()),
            name: Some("probe".into()),
            realtime: true,
            ..Default::default()
        };
        let ctx = Context::with_shutdown("probe", &args, shutdown.clone())
            .map_err(Error::runtime("opening the chaos harness's node"))?;
        let map = |what: &str| Error::runtime(format!("the chaos harness: {what}"));
        let mut health = Vec::new();
        for s in services {
            let (name, qos) = health_topic(s);
            health.push(ctx.subscriber_named(&name, &qos, 16).map_err(map(&name))?);
        }
        Ok(Self {
            robot: ctx
                .subscriber(&ROBOT_TRUTH, 64)
                .map_err(map("truth/robot"))?,
            chair: ctx
                .subscriber(&CHAIR_TRUTH, 64)
                .map_err(map("truth/chair"))?,
            status: ctx.subscriber(&NAV_STATUS, 64).map_err(map("nav/status"))?,
            goal: ctx.publisher(&NAV_GOAL).map_err(map("nav/goal"))?,
            health,
            _ctx: ctx,
        })
    }
}

/// The latest instance of each service that says it runs: (pid, the run time [s] at which that
/// instance published its first running health message (its header's wall clock), not when this
/// harness, which also polls the supervisor, got round to reading it).
type Running = Vec<Option<(u32, f64)>>;

/// Runs both phases and writes metrics.json, report.md, timeline.png and timeline.csv into
/// `opts.out`.
pub fn run(opts: &ChaosOptions, shutdown: &ShutdownFlag) -> Result<Value> {
    opts.validate()?;
    let mut cfg = crate::config::PipelineConfig::load(&opts.pipeline)?;
    // A bad overlay fails here, before any process starts, with its own error.
    if let Some(o) = &opts.overlay {
        let overlay = crate::experiment::Overlay::load(o)?;
        crate::experiment::apply_overlay(&mut cfg, &overlay)?;
    }
    let services: Vec<String> = cfg.services.iter().map(|s| s.name.clone()).collect();
    std::fs::create_dir_all(&opts.out).map_err(Error::io("creating", &opts.out))?;
    let plan = schedule(
        &services,
        opts.duration_s,
        opts.fault_period_s,
        opts.hangs,
        opts.kill_orchestrator,
        opts.seed,
    );
    let tag = std::process::id();
    let base = run_phase(
        opts,
        "unperturbed",
        &format!("chaos{tag}u"),
        &services,
        &[],
        shutdown,
    )?;
    if shutdown.requested() {
        return Err(Error::Interrupted);
    }
    let chaos = run_phase(
        opts,
        "faults",
        &format!("chaos{tag}f"),
        &services,
        &plan,
        shutdown,
    )?;
    if shutdown.requested() {
        return Err(Error::Interrupted);
    }
    let metrics = evaluate(opts, &cfg.clock_master, &base, &chaos)?;
    let text = serde_json::to_string_pretty(&metrics).expect("metrics serialize");
    let path = opts.out.join("metrics.json");
    std::fs::write(&path, text).map_err(Error::io("writing", &path))?;
    let report = report_md(opts, &metrics);
    let path = opts.out.join("report.md");
    std::fs::write(&path, report).map_err(Error::io("writing", &path))?;
    timeline_plot(&opts.out.join("timeline.png"), &base, &chaos)?;
    let path = opts.out.join("timeline.csv");
    std::fs::write(
        &path,
        timeline_csv(&[(base.name, &base.observed), (chaos.name, &chaos.observed)]),
    )
    .map_err(Error::io("writing", &path))?;
    Ok(metrics)
}

// Long (about 90 lines): one loop observes, sends goals, injects the due fault and follows
// the pending ones until the phase's end; each of those is a helper, what is left is their order.
fn run_phase(
    opts: &ChaosOptions,
    name: &'static str,
    domain_name: &str,
    services: &[String],
    plan: &[Fault],
    shutdown: &ShutdownFlag,
) -> Result<Phase> {
    let domain = Domain::resolve(Some(domain_name)).map_err(Error::runtime("its domain"))?;
    let out = opts.out.join(name);
    let orchestrator = start_orchestrator(opts, domain_name, &out, "orchestrator.log")?;
    let mut phase = Phase {
        name,
        domain: domain.clone(),
        services: services.to_vec(),
        out,
        orchestrator,
        successors: Vec::new(),
        observed: Observed::default(),
        faults: Vec::new(),
        leftover_files: Vec::new(),
        orphans: 0,
        last_status_s: f64::NEG_INFINITY,
        adoption_s: None,
    };
    let mut probe = Probe::open(&domain, services, shutdown)?;
    let mut running: Running = vec![None; services.len()];
    // Wait for every service before the clock of the run starts.
    let wait0 = Instant::now();
    while running.iter().any(Option::is_none) {
        if wait0.elapsed() > Duration::from_secs(30) || shutdown.requested() {
            let _ = stop_orchestrators(&mut phase);
            return Err(Error::invalid(format!(
                "chaos {name}: not every service came up within 30 s (see {})",
                phase.out.join("orchestrator.log").display()
            )));
        }
        drain_health(&probe, &mut running, None);
        std::thread::sleep(Duration::from_millis(10));
    }
    let t0 = Instant::now();
    // The run's start on the wall clock that every header's `wall_ns` is taken on (not the
    // stamp: a service may stamp its health with its input's time).
    let t0_wall_ns = runtime::clock::wall_ns();
    let end_s = opts.duration_s + opts.tail_s;
    let mut next_fault = 0usize;
    let mut goal = GOAL_A;
    let mut reached_since: Option<f64> = None;
    let mut last_progress = 0.0;
    let mut pending_successor: Option<f64> = None;
    while secs(t0) < end_s && !shutdown.requested() {
        let now = secs(t0);
        drain_observed(&probe, &mut phase.observed, now);
        drain_health(&probe, &mut running, Some(t0_wall_ns));
        steer_goals(
            &mut probe,
            &mut phase.observed,
            &mut goal,
            &mut reached_since,
            now,
        )?;
        if next_fault < plan.len() && now >= plan[next_fault].at_s {
            let f = &plan[next_fault];
            let r = inject(&mut phase, f, &running, now);
            if f.kind == FaultKind::KillOrchestrator && r.injected {
                pending_successor = Some(now + 0.1);
            }
            phase.faults.push(r);
            next_fault += 1;
        }
        if let Some(at) = pending_successor
            && now >= at
        {
            let log = format!("orchestrator-{}.log", phase.successors.len() + 1);
            phase
                .successors
                .push(start_orchestrator(opts, domain_name, &phase.out, &log)?);
            pending_successor = None;
        }
        follow_faults(&mut phase, &running, now);
        if opts.progress && now - last_progress >= 10.0 {
            last_progress = now;
            eprintln!(
                "chaos {name}: {now:.0}/{end_s:.0} s, {} fault(s) injected, {} goal(s) reached",
                phase.faults.len(),
                phase.observed.reached
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // The harness's node goes first: the orchestrator removes the domain only once nobody uses it.
    drop(probe);
    stop_orchestrators(&mut phase)?;
    let orphans = launch::kill_orphans(&domain);
    if orphans > 0 {
        tracing::error!("chaos {name}: {orphans} process(es) outlived the pipeline: killed");
        phase.orphans = orphans;
        let _ = domain.remove_all();
    }
    phase.leftover_files = domain
        .leftover_files()
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    if !phase.leftover_files.is_empty() {
        tracing::error!(
            "chaos {name}: {} file(s) of the domain left: {:?}",
            phase.leftover_files.len(),
            phase.leftover_files
        );
    }
    Ok(phase)
}

fn drain_observed(p: &Probe, o: &mut Observed, now: f64) {
    while let Ok(Some(s)) = p.robot.receive() {
        let m = *s.payload();
        let lean = m.lean_rad[0].hypot(m.lean_rad[1]).to_degrees();
        o.lean_deg.push((now, lean));
        o.truth_robot
            .push((now, serde_json::to_value(m).unwrap_or(Value::Null)));
    }
    while let Ok(Some(s)) = p.chair.receive() {
        let m = *s.payload();
        let sample = ([m.pose[0], m.pose[1]], m.v_mps.abs(), m.header.stamp_ns);
        if o.last_chair
            .is_some_and(|last| is_world_reset(last, sample))
        {
            o.world_resets += 1;
        }
        o.last_chair = Some(sample);
        o.chair_speed.push((now, m.v_mps.abs()));
        o.truth_chair
            .push((now, serde_json::to_value(m).unwrap_or(Value::Null)));
    }
    while let Ok(Some(s)) = p.status.receive() {
        let m = *s.payload();
        o.nav_status
            .push((now, serde_json::to_value(m).unwrap_or(Value::Null)));
    }
}

/// `t0_wall_ns`: the run's start on the headers' wall clock (None before it: times are 0).
fn drain_health(p: &Probe, running: &mut Running, t0_wall_ns: Option<u64>) {
    for (i, sub) in p.health.iter().enumerate() {
        while let Ok(Some(s)) = sub.receive() {
            let h = s.payload();
            if h.state == health_state::RUNNING && running[i].is_none_or(|(pid, _)| pid != h.pid) {
                let published_s =
                    t0_wall_ns.map_or(0.0, |t0| (h.header.wall_ns as f64 - t0 as f64) * 1e-9);
                running[i] = Some((h.pid, published_s));
            }
        }
    }
}

/// Back and forth between the lab's two ends: a new goal once the planner has reported the
/// current one reached for a second.
fn steer_goals(
    p: &mut Probe,
    o: &mut Observed,
    goal: &mut [f64; 3],
    reached_since: &mut Option<f64>,
    now: f64,
) -> Result<()> {
    let reached = o
        .nav_status
        .last()
        .is_some_and(|(_, m)| m["state"].as_u64() == Some(3));
    match (*reached_since, reached) {
        (None, true) => *reached_since = Some(now),
        (Some(_), false) => *reached_since = None,
        (Some(t), true) if now - t > 1.0 => {
            *goal = if *goal == GOAL_A { GOAL_B } else { GOAL_A };
            let msg = NavGoal {
                pose: *goal,
                tolerance_m: 0.0,
                ..Default::default()
            };
            p.goal
                .publish_at(runtime::clock::monotonic_ns(), msg)
                .map_err(Error::runtime("sending a goal"))?;
            o.goals_sent += 1;
            o.reached += 1;
            *reached_since = None;
        }
        _ => {}
    }
    Ok(())
}

/// Injects one fault on the instance that runs now.
fn inject(phase: &mut Phase, f: &Fault, running: &Running, now: f64) -> FaultResult {
    let mut r = FaultResult {
        at_s: now,
        target: f.target.clone(),
        kind: Some(f.kind),
        ..Default::default()
    };
    let pid = if f.kind == FaultKind::KillOrchestrator {
        // The one supervising now: the latest successor, else the first.
        Some(phase.successors.last().unwrap_or(&phase.orchestrator).id())
    } else {
        let i = phase.services.iter().position(|s| *s == f.target);
        i.and_then(|i| running[i]).map(|(pid, _)| pid)
    };
    let Some(pid) = pid else {
        r.note = "no running instance to fault (still restarting)".into();
        return r;
    };
    let sig = match f.kind {
        FaultKind::Hang => libc::SIGSTOP,
        _ => libc::SIGKILL,
    };
    // SAFETY: kill(2) on a pid the pipeline's own health messages (or our child) named.
    let rc = unsafe { libc::kill(pid as i32, sig) };
    r.old_pid = Some(pid);
    r.injected = rc == 0;
    if !r.injected {
        r.note = format!("kill: {}", std::io::Error::last_os_error());
    }
    r
}

/// Detection and restart times of the faults still open; the orchestrator kill's successor's
/// adoption.
fn follow_faults(phase: &mut Phase, running: &Running, now: f64) {
    let open: Vec<usize> = (0..phase.faults.len())
        .filter(|&k| {
            let f = &phase.faults[k];
            f.injected && (f.detection_ms.is_none() || f.restart_ms.is_none())
        })
        .collect();
    if open.is_empty() {
        return;
    }
    // Every 10 ms, not every 2 ms loop: each request opens a node, and the harness must not load
    // the machine whose recovery it measures. Restarts are seen from health in between.
    let status_started = Instant::now();
    let status = if now - phase.last_status_s >= STATUS_POLL_S {
        phase.last_status_s = now;
        status_of(&phase.domain)
    } else {
        None
    };
    // When the answer came: the supervisor had noticed by then.
    let answered = now + status_started.elapsed().as_secs_f64();
    for k in open {
        let f = &mut phase.faults[k];
        let ms = (answered - f.at_s) * 1e3;
        if f.target == "orchestrator" {
            if let Some(st) = &status
                && st
                    .services
                    .iter()
                    .all(|s| s.state == ServiceState::Running && s.pid.is_some())
            {
                f.detection_ms = Some(ms);
                f.restart_ms = Some(ms);
                phase.adoption_s = Some(ms * 1e-3);
            }
            continue;
        }
        let Some(i) = phase.services.iter().position(|s| *s == f.target) else {
            continue;
        };
        if f.detection_ms.is_none()
            && let Some(st) = &status
            && let Some(s) = st.service(&f.target)
            && (s.pid != f.old_pid || s.state != ServiceState::Running)
        {
            f.detection_ms = Some(ms);
        }
        if let Some((pid, heard)) = running[i]
            && Some(pid) != f.old_pid
            && heard >= f.at_s
        {
            f.restart_ms = Some((heard - f.at_s) * 1e3);
            // A restart seen before the status poll caught the change: it was detected then.
            f.detection_ms.get_or_insert(f.restart_ms.unwrap_or(ms));
        }
        if ms > 10_000.0 && f.restart_ms.is_none() {
            f.note = "no new instance within 10 s".into();
            f.injected = false;
        }
    }
}

fn status_of(domain: &Domain) -> Option<PipelineStatus> {
    match runtime::control::request(domain, &ControlRequest::Status, Duration::from_millis(50)) {
        Ok(ControlReply::Status { status }) => Some(status),
        _ => None,
    }
}

/// SIGTERM to the orchestrator that supervises now (it stops the pipeline safely and cleans the
/// domain); every orchestrator child is reaped.
fn stop_orchestrators(phase: &mut Phase) -> Result<()> {
    let current = phase
        .successors
        .last_mut()
        .unwrap_or(&mut phase.orchestrator);
    if current.try_wait().ok().flatten().is_none() {
        // SAFETY: our own child's pid.
        unsafe { libc::kill(current.id() as i32, libc::SIGTERM) };
    }
    let t0 = Instant::now();
    while current.try_wait().ok().flatten().is_none() {
        if t0.elapsed() > Duration::from_secs(30) {
            // SAFETY: as above; it did not stop in time.
            unsafe { libc::kill(current.id() as i32, libc::SIGKILL) };
            let _ = current.wait();
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for c in std::iter::once(&mut phase.orchestrator).chain(phase.successors.iter_mut()) {
        if c.try_wait().ok().flatten().is_none() {
            let _ = c.wait();
        }
    }
    Ok(())
}

fn max_in(series: &[(f64, f64)], from: f64, to: f64) -> f64 {
    series
        .iter()
        .filter(|(t, _)| *t >= from && *t < to)
        .map(|(_, v)| *v)
        .fold(0.0, f64::max)
}

fn max_of(series: &[(f64, f64)]) -> f64 {
    series.iter().map(|(_, v)| *v).fold(0.0, f64::max)
}

/// Falls: episodes with the lean above [`FALL_LEAN_DEG`].
fn falls(lean: &[(f64, f64)]) -> usize {
    let mut n = 0;
    let mut down = false;
    for (_, l) in lean {
        let now = *l > FALL_LEAN_DEG;
        if now && !down {
            n += 1;
        }
        down = now;
    }
    n
}

/// Collisions of the chair's footprint and the robot's disc with the lab map, as the navigation
/// metrics count them.
fn collisions(o: &Observed) -> Result<usize> {
    let mut rec = Recording::default();
    rec.topics
        .insert("truth/chair".into(), o.truth_chair.clone());
    rec.topics
        .insert("truth/robot".into(), o.truth_robot.clone());
    rec.topics.insert("nav/status".into(), o.nav_status.clone());
    let grid = planner::lab_map();
    let start = planner::Pose2::new(GOAL_B[0], GOAL_B[1], 0.0);
    let goal = planner::Pose2::new(GOAL_A[0], GOAL_A[1], GOAL_A[2]);
    Ok(crate::metrics::navigation::evaluate(&rec, &grid, start, goal)?.collisions)
}

/// Recovery of one fault: until its service is back and the lean and chair speed are back
/// within the unperturbed run's envelope (lean) and the speed limit, for the rest of the fault's
/// window.
fn recovery_s(
    f: &FaultResult,
    o: &Observed,
    lean_envelope_deg: f64,
    window_end: f64,
) -> Option<f64> {
    let back = f.restart_ms? * 1e-3;
    let last_out = o
        .lean_deg
        .iter()
        .filter(|(t, l)| *t >= f.at_s && *t < window_end && *l > lean_envelope_deg)
        .chain(
            o.chair_speed
                .iter()
                .filter(|(t, v)| *t >= f.at_s && *t < window_end && *v > CHAIR_SPEED_LIMIT_MPS),
        )
        .map(|(t, _)| t - f.at_s)
        .fold(0.0, f64::max);
    Some(back.max(last_out))
}

// Long (about 90 lines): the experiment's figures, each computed in place from the two phases'
// observations; a JSON object is their natural shape.
/// Largest gap between consecutive truth/robot stamps among the samples received in
/// [from_s, to_s) of the run's wall clock, ms: the world's outage as its own clock shows it
/// (resolution: the truth topic's period). The supervisor's view (`restart_ms`) is bounded below
/// by how often its status is asked; this is not.
fn world_gap_ms(o: &Observed, from_s: f64, to_s: f64) -> Option<f64> {
    let stamps: Vec<f64> = o
        .truth_robot
        .iter()
        .filter(|(t, _)| *t >= from_s && *t < to_s)
        .filter_map(|(_, v)| v["header"]["stamp_ns"].as_f64())
        .collect();
    stamps
        .windows(2)
        .map(|w| (w[1] - w[0]) * 1e-6)
        .reduce(f64::max)
}

fn evaluate(opts: &ChaosOptions, world: &str, base: &Phase, chaos: &Phase) -> Result<Value> {
    let base_max_lean = max_of(&base.observed.lean_deg);
    let period = opts.fault_period_s;
    let mut per_fault = Vec::new();
    let mut max_recovery = 0.0f64;
    let mut unrecovered = 0usize;
    let mut sim_gaps = Vec::new();
    for (k, f) in chaos.faults.iter().enumerate() {
        let window_end = chaos.faults.get(k + 1).map_or(f.at_s + period, |n| n.at_s);
        let lean = max_in(&chaos.observed.lean_deg, f.at_s, window_end);
        let speed = max_in(&chaos.observed.chair_speed, f.at_s, window_end);
        let rec = recovery_s(f, &chaos.observed, base_max_lean, window_end);
        let gap = world_gap_ms(&chaos.observed, f.at_s, window_end);
        if f.injected && f.target == world {
            sim_gaps.extend(gap);
        }
        match rec {
            Some(r) => max_recovery = max_recovery.max(r),
            None => unrecovered += 1,
        }
        per_fault.push(json!({
            "at_s": f.at_s,
            "service": f.target,
            "signal": f.kind.map(FaultKind::as_str),
            "pid": f.old_pid,
            "injected": f.injected,
            "detection_ms": f.detection_ms,
            "restart_ms": f.restart_ms,
            "max_lean_deg": lean,
            "lean_excess_deg": (lean - base_max_lean).max(0.0),
            "max_chair_speed_mps": speed,
            "recovery_s": rec,
            "world_gap_ms": gap,
            "note": f.note,
        }));
    }
    let chaos_max_lean = max_of(&chaos.observed.lean_deg);
    let hit: std::collections::BTreeSet<&str> = chaos
        .faults
        .iter()
        .filter(|f| f.injected)
        .map(|f| f.target.as_str())
        .collect();
    let not_hit: Vec<&String> = chaos
        .services
        .iter()
        .filter(|s| !hit.contains(s.as_str()))
        .collect();
    let restart_ms: Vec<f64> = chaos
        .faults
        .iter()
        .filter(|f| f.kind == Some(FaultKind::Kill))
        .filter_map(|f| f.restart_ms)
        .collect();
    let detection_ms: Vec<f64> = chaos.faults.iter().filter_map(|f| f.detection_ms).collect();
    let q = stats::quantile;
    Ok(json!({
        "pipeline": opts.pipeline.display().to_string(),
        "overlay": opts.overlay.as_ref().map(|o| o.display().to_string()),
        "faults": chaos.faults.iter().filter(|f| f.injected).count(),
        "faults_planned": chaos.faults.len(),
        "services_not_hit": not_hit,
        "falls": falls(&chaos.observed.lean_deg),
        "collisions": collisions(&chaos.observed)?,
        "world_resets": chaos.observed.world_resets,
        "leftover_files": chaos.leftover_files.len() + base.leftover_files.len(),
        "leftover_file_names": {"unperturbed": &base.leftover_files, "faults": &chaos.leftover_files},
        "leftover_processes": chaos.orphans + base.orphans,
        "max_lean_deg": chaos_max_lean,
        "unperturbed_max_lean_deg": base_max_lean,
        "max_lean_excess_deg": (chaos_max_lean - base_max_lean).max(0.0),
        "max_chair_speed_mps": max_of(&chaos.observed.chair_speed),
        "unperturbed_max_chair_speed_mps": max_of(&base.observed.chair_speed),
        "max_recovery_s": max_recovery,
        "unrecovered_faults": unrecovered,
        "restart_p50_ms": q(&restart_ms, 0.5),
        "restart_p99_ms": q(&restart_ms, 0.99),
        "detection_p50_ms": q(&detection_ms, 0.5),
        "detection_max_ms": detection_ms.iter().copied().fold(0.0, f64::max),
        "sim_kill_world_gap_p50_ms": q(&sim_gaps, 0.5),
        "sim_kill_world_gap_max_ms": sim_gaps.iter().copied().reduce(f64::max),
        "orchestrator_adoption_s": chaos.adoption_s,
        "goals_reached": chaos.observed.reached,
        "unperturbed_goals_reached": base.observed.reached,
        "unperturbed_world_resets": base.observed.world_resets,
        "unperturbed_falls": falls(&base.observed.lean_deg),
        "duration_s": opts.duration_s,
        "fault_period_s": period,
        "seed": opts.seed,
        "per_fault": per_fault,
        "logs": { "unperturbed": base.out, "faults": chaos.out },
        "phases": [base.name, chaos.name],
    }))
}

fn report_md(opts: &ChaosOptions, m: &Value) -> String {
    let f = |k: &str| match &m[k] {
        Value::Number(n) => {
            let v = n.as_f64().unwrap_or(f64::NAN);
            if v.fract() == 0.0 {
                format!("{v:.0}")
            } else {
                format!("{v:.3}")
            }
        }
        Value::Null => "n/a".into(),
        v => v.to_string(),
    };
    let mut s = format!(
        "# Chaos: the main job under faults\n\nReal time, `{}`, goals back and forth across the lab; \
         a fault every {} s for {} s (seed {}), {} of them SIGSTOP hangs{}; then {} s to recover. \
         The same scenario ran once without faults for the envelope.\n\n",
        match &opts.overlay {
            Some(o) => format!(
                "{}` with the overlay `{}",
                opts.pipeline.display(),
                o.display()
            ),
            None => opts.pipeline.display().to_string(),
        },
        opts.fault_period_s,
        opts.duration_s,
        opts.seed,
        opts.hangs,
        if opts.kill_orchestrator {
            ", one a SIGKILL of the orchestrator (its successor adopts the services)"
        } else {
            ""
        },
        opts.tail_s
    );
    s += "| figure | value | target |\n|---|---|---|\n";
    for (k, target) in [
        ("faults", "60 in 120 s"),
        ("falls", "0"),
        ("collisions", "0"),
        ("world_resets", "0"),
        ("leftover_files", "0"),
        ("max_lean_excess_deg", "<= 1"),
        ("max_lean_deg", ""),
        ("unperturbed_max_lean_deg", ""),
        ("max_chair_speed_mps", "<= 0.44"),
        ("max_recovery_s", ""),
        ("unrecovered_faults", "0"),
        ("restart_p50_ms", ""),
        ("restart_p99_ms", ""),
        ("detection_p50_ms", ""),
        ("sim_kill_world_gap_p50_ms", ""),
        ("sim_kill_world_gap_max_ms", ""),
        ("orchestrator_adoption_s", "<= 1"),
        ("goals_reached", ""),
    ] {
        s += &format!("| `{k}` | {} | {target} |\n", f(k));
    }
    s += "\nPer fault (wall time of the run):\n\n| t [s] | service | signal | detected [ms] | back [ms] | max lean [deg] | max chair speed [m/s] | recovery [s] | note |\n|---|---|---|---|---|---|---|---|---|\n";
    let num = |v: &Value, d: usize| v.as_f64().map_or("n/a".into(), |x| format!("{x:.d$}"));
    for p in m["per_fault"].as_array().into_iter().flatten() {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            num(&p["at_s"], 1),
            p["service"].as_str().unwrap_or(""),
            p["signal"].as_str().unwrap_or(""),
            num(&p["detection_ms"], 0),
            num(&p["restart_ms"], 0),
            num(&p["max_lean_deg"], 2),
            num(&p["max_chair_speed_mps"], 3),
            num(&p["recovery_s"], 2),
            p["note"].as_str().unwrap_or("")
        );
    }
    s += "\nDefinitions: lean = body lean (truth), a fall above 15 deg; detection = the supervisor's \
          status no longer reports the faulted pid as running (asked every 10 ms while a fault is open; \
          the time its answer came, so an upper bound); back = the first health message of the new instance (sent on its first \
          loop), at the wall-clock time in its header (when it was published); recovery = until the service is back and, for the rest of the fault's window, the \
          lean is within the unperturbed run's maximum and the chair within 0.44 m/s; a world reset = \
          a jump of the chair's truth pose over 0.1 m between two samples beyond what it could roll between their stamps (a restarted sim lets its outage elapse in its first tick). Plot: `timeline.png`; its samples: `timeline.csv`.\n";
    s
}

/// The plot's series as numbers, every sample (long format: phase, series, t_s, value): the
/// lean and the chair's speed around a fault, to read beside the per-fault table.
fn timeline_csv(phases: &[(&str, &Observed)]) -> String {
    use std::fmt::Write as _;
    let mut out = String::from("phase,series,t_s,value\n");
    for (phase, o) in phases {
        for (series, points) in [
            ("lean_deg", &o.lean_deg),
            ("chair_speed_mps", &o.chair_speed),
        ] {
            for (t, v) in points.iter() {
                let _ = writeln!(out, "{phase},{series},{t:.4},{v:.5}");
            }
        }
    }
    out
}

fn timeline_plot(path: &Path, base: &Phase, chaos: &Phase) -> Result<()> {
    let spikes = |sel: &dyn Fn(&FaultResult) -> Option<f64>| -> Vec<(f64, f64)> {
        chaos
            .faults
            .iter()
            .flat_map(|f| {
                let v = sel(f).unwrap_or(0.0);
                // A narrow bar per fault.
                [
                    (f.at_s, 0.0),
                    (f.at_s, v),
                    (f.at_s + 0.2, v),
                    (f.at_s + 0.2, 0.0),
                ]
            })
            .collect()
    };
    let panels = vec![
        Panel {
            title: "Body lean".into(),
            x_label: "t [s]".into(),
            y_label: "lean [deg]".into(),
            series: vec![
                Series {
                    label: "unperturbed".into(),
                    points: base.observed.lean_deg.clone(),
                    reference: true,
                },
                Series {
                    label: "faults".into(),
                    points: chaos.observed.lean_deg.clone(),
                    reference: false,
                },
            ],
        },
        Panel {
            title: "Chair speed".into(),
            x_label: "t [s]".into(),
            y_label: "|v| [m/s]".into(),
            series: vec![
                Series {
                    label: "unperturbed".into(),
                    points: base.observed.chair_speed.clone(),
                    reference: true,
                },
                Series {
                    label: "faults".into(),
                    points: chaos.observed.chair_speed.clone(),
                    reference: false,
                },
            ],
        },
        Panel {
            title: "Faults: time until the new instance's first message".into(),
            x_label: "t [s]".into(),
            y_label: "restart [ms]".into(),
            series: vec![Series {
                label: "restart / takeover".into(),
                points: spikes(&|f| f.restart_ms),
                reference: false,
            }],
        },
    ];
    line_plot(path, &panels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_world_reset_is_a_jump_beyond_rolling_not_an_outage_that_elapsed() {
        let ms = 1_000_000i64;
        // 10 ms apart at 0.4 m/s: 4 mm on, no reset; 0.15 m on, a reset.
        assert!(!is_world_reset(
            ([5.0, 4.0], 0.4, 0),
            ([5.004, 4.0], 0.4, 10 * ms)
        ));
        assert!(is_world_reset(
            ([5.0, 4.0], 0.4, 0),
            ([5.15, 4.0], 0.4, 10 * ms)
        ));
        // A sim restarted after 0.8 s: its first tick lets the outage elapse, 0.32 m on.
        assert!(!is_world_reset(
            ([5.0, 4.0], 0.4, 0),
            ([5.32, 4.0], 0.38, 814 * ms)
        ));
        // A world started afresh: back at the start pose of the lab, however long the gap.
        assert!(is_world_reset(
            ([5.0, 4.0], 0.4, 0),
            ([1.2, 4.0], 0.0, 814 * ms)
        ));
        // Stamps out of order count as no time.
        assert!(is_world_reset(
            ([5.0, 4.0], 0.4, 10 * ms),
            ([5.2, 4.0], 0.4, 0)
        ));
    }

    fn names(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("s{i}")).collect()
    }

    #[test]
    fn every_orchestrator_the_run_starts_gets_the_overlay() {
        let out = Path::new("/tmp/o");
        let plain = orchestrator_args(Path::new("p.toml"), None, "d", out);
        assert!(!plain.iter().any(|a| a == "--overlay"));
        let with = orchestrator_args(Path::new("p.toml"), Some(Path::new("mb.toml")), "d", out);
        let i = with
            .iter()
            .position(|a| a == "--overlay")
            .expect("--overlay");
        assert_eq!(with[i + 1], "mb.toml");
        assert_eq!(
            with[..plain.len()],
            plain[..],
            "the rest of the command line"
        );
    }

    #[test]
    fn a_bad_overlay_fails_before_any_process_starts() {
        let dir = std::env::temp_dir().join(format!("chaos-overlay-{}", std::process::id()));
        let mut opts = ChaosOptions::new(dir.join("out"));
        opts.pipeline = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/pipeline.toml");
        opts.overlay = Some(dir.join("missing-overlay.toml"));
        let e = run(&opts, &ShutdownFlag::manual()).unwrap_err().to_string();
        assert!(e.contains("missing-overlay.toml"), "{e}");
        assert!(!opts.out.exists(), "the run started: {e}");
    }

    #[test]
    fn the_schedule_hits_every_service_and_places_its_hangs_and_the_orchestrator_kill() {
        let s = names(7);
        let plan = schedule(&s, 120.0, 2.0, 2, true, 7);
        assert_eq!(plan.len(), 60);
        for name in &s {
            assert!(
                plan.iter()
                    .any(|f| &f.target == name && f.kind == FaultKind::Kill)
            );
        }
        assert_eq!(plan.iter().filter(|f| f.kind == FaultKind::Hang).count(), 2);
        let o: Vec<usize> = (0..60)
            .filter(|&k| plan[k].kind == FaultKind::KillOrchestrator)
            .collect();
        assert_eq!(o.len(), 1);
        assert!(
            (20..40).contains(&o[0]),
            "the orchestrator is killed mid-run"
        );
        assert_eq!(plan, schedule(&s, 120.0, 2.0, 2, true, 7), "seeded");
        assert_ne!(plan, schedule(&s, 120.0, 2.0, 2, true, 8));
        assert!(plan.windows(2).all(|w| w[1].at_s - w[0].at_s == 2.0));
    }

    #[test]
    fn the_timeline_csv_holds_every_sample_of_both_series_of_each_phase() {
        let a = Observed {
            lean_deg: vec![(0.5, 2.0), (1.0, 6.25)],
            chair_speed: vec![(0.5, 0.3)],
            ..Default::default()
        };
        let b = Observed {
            lean_deg: vec![(0.7, 1.5)],
            ..Default::default()
        };
        let csv = timeline_csv(&[("unperturbed", &a), ("faults", &b)]);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], "phase,series,t_s,value");
        assert_eq!(lines.len(), 5, "{csv}");
        assert!(
            lines.contains(&"unperturbed,lean_deg,1.0000,6.25000"),
            "{csv}"
        );
        assert!(
            lines.contains(&"unperturbed,chair_speed_mps,0.5000,0.30000"),
            "{csv}"
        );
        assert!(lines.contains(&"faults,lean_deg,0.7000,1.50000"), "{csv}");
    }

    #[test]
    fn falls_are_counted_per_episode_and_recovery_waits_for_the_envelope() {
        let lean = vec![
            (0.0, 1.0),
            (1.0, 16.0),
            (1.1, 17.0),
            (1.2, 2.0),
            (2.0, 15.5),
        ];
        assert_eq!(falls(&lean), 2);
        let o = Observed {
            lean_deg: vec![(10.0, 2.0), (10.5, 6.0), (11.2, 4.9), (11.5, 3.0)],
            chair_speed: vec![(10.1, 0.3), (10.9, 0.45)],
            ..Default::default()
        };
        let f = FaultResult {
            at_s: 10.0,
            restart_ms: Some(80.0),
            ..Default::default()
        };
        let r = recovery_s(&f, &o, 5.0, 12.0).unwrap();
        assert!(
            (r - 0.9).abs() < 1e-9,
            "the speed was out last, at 0.9 s: {r}"
        );
        let lost = FaultResult {
            at_s: 10.0,
            ..Default::default()
        };
        assert_eq!(
            recovery_s(&lost, &o, 5.0, 12.0),
            None,
            "never back: not recovered"
        );
    }

    #[test]
    fn the_world_gap_is_the_largest_step_of_the_truth_stamps_in_the_window() {
        let at = |t: f64, stamp_ms: f64| (t, json!({"header": {"stamp_ns": stamp_ms * 1e6}}));
        let o = Observed {
            truth_robot: vec![
                at(9.9, 0.0),
                at(10.0, 10.0),
                at(10.01, 20.0),
                at(10.2, 210.0),
                at(10.21, 220.0),
                at(12.5, 2500.0),
            ],
            ..Default::default()
        };
        assert_eq!(world_gap_ms(&o, 10.0, 12.0), Some(190.0));
        assert_eq!(world_gap_ms(&o, 12.0, 13.0), None, "one sample: no gap");
    }
}
