//! Scripted velocity profiles (TOML), for the paper's step / max-speed / turn-in-place experiments.
//!
//! ```toml
//! name = "step-empty"
//! [[segment]]
//! kind = "hold"          # keep the current command
//! duration_s = 2.0
//! [[segment]]
//! kind = "step"          # jump at the segment start
//! v_mps = 0.2
//! duration_s = 10.0
//! [[segment]]
//! kind = "ramp"          # linear from the previous value over duration_s
//! omega_radps = 0.15     # an omitted channel keeps its previous value
//! duration_s = 2.0
//! ```
//!
//! Timing: a segment starts at `t_s` if given (absolute, >= the previous segment's end; a gap holds the
//! previous value), else where the previous one ended. It lasts `duration_s`; a segment with `t_s` and no
//! `duration_s` lasts until the next segment starts (the last one: zero length). The command starts at rest
//! and, after the end, stays at the final value, which must be zero unless `allow_nonzero_end = true`
//! (a script that ends while driving is almost always a mistake).

use crate::error::TeleopError;
use crate::limits::{Command, Limits};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SegmentKind {
    Step,
    Ramp,
    Hold,
}

/// A segment as written in the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentSpec {
    pub kind: SegmentKind,
    #[serde(default)]
    pub t_s: Option<f64>,
    #[serde(default)]
    pub duration_s: Option<f64>,
    #[serde(default)]
    pub v_mps: Option<f64>,
    #[serde(default)]
    pub omega_radps: Option<f64>,
}

/// A profile file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileSpec {
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default)]
    pub description: Option<String>,
    #[serde(default)]
    pub allow_nonzero_end: bool,
    #[serde(default)]
    pub segment: Vec<SegmentSpec>,
}

/// A validated segment on the absolute time line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub kind: SegmentKind,
    pub start_s: f64,
    pub end_s: f64,
    /// Command at the segment start (before a step: the previous value).
    pub from: Command,
    /// Command held at (and after) the segment end.
    pub to: Command,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    pub name: String,
    pub description: String,
    segments: Vec<Segment>,
}

/// What is wrong with a segment, before the file's name is added.
struct SegmentFault {
    index: usize,
    field: &'static str,
    reason: String,
}

fn fault(index: usize, field: &'static str, reason: String) -> SegmentFault {
    SegmentFault {
        index,
        field,
        reason,
    }
}

/// Segment `i` of the spec on the time line, after the previous one ended at `t` with the command
/// `current`.
fn timed_segment(
    spec: &ProfileSpec,
    i: usize,
    t: f64,
    current: Command,
) -> Result<Segment, SegmentFault> {
    let s = &spec.segment[i];
    let finite = |field: &'static str, v: Option<f64>| match v {
        Some(x) if !x.is_finite() => Err(fault(i, field, format!("{x} is not finite"))),
        _ => Ok(()),
    };
    finite("t_s", s.t_s)?;
    finite("duration_s", s.duration_s)?;
    finite("v_mps", s.v_mps)?;
    finite("omega_radps", s.omega_radps)?;
    let start = segment_start(s, i, t)?;
    let duration = segment_duration(spec, i, start)?;
    let target = Command::new(
        s.v_mps.unwrap_or(current.v_mps),
        s.omega_radps.unwrap_or(current.omega_radps),
    );
    check_kind(s, i, duration)?;
    Ok(Segment {
        kind: s.kind,
        start_s: start,
        end_s: start + duration,
        from: current,
        to: target,
    })
}

/// Its `t_s`, or where the previous segment ended (`t`).
fn segment_start(s: &SegmentSpec, i: usize, t: f64) -> Result<f64, SegmentFault> {
    match s.t_s {
        Some(ts) if ts < 0.0 => Err(fault(i, "t_s", format!("{ts} s is negative"))),
        Some(ts) if ts < t - 1e-9 => Err(fault(
            i,
            "t_s",
            format!(
                "{ts} s is before the end of segment {} at {t} s",
                i.wrapping_sub(1)
            ),
        )),
        Some(ts) => Ok(ts),
        None => Ok(t),
    }
}

/// Its `duration_s`, or (with `t_s` only) up to the next segment's start.
fn segment_duration(spec: &ProfileSpec, i: usize, start: f64) -> Result<f64, SegmentFault> {
    let s = &spec.segment[i];
    match (s.duration_s, s.t_s) {
        (Some(d), _) if d < 0.0 => Err(fault(i, "duration_s", format!("{d} s is negative"))),
        (Some(d), _) => Ok(d),
        (None, Some(_)) => {
            // Lasts until the next segment's t_s (which must then exist) or is zero-length.
            match spec.segment.get(i + 1).map(|n| n.t_s) {
                Some(Some(next)) if next >= start => Ok(next - start),
                Some(Some(next)) => Err(fault(
                    i + 1,
                    "t_s",
                    format!("{next} s is before the previous segment's start {start} s"),
                )),
                Some(None) => Err(fault(
                    i,
                    "duration_s",
                    "missing (needed when the next segment has no t_s)".into(),
                )),
                None => Ok(0.0),
            }
        }
        (None, None) => Err(fault(
            i,
            "duration_s",
            "missing (give duration_s or t_s)".into(),
        )),
    }
}

/// A hold gives no values; a step or ramp gives at least one, a ramp a duration.
fn check_kind(s: &SegmentSpec, i: usize, duration: f64) -> Result<(), SegmentFault> {
    match s.kind {
        SegmentKind::Hold => {
            if s.v_mps.is_some() {
                return Err(fault(
                    i,
                    "v_mps",
                    "a hold keeps the current value; use a step".into(),
                ));
            }
            if s.omega_radps.is_some() {
                return Err(fault(
                    i,
                    "omega_radps",
                    "a hold keeps the current value; use a step".into(),
                ));
            }
        }
        SegmentKind::Ramp if duration <= 0.0 => {
            return Err(fault(i, "duration_s", "a ramp needs a duration > 0".into()));
        }
        SegmentKind::Step | SegmentKind::Ramp => {
            if s.v_mps.is_none() && s.omega_radps.is_none() {
                return Err(fault(
                    i,
                    "v_mps",
                    "a step or ramp needs v_mps and/or omega_radps".into(),
                ));
            }
        }
    }
    Ok(())
}

impl Profile {
    /// Parses and validates a profile; `file` labels errors.
    pub fn from_toml_str(text: &str, file: &str) -> Result<Self, TeleopError> {
        let spec: ProfileSpec = toml::from_str(text).map_err(|e| TeleopError::Parse {
            file: file.to_string(),
            message: e.to_string(),
        })?;
        Self::from_spec(&spec, file)
    }

    pub fn load(path: &Path) -> Result<Self, TeleopError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| TeleopError::Io {
            file: file.clone(),
            message: format!("cannot read: {e}"),
        })?;
        Self::from_toml_str(&text, &file)
    }

    pub fn from_spec(spec: &ProfileSpec, file: &str) -> Result<Self, TeleopError> {
        if spec.segment.is_empty() {
            return Err(TeleopError::Profile {
                file: file.to_string(),
                reason: "no [[segment]] entries".into(),
            });
        }
        let seg_err = |f: SegmentFault| TeleopError::Segment {
            file: file.to_string(),
            index: f.index,
            field: f.field,
            reason: f.reason,
        };
        let mut segments: Vec<Segment> = Vec::with_capacity(spec.segment.len());
        let mut t = 0.0_f64;
        let mut current = Command::ZERO;
        for i in 0..spec.segment.len() {
            let segment = timed_segment(spec, i, t, current).map_err(seg_err)?;
            segments.push(segment);
            current = segment.to;
            t = segment.end_s;
        }
        if !spec.allow_nonzero_end && current != Command::ZERO {
            return Err(TeleopError::Profile {
                file: file.to_string(),
                reason: format!(
                    "ends at v = {} m/s, omega = {} rad/s; end at rest or set allow_nonzero_end = true",
                    current.v_mps, current.omega_radps
                ),
            });
        }
        Ok(Self {
            name: spec.name.clone().unwrap_or_else(|| file.to_string()),
            description: spec.description.clone().unwrap_or_default(),
            segments,
        })
    }

    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// End time of the last segment.
    pub fn duration_s(&self) -> f64 {
        self.segments.last().map_or(0.0, |s| s.end_s)
    }

    pub fn is_finished(&self, t_s: f64) -> bool {
        t_s >= self.duration_s()
    }

    /// Command at time `t_s` (seconds since the profile started). Before the start (or for a NaN time) the
    /// command is zero; after the end it is the final value.
    pub fn command_at(&self, t_s: f64) -> Command {
        if t_s.is_nan() || t_s < 0.0 {
            return Command::ZERO;
        }
        // Last segment that has started; a segment starting exactly at t_s applies (steps act at their edge).
        let k = self.segments.partition_point(|s| s.start_s <= t_s);
        if k == 0 {
            return Command::ZERO;
        }
        let s = &self.segments[k - 1];
        if t_s >= s.end_s {
            return s.to;
        }
        match s.kind {
            SegmentKind::Step | SegmentKind::Hold => s.to,
            SegmentKind::Ramp => {
                let a = (t_s - s.start_s) / (s.end_s - s.start_s);
                Command::new(
                    s.from.v_mps + a * (s.to.v_mps - s.from.v_mps),
                    s.from.omega_radps + a * (s.to.omega_radps - s.from.omega_radps),
                )
            }
        }
    }

    /// Checks every segment's target against the limits; the error names the first offending segment.
    pub fn check_limits(&self, limits: &Limits, file: &str) -> Result<(), TeleopError> {
        limits.validate()?;
        for (i, s) in self.segments.iter().enumerate() {
            if s.to.v_mps > limits.v_max_mps || s.to.v_mps < limits.v_min_mps {
                return Err(TeleopError::Segment {
                    file: file.to_string(),
                    index: i,
                    field: "v_mps",
                    reason: format!(
                        "{} m/s is outside [{}, {}]",
                        s.to.v_mps, limits.v_min_mps, limits.v_max_mps
                    ),
                });
            }
            if s.to.omega_radps.abs() > limits.omega_max_radps {
                return Err(TeleopError::Segment {
                    file: file.to_string(),
                    index: i,
                    field: "omega_radps",
                    reason: format!(
                        "|{}| rad/s exceeds {}",
                        s.to.omega_radps, limits.omega_max_radps
                    ),
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn profiles_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/profiles")
    }

    fn close(a: Command, v: f64, w: f64) -> bool {
        (a.v_mps - v).abs() < 1e-12 && (a.omega_radps - w).abs() < 1e-12
    }

    #[test]
    fn step_ramp_hold_semantics() {
        let p = Profile::from_toml_str(
            r#"
            [[segment]]
            kind = "hold"
            duration_s = 1.0
            [[segment]]
            kind = "step"
            v_mps = 0.2
            duration_s = 2.0
            [[segment]]
            kind = "ramp"
            omega_radps = 0.1
            duration_s = 1.0
            [[segment]]
            kind = "step"
            t_s = 5.0
            v_mps = 0.0
            omega_radps = 0.0
            "#,
            "t.toml",
        )
        .unwrap();
        assert!(close(p.command_at(-1.0), 0.0, 0.0));
        assert!(close(p.command_at(f64::NAN), 0.0, 0.0));
        assert!(close(p.command_at(0.5), 0.0, 0.0));
        assert!(close(p.command_at(1.0), 0.2, 0.0), "step acts at its edge");
        assert!(close(p.command_at(2.9), 0.2, 0.0));
        assert!(close(p.command_at(3.5), 0.2, 0.05), "ramp half way, v kept");
        assert!(
            close(p.command_at(4.5), 0.2, 0.1),
            "gap holds the previous value"
        );
        assert!(close(p.command_at(5.0), 0.0, 0.0));
        assert!(close(p.command_at(100.0), 0.0, 0.0));
        assert_eq!(p.duration_s(), 5.0);
        assert!(p.is_finished(5.0) && !p.is_finished(4.9));
    }

    fn seg_error(text: &str) -> (usize, &'static str, String) {
        match Profile::from_toml_str(text, "bad.toml") {
            Err(TeleopError::Segment {
                file,
                index,
                field,
                reason,
            }) => {
                assert_eq!(file, "bad.toml");
                (index, field, reason)
            }
            other => panic!("expected a segment error, got {other:?}"),
        }
    }

    #[test]
    fn validation_errors_name_segment_and_field() {
        let head = "[[segment]]\nkind = \"step\"\nv_mps = 0.1\nduration_s = 1\n";
        let tail = "[[segment]]\nkind = \"step\"\nv_mps = 0.0\nduration_s = 1\n";
        let (i, f, _) = seg_error(&format!(
            "{head}[[segment]]\nkind = \"ramp\"\nv_mps = 0.2\n{tail}"
        ));
        assert_eq!((i, f), (1, "duration_s"));
        let (i, f, _) = seg_error(&format!(
            "{head}[[segment]]\nkind = \"ramp\"\nv_mps = 0.2\nduration_s = 0\n{tail}"
        ));
        assert_eq!((i, f), (1, "duration_s"));
        let (i, f, _) = seg_error(&format!(
            "{head}[[segment]]\nkind = \"hold\"\nv_mps = 0.2\nduration_s = 1\n{tail}"
        ));
        assert_eq!((i, f), (1, "v_mps"));
        let (i, f, r) = seg_error(&format!(
            "{head}[[segment]]\nkind = \"step\"\nt_s = 0.5\nv_mps = 0.0\n"
        ));
        assert_eq!((i, f), (1, "t_s"));
        assert!(r.contains("before"), "{r}");
        let (i, f, _) = seg_error(&format!(
            "{head}[[segment]]\nkind = \"step\"\nduration_s = -1\nv_mps = 0\n"
        ));
        assert_eq!((i, f), (1, "duration_s"));
        let (i, f, _) = seg_error(&format!(
            "{head}[[segment]]\nkind = \"step\"\nduration_s = 1\n"
        ));
        assert_eq!((i, f), (1, "v_mps"));
        let (i, f, _) = seg_error(&format!(
            "{head}[[segment]]\nkind = \"step\"\nduration_s = 1\nv_mps = nan\n"
        ));
        assert_eq!((i, f), (1, "v_mps"));

        // Structural problems.
        let e =
            Profile::from_toml_str("[[segment]]\nkind = \"jump\"\nduration_s = 1\n", "bad.toml")
                .unwrap_err();
        assert!(
            matches!(e, TeleopError::Parse { .. }) && e.to_string().contains("bad.toml"),
            "{e}"
        );
        let e = Profile::from_toml_str("[[segment]]\nkind = \"step\"\nv = 1\n", "bad.toml")
            .unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
        let e = Profile::from_toml_str("name = \"x\"\n", "bad.toml").unwrap_err();
        assert!(matches!(e, TeleopError::Profile { .. }));
        let e = Profile::from_toml_str(head, "bad.toml").unwrap_err();
        assert!(e.to_string().contains("allow_nonzero_end"), "{e}");
        assert!(
            Profile::from_toml_str(&format!("allow_nonzero_end = true\n{head}"), "ok.toml").is_ok()
        );
    }

    #[test]
    fn limits_check_names_the_segment() {
        let p = Profile::from_toml_str(
            "[[segment]]\nkind = \"step\"\nv_mps = 0.2\nduration_s = 1\n\
             [[segment]]\nkind = \"step\"\nomega_radps = 0.5\nduration_s = 1\n\
             [[segment]]\nkind = \"step\"\nv_mps = 0\nomega_radps = 0\nduration_s = 1\n",
            "p.toml",
        )
        .unwrap();
        let e = p.check_limits(&Limits::default(), "p.toml").unwrap_err();
        assert_eq!(
            e,
            TeleopError::Segment {
                file: "p.toml".into(),
                index: 1,
                field: "omega_radps",
                reason: "|0.5| rad/s exceeds 0.3".into()
            }
        );
    }

    fn load(name: &str) -> Profile {
        let p = Profile::load(&profiles_dir().join(name)).unwrap();
        p.check_limits(&Limits::default(), name).unwrap();
        p
    }

    /// Longest interval over which the command stays at `c`.
    fn longest_hold(p: &Profile, c: Command) -> f64 {
        let (mut best, mut run) = (0.0_f64, 0.0_f64);
        let dt = 0.01;
        let n = (p.duration_s() / dt) as usize;
        for k in 0..n {
            if close(p.command_at(k as f64 * dt), c.v_mps, c.omega_radps) {
                run += dt;
                best = best.max(run);
            } else {
                run = 0.0;
            }
        }
        best
    }

    #[test]
    fn example_profiles_match_the_paper_experiments() {
        let p = load("step-empty.toml");
        assert!(longest_hold(&p, Command::new(0.2, 0.0)) >= 8.0);
        assert!(longest_hold(&p, Command::new(0.2, 0.15)) >= 8.0);
        assert!(close(p.command_at(p.duration_s()), 0.0, 0.0));

        let p = load("step-loaded.toml");
        assert!(longest_hold(&p, Command::new(0.2, 0.0)) >= 8.0);
        assert!(longest_hold(&p, Command::new(0.2, 0.18)) >= 8.0);

        let p = load("max-speed.toml");
        assert!(longest_hold(&p, Command::new(0.45, 0.0)) >= 8.0);
        assert!(longest_hold(&p, Command::new(0.45, 0.3)) >= 8.0);

        let p = load("turn-in-place.toml");
        // One full turn of commanded yaw: integral of omega = 2 pi.
        let dt = 0.001;
        let n = (p.duration_s() / dt).ceil() as usize;
        let (mut yaw, mut dist) = (0.0, 0.0);
        for k in 0..n {
            let c = p.command_at((k as f64 + 0.5) * dt);
            yaw += c.omega_radps * dt;
            dist += c.v_mps.abs() * dt;
        }
        assert!((yaw - std::f64::consts::TAU).abs() < 0.01, "yaw {yaw}");
        assert_eq!(dist, 0.0);
        assert!(longest_hold(&p, Command::new(0.0, 0.3)) > 20.0);
    }
}
