//! `orchestrator run [CONFIG]`: start a pipeline and supervise it until Ctrl-C, its duration or
//! its end.

use crate::config::{Mode, PipelineConfig};
use crate::run::{self, Overrides, RunOptions, RunReport};
use runtime::signals::ShutdownFlag;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline TOML
    #[arg(default_value = super::DEFAULT_PIPELINE)]
    pub config: PathBuf,
    /// Simulated time, as fast as the processes allow, deterministic
    #[arg(long, conflicts_with = "realtime")]
    pub lockstep: bool,
    /// Real time
    #[arg(long)]
    pub realtime: bool,
    /// Stop after this many seconds (simulated in lockstep); 0: until Ctrl-C
    #[arg(long)]
    pub duration: Option<f64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Directory for logs, settings and the recording [default: target/run/<domain>]
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Do not echo service logs (they are still stored)
    #[arg(long)]
    pub quiet: bool,
    /// Per-service overrides on the pipeline (as `experiment --overlay`), e.g.
    /// config/overlays/multibody-arms.toml: the 7-DoF multibody arms instead of the force sources
    #[arg(long)]
    pub overlay: Option<PathBuf>,
}

impl Default for Args {
    fn default() -> Self {
        Self {
            config: PathBuf::from(super::DEFAULT_PIPELINE),
            lockstep: false,
            realtime: false,
            duration: None,
            seed: None,
            out: None,
            quiet: false,
            overlay: None,
        }
    }
}

pub fn main(args: Args, cli_domain: Option<&str>, shutdown: &ShutdownFlag) -> ExitCode {
    let mut cfg = match PipelineConfig::load(&args.config) {
        Ok(c) => c,
        Err(e) => return super::fail(e),
    };
    if let Some(p) = &args.overlay {
        let applied = crate::experiment::Overlay::load(p)
            .map_err(crate::error::Error::from)
            .and_then(|o| crate::experiment::apply_overlay(&mut cfg, &o));
        if let Err(e) = applied {
            return super::fail(e);
        }
    }
    if args.duration.is_some_and(|d| !(d.is_finite() && d >= 0.0)) {
        return super::fail("--duration must be a non-negative number of seconds");
    }
    Overrides {
        domain: cli_domain.map(str::to_string),
        mode: if args.lockstep {
            Some(Mode::Lockstep)
        } else if args.realtime {
            Some(Mode::Realtime)
        } else {
            None
        },
        duration_s: args.duration,
        seed: args.seed,
    }
    .apply(&mut cfg);
    let domain_name = cfg
        .domain
        .clone()
        .unwrap_or_else(|| std::env::var("BALLBOT_DOMAIN").unwrap_or_else(|_| "ballbot".into()));
    let out = args
        .out
        .unwrap_or_else(|| PathBuf::from("target/run").join(&domain_name));
    println!(
        "orchestrator: pipeline '{}' ({} services, {}, domain '{}'); logs in {}",
        cfg.name,
        cfg.services.len(),
        cfg.mode.as_str(),
        domain_name,
        out.join("logs").display()
    );
    let opts = RunOptions {
        out_dir: out,
        echo_logs: !args.quiet,
        on_progress: None,
    };
    match run::run(&cfg, shutdown, opts) {
        Ok(r) => report(&r),
        Err(e) => super::fail(e),
    }
}

/// Prints how the run ended; its exit status: 3 after an escalation, 1 if a service failed.
fn report(r: &RunReport) -> ExitCode {
    let simulated = if r.sim_s > 0.0 {
        format!(", {:.1} s simulated (x{:.1})", r.sim_s, r.realtime_factor)
    } else {
        String::new()
    };
    let recorded = r
        .recording
        .as_ref()
        .map(|p| {
            format!(
                ", {} messages recorded to {}",
                r.recorded_messages,
                p.display()
            )
        })
        .unwrap_or_default();
    println!(
        "orchestrator: stopped after {:.1} s wall{simulated}{recorded}",
        r.wall_s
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
