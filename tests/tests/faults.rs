//! Faults as the robot lives them (issue 15): the world outlives the simulator's process.

use e2e_tests::{Scratch, TestDomain, service};
use orchestrator::recording::Recording;
use std::time::{Duration, Instant};

/// (stamp [s], generation, chair x [m], chair y [m]) of every truth/chair message.
fn chair_track(rec: &Recording) -> Vec<(f64, u64, f64, f64)> {
    rec.topic("truth/chair")
        .iter()
        .filter_map(|(t, m)| {
            Some((
                *t,
                m["header"]["generation"].as_u64()?,
                m["pose"][0].as_f64()?,
                m["pose"][1].as_f64()?,
            ))
        })
        .collect()
}

#[test]
fn a_killed_simulator_resumes_the_world_where_it_was() {
    sim_kill("simkill", "config/pipelines/push.toml", false);
}

/// The same with a pre-started spare of the simulator (`standby = "spare"`, as the main job has
/// it): the spare, not a new process, takes over, and it resumes the world of its takeover, not
/// the one of its start 8 s earlier.
#[test]
fn a_killed_simulator_is_replaced_by_its_spare_where_the_world_was() {
    let s = Scratch::new("simspare-cfg");
    let src =
        std::fs::read_to_string(e2e_tests::workspace_root().join("config/pipelines/push.toml"))
            .expect("push.toml");
    let with_spare = src.replacen(
        "[services.sim]\n",
        "[services.sim]\nstandby = \"spare\"\n",
        1,
    );
    assert_ne!(src, with_spare);
    let file = s.0.join("push-sim-spare.toml");
    std::fs::write(&file, with_spare).expect("pipeline");
    sim_kill("simspare", &file.to_string_lossy(), true);
}

/// Kills the simulator of a real-time push run 8 s in (the chair rolling) and checks that the
/// world continues where it was; with `spare`, that the pre-started spare took over.
fn sim_kill(name: &str, pipeline: &str, spare: bool) {
    let mut d = TestDomain::new(name);
    let s = Scratch::new(name);
    let orch = d.spawn_realtime_run(pipeline, 16, &s.0);
    let st = d.wait_status(Duration::from_secs(30), |st| {
        st["services"].as_array().is_some_and(|a| {
            a.len() >= 7
                && a.iter().all(|s| s["state"] == "running")
                && (!spare
                    || service(st, "sim")["standby_pid"]
                        .as_u64()
                        .is_some_and(|p| p > 0))
        })
    });
    let sim_pid = service(&st, "sim")["pid"].as_u64().unwrap_or(0);
    assert!(sim_pid > 0, "{st}");
    let spare_pid = service(&st, "sim")["standby_pid"].as_u64().unwrap_or(0);
    // The step-empty profile drives the chair forward from 2 s: kill the sim while it rolls.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(8) {
        std::thread::sleep(Duration::from_millis(100));
    }
    unsafe { libc::kill(sim_pid as i32, libc::SIGKILL) };
    let after_kill = d.wait_status(Duration::from_secs(10), |st| {
        let c = service(st, "sim");
        c["restarts"] == 1 && c["state"] == "running"
    });
    if spare {
        assert_eq!(
            service(&after_kill, "sim")["pid"].as_u64(),
            Some(spare_pid),
            "the spare (pid {spare_pid}) did not take over: {after_kill}"
        );
    }
    d.expect_clean_exit(orch, &s.0, Duration::from_secs(60));
    let sim_log = std::fs::read_to_string(s.0.join("logs/sim.log")).unwrap_or_default();
    assert!(
        sim_log.contains("resumed the world from the checkpoint"),
        "sim log:\n{sim_log}"
    );
    if spare {
        assert!(
            sim_log.contains("spare: primary"),
            "no spare takeover in the sim log:\n{sim_log}"
        );
    }

    let (rec, _) = Recording::load(&s.0.join("record.jsonl")).expect("recording");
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
    // The chair rolls on (at most ~0.25 m/s) while the sim is down: that much, and no teleport.
    let outage_s = first.0 - last.0;
    assert!(
        jump < 0.05 + 0.25 * outage_s,
        "the chair jumped {jump:.3} m across a {outage_s:.3} s restart: {last:?} -> {first:?}"
    );
    // The checkpoint is gone with the pipeline.
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// (generation, mass estimate [kg]) of every chair/params message of a recording, in order.
fn mass_estimates(rec: &Recording) -> Vec<(u64, f64)> {
    rec.topic("chair/params")
        .iter()
        .filter_map(|(_, m)| Some((m["header"]["generation"].as_u64()?, m["mass_kg"].as_f64()?)))
        .collect()
}

/// The EKF killed mid-push (the empty chair, 11.8 kg, learned by then): its successor resumes
/// the estimate from the checkpoint its predecessor wrote every tick (`Node::RESUMES`), rather
/// than starting from the 60 kg prior while the chair rolls.
#[test]
fn a_killed_estimator_resumes_the_chair_it_had_learned() {
    let name = "sysidkill";
    let mut d = TestDomain::new(name);
    let s = Scratch::new(name);
    let orch = d.spawn_realtime_run("config/pipelines/push.toml", 14, &s.0);
    let st = d.wait_status(Duration::from_secs(30), |st| {
        st["services"]
            .as_array()
            .is_some_and(|a| a.len() >= 7 && a.iter().all(|s| s["state"] == "running"))
    });
    let pid = service(&st, "sysid")["pid"].as_u64().unwrap_or(0);
    assert!(pid > 0, "{st}");
    // The step-empty profile starts at 2 s; by 9 s the filter has the chair.
    std::thread::sleep(Duration::from_secs(9));
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    d.wait_status(Duration::from_secs(10), |st| {
        let c = service(st, "sysid");
        c["restarts"] == 1 && c["state"] == "running"
    });
    d.expect_clean_exit(orch, &s.0, Duration::from_secs(60));
    let sysid_log = std::fs::read_to_string(s.0.join("logs/sysid.log")).unwrap_or_default();
    assert!(
        sysid_log.contains("resumed the predecessor's state from its checkpoint"),
        "sysid log:\n{sysid_log}"
    );
    let (rec, _) = Recording::load(&s.0.join("record.jsonl")).expect("recording");
    let m = mass_estimates(&rec);
    let before = m.iter().rfind(|e| e.0 == 0).copied();
    let after = m.iter().find(|e| e.0 == 1).copied();
    let (Some((_, before)), Some((_, after))) = (before, after) else {
        panic!(
            "no estimate on both sides of the kill: {} messages",
            m.len()
        );
    };
    assert!(
        (before - 11.8).abs() < 3.0,
        "the filter had not learned the chair before the kill: {before:.1} kg"
    );
    assert!(
        (after - before).abs() < 1.0,
        "the successor's first estimate {after:.1} kg, the predecessor's last {before:.1} kg"
    );
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// |v| of the chair in the truth/chair messages of a recording, in order.
fn chair_speeds(rec: &Recording) -> Vec<f64> {
    rec.series("truth/chair", "/v_mps")
        .into_iter()
        .map(|(_, v)| v.abs())
        .collect()
}

fn pids(st: &serde_json::Value) -> Vec<(String, u64)> {
    st["services"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|s| {
            (
                s["name"].as_str().unwrap_or("").to_string(),
                s["pid"].as_u64().unwrap_or(0),
            )
        })
        .collect()
}

#[test]
fn a_killed_orchestrator_leaves_the_chair_at_rest_and_its_successor_adopts_the_services() {
    let mut d = TestDomain::new("orchkill");
    let s = Scratch::new("orchkill");
    let out = s.0.to_string_lossy().to_string();
    let args = [
        "run",
        "config/pipelines/push.toml",
        "--realtime",
        "--quiet",
        "--out",
        &out,
    ];
    let all_running = |st: &serde_json::Value| {
        st["services"]
            .as_array()
            .is_some_and(|a| a.len() >= 7 && a.iter().all(|s| s["state"] == "running"))
    };
    let orch = d.spawn_orchestrator(&args, &s.0.join("orch.log"));
    d.wait_status(Duration::from_secs(30), all_running);
    // The profile drives the chair at 0.2 m/s from its second 2: kill the supervisor while it rolls.
    std::thread::sleep(Duration::from_secs(7));
    // The instances at the kill (a loaded machine may have restarted one since the start).
    let before = pids(&d.wait_status(Duration::from_secs(10), all_running));
    d.signal(orch, libc::SIGKILL);
    assert!(d.wait(orch, Duration::from_secs(5)).is_some());
    // Unsupervised past the pusher's 1 s grace: the chair is brought to rest and held.
    std::thread::sleep(Duration::from_secs(3));
    let t0 = Instant::now();
    let succ = d.spawn_orchestrator(&args, &s.0.join("orch2.log"));
    let after = pids(&d.wait_status(Duration::from_secs(10), all_running));
    let adopted_in = t0.elapsed();
    let log2 = std::fs::read_to_string(s.0.join("orch2.log")).unwrap_or_default();
    assert_eq!(
        before, after,
        "the successor adopted the same processes:\n{log2}"
    );
    eprintln!("successor supervising every service {adopted_in:?} after its start");
    assert!(adopted_in < Duration::from_secs(5), "{adopted_in:?}");
    std::thread::sleep(Duration::from_secs(1));
    d.signal(succ, libc::SIGTERM);
    let status = d.wait(succ, Duration::from_secs(30));
    let log2 = std::fs::read_to_string(s.0.join("orch2.log")).unwrap_or_default();
    assert!(status.is_some_and(|s| s.success()), "successor:\n{log2}");

    let (first, _) = Recording::load(&s.0.join("record.jsonl")).expect("first recording");
    let moving = chair_speeds(&first).into_iter().fold(0.0, f64::max);
    assert!(moving > 0.15, "the chair rolled before the kill: {moving}");
    // The successor recorded beside, not over, its predecessor's recording.
    let (second, _) = Recording::load(&s.0.join("record-1.jsonl")).expect("successor's recording");
    let v = chair_speeds(&second);
    assert!(v.len() > 10, "{} samples", v.len());
    // At rest when the successor took over (its recorder starts while it adopts, before its
    // heartbeat lets the pusher drive again).
    let at_takeover = v[..20.min(v.len())]
        .iter()
        .copied()
        .fold(f64::MAX, f64::min);
    assert!(
        at_takeover < 0.03,
        "the chair was at rest when the successor took over: {:?}",
        &v[..20.min(v.len())]
    );
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn chaos_for_30_s_no_fall_no_reset_no_leftover_and_every_fault_recovered() {
    let s = Scratch::new("chaos30");
    let out = s.0.join("chaos");
    let status = std::process::Command::new(e2e_tests::bin("orchestrator"))
        .current_dir(e2e_tests::workspace_root())
        .args([
            "experiment",
            "chaos",
            "--duration",
            "30",
            "--seed",
            "1001",
            "--out",
        ])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(s.0.join("chaos.log")).expect("log"))
        .status()
        .expect("running the chaos experiment");
    let log = std::fs::read_to_string(s.0.join("chaos.log")).unwrap_or_default();
    assert!(status.success(), "{log}");
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("metrics.json")).expect("metrics.json"),
    )
    .expect("metrics parse");
    eprintln!(
        "{}",
        std::fs::read_to_string(out.join("report.md")).unwrap_or_default()
    );
    assert_eq!(m["faults"], 15, "{m}");
    assert_eq!(
        m["services_not_hit"].as_array().map(Vec::len),
        Some(0),
        "{m}"
    );
    assert_eq!(m["falls"], 0, "{m}");
    assert_eq!(m["world_resets"], 0, "{m}");
    assert_eq!(
        m["leftover_files"],
        0,
        "files left: {}\nthe orchestrators' warnings:\n{}",
        m["leftover_file_names"],
        orchestrator_warnings(&out)
    );
    assert_eq!(m["unrecovered_faults"], 0, "{m}");
    assert!(
        m["orchestrator_adoption_s"]
            .as_f64()
            .is_some_and(|s| s < 3.0),
        "{m}"
    );
    assert!(out.join("timeline.png").is_file());
    let csv = std::fs::read_to_string(out.join("timeline.csv")).unwrap_or_default();
    assert!(
        csv.lines().any(|l| l.starts_with("faults,lean_deg,")),
        "timeline.csv has the faults phase's lean"
    );
}

/// The WARN and ERROR lines of every orchestrator log of a chaos run (both phases): what a failed
/// cleanup or a refused adoption said.
fn orchestrator_warnings(out: &std::path::Path) -> String {
    let mut lines = Vec::new();
    for phase in ["unperturbed", "faults"] {
        let Ok(rd) = std::fs::read_dir(out.join(phase)) else {
            continue;
        };
        let mut logs: Vec<_> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("orchestrator"))
            })
            .collect();
        logs.sort();
        for log in logs {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            for l in text
                .lines()
                .filter(|l| l.contains("WARN") || l.contains("ERROR"))
            {
                lines.push(format!("{}: {l}", log.display()));
            }
        }
    }
    lines.join("\n")
}
