//! `scripted` node: plays a [`Profile`](crate::Profile) at 100 Hz on `robot/lean_cmd` and
//! `sim/disturbance`. Time is simulated time from the first tick (lockstep: tick 0).

use crate::{DisturbanceProfile, LeanProfile, MAX_LEAN_DEG, Profile, disturbance_at, lean_at};
use clap::Parser;
use nodekit::{ConfigError, ConfigFile};
use runtime::context::RuntimeArgs;
use runtime::{ClockMode, Context, LoopSpec};
use shared_types::topics::{BODY_DISTURBANCE, LEAN_COMMAND};
use shared_types::{BodyDisturbance, LeanCommand};
use std::path::{Path, PathBuf};

pub const PROFILE_TABLES: &[&str] = &["lean", "disturbance"];

#[derive(Parser, Debug)]
#[command(
    name = "scripted",
    about = "Scripted CoM lean command and body disturbance profiles"
)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Profile file with [lean] and/or [disturbance] tables
    #[arg(long)]
    pub profile: PathBuf,
}

/// Reads and checks a profile; errors name the file, line and key.
pub fn load_profile(path: &Path) -> Result<Profile, ConfigError> {
    let f = ConfigFile::load(path, PROFILE_TABLES)?;
    let lean: Option<LeanProfile> = f.has_table("lean").then(|| f.section("lean")).transpose()?;
    let disturbance: Option<DisturbanceProfile> = f
        .has_table("disturbance")
        .then(|| f.section("disturbance"))
        .transpose()?;
    if let Some(l) = &lean {
        if !l.yaw_rad.is_finite() {
            return Err(f.invalid("lean", "yaw_rad", "must be finite"));
        }
        if l.stop_s.is_some_and(|s| !s.is_finite()) {
            return Err(f.invalid("lean", "stop_s", "must be finite"));
        }
        let mut last = f64::NEG_INFINITY;
        for (i, s) in l.segment.iter().enumerate() {
            let key = |k: &str| format!("segment[{i}].{k}");
            if !(s.start_s.is_finite() && s.start_s >= 0.0 && s.start_s > last) {
                return Err(f.invalid(
                    "lean",
                    &key("start_s"),
                    format!(
                        "{} must be >= 0 and after the previous segment's",
                        s.start_s
                    ),
                ));
            }
            last = s.start_s;
            for (k, v) in [
                ("com_lean_forward_deg", s.com_lean_forward_deg),
                ("com_lean_left_deg", s.com_lean_left_deg),
            ] {
                if !(v.is_finite() && v.abs() <= MAX_LEAN_DEG) {
                    return Err(f.invalid(
                        "lean",
                        &key(k),
                        format!("{v} deg is outside +-{MAX_LEAN_DEG} deg"),
                    ));
                }
            }
        }
    }
    if let Some(d) = &disturbance {
        for (i, p) in d.pulse.iter().enumerate() {
            let key = |k: &str| format!("pulse[{i}].{k}");
            if !(p.start_s.is_finite() && p.start_s >= 0.0) {
                return Err(f.invalid("disturbance", &key("start_s"), "must be >= 0"));
            }
            if !(p.duration_s.is_finite() && p.duration_s > 0.0) {
                return Err(f.invalid("disturbance", &key("duration_s"), "must be > 0"));
            }
            if !(p.height_m.is_finite() && p.height_m > 0.0 && p.height_m <= 3.0) {
                return Err(f.invalid("disturbance", &key("height_m"), "must be in (0, 3] m"));
            }
            if p.force_n
                .iter()
                .any(|v| !(v.is_finite() && v.abs() <= 500.0))
            {
                return Err(f.invalid(
                    "disturbance",
                    &key("force_n"),
                    "each component must be within +-500 N",
                ));
            }
        }
    }
    if lean.is_none() && disturbance.is_none() {
        return Err(f.invalid(
            "lean",
            "",
            "the profile has neither [lean] nor [disturbance]: nothing to play",
        ));
    }
    Ok(Profile { lean, disturbance })
}

pub fn main() -> std::process::ExitCode {
    let args = Args::parse();
    runtime::logging::init("scripted");
    nodekit::exit_on(run(args), "scripted")
}

fn run(args: Args) -> runtime::Result<runtime::RunOutcome> {
    let ctx = Context::new("scripted", &args.rt)?;
    let profile = load_profile(&args.profile)?;
    let mut lean_out = profile
        .lean
        .as_ref()
        .map(|_| ctx.publisher(&LEAN_COMMAND))
        .transpose()?;
    let mut dist_out = profile
        .disturbance
        .as_ref()
        .map(|_| ctx.publisher(&BODY_DISTURBANCE))
        .transpose()?;
    let spec = LoopSpec::periodic(ctx.rate_hz(100.0)?);
    let lockstep = ctx.mode() == ClockMode::Lockstep;
    let mut t0: Option<i64> = None;
    tracing::info!(
        "scripted up in domain '{}' ({}), profile {}",
        ctx.domain().name(),
        ctx.mode(),
        args.profile.display()
    );
    ctx.run(spec, |tick| {
        // Lockstep time starts at 0 with the run; real time at this node's first tick.
        let t0 = *t0.get_or_insert(if lockstep { 0 } else { tick.stamp_ns });
        let t = (tick.stamp_ns - t0) as f64 * 1e-9;
        if let (Some(p), Some(out)) = (&profile.lean, lean_out.as_mut())
            && let Some(seg) = lean_at(p, t)
        {
            {
                let msg = LeanCommand {
                    com_lean_body_rad: if seg.hold_position {
                        [0.0; 2]
                    } else {
                        [
                            seg.com_lean_forward_deg.to_radians(),
                            seg.com_lean_left_deg.to_radians(),
                        ]
                    },
                    yaw_rad: p.yaw_rad,
                    yaw_rate_radps: 0.0,
                    hold_position: u32::from(seg.hold_position),
                    ..Default::default()
                };
                out.publish(tick, msg)?;
            }
        }
        if let (Some(p), Some(out)) = (&profile.disturbance, dist_out.as_mut()) {
            // Zero outside the pulses, so a pulse ends on time instead of when it goes stale.
            let (force_n, height_m) = disturbance_at(p, t).unwrap_or(([0.0; 3], 1.0));
            out.publish(
                tick,
                BodyDisturbance {
                    force_n,
                    height_m,
                    ..Default::default()
                },
            )?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, src: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("scripted-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, src).unwrap();
        p
    }

    #[test]
    fn shipped_lean_step_profile_loads() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/profiles/lean-step.toml");
        let prof = load_profile(&p).unwrap();
        let lean = prof.lean.unwrap();
        assert!(lean.segment[0].hold_position);
        assert_eq!(lean.segment[1].com_lean_forward_deg, 3.0);
    }

    #[test]
    fn bad_profiles_are_named() {
        let p = write(
            "big.toml",
            "[lean]\n[[lean.segment]]\nstart_s = 1.0\ncom_lean_forward_deg = 15.0\n",
        );
        let e = load_profile(&p).unwrap_err().to_string();
        assert!(
            e.contains("big.toml")
                && e.contains("lean.segment[0].com_lean_forward_deg: 15 deg is outside +-10 deg"),
            "{e}"
        );
        let p = write(
            "order.toml",
            "[lean]\n[[lean.segment]]\nstart_s = 2.0\n[[lean.segment]]\nstart_s = 1.0\n",
        );
        let e = load_profile(&p).unwrap_err().to_string();
        assert!(e.contains("segment[1].start_s"), "{e}");
        let p = write(
            "shape.toml",
            "[[disturbance.pulse]]\nstart_s = 1.0\nduration_s = 0.5\nheight_m = 1.0\nshape = \"square\"\n",
        );
        let e = load_profile(&p).unwrap_err().to_string();
        assert!(
            e.contains(":5: disturbance.pulse.shape") || e.contains(":5:"),
            "{e}"
        );
        let p = write("empty.toml", "# nothing\n");
        assert!(
            load_profile(&p)
                .unwrap_err()
                .to_string()
                .contains("nothing to play")
        );
    }
}
