//! The wrench estimator's configuration from the robot's nominal files: the `[wrench]` table of
//! the robot file (`config/robot.toml`) and the measured chair geometry (`[geometry]` of the
//! nominal chair file). The wrench service and the EKF (which recomputes the raw chair wrench
//! with the same geometry and force convention) both load it here.

use crate::WrenchConfig;
use nodekit::{ConfigError, check_range};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Tables of the nominal robot file (`config/robot.toml`).
pub const ROBOT_TABLES: &[&str] = nodekit::nominal::ROBOT_FILE_TABLES;

/// `[wrench]` of the robot file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WrenchSection {
    /// Older arm data is not filtered in (nothing is published).
    pub arm_state_max_age_s: f64,
    /// Moving-average window N [samples at the arm-state rate]; delay (N - 1) / 2 samples.
    pub window_samples: usize,
    /// Allowed |measured hand distance - handle spacing| before the chair frame is refused.
    pub hand_spacing_tolerance_m: f64,
    /// True if the arm sensors report the chair's reaction on the robot instead of the force
    /// the hands apply.
    pub sensed_force_on_robot: bool,
    /// `--source joints`: the accelerations the sensed torques include (the body's lean and
    /// yaw, the ball's, the joints') as the least-squares slope of this many samples of the
    /// measured rates; 0: quasi-static (the arms' links carried along by the body read as hand
    /// force).
    pub accel_window_samples: usize,
}

impl Default for WrenchSection {
    fn default() -> Self {
        let d = WrenchConfig::default();
        Self {
            arm_state_max_age_s: 0.01,
            window_samples: d.window,
            hand_spacing_tolerance_m: d.hand_spacing_tolerance_m,
            sensed_force_on_robot: d.sensed_force_on_robot,
            accel_window_samples: 25,
        }
    }
}

/// Reads `[wrench]` of the robot file and `[geometry]` of the chair file into the estimator's
/// configuration at `rate_hz` (None: built-in values).
pub fn load(
    robot: Option<&Path>,
    chair: Option<&Path>,
    rate_hz: f64,
) -> Result<(WrenchSection, WrenchConfig), ConfigError> {
    let rf = nodekit::load_optional(robot, ROBOT_TABLES)?;
    let s: WrenchSection = nodekit::section_or_default(rf.as_ref(), "wrench")?;
    for (k, v, lo, hi) in [
        ("arm_state_max_age_s", s.arm_state_max_age_s, 0.0, 10.0),
        ("window_samples", s.window_samples as f64, 1.0, 10_000.0),
        (
            "hand_spacing_tolerance_m",
            s.hand_spacing_tolerance_m,
            1e-6,
            1.0,
        ),
    ] {
        check_range(rf.as_ref(), "wrench", k, v, lo, hi)?;
    }
    if let Some(why) = armdyn::differentiate::window_samples_error(s.accel_window_samples) {
        return Err(nodekit::invalid_in(
            rf.as_ref(),
            "wrench",
            "accel_window_samples",
            why,
        ));
    }
    // The chair as measured (the nominal chair file), the same geometry the EKF and pusher use.
    let geometry = nodekit::nominal::load_chair_geometry(chair)?;
    let cfg = WrenchConfig {
        geometry,
        window: s.window_samples,
        rate_hz,
        hand_spacing_tolerance_m: s.hand_spacing_tolerance_m,
        sensed_force_on_robot: s.sensed_force_on_robot,
    };
    Ok((s, cfg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_files_give_the_documented_delay() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let (s, cfg) = load(
            Some(&root.join("config/robot.toml")),
            Some(&root.join("config/chair.toml")),
            500.0,
        )
        .unwrap();
        assert_eq!(s, WrenchSection::default());
        let est = crate::WrenchEstimator::new(cfg).unwrap();
        assert!((est.group_delay_s() - 0.049).abs() < 1e-12);
    }

    #[test]
    fn out_of_range_values_name_the_key() {
        let dir = std::env::temp_dir().join(format!("wrench-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("robot.toml");
        std::fs::write(&p, "[wrench]\nwindow_samples = 0\n").unwrap();
        let e = load(Some(&p), None, 500.0).unwrap_err().to_string();
        assert!(e.contains("robot.toml:2: wrench.window_samples"), "{e}");
        std::fs::write(&p, "[wrench]\naccel_window_samples = 2\n").unwrap();
        let e = load(Some(&p), None, 500.0).unwrap_err().to_string();
        assert!(
            e.contains("wrench.accel_window_samples") && e.contains("at least 3"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
