//! Offline replay of the EKF on recorded runs: re-filters `robot/arm_state` and `chair/odom` of a
//! recorder file (`runs/*/record.jsonl`, the push pipeline records both) the way the node does, and
//! prints the notes' mass metrics (convergence, error) against `truth/chair`. Open loop: the
//! recorded pusher reacted to the recorded estimate, so a changed filter is only a first check;
//! confirm with `orchestrator experiment`.
//!
//! ```text
//! cargo run --release -p sysid --example replay -- --model coulomb \
//!     --set 'coulomb_initial_std=[5.0, 2.0]' /tmp/hA/sl/runs/improved-seed*/record.jsonl
//! ```

use clap::Parser;
use serde_json::Value;
use std::io::Write;
use std::path::PathBuf;
use sysid::node::{ModelArg, sample_interval_s};
use sysid::{Ekf, EkfConfig};
use wheelchair::{ChairVelocity, ChairWrench};

#[derive(Parser, Debug)]
struct Args {
    /// Recorder files (JSON lines).
    files: Vec<PathBuf>,
    #[arg(long, default_value = "config/sysid.toml")]
    config: PathBuf,
    #[arg(long, default_value = "config/robot.toml")]
    robot: PathBuf,
    #[arg(long, default_value = "config/chair.toml")]
    chair: PathBuf,
    #[arg(long, value_enum)]
    model: Option<ModelArg>,
    /// Overrides of the [ekf] table, TOML `key=value` (dotted keys for sub-tables).
    #[arg(long = "set")]
    set: Vec<String>,
    /// Write t, m, sigma_v, F_c, tau_s, gate flags of each run to `<csv>.<n>.csv`.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Diagnostic: feed the simulator's true wrench and velocity (`truth/chair`) instead of the
    /// sensed ones, to tell filter-structure effects from sensor noise and bias.
    #[arg(long)]
    truth_input: bool,
}

fn ekf_config(args: &Args) -> EkfConfig {
    let text = std::fs::read_to_string(&args.config).expect("sysid config");
    let mut doc: toml::Table = toml::from_str(&text).expect("sysid config toml");
    let ekf = doc
        .entry("ekf")
        .or_insert_with(|| toml::Value::Table(Default::default()))
        .as_table_mut()
        .expect("[ekf] table");
    for kv in &args.set {
        let (k, v) = kv.split_once('=').expect("--set key=value");
        let value: toml::Table = toml::from_str(&format!("x = {v}")).expect("--set value");
        let mut t = &mut *ekf;
        let parts: Vec<&str> = k.trim().split('.').collect();
        for p in &parts[..parts.len() - 1] {
            t = t
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default()))
                .as_table_mut()
                .expect("sub-table");
        }
        t.insert(parts[parts.len() - 1].to_string(), value["x"].clone());
    }
    let mut cfg: EkfConfig = toml::Value::Table(ekf.clone())
        .try_into()
        .expect("[ekf] table");
    if let Some(m) = args.model {
        cfg.estimate_coulomb = m == ModelArg::Coulomb;
    }
    cfg.validate().expect("valid config");
    cfg
}

fn f3(v: &Value) -> [f64; 3] {
    std::array::from_fn(|i| v[i].as_f64().unwrap())
}

fn main() {
    let args = Args::parse();
    let mut cfg = ekf_config(&args);
    let (_, mut wcfg) =
        wrench::config::load(Some(&args.robot), Some(&args.chair), 500.0).expect("wrench cfg");
    cfg.geometry = wcfg.geometry;
    wcfg.window = 1;
    let mut summary = vec![];
    for (n, file) in args.files.iter().enumerate() {
        let text = std::fs::read_to_string(file).expect("recording");
        let mut arm = vec![];
        let mut odom = vec![];
        let mut recorded = vec![];
        let mut first_motion = None;
        let mut m_true = f64::NAN;
        let mut truth = vec![];
        for line in text.lines() {
            let Ok(v) = serde_json::from_str::<Value>(line) else {
                break;
            };
            let t = v["t"].as_i64().unwrap();
            let msg = &v["msg"];
            match v["topic"].as_str().unwrap() {
                "robot/arm_state" => {
                    let f = &msg["hand_force_body_n"];
                    let p = &msg["hand_pos_body_m"];
                    arm.push((
                        t,
                        wrench::HandSample {
                            left_force_n: f3(&f[0]),
                            right_force_n: f3(&f[1]),
                            left_position_m: f3(&p[0]),
                            right_position_m: f3(&p[1]),
                        },
                    ));
                }
                "chair/odom" => odom.push((
                    t,
                    msg["v_mps"].as_f64().unwrap(),
                    msg["omega_radps"].as_f64().unwrap(),
                )),
                "chair/params" => recorded.push((t, msg["mass_kg"].as_f64().unwrap())),
                "cmd/velocity" => {
                    let moving = msg["v_mps"].as_f64().unwrap().abs() > 1e-9
                        || msg["omega_radps"].as_f64().unwrap().abs() > 1e-9;
                    if moving && first_motion.is_none() {
                        first_motion = Some(t as f64 * 1e-9);
                    }
                }
                "truth/chair" => {
                    if m_true.is_nan() {
                        m_true = msg["mass_kg"].as_f64().unwrap();
                    }
                    let f = |k: &str| msg[k].as_f64().unwrap();
                    truth.push((
                        t,
                        [f("force_x_n"), f("torque_o_nm")],
                        [f("v_mps"), f("omega_radps")],
                    ));
                }
                _ => {}
            }
        }
        arm.sort_by_key(|a| a.0);
        let mut ekf = Ekf::new(cfg).unwrap();
        let mut est = wrench::WrenchEstimator::new(wcfg).unwrap();
        let mut ai = 0;
        let mut last = None;
        let mut trace: Vec<(f64, f64)> = vec![];
        let mut out = args.csv.as_ref().map(|p| {
            let mut w = std::io::BufWriter::new(
                std::fs::File::create(p.with_extension(format!("{n}.csv"))).unwrap(),
            );
            writeln!(w, "t,m,sigma,fc,taus,px,inertia,excited,m_upd,gx,gt,zv,zw").unwrap();
            w
        });
        for &(t, v, w) in &odom {
            let dt = sample_interval_s(last, t, 0.01);
            last = Some(t);
            let (mut sum, mut k) = ([0.0; 2], 0);
            while ai < arm.len() && arm[ai].0 <= t {
                let e = est.update(&arm[ai].1).unwrap();
                sum[0] += e.chair_raw.force_x_n;
                sum[1] += e.chair_raw.torque_o_nm;
                k += 1;
                ai += 1;
            }
            if k == 0 {
                continue;
            }
            let mut g = ChairWrench::new(sum[0] / k as f64, sum[1] / k as f64);
            let (mut v, mut w) = (v, w);
            if args.truth_input {
                let Some((_, tg, tz)) = truth.iter().find(|x| x.0 == t) else {
                    continue;
                };
                g = ChairWrench::new(tg[0], tg[1]);
                (v, w) = (tz[0], tz[1]);
            }
            let Ok(e) = ekf.step(g, ChairVelocity::new(v, w), dt) else {
                continue;
            };
            let ts = t as f64 * 1e-9;
            trace.push((ts, e.physical.mass_kg));
            if let Some(o) = out.as_mut() {
                writeln!(
                    o,
                    "{ts:.2},{:.3},{:.3},{:.3},{:.3},{:.4},{:.3},{},{},{:.4},{:.4},{:.5},{:.5}",
                    e.physical.mass_kg,
                    e.physical.sigma_v_nspm,
                    e.coulomb[0],
                    e.coulomb[1],
                    e.physical.com_x_m,
                    e.physical.inertia_com_kgm2,
                    e.gate.excited as u8,
                    e.gate.phi_updated[0] as u8,
                    g.force_x_n,
                    g.torque_z_nm,
                    v,
                    w
                )
                .unwrap();
            }
        }
        let t0 = first_motion.unwrap_or(0.0);
        let (conv, err) = mass_metrics(&trace, t0, m_true);
        // Fidelity: the replay with the recorded run's own config should retrace chair/params.
        let dev = recorded
            .iter()
            .filter_map(|(t, m)| {
                trace
                    .iter()
                    .find(|(s, _)| (s - *t as f64 * 1e-9).abs() < 1e-6)
                    .map(|(_, r)| (r - m).abs())
            })
            .fold(0.0, f64::max);
        let at = |tq: f64| {
            trace
                .iter()
                .min_by(|a, b| (a.0 - tq).abs().total_cmp(&(b.0 - tq).abs()))
                .map(|x| x.1)
                .unwrap_or(f64::NAN)
        };
        let samples: Vec<String> = [3.0, 4.0, 6.0, 8.0, 12.0, 14.0, 18.0, 22.0, 24.0]
            .iter()
            .map(|&t| format!("{:.1}", at(t)))
            .collect();
        println!(
            "{:40} conv {conv:6.2} s err {:6.2} %  |dev rec| {dev:6.2}  m@3,4,6,8,12,14,18,22,24 [{}]",
            file.display()
                .to_string()
                .rsplit('/')
                .nth(1)
                .unwrap_or("")
                .to_string(),
            100.0 * err / m_true,
            samples.join(", ")
        );
        summary.push((conv, 100.0 * err / m_true));
    }
    if summary.len() > 1 {
        let med = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let worst = summary.iter().map(|s| s.0).fold(0.0, f64::max);
        let worst_e = summary.iter().map(|s| s.1).fold(0.0, f64::max);
        println!(
            "median conv {:.2} s (max {worst:.2}), err {:.2} % (max {worst_e:.2})",
            med(summary.iter().map(|s| s.0).collect()),
            med(summary.iter().map(|s| s.1).collect())
        );
    }
}

/// The notes' definitions: convergence = last exit from final +-5 % after the first motion
/// command (final = mean over the final 5 s); error = |final - m_true|.
fn mass_metrics(trace: &[(f64, f64)], t0: f64, m_true: f64) -> (f64, f64) {
    let end = trace.last().map(|x| x.0).unwrap_or(0.0);
    let tail: Vec<f64> = trace
        .iter()
        .filter(|x| x.0 >= end - 5.0)
        .map(|x| x.1)
        .collect();
    let mean = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
    let last_out = trace
        .iter()
        .filter(|(t, m)| *t >= t0 && (m - mean).abs() > 0.05 * mean)
        .map(|x| x.0)
        .fold(t0, f64::max);
    (last_out - t0, (mean - m_true).abs())
}
