//! `sysid` node (100 Hz): the online EKF of the chair's parameters as a service.
//!
//! Input Gamma: the *raw* chair wrench, so that the EKF applies one moving average to Gamma and to
//! z alike (aligned filtering, model notes section 3). The wrench service publishes only the
//! filtered wrench, so by default this node recomputes the raw chair-frame wrench from the sensed
//! arm data (`robot/arm_state`, 500 Hz) with the wrench crate's own geometry (a window of one
//! sample), and averages the samples of each 10 ms tick (a boxcar decimation whose 4 ms delay is
//! far below the EKF's own window). `--wrench-source handle-wrench` uses the wrench service's
//! filtered output instead and then filters z with a window of the same group delay.
//!
//! Odometry z: `chair/odom` (the chair's tracking camera). Its samples arrive some milliseconds
//! after they were taken; each carries the camera's own timestamp (`sample_stamp_ns`), and Gamma is
//! the average of the arm samples stamped within that sample's interval (previous sample, this
//! sample], so the two describe the same moments whatever the camera's latency and jitter. No truth
//! topic is read; the chair file is the nominal one (its measured `[geometry]`); friction is
//! estimated (the `coulomb` model), never read.
//!
//! Models (`--model`): `paper` = the paper's five parameters, viscous friction only; `coulomb` =
//! the same plus an estimated Coulomb rolling force and scrub torque (see the crate docs).

// Messages are built from their zeroed Default (header included) and filled field by field.
#![allow(clippy::field_reassign_with_default)]

use crate::{Ekf, EkfConfig};
use clap::Parser;
use nodekit::{NodeArgs, Ports, Throttle};
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
use serde::{Deserialize, Serialize};
use shared_types::topics::{ARM_STATE, CHAIR_ODOMETRY, CHAIR_PARAMS, HANDLE_WRENCH};
use shared_types::{ArmState, ChairOdometry, ChairParams, HandleWrench};
use std::path::PathBuf;
use std::time::Duration;
use wheelchair::{ChairVelocity, ChairWrench};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelArg {
    /// The paper's 5 parameters, viscous friction only.
    Paper,
    /// Plus an estimated Coulomb rolling force and scrub torque.
    Coulomb,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WrenchSource {
    /// Raw chair wrench recomputed from robot/arm_state (aligned filtering inside the EKF).
    ArmState,
    /// The wrench service's filtered chair wrench (z filtered to the same delay).
    HandleWrench,
}

#[derive(Parser, Debug)]
#[command(
    name = "sysid",
    about = "Online EKF of the wheelchair's mass, CoM, inertia and friction (100 Hz)"
)]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Parameter file with an [ekf] table (the filter's tunables) [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Robot file; its [wrench] table gives the force-sensing convention [default: built-in]
    #[arg(long)]
    pub robot: Option<PathBuf>,
    /// Chair file; only its [geometry] table is read [default: built-in values]
    #[arg(long)]
    pub chair: Option<PathBuf>,
    /// Friction model of the filter (overrides the file's ekf.estimate_coulomb)
    #[arg(long, value_enum)]
    pub model: Option<ModelArg>,
    /// Where Gamma comes from
    #[arg(long, value_enum, default_value = "arm-state")]
    pub wrench_source: WrenchSource,
    /// Loop rate [Hz] (the orchestrator's rate_hz wins)
    #[arg(long, default_value_t = 100.0)]
    pub rate_hz: f64,
    /// Inputs older than this are not used (the filter skips the tick) [ms]
    #[arg(long, default_value_t = 50)]
    pub max_age_ms: u64,
}

/// The EKF config of the file's `[ekf]` table, with `--model` applied.
pub fn load_config(
    path: Option<&std::path::Path>,
    model: Option<ModelArg>,
) -> runtime::Result<EkfConfig> {
    let file = nodekit::load_optional(path, &["ekf"])?;
    let mut cfg: EkfConfig = nodekit::section_or_default(file.as_ref(), "ekf")?;
    if let Some(m) = model {
        cfg.estimate_coulomb = m == ModelArg::Coulomb;
    }
    let cfg = cfg.resolved();
    cfg.validate().map_err(nodekit::in_file(path))?;
    Ok(cfg)
}

/// The arm sample as the wrench estimator takes it.
fn hand_sample(a: &ArmState) -> wrench::HandSample {
    wrench::HandSample {
        left_force_n: a.hand_force_body_n[0],
        right_force_n: a.hand_force_body_n[1],
        left_position_m: a.hand_pos_body_m[0],
        right_position_m: a.hand_pos_body_m[1],
    }
}

/// What a hot-swap hands over: the filter (estimate, covariance, its moving averages) and the
/// camera timestamp of the last odometry sample it used.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SysidSnapshot {
    pub ekf: Option<Ekf>,
    pub last_odom_stamp_ns: Option<i64>,
}

/// The filter's live state. `cfg` is this instance's own configuration: a successor keeps the
/// handed-over estimate under its own tunables (`swap sysid --set ...`).
pub struct SysidLive {
    pub cfg: EkfConfig,
    pub ekf: Option<Ekf>,
    pub last_odom_stamp_ns: Option<i64>,
}

impl SysidLive {
    pub fn snapshot(&self) -> Result<Vec<u8>, String> {
        runtime::context::encode_snapshot(&SysidSnapshot {
            ekf: self.ekf.clone(),
            last_odom_stamp_ns: self.last_odom_stamp_ns,
        })
    }

    pub fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        let s: SysidSnapshot = runtime::context::decode_snapshot(snapshot)?;
        let ekf = match s.ekf {
            Some(old) => {
                // The windows of a pre-filtered Gamma path follow the upstream filter, not the file.
                let cfg = if old.config().gamma_window == 1 && self.cfg.gamma_window != 1 {
                    EkfConfig {
                        gamma_window: 1,
                        measurement_window: old.config().measurement_window,
                        ..self.cfg
                    }
                } else {
                    self.cfg
                };
                Some(old.reconfigured(cfg).map_err(|e| e.to_string())?)
            }
            None => None,
        };
        self.ekf = ekf;
        self.last_odom_stamp_ns = s.last_odom_stamp_ns;
        Ok(())
    }
}

/// The sample time of an odometry message: the camera's timestamp, or the header stamp where the
/// producer gives none (older recordings).
pub fn odom_sample_stamp_ns(o: &shared_types::ChairOdometry) -> i64 {
    if o.sample_stamp_ns != 0 {
        o.sample_stamp_ns
    } else {
        o.header.stamp_ns
    }
}

/// Raw chair-wrench samples by stamp, averaged over each odometry sample's interval.
#[derive(Debug, Default)]
pub struct WrenchAligner {
    samples: std::collections::VecDeque<(i64, [f64; 2])>,
}

impl WrenchAligner {
    pub fn push(&mut self, stamp_ns: i64, force_x_n: f64, torque_o_nm: f64) {
        self.samples.push_back((stamp_ns, [force_x_n, torque_o_nm]));
        // A second of samples at most: a stalled camera must not grow the queue.
        while self.samples.len() > 1000 {
            self.samples.pop_front();
        }
    }

    /// The mean of the samples stamped in (from, to], which are then dropped with every older one;
    /// None when there is none.
    pub fn take(&mut self, from_ns: i64, to_ns: i64) -> Option<ChairWrench> {
        let mut sum = [0.0; 2];
        let mut n = 0usize;
        while let Some(&(t, w)) = self.samples.front() {
            if t > to_ns {
                break;
            }
            self.samples.pop_front();
            if t > from_ns {
                sum[0] += w[0];
                sum[1] += w[1];
                n += 1;
            }
        }
        (n > 0).then(|| ChairWrench::new(sum[0] / n as f64, sum[1] / n as f64))
    }
}

/// The time between two odometry samples from their stamps; the nominal period for the first
/// sample or an implausible gap (a restart, a paused sim), so one glitch cannot blow up a step.
pub fn sample_interval_s(last_stamp_ns: Option<i64>, stamp_ns: i64, nominal_s: f64) -> f64 {
    match last_stamp_ns {
        Some(l) if stamp_ns > l => {
            let dt = (stamp_ns - l) as f64 * 1e-9;
            if dt <= 5.0 * nominal_s { dt } else { nominal_s }
        }
        _ => nominal_s,
    }
}

/// The ChairParams message of an estimate.
pub fn message(est: &crate::Estimate) -> ChairParams {
    let mut m = ChairParams::default();
    m.phi = est.phi.0;
    for i in 0..5 {
        for j in 0..5 {
            m.phi_cov[i * 5 + j] = est.covariance[2 + i][2 + j];
        }
    }
    m.mass_kg = est.physical.mass_kg;
    m.com_w_m = [est.physical.com_x_m, est.physical.com_y_m];
    m.inertia_kgm2 = est.physical.inertia_com_kgm2;
    m.sigma_v = est.physical.sigma_v_nspm;
    m.excitation = est.gate.phi_updated.iter().filter(|u| **u).count() as f64 / 5.0;
    m.updating = est.gate.excited as u32;
    m.coulomb = est.coulomb;
    m.coulomb_std = est.coulomb_std;
    m.sigma_omega = est.sigma_omega_nmsprad;
    m
}

/// What the EKF service runs with.
#[derive(Debug, Clone, Serialize)]
pub struct SysidSettings {
    pub rate_hz: f64,
    pub max_age_ms: u64,
    pub wrench_source: WrenchSource,
    /// The filter, with the measured chair geometry.
    pub ekf: EkfConfig,
    /// The raw chair wrench's estimator (a window of one sample: every 500 Hz sample is used).
    pub raw_wrench: wrench::WrenchConfig,
}

/// Where Gamma comes from, opened.
// One value per process, built once: the size difference of the variants costs nothing.
#[allow(clippy::large_enum_variant)]
enum GammaInput {
    /// Raw samples of the arm state, averaged over each odometry sample's interval.
    Arm {
        input: Input<ArmState>,
        raw: wrench::WrenchEstimator,
        aligner: WrenchAligner,
    },
    /// The wrench service's filtered output.
    Filtered(Input<HandleWrench>),
}

/// The EKF service.
pub struct SysidNode {
    pub live: SysidLive,
    rate_hz: f64,
    odom_in: Input<ChairOdometry>,
    gamma: GammaInput,
    params_out: Publisher<ChairParams>,
    warn: Throttle,
    warn_missing: Throttle,
}

impl SysidNode {
    /// Gamma for the odometry sample over (from, to]; None pauses the filter this tick.
    fn gamma(&mut self, tick: &Tick, from: i64, to: i64) -> runtime::Result<Option<ChairWrench>> {
        let dt_s = 1.0 / self.rate_hz;
        match &mut self.gamma {
            GammaInput::Arm {
                input,
                raw,
                aligner,
            } => {
                for (a, _) in input.take_all(tick)? {
                    match raw.update(&hand_sample(&a)) {
                        Ok(e) => aligner.push(
                            a.header.stamp_ns,
                            e.chair_raw.force_x_n,
                            e.chair_raw.torque_o_nm,
                        ),
                        Err(e) => self.warn.warn(|| format!("arm sample not used: {e}")),
                    }
                }
                let g = aligner.take(from, to);
                if g.is_none() {
                    self.warn_missing.warn(|| {
                        "no arm data within the odometry sample's interval: filter paused".into()
                    });
                }
                Ok(g)
            }
            GammaInput::Filtered(input) => {
                let Some(w) = input.fresh(tick)? else {
                    self.warn_missing
                        .warn(|| "no fresh handle wrench: filter paused".into());
                    return Ok(None);
                };
                if self.live.ekf.is_none() {
                    // Gamma is already averaged with group delay D: filter z with a window of the
                    // same delay, (n - 1) / 2 dt = D.
                    let n = (2.0 * w.filter_delay_s / dt_s + 1.0).round().max(1.0) as usize;
                    let c = EkfConfig {
                        gamma_window: 1,
                        measurement_window: n,
                        ..self.live.cfg
                    };
                    tracing::info!(
                        "Gamma pre-filtered (delay {:.1} ms): z window {n} samples",
                        w.filter_delay_s * 1e3
                    );
                    self.live.ekf = Some(Ekf::new(c).map_err(runtime::Error::config)?);
                }
                Ok(Some(ChairWrench::new(
                    w.chair_force_n[0],
                    w.chair_torque_o_nm,
                )))
            }
        }
    }
}

impl nodekit::Node for SysidNode {
    const NAME: &'static str = "sysid";
    type Args = Args;
    type Settings = SysidSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<SysidSettings> {
        let mut ekf = load_config(args.config.as_deref(), args.model)?;
        let (_, mut raw_wrench) =
            wrench::config::load(args.robot.as_deref(), args.chair.as_deref(), 500.0)?;
        // Geometry from the chair file (the same the wrench service uses); no other chair table
        // is read.
        ekf.geometry = raw_wrench.geometry;
        raw_wrench.window = 1;
        Ok(SysidSettings {
            rate_hz: launch.rate_hz(args.rate_hz),
            max_age_ms: args.max_age_ms,
            wrench_source: args.wrench_source,
            ekf,
            raw_wrench,
        })
    }

    fn ports(s: &SysidSettings) -> Ports {
        let p = Ports::new(s.rate_hz).input(&CHAIR_ODOMETRY);
        match s.wrench_source {
            WrenchSource::ArmState => p.input(&ARM_STATE),
            WrenchSource::HandleWrench => p.input(&HANDLE_WRENCH),
        }
        .output(&CHAIR_PARAMS)
    }

    fn open(ctx: &Context, s: SysidSettings) -> runtime::Result<Self> {
        let max_age = Duration::from_millis(s.max_age_ms);
        let cfg = s.ekf;
        // One filter step per odometry sample: in real time a free-running 100 Hz loop beside the
        // sim's 100 Hz odometry saw some samples twice and skipped others, and that jitter in z
        // (and in the acceleration it implies) biased the mass estimate towards zero (errors in
        // variables).
        let odom_in = ctx.trigger_input(&CHAIR_ODOMETRY, max_age)?;
        let params_out = ctx.publisher(&CHAIR_PARAMS)?;
        let (gamma, ekf) = match s.wrench_source {
            WrenchSource::ArmState => {
                // Deep queue: 5 samples arrive per tick; the default depth would drop some.
                let q = ARM_STATE.spec.qos;
                let input = ctx.input_named::<ArmState>(
                    ARM_STATE.spec.name,
                    &q,
                    32.min(q.max_buffer),
                    max_age,
                )?;
                let raw =
                    wrench::WrenchEstimator::new(s.raw_wrench).map_err(runtime::Error::config)?;
                let ekf = Ekf::new(cfg).map_err(runtime::Error::config)?;
                let aligner = WrenchAligner::default();
                (
                    GammaInput::Arm {
                        input,
                        raw,
                        aligner,
                    },
                    Some(ekf),
                )
            }
            // Built at the first message: the z window follows the upstream filter's delay.
            WrenchSource::HandleWrench => (
                GammaInput::Filtered(ctx.input(&HANDLE_WRENCH, max_age)?),
                None,
            ),
        };
        tracing::info!(
            "sysid up in domain '{}' ({}), {} Hz, model {}, Gamma from {:?}",
            ctx.domain().name(),
            ctx.mode(),
            s.rate_hz,
            if cfg.estimate_coulomb {
                "coulomb"
            } else {
                "paper"
            },
            s.wrench_source
        );
        Ok(Self {
            live: SysidLive {
                cfg,
                ekf,
                last_odom_stamp_ns: None,
            },
            rate_hz: s.rate_hz,
            odom_in,
            gamma,
            params_out,
            warn: Throttle::default(),
            warn_missing: Throttle::default(),
        })
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        LoopSpec::periodic(self.rate_hz).trigger_on(&self.odom_in)
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        let dt_s = 1.0 / self.rate_hz;
        let Some(odom) = self.odom_in.fresh(tick)? else {
            self.warn_missing
                .warn(|| "no fresh chair odometry: filter paused".into());
            return Ok(());
        };
        let live = &mut self.live;
        let stamp = odom_sample_stamp_ns(&odom);
        if live.last_odom_stamp_ns.is_some_and(|l| stamp <= l) {
            // Already filtered this sample (no new camera sample since).
            return Ok(());
        }
        let step_dt_s = sample_interval_s(live.last_odom_stamp_ns, stamp, dt_s);
        let from = live
            .last_odom_stamp_ns
            .unwrap_or(stamp - (dt_s * 1e9) as i64);
        live.last_odom_stamp_ns = Some(stamp);
        let Some(gamma) = self.gamma(tick, from, stamp)? else {
            return Ok(());
        };
        let cfg = self.live.cfg;
        let Some(filter) = self.live.ekf.as_mut() else {
            return Ok(());
        };
        match filter.step(
            gamma,
            ChairVelocity::new(odom.v_mps, odom.omega_radps),
            step_dt_s,
        ) {
            Ok(est) => {
                let mut m = message(&est);
                if cfg.estimate_coulomb {
                    m.coulomb_smoothing = cfg.coulomb_smoothing;
                }
                self.params_out.publish(tick, m)
            }
            Err(e) => {
                self.warn
                    .warn(|| format!("EKF step refused, estimate unchanged: {e}"));
                Ok(())
            }
        }
    }

    fn snapshot(&self) -> Result<Vec<u8>, String> {
        self.live.snapshot()
    }

    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        self.live.restore(snapshot)
    }

    /// A restart keeps the chair the filter has learned: a fresh filter started from its prior
    /// in the middle of a push and read the acceleration as a 196 kg chair (79.4 kg) for 0.6 s.
    /// Its windows hold the predecessor's last samples, consistent pairs of input and output,
    /// which the next 20 samples replace.
    const RESUMES: bool = true;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn handover_keeps_the_estimate_under_the_successors_config() {
        let mut old = SysidLive {
            cfg: EkfConfig::default(),
            ekf: Some(Ekf::new(EkfConfig::default()).unwrap()),
            last_odom_stamp_ns: Some(1_230_000_000),
        };
        let filter = old.ekf.as_mut().unwrap();
        for k in 0..300 {
            let t = k as f64 * 0.01;
            let v = 0.2 * (1.0 - (-t).exp());
            filter
                .step(
                    ChairWrench::new(20.0 * (-t).exp() + 5.0, 0.5),
                    ChairVelocity::new(v, 0.1 * v),
                    0.01,
                )
                .unwrap();
        }
        let est = old.ekf.as_ref().unwrap().estimate();
        assert_ne!(est.phi.0, EkfConfig::default().initial_phi);
        let new_cfg = EkfConfig {
            phi_process_std: [0.5; 5],
            ..EkfConfig::default()
        };
        let mut new = SysidLive {
            cfg: new_cfg,
            ekf: Some(Ekf::new(new_cfg).unwrap()),
            last_odom_stamp_ns: None,
        };
        new.restore(&old.snapshot().unwrap()).unwrap();
        let got = new.ekf.as_ref().unwrap();
        assert_eq!(got.estimate().phi.0, est.phi.0);
        assert_eq!(got.estimate().covariance, est.covariance);
        assert_eq!(got.config(), &new_cfg);
        assert_eq!(new.last_odom_stamp_ns, Some(1_230_000_000));
        assert!(new.restore(b"not a snapshot").is_err());
        assert_eq!(new.ekf.as_ref().unwrap().estimate().phi.0, est.phi.0);
    }

    #[test]
    fn shipped_config_loads_with_its_gating_table() {
        // The shipped [ekf] / [ekf.gating] tables parse (unknown keys are rejected) and keep the
        // "pushed" threshold below the empty chair's rolling push (2.3 N), where a 2 N gate
        // selected the hold's samples by their noise.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sysid.toml");
        let cfg = load_config(Some(&path), Some(ModelArg::Coulomb)).unwrap();
        assert!(cfg.estimate_coulomb);
        assert!(cfg.gating.min_force_n < 0.5);
        assert_eq!(cfg.gamma_window, cfg.measurement_window);
    }

    #[test]
    fn the_wrench_is_averaged_over_the_odometry_samples_own_interval() {
        let mut a = WrenchAligner::default();
        // Arm samples every 2 ms, stamped 0..40 ms, force = the stamp in ms.
        for k in 0..=20 {
            a.push(k * 2_000_000, (2 * k) as f64, 0.0);
        }
        // The camera's sample of 20 ms (arriving later) covers (10, 20] ms: 12..20 ms.
        let g = a.take(10_000_000, 20_000_000).unwrap();
        assert!((g.force_x_n - 16.0).abs() < 1e-12, "{}", g.force_x_n);
        // Those and older ones are gone; the next interval starts after them.
        let g = a.take(20_000_000, 30_000_000).unwrap();
        assert!((g.force_x_n - 26.0).abs() < 1e-12);
        assert!(a.take(30_000_000, 30_000_000).is_none());
        let mut o = shared_types::ChairOdometry::default();
        o.header.stamp_ns = 50;
        assert_eq!(odom_sample_stamp_ns(&o), 50);
        o.sample_stamp_ns = 40;
        assert_eq!(odom_sample_stamp_ns(&o), 40);
    }

    #[test]
    fn sample_interval_comes_from_the_stamps_within_reason() {
        assert_eq!(sample_interval_s(None, 10_000_000, 0.01), 0.01);
        assert!((sample_interval_s(Some(0), 20_000_000, 0.01) - 0.02).abs() < 1e-12);
        assert_eq!(sample_interval_s(Some(0), 10_000_000, 0.01), 0.01);
        // A gap of a second is a restart, not a sample interval.
        assert_eq!(sample_interval_s(Some(0), 1_000_000_000, 0.01), 0.01);
        assert_eq!(sample_interval_s(Some(5), 5, 0.01), 0.01);
    }

    #[test]
    fn message_carries_the_phi_block_of_the_covariance() {
        let ekf = Ekf::new(EkfConfig::default()).unwrap();
        let m = message(&ekf.estimate());
        assert_eq!(m.phi, [60.0, 0.0, 0.0, 30.0, 0.001]);
        assert_eq!(m.phi_cov[0], 40.0 * 40.0);
        assert_eq!(m.phi_cov[24], 50.0 * 50.0);
        assert_eq!(m.phi_cov[1], 0.0);
        assert_eq!(m.updating, 0);
    }

    #[test]
    fn model_flag_overrides_the_file_and_bad_files_name_the_key() {
        let dir = std::env::temp_dir().join(format!("sysid_cfg_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("s.toml");
        std::fs::write(&p, "[ekf]\nestimate_coulomb = true\n").unwrap();
        assert!(load_config(Some(&p), None).unwrap().estimate_coulomb);
        assert!(
            !load_config(Some(&p), Some(ModelArg::Paper))
                .unwrap()
                .estimate_coulomb
        );
        std::fs::write(&p, "[ekf]\ngamma_window = 0\n").unwrap();
        assert!(
            load_config(Some(&p), None)
                .unwrap_err()
                .to_string()
                .contains("gamma_window")
        );
        std::fs::write(&p, "[ekf]\nfriction = 1\n").unwrap();
        let e = load_config(Some(&p), None).unwrap_err().to_string();
        assert!(e.contains("s.toml:2") && e.contains("friction"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
