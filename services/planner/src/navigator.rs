//! `Navigator`: goal handling, global (re)planning and the dynamic-window local planner, one `step` per
//! 20 Hz tick.
//!
//! Behaviour per tick:
//! - no goal: Idle, the command ramps to zero;
//! - new goal, path off by more than `replan_deviation_m`, map changed, or blocked for
//!   `blocked_replan_s`: replan from the current pose (an unreachable goal latches Unreachable);
//! - heading far off the path direction (`rotate_in_place_rad`): turn in place (v ramps to 0);
//! - otherwise the dynamic window picks the command, with speed capped so that the chair can still stop at
//!   the goal through its velocity lag;
//! - within `arrive_xy_m` of the goal: v ramps to zero and the chair turns in place to the goal heading;
//!   then Reached (latched until a new goal).
//!
//! Every command, whatever the branch, is clamped to the dynamic window around the previous command, so
//! |dv| <= a_v dt, |domega| <= a_w dt and v >= 0 hold on every tick.

use crate::error::PlanError;
use crate::footprint::{Footprint, FootprintConfig};
use crate::global::{GlobalConfig, GlobalPlan, GlobalPlanner};
use crate::grid::{Grid, Pose2, wrap_angle};
use crate::local::{self, DwaConfig, DwaInput, TrackPath, Twist2, Window};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavConfig {
    pub footprint: FootprintConfig,
    pub global: GlobalConfig,
    pub local: DwaConfig,
    /// Success tolerances (model notes: 0.25 m and 0.2 rad).
    pub xy_goal_tolerance_m: f64,
    pub yaw_goal_tolerance_rad: f64,
    /// Internal arrival targets, tighter than the tolerances so that the drift of the lagging chair after
    /// the command reaches zero stays inside them.
    pub arrive_xy_m: f64,
    pub arrive_yaw_rad: f64,
    /// Turn in place when the heading error to the path exceeds this; resume driving below the exit value.
    pub rotate_in_place_rad: f64,
    pub rotate_exit_rad: f64,
    /// Replan when the robot is farther than this from the path.
    pub replan_deviation_m: f64,
    /// Replan after being blocked this long.
    pub blocked_replan_s: f64,
    /// Give up (Unreachable) after being blocked this long.
    pub blocked_give_up_s: f64,
    /// Fraction of a_v used for the goal slow-down profile (margin against the lag and noise).
    pub slowdown_decel_fraction: f64,
}

impl Default for NavConfig {
    fn default() -> Self {
        Self {
            footprint: FootprintConfig::default(),
            global: GlobalConfig::default(),
            local: DwaConfig::default(),
            xy_goal_tolerance_m: 0.25,
            yaw_goal_tolerance_rad: 0.2,
            arrive_xy_m: 0.1,
            arrive_yaw_rad: 0.08,
            rotate_in_place_rad: 1.2,
            rotate_exit_rad: 0.35,
            replan_deviation_m: 0.5,
            blocked_replan_s: 1.0,
            blocked_give_up_s: 15.0,
            slowdown_decel_fraction: 0.7,
        }
    }
}

impl NavConfig {
    pub fn validate(&self) -> Result<(), PlanError> {
        self.footprint.validate()?;
        self.global.validate()?;
        self.local.validate()?;
        let positive = [
            ("xy_goal_tolerance_m", self.xy_goal_tolerance_m),
            ("yaw_goal_tolerance_rad", self.yaw_goal_tolerance_rad),
            ("arrive_xy_m", self.arrive_xy_m),
            ("arrive_yaw_rad", self.arrive_yaw_rad),
            ("rotate_in_place_rad", self.rotate_in_place_rad),
            ("rotate_exit_rad", self.rotate_exit_rad),
            ("replan_deviation_m", self.replan_deviation_m),
            ("blocked_replan_s", self.blocked_replan_s),
            ("blocked_give_up_s", self.blocked_give_up_s),
            ("slowdown_decel_fraction", self.slowdown_decel_fraction),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(PlanError::BadConfig {
                    field,
                    reason: format!("= {v} must be a positive number"),
                });
            }
        }
        if self.arrive_xy_m > self.xy_goal_tolerance_m
            || self.arrive_yaw_rad > self.yaw_goal_tolerance_rad
        {
            return Err(PlanError::BadConfig {
                field: "arrive_xy_m",
                reason: "arrival targets must be within the goal tolerances".into(),
            });
        }
        if self.rotate_exit_rad >= self.rotate_in_place_rad {
            return Err(PlanError::BadConfig {
                field: "rotate_exit_rad",
                reason: format!(
                    "= {} must be below rotate_in_place_rad = {}",
                    self.rotate_exit_rad, self.rotate_in_place_rad
                ),
            });
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum NavState {
    /// No goal.
    Idle,
    /// Following a path (including turning in place).
    Driving,
    /// Within tolerance of the goal; the command ramps to zero.
    Reached,
    /// No path to the goal (or the goal's footprint collides); the command ramps to zero.
    Unreachable,
    /// No admissible motion right now (or non-finite input); braking, will replan.
    Blocked,
}

#[derive(Debug, Clone, PartialEq)]
pub struct NavOutput {
    pub cmd_v_mps: f64,
    pub cmd_omega_radps: f64,
    pub state: NavState,
    /// Current global path (shared, cheap to clone); empty without a plan.
    pub path: Arc<Vec<[f64; 2]>>,
    /// Conservative footprint clearance at the current pose (m), saturated at 1 m.
    pub clearance_m: f64,
    pub distance_to_goal_m: f64,
    pub heading_error_rad: f64,
    /// Number of global plans made since construction.
    pub replans: u32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Follow,
    Rotate,
    Arrive,
}

/// Where the robot stands relative to the goal this tick (carried into every output).
#[derive(Debug, Clone, Copy)]
struct GoalError {
    /// Conservative footprint clearance at the pose (m), saturated at 1 m.
    clearance: f64,
    /// Distance to the goal (m) and heading error to its heading (rad).
    dist: f64,
    yaw_err: f64,
}

/// The navigation stack for one robot on a known map.
#[derive(Debug, Clone)]
pub struct Navigator {
    cfg: NavConfig,
    planner: GlobalPlanner,
    goal: Option<Pose2>,
    plan: Option<GlobalPlan>,
    track: Option<TrackPath>,
    path_shared: Arc<Vec<[f64; 2]>>,
    progress: usize,
    last_cmd: Twist2,
    phase: Phase,
    latched: Option<NavState>,
    need_replan: bool,
    blocked_s: f64,
    blocked_since_replan_s: f64,
    replans: u32,
    last_error: Option<PlanError>,
}

impl Navigator {
    pub fn new(grid: &Grid, cfg: NavConfig) -> Result<Self, PlanError> {
        cfg.validate()?;
        let fp = Footprint::new(cfg.footprint)?;
        Ok(Self {
            planner: GlobalPlanner::new(grid, fp, cfg.global)?,
            cfg,
            goal: None,
            plan: None,
            track: None,
            path_shared: Arc::new(Vec::new()),
            progress: 0,
            last_cmd: Twist2::ZERO,
            phase: Phase::Follow,
            latched: None,
            need_replan: false,
            blocked_s: 0.0,
            blocked_since_replan_s: 0.0,
            replans: 0,
            last_error: None,
        })
    }

    pub fn config(&self) -> &NavConfig {
        &self.cfg
    }
    pub fn planner(&self) -> &GlobalPlanner {
        &self.planner
    }
    pub fn goal(&self) -> Option<Pose2> {
        self.goal
    }
    pub fn plan(&self) -> Option<&GlobalPlan> {
        self.plan.as_ref()
    }
    /// Why the last replan failed, if it did.
    pub fn last_error(&self) -> Option<&PlanError> {
        self.last_error.as_ref()
    }
    pub fn last_command(&self) -> Twist2 {
        self.last_cmd
    }

    /// Centres the next dynamic window on `cmd`: a restarted or hot-swapped planner continues from the
    /// command the chair is following instead of jumping to zero. Clamped to v in [0, v_max] and
    /// |omega| <= omega_max; a non-finite command is ignored.
    pub fn set_last_command(&mut self, cmd: Twist2) {
        if !cmd.is_finite() {
            return;
        }
        let l = &self.cfg.local;
        self.last_cmd = Twist2::new(
            cmd.v_mps.clamp(0.0, l.v_max_mps),
            cmd.omega_radps.clamp(-l.omega_max_radps, l.omega_max_radps),
        );
    }

    /// A tick without a usable pose (stale odometry): the command ramps to zero within the window,
    /// so the acceleration limits hold even while the planner is blind.
    pub fn brake(&mut self) -> Twist2 {
        let cmd = Window::new(self.last_cmd, &self.cfg.local, f64::INFINITY).clamp(Twist2::ZERO);
        self.last_cmd = cmd;
        cmd
    }

    /// Sets a new goal (a goal equal to the current one is ignored, so re-sending it every tick is fine).
    pub fn set_goal(&mut self, goal: Pose2) {
        if self.goal == Some(goal) {
            return;
        }
        self.goal = Some(goal);
        self.latched = None;
        self.need_replan = true;
        self.phase = Phase::Follow;
        self.blocked_s = 0.0;
    }

    pub fn clear_goal(&mut self) {
        self.goal = None;
        self.plan = None;
        self.track = None;
        self.path_shared = Arc::new(Vec::new());
        self.latched = None;
    }

    /// Replaces the map (e.g. a new obstacle); the path is re-checked and replanned if it became blocked.
    pub fn set_grid(&mut self, grid: &Grid) -> Result<(), PlanError> {
        let fp = *self.planner.footprint();
        self.planner = GlobalPlanner::new(grid, fp, self.cfg.global)?;
        if let (Some(track), Some(goal)) = (&self.track, self.goal) {
            let (_, ok) = self.planner.check_footprint_along(
                &track.points[self.progress.min(track.points.len() - 1)..],
                &goal,
            );
            if !ok {
                self.need_replan = true;
            }
        }
        if self.latched == Some(NavState::Unreachable) {
            self.latched = None;
            self.need_replan = true;
        }
        Ok(())
    }

    fn replan(&mut self, pose: &Pose2, goal: &Pose2) -> Result<(), PlanError> {
        self.replans += 1;
        self.need_replan = false;
        self.blocked_since_replan_s = 0.0;
        match self.planner.plan(pose, goal) {
            Ok(plan) => {
                self.path_shared = Arc::new(plan.points.clone());
                self.track = Some(TrackPath::new(plan.points.clone()));
                self.plan = Some(plan);
                self.progress = 0;
                self.last_error = None;
                Ok(())
            }
            Err(e) => {
                self.last_error = Some(e.clone());
                Err(e)
            }
        }
    }

    /// One control tick. `pose` is O's pose, `velocity` the measured (v, omega) of the chair:
    /// checks, replanning, the phase (follow, rotate in place, arrive) and its command.
    pub fn step(&mut self, pose: Pose2, velocity: Twist2) -> NavOutput {
        let cfg = self.cfg;
        let dt = cfg.local.dt_s();
        let fp = *self.planner.footprint();
        if !pose.is_finite() || !velocity.is_finite() {
            self.last_error = Some(PlanError::NonFinite {
                what: "pose or velocity",
            });
            return self.finish(
                Twist2::ZERO,
                NavState::Blocked,
                f64::NAN,
                f64::NAN,
                f64::NAN,
            );
        }
        let clearance = fp.clearance_lower_bound_m(self.planner.distance_field(), &pose, 1.0);
        let Some(goal) = self.goal else {
            return self.finish(Twist2::ZERO, NavState::Idle, clearance, f64::NAN, f64::NAN);
        };
        let at = GoalError {
            clearance,
            dist: pose.distance_to(&goal),
            yaw_err: wrap_angle(goal.heading_rad - pose.heading_rad),
        };
        if let Some(state) = self.latched {
            return self.finish_at(Twist2::ZERO, state, &at);
        }
        let track = match self.track_to(&pose, &goal, &at, dt) {
            Ok(track) => track,
            Err(out) => return out,
        };

        let (s_now, _, k) = self.project(&track, &pose);
        self.progress = k;
        let remaining = track.length_m() - s_now;
        let path_err = self.update_phase(&track, &pose, s_now, remaining, at.dist);
        match self.phase {
            Phase::Arrive => self.arrive(pose, velocity, &at, dt),
            Phase::Rotate => match self.turn_in_place(pose, velocity, path_err, clearance) {
                Some(cmd) => self.finish_at(cmd, NavState::Driving, &at),
                None => self.blocked(clearance, at.dist, at.yaw_err, dt),
            },
            Phase::Follow => self.follow(pose, velocity, &track, remaining, &at, dt),
        }
    }

    /// The path to follow, replanned when the robot left it, was blocked too long or has none;
    /// or the tick's output when there is none.
    fn track_to(
        &mut self,
        pose: &Pose2,
        goal: &Pose2,
        at: &GoalError,
        dt: f64,
    ) -> Result<TrackPath, NavOutput> {
        let cfg = self.cfg;
        // Deviation from the current path triggers a replan.
        if let Some(track) = &self.track {
            let (_, d, _) = self.project(track, pose);
            if d > cfg.replan_deviation_m && self.phase != Phase::Arrive {
                self.need_replan = true;
            }
        }
        if self.blocked_since_replan_s >= cfg.blocked_replan_s {
            self.need_replan = true;
        }
        if (self.need_replan || self.track.is_none())
            && self.phase != Phase::Arrive
            && let Err(e) = self.replan(pose, goal)
        {
            match e {
                PlanError::StartInvalid { .. } => {
                    return Err(self.blocked(at.clearance, at.dist, at.yaw_err, dt));
                }
                _ => {
                    self.latched = Some(NavState::Unreachable);
                    return Err(self.finish_at(Twist2::ZERO, NavState::Unreachable, at));
                }
            }
        }
        match self.track.clone() {
            Some(track) => Ok(track),
            None => Err(self.blocked(at.clearance, at.dist, at.yaw_err, dt)),
        }
    }

    /// Phase transitions; returns the heading error to the carrot on the path.
    fn update_phase(
        &mut self,
        track: &TrackPath,
        pose: &Pose2,
        s_now: f64,
        remaining: f64,
        dist: f64,
    ) -> f64 {
        let cfg = self.cfg;
        let near_end = remaining < 0.05 && dist <= 0.8 * cfg.xy_goal_tolerance_m;
        if self.phase != Phase::Arrive && (dist <= cfg.arrive_xy_m || near_end) {
            self.phase = Phase::Arrive;
        } else if self.phase == Phase::Arrive && dist > cfg.xy_goal_tolerance_m + 0.1 {
            // Pushed away from the goal: drive again.
            self.phase = Phase::Follow;
            self.need_replan = true;
        }
        let carrot = track.point_at(s_now + cfg.local.lookahead_m);
        let (cx, cy) = (carrot[0] - pose.x_m, carrot[1] - pose.y_m);
        let path_err = if cx.hypot(cy) > 0.05 {
            wrap_angle(cy.atan2(cx) - pose.heading_rad)
        } else {
            0.0
        };
        match self.phase {
            Phase::Follow if path_err.abs() > cfg.rotate_in_place_rad => self.phase = Phase::Rotate,
            Phase::Rotate if path_err.abs() < cfg.rotate_exit_rad => self.phase = Phase::Follow,
            _ => {}
        }
        path_err
    }

    /// Arrive: turn in place to the goal's heading, then latch `Reached`.
    fn arrive(&mut self, pose: Pose2, velocity: Twist2, at: &GoalError, dt: f64) -> NavOutput {
        let cfg = self.cfg;
        let within =
            at.dist <= cfg.xy_goal_tolerance_m && at.yaw_err.abs() <= cfg.yaw_goal_tolerance_rad;
        if at.yaw_err.abs() <= cfg.arrive_yaw_rad {
            self.latched = Some(NavState::Reached);
            return self.finish_at(Twist2::ZERO, NavState::Reached, at);
        }
        match self.turn_in_place(pose, velocity, at.yaw_err, at.clearance) {
            Some(cmd) => self.finish_at(cmd, NavState::Driving, at),
            // Cannot turn further, but already within the tolerances: good enough.
            None if within => {
                self.latched = Some(NavState::Reached);
                self.finish_at(Twist2::ZERO, NavState::Reached, at)
            }
            None => self.blocked(at.clearance, at.dist, at.yaw_err, dt),
        }
    }

    /// Follow: the local planner's command along the path, capped to stop at the goal.
    fn follow(
        &mut self,
        pose: Pose2,
        velocity: Twist2,
        track: &TrackPath,
        remaining: f64,
        at: &GoalError,
        dt: f64,
    ) -> NavOutput {
        let cfg = self.cfg;
        let fp = *self.planner.footprint();
        let to_stop = remaining.max(at.dist) - 0.5 * cfg.arrive_xy_m;
        let v_cap = local::stopping_speed(
            to_stop,
            cfg.slowdown_decel_fraction * cfg.local.accel_v_mps2,
            cfg.local.plant_tau_s,
        );
        let input = DwaInput {
            pose,
            measured: velocity,
            last_cmd: self.last_cmd,
            path: track,
            progress: self.progress,
            v_cap_mps: v_cap,
            clearance_now_m: at.clearance,
        };
        match local::choose(self.planner.distance_field(), &fp, &cfg.local, &input) {
            Some(choice) => self.finish_at(choice.cmd, NavState::Driving, at),
            None => self.blocked(at.clearance, at.dist, at.yaw_err, dt),
        }
    }

    fn finish_at(&mut self, desired: Twist2, state: NavState, at: &GoalError) -> NavOutput {
        self.finish(desired, state, at.clearance, at.dist, at.yaw_err)
    }

    /// Projection of the pose on the path near the current progress (so loops are not short-cut).
    fn project(&self, track: &TrackPath, pose: &Pose2) -> (f64, f64, usize) {
        let from = self.progress.saturating_sub(10);
        let to = track.index_ahead(self.progress, 2.0) + 1;
        track.project([pose.x_m, pose.y_m], from, to)
    }

    /// In-place turn toward `err` (v ramps down), with the speed profile that stops the turn on target
    /// despite the lag; `None` if the rotation's rollout is not admissible.
    fn turn_in_place(
        &self,
        pose: Pose2,
        velocity: Twist2,
        err: f64,
        clearance: f64,
    ) -> Option<Twist2> {
        let cfg = &self.cfg.local;
        let w_des = err.signum()
            * local::stopping_speed(
                err.abs(),
                self.cfg.slowdown_decel_fraction * cfg.accel_omega_radps2,
                cfg.plant_tau_s,
            )
            .min(cfg.omega_max_radps);
        let cmd = Window::new(self.last_cmd, cfg, 0.0).clamp(Twist2::new(0.0, w_des));
        let df = self.planner.distance_field();
        let reject_below = cfg.min_clearance_m.min(clearance - 0.01);
        let (c, _) = local::rollout_clearance(
            df,
            self.planner.footprint(),
            pose,
            velocity,
            cmd,
            cfg,
            reject_below,
        );
        (c >= reject_below).then_some(cmd)
    }

    fn blocked(&mut self, clearance: f64, dist: f64, yaw_err: f64, dt: f64) -> NavOutput {
        self.blocked_s += dt;
        self.blocked_since_replan_s += dt;
        if self.blocked_s >= self.cfg.blocked_give_up_s {
            self.latched = Some(NavState::Unreachable);
            return self.finish(
                Twist2::ZERO,
                NavState::Unreachable,
                clearance,
                dist,
                yaw_err,
            );
        }
        self.finish(Twist2::ZERO, NavState::Blocked, clearance, dist, yaw_err)
    }

    /// Clamps `desired` into the window around the last command and records it.
    fn finish(
        &mut self,
        desired: Twist2,
        state: NavState,
        clearance_m: f64,
        distance_to_goal_m: f64,
        heading_error_rad: f64,
    ) -> NavOutput {
        let cmd = Window::new(self.last_cmd, &self.cfg.local, f64::INFINITY).clamp(desired);
        self.last_cmd = cmd;
        if state == NavState::Driving {
            self.blocked_s = 0.0;
            self.blocked_since_replan_s = 0.0;
        }
        NavOutput {
            cmd_v_mps: cmd.v_mps,
            cmd_omega_radps: cmd.omega_radps,
            state,
            path: Arc::clone(&self.path_shared),
            clearance_m,
            distance_to_goal_m,
            heading_error_rad,
            replans: self.replans,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Cell;
    use crate::maps::{lab_map, lab_scenario};

    fn assert_in_window(prev: Twist2, out: &NavOutput, cfg: &NavConfig) {
        let dt = cfg.local.dt_s();
        assert!((out.cmd_v_mps - prev.v_mps).abs() <= cfg.local.accel_v_mps2 * dt + 1e-12);
        assert!(
            (out.cmd_omega_radps - prev.omega_radps).abs()
                <= cfg.local.accel_omega_radps2 * dt + 1e-12
        );
        assert!(out.cmd_v_mps >= 0.0 && out.cmd_v_mps <= cfg.local.v_max_mps + 1e-12);
        assert!(out.cmd_omega_radps.abs() <= cfg.local.omega_max_radps + 1e-12);
    }

    #[test]
    fn window_limits_hold_every_tick_under_erratic_feedback() {
        // Feedback that jumps around (noise, teleports, NaN) must never make the command jump.
        let cfg = NavConfig::default();
        let g = lab_map();
        let mut nav = Navigator::new(&g, cfg).unwrap();
        let s = lab_scenario();
        nav.set_goal(s.goal_pose());
        let mut rng = crate::maps::SplitMix64::new(3);
        let mut prev = Twist2::ZERO;
        for k in 0..400 {
            let pose = if k % 97 == 50 {
                Pose2::new(f64::NAN, 0.0, 0.0)
            } else {
                Pose2::new(
                    rng.uniform(1.0, 2.5),
                    rng.uniform(3.0, 5.0),
                    rng.uniform(-1.0, 1.0),
                )
            };
            let vel = Twist2::new(rng.uniform(-0.2, 0.6), rng.uniform(-0.5, 0.5));
            let out = nav.step(pose, vel);
            assert_in_window(prev, &out, &cfg);
            prev = Twist2::new(out.cmd_v_mps, out.cmd_omega_radps);
            if k == 200 {
                // A goal change mid-run is also smooth.
                nav.set_goal(Pose2::new(8.6, 2.0, 1.0));
            }
        }
    }

    #[test]
    fn unreachable_goal_is_reported_and_the_command_ramps_to_zero() {
        let cfg = NavConfig::default();
        let mut g = lab_map();
        // Wall the goal side off completely.
        g.fill_box_m(6.8, 0.0, 7.0, 8.0, Cell::Occupied);
        let mut nav = Navigator::new(&g, cfg).unwrap();
        let s = lab_scenario();
        // Drive first with a reachable goal to build up speed.
        nav.set_goal(Pose2::new(4.3, 1.2, 0.0));
        let mut pose = s.start_pose();
        let mut cmd = Twist2::ZERO;
        for _ in 0..600 {
            let out = nav.step(pose, cmd);
            cmd = Twist2::new(out.cmd_v_mps, out.cmd_omega_radps);
            pose = pose.integrate(cmd.v_mps, cmd.omega_radps, cfg.local.dt_s());
            if cmd.v_mps > 0.1 {
                break;
            }
        }
        assert!(cmd.v_mps > 0.1, "should be moving: {cmd:?}");
        nav.set_goal(s.goal_pose());
        let mut prev = cmd;
        let mut saw_zero = false;
        for _ in 0..200 {
            let out = nav.step(pose, prev);
            assert_eq!(out.state, NavState::Unreachable);
            assert_in_window(prev, &out, &cfg);
            prev = Twist2::new(out.cmd_v_mps, out.cmd_omega_radps);
            saw_zero |= prev == Twist2::ZERO;
        }
        assert!(saw_zero);
        assert_eq!(nav.last_error(), Some(&PlanError::NoPath));
    }

    #[test]
    fn idle_without_goal_and_goal_in_obstacle_is_unreachable() {
        let cfg = NavConfig::default();
        let g = lab_map();
        let mut nav = Navigator::new(&g, cfg).unwrap();
        let s = lab_scenario();
        let out = nav.step(s.start_pose(), Twist2::ZERO);
        assert_eq!(out.state, NavState::Idle);
        assert_eq!((out.cmd_v_mps, out.cmd_omega_radps), (0.0, 0.0));
        assert!(out.path.is_empty());
        nav.set_goal(Pose2::new(3.2, 4.0, 0.0)); // inside box A
        let out = nav.step(s.start_pose(), Twist2::ZERO);
        assert_eq!(out.state, NavState::Unreachable);
        assert!(matches!(
            nav.last_error(),
            Some(PlanError::GoalInvalid { .. })
        ));
        // A reachable goal clears the latch and plans.
        nav.set_goal(s.goal_pose());
        let out = nav.step(s.start_pose(), Twist2::ZERO);
        assert_eq!(out.state, NavState::Driving);
        assert!(!out.path.is_empty());
        assert!(out.clearance_m > 0.0);
    }

    #[test]
    fn replans_when_the_path_gets_blocked_or_the_robot_deviates() {
        let cfg = NavConfig::default();
        let g = lab_map();
        let mut nav = Navigator::new(&g, cfg).unwrap();
        let s = lab_scenario();
        nav.set_goal(s.goal_pose());
        let out = nav.step(s.start_pose(), Twist2::ZERO);
        assert_eq!(out.replans, 1);
        // Same goal again: no replan.
        nav.set_goal(s.goal_pose());
        assert_eq!(nav.step(s.start_pose(), Twist2::ZERO).replans, 1);
        // Block the route below box A that the path uses -> replan over the top of A.
        let old_path = nav.plan().unwrap().points.clone();
        assert!(
            old_path
                .iter()
                .any(|p| p[0] > 2.8 && p[0] < 3.6 && p[1] < 3.0)
        );
        let mut blocked = g.clone();
        blocked.fill_box_m(2.8, 0.0, 3.6, 3.0, Cell::Occupied);
        nav.set_grid(&blocked).unwrap();
        let out = nav.step(s.start_pose(), Twist2::ZERO);
        assert_eq!(out.replans, 2);
        assert_eq!(out.state, NavState::Driving);
        assert!(
            out.path
                .iter()
                .any(|p| p[0] > 2.8 && p[0] < 3.6 && p[1] > 5.6)
        );
        // Teleported 1 m off the path -> replan.
        let out = nav.step(Pose2::new(1.2, 6.5, 0.0), Twist2::ZERO);
        assert_eq!(out.replans, 3);
    }

    #[test]
    fn brake_ramps_within_the_window_and_last_command_is_clamped() {
        let cfg = NavConfig::default();
        let mut nav = Navigator::new(&lab_map(), cfg).unwrap();
        nav.set_last_command(Twist2::new(9.0, -9.0));
        assert_eq!(
            nav.last_command(),
            Twist2::new(cfg.local.v_max_mps, -cfg.local.omega_max_radps)
        );
        nav.set_last_command(Twist2::new(f64::NAN, 0.0));
        assert_eq!(nav.last_command().v_mps, cfg.local.v_max_mps);
        let dv = cfg.local.accel_v_mps2 * cfg.local.dt_s();
        let first = nav.brake();
        assert!((first.v_mps - (cfg.local.v_max_mps - dv)).abs() < 1e-12);
        let mut prev = first;
        for _ in 0..100 {
            let c = nav.brake();
            assert!(prev.v_mps - c.v_mps <= dv + 1e-12 && c.v_mps >= 0.0);
            prev = c;
        }
        assert_eq!(prev, Twist2::ZERO);
    }

    #[test]
    fn config_validation_and_defaults_from_toml() {
        let cfg: NavConfig = toml::from_str("").unwrap();
        assert_eq!(cfg, NavConfig::default());
        let cfg: NavConfig = toml::from_str("[local]\nv_max_mps = 0.3\n").unwrap();
        assert_eq!(cfg.local.v_max_mps, 0.3);
        assert_eq!(cfg.local.accel_v_mps2, 0.2);
        assert!(toml::from_str::<NavConfig>("[local]\nvmax = 0.3\n").is_err());
        let bad = NavConfig {
            arrive_xy_m: 0.5,
            ..Default::default()
        };
        assert!(Navigator::new(&lab_map(), bad).is_err());
        let bad = NavConfig {
            local: DwaConfig {
                accel_v_mps2: 0.0,
                ..Default::default()
            },
            ..Default::default()
        };
        assert!(matches!(
            Navigator::new(&lab_map(), bad),
            Err(PlanError::BadConfig {
                field: "local.accel_v_mps2",
                ..
            })
        ));
    }
}
