//! Offline replay of the EKF on recorded runs: re-filters `robot/arm_state` and `chair/odom` of a
//! recorder file (`runs/*/record.jsonl`; the push pipeline records both) exactly the way the node
//! does (the raw arm wrench averaged over each camera sample's own interval by stamp, the node's
//! `WrenchAligner`, one filter step per new `sample_stamp_ns`), and prints the experiment's two
//! mass figures (`orchestrator/src/metrics/pushing.rs`: error of the mean over the final 5 s,
//! convergence = last exit from +-5 % of it after the first motion command, a failure when it
//! still leaves the band in the last 2.5 s) per recording, with their median and p90 over all
//! recordings (a failed figure counts as the worst, as in the experiment's aggregation).
//!
//! Open loop: the recorded pusher reacted to the recorded estimate, so a changed filter is only a
//! first check; confirm with `orchestrator experiment`. With the recorded run's own config the
//! replay retraces `chair/params` (`|dev|`, the largest mass difference, should be ~0).
//!
//! A folder argument stands for its `runs/<variant>-seed*/record.jsonl` (an experiment's output);
//! each run's chair geometry is its `chair_measured.toml` when there is one (what the node read).
//!
//! ```text
//! cargo run --release -p sysid --example replay -- --model coulomb /tmp/ekf-rob
//! cargo run --release -p sysid --example replay -- --set 'gating.min_speed_mps=0.05' /tmp/ekf-rob
//! ```

use clap::Parser;
use serde::Deserialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use sysid::node::{ModelArg, WrenchAligner, sample_interval_s};
use sysid::{Ekf, EkfConfig};
use wheelchair::{ChairVelocity, ChairWrench};

#[derive(Parser, Debug)]
struct Args {
    /// Recorder files (JSON lines), or experiment output folders (their runs/<variant>-seed*/).
    files: Vec<PathBuf>,
    /// Variant whose runs a folder stands for.
    #[arg(long, default_value = "improved")]
    variant: String,
    #[arg(long, default_value = "config/sysid.toml")]
    config: PathBuf,
    #[arg(long, default_value = "config/robot.toml")]
    robot: PathBuf,
    /// Chair file [default: the run's chair_measured.toml, else config/chair.toml].
    #[arg(long)]
    chair: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "coulomb")]
    model: ModelArg,
    /// Overrides of the [ekf] table, TOML `key=value` (dotted keys for sub-tables).
    #[arg(long = "set")]
    set: Vec<String>,
    /// Write t, m, sigma_v, F_c, tau_s, gate flags, inputs of each run to `<csv>.<n>.csv`.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Diagnostic: feed the simulator's true wrench and/or velocity (`truth/chair`, interpolated
    /// to each camera sample's time) instead of the sensed ones, to tell filter-structure effects
    /// from sensor errors.
    #[arg(long, value_enum, default_value = "none")]
    truth_input: TruthInput,
    /// Also print the estimate at a few times of the step profile.
    #[arg(long)]
    samples: bool,
    /// Diagnostic: stamp the arm samples this much earlier (a sensor lag compensated), ms.
    #[arg(long, default_value_t = 0.0)]
    arm_lead_ms: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TruthInput {
    None,
    Both,
    Wrench,
    Velocity,
}

fn ekf_config(args: &Args) -> Result<EkfConfig, String> {
    let text = std::fs::read_to_string(&args.config)
        .map_err(|e| format!("{}: {e}", args.config.display()))?;
    let mut doc: toml::Table =
        toml::from_str(&text).map_err(|e| format!("{}: {e}", args.config.display()))?;
    let ekf = doc
        .entry("ekf")
        .or_insert_with(|| toml::Value::Table(Default::default()))
        .as_table_mut()
        .ok_or("[ekf] is not a table")?;
    for kv in &args.set {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| format!("--set {kv}: want key=value"))?;
        let value: toml::Table =
            toml::from_str(&format!("x = {v}")).map_err(|e| format!("--set {kv}: {e}"))?;
        let mut t = &mut *ekf;
        let parts: Vec<&str> = k.trim().split('.').collect();
        for p in &parts[..parts.len() - 1] {
            t = t
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default()))
                .as_table_mut()
                .ok_or_else(|| format!("--set {kv}: {p} is not a table"))?;
        }
        t.insert(parts[parts.len() - 1].to_string(), value["x"].clone());
    }
    let mut cfg: EkfConfig = toml::Value::Table(ekf.clone())
        .try_into()
        .map_err(|e| format!("[ekf]: {e}"))?;
    cfg.estimate_coulomb = args.model == ModelArg::Coulomb;
    let cfg = cfg.resolved();
    cfg.validate().map_err(|e| e.to_string())?;
    Ok(cfg)
}

#[derive(Deserialize)]
struct Header {
    stamp_ns: i64,
}
#[derive(Deserialize)]
struct ArmMsg {
    header: Header,
    hand_force_body_n: [[f64; 3]; 2],
    hand_pos_body_m: [[f64; 3]; 2],
}
#[derive(Deserialize)]
struct OdomMsg {
    header: Header,
    v_mps: f64,
    omega_radps: f64,
    #[serde(default)]
    sample_stamp_ns: i64,
    #[serde(default)]
    accel_w_mps2: [f64; 2],
}
#[derive(Deserialize)]
struct ParamsMsg {
    mass_kg: f64,
}
#[derive(Deserialize)]
struct CmdMsg {
    v_mps: f64,
    omega_radps: f64,
}
#[derive(Deserialize)]
struct TruthMsg {
    v_mps: f64,
    omega_radps: f64,
    force_x_n: f64,
    torque_o_nm: f64,
    mass_kg: f64,
}
#[derive(Deserialize)]
struct Line<M> {
    t: i64,
    msg: M,
}

/// The topics of a recording that the replay and the mass figures need.
#[derive(Default)]
struct Recording {
    arm: Vec<(i64, wrench::HandSample)>,
    odom: Vec<OdomMsg>,
    /// Recorded estimate (t s, m kg).
    params: Vec<(f64, f64)>,
    cmd: Vec<(f64, f64, f64)>,
    /// truth/chair by stamp: (t ns, [F_x, tau_O], [v, omega]).
    truth: Vec<(i64, [f64; 2], [f64; 2])>,
    m_true: f64,
    end_s: f64,
}

fn parse<M: for<'a> Deserialize<'a>>(line: &str, file: &Path) -> Result<Line<M>, String> {
    serde_json::from_str(line).map_err(|e| format!("{}: {e}", file.display()))
}

fn load(file: &Path) -> Result<Recording, String> {
    let text = std::fs::read_to_string(file).map_err(|e| format!("{}: {e}", file.display()))?;
    let mut r = Recording {
        m_true: f64::NAN,
        ..Default::default()
    };
    for line in text.lines() {
        // Cheap topic test first: most lines are topics the replay does not use.
        let Some(rest) = line.split_once("\"topic\":\"").map(|x| x.1) else {
            continue;
        };
        let topic = rest.split('"').next().unwrap_or("");
        match topic {
            "robot/arm_state" => {
                let l: Line<ArmMsg> = parse(line, file)?;
                let (f, p) = (l.msg.hand_force_body_n, l.msg.hand_pos_body_m);
                r.arm.push((
                    l.msg.header.stamp_ns,
                    wrench::HandSample {
                        left_force_n: f[0],
                        right_force_n: f[1],
                        left_position_m: p[0],
                        right_position_m: p[1],
                    },
                ));
            }
            "chair/odom" => r.odom.push(parse::<OdomMsg>(line, file)?.msg),
            "chair/params" => {
                let l: Line<ParamsMsg> = parse(line, file)?;
                r.params.push((l.t as f64 * 1e-9, l.msg.mass_kg));
            }
            "cmd/velocity" => {
                let l: Line<CmdMsg> = parse(line, file)?;
                r.cmd
                    .push((l.t as f64 * 1e-9, l.msg.v_mps, l.msg.omega_radps));
            }
            "truth/chair" => {
                let l: Line<TruthMsg> = parse(line, file)?;
                let m = &l.msg;
                r.m_true = m.mass_kg;
                r.end_s = l.t as f64 * 1e-9;
                r.truth
                    .push((l.t, [m.force_x_n, m.torque_o_nm], [m.v_mps, m.omega_radps]));
            }
            _ => {}
        }
    }
    r.arm.sort_by_key(|a| a.0);
    r.odom.sort_by_key(|o| o.header.stamp_ns);
    if r.odom.is_empty() || r.arm.is_empty() || r.m_true.is_nan() {
        return Err(format!(
            "{}: needs chair/odom, robot/arm_state and truth/chair",
            file.display()
        ));
    }
    Ok(r)
}

/// Time of the first edge from rest of one command channel, as the experiment's `edges` /
/// `first_edge` (a ramp is one edge, stamped where it ends).
fn first_edge(cmd: &[(f64, f64)]) -> Option<f64> {
    let mut edges: Vec<(f64, f64, f64)> = vec![]; // (t, from, to)
    let mut prev: Option<(f64, f64)> = None;
    for &(t, x) in cmd {
        if let Some((tp, xp)) = prev
            && (x - xp).abs() > 1e-9
        {
            match edges.last_mut() {
                Some(e) if (tp - e.0).abs() < 1e-6 && (x - xp).signum() == (e.2 - e.1).signum() => {
                    e.0 = t;
                    e.2 = x;
                }
                _ => edges.push((t, xp, x)),
            }
        }
        prev = Some((t, x));
    }
    edges
        .into_iter()
        .find(|e| e.1.abs() < 1e-9 && e.2.abs() > 1e-9)
        .map(|e| e.0)
}

/// The experiment's mass figures of an estimate series: (final mean, error %, convergence s; NaN
/// when it still leaves the band within 2.5 s of the end).
fn mass_figures(
    m_hat: &[(f64, f64)],
    first_motion_s: f64,
    end_s: f64,
    m_true: f64,
) -> (f64, f64, f64) {
    let tail: Vec<f64> = m_hat
        .iter()
        .filter(|(t, _)| *t >= end_s - 5.0 && *t <= end_s + 1.0)
        .map(|x| x.1)
        .collect();
    if tail.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    let last_exit = m_hat
        .iter()
        .filter(|(t, m)| *t >= first_motion_s && (m - mean).abs() > 0.05 * mean)
        .map(|x| x.0)
        .fold(first_motion_s, f64::max);
    let conv = if last_exit > end_s - 2.5 {
        f64::NAN
    } else {
        last_exit - first_motion_s
    };
    (mean, 100.0 * (mean - m_true).abs() / m_true, conv)
}

/// The experiment's quantile (`stats::quantile_with_failures`), with a non-finite figure (a seed
/// that never converged) counted as a failure.
fn quantile_with_failures(v: &[f64], q: f64) -> f64 {
    let s: Vec<f64> = v
        .iter()
        .map(|x| if x.is_finite() { *x } else { f64::INFINITY })
        .collect();
    stats::quantile_with_failures(&s, q)
}

/// One estimate per filtered odometry sample: (t s, estimate).
struct Trace {
    /// (t s, estimate, Gamma, z, camera acceleration along x of {W}).
    points: Vec<(f64, sysid::Estimate, ChairWrench, ChairVelocity, f64)>,
}

/// The node's loop (services/sysid/src/node.rs, arm-state path) over a recording.
fn replay(
    rec: &Recording,
    cfg: EkfConfig,
    wcfg: wrench::WrenchConfig,
    truth_input: TruthInput,
    arm_lead_ns: i64,
) -> Trace {
    let mut ekf = Ekf::new(cfg).expect("valid config");
    let mut raw = wrench::WrenchEstimator::new(wcfg).expect("wrench config");
    let mut aligner = WrenchAligner::default();
    let mut ai = 0;
    let mut last: Option<i64> = None;
    let dt_nominal = 0.01;
    let mut points = vec![];
    let mut ti = 0;
    for o in &rec.odom {
        let tick = o.header.stamp_ns;
        let stamp = if o.sample_stamp_ns != 0 {
            o.sample_stamp_ns
        } else {
            tick
        };
        if last.is_some_and(|l| stamp <= l) {
            continue;
        }
        let dt = sample_interval_s(last, stamp, dt_nominal);
        let from = last.unwrap_or(stamp - (dt_nominal * 1e9) as i64);
        last = Some(stamp);
        // The arm samples visible at this tick (stamped up to it).
        while ai < rec.arm.len() && rec.arm[ai].0 <= tick {
            if let Ok(e) = raw.update(&rec.arm[ai].1) {
                aligner.push(
                    rec.arm[ai].0 - arm_lead_ns,
                    e.chair_raw.force_x_n,
                    e.chair_raw.torque_o_nm,
                );
            }
            ai += 1;
        }
        let Some(mut g) = aligner.take(from, stamp) else {
            continue;
        };
        let mut z = ChairVelocity::new(o.v_mps, o.omega_radps);
        if truth_input != TruthInput::None {
            // The truth at the camera sample's time (recorded at 100 Hz: interpolated).
            while ti + 2 < rec.truth.len() && rec.truth[ti + 1].0 <= stamp {
                ti += 1;
            }
            let (t0, g0, z0) = rec.truth[ti];
            let (t1, g1, z1) = rec.truth[(ti + 1).min(rec.truth.len() - 1)];
            let a = if t1 > t0 {
                ((stamp - t0) as f64 / (t1 - t0) as f64).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let lerp =
                |x: [f64; 2], y: [f64; 2]| [x[0] + a * (y[0] - x[0]), x[1] + a * (y[1] - x[1])];
            let (tg, tz) = (lerp(g0, g1), lerp(z0, z1));
            if matches!(truth_input, TruthInput::Both | TruthInput::Wrench) {
                g = ChairWrench::new(tg[0], tg[1]);
            }
            if matches!(truth_input, TruthInput::Both | TruthInput::Velocity) {
                z = ChairVelocity::new(tz[0], tz[1]);
            }
        }
        if let Ok(e) = ekf.step(g, z, dt) {
            points.push((tick as f64 * 1e-9, e, g, z, o.accel_w_mps2[0]));
        }
    }
    Trace { points }
}

fn runs_of(path: &Path, variant: &str) -> Vec<PathBuf> {
    if path.is_file() {
        return vec![path.to_path_buf()];
    }
    let prefix = format!("{variant}-seed");
    let mut runs: Vec<(u64, PathBuf)> = std::fs::read_dir(path.join("runs"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().to_string();
                    let seed = name.strip_prefix(&prefix)?.parse().ok()?;
                    let rec = e.path().join("record.jsonl");
                    rec.is_file().then_some((seed, rec))
                })
                .collect()
        })
        .unwrap_or_default();
    runs.sort();
    runs.into_iter().map(|r| r.1).collect()
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("replay: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), String> {
    let args = Args::parse();
    let cfg = ekf_config(&args)?;
    let files: Vec<PathBuf> = args
        .files
        .iter()
        .flat_map(|p| runs_of(p, &args.variant))
        .collect();
    if files.is_empty() {
        return Err("no recordings given (files or experiment folders)".into());
    }
    let mut rows = vec![];
    for (n, file) in files.iter().enumerate() {
        if let Some(row) = replay_file(&args, cfg, n, file)? {
            rows.push(row);
        }
    }
    if rows.len() > 1 {
        print_summary(&rows);
    }
    Ok(())
}

/// Replays one recording and prints its line; its (mass error %, convergence s), or None when
/// the run is invalid (said, not counted).
fn replay_file(
    args: &Args,
    cfg: EkfConfig,
    n: usize,
    file: &Path,
) -> Result<Option<(f64, f64)>, String> {
    let run_dir = file.parent().unwrap_or(Path::new("."));
    let chair = args.chair.clone().unwrap_or_else(|| {
        let measured = run_dir.join("chair_measured.toml");
        if measured.is_file() {
            measured
        } else {
            PathBuf::from("config/chair.toml")
        }
    });
    let (_, mut wcfg) =
        wrench::config::load(Some(&args.robot), Some(&chair), 500.0).map_err(|e| e.to_string())?;
    wcfg.window = 1;
    let cfg = EkfConfig {
        geometry: wcfg.geometry,
        ..cfg
    };
    let rec = match load(file) {
        Ok(r) => r,
        Err(e) => {
            // An invalid run (a service hung) is no figure of the filter: said, not counted.
            println!("skipped: {e}");
            return Ok(None);
        }
    };
    let trace = replay(
        &rec,
        cfg,
        wcfg,
        args.truth_input,
        (args.arm_lead_ms * 1e6) as i64,
    );
    if let Some(path) = &args.csv {
        write_csv(&path.with_extension(format!("{n}.csv")), &trace)?;
    }
    let m_hat: Vec<(f64, f64)> = trace
        .points
        .iter()
        .map(|(t, e, ..)| (*t, e.physical.mass_kg))
        .collect();
    let ev = first_edge(&rec.cmd.iter().map(|c| (c.0, c.1)).collect::<Vec<_>>());
    let ew = first_edge(&rec.cmd.iter().map(|c| (c.0, c.2)).collect::<Vec<_>>());
    let first_motion = match (ev, ew) {
        (Some(a), Some(b)) => a.min(b),
        (a, b) => a.or(b).unwrap_or(0.0),
    };
    let (m_est, err, conv) = mass_figures(&m_hat, first_motion, rec.end_s, rec.m_true);
    let (_, rec_err, rec_conv) = mass_figures(&rec.params, first_motion, rec.end_s, rec.m_true);
    let dev = deviation_from_recorded(&rec.params, &m_hat);
    let name = run_dir
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let mut line = format!(
        "{name:22} m {:6.1} est {m_est:6.1}  err {err:5.2} %  conv {:>6}  | recorded err {rec_err:5.2} % conv {:>6}  |dev| {dev:5.2}",
        rec.m_true,
        fmt_conv(conv),
        fmt_conv(rec_conv),
    );
    if args.samples {
        line += &mass_samples(&m_hat);
    }
    println!("{line}");
    Ok(Some((err, conv)))
}

/// The replay's estimate per tick, one CSV row each.
fn write_csv(p: &Path, trace: &Trace) -> Result<(), String> {
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(p).map_err(|e| format!("{}: {e}", p.display()))?,
    );
    let _ = writeln!(
        w,
        "t,m,sigma,fc,taus,px,inertia,excited,m_upd,gx,gt,zv,zw,m_std,fc_std,za"
    );
    for (t, e, g, z, za) in &trace.points {
        let _ = writeln!(
            w,
            "{t:.2},{:.3},{:.3},{:.3},{:.3},{:.4},{:.3},{},{},{:.4},{:.4},{:.5},{:.5},{:.3},{:.3},{za:.5}",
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
            z.v_mps,
            z.omega_radps,
            e.phi_std[0],
            e.coulomb_std[0],
        );
    }
    Ok(())
}

/// Fidelity: with the recorded run's own config the replay retraces chair/params; the largest
/// |replayed - recorded| mass at the recorded samples, kg.
fn deviation_from_recorded(recorded: &[(f64, f64)], m_hat: &[(f64, f64)]) -> f64 {
    let mut dev = 0.0_f64;
    let mut j = 0;
    for (t, m) in recorded {
        while j + 1 < m_hat.len() && m_hat[j].0 < *t - 1e-6 {
            j += 1;
        }
        if let Some((s, r)) = m_hat.get(j)
            && (s - t).abs() < 1e-6
        {
            dev = dev.max((r - m).abs());
        }
    }
    dev
}

/// The mass estimate at a few times, for the line.
fn mass_samples(m_hat: &[(f64, f64)]) -> String {
    let at = |tq: f64| {
        m_hat
            .iter()
            .min_by(|a, b| (a.0 - tq).abs().total_cmp(&(b.0 - tq).abs()))
            .map_or(f64::NAN, |x| x.1)
    };
    let s: Vec<String> = [1.9, 3.0, 4.0, 6.0, 12.0, 14.0, 18.0, 22.0, 24.0]
        .iter()
        .map(|&t| format!("{:.1}", at(t)))
        .collect();
    format!("  m@1.9,3,4,6,12,14,18,22,24 [{}]", s.join(", "))
}

/// Median and p90 over the runs (a failed figure counts as the worst).
fn print_summary(rows: &[(f64, f64)]) {
    let errs: Vec<f64> = rows.iter().map(|r| r.0).collect();
    let convs: Vec<f64> = rows.iter().map(|r| r.1).collect();
    let failed = rows
        .iter()
        .filter(|r| !r.0.is_finite() || !r.1.is_finite())
        .count();
    println!(
        "{} runs: mass_err_pct median {:.2} p90 {:.2} | mass_conv_s median {} p90 {} | failed {failed}",
        rows.len(),
        quantile_with_failures(&errs, 0.5),
        quantile_with_failures(&errs, 0.9),
        fmt_conv(quantile_with_failures(&convs, 0.5)),
        fmt_conv(quantile_with_failures(&convs, 0.9)),
    );
}

fn fmt_conv(c: f64) -> String {
    if c.is_finite() {
        format!("{c:.2} s")
    } else {
        "failed".into()
    }
}
