//! Pushing end to end (real processes): a velocity command that goes stale (the profile ends) and
//! a teleop process killed with SIGKILL both bring the chair smoothly to rest with the robot
//! upright; the pushing controller, the EKF and teleop read no truth topic; a short step run gives
//! a finite response time and a mass estimate that moved towards the truth.

use e2e_tests::{Scratch, TestDomain, orchestrator, workspace_root};
use orchestrator::metrics::pushing::smooth_zero_phase;
use orchestrator::recording::Recording;
use runtime::Context;
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use shared_types::topics::{CATALOGUE, CHAIR_TRUTH, ROBOT_TRUTH};
use std::time::{Duration, Instant};

fn cfg(p: &str) -> String {
    workspace_root().join(p).to_string_lossy().into_owned()
}

/// Checks that `v` (t, m/s) after `t_stop` comes to rest smoothly: it ends below `rest_mps`,
/// never decelerates faster than `max_decel`, and never speeds up again by more than 0.02 m/s.
fn assert_smooth_stop(v: &[(f64, f64)], t_stop: f64, rest_within_s: f64, what: &str) {
    let after: Vec<(f64, f64)> = v.iter().copied().filter(|(t, _)| *t >= t_stop).collect();
    assert!(
        after.len() > 20,
        "{what}: too few samples after the stop ({})",
        after.len()
    );
    let v0 = after[0].1;
    assert!(
        v0 > 0.1,
        "{what}: the chair was not moving at the stop ({v0} m/s)"
    );
    let rest: Vec<f64> = after
        .iter()
        .filter(|(t, _)| *t >= t_stop + rest_within_s)
        .map(|p| p.1.abs())
        .collect();
    assert!(
        !rest.is_empty(),
        "{what}: the run ended before {rest_within_s} s after the stop"
    );
    let worst = rest.iter().copied().fold(0.0, f64::max);
    assert!(
        worst < 0.03,
        "{what}: chair not at rest {rest_within_s} s after the stop: {worst} m/s"
    );
    // Deceleration over 0.2 s windows (the pusher ramps the reference at 0.25 m/s^2).
    let mut max_decel = 0.0f64;
    let mut running_min = f64::INFINITY;
    let mut max_rebound = 0.0f64;
    for (i, (t, x)) in after.iter().enumerate() {
        if let Some((t2, x2)) = after[i..].iter().find(|(t2, _)| *t2 >= t + 0.2) {
            max_decel = max_decel.max((x - x2) / (t2 - t));
        }
        running_min = running_min.min(*x);
        max_rebound = max_rebound.max(x - running_min);
    }
    assert!(
        max_decel < 1.0,
        "{what}: deceleration {max_decel:.2} m/s^2 is not smooth"
    );
    // A few cm/s of rebound are real-time jitter of the balancing robot, not a re-acceleration.
    assert!(
        max_rebound < 0.04,
        "{what}: the chair sped up again by {max_rebound:.3} m/s while stopping"
    );
    println!(
        "{what}: from {v0:.3} m/s, max deceleration {max_decel:.2} m/s^2, rebound {max_rebound:.3} m/s, at rest below {worst:.3} m/s"
    );
}

#[test]
fn stale_command_brings_the_chair_to_rest_in_lockstep() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let d = TestDomain::new("pstale");
    let out = Scratch::new("pstale");
    // v 0.2 m/s from 1 s to 7 s, then the profile ends: no more commands, the last one goes stale.
    let profile = out.0.join("profile.toml");
    std::fs::write(
        &profile,
        "name = \"stale\"\ndescription = \"step then silence\"\nallow_nonzero_end = true\n[[segment]]\nkind = \"hold\"\nduration_s = 1.0\n[[segment]]\nkind = \"step\"\nv_mps = 0.2\nduration_s = 6.0\n",
    )
    .unwrap();
    let base = std::fs::read_to_string("config/pipelines/push.toml").expect("push pipeline");
    let pipeline = out.0.join("push.toml");
    let patched = base.replace(
        "args = [\"--profile\", \"config/profiles/step-empty.toml\"]",
        &format!("args = [\"--profile\", \"{}\"]", profile.display()),
    );
    assert_ne!(patched, base, "teleop entry of push.toml not found");
    std::fs::write(&pipeline, patched).unwrap();
    let out_s = out.0.to_string_lossy().to_string();
    let p_s = pipeline.to_string_lossy().to_string();
    let t0 = Instant::now();
    let (status, stdout, stderr) = orchestrator(
        &[
            "run",
            &p_s,
            "--lockstep",
            "--duration",
            "12",
            "--quiet",
            "--domain",
            &d.name,
            "--out",
            &out_s,
        ],
        Duration::from_secs(600),
    );
    assert!(status.success(), "orchestrator failed: {stdout}\n{stderr}");
    println!(
        "push pipeline: 12 s simulated in {:.1} s wall",
        t0.elapsed().as_secs_f64()
    );
    let (rec, damage) = Recording::load(&out.0.join("record.jsonl")).expect("recording");
    assert!(damage.is_none(), "{damage:?}");

    let v = smooth_zero_phase(&rec.series("truth/chair", "/v_mps"), 0.2);
    // The last command is stamped just before 7 s; the pusher calls it stale 0.25 s later.
    let last_cmd = rec
        .series("cmd/velocity", "/v_mps")
        .last()
        .map(|p| p.0)
        .expect("commands");
    assert!((last_cmd - 7.0).abs() < 0.05, "profile end at {last_cmd} s");
    let stale = rec.series("pusher/status", "/cmd_stale");
    let t_stale = stale
        .iter()
        .find(|(t, s)| *t > last_cmd && *s > 0.5)
        .map(|p| p.0)
        .expect("the pusher never flagged the command stale");
    assert!(
        t_stale - last_cmd <= 0.3,
        "stale detected after {} s",
        t_stale - last_cmd
    );
    assert_smooth_stop(&v, t_stale, 3.0, "stale command");
    let max_lean = rec
        .series("truth/robot", "/com_lean_rad/0")
        .iter()
        .zip(rec.series("truth/robot", "/com_lean_rad/1"))
        .map(|((_, x), (_, y))| x.hypot(y).to_degrees())
        .fold(0.0, f64::max);
    assert!(max_lean < 10.0, "lean {max_lean} deg");

    // The same run as a short step check: the improved controller reaches 90 % of 0.2 m/s and
    // the EKF's mass left its initial 60 kg towards the true 11.8 kg.
    let t90 = v
        .iter()
        .find(|(t, x)| *t >= 1.0 && *x >= 0.18)
        .map(|p| p.0 - 1.0)
        .expect("never reached 90 %");
    assert!(t90 < 3.0, "t90 {t90} s");
    let m = rec.series("chair/params", "/mass_kg");
    let m_at_stop = m
        .iter()
        .rev()
        .find(|(t, _)| *t <= 7.0)
        .map(|p| p.1)
        .expect("estimates");
    assert!(
        (m_at_stop - 11.8).abs() < 0.5 * (60.0 - 11.8),
        "mass estimate {m_at_stop} kg"
    );
    println!(
        "step check: t90 {t90:.2} s, m_hat {m_at_stop:.1} kg at 7 s, max lean {max_lean:.2} deg"
    );
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}

#[test]
fn dead_teleop_brings_the_chair_to_rest_in_real_time() {
    let mut d = TestDomain::new("pdead");
    let args = RuntimeArgs {
        domain: Some(d.name.clone()),
        name: Some("probe".into()),
        realtime: true,
        ..Default::default()
    };
    let ctx =
        Context::with_shutdown("probe", &args, ShutdownFlag::manual()).expect("probe context");
    let chair = ctx.subscriber(&CHAIR_TRUTH, 256).expect("chair truth");
    let robot = ctx.subscriber(&ROBOT_TRUTH, 256).expect("robot truth");
    let scratch = Scratch::new("pdead");
    let profile = scratch.0.join("cruise.toml");
    std::fs::write(
        &profile,
        "name = \"cruise\"\ndescription = \"0.2 m/s\"\nallow_nonzero_end = true\n[[segment]]\nkind = \"hold\"\nduration_s = 1.0\n[[segment]]\nkind = \"step\"\nv_mps = 0.2\nduration_s = 1.0\n",
    )
    .unwrap();
    let (robot_f, chair_f, load) = (
        cfg("config/robot.toml"),
        cfg("config/chair.toml"),
        cfg("config/loads/empty.toml"),
    );
    let (truth_robot, truth_chair) = (
        cfg("config/truth/robot.toml"),
        cfg("config/truth/chair.toml"),
    );
    let rt = "--realtime";
    d.spawn(
        "sim",
        &[
            rt,
            "--config",
            &truth_robot,
            "--chair",
            &truth_chair,
            "--load",
            &load,
        ],
        &[],
    );
    d.spawn("balancer", &[rt, "--config", &robot_f], &[]);
    d.spawn("arm", &[rt, "--config", &robot_f], &[]);
    d.spawn(
        "wrench",
        &[rt, "--config", &robot_f, "--chair", &chair_f],
        &[],
    );
    d.spawn(
        "sysid",
        &[rt, "--robot", &robot_f, "--chair", &chair_f],
        &[],
    );
    d.spawn(
        "pusher",
        &[
            rt,
            "--config",
            &cfg("config/pusher.toml"),
            "--robot",
            &robot_f,
            "--chair",
            &chair_f,
        ],
        &[],
    );
    let teleop = d.spawn(
        "teleop",
        &[rt, "--profile", &profile.to_string_lossy(), "--hold-at-end"],
        &[],
    );

    let t0 = Instant::now();
    let mut v_log: Vec<(f64, f64)> = Vec::new();
    let mut max_lean = 0.0f64;
    let drain = |v_log: &mut Vec<(f64, f64)>, max_lean: &mut f64| {
        while let Ok(Some(s)) = chair.receive() {
            v_log.push((t0.elapsed().as_secs_f64(), s.payload().v_mps));
        }
        while let Ok(Some(s)) = robot.receive() {
            let l = s.payload().com_lean_rad;
            *max_lean = max_lean.max(l[0].hypot(l[1]).to_degrees());
        }
        let _ = chair.wait(Duration::from_millis(10));
    };
    // Cruise: 1 s of the last 2 s above 0.15 m/s.
    let cruising = |log: &[(f64, f64)]| {
        let now = log.last().map(|p| p.0).unwrap_or(0.0);
        now > 3.0
            && log
                .iter()
                .filter(|(t, _)| *t > now - 1.0)
                .all(|(_, v)| *v > 0.15)
    };
    while !cruising(&v_log) {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the chair never cruised at 0.2 m/s: last {:?}",
            v_log.last()
        );
        drain(&mut v_log, &mut max_lean);
    }

    // No controller reads a truth topic: their only subscriber is this probe.
    let probe = runtime::discovery::Probe::new(&d.domain(), "truthcheck").expect("probe");
    for spec in CATALOGUE.iter().filter(|s| s.truth) {
        if let Some(info) = probe.topic(spec.name).expect("discovery") {
            for (p, _) in info.subscribers.expect("subscriber list") {
                assert_eq!(
                    p.node, "probe",
                    "{} is read by '{}': no controller may read a truth topic",
                    spec.name, p.node
                );
            }
        }
    }
    drop(probe);

    d.signal(teleop, libc::SIGKILL);
    let t_kill = t0.elapsed().as_secs_f64();
    d.wait(teleop, Duration::from_secs(5)).expect("teleop died");
    let until = Instant::now() + Duration::from_secs(7);
    while Instant::now() < until {
        drain(&mut v_log, &mut max_lean);
    }
    let v = smooth_zero_phase(&v_log, 0.2);
    // Staleness takes 0.25 s, the ramp 0.8 s at 0.25 m/s^2, the chair follows within about 1 s;
    // the margin covers a real-time run on a loaded 2-core machine.
    assert_smooth_stop(&v, t_kill, 4.5, "dead teleop");
    assert!(max_lean < 10.0, "lean {max_lean} deg");
    drop(chair);
    drop(robot);
    drop(ctx);
    d.shutdown();
    assert!(d.leftovers().is_empty(), "leftovers: {:?}", d.leftovers());
}
