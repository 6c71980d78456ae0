//! Ballbot dynamics: two decoupled planar ball + body models (world x-z and y-z planes) plus yaw.
//!
//! Model notes section 1 (Nagarajan et al., ICRA 2009), per plane with q = [theta, phi]:
//! theta is the ball angle relative to the body (motor angle), phi the absolute body lean, positive
//! towards +x (x-z plane) or +y (y-z plane). Ball position x_b = r (theta + phi).
//!
//! The lumped body (body + both arms) has its CoM at a body-fixed point (x_c, z_c) from the ball
//! centre, computed from the arm pose ([`ComOffset::from_hands`]). In each plane this is a pendulum of
//! length L' = sqrt(x_c^2 + z_c^2) at the angle offset delta = atan2(x_c, z_c), so every `cos phi` of the
//! notes' M, C, G becomes `cos(phi + delta)`. The whole-robot CoM lean is phi_CoM = phi + delta, and a
//! robot balanced upright in phi with the arms forward is not in equilibrium: its equilibrium body
//! lean is -delta (it leans back). The arm pose is held constant over an integration step (the arms
//! move slowly compared with 1 ms), so the Lagrangian is exact within each step.
//!
//! A force F at a point p (world position) enters as the generalised force
//! Q = [r F_x ; z_p F_x - (x_p - x_b) F_z], which is the notes' formula
//! [r F_x ; (r + h cos phi - a sin phi) F_x - (a cos phi + h sin phi) F_z] written with p's world
//! coordinates (z_p measured from the floor). Its moment about the vertical through the ball drives yaw.

use serde::{Deserialize, Serialize};

use crate::error::{SimError, check_finite};
use crate::params::BallbotParams;

/// Number of scalar states of [`BallbotState`].
pub const BALLBOT_STATE_LEN: usize = 10;

/// State of one planar ball + body model.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PlaneState {
    /// theta: ball angle relative to the body (motor angle).
    pub ball_angle_rel_rad: f64,
    /// phi: absolute body lean (towards + axis).
    pub lean_rad: f64,
    /// theta_dot.
    pub ball_angle_rel_rate_radps: f64,
    /// phi_dot.
    pub lean_rate_radps: f64,
}

impl PlaneState {
    /// Ball centre position along the plane's axis, x_b = r (theta + phi).
    pub fn ball_pos_m(&self, ball_radius_m: f64) -> f64 {
        ball_radius_m * (self.ball_angle_rel_rad + self.lean_rad)
    }

    /// Ball centre velocity along the plane's axis.
    pub fn ball_vel_mps(&self, ball_radius_m: f64) -> f64 {
        ball_radius_m * (self.ball_angle_rel_rate_radps + self.lean_rate_radps)
    }

    /// A state at rest with the ball at `ball_pos_m` and the body at `lean_rad`.
    pub fn at_rest(ball_pos_m: f64, lean_rad: f64, ball_radius_m: f64) -> Self {
        Self {
            ball_angle_rel_rad: ball_pos_m / ball_radius_m - lean_rad,
            lean_rad,
            ball_angle_rel_rate_radps: 0.0,
            lean_rate_radps: 0.0,
        }
    }

    fn to_array(self) -> [f64; 4] {
        [
            self.ball_angle_rel_rad,
            self.lean_rad,
            self.ball_angle_rel_rate_radps,
            self.lean_rate_radps,
        ]
    }

    fn from_slice(v: &[f64]) -> Self {
        Self {
            ball_angle_rel_rad: v[0],
            lean_rad: v[1],
            ball_angle_rel_rate_radps: v[2],
            lean_rate_radps: v[3],
        }
    }
}

/// Full ballbot state: x-z plane, y-z plane, yaw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BallbotState {
    /// Model in the world x-z plane.
    pub x: PlaneState,
    /// Model in the world y-z plane.
    pub y: PlaneState,
    /// Body yaw psi about the world z axis.
    pub yaw_rad: f64,
    /// Yaw rate.
    pub yaw_rate_radps: f64,
}

impl BallbotState {
    /// Flattens to `[x(4), y(4), yaw, yaw_rate]`.
    pub fn to_array(&self) -> [f64; BALLBOT_STATE_LEN] {
        let x = self.x.to_array();
        let y = self.y.to_array();
        [
            x[0],
            x[1],
            x[2],
            x[3],
            y[0],
            y[1],
            y[2],
            y[3],
            self.yaw_rad,
            self.yaw_rate_radps,
        ]
    }

    /// Inverse of [`BallbotState::to_array`]; `v` must hold at least 10 values.
    pub fn from_slice(v: &[f64]) -> Self {
        Self {
            x: PlaneState::from_slice(&v[0..4]),
            y: PlaneState::from_slice(&v[4..8]),
            yaw_rad: v[8],
            yaw_rate_radps: v[9],
        }
    }

    /// Ball centre position in the world (x, y), z = r.
    pub fn ball_centre_m(&self, ball_radius_m: f64) -> [f64; 3] {
        [
            self.x.ball_pos_m(ball_radius_m),
            self.y.ball_pos_m(ball_radius_m),
            ball_radius_m,
        ]
    }

    /// Lean in the two world planes.
    pub fn lean_world_rad(&self) -> [f64; 2] {
        [self.x.lean_rad, self.y.lean_rad]
    }
}

/// Rotates a horizontal vector by the yaw angle (body axes -> world axes).
pub fn rotate_z(yaw_rad: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = yaw_rad.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

/// Maps a body-fixed offset (body axes x forward, y left, z along the body axis) to its world-frame
/// offset for body yaw `yaw_rad` and world-plane leans `lean_world_rad`. The two planes are decoupled, so
/// this is exact for a lean in one plane and correct to first order for combined leans.
pub fn body_fixed_to_world(p_body: [f64; 3], lean_world_rad: [f64; 2], yaw_rad: f64) -> [f64; 3] {
    let [aw, bw] = rotate_z(yaw_rad, [p_body[0], p_body[1]]);
    let h = p_body[2];
    let (sx, cx) = lean_world_rad[0].sin_cos();
    let (sy, cy) = lean_world_rad[1].sin_cos();
    [
        aw * cx + h * sx,
        bw * cy + h * sy,
        h * cx * cy - aw * sx - bw * sy,
    ]
}

/// Inverse of [`body_fixed_to_world`] (exact for a lean in one plane).
pub fn world_to_body_fixed(v_world: [f64; 3], lean_world_rad: [f64; 2], yaw_rad: f64) -> [f64; 3] {
    let (sx, cx) = lean_world_rad[0].sin_cos();
    let (sy, cy) = lean_world_rad[1].sin_cos();
    let [x, y, z] = v_world;
    let aw = x * cx - z * sx;
    let bw = y * cy - z * sy;
    let h = x * sx + y * sy + z * cx * cy;
    let [a, b] = rotate_z(-yaw_rad, [aw, bw]);
    [a, b, h]
}

/// Lumped body+arms CoM offset from the ball centre in the body-fixed frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ComOffset {
    /// x_c, forward along body x.
    pub forward_m: f64,
    /// y_c, left along body y.
    pub lateral_m: f64,
    /// z_c, along the body axis.
    pub height_m: f64,
}

impl ComOffset {
    /// The nominal CoM (arms hanging): on the body axis at L.
    pub fn nominal(params: &BallbotParams) -> Self {
        Self {
            forward_m: 0.0,
            lateral_m: 0.0,
            height_m: params.body_com_height_m,
        }
    }

    /// CoM of body + arms for the given hand positions, each relative to the shoulder centre in the
    /// body-fixed frame (`[left, right]`). Each arm's CoM lies at `arm_com_fraction` along its
    /// shoulder→hand segment; the lumped L is defined with the arm CoMs hanging
    /// `arm_nominal_com_below_shoulder_m` under the shoulders, so the offset is the arm CoMs'
    /// displacement from there, weighted by m_arm / m_b.
    pub fn from_hands(params: &BallbotParams, hands_rel_shoulder_body_m: &[[f64; 3]; 2]) -> Self {
        let m_b = params.body_mass_kg();
        let w = params.arm_mass_kg / m_b;
        let f = params.arm_com_fraction;
        let mut d = [0.0; 3];
        for (i, hand) in hands_rel_shoulder_body_m.iter().enumerate() {
            let shoulder_y = if i == 0 {
                params.shoulder_lateral_m
            } else {
                -params.shoulder_lateral_m
            };
            let com = [
                f * hand[0],
                shoulder_y + f * (hand[1] - shoulder_y),
                f * hand[2],
            ];
            let nominal = [0.0, shoulder_y, -params.arm_nominal_com_below_shoulder_m];
            for k in 0..3 {
                d[k] += w * (com[k] - nominal[k]);
            }
        }
        Self {
            forward_m: d[0],
            lateral_m: d[1],
            height_m: params.body_com_height_m + d[2],
        }
    }

    /// CoM of body + arms for the arms' own CoMs (`[left, right]`, relative to the ball centre in
    /// the body-fixed frame, from the multibody arms), each of mass `arm_mass_kg`: as
    /// [`ComOffset::from_hands`], the lumped L is defined with the arm CoMs at their nominal
    /// hanging point.
    pub fn from_arm_coms(
        params: &BallbotParams,
        arm_coms_body_m: &[[f64; 3]; 2],
        arm_mass_kg: f64,
    ) -> Self {
        let w = arm_mass_kg / params.body_mass_kg();
        let mut d = [0.0; 3];
        for (i, com) in arm_coms_body_m.iter().enumerate() {
            let shoulder_y = if i == 0 {
                params.shoulder_lateral_m
            } else {
                -params.shoulder_lateral_m
            };
            let nominal = [
                0.0,
                shoulder_y,
                params.shoulder_height_m - params.arm_nominal_com_below_shoulder_m,
            ];
            for k in 0..3 {
                d[k] += w * (com[k] - nominal[k]);
            }
        }
        Self {
            forward_m: d[0],
            lateral_m: d[1],
            height_m: params.body_com_height_m + d[2],
        }
    }

    /// Horizontal offset rotated into world axes for body yaw `yaw_rad`.
    pub fn world_horizontal_m(&self, yaw_rad: f64) -> [f64; 2] {
        rotate_z(yaw_rad, [self.forward_m, self.lateral_m])
    }

    /// Angle offsets delta = atan2(x_c, z_c) of the two world planes.
    pub fn lean_offset_world_rad(&self, yaw_rad: f64) -> [f64; 2] {
        let [xw, yw] = self.world_horizontal_m(yaw_rad);
        [xw.atan2(self.height_m), yw.atan2(self.height_m)]
    }
}

/// Hand positions of the nominal (hanging) arm pose, relative to the shoulder centre in the body-fixed
/// frame: straight down under each shoulder, at the distance that puts each arm's CoM at its nominal
/// point, so that [`ComOffset::from_hands`] returns [`ComOffset::nominal`].
pub fn nominal_hands_body_m(params: &BallbotParams) -> [[f64; 3]; 2] {
    let f = params.arm_com_fraction.max(1e-6);
    let z = -params.arm_nominal_com_below_shoulder_m / f;
    [
        [0.0, params.shoulder_lateral_m, z],
        [0.0, -params.shoulder_lateral_m, z],
    ]
}

/// Where a force acts on the robot body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum ForcePoint {
    /// Fixed world point (e.g. a handle the hand grasps).
    World([f64; 3]),
    /// Body-fixed offset from the ball centre (body axes, z along the body axis).
    BodyFixed([f64; 3]),
}

/// A force acting on the robot body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PointForce {
    /// Point of application.
    pub point: ForcePoint,
    /// Force in world axes.
    pub force_world_n: [f64; 3],
}

/// Commands to the robot's actuators (world-plane ball torques, body yaw torque).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BallbotInputs {
    /// Motor torque on theta of the x-z model (positive accelerates the ball towards +x).
    pub ball_torque_x_nm: f64,
    /// Motor torque on theta of the y-z model.
    pub ball_torque_y_nm: f64,
    /// Yaw torque on the body.
    pub yaw_torque_nm: f64,
}

/// Generalised-coordinate model of one plane for a given CoM offset.
#[derive(Debug, Clone, Copy)]
struct PlaneModel {
    alpha: f64,
    beta: f64,
    gamma: f64,
    mgl: f64,
    delta: f64,
    viscous: f64,
    coulomb: f64,
    smoothing: f64,
}

impl PlaneModel {
    fn new(p: &BallbotParams, horizontal_m: f64, height_m: f64) -> Self {
        let m_b = p.body_mass_kg();
        let l = horizontal_m.hypot(height_m);
        let r = p.ball_radius_m;
        Self {
            alpha: p.ball_inertia_kgm2 + (p.ball_mass_kg + m_b) * r * r,
            beta: m_b * r * l,
            gamma: p.body_inertia_kgm2 + m_b * l * l,
            mgl: m_b * p.gravity_mps2 * l,
            delta: horizontal_m.atan2(height_m),
            viscous: p.ball_viscous_friction_nms_per_rad,
            coulomb: p.ball_coulomb_friction_nm,
            smoothing: p.coulomb_smoothing_radps,
        }
    }

    /// [theta_dd, phi_dd] from M qdd + C + G = [tau; 0] + Q_ext - [friction; 0].
    fn accel(&self, s: &PlaneState, tau_nm: f64, q_ext: [f64; 2]) -> [f64; 2] {
        let (sn, cs) = (s.lean_rad + self.delta).sin_cos();
        let phd = s.lean_rate_radps;
        let thd = s.ball_angle_rel_rate_radps;
        let m11 = self.alpha;
        let m12 = self.alpha + self.beta * cs;
        let m22 = self.alpha + self.gamma + 2.0 * self.beta * cs;
        let coriolis = -self.beta * sn * phd * phd;
        let friction = self.viscous * thd + self.coulomb * (thd / self.smoothing).tanh();
        let rhs1 = tau_nm + q_ext[0] - friction - coriolis;
        let rhs2 = q_ext[1] - coriolis + self.mgl * sn;
        let det = m11 * m22 - m12 * m12;
        [
            (m22 * rhs1 - m12 * rhs2) / det,
            (m11 * rhs2 - m12 * rhs1) / det,
        ]
    }

    fn energy_j(&self, s: &PlaneState) -> f64 {
        let cs = (s.lean_rad + self.delta).cos();
        let w = s.ball_angle_rel_rate_radps + s.lean_rate_radps;
        let phd = s.lean_rate_radps;
        0.5 * self.alpha * w * w
            + self.beta * cs * w * phd
            + 0.5 * self.gamma * phd * phd
            + self.mgl * cs
    }
}

/// Resolves a force point to its world position for the given state.
pub fn force_point_world_m(
    params: &BallbotParams,
    s: &BallbotState,
    point: &ForcePoint,
) -> [f64; 3] {
    match point {
        ForcePoint::World(p) => *p,
        ForcePoint::BodyFixed(off) => {
            let c = s.ball_centre_m(params.ball_radius_m);
            let d = body_fixed_to_world(*off, s.lean_world_rad(), s.yaw_rad);
            [c[0] + d[0], c[1] + d[1], c[2] + d[2]]
        }
    }
}

/// Time derivative of the flattened ballbot state.
///
/// `com` is the body-fixed CoM offset (held over the step), `forces` act on the body.
pub fn ballbot_derivative(
    params: &BallbotParams,
    s: &BallbotState,
    inputs: &BallbotInputs,
    com: &ComOffset,
    forces: &[PointForce],
) -> [f64; BALLBOT_STATE_LEN] {
    ballbot_derivative_with_moment(params, s, inputs, com, forces, [0.0; 3])
}

/// [`ballbot_derivative`] with a pure moment on the body as well (world axes): it drives the lean
/// of the x-z plane by its y component, the y-z plane's by minus its x component (that lean turns
/// the body about -x) and the yaw by its z component.
pub fn ballbot_derivative_with_moment(
    params: &BallbotParams,
    s: &BallbotState,
    inputs: &BallbotInputs,
    com: &ComOffset,
    forces: &[PointForce],
    moment_world_nm: [f64; 3],
) -> [f64; BALLBOT_STATE_LEN] {
    let r = params.ball_radius_m;
    let [cx, cy] = com.world_horizontal_m(s.yaw_rad);
    let mx = PlaneModel::new(params, cx, com.height_m);
    let my = PlaneModel::new(params, cy, com.height_m);
    let ball = s.ball_centre_m(r);
    let mut qx = [0.0, moment_world_nm[1]];
    let mut qy = [0.0, -moment_world_nm[0]];
    let mut yaw_torque = inputs.yaw_torque_nm + moment_world_nm[2];
    for f in forces {
        let p = force_point_world_m(params, s, &f.point);
        let [fx, fy, fz] = f.force_world_n;
        qx[0] += r * fx;
        qx[1] += p[2] * fx - (p[0] - ball[0]) * fz;
        qy[0] += r * fy;
        qy[1] += p[2] * fy - (p[1] - ball[1]) * fz;
        yaw_torque += (p[0] - ball[0]) * fy - (p[1] - ball[1]) * fx;
    }
    let ax = mx.accel(&s.x, inputs.ball_torque_x_nm, qx);
    let ay = my.accel(&s.y, inputs.ball_torque_y_nm, qy);
    let yaw_acc = (yaw_torque - params.yaw_damping_nms_per_rad * s.yaw_rate_radps)
        / params.yaw_inertia_kgm2();
    [
        s.x.ball_angle_rel_rate_radps,
        s.x.lean_rate_radps,
        ax[0],
        ax[1],
        s.y.ball_angle_rel_rate_radps,
        s.y.lean_rate_radps,
        ay[0],
        ay[1],
        s.yaw_rate_radps,
        yaw_acc,
    ]
}

/// Mechanical energy (kinetic + potential, both planes and yaw) for a fixed CoM offset. Conserved when
/// there is no input, friction or damping.
pub fn ballbot_energy_j(params: &BallbotParams, s: &BallbotState, com: &ComOffset) -> f64 {
    let [cx, cy] = com.world_horizontal_m(s.yaw_rad);
    let mx = PlaneModel::new(params, cx, com.height_m);
    let my = PlaneModel::new(params, cy, com.height_m);
    mx.energy_j(&s.x)
        + my.energy_j(&s.y)
        + 0.5 * params.yaw_inertia_kgm2() * s.yaw_rate_radps * s.yaw_rate_radps
}

/// One classic RK4 step of `f` on a fixed-size state.
pub fn rk4_step<const N: usize>(
    x: &[f64; N],
    dt: f64,
    mut f: impl FnMut(&[f64; N]) -> [f64; N],
) -> [f64; N] {
    let add = |a: &[f64; N], k: &[f64; N], h: f64| {
        let mut out = *a;
        for i in 0..N {
            out[i] += h * k[i];
        }
        out
    };
    let k1 = f(x);
    let k2 = f(&add(x, &k1, 0.5 * dt));
    let k3 = f(&add(x, &k2, 0.5 * dt));
    let k4 = f(&add(x, &k3, dt));
    let mut out = *x;
    for i in 0..N {
        out[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    out
}

/// Maximum accepted integration step.
pub const MAX_STEP_S: f64 = 0.01;

/// Ground-truth quantities of the robot derived from its state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BallbotTruth {
    /// Body lean phi per world plane.
    pub lean_x_rad: f64,
    pub lean_y_rad: f64,
    pub lean_rate_x_radps: f64,
    pub lean_rate_y_radps: f64,
    /// Whole-robot CoM lean phi_CoM = phi + atan2(x_c, z_c) per world plane.
    pub com_lean_x_rad: f64,
    pub com_lean_y_rad: f64,
    pub ball_pos_x_m: f64,
    pub ball_pos_y_m: f64,
    pub ball_vel_x_mps: f64,
    pub ball_vel_y_mps: f64,
    pub yaw_rad: f64,
    pub yaw_rate_radps: f64,
}

impl BallbotTruth {
    /// Derives the truth quantities.
    pub fn new(params: &BallbotParams, s: &BallbotState, com: &ComOffset) -> Self {
        let r = params.ball_radius_m;
        let [dx, dy] = com.lean_offset_world_rad(s.yaw_rad);
        Self {
            lean_x_rad: s.x.lean_rad,
            lean_y_rad: s.y.lean_rad,
            lean_rate_x_radps: s.x.lean_rate_radps,
            lean_rate_y_radps: s.y.lean_rate_radps,
            com_lean_x_rad: s.x.lean_rad + dx,
            com_lean_y_rad: s.y.lean_rad + dy,
            ball_pos_x_m: s.x.ball_pos_m(r),
            ball_pos_y_m: s.y.ball_pos_m(r),
            ball_vel_x_mps: s.x.ball_vel_mps(r),
            ball_vel_y_mps: s.y.ball_vel_mps(r),
            yaw_rad: s.yaw_rad,
            yaw_rate_radps: s.yaw_rate_radps,
        }
    }
}

/// A stand-alone ballbot (no wheelchair): its arms hold a fixed body-fixed pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ballbot {
    pub params: BallbotParams,
    pub state: BallbotState,
    /// Hand positions relative to the shoulder centre, body-fixed frame, `[left, right]`.
    pub hands_rel_shoulder_body_m: [[f64; 3]; 2],
    /// Simulated time.
    pub time_s: f64,
}

impl Ballbot {
    /// Upright at rest at the origin, arms hanging.
    pub fn new(params: BallbotParams) -> Result<Self, SimError> {
        params.validate()?;
        let hands = nominal_hands_body_m(&params);
        Ok(Self {
            params,
            state: BallbotState::default(),
            hands_rel_shoulder_body_m: hands,
            time_s: 0.0,
        })
    }

    /// CoM offset of the current arm pose.
    pub fn com_offset(&self) -> ComOffset {
        ComOffset::from_hands(&self.params, &self.hands_rel_shoulder_body_m)
    }

    /// Ground truth of the current state.
    pub fn truth(&self) -> BallbotTruth {
        BallbotTruth::new(&self.params, &self.state, &self.com_offset())
    }

    /// Mechanical energy at the current state.
    pub fn energy_j(&self) -> f64 {
        ballbot_energy_j(&self.params, &self.state, &self.com_offset())
    }

    /// Advances by `dt_s` with one RK4 step; inputs and forces are held over the step.
    pub fn step(
        &mut self,
        inputs: &BallbotInputs,
        forces: &[PointForce],
        dt_s: f64,
    ) -> Result<(), SimError> {
        if !(dt_s > 0.0 && dt_s <= MAX_STEP_S) {
            return Err(SimError::InvalidStep {
                dt_s,
                max_s: MAX_STEP_S,
            });
        }
        check_finite(
            "ballbot inputs",
            &[
                inputs.ball_torque_x_nm,
                inputs.ball_torque_y_nm,
                inputs.yaw_torque_nm,
            ],
        )?;
        for f in forces {
            check_finite("body force", &f.force_world_n)?;
            let p = match f.point {
                ForcePoint::World(p) | ForcePoint::BodyFixed(p) => p,
            };
            check_finite("body force point", &p)?;
        }
        check_finite("hand positions", &self.hands_rel_shoulder_body_m.concat())?;
        let com = self.com_offset();
        let params = &self.params;
        let next = rk4_step(&self.state.to_array(), dt_s, |x| {
            ballbot_derivative(params, &BallbotState::from_slice(x), inputs, &com, forces)
        });
        if next.iter().any(|v| !v.is_finite()) {
            return Err(SimError::Diverged {
                time_s: self.time_s,
            });
        }
        self.state = BallbotState::from_slice(&next);
        self.time_s += dt_s;
        Ok(())
    }
}
