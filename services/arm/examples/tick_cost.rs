//! The arm service's compute per 500 Hz tick for both arms, each law timed in the same run:
//! the joint law (Eq. 4 on the nominal model, `--law joint`: frames, FK, Eq. 4 per arm) against
//! the task-space law it replaces on multibody arms (`--law task`: a spring-damper per hand, the
//! baseline), with the target p99 <= 100 us for the joint law.
//!
//! Run: `cargo run --release -p arm --example tick_cost`

use arm::joint::{BodyPose, Frames, JointController, law_config, nominal_model};
use arm::{ArmInput, ArmTarget, ImpedanceConfig, ImpedanceController};
use nalgebra::Vector3;
use std::hint::black_box;
use std::time::Instant;

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let path = arm::node::default_arms_description();
    let pair = armdyn::load_arms(&path).expect("config/arms.toml");
    let imp = ImpedanceConfig::default();
    let mut joint = JointController::new(
        [
            nominal_model(&pair.left, 0.7),
            nominal_model(&pair.right, 0.7),
        ],
        law_config(&imp, 100.0),
    )
    .unwrap();
    let task = ImpedanceController::new(imp).unwrap();
    // The pushing pose: hands 0.25 m ahead of the shoulders at handle height.
    let mut q = [[0.0; 7]; 2];
    for (i, m) in [&pair.left, &pair.right].into_iter().enumerate() {
        let side = if i == 0 { 1.0 } else { -1.0 };
        let (qi, err) = m.inverse_kinematics_position(
            &Vector3::new(0.25, 0.226 * side, 0.81),
            &m.mid_range(),
            300,
        );
        assert!(err < 1e-6, "IK {err}");
        q[i].copy_from_slice(qi.as_slice());
    }
    let n = 20_000;
    let (mut t_joint, mut t_task) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for k in 0..n {
        // Vary the input a little so nothing is hoisted out of the loop.
        let e = 1e-4 * (k % 17) as f64;
        let pose = BodyPose {
            lean_rad: [0.03 + e, -0.01],
            lean_rate_radps: [0.01, 0.0],
            yaw_rad: 0.2,
            yaw_rate_radps: 0.05,
            ..Default::default()
        };
        let mut qk = q;
        qk[0][0] += e;
        qk[1][3] -= e;
        let qd = [[0.01; 7]; 2];
        let target = ArmTarget {
            pos_body_m: [[0.26, 0.226, -0.52], [0.26, -0.226, -0.52]],
            vel_body_mps: Some([[0.1, 0.0, 0.0]; 2]),
        };
        let t0 = Instant::now();
        let frames = Frames::new(&pose, 1.224, 9.81);
        let out = joint.step(&qk, &qd, &frames, &target).unwrap();
        black_box(out);
        t_joint.push(t0.elapsed().as_secs_f64() * 1e6);
        let input = ArmInput {
            hand_pos_body_m: [[0.25 + e, 0.226, -0.52], [0.25, -0.226, -0.52]],
            hand_vel_body_mps: [[0.1, 0.0, 0.0]; 2],
        };
        let t0 = Instant::now();
        black_box(task.step(&input, &target).unwrap());
        t_task.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let (j50, j99) = (quantile(&mut t_joint, 0.5), quantile(&mut t_joint, 0.99));
    let (b50, b99) = (quantile(&mut t_task, 0.5), quantile(&mut t_task, 0.99));
    println!("arm tick, both arms, {n} ticks:");
    println!("  joint law (Eq. 4, nominal model): p50 {j50:.2} us, p99 {j99:.2} us");
    println!("  task law (baseline):              p50 {b50:.3} us, p99 {b99:.3} us");
    println!(
        "  ratio joint / task: p50 x{:.0}, p99 x{:.0}",
        j50 / b50,
        j99 / b99
    );
    println!(
        "  target p99 <= 100 us: {}",
        if j99 <= 100.0 { "met" } else { "NOT met" }
    );
}
