//! The `orchestrator` command line: one module per subcommand, each with its arguments and its
//! `main`.

mod clean;
mod experiment;
mod graph;
mod run;
mod status;
mod stop;
mod swap;

use clap::{Parser, Subcommand};
use runtime::signals::ShutdownFlag;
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
    Run(run::Args),
    /// Status of the running pipeline's services
    Status(status::Args),
    /// Stop the running pipeline safely (chair to rest, services in reverse order)
    Stop,
    /// Hot-swap one service for a new binary or new parameters while the rest runs
    Swap(swap::Args),
    /// Clean the iceoryx2 resources a crashed pipeline left in a domain (through the API)
    Clean,
    /// Run one of the paper's experiments (config/experiments/NAME.toml) in lockstep
    Experiment(experiment::Args),
    /// Print a pipeline's dataflow (who publishes and who reads each topic) after checking its
    /// wiring; or ARCHITECTURE.md's topic table
    Graph(graph::Args),
}

/// An error of the command line: printed, exit status 2.
fn fail(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("orchestrator: {msg}");
    ExitCode::from(2)
}

/// The domain of the pipeline a command talks to.
fn domain(cli_domain: Option<&str>) -> Result<runtime::Domain, ExitCode> {
    runtime::Domain::resolve(cli_domain).map_err(fail)
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    runtime::logging::init("orchestrator");
    let shutdown = match ShutdownFlag::install() {
        Ok(s) => s,
        Err(e) => return fail(format!("installing signal handlers: {e}")),
    };
    let d = cli.domain.as_deref();
    match cli
        .command
        .unwrap_or_else(|| Command::Run(run::Args::default()))
    {
        Command::Run(a) => run::main(a, d, &shutdown),
        Command::Status(a) => status::main(a, d),
        Command::Stop => stop::main(d),
        Command::Swap(a) => swap::main(a, d),
        Command::Clean => clean::main(d),
        Command::Experiment(a) => experiment::main(a, &shutdown),
        Command::Graph(a) => graph::main(a),
    }
}
