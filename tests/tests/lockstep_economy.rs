//! The lockstep protocol's savings (issue 19: idle ticks not announced, wake-ups not consumed
//! while polling) change how fast a run goes, never what it computes: the navigate pipeline
//! records the same bytes with them as with the plain protocol (`BALLBOT_LOCKSTEP_PLAIN=1`).

use e2e_tests::{Scratch, TestDomain, bin, workspace_root};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs `pipeline` in lockstep for `seconds` with `env`; returns the recording and the clock
/// master's log.
fn run(
    domain: &str,
    out: &std::path::Path,
    pipeline: &str,
    seconds: &str,
    env: &[(&str, &str)],
) -> (Vec<u8>, String) {
    let mut child = Command::new(bin("orchestrator"))
        .args([
            "run",
            pipeline,
            "--lockstep",
            "--duration",
            seconds,
            "--quiet",
            "--domain",
            domain,
            "--out",
            &out.to_string_lossy(),
        ])
        .current_dir(workspace_root())
        .env("BALLBOT_LOG", "info")
        .envs(env.iter().copied())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starting the orchestrator");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("orchestrator status") {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(300) {
            // SAFETY: our own child; SIGTERM lets it stop its services in order.
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            let _ = child.wait();
            panic!("{pipeline} did not finish within 300 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{pipeline} with {env:?} failed: {status}");
    let rec = std::fs::read(out.join("record.jsonl")).expect("recording");
    let log = std::fs::read_to_string(out.join("logs").join("sim.log")).unwrap_or_default();
    (rec, log)
}

/// (ticks run, ticks announced) from the clock master's end-of-run log line.
fn ticks(log: &str) -> (u64, u64) {
    let line = log
        .lines()
        .find(|l| l.contains("ticks run,"))
        .unwrap_or_else(|| panic!("no tick count in the sim's log:\n{log}"));
    let num = |after: &str| -> u64 {
        let i = line.find(after).expect("field") + after.len();
        line[..i]
            .rsplit(|c: char| !c.is_ascii_digit())
            .find(|w| !w.is_empty())
            .and_then(|w| w.parse().ok())
            .expect("a count")
    };
    (num(" ticks run"), num(" announced"))
}

#[test]
fn the_protocols_savings_keep_the_recording_byte_identical() {
    let d = TestDomain::new("econ");
    let plain = Scratch::new("econ-plain");
    let fast = Scratch::new("econ-fast");
    let pipeline = "config/pipelines/navigate.toml";
    let (a, log_a) = run(
        &d.name,
        &plain.0,
        pipeline,
        "8",
        &[("BALLBOT_LOCKSTEP_PLAIN", "1")],
    );
    let (b, log_b) = run(&d.name, &fast.0, pipeline, "8", &[]);
    // The savings were in effect: half the ticks (those no participant is due at) went
    // unannounced, while the plain protocol announced every one.
    let (run_a, ann_a) = ticks(&log_a);
    let (run_b, ann_b) = ticks(&log_b);
    assert_eq!(run_a, run_b, "both runs cover the same ticks");
    assert_eq!(ann_a, run_a, "the plain protocol announces every tick");
    assert!(
        ann_b < run_b * 3 / 4,
        "idle ticks were announced: {ann_b} of {run_b}"
    );
    let lines = a.iter().filter(|&&c| c == b'\n').count();
    assert!(
        lines > 1000,
        "the recording is too short to compare: {lines} lines"
    );
    assert!(
        a == b,
        "the recordings differ between the plain protocol and the savings (kept with BALLBOT_KEEP_SCRATCH=1 in {} and {})",
        plain.0.display(),
        fast.0.display()
    );
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}
