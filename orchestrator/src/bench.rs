//! `restart-bench`: SIGKILL a service 20 times in a running real-time pipeline and measure the
//! time from the kill to the new instance's first published message; then hot-swap it and measure
//! the largest gap between consecutive outputs and the missed / duplicated ticks; then, in a second
//! pipeline where the same service has a hot standby (`standby = true`), SIGKILL its primary 30
//! times and measure the time from the kill to the standby's first output and the ticks missed
//! across each takeover. Writes `target/bench/restart.json`.

use crate::error::{Error, Result};
use crate::recording::quantile;
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use runtime::{Context, Domain};
use shared_types::BallTorque;
use shared_types::control::{ControlReply, ControlRequest, PipelineStatus};
use shared_types::topics::BALL_TORQUE;
use std::path::PathBuf;
use std::time::{Duration, Instant};

const KILLS: usize = 20;
const TAKEOVERS: usize = 30;
/// The swapped service runs on a fixed 500 Hz grid, so a missed tick is a missing 2 ms stamp.
const PERIOD_NS: i64 = 2_000_000;

fn status(domain: &Domain) -> Result<PipelineStatus> {
    match runtime::control::request(domain, &ControlRequest::Status, Duration::from_secs(3)) {
        Ok(ControlReply::Status { status }) => Ok(status),
        Ok(other) => Err(Error::invalid(format!(
            "the orchestrator's status request got the answer {other:?}"
        ))),
        Err(e) => Err(Error::runtime("asking the pipeline's status")(e)),
    }
}

fn controller(st: &PipelineStatus) -> (u64, u64) {
    st.service("stub-controller")
        .map(|s| (s.pid.unwrap_or(0) as u64, s.generation as u64))
        .unwrap_or((0, 0))
}

pub fn restart_main() -> std::process::ExitCode {
    runtime::logging::init("restart-bench");
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("restart-bench: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// The stub pipeline with a periodic 500 Hz controller, room for the 20 restarts and the control
/// loops under SCHED_FIFO, written into `dir`.
fn bench_pipeline(dir: &std::path::Path, standby: &str) -> Result<PathBuf> {
    let stub = std::path::Path::new("config/stub.toml");
    let mut cfg = std::fs::read_to_string(stub)
        .map_err(Error::io("reading (run from the repository root)", stub))?;
    cfg = cfg.replace(
        "record = [\"robot/state\", \"robot/ball_torque\"]",
        "record = []",
    );
    cfg = cfg.replace(
        "args = [\"--kp\", \"200\", \"--kd\", \"20\"]",
        "args = [\"--kp\", \"200\", \"--kd\", \"20\", \"--periodic\"]\nmax_restarts = 100\nrestart_window_s = 60.0\nbackoff_initial_ms = 0\nbackoff_max_ms = 0\nrt_priority = 60",
    );
    // As the shipped pipelines run their control loops: SCHED_FIFO, so other load on the
    // machine does not make the swapped service miss ticks for reasons other than the swap.
    cfg = cfg.replace(
        "bin = \"stub-plant\"\nrate_hz = 1000.0",
        "bin = \"stub-plant\"\nrate_hz = 1000.0\nrt_priority = 60",
    );
    if !cfg.contains("--periodic") || cfg.matches("rt_priority").count() != 2 {
        return Err(Error::invalid(
            "config/stub.toml changed: update restart-bench's edits of it",
        ));
    }
    if !standby.is_empty() {
        cfg = cfg.replace(
            "backoff_max_ms = 0\nrt_priority = 60",
            &format!("backoff_max_ms = 0\nrt_priority = 60\nstandby = {standby}"),
        );
        if !cfg.contains("standby = ") {
            return Err(Error::invalid(
                "config/stub.toml changed: update restart-bench's edits of it",
            ));
        }
    }
    let cfg_path = dir.join("pipeline.toml");
    std::fs::write(&cfg_path, cfg).map_err(Error::io("writing", &cfg_path))?;
    Ok(cfg_path)
}

/// Runs the bench's pipeline (with a hot standby for the controller or not) in its own domain
/// and folder while `f` measures it; stops it by pid and removes the domain.
fn with_pipeline<R>(tag: &str, standby: &str, f: impl FnOnce(&Domain) -> Result<R>) -> Result<R> {
    let domain_name = format!("rbench{}{tag}", std::process::id());
    let domain = Domain::new(&domain_name).map_err(Error::runtime("the bench's domain"))?;
    let dir = PathBuf::from(format!("target/bench/restart-run{tag}"));
    std::fs::create_dir_all(&dir).map_err(Error::io("creating", &dir))?;
    let cfg_path = bench_pipeline(&dir, standby)?;
    let mut orch = crate::launch::spawn_orchestrator(
        &[
            "run",
            &cfg_path.to_string_lossy(),
            "--quiet",
            "--domain",
            &domain_name,
            "--out",
            &dir.to_string_lossy(),
        ],
        &[],
        &dir.join("orchestrator.log"),
    )?;
    let result = f(&domain);
    // SAFETY: our own child; SIGTERM stops the pipeline in order.
    unsafe { libc::kill(orch.id() as i32, libc::SIGTERM) };
    let _ = orch.wait();
    let _ = domain.remove_all();
    result
}

fn run() -> Result<()> {
    let (respawns, gap_ms, missed, duplicated, missed_elsewhere) =
        with_pipeline("", "", |d| measure(d, false))?;
    let (restarts, ..) = with_pipeline("p", "\"spare\"", |d| measure(d, true))?;
    let takeovers = with_pipeline("s", "true", measure_takeovers)?;
    let ms: Vec<f64> = restarts.iter().map(|d| d * 1e3).collect();
    let respawn_ms: Vec<f64> = respawns.iter().map(|d| d * 1e3).collect();
    let take_ms: Vec<f64> = takeovers.iter().map(|t| t.ms).collect();
    let take_missed_max = takeovers.iter().map(|t| t.missed).max().unwrap_or(0);
    let take_missed_total: u64 = takeovers.iter().map(|t| t.missed).sum();
    let take_dup: u64 = takeovers.iter().map(|t| t.duplicated).sum();
    let excess_us: Vec<f64> = takeovers.iter().map(|t| t.first_output_excess_us).collect();
    let json = serde_json::json!({
        "restart_p50_ms": quantile(&ms, 0.5),
        "restart_p99_ms": quantile(&ms, 0.99),
        "restart_max_ms": ms.iter().cloned().fold(0.0, f64::max),
        "restart_samples": ms.len(),
        "restart_mode": "pre-started spare (standby = \"spare\")",
        "respawn_p50_ms": quantile(&respawn_ms, 0.5),
        "respawn_p99_ms": quantile(&respawn_ms, 0.99),
        "respawn_max_ms": respawn_ms.iter().cloned().fold(0.0, f64::max),
        "swap_gap_max_ms": gap_ms,
        "swap_missed_ticks": missed,
        "swap_duplicated_ticks": duplicated,
        "missed_ticks_elsewhere": missed_elsewhere,
        "nominal_period_ms": PERIOD_NS as f64 * 1e-6,
        "standby_takeover_p50_ms": quantile(&take_ms, 0.5),
        "standby_takeover_p99_ms": quantile(&take_ms, 0.99),
        "standby_takeover_max_ms": take_ms.iter().cloned().fold(0.0, f64::max),
        "standby_takeover_samples": take_ms.len(),
        "standby_missed_ticks": take_missed_max,
        "standby_missed_ticks_total": take_missed_total,
        "standby_duplicated_ticks": take_dup,
        "standby_first_output_excess_p50_us": quantile(&excess_us, 0.5),
        "standby_first_output_excess_max_us": excess_us.iter().cloned().fold(f64::MIN, f64::max),
    });
    println!(
        "cold restart by a new process after SIGKILL ({} kills): p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        respawn_ms.len(),
        json["respawn_p50_ms"].as_f64().unwrap_or(0.0),
        json["respawn_p99_ms"].as_f64().unwrap_or(0.0),
        json["respawn_max_ms"].as_f64().unwrap_or(0.0)
    );
    println!(
        "cold restart by a pre-started spare after SIGKILL ({} kills): p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms (target p99 <= 20 ms)",
        ms.len(),
        json["restart_p50_ms"].as_f64().unwrap_or(0.0),
        json["restart_p99_ms"].as_f64().unwrap_or(0.0),
        json["restart_max_ms"].as_f64().unwrap_or(0.0)
    );
    println!(
        "hot-swap: largest gap between outputs {gap_ms:.2} ms (nominal {:.1} ms), missed ticks at the switch {missed}, duplicated ticks {duplicated} (target 0 / 0); ticks missed elsewhere in the window (overruns, not the swap) {missed_elsewhere}",
        PERIOD_NS as f64 * 1e-6
    );
    println!(
        "hot standby takeover after SIGKILL of the primary ({} kills): p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms (target p99 <= 2 ms); missed ticks per takeover at most {take_missed_max} (target <= 1), {take_missed_total} in all; ticks published by both {take_dup}; the standby's first output after its tick, beyond the primary's usual: p50 {:.0} us, max {:.0} us",
        take_ms.len(),
        json["standby_takeover_p50_ms"].as_f64().unwrap_or(0.0),
        json["standby_takeover_p99_ms"].as_f64().unwrap_or(0.0),
        json["standby_takeover_max_ms"].as_f64().unwrap_or(0.0),
        json["standby_first_output_excess_p50_us"]
            .as_f64()
            .unwrap_or(0.0),
        json["standby_first_output_excess_max_us"]
            .as_f64()
            .unwrap_or(0.0),
    );
    let out = PathBuf::from("target/bench/restart.json");
    std::fs::write(&out, serde_json::to_string_pretty(&json).expect("json"))
        .map_err(Error::io("writing", &out))?;
    println!("wrote {}", out.display());
    Ok(())
}

/// Restart times [s]; the swap's largest output gap [ms], ticks missed and duplicated across the
/// switch (from the old instance's last output to the new one's first), and ticks missed
/// elsewhere in the recorded window.
type Measured = (Vec<f64>, f64, u64, u64, u64);

fn measure(domain: &Domain, spare: bool) -> Result<Measured> {
    let args = RuntimeArgs {
        domain: Some(domain.name().into()),
        name: Some("probe".into()),
        ..Default::default()
    };
    let t0 = Instant::now();
    let st = loop {
        if let Ok(st) = status(domain)
            && controller(&st).0 != 0
        {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(20) {
            return Err(Error::service_msg(
                "stub-controller",
                "the pipeline did not come up within 20 s",
            ));
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let ctx = Context::with_shutdown("probe", &args, ShutdownFlag::manual())
        .map_err(Error::runtime("the bench's probe node"))?;
    let sub = ctx
        .subscriber(&BALL_TORQUE, 256)
        .map_err(Error::runtime("subscribing to robot/ball_torque"))?;
    let (hname, hqos) = shared_types::topics::health_topic("stub-controller");
    let health = ctx
        .subscriber_named::<shared_types::Health>(&hname, &hqos, 64)
        .map_err(Error::runtime(format!("subscribing to {hname}")))?;
    std::thread::sleep(Duration::from_millis(500));
    let (restarts, ready) = measure_restarts(domain, &st, &sub, &health, spare)?;
    if spare {
        // The swap is measured once, in the pipeline without a spare.
        return Ok((restarts, 0.0, 0, 0, 0));
    }
    let outputs = record_swap(domain, &sub)?;
    let (gap_ms, missed, duplicated, missed_elsewhere) = swap_ticks(&outputs)?;
    if !ready.is_empty() {
        println!(
            "  of which kill -> new instance up with its ports open: p50 {:.1} ms, max {:.1} ms",
            quantile(&ready, 0.5),
            ready.iter().cloned().fold(0.0, f64::max)
        );
    }
    Ok((restarts, gap_ms, missed, duplicated, missed_elsewhere))
}

/// A failed receive or wait on the probe's subscribers.
fn probe() -> impl FnOnce(runtime::Error) -> Error {
    Error::runtime("the bench's probe reading the pipeline")
}

/// SIGKILLs the controller KILLS times: each time from the kill to the new instance's first
/// output [s], and to its first health message (process up, ports open) [ms].
fn measure_restarts(
    domain: &Domain,
    st: &PipelineStatus,
    sub: &runtime::Subscriber<BallTorque>,
    health: &runtime::Subscriber<shared_types::Health>,
    spare: bool,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let (mut pid, mut generation) = controller(st);
    let (mut restarts, mut ready) = (Vec::new(), Vec::new());
    for _ in 0..KILLS {
        if spare {
            (pid, generation) = wait_for_standby(domain)?;
            std::thread::sleep(Duration::from_millis(300));
        }
        random_phase();
        while sub.receive().map_err(probe())?.is_some() {}
        let kill_wall = runtime::clock::wall_ns();
        // SAFETY: a pid the orchestrator reported for its own child.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut first = None;
        while first.is_none() && Instant::now() < deadline {
            sub.wait(Duration::from_millis(20)).map_err(probe())?;
            while let Some(s) = sub.receive().map_err(probe())? {
                let h = s.payload().header;
                if u64::from(h.generation) > generation && first.is_none() {
                    first = Some(h.wall_ns);
                }
            }
        }
        let f = first.ok_or_else(|| {
            Error::service_msg(
                "stub-controller",
                "no message from the restarted instance within 5 s",
            )
        })?;
        restarts.push(f.saturating_sub(kill_wall) as f64 * 1e-9);
        // The new instance's first health message marks "process up, ports open".
        while let Some(h) = health.receive().map_err(probe())? {
            if u64::from(h.payload().header.generation) > generation {
                ready.push(h.payload().header.wall_ns.saturating_sub(kill_wall) as f64 * 1e-6);
                break;
            }
        }
        while health.receive().map_err(probe())?.is_some() {}
        std::thread::sleep(Duration::from_millis(200));
        let st = status(domain)?;
        (pid, generation) = controller(&st);
    }
    Ok((restarts, ready))
}

/// Hot-swaps the controller while recording every output: (stamp, wall time, generation), until
/// 300 ms after the swap finished.
fn record_swap(
    domain: &Domain,
    sub: &runtime::Subscriber<BallTorque>,
) -> Result<Vec<(i64, u64, u32)>> {
    while sub.receive().map_err(probe())?.is_some() {}
    let id = runtime::control::start_swap(domain, "stub-controller", None, &[])
        .map_err(Error::runtime("requesting the swap"))?
        .map_err(|why| Error::invalid(format!("swap refused: {why}")))?;
    let mut outputs: Vec<(i64, u64, u32)> = Vec::new();
    let t0 = Instant::now();
    let mut done_at = None;
    while done_at.is_none_or(|t: Instant| t.elapsed() < Duration::from_millis(300)) {
        sub.wait(Duration::from_millis(10)).map_err(probe())?;
        while let Some(s) = sub.receive().map_err(probe())? {
            let m: &BallTorque = s.payload();
            outputs.push((m.header.stamp_ns, m.header.wall_ns, m.header.generation));
        }
        if done_at.is_none()
            && let Some((swapped, message)) = runtime::control::swap_result(domain, id)
                .map_err(Error::runtime("asking the swap's result"))?
        {
            if !swapped {
                return Err(Error::service_msg(
                    "stub-controller",
                    format!("swap failed: {message}"),
                ));
            }
            done_at = Some(Instant::now());
        }
        if t0.elapsed() > Duration::from_secs(30) {
            return Err(Error::service_msg(
                "stub-controller",
                "swap did not finish in 30 s",
            ));
        }
    }
    Ok(outputs)
}

/// The swap's largest output gap [ms], ticks missed and duplicated across the switch (outputs
/// of different generations), and ticks missed elsewhere in the window.
fn swap_ticks(outputs: &[(i64, u64, u32)]) -> Result<(f64, u64, u64, u64)> {
    let mut outputs = outputs.to_vec();
    outputs.sort_by_key(|o| (o.0, o.2));
    let mut gap_ns = 0u64;
    let (mut missed, mut duplicated, mut missed_elsewhere) = (0u64, 0u64, 0u64);
    for w in outputs.windows(2) {
        gap_ns = gap_ns.max(w[1].1.saturating_sub(w[0].1));
        let d = w[1].0 - w[0].0;
        let lost = if d > PERIOD_NS {
            (d / PERIOD_NS - 1) as u64
        } else {
            0
        };
        if d == 0 {
            duplicated += 1;
        } else if w[1].2 != w[0].2 {
            missed += lost;
        } else {
            missed_elsewhere += lost;
        }
    }
    let gens: std::collections::BTreeSet<u32> = outputs.iter().map(|o| o.2).collect();
    if gens.len() < 2 {
        return Err(Error::service_msg(
            "stub-controller",
            format!("the swap's outputs came from generations {gens:?} only"),
        ));
    }
    Ok((gap_ns as f64 * 1e-6, missed, duplicated, missed_elsewhere))
}

/// Sleeps 0-2 ms (one controller period), drawn from the clock: the probe wakes in step with the
/// controller's outputs, and a kill always right after a tick would measure one phase only.
fn random_phase() {
    let x = runtime::clock::wall_ns().wrapping_mul(6_364_136_223_846_793_005) >> 33;
    std::thread::sleep(Duration::from_nanos(x % PERIOD_NS as u64));
}

/// The controller's primary and hot standby pids and the primary's generation.
fn primary_and_standby(st: &PipelineStatus) -> (u64, Option<u32>, u64) {
    st.service("stub-controller")
        .map(|s| {
            (
                s.pid.unwrap_or(0) as u64,
                s.standby_pid,
                s.generation as u64,
            )
        })
        .unwrap_or((0, None, 0))
}

/// Waits until the controller runs with a hot standby: (primary pid, its generation).
fn wait_for_standby(domain: &Domain) -> Result<(u64, u64)> {
    let t0 = Instant::now();
    loop {
        if let Ok(st) = status(domain)
            && let (pid, Some(_), generation) = primary_and_standby(&st)
            && pid != 0
        {
            return Ok((pid, generation));
        }
        if t0.elapsed() > Duration::from_secs(20) {
            return Err(Error::service_msg(
                "stub-controller",
                "no hot standby came up within 20 s",
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// SIGKILLs the controller's primary TAKEOVERS times, each once its (new) standby has run for a
/// while.
fn measure_takeovers(domain: &Domain) -> Result<Vec<Takeover>> {
    let args = RuntimeArgs {
        domain: Some(domain.name().into()),
        name: Some("probe".into()),
        ..Default::default()
    };
    wait_for_standby(domain)?;
    let ctx = Context::with_shutdown("probe", &args, ShutdownFlag::manual())
        .map_err(Error::runtime("the bench's probe node"))?;
    let sub = ctx
        .subscriber(&BALL_TORQUE, 256)
        .map_err(Error::runtime("subscribing to robot/ball_torque"))?;
    let mut out = Vec::new();
    for _ in 0..TAKEOVERS {
        let (pid, generation) = wait_for_standby(domain)?;
        // The standby's start-up (a process on a 2-core machine) and first syncs are over.
        std::thread::sleep(Duration::from_millis(400));
        random_phase();
        let mut outputs: Vec<(i64, u64, u32)> = Vec::new();
        while let Some(s) = sub.receive().map_err(probe())? {
            let h = s.payload().header;
            outputs.push((h.stamp_ns, h.wall_ns, h.generation));
        }
        let kill_wall = runtime::clock::wall_ns();
        // SAFETY: a pid the orchestrator reported for its own child.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut first: Option<Instant> = None;
        while first.is_none_or(|t| t.elapsed() < Duration::from_millis(20)) {
            if Instant::now() > deadline {
                return Err(Error::service_msg(
                    "stub-controller",
                    "no output from the hot standby within 5 s of the kill",
                ));
            }
            sub.wait(Duration::from_millis(5)).map_err(probe())?;
            while let Some(s) = sub.receive().map_err(probe())? {
                let h = s.payload().header;
                outputs.push((h.stamp_ns, h.wall_ns, h.generation));
                if u64::from(h.generation) > generation && first.is_none() {
                    first = Some(Instant::now());
                }
            }
        }
        out.push(takeover_ticks(&outputs, generation as u32, kill_wall)?);
    }
    Ok(out)
}

/// One takeover, measured from the outputs around it.
#[derive(Debug, Clone, Copy)]
struct Takeover {
    /// From the kill to the first output of a newer generation [ms].
    ms: f64,
    /// Ticks missing between the old generation's last output and the new one's first.
    missed: u64,
    /// Ticks published by both.
    duplicated: u64,
    /// How much later after its tick the standby's first output came than the primary's outputs
    /// usually did (their median) [us]: the part of a takeover that is not the wait for the tick.
    first_output_excess_us: f64,
}

/// One takeover from its outputs (stamp, wall time, generation).
fn takeover_ticks(outputs: &[(i64, u64, u32)], old: u32, kill_wall: u64) -> Result<Takeover> {
    let last_old = outputs.iter().filter(|o| o.2 == old).map(|o| o.0).max();
    let first_new = outputs
        .iter()
        .filter(|o| o.2 > old)
        .min_by_key(|o| o.1)
        .copied();
    let (Some(last_old), Some(first_new)) = (last_old, first_new) else {
        return Err(Error::service_msg(
            "stub-controller",
            "a takeover without outputs of both the primary and the standby",
        ));
    };
    let d = first_new.0 - last_old;
    let missed = if d > PERIOD_NS {
        (d / PERIOD_NS - 1) as u64
    } else {
        0
    };
    let new_stamps: std::collections::BTreeSet<i64> =
        outputs.iter().filter(|o| o.2 > old).map(|o| o.0).collect();
    let duplicated = outputs
        .iter()
        .filter(|o| o.2 == old && new_stamps.contains(&o.0))
        .count() as u64;
    // Wall time minus stamp: the clocks' offset plus the output's latency after its tick.
    let mut old_latency: Vec<i64> = outputs
        .iter()
        .filter(|o| o.2 == old)
        .map(|o| o.1 as i64 - o.0)
        .collect();
    old_latency.sort_unstable();
    let usual = old_latency[old_latency.len() / 2];
    Ok(Takeover {
        ms: first_new.1.saturating_sub(kill_wall) as f64 * 1e-6,
        missed,
        duplicated,
        first_output_excess_us: (first_new.1 as i64 - first_new.0 - usual) as f64 * 1e-3,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_takeover_counts_the_ticks_between_the_two_instances() {
        let p = PERIOD_NS;
        // Primary (generation 3) up to tick 10, standby (4) from tick 12: tick 11 missed.
        let mut o: Vec<(i64, u64, u32)> = (5..=10).map(|k| (k * p, (k * p) as u64, 3)).collect();
        o.extend((12..=14).map(|k| (k * p, (k * p + 50_000) as u64, 4)));
        let t = takeover_ticks(&o, 3, (10 * p + 500_000) as u64).unwrap();
        assert_eq!((t.missed, t.duplicated), (1, 0));
        assert!(
            (t.ms - (2.0 * p as f64 * 1e-6 - 0.45)).abs() < 1e-9,
            "{t:?}"
        );
        // The primary's outputs came at their tick, the standby's 50 us after it.
        assert!((t.first_output_excess_us - 50.0).abs() < 1e-9, "{t:?}");
        // The standby repeats the primary's last tick: no miss, one duplicate.
        let mut o: Vec<(i64, u64, u32)> = (5..=10).map(|k| (k * p, (k * p) as u64, 3)).collect();
        o.extend((10..=12).map(|k| (k * p, (k * p + 10) as u64, 4)));
        let t = takeover_ticks(&o, 3, 0).unwrap();
        assert_eq!((t.missed, t.duplicated), (0, 1));
        // Only the primary published: an error, not a figure.
        assert!(takeover_ticks(&o[..6], 3, 0).is_err());
    }
}
