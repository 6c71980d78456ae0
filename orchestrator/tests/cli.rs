//! The orchestrator's command line (this integration test also makes `cargo test` build every
//! executable of the package, which the end-to-end tests in `tests/` start).

use std::process::Command;

#[test]
fn help_lists_subcommands() {
    let out = Command::new(env!("CARGO_BIN_EXE_orchestrator"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success());
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(s.contains("run") && s.contains("experiment"), "{s}");
}

#[test]
fn unknown_experiment_names_the_known_ones() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_orchestrator"))
        .args(["experiment", "nope"])
        .current_dir(root)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let s = String::from_utf8_lossy(&out.stderr);
    assert!(
        s.contains("no experiment 'nope'") && s.contains("stub-balance"),
        "{s}"
    );
}
