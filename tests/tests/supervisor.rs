//! Supervision and hot-swap with real processes: crash restart, hang detection, crash loops past
//! the restart intensity (critical and not), swap with state handover and no missed tick, swap
//! rollback, SIGTERM shutdown, two orchestrators on one domain.

use e2e_tests::{Scratch, TestDomain, service, stub_config};
use std::time::{Duration, Instant};

fn pid_of(status: &serde_json::Value, name: &str) -> u64 {
    service(status, name)["pid"].as_u64().unwrap_or(0)
}

fn running(st: &serde_json::Value) -> bool {
    st["services"].as_array().is_some_and(|a| {
        a.iter()
            .all(|s| s["state"] == "running" && s["rate_hz"].as_f64().unwrap_or(0.0) > 0.0)
    })
}

#[test]
fn crash_is_restarted_and_hang_is_detected() {
    let mut d = TestDomain::new("crash");
    let s = Scratch::new("crash");
    let cfg = stub_config(&s.0, "health_deadline_ms = 400", false);
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &s.0.join("orch.log"),
    );
    let st = d.wait_status(Duration::from_secs(20), running);
    let pid = pid_of(&st, "stub-controller");

    // Crash: SIGKILL is noticed at once and the service comes back with a new generation.
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    let st = d.wait_status(Duration::from_secs(10), |st| {
        let c = service(st, "stub-controller");
        c["restarts"] == 1 && c["state"] == "running" && c["pid"].as_u64().is_some_and(|p| p != pid)
    });
    assert_eq!(service(&st, "stub-controller")["generation"], 1);

    // Hang: a stopped process publishes no health; past the deadline it is killed and restarted.
    let pid = pid_of(&st, "stub-controller");
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    let t0 = Instant::now();
    d.wait_status(Duration::from_secs(10), |st| {
        let c = service(st, "stub-controller");
        c["restarts"] == 2 && c["pid"].as_u64().is_some_and(|p| p != pid) && c["state"] == "running"
    });
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "hang detection took {:?}",
        t0.elapsed()
    );
    let log = std::fs::read_to_string(s.0.join("orch.log")).unwrap_or_default();
    assert!(log.contains("missed its health deadline"), "{log}");

    d.signal(orch, libc::SIGTERM);
    let status = d
        .wait(orch, Duration::from_secs(15))
        .expect("orchestrator stops on SIGTERM");
    assert!(status.success() || status.code() == Some(1), "{status:?}");
}

#[test]
fn critical_crash_loop_stops_the_pipeline_safely() {
    let mut d = TestDomain::new("critloop");
    let s = Scratch::new("critloop");
    let cfg = stub_config(
        &s.0,
        "args = [\"--crash-after-ms\", \"150\"]\nmax_restarts = 2\nrestart_window_s = 30.0\ncritical = true",
        false,
    );
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &s.0.join("orch.log"),
    );
    let status = d
        .wait(orch, Duration::from_secs(30))
        .expect("the orchestrator gives up on its own");
    assert_eq!(status.code(), Some(3), "exit status {status:?}");
    let log = std::fs::read_to_string(s.0.join("orch.log")).unwrap();
    assert!(
        log.contains("exceeded its restart intensity") && log.contains("safe stop"),
        "{log}"
    );
    d.shutdown();
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

#[test]
fn non_critical_crash_loop_is_marked_failed_and_the_rest_runs_on() {
    let mut d = TestDomain::new("softloop");
    let s = Scratch::new("softloop");
    let cfg = stub_config(
        &s.0,
        "args = [\"--crash-after-ms\", \"150\"]\nmax_restarts = 2\nrestart_window_s = 30.0\ncritical = false",
        false,
    );
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &s.0.join("orch.log"),
    );
    let st = d.wait_status(Duration::from_secs(30), |st| {
        service(st, "stub-controller")["state"] == "failed"
    });
    assert!(
        service(&st, "stub-controller")["failure"]
            .as_str()
            .unwrap()
            .contains("restart intensity")
    );
    // The plant keeps running.
    std::thread::sleep(Duration::from_millis(300));
    let st = d.wait_status(Duration::from_secs(5), |st| {
        service(st, "stub-plant")["state"] == "running"
    });
    assert!(service(&st, "stub-plant")["rate_hz"].as_f64().unwrap() > 100.0);
    d.control(&e2e_tests::ControlRequest::Stop);
    let status = d.wait(orch, Duration::from_secs(15)).expect("stop");
    assert_eq!(
        status.code(),
        Some(1),
        "a failed service makes the run fail: {status:?}"
    );
}

/// Torque records of the recording: (stamp, generation, cycles carried in yaw_torque_nm).
fn torques(rec: &str) -> Vec<(i64, u64, f64)> {
    rec.lines()
        .filter(|l| l.contains("\"topic\":\"robot/ball_torque\""))
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let m = &v["msg"];
            (
                m["header"]["stamp_ns"].as_i64().unwrap(),
                m["header"]["generation"].as_u64().unwrap(),
                m["yaw_torque_nm"].as_f64().unwrap(),
            )
        })
        .collect()
}

#[test]
fn swap_hands_over_state_without_a_missed_or_duplicated_tick() {
    let mut d = TestDomain::new("swap");
    let s = Scratch::new("swap");
    // A periodic 100 Hz controller: its ticks are on a fixed 10 ms grid, so a gap is visible.
    let cfg = stub_config(
        &s.0,
        "args = [\"--periodic\", \"--rate-hz\", \"100\"]",
        true,
    );
    let cfg_s = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("rate_hz = 500.0", "rate_hz = 100.0");
    std::fs::write(&cfg, cfg_s).unwrap();
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &s.0.join("orch.log"),
    );
    d.wait_status(Duration::from_secs(20), running);
    std::thread::sleep(Duration::from_millis(500));
    let (swapped, msg) = d
        .swap(
            "stub-controller",
            &["ki=0.5"],
            None,
            Duration::from_secs(20),
        )
        .expect("swap accepted");
    assert!(swapped, "{msg}");
    std::thread::sleep(Duration::from_millis(500));
    d.control(&e2e_tests::ControlRequest::Stop);
    let status = d.wait(orch, Duration::from_secs(15)).expect("stop");
    assert!(
        status.success(),
        "{status:?}: {}",
        std::fs::read_to_string(s.0.join("orch.log")).unwrap_or_default()
    );
    let t = torques(&std::fs::read_to_string(s.0.join("record.jsonl")).unwrap());
    let gens: Vec<u64> = t.iter().map(|x| x.1).collect();
    assert!(
        gens.contains(&0) && gens.contains(&1),
        "both generations published: {:?}",
        &gens[..gens.len().min(5)]
    );
    // No tick published twice, by either instance.
    for w in t.windows(2) {
        assert!(
            w[1].0 > w[0].0,
            "duplicate or reordered tick: {:?} then {:?}",
            w[0],
            w[1]
        );
    }
    // At the switch: the new instance publishes exactly the tick after the old one's last.
    // (Elsewhere a loaded machine may make a real-time loop miss a tick; that is an overrun,
    // counted on the health topic, not a swap gap.)
    let switch = t.iter().position(|x| x.1 == 1).unwrap();
    assert_eq!(
        t[switch].0 - t[switch - 1].0,
        10_000_000,
        "gap at the switch: {:?} -> {:?}",
        t[switch - 1],
        t[switch]
    );
    assert!(
        t[switch..].iter().all(|x| x.1 == 1),
        "the old instance published after the switch"
    );
    assert_eq!(
        t[switch].2,
        t[switch - 1].2 + 1.0,
        "state not handed over: {:?} -> {:?}",
        t[switch - 1],
        t[switch]
    );
}

#[test]
fn swap_rollbacks_keep_the_old_instance() {
    let mut d = TestDomain::new("rollback");
    let s = Scratch::new("rollback");
    let cfg = stub_config(&s.0, "", false);
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &s.0.join("orch.log"),
    );
    let st = d.wait_status(Duration::from_secs(20), running);
    let pid = pid_of(&st, "stub-controller");
    let swap = |set: &str, bin: Option<&str>| {
        d.swap("stub-controller", &[set], bin, Duration::from_secs(30))
    };
    // Bad binary: refused before anything starts.
    let why = swap("kp=200", Some("/nonexistent/stub-controller")).unwrap_err();
    assert!(why.contains("does not exist"), "{why}");
    // Mismatching topic type: the replacement cannot open its ports.
    let (swapped, msg) = swap("wrong-type=true", None).expect("swap accepted");
    assert!(!swapped, "{msg}");
    assert!(msg.contains("rolled back"), "{msg}");
    assert!(
        msg.contains("does not match"),
        "the reason names the type mismatch: {msg}"
    );
    // Crash during warm-up.
    let (swapped, msg) = swap("crash-after-ms=100", None).expect("swap accepted");
    assert!(!swapped, "{msg}");
    assert!(msg.contains("warm-up") || msg.contains("start-up"), "{msg}");
    // The old instance ran through all of it.
    let st = d.wait_status(Duration::from_secs(5), running);
    assert_eq!(pid_of(&st, "stub-controller"), pid);
    assert_eq!(service(&st, "stub-controller")["generation"], 0);
    d.signal(orch, libc::SIGTERM);
    assert!(
        d.wait(orch, Duration::from_secs(15))
            .expect("stop")
            .success()
    );
}

#[test]
fn sigterm_stops_everything_and_a_second_orchestrator_is_refused() {
    let mut d = TestDomain::new("term");
    let s = Scratch::new("term");
    let cfg = stub_config(&s.0, "", false);
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &s.0.join("orch.log"),
    );
    let st = d.wait_status(Duration::from_secs(20), running);
    let pids: Vec<u64> = st["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["pid"].as_u64().unwrap())
        .collect();
    // A second orchestrator on the same domain refuses with a clear message.
    let (status, _o, err) = e2e_tests::orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--domain",
            &d.name,
            "--duration",
            "1",
        ],
        Duration::from_secs(20),
    );
    assert_eq!(status.code(), Some(2));
    assert!(err.contains("already in use"), "{err}");
    d.signal(orch, libc::SIGTERM);
    let status = d
        .wait(orch, Duration::from_secs(15))
        .expect("orchestrator stops on SIGTERM");
    assert!(status.success(), "{status:?}");
    for p in pids {
        // Reaped children no longer exist.
        assert!(
            !std::path::Path::new(&format!("/proc/{p}")).exists(),
            "service pid {p} still exists"
        );
    }
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}
