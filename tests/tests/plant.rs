//! The plant and the robot end to end (real processes): balance-hold and lean-step in lockstep
//! through the orchestrator, figures computed by the experiments' own metric code; a balancer
//! killed mid-run and restarted by hand in real time; no controller subscribes to a truth topic;
//! the sensor-to-torque latency and the CPU use at real time.

use e2e_tests::{Scratch, TestDomain, orchestrator, workspace_root};
use orchestrator::recording::Recording;
use runtime::Context;
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use shared_types::topics::{BALL_TORQUE, CATALOGUE, CHAIR_TRUTH, ROBOT_TRUTH};
use shared_types::{Health, Qos};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// The metric code reads config files relative to the working directory, like the runner.
fn at_root() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
}

fn cfg(p: &str) -> String {
    workspace_root().join(p).to_string_lossy().into_owned()
}

/// Runs a pipeline in lockstep through the orchestrator and evaluates its recording.
fn lockstep_run(pipeline: &str, domain: &str, duration_s: f64, out: &Scratch) -> Recording {
    let out_s = out.0.to_string_lossy().to_string();
    let dur = duration_s.to_string();
    let args = [
        "run",
        pipeline,
        "--lockstep",
        "--duration",
        &dur,
        "--quiet",
        "--domain",
        domain,
        "--out",
        &out_s,
    ];
    let t0 = Instant::now();
    let (status, stdout, stderr) = orchestrator(&args, Duration::from_secs(600));
    assert!(status.success(), "orchestrator failed: {stdout}\n{stderr}");
    println!(
        "{pipeline}: {duration_s} s simulated in {:.1} s wall",
        t0.elapsed().as_secs_f64()
    );
    let (rec, damage) = Recording::load(&out.0.join("record.jsonl")).expect("recording");
    assert!(damage.is_none(), "{damage:?}");
    rec
}

#[test]
fn balance_hold_keeps_lean_and_ball() {
    at_root();
    let d = TestDomain::new("hold");
    let out = Scratch::new("hold");
    // 20 s simulated keeps the debug suite short; the experiment runs the full 60 s.
    let rec = lockstep_run("config/pipelines/balance.toml", &d.name, 20.0, &out);
    let set = orchestrator::metrics::lookup("balance_hold").expect("metric set");
    let ev = (set.compute)(&rec, 20.0).expect("metrics");
    println!("balance-hold (20 s): {:?}", ev.metrics);
    let m = |k: &str| ev.metrics[k];
    assert!(
        rec.topic("truth/robot").len() >= 2000,
        "truth/robot at 100 Hz for 20 s"
    );
    assert!(
        m("max_lean_deg") <= 0.5,
        "CoM lean {} deg",
        m("max_lean_deg")
    );
    assert!(
        m("max_ball_drift_m") <= 0.05,
        "ball drift {} m",
        m("max_ball_drift_m")
    );
    assert!(m("max_torque_nm") > 0.0, "the balancer must be acting");
    // The wrench estimator ran and reports its delay: 49 ms of moving average plus the 1 ms
    // the arm state is older than the wrench's tick in lockstep.
    let delay = rec.series("chair/handle_wrench", "/filter_delay_s");
    assert!(
        delay.len() > 9000 && delay.iter().all(|(_, v)| (*v - 0.050).abs() < 1e-9),
        "{} wrench messages, {:?}",
        delay.len(),
        delay.first()
    );
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

#[test]
fn lean_step_tracks_and_chair_speed_matches_statics() {
    at_root();
    let d = TestDomain::new("lean");
    let out = Scratch::new("lean");
    let duration = 20.0;
    let rec = lockstep_run("config/pipelines/lean-step.toml", &d.name, duration, &out);
    let setup = orchestrator::metrics::robot::lean_step_setup(&rec).expect("set-up");
    let ev =
        orchestrator::metrics::robot::evaluate_lean_step(&rec, duration, &setup).expect("metrics");
    println!("lean-step ({duration} s): {:?}", ev.metrics);
    let m = |k: &str| ev.metrics[k];
    assert!(
        m("t90_lean_s").is_finite() && m("t90_lean_s") < 1.5,
        "t90 {} s",
        m("t90_lean_s")
    );
    assert!(
        m("overshoot_lean_pct") < 30.0,
        "overshoot {} %",
        m("overshoot_lean_pct")
    );
    assert!(
        m("lean_ss_error_deg").abs() < 0.2,
        "lean error {} deg",
        m("lean_ss_error_deg")
    );
    assert!(
        m("chair_speed_mps") > 0.5,
        "the chair must roll: {} m/s",
        m("chair_speed_mps")
    );
    assert!(
        m("chair_speed_error_pct").abs() <= 10.0,
        "chair {} vs predicted {} m/s",
        m("chair_speed_mps"),
        m("chair_speed_predicted_mps")
    );
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

fn probe_context(d: &TestDomain) -> Context {
    let args = RuntimeArgs {
        domain: Some(d.name.clone()),
        name: Some("probe".into()),
        realtime: true,
        ..Default::default()
    };
    Context::with_shutdown("probe", &args, ShutdownFlag::manual()).expect("probe context")
}

/// Starts sim, balancer, arm and wrench in real time with the shipped config files.
fn start_robot(d: &mut TestDomain) -> BTreeMap<&'static str, u32> {
    let (robot, chair, load) = (
        cfg("config/robot.toml"),
        cfg("config/chair.toml"),
        cfg("config/loads/empty.toml"),
    );
    let (truth_robot, truth_chair) = (
        cfg("config/truth/robot.toml"),
        cfg("config/truth/chair.toml"),
    );
    let mut pids = BTreeMap::new();
    pids.insert(
        "sim",
        d.spawn(
            "sim",
            &[
                "--realtime",
                "--config",
                &truth_robot,
                "--chair",
                &truth_chair,
                "--load",
                &load,
            ],
            &[],
        ),
    );
    pids.insert(
        "balancer",
        d.spawn("balancer", &["--realtime", "--config", &robot], &[]),
    );
    pids.insert(
        "arm",
        d.spawn("arm", &["--realtime", "--config", &robot], &[]),
    );
    pids.insert(
        "wrench",
        d.spawn(
            "wrench",
            &["--realtime", "--config", &robot, "--chair", &chair],
            &[],
        ),
    );
    pids
}

/// Max |CoM lean| [deg] over the truth samples received until `until`, and the last one.
fn watch_lean(
    sub: &runtime::Subscriber<shared_types::BallbotTruth>,
    until: Instant,
) -> (f64, f64, usize) {
    let (mut max, mut last, mut n) = (0.0f64, f64::NAN, 0);
    while Instant::now() < until {
        while let Ok(Some(s)) = sub.receive() {
            let l = s.payload().com_lean_rad;
            last = l[0].hypot(l[1]).to_degrees();
            max = max.max(last);
            n += 1;
        }
        let _ = sub.wait(Duration::from_millis(10));
    }
    (max, last, n)
}

#[test]
fn balancer_killed_and_restarted_by_hand_keeps_the_robot_up() {
    let mut d = TestDomain::new("kill");
    let ctx = probe_context(&d);
    let truth = ctx.subscriber(&ROBOT_TRUTH, 256).expect("truth subscriber");
    let torque = ctx
        .subscriber(&BALL_TORQUE, 256)
        .expect("torque subscriber");
    let pids = start_robot(&mut d);
    let t0 = Instant::now();
    let mut first = None;
    while first.is_none() && t0.elapsed() < Duration::from_secs(20) {
        while let Ok(Some(s)) = torque.receive() {
            first = Some(s.payload().header.generation);
        }
        let _ = torque.wait(Duration::from_millis(20));
    }
    assert_eq!(first, Some(0), "no torque from the balancer");
    let (max_before, _, n) = watch_lean(&truth, Instant::now() + Duration::from_secs(2));
    assert!(n > 100, "truth/robot at 100 Hz: {n} samples in 2 s");
    assert!(
        max_before < 1.0,
        "standing before the kill: {max_before} deg"
    );

    // No controller reads the truth: the only subscribers of every truth topic are this test's.
    let probe = runtime::discovery::Probe::new(&d.domain(), "truthcheck").expect("probe");
    let chair_truth = ctx
        .subscriber(&CHAIR_TRUTH, 4)
        .expect("chair truth subscriber");
    for spec in CATALOGUE.iter().filter(|s| s.truth) {
        let info = probe
            .topic(spec.name)
            .expect("discovery")
            .unwrap_or_else(|| panic!("{} does not exist", spec.name));
        let subs = info.subscribers.expect("subscriber list");
        assert!(
            !subs.is_empty(),
            "{}: the test's own subscriber must be listed",
            spec.name
        );
        for (p, _) in &subs {
            assert_eq!(
                p.node, "probe",
                "{} is read by '{}' (pid {}): no controller may read a truth topic",
                spec.name, p.node, p.pid
            );
        }
        for p in info.publishers.expect("publisher list") {
            assert_eq!(p.node, "sim", "{} published by {}", spec.name, p.node);
        }
    }
    drop(probe);

    // SIGKILL the balancer and start a new generation at once; then clean the dead node's
    // resources through the API (the new node's creation also cleans them: whichever comes
    // first; the cleanup is not on the restart's critical path, it takes about 0.1 s in debug).
    let t_kill = Instant::now();
    d.signal(pids["balancer"], libc::SIGKILL);
    d.wait(pids["balancer"], Duration::from_secs(5))
        .expect("killed balancer exits");
    let robot = cfg("config/robot.toml");
    let _bal2 = d.spawn(
        "balancer",
        &["--realtime", "--config", &robot, "--generation", "1"],
        &[],
    );
    let restart = t_kill.elapsed();
    d.domain().cleanup_dead_nodes().expect("cleanup");
    let cleaned_after = t_kill.elapsed();
    let dead: Vec<_> = runtime::discovery::Probe::new(&d.domain(), "deadcheck")
        .expect("probe")
        .nodes()
        .expect("nodes")
        .into_iter()
        .filter(|p| !p.alive)
        .collect();
    println!(
        "balancer restarted {:.1} ms after the kill; dead node cleaned {:.1} ms after it",
        restart.as_secs_f64() * 1e3,
        cleaned_after.as_secs_f64() * 1e3
    );
    assert!(
        restart < Duration::from_millis(50),
        "restart took {restart:?}"
    );
    assert!(
        dead.is_empty(),
        "dead nodes left after the cleanup: {dead:?}"
    );

    // Watch the lean through the gap and the recovery; find when generation 1 took over.
    let mut gap = None;
    let mut max_lean = 0.0f64;
    let mut last_lean = f64::NAN;
    let end = Instant::now() + Duration::from_secs(4);
    while Instant::now() < end {
        while let Ok(Some(s)) = torque.receive() {
            if s.payload().header.generation == 1 && gap.is_none() {
                gap = Some(t_kill.elapsed());
            }
        }
        let (m, l, _) = watch_lean(&truth, Instant::now() + Duration::from_millis(20));
        max_lean = max_lean.max(m);
        if l.is_finite() {
            last_lean = l;
        }
    }
    let gap = gap.expect("no torque from the restarted balancer");
    println!(
        "torque gap after the kill {:.1} ms; max CoM lean {max_lean:.3} deg; {last_lean:.3} deg at the end",
        gap.as_secs_f64() * 1e3
    );
    assert!(max_lean < 10.0, "the robot fell: {max_lean} deg");
    assert!(last_lean < 1.0, "not back upright: {last_lean} deg");
    drop((truth, torque, chair_truth));
    drop(ctx);
    d.shutdown();
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

/// utime + stime of a process [clock ticks].
fn cpu_ticks(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("proc stat");
    // Fields after the ")" of the command name: state is field 3, utime 14, stime 15.
    let rest = &s[s.rfind(')').expect("comm") + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap()
}

#[test]
fn realtime_latency_and_cpu() {
    let mut d = TestDomain::new("rt");
    let ctx = probe_context(&d);
    let health = ctx
        .subscriber_named::<Health>("health/sim", &Qos::CONTROL, 16)
        .expect("health subscriber");
    let pids = start_robot(&mut d);
    // Warm up, then measure the CPU time of each service over a window of wall time.
    let warm = Instant::now();
    let mut latest: Option<Health> = None;
    while warm.elapsed() < Duration::from_secs(3) {
        while let Ok(Some(s)) = health.receive() {
            latest = Some(*s.payload());
        }
        let _ = health.wait(Duration::from_millis(50));
    }
    let window = Duration::from_secs(5);
    let before: BTreeMap<_, _> = pids.iter().map(|(n, p)| (*n, cpu_ticks(*p))).collect();
    let t = Instant::now();
    while t.elapsed() < window {
        while let Ok(Some(s)) = health.receive() {
            latest = Some(*s.payload());
        }
        let _ = health.wait(Duration::from_millis(50));
    }
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let wall = t.elapsed().as_secs_f64();
    let mut total = 0.0;
    for (n, p) in &pids {
        let pct = (cpu_ticks(*p) - before[n]) as f64 / hz / wall * 100.0;
        total += pct;
        println!("cpu {n}: {pct:.1} % of one core");
    }
    println!("cpu total: {total:.1} % of one core");
    let h = latest.expect("health/sim");
    println!(
        "sensor-to-torque latency: p50 {:.1} us, p99 {:.1} us over {} samples; sim rate {:.1} Hz, {} overruns",
        h.latency_p50_ns as f64 * 1e-3,
        h.latency_p99_ns as f64 * 1e-3,
        h.latency_count,
        h.rate_hz,
        h.overruns
    );
    assert!(
        h.latency_count > 1000,
        "latency samples: {}",
        h.latency_count
    );
    assert!(h.latency_p50_ns > 0 && h.latency_p50_ns <= h.latency_p99_ns);
    // The figures themselves are measured and reported (release, quiet machine), not asserted:
    // timing bounds in tests fail on a loaded machine without telling anything.
    drop(health);
    drop(ctx);
    d.shutdown();
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}
