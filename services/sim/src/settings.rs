//! The sim's settings: the truth files (`config/truth/robot.toml`, `config/truth/chair.toml`, a
//! floor, a load, the experiment runner's plant overlay) resolved into the plant's configuration.
//! Every error names the file, the line and the key.

use crate::{
    ComOffset, InitialPose, Plant, PlantConfig, SensorNoiseConfig, TruthParams, WatchdogConfig,
};
use nodekit::{
    ConfigError, ConfigFile, check_range, invalid_in, load_optional, overlay, section_or_default,
};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Tables of the truth robot file (`config/truth/robot.toml`). The robot's nominal file
/// (`config/robot.toml`) is refused: the world is not what the robot thinks it is.
pub const ROBOT_TABLES: &[&str] = &["ballbot", "noise", "watchdog", "sim", "arms"];
/// Tables of the truth chair file (`config/truth/chair.toml`) and of a floor file
/// (`config/floors/*.toml`).
pub const CHAIR_TABLES: &[&str] = &["geometry", "friction"];
/// Tables of a load file (`config/loads/*.toml`).
pub const LOAD_TABLES: &[&str] = &["load"];
/// Tables of a plant overlay (`--plant`, written per seed by the experiment runner).
pub const PLANT_OVERLAY_TABLES: &[&str] =
    &["ballbot", "noise", "geometry", "friction", "load", "arms"];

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

/// Everything the sim service runs with, resolved from its files: the run's truth. Written into
/// the run folder (`settings/sim.json`); the metrics read the plant from there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimSettings {
    pub plant: PlantConfig,
    pub sim: SimSection,
}

fn sim_error(file: Option<&ConfigFile>, table: &str, e: &crate::SimError) -> ConfigError {
    let key = match e {
        crate::SimError::InvalidParameter { name, .. } => *name,
        _ => "",
    };
    invalid_in(file, table, key, e)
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
}

/// The files, loaded and checked for their tables.
struct Loaded {
    robot: Option<ConfigFile>,
    chair: Option<ConfigFile>,
    floor: Option<ConfigFile>,
    load: Option<ConfigFile>,
    over: Option<ConfigFile>,
}

impl Loaded {
    fn read(files: TruthFiles<'_>) -> Result<Self, ConfigError> {
        let l = Self {
            robot: load_optional(files.robot, ROBOT_TABLES)?,
            chair: load_optional(files.chair, CHAIR_TABLES)?,
            floor: load_optional(files.floor, &["friction"])?,
            load: load_optional(files.load, LOAD_TABLES)?,
            over: load_optional(files.plant, PLANT_OVERLAY_TABLES)?,
        };
        if let Some(f) = &l.robot
            && f.has_key("noise", "seed")
        {
            return Err(f.invalid("noise", "seed", "the noise seed is the run's seed (pipeline `seed`, --seed or BALLBOT_SEED), not a file value"));
        }
        if let Some(f) = &l.over
            && f.has_key("noise", "seed")
        {
            return Err(f.invalid(
                "noise",
                "seed",
                "the noise seed is the run's seed, not a file value",
            ));
        }
        Ok(l)
    }
}

/// `[sim]` of the robot file, checked.
fn sim_section(r: Option<&ConfigFile>) -> Result<SimSection, ConfigError> {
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
    ] {
        check_range(r, "sim", k, v, lo, hi)?;
    }
    if sim.latency_window == 0 {
        return Err(invalid_in(r, "sim", "latency_window", "must be >= 1"));
    }
    Ok(sim)
}

/// The chair's truth: its geometry, its load and the floor's friction (a floor file replaces the
/// chair file's `[friction]`), with the overlay's keys.
fn chair_truth(
    l: &Loaded,
    gravity_mps2: f64,
) -> Result<(wheelchair::ChairGeometry, TruthParams), ConfigError> {
    let over = l.over.as_ref();
    let geometry: wheelchair::ChairGeometry = overlay(
        section_or_default(l.chair.as_ref(), "geometry")?,
        over,
        "geometry",
    )?;
    geometry
        .validate()
        .map_err(|e| invalid_in(l.chair.as_ref(), "geometry", "", e))?;
    let (friction_f, friction): (Option<&ConfigFile>, FrictionSection) = match &l.floor {
        Some(f) => (Some(f), f.section("friction")?),
        None => (
            l.chair.as_ref(),
            section_or_default(l.chair.as_ref(), "friction")?,
        ),
    };
    let friction = overlay(friction, over, "friction")?;
    let load: LoadSection = overlay(section_or_default(l.load.as_ref(), "load")?, over, "load")?;
    let g = gravity_mps2;
    let truth = TruthParams {
        mass_kg: load.mass_kg,
        com_x_m: load.com_x_m,
        com_y_m: load.com_y_m,
        inertia_com_kgm2: load.inertia_com_kgm2,
        viscous_nspm: friction.viscous_per_weight_s_per_m * load.mass_kg * g,
        yaw_viscous_nmsprad: friction.yaw_viscous_nmsprad,
        rolling_resistance_coeff: friction.rolling_resistance_coeff,
        rolling_smoothing_mps: friction.rolling_smoothing_mps,
        breakaway_ratio: friction.breakaway_ratio,
        stribeck_speed_mps: friction.stribeck_speed_mps,
        scrub_torque_nm: friction.scrub_torque_nm,
        scrub_smoothing_radps: friction.scrub_smoothing_radps,
        gravity_mps2: g,
    };
    check_range(
        l.load.as_ref(),
        "load",
        "mass_kg",
        load.mass_kg,
        1.0,
        1000.0,
    )?;
    check_range(
        friction_f,
        "friction",
        "viscous_per_weight_s_per_m",
        friction.viscous_per_weight_s_per_m,
        0.0,
        100.0,
    )?;
    Ok((geometry, truth))
}

/// Reads the truth files into the plant's configuration; `seed` replaces the noise seed (the run's
/// seed is the only one).
pub fn load_settings(files: TruthFiles<'_>, seed: u64) -> Result<SimSettings, ConfigError> {
    let l = Loaded::read(files)?;
    let (r, over) = (l.robot.as_ref(), l.over.as_ref());
    let ballbot: crate::BallbotParams =
        overlay(section_or_default(r, "ballbot")?, over, "ballbot")?;
    ballbot
        .validate()
        .map_err(|e| sim_error(over.filter(|f| f.has_table("ballbot")).or(r), "ballbot", &e))?;
    let mut noise: SensorNoiseConfig = overlay(section_or_default(r, "noise")?, over, "noise")?;
    noise.seed = seed;
    noise
        .validate()
        .map_err(|(k, m)| invalid_in(r, "noise", k, m))?;
    let watchdog: WatchdogConfig = section_or_default(r, "watchdog")?;
    check_range(r, "watchdog", "hold_s", watchdog.hold_s, 0.0, 1.0)?;
    let sim = sim_section(r)?;
    let (geometry, chair) = chair_truth(&l, ballbot.gravity_mps2)?;
    let arms: crate::ArmPlantConfig = overlay(section_or_default(r, "arms")?, over, "arms")?;
    arms.validate()
        .map_err(|e| sim_error(over.filter(|f| f.has_table("arms")).or(r), "arms", &e))?;
    let plant = PlantConfig {
        arms,
        robot: ballbot,
        chair,
        geometry,
        initial: sim.initial.clone(),
        noise,
        watchdog,
        arm_force_limit_n: sim.arm_force_limit_n,
    };
    // The plant validates the chair model and the initial pose; name the file it came from.
    Plant::new(plant.clone()).map_err(|e| match e {
        crate::SimError::Wheelchair(_) => invalid_in(
            l.load.as_ref().or(l.floor.as_ref()).or(l.chair.as_ref()),
            "load",
            "",
            e,
        ),
        other => sim_error(r, "sim", &other),
    })?;
    Ok(SimSettings { plant, sim })
}

/// Reads what the sim wrote into a run folder (`nodekit::write_settings`).
pub fn read_settings(path: &Path) -> Result<SimSettings, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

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
        nodekit::node::write_settings(&out, &s).unwrap();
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
}
