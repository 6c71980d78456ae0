//! The experiment runner end to end (real processes, lockstep, the stub pipeline): a run in which a
//! service crashed and was restarted is not a result. It is marked invalid in metrics.json and
//! report.md, it counts as a failed seed, and the experiment exits non-zero unless its file says
//! it is about faults.

use e2e_tests::{Scratch, orchestrator, workspace_root};
use std::path::Path;
use std::time::Duration;

/// An experiment file on the stub pipeline whose controller crashes after `crash_cycles` of its
/// own 500 Hz cycles (every instance: the supervisor's restarts crash too). Cycles, not wall
/// time: a fast machine ran the 6 s in 0.18 s, before a 300 ms crash was due.
fn write_experiment(dir: &Path, faults: bool, crash_cycles: u64) -> std::path::PathBuf {
    let p = dir.join(format!("crashing-{faults}.toml"));
    std::fs::write(
        &p,
        format!(
            "[experiment]\nname = \"crashing\"\ndescription = \"stub controller crashes mid-run\"\n\
             pipeline = \"config/stub.toml\"\nduration_s = 6.0\nmetrics = \"stub_balance\"\n\
             seeds = 2\nfaults = {faults}\n\n\
             [experiment.services.stub-controller]\nextra_args = [\"--crash-after-cycles\", \"{crash_cycles}\"]\n"
        ),
    )
    .unwrap();
    p
}

fn metrics(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
}

/// `orchestrator experiment --file FILE --out OUT EXTRA...`: (status, stdout, stderr).
fn run_experiment(
    file: &Path,
    out: &Path,
    extra: &[&str],
    timeout: Duration,
) -> (std::process::ExitStatus, String, String) {
    let mut args = vec![
        "experiment",
        "--file",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    orchestrator(&args, timeout)
}

#[test]
fn a_restart_mid_run_fails_the_experiment_unless_it_is_about_faults() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let scratch = Scratch::new("exp-restart");
    let file = write_experiment(&scratch.0, false, 1000);
    let out = scratch.0.join("out");
    let (status, stdout, stderr) = run_experiment(&file, &out, &[], Duration::from_secs(300));
    assert!(
        !status.success(),
        "a run that lost its controller must fail the experiment\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    assert!(stderr.contains("not results"), "{stderr}");
    let m = metrics(&out);
    assert_eq!(m["n_seeds"], 2, "{m}");
    assert_eq!(m["n_invalid"], 2, "{m}");
    assert_eq!(m["n_failed"], 2, "{m}");
    let reasons: Vec<String> = m["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["reason"].as_str().unwrap().to_string())
        .collect();
    assert!(
        reasons
            .iter()
            .all(|r| r.starts_with("invalid run") && r.contains("stub-controller")),
        "{reasons:?}"
    );
    // The clock master waits for the dead controller's acknowledgement (up to the lockstep
    // timeout, longer than the health deadline) while staying healthy: it is not taken for hung.
    assert!(
        reasons.iter().all(|r| !r.contains("'stub-plant'")),
        "the master was restarted: {reasons:?}"
    );
    // Evaluation seeds by default; nothing of an invalid run counts as a figure.
    assert_eq!(m["per_seed"][0]["seed"], 1001, "{m}");
    assert!(m["max_lean_deg"].is_null(), "{m}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("**invalid run**"), "{report}");

    // The same file about faults: the runs are still marked, the experiment does not fail.
    let file = write_experiment(&scratch.0, true, 1000);
    let out = scratch.0.join("out-faults");
    let (status, _, stderr) =
        run_experiment(&file, &out, &["--seeds", "1"], Duration::from_secs(300));
    assert!(status.success(), "{stderr}");
    assert_eq!(metrics(&out)["n_invalid"], 1);

    // Without the fault the same experiment passes: the test is about the restart, not the plant.
    let file = write_experiment(&scratch.0, false, 1_000_000);
    let out = scratch.0.join("out-clean");
    let (status, _, stderr) = run_experiment(
        &file,
        &out,
        &["--seeds", "1", "--tuning"],
        Duration::from_secs(300),
    );
    assert!(status.success(), "{stderr}");
    let m = metrics(&out);
    assert_eq!(
        (m["n_invalid"].clone(), m["n_failed"].clone()),
        (0.into(), 0.into())
    );
    assert_eq!(
        m["per_seed"][0]["seed"], 1,
        "--tuning runs the tuning seeds"
    );
}

#[test]
fn each_seed_draws_its_plant_and_the_robot_gets_only_the_measured_geometry() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let scratch = Scratch::new("exp-randomize");
    let file = scratch.0.join("random-hold.toml");
    std::fs::write(
        &file,
        "[experiment]\nname = \"random-hold\"\ndescription = \"standing on drawn plants\"\n\
         pipeline = \"config/pipelines/balance.toml\"\nduration_s = 2.0\nmetrics = \"balance_hold\"\n\
         seeds = 2\n\n[randomize]\nmeasurement_std_m = 0.005\n[randomize.draw]\n\
         \"load.mass_kg\" = { uniform = [20.0, 30.0] }\n\
         \"geometry.handle_spacing_m\" = { uniform = [0.40, 0.50] }\n",
    )
    .unwrap();
    let out = scratch.0.join("out");
    let (status, stdout, stderr) = run_experiment(&file, &out, &[], Duration::from_secs(300));
    assert!(status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    let m = metrics(&out);
    let mut masses = Vec::new();
    for s in m["per_seed"].as_array().unwrap() {
        let seed = s["seed"].as_u64().unwrap();
        let mass = s["plant"]["load.mass_kg"].as_f64().unwrap();
        let spacing = s["plant"]["geometry.handle_spacing_m"].as_f64().unwrap();
        assert!((20.0..=30.0).contains(&mass), "{mass}");
        let run = out.join(format!("runs/seed{seed}"));
        // The sim ran the drawn plant ...
        let settings: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("settings/sim.json")).unwrap())
                .unwrap();
        assert_eq!(settings["plant"]["chair"]["mass_kg"].as_f64(), Some(mass));
        assert_eq!(
            settings["plant"]["geometry"]["handle_spacing_m"].as_f64(),
            Some(spacing)
        );
        // ... and the robot's services read the chair as measured, not the truth.
        let measured: toml::Table =
            toml::from_str(&std::fs::read_to_string(run.join("chair_measured.toml")).unwrap())
                .unwrap();
        let seen = measured["geometry"]["handle_spacing_m"].as_float().unwrap();
        assert!(
            seen != spacing && (seen - spacing).abs() < 0.03,
            "{seen} vs {spacing}"
        );
        // The sensor errors the sim drew are in the run's folder and in metrics.json.
        let drawn: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("sensor_errors.json")).unwrap())
                .unwrap();
        assert!(drawn["camera_scale"].as_f64().is_some(), "{drawn}");
        assert_eq!(s["sensor_errors"], drawn);
        let wrench_log = std::fs::read_to_string(run.join("logs/wrench.log")).unwrap();
        let command = wrench_log.lines().next().unwrap_or("");
        assert!(
            command.contains("chair_measured.toml") && !command.contains("config/truth"),
            "the wrench service reads the measured chair, never a truth file: {command}"
        );
        masses.push(mass);
    }
    assert_ne!(masses[0], masses[1], "each seed draws its own plant");
}

/// The multibody arms (7-DoF chains under the Eq. 4 joint law, the wrench from the joint torque
/// sensors) through step-loaded's yaw-rate step: before the joint law damped the arms' light
/// directions (libs/armdyn/src/control.rs, `damping_design_inertia`), the turn set the robot
/// ringing sideways on the arms' lateral spring: the hands beat the chair at +-50-170 N (wrench
/// error 224 N RMS) and the hands' x mismatch reached 0.12-0.20 m.
#[test]
fn the_multibody_arms_turn_the_loaded_chair_without_ringing() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let scratch = Scratch::new("exp-multibody-turn");
    let file = scratch.0.join("multibody-turn.toml");
    std::fs::write(
        &file,
        "[experiment]\nname = \"multibody-turn\"\ndescription = \"step-loaded on the multibody arms\"\n\
         pipeline = \"config/pipelines/push-multibody.toml\"\nduration_s = 27.0\nmetrics = \"arm_mismatch\"\n\
         seeds = 1\n\n[experiment.services.sim]\nargs = [\"--config\", \"config/truth/robot.toml\", \
         \"--chair\", \"config/truth/chair.toml\", \"--load\", \"config/loads/loaded.toml\", \
         \"--arm-model\", \"multibody\", \"--shoulder-behind-axle-m\", \"0.40\"]\n\
         [experiment.services.teleop]\nargs = [\"--profile\", \"config/profiles/step-loaded.toml\"]\n\
         [experiment.services.pusher]\nextra_args = [\"--mode\", \"improved\"]\n\
         [experiment.services.sysid]\nextra_args = [\"--model\", \"coulomb\"]\n\n\
         [[variant]]\nname = \"multibody\"\n",
    )
    .unwrap();
    let out = scratch.0.join("out");
    let (status, stdout, stderr) = run_experiment(&file, &out, &[], Duration::from_secs(600));
    assert!(status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    let m = metrics(&out);
    let v = if m.get("multibody").is_some() {
        &m["multibody"]
    } else {
        &m
    };
    assert_eq!(v["n_failed"], 0, "{v}");
    let rms = v["wrench_rms_err_n"].as_f64().unwrap();
    let mismatch_x = v["max_mismatch_x_m"].as_f64().unwrap();
    assert!(
        rms <= 2.0,
        "handle wrench error {rms} N RMS (target <= 2 N): {v}"
    );
    assert!(mismatch_x <= 0.03, "hands' x mismatch {mismatch_x} m: {v}");
}

/// A drawn plant the robot cannot hold is that seed's failure, with the simulator's reason, and
/// the other seeds still run: the multibody arms do not reach handles 0.65 m above the floor (their
/// reach ends at 0.72-0.80 m, `cargo run --release -p armdyn --example reach`).
#[test]
fn a_drawn_plant_out_of_the_arms_reach_fails_its_seed_not_the_experiment() {
    std::env::set_current_dir(workspace_root()).expect("cd to the workspace root");
    let scratch = Scratch::new("exp-unreachable");
    let file = scratch.0.join("unreachable.toml");
    std::fs::write(
        &file,
        "[experiment]\nname = \"unreachable\"\ndescription = \"handles out of reach\"\n\
         pipeline = \"config/pipelines/balance.toml\"\nduration_s = 1.0\nmetrics = \"balance_hold\"\n\
         seeds = 2\n\n[randomize]\n[randomize.draw]\n\
         \"geometry.handle_height_m\" = { uniform = [0.60, 0.65] }\n",
    )
    .unwrap();
    let out = scratch.0.join("out");
    let (_, stdout, stderr) = run_experiment(
        &file,
        &out,
        &["--overlay", "config/overlays/multibody-arms.toml"],
        Duration::from_secs(300),
    );
    assert!(
        out.join("metrics.json").exists(),
        "the experiment stopped instead of failing its seeds\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    let m = metrics(&out);
    assert!(
        m["overlay"]["file"]
            .as_str()
            .is_some_and(|f| f.ends_with("multibody-arms.toml")),
        "metrics.json names the overlay: {m}"
    );
    assert_eq!(m["n_seeds"], 2, "{m}");
    assert_eq!(m["n_failed"], 2, "{m}");
    for f in m["failures"].as_array().unwrap() {
        let reason = f["reason"].as_str().unwrap_or("");
        assert!(
            reason.contains("refused by sim") && reason.contains("cannot reach"),
            "{reason}"
        );
    }
}
