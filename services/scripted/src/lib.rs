//! Scripted command source (`scripted`, 100 Hz): publishes a CoM lean command profile on
//! `robot/lean_cmd` and a body push profile on `sim/disturbance`, both from a TOML profile, so
//! the balancer and the plant can be exercised without the pushing controller.
//!
//! Profile (all times in simulated seconds from the start of the run):
//!
//! ```toml
//! [lean]
//! yaw_rad = 0.0          # body yaw setpoint sent with every command
//! stop_s = 30.0          # optional: stop publishing (the command goes stale: upright)
//! [[lean.segment]]       # piecewise constant; nothing is published before the first
//! start_s = 0.0
//! hold_position = true   # stand and hold the ball in place
//! [[lean.segment]]
//! start_s = 2.0
//! com_lean_forward_deg = 3.0
//! com_lean_left_deg = 0.0
//!
//! [[disturbance.pulse]]  # force on the robot body, {I}
//! start_s = 5.0
//! duration_s = 0.5
//! force_n = [40.0, 0.0, 0.0]
//! height_m = 1.0         # above the floor
//! shape = "half-sine"    # "constant" | "half-sine" | "ramp" (linear from 0 to force_n)
//! ```

use serde::{Deserialize, Serialize};

pub mod node;

/// Largest CoM lean a profile may command (the model notes keep commands within 10 deg).
pub const MAX_LEAN_DEG: f64 = 10.0;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LeanSegment {
    pub start_s: f64,
    /// Stand still instead of leaning (the balancer holds the ball in place).
    pub hold_position: bool,
    /// CoM lean in {B}, forward.
    pub com_lean_forward_deg: f64,
    /// CoM lean in {B}, to the left.
    pub com_lean_left_deg: f64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LeanProfile {
    pub yaw_rad: f64,
    pub stop_s: Option<f64>,
    pub segment: Vec<LeanSegment>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PulseShape {
    #[default]
    Constant,
    HalfSine,
    Ramp,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pulse {
    pub start_s: f64,
    pub duration_s: f64,
    /// Peak force in {I}.
    pub force_n: [f64; 3],
    /// Point of application above the floor, on the body axis.
    pub height_m: f64,
    pub shape: PulseShape,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DisturbanceProfile {
    pub pulse: Vec<Pulse>,
}

/// A whole profile file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Profile {
    pub lean: Option<LeanProfile>,
    pub disturbance: Option<DisturbanceProfile>,
}

/// What the lean profile commands at `t_s`: None before the first segment and after `stop_s`.
pub fn lean_at(p: &LeanProfile, t_s: f64) -> Option<&LeanSegment> {
    if p.stop_s.is_some_and(|s| t_s >= s) {
        return None;
    }
    p.segment.iter().rev().find(|s| t_s >= s.start_s)
}

/// Total body force and its height at `t_s` (overlapping pulses add; the height is the first
/// active pulse's). None when no pulse is active.
pub fn disturbance_at(p: &DisturbanceProfile, t_s: f64) -> Option<([f64; 3], f64)> {
    let mut total = [0.0; 3];
    let mut height = None;
    for q in &p.pulse {
        let u = (t_s - q.start_s) / q.duration_s;
        if !(0.0..1.0).contains(&u) {
            continue;
        }
        let w = match q.shape {
            PulseShape::Constant => 1.0,
            PulseShape::HalfSine => (std::f64::consts::PI * u).sin(),
            PulseShape::Ramp => u,
        };
        for (t, f) in total.iter_mut().zip(q.force_n) {
            *t += w * f;
        }
        height.get_or_insert(q.height_m);
    }
    height.map(|h| (total, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lean_segments_and_stop() {
        let p = LeanProfile {
            yaw_rad: 0.0,
            stop_s: Some(10.0),
            segment: vec![
                LeanSegment {
                    start_s: 0.0,
                    hold_position: true,
                    ..Default::default()
                },
                LeanSegment {
                    start_s: 2.0,
                    com_lean_forward_deg: 3.0,
                    ..Default::default()
                },
            ],
        };
        assert!(lean_at(&p, -0.1).is_none());
        assert!(lean_at(&p, 1.99).unwrap().hold_position);
        assert_eq!(lean_at(&p, 2.0).unwrap().com_lean_forward_deg, 3.0);
        assert!(lean_at(&p, 10.0).is_none());
    }

    #[test]
    fn pulse_shapes() {
        let p = DisturbanceProfile {
            pulse: vec![Pulse {
                start_s: 1.0,
                duration_s: 0.5,
                force_n: [40.0, 0.0, 0.0],
                height_m: 1.0,
                shape: PulseShape::HalfSine,
            }],
        };
        assert!(disturbance_at(&p, 0.99).is_none());
        let (f, h) = disturbance_at(&p, 1.25).unwrap();
        assert!((f[0] - 40.0).abs() < 1e-9 && h == 1.0);
        assert!(disturbance_at(&p, 1.5).is_none());
        let ramp = DisturbanceProfile {
            pulse: vec![Pulse {
                start_s: 0.0,
                duration_s: 10.0,
                force_n: [0.0, 20.0, 0.0],
                height_m: 1.0,
                shape: PulseShape::Ramp,
            }],
        };
        assert!((disturbance_at(&ramp, 5.0).unwrap().0[1] - 10.0).abs() < 1e-9);
    }
}
