//! Coupled plant: ballbot + two rigid hand grasps + wheelchair truth model, one state vector, fixed-step
//! RK4 (1 kHz nominal).
//!
//! Coupling: each hand rigidly grasps its handle (hand position = handle position, which moves with the
//! chair). The arm exerts its commanded task-space force F_i (from the arm controller, held between
//! updates, saturated here) on the handle; -F_i acts on the robot body at the hand point. The arms are
//! massless links: their mass is lumped into the body, whose CoM moves with the hand positions
//! ([`ComOffset::from_hands`], held over a step). On the chair, the handle forces in {W} map to
//! (F_x, tau_O) through `wheelchair::ChairGeometry::handle_forces_to_wrench`; the lateral resultant and
//! the vertical forces are taken by the wheels and the floor.
//!
//! State: `[ballbot (10), chair x, y, heading, v, omega]`.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use wheelchair::{ChairGeometry, ChairState, TruthModel, TruthParams};

use crate::arms::{
    ArmJointMeasurement, ArmModelKind, ArmPlantConfig, Arms, ArmsSnapshot, HandleInA,
};
use crate::ballbot::{
    BALLBOT_STATE_LEN, BallbotInputs, BallbotState, BallbotTruth, ComOffset, ForcePoint,
    MAX_STEP_S, PlaneState, PointForce, ballbot_derivative_with_moment, body_fixed_to_world,
    rk4_step, rotate_z, world_to_body_fixed,
};
use crate::error::{SimError, check_finite};
use crate::params::BallbotParams;
use crate::sensors::{
    ArmMeasurement, ArmTruth, BallbotMeasurement, ChairOdometry, SensorNoiseConfig, Sensors,
};
use crate::watchdog::{MotorWatchdog, WatchdogConfig};
use armdyn::{BaseMotion, DOF};
use nalgebra::{Matrix3, Vector3};

/// Length of the plant state vector.
pub const PLANT_STATE_LEN: usize = BALLBOT_STATE_LEN + 5;

/// Initial placement: the robot stands behind the chair with its hands on the handles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InitialPose {
    /// Rear-axle centre O of the chair in the world.
    pub chair_x_m: f64,
    pub chair_y_m: f64,
    pub chair_heading_rad: f64,
    /// D: robot shoulder centre behind O along the chair's x axis (model notes erratum 6).
    pub shoulder_behind_axle_m: f64,
    /// Start the body at its static equilibrium lean (CoM over the ball, phi = -delta); otherwise
    /// upright (phi = 0).
    pub start_at_equilibrium_lean: bool,
}

impl Default for InitialPose {
    fn default() -> Self {
        Self {
            chair_x_m: 0.0,
            chair_y_m: 0.0,
            chair_heading_rad: 0.0,
            shoulder_behind_axle_m: 0.5,
            start_at_equilibrium_lean: true,
        }
    }
}

/// Everything that defines a plant run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantConfig {
    pub robot: BallbotParams,
    /// Chair truth parameters including the load (mass, CoM offset, inertia).
    pub chair: TruthParams,
    pub geometry: ChairGeometry,
    pub initial: InitialPose,
    pub noise: SensorNoiseConfig,
    pub watchdog: WatchdogConfig,
    /// Per-axis saturation of the commanded arm force ({B} axes), as the arm drivers would limit it.
    pub arm_force_limit_n: [f64; 3],
    /// The arm model (force sources or multibody chains) and the multibody arms' truth.
    pub arms: ArmPlantConfig,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            robot: BallbotParams::default(),
            chair: TruthParams::default(),
            geometry: ChairGeometry::default(),
            initial: InitialPose::default(),
            noise: SensorNoiseConfig::default(),
            watchdog: WatchdogConfig::default(),
            arm_force_limit_n: [80.0, 80.0, 100.0],
            arms: ArmPlantConfig::default(),
        }
    }
}

/// A force pushing the robot body at a height above the floor (compliance tests).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExternalBodyForce {
    pub force_world_n: [f64; 3],
    /// Height of the point of application above the floor (on the body axis).
    pub height_above_floor_m: f64,
}

/// A ball/yaw torque command with its stamp (sim time of the producer).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TorqueCommand {
    pub stamp_s: f64,
    pub ball_torque_x_nm: f64,
    pub ball_torque_y_nm: f64,
    pub yaw_torque_nm: f64,
}

/// Inputs for one step. `None` keeps the previous command (held).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PlantInputs {
    /// New torque command (goes through the motor-driver watchdog).
    pub torque: Option<TorqueCommand>,
    /// New arm force commands in {B}, `[left, right]`, force each hand exerts on its handle
    /// (force-source arms).
    pub arm_force_body_n: Option<[[f64; 3]; 2]>,
    /// New joint torque commands `[left, right]` (multibody arms).
    pub arm_torque_nm: Option<[[f64; DOF]; 2]>,
    /// Disturbance on the body during this step.
    pub external_force: Option<ExternalBodyForce>,
}

/// Ground truth of the whole plant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlantTruth {
    pub time_s: f64,
    pub robot: BallbotTruth,
    pub arms: ArmTruth,
    pub chair: ChairOdometry,
    /// Applied (watchdog-filtered) ball/yaw torques.
    pub applied_torque_nm: [f64; 3],
}

/// What of the [`Plant`] evolves: its state vector, clock, motor watchdog, arm forces and sensors
/// (their biases, drifts, random generators and the camera's pending samples).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantSnapshot {
    pub state: Vec<f64>,
    pub time_s: f64,
    pub watchdog: MotorWatchdog,
    pub arm_force_body_n: [[f64; 3]; 2],
    pub sensors: Sensors,
    pub chair_accel_w_mps2: [f64; 2],
    pub chair_yaw_accel_radps2: f64,
    /// The multibody arms (None with force-source arms).
    pub arms: Option<ArmsSnapshot>,
}

/// [`PlantSnapshot`] borrowed from the plant, to encode without copying (the checkpoint is
/// written every tick): it serializes to the same bytes, and decodes as a `PlantSnapshot`.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PlantSnapshotRef<'a> {
    pub state: &'a [f64],
    pub time_s: f64,
    pub watchdog: &'a MotorWatchdog,
    pub arm_force_body_n: [[f64; 3]; 2],
    pub sensors: &'a Sensors,
    pub chair_accel_w_mps2: [f64; 2],
    pub chair_yaw_accel_radps2: f64,
    pub arms: Option<ArmsSnapshot>,
}

/// The coupled simulator.
#[derive(Debug, Clone)]
pub struct Plant {
    config: PlantConfig,
    chair_model: TruthModel,
    state: [f64; PLANT_STATE_LEN],
    time_s: f64,
    watchdog: MotorWatchdog,
    arm_force_body_n: [[f64; 3]; 2],
    sensors: Sensors,
    /// Acceleration of O in {W} over the last step [forward, lateral (v omega)].
    chair_accel_w_mps2: [f64; 2],
    /// Yaw acceleration of the chair over the last step.
    chair_yaw_accel_radps2: f64,
    /// The multibody arms (`arms.model = "multibody"`).
    arms: Option<Arms>,
}

/// How the arms act on the body and the chair over one step (world axes).
struct ArmLoads {
    /// Force each hand exerts on its handle.
    on_handles_n: [[f64; 3]; 2],
    /// Force-source arms: the handles' reaction acts on the body at the handle points.
    reaction_at_handles: bool,
    /// Multibody arms: what they add to the body's lumped model, at the ball centre.
    body_force_n: [f64; 3],
    body_moment_nm: [f64; 3],
}

/// The body frame {A} in world axes: body-fixed to world, as [`body_fixed_to_world`] maps.
fn body_rotation(lean: [f64; 2], yaw: f64) -> Matrix3<f64> {
    let c = |e: [f64; 3]| Vector3::from(body_fixed_to_world(e, lean, yaw));
    Matrix3::from_columns(&[c([1.0, 0.0, 0.0]), c([0.0, 1.0, 0.0]), c([0.0, 0.0, 1.0])])
}

/// Angular velocity of the body in world axes: the x-z lean turns it about +y, the y-z lean
/// about -x.
fn body_rate_world(robot: &BallbotState) -> Vector3<f64> {
    Vector3::new(
        -robot.y.lean_rate_radps,
        robot.x.lean_rate_radps,
        robot.yaw_rate_radps,
    )
}

/// {A} in the world at one instant.
struct BodyFrame {
    r: Matrix3<f64>,
    r_inv: Matrix3<f64>,
    ball_m: Vector3<f64>,
    ball_vel_mps: Vector3<f64>,
    omega_world: Vector3<f64>,
}

fn chair_err(e: wheelchair::ModelError) -> SimError {
    SimError::Wheelchair(e.to_string())
}

impl Plant {
    /// Builds the plant at its initial pose.
    pub fn new(config: PlantConfig) -> Result<Self, SimError> {
        config.robot.validate()?;
        let chair_model = TruthModel::new(config.chair, config.geometry).map_err(chair_err)?;
        let ip = &config.initial;
        check_finite(
            "initial pose",
            &[
                ip.chair_x_m,
                ip.chair_y_m,
                ip.chair_heading_rad,
                ip.shoulder_behind_axle_m,
            ],
        )?;
        for v in config.arm_force_limit_n {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::InvalidParameter {
                    name: "arm_force_limit_n",
                    value: v,
                    reason: "must be finite and >= 0",
                });
            }
        }
        let watchdog = MotorWatchdog::new(config.watchdog)?;
        let sensors = Sensors::new(config.noise.clone());
        let arms = match config.arms.model {
            ArmModelKind::ForceSource => None,
            ArmModelKind::Multibody => Some(Arms::new(
                config.arms.clone(),
                config.robot.shoulder_height_m,
                config.noise.seed,
            )?),
        };
        let mut plant = Self {
            arms,
            chair_model,
            state: [0.0; PLANT_STATE_LEN],
            time_s: 0.0,
            watchdog,
            arm_force_body_n: [[0.0; 3]; 2],
            sensors,
            chair_accel_w_mps2: [0.0; 2],
            chair_yaw_accel_radps2: 0.0,
            config,
        };
        plant.place_initial()?;
        plant.advance_sensors();
        Ok(plant)
    }

    fn place_initial(&mut self) -> Result<(), SimError> {
        let ip = self.config.initial.clone();
        let (s, c) = ip.chair_heading_rad.sin_cos();
        let shoulder = [
            ip.chair_x_m - ip.shoulder_behind_axle_m * c,
            ip.chair_y_m - ip.shoulder_behind_axle_m * s,
        ];
        let chair = ChairState {
            x_m: ip.chair_x_m,
            y_m: ip.chair_y_m,
            heading_rad: ip.chair_heading_rad,
            v_mps: 0.0,
            omega_radps: 0.0,
        };
        // Fixed-point iteration: the equilibrium lean depends on the hands, which depend on the lean.
        let mut lean = [0.0; 2];
        for _ in 0..20 {
            let robot = self.robot_at(shoulder, lean, ip.chair_heading_rad);
            self.set_state(&robot, &chair);
            let handles = self.handles_in_a(&self.state).map(|h| h.pos_m);
            if let Some(arms) = self.arms.as_mut() {
                arms.place_on(&handles)?;
            }
            if !ip.start_at_equilibrium_lean {
                break;
            }
            let com = self.com_offset(&self.state);
            let d = com.lean_offset_world_rad(ip.chair_heading_rad);
            lean = [-d[0], -d[1]];
        }
        if self.state.iter().any(|v| !v.is_finite()) {
            return Err(SimError::Diverged { time_s: 0.0 });
        }
        Ok(())
    }

    /// Robot state at rest with its shoulder centre at `shoulder` (world x, y).
    fn robot_at(&self, shoulder: [f64; 2], lean: [f64; 2], yaw: f64) -> BallbotState {
        let p = &self.config.robot;
        let off = body_fixed_to_world([0.0, 0.0, p.shoulder_height_m], lean, yaw);
        BallbotState {
            x: PlaneState::at_rest(shoulder[0] - off[0], lean[0], p.ball_radius_m),
            y: PlaneState::at_rest(shoulder[1] - off[1], lean[1], p.ball_radius_m),
            yaw_rad: yaw,
            yaw_rate_radps: 0.0,
        }
    }

    fn set_state(&mut self, robot: &BallbotState, chair: &ChairState) {
        self.state[..BALLBOT_STATE_LEN].copy_from_slice(&robot.to_array());
        self.state[BALLBOT_STATE_LEN..].copy_from_slice(&chair.to_array());
    }

    fn split(x: &[f64; PLANT_STATE_LEN]) -> (BallbotState, ChairState) {
        let robot = BallbotState::from_slice(&x[..BALLBOT_STATE_LEN]);
        let mut c = [0.0; 5];
        c.copy_from_slice(&x[BALLBOT_STATE_LEN..]);
        (robot, ChairState::from_array(c))
    }

    /// World positions of the handles `[left, right]`.
    fn handles_world(&self, chair: &ChairState) -> [[f64; 3]; 2] {
        let g = &self.config.geometry;
        let (s, c) = chair.heading_rad.sin_cos();
        [g.left_handle_m(), g.right_handle_m()].map(|r: Vector2<f64>| {
            [
                chair.x_m + c * r.x - s * r.y,
                chair.y_m + s * r.x + c * r.y,
                g.handle_height_m,
            ]
        })
    }

    fn shoulder_world(&self, robot: &BallbotState) -> [f64; 3] {
        let p = &self.config.robot;
        let c = robot.ball_centre_m(p.ball_radius_m);
        let d = body_fixed_to_world(
            [0.0, 0.0, p.shoulder_height_m],
            robot.lean_world_rad(),
            robot.yaw_rad,
        );
        [c[0] + d[0], c[1] + d[1], c[2] + d[2]]
    }

    /// Lumped CoM: the multibody arms' CoMs, or the hands at the handles.
    fn com_offset(&self, x: &[f64; PLANT_STATE_LEN]) -> ComOffset {
        if let Some(arms) = &self.arms {
            let (coms, mass) = arms.com_a();
            return ComOffset::from_arm_coms(
                &self.config.robot,
                &coms.map(|c| [c.x, c.y, c.z]),
                mass,
            );
        }
        let (robot, chair) = Self::split(x);
        let sh = self.shoulder_world(&robot);
        let hands = self.handles_world(&chair).map(|h| {
            world_to_body_fixed(
                [h[0] - sh[0], h[1] - sh[1], h[2] - sh[2]],
                robot.lean_world_rad(),
                robot.yaw_rad,
            )
        });
        ComOffset::from_hands(&self.config.robot, &hands)
    }

    fn derivative(
        &self,
        x: &[f64; PLANT_STATE_LEN],
        torque: &BallbotInputs,
        loads: &ArmLoads,
        com: &ComOffset,
        external: Option<&ExternalBodyForce>,
    ) -> Result<[f64; PLANT_STATE_LEN], SimError> {
        let arm_world = &loads.on_handles_n;
        let (robot, chair) = Self::split(x);
        let handles = self.handles_world(&chair);
        let mut forces = Vec::with_capacity(3);
        if loads.reaction_at_handles {
            for (h, f) in handles.iter().zip(arm_world) {
                forces.push(PointForce {
                    point: ForcePoint::World(*h),
                    force_world_n: [-f[0], -f[1], -f[2]],
                });
            }
        } else {
            forces.push(PointForce {
                point: ForcePoint::BodyFixed([0.0; 3]),
                force_world_n: loads.body_force_n,
            });
        }
        if let Some(e) = external {
            forces.push(PointForce {
                point: ForcePoint::BodyFixed([
                    0.0,
                    0.0,
                    e.height_above_floor_m - self.config.robot.ball_radius_m,
                ]),
                force_world_n: e.force_world_n,
            });
        }
        let rd = ballbot_derivative_with_moment(
            &self.config.robot,
            &robot,
            torque,
            com,
            &forces,
            loads.body_moment_nm,
        );
        // Handle forces into {W}.
        let (s, c) = chair.heading_rad.sin_cos();
        let to_chair = |f: &[f64; 3]| Vector2::new(c * f[0] + s * f[1], -s * f[0] + c * f[1]);
        let wrench = self
            .config
            .geometry
            .handle_forces_to_wrench(to_chair(&arm_world[0]), to_chair(&arm_world[1]));
        let cd = self
            .chair_model
            .state_derivative(&chair, wrench)
            .map_err(chair_err)?;
        let mut out = [0.0; PLANT_STATE_LEN];
        out[..BALLBOT_STATE_LEN].copy_from_slice(&rd);
        out[BALLBOT_STATE_LEN..].copy_from_slice(&cd);
        Ok(out)
    }

    /// Arm forces (held command, saturated) rotated from {B} to world axes.
    fn arm_forces_world(&self, yaw: f64) -> [[f64; 3]; 2] {
        let lim = self.config.arm_force_limit_n;
        self.arm_force_body_n.map(|f| {
            let fb = [
                f[0].clamp(-lim[0], lim[0]),
                f[1].clamp(-lim[1], lim[1]),
                f[2].clamp(-lim[2], lim[2]),
            ];
            let [wx, wy] = rotate_z(yaw, [fb[0], fb[1]]);
            [wx, wy, fb[2]]
        })
    }

    /// Advances by `dt_s` (one RK4 step; commands held over the step).
    pub fn step(&mut self, inputs: &PlantInputs, dt_s: f64) -> Result<(), SimError> {
        if !(dt_s > 0.0 && dt_s <= MAX_STEP_S) {
            return Err(SimError::InvalidStep {
                dt_s,
                max_s: MAX_STEP_S,
            });
        }
        if let Some(t) = inputs.torque {
            self.watchdog.command(
                t.stamp_s,
                [t.ball_torque_x_nm, t.ball_torque_y_nm, t.yaw_torque_nm],
            )?;
        }
        if let Some(f) = inputs.arm_force_body_n {
            check_finite("arm force command", &f.concat())?;
            self.arm_force_body_n = f;
        }
        if let (Some(t), Some(arms)) = (inputs.arm_torque_nm, self.arms.as_mut()) {
            arms.command(&t)?;
        }
        if let Some(e) = &inputs.external_force {
            check_finite("external force", &e.force_world_n)?;
            check_finite("external force height", &[e.height_above_floor_m])?;
        }
        let tau = self.watchdog.output(self.time_s);
        let torque = BallbotInputs {
            ball_torque_x_nm: tau[0],
            ball_torque_y_nm: tau[1],
            yaw_torque_nm: tau[2],
        };
        // Arm forces are body-frame commands: use the yaw at the start of the step (held, like the
        // command itself); the CoM offset is held too.
        let loads = match self.arms.is_some() {
            false => ArmLoads {
                on_handles_n: self.arm_forces_world(self.state[8]),
                reaction_at_handles: true,
                body_force_n: [0.0; 3],
                body_moment_nm: [0.0; 3],
            },
            true => self.step_arms(dt_s)?,
        };
        let com = self.com_offset(&self.state);
        let x0 = self.state;
        let mut err = None;
        let next = rk4_step(&self.state, dt_s, |x| {
            match self.derivative(x, &torque, &loads, &com, inputs.external_force.as_ref()) {
                Ok(d) => d,
                Err(e) => {
                    err.get_or_insert(e);
                    [0.0; PLANT_STATE_LEN]
                }
            }
        });
        if let Some(e) = err {
            return Err(e);
        }
        if next.iter().any(|v| !v.is_finite()) {
            return Err(SimError::Diverged {
                time_s: self.time_s,
            });
        }
        let (v0, w0) = (
            self.state[BALLBOT_STATE_LEN + 3],
            self.state[BALLBOT_STATE_LEN + 4],
        );
        self.state = next;
        self.time_s += dt_s;
        let (v, w) = (
            self.state[BALLBOT_STATE_LEN + 3],
            self.state[BALLBOT_STATE_LEN + 4],
        );
        self.chair_accel_w_mps2 = [(v - v0) / dt_s, v * w];
        self.chair_yaw_accel_radps2 = (w - w0) / dt_s;
        if let Some(arms) = self.arms.as_mut() {
            let (r0, _) = Self::split(&x0);
            let (r1, _) = Self::split(&self.state);
            let rb = self.config.robot.ball_radius_m;
            let w = (body_rate_world(&r1) - body_rate_world(&r0)) / dt_s;
            arms.set_base_accel_world([
                [w.x, w.y, w.z],
                [
                    (r1.x.ball_vel_mps(rb) - r0.x.ball_vel_mps(rb)) / dt_s,
                    (r1.y.ball_vel_mps(rb) - r0.y.ball_vel_mps(rb)) / dt_s,
                    0.0,
                ],
            ]);
        }
        self.advance_sensors();
        Ok(())
    }

    /// The body's frame {A}: rotation to world, its inverse, the ball centre and its velocity,
    /// the body's angular velocity (world axes).
    fn body_frame(&self, x: &[f64; PLANT_STATE_LEN]) -> BodyFrame {
        let (robot, _) = Self::split(x);
        let rb = self.config.robot.ball_radius_m;
        let r = body_rotation(robot.lean_world_rad(), robot.yaw_rad);
        BodyFrame {
            r,
            r_inv: r.try_inverse().unwrap_or_else(|| r.transpose()),
            ball_m: Vector3::from(robot.ball_centre_m(rb)),
            ball_vel_mps: Vector3::new(robot.x.ball_vel_mps(rb), robot.y.ball_vel_mps(rb), 0.0),
            omega_world: body_rate_world(&robot),
        }
    }

    /// The handles relative to {A}, in {A}.
    fn handles_in_a(&self, x: &[f64; PLANT_STATE_LEN]) -> [HandleInA; 2] {
        let (_, chair) = Self::split(x);
        let f = self.body_frame(x);
        let omega_a = f.r_inv * f.omega_world;
        let vel = self.handle_velocities_world(&chair);
        let pos = self.handles_world(&chair);
        [0, 1].map(|i| {
            let p = f.r_inv * (Vector3::from(pos[i]) - f.ball_m);
            HandleInA {
                pos_m: p,
                vel_mps: f.r_inv * (Vector3::from(vel[i]) - f.ball_vel_mps) - omega_a.cross(&p),
            }
        })
    }

    /// World velocities of the handles (rigid on the chair).
    fn handle_velocities_world(&self, chair: &ChairState) -> [[f64; 3]; 2] {
        let (s, c) = chair.heading_rad.sin_cos();
        self.handles_world(chair).map(|hw| {
            let rel = [hw[0] - chair.x_m, hw[1] - chair.y_m];
            [
                chair.v_mps * c - chair.omega_radps * rel[1],
                chair.v_mps * s + chair.omega_radps * rel[0],
                0.0,
            ]
        })
    }

    /// One step of the multibody arms on the body as it is at the start of the step; their loads
    /// in world axes.
    fn step_arms(&mut self, dt_s: f64) -> Result<ArmLoads, SimError> {
        let f = self.body_frame(&self.state);
        let handles = self.handles_in_a(&self.state);
        let g = self.config.robot.gravity_mps2;
        let arms = self.arms.as_mut().expect("multibody arms");
        let [alpha_w, acc_w] = arms.base_accel_world();
        let base = BaseMotion {
            angular_velocity_radps: f.r_inv * f.omega_world,
            angular_acceleration_radps2: f.r_inv * Vector3::from(alpha_w),
            linear_acceleration_mps2: f.r_inv * Vector3::from(acc_w),
            gravity_mps2: f.r_inv * Vector3::new(0.0, 0.0, -g),
        };
        let out = arms.step(dt_s, &base, &handles)?;
        let w = |v: Vector3<f64>| {
            let u = f.r * v;
            [u.x, u.y, u.z]
        };
        Ok(ArmLoads {
            on_handles_n: out.force_on_handle_n.map(w),
            reaction_at_handles: false,
            body_force_n: w(out.wrench_on_body.force_n),
            body_moment_nm: w(out.wrench_on_body.moment_nm),
        })
    }

    /// The sensors' own dynamics (drift, lag, camera samples) follow the plant's time.
    fn advance_sensors(&mut self) {
        let arms = self.arm_truth();
        let chair = self.truth().chair;
        self.sensors
            .advance(self.time_s, &arms.hand_force_body_n, &chair);
    }

    /// Overwrites the robot and chair states (test set-ups, experiment resets).
    pub fn set_states(&mut self, robot: &BallbotState, chair: &ChairState) -> Result<(), SimError> {
        check_finite("robot state", &robot.to_array())?;
        check_finite("chair state", &chair.to_array())?;
        self.set_state(robot, chair);
        Ok(())
    }

    /// The plant's evolving state (what a restarted simulator resumes from); the configuration
    /// and the chair model are rebuilt from the run's settings.
    pub fn snapshot(&self) -> PlantSnapshotRef<'_> {
        PlantSnapshotRef {
            state: &self.state,
            time_s: self.time_s,
            watchdog: &self.watchdog,
            arm_force_body_n: self.arm_force_body_n,
            sensors: &self.sensors,
            chair_accel_w_mps2: self.chair_accel_w_mps2,
            chair_yaw_accel_radps2: self.chair_yaw_accel_radps2,
            arms: self.arms.as_ref().map(Arms::snapshot),
        }
    }

    /// Continues from `snap`; a snapshot of another shape or with a non-finite value is refused
    /// and the plant is left as it was.
    pub fn restore(&mut self, snap: PlantSnapshot) -> Result<(), SimError> {
        let state: [f64; PLANT_STATE_LEN] =
            snap.state
                .as_slice()
                .try_into()
                .map_err(|_| SimError::InvalidParameter {
                    name: "checkpoint state",
                    value: snap.state.len() as f64,
                    reason: "has another length than this plant's state",
                })?;
        check_finite("checkpoint state", &state)?;
        check_finite("checkpoint time", &[snap.time_s])?;
        check_finite(
            "checkpoint arm forces",
            snap.arm_force_body_n.as_flattened(),
        )?;
        check_finite("checkpoint chair acceleration", &snap.chair_accel_w_mps2)?;
        check_finite(
            "checkpoint chair yaw acceleration",
            &[snap.chair_yaw_accel_radps2],
        )?;
        match (self.arms.as_mut(), snap.arms) {
            (None, None) => {}
            (Some(arms), Some(a)) => arms.restore(a)?,
            _ => {
                return Err(SimError::InvalidParameter {
                    name: "checkpoint arms",
                    value: 0.0,
                    reason: "is of another arm model than this plant's",
                });
            }
        }
        self.state = state;
        self.time_s = snap.time_s;
        self.watchdog = snap.watchdog;
        self.arm_force_body_n = snap.arm_force_body_n;
        self.sensors = snap.sensors;
        self.chair_accel_w_mps2 = snap.chair_accel_w_mps2;
        self.chair_yaw_accel_radps2 = snap.chair_yaw_accel_radps2;
        Ok(())
    }

    /// Simulated time.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    pub fn config(&self) -> &PlantConfig {
        &self.config
    }

    /// The flattened state `[ballbot (10), chair (5)]`.
    pub fn state(&self) -> &[f64; PLANT_STATE_LEN] {
        &self.state
    }

    /// Robot and chair states.
    pub fn states(&self) -> (BallbotState, ChairState) {
        Self::split(&self.state)
    }

    /// Ground truth (for evaluation only; controllers read the `measure_*` outputs).
    pub fn truth(&self) -> PlantTruth {
        let (robot, chair) = Self::split(&self.state);
        let com = self.com_offset(&self.state);
        PlantTruth {
            time_s: self.time_s,
            robot: BallbotTruth::new(&self.config.robot, &robot, &com),
            arms: self.arm_truth(),
            chair: ChairOdometry {
                pos_x_m: chair.x_m,
                pos_y_m: chair.y_m,
                heading_rad: chair.heading_rad,
                v_mps: chair.v_mps,
                omega_radps: chair.omega_radps,
                accel_w_mps2: self.chair_accel_w_mps2,
                yaw_accel_radps2: self.chair_yaw_accel_radps2,
                sample_time_s: self.time_s,
            },
            applied_torque_nm: self.watchdog.output(self.time_s),
        }
    }

    fn arm_truth(&self) -> ArmTruth {
        if let Some(arms) = &self.arms {
            return self.arm_truth_multibody(arms);
        }
        let (robot, chair) = Self::split(&self.state);
        let p = &self.config.robot;
        let yaw = robot.yaw_rad;
        let sh = self.shoulder_world(&robot);
        // Shoulder velocity: d/dt of ball centre + tilt of (0, 0, h_sh).
        let h = p.shoulder_height_m;
        let (sx, cx) = robot.x.lean_rad.sin_cos();
        let (sy, cy) = robot.y.lean_rad.sin_cos();
        let (px, py) = (robot.x.lean_rate_radps, robot.y.lean_rate_radps);
        let v_sh = [
            robot.x.ball_vel_mps(p.ball_radius_m) + h * cx * px,
            robot.y.ball_vel_mps(p.ball_radius_m) + h * cy * py,
            -h * (sx * cy * px + cx * sy * py),
        ];
        let (s, c) = chair.heading_rad.sin_cos();
        let mut t = ArmTruth::default();
        for (i, hw) in self.handles_world(&chair).iter().enumerate() {
            let rel_chair = [hw[0] - chair.x_m, hw[1] - chair.y_m];
            let v_h = [
                chair.v_mps * c - chair.omega_radps * rel_chair[1],
                chair.v_mps * s + chair.omega_radps * rel_chair[0],
                0.0,
            ];
            let w = [hw[0] - sh[0], hw[1] - sh[1], hw[2] - sh[2]];
            let wd = [v_h[0] - v_sh[0], v_h[1] - v_sh[1], v_h[2] - v_sh[2]];
            let [bx, by] = rotate_z(-yaw, [w[0], w[1]]);
            t.hand_pos_body_m[i] = [bx, by, w[2]];
            // d/dt (R^T w) = R^T w_dot - yaw_rate R^T J w, J w = (-w_y, w_x).
            let [dx, dy] = rotate_z(-yaw, [wd[0], wd[1]]);
            let [jx, jy] = rotate_z(-yaw, [-w[1], w[0]]);
            t.hand_vel_body_mps[i] = [
                dx - robot.yaw_rate_radps * jx,
                dy - robot.yaw_rate_radps * jy,
                wd[2],
            ];
            let lim = self.config.arm_force_limit_n;
            let f = self.arm_force_body_n[i];
            t.hand_force_body_n[i] = [
                f[0].clamp(-lim[0], lim[0]),
                f[1].clamp(-lim[1], lim[1]),
                f[2].clamp(-lim[2], lim[2]),
            ];
        }
        t
    }

    /// The multibody arms' tool points and grasp forces in {B}.
    fn arm_truth_multibody(&self, arms: &Arms) -> ArmTruth {
        let (robot, _) = Self::split(&self.state);
        let f = self.body_frame(&self.state);
        let sh = Vector3::from(self.shoulder_world(&robot));
        let omega_a = f.r_inv * f.omega_world;
        let (pos, vel, force) = (
            arms.tool_pos_a(),
            arms.tool_vel_a(),
            arms.force_on_handle_a(),
        );
        let yaw = robot.yaw_rad;
        let to_b = |v: Vector3<f64>| {
            let [x, y] = rotate_z(-yaw, [v.x, v.y]);
            [x, y, v.z]
        };
        let mut t = ArmTruth::default();
        for i in 0..2 {
            let w = f.ball_m + f.r * pos[i] - sh;
            // World velocity of the tool point minus the shoulder's (on the body).
            let v_tool = f.ball_vel_mps + f.r * (vel[i] + omega_a.cross(&pos[i]));
            let sh_a = f.r_inv * (sh - f.ball_m);
            let v_sh = f.ball_vel_mps + f.r * omega_a.cross(&sh_a);
            let wd = v_tool - v_sh;
            t.hand_pos_body_m[i] = to_b(w);
            // d/dt (R_z^T w) = R_z^T w_dot - yaw_rate R_z^T J w, J w = (-w_y, w_x).
            let [dx, dy] = rotate_z(-yaw, [wd.x, wd.y]);
            let [jx, jy] = rotate_z(-yaw, [-w.y, w.x]);
            t.hand_vel_body_mps[i] = [
                dx - robot.yaw_rate_radps * jx,
                dy - robot.yaw_rate_radps * jy,
                wd.z,
            ];
            t.hand_force_body_n[i] = to_b(f.r * force[i]);
        }
        t
    }

    /// The multibody arms' encoders and joint torque sensors (None with force-source arms).
    pub fn measure_arm_joints(&mut self) -> Option<ArmJointMeasurement> {
        self.arms.as_mut().map(Arms::measure)
    }

    /// The multibody arms (None with force-source arms).
    pub fn arms(&self) -> Option<&Arms> {
        self.arms.as_ref()
    }

    /// Noisy IMU/encoder measurement of the robot.
    pub fn measure_ballbot(&mut self) -> BallbotMeasurement {
        let t = self.truth().robot;
        self.sensors.ballbot(&t)
    }

    /// Noisy hand positions/velocities ({B}) and joint-torque-sensed hand forces.
    pub fn measure_arms(&mut self) -> ArmMeasurement {
        let t = self.arm_truth();
        self.sensors.arms(&t)
    }

    /// The newest chair odometry sample that has reached the robot (a T265 on the chair: it
    /// describes the chair at its `sample_time_s`, some milliseconds ago); None before the first.
    pub fn measure_odometry(&self) -> Option<ChairOdometry> {
        self.sensors.odometry()
    }

    /// The sensors' per-run errors and state.
    pub fn sensors(&self) -> &Sensors {
        &self.sensors
    }
}
