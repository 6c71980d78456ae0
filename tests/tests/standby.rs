//! Hot standby (issue 15): a balancer with `standby = true` SIGKILLed in real time. Its standby
//! takes over at the next tick by itself: at most one torque tick is missed and the lean moves by
//! no more than 0.2 deg; the supervisor promotes it and starts a new standby; a standby that dies
//! is restarted as standby without touching the primary.

use e2e_tests::{Scratch, TestDomain, service};
use orchestrator::recording::Recording;
use std::time::{Duration, Instant};

/// (stamp [ns], generation) of every robot/ball_torque message, by stamp.
fn torques(rec: &Recording) -> Vec<(i64, u64)> {
    let mut t: Vec<(i64, u64)> = rec
        .topic("robot/ball_torque")
        .iter()
        .filter_map(|(_, m)| {
            let h = &m["header"];
            Some((h["stamp_ns"].as_i64()?, h["generation"].as_u64()?))
        })
        .collect();
    t.sort();
    t
}

/// (stamp [ns], body lean [deg], the two planes combined) of every truth/robot message.
fn leans(rec: &Recording) -> Vec<(i64, f64)> {
    rec.topic("truth/robot")
        .iter()
        .filter_map(|(_, m)| {
            let x = m["lean_rad"][0].as_f64()?;
            let y = m["lean_rad"][1].as_f64()?;
            Some((m["header"]["stamp_ns"].as_i64()?, x.hypot(y).to_degrees()))
        })
        .collect()
}

fn max_lean(l: &[(i64, f64)], from: i64, to: i64) -> f64 {
    l.iter()
        .filter(|p| p.0 >= from && p.0 < to)
        .map(|p| p.1)
        .fold(f64::NAN, f64::max)
}

// Long: one scenario in order (start, standby death, primary kill, stop, the recording's figures).
#[test]
fn a_killed_balancer_is_replaced_by_its_hot_standby_within_a_tick() {
    let mut d = TestDomain::new("standby");
    let s = Scratch::new("standby");
    let orch = d.spawn_realtime_run("config/pipelines/balance.toml", 14, &s.0);
    let st = d.wait_status(Duration::from_secs(30), |st| {
        let b = service(st, "balancer");
        b["state"] == "running" && b["standby_pid"].as_u64().is_some()
    });
    let b = service(&st, "balancer");
    let (primary, standby) = (
        b["pid"].as_u64().unwrap(),
        b["standby_pid"].as_u64().unwrap(),
    );

    // A standby that dies is restarted as standby; the primary is not touched.
    std::thread::sleep(Duration::from_secs(1));
    unsafe { libc::kill(standby as i32, libc::SIGKILL) };
    let st = d.wait_status(Duration::from_secs(10), |st| {
        let b = service(st, "balancer");
        b["standby_pid"].as_u64().is_some_and(|p| p != standby)
    });
    let b = service(&st, "balancer");
    assert_eq!(b["pid"].as_u64(), Some(primary), "{st}");
    assert_eq!(b["restarts"], 0, "{st}");
    let standby = b["standby_pid"].as_u64().unwrap();
    let generation = b["generation"].as_u64().unwrap();

    // The robot stands; kill the primary once the new standby has run a while.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(100));
    }
    unsafe { libc::kill(primary as i32, libc::SIGKILL) };
    let st = d.wait_status(Duration::from_secs(10), |st| {
        let b = service(st, "balancer");
        b["pid"].as_u64() == Some(standby)
            && b["restarts"] == 1
            && b["standby_pid"].as_u64().is_some_and(|p| p != standby)
    });
    let promoted = service(&st, "balancer")["generation"].as_u64().unwrap();
    assert!(promoted > generation, "{st}");

    let log = d.expect_clean_exit(orch, &s.0, Duration::from_secs(60));
    assert!(log.contains("its hot standby"), "{log}");
    let blog = std::fs::read_to_string(s.0.join("logs/balancer.log")).unwrap_or_default();
    assert!(blog.contains("is gone, took over"), "balancer log:\n{blog}");

    let (rec, _) = Recording::load(&s.0.join("record.jsonl")).expect("recording");
    let t = torques(&rec);
    let last_old = t
        .iter()
        .filter(|x| x.1 == generation)
        .map(|x| x.0)
        .max()
        .expect("torques of the killed primary");
    let first_new = t
        .iter()
        .filter(|x| x.1 == promoted)
        .map(|x| x.0)
        .min()
        .expect("torques of the standby");
    // At most one missed 2 ms torque tick across the takeover (a duplicate is harmless: the sim
    // takes the latest).
    assert!(
        first_new - last_old <= 2 * 2_000_000,
        "torque gap at the takeover: {last_old} -> {first_new} ({:.2} ms)",
        (first_new - last_old) as f64 * 1e-6
    );
    // Nothing published by the standby before the primary was gone.
    assert!(
        t.iter()
            .all(|x| x.1 != promoted || x.0 > last_old - 2_000_000),
        "the standby published while muted"
    );
    // The lean moves by at most 0.2 deg over the second after the kill.
    let l = leans(&rec);
    let before = max_lean(&l, first_new - 1_000_000_000, first_new);
    let after = max_lean(&l, first_new, first_new + 1_000_000_000);
    assert!(
        before.is_finite() && after.is_finite(),
        "no lean around the kill"
    );
    assert!(
        after - before <= 0.2,
        "lean excursion {:.3} deg (max {after:.3} after vs {before:.3} before)",
        after - before
    );
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}
