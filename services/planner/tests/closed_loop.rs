//! Closed-loop acceptance: the navigator drives a lagging unicycle (tau = 1 s) to the goal on the lab map
//! and on 20 seeded random maps with zero footprint collisions (exact geometry) and positive clearance.
//! Slow in debug builds; `cargo test --release -p planner` runs them in seconds.

use planner::{NavConfig, NavState, SimConfig, lab_map, lab_scenario, random_map, simulate};

fn summary(name: &str, r: &planner::SimReport) -> String {
    format!(
        "{name}: success {} state {:?} t_goal {:?} s, travelled {:.2} m, A* {:.2} m, ratio {:.3}, plan {:.2} m, ratio {:.3}, \
         min clearance {:.3} m, collisions {}, peak accel v {:.3} m/s^2 omega {:.3} rad/s^2 total {:.3} m/s^2, \
         max cmd dv {:.4} dw {:.4}, final err {:.3} m {:.3} rad, replans {}",
        r.success,
        r.final_state,
        r.time_to_goal_s,
        r.travelled_m,
        r.astar_length_m,
        r.path_ratio,
        r.plan_length_m,
        r.plan_ratio,
        r.min_clearance_m,
        r.collision_ticks,
        r.peak_accel_v_mps2,
        r.peak_accel_omega_radps2,
        r.peak_accel_mps2,
        r.max_cmd_dv_mps,
        r.max_cmd_domega_radps,
        r.final_xy_error_m,
        r.final_yaw_error_rad,
        r.replans
    )
}

fn check_limits(r: &planner::SimReport, cfg: &NavConfig) {
    let dt = cfg.local.dt_s();
    assert!(r.max_cmd_dv_mps <= cfg.local.accel_v_mps2 * dt + 1e-12);
    assert!(r.max_cmd_domega_radps <= cfg.local.accel_omega_radps2 * dt + 1e-12);
    assert!(r.min_cmd_v_mps >= 0.0, "reversing command");
    for s in &r.samples {
        assert!(s.cmd_v_mps <= cfg.local.v_max_mps + 1e-12);
        assert!(s.cmd_omega_radps.abs() <= cfg.local.omega_max_radps + 1e-12);
    }
}

#[test]
fn reaches_the_lab_goal_without_collision() {
    let cfg = NavConfig::default();
    let s = lab_scenario();
    let r = simulate(
        &lab_map(),
        s.start_pose(),
        s.goal_pose(),
        &cfg,
        &SimConfig::default(),
    )
    .unwrap();
    println!("{}", summary("lab", &r));
    check_limits(&r, &cfg);
    assert!(r.success, "{}", summary("lab", &r));
    assert_eq!(r.collision_ticks, 0);
    assert!(r.min_clearance_m > 0.0);
    assert_eq!(r.final_state, NavState::Reached);
    // The chair's acceleration stays at the planner's limit (the lag only smooths it).
    assert!(r.peak_accel_v_mps2 <= cfg.local.accel_v_mps2 + 1e-9);
    // Not an absurd detour.
    assert!(r.path_ratio < 1.3, "{}", r.path_ratio);
}

#[test]
fn reaches_the_goal_on_20_random_maps() {
    let cfg = NavConfig::default();
    let mut failures = Vec::new();
    for seed in 0..20 {
        let (grid, start, goal) = random_map(seed);
        let r = simulate(&grid, start, goal, &cfg, &SimConfig::default()).unwrap();
        println!("{}", summary(&format!("seed {seed}"), &r));
        check_limits(&r, &cfg);
        assert_eq!(r.collision_ticks, 0, "seed {seed} collided");
        if !r.success {
            failures.push(seed);
        }
    }
    println!(
        "random maps: {}/20 reached, failures {failures:?}",
        20 - failures.len()
    );
    assert!(failures.is_empty(), "failed seeds: {failures:?}");
}
