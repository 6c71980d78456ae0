//! `wrench`: the handle wrench estimate as a service (500 Hz, real time: woken by each
//! `robot/arm_state`, so every sample enters the moving average exactly once).
//!
//! Reads the sensed hand forces and positions of `robot/arm_state` ({B}), publishes
//! `chair/handle_wrench`: the moving-average filtered per-hand and total force in {B}, the
//! chair-frame wrench (F_x, F_y, tau_O about the rear-axle centre O in {W}) and the chair's yaw
//! relative to the body, both recovered from the hand positions.
//!
//! Filter delay: an N-sample moving average delays every output by (N - 1) / 2 samples; at the
//! default N = 50 and 500 Hz that is 49 ms. Each message carries in `filter_delay_s` that
//! group delay plus the age of the newest sample at the message's stamp (lockstep: the arm
//! state is published one base tick before the wrench runs, so 49 + 1 = 50 ms): the filtered
//! wrench describes the chair at `stamp - filter_delay_s`. The EKF must delay its odometry by
//! the same amount (or filter it with the same average) before pairing it with the wrench, or
//! the mass estimate is biased (model notes section 3).

use crate::{HandSample, WrenchConfig, WrenchEstimator};
use clap::Parser;
use nodekit::{ConfigError, Throttle, check_range};
use runtime::context::RuntimeArgs;
use runtime::{Context, LoopSpec};
use serde::{Deserialize, Serialize};
use shared_types::HandleWrench;
use shared_types::topics::{ARM_STATE, HANDLE_WRENCH};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Tables of the nominal robot file (`config/robot.toml`).
pub const ROBOT_TABLES: &[&str] = nodekit::nominal::ROBOT_FILE_TABLES;

#[derive(Parser, Debug)]
#[command(
    name = "wrench",
    about = "Handle wrench estimator: moving-average filtered, body and chair frames"
)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Robot file; this service reads its [wrench] table [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Nominal chair file (the chair as measured): its [geometry] table [default: built-in values]
    #[arg(long)]
    pub chair: Option<PathBuf>,
}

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
}

impl Default for WrenchSection {
    fn default() -> Self {
        let d = WrenchConfig::default();
        Self {
            arm_state_max_age_s: 0.01,
            window_samples: d.window,
            hand_spacing_tolerance_m: d.hand_spacing_tolerance_m,
            sensed_force_on_robot: d.sensed_force_on_robot,
        }
    }
}

/// Reads `[wrench]` of the robot file and `[geometry]` of the chair file into the estimator's
/// configuration at `rate_hz`.
pub fn load_config(
    robot: Option<&Path>,
    chair: Option<&Path>,
    rate_hz: f64,
) -> Result<(WrenchSection, WrenchConfig), ConfigError> {
    let rf = nodekit::load_optional(robot, ROBOT_TABLES)?;
    let s: WrenchSection = nodekit::section_or_default(rf.as_ref(), "wrench")?;
    check_range(
        rf.as_ref(),
        "wrench",
        "arm_state_max_age_s",
        s.arm_state_max_age_s,
        0.0,
        10.0,
    )?;
    check_range(
        rf.as_ref(),
        "wrench",
        "window_samples",
        s.window_samples as f64,
        1.0,
        10_000.0,
    )?;
    check_range(
        rf.as_ref(),
        "wrench",
        "hand_spacing_tolerance_m",
        s.hand_spacing_tolerance_m,
        1e-6,
        1.0,
    )?;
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

/// The message for one estimate.
pub fn message(e: &crate::WrenchEstimate, delay_s: f64) -> HandleWrench {
    HandleWrench {
        hand_force_body_n: [e.body.left_force_n, e.body.right_force_n],
        total_force_body_n: e.body.total_force_n,
        chair_force_n: [e.chair.force_x_n, e.chair.force_y_n],
        chair_torque_o_nm: e.chair.torque_o_nm,
        chair_rel_yaw_rad: e.chair_yaw_in_body_rad,
        filter_delay_s: delay_s,
        ..Default::default()
    }
}

pub fn main() -> std::process::ExitCode {
    let args = Args::parse();
    runtime::logging::init("wrench");
    nodekit::exit_on(run(args), "wrench")
}

fn run(args: Args) -> runtime::Result<runtime::RunOutcome> {
    let ctx = Context::new("wrench", &args.rt)?;
    let rate = ctx.rate_hz(500.0)?;
    let (section, cfg) = load_config(args.config.as_deref(), args.chair.as_deref(), rate)?;
    let mut est = WrenchEstimator::new(cfg).map_err(|e| runtime::Error::Config(e.to_string()))?;
    let delay_s = est.group_delay_s();
    let mut arm_in = ctx.trigger_input(
        &ARM_STATE,
        Duration::from_secs_f64(section.arm_state_max_age_s),
    )?;
    let mut out = ctx.publisher(&HANDLE_WRENCH)?;
    let spec = LoopSpec::periodic(rate).trigger_on(&arm_in)?;
    let mut last: Option<(u32, u64)> = None;
    let mut warn = Throttle::default();
    tracing::info!(
        "wrench up in domain '{}' ({}): moving average of {} samples, delay {:.1} ms",
        ctx.domain().name(),
        ctx.mode(),
        cfg.window,
        delay_s * 1e3
    );
    ctx.run(spec, |tick| {
        let Some(a) = arm_in.fresh(tick)? else {
            return Ok(());
        };
        // Each sample once: the average's delay is only (N - 1) / 2 samples if none repeats.
        let id = (a.header.generation, a.header.seq);
        if last == Some(id) {
            return Ok(());
        }
        last = Some(id);
        let sample = HandSample {
            left_force_n: a.hand_force_body_n[0],
            right_force_n: a.hand_force_body_n[1],
            left_position_m: a.hand_pos_body_m[0],
            right_position_m: a.hand_pos_body_m[1],
        };
        // The estimate describes the data (N - 1) / 2 samples before the newest sample, which is
        // itself older than this tick's stamp (lockstep: by one base tick).
        let age_s = ((tick.stamp_ns - a.header.stamp_ns).max(0)) as f64 * 1e-9;
        match est.update(&sample) {
            Ok(e) => out.publish(tick, message(&e, delay_s + age_s)),
            Err(e) => {
                warn.warn(|| format!("arm sample not used: {e}"));
                Ok(())
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_files_give_the_documented_delay() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let (s, cfg) = load_config(
            Some(&root.join("config/robot.toml")),
            Some(&root.join("config/chair.toml")),
            500.0,
        )
        .unwrap();
        assert_eq!(s, WrenchSection::default());
        let est = WrenchEstimator::new(cfg).unwrap();
        assert!((est.group_delay_s() - 0.049).abs() < 1e-12);
    }

    #[test]
    fn message_carries_both_frames() {
        let cfg = WrenchConfig {
            window: 1,
            ..Default::default()
        };
        let mut est = WrenchEstimator::new(cfg).unwrap();
        let e = est
            .update(&HandSample {
                left_force_n: [10.0, 0.0, 0.0],
                right_force_n: [10.0, 0.0, 0.0],
                left_position_m: [0.35, 0.225, -0.5],
                right_position_m: [0.35, -0.225, -0.5],
            })
            .unwrap();
        let m = message(&e, 0.049);
        assert_eq!(m.total_force_body_n, [20.0, 0.0, 0.0]);
        assert!((m.chair_force_n[0] - 20.0).abs() < 1e-12);
        assert!(m.chair_torque_o_nm.abs() < 1e-12 && m.chair_rel_yaw_rad.abs() < 1e-12);
        assert_eq!(m.filter_delay_s, 0.049);
    }
}
