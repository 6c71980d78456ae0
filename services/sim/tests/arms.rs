//! The multibody arms of the plant (`arms.model = "multibody"`): placed on the handles, held there
//! by torques, and the Eq. 4 law on a nominal model driving the plant's arm model (F/K).

use armdyn::{
    ArmModel, BaseMotion, DOF, ImpedanceInput, ImpedanceLaw, ImpedanceLawConfig, JointFriction,
    JointVector, Wrench,
};
use nalgebra::{Matrix3, Vector3};
use sim::arms::{ArmModelKind, ArmPlantConfig, Arms, HandleInA};
use sim::{Plant, PlantConfig, PlantInputs, SensorNoiseConfig};

/// The URDF arm's joint limits (JRA2 >= 0) keep the hand within about 0.31 m ahead of the
/// shoulder at handle height: the robot stands 0.40 m behind the axle (hands 0.25 m ahead).
const SHOULDER_BEHIND_AXLE_M: f64 = 0.40;

fn multibody() -> PlantConfig {
    let mut c = PlantConfig {
        noise: SensorNoiseConfig::noiseless(0),
        arms: ArmPlantConfig {
            model: ArmModelKind::Multibody,
            ..Default::default()
        },
        ..Default::default()
    };
    c.initial.shoulder_behind_axle_m = SHOULDER_BEHIND_AXLE_M;
    c
}

/// The truth arms' rigid-body torque at rest (what holds them against gravity), `[left, right]`.
fn holding_torque(plant: &Plant, g_a: Vector3<f64>) -> [[f64; DOF]; 2] {
    let arms = plant.arms().unwrap();
    [0, 1].map(|i| {
        let m = &arms.models()[i];
        let q = arms.q(i);
        let t = m
            .inverse_dynamics(
                &m.kinematics(&q),
                &JointVector::zeros(),
                &JointVector::zeros(),
                &BaseMotion::at_rest(g_a),
                &Wrench::ZERO,
            )
            .torque_nm;
        let mut a = [0.0; DOF];
        a.copy_from_slice(t.as_slice());
        a
    })
}

#[test]
fn multibody_hands_start_on_the_handles_and_stay_there_in_equilibrium() {
    let force_source = Plant::new(PlantConfig {
        arms: ArmPlantConfig::default(),
        ..multibody()
    })
    .unwrap();
    let mut plant = Plant::new(multibody()).unwrap();
    let (t0, tf) = (plant.truth(), force_source.truth());
    for i in 0..2 {
        for k in 0..3 {
            let d = t0.arms.hand_pos_body_m[i][k] - tf.arms.hand_pos_body_m[i][k];
            assert!(d.abs() < 2e-3, "hand {i} axis {k}: {d} m from the handle");
        }
    }
    // The arms' own CoM sets the lean: back, less than the force-source plant's lumped arms
    // (CoM 0.45 of the way to the hand): the heavy links are at the shoulder.
    println!(
        "lean {:.3} deg (force source {:.3} deg)",
        t0.robot.lean_x_rad.to_degrees(),
        tf.robot.lean_x_rad.to_degrees()
    );
    assert!(t0.robot.lean_x_rad < -0.003 && t0.robot.com_lean_x_rad.abs() < 1e-6);
    let lean = t0.robot.lean_x_rad;
    let g_a = Vector3::new(-9.81 * lean.sin(), 0.0, -9.81 * lean.cos());
    let tau = holding_torque(&plant, g_a);
    let inputs = PlantInputs {
        arm_torque_nm: Some(tau),
        ..Default::default()
    };
    plant.step(&inputs, 0.001).unwrap();
    for _ in 0..499 {
        plant.step(&PlantInputs::default(), 0.001).unwrap();
    }
    let t1 = plant.truth();
    for i in 0..2 {
        let f = t1.arms.hand_force_body_n[i];
        let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        assert!(n < 3.0, "hand {i} pushes {n} N on its handle: {f:?}");
    }
    assert!(
        (t1.robot.lean_x_rad - lean).abs() < 2e-3,
        "lean moved {} rad",
        t1.robot.lean_x_rad - lean
    );
    assert!(t1.chair.v_mps.abs() < 1e-3, "chair {} m/s", t1.chair.v_mps);
    // The checkpoint carries the joints: a restored plant continues identically.
    let snap: sim::plant::PlantSnapshot =
        serde_json::from_str(&serde_json::to_string(&plant.snapshot()).unwrap()).unwrap();
    let mut twin = Plant::new(multibody()).unwrap();
    twin.restore(snap).unwrap();
    plant.step(&PlantInputs::default(), 0.001).unwrap();
    twin.step(&PlantInputs::default(), 0.001).unwrap();
    // (JSON's float text round-trips to within an ulp.)
    let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9);
    assert!(close(plant.state(), twin.state()));
    let (a, b) = (
        plant.arms().unwrap().joints(),
        twin.arms().unwrap().joints(),
    );
    assert!(close(a.q_rad.as_flattened(), b.q_rad.as_flattened()));
    assert!(close(a.qd_radps.as_flattened(), b.qd_radps.as_flattened()));
    assert!(a.qd_radps[0].iter().any(|v| *v != 0.0), "the joints moved");
    // A force-source checkpoint is refused by a multibody plant.
    let fs: sim::plant::PlantSnapshot =
        serde_json::from_str(&serde_json::to_string(&force_source.snapshot()).unwrap()).unwrap();
    assert!(twin.restore(fs).is_err());
}

/// The controller's nominal model: the paper's 12.9 kg per arm, friction estimated 30 % low.
fn nominal_of(truth: &ArmModel) -> ArmModel {
    let mut m = truth.clone();
    m.scale_mass(12.9 / truth.total_mass_kg());
    m.friction = JointFriction {
        viscous_nms_per_rad: truth.friction.viscous_nms_per_rad * 0.7,
        coulomb_nm: truth.friction.coulomb_nm * 0.7,
        smoothing_radps: truth.friction.smoothing_radps,
    };
    m
}

/// The right arm of the plant's arm model on a fixed upright base, driven by the Eq. 4 law on the
/// nominal model at 500 Hz (torques held, the plant at 1 kHz); a "handle" of stiffness
/// `k_grasp` sits `offset` from the start of the hand. Returns the hand's displacement and the
/// force on the hand over time.
fn run_right_arm(
    k_grasp: f64,
    handle_offset_m: Vector3<f64>,
    target_offset_m: Vector3<f64>,
    seconds: f64,
) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>, ImpedanceLawConfig) {
    let cfg = ArmPlantConfig {
        model: ArmModelKind::Multibody,
        grasp_stiffness_n_per_m: k_grasp,
        grasp_damping_ns_per_m: 0.0,
        torque_noise_std_nm: 0.0,
        torque_bias_std_nm: 0.0,
        ..Default::default()
    };
    let mut arms = Arms::new(cfg, 1).unwrap();
    let start = [
        Vector3::new(0.30, 0.25, 0.95),
        Vector3::new(0.30, -0.25, 0.95),
    ];
    arms.place_on(&start).unwrap();
    let law_cfg = ImpedanceLawConfig::default();
    let mut law = ImpedanceLaw::new(nominal_of(&arms.models()[1]), law_cfg.clone()).unwrap();
    law.set_posture(arms.q(1)).unwrap();
    let base = BaseMotion::upright(9.81);
    let handles = start.map(|p| HandleInA {
        pos_m: p + handle_offset_m,
        vel_mps: Vector3::zeros(),
    });
    let mut left_law = ImpedanceLaw::new(nominal_of(&arms.models()[0]), law_cfg.clone()).unwrap();
    left_law.set_posture(arms.q(0)).unwrap();
    let (mut disp, mut force) = (Vec::new(), Vec::new());
    let steps = (seconds * 1000.0) as usize;
    for k in 0..steps {
        if k % 2 == 0 {
            let mut tau = [[0.0; DOF]; 2];
            for (i, l) in [(0usize, &left_law), (1, &law)] {
                let inp = ImpedanceInput {
                    impedance_frame: Matrix3::identity(),
                    ..ImpedanceInput::hold(arms.q(i), arms.qd(i), start[i] + target_offset_m, 9.81)
                };
                let out = l.torque(&inp).unwrap();
                tau[i].copy_from_slice(out.torque_nm.as_slice());
            }
            arms.command(&tau).unwrap();
        }
        let out = arms.step(0.001, &base, &handles).unwrap();
        disp.push(arms.tool_pos_a()[1] - start[1]);
        force.push(-out.force_on_handle_n[1]);
    }
    (disp, force, law_cfg)
}

#[test]
fn impedance_on_the_plant_arm_gives_f_over_k() {
    // A nearly constant known force: a 1 N/m spring stretched 10 m along each axis in turn.
    for axis in 0..3 {
        let mut off = Vector3::zeros();
        off[axis] = 10.0;
        let (disp, force, cfg) = run_right_arm(1.0, off, Vector3::zeros(), 3.0);
        let (d, f) = (disp.last().unwrap()[axis], force.last().unwrap()[axis]);
        let expected = f / cfg.stiffness_n_per_m[axis];
        println!("axis {axis}: F {f:.3} N, displacement {d:.5} m, F/K {expected:.5} m");
        assert!(
            (d - expected).abs() <= 0.1 * expected.abs(),
            "axis {axis}: {d} m vs F/K {expected} m"
        );
    }
}

#[test]
fn a_stiff_grasp_holds_the_hand_and_carries_the_impedance_force() {
    // The target 2 cm ahead of the held hand: the hand pushes K * 2 cm on its handle.
    let (disp, force, cfg) = run_right_arm(
        20_000.0,
        Vector3::zeros(),
        Vector3::new(0.02, 0.0, 0.0),
        2.0,
    );
    let f = -force.last().unwrap().x;
    let expected = cfg.stiffness_n_per_m[0] * 0.02;
    println!(
        "force on the handle {f:.3} N (K e = {expected} N), hand moved {:.5} m",
        disp.last().unwrap().x
    );
    assert!(
        (f - expected).abs() < 0.1 * expected,
        "{f} N vs {expected} N"
    );
    assert!(disp.last().unwrap().norm() < 1e-3);
}
