//! The example service in a pipeline: the orchestrator finds its binary, the wiring check accepts
//! it in place of the EKF, and on the loaded chair its mass estimate leaves the 60 kg prior for
//! the chair's mass (read from the recording's truth topic, which only the test sees).

use e2e_tests::{Scratch, TestDomain, bin};
use orchestrator::recording::Recording;
use std::time::Duration;

#[test]
fn the_estimator_replaces_the_ekf_in_a_pipeline_and_finds_the_loaded_chairs_mass() {
    // Built by `cargo test --workspace`; this package's own binary is built for its tests.
    assert!(std::path::Path::new(env!("CARGO_BIN_EXE_mass-rls")).is_file());
    let _ = bin("orchestrator");
    let scratch = Scratch::new("mass-rls");
    let mut d = TestDomain::new("massrls");
    let log = scratch.0.join("orchestrator.log");
    let out = scratch.0.join("run");
    let pid = d.spawn_orchestrator(
        &[
            "run",
            "config/pipelines/example-mass-rls.toml",
            "--lockstep",
            "--duration",
            "14",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ],
        &log,
    );
    let status = d.wait(pid, Duration::from_secs(300));
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.is_some_and(|s| s.success()), "orchestrator:\n{text}");
    let (rec, damage) = Recording::load(&out.join("record.jsonl")).expect("the recording");
    assert!(damage.is_none(), "{damage:?}");
    let truth = rec.topic("truth/chair");
    let m_true = truth
        .last()
        .and_then(|(_, m)| m["mass_kg"].as_f64())
        .expect("truth mass");
    let params = rec.topic("chair/params");
    assert!(
        params.len() > 1000,
        "{} chair/params messages",
        params.len()
    );
    let m_hat = params
        .last()
        .and_then(|(_, m)| m["mass_kg"].as_f64())
        .unwrap();
    let used = params
        .last()
        .and_then(|(_, m)| m["excitation"].as_f64())
        .unwrap();
    assert!(used > 100.0, "only {used} samples used");
    let (err, prior_err) = ((m_hat - m_true).abs(), (60.0 - m_true).abs());
    eprintln!("mass-rls: {m_hat:.1} kg for the chair's {m_true:.1} kg from {used} samples");
    assert!(
        err < 0.2 * m_true && err < 0.6 * prior_err,
        "mass estimate {m_hat:.1} kg against the chair's {m_true:.1} kg (prior 60 kg)"
    );
    // The settings it ran with are in the run folder, as for every service.
    assert!(out.join("settings/mass-rls.json").is_file());
}
