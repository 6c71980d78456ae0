//! Checks of the coupled robot + arms + wheelchair plant.

use sim::{
    ExternalBodyForce, Plant, PlantConfig, PlantInputs, SensorNoiseConfig, TorqueCommand,
    TruthParams,
};

fn quiet() -> PlantConfig {
    PlantConfig {
        noise: SensorNoiseConfig::noiseless(0),
        ..Default::default()
    }
}

#[test]
fn starts_behind_chair_with_hands_on_handles_in_equilibrium() {
    let mut plant = Plant::new(quiet()).unwrap();
    let t = plant.truth();
    let p = &plant.config().robot;
    let g = plant.config().geometry;
    // Shoulder 0.5 m behind the axle, handles 0.15 m behind it: hands 0.35 m ahead of the shoulders.
    for (i, side) in [1.0, -1.0].into_iter().enumerate() {
        let h = t.arms.hand_pos_body_m[i];
        assert!((h[0] - 0.35).abs() < 1e-9, "hand x {}", h[0]);
        assert!((h[1] - side * 0.5 * g.handle_spacing_m).abs() < 1e-9);
        let shoulder_z = p.ball_radius_m + p.shoulder_height_m * t.robot.lean_x_rad.cos();
        assert!((h[2] - (g.handle_height_m - shoulder_z)).abs() < 1e-9);
    }
    // The arms forward make the robot lean back; the whole-robot CoM is over the ball.
    println!(
        "initial body lean {:.3} deg, CoM lean {:.2e} rad",
        t.robot.lean_x_rad.to_degrees(),
        t.robot.com_lean_x_rad
    );
    assert!(t.robot.lean_x_rad.to_degrees() < -2.0);
    assert!(t.robot.com_lean_x_rad.abs() < 1e-9);
    for _ in 0..300 {
        plant.step(&PlantInputs::default(), 0.001).unwrap();
    }
    let t2 = plant.truth();
    assert!((t2.robot.lean_x_rad - t.robot.lean_x_rad).abs() < 1e-6);
    assert!(t2.chair.v_mps.abs() < 1e-9);
}

#[test]
fn initial_pose_follows_chair_heading() {
    let mut cfg = quiet();
    cfg.initial.chair_x_m = 2.0;
    cfg.initial.chair_y_m = -1.0;
    cfg.initial.chair_heading_rad = 1.0;
    let plant = Plant::new(cfg).unwrap();
    let t = plant.truth();
    assert!((t.robot.yaw_rad - 1.0).abs() < 1e-12);
    assert!((t.arms.hand_pos_body_m[0][0] - 0.35).abs() < 1e-9);
    assert!((t.arms.hand_pos_body_m[1][1] + 0.225).abs() < 1e-9);
    // CoM lean is zero in both world planes.
    assert!(t.robot.com_lean_x_rad.abs() < 1e-9 && t.robot.com_lean_y_rad.abs() < 1e-9);
}

#[test]
fn arm_forces_push_chair_and_react_on_robot() {
    let mut cfg = quiet();
    cfg.chair = TruthParams::loaded_chair();
    let m = cfg.chair.mass_kg;
    let mut plant = Plant::new(cfg).unwrap();
    let before = plant.truth();
    let push = PlantInputs {
        arm_force_body_n: Some([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0]]),
        ..Default::default()
    };
    plant.step(&push, 0.001).unwrap();
    let t = plant.truth();
    let a = t.chair.v_mps / 0.001;
    assert!((a - 20.0 / m).abs() / (20.0 / m) < 0.02, "chair accel {a}");
    // The reaction (backwards at hand height) tips the robot backwards.
    assert!(t.robot.lean_rate_x_radps < 0.0);
    assert!(t.robot.lean_x_rad < before.robot.lean_x_rad);
    // Pushing only the left handle forward turns the chair to the right.
    let mut plant = Plant::new(quiet()).unwrap();
    let left_only = PlantInputs {
        arm_force_body_n: Some([[10.0, 0.0, 0.0], [0.0; 3]]),
        ..Default::default()
    };
    for _ in 0..5 {
        plant.step(&left_only, 0.001).unwrap();
    }
    assert!(plant.truth().chair.omega_radps < 0.0);
    // The yaw acceleration the camera reports is the last step's change of the yaw rate.
    let w0 = plant.truth().chair.omega_radps;
    plant.step(&left_only, 0.001).unwrap();
    let t = plant.truth().chair;
    let expected = (t.omega_radps - w0) / 0.001;
    assert!(expected < 0.0);
    assert!((t.yaw_accel_radps2 - expected).abs() < 1e-9, "{t:?}");
    // Forces held between commands and saturated at the configured limit.
    let mut plant = Plant::new(quiet()).unwrap();
    let huge = PlantInputs {
        arm_force_body_n: Some([[500.0, 0.0, 0.0], [0.0; 3]]),
        ..Default::default()
    };
    plant.step(&huge, 0.001).unwrap();
    plant.step(&PlantInputs::default(), 0.001).unwrap();
    assert_eq!(plant.truth().arms.hand_force_body_n[0][0], 80.0);
}

#[test]
fn hand_velocity_matches_finite_difference() {
    let mut plant = Plant::new(quiet()).unwrap();
    let (mut robot, mut chair) = plant.states();
    chair.v_mps = 0.3;
    chair.omega_radps = 0.2;
    robot.yaw_rate_radps = 0.15;
    robot.x.lean_rate_radps = 0.05;
    robot.y.lean_rate_radps = -0.03;
    robot.x.ball_angle_rel_rate_radps = 1.0;
    plant.set_states(&robot, &chair).unwrap();
    let a = plant.truth().arms;
    let dt = 1e-5;
    plant.step(&PlantInputs::default(), dt).unwrap();
    let b = plant.truth().arms;
    for i in 0..2 {
        for k in 0..3 {
            let fd = (b.hand_pos_body_m[i][k] - a.hand_pos_body_m[i][k]) / dt;
            let v = 0.5 * (a.hand_vel_body_mps[i][k] + b.hand_vel_body_mps[i][k]);
            assert!((fd - v).abs() < 1e-4, "arm {i} axis {k}: fd {fd} vs {v}");
        }
    }
}

#[test]
fn watchdog_holds_then_zeroes_torque() {
    let mut plant = Plant::new(quiet()).unwrap();
    let cmd = PlantInputs {
        torque: Some(TorqueCommand {
            stamp_s: 0.0,
            ball_torque_x_nm: 10.0,
            ball_torque_y_nm: -3.0,
            yaw_torque_nm: 1.0,
        }),
        ..Default::default()
    };
    plant.step(&cmd, 0.001).unwrap();
    for _ in 0..14 {
        plant.step(&PlantInputs::default(), 0.001).unwrap();
    }
    assert_eq!(plant.truth().applied_torque_nm, [10.0, -3.0, 1.0]);
    for _ in 0..10 {
        plant.step(&PlantInputs::default(), 0.001).unwrap();
    }
    assert_eq!(plant.truth().applied_torque_nm, [0.0; 3]);
}

#[test]
fn external_push_and_bad_inputs() {
    let mut plant = Plant::new(quiet()).unwrap();
    let push = PlantInputs {
        external_force: Some(ExternalBodyForce {
            force_world_n: [40.0, 0.0, 0.0],
            height_above_floor_m: 1.0,
        }),
        ..Default::default()
    };
    plant.step(&push, 0.001).unwrap();
    assert!(plant.truth().robot.lean_rate_x_radps > 0.0);
    let nan = PlantInputs {
        arm_force_body_n: Some([[f64::NAN, 0.0, 0.0], [0.0; 3]]),
        ..Default::default()
    };
    assert!(plant.step(&nan, 0.001).is_err());
    assert!(plant.step(&PlantInputs::default(), -0.001).is_err());
    let mut bad = quiet();
    bad.chair.mass_kg = -1.0;
    let e = Plant::new(bad).unwrap_err();
    assert!(e.to_string().contains("wheelchair"), "{e}");
}

#[test]
fn same_seed_same_measurements() {
    let run = |seed: u64| {
        let mut cfg = PlantConfig::default();
        cfg.noise.seed = seed;
        let mut plant = Plant::new(cfg).unwrap();
        let mut out = vec![];
        for _ in 0..20 {
            plant.step(&PlantInputs::default(), 0.001).unwrap();
            out.push((
                plant.measure_ballbot(),
                plant.measure_arms(),
                plant.measure_odometry(),
            ));
        }
        out
    };
    assert_eq!(run(5), run(5));
    assert_ne!(run(5), run(6));
}
