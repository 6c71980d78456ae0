//! Closed-loop kinematic check of the navigation stack: unicycle at O with a first-order velocity lag
//! (time constant about 1 s, mimicking the pushed chair), the `Navigator` at 20 Hz, and the navigation
//! metrics of the model notes (section 4): success, time to goal, path length / A* length, minimum
//! clearance, peak acceleration.
//!
//! Collisions and clearance are evaluated with the *exact* footprint-vs-cell geometry
//! ([`Footprint::exact_clearance_m`]), independent of the conservative bound the planners use, at every
//! control tick (between ticks the footprint moves at most about 0.035 m).

use crate::distance::DistanceField;
use crate::error::PlanError;
use crate::footprint::Footprint;
use crate::grid::{Grid, Pose2, wrap_angle};
use crate::local::Twist2;
use crate::navigator::{NavConfig, NavState, Navigator};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Velocity time constant of the simulated chair.
    pub plant_tau_s: f64,
    pub physics_dt_s: f64,
    pub timeout_s: f64,
    /// Time simulated after Reached, to measure where the lagging chair comes to rest.
    pub settle_s: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            plant_tau_s: 1.0,
            physics_dt_s: 0.01,
            timeout_s: 240.0,
            settle_s: 4.0,
        }
    }
}

/// One control tick of the run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SimSample {
    pub t_s: f64,
    pub pose: Pose2,
    pub v_mps: f64,
    pub omega_radps: f64,
    pub cmd_v_mps: f64,
    pub cmd_omega_radps: f64,
    /// Exact clearance where it could set a new minimum, else the (lower) conservative bound, capped at 1 m.
    pub clearance_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimReport {
    /// Reached, at rest within the tolerances, with zero collisions.
    pub success: bool,
    pub final_state: NavState,
    /// Time at which the navigator declared Reached (None if it never did).
    pub time_to_goal_s: Option<f64>,
    pub travelled_m: f64,
    /// Length of the first A* grid path (start to goal).
    pub astar_length_m: f64,
    /// travelled / A* length.
    pub path_ratio: f64,
    /// Length of the first global plan after shortcutting.
    pub plan_length_m: f64,
    /// travelled / plan length.
    pub plan_ratio: f64,
    /// Exact minimum footprint clearance over the run (capped at 1 m).
    pub min_clearance_m: f64,
    /// Control ticks at which the exact footprint touched an obstacle.
    pub collision_ticks: usize,
    /// Peak |dv/dt| of the chair (m/s^2).
    pub peak_accel_v_mps2: f64,
    /// Peak |domega/dt| (rad/s^2).
    pub peak_accel_omega_radps2: f64,
    /// Peak acceleration magnitude at O, sqrt(vdot^2 + (v omega)^2) (m/s^2).
    pub peak_accel_mps2: f64,
    /// Largest command change between ticks.
    pub max_cmd_dv_mps: f64,
    pub max_cmd_domega_radps: f64,
    /// Smallest commanded v (must be >= 0: no reversing).
    pub min_cmd_v_mps: f64,
    /// Final pose error after settling.
    pub final_xy_error_m: f64,
    pub final_yaw_error_rad: f64,
    pub replans: u32,
    pub samples: Vec<SimSample>,
}

/// Runs the navigator from `start` to `goal` on `grid`.
pub fn simulate(
    grid: &Grid,
    start: Pose2,
    goal: Pose2,
    nav_cfg: &NavConfig,
    sim: &SimConfig,
) -> Result<SimReport, PlanError> {
    if !(sim.physics_dt_s > 0.0 && sim.timeout_s > 0.0 && sim.plant_tau_s >= 0.0) {
        return Err(PlanError::BadConfig {
            field: "sim",
            reason: format!("physics_dt_s, timeout_s must be > 0 and plant_tau_s >= 0: {sim:?}"),
        });
    }
    let mut nav = Navigator::new(grid, *nav_cfg)?;
    let fp = Footprint::new(nav_cfg.footprint)?;
    let df = DistanceField::new(grid);
    let control_dt = nav_cfg.local.dt_s();
    let plant = ChairPlant::new(control_dt, sim);
    nav.set_goal(goal);
    let mut pose = start;
    let mut vel = Twist2::ZERO;
    let mut t = 0.0;
    let mut rep = SimReport::empty();
    let mut last_cmd = Twist2::ZERO;
    let mut end_time = sim.timeout_s;
    while t < end_time {
        let out = nav.step(pose, vel);
        if rep.astar_length_m.is_nan()
            && let Some(p) = nav.plan()
        {
            rep.astar_length_m = p.astar_length_m;
            rep.plan_length_m = p.length_m;
        }
        let cmd = Twist2::new(out.cmd_v_mps, out.cmd_omega_radps);
        rep.note_command(cmd, last_cmd);
        last_cmd = cmd;
        let clearance = rep.note_clearance(&fp, &df, grid, &pose);
        rep.samples.push(SimSample {
            t_s: t,
            pose,
            v_mps: vel.v_mps,
            omega_radps: vel.omega_radps,
            cmd_v_mps: cmd.v_mps,
            cmd_omega_radps: cmd.omega_radps,
            clearance_m: clearance,
        });
        rep.final_state = out.state;
        match out.state {
            NavState::Reached if rep.time_to_goal_s.is_none() => {
                rep.time_to_goal_s = Some(t);
                end_time = t + sim.settle_s;
            }
            NavState::Unreachable => {
                end_time = end_time.min(t + sim.settle_s);
            }
            _ => {}
        }
        (pose, vel) = rep.drive(&plant, pose, vel, cmd);
        t += control_dt;
    }
    rep.final_xy_error_m = pose.distance_to(&goal);
    rep.final_yaw_error_rad = wrap_angle(goal.heading_rad - pose.heading_rad).abs();
    rep.path_ratio = rep.travelled_m / rep.astar_length_m;
    rep.plan_ratio = rep.travelled_m / rep.plan_length_m;
    rep.replans = nav.step(pose, vel).replans;
    rep.success = rep.time_to_goal_s.is_some()
        && rep.collision_ticks == 0
        && rep.final_xy_error_m <= nav_cfg.xy_goal_tolerance_m
        && rep.final_yaw_error_rad <= nav_cfg.yaw_goal_tolerance_rad;
    Ok(rep)
}

/// The chair's velocity response: a first-order lag of the command, integrated in substeps.
#[derive(Debug, Clone, Copy)]
struct ChairPlant {
    substeps: usize,
    /// Substep length, s.
    h: f64,
    /// The lag's exact-discretisation gain per substep.
    alpha: f64,
}

impl ChairPlant {
    fn new(control_dt: f64, sim: &SimConfig) -> Self {
        let substeps = (control_dt / sim.physics_dt_s).round().max(1.0) as usize;
        let h = control_dt / substeps as f64;
        let alpha = if sim.plant_tau_s > 0.0 {
            1.0 - (-h / sim.plant_tau_s).exp()
        } else {
            1.0
        };
        Self { substeps, h, alpha }
    }
}

impl SimReport {
    /// Before the run: nothing measured yet.
    fn empty() -> Self {
        Self {
            success: false,
            final_state: NavState::Idle,
            time_to_goal_s: None,
            travelled_m: 0.0,
            astar_length_m: f64::NAN,
            path_ratio: f64::NAN,
            plan_length_m: f64::NAN,
            plan_ratio: f64::NAN,
            min_clearance_m: 1.0,
            collision_ticks: 0,
            peak_accel_v_mps2: 0.0,
            peak_accel_omega_radps2: 0.0,
            peak_accel_mps2: 0.0,
            max_cmd_dv_mps: 0.0,
            max_cmd_domega_radps: 0.0,
            min_cmd_v_mps: f64::INFINITY,
            final_xy_error_m: f64::NAN,
            final_yaw_error_rad: f64::NAN,
            replans: 0,
            samples: Vec::new(),
        }
    }

    /// The command's jumps and its smallest v.
    fn note_command(&mut self, cmd: Twist2, last_cmd: Twist2) {
        self.max_cmd_dv_mps = self.max_cmd_dv_mps.max((cmd.v_mps - last_cmd.v_mps).abs());
        self.max_cmd_domega_radps = self
            .max_cmd_domega_radps
            .max((cmd.omega_radps - last_cmd.omega_radps).abs());
        self.min_cmd_v_mps = self.min_cmd_v_mps.min(cmd.v_mps);
    }

    /// The footprint's clearance at `pose` (saturated at 1 m), counted into the minimum and the
    /// collisions.
    fn note_clearance(
        &mut self,
        fp: &Footprint,
        df: &DistanceField,
        grid: &Grid,
        pose: &Pose2,
    ) -> f64 {
        // The exact check is costly; the conservative bound tells when it cannot lower the minimum.
        let bound = fp.clearance_lower_bound_m(df, pose, 1.0);
        let clearance = if bound >= self.min_clearance_m {
            bound.min(1.0)
        } else {
            fp.exact_clearance_m(grid, pose, 1.0)
        };
        self.min_clearance_m = self.min_clearance_m.min(clearance);
        if clearance <= 0.0 {
            self.collision_ticks += 1;
        }
        clearance
    }

    /// One control period of the plant under `cmd`, counting the distance and peak
    /// accelerations; the pose and velocity after it.
    fn drive(
        &mut self,
        plant: &ChairPlant,
        mut pose: Pose2,
        mut vel: Twist2,
        cmd: Twist2,
    ) -> (Pose2, Twist2) {
        let (h, alpha) = (plant.h, plant.alpha);
        for _ in 0..plant.substeps {
            let v0 = vel;
            vel.v_mps += alpha * (cmd.v_mps - vel.v_mps);
            vel.omega_radps += alpha * (cmd.omega_radps - vel.omega_radps);
            let (vdot, wdot) = (
                (vel.v_mps - v0.v_mps) / h,
                (vel.omega_radps - v0.omega_radps) / h,
            );
            let vm = 0.5 * (v0.v_mps + vel.v_mps);
            let wm = 0.5 * (v0.omega_radps + vel.omega_radps);
            pose = pose.integrate(vm, wm, h);
            self.travelled_m += vm.abs() * h;
            self.peak_accel_v_mps2 = self.peak_accel_v_mps2.max(vdot.abs());
            self.peak_accel_omega_radps2 = self.peak_accel_omega_radps2.max(wdot.abs());
            self.peak_accel_mps2 = self.peak_accel_mps2.max(vdot.hypot(vm * wm));
        }
        (pose, vel)
    }
}
