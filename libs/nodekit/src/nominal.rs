//! The robot's nominal description: what its controllers and estimators know of themselves and of
//! the chair, one source for every service. The simulator never reads these files (it reads the
//! truth files of `config/truth/`), and no service reads a truth file: the two differ as they would
//! on a real robot (see the comments in `config/truth/robot.toml`).
//!
//! * `config/robot.toml`, table `[robot]`: the robot's nominal mass properties and geometry, read by
//!   the balancer (its CoM model) and the pusher (its lean-to-force constant and hand targets).
//!   The file's other tables are the services' own settings (`[balancer]`, `[arm]`, `[wrench]`).
//! * `config/chair.toml`, table `[geometry]`: the chair as measured on it (handle spacing, height and
//!   offset, rear-wheel track), read by the wrench estimator, the EKF and the pusher.

use crate::{ConfigError, ConfigFile, check_range};
use serde::{Deserialize, Serialize};
use std::path::Path;
use wheelchair::ChairGeometry;

/// Tables of the nominal robot file.
pub const ROBOT_FILE_TABLES: &[&str] = &["robot", "balancer", "arm", "wrench"];
/// Tables of the nominal chair file.
pub const CHAIR_FILE_TABLES: &[&str] = &["geometry"];

/// `[robot]`: the robot as its controllers know it. Defaults are the model notes' figures (the
/// paper's arm mass, the URDF's body mass and geometry, the estimated lumped CoM height).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NominalRobot {
    pub ball_radius_m: f64,
    /// Body without the arms (URDF).
    pub body_mass_without_arms_kg: f64,
    /// One arm (paper: 12.9 kg).
    pub arm_mass_kg: f64,
    /// Lumped body + arms CoM above the ball centre, arms hanging (estimate 0.80 m).
    pub body_com_height_m: f64,
    /// Shoulder centre above the ball centre.
    pub shoulder_height_m: f64,
    /// Each shoulder from the body axis.
    pub shoulder_lateral_m: f64,
    /// An arm's CoM along shoulder -> hand (estimate).
    pub arm_com_fraction: f64,
    /// An arm's CoM below its shoulder, arms hanging (estimate).
    pub arm_nominal_com_below_shoulder_m: f64,
    pub gravity_mps2: f64,
}

impl Default for NominalRobot {
    fn default() -> Self {
        Self {
            ball_radius_m: 0.1058,
            body_mass_without_arms_kg: 64.86,
            arm_mass_kg: 12.9,
            body_com_height_m: 0.80,
            shoulder_height_m: 1.224,
            shoulder_lateral_m: 0.123,
            arm_com_fraction: 0.5,
            arm_nominal_com_below_shoulder_m: 0.30,
            gravity_mps2: 9.81,
        }
    }
}

impl NominalRobot {
    /// Mass above the ball m_b: body and both arms.
    pub fn body_mass_kg(&self) -> f64 {
        self.body_mass_without_arms_kg + 2.0 * self.arm_mass_kg
    }

    /// Shoulder centre above the floor.
    pub fn shoulder_height_above_floor_m(&self) -> f64 {
        self.ball_radius_m + self.shoulder_height_m
    }
}

/// Checks `[robot]`; errors name the key.
pub fn check_robot(file: Option<&ConfigFile>, r: &NominalRobot) -> Result<(), ConfigError> {
    for (k, v, lo, hi) in [
        ("ball_radius_m", r.ball_radius_m, 0.01, 1.0),
        (
            "body_mass_without_arms_kg",
            r.body_mass_without_arms_kg,
            1.0,
            1000.0,
        ),
        ("arm_mass_kg", r.arm_mass_kg, 0.0, 100.0),
        ("body_com_height_m", r.body_com_height_m, 0.05, 3.0),
        ("shoulder_height_m", r.shoulder_height_m, 0.05, 3.0),
        ("shoulder_lateral_m", r.shoulder_lateral_m, 0.0, 1.0),
        ("arm_com_fraction", r.arm_com_fraction, 0.0, 1.0),
        (
            "arm_nominal_com_below_shoulder_m",
            r.arm_nominal_com_below_shoulder_m,
            0.0,
            2.0,
        ),
        ("gravity_mps2", r.gravity_mps2, 1.0, 20.0),
    ] {
        check_range(file, "robot", k, v, lo, hi)?;
    }
    Ok(())
}

/// Loads the nominal robot file (None: built-in defaults): the file (for the caller's own tables)
/// and its checked `[robot]` table.
pub fn load_robot(path: Option<&Path>) -> Result<(Option<ConfigFile>, NominalRobot), ConfigError> {
    let file = crate::load_optional(path, ROBOT_FILE_TABLES)?;
    let robot: NominalRobot = crate::section_or_default(file.as_ref(), "robot")?;
    check_robot(file.as_ref(), &robot)?;
    Ok((file, robot))
}

/// Loads the nominal chair geometry (None: built-in defaults).
pub fn load_chair_geometry(path: Option<&Path>) -> Result<ChairGeometry, ConfigError> {
    let file = crate::load_optional(path, CHAIR_FILE_TABLES)?;
    let g: ChairGeometry = crate::section_or_default(file.as_ref(), "geometry")?;
    g.validate()
        .map_err(|e| crate::invalid_in(file.as_ref(), "geometry", "", e))?;
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn ws(p: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
    }

    #[test]
    fn shipped_nominal_files_load_and_truth_files_are_refused() {
        let (_, r) = load_robot(Some(&ws("config/robot.toml"))).unwrap();
        assert_eq!(r, NominalRobot::default());
        let g = load_chair_geometry(Some(&ws("config/chair.toml"))).unwrap();
        assert_eq!(g, ChairGeometry::default());
        // A service given the simulator's truth file fails, naming a truth-only table.
        let e = load_robot(Some(&ws("config/truth/robot.toml"))).unwrap_err();
        assert!(e.message.contains("unknown table"), "{e}");
        let e = load_chair_geometry(Some(&ws("config/truth/chair.toml"))).unwrap_err();
        assert_eq!(e.key, "friction", "{e}");
    }

    #[test]
    fn bad_nominal_values_are_named() {
        let f = ConfigFile::parse(
            Path::new("r.toml"),
            "[robot]\narm_mass_kg = -1.0\n".into(),
            ROBOT_FILE_TABLES,
        )
        .unwrap();
        let r: NominalRobot = f.section("robot").unwrap();
        let e = check_robot(Some(&f), &r).unwrap_err();
        assert_eq!(
            e.to_string(),
            "r.toml:2: robot.arm_mass_kg: -1 is out of range [0, 100]"
        );
    }
}
