//! `orchestrator experiment NAME`: run `config/experiments/NAME.toml` in lockstep (one run per
//! variant and seed), compute the experiment's metrics from the run's own recording, and write
//! `metrics.json`, `report.md`, PNG plots and the runs' logs and recordings.
//!
//! Seeds: every config value was tuned on tuning seeds (1..=999, `--tuning`); the figures an
//! experiment reports come from evaluation seeds (from [`FIRST_EVALUATION_SEED`], the default),
//! which nothing was tuned on. A seed draws the run's sensor errors and, with a `[randomize]`
//! table (see [`crate::randomize`]), its plant.
//!
//! Honest aggregation: per seed figures, and over seeds the median, p90 and worst of each figure
//! with `n_failed` and every failure's reason. A seed whose figure cannot be computed (never
//! reached 90 %, never converged, never arrived) is a failure and counts as the worst value in the
//! median, never dropped from it. A run in which a service restarted or a lockstep participant
//! was dropped is not a result: it is marked invalid, counts as failed, and fails the experiment
//! (non-zero exit) unless the file says `faults = true`.

use crate::config::{Mode, PipelineConfig};
use crate::error::{ConfigError, Error, Result};
use crate::metrics::{self, Evaluated, MetricSet, Sense};
use crate::randomize::{Draws, RandomizeSpec};
use crate::recording::{Recording, median, quantile};
use crate::run::{self, RunOptions, RunReport};
use indexmap::IndexMap;
use runtime::signals::ShutdownFlag;
use serde::Deserialize;
use serde_json::{Map, Value, json};
use stats::quantile_with_failures;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const EXPERIMENT_DIR: &str = "config/experiments";
/// Seeds from here on are evaluation seeds: no config value was tuned on them.
pub const FIRST_EVALUATION_SEED: u64 = 1001;
/// Tuning seeds start here (`--tuning`).
pub const FIRST_TUNING_SEED: u64 = 1;

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceOverride {
    /// Replaces the service's args.
    pub args: Option<Vec<String>>,
    /// Appended to the service's args.
    #[serde(default)]
    pub extra_args: Vec<String>,
    /// Flag -> value: replaces the value after the flag where the args have it, else appends
    /// both (so an overlay can set `--arm-model` whether or not the experiment gave one).
    #[serde(default)]
    pub set: IndexMap<String, String>,
    #[serde(default)]
    pub env: BTreeMap<String, String>,
}

/// `experiment --overlay FILE`: per-service overrides applied to every run after the experiment
/// file's and the variant's (`config/overlays/multibody-arms.toml` puts an experiment on the
/// multibody arms). A service the pipeline does not have is skipped; an overlay none of whose
/// services the pipeline has is an error.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Overlay {
    /// What the overlay is, for the report.
    pub description: String,
    pub services: IndexMap<String, ServiceOverride>,
    /// The file it was read from (errors and provenance name it).
    #[serde(skip)]
    pub path: PathBuf,
}

impl Overlay {
    pub fn load(path: &Path) -> std::result::Result<Self, ConfigError> {
        let mut o: Overlay = read_toml(path)?;
        o.path = path.to_path_buf();
        if o.services.is_empty() {
            return Err(ConfigError {
                file: path.to_path_buf(),
                line: None,
                key: String::new(),
                message: "no [services.NAME] table".into(),
            });
        }
        Ok(o)
    }

    /// Which plant and controllers a result is of, for `metrics.json` and `pipeline.json`: a
    /// multibody run must not read as one on the force sources.
    pub fn provenance(&self) -> Value {
        json!({"file": self.path.display().to_string(), "description": self.description})
    }
}

/// `path` read and parsed as `T`; a TOML error names the file and its line.
fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> std::result::Result<T, ConfigError> {
    let err = |line: Option<usize>, message: String| ConfigError {
        file: path.to_path_buf(),
        line,
        key: String::new(),
        message,
    };
    let src = std::fs::read_to_string(path).map_err(|e| err(None, format!("cannot read: {e}")))?;
    toml::from_str(&src).map_err(|e| {
        let line = e.span().map(|s| src[..s.start].lines().count().max(1));
        err(line, e.message().to_string())
    })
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
    /// First seed of the figures [default: FIRST_EVALUATION_SEED]; `--tuning` starts at 1.
    pub first_seed: Option<u64>,
    /// The experiment is about faults: restarts and dropped participants are its subject, not
    /// invalid runs.
    #[serde(default)]
    pub faults: bool,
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
    /// A randomized plant per seed.
    pub randomize: Option<RandomizeSpec>,
}

impl ExperimentFile {
    pub fn load(path: &Path) -> std::result::Result<Self, ConfigError> {
        let err = |line: Option<usize>, key: &str, message: String| ConfigError {
            file: path.to_path_buf(),
            line,
            key: key.to_string(),
            message,
        };
        let f: ExperimentFile = read_toml(path)?;
        if !(f.experiment.duration_s.is_finite() && f.experiment.duration_s > 0.0) {
            return Err(err(
                None,
                "experiment.duration_s",
                "must be positive".into(),
            ));
        }
        if f.experiment.seeds == Some(0) {
            return Err(err(
                None,
                "experiment.seeds",
                "= 0: an experiment needs at least one seed".into(),
            ));
        }
        if let Some(r) = &f.randomize {
            r.validate().map_err(|e| err(None, "", e))?;
        }
        if f.experiment.first_seed == Some(0) {
            return Err(err(
                None,
                "experiment.first_seed",
                "must be at least 1".into(),
            ));
        }
        if metrics::lookup(&f.experiment.metrics).is_none() {
            return Err(err(
                None,
                "experiment.metrics",
                format!(
                    "unknown metric set '{}' (known: {})",
                    f.experiment.metrics,
                    metrics::names().join(", ")
                ),
            ));
        }
        Ok(f)
    }
}

/// `NAME: description` of every experiment file.
pub fn list() -> Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    let dir = std::fs::read_dir(EXPERIMENT_DIR).map_err(Error::io(
        "listing (run from the repository root)",
        Path::new(EXPERIMENT_DIR),
    ))?;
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
    /// First seed; None: the file's `first_seed`, else [`FIRST_EVALUATION_SEED`] (or
    /// [`FIRST_TUNING_SEED`] with `tuning`).
    pub seed: Option<u64>,
    /// None: the experiment file's `seeds`, else 1.
    pub seeds: Option<u32>,
    /// Run on tuning seeds (from 1) instead of evaluation seeds.
    pub tuning: bool,
    pub out: Option<PathBuf>,
    pub progress: bool,
    /// An experiment file of the user's (instead of config/experiments/NAME.toml).
    pub file: Option<PathBuf>,
    pub hook: Option<RunHook>,
    /// `--overlay`: the overrides applied to every run.
    pub overlay: Option<Overlay>,
}

impl ExperimentOptions {
    /// The seeds of a run of `exp`.
    pub fn seeds_of(&self, exp: &ExperimentSection) -> Vec<u64> {
        let first = self.seed.unwrap_or(if self.tuning {
            FIRST_TUNING_SEED
        } else {
            exp.first_seed.unwrap_or(FIRST_EVALUATION_SEED)
        });
        let n = self.seeds.or(exp.seeds).unwrap_or(1).max(1);
        (0..n as u64).map(|i| first + i).collect()
    }
}

/// What an experiment produced.
#[derive(Debug)]
pub struct Outcome {
    pub dir: PathBuf,
    /// Runs that are not results (a service restarted, a participant was dropped): "label: why".
    pub invalid: Vec<String>,
    /// Seeds (over all variants) with a failure of any kind.
    pub n_failed: usize,
    /// The file says the experiment is about faults (invalid runs do not fail it).
    pub faults: bool,
}

impl Outcome {
    /// Whether the experiment failed as a whole (the CLI's non-zero exit).
    pub fn failed(&self) -> bool {
        !self.faults && !self.invalid.is_empty()
    }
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
) -> Result<()> {
    for (name, o) in overrides {
        let svc = cfg
            .services
            .iter_mut()
            .find(|s| &s.name == name)
            .ok_or_else(|| {
                Error::Config(ConfigError {
                    file: file.to_path_buf(),
                    line: None,
                    key: format!("services.{name}"),
                    message: "the pipeline has no such service".into(),
                })
            })?;
        override_service(svc, o);
    }
    Ok(())
}

fn override_service(svc: &mut crate::config::ServiceConfig, o: &ServiceOverride) {
    if let Some(a) = &o.args {
        svc.args = a.clone();
    }
    svc.args.extend(o.extra_args.iter().cloned());
    for (flag, value) in &o.set {
        match svc.args.iter().position(|a| a == flag) {
            Some(i) if i + 1 < svc.args.len() => svc.args[i + 1] = value.clone(),
            _ => svc.args.extend([flag.clone(), value.clone()]),
        }
    }
    for (k, v) in &o.env {
        svc.env.push((k.clone(), v.clone()));
    }
}

/// The overlay on one run's pipeline: the services it names that the pipeline has.
pub fn apply_overlay(cfg: &mut PipelineConfig, overlay: &Overlay) -> Result<()> {
    let mut matched = 0;
    for (name, o) in &overlay.services {
        if let Some(svc) = cfg.services.iter_mut().find(|s| &s.name == name) {
            override_service(svc, o);
            matched += 1;
        }
    }
    if matched == 0 {
        return Err(Error::Config(ConfigError {
            file: overlay.path.clone(),
            line: None,
            key: "services".into(),
            message: format!(
                "the pipeline has none of the overlay's services ({})",
                overlay
                    .services
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }));
    }
    Ok(())
}

/// One seed's run of one variant.
#[derive(Debug, Clone, Default)]
pub struct SeedRun {
    pub seed: u64,
    /// The drawn plant (randomized experiments).
    pub plant: Option<Draws>,
    pub figures: BTreeMap<String, f64>,
    /// Why figures of this seed are missing (metric errors, NaN figures).
    pub failures: Vec<String>,
    /// Why the run is not a result (service restarts, dropped participants), if so.
    pub invalid: Option<String>,
    /// The sensor errors the sim drew for this run (randomized experiments).
    pub sensor_errors: Option<Value>,
}

impl SeedRun {
    pub fn failed(&self) -> bool {
        self.invalid.is_some() || !self.failures.is_empty()
    }
}

/// The experiment file of `name` (or the user's `file`).
fn resolve(name: &str, file: Option<&Path>) -> Result<PathBuf> {
    if let Some(f) = file {
        return if f.exists() {
            Ok(f.to_path_buf())
        } else {
            Err(Error::invalid(format!(
                "experiment file {} does not exist",
                f.display()
            )))
        };
    }
    let file = PathBuf::from(EXPERIMENT_DIR).join(format!("{name}.toml"));
    if file.exists() {
        return Ok(file);
    }
    let known: Vec<String> = list()
        .unwrap_or_default()
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    Err(Error::invalid(format!(
        "no experiment '{name}' ({} does not exist); known: {}",
        file.display(),
        known.join(", ")
    )))
}

/// Runs an experiment; its outputs are written even when runs failed.
pub fn run(name: &str, opts: &ExperimentOptions, shutdown: &ShutdownFlag) -> Result<Outcome> {
    let file = resolve(name, opts.file.as_deref())?;
    let exp = ExperimentFile::load(&file)?;
    let mut metric = metrics::lookup(&exp.experiment.metrics).expect("validated");
    if let Some(h) = &opts.hook {
        if !h.applies_to.contains(&exp.experiment.metrics.as_str()) {
            return Err(Error::invalid(format!(
                "that option applies to experiments with metrics {}; '{name}' has '{}'",
                h.applies_to.join(" or "),
                exp.experiment.metrics
            )));
        }
        metric = metrics::lookup(h.metrics).ok_or_else(|| {
            Error::invalid(format!("the hook's metric set '{}' is unknown", h.metrics))
        })?;
    }
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("target/experiments").join(&exp.experiment.name));
    std::fs::create_dir_all(&out).map_err(Error::io("creating", &out))?;
    let variants = variants_of(&exp);
    let seeds = opts.seeds_of(&exp.experiment);
    let bar = opts
        .progress
        .then(|| progress_bar(variants.len() * seeds.len(), exp.experiment.duration_s));
    let mut results: BTreeMap<String, Vec<SeedRun>> = BTreeMap::new();
    let mut invalid = Vec::new();
    let mut run_index = 0u64;
    for v in &variants {
        for &seed in &seeds {
            if shutdown.requested() {
                return Err(Error::Interrupted);
            }
            let label = run_label(v, seed);
            if let Some(b) = &bar {
                b.set_message(format!("{} {label}", exp.experiment.name));
            }
            let base = run_index as f64 * exp.experiment.duration_s;
            let place = RunPlace {
                exp: &exp,
                file: &file,
                metric,
                hook: opts.hook.as_ref(),
                overlay: opts.overlay.as_ref(),
            };
            let (r, ev) = run_seed(
                &place,
                v,
                seed,
                run_index,
                &out.join("runs").join(&label),
                shutdown,
                bar.clone(),
                base,
            )?;
            if let Some(why) = &r.invalid {
                invalid.push(format!("{label}: {why}"));
                tracing::warn!("run {label} is not a result: {why}");
            }
            let first_of_variant = results.get(&v.name).is_none_or(|r| r.is_empty());
            if first_of_variant && let Some(ev) = ev {
                write_run_plots(&out, &v.name, &ev);
            }
            results.entry(v.name.clone()).or_default().push(r);
            run_index += 1;
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    write_outputs(&out, &exp, metric, &seeds, &results, opts.overlay.as_ref())?;
    let n_failed = results.values().flatten().filter(|r| r.failed()).count();
    Ok(Outcome {
        dir: out,
        invalid,
        n_failed,
        faults: exp.experiment.faults,
    })
}

/// The file's variants, or one unnamed variant.
fn variants_of(exp: &ExperimentFile) -> Vec<Variant> {
    if exp.variant.is_empty() {
        vec![Variant {
            name: String::new(),
            services: IndexMap::new(),
        }]
    } else {
        exp.variant.clone()
    }
}

/// The run folder's name: `seed<N>` or `<variant>-seed<N>`.
fn run_label(v: &Variant, seed: u64) -> String {
    if v.name.is_empty() {
        format!("seed{seed}")
    } else {
        format!("{}-seed{seed}", v.name)
    }
}

/// metrics.json, the distribution plot (5 seeds or more, or randomized plants), report.md.
fn write_outputs(
    out: &Path,
    exp: &ExperimentFile,
    metric: &MetricSet,
    seeds: &[u64],
    results: &BTreeMap<String, Vec<SeedRun>>,
    overlay: Option<&Overlay>,
) -> Result<()> {
    let mut json = aggregate(results, metric, &exp.experiment.aggregate);
    if let (Some(o), Some(m)) = (overlay, json.as_object_mut()) {
        m.insert("overlay".into(), o.provenance());
    }
    let metrics_json = out.join("metrics.json");
    std::fs::write(
        &metrics_json,
        serde_json::to_string_pretty(&json).expect("json"),
    )
    .map_err(Error::io("writing", &metrics_json))?;
    if seeds.len() >= 5 || exp.randomize.is_some() {
        write_distribution_plot(out, metric, results);
    }
    let md = report_md(exp, metric, &json, seeds, results, overlay);
    let report = out.join("report.md");
    std::fs::write(&report, md).map_err(Error::io("writing", &report))
}

fn progress_bar(runs: usize, duration_s: f64) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new((runs as f64 * duration_s * 10.0) as u64);
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} {msg} [{bar:40}] {percent}% sim, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b
}

fn write_run_plots(out: &Path, variant: &str, ev: &Evaluated) {
    for (stem, panels) in &ev.plots {
        let png = if variant.is_empty() {
            out.join(format!("{stem}.png"))
        } else {
            out.join(format!("{variant}_{stem}.png"))
        };
        if let Err(e) = crate::plot::line_plot(&png, panels) {
            tracing::warn!("plot {} not written: {e}", png.display());
        }
    }
}

/// The pipeline of one run: the file's and the variant's overrides, the seed, and the run's own
/// plant (the sim writes its resolved truth into the run folder; a randomized plant is drawn).
fn run_config(
    place: &RunPlace<'_>,
    v: &Variant,
    seed: u64,
    run_index: u64,
    run_dir: &Path,
) -> Result<(PipelineConfig, Option<Draws>)> {
    let (exp, file) = (place.exp, place.file);
    let mut cfg = PipelineConfig::load(Path::new(&exp.experiment.pipeline))?;
    cfg.mode = Mode::Lockstep;
    cfg.duration_s = exp.experiment.duration_s;
    cfg.seed = seed;
    cfg.domain = Some(format!("exp{}-{run_index}", std::process::id()));
    if let Some(r) = &exp.experiment.record {
        cfg.record = r.clone();
    }
    apply(&mut cfg, &exp.experiment.services, file)?;
    apply(&mut cfg, &v.services, file)?;
    if let Some(o) = place.overlay {
        apply_overlay(&mut cfg, o)?;
    }
    if let Some(h) = place.hook {
        for svc in &mut cfg.services {
            svc.args = (h.rewrite_args)(&svc.name, &svc.args);
        }
    }
    let draws = exp.randomize.as_ref().map(|r| r.draw(seed));
    let mut measured = None;
    if let (Some(spec), Some(d)) = (&exp.randomize, &draws) {
        let nominal = cfg
            .services
            .iter()
            .filter(|s| s.bin != "sim")
            .find_map(|s| arg_value(&s.args, "--chair"))
            .map(PathBuf::from);
        let (plant, m) =
            crate::randomize::write_run_files(spec, seed, d, nominal.as_deref(), run_dir)?;
        measured = m;
        if let Some(sim) = cfg.services.iter_mut().find(|s| s.bin == "sim") {
            sim.args.push("--plant".into());
            sim.args.push(plant.display().to_string());
            // A file left by an earlier run in this folder is not this run's.
            let errors = run_dir.join(SENSOR_ERRORS_FILE);
            let _ = std::fs::remove_file(&errors);
            sim.args.push("--sensor-errors-out".into());
            sim.args.push(errors.display().to_string());
        }
    }
    if let Some(m) = &measured {
        // The robot's services read the chair as measured, not the nominal default.
        for s in cfg.services.iter_mut().filter(|s| s.bin != "sim") {
            set_arg_value(&mut s.args, "--chair", &m.display().to_string());
        }
    }
    Ok((cfg, draws))
}

fn arg_value(args: &[String], flag: &str) -> Option<String> {
    args.iter()
        .position(|a| a == flag)
        .and_then(|i| args.get(i + 1).cloned())
}

fn set_arg_value(args: &mut [String], flag: &str, value: &str) {
    if let Some(i) = args.iter().position(|a| a == flag)
        && i + 1 < args.len()
    {
        args[i + 1] = value.to_string();
    }
}

/// Where a randomized run's sim writes the sensor errors it drew, in the run's folder.
const SENSOR_ERRORS_FILE: &str = "sensor_errors.json";

/// The mass error that this run's drawn sensor errors alone imply, and the estimator's own error
/// beyond it [% of the true mass]: the sensed handle force's x scale (mean of the hands) scales
/// the estimate up, the camera's scale (its acceleration) down. A perfect estimator reads
/// m (1 + s_force) / (1 + s_camera).
fn mass_error_split(figures: &BTreeMap<String, f64>, sensors: &Value) -> Option<(f64, f64)> {
    let m_true = figures.get("mass_true_kg").copied().filter(|m| *m > 0.0)?;
    let m_est = *figures.get("mass_est_kg")?;
    let sx = |hand: usize| sensors["hand_force_scale"][hand][0].as_f64();
    let force = (sx(0)? + sx(1)?) / 2.0;
    let camera = sensors["camera_scale"].as_f64()?;
    let expected = m_true * (1.0 + force) / (1.0 + camera);
    let split = (
        100.0 * (expected - m_true).abs() / m_true,
        100.0 * (m_est - expected).abs() / m_true,
    );
    (split.0.is_finite() && split.1.is_finite()).then_some(split)
}

/// Why a finished run is not a result, if it is not.
pub fn invalid_reason(report: &RunReport) -> Option<String> {
    let mut why = Vec::new();
    for (name, n) in &report.restarts {
        why.push(format!("'{name}' restarted {n} time(s)"));
    }
    for (name, d) in &report.failures {
        why.push(format!("'{name}' failed: {d}"));
    }
    if report.lockstep_dropped > 0 {
        why.push(format!(
            "the clock master dropped {} silent participant(s)",
            report.lockstep_dropped
        ));
    }
    if let Some(e) = &report.escalation {
        why.push(format!("safe stop: {e}"));
    }
    (!why.is_empty()).then(|| why.join("; "))
}

/// What every run of an experiment shares.
struct RunPlace<'a> {
    exp: &'a ExperimentFile,
    file: &'a Path,
    metric: &'static MetricSet,
    hook: Option<&'a RunHook>,
    overlay: Option<&'a Overlay>,
}

/// Runs one seed of one variant and evaluates it. Errors are the experiment's (it cannot go on);
/// a failing run is a [`SeedRun`] with its reasons.
#[allow(clippy::too_many_arguments)]
fn run_seed(
    place: &RunPlace<'_>,
    v: &Variant,
    seed: u64,
    run_index: u64,
    run_dir: &Path,
    shutdown: &ShutdownFlag,
    bar: Option<indicatif::ProgressBar>,
    base_s: f64,
) -> Result<(SeedRun, Option<Evaluated>)> {
    let (exp, metric) = (place.exp, place.metric);
    let (cfg, plant) = run_config(place, v, seed, run_index, run_dir)?;
    let report = match run::run(
        &cfg,
        shutdown,
        RunOptions {
            out_dir: run_dir.to_path_buf(),
            echo_logs: false,
            on_progress: Some(Box::new(move |sim_s| {
                if let Some(b) = &bar {
                    b.set_position(((base_s + sim_s) * 10.0) as u64);
                }
            })),
        },
    ) {
        Ok(r) => r,
        // A drawn plant the robot cannot hold (the multibody arms out of reach of its handles)
        // is this seed's failure, not the experiment's: the seeds after it still run.
        Err(Error::RefusedConfig { service, reason }) if plant.is_some() => {
            tracing::warn!("seed {seed}: the drawn plant was refused by {service}: {reason}");
            return Ok((
                SeedRun {
                    seed,
                    plant,
                    failures: vec![format!(
                        "the drawn plant was refused by {service}: {}",
                        reason.lines().last().unwrap_or("")
                    )],
                    ..Default::default()
                },
                None,
            ));
        }
        Err(e) => return Err(e),
    };
    if report.interrupted {
        return Err(Error::Interrupted);
    }
    let mut r = SeedRun {
        seed,
        plant,
        invalid: invalid_reason(&report),
        ..Default::default()
    };
    r.figures
        .insert("realtime_factor".into(), report.realtime_factor);
    if r.invalid.is_some() {
        return Ok((r, None));
    }
    let evaluated = report
        .recording
        .clone()
        .ok_or_else(|| Error::invalid("the experiment records nothing (no record topics)"))
        .and_then(|p| Recording::load(&p))
        .and_then(|(mut rec, damage)| match damage {
            Some(d) => Err(Error::recording(format!("damaged: {d}"))),
            None => {
                rec.seed = Some(seed);
                rec.context = place.hook.map(|h| h.context.clone());
                (metric.compute)(&rec, exp.experiment.duration_s)
            }
        });
    // Missing when the experiment draws no plant (or the sim did not start): no split then.
    r.sensor_errors = std::fs::read_to_string(run_dir.join(SENSOR_ERRORS_FILE))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    match evaluated {
        Ok(ev) => {
            for (k, v) in &ev.metrics {
                if !v.is_finite() && metric.sense(k) != Sense::Descriptive {
                    r.failures.push(metric.why_nan(k));
                }
                r.figures.insert(k.clone(), *v);
            }
            if let Some((sensor, own)) = r
                .sensor_errors
                .as_ref()
                .and_then(|e| mass_error_split(&r.figures, e))
            {
                r.figures.insert("mass_err_sensor_pct".into(), sensor);
                r.figures.insert("mass_err_own_pct".into(), own);
            }
            Ok((r, Some(ev)))
        }
        Err(e) => {
            r.failures.push(format!("metrics: {e}"));
            Ok((r, None))
        }
    }
}

fn num(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

/// The figures of one variant over its seeds (see the module docs for the rules).
pub fn aggregate_variant(
    runs: &[SeedRun],
    metric: &MetricSet,
    reducers: &BTreeMap<String, Reducer>,
) -> Map<String, Value> {
    let mut keys: Vec<String> = metric.rows.iter().map(|r| r.0.to_string()).collect();
    keys.extend(runs.iter().flat_map(|r| r.figures.keys().cloned()));
    keys.sort();
    keys.dedup();
    let mut m = Map::new();
    for k in &keys {
        let reducer = reducers.get(k).copied().unwrap_or(Reducer::Median);
        figure_statistics(k, runs, metric.sense(k), reducer, &mut m);
    }
    m.insert("n_seeds".into(), json!(runs.len()));
    m.insert(
        "n_failed".into(),
        json!(runs.iter().filter(|r| r.failed()).count()),
    );
    m.insert("failures".into(), Value::Array(failures_json(runs)));
    m.insert(
        "n_invalid".into(),
        json!(runs.iter().filter(|r| r.invalid.is_some()).count()),
    );
    m.insert("per_seed".into(), Value::Array(per_seed_json(runs)));
    m
}

/// One figure over the seeds: its center (the reducer's), and with several seeds its spread,
/// p90 and worst, where a seed without a finite figure counts as the worst value.
fn figure_statistics(
    k: &str,
    runs: &[SeedRun],
    sense: Sense,
    reducer: Reducer,
    m: &mut Map<String, Value>,
) {
    let valid: Vec<f64> = runs
        .iter()
        .filter(|r| r.invalid.is_none() || k == "realtime_factor")
        .filter_map(|r| r.figures.get(k))
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    // Every seed counts: a missing figure is the worst possible value.
    let worst_value = match sense {
        Sense::HigherBetter => f64::NEG_INFINITY,
        _ => f64::INFINITY,
    };
    let all: Vec<f64> = runs
        .iter()
        .map(|r| match r.figures.get(k) {
            Some(v) if v.is_finite() && (r.invalid.is_none() || k == "realtime_factor") => *v,
            _ => worst_value,
        })
        .collect();
    let center = match reducer {
        Reducer::Median if sense == Sense::Descriptive => median(&valid),
        Reducer::Median => quantile_with_failures(&all, 0.5),
        Reducer::Mean => valid.iter().sum::<f64>() / valid.len() as f64,
        Reducer::Sum => valid.iter().sum(),
        Reducer::Min => valid.iter().copied().fold(f64::NAN, f64::min),
        Reducer::Max => valid.iter().copied().fold(f64::NAN, f64::max),
    };
    m.insert(k.to_string(), num(center));
    if runs.len() > 1 {
        m.insert(
            format!("{k}_iqr"),
            num(quantile(&valid, 0.75) - quantile(&valid, 0.25)),
        );
        match sense {
            Sense::LowerBetter => {
                m.insert(format!("{k}_p90"), num(quantile_with_failures(&all, 0.9)));
                m.insert(
                    format!("{k}_worst"),
                    num(all.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
                );
            }
            Sense::HigherBetter => {
                m.insert(format!("{k}_p90"), num(quantile_with_failures(&all, 0.1)));
                m.insert(
                    format!("{k}_worst"),
                    num(all.iter().copied().fold(f64::INFINITY, f64::min)),
                );
            }
            Sense::Descriptive => {}
        }
    }
}

/// Every seed's failures and invalid runs, as {seed, reason}.
fn failures_json(runs: &[SeedRun]) -> Vec<Value> {
    let mut failures = Vec::new();
    for r in runs {
        if let Some(why) = &r.invalid {
            failures.push(json!({"seed": r.seed, "reason": format!("invalid run: {why}")}));
        }
        for why in &r.failures {
            failures.push(json!({"seed": r.seed, "reason": why}));
        }
    }
    failures
}

/// Every seed's figures, failures and drawn plant.
fn per_seed_json(runs: &[SeedRun]) -> Vec<Value> {
    runs.iter()
        .map(|r| {
            let figures: Map<String, Value> = r
                .figures
                .iter()
                .map(|(k, v)| (k.clone(), num(*v)))
                .collect();
            let mut e = json!({
                "seed": r.seed,
                "figures": figures,
                "failures": r.failures,
                "invalid": r.invalid,
            });
            if let Some(p) = &r.plant {
                e["plant"] = json!(p);
            }
            if let Some(x) = &r.sensor_errors {
                e["sensor_errors"] = x.clone();
            }
            e
        })
        .collect()
}

/// Every variant's figures; with variants, each under its name plus the overall realtime factor.
fn aggregate(
    results: &BTreeMap<String, Vec<SeedRun>>,
    metric: &MetricSet,
    reducers: &BTreeMap<String, Reducer>,
) -> Value {
    let mut top = Map::new();
    let rtf: Vec<f64> = results
        .values()
        .flatten()
        .filter_map(|r| r.figures.get("realtime_factor"))
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    for (variant, runs) in results {
        let m = aggregate_variant(runs, metric, reducers);
        if variant.is_empty() {
            top.extend(m);
        } else {
            top.insert(variant.clone(), Value::Object(m));
        }
    }
    if results.len() > 1 || results.keys().any(|k| !k.is_empty()) {
        top.insert("realtime_factor".into(), num(median(&rtf)));
    }
    Value::Object(top)
}

/// One PNG with the distribution over seeds of every graded figure, per variant.
fn write_distribution_plot(
    out: &Path,
    metric: &MetricSet,
    results: &BTreeMap<String, Vec<SeedRun>>,
) {
    let mut panels = Vec::new();
    for (key, paper, _) in metric.rows {
        if metric.sense(key) == Sense::Descriptive {
            continue;
        }
        let groups = results
            .iter()
            .map(|(variant, runs)| {
                let values: Vec<f64> = runs
                    .iter()
                    .filter(|r| r.invalid.is_none())
                    .filter_map(|r| r.figures.get(*key).copied())
                    .filter(|v| v.is_finite())
                    .collect();
                let failed = runs.len() - values.len();
                let name = if variant.is_empty() {
                    "runs"
                } else {
                    variant.as_str()
                };
                crate::plot::Group {
                    label: if failed > 0 {
                        format!("{name} ({failed} failed)")
                    } else {
                        name.to_string()
                    },
                    values,
                }
            })
            .collect();
        let reference = paper
            .trim_start_matches("<= ")
            .split_whitespace()
            .next()
            .and_then(|x| x.parse::<f64>().ok())
            .map(|x| (x, format!("paper: {paper}")));
        panels.push(crate::plot::StripPanel {
            title: key.to_string(),
            y_label: key.rsplit('_').next().unwrap_or("").to_string(),
            groups,
            reference,
        });
    }
    let png = out.join("distributions.png");
    if let Err(e) = crate::plot::strip_plot(&png, &panels) {
        tracing::warn!("plot {} not written: {e}", png.display());
    }
}

fn fmt(v: Option<&Value>) -> String {
    match v {
        Some(Value::Null) => "failed".into(),
        Some(x) => match x.as_f64() {
            Some(x) if x.abs() >= 100.0 => format!("{x:.1}"),
            Some(x) => format!("{x:.3}"),
            None => "n/a".into(),
        },
        None => "n/a".into(),
    }
}

fn report_md(
    exp: &ExperimentFile,
    metric: &metrics::MetricSet,
    json: &Value,
    seeds: &[u64],
    results: &BTreeMap<String, Vec<SeedRun>>,
    overlay: Option<&Overlay>,
) -> String {
    let mut s = report_intro(exp, seeds);
    if let Some(o) = overlay {
        s.push_str(&format!(
            "With the overlay `{}` on every run: {} (services {}).\n\n",
            o.path.display(),
            o.description,
            o.services.keys().cloned().collect::<Vec<_>>().join(", ")
        ));
    }
    s.push_str(&figure_table(exp, metric, json, seeds));
    s.push_str(&format!("\n{}\n", metric.notes));
    s.push_str(&failures_md(results));
    if let Some(spec) = &exp.randomize {
        s.push_str(&plants_md(spec));
    }
    s
}

/// What ran, on which seeds, and how to read the table.
fn report_intro(exp: &ExperimentFile, seeds: &[u64]) -> String {
    let e = &exp.experiment;
    let kind = if seeds.first().is_some_and(|s| *s >= FIRST_EVALUATION_SEED) {
        "evaluation seeds (no config value was tuned on them)"
    } else {
        "tuning seeds"
    };
    format!(
        "# Experiment `{}`\n\n{}\n\nPipeline `{}`, lockstep, {} s simulated, {kind} {:?}{}. Figures are measured from each run's own recording (`runs/*/record.jsonl`); with several seeds a cell reads `median [p90, worst]` over the seeds, where a seed whose figure could not be computed counts as the worst value (`failed` where the statistic lands on one).\n\n",
        e.name,
        e.description,
        e.pipeline,
        e.duration_s,
        seeds,
        if exp.randomize.is_some() {
            ", each seed on its own randomized plant (`[randomize]`; drawn values in `runs/*/plant.toml` and `metrics.json`)"
        } else {
            ""
        }
    )
}

/// The figures with the paper's values, per variant (`median [p90, worst]` over several seeds).
fn figure_table(
    exp: &ExperimentFile,
    metric: &metrics::MetricSet,
    json: &Value,
    seeds: &[u64],
) -> String {
    let mut s = String::new();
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
    let obj_of = |v: &Option<String>| match v {
        Some(n) => json.get(n),
        None => Some(json),
    };
    for &row in metric.optional_rows {
        let recorded = variants
            .iter()
            .any(|v| obj_of(v).and_then(|o| o.get(row.0)).is_some());
        if recorded {
            rows.push(row);
        }
    }
    rows.push((
        "realtime_factor",
        "-",
        "simulated seconds per wall-clock second of the whole pipeline",
    ));
    for (key, paper, def) in rows {
        s.push_str(&format!("| `{key}` | {paper} |"));
        for v in &variants {
            let obj = obj_of(v);
            let mut cell = fmt(obj.and_then(|o| o.get(key)));
            if seeds.len() > 1
                && metric.sense(key) != Sense::Descriptive
                && key != "realtime_factor"
            {
                cell.push_str(&format!(
                    " [{}, {}]",
                    fmt(obj.and_then(|o| o.get(format!("{key}_p90")))),
                    fmt(obj.and_then(|o| o.get(format!("{key}_worst"))))
                ));
            }
            s.push_str(&format!(" {cell} |"));
        }
        s.push_str(&format!(" {def} |\n"));
    }
    s.push_str("| `n_failed` / `n_seeds` | - |");
    for v in &variants {
        let obj = obj_of(v);
        s.push_str(&format!(
            " {} / {} |",
            fmt(obj.and_then(|o| o.get("n_failed"))),
            fmt(obj.and_then(|o| o.get("n_seeds")))
        ));
    }
    s.push_str(" seeds with a figure that could not be computed, or an invalid run |\n");
    s
}

/// Why seeds failed or are not results, if any did.
fn failures_md(results: &BTreeMap<String, Vec<SeedRun>>) -> String {
    let mut failures = String::new();
    for (variant, runs) in results {
        for r in runs {
            let tag = if variant.is_empty() {
                format!("seed {}", r.seed)
            } else {
                format!("{variant} seed {}", r.seed)
            };
            if let Some(why) = &r.invalid {
                failures.push_str(&format!("- {tag}: **invalid run** (not a result): {why}\n"));
            }
            for why in &r.failures {
                failures.push_str(&format!("- {tag}: {why}\n"));
            }
        }
    }
    if failures.is_empty() {
        failures
    } else {
        format!("\n## Failures\n\n{failures}")
    }
}

/// The distributions a randomized experiment draws its plants from.
fn plants_md(spec: &RandomizeSpec) -> String {
    let mut s = String::new();
    s.push_str("\n## Plants\n\nEach seed draws its plant:\n\n");
    for (k, d) in &spec.draw {
        let dist = match (d.uniform, d.normal) {
            (Some([lo, hi]), _) => format!("uniform [{lo}, {hi}]"),
            (_, Some([m, sd])) => format!("normal ({m}, {sd})"),
            _ => String::new(),
        };
        let times = d
            .times
            .as_ref()
            .map(|t| format!(" x `{t}`"))
            .unwrap_or_default();
        s.push_str(&format!("- `{k}`: {dist}{times}\n"));
    }
    s.push_str(&format!(
        "\nThe robot's services read the nominal files; a drawn chair geometry reaches them as measured (std {} m).\n",
        spec.measurement_std_m
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file_with(tag: &str, extra: &str) -> (PathBuf, std::result::Result<ExperimentFile, String>) {
        // One folder per file: tests run in parallel and one removes its folder when done.
        let dir = std::env::temp_dir().join(format!("exp-seeds-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(format!("{tag}.toml"));
        let src = format!(
            "[experiment]\nname = \"x\"\ndescription = \"d\"\npipeline = \"p.toml\"\n\
             duration_s = 1.0\nmetrics = \"{}\"\n{extra}\n",
            metrics::names()[0]
        );
        std::fs::write(&p, src).unwrap();
        let r = ExperimentFile::load(&p).map_err(|e| e.to_string());
        (p, r)
    }

    fn seed_run(seed: u64, figures: &[(&str, f64)]) -> SeedRun {
        SeedRun {
            seed,
            figures: figures.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn the_mass_error_splits_into_the_sensors_share_and_the_estimators() {
        let figures: BTreeMap<String, f64> = [("mass_true_kg", 100.0), ("mass_est_kg", 101.0)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        // Hands read 2 % and 4 % high, the camera 1 % high: a perfect estimator says 101.98 kg.
        let sensors = json!({
            "hand_force_scale": [[0.02, 0.0, 0.0], [0.04, 0.0, 0.0]],
            "camera_scale": 0.01,
        });
        let (sensor, own) = mass_error_split(&figures, &sensors).unwrap();
        let expected = 100.0 * 1.03 / 1.01;
        assert!((sensor - (expected - 100.0)).abs() < 1e-9, "{sensor}");
        assert!((own - (expected - 101.0)).abs() < 1e-9, "{own}");
        // Without the camera's scale (or any mass figure) there is no split.
        assert!(mass_error_split(&figures, &json!({"hand_force_scale": [[0.0], [0.0]]})).is_none());
        assert!(mass_error_split(&BTreeMap::new(), &sensors).is_none());
    }

    #[test]
    fn an_overlay_sets_flags_on_the_services_the_pipeline_has() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let overlay_path = root.join("config/overlays/multibody-arms.toml");
        let overlay = Overlay::load(&overlay_path).unwrap();
        let args_of = |cfg: &PipelineConfig, name: &str| {
            cfg.services
                .iter()
                .find(|s| s.name == name)
                .unwrap()
                .args
                .clone()
        };
        let mut push = PipelineConfig::load(&root.join("config/pipelines/push.toml")).unwrap();
        // A value the experiment already gave is replaced, not repeated.
        push.services
            .iter_mut()
            .find(|s| s.name == "sim")
            .unwrap()
            .args
            .extend(["--shoulder-behind-axle-m".to_string(), "0.5".to_string()]);
        apply_overlay(&mut push, &overlay).unwrap();
        let sim = args_of(&push, "sim");
        assert_eq!(arg_value(&sim, "--arm-model").as_deref(), Some("multibody"));
        assert_eq!(
            arg_value(&sim, "--shoulder-behind-axle-m").as_deref(),
            Some("0.40")
        );
        assert_eq!(
            sim.iter()
                .filter(|a| *a == "--shoulder-behind-axle-m")
                .count(),
            1,
            "{sim:?}"
        );
        assert_eq!(
            arg_value(&args_of(&push, "arm"), "--law").as_deref(),
            Some("joint")
        );
        assert_eq!(
            arg_value(&args_of(&push, "wrench"), "--source").as_deref(),
            Some("joints")
        );
        assert_eq!(
            arg_value(&args_of(&push, "pusher"), "--shoulder-to-axle-m").as_deref(),
            Some("0.40")
        );
        // The balance pipeline has no pusher: skipped. A pipeline with none of them: an error.
        let mut balance =
            PipelineConfig::load(&root.join("config/pipelines/balance.toml")).unwrap();
        apply_overlay(&mut balance, &overlay).unwrap();
        let unmatched = Overlay {
            description: "x".into(),
            services: [("no-such-service".to_string(), ServiceOverride::default())]
                .into_iter()
                .collect(),
            path: PathBuf::from("mine.toml"),
        };
        let e = apply_overlay(&mut balance, &unmatched).unwrap_err();
        assert!(
            e.to_string().contains("none of the overlay's services")
                && e.to_string().contains("mine.toml"),
            "{e}"
        );
        assert_eq!(
            overlay.provenance()["file"],
            json!(overlay_path.display().to_string())
        );
    }

    #[test]
    fn the_wrench_rows_are_in_a_pushing_table_only_when_the_run_recorded_them() {
        let (p, exp) = file_with("wrench-rows", "");
        let exp = exp.unwrap();
        let metric = metrics::lookup("push_step_loaded").unwrap();
        let with = json!({"t90_v_s": 1.1, "wrench_rms_err_n": 1.25, "wrench_bias_n": 0.5});
        let table = figure_table(&exp, metric, &with, &[1]);
        assert!(
            table.contains("| `wrench_rms_err_n` | - | 1.250 |"),
            "{table}"
        );
        assert!(table.contains("| `wrench_bias_n` | - | 0.500 |"), "{table}");
        let without = figure_table(&exp, metric, &json!({"t90_v_s": 1.1}), &[1]);
        assert!(!without.contains("wrench_"), "{without}");
        // Only a set that declares them shows them.
        let undeclared = metrics::lookup("balance_hold").unwrap();
        let other = figure_table(&exp, undeclared, &with, &[1]);
        assert!(!other.contains("wrench_"), "{other}");
        std::fs::remove_dir_all(p.parent().unwrap()).ok();
    }

    #[test]
    fn a_failed_seed_counts_as_the_worst_value_and_is_never_dropped() {
        let metric = metrics::lookup("push_step_loaded").unwrap();
        let mut runs = vec![
            seed_run(1, &[("t90_v_s", 1.0), ("mass_true_kg", 50.0)]),
            seed_run(2, &[("t90_v_s", 2.0), ("mass_true_kg", 60.0)]),
            seed_run(3, &[("t90_v_s", f64::NAN), ("mass_true_kg", 70.0)]),
        ];
        runs[2].failures.push(metric.why_nan("t90_v_s"));
        let m = aggregate_variant(&runs, metric, &BTreeMap::new());
        // Dropping the failure would give the median 1.5; counting it as the worst gives 2.0.
        assert_eq!(m["t90_v_s"], json!(2.0));
        assert_eq!(
            m["t90_v_s_p90"],
            Value::Null,
            "the p90 lands on the failure"
        );
        assert_eq!(m["t90_v_s_worst"], Value::Null);
        assert_eq!(m["n_seeds"], json!(3));
        assert_eq!(m["n_failed"], json!(1));
        let f = &m["failures"][0];
        assert_eq!(f["seed"], json!(3));
        assert!(
            f["reason"].as_str().unwrap().contains("never reached 90 %"),
            "{f}"
        );
        // A descriptive figure is a plain median over what exists, with no worst.
        assert_eq!(m["mass_true_kg"], json!(60.0));
        assert!(m.get("mass_true_kg_worst").is_none());
        assert_eq!(m["per_seed"][2]["figures"]["t90_v_s"], Value::Null);

        // An invalid run's figures are not results, whatever they are.
        let mut invalid = seed_run(4, &[("t90_v_s", 0.1), ("realtime_factor", 30.0)]);
        invalid.invalid = Some("'pusher' restarted 1 time(s)".into());
        runs.push(invalid);
        let m = aggregate_variant(&runs, metric, &BTreeMap::new());
        assert_eq!(m["n_failed"], json!(2));
        assert_eq!(m["n_invalid"], json!(1));
        // [1, 2, inf, inf]: the median is between 2 and a failure.
        assert_eq!(m["t90_v_s"], Value::Null);
        assert_eq!(
            m["realtime_factor"],
            json!(30.0),
            "the realtime factor is measured anyway"
        );

        // Higher is better: the worst is the smallest, a failure is -inf.
        let nav = metrics::lookup("navigation").unwrap();
        let runs = vec![
            seed_run(1, &[("min_clearance_m", 0.3)]),
            seed_run(2, &[("min_clearance_m", 0.1)]),
            seed_run(3, &[("min_clearance_m", 0.2)]),
        ];
        let m = aggregate_variant(&runs, nav, &BTreeMap::new());
        assert_eq!(m["min_clearance_m_worst"], json!(0.1));
        assert_eq!(m["min_clearance_m"], json!(0.2));
    }

    #[test]
    fn evaluation_seeds_by_default_tuning_seeds_on_request() {
        let (_, r) = file_with("eval", "seeds = 3");
        let exp = r.unwrap().experiment;
        let opts = |seed, tuning| ExperimentOptions {
            seed,
            seeds: None,
            tuning,
            out: None,
            progress: false,
            file: None,
            hook: None,
            overlay: None,
        };
        assert_eq!(opts(None, false).seeds_of(&exp), vec![1001, 1002, 1003]);
        assert_eq!(opts(None, true).seeds_of(&exp), vec![1, 2, 3]);
        assert_eq!(opts(Some(7), true).seeds_of(&exp), vec![7, 8, 9]);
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
