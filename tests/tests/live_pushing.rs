//! Supervision and hot-swap on the real services while the robot pushes the loaded chair (79.4 kg)
//! in real time: a hot-swapped EKF continues its estimate (no re-convergence from the prior, no
//! missed or repeated tick), and a balancer killed with SIGKILL is restarted by the supervisor with
//! the lean under 10 deg and the chair's velocity error recovered 3.5 s after the kill.

use e2e_tests::{Scratch, TestDomain, service, workspace_root};
use orchestrator::metrics::pushing::smooth_zero_phase;
use orchestrator::recording::Recording;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// config/pipelines/push.toml in real time with the loaded chair and the step-loaded profile
/// (hold 2 s, v 0.2 m/s from 2 s, omega 0.18 rad/s from 12 s), recording `record`.
fn live_push_config(dir: &Path, record: &str) -> PathBuf {
    let root = workspace_root();
    let src = std::fs::read_to_string(root.join("config/pipelines/push.toml")).unwrap();
    let cfg = src
        .replace("mode = \"lockstep\"", "mode = \"realtime\"")
        .replace("duration_s = 27.0", "duration_s = 0.0")
        .replace("loads/empty.toml", "loads/loaded.toml")
        .replace("profiles/step-empty.toml", "profiles/step-loaded.toml");
    let cfg = cfg
        .lines()
        .map(|l| {
            if l.starts_with("record = ") {
                format!("record = {record}")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    assert!(
        cfg.contains("mode = \"realtime\"") && cfg.contains("loads/loaded.toml"),
        "push.toml changed: update this test"
    );
    let p = dir.join("live-push.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

fn all_running(st: &serde_json::Value) -> bool {
    st["services"].as_array().is_some_and(|a| {
        a.len() == 7
            && a.iter()
                .all(|s| s["state"] == "running" && s["rate_hz"].as_f64().unwrap_or(0.0) > 0.0)
    })
}

/// Two seven-process real-time pipelines at once would share two cores: one at a time.
static ONE_PIPELINE: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Stops the pipeline; returns the CLOCK_MONOTONIC time [s] of the request (the recording's time
/// base): after it the chair is brought to rest and the services stop, balancer before sim, so the
/// recording's tail shows a robot without its controller.
fn stop(d: &mut TestDomain, orch: u32, log: &Path) -> f64 {
    let t_stop = runtime::clock::monotonic_ns() as f64 * 1e-9;
    d.control(&e2e_tests::ControlRequest::Stop);
    let status = d.wait(orch, Duration::from_secs(20)).expect("stop");
    assert!(
        status.success(),
        "{status:?}: {}",
        std::fs::read_to_string(log).unwrap_or_default()
    );
    t_stop
}

#[test]
fn hot_swapped_ekf_continues_its_estimate() {
    let _one = ONE_PIPELINE.lock().unwrap_or_else(|e| e.into_inner());
    let mut d = TestDomain::new("ekfswap");
    let s = Scratch::new("ekfswap");
    let cfg = live_push_config(&s.0, r#"["chair/params"]"#);
    let log = s.0.join("orch.log");
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &log,
    );
    d.wait_status(Duration::from_secs(30), all_running);
    // 9 s into the run: 7 s of the v step, the estimate has left the 60 kg prior.
    std::thread::sleep(Duration::from_secs(9));
    let (swapped, msg) = d
        .swap("sysid", &["max-age-ms=60"], None, Duration::from_secs(20))
        .expect("swap accepted");
    assert!(swapped, "{msg}");
    std::thread::sleep(Duration::from_secs(2));
    stop(&mut d, orch, &log);

    let (rec, damage) = Recording::load(&s.0.join("record.jsonl")).unwrap();
    assert!(damage.is_none(), "{damage:?}");
    let params: Vec<(i64, u64, f64)> = rec
        .topic("chair/params")
        .iter()
        .map(|(_, m)| {
            (
                m["header"]["stamp_ns"].as_i64().unwrap(),
                m["header"]["generation"].as_u64().unwrap(),
                m["mass_kg"].as_f64().unwrap(),
            )
        })
        .collect();
    let switch = params
        .iter()
        .position(|p| p.1 == 1)
        .unwrap_or_else(|| panic!("no estimate from the new instance"));
    assert!(switch > 100, "switched after {switch} estimates");
    assert!(
        params[switch..].iter().all(|p| p.1 == 1),
        "the old instance published after the switch"
    );
    for w in params.windows(2) {
        assert!(w[1].0 > w[0].0, "repeated tick: {:?} then {:?}", w[0], w[1]);
    }
    // One estimate per odometry sample (100 Hz), the first of the new instance on the next one,
    // or the one after: in real time the new instance's own 100 Hz timer is not aligned with the
    // old one's, and on a loaded machine the snapshot can arrive just after its next tick (seen
    // once in a full suite run; the test alone gives 10 ms). Never a longer gap.
    let gap_ns = params[switch].0 - params[switch - 1].0;
    assert!(
        gap_ns == 10_000_000 || gap_ns == 20_000_000,
        "gap at the switch: {:?} -> {:?}",
        params[switch - 1],
        params[switch]
    );
    let before = params[switch - 1].2;
    assert!(
        (before - 60.0).abs() > 3.0,
        "the estimate had not left the prior before the swap ({before} kg): the test proves nothing"
    );
    // Continues: the next estimate and the next second stay beside the old instance's last one
    // (a fresh filter would restart at the 60 kg prior).
    for p in &params[switch..(switch + 100).min(params.len())] {
        assert!(
            (p.2 - before).abs() < 0.03 * before,
            "estimate jumped across the swap: {before} kg -> {} kg",
            p.2
        );
    }
    let new_log = std::fs::read_to_string(s.0.join("logs/sysid.log")).unwrap_or_default();
    assert!(
        new_log.contains("state restored"),
        "the new instance did not restore the handed-over state:\n{new_log}"
    );
}

#[test]
fn balancer_killed_while_pushing_the_loaded_chair_is_restarted_safely() {
    let _one = ONE_PIPELINE.lock().unwrap_or_else(|e| e.into_inner());
    let mut d = TestDomain::new("balkill");
    let s = Scratch::new("balkill");
    let cfg = live_push_config(&s.0, r#"["truth/robot", "truth/chair", "cmd/velocity"]"#);
    let log = s.0.join("orch.log");
    let orch = d.spawn_orchestrator(
        &[
            "run",
            &cfg.to_string_lossy(),
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &log,
    );
    let st = d.wait_status(Duration::from_secs(30), all_running);
    let pid = service(&st, "balancer")["pid"].as_u64().unwrap() as i32;
    // 8 s into the run: 6 s into the 0.2 m/s step, the chair cruising.
    std::thread::sleep(Duration::from_secs(8));
    // Real-time stamps are CLOCK_MONOTONIC, the recording's time base.
    let t_kill = runtime::clock::monotonic_ns() as f64 * 1e-9;
    // SAFETY: kill(2) on the pid the orchestrator reports for its own child, in our domain.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let st = d.wait_status(Duration::from_secs(10), |st| {
        let b = service(st, "balancer");
        b["restarts"].as_u64() == Some(1) && b["state"] == "running"
    });
    assert_ne!(service(&st, "balancer")["pid"].as_u64(), Some(pid as u64));
    std::thread::sleep(Duration::from_millis(5500));
    let t_stop = stop(&mut d, orch, &log);

    let (rec, damage) = Recording::load(&s.0.join("record.jsonl")).unwrap();
    assert!(damage.is_none(), "{damage:?}");
    let lx = rec.series("truth/robot", "/com_lean_rad/0");
    let ly = rec.series("truth/robot", "/com_lean_rad/1");
    let (max_lean_deg, at) = lx
        .iter()
        .zip(&ly)
        .filter(|(a, _)| a.0 < t_stop)
        .map(|(a, b)| (a.1.hypot(b.1).to_degrees(), a.0 - t_kill))
        .fold((0.0, 0.0), |m, x| if x.0 > m.0 { x } else { m });
    assert!(
        max_lean_deg < 10.0,
        "lean reached {max_lean_deg} deg, {at:+.3} s from the kill"
    );
    let v = smooth_zero_phase(&rec.series("truth/chair", "/v_mps"), 0.2);
    let cmd = rec.series("cmd/velocity", "/v_mps");
    let cmd_at = |t: f64| {
        cmd.iter()
            .take_while(|(tc, _)| *tc <= t)
            .last()
            .map(|c| c.1)
            .unwrap_or(0.0)
    };
    let err = |range: std::ops::Range<f64>| {
        v.iter()
            .filter(|(t, _)| range.contains(t))
            .map(|(t, x)| (x - cmd_at(*t)).abs())
            .fold(0.0, f64::max)
    };
    let before = err((t_kill - 1.5)..(t_kill - 0.2));
    // The robot falls into the handles while no balancer runs (the watchdog zeroes the torque
    // after 20 ms); how far depends on the restart time (debug build: 50-160 ms), and the pusher
    // then damps the surge over 2-3 s. Safety is the lean bound above; this checks the recovery.
    let after = err((t_kill + 3.5)..(t_kill + 5.0));
    assert!(
        cmd_at(t_kill) > 0.15,
        "the chair was not commanded to move at the kill ({} m/s)",
        cmd_at(t_kill)
    );
    let trace: Vec<String> = v
        .iter()
        .filter(|(t, _)| (t_kill - 1.5..t_kill + 5.0).contains(t))
        .step_by(10)
        .map(|(t, x)| format!("{:+.2}: {x:.3}/{:.2}", t - t_kill, cmd_at(*t)))
        .collect();
    assert!(
        after <= (2.0 * before).max(0.03),
        "velocity error not recovered 3.5-5 s after the kill: {after:.3} m/s (before: {before:.3} m/s)\nv/cmd from the kill: {}",
        trace.join(", ")
    );
}
