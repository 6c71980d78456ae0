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
use nodekit::{ConfigError, ConfigFile, NodeArgs, Ports};
use runtime::{Context, Freshness, Input, Launch, LoopSpec, Publisher, Tick};
use serde::{Deserialize, Serialize};
use shared_types::messages::{nav_state, velocity_source};
use shared_types::topics::{CHAIR_ODOMETRY, NAV_GOAL, NAV_PATH, NAV_STATUS, VELOCITY_COMMAND};
use shared_types::{
    ChairOdometry, NAV_PATH_CAPACITY, NavGoal, NavPath, NavStatus, VelocityCommand,
};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Measured speeds below this (m/s, rad/s) are odometry noise (0.01 std), not motion.
const MOVING_THRESHOLD: f64 = 0.05;
/// Default map, relative to the working directory (the orchestrator runs in the workspace root).
pub const DEFAULT_MAP: &str = "config/maps/lab.yaml";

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
    pub node: NodeArgs,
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

/// Tables of the planner's parameter file.
pub const PLANNER_TABLES: &[&str] = &["navigation", "planner_node"];

impl PlannerFile {
    /// Parses the file; errors name the file, the line and the key.
    pub fn parse(src: &str, file: &Path) -> Result<Self, ConfigError> {
        Self::from_file(&ConfigFile::parse(file, src.to_string(), PLANNER_TABLES)?)
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::from_file(&ConfigFile::load(path, PLANNER_TABLES)?)
    }

    fn from_file(f: &ConfigFile) -> Result<Self, ConfigError> {
        let out = PlannerFile {
            navigation: f.section("navigation")?,
            planner_node: f.section("planner_node")?,
        };
        if out.planner_node.odometry_max_age_ms == 0 {
            return Err(f.invalid("planner_node", "odometry_max_age_ms", "must be > 0"));
        }
        out.navigation
            .validate()
            .map_err(|e| f.invalid("navigation", "", e))?;
        Ok(out)
    }
}

/// Everything the node runs on, resolved from the arguments.
#[derive(Debug, Clone, Serialize)]
pub struct Setup {
    #[serde(skip)]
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
pub fn resolve(args: &Args, run_seed: u64) -> runtime::Result<Setup> {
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
            let grid = crate::mapio::load_map(&map).map_err(runtime::Error::config)?;
            let beside = map.with_extension("toml");
            let scenario = match &args.scenario {
                Some(p) => Some(p.as_path()),
                None => beside.is_file().then_some(beside.as_path()),
            };
            let scenario = scenario
                .map(Scenario::load)
                .transpose()
                .map_err(runtime::Error::config)?;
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

/// What the planner runs with.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerSettings {
    pub rate_hz: f64,
    /// The parameter file, with the local planner's rate set to the loop's.
    pub file: PlannerFile,
    pub setup: Setup,
}

/// The planner service.
pub struct PlannerNode {
    rate_hz: f64,
    odom_origin: Pose2,
    nav: Navigator,
    odom_in: Input<ChairOdometry>,
    goal_in: Input<NavGoal>,
    cmd_out: Publisher<VelocityCommand>,
    path_out: Publisher<NavPath>,
    status_out: Publisher<NavStatus>,
    /// What a hot-swap hands over.
    st: PlannerState,
    published_path: Option<Arc<Vec<[f64; 2]>>>,
    last_state: Option<u32>,
    last_stale_warn_ns: Option<i64>,
}

impl PlannerNode {
    /// A new message on nav/goal replaces the current goal.
    fn take_goal(&mut self, tick: &Tick) -> runtime::Result<()> {
        let st = &mut self.st;
        if let Some(g) = self.goal_in.get(tick)?.any() {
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
            Some(g) => self.nav.set_goal(pose(g)),
            None if self.nav.goal().is_some() => self.nav.clear_goal(),
            None => {}
        }
        Ok(())
    }

    /// A navigation step on fresh odometry: publishes a new path, fills the status.
    fn navigate(
        &mut self,
        tick: &Tick,
        o: &ChairOdometry,
        status: &mut NavStatus,
    ) -> runtime::Result<Twist2> {
        let p = odom_to_map(&self.odom_origin, o.pose);
        let measured = Twist2::new(o.v_mps, o.omega_radps);
        // A fresh instance without a handed-over command continues from the motion it sees
        // (a restart while driving); below the odometry's noise that motion is rest.
        let moving = |x: f64| if x.abs() > MOVING_THRESHOLD { x } else { 0.0 };
        let last = self.st.last_cmd.unwrap_or([
            moving(measured.v_mps.max(0.0)),
            moving(measured.omega_radps),
        ]);
        self.nav.set_last_command(Twist2::new(last[0], last[1]));
        let out: NavOutput = self.nav.step(p, measured);
        if self
            .published_path
            .as_ref()
            .is_none_or(|a| !Arc::ptr_eq(a, &out.path))
        {
            self.path_out.publish(tick, path_message(&out.path))?;
            self.published_path = Some(Arc::clone(&out.path));
        }
        status.state = state_code(out.state);
        status.pose = [p.x_m, p.y_m, p.heading_rad];
        status.clearance_m = finite_or(out.clearance_m, 0.0);
        status.dist_to_goal_m = if self.st.goal.is_some() {
            remaining_path_m(&out.path, [p.x_m, p.y_m]).unwrap_or(out.distance_to_goal_m)
        } else {
            0.0
        };
        status.dist_to_goal_m = finite_or(status.dist_to_goal_m, 0.0);
        if out.state == NavState::Unreachable && self.last_state != Some(status.state) {
            tracing::warn!(
                "goal ({:.2}, {:.2}, {:.2}) is unreachable: {}; bringing the chair to rest",
                status.goal[0],
                status.goal[1],
                status.goal[2],
                self.nav
                    .last_error()
                    .map(|e| e.to_string())
                    .unwrap_or_else(|| "blocked for too long".into())
            );
        }
        Ok(Twist2::new(out.cmd_v_mps, out.cmd_omega_radps))
    }

    /// Without a fresh pose: brake from the last command; `state` while a goal is set.
    fn brake(&mut self, status: &mut NavStatus, state_with_goal: u32) -> Twist2 {
        status.state = if self.st.goal.is_some() {
            state_with_goal
        } else {
            nav_state::IDLE
        };
        if let Some(l) = self.st.last_cmd {
            self.nav.set_last_command(Twist2::new(l[0], l[1]));
        }
        self.nav.brake()
    }
}

impl nodekit::Node for PlannerNode {
    const NAME: &'static str = "planner";
    type Args = Args;
    type Settings = PlannerSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<PlannerSettings> {
        let mut file = match &args.config {
            Some(p) => PlannerFile::load(p)?,
            None => PlannerFile::default(),
        };
        let setup = resolve(&args, launch.seed)?;
        let rate_hz = launch.rate_hz(args.rate_hz);
        // The window is accel / rate wide: it must be the rate the loop really runs at.
        file.navigation.local.rate_hz = rate_hz;
        Ok(PlannerSettings {
            rate_hz,
            file,
            setup,
        })
    }

    fn ports(s: &PlannerSettings) -> Ports {
        Ports::new(s.rate_hz)
            .input(&CHAIR_ODOMETRY)
            .optional_input(&NAV_GOAL)
            .output(&VELOCITY_COMMAND)
            .output_at(&NAV_PATH, 0.0)
            .output(&NAV_STATUS)
    }

    fn open(ctx: &Context, s: PlannerSettings) -> runtime::Result<Self> {
        let setup = s.setup;
        let nav = Navigator::new(&setup.grid, s.file.navigation).map_err(runtime::Error::config)?;
        tracing::info!(
            "planner up in domain '{}' ({}), {} Hz, map {} ({} x {} cells at {} m), odometry origin in the map ({:.2}, {:.2}, {:.2})",
            ctx.domain().name(),
            ctx.mode(),
            s.rate_hz,
            setup.map_label,
            setup.grid.width(),
            setup.grid.height(),
            setup.grid.resolution_m(),
            setup.odom_origin.x_m,
            setup.odom_origin.y_m,
            setup.odom_origin.heading_rad
        );
        if let (Some(st), Some(g)) = (setup.start, setup.goal) {
            // Tells the user at once whether the configured goal is reachable from the start.
            match nav.planner().plan(&st, &g) {
                Ok(p) => tracing::info!(
                    "start ({:.2}, {:.2}) -> goal ({:.2}, {:.2}): A* path {:.2} m",
                    st.x_m,
                    st.y_m,
                    g.x_m,
                    g.y_m,
                    p.astar_length_m
                ),
                Err(e) => tracing::warn!("from the scenario's start: {e}"),
            }
        }
        Ok(Self {
            rate_hz: s.rate_hz,
            odom_origin: setup.odom_origin,
            nav,
            odom_in: ctx.input(
                &CHAIR_ODOMETRY,
                Duration::from_millis(s.file.planner_node.odometry_max_age_ms),
            )?,
            // Event-like: the latest goal holds whatever its age.
            goal_in: ctx.input(&NAV_GOAL, Duration::MAX)?,
            cmd_out: ctx.publisher(&VELOCITY_COMMAND)?,
            path_out: ctx.publisher(&NAV_PATH)?,
            status_out: ctx.publisher(&NAV_STATUS)?,
            st: PlannerState {
                goal: setup.goal.map(|g| [g.x_m, g.y_m, g.heading_rad]),
                ..Default::default()
            },
            published_path: None,
            last_state: None,
            last_stale_warn_ns: None,
        })
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        Ok(LoopSpec::periodic(self.rate_hz))
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        self.take_goal(tick)?;
        let mut status = NavStatus {
            goal: self.st.goal.unwrap_or([0.0; 3]),
            ..Default::default()
        };
        let cmd = match self.odom_in.get(tick)? {
            Freshness::Fresh(o) => self.navigate(tick, &o, &mut status)?,
            Freshness::Stale { age_ns, .. } => {
                if self
                    .last_stale_warn_ns
                    .is_none_or(|t| tick.stamp_ns - t > 1_000_000_000)
                {
                    self.last_stale_warn_ns = Some(tick.stamp_ns);
                    tracing::warn!(
                        "chair/odom is stale ({:.0} ms old): braking",
                        age_ns as f64 * 1e-6
                    );
                }
                self.brake(&mut status, nav_state::BLOCKED)
            }
            Freshness::Missing => self.brake(&mut status, nav_state::PLANNING),
        };
        if self.last_state != Some(status.state) {
            tracing::info!(
                "navigation {} (pose {:.2}, {:.2}, {:.2})",
                nav_state::name(status.state),
                status.pose[0],
                status.pose[1],
                status.pose[2]
            );
            self.last_state = Some(status.state);
        }
        self.st.last_cmd = Some([cmd.v_mps, cmd.omega_radps]);
        status.cmd = [cmd.v_mps, cmd.omega_radps];
        self.cmd_out.publish(
            tick,
            VelocityCommand {
                v_mps: cmd.v_mps,
                omega_radps: cmd.omega_radps,
                source: velocity_source::PLANNER,
                ..Default::default()
            },
        )?;
        self.status_out.publish(tick, status)
    }

    fn snapshot(&self) -> Result<Vec<u8>, String> {
        runtime::context::encode_snapshot(&self.st)
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        self.st = runtime::context::decode_snapshot(snapshot)?;
        Ok(())
    }

    /// A restart keeps the goal and the last command, so the chair's motion continues from it.
    const RESUMES: bool = true;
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
        let e = resolve(&args(&["--map", "/nonexistent/m.yaml"]), 1)
            .unwrap_err()
            .to_string();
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
        let e = PlannerFile::parse("[navigation.local]\nv_max = 0.3\n", f)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("p.toml:2: navigation.local.v_max:"), "{e}");
        let e = PlannerFile::parse("[navigation.local]\naccel_v_mps2 = -1.0\n", f)
            .unwrap_err()
            .to_string();
        assert!(e.contains("accel_v_mps2"), "{e}");
        let e = PlannerFile::parse("[planner_node]\nodometry_max_age_ms = 0\n", f)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("p.toml:2: planner_node.odometry_max_age_ms: must be > 0"),
            "{e}"
        );
        // The shipped file parses.
        PlannerFile::load(&root().join("config/planner.toml")).unwrap();
    }
}
