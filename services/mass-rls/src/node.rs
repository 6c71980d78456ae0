//! `mass-rls` as a service: every 10 ms it pairs the newest handle force with the odometry
//! sample taken when that force was measured (the wrench's moving average describes the chair
//! `filter_delay_s` before its stamp), updates [`MassRls`] and publishes `chair/params`.

use crate::{MassRls, RlsConfig, Sample};
use clap::Parser;
use nodekit::{NodeArgs, Ports};
use runtime::{Context, Input, Launch, LoopSpec, Publisher, Tick};
use serde::Serialize;
use shared_types::topics::{CHAIR_ODOMETRY, CHAIR_PARAMS, HANDLE_WRENCH};
use shared_types::{ChairOdometry, ChairParams, HandleWrench};
use std::collections::VecDeque;
use std::time::Duration;

/// Variance published for what this estimator does not estimate (CoM, yaw inertia): large and
/// finite (inputs refuse non-finite messages), so a consumer's fusion keeps its own prior.
pub const UNESTIMATED_VARIANCE: f64 = 1e12;
/// How much odometry is kept to pair with the delayed wrench.
const ODOM_HISTORY_NS: i64 = 1_000_000_000;

#[derive(Parser, Debug)]
#[command(
    name = "mass-rls",
    about = "Example estimator: recursive least squares of the chair's mass and rolling friction, on chair/params"
)]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// The prior mass (chair + load) [kg]
    #[arg(long, default_value_t = 60.0)]
    pub prior_mass_kg: f64,
    /// One-sigma of the prior mass [kg]
    #[arg(long, default_value_t = 30.0)]
    pub prior_mass_std_kg: f64,
    /// One-sigma of the handle force against the model [N]
    #[arg(long, default_value_t = 2.0)]
    pub force_noise_n: f64,
}

/// What the service runs with (written to the run folder).
#[derive(Debug, Clone, Serialize)]
pub struct MassRlsSettings {
    pub rate_hz: f64,
    pub rls: RlsConfig,
}

pub struct MassRlsNode {
    rate_hz: f64,
    rls: MassRls,
    wrench_in: Input<HandleWrench>,
    odom_in: Input<ChairOdometry>,
    out: Publisher<ChairParams>,
    /// (sample time, v, a, omega) of the recent odometry.
    odom: VecDeque<(i64, f64, f64, f64)>,
}

impl MassRlsNode {
    /// The odometry sample nearest to `stamp_ns`, if one is within 20 ms.
    fn odom_at(&self, stamp_ns: i64) -> Option<(f64, f64, f64)> {
        self.odom
            .iter()
            .min_by_key(|o| (o.0 - stamp_ns).abs())
            .filter(|o| (o.0 - stamp_ns).abs() <= 20_000_000)
            .map(|o| (o.1, o.2, o.3))
    }

    fn message(&self) -> ChairParams {
        let [m, sigma_v, _] = self.rls.theta();
        let var = self.rls.variance();
        let mut cov = [0.0; 25];
        let diagonal = [
            var[0],
            UNESTIMATED_VARIANCE,
            UNESTIMATED_VARIANCE,
            UNESTIMATED_VARIANCE,
            var[1],
        ];
        for (i, v) in diagonal.into_iter().enumerate() {
            cov[i * 5 + i] = v;
        }
        // F_c is estimated to keep it out of the mass but not published as the improved EKF's
        // Coulomb term (0, as the paper's model does): it is logged at the end of the run.
        ChairParams {
            phi: [m, 0.0, 0.0, 0.0, sigma_v],
            phi_cov: cov,
            mass_kg: m,
            sigma_v,
            excitation: self.rls.used() as f64,
            updating: 1,
            ..Default::default()
        }
    }
}

impl nodekit::Node for MassRlsNode {
    const NAME: &'static str = "mass-rls";
    type Args = Args;
    type Settings = MassRlsSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<MassRlsSettings> {
        let d = RlsConfig::default();
        let rate_hz = launch.rate_hz(100.0);
        let rls = RlsConfig {
            dt_s: 1.0 / rate_hz,
            prior: [args.prior_mass_kg, d.prior[1], d.prior[2]],
            prior_std: [args.prior_mass_std_kg, d.prior_std[1], d.prior_std[2]],
            force_noise_n: args.force_noise_n,
            ..d
        };
        rls.validate().map_err(runtime::Error::Setting)?;
        Ok(MassRlsSettings { rate_hz, rls })
    }

    fn ports(s: &MassRlsSettings) -> Ports {
        Ports::new(s.rate_hz)
            .input(&HANDLE_WRENCH)
            .input(&CHAIR_ODOMETRY)
            .output(&CHAIR_PARAMS)
    }

    fn open(ctx: &Context, s: MassRlsSettings) -> runtime::Result<Self> {
        tracing::info!(
            "mass-rls up in domain '{}' ({}): prior {:.1} +- {:.1} kg",
            ctx.domain().name(),
            ctx.mode(),
            s.rls.prior[0],
            s.rls.prior_std[0]
        );
        Ok(Self {
            rate_hz: s.rate_hz,
            rls: MassRls::new(s.rls),
            wrench_in: ctx.input(&HANDLE_WRENCH, Duration::from_millis(100))?,
            odom_in: ctx.input(&CHAIR_ODOMETRY, Duration::from_millis(100))?,
            out: ctx.publisher(&CHAIR_PARAMS)?,
            odom: VecDeque::new(),
        })
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        Ok(LoopSpec::periodic(self.rate_hz))
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        if let Some(o) = self.odom_in.fresh(tick)? {
            let sample = (o.sample_stamp_ns, o.v_mps, o.accel_w_mps2[0], o.omega_radps);
            if self.odom.back().is_none_or(|b| b.0 != sample.0) {
                self.odom.push_back(sample);
            }
            while self
                .odom
                .front()
                .is_some_and(|f| sample.0 - f.0 > ODOM_HISTORY_NS)
            {
                self.odom.pop_front();
            }
        }
        if let Some(w) = self.wrench_in.fresh(tick)? {
            let measured_at = w.header.stamp_ns - (w.filter_delay_s * 1e9) as i64;
            if let Some((v, a, omega)) = self.odom_at(measured_at) {
                self.rls.update(&Sample {
                    force_x_n: w.chair_force_n[0],
                    v_mps: v,
                    accel_mps2: a,
                    omega_radps: omega,
                });
            }
        }
        self.out.publish(tick, self.message())
    }

    fn stopped(&mut self) {
        let [m, sigma_v, f_c] = self.rls.theta();
        tracing::info!(
            "mass-rls: m {m:.1} kg, sigma_v {sigma_v:.2} N s/m, F_c {f_c:.2} N from {} samples",
            self.rls.used()
        );
    }
}
