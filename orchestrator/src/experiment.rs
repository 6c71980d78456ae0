//! `orchestrator experiment NAME`: run `config/experiments/NAME.toml` in lockstep (one run per
//! variant and seed), compute the experiment's metrics from the run's own recording, and write
//! `metrics.json`, `report.md`, PNG plots and the runs' logs and recordings.

use crate::config::{Mode, PipelineConfig};
use crate::metrics::{self, Evaluated};
use crate::recording::{Recording, median, quantile};
use crate::run::{self, RunOptions};
use indexmap::IndexMap;
use runtime::signals::ShutdownFlag;
use serde::Deserialize;
use serde_json::{Map, Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const EXPERIMENT_DIR: &str = "config/experiments";

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceOverride {
    /// Replaces the service's args.
    pub args: Option<Vec<String>>,
    /// Appended to the service's args.
    #[serde(default)]
    pub extra_args: Vec<String>,
    #[serde(default)]
    pub env: BTreeMap<String, String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSection {
    pub name: String,
    pub description: String,
    /// Pipeline file, relative to the working directory.
    pub pipeline: String,
    pub duration_s: f64,
    /// Name of the metric function (see `metrics.rs`).
    pub metrics: String,
    /// Topics to record (replaces the pipeline's list).
    pub record: Option<Vec<String>>,
    #[serde(default)]
    pub services: IndexMap<String, ServiceOverride>,
    /// How a figure is combined over seeds: "median" (default), "mean", "sum", "min" or "max".
    #[serde(default)]
    pub aggregate: BTreeMap<String, Reducer>,
    /// Seeds the figures are taken over when the command line gives no `--seeds` (default 1): the
    /// file states the spread its figures are meant to average, so that the plain command
    /// reproduces them.
    pub seeds: Option<u32>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reducer {
    Median,
    Mean,
    Sum,
    Min,
    Max,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    pub name: String,
    #[serde(default)]
    pub services: IndexMap<String, ServiceOverride>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    pub experiment: ExperimentSection,
    #[serde(default)]
    pub variant: Vec<Variant>,
}

impl ExperimentFile {
    pub fn load(path: &Path) -> Result<Self, String> {
        let src = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let f: ExperimentFile = toml::from_str(&src).map_err(|e| {
            let line = e.span().map(|s| src[..s.start].lines().count().max(1));
            match line {
                Some(l) => format!("{}:{l}: {}", path.display(), e.message()),
                None => format!("{}: {}", path.display(), e.message()),
            }
        })?;
        if !(f.experiment.duration_s.is_finite() && f.experiment.duration_s > 0.0) {
            return Err(format!(
                "{}: experiment.duration_s must be positive",
                path.display()
            ));
        }
        if f.experiment.seeds == Some(0) {
            return Err(format!(
                "{}: experiment.seeds = 0: an experiment needs at least one seed",
                path.display()
            ));
        }
        if metrics::lookup(&f.experiment.metrics).is_none() {
            return Err(format!(
                "{}: experiment.metrics: unknown metric set '{}' (known: {})",
                path.display(),
                f.experiment.metrics,
                metrics::names().join(", ")
            ));
        }
        Ok(f)
    }
}

/// `NAME: description` of every experiment file.
pub fn list() -> Result<Vec<(String, String)>, String> {
    let mut out = Vec::new();
    let dir = std::fs::read_dir(EXPERIMENT_DIR).map_err(|e| format!("{EXPERIMENT_DIR}: {e}"))?;
    for entry in dir.flatten() {
        let p = entry.path();
        if p.extension().is_some_and(|e| e == "toml") {
            let name = p
                .file_stem()
                .unwrap_or_default()
                .to_string_lossy()
                .to_string();
            let desc = ExperimentFile::load(&p)
                .map(|f| f.experiment.description)
                .unwrap_or_else(|e| format!("(invalid: {e})"));
            out.push((name, desc));
        }
    }
    out.sort();
    Ok(out)
}

pub struct ExperimentOptions {
    pub seed: u64,
    /// None: the experiment file's `seeds`, else 1.
    pub seeds: Option<u32>,
    pub out: Option<PathBuf>,
    pub progress: bool,
    pub hook: Option<RunHook>,
}

/// (service name, its args) -> the args to run it with.
pub type ArgRewrite = Box<dyn Fn(&str, &[String]) -> Vec<String>>;

/// A command-line change to every run (`experiment navigate --map`), kept outside the runner:
/// it rewrites services' args and swaps the metric set, handing the metrics a context.
pub struct RunHook {
    /// The metric sets of the experiments it applies to (others are refused).
    pub applies_to: &'static [&'static str],
    pub rewrite_args: ArgRewrite,
    pub metrics: &'static str,
    /// Put into each run's `Recording::context`.
    pub context: Value,
}

fn apply(
    cfg: &mut PipelineConfig,
    overrides: &IndexMap<String, ServiceOverride>,
    file: &Path,
) -> Result<(), String> {
    for (name, o) in overrides {
        let svc = cfg
            .services
            .iter_mut()
            .find(|s| &s.name == name)
            .ok_or_else(|| {
                format!(
                    "{}: services.{name}: the pipeline has no such service",
                    file.display()
                )
            })?;
        if let Some(a) = &o.args {
            svc.args = a.clone();
        }
        svc.args.extend(o.extra_args.iter().cloned());
        for (k, v) in &o.env {
            svc.env.push((k.clone(), v.clone()));
        }
    }
    Ok(())
}

/// Runs an experiment; returns the output directory.
pub fn run(
    name: &str,
    opts: &ExperimentOptions,
    shutdown: &ShutdownFlag,
) -> Result<PathBuf, String> {
    let file = PathBuf::from(EXPERIMENT_DIR).join(format!("{name}.toml"));
    if !file.exists() {
        let known: Vec<String> = list()
            .unwrap_or_default()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        return Err(format!(
            "no experiment '{name}' ({} does not exist); known: {}",
            file.display(),
            known.join(", ")
        ));
    }
    let exp = ExperimentFile::load(&file)?;
    let mut metric = metrics::lookup(&exp.experiment.metrics).expect("validated");
    if let Some(h) = &opts.hook {
        if !h.applies_to.contains(&exp.experiment.metrics.as_str()) {
            return Err(format!(
                "that option applies to experiments with metrics {}; '{name}' has '{}'",
                h.applies_to.join(" or "),
                exp.experiment.metrics
            ));
        }
        metric = metrics::lookup(h.metrics).ok_or("the hook's metric set is unknown")?;
    }
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("target/experiments").join(name));
    std::fs::create_dir_all(&out).map_err(|e| format!("creating {}: {e}", out.display()))?;
    let variants: Vec<Variant> = if exp.variant.is_empty() {
        vec![Variant {
            name: String::new(),
            services: IndexMap::new(),
        }]
    } else {
        exp.variant.clone()
    };
    let n_seeds = opts.seeds.or(exp.experiment.seeds).unwrap_or(1).max(1);
    let seeds: Vec<u64> = (0..n_seeds as u64).map(|i| opts.seed + i).collect();
    let total_runs = (variants.len() * seeds.len()) as u64;
    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(
            (total_runs as f64 * exp.experiment.duration_s * 10.0) as u64,
        );
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} {msg} [{bar:40}] {percent}% sim, eta {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        Some(b)
    } else {
        None
    };
    let mut results: BTreeMap<String, Vec<Evaluated>> = BTreeMap::new();
    let mut run_index = 0u64;
    for v in &variants {
        for &seed in &seeds {
            if shutdown.requested() {
                return Err("interrupted".into());
            }
            let mut cfg = PipelineConfig::load(Path::new(&exp.experiment.pipeline))
                .map_err(|e| e.to_string())?;
            cfg.mode = Mode::Lockstep;
            cfg.duration_s = exp.experiment.duration_s;
            cfg.seed = seed;
            cfg.domain = Some(format!("exp{}-{run_index}", std::process::id()));
            if let Some(r) = &exp.experiment.record {
                cfg.record = r.clone();
            }
            apply(&mut cfg, &exp.experiment.services, &file)?;
            apply(&mut cfg, &v.services, &file)?;
            if let Some(h) = &opts.hook {
                for svc in &mut cfg.services {
                    svc.args = (h.rewrite_args)(&svc.name, &svc.args);
                }
            }
            let label = if v.name.is_empty() {
                format!("seed{seed}")
            } else {
                format!("{}-seed{seed}", v.name)
            };
            let run_dir = out.join("runs").join(&label);
            let base = run_index as f64 * exp.experiment.duration_s;
            let progress_bar = bar.clone();
            if let Some(b) = &bar {
                b.set_message(format!("{name} {label}"));
            }
            let report = run::run(
                &cfg,
                shutdown,
                RunOptions {
                    out_dir: run_dir.clone(),
                    echo_logs: false,
                    on_progress: Some(Box::new(move |sim_s| {
                        if let Some(b) = &progress_bar {
                            b.set_position(((base + sim_s) * 10.0) as u64);
                        }
                    })),
                },
            )?;
            if report.interrupted {
                return Err("interrupted".into());
            }
            if !report.failures.is_empty() {
                let f: Vec<String> = report
                    .failures
                    .iter()
                    .map(|(n, d)| format!("{n}: {d}"))
                    .collect();
                return Err(format!(
                    "run {label} failed ({}); logs in {}",
                    f.join("; "),
                    run_dir.join("logs").display()
                ));
            }
            let rec_path = report
                .recording
                .clone()
                .ok_or("the experiment records nothing (no record topics)")?;
            let (mut rec, damage) = Recording::load(&rec_path)?;
            rec.seed = Some(seed);
            rec.context = opts.hook.as_ref().map(|h| h.context.clone());
            if let Some(d) = damage {
                return Err(format!("recording damaged: {d}"));
            }
            let mut ev = (metric.compute)(&rec, exp.experiment.duration_s)?;
            ev.metrics
                .insert("realtime_factor".into(), report.realtime_factor);
            if results.get(&v.name).is_none_or(|r| r.is_empty()) {
                for (stem, panels) in &ev.plots {
                    let png = if v.name.is_empty() {
                        out.join(format!("{stem}.png"))
                    } else {
                        out.join(format!("{}_{stem}.png", v.name))
                    };
                    if let Err(e) = crate::plot::line_plot(&png, panels) {
                        tracing::warn!("plot {} not written: {e}", png.display());
                    }
                }
            }
            results.entry(v.name.clone()).or_default().push(ev);
            run_index += 1;
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let json = aggregate(&results, &exp.experiment.aggregate);
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&json).expect("json"),
    )
    .map_err(|e| format!("writing metrics.json: {e}"))?;
    let md = report_md(&exp, metric, &json, &seeds);
    std::fs::write(out.join("report.md"), md).map_err(|e| format!("writing report.md: {e}"))?;
    Ok(out)
}

/// Median over seeds per key, plus `<key>_iqr` when there are several seeds.
fn aggregate(
    results: &BTreeMap<String, Vec<Evaluated>>,
    reducers: &BTreeMap<String, Reducer>,
) -> Value {
    let mut top = Map::new();
    let mut rtf = Vec::new();
    for (variant, runs) in results {
        let mut keys: Vec<&String> = runs.iter().flat_map(|r| r.metrics.keys()).collect();
        keys.sort();
        keys.dedup();
        let mut m = Map::new();
        for k in keys {
            let vals: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.metrics.get(k))
                .copied()
                .filter(|v| v.is_finite())
                .collect();
            let v = match reducers.get(k).copied().unwrap_or(Reducer::Median) {
                Reducer::Median => median(&vals),
                Reducer::Mean => vals.iter().sum::<f64>() / vals.len() as f64,
                Reducer::Sum => vals.iter().sum(),
                Reducer::Min => vals.iter().copied().fold(f64::NAN, f64::min),
                Reducer::Max => vals.iter().copied().fold(f64::NAN, f64::max),
            };
            m.insert(k.clone(), json!(v));
            if runs.len() > 1 {
                m.insert(
                    format!("{k}_iqr"),
                    json!(quantile(&vals, 0.75) - quantile(&vals, 0.25)),
                );
            }
            if k == "realtime_factor" {
                rtf.extend(vals);
            }
        }
        if variant.is_empty() {
            top.extend(m);
        } else {
            top.insert(variant.clone(), Value::Object(m));
        }
    }
    if results.len() > 1 || results.keys().any(|k| !k.is_empty()) {
        top.insert("realtime_factor".into(), json!(median(&rtf)));
    }
    Value::Object(top)
}

fn fmt(v: Option<&Value>) -> String {
    match v.and_then(Value::as_f64) {
        Some(x) if x.abs() >= 100.0 => format!("{x:.1}"),
        Some(x) => format!("{x:.3}"),
        None => "n/a".into(),
    }
}

fn report_md(
    exp: &ExperimentFile,
    metric: &metrics::MetricSet,
    json: &Value,
    seeds: &[u64],
) -> String {
    let e = &exp.experiment;
    let mut s = format!(
        "# Experiment `{}`\n\n{}\n\nPipeline `{}`, lockstep, {} s simulated, seeds {:?}. Figures are measured from each run's own recording (`runs/*/record.jsonl`); with several seeds the value is the median and `_iqr` the interquartile range.\n\n",
        e.name, e.description, e.pipeline, e.duration_s, seeds
    );
    let variants: Vec<Option<String>> = if exp.variant.is_empty() {
        vec![None]
    } else {
        exp.variant.iter().map(|v| Some(v.name.clone())).collect()
    };
    s.push_str("| figure | paper |");
    for v in &variants {
        s.push_str(&format!(
            " ours{} |",
            v.as_ref().map(|n| format!(" ({n})")).unwrap_or_default()
        ));
    }
    s.push_str(" definition |\n|---|---|");
    for _ in &variants {
        s.push_str("---|");
    }
    s.push_str("---|\n");
    let mut rows: Vec<(&str, &str, &str)> = metric.rows.to_vec();
    rows.push((
        "realtime_factor",
        "-",
        "simulated seconds per wall-clock second of the whole pipeline",
    ));
    for (key, paper, def) in rows {
        s.push_str(&format!("| `{key}` | {paper} |"));
        for v in &variants {
            let obj = match v {
                Some(n) => json.get(n),
                None => Some(json),
            };
            s.push_str(&format!(" {} |", fmt(obj.and_then(|o| o.get(key)))));
        }
        s.push_str(&format!(" {def} |\n"));
    }
    s.push_str(&format!("\n{}\n", metric.notes));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file_with(tag: &str, extra: &str) -> (PathBuf, Result<ExperimentFile, String>) {
        let dir = std::env::temp_dir().join(format!("exp-seeds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(format!("{tag}.toml"));
        let src = format!(
            "[experiment]\nname = \"x\"\ndescription = \"d\"\npipeline = \"p.toml\"\n\
             duration_s = 1.0\nmetrics = \"{}\"\n{extra}\n",
            metrics::names()[0]
        );
        std::fs::write(&p, src).unwrap();
        let r = ExperimentFile::load(&p);
        (p, r)
    }

    #[test]
    fn the_file_states_its_default_seed_count_and_zero_is_refused() {
        let (_, r) = file_with("none", "");
        assert_eq!(r.unwrap().experiment.seeds, None);
        let (_, r) = file_with("three", "seeds = 3");
        assert_eq!(r.unwrap().experiment.seeds, Some(3));
        let (p, r) = file_with("zero", "seeds = 0");
        let Err(e) = r else {
            panic!("seeds = 0 must be an error")
        };
        assert!(
            e.contains(&p.display().to_string()) && e.contains("seeds"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(p.parent().unwrap());
    }

    #[test]
    fn the_shipped_pushing_experiments_take_their_figures_over_three_seeds() {
        // The figures the reports and the README quote are medians over seeds 1-3.
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        for name in ["step-empty", "step-loaded", "max-speed", "turn-in-place"] {
            let p = root.join(EXPERIMENT_DIR).join(format!("{name}.toml"));
            assert_eq!(
                ExperimentFile::load(&p).unwrap().experiment.seeds,
                Some(3),
                "{name}"
            );
        }
    }
}
