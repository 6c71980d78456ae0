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
    let r = run_right_arm_with(k_grasp, handle_offset_m, target_offset_m, seconds, false);
    (r.0, r.1, r.2)
}

/// Hand displacements, forces on the hand, the law's configuration and Lambda_v at the start.
type ArmRun = (
    Vec<Vector3<f64>>,
    Vec<Vector3<f64>>,
    ImpedanceLawConfig,
    Matrix3<f64>,
);

/// [`run_right_arm`], the law on the truth model itself when `exact`; also returns
/// Lambda_v at the start (the law's).
fn run_right_arm_with(
    k_grasp: f64,
    handle_offset_m: Vector3<f64>,
    target_offset_m: Vector3<f64>,
    seconds: f64,
    exact: bool,
) -> ArmRun {
    let cfg = ArmPlantConfig {
        model: ArmModelKind::Multibody,
        grasp_stiffness_n_per_m: k_grasp,
        grasp_damping_ns_per_m: 0.0,
        torque_noise_std_nm: 0.0,
        torque_bias_std_nm: 0.0,
        ..Default::default()
    };
    let mut arms = Arms::new(
        cfg,
        sim::params::BallbotParams::default().shoulder_height_m,
        1,
    )
    .unwrap();
    let start = [
        Vector3::new(0.30, 0.25, 0.845),
        Vector3::new(0.30, -0.25, 0.845),
    ];
    arms.place_on(&start).unwrap();
    let law_cfg = ImpedanceLawConfig::default();
    let model = |m: &ArmModel| if exact { m.clone() } else { nominal_of(m) };
    let mut law = ImpedanceLaw::new(model(&arms.models()[1]), law_cfg.clone()).unwrap();
    law.set_posture(arms.q(1)).unwrap();
    let base = BaseMotion::upright(9.81);
    let handles = start.map(|p| HandleInA {
        pos_m: p + handle_offset_m,
        vel_mps: Vector3::zeros(),
    });
    let mut left_law = ImpedanceLaw::new(model(&arms.models()[0]), law_cfg.clone()).unwrap();
    left_law.set_posture(arms.q(0)).unwrap();
    let lambda_v = law
        .torque(&ImpedanceInput::hold(
            arms.q(1),
            JointVector::zeros(),
            start[1],
            9.81,
        ))
        .unwrap()
        .lambda_translational_kg;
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
    (disp, force, law_cfg, lambda_v)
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

/// Unit-step response of a second-order system with damping ratio z < 1 or >= 1 and frequency w.
fn second_order_step(z: f64, w: f64, t: f64) -> f64 {
    if z < 1.0 {
        let wd = w * (1.0 - z * z).sqrt();
        1.0 - (-z * w * t).exp() * ((wd * t).cos() + z / (1.0 - z * z).sqrt() * (wd * t).sin())
    } else if (z - 1.0).abs() < 1e-9 {
        1.0 - (-w * t).exp() * (1.0 + w * t)
    } else {
        let s = (z * z - 1.0).sqrt();
        let (p1, p2) = (-w * (z - s), -w * (z + s));
        1.0 + (p2 * (p1 * t).exp() - p1 * (p2 * t).exp()) / (p1 - p2)
    }
}

/// Least-squares (z, w) by a coarse then a fine grid.
fn fit_second_order(t: &[f64], y: &[f64]) -> (f64, f64, f64) {
    let sse = |z: f64, w: f64| -> f64 {
        t.iter()
            .zip(y)
            .map(|(t, y)| (y - second_order_step(z, w, *t)).powi(2))
            .sum()
    };
    let (mut best, mut bz, mut bw) = (f64::INFINITY, 0.0, 0.0);
    let mut search = |z0: f64, z1: f64, nz: usize, w0: f64, w1: f64, nw: usize| {
        for i in 0..=nz {
            let z = z0 + (z1 - z0) * i as f64 / nz as f64;
            for k in 0..=nw {
                let w = w0 + (w1 - w0) * k as f64 / nw as f64;
                let e = sse(z, w);
                if e < best {
                    (best, bz, bw) = (e, z, w);
                }
            }
        }
        (bz, bw)
    };
    let (z, w) = search(0.2, 2.0, 90, 1.0, 60.0, 118);
    let (z, w) = search(z - 0.03, z + 0.03, 60, w - 0.6, w + 0.6, 60);
    (z, w, (sse(z, w) / t.len() as f64).sqrt())
}

/// The closed loop's modes `Lambda_v phi'' + D phi' + K phi = F`: (designed frequency, phi) by
/// increasing frequency, from the generalised eigenproblem of K on Lambda_v.
fn modes(lambda_v: &Matrix3<f64>, k: [f64; 3]) -> Vec<(f64, Vector3<f64>)> {
    let e = lambda_v.symmetric_eigen();
    let isq = e.eigenvectors
        * Matrix3::from_diagonal(&e.eigenvalues.map(|x| 1.0 / x.sqrt()))
        * e.eigenvectors.transpose();
    let m = (isq * Matrix3::from_diagonal(&Vector3::from(k)) * isq).symmetric_eigen();
    let mut out: Vec<_> = (0..3)
        .map(|i| (m.eigenvalues[i].sqrt(), isq * m.eigenvectors.column(i)))
        .collect();
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    out
}

/// Fitted zeta of the dominant (slowest) mode: a 10 N step along Lambda_v phi (a 1 N/m spring
/// stretched 10 m, on from t = 0), the response's modal coordinate fitted as a second-order step.
fn dominant_mode_zeta(exact: bool) -> (f64, f64, f64, f64) {
    let (_, _, cfg, lv) = run_right_arm_with(1.0, Vector3::zeros(), Vector3::zeros(), 0.01, exact);
    let (w_design, phi) = modes(&lv, cfg.stiffness_n_per_m)[0];
    let dir = (lv * phi).normalize();
    let (disp, _, _, _) = run_right_arm_with(1.0, dir * 10.0, Vector3::zeros(), 2.0, exact);
    let coord = |x: &Vector3<f64>| phi.dot(&(lv * x)) / phi.dot(&(lv * phi));
    let fin = coord(disp.last().unwrap());
    let t: Vec<f64> = (1..=disp.len()).map(|k| k as f64 * 1e-3).collect();
    let y: Vec<f64> = disp.iter().map(|d| coord(d) / fin).collect();
    let (z, w, rms) = fit_second_order(&t, &y);
    (z, w, w_design, rms)
}

#[test]
fn impedance_on_the_plant_arm_has_the_configured_damping_ratio() {
    let zeta = ImpedanceLawConfig::default().damping_ratio[0]; // the same on every axis
    // The law on the plant arm's own model (its friction compensated at 500 Hz): the dominant
    // mode as configured.
    let (z, w, wd, rms) = dominant_mode_zeta(true);
    println!(
        "nominal = truth: dominant mode zeta {z:.3} (configured {zeta}), wn {w:.1} rad/s (designed {wd:.1}), fit rms {rms:.4}"
    );
    assert!((z - zeta).abs() <= 0.1, "zeta {z} vs {zeta}");
    assert!(rms < 0.02, "not a second-order response: rms {rms}");
    // On the nominal model (12.9 kg, friction 30 % low) the residual Coulomb friction damps it
    // more, never less.
    let (z, w, wd, rms) = dominant_mode_zeta(false);
    println!(
        "nominal != truth: dominant mode zeta {z:.3}, wn {w:.1} rad/s (designed {wd:.1}), fit rms {rms:.4}"
    );
    assert!(z >= zeta - 0.1, "underdamped: zeta {z} vs {zeta}");
}
