//! Benchmark: wall time of the navigation stack per 20 Hz tick on the lab scenario (the kinematic
//! closed loop of `planner::simulate`, which also evaluates the exact clearance), with the local
//! planner on one thread (the baseline, measured in the same run) and on `local.threads` threads.
//! The lockstep pipeline waits for every planner tick, so this cost bounds navigate's realtime factor.
//!
//! `cargo run --release -p planner --example tick_cost`
use planner::{NavConfig, SimConfig, lab_map, lab_scenario, simulate};
use std::time::Instant;

fn per_tick_us(cfg: &NavConfig) -> (f64, usize) {
    let s = lab_scenario();
    let t0 = Instant::now();
    let r = match simulate(
        &lab_map(),
        s.start_pose(),
        s.goal_pose(),
        cfg,
        &SimConfig::default(),
    ) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("tick_cost: the lab scenario failed: {e}");
            std::process::exit(1);
        }
    };
    let ticks = r.samples.len().max(1);
    (
        t0.elapsed().as_secs_f64() * 1e6 / ticks as f64,
        r.samples.len(),
    )
}

fn main() {
    let parallel = NavConfig::default();
    let mut serial = parallel;
    serial.local.threads = 1;
    let (mut best_1, mut best_n) = (f64::INFINITY, f64::INFINITY);
    for round in 1..=3 {
        let (t1, n1) = per_tick_us(&serial);
        let (tn, nn) = per_tick_us(&parallel);
        if n1 != nn {
            eprintln!(
                "tick_cost: {n1} ticks on one thread but {nn} on several: the choice differs"
            );
            std::process::exit(1);
        }
        println!(
            "round {round}: {n1} ticks; 1 thread {t1:.0} us/tick, {} threads {tn:.0} us/tick",
            parallel.local.threads
        );
        best_1 = best_1.min(t1);
        best_n = best_n.min(tn);
    }
    println!(
        "best: 1 thread {best_1:.0} us/tick, {} threads {best_n:.0} us/tick, ratio {:.2}",
        parallel.local.threads,
        best_n / best_1
    );
}
