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

use crate::config::WrenchSection;
use crate::{HandSample, WrenchConfig, WrenchEstimator};
use clap::Parser;
use nodekit::{NodeArgs, Ports, Throttle};
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
use serde::Serialize;
use shared_types::topics::{ARM_STATE, HANDLE_WRENCH};
use shared_types::{ArmState, HandleWrench};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "wrench",
    about = "Handle wrench estimator: moving-average filtered, body and chair frames"
)]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Robot file; this service reads its [wrench] table [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Nominal chair file (the chair as measured): its [geometry] table [default: built-in values]
    #[arg(long)]
    pub chair: Option<PathBuf>,
}

/// What the wrench service runs with.
#[derive(Debug, Clone, Serialize)]
pub struct WrenchSettings {
    pub section: WrenchSection,
    pub estimator: WrenchConfig,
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

/// The wrench service.
pub struct WrenchNode {
    est: WrenchEstimator,
    delay_s: f64,
    arm_in: Input<ArmState>,
    out: Publisher<HandleWrench>,
    /// (generation, seq) of the last arm sample filtered in.
    last: Option<(u32, u64)>,
    warn: Throttle,
}

impl nodekit::Node for WrenchNode {
    const NAME: &'static str = "wrench";
    type Args = Args;
    type Settings = WrenchSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<WrenchSettings> {
        let rate = launch.rate_hz(500.0);
        let (section, estimator) =
            crate::config::load(args.config.as_deref(), args.chair.as_deref(), rate)?;
        Ok(WrenchSettings { section, estimator })
    }

    fn ports(s: &WrenchSettings) -> Ports {
        Ports::new(s.estimator.rate_hz)
            .input(&ARM_STATE)
            .output(&HANDLE_WRENCH)
    }

    fn open(ctx: &Context, s: WrenchSettings) -> runtime::Result<Self> {
        let est = WrenchEstimator::new(s.estimator).map_err(runtime::Error::config)?;
        let delay_s = est.group_delay_s();
        let node = Self {
            est,
            delay_s,
            arm_in: ctx.trigger_input(
                &ARM_STATE,
                Duration::from_secs_f64(s.section.arm_state_max_age_s),
            )?,
            out: ctx.publisher(&HANDLE_WRENCH)?,
            last: None,
            warn: Throttle::default(),
        };
        tracing::info!(
            "wrench up in domain '{}' ({}): moving average of {} samples, delay {:.1} ms",
            ctx.domain().name(),
            ctx.mode(),
            s.estimator.window,
            delay_s * 1e3
        );
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        LoopSpec::periodic(self.est.config().rate_hz).trigger_on(&self.arm_in)
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        let Some(a) = self.arm_in.fresh(tick)? else {
            return Ok(());
        };
        // Each sample once: the average's delay is only (N - 1) / 2 samples if none repeats.
        let id = (a.header.generation, a.header.seq);
        if self.last == Some(id) {
            return Ok(());
        }
        self.last = Some(id);
        let sample = HandSample {
            left_force_n: a.hand_force_body_n[0],
            right_force_n: a.hand_force_body_n[1],
            left_position_m: a.hand_pos_body_m[0],
            right_position_m: a.hand_pos_body_m[1],
        };
        // The estimate describes the data (N - 1) / 2 samples before the newest sample, which is
        // itself older than this tick's stamp (lockstep: by one base tick).
        let age_s = ((tick.stamp_ns - a.header.stamp_ns).max(0)) as f64 * 1e-9;
        match self.est.update(&sample) {
            Ok(e) => self.out.publish(tick, message(&e, self.delay_s + age_s)),
            Err(e) => {
                self.warn.warn(|| format!("arm sample not used: {e}"));
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
