//! `tap serve` end to end, against an independent client: Python's `websocket-client` running
//! `orchestrator/tap/tests/foxglove_client.py`, written from the published foxglove.websocket.v1
//! protocol (`.ci/run` installs the package; without it these tests fail and say so).
//!
//! - On the navigate pipeline in real time: the client gets serverInfo and every topic advertised
//!   with its JSON schema, subscribes, decodes several topics and the 3D scene, publishes a goal
//!   (as Foxglove's 3D panel does) that the planner takes, and its bad commands are refused with a
//!   status message that names the problem.
//! - On the stub pipeline: a viewer that stops reading does not slow the 1 kHz publisher; what it
//!   missed is dropped and counted by the bridge.

use e2e_tests::{TestDomain, bin, workspace_root};
use serde_json::Value;
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

/// One test at a time: each runs a pipeline on two cores, and one measures a publisher's rate.
static SERIAL: Mutex<()> = Mutex::new(());

fn client_script() -> String {
    workspace_root()
        .join("orchestrator/tap/tests/foxglove_client.py")
        .display()
        .to_string()
}

/// Runs the Python client to completion and parses what it saw.
fn run_client(args: &[&str]) -> Value {
    let out = Command::new("python3")
        .arg(client_script())
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("python3 is needed for the foxglove client (see .ci/run)");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let v: Value = serde_json::from_str(text.trim()).unwrap_or_else(|e| {
        panic!(
            "client printed no JSON ({e}): {text}\nstderr: {}\n(pip install websocket-client)",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    assert!(
        out.status.success() && v.get("error").is_none(),
        "client failed: {v}"
    );
    v
}

/// Waits for the bridge's start line and returns its URL.
fn serve_url(rx: &Receiver<String>) -> String {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(60) {
        if let Ok(l) = rx.recv_timeout(Duration::from_millis(200)) {
            eprintln!("serve: {l}");
            if let Some(i) = l.find("on ws://") {
                let rest = &l[i + 3..];
                return rest.split_whitespace().next().unwrap().to_string();
            }
        }
    }
    panic!("tap serve did not start");
}

/// Stops a real-time pipeline as a user does (Ctrl-C: the chair is brought to rest, then every
/// service stops), so that no service outlives the test.
fn stop_pipeline(d: &mut TestDomain, orch: u32) {
    d.signal(orch, libc::SIGINT);
    let st = d.wait(orch, Duration::from_secs(30));
    assert!(
        st.is_some(),
        "the orchestrator did not stop within 30 s of Ctrl-C"
    );
}

fn drain(rx: &Receiver<String>) -> Vec<String> {
    let lines: Vec<String> = rx.try_iter().collect();
    for l in &lines {
        eprintln!("serve: {l}");
    }
    lines
}

#[test]
fn a_foxglove_client_watches_the_pipeline_and_sends_a_goal_the_planner_takes() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut d = TestDomain::new("fox");
    let log = std::env::temp_dir().join(format!("{}-orch.log", d.name));
    let orch = d.spawn_orchestrator(
        &[
            "run",
            "config/pipelines/navigate.toml",
            "--realtime",
            "--duration",
            "60",
        ],
        &log,
    );
    d.wait_status(Duration::from_secs(60), |s| {
        s["services"]
            .as_array()
            .is_some_and(|a| a.len() == 7 && a.iter().all(|x| x["state"] == "running"))
    });
    let (_serve, rx) = d.spawn_watched("tap", &["serve", "--port", "0"]);
    let url = serve_url(&rx);
    // The scenario's goal is (8.6, 4.0, 0); the viewer sends another one.
    let v = run_client(&[
        &url,
        "--subscribe",
        "viz/scene",
        "viz/tf",
        "nav/status",
        "chair/odom",
        "robot/state",
        "chair/params",
        "--seconds",
        "5",
        "--goal",
        "8.6,2.0,0.5",
        "--bad",
    ]);
    let lines = drain(&rx);
    stop_pipeline(&mut d, orch);
    let _ = std::fs::remove_file(&log);

    assert_eq!(v["subprotocol"], "foxglove.websocket.v1");
    let info = &v["server_info"];
    assert_eq!(info["op"], "serverInfo", "{}", v["status"]);
    assert!(
        info["capabilities"]
            .as_array()
            .unwrap()
            .contains(&"clientPublish".into()),
        "{info}"
    );
    // Every pipeline topic, with its registry type and JSON schema; plus the scene's channels.
    let ch = &v["channels"];
    for (topic, ty) in [
        ("robot/state", "ballbot/BallbotState/v2"),
        ("chair/odom", "ballbot/ChairOdometry/v2"),
        ("chair/handle_wrench", "ballbot/HandleWrench/v1"),
        ("nav/path", "ballbot/NavPath/v1"),
        ("cmd/velocity", "ballbot/VelocityCommand/v1"),
        ("health/planner", "ballbot/Health/v1"),
        ("viz/scene", "foxglove.SceneUpdate"),
        ("viz/tf", "foxglove.FrameTransforms"),
    ] {
        let c = &ch[topic];
        assert_eq!(c["schemaName"], ty, "{topic}: {c}");
        assert_eq!(
            (&c["encoding"], &c["schemaEncoding"], &c["schema_ok"]),
            (&"json".into(), &"jsonschema".into(), &true.into()),
            "{topic}"
        );
    }
    // Streams (5 s of robot/state at 500 Hz, chair/odom and chair/params at 100 Hz, the scene at
    // 20 Hz; the bounds leave room for a loaded machine).
    let n = |t: &str| v["counts"][t].as_u64().unwrap_or(0);
    assert!(n("robot/state") > 250, "{}", v["counts"]);
    assert!(
        n("chair/odom") > 50 && n("chair/params") > 50,
        "{}",
        v["counts"]
    );
    assert!(n("viz/scene") > 10 && n("viz/tf") > 10, "{}", v["counts"]);
    let last = &v["last"];
    assert!(last["robot/state"]["lean_rad"][0].is_number(), "{last}");
    assert!(last["chair/params"]["mass_kg"].as_f64().unwrap() > 0.0);
    // Timestamps are the publish wall clock (ns).
    assert!(v["first_ts"]["robot/state"].as_u64().unwrap() > 1_600_000_000_000_000_000);

    // The scene: the lab map (from the running planner), the chair, the robot, the path.
    assert!(
        v["scene_map_cubes"].as_u64().unwrap() > 0,
        "no map in the scene: entities {}",
        v["scene_entities"]
    );
    let ents: Vec<&str> = v["scene_entities"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for e in ["map", "chair", "robot", "path", "forces"] {
        assert!(ents.contains(&e), "scene entity {e} missing: {ents:?}");
    }
    let frames: Vec<&str> = v["tf_children"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for f in ["odom", "chair", "ball", "body_lean", "body"] {
        assert!(frames.contains(&f), "frame {f} missing: {frames:?}");
    }
    let scene = &last["viz/scene"];
    let chair = scene["entities"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["id"] == "chair")
        .unwrap();
    assert_eq!(chair["frame_id"], "chair");

    // The goal: the planner took it (its status reports it), in place of the scenario's.
    assert_eq!(
        v["goal_sent"],
        serde_json::json!([8.6, 2.0, 0.5]),
        "no nav/status arrived: {}",
        v["counts"]
    );
    let after = v["statuses_after_goal"].as_array().unwrap();
    let g = after.last().expect("nav/status after the goal");
    assert!(
        (g[0].as_f64().unwrap() - 8.6).abs() < 1e-9
            && (g[1].as_f64().unwrap() - 2.0).abs() < 1e-9
            && (g[2].as_f64().unwrap() - 0.5).abs() < 1e-9,
        "planner goal {g}"
    );

    // Refusals: each bad command got an error status naming the problem.
    let errors: Vec<String> = v["status"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["level"] == 2)
        .map(|s| s["message"].as_str().unwrap().to_string())
        .collect();
    for want in [
        "outside the teleop limits",
        "unknown field 'speed'",
        "position.x",
        "publishing on 'robot/ball_torque' is refused",
        "client channel 9 was not advertised",
    ] {
        assert!(
            errors.iter().any(|e| e.contains(want)),
            "no error status with '{want}': {errors:?}"
        );
    }
    assert!(
        lines
            .iter()
            .any(|l| l.contains("disconnected") && l.contains("0 dropped")),
        "{lines:?}"
    );
}

/// `robot/state`'s sequence number now (one `tap echo`).
fn seq_now(d: &TestDomain) -> u64 {
    let out = Command::new(bin("tap"))
        .args(["echo", "robot/state", "-n", "2", "--field", "header.seq"])
        .env("BALLBOT_DOMAIN", &d.name)
        .stdin(Stdio::null())
        .output()
        .expect("tap echo");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .last()
        .and_then(|l| l.trim().parse().ok())
        .unwrap_or_else(|| panic!("tap echo: {}", String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn a_viewer_that_stops_reading_never_slows_the_publisher() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut d = TestDomain::new("foxstall");
    d.spawn("stub-plant", &[], &[]);
    d.spawn("stub-controller", &[], &[]);
    let t0 = Instant::now();
    while Command::new(bin("tap"))
        .args(["list"])
        .env("BALLBOT_DOMAIN", &d.name)
        .output()
        .map(|o| !String::from_utf8_lossy(&o.stdout).contains("robot/ball_torque"))
        .unwrap_or(true)
    {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "stub pipeline did not come up"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // A small backlog, so that a few seconds of 1 kHz state overflow it.
    let (_serve, rx) = d.spawn_watched("tap", &["serve", "--port", "0", "--backlog-kib", "64"]);
    let url = serve_url(&rx);

    let (s0, t0) = (seq_now(&d), Instant::now());
    std::thread::sleep(Duration::from_millis(1000));
    let (s1, t1) = (seq_now(&d), Instant::now());
    let before = (s1 - s0) as f64 / (t1 - t0).as_secs_f64();

    let stall = std::thread::spawn(move || run_client(&[&url, "--subscribe", "*", "--stall", "6"]));
    std::thread::sleep(Duration::from_millis(2000));
    let (s2, t2) = (seq_now(&d), Instant::now());
    std::thread::sleep(Duration::from_millis(2500));
    let (s3, t3) = (seq_now(&d), Instant::now());
    let during = (s3 - s2) as f64 / (t3 - t2).as_secs_f64();
    let v = stall.join().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let lines = drain(&rx);
    eprintln!("publisher {before:.0} Hz before, {during:.0} Hz while the viewer was stuck");
    assert!(
        during > 0.7 * before,
        "publisher slowed from {before:.0} to {during:.0} Hz"
    );
    // The client got something, then fell behind: the bridge dropped and counted for it.
    assert!(
        v["counts"]["robot/state"].as_u64().unwrap_or(0) > 0,
        "{}",
        v["counts"]
    );
    let dropped: u64 = lines
        .iter()
        .find(|l| l.contains("disconnected"))
        .and_then(|l| {
            let i = l.find(" sent, ")?;
            l[i + 7..].split_whitespace().next()?.parse().ok()
        })
        .unwrap_or_else(|| panic!("no disconnect line: {lines:?}"));
    assert!(dropped > 100, "{dropped} dropped; {lines:?}");
    assert!(
        lines.iter().any(|l| l.contains("is not keeping up")),
        "{lines:?}"
    );
}

/// The chair's measured speed, averaged over `n` odometry samples (one `tap echo`).
fn chair_speed(d: &TestDomain, n: usize) -> f64 {
    let out = Command::new(bin("tap"))
        .args([
            "echo",
            "chair/odom",
            "-n",
            &n.to_string(),
            "--field",
            "v_mps",
        ])
        .env("BALLBOT_DOMAIN", &d.name)
        .stdin(Stdio::null())
        .output()
        .expect("tap echo");
    let v: Vec<f64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.trim().parse().ok())
        .collect();
    assert_eq!(
        v.len(),
        n,
        "tap echo: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    v.iter().sum::<f64>() / n as f64
}

#[test]
fn the_drive_pipeline_holds_the_chair_until_commands_arrive() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut d = TestDomain::new("drive");
    let log = std::env::temp_dir().join(format!("{}-orch.log", d.name));
    let orch = d.spawn_orchestrator(&["run", "config/pipelines/drive.toml"], &log);
    let st = d.wait_status(Duration::from_secs(60), |s| {
        s["services"]
            .as_array()
            .is_some_and(|a| a.len() == 6 && a.iter().all(|x| x["state"] == "running"))
    });
    assert_eq!(st["mode"], "realtime", "{st}");
    // No command source: the robot holds the chair.
    std::thread::sleep(Duration::from_secs(2));
    let rest = chair_speed(&d, 50);
    assert!(
        rest.abs() < 0.05,
        "chair drifts at {rest} m/s without commands"
    );
    // Commands as a keyboard teleop sends them (50 Hz, source 1) for 4 s.
    let mut drive = Command::new(bin("tap"))
        .args([
            "pub",
            "cmd/velocity",
            r#"{"v_mps": 0.3, "source": 1}"#,
            "--rate",
            "50",
            "-n",
            "200",
        ])
        .env("BALLBOT_DOMAIN", &d.name)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("tap pub");
    std::thread::sleep(Duration::from_millis(2500));
    let moving = chair_speed(&d, 50);
    let _ = drive.wait();
    stop_pipeline(&mut d, orch);
    let _ = std::fs::remove_file(&log);
    eprintln!("chair at rest {rest:+.3} m/s, driven {moving:+.3} m/s");
    assert!(
        moving > 0.1,
        "the chair did not follow the command: {moving} m/s"
    );
}
