//! `orchestrator status`: the running pipeline's services, as a table or JSON.

use shared_types::control::{ControlReply, ControlRequest, PipelineStatus};
use std::process::ExitCode;
use std::time::Duration;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Machine-readable: {"services": [{"name", "pid", "state", "restarts", ...}]}
    #[arg(long)]
    pub json: bool,
}

pub fn main(args: Args, cli_domain: Option<&str>) -> ExitCode {
    let d = match super::domain(cli_domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    let status =
        match runtime::control::request(&d, &ControlRequest::Status, Duration::from_secs(3)) {
            Ok(ControlReply::Status { status }) => status,
            Ok(other) => return super::fail(format!("unexpected answer {other:?}")),
            Err(e) => return super::fail(e),
        };
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&status).expect("status serializes")
        );
    } else {
        print_table(&status);
    }
    ExitCode::SUCCESS
}

fn print_table(st: &PipelineStatus) {
    println!(
        "pipeline '{}' on domain '{}' ({}), up {:.1} s",
        st.pipeline, st.domain, st.mode, st.uptime_s
    );
    println!(
        "{:<16} {:>8} {:<11} {:>8} {:>4} {:>9} {:>9} {:>9}",
        "service", "pid", "state", "restarts", "gen", "uptime_s", "rate_hz", "overruns"
    );
    for s in &st.services {
        println!(
            "{:<16} {:>8} {:<11} {:>8} {:>4} {:>9.1} {:>9.1} {:>9}",
            s.name,
            s.pid.map(|p| p.to_string()).unwrap_or("-".into()),
            s.state.as_str(),
            s.restarts,
            s.generation,
            s.uptime_s,
            s.rate_hz,
            s.overruns
        );
        if let Some(f) = &s.failure {
            println!("    failed: {f}");
        }
    }
}
