//! `scripted` node: plays a [`Profile`](crate::Profile) at 100 Hz on `robot/lean_cmd` and
//! `sim/disturbance`. Time is simulated time from the first tick (lockstep: tick 0).

use crate::{DisturbanceProfile, LeanProfile, MAX_LEAN_DEG, Profile, disturbance_at, lean_at};
use clap::Parser;
use nodekit::{ConfigError, ConfigFile, NodeArgs, Ports};
use runtime::{ClockMode, Context, Launch, LoopSpec, Publisher, Tick};
use serde::{Deserialize, Serialize};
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
    pub node: NodeArgs,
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

/// What the scripted service runs with: the profile it plays (the metrics read the lean step
/// from it).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ScriptedSettings {
    pub rate_hz: f64,
    pub profile_file: PathBuf,
    #[serde(flatten)]
    pub profile: Profile,
}

/// The scripted service.
pub struct ScriptedNode {
    settings: ScriptedSettings,
    lean_out: Option<Publisher<LeanCommand>>,
    dist_out: Option<Publisher<BodyDisturbance>>,
    lockstep: bool,
    t0: Option<i64>,
}

impl ScriptedNode {
    fn publish_lean(&mut self, tick: &Tick, t: f64) -> runtime::Result<()> {
        let (Some(p), Some(out)) = (&self.settings.profile.lean, self.lean_out.as_mut()) else {
            return Ok(());
        };
        let Some(seg) = lean_at(p, t) else {
            return Ok(());
        };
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
        out.publish(tick, msg)
    }

    fn publish_disturbance(&mut self, tick: &Tick, t: f64) -> runtime::Result<()> {
        let (Some(p), Some(out)) = (&self.settings.profile.disturbance, self.dist_out.as_mut())
        else {
            return Ok(());
        };
        // Zero outside the pulses, so a pulse ends on time instead of when it goes stale.
        let (force_n, height_m) = disturbance_at(p, t).unwrap_or(([0.0; 3], 1.0));
        out.publish(
            tick,
            BodyDisturbance {
                force_n,
                height_m,
                ..Default::default()
            },
        )
    }
}

impl nodekit::Node for ScriptedNode {
    const NAME: &'static str = "scripted";
    type Args = Args;
    type Settings = ScriptedSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<ScriptedSettings> {
        Ok(ScriptedSettings {
            rate_hz: launch.rate_hz(100.0),
            profile: load_profile(&args.profile)?,
            profile_file: args.profile,
        })
    }

    fn ports(s: &ScriptedSettings) -> Ports {
        let mut p = Ports::new(s.rate_hz);
        if s.profile.lean.is_some() {
            p = p.output(&LEAN_COMMAND);
        }
        if s.profile.disturbance.is_some() {
            p = p.output(&BODY_DISTURBANCE);
        }
        p
    }

    fn open(ctx: &Context, settings: ScriptedSettings) -> runtime::Result<Self> {
        let lean_out = settings
            .profile
            .lean
            .as_ref()
            .map(|_| ctx.publisher(&LEAN_COMMAND))
            .transpose()?;
        let dist_out = settings
            .profile
            .disturbance
            .as_ref()
            .map(|_| ctx.publisher(&BODY_DISTURBANCE))
            .transpose()?;
        tracing::info!(
            "scripted up in domain '{}' ({}), profile {}",
            ctx.domain().name(),
            ctx.mode(),
            settings.profile_file.display()
        );
        Ok(Self {
            settings,
            lean_out,
            dist_out,
            lockstep: ctx.mode() == ClockMode::Lockstep,
            t0: None,
        })
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        Ok(LoopSpec::periodic(self.settings.rate_hz))
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        // Lockstep time starts at 0 with the run; real time at this node's first tick.
        let lockstep = self.lockstep;
        let t0 = *self
            .t0
            .get_or_insert(if lockstep { 0 } else { tick.stamp_ns });
        let t = (tick.stamp_ns - t0) as f64 * 1e-9;
        self.publish_lean(tick, t)?;
        self.publish_disturbance(tick, t)
    }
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
