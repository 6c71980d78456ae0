//! `orchestrator stop`: ask the running pipeline to stop safely.

use shared_types::control::ControlRequest;
use std::process::ExitCode;
use std::time::Duration;

pub fn main(cli_domain: Option<&str>) -> ExitCode {
    let d = match super::domain(cli_domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    match runtime::control::request(&d, &ControlRequest::Stop, Duration::from_secs(3)) {
        Ok(_) => {
            println!("orchestrator: stop requested on domain '{}'", d.name());
            ExitCode::SUCCESS
        }
        Err(e) => super::fail(e),
    }
}
