//! Robot pushing the wheelchair: sim::Plant (1 kHz) with the balancer and the arm impedance controller
//! (500 Hz), CoM lean command from a fixed schedule. Checks the quasi-static force-lean relation.

use arm::{ArmInput, ArmTarget, ImpedanceConfig, ImpedanceController};
use balancer::{Balancer, BalancerCommand, BalancerConfig, BalancerInput, LeanCommand};
use sim::{
    ChairOdometry, Plant, PlantConfig, PlantInputs, SensorNoiseConfig, TorqueCommand, TruthParams,
};

/// Robot, arms and loaded chair closed through the balancer (500 Hz) and the arm impedance
/// controller holding the hands at their initial pose.
struct Coupled {
    plant: Plant,
    bal: Balancer,
    arm: ImpedanceController,
    targets: ArmTarget,
}

impl Coupled {
    fn new(cfg: BalancerConfig) -> Self {
        // White sensor noise only: these tests check the force-lean statics and the yaw coupling;
        // the IMU's tilt bias and the camera's heading drift would each move the figures by about
        // a degree and are the experiments' business (the pusher's force loop takes them).
        let noise = SensorNoiseConfig {
            lean_bias_std_rad: 0.0,
            lean_rate_bias_std_radps: 0.0,
            yaw_rate_bias_std_radps: 0.0,
            odom_heading_drift_rad_per_sqrt_m: 0.0,
            odom_scale_std: 0.0,
            ..Default::default()
        };
        let plant = Plant::new(PlantConfig {
            chair: TruthParams::loaded_chair(),
            noise,
            ..Default::default()
        })
        .unwrap();
        let targets = ArmTarget {
            pos_body_m: plant.truth().arms.hand_pos_body_m,
            vel_body_mps: None,
        };
        Self {
            plant,
            bal: Balancer::new(cfg).unwrap(),
            arm: ImpedanceController::new(ImpedanceConfig::default()).unwrap(),
            targets,
        }
    }

    /// One 1 ms plant step at base tick `i`; the controllers run on even ticks with the command
    /// `command(t, odometry)`.
    fn step(&mut self, i: usize, command: impl Fn(f64, &ChairOdometry) -> BalancerCommand) {
        let t = i as f64 * 0.001;
        let mut inputs = PlantInputs::default();
        if i.is_multiple_of(2) {
            let m = self.plant.measure_ballbot();
            let arms = self.plant.measure_arms();
            let odom = self.plant.measure_odometry().unwrap_or_default();
            let out = self
                .bal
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
                    &command(t, &odom),
                    0.002,
                )
                .unwrap();
            let f = self
                .arm
                .step(
                    &ArmInput {
                        hand_pos_body_m: arms.hand_pos_body_m,
                        hand_vel_body_mps: arms.hand_vel_body_mps,
                    },
                    &self.targets,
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
        self.plant.step(&inputs, 0.001).unwrap();
    }
}

#[test]
fn leaning_pushes_the_chair() {
    let mut c = Coupled::new(BalancerConfig::default());
    let lean = 2.0_f64.to_radians();
    let (mut max_lean, mut sum_fx, mut n_fx) = (0.0_f64, 0.0, 0);
    for i in 0..20_000 {
        let t = i as f64 * 0.001;
        c.step(i, |t, odom| BalancerCommand {
            lean: (t >= 1.0).then_some(LeanCommand {
                com_lean_x_rad: lean,
                com_lean_y_rad: 0.0,
            }),
            yaw_setpoint_rad: Some(odom.heading_rad),
            ..Default::default()
        });
        let plant = &c.plant;
        let tr = plant.truth();
        max_lean = max_lean
            .max(tr.robot.com_lean_x_rad.abs())
            .max(tr.robot.com_lean_y_rad.abs());
        if t > 15.0 {
            sum_fx += tr.arms.hand_force_body_n[0][0] + tr.arms.hand_force_body_n[1][0];
            n_fx += 1;
        }
    }
    let plant = &c.plant;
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

/// Means over the last 5 of 15 s while the robot leans (forward 2 deg, lateral `lean_y`) against
/// the loaded chair with the yaw set to the chair's heading: chair torque about O from the hands'
/// lateral forces (lever d), from their x-force couple, and the body yaw relative to the chair.
fn turn_torques(cfg: BalancerConfig, lean_y: f64) -> (f64, f64, f64) {
    let mut c = Coupled::new(cfg);
    let g = c.plant.config().geometry;
    let handles = [g.left_handle_m(), g.right_handle_m()];
    let (mut lever, mut couple, mut rel_yaw, mut n) = (0.0, 0.0, 0.0, 0);
    for i in 0..15_000 {
        let t = i as f64 * 0.001;
        c.step(i, |t, odom| BalancerCommand {
            lean: (t >= 1.0).then_some(LeanCommand {
                com_lean_x_rad: 2.0_f64.to_radians(),
                com_lean_y_rad: lean_y,
            }),
            yaw_setpoint_rad: Some(odom.heading_rad),
            yaw_rate_setpoint_radps: odom.omega_radps,
        });
        if t > 10.0 {
            let tr = c.plant.truth();
            // Hand forces from {B} into {W}: rotated by the body's yaw relative to the chair.
            let e = tr.robot.yaw_rad - tr.chair.heading_rad;
            let (s, c) = e.sin_cos();
            for (h, fb) in handles.iter().zip(tr.arms.hand_force_body_n) {
                let (fx, fy) = (c * fb[0] - s * fb[1], s * fb[0] + c * fb[1]);
                lever += h.x * fy;
                couple -= h.y * fx;
            }
            rel_yaw += e;
            n += 1;
        }
    }
    let n = n as f64;
    (lever / n, couple / n, rel_yaw / n)
}

#[test]
fn lateral_lean_turns_the_chair_through_the_handle_lever_not_the_body_yaw() {
    let lean_y = -1.0_f64.to_radians();
    let (lever, couple, rel_yaw) = turn_torques(BalancerConfig::default(), lean_y);
    println!(
        "lateral lean -1 deg, default yaw PD: torque about O {lever:.2} N m from the lateral \
         forces, {couple:.2} N m from the x-force couple, body yaw - chair heading {:.2} deg",
        rel_yaw.to_degrees()
    );
    // The pusher's lean model: the chair turns by the lateral forces at the handle lever d.
    assert!(lever > 1.0, "{lever}");
    assert!(rel_yaw > 0.0, "the body yields towards the turn: {rel_yaw}");
    // The stiff yaw loop keeps the body within about a degree of the chair, and the couple small.
    assert!(rel_yaw.to_degrees() < 1.2, "{}", rel_yaw.to_degrees());
    assert!(
        couple.abs() < 0.3 * lever,
        "couple {couple} vs lever {lever}"
    );
    // A soft yaw loop (the former kp 20 N m/rad) lets the body yield and the couple dominates.
    let soft = BalancerConfig {
        yaw_kp_nm_per_rad: 20.0,
        yaw_kd_nms_per_rad: 10.0,
        ..Default::default()
    };
    let (lever_s, couple_s, rel_yaw_s) = turn_torques(soft, lean_y);
    println!(
        "kp 20: {lever_s:.2} + {couple_s:.2} N m, relative yaw {:.2} deg",
        rel_yaw_s.to_degrees()
    );
    assert!(couple_s > lever_s, "couple {couple_s} vs lever {lever_s}");
}
