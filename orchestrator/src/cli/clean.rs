//! `orchestrator clean`: remove what a crashed pipeline left in its domain.

use std::process::ExitCode;

pub fn main(cli_domain: Option<&str>) -> ExitCode {
    let d = match super::domain(cli_domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    match d.cleanup_dead_nodes() {
        Ok(n) => println!(
            "orchestrator: cleaned {n} dead node(s) in domain '{}'",
            d.name()
        ),
        Err(e) => return super::fail(e),
    }
    match d.remove_all() {
        Ok(()) => {
            println!("orchestrator: domain '{}' is clean", d.name());
            ExitCode::SUCCESS
        }
        Err(e) => super::fail(e),
    }
}
