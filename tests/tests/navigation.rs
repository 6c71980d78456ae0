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
        &std::fs::read_to_string(dir.join("runs/seed1001/navigation.json")).unwrap(),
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
        "map_seed1001.png",
        "navigation.png",
        "runs/seed1001/map_paths.png",
    ] {
        let len = std::fs::metadata(dir.join(png))
            .map(|m| m.len())
            .unwrap_or(0);
        assert!(len > 10_000, "{png}: {len} bytes");
    }

    // The command stream the pusher tracked.
    let (rec, damage) = Recording::load(&dir.join("runs/seed1001/record.jsonl")).unwrap();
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

/// The main job (`orchestrator` with no arguments: config/pipeline.toml, real time): all seven
/// services come up, the status line shows the chair moving towards the goal with a mass estimate,
/// and Ctrl-C brings the chair to rest and exits 0 leaving nothing of the domain behind.
#[test]
fn main_job_pushes_the_chair_in_real_time_and_stops_cleanly_on_ctrl_c() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let out = Scratch::new("mainjob");
    let mut d = e2e_tests::TestDomain::new("mainjob");
    let log = out.0.join("orchestrator.log");
    let run_dir = out.0.join("run");
    // No config argument: the default pipeline, exactly as the README runs it.
    let pid = d.spawn_orchestrator(&["run", "--out", run_dir.to_str().unwrap()], &log);
    let status = d.wait_status(Duration::from_secs(60), |s| {
        let svcs = s["services"].as_array().cloned().unwrap_or_default();
        svcs.len() == 7 && svcs.iter().all(|v| v["state"] == "running")
    });
    let names: Vec<&str> = status["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    for n in [
        "sim", "balancer", "arm", "wrench", "sysid", "pusher", "planner",
    ] {
        assert!(names.contains(&n), "{n} missing from {names:?}");
    }
    // The planner starts at the map's start pose (odometry zero) and drives towards the goal.
    let start = lab_start_pose();
    let t0 = std::time::Instant::now();
    let mut moved = None;
    while t0.elapsed() < Duration::from_secs(40) {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        moved = text
            .lines()
            .filter(|l| l.starts_with("status:") && l.contains("services 7/7 up"))
            .filter(|l| !l.contains("mass -"))
            .filter_map(status_line_position)
            .map(|(x, y)| (x - start.0).hypot(y - start.1))
            .find(|r| *r > 0.5);
        if moved.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        moved.is_some(),
        "no status line with the chair 0.5 m from the start, a mass estimate and all services up:\n{text}"
    );
    d.signal(pid, libc::SIGINT);
    let exit = d
        .wait(pid, Duration::from_secs(20))
        .expect("stopped on Ctrl-C");
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(exit.success(), "exit {exit:?}\n{text}");
    assert!(d.leftovers().is_empty(), "left behind: {:?}", d.leftovers());
    // The last recorded chair velocity: brought to rest before the services stopped.
    let (rec, damage) = Recording::load(&run_dir.join("record.jsonl")).unwrap();
    assert!(damage.is_none(), "{damage:?}");
    let v = rec.series("truth/chair", "/v_mps");
    let (_, last) = *v.last().expect("chair truth recorded");
    assert!(
        last.abs() < 0.05,
        "chair still rolling at {last} m/s\n{text}"
    );
}

/// (x, y) of a status line's "chair (x, y) m" field.
fn status_line_position(line: &str) -> Option<(f64, f64)> {
    let rest = line.split("chair (").nth(1)?;
    let inside = rest.split(')').next()?;
    let mut it = inside.split(',').map(|s| s.trim().parse::<f64>());
    Some((it.next()?.ok()?, it.next()?.ok()?))
}

/// The start (x, y) of config/maps/lab.toml ("start = [x, y, heading]").
fn lab_start_pose() -> (f64, f64) {
    let text = std::fs::read_to_string("config/maps/lab.toml").expect("config/maps/lab.toml");
    let line = text
        .lines()
        .find(|l| l.trim_start().starts_with("start"))
        .expect("a start line in lab.toml");
    let inside = line
        .split('[')
        .nth(1)
        .and_then(|r| r.split(']').next())
        .unwrap();
    let v: Vec<f64> = inside
        .split(',')
        .map(|s| s.trim().parse().unwrap())
        .collect();
    (v[0], v[1])
}

/// Writes a map_server map by hand (P5 PGM + YAML, independent of the planner's writer): a 7 x 5 m
/// room at 0.05 m with 0.1 m walls and a box standing off the lower wall in the middle.
fn write_room_map(dir: &std::path::Path) -> std::path::PathBuf {
    let (w, h, res) = (140usize, 100usize, 0.05);
    let mut px = vec![254u8; w * h];
    for row in 0..h {
        // Image rows run top to bottom; y grows upwards.
        let y = (h - 1 - row) as f64 * res + res / 2.0;
        for col in 0..w {
            let x = col as f64 * res + res / 2.0;
            let wall = col < 2 || col >= w - 2 || row < 2 || row >= h - 2;
            let obstacle = (3.0..3.5).contains(&x) && y < 1.5;
            if wall || obstacle {
                px[row * w + col] = 0;
            }
        }
    }
    let mut pgm = format!("P5\n{w} {h}\n255\n").into_bytes();
    pgm.extend_from_slice(&px);
    std::fs::write(dir.join("room.pgm"), pgm).unwrap();
    let yaml = dir.join("room.yaml");
    std::fs::write(
        &yaml,
        "image: room.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )
    .unwrap();
    yaml
}

#[test]
fn navigate_runs_and_is_evaluated_on_a_map_the_user_brings() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let out = Scratch::new("navigate-map");
    let yaml = write_room_map(&out.0);
    let dir = out.0.join("exp");
    // A start inside the box is refused before anything runs, naming the problem.
    let (status, _, stderr) = orchestrator(
        &[
            "experiment",
            "navigate",
            "--map",
            yaml.to_str().unwrap(),
            "--start",
            "3.2,0.5,0",
            "--goal",
            "5.8,2.5,0",
            "--out",
            dir.to_str().unwrap(),
        ],
        Duration::from_secs(60),
    );
    assert!(
        !status.success() && stderr.contains("at the start") && stderr.contains("room.yaml"),
        "{stderr}"
    );
    let (status, stdout, stderr) = orchestrator(
        &[
            "experiment",
            "navigate",
            "--map",
            yaml.to_str().unwrap(),
            "--start",
            "1.2,2.5,0",
            "--goal",
            "5.8,2.5,0",
            "--out",
            dir.to_str().unwrap(),
        ],
        Duration::from_secs(600),
    );
    assert!(
        status.success(),
        "navigate --map failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    let run: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("runs/seed1001/navigation.json")).unwrap(),
    )
    .unwrap();
    println!("{}", serde_json::to_string_pretty(&m).unwrap());
    let f = |k: &str| {
        m[k].as_f64()
            .unwrap_or_else(|| panic!("{k} missing in {m}"))
    };
    // Evaluated against the user's map, with its start and goal (not the lab's).
    assert_eq!(run["map"], "map room.yaml", "{run}");
    assert_eq!(run["goal"], serde_json::json!([5.8, 2.5, 0.0]), "{run}");
    assert_eq!(f("success_rate"), 1.0, "{}", run["failure"]);
    assert_eq!(f("collisions"), 0.0);
    let c = f("min_clearance_m");
    // The box stands 1.0 m below the straight line; the chair is 0.64 m wide.
    assert!(c > 0.0 && c < 1.0, "min clearance {c} m");
    let t = f("time_to_goal_s");
    assert!(t > 5.0 && t < 50.0, "time to goal {t} s");
    let ratio = f("path_ratio");
    assert!(ratio > 0.8 && ratio < 1.3, "path ratio {ratio}");
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(report.contains("--map"), "{report}");
    let png = std::fs::metadata(dir.join("map_seed1001.png"))
        .map(|m| m.len())
        .unwrap_or(0);
    assert!(png > 5_000, "map_seed1001.png: {png} bytes");
}
