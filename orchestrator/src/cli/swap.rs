//! `orchestrator swap SERVICE`: hot-swap one service of the running pipeline and wait for the
//! outcome.

use std::process::ExitCode;
use std::time::Duration;

#[derive(clap::Args, Debug)]
pub struct Args {
    pub service: String,
    /// Replacement executable (default: the current one)
    #[arg(long)]
    pub bin: Option<String>,
    /// Parameter override for the new instance, passed as `--key value`
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

pub fn main(args: Args, cli_domain: Option<&str>) -> ExitCode {
    let d = match super::domain(cli_domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    let id = match runtime::control::start_swap(&d, &args.service, args.bin.as_deref(), &args.set) {
        Ok(Ok(id)) => id,
        Ok(Err(why)) => return super::fail(format!("swap refused: {why}")),
        Err(e) => return super::fail(e),
    };
    match runtime::control::wait_for_swap(&d, id, Duration::from_secs(30)) {
        Ok((true, msg)) => {
            println!("orchestrator: {msg}");
            ExitCode::SUCCESS
        }
        Ok((false, msg)) => {
            eprintln!("orchestrator: swap of '{}' {msg}", args.service);
            ExitCode::from(1)
        }
        Err(e) => super::fail(format!("during the swap: {e}")),
    }
}
