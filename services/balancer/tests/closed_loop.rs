//! Closed-loop checks of the balancer against the sim crate's ballbot (1 kHz RK4 plant, 500 Hz
//! controller, torque held between controller updates).

use balancer::{
    Balancer, BalancerCommand, BalancerConfig, BalancerInput, BalancerMode, BalancerState,
    LeanCommand,
};
use nalgebra::DMatrix;
use sim::ballbot::{body_fixed_to_world, rotate_z};
use sim::{
    Ballbot, BallbotInputs, BallbotMeasurement, BallbotParams, BallbotState, SensorNoiseConfig,
    Sensors,
};

const DT_SIM: f64 = 0.001;
const DT_CTRL: f64 = 0.002;

/// The shipped sensor noise without the IMU's per-run biases: these tests judge the balancer's
/// own tracking, and a tilt bias is an error no balancer can see (0.1 deg of lean or 2 cm of ball
/// drift from the outer PD); the pusher's force loop removes its effect on the chair, and the
/// experiments run with it.
fn white_noise(seed: u64) -> SensorNoiseConfig {
    SensorNoiseConfig {
        seed,
        lean_bias_std_rad: 0.0,
        lean_rate_bias_std_radps: 0.0,
        yaw_rate_bias_std_radps: 0.0,
        ..Default::default()
    }
}

fn to_input(m: &BallbotMeasurement, bot: &Ballbot) -> BalancerInput {
    // Hand positions in {B}: the body-fixed arm pose tilted by the (true) lean, yaw removed.
    let lean = bot.state.lean_world_rad();
    let yaw = bot.state.yaw_rad;
    let hands = bot.hands_rel_shoulder_body_m.map(|h| {
        let w = body_fixed_to_world(h, lean, yaw);
        let [x, y] = rotate_z(-yaw, [w[0], w[1]]);
        [x, y, w[2]]
    });
    BalancerInput {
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
        hand_pos_body_m: Some(hands),
    }
}

struct Trace {
    t: Vec<f64>,
    com_lean_x: Vec<f64>,
    com_lean_y: Vec<f64>,
    lean_x: Vec<f64>,
    lean_y: Vec<f64>,
    ball_x: Vec<f64>,
    ball_y: Vec<f64>,
    yaw: Vec<f64>,
    des_x: Vec<f64>,
    max_torque: f64,
}

fn run(
    bot: &mut Ballbot,
    bal: &mut Balancer,
    sensors: &mut Sensors,
    duration_s: f64,
    mut command: impl FnMut(f64) -> BalancerCommand,
) -> Trace {
    let mut tr = Trace {
        t: vec![],
        com_lean_x: vec![],
        com_lean_y: vec![],
        lean_x: vec![],
        lean_y: vec![],
        ball_x: vec![],
        ball_y: vec![],
        yaw: vec![],
        des_x: vec![],
        max_torque: 0.0,
    };
    let steps = (duration_s / DT_SIM).round() as usize;
    let per_ctrl = (DT_CTRL / DT_SIM).round() as usize;
    let mut u = BallbotInputs::default();
    for i in 0..steps {
        let t = i as f64 * DT_SIM;
        if i % per_ctrl == 0 {
            let m = sensors.ballbot(&bot.truth());
            let out = bal.step(&to_input(&m, bot), &command(t), DT_CTRL).unwrap();
            u = BallbotInputs {
                ball_torque_x_nm: out.ball_torque_x_nm,
                ball_torque_y_nm: out.ball_torque_y_nm,
                yaw_torque_nm: out.yaw_torque_nm,
            };
            tr.max_torque = tr
                .max_torque
                .max(out.ball_torque_x_nm.abs())
                .max(out.ball_torque_y_nm.abs());
            tr.des_x.push(out.com_lean_des_x_rad);
        }
        bot.step(&u, &[], DT_SIM).unwrap();
        let truth = bot.truth();
        tr.t.push(t + DT_SIM);
        tr.com_lean_x.push(truth.com_lean_x_rad);
        tr.com_lean_y.push(truth.com_lean_y_rad);
        tr.lean_x.push(truth.lean_x_rad);
        tr.lean_y.push(truth.lean_y_rad);
        tr.ball_x.push(truth.ball_pos_x_m);
        tr.ball_y.push(truth.ball_pos_y_m);
        tr.yaw.push(truth.yaw_rad);
    }
    tr
}

/// The controller without the CoM lean bias (its start-up calibration is a one-off jump the
/// linearisation cannot hold; its learning has a deadband, so small-signal it is off anyway).
fn without_bias(cfg: BalancerConfig) -> BalancerConfig {
    BalancerConfig {
        com_bias_learning_rad_per_ms: 0.0,
        com_bias_calibrate_at_start: false,
        ..cfg
    }
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

#[test]
fn closed_loop_linearisation_is_stable() {
    // Discrete map over one controller period of z = [plant(10), integral(2), velocity filter(2)].
    for (label, params, cfg) in [
        (
            "default plant, matching friction compensation",
            BallbotParams::default(),
            without_bias(BalancerConfig::default()),
        ),
        (
            "frictionless plant, no compensation",
            BallbotParams {
                ball_viscous_friction_nms_per_rad: 0.0,
                ball_coulomb_friction_nm: 0.0,
                ..Default::default()
            },
            without_bias(BalancerConfig {
                friction_comp_viscous_nms_per_rad: 0.0,
                friction_comp_coulomb_nm: 0.0,
                ..Default::default()
            }),
        ),
    ] {
        check_linear_stability(label, params, cfg);
    }
}

fn check_linear_stability(label: &str, params: BallbotParams, cfg: BalancerConfig) {
    let (poles, radius) = closed_loop_poles(&params, &cfg);
    println!("{label}: closed-loop poles (continuous equivalent, 1/s): {poles:.3?}");
    println!("spectral radius {radius}");
    assert!(radius < 1.0, "unstable: spectral radius {radius}");
    // Every mode decays at least with 0.2 1/s (no near-marginal drift mode).
    assert!(poles[0].0 < -0.2, "slowest pole {:?}", poles[0]);
}

/// Poles (continuous equivalent, sorted by real part, largest first) and spectral radius of the
/// linearised discrete closed loop.
pub fn closed_loop_poles(params: &BallbotParams, cfg: &BalancerConfig) -> (Vec<(f64, f64)>, f64) {
    let n = 14;
    let map = |z: &[f64]| -> Vec<f64> {
        let mut bot = Ballbot::new(params.clone()).unwrap();
        bot.state = BallbotState::from_slice(&z[0..10]);
        let st = BalancerState {
            initialized: true,
            mode: BalancerMode::Standing,
            integral_world_ms: [z[10], z[11]],
            ball_vel_filtered_world_mps: [z[12], z[13]],
            ..Default::default()
        };
        let mut bal = Balancer::with_state(cfg.clone(), st).unwrap();
        let mut sensors = Sensors::new(SensorNoiseConfig::noiseless(0));
        let m = sensors.ballbot(&bot.truth());
        let out = bal
            .step(&to_input(&m, &bot), &BalancerCommand::default(), DT_CTRL)
            .unwrap();
        let u = BallbotInputs {
            ball_torque_x_nm: out.ball_torque_x_nm,
            ball_torque_y_nm: out.ball_torque_y_nm,
            yaw_torque_nm: out.yaw_torque_nm,
        };
        bot.step(&u, &[], DT_SIM).unwrap();
        bot.step(&u, &[], DT_SIM).unwrap();
        let s = bal.state();
        let mut next = bot.state.to_array().to_vec();
        next.extend_from_slice(&s.integral_world_ms);
        next.extend_from_slice(&s.ball_vel_filtered_world_mps);
        next
    };
    let eps = 1e-7;
    let mut jac = DMatrix::<f64>::zeros(n, n);
    for j in 0..n {
        let mut zp = vec![0.0; n];
        let mut zm = vec![0.0; n];
        zp[j] = eps;
        zm[j] = -eps;
        let (fp, fm) = (map(&zp), map(&zm));
        for i in 0..n {
            jac[(i, j)] = (fp[i] - fm[i]) / (2.0 * eps);
        }
    }
    let ev = jac.complex_eigenvalues();
    let mut poles: Vec<(f64, f64)> = ev
        .iter()
        .map(|l| {
            let s = l.ln() / DT_CTRL;
            (s.re, s.im)
        })
        .collect();
    poles.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap());
    let radius = ev.iter().map(|l| l.norm()).fold(0.0, f64::max);
    (poles, radius)
}

#[test]
fn balance_hold_60s_with_noise() {
    // Unmodelled drive friction: viscous twice what the controller compensates. (Uncompensated
    // Coulomb friction is the sensitive part: 1.4x gives 0.3 deg / 5 cm, 2x a 0.75 deg / 12 cm limit
    // cycle, because the residual Coulomb slope acts as negative ball-velocity feedback.)
    let doubled_friction = BallbotParams {
        ball_viscous_friction_nms_per_rad: 1.0,
        ball_coulomb_friction_nm: 0.5,
        ..Default::default()
    };
    for (seed, params) in [
        (1, BallbotParams::default()),
        (2, BallbotParams::default()),
        (3, BallbotParams::default()),
        (4, doubled_friction),
    ] {
        let mut bot = Ballbot::new(params).unwrap();
        let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
        let mut sensors = Sensors::new(white_noise(seed));
        let tr = run(&mut bot, &mut bal, &mut sensors, 60.0, |_| {
            BalancerCommand::default()
        });
        let max_lean = max_abs(&tr.lean_x).max(max_abs(&tr.lean_y)).to_degrees();
        let max_ball = tr
            .ball_x
            .iter()
            .zip(&tr.ball_y)
            .map(|(x, y)| x.hypot(*y))
            .fold(0.0, f64::max);
        println!(
            "seed {seed}{}: 60 s hold, max |lean| {max_lean:.3} deg, max ball excursion {:.2} mm, max torque {:.1} N m",
            if seed == 4 {
                " (unmodelled friction)"
            } else {
                ""
            },
            max_ball * 1e3,
            tr.max_torque
        );
        assert!(max_lean < 0.5, "lean {max_lean} deg");
        assert!(max_ball < 0.05, "ball {max_ball} m");
    }
}

/// (t90 from the edge, overshoot fraction) of `y` for a step of size `step` at `t0`.
fn step_metrics(t: &[f64], y: &[f64], t0: f64, step: f64) -> (f64, f64) {
    let mut t90 = f64::NAN;
    let mut peak: f64 = 0.0;
    for (ti, yi) in t.iter().zip(y) {
        if *ti < t0 {
            continue;
        }
        if t90.is_nan() && yi / step >= 0.9 {
            t90 = ti - t0;
        }
        peak = peak.max(yi / step);
    }
    (t90, (peak - 1.0).max(0.0))
}

#[test]
fn lean_step_3deg_is_tracked() {
    let step = 3.0_f64.to_radians();
    for (yaw, plane) in [
        (0.0, "x"),
        (std::f64::consts::FRAC_PI_2, "y (body x at yaw 90 deg)"),
    ] {
        let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
        bot.state.yaw_rad = yaw;
        let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
        let mut sensors = Sensors::new(white_noise(1));
        let tr = run(&mut bot, &mut bal, &mut sensors, 7.0, |t| BalancerCommand {
            lean: (t >= 1.0).then_some(LeanCommand {
                com_lean_x_rad: step,
                com_lean_y_rad: 0.0,
            }),
            yaw_setpoint_rad: Some(yaw),
            ..Default::default()
        });
        let (y, other) = if yaw == 0.0 {
            (&tr.com_lean_x, &tr.com_lean_y)
        } else {
            (&tr.com_lean_y, &tr.com_lean_x)
        };
        let (t90, overshoot) = step_metrics(&tr.t, y, 1.0, step);
        let n = y.len();
        // Mean over the last second (5-6 s after the edge).
        let final_err = (y[n - 1000..].iter().sum::<f64>() / 1000.0 - step)
            .abs()
            .to_degrees();
        println!(
            "3 deg lean step in {plane}: t90 {t90:.3} s, overshoot {:.1} %, final error {final_err:.3} deg, max torque {:.1} N m",
            overshoot * 100.0,
            tr.max_torque
        );
        assert!(t90 < 0.8, "t90 {t90}");
        assert!(overshoot < 0.15, "overshoot {overshoot}");
        assert!(final_err < 0.1, "final error {final_err} deg");
        assert!(max_abs(other).to_degrees() < 0.3, "cross-plane lean");
    }
}

#[test]
fn stale_command_returns_upright_smoothly() {
    let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
    let cfg = BalancerConfig::default();
    let mut bal = Balancer::new(cfg.clone()).unwrap();
    let mut sensors = Sensors::new(white_noise(1));
    let lean = 2.0_f64.to_radians();
    let tr = run(&mut bot, &mut bal, &mut sensors, 14.0, |t| {
        BalancerCommand {
            lean: (t < 2.0).then_some(LeanCommand {
                com_lean_x_rad: lean,
                com_lean_y_rad: 0.0,
            }),
            yaw_setpoint_rad: None,
            ..Default::default()
        }
    });
    // The desired lean never jumps: each 2 ms change stays within rate limit + the outer PD's motion.
    let max_des_step = tr
        .des_x
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    let n = tr.t.len();
    let final_lean = max_abs(&tr.com_lean_x[n - 2000..]).to_degrees();
    let final_speed = (tr.ball_x[n - 1] - tr.ball_x[n - 1001]).abs() / 1.0;
    println!(
        "stale command: max desired-lean step {:.4} deg / 2 ms, final |lean| {final_lean:.3} deg, final speed {final_speed:.4} m/s",
        max_des_step.to_degrees()
    );
    assert!(max_des_step < 1.5 * cfg.lean_command_rate_limit_radps * DT_CTRL);
    assert!(final_lean < 0.3);
    assert!(final_speed < 0.02);
    assert!(max_abs(&tr.lean_x).to_degrees() < 10.0);
}

#[test]
fn com_compensation_holds_position_with_arms_forward() {
    // Hands forward as on the wheelchair handles: the lumped CoM moves forward by about 5 cm.
    let hands = [[0.35, 0.225, -0.515], [0.35, -0.225, -0.515]];
    let mut drift = [0.0; 2];
    let mut lean_end = [0.0; 2];
    for (i, compensate) in [true, false].into_iter().enumerate() {
        let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
        bot.hands_rel_shoulder_body_m = hands;
        // The PD and the CoM model alone: the bias would learn what the model leaves out.
        let mut bal = Balancer::new(without_bias(BalancerConfig {
            compensate_arm_com: compensate,
            ..Default::default()
        }))
        .unwrap();
        let mut sensors = Sensors::new(SensorNoiseConfig::noiseless(0));
        let tr = run(&mut bot, &mut bal, &mut sensors, 20.0, |_| {
            BalancerCommand::default()
        });
        let n = tr.t.len();
        drift[i] = tr.ball_x[n - 1] - tr.ball_x[0];
        lean_end[i] = tr.lean_x[n - 1];
    }
    let delta =
        sim::ComOffset::from_hands(&BallbotParams::default(), &hands).lean_offset_world_rad(0.0)[0];
    println!(
        "arms forward (delta {:.2} deg): with compensation drift {:.3} m, body lean {:.2} deg; without drift {:.3} m, body lean {:.2} deg",
        delta.to_degrees(),
        drift[0],
        lean_end[0].to_degrees(),
        drift[1],
        lean_end[1].to_degrees()
    );
    assert!(drift[0].abs() < 0.02);
    assert!((lean_end[0] + delta).abs() < 0.1_f64.to_radians());
    // Without compensation the controller must trade a ball offset for the missing lean-back:
    // the outer PD needs phi_des = -delta, i.e. a position error delta / Kp.
    let expected = delta / BalancerConfig::default().pos_kp_rad_per_m;
    assert!(
        (drift[1] - expected).abs() < 0.15,
        "drift {} vs {expected}",
        drift[1]
    );
}

#[test]
fn yaw_pd_reaches_setpoint() {
    let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
    let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
    let mut sensors = Sensors::new(white_noise(1));
    let tr = run(&mut bot, &mut bal, &mut sensors, 5.0, |_| BalancerCommand {
        lean: None,
        yaw_setpoint_rad: Some(0.5),
        ..Default::default()
    });
    let n = tr.yaw.len();
    println!("yaw after 5 s: {:.4} rad", tr.yaw[n - 1]);
    assert!((tr.yaw[n - 1] - 0.5).abs() < 0.01);
    assert!(max_abs(&tr.yaw) < 0.5 * 1.2);
}

/// The yaw loop tracks a commanded turn: yaw and yaw rate (the rate is the PD's feedforward).
/// The old law damped the absolute yaw rate to zero (torque = kp e - kd yaw_rate), so a turn at
/// w lagged its setpoint by (kd + b) w / kp (0.165 rad at 0.3 rad/s) and, on the robot, resisted
/// the chair turning through the arms.
#[test]
fn yaw_tracks_a_constant_rate_command() {
    let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
    let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
    let mut sensors = Sensors::new(white_noise(1));
    let w = 0.3;
    let tr = run(&mut bot, &mut bal, &mut sensors, 8.0, |t| BalancerCommand {
        lean: None,
        yaw_setpoint_rad: Some(w * t),
        yaw_rate_setpoint_radps: w,
    });
    // Last 2 s: mean rate from the yaw trace, and the tracking error.
    let n = tr.yaw.len();
    let k = (2.0 / DT_SIM) as usize;
    let rate = (tr.yaw[n - 1] - tr.yaw[n - 1 - k]) / (tr.t[n - 1] - tr.t[n - 1 - k]);
    let lag = (0..k)
        .map(|i| (w * (tr.t[n - 1 - i] - DT_SIM) - tr.yaw[n - 1 - i]).abs())
        .fold(0.0, f64::max);
    println!("yaw rate {rate:.4} rad/s (cmd {w}), max |yaw error| {lag:.4} rad");
    assert!((rate - w).abs() < 0.003, "rate {rate}");
    // Only the plant's yaw damping (1 N m s/rad) is left to the proportional term: b w / kp.
    let yaw_damping = BallbotParams::default().yaw_damping_nms_per_rad;
    let expected = yaw_damping * w / BalancerConfig::default().yaw_kp_nm_per_rad;
    assert!(lag < expected + 0.01, "lag {lag} vs {expected}");
}

/// The yaw torque law itself: PD on the yaw error with the rate setpoint as feedforward; without a
/// setpoint the latched yaw is held at zero rate.
#[test]
fn yaw_torque_is_pd_on_setpoint_and_rate_setpoint() {
    let cfg = BalancerConfig::default();
    let (kp, kd) = (cfg.yaw_kp_nm_per_rad, cfg.yaw_kd_nms_per_rad);
    let mut bal = Balancer::new(cfg).unwrap();
    let input = BalancerInput {
        yaw_rad: 0.2,
        yaw_rate_radps: 0.15,
        ..Default::default()
    };
    // On the setpoint and at the commanded rate: no torque (the old law gave -kd * 0.15).
    let on = BalancerCommand {
        lean: None,
        yaw_setpoint_rad: Some(0.2),
        yaw_rate_setpoint_radps: 0.15,
    };
    let t = bal.step(&input, &on, DT_CTRL).unwrap().yaw_torque_nm;
    assert!(t.abs() < 1e-12, "{t}");
    let off = BalancerCommand {
        yaw_setpoint_rad: Some(0.25),
        yaw_rate_setpoint_radps: 0.1,
        ..on
    };
    let t = bal.step(&input, &off, DT_CTRL).unwrap().yaw_torque_nm;
    assert!((t - (kp * 0.05 + kd * (0.1 - 0.15))).abs() < 1e-9, "{t}");
    // Stale (no setpoint): the rate setpoint is ignored, the latched 0.25 rad is held at zero rate.
    let stale = BalancerCommand {
        yaw_setpoint_rad: None,
        yaw_rate_setpoint_radps: 0.3,
        ..on
    };
    let t = bal.step(&input, &stale, DT_CTRL).unwrap().yaw_torque_nm;
    assert!((t - (kp * 0.05 - kd * 0.15)).abs() < 1e-9, "{t}");
    // A non-finite rate setpoint is refused.
    let bad = BalancerCommand {
        yaw_rate_setpoint_radps: f64::NAN,
        ..on
    };
    assert!(bal.step(&input, &bad, DT_CTRL).is_err());
}

#[test]
fn state_handover_continues_exactly() {
    let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
    let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
    let mut sensors = Sensors::new(white_noise(1));
    let cmd = |t: f64| BalancerCommand {
        lean: (t > 0.2).then_some(LeanCommand {
            com_lean_x_rad: 0.03,
            com_lean_y_rad: -0.01,
        }),
        yaw_setpoint_rad: Some(0.1),
        ..Default::default()
    };
    run(&mut bot, &mut bal, &mut sensors, 1.0, cmd);
    let json = serde_json::to_string(bal.state()).unwrap();
    let state: BalancerState = serde_json::from_str(&json).unwrap();
    let mut successor = Balancer::with_state(BalancerConfig::default(), state).unwrap();
    let m = sensors.ballbot(&bot.truth());
    let input = to_input(&m, &bot);
    let a = bal.step(&input, &cmd(1.0), DT_CTRL).unwrap();
    let b = successor.step(&input, &cmd(1.0), DT_CTRL).unwrap();
    assert_eq!(a, b);
    assert!(a.com_lean_des_x_rad != 0.0);
}

#[test]
fn bad_input_and_config_rejected_and_torque_limited() {
    let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
    let mut input = BalancerInput {
        lean_x_rad: f64::NAN,
        ..Default::default()
    };
    let err = bal
        .step(&input, &BalancerCommand::default(), DT_CTRL)
        .unwrap_err();
    assert!(err.to_string().contains("lean_x_rad"));
    input.lean_x_rad = 0.0;
    assert!(bal.step(&input, &BalancerCommand::default(), 0.0).is_err());
    let cmd = BalancerCommand {
        lean: Some(LeanCommand {
            com_lean_x_rad: f64::INFINITY,
            com_lean_y_rad: 0.0,
        }),
        yaw_setpoint_rad: None,
        ..Default::default()
    };
    assert!(bal.step(&input, &cmd, DT_CTRL).is_err());
    assert!(
        Balancer::new(BalancerConfig {
            torque_limit_nm: -1.0,
            ..Default::default()
        })
        .is_err()
    );
    for weight in [[1.5, 0.0], [0.0, -0.1], [f64::NAN, 0.0]] {
        let err = Balancer::new(BalancerConfig {
            com_setpoint_rate_weight: weight,
            ..Default::default()
        })
        .err()
        .unwrap_or_else(|| panic!("weight {weight:?} accepted"));
        assert!(
            err.to_string().contains("com_setpoint_rate_weight"),
            "{err}"
        );
    }
    // A 35 deg lean error saturates at the limit.
    input.lean_x_rad = 35.0_f64.to_radians();
    input.lean_y_rad = -35.0_f64.to_radians();
    let out = bal
        .step(&input, &BalancerCommand::default(), DT_CTRL)
        .unwrap();
    assert_eq!(out.ball_torque_x_nm, 100.0);
    assert_eq!(out.ball_torque_y_nm, -100.0);
    assert!(out.saturated);
    // Commands beyond the lean limit are clamped.
    let mut bal = Balancer::new(BalancerConfig::default()).unwrap();
    let big = BalancerCommand {
        lean: Some(LeanCommand {
            com_lean_x_rad: 0.5,
            com_lean_y_rad: 0.0,
        }),
        yaw_setpoint_rad: None,
        ..Default::default()
    };
    let mut last = 0.0;
    for _ in 0..1000 {
        last = bal
            .step(&BalancerInput::default(), &big, DT_CTRL)
            .unwrap()
            .com_lean_des_x_rad;
    }
    assert!((last - 10.0_f64.to_radians()).abs() < 1e-12);
}

#[test]
fn com_bias_learning_and_start_calibration_hold_a_mismatched_robot() {
    // The truth's arms are heavier with their CoM nearer the hands than the controller's model
    // (as config/truth/robot.toml against config/robot.toml): with the hands forward the true CoM
    // sits ~1 cm ahead of the modelled one.
    let hands = [[0.35, 0.225, -0.515], [0.35, -0.225, -0.515]];
    let truth = BallbotParams {
        arm_mass_kg: 13.5,
        arm_com_fraction: 0.6,
        ..Default::default()
    };
    let mut result = vec![];
    for learn in [false, true] {
        let mut bot = Ballbot::new(truth.clone()).unwrap();
        bot.hands_rel_shoulder_body_m = hands;
        // Start balanced, the true CoM over the ball, as a robot placed standing.
        let delta = sim::ComOffset::from_hands(&truth, &hands).lean_offset_world_rad(0.0)[0];
        bot.state.x = sim::ballbot::PlaneState::at_rest(0.0, -delta, truth.ball_radius_m);
        let defaults = BalancerConfig::default();
        let mut bal = Balancer::new(BalancerConfig {
            com_bias_learning_rad_per_ms: if learn { 0.03 } else { 0.0 },
            com_bias_calibrate_at_start: learn,
            ..defaults
        })
        .unwrap();
        let mut sensors = Sensors::new(SensorNoiseConfig::noiseless(0));
        let tr = run(&mut bot, &mut bal, &mut sensors, 30.0, |_| {
            BalancerCommand::default()
        });
        let x0 = tr.ball_x[0];
        let max_drift = tr.ball_x.iter().fold(0.0_f64, |m, x| m.max((x - x0).abs()));
        let n = tr.t.len();
        let end_drift = (tr.ball_x[n - 1] - x0).abs();
        let max_com_lean = max_abs(&tr.com_lean_x).to_degrees();
        println!(
            "learn {learn}: max drift {max_drift:.3} m, end {end_drift:.3} m, max CoM lean {max_com_lean:.2} deg"
        );
        result.push((max_drift, end_drift, max_com_lean));
    }
    let (off, on) = (result[0], result[1]);
    // Without: the PD holds the CoM error only with the ball well off its hold point.
    assert!(off.1 > 0.05, "the mismatch must matter: {off:?}");
    assert!(on.0 < 0.03 && on.1 < 0.025, "learnt: {on:?}");
    assert!(on.2 < 0.3, "learnt: {on:?}");
}

/// RMS error (deg) of the CoM lean against a pusher-like lean trajectory on body axis `body_axis`
/// (0 forward, 1 lateral) at the given yaw, sent at 100 Hz: up to 5 deg in 0.4 s, back to 1 deg by
/// 0.8 s, held.
fn trajectory_error_deg(weight: [f64; 2], yaw: f64, body_axis: usize) -> f64 {
    let cfg = BalancerConfig {
        com_setpoint_rate_weight: weight,
        ..BalancerConfig::default()
    };
    let mut bot = Ballbot::new(BallbotParams::default()).unwrap();
    bot.state.yaw_rad = yaw;
    let mut bal = Balancer::new(cfg).unwrap();
    let mut sensors = Sensors::new(white_noise(3));
    let lean_at = |t: f64| -> f64 {
        let s = t - 1.0;
        let deg = if s < 0.0 {
            0.0
        } else if s < 0.4 {
            5.0 * s / 0.4
        } else if s < 0.8 {
            5.0 - 4.0 * (s - 0.4) / 0.4
        } else {
            1.0
        };
        deg.to_radians()
    };
    let sample = |t: f64| (t * 100.0).floor() / 100.0;
    let tr = run(&mut bot, &mut bal, &mut sensors, 3.0, |t| {
        let l = lean_at(sample(t));
        BalancerCommand {
            lean: Some(LeanCommand {
                com_lean_x_rad: if body_axis == 0 { l } else { 0.0 },
                com_lean_y_rad: if body_axis == 1 { l } else { 0.0 },
            }),
            yaw_setpoint_rad: Some(yaw),
            ..Default::default()
        }
    });
    let (mut sum, mut n) = (0.0, 0);
    for (i, t) in tr.t.iter().enumerate() {
        if (1.0..2.5).contains(t) {
            // The lean in body axes: the world lean rotated back by the (held) yaw.
            let body = rotate_z(-yaw, [tr.com_lean_x[i], tr.com_lean_y[i]]);
            sum += (body[body_axis] - lean_at(*t)).powi(2);
            n += 1;
        }
    }
    (sum / n as f64).sqrt().to_degrees()
}

/// The desired lean's rate in the derivative term (2-DOF) follows a moving lean command sooner,
/// per body axis. It enters through the setpoint only, so the loop's poles are those of
/// `closed_loop_linearisation_is_stable`.
#[test]
fn a_setpoint_rate_weight_follows_a_lean_trajectory_sooner_on_its_axis() {
    let off = trajectory_error_deg([0.0, 0.0], 0.0, 0);
    let half = trajectory_error_deg([0.5, 0.0], 0.0, 0);
    let full = trajectory_error_deg([1.0, 0.0], 0.0, 0);
    println!("lean trajectory RMS error, forward: c 0 {off:.3} deg, 0.5 {half:.3}, 1 {full:.3}");
    assert!(half < 0.8 * off, "c 0.5: {half} vs {off} deg");
    assert!(full < half, "c 1: {full} vs {half} deg");
    // At yaw 90 deg body x is world y: the weight follows the body axis, not the world plane.
    let turned = trajectory_error_deg([0.5, 0.0], std::f64::consts::FRAC_PI_2, 0);
    assert!(turned < 0.8 * off, "yaw 90 deg: {turned} vs {off} deg");
    // A forward weight leaves the lateral lean as it was.
    let lateral_off = trajectory_error_deg([0.0, 0.0], 0.0, 1);
    let lateral_fwd_only = trajectory_error_deg([0.5, 0.0], 0.0, 1);
    assert!(
        (lateral_fwd_only - lateral_off).abs() < 0.02 * lateral_off,
        "lateral: {lateral_fwd_only} vs {lateral_off} deg"
    );
}
