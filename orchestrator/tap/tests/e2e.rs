//! End-to-end tests of every `tap` subcommand against a running pipeline (`stub-plant` publishing
//! `robot/state` at 1 kHz, `stub-controller` answering with `robot/ball_torque`).
//!
//! Binaries: `tap` is this package's own (`CARGO_BIN_EXE_tap`); the stubs are found in
//! `$TAP_TEST_BIN_DIR` if set, else next to this test executable (`target/<profile>/`). Build
//! them first: `cargo build -p orchestrator --bins` with the same target dir.
//!
//! Each test uses its own domain, kills only the processes it started (by pid), and removes the
//! domain's iceoryx2 resources at the end. Tests run one at a time (a lock): the machine has two
//! cores and each test runs a small pipeline.

use serde_json::Value;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

fn bin_dir() -> PathBuf {
    if let Ok(d) = std::env::var("TAP_TEST_BIN_DIR") {
        return PathBuf::from(d);
    }
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps")
        .to_path_buf()
}

fn bin(name: &str) -> PathBuf {
    if name == "tap"
        && let Some(p) = option_env!("CARGO_BIN_EXE_tap")
    {
        return PathBuf::from(p);
    }
    let p = bin_dir().join(name);
    assert!(
        p.is_file(),
        "{} is missing: build it with `cargo build -p orchestrator --bins` (same CARGO_TARGET_DIR) or set TAP_TEST_BIN_DIR",
        p.display()
    );
    p
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid this test started and has not reaped yet.
    unsafe { libc::kill(pid as i32, sig) };
}

/// One test's domain and the processes it started.
struct Env {
    domain: String,
    children: Vec<Child>,
    dir: PathBuf,
    _lock: std::sync::MutexGuard<'static, ()>,
}

impl Env {
    fn new(test: &str) -> Self {
        let lock = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
        let mut domain = format!("tap_{test}_{}", std::process::id());
        domain.truncate(32);
        let dir = std::env::temp_dir().join(format!("tap-e2e-{domain}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self {
            domain,
            children: Vec::new(),
            dir,
            _lock: lock,
        }
    }

    fn cmd(&self, name: &str) -> Command {
        let mut c = Command::new(bin(name));
        c.env("BALLBOT_DOMAIN", &self.domain)
            .env("BALLBOT_LOG", "warn")
            .stdin(Stdio::null());
        c
    }

    /// Starts the stub pipeline and waits until both topics flow.
    fn pipeline(&mut self) {
        for b in ["stub-plant", "stub-controller"] {
            let c = self
                .cmd(b)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            self.children.push(c);
        }
        let t0 = Instant::now();
        loop {
            let o = self.tap(&["list"]);
            let s = String::from_utf8_lossy(&o.stdout).to_string();
            // Both topics with their publisher and subscriber, and both health topics: the plant's
            // subscriber alone already creates robot/ball_torque, before a slow-starting controller
            // has opened its side, and under load (CI) the plant had published robot/state before
            // opening its torque subscriber and its health.
            let count = |t: &str, column: usize| {
                s.lines()
                    .find(|l| l.starts_with(t))
                    .and_then(|l| l.split_whitespace().nth(column)?.parse::<u32>().ok())
                    .unwrap_or(0)
            };
            let (pubs, subs) = (3, 4);
            if count("robot/state ", pubs) > 0
                && count("robot/state ", subs) > 0
                && count("robot/ball_torque ", pubs) > 0
                && count("robot/ball_torque ", subs) > 0
                && s.contains("health/stub-plant")
                && s.contains("health/stub-controller")
            {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "pipeline did not come up: {s}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Stops the pipeline (SIGTERM, exit 0 expected).
    fn stop_pipeline(&mut self) {
        for c in &self.children {
            signal(c.id(), libc::SIGTERM);
        }
        for mut c in self.children.drain(..) {
            let st = wait_timeout(&mut c, Duration::from_secs(5));
            assert!(
                st.is_some_and(|s| s.success()),
                "stub did not stop cleanly: {st:?}"
            );
        }
    }

    /// Runs tap to completion (killed after 30 s, so a hang fails instead of blocking).
    fn tap(&self, args: &[&str]) -> Output {
        let mut c = self
            .cmd("tap")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = c.stdout.take().unwrap();
        let mut err = c.stderr.take().unwrap();
        let to = std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = out.read_to_end(&mut v);
            v
        });
        let te = std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = err.read_to_end(&mut v);
            v
        });
        let status = match wait_timeout(&mut c, Duration::from_secs(30)) {
            Some(s) => s,
            None => {
                signal(c.id(), libc::SIGKILL);
                let _ = c.wait();
                panic!("tap {args:?} hung");
            }
        };
        Output {
            status,
            stdout: to.join().unwrap(),
            stderr: te.join().unwrap(),
        }
    }

    /// Starts tap in the background; stderr lines are forwarded to a channel.
    fn spawn_tap(&self, args: &[&str]) -> (Child, std::sync::mpsc::Receiver<String>) {
        let mut c = self
            .cmd("tap")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let err = c.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(err).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        (c, rx)
    }

    fn path(&self, f: &str) -> PathBuf {
        self.dir.join(f)
    }
}

impl Drop for Env {
    fn drop(&mut self) {
        for c in &self.children {
            signal(c.id(), libc::SIGTERM);
        }
        for mut c in self.children.drain(..) {
            if wait_timeout(&mut c, Duration::from_secs(3)).is_none() {
                signal(c.id(), libc::SIGKILL);
                let _ = c.wait();
            }
        }
        if let Ok(d) = runtime::Domain::new(&self.domain)
            && let Err(e) = d.remove_all()
        {
            eprintln!("cleaning domain {}: {e}", self.domain);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn wait_timeout(c: &mut Child, t: Duration) -> Option<std::process::ExitStatus> {
    let t0 = Instant::now();
    while t0.elapsed() < t {
        if let Ok(Some(s)) = c.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

/// Waits for a background tap to print a stderr line containing `what`.
fn wait_line(rx: &std::sync::mpsc::Receiver<String>, what: &str) {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(10) {
        if let Ok(l) = rx.recv_timeout(Duration::from_millis(100))
            && l.contains(what)
        {
            return;
        }
    }
    panic!("no line with '{what}' from tap");
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}
fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn json_lines(s: &str) -> Vec<Value> {
    s.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

/// Messages of an MCAP file through the `mcap` crate's own reader: (topic, schema name,
/// schema encoding, message encoding, log_time, publish_time, data as JSON). Stops at the first
/// error (a file killed mid-recording ends with a cut-off record) and returns it.
#[allow(clippy::type_complexity)]
fn read_with_mcap(
    p: &Path,
) -> (
    Vec<(String, String, String, String, u64, u64, Value)>,
    Option<String>,
) {
    let buf = std::fs::read(p).unwrap();
    let mut out = Vec::new();
    let opts = mcap::read::Options::IgnoreEndMagic.into();
    for m in mcap::MessageStream::new_with_options(&buf, opts).unwrap() {
        match m {
            Ok(m) => {
                let s = m
                    .channel
                    .schema
                    .as_ref()
                    .expect("every channel has a schema");
                let schema: Value = serde_json::from_slice(&s.data).expect("schema is JSON");
                assert_eq!(schema["title"], s.name.as_str());
                assert!(schema["properties"].is_object());
                out.push((
                    m.channel.topic.clone(),
                    s.name.clone(),
                    s.encoding.clone(),
                    m.channel.message_encoding.clone(),
                    m.log_time,
                    m.publish_time,
                    serde_json::from_slice(&m.data).expect("message is JSON"),
                ));
            }
            Err(e) => return (out, Some(e.to_string())),
        }
    }
    (out, None)
}

#[test]
fn list_and_info_describe_the_running_topics() {
    let mut env = Env::new("list");
    env.pipeline();
    let o = env.tap(&["list", "--rates"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    let line = |t: &str| {
        s.lines()
            .find(|l| l.starts_with(t))
            .unwrap_or_else(|| panic!("{t} missing:\n{s}"))
            .to_string()
    };
    let st: Vec<String> = line("robot/state ")
        .split_whitespace()
        .map(String::from)
        .collect();
    // TOPIC TYPE SIZE PUB SUB RATE Hz
    assert_eq!(
        &st[1..5],
        ["ballbot/BallbotState/v2", "112", "1", "1"],
        "{s}"
    );
    let rate: f64 = st[5].parse().unwrap();
    assert!(rate > 200.0 && rate < 1500.0, "robot/state at {rate} Hz");
    let bt: Vec<String> = line("robot/ball_torque ")
        .split_whitespace()
        .map(String::from)
        .collect();
    assert_eq!(&bt[1..5], ["ballbot/BallTorque/v1", "80", "1", "1"], "{s}");
    assert!(s.contains("health/stub-plant"), "{s}");

    let o = env.tap(&["info", "robot/ball_torque"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    for want in [
        "type:    ballbot/BallTorque/v1 (80 bytes",
        "history 1, max buffer 256",
        "safe overflow yes",
        "torque_nm",
        "N m",
        "publishers:  stub-controller (pid",
        "subscribers: stub-plant (pid",
    ] {
        assert!(s.contains(want), "info lacks '{want}':\n{s}");
    }
}

#[test]
fn bad_input_is_named() {
    let mut env = Env::new("bad");
    // Nothing runs in the domain yet.
    let o = env.tap(&["list"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no running pipeline in domain"),
        "{}",
        stderr(&o)
    );
    let o = env.tap(&["echo", "robot/state", "-n", "1"]);
    assert!(
        !o.status.success() && stderr(&o).contains("no running pipeline"),
        "{}",
        stderr(&o)
    );
    env.pipeline();
    let o = env.tap(&["echo", "robot/stat", "-n", "1"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown topic 'robot/stat'")
            && stderr(&o).contains("did you mean: robot/state"),
        "{}",
        stderr(&o)
    );
    let o = env.tap(&["hz", "robot/state", "chair/odm"]);
    assert!(
        stderr(&o).contains("did you mean: chair/odom"),
        "{}",
        stderr(&o)
    );
    let o = env.tap(&["pub", "cmd/velocity", "{\"speed\": 1}", "--once"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown field 'speed'") && stderr(&o).contains("v_mps: f64"),
        "{}",
        stderr(&o)
    );
    // The same check as `tap serve` applies to a viewer's command.
    let o = env.tap(&["pub", "cmd/velocity", "{\"v_mps\": 3.0}", "--once"]);
    assert!(
        !o.status.success() && stderr(&o).contains("outside the teleop limits"),
        "{}",
        stderr(&o)
    );
    let o = env.tap(&["pub", "cmd/velocity", "{v_mps: 1}", "--once"]);
    assert!(
        stderr(&o).contains("bad JSON") && stderr(&o).contains("omega_radps"),
        "{}",
        stderr(&o)
    );
    let o = env.tap(&["echo", "robot/state", "-n", "1", "--field", "lean"]);
    assert!(
        stderr(&o).contains("'lean' is not a field") && stderr(&o).contains("lean_rad"),
        "{}",
        stderr(&o)
    );
    let o = env.tap(&["--domain", "bad domain", "list"]);
    assert!(stderr(&o).contains("invalid domain name"), "{}", stderr(&o));
}

#[test]
fn echo_decodes_human_json_and_fields() {
    let mut env = Env::new("echo");
    env.pipeline();
    let o = env.tap(&["echo", "robot/state", "-n", "5", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = json_lines(&stdout(&o));
    assert_eq!(v.len(), 5);
    let seqs: Vec<u64> = v
        .iter()
        .map(|m| m["header"]["seq"].as_u64().unwrap())
        .collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{seqs:?}");
    assert!(v[0]["lean_rad"].as_array().unwrap().len() == 2);

    let o = env.tap(&["echo", "robot/ball_torque", "-n", "2"]);
    let s = stdout(&o);
    assert!(
        s.contains("--- robot/ball_torque [ballbot/BallTorque/v1] seq"),
        "{s}"
    );
    assert!(s.contains("torque_nm: [") && s.contains("[N m]"), "{s}");

    let o = env.tap(&[
        "echo",
        "robot/ball_torque",
        "-n",
        "3",
        "--field",
        "header.seq",
    ]);
    let n: Vec<u64> = stdout(&o).lines().map(|l| l.parse().unwrap()).collect();
    assert_eq!(n.len(), 3);
    let o = env.tap(&["echo", "robot/state", "-n", "1", "--field", "lean_rad[0]"]);
    assert!(stdout(&o).trim().parse::<f64>().is_ok(), "{}", stdout(&o));
}

#[test]
fn hz_and_delay_measure_several_topics() {
    let mut env = Env::new("hz");
    env.pipeline();
    let o = env.tap(&[
        "hz",
        "robot/state",
        "robot/ball_torque",
        "--duration",
        "2",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Vec<Value> = json_lines(&stdout(&o))
        .into_iter()
        .filter(|l| l["final"] == true)
        .collect();
    assert_eq!(v.len(), 2);
    for l in &v {
        let r = l["rate_hz"].as_f64().unwrap();
        // Nominal 1 kHz (state) and one torque per state; a loaded 2-core box runs slower.
        assert!(r > 200.0 && r < 1500.0, "{l}");
        let (mn, mean, mx) = (
            l["min_ms"].as_f64().unwrap(),
            l["mean_ms"].as_f64().unwrap(),
            l["max_ms"].as_f64().unwrap(),
        );
        assert!(
            mn <= mean && mean <= mx && l["std_ms"].as_f64().unwrap() >= 0.0,
            "{l}"
        );
        eprintln!("hz: {l}");
    }
    let o = env.tap(&[
        "delay",
        "robot/state",
        "robot/ball_torque",
        "--duration",
        "2",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Vec<Value> = json_lines(&stdout(&o))
        .into_iter()
        .filter(|l| l["final"] == true)
        .collect();
    assert_eq!(v.len(), 2);
    for l in &v {
        let (p50, p99, mx) = (
            l["p50_ms"].as_f64().unwrap(),
            l["p99_ms"].as_f64().unwrap(),
            l["max_ms"].as_f64().unwrap(),
        );
        assert!(p50 > 0.0 && p50 < 50.0 && p50 <= p99 && p99 <= mx, "{l}");
        eprintln!("delay: {l}");
    }
    // Human form of both.
    let o = env.tap(&["hz", "robot/state", "--duration", "1.2"]);
    assert!(stdout(&o).contains("robot/state: rate "), "{}", stdout(&o));
}

#[test]
fn pub_reaches_a_subscriber_once_and_at_a_rate() {
    let mut env = Env::new("pub");
    env.pipeline();
    let (echo, rx) = env.spawn_tap(&["echo", "nav/goal", "-n", "1", "--json"]);
    wait_line(&rx, "waiting for one");
    let o = env.tap(&[
        "pub",
        "nav/goal",
        "{\"pose\": [1.5, -2.0, 0.5], \"tolerance_m\": 0.2}",
        "--once",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = echo.wait_with_output().unwrap();
    let v = json_lines(&stdout(&out));
    assert_eq!(v.len(), 1);
    assert_eq!(v[0]["pose"], serde_json::json!([1.5, -2.0, 0.5]));
    assert_eq!(v[0]["tolerance_m"], 0.2);
    assert_eq!(v[0]["header"]["seq"], 1);
    assert!(v[0]["header"]["wall_ns"].as_u64().unwrap() > 0);

    let (echo, rx) = env.spawn_tap(&["echo", "cmd/velocity", "-n", "5", "--field", "header.seq"]);
    wait_line(&rx, "waiting for one");
    let o = env.tap(&[
        "pub",
        "cmd/velocity",
        "{\"v_mps\": 0.3, \"source\": 4}",
        "--rate",
        "50",
        "-n",
        "5",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = echo.wait_with_output().unwrap();
    assert_eq!(
        stdout(&out).lines().collect::<Vec<_>>(),
        ["1", "2", "3", "4", "5"]
    );
}

/// record -> replay -> record gives the same messages; the mcap crate reads both, schemas and all.
#[test]
fn record_replay_record_roundtrip() {
    let mut env = Env::new("rrr");
    env.pipeline();
    let a = env.path("a.mcap");
    let b = env.path("b.mcap");
    let o = env.tap(&[
        "record",
        "-o",
        a.to_str().unwrap(),
        "robot/state",
        "robot/ball_torque",
        "--duration",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("robot/state"),
        "summary: {}",
        stdout(&o)
    );
    env.stop_pipeline();

    let (mut rec, rx) = env.spawn_tap(&[
        "record",
        "--wait",
        "-o",
        b.to_str().unwrap(),
        "robot/state",
        "robot/ball_torque",
    ]);
    wait_line(&rx, "recording 2 topic(s)");
    let o = env.tap(&["replay", a.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::thread::sleep(Duration::from_millis(300));
    signal(rec.id(), libc::SIGINT);
    let st = wait_timeout(&mut rec, Duration::from_secs(5));
    assert!(st.is_some_and(|s| s.success()), "record exit: {st:?}");

    let (ma, ea) = read_with_mcap(&a);
    let (mb, eb) = read_with_mcap(&b);
    assert!(ea.is_none() && eb.is_none(), "{ea:?} {eb:?}");
    assert!(ma.len() > 300, "only {} messages in 1 s", ma.len());
    for m in ma.iter().chain(&mb) {
        assert_eq!((m.2.as_str(), m.3.as_str()), ("jsonschema", "json"));
        assert!(m.1.starts_with("ballbot/"), "{}", m.1);
        assert_eq!(
            m.4,
            m.6["header"]["wall_ns"].as_u64().unwrap(),
            "log_time is the publish wall clock"
        );
        assert_eq!(
            m.5 as i64,
            m.6["header"]["stamp_ns"].as_i64().unwrap(),
            "publish_time is the stamp"
        );
    }
    // Same messages: everything but the wall-clock publish time, which replay re-stamps.
    let norm = |v: &[(String, String, String, String, u64, u64, Value)]| {
        let mut out: Vec<(String, String)> = v
            .iter()
            .map(|m| {
                let mut j = m.6.clone();
                j["header"]["wall_ns"] = Value::Null;
                (m.0.clone(), j.to_string())
            })
            .collect();
        out.sort();
        out
    };
    let (na, nb) = (norm(&ma), norm(&mb));
    assert_eq!(na.len(), nb.len(), "message counts differ");
    if na != nb {
        // Name the first difference, so a failure says what changed.
        let first = na.iter().zip(&nb).find(|(x, y)| x != y);
        panic!("the re-recording differs from the original; first difference: {first:?}");
    }
    // The summary section is there (finished cleanly) with both channels.
    let buf = std::fs::read(&b).unwrap();
    let sum = mcap::Summary::read(&buf).unwrap().expect("summary");
    let topics: Vec<&str> = sum.channels.values().map(|c| c.topic.as_str()).collect();
    assert!(topics.contains(&"robot/state") && topics.contains(&"robot/ball_torque"));
    assert_eq!(sum.stats.unwrap().message_count as usize, mb.len());
}

/// A recording killed with SIGKILL is readable up to its last flush, by the mcap crate and by
/// tap replay, which says where the file stops.
#[test]
fn sigkilled_recording_stays_readable() {
    let mut env = Env::new("kill");
    env.pipeline();
    let a = env.path("killed.mcap");
    let (mut rec, rx) = env.spawn_tap(&["record", "-o", a.to_str().unwrap(), "--all"]);
    wait_line(&rx, "recording");
    std::thread::sleep(Duration::from_millis(1200));
    signal(rec.id(), libc::SIGKILL);
    let _ = rec.wait();
    let (msgs, _err) = read_with_mcap(&a);
    // No footer and no summary. (Whether the message stream ends in an error depends on where
    // the last flush ended: at a record boundary it just stops; seen once in a full suite run.)
    let buf = std::fs::read(&a).unwrap();
    assert!(
        !matches!(mcap::Summary::read(&buf), Ok(Some(_))),
        "a killed recording has no footer"
    );
    let states = msgs.iter().filter(|m| m.0 == "robot/state").count();
    assert!(states > 200, "only {states} states survived");
    assert!(
        msgs.iter().any(|m| m.0.starts_with("health/")),
        "--all records health topics too"
    );
    env.stop_pipeline();
    // tap replay reports the damage and replays what is there.
    let o = env.tap(&[
        "replay",
        a.to_str().unwrap(),
        "--speed",
        "50",
        "--topics",
        "robot/ball_torque",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("stopped at byte"), "{}", stderr(&o));
    assert!(stdout(&o).contains("replayed"), "{}", stdout(&o));
    // A file cut in the middle of a record: same.
    let buf = std::fs::read(&a).unwrap();
    let cut = env.path("cut.mcap");
    std::fs::write(&cut, &buf[..buf.len() * 2 / 3 + 7]).unwrap();
    let o = env.tap(&[
        "replay",
        cut.to_str().unwrap(),
        "--speed",
        "50",
        "--topics",
        "robot/state",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("stopped at byte") && stderr(&o).contains("cut off"),
        "{}",
        stderr(&o)
    );
    let o = env.tap(&["replay", env.path("none.mcap").to_str().unwrap()]);
    assert!(
        !o.status.success() && stderr(&o).contains("none.mcap"),
        "{}",
        stderr(&o)
    );
}

/// A paused tap does not slow the publisher; what it missed is reported as drops.
#[test]
fn paused_tap_never_slows_the_publisher() {
    let mut env = Env::new("pause");
    env.pipeline();
    let seq_now = |env: &Env| -> u64 {
        let o = env.tap(&["echo", "robot/state", "-n", "2", "--field", "header.seq"]);
        stdout(&o).lines().last().unwrap().parse().unwrap()
    };
    let f = env.path("paused.mcap");
    let (mut rec, rx) = env.spawn_tap(&["record", "-o", f.to_str().unwrap(), "robot/state"]);
    wait_line(&rx, "recording");
    let (s0, t0) = (seq_now(&env), Instant::now());
    std::thread::sleep(Duration::from_millis(700));
    let (s1, t1) = (seq_now(&env), Instant::now());
    let before = (s1 - s0) as f64 / (t1 - t0).as_secs_f64();
    signal(rec.id(), libc::SIGSTOP);
    let (s2, t2) = (seq_now(&env), Instant::now());
    std::thread::sleep(Duration::from_millis(1500));
    let (s3, t3) = (seq_now(&env), Instant::now());
    let during = (s3 - s2) as f64 / (t3 - t2).as_secs_f64();
    signal(rec.id(), libc::SIGCONT);
    std::thread::sleep(Duration::from_millis(300));
    signal(rec.id(), libc::SIGINT);
    let out = {
        let st = wait_timeout(&mut rec, Duration::from_secs(5));
        assert!(st.is_some_and(|s| s.success()), "{st:?}");
        let mut s = String::new();
        rec.stdout.take().unwrap().read_to_string(&mut s).unwrap();
        s
    };
    eprintln!("publisher rate before pause {before:.0} Hz, while tap paused {during:.0} Hz");
    assert!(
        during > 0.6 * before,
        "publisher slowed from {before:.0} to {during:.0} Hz"
    );
    // 1.5 s at ~1 kHz against a 256-deep queue: most of it was dropped, and counted.
    let line = out
        .lines()
        .find(|l| l.starts_with("robot/state"))
        .unwrap_or_else(|| panic!("{out}"));
    let cols: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .map(|c| c.parse().unwrap())
        .collect();
    assert!(cols[1] > 200, "drops not counted: {line}");
    // The file agrees: its sequence gaps add up to the reported drops.
    let (msgs, err) = read_with_mcap(&f);
    assert!(err.is_none(), "{err:?}");
    let seqs: Vec<u64> = msgs
        .iter()
        .map(|m| m.6["header"]["seq"].as_u64().unwrap())
        .collect();
    let gaps: u64 = seqs.windows(2).map(|w| w[1].saturating_sub(w[0] + 1)).sum();
    assert_eq!((seqs.len() as u64, gaps), (cols[0], cols[1]), "{line}");
}

/// Unknown payload types are shown as hex with their type name, and replay recreates them.
#[test]
fn unknown_types_echo_as_hex() {
    let env = Env::new("hex");
    // A foreign recording: type not in our registry.
    let f = env.path("foreign.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&f).unwrap());
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .create(file)
            .unwrap();
        let sid = w
            .add_schema("other/Blob/v3", "jsonschema", b"{\"type\":\"object\"}")
            .unwrap();
        let meta = [
            ("type_name", "other/Blob/v3"),
            ("size", "4"),
            ("alignment", "1"),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let ch = w.add_channel(sid, "other/blob", "json", &meta).unwrap();
        for i in 0..20u64 {
            let data = format!(
                "{{\"type_name\":\"other/Blob/v3\",\"hex\":\"dead{:04x}\"}}",
                i
            );
            let h = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: i as u32,
                log_time: 1_000_000_000 + i * 50_000_000,
                publish_time: 0,
            };
            w.write_to_known_channel(&h, data.as_bytes()).unwrap();
        }
        w.finish().unwrap();
    }
    let (mut rep, _rx) = env.spawn_tap(&["replay", f.to_str().unwrap(), "--loop"]);
    let t0 = Instant::now();
    let mut s = String::new();
    while t0.elapsed() < Duration::from_secs(10) {
        let o = env.tap(&["echo", "other/blob", "-n", "2"]);
        s = stdout(&o);
        if o.status.success() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        s.contains("other/Blob/v3 (not registered), 4 bytes") && s.contains("dead00"),
        "{s}"
    );
    let o = env.tap(&["echo", "other/blob", "-n", "1", "--json"]);
    let v = json_lines(&stdout(&o));
    assert_eq!(v[0]["type_name"], "other/Blob/v3");
    assert!(v[0]["hex"].as_str().unwrap().starts_with("dead"));
    let o = env.tap(&["list"]);
    assert!(
        stdout(&o).contains("other/Blob/v3 (unknown)"),
        "{}",
        stdout(&o)
    );
    signal(rep.id(), libc::SIGTERM);
    assert!(wait_timeout(&mut rep, Duration::from_secs(5)).is_some_and(|s| s.success()));
}
