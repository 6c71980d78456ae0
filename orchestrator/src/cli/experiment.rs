//! `orchestrator experiment NAME`: run one of the paper's experiments in lockstep and report its
//! figures.

use crate::experiment::{self, ExperimentOptions};
use runtime::signals::ShutdownFlag;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Experiment name
    #[arg(required_unless_present_any = ["list", "file"])]
    pub name: Option<String>,
    /// List the experiments
    #[arg(long)]
    pub list: bool,
    /// First seed [default: the evaluation seeds, 1001 on (the file's `first_seed`); with
    /// --tuning, 1]
    #[arg(long)]
    pub seed: Option<u64>,
    /// Number of seeds (seed, seed+1, ...): figures are medians with p90, worst and failures
    /// [default: the experiment file's `seeds`, else 1]
    #[arg(long)]
    pub seeds: Option<u32>,
    /// Run on the tuning seeds (from 1), the ones config values are chosen on, instead of the
    /// evaluation seeds the reported figures come from
    #[arg(long)]
    pub tuning: bool,
    /// An experiment file of your own instead of config/experiments/NAME.toml
    #[arg(long)]
    pub file: Option<PathBuf>,
    /// Per-service overrides applied to every run after the experiment's (e.g.
    /// config/overlays/multibody-arms.toml: the 7-DoF multibody arms instead of the force sources);
    /// chaos: on its pipeline, for every orchestrator it starts
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Output directory [default: target/experiments/NAME]
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Navigation experiments: run on this map_server map (YAML beside its PGM) instead
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// With --map: start pose x,y,heading of O [default: the map's scenario TOML]
    #[arg(long, requires = "map", allow_hyphen_values = true)]
    pub start: Option<String>,
    /// With --map: goal pose x,y,heading of O [default: the map's scenario TOML]
    #[arg(long, requires = "map", allow_hyphen_values = true)]
    pub goal: Option<String>,
    /// chaos: seconds of faults (real time) [default: 120]
    #[arg(long)]
    pub duration: Option<f64>,
    /// chaos: seconds between faults [default: 2]
    #[arg(long)]
    pub fault_period: Option<f64>,
    /// chaos: how many of the faults are SIGSTOP hangs [default: 2]
    #[arg(long)]
    pub hangs: Option<usize>,
    /// chaos: do not kill the orchestrator
    #[arg(long)]
    pub keep_orchestrator: bool,
    /// chaos: the pipeline [default: the main job's, config/pipeline.toml]
    #[arg(long)]
    pub pipeline: Option<PathBuf>,
}

/// `experiment chaos`: real time, its own options.
fn chaos(args: Args, shutdown: &ShutdownFlag) -> ExitCode {
    let out = args
        .out
        .unwrap_or_else(|| PathBuf::from("target/experiments/chaos"));
    let mut o = crate::chaos::ChaosOptions::new(out);
    if let Some(d) = args.duration {
        o.duration_s = d;
    }
    if let Some(p) = args.fault_period {
        o.fault_period_s = p;
    }
    if let Some(h) = args.hangs {
        o.hangs = h;
    }
    if let Some(p) = args.pipeline {
        o.pipeline = p;
    }
    o.overlay = args.overlay;
    o.kill_orchestrator = !args.keep_orchestrator;
    o.seed = args.seed.unwrap_or(if args.tuning { 1 } else { 1001 });
    match crate::chaos::run(&o, shutdown) {
        Ok(_) => {
            println!(
                "{}",
                std::fs::read_to_string(o.out.join("report.md")).unwrap_or_default()
            );
            println!("orchestrator: results in {}", o.out.display());
            ExitCode::SUCCESS
        }
        Err(e) => super::fail(e),
    }
}

pub fn main(args: Args, shutdown: &ShutdownFlag) -> ExitCode {
    if args.list {
        return match experiment::list() {
            Ok(l) => {
                for (n, d) in l {
                    println!("{n:<18} {d}");
                }
                println!(
                    "{:<18} real time: the main job with a random service SIGKILLed every 2 s, hangs and an orchestrator kill",
                    "chaos"
                );
                ExitCode::SUCCESS
            }
            Err(e) => super::fail(e),
        };
    }
    if args.name.as_deref() == Some("chaos") {
        return chaos(args, shutdown);
    }
    if args.duration.is_some() || args.fault_period.is_some() || args.hangs.is_some() {
        return super::fail(
            "--duration, --fault-period and --hangs are options of `experiment chaos`",
        );
    }
    if args.seeds == Some(0) {
        return super::fail("--seeds must be at least 1");
    }
    if args.seed == Some(0) {
        return super::fail("--seed must be at least 1");
    }
    let hook = match &args.map {
        Some(m) => match crate::metrics::navigation::user_map_hook(
            m,
            args.start.as_deref(),
            args.goal.as_deref(),
        ) {
            Ok(h) => Some(h),
            Err(e) => return super::fail(e),
        },
        None => None,
    };
    let overlay = match &args.overlay {
        Some(p) => match experiment::Overlay::load(p) {
            Ok(o) => Some(o),
            Err(e) => return super::fail(e),
        },
        None => None,
    };
    let opts = ExperimentOptions {
        overlay,
        seed: args.seed,
        seeds: args.seeds,
        tuning: args.tuning,
        out: args.out,
        progress: true,
        file: args.file,
        hook,
    };
    let name = args.name.unwrap_or_default();
    match experiment::run(&name, &opts, shutdown) {
        Ok(o) => {
            println!(
                "{}",
                std::fs::read_to_string(o.dir.join("report.md")).unwrap_or_default()
            );
            println!("orchestrator: results in {}", o.dir.display());
            if o.n_failed > 0 {
                eprintln!(
                    "orchestrator: {} seed run(s) failed; their reasons are in report.md and metrics.json",
                    o.n_failed
                );
            }
            if o.failed() {
                return super::fail(format!(
                    "{} run(s) are not results, so the experiment failed: {}",
                    o.invalid.len(),
                    o.invalid.join("; ")
                ));
            }
            ExitCode::SUCCESS
        }
        Err(e) => super::fail(e),
    }
}
