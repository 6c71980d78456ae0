//! Navigation end to end (real processes, lockstep): the `navigate` experiment pushes the 34.6 kg
//! chair across the lab map to the goal with zero collisions and positive clearance, the planner's
//! command stream keeps the dynamic window's limits (no reversing, |dv| <= a_v dt, |domega| <=
//! a_omega dt); an unreachable goal is reported and the chair stays at rest.

use e2e_tests::{Scratch, orchestrator, workspace_root};
use orchestrator::recording::Recording;
use std::time::Duration;

/// Window limits of config/planner.toml at 20 Hz (plus rounding).
const DV_MAX_MPS: f64 = 0.2 / 20.0 + 1e-9;
const DW_MAX_RADPS: f64 = 0.4 / 20.0 + 1e-9;

#[test]
fn navigate_reaches_the_goal_without_collision() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let out = Scratch::new("navigate");
    let dir = out.0.join("exp");
    let (status, stdout, stderr) = orchestrator(
        &["experiment", "navigate", "--out", dir.to_str().unwrap()],
        Duration::from_secs(600),
    );
    assert!(
        status.success(),
        "navigate failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    let run: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("runs/seed1/navigation.json")).unwrap(),
    )
    .unwrap();
    println!("{}", serde_json::to_string_pretty(&m).unwrap());
    let f = |k: &str| {
        m[k].as_f64()
            .unwrap_or_else(|| panic!("{k} missing in {m}"))
    };
    assert_eq!(f("success_rate"), 1.0, "{}", run["failure"]);
    assert_eq!(f("collisions"), 0.0);
    assert!(f("min_clearance_m") > 0.0);
    let t = f("time_to_goal_s");
    // 7.4 m straight-line, about 9 m around box A at up to 0.4 m/s.
    assert!(t > 15.0 && t < 55.0, "time to goal {t} s");
    let ratio = f("path_ratio");
    // Below 1 is possible: the chair cuts the corners of the first (penalised) plan.
    assert!(ratio > 0.7 && ratio < 1.5, "path ratio {ratio}");
    assert!(f("max_accel_mps2") < 1.0);
    assert!(f("realtime_factor") > 0.0);
    for png in [
        "map_seed1.png",
        "navigation.png",
        "runs/seed1/map_paths.png",
    ] {
        let len = std::fs::metadata(dir.join(png))
            .map(|m| m.len())
            .unwrap_or(0);
        assert!(len > 10_000, "{png}: {len} bytes");
    }

    // The command stream the pusher tracked.
    let (rec, damage) = Recording::load(&dir.join("runs/seed1/record.jsonl")).unwrap();
    assert!(damage.is_none(), "{damage:?}");
    let v = rec.series("cmd/velocity", "/v_mps");
    let w = rec.series("cmd/velocity", "/omega_radps");
    assert!(v.len() > 1000, "{} commands", v.len());
    assert!(v.iter().all(|(_, x)| *x >= 0.0), "reversing command");
    for pair in v.windows(2) {
        assert!((pair[1].1 - pair[0].1).abs() <= DV_MAX_MPS, "{pair:?}");
    }
    for pair in w.windows(2) {
        assert!((pair[1].1 - pair[0].1).abs() <= DW_MAX_RADPS, "{pair:?}");
    }
    assert!(
        rec.series("cmd/velocity", "/source")
            .iter()
            .all(|(_, s)| *s == 3.0)
    );
}

#[test]
fn unreachable_goal_is_reported_and_the_chair_stays_at_rest() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let out = Scratch::new("navunreach");
    // The navigate pipeline with a goal inside box A of the lab, 6 simulated seconds.
    let src = std::fs::read_to_string("config/pipelines/navigate.toml").unwrap();
    let cfg = src
        .replace(
            "\"--map\", \"config/maps/lab.yaml\"]",
            "\"--map\", \"config/maps/lab.yaml\", \"--goal\", \"3.2,4.0,0\"]",
        )
        .replace("duration_s = 60.0", "duration_s = 6.0");
    assert_ne!(cfg, src, "navigate.toml changed: update this test");
    let pipeline = out.0.join("unreachable.toml");
    std::fs::write(&pipeline, cfg).unwrap();
    let run_dir = out.0.join("run");
    let (status, stdout, stderr) = orchestrator(
        &[
            "run",
            pipeline.to_str().unwrap(),
            "--quiet",
            "--domain",
            &format!("e2enav{}", std::process::id()),
            "--out",
            run_dir.to_str().unwrap(),
        ],
        Duration::from_secs(300),
    );
    assert!(
        status.success(),
        "run failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    let (rec, _) = Recording::load(&run_dir.join("record.jsonl")).unwrap();
    let states = rec.series("nav/status", "/state");
    assert!(states.len() > 100, "{} statuses", states.len());
    // Before its first odometry the planner reports `planning`; from then on `unreachable`.
    assert!(
        states
            .iter()
            .filter(|(t, _)| *t > 0.5)
            .all(|(_, s)| *s == 4.0),
        "not unreachable: {:?}",
        &states[..20]
    );
    assert!(!states.iter().any(|(_, s)| *s == 2.0), "the planner drove");
    assert!(
        rec.series("cmd/velocity", "/v_mps")
            .iter()
            .all(|(_, v)| *v == 0.0)
    );
    let v = rec.series("truth/chair", "/v_mps");
    let worst = v.iter().map(|(_, x)| x.abs()).fold(0.0, f64::max);
    assert!(worst < 0.05, "the chair moved: {worst} m/s");
    let log = std::fs::read_to_string(run_dir.join("logs/planner.log")).unwrap_or_default();
    assert!(log.contains("unreachable"), "planner log:\n{log}");
}
