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
use crate::joints::JointWrench;
use crate::{HandSample, WrenchConfig, WrenchEstimator};
use armdyn::frames::BodyPose;
use clap::Parser;
use nodekit::{NodeArgs, Ports, Throttle};
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
use serde::Serialize;
use shared_types::topics::{ARM_JOINTS, ARM_STATE, HANDLE_WRENCH, ROBOT_STATE};
use shared_types::{ArmJoints, ArmState, BallbotState, HandleWrench};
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
    /// Where the hand forces come from: `arm-state` (the forces of `robot/arm_state`) or `joints`
    /// (the joint torque sensors of `robot/arm_joints`, through the nominal arm model)
    #[arg(long, value_enum, default_value = "arm-state")]
    pub source: Source,
    /// The arm description of the nominal model (`--source joints`) [default: config/arms.toml]
    #[arg(long)]
    pub arms: Option<PathBuf>,
}

/// `--source`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    ArmState,
    Joints,
}

/// What the wrench service runs with.
#[derive(Debug, Clone, Serialize)]
pub struct WrenchSettings {
    pub section: WrenchSection,
    pub estimator: WrenchConfig,
    pub source: Source,
    /// `--source joints`: the nominal arm description, the shoulder height and gravity.
    pub arms_description: PathBuf,
    pub shoulder_height_m: f64,
    pub gravity_mps2: f64,
}

/// Where the samples come from.
enum Sensing {
    ArmState(Input<ArmState>),
    Joints {
        joints_in: Input<ArmJoints>,
        state_in: Input<BallbotState>,
        model: Box<JointWrench>,
        /// Slopes of the measured rates (None: quasi-static).
        rates: Option<Box<armdyn::MeasuredAccelerations>>,
    },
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
    sensing: Sensing,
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
        let (_, robot) = nodekit::nominal::load_robot(args.config.as_deref())?;
        let arms_description = args.arms.unwrap_or_else(|| {
            PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../config/arms.toml"
            ))
        });
        if args.source == Source::Joints {
            armdyn::load_arms_at(&arms_description, robot.shoulder_height_m)
                .map_err(runtime::Error::Setting)?;
        }
        Ok(WrenchSettings {
            section,
            estimator,
            source: args.source,
            arms_description,
            shoulder_height_m: robot.shoulder_height_m,
            gravity_mps2: robot.gravity_mps2,
        })
    }

    fn ports(s: &WrenchSettings) -> Ports {
        let p = Ports::new(s.estimator.rate_hz);
        let p = match s.source {
            Source::ArmState => p.input(&ARM_STATE),
            Source::Joints => p.input(&ARM_JOINTS).input(&ROBOT_STATE),
        };
        p.output(&HANDLE_WRENCH)
    }

    fn open(ctx: &Context, s: WrenchSettings) -> runtime::Result<Self> {
        let est = WrenchEstimator::new(s.estimator).map_err(runtime::Error::config)?;
        let delay_s = est.group_delay_s();
        let max_age = Duration::from_secs_f64(s.section.arm_state_max_age_s);
        let sensing = match s.source {
            Source::ArmState => Sensing::ArmState(ctx.trigger_input(&ARM_STATE, max_age)?),
            Source::Joints => {
                let pair = armdyn::load_arms(&s.arms_description)
                    .map_err(|e| runtime::Error::Setting(format!("arm description: {e}")))?;
                let model =
                    JointWrench::new([pair.left, pair.right], s.shoulder_height_m, s.gravity_mps2)
                        .map_err(runtime::Error::Setting)?;
                Sensing::Joints {
                    joints_in: ctx.trigger_input(&ARM_JOINTS, max_age)?,
                    state_in: ctx.input(&ROBOT_STATE, max_age)?,
                    model: Box::new(model),
                    rates: (s.section.accel_window_samples > 0).then(|| {
                        Box::new(armdyn::MeasuredAccelerations::new(
                            s.section.accel_window_samples,
                        ))
                    }),
                }
            }
        };
        let node = Self {
            est,
            delay_s,
            sensing,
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
        let l = LoopSpec::periodic(self.est.config().rate_hz);
        match &self.sensing {
            Sensing::ArmState(a) => l.trigger_on(a),
            Sensing::Joints { joints_in, .. } => l.trigger_on(joints_in),
        }
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        let Some((header, sample)) = self.sample(tick)? else {
            return Ok(());
        };
        // Each sample once: the average's delay is only (N - 1) / 2 samples if none repeats.
        let id = (header.generation, header.seq);
        if self.last == Some(id) {
            return Ok(());
        }
        self.last = Some(id);
        // The estimate describes the data (N - 1) / 2 samples before the newest sample, which is
        // itself older than this tick's stamp (lockstep: by one base tick).
        let age_s = ((tick.stamp_ns - header.stamp_ns).max(0)) as f64 * 1e-9;
        match self.est.update(&sample) {
            Ok(e) => self.out.publish(tick, message(&e, self.delay_s + age_s)),
            Err(e) => {
                self.warn.warn(|| format!("arm sample not used: {e}"));
                Ok(())
            }
        }
    }
}

impl WrenchNode {
    /// This tick's hand sample and the header of the message it came from.
    fn sample(
        &mut self,
        tick: &Tick,
    ) -> runtime::Result<Option<(shared_types::Header, HandSample)>> {
        match &mut self.sensing {
            Sensing::ArmState(arm_in) => Ok(arm_in.fresh(tick)?.map(|a| {
                let s = HandSample {
                    left_force_n: a.hand_force_body_n[0],
                    right_force_n: a.hand_force_body_n[1],
                    left_position_m: a.hand_pos_body_m[0],
                    right_position_m: a.hand_pos_body_m[1],
                };
                (a.header, s)
            })),
            Sensing::Joints {
                joints_in,
                state_in,
                model,
                rates,
            } => {
                let Some(j) = joints_in.fresh(tick)? else {
                    return Ok(None);
                };
                let Some(st) = state_in.fresh(tick)? else {
                    self.warn
                        .warn(|| "no fresh robot/state (body lean): no wrench".to_string());
                    return Ok(None);
                };
                let mut pose = BodyPose {
                    lean_rad: st.lean_rad,
                    lean_rate_radps: st.lean_rate_radps,
                    yaw_rad: st.yaw_rad,
                    yaw_rate_radps: st.yaw_rate_radps,
                    ..Default::default()
                };
                let qdd = rates.as_mut().and_then(|r| {
                    r.update_body(&mut pose, st.header.stamp_s(), st.ball_vel_mps);
                    r.update_joints(j.header.stamp_s(), &j.qd_radps)
                });
                match model.sample(&j.q_rad, &j.qd_radps, qdd.as_ref(), &j.tau_sensed_nm, &pose) {
                    Ok(s) => Ok(Some((j.header, s))),
                    Err(e) => {
                        self.warn.warn(|| format!("joint sample not used: {e}"));
                        Ok(None)
                    }
                }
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
