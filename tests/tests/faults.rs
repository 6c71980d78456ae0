//! Faults as the robot lives them (issue 15): the world outlives the simulator's process.

use e2e_tests::{Scratch, TestDomain, service};
use std::time::{Duration, Instant};

/// (stamp [s], generation, chair x [m], chair y [m]) of every truth/chair message.
fn chair_track(rec: &str) -> Vec<(f64, u64, f64, f64)> {
    rec.lines()
        .filter(|l| l.contains("\"topic\":\"truth/chair\""))
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).ok()?;
            let m = &v["msg"];
            Some((
                v["t"].as_f64()?,
                m["header"]["generation"].as_u64()?,
                m["pose"][0].as_f64()?,
                m["pose"][1].as_f64()?,
            ))
        })
        .collect()
}

#[test]
fn a_killed_simulator_resumes_the_world_where_it_was() {
    let mut d = TestDomain::new("simkill");
    let s = Scratch::new("simkill");
    let orch = d.spawn_orchestrator(
        &[
            "run",
            "config/pipelines/push.toml",
            "--realtime",
            "--duration",
            "16",
            "--quiet",
            "--out",
            &s.0.to_string_lossy(),
        ],
        &s.0.join("orch.log"),
    );
    let st = d.wait_status(Duration::from_secs(30), |st| {
        st["services"]
            .as_array()
            .is_some_and(|a| a.len() >= 7 && a.iter().all(|s| s["state"] == "running"))
    });
    let sim_pid = service(&st, "sim")["pid"].as_u64().unwrap_or(0);
    assert!(sim_pid > 0, "{st}");
    // The step-empty profile drives the chair forward from 2 s: kill the sim while it rolls.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(8) {
        std::thread::sleep(Duration::from_millis(100));
    }
    unsafe { libc::kill(sim_pid as i32, libc::SIGKILL) };
    d.wait_status(Duration::from_secs(10), |st| {
        let c = service(st, "sim");
        c["restarts"] == 1 && c["state"] == "running"
    });
    let status = d.wait(orch, Duration::from_secs(60));
    let log = std::fs::read_to_string(s.0.join("orch.log")).unwrap_or_default();
    assert!(status.is_some_and(|s| s.success()), "orchestrator:\n{log}");
    let sim_log = std::fs::read_to_string(s.0.join("logs/sim.log")).unwrap_or_default();
    assert!(
        sim_log.contains("resumed the world from the checkpoint"),
        "sim log:\n{sim_log}"
    );

    let rec = std::fs::read_to_string(s.0.join("record.jsonl")).expect("recording");
    let track = chair_track(&rec);
    let before: Vec<_> = track.iter().filter(|p| p.1 == 0).collect();
    let after: Vec<_> = track.iter().filter(|p| p.1 == 1).collect();
    assert!(
        !before.is_empty() && !after.is_empty(),
        "{} samples",
        track.len()
    );
    let (last, first) = (before.last().unwrap(), after.first().unwrap());
    // The chair rolled away from the origin before the kill ...
    assert!(
        last.2.hypot(last.3) > 0.3,
        "chair at {:?} at the kill",
        last
    );
    // ... and the new simulator's world starts where the old one ended: no teleport (the chair
    // moves at most 0.2 m/s for the outage, well under 0.1 m).
    let jump = (first.2 - last.2).hypot(first.3 - last.3);
    assert!(
        jump < 0.1,
        "the chair jumped {jump:.3} m across the restart: {last:?} -> {first:?}"
    );
    // The checkpoint is gone with the pipeline.
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}
