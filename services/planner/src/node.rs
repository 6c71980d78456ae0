//! `planner` node (20 Hz): the [`Navigator`] wired to topics.
//!
//! Reads `chair/odom` (pose of O, v, omega; older than `planner_node.odometry_max_age_ms` is stale:
//! the command ramps to zero) and `nav/goal` (event-like, latest goal wins, whatever its age).
//! Publishes `cmd/velocity` (source 3, planner) every tick, `nav/path` on every replan, and
//! `nav/status` every tick.
//!
//! Frames: the planner works in the map frame. Odometry is taken to be in a frame whose origin lies at
//! `--odom-origin` in the map; by default that is the scenario's start pose, which is the convention of a
//! tracking camera (T265) whose odometry reads zero where the chair starts. The simulator's chair starts
//! at its world origin (`[sim.initial]` of config/robot.toml), so the default puts the chair on the map's
//! start pose. Commands (v, omega) are frame-free. If the odometry already is in map coordinates, pass
//! `--odom-origin 0,0,0`.
//!
//! Goals: `--goal x,y,heading`, else the scenario's goal (`--scenario`, default: the map's `.toml` beside
//! its `.yaml`), else none (Idle) until one arrives on `nav/goal` (`tap pub nav/goal ...`). A goal on the
//! topic replaces the configured one. `NavGoal::tolerance_m` is not used: the tolerances are the
//! navigator's config (`[navigation] xy_goal_tolerance_m`, `yaw_goal_tolerance_rad`).
//!
//! Hot-swap state: the goal, the id of the last goal message and the last command, so a new instance
//! continues the command stream inside the acceleration window. A restarted instance (no handover)
//! starts its window at the measured velocity.

use crate::grid::{Grid, Pose2, wrap_angle};
use crate::local::Twist2;
use crate::maps::{Scenario, random_map};
use crate::navigator::{NavConfig, NavOutput, NavState, Navigator};
use clap::Parser;
use runtime::context::RuntimeArgs;
use runtime::{Context, Freshness, LoopSpec};
use serde::{Deserialize, Serialize};
use shared_types::topics::{CHAIR_ODOMETRY, NAV_GOAL, NAV_PATH, NAV_STATUS, VELOCITY_COMMAND};
use shared_types::{NAV_PATH_CAPACITY, NavPath, NavStatus, VelocityCommand};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// `VelocityCommand::source` of the planner.
pub const SOURCE_PLANNER: u32 = 3;
/// Measured speeds below this (m/s, rad/s) are odometry noise (0.01 std), not motion.
const MOVING_THRESHOLD: f64 = 0.05;
/// Default map, relative to the working directory (the orchestrator runs in the workspace root).
pub const DEFAULT_MAP: &str = "config/maps/lab.yaml";

/// Values of `NavStatus::state`.
pub mod nav_state {
    pub const IDLE: u32 = 0;
    /// A goal is set but no odometry has arrived yet.
    pub const PLANNING: u32 = 1;
    pub const DRIVING: u32 = 2;
    pub const REACHED: u32 = 3;
    pub const UNREACHABLE: u32 = 4;
    /// No admissible motion, or the odometry is stale: braking.
    pub const BLOCKED: u32 = 5;

    pub fn name(state: u32) -> &'static str {
        match state {
            IDLE => "idle",
            PLANNING => "planning",
            DRIVING => "driving",
            REACHED => "reached",
            UNREACHABLE => "unreachable",
            BLOCKED => "blocked",
            _ => "unknown",
        }
    }
}

/// `x,y,heading` in m, m, rad.
fn parse_pose(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!(
            "'{s}': expected x,y,heading (m, m, rad), e.g. 8.6,4.0,0"
        ));
    }
    let mut out = [0.0; 3];
    for (o, (p, what)) in out.iter_mut().zip(parts.iter().zip(["x", "y", "heading"])) {
        *o = p
            .parse::<f64>()
            .map_err(|_| format!("'{s}': {what} '{p}' is not a number"))?;
        if !o.is_finite() {
            return Err(format!("'{s}': {what} must be finite"));
        }
    }
    Ok(out)
}

#[derive(Parser, Debug, Clone)]
#[command(
    name = "planner",
    about = "Navigation on a known map: global A* + dynamic-window local planner (20 Hz)"
)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Map: ROS map_server YAML beside its PGM [default: config/maps/lab.yaml]
    #[arg(long, conflicts_with = "random_map")]
    pub map: Option<PathBuf>,
    /// Scenario TOML (start and goal poses of O) [default: the map's .toml, if present]
    #[arg(long, conflicts_with = "random_map")]
    pub scenario: Option<PathBuf>,
    /// Seeded random map with its own start and goal (navigate-random); without a value, the run's
    /// seed (BALLBOT_SEED)
    #[arg(long, num_args = 0..=1, value_name = "SEED")]
    pub random_map: Option<Option<u64>>,
    /// Goal x,y,heading [m, m, rad] in the map frame (replaces the scenario's)
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    pub goal: Option<[f64; 3]>,
    /// Start without a goal and wait for one on nav/goal
    #[arg(long, conflicts_with = "goal")]
    pub no_goal: bool,
    /// Map pose of the odometry frame's origin, x,y,heading [default: the scenario's start]
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    pub odom_origin: Option<[f64; 3]>,
    /// Parameter file: tables [navigation] (with .footprint, .global, .local) and [planner_node]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Loop rate [Hz] (the orchestrator's rate_hz wins)
    #[arg(long, default_value_t = 20.0)]
    pub rate_hz: f64,
}

/// `[planner_node]`: settings of the node around the navigator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NodeConfig {
    /// Odometry older than this is stale: no pose, the command ramps to zero.
    pub odometry_max_age_ms: u64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        // Odometry comes at 100 Hz; three 20 Hz periods of silence mean the pose is gone.
        Self {
            odometry_max_age_ms: 150,
        }
    }
}

/// The parameter file.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerFile {
    pub navigation: NavConfig,
    pub planner_node: NodeConfig,
}

impl PlannerFile {
    /// Parses the file; errors name the file and the line.
    pub fn parse(src: &str, file: &Path) -> Result<Self, String> {
        let f: PlannerFile = toml::from_str(src).map_err(|e| {
            match e
                .span()
                .map(|s| src[..s.start.min(src.len())].matches('\n').count() + 1)
            {
                Some(line) => format!("{}:{line}: {}", file.display(), e.message()),
                None => format!("{}: {}", file.display(), e.message()),
            }
        })?;
        if f.planner_node.odometry_max_age_ms == 0 {
            return Err(format!(
                "{}: planner_node.odometry_max_age_ms must be > 0",
                file.display()
            ));
        }
        f.navigation
            .validate()
            .map_err(|e| format!("{}: [navigation]: {e}", file.display()))?;
        Ok(f)
    }

    pub fn load(path: &Path) -> Result<Self, String> {
        let src = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        Self::parse(&src, path)
    }
}

/// Everything the node runs on, resolved from the arguments.
#[derive(Debug, Clone)]
pub struct Setup {
    pub grid: Grid,
    /// Human-readable origin of the map (file or random seed).
    pub map_label: String,
    pub start: Option<Pose2>,
    pub goal: Option<Pose2>,
    /// Map pose of the odometry frame's origin.
    pub odom_origin: Pose2,
}

fn pose(p: [f64; 3]) -> Pose2 {
    Pose2::new(p[0], p[1], p[2])
}

/// Resolves map, scenario, goal and odometry origin. `run_seed` is used by `--random-map` alone.
pub fn resolve(args: &Args, run_seed: u64) -> Result<Setup, String> {
    let (grid, map_label, scenario) = match args.random_map {
        Some(seed) => {
            let seed = seed.unwrap_or(run_seed);
            let (g, s, gl) = random_map(seed);
            (
                g,
                format!("random map, seed {seed}"),
                Some(Scenario {
                    start: [s.x_m, s.y_m, s.heading_rad],
                    goal: [gl.x_m, gl.y_m, gl.heading_rad],
                }),
            )
        }
        None => {
            let map = args
                .map
                .clone()
                .unwrap_or_else(|| PathBuf::from(DEFAULT_MAP));
            let grid = crate::mapio::load_map(&map).map_err(|e| e.to_string())?;
            let scenario = match &args.scenario {
                Some(p) => Some(Scenario::load(p).map_err(|e| e.to_string())?),
                None => {
                    let beside = map.with_extension("toml");
                    if beside.is_file() {
                        Some(Scenario::load(&beside).map_err(|e| e.to_string())?)
                    } else {
                        None
                    }
                }
            };
            (grid, map.display().to_string(), scenario)
        }
    };
    let start = scenario.map(|s| s.start_pose());
    let goal = if args.no_goal {
        None
    } else {
        args.goal.map(pose).or(scenario.map(|s| s.goal_pose()))
    };
    let odom_origin = args
        .odom_origin
        .map(pose)
        .or(start)
        .unwrap_or(Pose2::new(0.0, 0.0, 0.0));
    Ok(Setup {
        grid,
        map_label,
        start,
        goal,
        odom_origin,
    })
}

/// Odometry pose (in the odometry frame) to the map frame.
pub fn odom_to_map(origin: &Pose2, odom: [f64; 3]) -> Pose2 {
    let [x, y] = origin.transform(odom[0], odom[1]);
    Pose2::new(x, y, wrap_angle(origin.heading_rad + odom[2]))
}

/// A path in at most [`NAV_PATH_CAPACITY`] points: every k-th point, always with the last one.
pub fn path_message(points: &[[f64; 2]]) -> NavPath {
    let mut msg = NavPath::default();
    let n = points.len();
    if n == 0 {
        return msg;
    }
    let step = n.div_ceil(NAV_PATH_CAPACITY - 1).max(1);
    let mut k = 0;
    for p in points.iter().step_by(step) {
        msg.points_m[k] = *p;
        k += 1;
    }
    if !(n - 1).is_multiple_of(step) {
        msg.points_m[k] = points[n - 1];
        k += 1;
    }
    msg.len = k as u32;
    msg
}

/// Remaining length along `points` from the point nearest to `p` (m).
pub fn remaining_path_m(points: &[[f64; 2]], p: [f64; 2]) -> Option<f64> {
    let d = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let (i, _) = points
        .iter()
        .enumerate()
        .map(|(i, q)| (i, d(*q, p)))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let along: f64 = points[i..].windows(2).map(|w| d(w[0], w[1])).sum();
    Some(along + d(points[i], p))
}

pub fn state_code(s: NavState) -> u32 {
    match s {
        NavState::Idle => nav_state::IDLE,
        NavState::Driving => nav_state::DRIVING,
        NavState::Reached => nav_state::REACHED,
        NavState::Unreachable => nav_state::UNREACHABLE,
        NavState::Blocked => nav_state::BLOCKED,
    }
}

/// What a hot-swap hands over.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct PlannerState {
    /// Current goal [x, y, heading] in the map frame.
    pub goal: Option<[f64; 3]>,
    /// (generation, seq, stamp) of the last goal message applied, so it is applied once.
    pub goal_msg: Option<(u32, u64, i64)>,
    /// Last published command [v, omega].
    pub last_cmd: Option<[f64; 2]>,
}

fn finite_or(v: f64, fallback: f64) -> f64 {
    if v.is_finite() { v } else { fallback }
}

pub fn main() -> std::process::ExitCode {
    let args = Args::parse();
    runtime::logging::init("planner");
    match run(args) {
        Ok(o) => {
            tracing::info!("planner stopped: {o:?}");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("planner failed: {e}");
            eprintln!("planner: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> runtime::Result<runtime::RunOutcome> {
    let file = match &args.config {
        Some(p) => PlannerFile::load(p).map_err(runtime::Error::Config)?,
        None => PlannerFile::default(),
    };
    let ctx = Context::new("planner", &args.rt)?;
    let setup = resolve(&args, ctx.seed()).map_err(runtime::Error::Config)?;
    let rate_hz = ctx.rate_hz(args.rate_hz)?;
    let mut cfg = file.navigation;
    // The window is accel / rate wide: it must be the rate the loop really runs at.
    cfg.local.rate_hz = rate_hz;
    let mut nav = Navigator::new(&setup.grid, cfg)
        .map_err(|e| runtime::Error::Config(format!("planner config: {e}")))?;

    tracing::info!(
        "planner up in domain '{}' ({}), {rate_hz} Hz, map {} ({} x {} cells at {} m), odometry origin in the map ({:.2}, {:.2}, {:.2})",
        ctx.domain().name(),
        ctx.mode(),
        setup.map_label,
        setup.grid.width(),
        setup.grid.height(),
        setup.grid.resolution_m(),
        setup.odom_origin.x_m,
        setup.odom_origin.y_m,
        setup.odom_origin.heading_rad
    );
    if let (Some(s), Some(g)) = (setup.start, setup.goal) {
        // Tells the user at once whether the configured goal is reachable from the start.
        match nav.planner().plan(&s, &g) {
            Ok(p) => tracing::info!(
                "start ({:.2}, {:.2}) -> goal ({:.2}, {:.2}): A* path {:.2} m",
                s.x_m,
                s.y_m,
                g.x_m,
                g.y_m,
                p.astar_length_m
            ),
            Err(e) => tracing::warn!("from the scenario's start: {e}"),
        }
    }

    let mut odom_in = ctx.input(
        &CHAIR_ODOMETRY,
        Duration::from_millis(file.planner_node.odometry_max_age_ms),
    )?;
    // Event-like: the latest goal holds whatever its age.
    let mut goal_in = ctx.input(&NAV_GOAL, Duration::MAX)?;
    let mut cmd_out = ctx.publisher(&VELOCITY_COMMAND)?;
    let mut path_out = ctx.publisher(&NAV_PATH)?;
    let mut status_out = ctx.publisher(&NAV_STATUS)?;

    let mut state = PlannerState {
        goal: setup.goal.map(|g| [g.x_m, g.y_m, g.heading_rad]),
        ..Default::default()
    };
    let mut published_path: Option<Arc<Vec<[f64; 2]>>> = None;
    let mut last_state: Option<u32> = None;
    let mut last_stale_warn_ns: Option<i64> = None;

    ctx.run_stateful(LoopSpec::periodic(rate_hz), &mut state, |st, tick| {
        // Goal: a new message on nav/goal replaces the current goal.
        if let Some(g) = goal_in.get(tick)?.any() {
            let id = (g.header.generation, g.header.seq, g.header.stamp_ns);
            if st.goal_msg != Some(id) {
                st.goal_msg = Some(id);
                // `tap pub` repeats its message: only a different pose is news.
                let changed = st.goal != Some(g.pose);
                st.goal = Some(g.pose);
                if changed {
                    tracing::info!(
                        "new goal from nav/goal: ({:.2}, {:.2}, {:.2})",
                        g.pose[0],
                        g.pose[1],
                        g.pose[2]
                    );
                }
            }
        }
        match st.goal {
            Some(g) => nav.set_goal(pose(g)),
            None if nav.goal().is_some() => nav.clear_goal(),
            None => {}
        }

        let mut status = NavStatus {
            goal: st.goal.unwrap_or([0.0; 3]),
            ..Default::default()
        };
        let odom = odom_in.get(tick)?;
        let cmd = match odom {
            Freshness::Fresh(o) => {
                let p = odom_to_map(&setup.odom_origin, o.pose);
                let measured = Twist2::new(o.v_mps, o.omega_radps);
                // A fresh instance without a handed-over command continues from the motion it sees
                // (a restart while driving); below the odometry's noise that motion is rest.
                let moving = |x: f64| if x.abs() > MOVING_THRESHOLD { x } else { 0.0 };
                let last = st.last_cmd.unwrap_or([
                    moving(measured.v_mps.max(0.0)),
                    moving(measured.omega_radps),
                ]);
                nav.set_last_command(Twist2::new(last[0], last[1]));
                let out: NavOutput = nav.step(p, measured);
                if published_path
                    .as_ref()
                    .is_none_or(|a| !Arc::ptr_eq(a, &out.path))
                {
                    path_out.publish(tick, path_message(&out.path))?;
                    published_path = Some(Arc::clone(&out.path));
                }
                status.state = state_code(out.state);
                status.pose = [p.x_m, p.y_m, p.heading_rad];
                status.clearance_m = finite_or(out.clearance_m, 0.0);
                status.dist_to_goal_m = if st.goal.is_some() {
                    remaining_path_m(&out.path, [p.x_m, p.y_m]).unwrap_or(out.distance_to_goal_m)
                } else {
                    0.0
                };
                status.dist_to_goal_m = finite_or(status.dist_to_goal_m, 0.0);
                if out.state == NavState::Unreachable && last_state != Some(status.state) {
                    tracing::warn!(
                        "goal ({:.2}, {:.2}, {:.2}) is unreachable: {}; bringing the chair to rest",
                        status.goal[0],
                        status.goal[1],
                        status.goal[2],
                        nav.last_error()
                            .map(|e| e.to_string())
                            .unwrap_or_else(|| "blocked for too long".into())
                    );
                }
                Twist2::new(out.cmd_v_mps, out.cmd_omega_radps)
            }
            Freshness::Stale { age_ns, .. } => {
                if last_stale_warn_ns.is_none_or(|t| tick.stamp_ns - t > 1_000_000_000) {
                    last_stale_warn_ns = Some(tick.stamp_ns);
                    tracing::warn!(
                        "chair/odom is stale ({:.0} ms old): braking",
                        age_ns as f64 * 1e-6
                    );
                }
                status.state = if st.goal.is_some() {
                    nav_state::BLOCKED
                } else {
                    nav_state::IDLE
                };
                if let Some(l) = st.last_cmd {
                    nav.set_last_command(Twist2::new(l[0], l[1]));
                }
                nav.brake()
            }
            Freshness::Missing => {
                status.state = if st.goal.is_some() {
                    nav_state::PLANNING
                } else {
                    nav_state::IDLE
                };
                if let Some(l) = st.last_cmd {
                    nav.set_last_command(Twist2::new(l[0], l[1]));
                }
                nav.brake()
            }
        };
        if last_state != Some(status.state) {
            tracing::info!(
                "navigation {} (pose {:.2}, {:.2}, {:.2})",
                nav_state::name(status.state),
                status.pose[0],
                status.pose[1],
                status.pose[2]
            );
            last_state = Some(status.state);
        }
        st.last_cmd = Some([cmd.v_mps, cmd.omega_radps]);
        status.cmd = [cmd.v_mps, cmd.omega_radps];
        cmd_out.publish(
            tick,
            VelocityCommand {
                v_mps: cmd.v_mps,
                omega_radps: cmd.omega_radps,
                source: SOURCE_PLANNER,
                ..Default::default()
            },
        )?;
        status_out.publish(tick, status)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(extra: &[&str]) -> Args {
        let mut v = vec!["planner"];
        v.extend_from_slice(extra);
        Args::try_parse_from(v).unwrap()
    }

    fn root() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
    }

    #[test]
    fn poses_parse_with_clear_errors() {
        assert_eq!(parse_pose("8.6, 4,-0.5").unwrap(), [8.6, 4.0, -0.5]);
        assert!(parse_pose("1,2").unwrap_err().contains("x,y,heading"));
        assert!(parse_pose("1,b,0").unwrap_err().contains("y 'b'"));
        assert!(parse_pose("1,2,inf").unwrap_err().contains("finite"));
        let a = args(&["--goal", "-1,2,0"]);
        assert_eq!(a.goal, Some([-1.0, 2.0, 0.0]));
        assert!(Args::try_parse_from(["planner", "--random-map", "--map", "x.yaml"]).is_err());
    }

    #[test]
    fn setup_from_the_lab_files_and_from_a_random_seed() {
        let map = root().join("config/maps/lab.yaml");
        let s = resolve(&args(&["--map", map.to_str().unwrap()]), 1).unwrap();
        let lab = crate::maps::lab_scenario();
        assert_eq!(s.start, Some(lab.start_pose()));
        assert_eq!(s.goal, Some(lab.goal_pose()));
        assert_eq!(s.odom_origin, lab.start_pose());
        let s = resolve(
            &args(&[
                "--map",
                map.to_str().unwrap(),
                "--goal",
                "8,2,1",
                "--odom-origin",
                "0,0,0",
            ]),
            1,
        )
        .unwrap();
        assert_eq!(s.goal, Some(Pose2::new(8.0, 2.0, 1.0)));
        assert_eq!(s.odom_origin, Pose2::new(0.0, 0.0, 0.0));
        let s = resolve(&args(&["--map", map.to_str().unwrap(), "--no-goal"]), 1).unwrap();
        assert_eq!(s.goal, None);
        // --random-map without a value takes the run's seed.
        let (g, st, gl) = random_map(5);
        let s = resolve(&args(&["--random-map"]), 5).unwrap();
        assert_eq!(
            (s.grid.cells(), s.start, s.goal),
            (g.cells(), Some(st), Some(gl))
        );
        let s = resolve(&args(&["--random-map", "5"]), 99).unwrap();
        assert_eq!(s.start, Some(st));
        let e = resolve(&args(&["--map", "/nonexistent/m.yaml"]), 1).unwrap_err();
        assert!(e.contains("/nonexistent/m.yaml"), "{e}");
    }

    #[test]
    fn odometry_origin_puts_the_odometry_zero_on_the_start() {
        let origin = Pose2::new(1.2, 4.0, 0.5);
        let p = odom_to_map(&origin, [0.0, 0.0, 0.0]);
        assert_eq!(p, origin);
        let p = odom_to_map(&origin, [1.0, 0.0, 0.1]);
        assert!((p.x_m - (1.2 + 0.5f64.cos())).abs() < 1e-12);
        assert!((p.y_m - (4.0 + 0.5f64.sin())).abs() < 1e-12);
        assert!((p.heading_rad - 0.6).abs() < 1e-12);
    }

    #[test]
    fn long_paths_are_decimated_to_the_message_capacity_keeping_the_end() {
        let pts: Vec<[f64; 2]> = (0..2000).map(|i| [i as f64 * 0.01, 0.0]).collect();
        let m = path_message(&pts);
        assert!(m.len as usize <= NAV_PATH_CAPACITY);
        assert_eq!(m.points_m[0], pts[0]);
        assert_eq!(m.points_m[m.len as usize - 1], pts[1999]);
        let short = path_message(&pts[..10]);
        assert_eq!(short.len, 10);
        assert_eq!(path_message(&[]).len, 0);
        let rem = remaining_path_m(&pts[..101], [0.5, 0.1]).unwrap();
        assert!((rem - (0.5 + 0.1)).abs() < 1e-9, "{rem}");
        assert!(remaining_path_m(&[], [0.0, 0.0]).is_none());
    }

    #[test]
    fn parameter_file_errors_name_file_and_line() {
        let f = Path::new("p.toml");
        let ok = PlannerFile::parse("[navigation.local]\nv_max_mps = 0.3\n", f).unwrap();
        assert_eq!(ok.navigation.local.v_max_mps, 0.3);
        let e = PlannerFile::parse("[navigation.local]\nv_max = 0.3\n", f).unwrap_err();
        assert!(e.starts_with("p.toml:2:"), "{e}");
        let e = PlannerFile::parse("[navigation.local]\naccel_v_mps2 = -1.0\n", f).unwrap_err();
        assert!(e.contains("accel_v_mps2"), "{e}");
        let e = PlannerFile::parse("[planner_node]\nodometry_max_age_ms = 0\n", f).unwrap_err();
        assert!(e.contains("odometry_max_age_ms"), "{e}");
        // The shipped file parses.
        PlannerFile::load(&root().join("config/planner.toml")).unwrap();
    }
}
