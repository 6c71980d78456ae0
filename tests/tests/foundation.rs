//! Foundation: lockstep determinism, clean shutdown on SIGTERM, restart after SIGKILL, a dead
//! lockstep participant does not freeze the run, config errors, no leftovers.

use e2e_tests::{Scratch, TestDomain, orchestrator};
use runtime::Context;
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use shared_types::topics::BALL_TORQUE;
use std::time::{Duration, Instant};

fn run_lockstep(domain: &str, out: &std::path::Path, extra: &[&str]) -> String {
    let out_s = out.to_string_lossy().to_string();
    let mut args = vec![
        "run",
        "config/stub.toml",
        "--lockstep",
        "--duration",
        "3",
        "--quiet",
        "--domain",
        domain,
        "--out",
        &out_s,
    ];
    args.extend_from_slice(extra);
    let (status, stdout, stderr) = orchestrator(&args, Duration::from_secs(120));
    assert!(status.success(), "orchestrator failed: {stdout}\n{stderr}");
    std::fs::read_to_string(out.join("record.jsonl")).expect("recording")
}

#[test]
fn lockstep_runs_are_byte_identical() {
    let d = TestDomain::new("det");
    let a = Scratch::new("det-a");
    let b = Scratch::new("det-b");
    let ra = run_lockstep(&d.name, &a.0, &[]);
    let rb = run_lockstep(&d.name, &b.0, &[]);
    // 3 s at 1 kHz state (ticks 0..=3000) and 500 Hz torque.
    let states = ra
        .lines()
        .filter(|l| l.contains("\"topic\":\"robot/state\""))
        .count();
    let torques = ra
        .lines()
        .filter(|l| l.contains("\"topic\":\"robot/ball_torque\""))
        .count();
    assert_eq!(states, 3001, "every state recorded");
    assert_eq!(torques, 1501, "every torque recorded");
    assert!(ra == rb, "two lockstep runs with the same seed differ");
    // A different seed changes the noise, so the comparison above can fail.
    let c = Scratch::new("det-c");
    let rc = run_lockstep(&d.name, &c.0, &["--seed", "7"]);
    assert_ne!(ra, rc, "the seed must change the recorded outputs");
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

/// Waits until `count` torques with generation `gen` arrived on a subscriber of the test.
fn wait_for_torque(
    ctx: &Context,
    sub: &runtime::Subscriber<shared_types::BallTorque>,
    generation: u32,
    timeout: Duration,
) -> bool {
    let _ = ctx;
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        while let Ok(Some(s)) = sub.receive() {
            if s.payload().header.generation == generation {
                return true;
            }
        }
        let _ = sub.wait(Duration::from_millis(20));
    }
    false
}

fn test_context(d: &TestDomain) -> Context {
    let args = RuntimeArgs {
        domain: Some(d.name.clone()),
        name: Some("probe".into()),
        ..Default::default()
    };
    Context::with_shutdown("probe", &args, ShutdownFlag::manual()).expect("test context")
}

#[test]
fn sigterm_exits_cleanly_and_sigkill_restart_reconnects() {
    let mut d = TestDomain::new("sig");
    let plant = d.spawn("stub-plant", &[], &[]);
    let ctl = d.spawn("stub-controller", &[], &[]);
    let ctx = test_context(&d);
    let sub = ctx.subscriber(&BALL_TORQUE, 16).expect("subscriber");
    assert!(
        wait_for_torque(&ctx, &sub, 0, Duration::from_secs(10)),
        "no torque from generation 0"
    );

    // SIGKILL: the resources stay behind until cleaned through the API; a new instance
    // publishes on the same topic and the existing subscriber receives it.
    d.signal(ctl, libc::SIGKILL);
    let s = d
        .wait(ctl, Duration::from_secs(5))
        .expect("killed controller exits");
    assert!(!s.success());
    let cleaned = d.domain().cleanup_dead_nodes().expect("cleanup");
    assert!(cleaned >= 1, "the killed node was not found dead");
    let ctl2 = d.spawn("stub-controller", &["--generation", "1"], &[]);
    assert!(
        wait_for_torque(&ctx, &sub, 1, Duration::from_secs(10)),
        "existing subscriber got nothing from the new instance"
    );

    // SIGTERM: finish the cycle, release everything, exit 0.
    d.signal(ctl2, libc::SIGTERM);
    let s = d
        .wait(ctl2, Duration::from_secs(5))
        .expect("controller stops on SIGTERM");
    assert!(s.success(), "SIGTERM exit status {s:?}");
    d.signal(plant, libc::SIGTERM);
    let s = d
        .wait(plant, Duration::from_secs(5))
        .expect("plant stops on SIGTERM");
    assert!(s.success(), "SIGTERM exit status {s:?}");
    drop(sub);
    drop(ctx);
    d.shutdown();
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

#[test]
fn dead_lockstep_participant_does_not_freeze_the_run() {
    let mut d = TestDomain::new("dead");
    let t0 = Instant::now();
    // The plant is the clock master and waits for "stub-controller", which never comes.
    let plant = d.spawn(
        "stub-plant",
        &["--lockstep"],
        &[
            ("BALLBOT_LOCKSTEP_MASTER", "1"),
            ("BALLBOT_LOCKSTEP_PARTICIPANTS", "stub-controller"),
            ("BALLBOT_LOCKSTEP_JOIN_TIMEOUT_MS", "300"),
            ("BALLBOT_LOCKSTEP_TIMEOUT_MS", "200"),
            ("BALLBOT_DURATION_S", "2"),
        ],
    );
    // A participant that joins and then dies mid-run.
    let ctl = d.spawn("stub-controller", &["--lockstep"], &[]);
    std::thread::sleep(Duration::from_millis(300));
    d.signal(ctl, libc::SIGKILL);
    let s = d
        .wait(plant, Duration::from_secs(30))
        .expect("the master finished despite the dead participant");
    assert!(s.success(), "master exit {s:?}");
    assert!(t0.elapsed() < Duration::from_secs(30));
    d.shutdown();
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

#[test]
fn config_errors_name_file_line_and_key() {
    let s = Scratch::new("cfg");
    let bad = std::fs::read_to_string(e2e_tests::workspace_root().join("config/stub.toml"))
        .unwrap()
        .replace("rate_hz = 500.0", "rate_hz = 333.0");
    let p = s.0.join("bad.toml");
    std::fs::write(&p, bad).unwrap();
    let (status, _out, err) = orchestrator(&["run", &p.to_string_lossy()], Duration::from_secs(20));
    assert_eq!(status.code(), Some(2));
    assert!(
        err.contains("bad.toml:") && err.contains("services.stub-controller.rate_hz"),
        "{err}"
    );
    let (status, _out, err) = orchestrator(
        &["run", "config/does-not-exist.toml"],
        Duration::from_secs(20),
    );
    assert_eq!(status.code(), Some(2));
    assert!(
        err.contains("does-not-exist.toml") && err.contains("cannot read"),
        "{err}"
    );
}

/// `run --overlay`: the overlay's flags reach the services of the run (the sim resolves the
/// multibody arms), and a broken overlay file is refused with its name before anything starts.
#[test]
fn a_run_takes_an_overlay_and_refuses_a_broken_one() {
    let d = TestDomain::new("overlay");
    let s = Scratch::new("overlay");
    let out = s.0.join("out");
    let (status, stdout, stderr) = orchestrator(
        &[
            "run",
            "config/pipelines/balance.toml",
            "--lockstep",
            "--duration",
            "0.5",
            "--quiet",
            "--overlay",
            "config/overlays/multibody-arms.toml",
            "--domain",
            &d.name,
            "--out",
            &out.to_string_lossy(),
        ],
        Duration::from_secs(120),
    );
    assert!(status.success(), "{stdout}\n{stderr}");
    let sim: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("settings/sim.json")).expect("sim settings"),
    )
    .unwrap();
    assert_eq!(sim["plant"]["arms"]["model"], "multibody", "{sim}");
    let arm_log = std::fs::read_to_string(out.join("logs/arm.log")).unwrap_or_default();
    assert!(
        arm_log.lines().next().unwrap_or("").contains("--law joint"),
        "{arm_log}"
    );
    let bad = s.0.join("bad-overlay.toml");
    std::fs::write(
        &bad,
        "description = \"x\"\n[services.sim]\nextra_argz = [\"--x\"]\n",
    )
    .unwrap();
    let (status, _out, err) = orchestrator(
        &[
            "run",
            "config/pipelines/balance.toml",
            "--overlay",
            &bad.to_string_lossy(),
            "--domain",
            &d.name,
        ],
        Duration::from_secs(20),
    );
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(
        err.contains("bad-overlay.toml") && err.contains("extra_argz"),
        "{err}"
    );
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

#[test]
fn second_pipeline_on_a_busy_domain_is_refused() {
    let mut d = TestDomain::new("busy");
    let _plant = d.spawn("stub-plant", &[], &[]);
    // Until the plant's iceoryx2 node is registered (a fixed sleep lost the race on a loaded
    // machine and the orchestrator found the domain free).
    let t0 = std::time::Instant::now();
    while !d
        .leftovers()
        .iter()
        .any(|p| p.to_string_lossy().contains("/nodes/"))
        && t0.elapsed() < Duration::from_secs(10)
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(100));
    let (status, _out, err) = orchestrator(
        &[
            "run",
            "config/stub.toml",
            "--duration",
            "1",
            "--domain",
            &d.name,
        ],
        Duration::from_secs(20),
    );
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("already in use"), "{err}");
}
