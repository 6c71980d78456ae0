//! The `orchestrator` command line.

use crate::config::{Mode, PipelineConfig};
use crate::experiment::{self, ExperimentOptions};
use crate::run::{self, Overrides, RunOptions};
use clap::{Parser, Subcommand};
use runtime::signals::ShutdownFlag;
use std::path::PathBuf;
use std::process::ExitCode;

/// Default pipeline: the full simulated pipeline in real time.
pub const DEFAULT_PIPELINE: &str = "config/pipeline.toml";

#[derive(Parser, Debug)]
#[command(name = "orchestrator", version, about = "Launch, supervise and evaluate the ballbot wheelchair-pushing pipeline")]
pub struct Cli {
    /// iceoryx2 domain (prefix) of the pipeline [default: the config's, else BALLBOT_DOMAIN, else "ballbot"]
    #[arg(long, global = true)]
    pub domain: Option<String>,
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Start a pipeline (default when no subcommand is given)
    Run {
        /// Pipeline TOML
        #[arg(default_value = DEFAULT_PIPELINE)]
        config: PathBuf,
        /// Simulated time, as fast as the processes allow, deterministic
        #[arg(long, conflicts_with = "realtime")]
        lockstep: bool,
        /// Real time
        #[arg(long)]
        realtime: bool,
        /// Stop after this many seconds (simulated in lockstep); 0: until Ctrl-C
        #[arg(long)]
        duration: Option<f64>,
        #[arg(long)]
        seed: Option<u64>,
        /// Directory for logs and the recording [default: target/run/<domain>]
        #[arg(long)]
        out: Option<PathBuf>,
        /// Do not echo service logs (they are still stored)
        #[arg(long)]
        quiet: bool,
    },
    /// Run one of the paper's experiments (config/experiments/NAME.toml) in lockstep
    Experiment {
        /// Experiment name
        #[arg(required_unless_present = "list")]
        name: Option<String>,
        /// List the experiments
        #[arg(long)]
        list: bool,
        /// First noise seed
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Number of seeds (seed, seed+1, ...): figures are medians with IQR
        #[arg(long, default_value_t = 1)]
        seeds: u32,
        /// Output directory [default: target/experiments/NAME]
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn fail(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("orchestrator: {msg}");
    ExitCode::from(2)
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    runtime::logging::init("orchestrator");
    let shutdown = match ShutdownFlag::install() {
        Ok(s) => s,
        Err(e) => return fail(format!("installing signal handlers: {e}")),
    };
    let command = cli.command.unwrap_or(Command::Run {
        config: PathBuf::from(DEFAULT_PIPELINE),
        lockstep: false,
        realtime: false,
        duration: None,
        seed: None,
        out: None,
        quiet: false,
    });
    match command {
        Command::Run { config, lockstep, realtime, duration, seed, out, quiet } => {
            let mut cfg = match PipelineConfig::load(&config) {
                Ok(c) => c,
                Err(e) => return fail(e),
            };
            let ov = Overrides {
                domain: cli.domain.clone(),
                mode: if lockstep { Some(Mode::Lockstep) } else if realtime { Some(Mode::Realtime) } else { None },
                duration_s: duration,
                seed,
            };
            if duration.is_some_and(|d| !(d.is_finite() && d >= 0.0)) {
                return fail("--duration must be a non-negative number of seconds");
            }
            ov.apply(&mut cfg);
            let domain_name = cfg.domain.clone().unwrap_or_else(|| std::env::var("BALLBOT_DOMAIN").unwrap_or_else(|_| "ballbot".into()));
            let out = out.unwrap_or_else(|| PathBuf::from("target/run").join(&domain_name));
            println!(
                "orchestrator: pipeline '{}' ({} services, {}, domain '{}'); logs in {}",
                cfg.name,
                cfg.services.len(),
                cfg.mode.as_str(),
                domain_name,
                out.join("logs").display()
            );
            match run::run(&cfg, &shutdown, RunOptions { out_dir: out, echo_logs: !quiet, on_progress: None }) {
                Ok(r) => {
                    println!(
                        "orchestrator: stopped after {:.1} s wall{}{}",
                        r.wall_s,
                        if r.sim_s > 0.0 { format!(", {:.1} s simulated (x{:.1})", r.sim_s, r.realtime_factor) } else { String::new() },
                        r.recording.as_ref().map(|p| format!(", {} messages recorded to {}", r.recorded_messages, p.display())).unwrap_or_default()
                    );
                    if r.failures.is_empty() {
                        ExitCode::SUCCESS
                    } else {
                        for (n, d) in &r.failures {
                            eprintln!("orchestrator: service '{n}' failed: {d}");
                        }
                        ExitCode::from(1)
                    }
                }
                Err(e) => fail(e),
            }
        }
        Command::Experiment { name, list, seed, seeds, out } => {
            if list {
                return match experiment::list() {
                    Ok(l) => {
                        for (n, d) in l {
                            println!("{n:<18} {d}");
                        }
                        ExitCode::SUCCESS
                    }
                    Err(e) => fail(e),
                };
            }
            let name = name.expect("required unless --list");
            if seeds == 0 {
                return fail("--seeds must be at least 1");
            }
            let opts = ExperimentOptions { seed, seeds, out, progress: true };
            match experiment::run(&name, &opts, &shutdown) {
                Ok(dir) => {
                    println!("{}", std::fs::read_to_string(dir.join("report.md")).unwrap_or_default());
                    println!("orchestrator: results in {}", dir.display());
                    ExitCode::SUCCESS
                }
                Err(e) => fail(e),
            }
        }
    }
}
