//! Robot pushing the wheelchair: sim::Plant (1 kHz) with the balancer and the arm impedance controller
//! (500 Hz), CoM lean command from a fixed schedule. Checks the quasi-static force-lean relation.

use arm::{ArmInput, ArmTarget, ImpedanceConfig, ImpedanceController};
use balancer::{Balancer, BalancerCommand, BalancerConfig, BalancerInput, LeanCommand};
use sim::{Plant, PlantConfig, PlantInputs, TorqueCommand, TruthParams};

#[test]
fn leaning_pushes_the_chair() {
    let cfg = PlantConfig {
        chair: TruthParams::loaded_chair(),
        ..Default::default()
    };
    let mut plant = Plant::new(cfg).unwrap();
    let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
    let arm = ImpedanceController::new(ImpedanceConfig::default()).unwrap();
    let targets = ArmTarget {
        pos_body_m: plant.truth().arms.hand_pos_body_m,
        vel_body_mps: None,
    };
    let lean = 2.0_f64.to_radians();
    let (mut max_lean, mut sum_fx, mut n_fx) = (0.0_f64, 0.0, 0);
    for i in 0..20_000 {
        let t = i as f64 * 0.001;
        let mut inputs = PlantInputs::default();
        if i % 2 == 0 {
            let m = plant.measure_ballbot();
            let arms = plant.measure_arms();
            let out = bal
                .step(
                    &BalancerInput {
                        lean_x_rad: m.lean_x_rad,
                        lean_y_rad: m.lean_y_rad,
                        lean_rate_x_radps: m.lean_rate_x_radps,
                        lean_rate_y_radps: m.lean_rate_y_radps,
                        ball_pos_x_m: m.ball_pos_x_m,
                        ball_pos_y_m: m.ball_pos_y_m,
                        ball_vel_x_mps: m.ball_vel_x_mps,
                        ball_vel_y_mps: m.ball_vel_y_mps,
                        yaw_rad: m.yaw_rad,
                        yaw_rate_radps: m.yaw_rate_radps,
                        hand_pos_body_m: Some(arms.hand_pos_body_m),
                    },
                    &BalancerCommand {
                        lean: (t >= 1.0).then_some(LeanCommand {
                            com_lean_x_rad: lean,
                            com_lean_y_rad: 0.0,
                        }),
                        yaw_setpoint_rad: Some(plant.measure_odometry().heading_rad),
                        ..Default::default()
                    },
                    0.002,
                )
                .unwrap();
            let f = arm
                .step(
                    &ArmInput {
                        hand_pos_body_m: arms.hand_pos_body_m,
                        hand_vel_body_mps: arms.hand_vel_body_mps,
                    },
                    &targets,
                )
                .unwrap();
            inputs.torque = Some(TorqueCommand {
                stamp_s: t,
                ball_torque_x_nm: out.ball_torque_x_nm,
                ball_torque_y_nm: out.ball_torque_y_nm,
                yaw_torque_nm: out.yaw_torque_nm,
            });
            inputs.arm_force_body_n = Some(f.force_body_n);
        }
        plant.step(&inputs, 0.001).unwrap();
        let tr = plant.truth();
        max_lean = max_lean
            .max(tr.robot.com_lean_x_rad.abs())
            .max(tr.robot.com_lean_y_rad.abs());
        if t > 15.0 {
            sum_fx += tr.arms.hand_force_body_n[0][0] + tr.arms.hand_force_body_n[1][0];
            n_fx += 1;
        }
    }
    let tr = plant.truth();
    let p = &plant.config().robot;
    let h_f = plant.config().geometry.handle_height_m;
    let f_mean = sum_fx / n_fx as f64;
    let f_static = p.body_mass_kg() * p.gravity_mps2 * p.body_com_height_m * lean / h_f;
    println!(
        "2 deg CoM lean on the loaded chair: chair x {:.2} m, v {:.3} m/s after 20 s, max |CoM lean| {:.2} deg, \
         total hand force {f_mean:.1} N (quasi-static m_b g L phi / h_f = {f_static:.1} N), CoM lean {:.2} deg",
        tr.chair.pos_x_m,
        tr.chair.v_mps,
        max_lean.to_degrees(),
        tr.robot.com_lean_x_rad.to_degrees()
    );
    assert!(max_lean.to_degrees() < 4.0);
    assert!(tr.chair.v_mps > 0.1);
    assert!(tr.chair.pos_x_m > 1.0);
    assert!(tr.chair.pos_y_m.abs() < 0.1 && tr.chair.heading_rad.abs() < 0.05);
    // The quasi-static relation holds within the dynamics and the CoM model's first-order terms.
    assert!(
        (f_mean - f_static).abs() < 0.25 * f_static,
        "{f_mean} vs {f_static}"
    );
}
