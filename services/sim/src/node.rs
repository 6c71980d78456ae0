//! `sim`: the plant as a service, the pipeline's clock master at the base rate (1 kHz).
//!
//! Every tick it applies the newest inputs and integrates one fixed RK4 step of [`Plant`]:
//! - `robot/ball_torque` through the motor-driver watchdog ([`crate::MotorWatchdog`]: a command is
//!   held while at most `watchdog.hold_s` (20 ms) old, then the drive applies zero), saturated at
//!   `sim.ball_torque_limit_nm`;
//! - `robot/arm_cmd` (held; zero force once older than `sim.arm_command_max_age_s`, the arm
//!   drivers' own watchdog);
//! - `sim/disturbance`, applied while fresher than `sim.disturbance_max_age_s`.
//!
//! It publishes what the robot's own sensors measure (noisy, seeded by the run's seed):
//! `robot/state` and `robot/arm_state` at `sim.state_rate_hz` (500 Hz; the arm state half a
//! period later, so the balancer and the arm services wake in different base ticks), `chair/odom` at
//! `sim.odometry_rate_hz` (a T265 on the chair), and the ground truth on `truth/robot` and
//! `truth/chair` at `sim.truth_rate_hz`, which no controller reads (tests/tests/plant.rs checks
//! the subscribers of the truth topics at run time).
//!
//! Outputs of tick k describe the plant at time k; inputs stamped k act from tick k+1 on, so the
//! lockstep pipeline has one base tick of actuation delay, like the real-time one (where the
//! torque arrives some tens of microseconds after the state and waits for the next tick).
//!
//! Sensor-to-torque latency (real time only): the wall-clock time at which each state was
//! published is kept by sequence number; `robot/ball_torque` is drained the moment it arrives
//! (a watched input) and names the state it was computed from, so the latency is the torque's
//! receive time minus the publish time of that state. p50/p99 over the last
//! `sim.latency_window` samples appear on `health/sim`; the log has them every 10 s, with the
//! whole run's p50/p99/p99.9/max from a histogram (again when the sim stops).

use crate::ballbot::rotate_z;
use crate::{
    ComOffset, ExternalBodyForce, InitialPose, Plant, PlantConfig, PlantInputs, SensorNoiseConfig,
    TorqueCommand, TruthParams, WatchdogConfig,
};
use clap::Parser;
use nalgebra::Vector2;
use nodekit::{
    ConfigError, ConfigFile, Throttle, check_range, load_optional, overlay, section_or_default,
};
use runtime::context::RuntimeArgs;
use runtime::{ClockMode, Context, LoopSpec, Tick};
use serde::{Deserialize, Serialize};
use shared_types::topics::{
    ARM_COMMAND, ARM_STATE, BALL_TORQUE, BODY_DISTURBANCE, CHAIR_ODOMETRY, CHAIR_TRUTH,
    ROBOT_STATE, ROBOT_TRUTH,
};
use shared_types::{ArmState, BallbotState, BallbotTruth, ChairOdometry, ChairTruth};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Tables of the truth robot file (`config/truth/robot.toml`). The robot's nominal file
/// (`config/robot.toml`) is refused: the world is not what the robot thinks it is.
pub const ROBOT_TABLES: &[&str] = &["ballbot", "noise", "watchdog", "sim"];
/// Tables of the truth chair file (`config/truth/chair.toml`) and of a floor file
/// (`config/floors/*.toml`).
pub const CHAIR_TABLES: &[&str] = &["geometry", "friction"];
/// Tables of a load file (`config/loads/*.toml`).
pub const LOAD_TABLES: &[&str] = &["load"];
/// Tables of a plant overlay (`--plant`, written per seed by the experiment runner).
pub const PLANT_OVERLAY_TABLES: &[&str] = &["ballbot", "noise", "geometry", "friction", "load"];

#[derive(Parser, Debug, Clone)]
#[command(
    name = "sim",
    about = "The plant: ballbot + arms + wheelchair at 1 kHz (clock master)"
)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Truth robot file: tables [ballbot], [noise], [watchdog], [sim] [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Truth chair file: tables [geometry], [friction] [default: built-in values]
    #[arg(long)]
    pub chair: Option<PathBuf>,
    /// Floor file: a [friction] table replacing the chair file's
    #[arg(long)]
    pub floor: Option<PathBuf>,
    /// Load file: table [load] (mass, CoM, inertia of chair + occupant) [default: 79.4 kg]
    #[arg(long)]
    pub load: Option<PathBuf>,
    /// Plant overlay: any of [ballbot], [noise], [geometry], [friction], [load], whose keys replace
    /// those of the files above (the experiment runner's randomized plant)
    #[arg(long)]
    pub plant: Option<PathBuf>,
    /// Write the resolved plant (every truth value the run used) to this JSON file
    #[arg(long)]
    pub settings_out: Option<PathBuf>,
}

/// `[sim]`: the service's own settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimSection {
    /// Rate of `robot/state` and `robot/arm_state` (the catalogue's 500 Hz).
    pub state_rate_hz: f64,
    /// Rate of `chair/odom` (a T265 reports at 200 Hz; the EKF runs at 100 Hz).
    pub odometry_rate_hz: f64,
    /// Rate of the truth topics.
    pub truth_rate_hz: f64,
    /// The motor driver saturates each ball torque here (model notes: 100 N m).
    pub ball_torque_limit_nm: f64,
    /// Yaw torque saturation.
    pub yaw_torque_limit_nm: f64,
    /// Per-axis saturation of the commanded arm force, {B} axes.
    pub arm_force_limit_n: [f64; 3],
    /// An arm command older than this gives zero arm force (the arm drivers' watchdog).
    pub arm_command_max_age_s: f64,
    /// A body disturbance acts while its message is at most this old.
    pub disturbance_max_age_s: f64,
    /// Sensor-to-torque latency samples behind the reported p50/p99.
    pub latency_window: usize,
    /// Real time: after publishing `robot/state`, poll for the balancer's torque this long [us]
    /// instead of waiting for its event (0: wait). Like a motor driver's servo loop, it sees the
    /// torque within a microsecond of its publication.
    pub torque_poll_us: f64,
    /// Where the robot and the chair start.
    pub initial: InitialPose,
}

impl Default for SimSection {
    fn default() -> Self {
        Self {
            state_rate_hz: 500.0,
            odometry_rate_hz: 100.0,
            truth_rate_hz: 100.0,
            ball_torque_limit_nm: 100.0,
            yaw_torque_limit_nm: 30.0,
            arm_force_limit_n: PlantConfig::default().arm_force_limit_n,
            arm_command_max_age_s: 0.05,
            disturbance_max_age_s: 0.02,
            torque_poll_us: 300.0,
            latency_window: 4096,
            initial: InitialPose::default(),
        }
    }
}

/// `[friction]` of the chair or floor file: the truth model's rolling resistance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrictionSection {
    /// Coulomb rolling resistance C_rr (force C_rr m g, smoothed sign).
    pub rolling_resistance_coeff: f64,
    /// Viscous part per unit weight: sigma_v = this * m g [s/m]. 0.05 s/m = C_rr / (0.2 m/s) with
    /// C_rr 0.01, the model notes' viscous-equivalent estimate.
    pub viscous_per_weight_s_per_m: f64,
    /// Yaw viscous friction; absent: sigma_v l_w^2 / 4 like the controllers' model.
    pub yaw_viscous_nmsprad: Option<f64>,
    pub rolling_smoothing_mps: f64,
    /// Static breakaway force over the rolling force at standstill (>= 1; 1: none).
    pub breakaway_ratio: f64,
    /// Speed over which the breakaway excess decays (Stribeck), m/s.
    pub stribeck_speed_mps: f64,
    /// Coulomb-like turning scrub torque (model notes: 1-5 N m).
    pub scrub_torque_nm: f64,
    pub scrub_smoothing_radps: f64,
}

impl Default for FrictionSection {
    fn default() -> Self {
        let t = TruthParams::loaded_chair();
        Self {
            rolling_resistance_coeff: t.rolling_resistance_coeff,
            viscous_per_weight_s_per_m: t.viscous_nspm / (t.mass_kg * t.gravity_mps2),
            yaw_viscous_nmsprad: t.yaw_viscous_nmsprad,
            rolling_smoothing_mps: t.rolling_smoothing_mps,
            breakaway_ratio: t.breakaway_ratio,
            stribeck_speed_mps: t.stribeck_speed_mps,
            scrub_torque_nm: t.scrub_torque_nm,
            scrub_smoothing_radps: t.scrub_smoothing_radps,
        }
    }
}

/// `[load]`: chair plus occupant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoadSection {
    /// Total mass of chair and occupant.
    pub mass_kg: f64,
    /// CoM in {W}, forward of the rear axle.
    pub com_x_m: f64,
    /// CoM in {W}, to the left.
    pub com_y_m: f64,
    /// Yaw inertia about the CoM.
    pub inertia_com_kgm2: f64,
}

impl Default for LoadSection {
    fn default() -> Self {
        let t = TruthParams::loaded_chair();
        Self {
            mass_kg: t.mass_kg,
            com_x_m: t.com_x_m,
            com_y_m: t.com_y_m,
            inertia_com_kgm2: t.inertia_com_kgm2,
        }
    }
}

/// Everything the sim service runs with, resolved from its files.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSettings {
    pub plant: PlantConfig,
    pub sim: SimSection,
}

fn sim_error(file: Option<&ConfigFile>, table: &str, e: &crate::SimError) -> ConfigError {
    let key = match e {
        crate::SimError::InvalidParameter { name, .. } => *name,
        _ => "",
    };
    match file {
        Some(f) => f.invalid(table, key, e),
        None => ConfigError {
            file: PathBuf::from("(built-in defaults)"),
            line: None,
            key: table.into(),
            message: e.to_string(),
        },
    }
}

/// The truth files a sim run reads (each optional).
#[derive(Debug, Clone, Copy, Default)]
pub struct TruthFiles<'a> {
    pub robot: Option<&'a Path>,
    pub chair: Option<&'a Path>,
    pub floor: Option<&'a Path>,
    pub load: Option<&'a Path>,
    /// Keys that replace those of the files (a randomized plant).
    pub plant: Option<&'a Path>,
}

impl<'a> TruthFiles<'a> {
    /// The same files with a plant overlay.
    pub fn with_plant(self, plant: &'a Path) -> Self {
        Self {
            plant: Some(plant),
            ..self
        }
    }

    /// The files named by the sim's command line.
    pub fn of(args: &'a Args) -> Self {
        Self {
            robot: args.config.as_deref(),
            chair: args.chair.as_deref(),
            floor: args.floor.as_deref(),
            load: args.load.as_deref(),
            plant: args.plant.as_deref(),
        }
    }
}

/// Reads the truth files into the plant's configuration; `seed` replaces the noise seed (the run's
/// seed is the only one).
pub fn load_settings(files: TruthFiles<'_>, seed: u64) -> Result<SimSettings, ConfigError> {
    let robot_f = load_optional(files.robot, ROBOT_TABLES)?;
    let chair_f = load_optional(files.chair, CHAIR_TABLES)?;
    let floor_f = load_optional(files.floor, &["friction"])?;
    let load_f = load_optional(files.load, LOAD_TABLES)?;
    let over = load_optional(files.plant, PLANT_OVERLAY_TABLES)?;
    let over = over.as_ref();
    if let Some(f) = &robot_f
        && f.has_key("noise", "seed")
    {
        return Err(f.invalid("noise", "seed", "the noise seed is the run's seed (pipeline `seed`, --seed or BALLBOT_SEED), not a file value"));
    }
    if let Some(f) = over
        && f.has_key("noise", "seed")
    {
        return Err(f.invalid(
            "noise",
            "seed",
            "the noise seed is the run's seed, not a file value",
        ));
    }
    let r = robot_f.as_ref();
    let ballbot: crate::BallbotParams =
        overlay(section_or_default(r, "ballbot")?, over, "ballbot")?;
    ballbot
        .validate()
        .map_err(|e| sim_error(over.filter(|f| f.has_table("ballbot")).or(r), "ballbot", &e))?;
    let mut noise: SensorNoiseConfig = overlay(section_or_default(r, "noise")?, over, "noise")?;
    noise.seed = seed;
    noise
        .validate()
        .map_err(|(k, m)| nodekit_invalid(r, "noise", k, m))?;
    let watchdog: WatchdogConfig = section_or_default(r, "watchdog")?;
    check_range(r, "watchdog", "hold_s", watchdog.hold_s, 0.0, 1.0)?;
    let sim: SimSection = section_or_default(r, "sim")?;
    for (k, v, lo, hi) in [
        ("state_rate_hz", sim.state_rate_hz, 1.0, 100_000.0),
        ("odometry_rate_hz", sim.odometry_rate_hz, 1.0, 100_000.0),
        ("truth_rate_hz", sim.truth_rate_hz, 1.0, 100_000.0),
        ("ball_torque_limit_nm", sim.ball_torque_limit_nm, 0.0, 1e4),
        ("yaw_torque_limit_nm", sim.yaw_torque_limit_nm, 0.0, 1e4),
        (
            "arm_command_max_age_s",
            sim.arm_command_max_age_s,
            0.0,
            10.0,
        ),
        (
            "disturbance_max_age_s",
            sim.disturbance_max_age_s,
            0.0,
            10.0,
        ),
        ("torque_poll_us", sim.torque_poll_us, 0.0, 900.0),
    ] {
        check_range(r, "sim", k, v, lo, hi)?;
    }
    if sim.latency_window == 0 {
        return Err(nodekit_invalid(r, "sim", "latency_window", "must be >= 1"));
    }
    let geometry: wheelchair::ChairGeometry = overlay(
        section_or_default(chair_f.as_ref(), "geometry")?,
        over,
        "geometry",
    )?;
    geometry
        .validate()
        .map_err(|e| nodekit_invalid(chair_f.as_ref(), "geometry", "", e))?;
    let (friction_f, friction): (Option<&ConfigFile>, FrictionSection) = match &floor_f {
        Some(f) => (Some(f), f.section("friction")?),
        None => (
            chair_f.as_ref(),
            section_or_default(chair_f.as_ref(), "friction")?,
        ),
    };
    let friction = overlay(friction, over, "friction")?;
    let l: LoadSection = overlay(section_or_default(load_f.as_ref(), "load")?, over, "load")?;
    let g = ballbot.gravity_mps2;
    let chair_truth = TruthParams {
        mass_kg: l.mass_kg,
        com_x_m: l.com_x_m,
        com_y_m: l.com_y_m,
        inertia_com_kgm2: l.inertia_com_kgm2,
        viscous_nspm: friction.viscous_per_weight_s_per_m * l.mass_kg * g,
        yaw_viscous_nmsprad: friction.yaw_viscous_nmsprad,
        rolling_resistance_coeff: friction.rolling_resistance_coeff,
        rolling_smoothing_mps: friction.rolling_smoothing_mps,
        breakaway_ratio: friction.breakaway_ratio,
        stribeck_speed_mps: friction.stribeck_speed_mps,
        scrub_torque_nm: friction.scrub_torque_nm,
        scrub_smoothing_radps: friction.scrub_smoothing_radps,
        gravity_mps2: g,
    };
    check_range(load_f.as_ref(), "load", "mass_kg", l.mass_kg, 1.0, 1000.0)?;
    check_range(
        friction_f,
        "friction",
        "viscous_per_weight_s_per_m",
        friction.viscous_per_weight_s_per_m,
        0.0,
        100.0,
    )?;
    let plant = PlantConfig {
        robot: ballbot,
        chair: chair_truth,
        geometry,
        initial: sim.initial.clone(),
        noise,
        watchdog,
        arm_force_limit_n: sim.arm_force_limit_n,
    };
    // The plant validates the chair model and the initial pose; name the file it came from.
    Plant::new(plant.clone()).map_err(|e| match e {
        crate::SimError::Wheelchair(_) => {
            nodekit_invalid(load_f.as_ref().or(friction_f), "load", "", e)
        }
        other => sim_error(r, "sim", &other),
    })?;
    Ok(SimSettings { plant, sim })
}

/// The resolved truth of a run as JSON (the metrics read the plant from it, never from command
/// lines).
pub fn write_settings(path: &Path, s: &SimSettings) -> std::io::Result<()> {
    let json = serde_json::json!({
        "plant": s.plant,
        "sim": s.sim,
    });
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(
        path,
        serde_json::to_string_pretty(&json).unwrap_or_default(),
    )
}

/// Reads what [`write_settings`] wrote.
pub fn read_settings(path: &Path) -> Result<SimSettings, String> {
    #[derive(Deserialize)]
    struct Stored {
        plant: PlantConfig,
        sim: SimSection,
    }
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let s: Stored = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(SimSettings {
        plant: s.plant,
        sim: s.sim,
    })
}

fn nodekit_invalid(
    file: Option<&ConfigFile>,
    table: &str,
    key: &str,
    msg: impl std::fmt::Display,
) -> ConfigError {
    match file {
        Some(f) => f.invalid(table, key, msg),
        None => ConfigError {
            file: PathBuf::from("(built-in defaults)"),
            line: None,
            key: if key.is_empty() {
                table.into()
            } else {
                format!("{table}.{key}")
            },
            message: msg.to_string(),
        },
    }
}

/// Lumped body + arms CoM offset with both hands on the handles and the body upright: the
/// geometry the lean-to-force statics is evaluated at (`robot.rs` metrics use it too).
pub fn com_offset_hands_on_handles(cfg: &PlantConfig) -> ComOffset {
    let p = &cfg.robot;
    let g = &cfg.geometry;
    let x = cfg.initial.shoulder_behind_axle_m - g.handle_offset_m;
    let z = g.handle_height_m - (p.ball_radius_m + p.shoulder_height_m);
    let hands = [
        [x, 0.5 * g.handle_spacing_m, z],
        [x, -0.5 * g.handle_spacing_m, z],
    ];
    ComOffset::from_hands(p, &hands)
}

pub fn main() -> std::process::ExitCode {
    let args = Args::parse();
    runtime::logging::init("sim");
    nodekit::exit_on(run(args), "sim")
}

/// Sliding-window percentiles of the sensor-to-torque latency.
struct LatencyStats {
    window: usize,
    samples: VecDeque<u64>,
    last_report_ns: u64,
    last_log_ns: u64,
    /// Every sample since the start: the window shows the recent state, this the run's figure.
    run: RunHistogram,
}

impl LatencyStats {
    fn new(window: usize, last_log_ns: u64) -> Self {
        Self {
            window,
            samples: VecDeque::with_capacity(window),
            last_report_ns: 0,
            last_log_ns,
            run: RunHistogram::default(),
        }
    }

    fn push(&mut self, ns: u64) {
        if self.samples.len() == self.window {
            self.samples.pop_front();
        }
        self.samples.push_back(ns);
        self.run.push(ns);
    }

    /// (p50, p99) of the window.
    fn percentiles(&self) -> (u64, u64) {
        let mut v: Vec<u64> = self.samples.iter().copied().collect();
        v.sort_unstable();
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        (at(0.5), at(0.99))
    }
}

/// Latency histogram of a whole run without storing the samples: 1 us bins below 1 ms, 10 us bins
/// below 10 ms, one bin above. Quantiles are the upper edge of their bin.
struct RunHistogram {
    bins: Vec<u64>,
    count: u64,
    max_ns: u64,
}

impl Default for RunHistogram {
    fn default() -> Self {
        Self {
            bins: vec![0; Self::BINS],
            count: 0,
            max_ns: 0,
        }
    }
}

impl RunHistogram {
    const BINS: usize = 1000 + 900 + 1;

    fn bin(ns: u64) -> usize {
        if ns < 1_000_000 {
            (ns / 1_000) as usize
        } else if ns < 10_000_000 {
            1000 + ((ns - 1_000_000) / 10_000) as usize
        } else {
            Self::BINS - 1
        }
    }

    fn upper_edge_ns(bin: usize) -> u64 {
        if bin < 1000 {
            (bin as u64 + 1) * 1_000
        } else {
            1_000_000 + (bin as u64 - 999) * 10_000
        }
    }

    fn push(&mut self, ns: u64) {
        self.bins[Self::bin(ns)] += 1;
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    /// The q-quantile (upper bin edge; the maximum in the overflow bin); None without samples.
    fn quantile_ns(&self, q: f64) -> Option<u64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((self.count as f64 * q).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (b, n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(if b == Self::BINS - 1 {
                    self.max_ns
                } else {
                    Self::upper_edge_ns(b).min(self.max_ns.max(1))
                });
            }
        }
        Some(self.max_ns)
    }

    fn summary(&self) -> String {
        let us = |q: f64| self.quantile_ns(q).map_or(0.0, |n| n as f64 * 1e-3);
        format!(
            "p50 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.1} us over {} samples",
            us(0.5),
            us(0.99),
            us(0.999),
            self.max_ns as f64 * 1e-3,
            self.count
        )
    }
}

/// Wall-clock publish times of recent states, by sequence number.
struct PublishTimes([(u64, u64); 256]);

impl PublishTimes {
    fn set(&mut self, seq: u64, wall_ns: u64) {
        self.0[(seq % 256) as usize] = (seq, wall_ns);
    }
    fn get(&self, seq: u64) -> Option<u64> {
        let (s, w) = self.0[(seq % 256) as usize];
        (s == seq && seq != 0).then_some(w)
    }
}

fn ticks_per(ctx: &Context, rate_hz: f64, what: &str) -> runtime::Result<u64> {
    let base = 1e9 / ctx.base_period_ns() as f64;
    let r = base / rate_hz;
    if (r - r.round()).abs() > 1e-6 || r.round() < 1.0 {
        return Err(runtime::Error::Config(format!(
            "sim.{what} = {rate_hz} Hz does not divide the base rate {base} Hz"
        )));
    }
    Ok(r.round() as u64)
}

fn run(args: Args) -> runtime::Result<runtime::RunOutcome> {
    let ctx = Context::new("sim", &args.rt)?;
    let settings = load_settings(TruthFiles::of(&args), ctx.seed())?;
    if let Some(p) = &args.settings_out {
        write_settings(p, &settings)
            .map_err(|e| runtime::Error::Config(format!("{}: {e}", p.display())))?;
    }
    let s = settings.sim.clone();
    let rate = ctx.rate_hz(1e9 / ctx.base_period_ns() as f64)?;
    if (rate * ctx.base_period_ns() as f64 - 1e9).abs() > 1e-3 {
        return Err(runtime::Error::Config(format!(
            "the sim integrates at the base rate {} Hz, not at {rate} Hz",
            1e9 / ctx.base_period_ns() as f64
        )));
    }
    let every_state = ticks_per(&ctx, s.state_rate_hz, "state_rate_hz")?;
    let every_odom = ticks_per(&ctx, s.odometry_rate_hz, "odometry_rate_hz")?;
    let every_truth = ticks_per(&ctx, s.truth_rate_hz, "truth_rate_hz")?;
    let mut plant =
        Plant::new(settings.plant.clone()).map_err(|e| runtime::Error::Config(e.to_string()))?;
    let cfg = settings.plant.clone();

    let mut state_out = ctx.publisher(&ROBOT_STATE)?;
    let mut arm_out = ctx.publisher(&ARM_STATE)?;
    let mut odom_out = ctx.publisher(&CHAIR_ODOMETRY)?;
    let mut robot_truth_out = ctx.publisher(&ROBOT_TRUTH)?;
    let mut chair_truth_out = ctx.publisher(&CHAIR_TRUTH)?;
    // The watchdog judges the torque's age itself (hold, then zero), so the input never drops it.
    let mut torque_in = ctx.trigger_input(&BALL_TORQUE, Duration::MAX)?;
    let mut arm_cmd_in = ctx.input(
        &ARM_COMMAND,
        Duration::from_secs_f64(s.arm_command_max_age_s),
    )?;
    let mut dist_in = ctx.input(
        &BODY_DISTURBANCE,
        Duration::from_secs_f64(s.disturbance_max_age_s),
    )?;
    let spec = LoopSpec::periodic(rate).watch(&torque_in)?;
    let torque_poll = Duration::from_secs_f64(s.torque_poll_us * 1e-6);

    let latency = ctx.latency_report();
    let realtime = ctx.mode() == ClockMode::Realtime;
    let mut stats = LatencyStats::new(s.latency_window, runtime::clock::wall_ns());
    let mut to_balancer = LatencyStats::new(s.latency_window, 0);
    let mut published = PublishTimes([(0, 0); 256]);
    let base_ns = ctx.base_period_ns();
    let dt_s = base_ns as f64 * 1e-9;
    let mut t0_ns: Option<i64> = None;
    let mut last_stamp_ns: Option<i64> = None;
    let mut warn_torque = Throttle::default();
    let mut warn_dist = Throttle::default();
    let mut warn_gap = Throttle::default();
    let mut arm_was_fresh = false;
    let mut carry = PlantInputs::default();
    tracing::info!(
        "sim up in domain '{}' ({}): load {} kg, ball torque limit {} N m, watchdog hold {} s",
        ctx.domain().name(),
        ctx.mode(),
        cfg.chair.mass_kg,
        s.ball_torque_limit_nm,
        cfg.watchdog.hold_s
    );

    let outcome = ctx.run(spec, |tick: &Tick| {
        let t0 = *t0_ns.get_or_insert(tick.stamp_ns);
        let to_plant_s = |stamp_ns: i64| (stamp_ns - t0) as f64 * 1e-9;
        // Base ticks to integrate: one per tick; real time may have skipped some (overrun).
        let steps = match last_stamp_ns {
            None => 0,
            Some(l) => ((tick.stamp_ns - l) / base_ns).max(0),
        };
        last_stamp_ns = Some(tick.stamp_ns);
        let steps = if steps > 100 {
            warn_gap.warn(|| format!("the sim fell {steps} ticks behind; integrating only 100 of them"));
            100
        } else {
            steps
        };

        // Inputs.
        let mut inputs = PlantInputs::default();
        for (t, recv_wall) in torque_in.take_all(tick)? {
            if realtime && let Some(pub_wall) = published.get(t.state_seq) {
                stats.push(recv_wall.saturating_sub(pub_wall));
                // The first leg: state published -> the balancer received it.
                to_balancer.push(t.state_recv_wall_ns.saturating_sub(pub_wall));
            }
            let lim = s.ball_torque_limit_nm;
            let ylim = s.yaw_torque_limit_nm;
            if t.torque_nm.iter().any(|v| v.abs() > lim) || t.yaw_torque_nm.abs() > ylim {
                warn_torque.warn(|| {
                    format!(
                        "ball torque command {:?} N m / yaw {} N m exceeds the drive limit {lim} / {ylim} N m: saturated",
                        t.torque_nm, t.yaw_torque_nm
                    )
                });
            }
            inputs.torque = Some(TorqueCommand {
                stamp_s: to_plant_s(t.header.stamp_ns),
                ball_torque_x_nm: t.torque_nm[0].clamp(-lim, lim),
                ball_torque_y_nm: t.torque_nm[1].clamp(-lim, lim),
                yaw_torque_nm: t.yaw_torque_nm.clamp(-ylim, ylim),
            });
        }
        match arm_cmd_in.fresh(tick)? {
            Some(c) => {
                inputs.arm_force_body_n = Some(c.force_body_n);
                arm_was_fresh = true;
            }
            None if arm_was_fresh => {
                tracing::warn!("arm command stale: the arm drivers stop applying force");
                inputs.arm_force_body_n = Some([[0.0; 3]; 2]);
                arm_was_fresh = false;
            }
            None => {}
        }
        let mut body_force = [0.0; 3];
        if let Some(d) = dist_in.fresh(tick)? {
            if (0.0..=3.0).contains(&d.height_m) {
                inputs.external_force = Some(ExternalBodyForce {
                    force_world_n: d.force_n,
                    height_above_floor_m: d.height_m,
                });
                body_force = d.force_n;
            } else {
                warn_dist.warn(|| format!("body disturbance at height {} m ignored: must be within [0, 3] m", d.height_m));
            }
        }

        // Commands that arrived on a tick without integration (the first) act from the next step.
        inputs.torque = inputs.torque.or(carry.torque);
        inputs.arm_force_body_n = inputs.arm_force_body_n.or(carry.arm_force_body_n);
        carry = if steps == 0 { inputs } else { PlantInputs::default() };
        // Physics: commands act from the first step after they arrived, held over the step.
        for i in 0..steps {
            let step_inputs = if i == 0 {
                inputs
            } else {
                PlantInputs {
                    external_force: inputs.external_force,
                    ..Default::default()
                }
            };
            plant.step(&step_inputs, dt_s).map_err(|e| runtime::Error::Step(format!("plant at t = {:.3} s: {e}", plant.time_s())))?;
        }

        let k = tick.index;
        let truth = plant.truth();
        let accel_w = truth.chair.accel_w_mps2;

        if k.is_multiple_of(every_odom)
            && let Some(o) = plant.measure_odometry()
        {
            // The camera's sample describes the chair `age` ago; its stamp says when.
            let age_ns = ((plant.time_s() - o.sample_time_s) * 1e9).round() as i64;
            odom_out.publish(
                tick,
                ChairOdometry {
                    pose: [o.pos_x_m, o.pos_y_m, o.heading_rad],
                    v_mps: o.v_mps,
                    omega_radps: o.omega_radps,
                    accel_w_mps2: o.accel_w_mps2,
                    sample_stamp_ns: tick.stamp_ns - age_ns.max(0),
                    ..Default::default()
                },
            )?;
        }
        if k.is_multiple_of(every_truth) {
            let r = &truth.robot;
            let yaw = r.yaw_rad;
            let hand_world = truth.arms.hand_force_body_n.map(|f| {
                let [x, y] = rotate_z(yaw, [f[0], f[1]]);
                [x, y, f[2]]
            });
            robot_truth_out.publish(
                tick,
                BallbotTruth {
                    lean_rad: [r.lean_x_rad, r.lean_y_rad],
                    lean_rate_radps: [r.lean_rate_x_radps, r.lean_rate_y_radps],
                    com_lean_rad: [r.com_lean_x_rad, r.com_lean_y_rad],
                    ball_pos_m: [r.ball_pos_x_m, r.ball_pos_y_m],
                    ball_vel_mps: [r.ball_vel_x_mps, r.ball_vel_y_mps],
                    yaw_rad: yaw,
                    yaw_rate_radps: r.yaw_rate_radps,
                    ball_torque_nm: [truth.applied_torque_nm[0], truth.applied_torque_nm[1]],
                    hand_force_n: hand_world,
                    body_force_n: body_force,
                    ..Default::default()
                },
            )?;
            let c = &truth.chair;
            let (sh, ch) = c.heading_rad.sin_cos();
            let to_chair = |f: &[f64; 3]| Vector2::new(ch * f[0] + sh * f[1], -sh * f[0] + ch * f[1]);
            let w = cfg.geometry.handle_forces_to_wrench(to_chair(&hand_world[0]), to_chair(&hand_world[1]));
            chair_truth_out.publish(
                tick,
                ChairTruth {
                    pose: [c.pos_x_m, c.pos_y_m, c.heading_rad],
                    v_mps: c.v_mps,
                    omega_radps: c.omega_radps,
                    accel_w_mps2: accel_w,
                    force_x_n: w.force_x_n,
                    torque_o_nm: w.torque_z_nm,
                    mass_kg: cfg.chair.mass_kg,
                    com_w_m: [cfg.chair.com_x_m, cfg.chair.com_y_m],
                    inertia_kgm2: cfg.chair.inertia_com_kgm2,
                    ..Default::default()
                },
            )?;
        }
        // The hands at half a state period from the robot state (odd ticks at 500 Hz): the arm
        // and wrench services then wake in the other millisecond than the balancer, which keeps
        // the balancer's sensor-to-torque path free of contention on a 2-core machine.
        if (k + every_state / 2).is_multiple_of(every_state) {
            let arms = plant.measure_arms();
            arm_out.publish(
                tick,
                ArmState {
                    hand_pos_body_m: arms.hand_pos_body_m,
                    hand_vel_body_mps: arms.hand_vel_body_mps,
                    hand_force_body_n: arms.hand_force_body_n,
                    // The model's grasp is rigid: the hands never let go.
                    grasping: 1,
                    ..Default::default()
                },
            )?;
        }
        // The robot state last: nothing of this tick delays the balancer's wake-up after it.
        if k.is_multiple_of(every_state) {
            let m = plant.measure_ballbot();
            let msg = BallbotState {
                lean_rad: [m.lean_x_rad, m.lean_y_rad],
                lean_rate_radps: [m.lean_rate_x_radps, m.lean_rate_y_radps],
                ball_pos_m: [m.ball_pos_x_m, m.ball_pos_y_m],
                ball_vel_mps: [m.ball_vel_x_mps, m.ball_vel_y_mps],
                yaw_rad: m.yaw_rad,
                yaw_rate_radps: m.yaw_rate_radps,
                ..Default::default()
            };
            let wall = runtime::clock::wall_ns();
            state_out.publish(tick, msg)?;
            published.set(state_out.last_seq(), wall);
            if realtime && torque_poll > Duration::ZERO {
                torque_in.spin_until_received(torque_poll)?;
            }
        }
        if realtime && !stats.samples.is_empty() {
            let now = runtime::clock::wall_ns();
            if now.saturating_sub(stats.last_report_ns) > 100_000_000 {
                stats.last_report_ns = now;
                let (p50, p99) = stats.percentiles();
                latency.set(p50, p99, stats.run.count);
                // Also in the log every 10 s, for runs without a health reader.
                if now.saturating_sub(stats.last_log_ns) >= 10_000_000_000 {
                    stats.last_log_ns = now;
                    let (b50, b99) = to_balancer.percentiles();
                    tracing::info!(
                        "sensor-to-torque latency p50 {:.1} us, p99 {:.1} us (last {} of {} samples); \
                         of it state -> balancer p50 {:.1} us, p99 {:.1} us",
                        p50 as f64 * 1e-3,
                        p99 as f64 * 1e-3,
                        stats.samples.len(),
                        stats.run.count,
                        b50 as f64 * 1e-3,
                        b99 as f64 * 1e-3
                    );
                    tracing::info!("sensor-to-torque latency, whole run: {}", stats.run.summary());
                }
            }
        }
        Ok(())
    });
    if realtime && stats.run.count > 0 {
        tracing::info!(
            "sensor-to-torque latency, whole run: {}; state -> balancer {}",
            stats.run.summary(),
            to_balancer.run.summary()
        );
    }
    outcome
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_histogram_quantiles_are_bin_edges_and_the_overflow_is_the_maximum() {
        let mut h = RunHistogram::default();
        assert_eq!(h.quantile_ns(0.99), None);
        for i in 0..990 {
            h.push(20_000 + i); // 20.0-20.99 us: bin 20, upper edge 21 us
        }
        for _ in 0..9 {
            h.push(2_345_000); // 2.345 ms: the 10 us bin up to 2.35 ms
        }
        h.push(25_000_000); // above 10 ms
        assert_eq!(h.quantile_ns(0.5), Some(21_000));
        assert_eq!(h.quantile_ns(0.99), Some(21_000));
        assert_eq!(h.quantile_ns(0.995), Some(2_350_000));
        assert_eq!(h.quantile_ns(1.0), Some(25_000_000));
        assert_eq!(h.max_ns, 25_000_000);
        assert!(h.summary().contains("p99 21 us"), "{}", h.summary());
    }

    fn ws(p: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
    }

    fn files<'a>(
        robot: Option<&'a Path>,
        chair: Option<&'a Path>,
        load: Option<&'a Path>,
    ) -> TruthFiles<'a> {
        TruthFiles {
            robot,
            chair,
            load,
            ..Default::default()
        }
    }

    #[test]
    fn shipped_truth_files_load_and_differ_from_the_nominal_robot() {
        let (robot, chair) = (ws("config/truth/robot.toml"), ws("config/truth/chair.toml"));
        let s = load_settings(
            files(
                Some(&robot),
                Some(&chair),
                Some(&ws("config/loads/loaded.toml")),
            ),
            7,
        )
        .unwrap();
        let d = PlantConfig::default();
        assert_eq!(
            s.plant.noise,
            SensorNoiseConfig {
                seed: 7,
                ..d.noise.clone()
            }
        );
        assert_eq!(s.plant.chair.mass_kg, 79.4);
        assert!(s.plant.chair.breakaway_ratio > 1.0);
        // The rule: where the robot's own model is an estimate, the truth differs from it
        // by a plausible error (5-20 %).
        let nominal = nodekit::nominal::NominalRobot::default();
        let t = &s.plant.robot;
        for (what, truth, nom) in [
            (
                "body mass",
                t.body_mass_without_arms_kg,
                nominal.body_mass_without_arms_kg,
            ),
            ("arm mass", t.arm_mass_kg, nominal.arm_mass_kg),
            ("CoM height", t.body_com_height_m, nominal.body_com_height_m),
        ] {
            let rel = (truth / nom - 1.0).abs();
            assert!(
                (0.04..=0.2).contains(&rel),
                "{what}: truth {truth} vs nominal {nom}"
            );
        }
        for (load, kg) in [("empty", 11.8), ("mid", 34.6)] {
            let p = ws(&format!("config/loads/{load}.toml"));
            let s = load_settings(files(None, None, Some(&p)), 1).unwrap();
            assert_eq!(s.plant.chair.mass_kg, kg);
        }
        let carpet = load_settings(
            TruthFiles {
                chair: Some(&chair),
                floor: Some(&ws("config/floors/carpet.toml")),
                ..Default::default()
            },
            1,
        )
        .unwrap();
        assert!(
            carpet.plant.chair.rolling_resistance_coeff > s.plant.chair.rolling_resistance_coeff
        );
        // The robot's nominal file is not a truth file.
        let e = load_settings(files(Some(&ws("config/robot.toml")), None, None), 1).unwrap_err();
        assert!(e.to_string().contains("unknown table"), "{e}");
    }

    #[test]
    fn a_plant_overlay_replaces_its_keys_and_the_settings_round_trip() {
        let dir = std::env::temp_dir().join(format!("sim-overlay-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let over = dir.join("plant.toml");
        std::fs::write(
            &over,
            "[load]\nmass_kg = 42.5\n[geometry]\nhandle_spacing_m = 0.5\n[friction]\nbreakaway_ratio = 1.8\n[ballbot]\nbody_com_height_m = 0.9\n[noise]\nodom_latency_s = 0.02\n",
        )
        .unwrap();
        let load = ws("config/loads/loaded.toml");
        let s = load_settings(
            TruthFiles {
                robot: Some(&ws("config/truth/robot.toml")),
                chair: Some(&ws("config/truth/chair.toml")),
                load: Some(&load),
                plant: Some(&over),
                ..Default::default()
            },
            3,
        )
        .unwrap();
        assert_eq!(s.plant.chair.mass_kg, 42.5);
        assert_eq!(s.plant.chair.com_x_m, 0.2, "keys the overlay lacks stay");
        assert_eq!(s.plant.geometry.handle_spacing_m, 0.5);
        assert_eq!(s.plant.chair.breakaway_ratio, 1.8);
        assert_eq!(s.plant.robot.body_com_height_m, 0.9);
        assert_eq!(s.plant.noise.odom_latency_s, 0.02);
        let out = dir.join("settings/sim.json");
        write_settings(&out, &s).unwrap();
        assert_eq!(read_settings(&out).unwrap(), s);
        std::fs::write(&over, "[load]\nmass_kgs = 1.0\n").unwrap();
        let e = load_settings(files(None, None, None).with_plant(&over), 1).unwrap_err();
        assert!(e.to_string().contains("plant.toml:2: load.mass_kgs"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_values_are_named() {
        let dir = std::env::temp_dir().join(format!("sim-node-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("robot.toml");
        std::fs::write(&p, "[ballbot]\nball_radius_m = 0.1\nball_mass_kg = -2.0\n").unwrap();
        let e = load_settings(files(Some(&p), None, None), 1)
            .unwrap_err()
            .to_string();
        assert!(e.ends_with("robot.toml:3: ballbot.ball_mass_kg: invalid parameter ball_mass_kg = -2: must be finite and > 0"), "{e}");
        std::fs::write(&p, "[noise]\nseed = 3\n").unwrap();
        let e = load_settings(files(Some(&p), None, None), 1)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(":2: noise.seed: the noise seed is the run's seed"),
            "{e}"
        );
        std::fs::write(&p, "[sim]\nstate_rate_hz = nan\n").unwrap();
        let e = load_settings(files(Some(&p), None, None), 1)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(":2: sim.state_rate_hz: NaN is out of range"),
            "{e}"
        );
        std::fs::write(&p, "[noise]\nodom_latency_s = -0.01\n").unwrap();
        let e = load_settings(files(Some(&p), None, None), 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains(":2: noise.odom_latency_s"), "{e}");
        let l = dir.join("load.toml");
        std::fs::write(&l, "[load]\nmass_kg = 50.0\ninertia_com_kgm2 = -1.0\n").unwrap();
        let e = load_settings(files(None, None, Some(&l)), 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("load.toml") && e.contains("inertia"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn latency_percentiles_over_the_window() {
        let mut s = LatencyStats::new(100, 0);
        for i in 0..1000u64 {
            s.push(i);
        }
        assert_eq!(s.samples.len(), 100);
        assert_eq!(
            s.run.count, 1000,
            "every sample is counted, not only the window"
        );
        assert_eq!(s.percentiles(), (950, 998));
        let mut p = PublishTimes([(0, 0); 256]);
        p.set(5, 123);
        p.set(261, 456);
        assert_eq!(p.get(5), None, "overwritten by seq 261");
        assert_eq!(p.get(261), Some(456));
    }
}
