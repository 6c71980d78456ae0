//! Metric sets of the navigation experiments (`navigate`, `navigate-random`), from the run's own
//! recording: `truth/chair` (and `truth/robot`) for the driven path and the collision check against
//! the map, `nav/path` for the planned length, `nav/status` for the goal, the arrival and the time to
//! goal. Metrics may read truth; no controller does.
//!
//! Frames: the planner works in the map frame, with the chair's odometry origin on the scenario's start
//! pose. The simulator's truth is in its own world frame, so it is mapped with the transform that puts
//! the first truth pose on the start pose (the chair starts there by definition of the scenario).
//!
//! Besides the figures, each run writes `navigation.json` (every figure and, for a failure, why) and
//! `map_paths.png` (the map with the planned and driven paths) beside its recording, and the
//! experiment directory gets `map_<run>.png`.

/// A drawn outline: points in metres.
type Polyline = Vec<(f64, f64)>;

use super::pushing::smooth_zero_phase;
use super::{Evaluated, MetricSet, Sense};
use crate::error::{Error, Result};
use crate::plot::{Panel, Series};
use crate::recording::Recording;
use planner::{DistanceField, Footprint, FootprintConfig, Grid, Pose2, wrap_angle};
use plotters::prelude::*;
use serde_json::{Value, json};
use shared_types::messages::nav_state;
use std::path::{Path, PathBuf};

const ROWS: &[(&str, &str, &str)] = &[
    (
        "success_rate",
        "goal reached without collision",
        "fraction of runs in which the planner reports `reached` with the true pose of O within 0.25 m and 0.2 rad of the goal at that moment, and zero collisions over the whole run",
    ),
    (
        "collisions",
        "0",
        "contact episodes: the footprint (chair rectangle 1.05 x 0.64 m + robot disc r 0.2 m 0.5 m behind O) at the true chair pose, or the robot disc at the true ball position, touches a blocking cell (exact geometry, every 10 ms)",
    ),
    (
        "min_clearance_m",
        "-",
        "smallest exact distance of that footprint (or of the robot disc at its true position) to a blocking cell over the run, capped at 1 m",
    ),
    (
        "time_to_goal_s",
        "-",
        "from the first `nav/status` with a goal to the first `reached`",
    ),
    (
        "path_ratio",
        "-",
        "length driven by O (truth, whole run) / length of the first planned path (A* on the inflated grid, shortcut)",
    ),
    (
        "max_accel_mps2",
        "acceleration limits",
        "peak magnitude of the acceleration of O in {W} (truth, 0.2 s zero-phase moving average)",
    ),
    (
        "min_robot_clearance_m",
        "-",
        "smallest exact distance of the robot disc at its true ball position to a blocking cell",
    ),
    (
        "arrival_xy_error_m",
        "-",
        "distance of O (truth) to the goal when the planner reports `reached`",
    ),
    (
        "arrival_yaw_error_rad",
        "-",
        "absolute heading error (truth) to the goal when the planner reports `reached`",
    ),
    (
        "final_xy_error_m",
        "-",
        "distance of O to the goal at the end of the run (the chair held at rest after arrival)",
    ),
    (
        "final_yaw_error_rad",
        "-",
        "absolute heading error to the goal at the end of the run (drift while held at rest)",
    ),
    (
        "replans",
        "replan 20 Hz",
        "global plans published on `nav/path` during the run",
    ),
];

const NAV_SENSES: &[(&str, Sense)] = &[
    ("success_rate", Sense::HigherBetter),
    ("min_clearance_m", Sense::HigherBetter),
    ("min_robot_clearance_m", Sense::HigherBetter),
    ("replans", Sense::Descriptive),
];

const NAV_WHY_NAN: &[(&str, &str)] = &[
    ("time_to_goal_s", "never arrived"),
    ("arrival_xy_error_m", "never arrived"),
    ("arrival_yaw_error_rad", "never arrived"),
];

pub const SETS: &[MetricSet] = &[
    MetricSet {
        name: "navigation",
        rows: ROWS,
        optional_rows: &[],
        notes: "Map: the lab (config/maps/lab.yaml = planner::lab_map()), start and goal of config/maps/lab.toml. Chair load 34.6 kg. The paper states no figure beyond reaching the goal without collision; the definitions are the model notes' (section 4). Per-run figures and failure reasons: `runs/*/navigation.json`; map with planned (blue) and driven (red) paths: `map_*.png`.",
        senses: NAV_SENSES,
        why_nan: NAV_WHY_NAN,
        compute: lab,
    },
    MetricSet {
        name: "navigation_random",
        rows: ROWS,
        optional_rows: &[],
        notes: "Maps: planner::random_map(seed), one per seed (the lab's room with 4-7 random boxes, start near the left wall, goal near the right wall). Over the maps `success_rate` is the mean, `collisions` the sum, `min_clearance_m` the minimum and `max_accel_mps2` the maximum ([experiment.aggregate]); the rest are medians. Per-map figures and failure reasons: `runs/*/navigation.json`; maps with paths: `map_*.png`.",
        senses: NAV_SENSES,
        why_nan: NAV_WHY_NAN,
        compute: random,
    },
    MetricSet {
        name: "navigation_map",
        rows: ROWS,
        optional_rows: &[],
        notes: "Map: the user's map given with `--map` (map_server YAML + PGM), start and goal from `--start` / `--goal` or the scenario TOML beside the map; the planner ran on that map with its odometry origin on the start pose. Per-run figures and failure reasons: `runs/*/navigation.json`; the map with planned (blue) and driven (red) paths: `map_*.png`.",
        senses: NAV_SENSES,
        why_nan: NAV_WHY_NAN,
        compute: user_map,
    },
];

/// Metric sets `--map` replaces.
const MAP_EXPERIMENTS: &[&str] = &["navigation", "navigation_random"];

fn user_map(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let c = rec.context.as_ref().ok_or_else(|| {
        Error::recording(
            "navigation_map needs the map from the command line (experiment NAME --map FILE)",
        )
    })?;
    let path = PathBuf::from(
        c["map"]
            .as_str()
            .ok_or_else(|| Error::recording("context without a map"))?,
    );
    let pose = |k: &str| {
        pose_of(c, &format!("/{k}")).ok_or_else(|| Error::recording(format!("context without {k}")))
    };
    let grid = planner::load_map(&path)
        .map_err(Error::model(format!("loading the map {}", path.display())))?;
    let label = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    evaluate_and_report(
        rec,
        &grid,
        pose("start")?,
        pose("goal")?,
        &format!("map {label}"),
    )
}

fn parse_pose_arg(s: &str, what: &str) -> Result<Pose2> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| {
            Error::invalid(format!(
                "--{what} '{s}': expected x,y,heading (m, m, rad), e.g. 1.2,4.0,0"
            ))
        })?;
    match v[..] {
        [x, y, h] if v.iter().all(|c| c.is_finite()) => Ok(Pose2::new(x, y, h)),
        _ => Err(Error::invalid(format!(
            "--{what} '{s}': expected three finite numbers x,y,heading"
        ))),
    }
}

/// The planner's args on the user's map: its own map, scenario, goal and odometry origin dropped
/// (a flag given twice is a usage error), the user's appended.
pub fn planner_args_on_map(
    args: &[String],
    map: &Path,
    start: &Pose2,
    goal: &Pose2,
) -> Vec<String> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < args.len() {
        let a = args[i].as_str();
        let flag = a.split('=').next().unwrap_or(a);
        match flag {
            "--map" | "--scenario" | "--goal" | "--odom-origin" => {
                i += if a.contains('=') { 1 } else { 2 };
            }
            "--random-map" => {
                // Its seed is optional.
                let has_value =
                    !a.contains('=') && args.get(i + 1).is_some_and(|n| n.parse::<u64>().is_ok());
                i += if has_value { 2 } else { 1 };
            }
            "--no-goal" => i += 1,
            _ => {
                out.push(args[i].clone());
                i += 1;
            }
        }
    }
    let p = |p: &Pose2| format!("{},{},{}", p.x_m, p.y_m, p.heading_rad);
    out.extend([
        "--map".to_string(),
        map.display().to_string(),
        "--odom-origin".to_string(),
        p(start),
        "--goal".to_string(),
        p(goal),
    ]);
    out
}

/// `experiment navigate --map FILE [--start x,y,th --goal x,y,th]`: the planner runs on the
/// user's map and the metrics evaluate against it. Checked before any run: the map loads, the
/// start and the goal are given (or in the scenario beside the map), the footprint is clear at
/// both, and the planner finds a path between them.
pub fn user_map_hook(
    map: &Path,
    start: Option<&str>,
    goal: Option<&str>,
) -> Result<crate::experiment::RunHook> {
    let map = std::fs::canonicalize(map).map_err(Error::io("--map: resolving", map))?;
    let grid = planner::load_map(&map)
        .map_err(Error::model(format!("--map: loading {}", map.display())))?;
    let beside = map.with_extension("toml");
    let scenario = if beside.is_file() {
        Some(
            planner::Scenario::load(&beside).map_err(Error::model(format!(
                "loading the scenario {}",
                beside.display()
            )))?,
        )
    } else {
        None
    };
    let pick = |arg: Option<&str>, what: &str, from: Option<Pose2>| -> Result<Pose2> {
        match (arg, from) {
            (Some(s), _) => parse_pose_arg(s, what),
            (None, Some(p)) => Ok(p),
            (None, None) => Err(Error::invalid(format!(
                "--map {}: give --{what} x,y,heading (no scenario {} beside the map)",
                map.display(),
                beside.display()
            ))),
        }
    };
    let start = pick(start, "start", scenario.map(|s| s.start_pose()))?;
    let goal = pick(goal, "goal", scenario.map(|s| s.goal_pose()))?;
    let fp = Footprint::new(FootprintConfig::default())
        .map_err(Error::model("the default footprint"))?;
    for (what, p) in [("start", &start), ("goal", &goal)] {
        let c = fp.exact_clearance_m(&grid, p, 1.0);
        if c <= 0.0 {
            return Err(Error::invalid(format!(
                "--map {}: the footprint (chair + robot) at the {what} ({:.2}, {:.2}, {:.2}) touches an obstacle or leaves the map",
                map.display(),
                p.x_m,
                p.y_m,
                p.heading_rad
            )));
        }
    }
    let cfg = match Path::new("config/planner.toml") {
        p if p.is_file() => {
            planner::node::PlannerFile::load(p)
                .map_err(Error::model("loading config/planner.toml"))?
                .navigation
        }
        _ => planner::NavConfig::default(),
    };
    let nav = planner::Navigator::new(&grid, cfg)
        .map_err(Error::model("the planner on the user's map"))?;
    nav.planner()
        .plan(&start, &goal)
        .map_err(Error::model(format!(
            "--map {}: no path from the start to the goal",
            map.display()
        )))?;
    let context = json!({
        "map": map.display().to_string(),
        "start": [start.x_m, start.y_m, start.heading_rad],
        "goal": [goal.x_m, goal.y_m, goal.heading_rad],
    });
    Ok(crate::experiment::RunHook {
        applies_to: MAP_EXPERIMENTS,
        rewrite_args: Box::new(move |svc, args| {
            if svc == "planner" {
                planner_args_on_map(args, &map, &start, &goal)
            } else {
                args.to_vec()
            }
        }),
        metrics: "navigation_map",
        context,
    })
}

fn lab(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let s = planner::lab_scenario();
    evaluate_and_report(
        rec,
        &planner::lab_map(),
        s.start_pose(),
        s.goal_pose(),
        "lab",
    )
}

fn random(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let seed = rec.seed.ok_or_else(|| Error::recording("navigation_random needs the run's seed to regenerate its map (run it as an experiment)"))?;
    let (grid, start, goal) = planner::random_map(seed);
    evaluate_and_report(rec, &grid, start, goal, &format!("random map {seed}"))
}

/// Everything measured on one navigation run.
#[derive(Debug, Clone)]
pub struct NavEvaluation {
    pub success: bool,
    pub reached: bool,
    /// Why the run is not a success.
    pub failure: Option<String>,
    pub collisions: usize,
    pub min_clearance_m: f64,
    pub min_robot_clearance_m: f64,
    pub time_to_goal_s: f64,
    pub driven_m: f64,
    pub planned_m: f64,
    pub path_ratio: f64,
    pub max_accel_mps2: f64,
    pub arrival_xy_error_m: f64,
    pub arrival_yaw_error_rad: f64,
    pub final_xy_error_m: f64,
    pub final_yaw_error_rad: f64,
    pub replans: usize,
    pub start: Pose2,
    pub goal: Pose2,
    /// Driven path of O in the map frame, (t, x, y).
    pub driven: Vec<(f64, [f64; 2])>,
    /// Every published plan, in order.
    pub plans: Vec<Vec<[f64; 2]>>,
    /// (t, exact footprint clearance) at 10 Hz, capped at 1 m.
    pub clearance: Vec<(f64, f64)>,
    /// Final truth pose in the map frame.
    pub final_pose: Pose2,
}

fn pose_of(v: &Value, ptr: &str) -> Option<Pose2> {
    let a = v.pointer(ptr)?.as_array()?;
    let f = |i: usize| a.get(i).and_then(Value::as_f64);
    Some(Pose2::new(f(0)?, f(1)?, f(2)?))
}

fn xy_of(v: &Value, ptr: &str) -> Option<[f64; 2]> {
    let a = v.pointer(ptr)?.as_array()?;
    Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?])
}

/// `a` then `b` (b given in a's frame).
fn compose(a: &Pose2, b: &Pose2) -> Pose2 {
    let [x, y] = a.transform(b.x_m, b.y_m);
    Pose2::new(x, y, wrap_angle(a.heading_rad + b.heading_rad))
}

fn inverse(p: &Pose2) -> Pose2 {
    let (s, c) = p.heading_rad.sin_cos();
    Pose2::new(
        -(c * p.x_m + s * p.y_m),
        -(-s * p.x_m + c * p.y_m),
        -p.heading_rad,
    )
}

/// Exact distance from a disc to the nearest blocking cell square (outside the map is blocking),
/// capped at `search_m`; 0 on contact.
pub fn disc_clearance_m(grid: &Grid, center: [f64; 2], radius_m: f64, search_m: f64) -> f64 {
    let res = grid.resolution_m();
    let c = grid.world_to_map(center[0], center[1]);
    let reach = radius_m + search_m;
    let cell = |v: f64| (v / res).floor() as i64;
    let mut best = search_m;
    for iy in cell(c[1] - reach)..=cell(c[1] + reach) {
        for ix in cell(c[0] - reach)..=cell(c[0] + reach) {
            if !grid.is_blocking(ix, iy) {
                continue;
            }
            let (x0, y0) = (ix as f64 * res, iy as f64 * res);
            let dx = (x0 - c[0]).max(c[0] - x0 - res).max(0.0);
            let dy = (y0 - c[1]).max(c[1] - y0 - res).max(0.0);
            best = best.min((dx.hypot(dy) - radius_m).max(0.0));
            if best <= 0.0 {
                return 0.0;
            }
        }
    }
    best
}

fn polyline_m(points: &[[f64; 2]]) -> f64 {
    points
        .windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

/// Measures one run on `grid` with the scenario's `start` and `goal` (the goal of the planner's
/// status wins if it pursued another one).
// Long: the evaluation's steps are the helpers below; what is left is reading the topics and
// the 25 figures of the NavEvaluation it returns.
pub fn evaluate(
    rec: &Recording,
    grid: &Grid,
    start: Pose2,
    scenario_goal: Pose2,
) -> Result<NavEvaluation> {
    let fp_cfg = FootprintConfig::default();
    let fp = Footprint::new(fp_cfg).map_err(Error::model("the default footprint"))?;
    let truth: Vec<(f64, Pose2)> = rec
        .topic("truth/chair")
        .iter()
        .filter_map(|(t, m)| pose_of(m, "/pose").map(|p| (*t, p)))
        .collect();
    let Some(&(_, truth0)) = truth.first() else {
        return Err(Error::recording(
            "no truth/chair in the recording (record it for the navigation metrics)",
        ));
    };
    let status = rec.topic("nav/status");
    if status.is_empty() {
        return Err(Error::recording(
            "no nav/status in the recording: did the planner run?",
        ));
    }
    // Map frame = the frame in which the chair's first truth pose is the start pose.
    let to_map = compose(&start, &inverse(&truth0));
    let goal = status
        .iter()
        .rev()
        .find(|(_, m)| {
            m["state"]
                .as_u64()
                .is_some_and(|s| s != nav_state::IDLE as u64)
        })
        .and_then(|(_, m)| pose_of(m, "/goal"))
        .unwrap_or(scenario_goal);

    let robot_truth: Vec<(f64, [f64; 2])> = rec
        .topic("truth/robot")
        .iter()
        .filter_map(|(t, m)| xy_of(m, "/ball_pos_m").map(|p| (*t, to_map.transform(p[0], p[1]))))
        .collect();
    let Clearances {
        driven,
        min_clear,
        collisions,
        clearance_plot,
        min_robot,
    } = Clearances::along(
        grid,
        &fp,
        fp_cfg.robot_radius_m,
        &truth,
        &robot_truth,
        &to_map,
    );
    let driven_m = polyline_m(&driven.iter().map(|d| d.1).collect::<Vec<_>>());
    let plans = planned_paths(rec);
    let planned_m = plans.first().map(|p| polyline_m(p)).unwrap_or(f64::NAN);

    let t_active = first_status_time(status, |s| s != nav_state::IDLE as u64);
    let t_reached = first_status_time(status, |s| s == nav_state::REACHED as u64);
    let time_to_goal_s = match (t_active, t_reached) {
        (Some(a), Some(r)) => r - a,
        _ => f64::NAN,
    };
    let max_accel_mps2 = max_smoothed_accel_mps2(rec);
    let final_pose = compose(&to_map, &truth.last().expect("not empty").1);
    let (final_xy_error_m, final_yaw_error_rad) = pose_error(&final_pose, &goal);
    let reached = t_reached.is_some();
    // The navigation task ends when the planner reports `reached`: judge the true pose then.
    let (arrival_xy_error_m, arrival_yaw_error_rad) = match t_reached {
        Some(tr) => {
            let p = truth
                .iter()
                .find(|(t, _)| *t >= tr)
                .or(truth.last())
                .map(|(_, p)| compose(&to_map, p))
                .expect("not empty");
            pose_error(&p, &goal)
        }
        None => (f64::NAN, f64::NAN),
    };
    let why = failure_reasons(
        collisions,
        min_clear,
        status,
        t_reached.is_some(),
        (final_xy_error_m, final_yaw_error_rad),
        (arrival_xy_error_m, arrival_yaw_error_rad),
    );
    let success = why.is_empty();
    Ok(NavEvaluation {
        success,
        reached,
        failure: (!success).then(|| why.join("; ")),
        collisions,
        min_clearance_m: min_clear,
        min_robot_clearance_m: if robot_truth.is_empty() {
            f64::NAN
        } else {
            min_robot
        },
        time_to_goal_s,
        driven_m,
        planned_m,
        path_ratio: driven_m / planned_m,
        max_accel_mps2,
        arrival_xy_error_m,
        arrival_yaw_error_rad,
        final_xy_error_m,
        final_yaw_error_rad,
        replans: plans.len(),
        start,
        goal,
        driven,
        plans,
        clearance: clearance_plot,
        final_pose,
    })
}

/// When nav/status first reports a state for which `state` holds.
fn first_status_time(status: &[(f64, Value)], state: impl Fn(u64) -> bool) -> Option<f64> {
    status
        .iter()
        .find(|(_, m)| m["state"].as_u64().is_some_and(&state))
        .map(|(t, _)| *t)
}

/// The chair's largest acceleration magnitude (truth, 0.2 s zero-phase average).
fn max_smoothed_accel_mps2(rec: &Recording) -> f64 {
    let accel: Vec<(f64, f64)> = rec
        .topic("truth/chair")
        .iter()
        .filter_map(|(t, m)| xy_of(m, "/accel_w_mps2").map(|a| (*t, a[0].hypot(a[1]))))
        .collect();
    smooth_zero_phase(&accel, 0.2)
        .into_iter()
        .fold(0.0, |m, (_, a)| f64::max(m, a))
}

/// (distance [m], |heading error| [rad]) of a pose from the goal.
fn pose_error(p: &Pose2, goal: &Pose2) -> (f64, f64) {
    (
        p.distance_to(goal),
        wrap_angle(goal.heading_rad - p.heading_rad).abs(),
    )
}

/// Driven path, footprint clearance and collisions at every truth sample (10 ms).
struct Clearances {
    driven: Vec<(f64, [f64; 2])>,
    min_clear: f64,
    collisions: usize,
    clearance_plot: Vec<(f64, f64)>,
    min_robot: f64,
}

impl Clearances {
    fn along(
        grid: &Grid,
        fp: &Footprint,
        robot_radius_m: f64,
        truth: &[(f64, Pose2)],
        robot_truth: &[(f64, [f64; 2])],
        to_map: &Pose2,
    ) -> Self {
        let df = DistanceField::new(grid);
        let mut driven = Vec::with_capacity(truth.len());
        let mut min_clear = 1.0f64;
        let mut collisions = 0usize;
        let mut in_contact = false;
        let mut clearance_plot = Vec::new();
        let mut min_robot = 1.0f64;
        let mut ri = 0usize;
        for (k, (t, p)) in truth.iter().enumerate() {
            let pm = compose(to_map, p);
            driven.push((*t, [pm.x_m, pm.y_m]));
            // The exact check is costly; the conservative bound says when it cannot lower the
            // minimum or reveal a contact.
            let bound = fp.clearance_lower_bound_m(&df, &pm, 1.0);
            let mut c = if bound > 0.0 && bound >= min_clear {
                bound.min(1.0)
            } else {
                fp.exact_clearance_m(grid, &pm, 1.0)
            };
            // The robot disc where the simulated ball really is (the footprint assumes it 0.5 m
            // behind O).
            while ri + 1 < robot_truth.len() && robot_truth[ri + 1].0 <= *t {
                ri += 1;
            }
            if let Some((_, rc)) = robot_truth.get(ri) {
                let b = df.distance_lower_bound_m(rc[0], rc[1]) - robot_radius_m;
                let rcl = if b > 0.0 && b >= min_robot {
                    b.min(1.0)
                } else {
                    disc_clearance_m(grid, *rc, robot_radius_m, 1.0)
                };
                min_robot = min_robot.min(rcl);
                c = c.min(rcl);
            }
            min_clear = min_clear.min(c);
            let contact = c <= 0.0;
            if contact && !in_contact {
                collisions += 1;
            }
            in_contact = contact;
            if k % 10 == 0 {
                clearance_plot.push((*t, fp.exact_clearance_m(grid, &pm, 1.0)));
            }
        }
        Self {
            driven,
            min_clear,
            collisions,
            clearance_plot,
            min_robot,
        }
    }
}

/// Every global plan the planner published, in order.
fn planned_paths(rec: &Recording) -> Vec<Vec<[f64; 2]>> {
    rec.topic("nav/path")
        .iter()
        .filter_map(|(_, m)| {
            let n = m["len"].as_u64()? as usize;
            let pts = m["points_m"].as_array()?;
            Some(
                pts.iter()
                    .take(n)
                    .filter_map(|p| Some([p.get(0)?.as_f64()?, p.get(1)?.as_f64()?]))
                    .collect::<Vec<_>>(),
            )
        })
        .filter(|p: &Vec<[f64; 2]>| !p.is_empty())
        .collect()
}

/// Why a navigation run failed (empty: it succeeded): collisions, no arrival, or an arrival
/// outside the tolerances. Errors are (xy [m], yaw [rad]).
fn failure_reasons(
    collisions: usize,
    min_clear: f64,
    status: &[(f64, serde_json::Value)],
    reached: bool,
    (final_xy_error_m, final_yaw_error_rad): (f64, f64),
    (arrival_xy_error_m, arrival_yaw_error_rad): (f64, f64),
) -> Vec<String> {
    let xy_tol_m = 0.25;
    let yaw_tol_rad = 0.2;
    let mut why = Vec::new();
    if collisions > 0 {
        why.push(format!(
            "{collisions} collision(s), minimum clearance {min_clear:.3} m"
        ));
    }
    if !reached {
        let last = status.last().map(|(_, m)| m);
        let state = last
            .and_then(|m| m["state"].as_u64())
            .map(|s| nav_state::name(s as u32))
            .unwrap_or("?");
        why.push(format!(
            "the planner never reported `reached` (last state `{state}`, {:.2} m of path left; the chair ended {final_xy_error_m:.3} m and {final_yaw_error_rad:.3} rad from the goal)",
            last.and_then(|m| m["dist_to_goal_m"].as_f64())
                .unwrap_or(f64::NAN)
        ));
    }
    if reached && (arrival_xy_error_m > xy_tol_m || arrival_yaw_error_rad > yaw_tol_rad) {
        why.push(format!(
            "arrived {arrival_xy_error_m:.3} m and {arrival_yaw_error_rad:.3} rad from the goal (tolerances {xy_tol_m} m, {yaw_tol_rad} rad)"
        ));
    }
    why
}

impl NavEvaluation {
    pub fn figures(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("success_rate", if self.success { 1.0 } else { 0.0 }),
            ("collisions", self.collisions as f64),
            ("min_clearance_m", self.min_clearance_m),
            ("time_to_goal_s", self.time_to_goal_s),
            ("path_ratio", self.path_ratio),
            ("max_accel_mps2", self.max_accel_mps2),
            ("min_robot_clearance_m", self.min_robot_clearance_m),
            ("arrival_xy_error_m", self.arrival_xy_error_m),
            ("arrival_yaw_error_rad", self.arrival_yaw_error_rad),
            ("final_xy_error_m", self.final_xy_error_m),
            ("final_yaw_error_rad", self.final_yaw_error_rad),
            ("replans", self.replans as f64),
        ]
    }

    pub fn to_json(&self, map: &str) -> Value {
        let figs: serde_json::Map<String, Value> = self
            .figures()
            .into_iter()
            .map(|(k, v)| (k.to_string(), json!(v)))
            .collect();
        json!({
            "map": map,
            "success": self.success,
            "reached": self.reached,
            "failure": self.failure,
            "figures": figs,
            "driven_m": self.driven_m,
            "planned_m": self.planned_m,
            "start": [self.start.x_m, self.start.y_m, self.start.heading_rad],
            "goal": [self.goal.x_m, self.goal.y_m, self.goal.heading_rad],
            "final_pose": [self.final_pose.x_m, self.final_pose.y_m, self.final_pose.heading_rad],
        })
    }
}

fn evaluate_and_report(
    rec: &Recording,
    grid: &Grid,
    start: Pose2,
    goal: Pose2,
    map: &str,
) -> Result<Evaluated> {
    let e = evaluate(rec, grid, start, goal)?;
    let mut ev = Evaluated::default();
    for (k, v) in e.figures() {
        ev.metrics.insert(k.into(), v);
    }
    if let Some(f) = &e.failure {
        tracing::warn!("navigation run on the {map} failed: {f}");
    }
    write_run_outputs(rec, grid, &e, map)?;
    ev.plots
        .push(("navigation".into(), navigation_panels(rec, &e)));
    Ok(ev)
}

/// Per-run outputs beside the recording (navigation.json, the map with the paths); the map
/// also in the experiment directory.
fn write_run_outputs(rec: &Recording, grid: &Grid, e: &NavEvaluation, map: &str) -> Result<()> {
    let Some(run_dir) = rec.path.as_deref().and_then(Path::parent) else {
        return Ok(());
    };
    let json = serde_json::to_string_pretty(&e.to_json(map)).expect("json");
    let file = run_dir.join("navigation.json");
    std::fs::write(&file, json).map_err(Error::io("writing", &file))?;
    let label = run_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let title = format!(
        "{map}, {label}: {}",
        if e.success {
            "success".to_string()
        } else {
            "FAILED".to_string()
        }
    );
    let mut targets: Vec<PathBuf> = vec![run_dir.join("map_paths.png")];
    if let Some(exp_dir) = run_dir
        .parent()
        .filter(|p| p.file_name().is_some_and(|n| n == "runs"))
        .and_then(Path::parent)
    {
        targets.push(exp_dir.join(format!("map_{label}.png")));
    }
    for t in targets {
        if let Err(err) = map_plot(&t, grid, e, &title) {
            tracing::warn!("map plot {} not written: {err}", t.display());
        }
    }
    Ok(())
}

/// The run's command tracking and clearance over time.
fn navigation_panels(rec: &Recording, e: &NavEvaluation) -> Vec<Panel> {
    let series = |topic: &str, ptr: &str| rec.series(topic, ptr);
    vec![
        Panel {
            title: "Chair forward speed".into(),
            x_label: "time [s]".into(),
            y_label: "v [m/s]".into(),
            series: vec![
                Series {
                    label: "planner command".into(),
                    points: series("cmd/velocity", "/v_mps"),
                    reference: true,
                },
                Series {
                    label: "chair (truth)".into(),
                    points: series("truth/chair", "/v_mps"),
                    reference: false,
                },
            ],
        },
        Panel {
            title: "Chair yaw rate".into(),
            x_label: "time [s]".into(),
            y_label: "omega [rad/s]".into(),
            series: vec![
                Series {
                    label: "planner command".into(),
                    points: series("cmd/velocity", "/omega_radps"),
                    reference: true,
                },
                Series {
                    label: "chair (truth)".into(),
                    points: series("truth/chair", "/omega_radps"),
                    reference: false,
                },
            ],
        },
        Panel {
            title: "Footprint clearance (exact, truth pose)".into(),
            x_label: "time [s]".into(),
            y_label: "clearance [m]".into(),
            series: vec![Series {
                label: "clearance, capped at 1 m".into(),
                points: e.clearance.clone(),
                reference: false,
            }],
        },
    ]
}

/// The map's blocking cells as runs per row (x0, x1, y), far fewer rectangles than cells.
fn blocking_runs(grid: &Grid) -> Vec<(i64, i64, i64)> {
    let mut rects = Vec::new();
    for iy in 0..grid.height() as i64 {
        let mut ix = 0i64;
        while ix < grid.width() as i64 {
            if grid.is_blocking(ix, iy) {
                let x0 = ix;
                while ix < grid.width() as i64 && grid.is_blocking(ix, iy) {
                    ix += 1;
                }
                rects.push((x0, ix, iy));
            } else {
                ix += 1;
            }
        }
    }
    rects
}

/// The footprint at a pose: the chair's rectangle and the robot's disc, as closed outlines.
fn footprint_outline(fp: &Footprint, p: &Pose2) -> (Polyline, Polyline) {
    let rect: Vec<(f64, f64)> = fp
        .chair_corners(p)
        .iter()
        .chain(std::iter::once(&fp.chair_corners(p)[0]))
        .map(|c| (c[0], c[1]))
        .collect();
    let rc = fp.robot_center(p);
    let r = fp.config().robot_radius_m;
    let disc = (0..=32)
        .map(|k| {
            let a = k as f64 / 32.0 * std::f64::consts::TAU;
            (rc[0] + r * a.cos(), rc[1] + r * a.sin())
        })
        .collect();
    (rect, disc)
}

type MapChart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// Every plan, the first bold and labelled, the replans faint.
fn draw_plans(chart: &mut MapChart<'_, '_>, e: &NavEvaluation, path: &Path) -> Result<()> {
    let err = crate::plot::drawing;
    let blue = RGBColor(31, 119, 180);
    for (i, plan) in e.plans.iter().enumerate().rev() {
        let pts: Vec<(f64, f64)> = plan.iter().map(|p| (p[0], p[1])).collect();
        let s = chart
            .draw_series(LineSeries::new(
                pts,
                if i == 0 {
                    blue.stroke_width(3)
                } else {
                    blue.mix(0.35).stroke_width(1)
                },
            ))
            .map_err(err(path))?;
        if i == 0 {
            s.label(format!(
                "planned (A*, {:.2} m; {} plan(s))",
                e.planned_m,
                e.plans.len()
            ))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], blue.stroke_width(3))
            });
        }
    }
    Ok(())
}

// Long: one figure drawn layer by layer (map, footprints, plans, driven path, legend).
/// The map (blocking cells), every plan (the first one bold), the driven path of O, and the
/// footprint at the start, the goal and the end of the run.
pub fn map_plot(path: &Path, grid: &Grid, e: &NavEvaluation, title: &str) -> Result<()> {
    crate::plot::ensure_font()?;
    let res = grid.resolution_m();
    let [ox, oy, _] = grid.origin();
    let (w_m, h_m) = (grid.width() as f64 * res, grid.height() as f64 * res);
    let px_per_m = 90.0;
    let size = ((w_m * px_per_m) as u32 + 90, (h_m * px_per_m) as u32 + 110);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    let err = crate::plot::drawing;
    root.fill(&WHITE).map_err(err(path))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(ox..ox + w_m, oy..oy + h_m)
        .map_err(err(path))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x [m]")
        .y_desc("y [m]")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(err(path))?;
    chart
        .draw_series(blocking_runs(grid).iter().map(|&(x0, x1, iy)| {
            let a = grid.map_to_world(x0 as f64 * res, iy as f64 * res);
            let b = grid.map_to_world(x1 as f64 * res, (iy + 1) as f64 * res);
            Rectangle::new([(a[0], a[1]), (b[0], b[1])], RGBColor(60, 60, 60).filled())
        }))
        .map_err(err(path))?;
    let fp = Footprint::new(FootprintConfig::default())
        .map_err(Error::model("the default footprint"))?;
    let outline = |p: &Pose2| footprint_outline(&fp, p);
    let green = RGBColor(44, 160, 44);
    let orange = RGBColor(255, 127, 14);
    for (p, color, label) in [
        (e.start, green, "footprint at start"),
        (e.goal, orange, "footprint at goal"),
    ] {
        let (rect, disc) = outline(&p);
        chart
            .draw_series(std::iter::once(PathElement::new(
                rect,
                color.stroke_width(2),
            )))
            .map_err(err(path))?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart
            .draw_series(std::iter::once(PathElement::new(
                disc,
                color.stroke_width(2),
            )))
            .map_err(err(path))?;
    }
    let grey = RGBColor(150, 150, 150);
    let (rect, disc) = outline(&e.final_pose);
    chart
        .draw_series([
            PathElement::new(rect, grey.stroke_width(1)),
            PathElement::new(disc, grey.stroke_width(1)),
        ])
        .map_err(err(path))?;
    draw_plans(&mut chart, e, path)?;
    let red = RGBColor(214, 39, 40);
    chart
        .draw_series(LineSeries::new(
            e.driven.iter().map(|(_, p)| (p[0], p[1])),
            red.stroke_width(2),
        ))
        .map_err(err(path))?
        .label(format!(
            "driven by O ({:.2} m, min clearance {:.3} m)",
            e.driven_m, e.min_clearance_m
        ))
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], red.stroke_width(2)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(err(path))?;
    root.present().map_err(err(path))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::lookup;
    use serde_json::json;

    /// A recording of a chair driving `path` (truth in a world frame offset from the map), with a
    /// plan and a status that reaches the goal at `t_reach`.
    fn synthetic(world0: Pose2, path: &[(f64, Pose2)], t_reach: f64, goal: Pose2) -> Recording {
        let to_world = compose(&world0, &inverse(&path[0].1));
        let mut rec = Recording::default();
        let chair = rec.topics.entry("truth/chair".into()).or_default();
        for (t, p) in path {
            let w = compose(&to_world, p);
            chair.push((
                *t,
                json!({"pose": [w.x_m, w.y_m, w.heading_rad], "v_mps": 0.3, "omega_radps": 0.0, "accel_w_mps2": [0.1, 0.0]}),
            ));
        }
        let pts: Vec<[f64; 2]> = path.iter().map(|(_, p)| [p.x_m, p.y_m]).collect();
        rec.topics.insert(
            "nav/path".into(),
            vec![(0.0, json!({"len": pts.len(), "points_m": pts}))],
        );
        let status = rec.topics.entry("nav/status".into()).or_default();
        for (t, _) in path {
            let state = if *t >= t_reach { 3 } else { 2 };
            status.push((
                *t,
                json!({"state": state, "goal": [goal.x_m, goal.y_m, goal.heading_rad], "dist_to_goal_m": 0.0}),
            ));
        }
        rec
    }

    fn straight(from: Pose2, to_x: f64, n: usize) -> Vec<(f64, Pose2)> {
        (0..=n)
            .map(|k| {
                let f = k as f64 / n as f64;
                (
                    k as f64 * 0.01,
                    Pose2::new(from.x_m + f * (to_x - from.x_m), from.y_m, 0.0),
                )
            })
            .collect()
    }

    fn open_room() -> Grid {
        let mut g = Grid::new(200, 160, 0.05, [0.0; 3], planner::Cell::Free).unwrap();
        g.add_border(2);
        g
    }

    #[test]
    fn a_clean_run_in_an_offset_world_frame_is_a_success() {
        let g = open_room();
        let start = Pose2::new(1.2, 4.0, 0.0);
        let goal = Pose2::new(8.6, 4.0, 0.0);
        let path = straight(start, 8.6, 2000);
        // The simulator's world starts the chair at its own origin, rotated: the metric maps it back.
        let rec = synthetic(Pose2::new(0.0, 0.0, 1.0), &path, 20.0, goal);
        let e = evaluate(&rec, &g, start, goal).unwrap();
        assert!(e.success, "{:?}", e.failure);
        assert_eq!(e.collisions, 0);
        assert!((e.driven_m - 7.4).abs() < 1e-6, "{}", e.driven_m);
        assert!((e.path_ratio - 1.0).abs() < 1e-9);
        assert!((e.time_to_goal_s - 20.0).abs() < 1e-9);
        assert!(e.final_xy_error_m < 1e-6 && e.arrival_xy_error_m < 1e-6);
        // A planner that claims `reached` at 15 s, 1.85 m short, fails.
        let early = synthetic(Pose2::new(0.0, 0.0, 1.0), &path, 15.0, goal);
        let e = evaluate(&early, &g, start, goal).unwrap();
        assert!(
            (e.arrival_xy_error_m - 7.4 * 0.25).abs() < 1e-6,
            "{}",
            e.arrival_xy_error_m
        );
        assert!(!e.success && e.failure.unwrap().contains("arrived 1.850 m"));
        // Closest at the start: the robot disc reaches 0.7 m behind O (x = 0.5), the wall ends at 0.1.
        assert!(
            (e.min_clearance_m - 0.4).abs() < 1e-9,
            "{}",
            e.min_clearance_m
        );
        assert!((e.max_accel_mps2 - 0.1).abs() < 1e-9);
    }

    #[test]
    fn driving_through_a_box_counts_one_collision_and_fails() {
        let mut g = open_room();
        g.fill_box_m(4.0, 3.5, 4.4, 4.5, planner::Cell::Occupied);
        let start = Pose2::new(1.2, 4.0, 0.0);
        let goal = Pose2::new(8.6, 4.0, 0.0);
        let path = straight(start, 8.6, 2000);
        let rec = synthetic(start, &path, 15.0, goal);
        let e = evaluate(&rec, &g, start, goal).unwrap();
        assert_eq!(e.collisions, 1);
        assert_eq!(e.min_clearance_m, 0.0);
        assert!(!e.success);
        assert!(e.failure.unwrap().contains("collision"));
    }

    #[test]
    fn stopping_short_or_never_reaching_is_a_failure_with_a_reason() {
        let g = open_room();
        let start = Pose2::new(1.2, 4.0, 0.0);
        let goal = Pose2::new(8.6, 4.0, 0.0);
        let path = straight(start, 8.0, 1000);
        let rec = synthetic(start, &path, f64::INFINITY, goal);
        let e = evaluate(&rec, &g, start, goal).unwrap();
        assert!(!e.success && !e.reached);
        let why = e.failure.unwrap();
        assert!(
            why.contains("never reported") && why.contains("0.600 m"),
            "{why}"
        );
        assert!(e.time_to_goal_s.is_nan());
        let empty = Recording::default();
        assert!(
            evaluate(&empty, &g, start, goal)
                .unwrap_err()
                .to_string()
                .contains("truth/chair")
        );
    }

    #[test]
    fn disc_clearance_is_exact() {
        let mut g = open_room();
        g.fill_box_m(5.0, 5.0, 5.5, 5.5, planner::Cell::Occupied);
        // Disc centre 0.5 m left of the box's left edge at x = 5.0.
        let c = disc_clearance_m(&g, [4.5, 5.25], 0.2, 1.0);
        assert!((c - 0.3).abs() < 1e-9, "{c}");
        assert_eq!(disc_clearance_m(&g, [4.85, 5.25], 0.2, 1.0), 0.0);
        assert_eq!(disc_clearance_m(&g, [2.0, 2.0], 0.2, 0.5), 0.5);
    }

    #[test]
    fn the_planner_runs_on_the_users_map_with_its_start_and_goal() {
        let args: Vec<String> = [
            "--config",
            "config/planner.toml",
            "--map",
            "config/maps/lab.yaml",
            "--random-map",
            "7",
            "--goal=1,2,3",
            "--no-goal",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let out = planner_args_on_map(
            &args,
            Path::new("/m/room.yaml"),
            &Pose2::new(1.0, 2.0, 0.5),
            &Pose2::new(6.0, 3.0, -1.0),
        );
        assert_eq!(
            out,
            [
                "--config",
                "config/planner.toml",
                "--map",
                "/m/room.yaml",
                "--odom-origin",
                "1,2,0.5",
                "--goal",
                "6,3,-1"
            ]
        );
        // A bare --random-map keeps the next flag.
        let out = planner_args_on_map(
            &["--random-map".into(), "--config".into(), "c.toml".into()],
            Path::new("m.yaml"),
            &Pose2::new(0.0, 0.0, 0.0),
            &Pose2::new(1.0, 0.0, 0.0),
        );
        assert_eq!(&out[..2], ["--config", "c.toml"]);
    }

    #[test]
    fn a_user_map_is_checked_before_any_run() {
        let dir = std::env::temp_dir().join(format!("nav-user-map-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut g = Grid::new(120, 80, 0.05, [0.0, 0.0, 0.0], planner::Cell::Free).unwrap();
        g.add_border(2);
        g.fill_box_m(2.8, 0.0, 3.2, 2.4, planner::Cell::Occupied);
        let yaml = planner::save_map(&g, &dir, "room").unwrap();
        // No scenario beside it: start and goal must be given.
        let e = user_map_hook(&yaml, None, None).err().unwrap();
        let e = e.to_string();
        assert!(e.contains("--start") && e.contains("room.toml"), "{e}");
        let e = user_map_hook(&yaml, Some("1,2"), Some("5,3,0"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--start '1,2'"), "{e}");
        let e = user_map_hook(&yaml, Some("3.0,1.0,0"), Some("5,3,0"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("at the start") && e.contains("touches"), "{e}");
        let h = user_map_hook(&yaml, Some("1.2,2.0,0"), Some("4.8,2.0,0")).unwrap();
        assert_eq!(h.metrics, "navigation_map");
        assert!(lookup(h.metrics).is_some());
        assert_eq!(h.context["start"], json!([1.2, 2.0, 0.0]));
        let planner_args = (h.rewrite_args)("planner", &["--map".into(), "x.yaml".into()]);
        assert_eq!(planner_args[1], h.context["map"].as_str().unwrap());
        assert_eq!((h.rewrite_args)("sim", &["--a".into()]), ["--a"]);
        // The wall closes the room: no path.
        let mut closed = g.clone();
        closed.fill_box_m(2.8, 0.0, 3.2, 4.0, planner::Cell::Occupied);
        let yaml2 = planner::save_map(&closed, &dir, "closed").unwrap();
        let e = user_map_hook(&yaml2, Some("1.2,2.0,0"), Some("4.8,2.0,0"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("no path"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
