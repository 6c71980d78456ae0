//! Acceptance checks of the ballbot physics (model notes section 1).

use nalgebra::{SMatrix, SVector};
use sim::ballbot::{ballbot_derivative, nominal_hands_body_m};
use sim::linear::{linearize, x_plane_block, x_plane_upright_eigenvalues};
use sim::{
    Ballbot, BallbotInputs, BallbotParams, BallbotState, ComOffset, ForcePoint, PlaneState,
    PointForce,
};

fn frictionless(mut p: BallbotParams) -> BallbotParams {
    p.ball_viscous_friction_nms_per_rad = 0.0;
    p.ball_coulomb_friction_nm = 0.0;
    p.yaw_damping_nms_per_rad = 0.0;
    p
}

fn max_real(ev: &[nalgebra::Complex<f64>]) -> f64 {
    ev.iter().map(|c| c.re).fold(f64::NEG_INFINITY, f64::max)
}

#[test]
fn energy_conserved_without_input_and_damping() {
    for hands in [None, Some([[0.35, 0.225, -0.5], [0.35, -0.225, -0.5]])] {
        let mut bot = Ballbot::new(frictionless(BallbotParams::default())).unwrap();
        if let Some(h) = hands {
            bot.hands_rel_shoulder_body_m = h;
        }
        bot.state.x = PlaneState {
            ball_angle_rel_rad: 0.2,
            lean_rad: 0.3,
            ball_angle_rel_rate_radps: -1.0,
            lean_rate_radps: 0.5,
        };
        bot.state.y = PlaneState {
            ball_angle_rel_rad: -0.1,
            lean_rad: -0.2,
            ball_angle_rel_rate_radps: 0.5,
            lean_rate_radps: -0.2,
        };
        // A yawing body turns a forward CoM offset between the two decoupled planes, which is not
        // energy-conserving in this model; yaw spin is tested with the arms in the nominal pose.
        bot.state.yaw_rate_radps = if hands.is_none() { 0.4 } else { 0.0 };
        let scale =
            bot.params.body_mass_kg() * bot.params.gravity_mps2 * bot.params.body_com_height_m;
        let e0 = bot.energy_j();
        let mut max_drift: f64 = 0.0;
        let mut max_lean: f64 = 0.0;
        for _ in 0..10_000 {
            bot.step(&BallbotInputs::default(), &[], 0.001).unwrap();
            max_drift = max_drift.max((bot.energy_j() - e0).abs() / scale);
            max_lean = max_lean.max(bot.state.x.lean_rad.abs());
        }
        // The body falls and swings through large angles (a hard case for the integrator).
        assert!(max_lean > 1.5, "max lean {max_lean}");
        println!("hands {hands:?}: relative energy drift over 10 s {max_drift:e}");
        assert!(max_drift < 1e-6, "relative energy drift {max_drift:e}");
    }
}

#[test]
fn friction_dissipates_energy() {
    let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
    bot.state.x.lean_rad = 0.3;
    bot.state.x.ball_angle_rel_rate_radps = 2.0;
    let e0 = bot.energy_j();
    for _ in 0..500 {
        bot.step(&BallbotInputs::default(), &[], 0.001).unwrap();
    }
    // Falling lowers potential energy; with friction the total must drop strictly.
    assert!(bot.energy_j() < e0 - 1e-3);
}

#[test]
fn upright_open_loop_pole_is_6_6() {
    let p = frictionless(BallbotParams::default());
    let ev = x_plane_upright_eigenvalues(&p, &ComOffset::nominal(&p));
    let pole = max_real(&ev);
    println!("open-loop eigenvalues (notes' set): {ev:?}");
    assert!((pole - 6.6).abs() < 0.05, "unstable pole {pole}");
    let min = ev.iter().map(|c| c.re).fold(f64::INFINITY, f64::min);
    assert!((min + pole).abs() < 1e-3, "mirror pole {min}");
}

#[test]
fn older_51_7kg_set_pole_is_4_9() {
    let p = frictionless(BallbotParams::older_51_7kg());
    assert!((p.body_mass_kg() - 51.66).abs() < 0.01);
    let pole = max_real(&x_plane_upright_eigenvalues(&p, &ComOffset::nominal(&p)));
    println!("open-loop unstable pole (51.7 kg set): {pole}");
    assert!((pole - 4.9).abs() < 0.06, "unstable pole {pole}");
}

/// Continuous-time LQR by Newton-Kleinman iteration (each step a Lyapunov equation solved through
/// its Kronecker form), starting from a stabilising gain.
fn lqr(
    a: &SMatrix<f64, 4, 4>,
    b: &SMatrix<f64, 4, 1>,
    q: &SMatrix<f64, 4, 4>,
    r: f64,
    k0: SMatrix<f64, 1, 4>,
) -> SMatrix<f64, 1, 4> {
    let mut k = k0;
    for _ in 0..50 {
        let ak = a - b * k;
        let rhs = -(q + k.transpose() * k * r);
        // vec(Ak^T P + P Ak) = (I ⊗ Ak^T + Ak^T ⊗ I) vec(P)
        let mut big = SMatrix::<f64, 16, 16>::zeros();
        let akt = ak.transpose();
        // Column-major vec: vec(A X) = (I ⊗ A) vec X, vec(X B) = (B^T ⊗ I) vec X.
        for c in 0..4 {
            for i in 0..4 {
                for j in 0..4 {
                    big[(c * 4 + i, c * 4 + j)] += akt[(i, j)];
                    big[(c * 4 + i, j * 4 + i)] += akt[(c, j)];
                }
            }
        }
        let mut v = SVector::<f64, 16>::zeros();
        for c in 0..4 {
            for rr in 0..4 {
                v[c * 4 + rr] = rhs[(rr, c)];
            }
        }
        let sol = big.lu().solve(&v).expect("Lyapunov solve");
        let mut pm = SMatrix::<f64, 4, 4>::zeros();
        for c in 0..4 {
            for rr in 0..4 {
                pm[(rr, c)] = sol[c * 4 + rr];
            }
        }
        let next = (b.transpose() * pm) / r;
        if (next - k).norm() < 1e-10 {
            return next;
        }
        k = next;
    }
    k
}

#[test]
fn older_set_lqr_gain_matches_notes() {
    let p = frictionless(BallbotParams::older_51_7kg());
    let com = ComOffset::nominal(&p);
    let (a, b) = linearize(
        &p,
        &BallbotState::default(),
        &BallbotInputs::default(),
        &com,
        &[],
        1e-6,
    );
    let (ax, bx) = x_plane_block(&a, &b);
    let q = SMatrix::<f64, 4, 4>::from_diagonal(&SVector::<f64, 4>::new(1.0, 1000.0, 1.0, 10.0));
    // The group's published gain is stabilising and a good start.
    let k0 = SMatrix::<f64, 1, 4>::new(-1.0, -173.2, -2.03, -48.7);
    assert!(max_real((ax - bx * k0).complex_eigenvalues().as_slice()) < 0.0);
    let k = lqr(&ax, &bx, &q, 1.0, k0);
    println!("LQR gain (51.7 kg set): {k}");
    let expected: [f64; 4] = [-1.0, -179.0, -2.06, -49.6];
    for i in 0..4 {
        let tol = 0.03 * expected[i].abs() + 0.02;
        assert!(
            (k[i] - expected[i]).abs() < tol,
            "K[{i}] = {} vs {}",
            k[i],
            expected[i]
        );
    }
}

#[test]
fn statics_force_at_hand_height_holds_lean() {
    let p = BallbotParams::default();
    let r = p.ball_radius_m;
    let h_f = 0.92;
    let m_b = p.body_mass_kg();
    let l = p.body_com_height_m;
    let com = ComOffset::nominal(&p);
    for phi_deg in [1.0_f64, 3.0, 6.0] {
        let phi = phi_deg.to_radians();
        let s = BallbotState {
            x: PlaneState::at_rest(0.4, phi, r),
            ..Default::default()
        };
        // The chair pushes back on the robot: F_total = m_b g L sin(phi) / h_f (model notes, statics).
        let f_total = m_b * p.gravity_mps2 * l * phi.sin() / h_f;
        let point = [0.4 + (h_f - r) * phi.tan(), 0.0, h_f];
        let force = PointForce {
            point: ForcePoint::World(point),
            force_world_n: [-f_total, 0.0, 0.0],
        };
        // With the floor taking the horizontal reaction, the motor holds r F.
        let u = BallbotInputs {
            ball_torque_x_nm: r * f_total,
            ..Default::default()
        };
        let d = ballbot_derivative(&p, &s, &u, &com, &[force]);
        assert!(
            d[2].abs() < 1e-9 && d[3].abs() < 1e-9,
            "phi {phi_deg}: accel {:?}",
            &d[2..4]
        );
        // Linearised form F = m_b g L phi / h_f within the small-angle error.
        let lin = m_b * p.gravity_mps2 * l * phi / h_f;
        assert!((lin - f_total).abs() / f_total < 0.002);
        // Without the force the same lean is not an equilibrium.
        let d0 = ballbot_derivative(&p, &s, &BallbotInputs::default(), &com, &[]);
        assert!(d0[3] > 0.1);
    }
}

#[test]
fn arms_forward_shift_com_and_equilibrium_leans_back() {
    let p = BallbotParams::default();
    assert_eq!(
        ComOffset::from_hands(&p, &nominal_hands_body_m(&p)),
        ComOffset::nominal(&p)
    );
    // Hands on the handles: 0.35 m ahead of the shoulders, 0.515 m below, 0.225 m out.
    let hands = [[0.35, 0.225, -0.515], [0.35, -0.225, -0.515]];
    let com = ComOffset::from_hands(&p, &hands);
    let delta = com.lean_offset_world_rad(0.0)[0];
    println!(
        "CoM offset with hands on handles: {com:?}, delta {} deg",
        delta.to_degrees()
    );
    assert!(com.forward_m > 0.03 && com.lateral_m.abs() < 1e-12);
    assert!(delta.to_degrees() > 2.0 && delta.to_degrees() < 5.0);
    // Body upright (phi = 0) with the CoM forward falls forward; phi = -delta is the equilibrium.
    let mut s = BallbotState::default();
    let d = ballbot_derivative(&p, &s, &BallbotInputs::default(), &com, &[]);
    assert!(d[3] > 0.1);
    s.x = PlaneState::at_rest(0.0, -delta, p.ball_radius_m);
    let d = ballbot_derivative(&p, &s, &BallbotInputs::default(), &com, &[]);
    assert!(d[2].abs() < 1e-9 && d[3].abs() < 1e-9);
    let mut bot = Ballbot::new(p).unwrap();
    bot.hands_rel_shoulder_body_m = hands;
    bot.state = s;
    assert!(bot.truth().com_lean_x_rad.abs() < 1e-12);
    // Yawed by 90 deg the same offset appears in the y-z plane.
    let dy = com.lean_offset_world_rad(std::f64::consts::FRAC_PI_2);
    assert!(dy[0].abs() < 1e-12 && (dy[1] - delta).abs() < 1e-12);
}

#[test]
fn yaw_driven_by_torque_and_lateral_hand_forces() {
    let p = BallbotParams::default();
    let mut bot = Ballbot::new(p.clone()).unwrap();
    let u = BallbotInputs {
        yaw_torque_nm: 2.16,
        ..Default::default()
    };
    bot.step(&u, &[], 0.001).unwrap();
    let expected = 2.16 / p.yaw_inertia_kgm2() * 0.001;
    assert!((bot.state.yaw_rate_radps - expected).abs() < 1e-3 * expected);
    // Opposite x forces at the two hands make a pure yaw moment.
    let s = BallbotState::default();
    let z = 1.0;
    let f = |y: f64, fx: f64| PointForce {
        point: ForcePoint::World([0.3, y, z]),
        force_world_n: [fx, 0.0, 0.0],
    };
    let d = ballbot_derivative(
        &p,
        &s,
        &BallbotInputs::default(),
        &ComOffset::nominal(&p),
        &[f(0.2, -10.0), f(-0.2, 10.0)],
    );
    // tau_z = -(y F_x) summed = -(0.2 * -10 + -0.2 * 10) = 4 N m.
    assert!((d[9] - 4.0 / p.yaw_inertia_kgm2()).abs() < 1e-12);
    assert!(d[3].abs() < 1e-12);
}

#[test]
fn bad_input_is_an_error() {
    let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
    let u = BallbotInputs {
        ball_torque_x_nm: f64::NAN,
        ..Default::default()
    };
    assert!(bot.step(&u, &[], 0.001).is_err());
    assert!(bot.step(&BallbotInputs::default(), &[], 0.0).is_err());
    assert!(bot.step(&BallbotInputs::default(), &[], 0.5).is_err());
    let bad = BallbotParams {
        ball_radius_m: -1.0,
        ..Default::default()
    };
    let e = Ballbot::new(bad).unwrap_err();
    assert!(e.to_string().contains("ball_radius_m"));
}

#[test]
fn params_deserialize_with_defaults() {
    let p: BallbotParams = serde_json::from_str(r#"{"ball_radius_m": 0.2}"#).unwrap();
    assert_eq!(p.body_mass_without_arms_kg, 64.86);
    assert_eq!(p.ball_radius_m, 0.2);
    assert!(serde_json::from_str::<BallbotParams>(r#"{"ball_radius": 0.2}"#).is_err());
}
