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
#[command(
    name = "orchestrator",
    version,
    about = "Launch, supervise and evaluate the ballbot wheelchair-pushing pipeline"
)]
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
    /// Status of the running pipeline's services
    Status {
        /// Machine-readable: {"services": [{"name", "pid", "state", "restarts", ...}]}
        #[arg(long)]
        json: bool,
    },
    /// Stop the running pipeline safely (chair to rest, services in reverse order)
    Stop,
    /// Hot-swap one service for a new binary or new parameters while the rest runs
    Swap {
        service: String,
        /// Replacement executable (default: the current one)
        #[arg(long)]
        bin: Option<String>,
        /// Parameter override for the new instance, passed as `--key value`
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// Clean the iceoryx2 resources a crashed pipeline left in a domain (through the API)
    Clean,
    /// Run one of the paper's experiments (config/experiments/NAME.toml) in lockstep
    Experiment {
        /// Experiment name
        #[arg(required_unless_present_any = ["list", "file"])]
        name: Option<String>,
        /// List the experiments
        #[arg(long)]
        list: bool,
        /// First seed [default: the evaluation seeds, 1001 on (the file's `first_seed`); with
        /// --tuning, 1]
        #[arg(long)]
        seed: Option<u64>,
        /// Number of seeds (seed, seed+1, ...): figures are medians with p90, worst and failures
        /// [default: the experiment file's `seeds`, else 1]
        #[arg(long)]
        seeds: Option<u32>,
        /// Run on the tuning seeds (from 1), the ones config values are chosen on, instead of the
        /// evaluation seeds the reported figures come from
        #[arg(long)]
        tuning: bool,
        /// An experiment file of your own instead of config/experiments/NAME.toml
        #[arg(long)]
        file: Option<PathBuf>,
        /// Output directory [default: target/experiments/NAME]
        #[arg(long)]
        out: Option<PathBuf>,
        /// Navigation experiments: run on this map_server map (YAML beside its PGM) instead
        #[arg(long)]
        map: Option<PathBuf>,
        /// With --map: start pose x,y,heading of O [default: the map's scenario TOML]
        #[arg(long, requires = "map", allow_hyphen_values = true)]
        start: Option<String>,
        /// With --map: goal pose x,y,heading of O [default: the map's scenario TOML]
        #[arg(long, requires = "map", allow_hyphen_values = true)]
        goal: Option<String>,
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
    let domain = || runtime::Domain::resolve(cli.domain.as_deref());
    match command {
        Command::Status { json } => {
            let d = match domain() {
                Ok(d) => d,
                Err(e) => return fail(e),
            };
            match runtime::control::request(
                &d,
                r#"{"cmd":"status"}"#,
                std::time::Duration::from_secs(3),
            ) {
                Ok(r) => {
                    let v: serde_json::Value = serde_json::from_str(&r).unwrap_or_default();
                    let st = &v["status"];
                    if json {
                        println!("{}", serde_json::to_string_pretty(st).unwrap_or_default());
                    } else {
                        println!(
                            "pipeline '{}' on domain '{}' ({}), up {:.1} s",
                            st["pipeline"].as_str().unwrap_or("?"),
                            st["domain"].as_str().unwrap_or("?"),
                            st["mode"].as_str().unwrap_or("?"),
                            st["uptime_s"].as_f64().unwrap_or(0.0)
                        );
                        println!(
                            "{:<16} {:>8} {:<11} {:>8} {:>4} {:>9} {:>9} {:>9}",
                            "service",
                            "pid",
                            "state",
                            "restarts",
                            "gen",
                            "uptime_s",
                            "rate_hz",
                            "overruns"
                        );
                        for s in st["services"].as_array().cloned().unwrap_or_default() {
                            println!(
                                "{:<16} {:>8} {:<11} {:>8} {:>4} {:>9.1} {:>9.1} {:>9}",
                                s["name"].as_str().unwrap_or("?"),
                                s["pid"]
                                    .as_u64()
                                    .map(|p| p.to_string())
                                    .unwrap_or("-".into()),
                                s["state"].as_str().unwrap_or("?"),
                                s["restarts"].as_u64().unwrap_or(0),
                                s["generation"].as_u64().unwrap_or(0),
                                s["uptime_s"].as_f64().unwrap_or(0.0),
                                s["rate_hz"].as_f64().unwrap_or(0.0),
                                s["overruns"].as_u64().unwrap_or(0)
                            );
                            if let Some(f) = s["failure"].as_str() {
                                println!("    failed: {f}");
                            }
                        }
                    }
                    ExitCode::SUCCESS
                }
                Err(e) => fail(e),
            }
        }
        Command::Stop => {
            let d = match domain() {
                Ok(d) => d,
                Err(e) => return fail(e),
            };
            match runtime::control::request(
                &d,
                r#"{"cmd":"stop"}"#,
                std::time::Duration::from_secs(3),
            ) {
                Ok(_) => {
                    println!("orchestrator: stop requested on domain '{}'", d.name());
                    ExitCode::SUCCESS
                }
                Err(e) => fail(e),
            }
        }
        Command::Swap { service, bin, set } => {
            let d = match domain() {
                Ok(d) => d,
                Err(e) => return fail(e),
            };
            let req =
                serde_json::json!({"cmd": "swap", "service": service, "bin": bin, "set": set})
                    .to_string();
            let r = match runtime::control::request(&d, &req, std::time::Duration::from_secs(3)) {
                Ok(r) => r,
                Err(e) => return fail(e),
            };
            let v: serde_json::Value = serde_json::from_str(&r).unwrap_or_default();
            let Some(id) = v["swap_id"].as_u64() else {
                return fail(format!(
                    "swap refused: {}",
                    v["error"].as_str().unwrap_or(&r)
                ));
            };
            let t0 = std::time::Instant::now();
            loop {
                std::thread::sleep(std::time::Duration::from_millis(50));
                let q = serde_json::json!({"cmd": "swap_status", "swap_id": id}).to_string();
                let r = match runtime::control::request(&d, &q, std::time::Duration::from_secs(3)) {
                    Ok(r) => r,
                    Err(e) => return fail(format!("lost the orchestrator during the swap: {e}")),
                };
                let v: serde_json::Value = serde_json::from_str(&r).unwrap_or_default();
                if v["done"].as_bool() == Some(true) {
                    let msg = v["message"].as_str().unwrap_or("");
                    return if v["swapped"].as_bool() == Some(true) {
                        println!("orchestrator: {msg}");
                        ExitCode::SUCCESS
                    } else {
                        eprintln!("orchestrator: swap of '{service}' {msg}");
                        ExitCode::from(1)
                    };
                }
                if t0.elapsed() > std::time::Duration::from_secs(30) {
                    return fail("the swap did not finish within 30 s");
                }
            }
        }
        Command::Clean => {
            let d = match domain() {
                Ok(d) => d,
                Err(e) => return fail(e),
            };
            match d.cleanup_dead_nodes() {
                Ok(n) => println!(
                    "orchestrator: cleaned {n} dead node(s) in domain '{}'",
                    d.name()
                ),
                Err(e) => return fail(e),
            }
            match d.remove_all() {
                Ok(()) => {
                    println!("orchestrator: domain '{}' is clean", d.name());
                    ExitCode::SUCCESS
                }
                Err(e) => fail(e),
            }
        }
        Command::Run {
            config,
            lockstep,
            realtime,
            duration,
            seed,
            out,
            quiet,
        } => {
            let mut cfg = match PipelineConfig::load(&config) {
                Ok(c) => c,
                Err(e) => return fail(e),
            };
            let ov = Overrides {
                domain: cli.domain.clone(),
                mode: if lockstep {
                    Some(Mode::Lockstep)
                } else if realtime {
                    Some(Mode::Realtime)
                } else {
                    None
                },
                duration_s: duration,
                seed,
            };
            if duration.is_some_and(|d| !(d.is_finite() && d >= 0.0)) {
                return fail("--duration must be a non-negative number of seconds");
            }
            ov.apply(&mut cfg);
            let domain_name = cfg.domain.clone().unwrap_or_else(|| {
                std::env::var("BALLBOT_DOMAIN").unwrap_or_else(|_| "ballbot".into())
            });
            let out = out.unwrap_or_else(|| PathBuf::from("target/run").join(&domain_name));
            println!(
                "orchestrator: pipeline '{}' ({} services, {}, domain '{}'); logs in {}",
                cfg.name,
                cfg.services.len(),
                cfg.mode.as_str(),
                domain_name,
                out.join("logs").display()
            );
            match run::run(
                &cfg,
                &shutdown,
                RunOptions {
                    out_dir: out,
                    echo_logs: !quiet,
                    on_progress: None,
                },
            ) {
                Ok(r) => {
                    println!(
                        "orchestrator: stopped after {:.1} s wall{}{}",
                        r.wall_s,
                        if r.sim_s > 0.0 {
                            format!(", {:.1} s simulated (x{:.1})", r.sim_s, r.realtime_factor)
                        } else {
                            String::new()
                        },
                        r.recording
                            .as_ref()
                            .map(|p| format!(
                                ", {} messages recorded to {}",
                                r.recorded_messages,
                                p.display()
                            ))
                            .unwrap_or_default()
                    );
                    if let Some(e) = &r.escalation {
                        eprintln!("orchestrator: safe stop after escalation: {e}");
                        ExitCode::from(3)
                    } else if r.failures.is_empty() {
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
        Command::Experiment {
            name,
            list,
            seed,
            seeds,
            tuning,
            file,
            out,
            map,
            start,
            goal,
        } => {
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
            let name = name.unwrap_or_default();
            if seeds == Some(0) {
                return fail("--seeds must be at least 1");
            }
            if seed == Some(0) {
                return fail("--seed must be at least 1");
            }
            let hook = match &map {
                Some(m) => match crate::metrics::navigation::user_map_hook(
                    m,
                    start.as_deref(),
                    goal.as_deref(),
                ) {
                    Ok(h) => Some(h),
                    Err(e) => return fail(e),
                },
                None => None,
            };
            let opts = ExperimentOptions {
                seed,
                seeds,
                tuning,
                out,
                progress: true,
                file,
                hook,
            };
            match experiment::run(&name, &opts, &shutdown) {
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
                        return fail(format!(
                            "{} run(s) are not results, so the experiment failed: {}",
                            o.invalid.len(),
                            o.invalid.join("; ")
                        ));
                    }
                    ExitCode::SUCCESS
                }
                Err(e) => fail(e),
            }
        }
    }
}
