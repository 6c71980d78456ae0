//! Dynamic-window local planner (model notes section 5), run at 20 Hz.
//!
//! Each tick the candidate commands are the dynamic window around the *last command* (not the measured
//! velocity): v in [v_c - a_v dt, v_c + a_v dt] within [0, v_max], omega in [omega_c - a_w dt,
//! omega_c + a_w dt] within [-omega_max, omega_max]. Centring on the last command makes the acceleration
//! limit a hard property of the command stream, which is what the pushing controller needs; with a plant
//! that lags (the pushed chair, time constant about 1 s) a window around the measured velocity would barely
//! move the command at all.
//!
//! Every candidate is held for the horizon (2.5 s at 0.1 s) and rolled out with unicycle kinematics at O,
//! starting from the measured velocity and relaxing toward the command with the plant's time constant, so
//! that the predicted path is the one the chair will really drive. Rollouts whose conservative footprint
//! clearance drops below `min_clearance_m` are rejected. Cost = path distance + remaining path length
//! (goal distance) + heading error to a carrot point ahead on the path + obstacle proximity.
//!
//! Between two rollout samples a footprint point moves at most `v dt + |omega| dt R` (R = circumscribed
//! radius), about 0.06 m at the limits; `min_clearance_m` = 0.05 m plus the conservatism of the distance
//! bound cover that, so the swept footprint stays clear, not only the samples.

use crate::distance::DistanceField;
use crate::error::PlanError;
use crate::footprint::Footprint;
use crate::grid::{Pose2, wrap_angle};
use serde::{Deserialize, Serialize};

/// A velocity pair at O.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist2 {
    pub v_mps: f64,
    pub omega_radps: f64,
}

impl Twist2 {
    pub const ZERO: Twist2 = Twist2 {
        v_mps: 0.0,
        omega_radps: 0.0,
    };
    pub fn new(v_mps: f64, omega_radps: f64) -> Self {
        Self { v_mps, omega_radps }
    }
    pub fn is_finite(&self) -> bool {
        self.v_mps.is_finite() && self.omega_radps.is_finite()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DwaConfig {
    /// Control rate; the window is `accel / rate_hz` wide.
    pub rate_hz: f64,
    pub v_max_mps: f64,
    pub omega_max_radps: f64,
    /// a_v, about 0.2 m/s^2 for a chair with a person (ROS's 2.5 is far too high).
    pub accel_v_mps2: f64,
    /// a_omega, 0.3-0.5 rad/s^2.
    pub accel_omega_radps2: f64,
    pub v_samples: usize,
    pub omega_samples: usize,
    pub horizon_s: f64,
    pub rollout_dt_s: f64,
    /// Velocity time constant of the pushed chair assumed by the rollouts (0 = ideal tracking).
    pub plant_tau_s: f64,
    pub w_path: f64,
    pub w_goal: f64,
    pub w_heading: f64,
    pub w_obstacle: f64,
    /// Clearance below which the obstacle cost starts to grow.
    pub obstacle_range_m: f64,
    /// Rollouts whose conservative footprint clearance drops below this are rejected.
    pub min_clearance_m: f64,
    /// Carrot distance ahead on the path for the heading cost.
    pub lookahead_m: f64,
    /// Threads evaluating the window's candidates; the choice does not depend on it. In lockstep the rest
    /// of the pipeline waits for the planner's tick, so the second core would otherwise idle.
    pub threads: usize,
}

impl Default for DwaConfig {
    fn default() -> Self {
        Self {
            rate_hz: 20.0,
            v_max_mps: 0.4,
            omega_max_radps: 0.3,
            accel_v_mps2: 0.2,
            accel_omega_radps2: 0.4,
            v_samples: 5,
            omega_samples: 11,
            horizon_s: 2.5,
            rollout_dt_s: 0.1,
            plant_tau_s: 1.0,
            w_path: 1.0,
            w_goal: 1.0,
            w_heading: 0.4,
            w_obstacle: 0.5,
            obstacle_range_m: 0.4,
            min_clearance_m: 0.05,
            lookahead_m: 1.0,
            threads: 2,
        }
    }
}

impl DwaConfig {
    pub fn dt_s(&self) -> f64 {
        1.0 / self.rate_hz
    }

    pub fn validate(&self) -> Result<(), PlanError> {
        let positive = [
            ("local.rate_hz", self.rate_hz),
            ("local.v_max_mps", self.v_max_mps),
            ("local.omega_max_radps", self.omega_max_radps),
            ("local.accel_v_mps2", self.accel_v_mps2),
            ("local.accel_omega_radps2", self.accel_omega_radps2),
            ("local.horizon_s", self.horizon_s),
            ("local.rollout_dt_s", self.rollout_dt_s),
            ("local.obstacle_range_m", self.obstacle_range_m),
            ("local.lookahead_m", self.lookahead_m),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(PlanError::BadConfig {
                    field,
                    reason: format!("= {v} must be a positive number"),
                });
            }
        }
        let nonneg = [
            ("local.plant_tau_s", self.plant_tau_s),
            ("local.w_path", self.w_path),
            ("local.w_goal", self.w_goal),
            ("local.w_heading", self.w_heading),
            ("local.w_obstacle", self.w_obstacle),
            ("local.min_clearance_m", self.min_clearance_m),
        ];
        for (field, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(PlanError::BadConfig {
                    field,
                    reason: format!("= {v} must be a number >= 0"),
                });
            }
        }
        if self.threads == 0 {
            return Err(PlanError::BadConfig {
                field: "local.threads",
                reason: "= 0: at least one thread evaluates the window".into(),
            });
        }
        if self.v_samples < 2 || self.omega_samples < 2 {
            return Err(PlanError::BadConfig {
                field: "local.v_samples",
                reason: format!(
                    "v_samples = {} and omega_samples = {} must both be >= 2",
                    self.v_samples, self.omega_samples
                ),
            });
        }
        if self.rollout_dt_s > self.horizon_s {
            return Err(PlanError::BadConfig {
                field: "local.rollout_dt_s",
                reason: format!(
                    "= {} exceeds horizon_s = {}",
                    self.rollout_dt_s, self.horizon_s
                ),
            });
        }
        Ok(())
    }
}

/// The dynamic window: ranges reachable from the last command within one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    pub v_lo: f64,
    pub v_hi: f64,
    pub omega_lo: f64,
    pub omega_hi: f64,
}

impl Window {
    /// Window around `last`, with forward speed additionally capped at `v_cap_mps` (goal slow-down).
    /// If `last` lies outside the limits (config change), the window ramps it back at the accel limits.
    pub fn new(last: Twist2, cfg: &DwaConfig, v_cap_mps: f64) -> Self {
        let dv = cfg.accel_v_mps2 * cfg.dt_s();
        let dw = cfg.accel_omega_radps2 * cfg.dt_s();
        let v_lo = (last.v_mps - dv).max(0.0);
        let v_hi = (last.v_mps + dv)
            .min(cfg.v_max_mps)
            .min(v_cap_mps.max(0.0))
            .max(v_lo);
        let w_lo_lim = (last.omega_radps - dw).max(-cfg.omega_max_radps);
        let w_hi_lim = (last.omega_radps + dw).min(cfg.omega_max_radps);
        let (omega_lo, omega_hi) = if w_lo_lim <= w_hi_lim {
            (w_lo_lim, w_hi_lim)
        } else if last.omega_radps > 0.0 {
            // |omega_c| above the limit: only ramping down is possible.
            let lo = last.omega_radps - dw;
            (lo, lo)
        } else {
            let hi = last.omega_radps + dw;
            (hi, hi)
        };
        Self {
            v_lo,
            v_hi,
            omega_lo,
            omega_hi,
        }
    }

    /// The point of the window closest to `desired`.
    pub fn clamp(&self, desired: Twist2) -> Twist2 {
        Twist2 {
            v_mps: desired.v_mps.clamp(self.v_lo, self.v_hi),
            omega_radps: desired.omega_radps.clamp(self.omega_lo, self.omega_hi),
        }
    }
}

/// The global path prepared for tracking: points and cumulative arc length.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPath {
    pub points: Vec<[f64; 2]>,
    pub cum_m: Vec<f64>,
}

impl TrackPath {
    pub fn new(points: Vec<[f64; 2]>) -> Self {
        let mut cum_m = Vec::with_capacity(points.len());
        let mut s = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                let q = points[i - 1];
                s += (p[0] - q[0]).hypot(p[1] - q[1]);
            }
            cum_m.push(s);
        }
        Self { points, cum_m }
    }

    pub fn length_m(&self) -> f64 {
        self.cum_m.last().copied().unwrap_or(0.0)
    }

    /// Nearest path point to `p` among indices `[from, to)`: (index, distance).
    pub fn nearest(&self, p: [f64; 2], from: usize, to: usize) -> (usize, f64) {
        let to = to.min(self.points.len());
        let mut best = (from.min(self.points.len().saturating_sub(1)), f64::INFINITY);
        // Squared distances in the loop (hypot was a hot spot of the 20 Hz tick); one sqrt at the end.
        for i in from..to {
            let q = self.points[i];
            let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
            if d2 < best.1 {
                best = (i, d2);
            }
        }
        (best.0, best.1.sqrt())
    }

    /// Continuous projection of `p` onto the segments starting at indices `[from, to)`:
    /// (arc length of the foot point, distance, segment index). Continuous so that small motions along
    /// the path change the cost (a nearest-vertex projection stalls a robot at rest).
    pub fn project(&self, p: [f64; 2], from: usize, to: usize) -> (f64, f64, usize) {
        let n = self.points.len();
        if n < 2 {
            let d = self
                .points
                .first()
                .map_or(f64::INFINITY, |q| (p[0] - q[0]).hypot(p[1] - q[1]));
            return (0.0, d, 0);
        }
        let to = to.min(n - 1);
        let from = from.min(to.saturating_sub(1));
        let mut best = (0.0, f64::INFINITY, from);
        for i in from..to.max(from + 1) {
            let (a, b) = (self.points[i], self.points[i + 1]);
            let (abx, aby) = (b[0] - a[0], b[1] - a[1]);
            let len2 = abx * abx + aby * aby;
            let t = if len2 > 0.0 {
                (((p[0] - a[0]) * abx + (p[1] - a[1]) * aby) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (fx, fy) = (a[0] + t * abx, a[1] + t * aby);
            // Squared distance, as in `nearest`; the sqrt once for the result.
            let d2 = (p[0] - fx).powi(2) + (p[1] - fy).powi(2);
            if d2 < best.1 {
                best = (self.cum_m[i] + t * len2.sqrt(), d2, i);
            }
        }
        (best.0, best.1.sqrt(), best.2)
    }

    /// Point at arc length `s_m` (clamped to the path).
    pub fn point_at(&self, s_m: f64) -> [f64; 2] {
        let n = self.points.len();
        if n == 0 {
            return [f64::NAN, f64::NAN];
        }
        if s_m <= 0.0 || n == 1 {
            return self.points[0];
        }
        let i = self.cum_m.partition_point(|&c| c <= s_m);
        if i >= n {
            return self.points[n - 1];
        }
        let (a, b) = (self.points[i - 1], self.points[i]);
        let seg = self.cum_m[i] - self.cum_m[i - 1];
        let t = if seg > 0.0 {
            (s_m - self.cum_m[i - 1]) / seg
        } else {
            0.0
        };
        [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
    }

    /// Index of the first point at least `ahead_m` beyond index `i` (or the last point).
    pub fn index_ahead(&self, i: usize, ahead_m: f64) -> usize {
        let target = self.cum_m.get(i).copied().unwrap_or(0.0) + ahead_m;
        let mut j = i;
        while j + 1 < self.points.len() && self.cum_m[j] < target {
            j += 1;
        }
        j
    }

    pub fn remaining_m(&self, i: usize) -> f64 {
        self.length_m() - self.cum_m.get(i).copied().unwrap_or(0.0)
    }
}

/// The planner's choice for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DwaChoice {
    pub cmd: Twist2,
    pub cost: f64,
    /// Minimum conservative footprint clearance of the chosen rollout (saturated at obstacle range).
    pub rollout_clearance_m: f64,
    pub admissible: usize,
    pub evaluated: usize,
}

/// Rolls out a held command; calls `visit` with each predicted pose (after every rollout step).
pub fn rollout(
    pose: Pose2,
    measured: Twist2,
    cmd: Twist2,
    cfg: &DwaConfig,
    mut visit: impl FnMut(&Pose2) -> bool,
) -> Pose2 {
    let steps = (cfg.horizon_s / cfg.rollout_dt_s).round().max(1.0) as usize;
    let dt = cfg.rollout_dt_s;
    let alpha = if cfg.plant_tau_s > 0.0 {
        1.0 - (-dt / cfg.plant_tau_s).exp()
    } else {
        1.0
    };
    let (mut v, mut w) = (measured.v_mps.max(0.0), measured.omega_radps);
    let mut p = pose;
    for _ in 0..steps {
        let (v0, w0) = (v, w);
        v += alpha * (cmd.v_mps - v);
        w += alpha * (cmd.omega_radps - w);
        // Trapezoidal mean of the lagging velocity; without lag the command applies at once.
        p = if cfg.plant_tau_s > 0.0 {
            p.integrate(0.5 * (v0 + v), 0.5 * (w0 + w), dt)
        } else {
            p.integrate(v, w, dt)
        };
        if !visit(&p) {
            break;
        }
    }
    p
}

/// Minimum conservative clearance over a rollout, stopping early once below `reject_below_m`.
pub fn rollout_clearance(
    df: &DistanceField,
    fp: &Footprint,
    pose: Pose2,
    measured: Twist2,
    cmd: Twist2,
    cfg: &DwaConfig,
    reject_below_m: f64,
) -> (f64, Pose2) {
    // No footprint point moves more than |translation| + |rotation| R between two poses, and the true
    // clearance is 1-Lipschitz in that displacement: `anchor_c - moved_m` bounds the clearance at a pose
    // after the last evaluated one. Poses where that bound cannot lower the minimum (or reaches the
    // saturation, where any value >= it is equivalent) are not evaluated; far from obstacles that is
    // most of a rollout.
    let r_circ = fp.circumscribed_radius_m();
    let mut min_c = f64::INFINITY;
    let mut anchor_c = f64::NEG_INFINITY;
    let mut moved_m = 0.0;
    let mut prev = pose;
    let end = rollout(pose, measured, cmd, cfg, |p| {
        let (dx, dy) = (p.x_m - prev.x_m, p.y_m - prev.y_m);
        moved_m += (dx * dx + dy * dy).sqrt()
            + wrap_angle(p.heading_rad - prev.heading_rad).abs() * r_circ;
        prev = *p;
        let implied = anchor_c - moved_m;
        if implied >= min_c.min(cfg.obstacle_range_m) {
            min_c = min_c.min(implied);
            return implied >= reject_below_m;
        }
        let c = fp.clearance_lower_bound_m(df, p, cfg.obstacle_range_m);
        anchor_c = c;
        moved_m = 0.0;
        min_c = min_c.min(c);
        c >= reject_below_m
    });
    (min_c, end)
}

/// Inputs of one dynamic-window evaluation.
pub struct DwaInput<'a> {
    pub pose: Pose2,
    pub measured: Twist2,
    pub last_cmd: Twist2,
    pub path: &'a TrackPath,
    /// Index of the path point nearest to the robot (progress).
    pub progress: usize,
    /// Speed cap from the goal slow-down.
    pub v_cap_mps: f64,
    /// Clearance of the current pose; used to let a robot that starts too close back off.
    pub clearance_now_m: f64,
}

/// Evaluates the window; `None` if no candidate is admissible (caller brakes).
///
/// The candidates are evaluated on `cfg.threads` threads (candidate k on thread k mod threads) and the
/// result is the same for any thread count: the lowest cost wins, ties going to the lowest index, which
/// is what a serial loop with a strict `<` picks.
pub fn choose(
    df: &DistanceField,
    fp: &Footprint,
    cfg: &DwaConfig,
    input: &DwaInput<'_>,
) -> Option<DwaChoice> {
    let win = Window::new(input.last_cmd, cfg, input.v_cap_mps);
    let path = input.path;
    let eval = Evaluation {
        df,
        fp,
        cfg,
        input,
        win,
        // A robot already inside the margin may move as long as it does not get closer still.
        reject_below: cfg.min_clearance_m.min(input.clearance_now_m - 0.01),
        search_to: path.index_ahead(input.progress, cfg.v_max_mps * cfg.horizon_s + 1.0) + 1,
        search_from: input.progress.saturating_sub(10),
    };
    let n = cfg.v_samples * cfg.omega_samples;
    let threads = cfg.threads.clamp(1, n);
    let parts: Vec<Partial> = if threads == 1 {
        vec![eval.best_of(0, 1)]
    } else {
        std::thread::scope(|scope| {
            let eval = &eval;
            let others: Vec<_> = (1..threads)
                .map(|t| scope.spawn(move || eval.best_of(t, threads)))
                .collect();
            let mut parts = vec![eval.best_of(0, threads)];
            // A worker can only panic on a bug; re-raise it here rather than pick from a partial window.
            parts.extend(others.into_iter().map(|h| match h.join() {
                Ok(p) => p,
                Err(e) => std::panic::resume_unwind(e),
            }));
            parts
        })
    };
    let mut best: Option<(usize, DwaChoice)> = None;
    let (mut admissible, mut evaluated) = (0, 0);
    for part in parts {
        admissible += part.admissible;
        evaluated += part.evaluated;
        if let Some((k, c)) = part.best {
            let better = best
                .as_ref()
                .is_none_or(|(bk, b)| c.cost < b.cost || (c.cost == b.cost && k < *bk));
            if better {
                best = Some((k, c));
            }
        }
    }
    best.map(|(_, mut b)| {
        b.admissible = admissible;
        b.evaluated = evaluated;
        b
    })
}

/// What one thread found among its candidates.
struct Partial {
    best: Option<(usize, DwaChoice)>,
    admissible: usize,
    evaluated: usize,
}

/// One tick's window evaluation, shared read-only by the threads.
struct Evaluation<'a> {
    df: &'a DistanceField,
    fp: &'a Footprint,
    cfg: &'a DwaConfig,
    input: &'a DwaInput<'a>,
    win: Window,
    reject_below: f64,
    search_from: usize,
    search_to: usize,
}

impl Evaluation<'_> {
    /// Best of the candidates k = first, first + stride, ...; k = i * omega_samples + j.
    fn best_of(&self, first: usize, stride: usize) -> Partial {
        let (cfg, win, input, path) = (self.cfg, &self.win, self.input, self.input.path);
        let mut out = Partial {
            best: None,
            admissible: 0,
            evaluated: 0,
        };
        for k in (first..cfg.v_samples * cfg.omega_samples).step_by(stride) {
            let (i, j) = (k / cfg.omega_samples, k % cfg.omega_samples);
            let v = win.v_lo + (win.v_hi - win.v_lo) * i as f64 / (cfg.v_samples - 1) as f64;
            let w = win.omega_lo
                + (win.omega_hi - win.omega_lo) * j as f64 / (cfg.omega_samples - 1) as f64;
            let cmd = Twist2::new(v, w);
            out.evaluated += 1;
            let (clear, end) = rollout_clearance(
                self.df,
                self.fp,
                input.pose,
                input.measured,
                cmd,
                cfg,
                self.reject_below,
            );
            if clear < self.reject_below {
                continue;
            }
            out.admissible += 1;
            let (s_end, path_dist, _) =
                path.project([end.x_m, end.y_m], self.search_from, self.search_to);
            let goal_cost = path.length_m() - s_end;
            let carrot = path.point_at(s_end + cfg.lookahead_m);
            let (dx, dy) = (carrot[0] - end.x_m, carrot[1] - end.y_m);
            let heading_cost = if dx.hypot(dy) > 0.05 {
                wrap_angle(dy.atan2(dx) - end.heading_rad).abs()
            } else {
                0.0
            };
            let obstacle_cost =
                ((cfg.obstacle_range_m - clear) / cfg.obstacle_range_m).clamp(0.0, 1.0);
            let cost = cfg.w_path * path_dist
                + cfg.w_goal * goal_cost
                + cfg.w_heading * heading_cost
                + cfg.w_obstacle * obstacle_cost;
            if out.best.as_ref().is_none_or(|(_, b)| cost < b.cost) {
                out.best = Some((
                    k,
                    DwaChoice {
                        cmd,
                        cost,
                        rollout_clearance_m: clear,
                        admissible: 0,
                        evaluated: 0,
                    },
                ));
            }
        }
        out
    }
}

/// Highest speed from which the chair can still stop within `distance_m`, ramping the command down at
/// `decel` behind a first-order lag `tau`: distance = v^2 / (2 a) + v tau.
pub fn stopping_speed(distance_m: f64, decel_mps2: f64, tau_s: f64) -> f64 {
    if distance_m <= 0.0 {
        return 0.0;
    }
    decel_mps2 * (-tau_s + (tau_s * tau_s + 2.0 * distance_m / decel_mps2).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{Cell, Grid};

    #[test]
    fn projection_is_continuous_along_the_path() {
        let path = TrackPath::new(vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]);
        let (s, d, i) = path.project([0.3, 0.2], 0, 10);
        assert!((s - 0.3).abs() < 1e-12 && (d - 0.2).abs() < 1e-12 && i == 0);
        let (s, d, i) = path.project([1.2, 0.5], 0, 10);
        assert!((s - 1.5).abs() < 1e-12 && (d - 0.2).abs() < 1e-12 && i == 1);
        assert_eq!(path.point_at(1.25), [1.0, 0.25]);
        assert_eq!(path.point_at(9.0), [1.0, 1.0]);
        assert_eq!(path.point_at(-1.0), [0.0, 0.0]);
        // A small step forward lowers the remaining length by the same amount.
        let (s0, _, _) = path.project([0.5, 0.0], 0, 10);
        let (s1, _, _) = path.project([0.501, 0.0], 0, 10);
        assert!((s1 - s0 - 0.001).abs() < 1e-12);
    }

    #[test]
    fn window_respects_limits() {
        let cfg = DwaConfig::default();
        let w = Window::new(Twist2::new(0.0, 0.0), &cfg, 1.0);
        assert_eq!(w.v_lo, 0.0);
        assert!((w.v_hi - 0.01).abs() < 1e-12);
        assert!((w.omega_hi - 0.02).abs() < 1e-12 && (w.omega_lo + 0.02).abs() < 1e-12);
        let w = Window::new(Twist2::new(0.4, 0.3), &cfg, 1.0);
        assert!((w.v_hi - 0.4).abs() < 1e-12 && (w.omega_hi - 0.3).abs() < 1e-12);
        // Goal cap below the window: decelerate at the limit, no faster.
        let w = Window::new(Twist2::new(0.3, 0.0), &cfg, 0.0);
        assert!((w.v_lo - 0.29).abs() < 1e-12 && (w.v_hi - 0.29).abs() < 1e-12);
        // Command above a (new) limit ramps down.
        let w = Window::new(Twist2::new(0.2, 0.5), &cfg, 1.0);
        assert!((w.omega_hi - 0.48).abs() < 1e-12);
    }

    #[test]
    fn stopping_speed_inverts_stopping_distance() {
        for (d, a, tau) in [(0.5, 0.2, 1.0), (0.1, 0.16, 0.0), (2.0, 0.2, 0.5)] {
            let v = stopping_speed(d, a, tau);
            assert!((v * v / (2.0 * a) + v * tau - d).abs() < 1e-12);
        }
        assert_eq!(stopping_speed(-1.0, 0.2, 1.0), 0.0);
    }

    #[test]
    fn rollout_follows_unicycle_arc_without_lag() {
        let cfg = DwaConfig {
            plant_tau_s: 0.0,
            horizon_s: 2.0,
            ..Default::default()
        };
        let end = rollout(
            Pose2::new(0.0, 0.0, 0.0),
            Twist2::ZERO,
            Twist2::new(0.3, 0.2),
            &cfg,
            |_| true,
        );
        // Exact arc: radius 1.5 m, angle 0.4 rad.
        let (r, a) = (1.5, 0.4f64);
        assert!((end.x_m - r * a.sin()).abs() < 1e-9);
        assert!((end.y_m - r * (1.0 - a.cos())).abs() < 1e-9);
        assert!((end.heading_rad - a).abs() < 1e-12);
    }

    #[test]
    fn rejects_the_rollout_into_a_wall_and_prefers_the_path() {
        let mut g = Grid::new(120, 80, 0.05, [0.0; 3], Cell::Free).unwrap();
        g.add_border(2);
        g.fill_box_m(3.0, 0.0, 3.4, 4.0, Cell::Occupied);
        let df = DistanceField::new(&g);
        let fp = Footprint::new(Default::default()).unwrap();
        let cfg = DwaConfig::default();
        let path = TrackPath::new(crate::global::resample(&[[1.5, 2.0], [2.4, 2.0]], 0.05));
        // Driving straight at 0.4 m/s: the front (x + 0.7) would reach the wall at 3.0 within 2.5 s.
        let input = DwaInput {
            pose: Pose2::new(1.5, 2.0, 0.0),
            measured: Twist2::new(0.4, 0.0),
            last_cmd: Twist2::new(0.4, 0.0),
            path: &path,
            progress: 0,
            v_cap_mps: 1.0,
            clearance_now_m: 1.0,
        };
        let straight = rollout_clearance(
            &df,
            &fp,
            input.pose,
            input.measured,
            Twist2::new(0.4, 0.0),
            &cfg,
            -1.0,
        );
        assert!(straight.0 < cfg.min_clearance_m);
        let c = choose(&df, &fp, &cfg, &input);
        // Every candidate in the one-tick window still runs into the wall at this speed: nothing is
        // admissible, and the caller must brake.
        assert!(c.is_none(), "{c:?}");
        let slow = DwaInput {
            measured: Twist2::new(0.1, 0.0),
            last_cmd: Twist2::new(0.1, 0.0),
            ..input
        };
        let c = choose(&df, &fp, &cfg, &slow).expect("slow approach is admissible");
        assert!(c.admissible > 0 && c.admissible <= c.evaluated);
        assert!(c.rollout_clearance_m >= cfg.min_clearance_m);
    }

    fn wall_scene() -> (Grid, DistanceField, Footprint, TrackPath) {
        let mut g = Grid::new(120, 80, 0.05, [0.0; 3], Cell::Free).unwrap();
        g.add_border(2);
        g.fill_box_m(3.0, 0.0, 3.4, 2.6, Cell::Occupied);
        let df = DistanceField::new(&g);
        let fp = Footprint::new(Default::default()).unwrap();
        let path = TrackPath::new(crate::global::resample(
            &[[1.0, 2.0], [2.6, 3.2], [4.5, 3.2]],
            0.05,
        ));
        (g, df, fp, path)
    }

    #[test]
    fn the_choice_does_not_depend_on_the_thread_count() {
        let (_, df, fp, path) = wall_scene();
        let mut chosen = 0;
        for (k, pose) in [
            Pose2::new(1.0, 2.0, 0.3),
            Pose2::new(2.0, 2.6, 0.6),
            Pose2::new(2.4, 3.0, 0.1),
            Pose2::new(1.6, 1.2, -0.4),
        ]
        .into_iter()
        .enumerate()
        {
            let input = DwaInput {
                pose,
                measured: Twist2::new(0.05 * k as f64, 0.05),
                last_cmd: Twist2::new(0.1 + 0.05 * k as f64, 0.0),
                path: &path,
                progress: 0,
                v_cap_mps: 1.0,
                clearance_now_m: 1.0,
            };
            let serial = choose(
                &df,
                &fp,
                &DwaConfig {
                    threads: 1,
                    ..Default::default()
                },
                &input,
            );
            for threads in [2, 3, 7, 100] {
                let cfg = DwaConfig {
                    threads,
                    ..Default::default()
                };
                assert_eq!(
                    choose(&df, &fp, &cfg, &input),
                    serial,
                    "{threads} threads at {pose:?}"
                );
            }
            chosen += usize::from(serial.is_some());
        }
        assert!(
            chosen >= 3,
            "the scenes must have admissible candidates ({chosen})"
        );
    }

    #[test]
    fn skipped_rollout_poses_keep_the_clearance_conservative() {
        let (g, df, fp, _) = wall_scene();
        let cfg = DwaConfig::default();
        let mut near = 0;
        for k in 0..60 {
            let pose = Pose2::new(
                1.0 + 0.03 * k as f64,
                1.0 + 0.025 * k as f64,
                -1.0 + 0.04 * k as f64,
            );
            let cmd = Twist2::new(
                0.4 * (k % 5) as f64 / 4.0,
                -0.3 + 0.6 * (k % 7) as f64 / 6.0,
            );
            let (fast, _) = rollout_clearance(&df, &fp, pose, Twist2::ZERO, cmd, &cfg, -1.0);
            // The exact clearance along the same rollout, every pose.
            let mut exact = f64::INFINITY;
            rollout(pose, Twist2::ZERO, cmd, &cfg, |p| {
                exact = exact.min(fp.exact_clearance_m(&g, p, 2.0));
                true
            });
            assert!(
                fast.min(cfg.obstacle_range_m) <= exact + 1e-9,
                "{pose:?} {cmd:?}: bound {fast} above the exact clearance {exact}"
            );
            if exact < cfg.obstacle_range_m {
                near += 1;
                // Not uselessly loose either: within the distance bound's own conservatism.
                assert!(exact - fast < 0.15, "{pose:?} {cmd:?}: {fast} vs {exact}");
            }
        }
        assert!(near > 10, "the poses must come near the wall ({near})");
    }
}
