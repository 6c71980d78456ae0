//! Task-space impedance controller for both arms (500 Hz).
//!
//! The paper's Eq. 3 asks for the impedance M_d e_dd + B_d e_d + K_d e = F_ext (e = x - x_d) and its
//! Eq. 4 realises it with tau = J^T [Lambda x_dd_d - Lambda M_d^-1 (B_d e_d + K_d e) + mu]. That law is
//! exact only when M_d = Lambda (the arm's task-space inertia); in general the closed loop carries an
//! extra (Lambda M_d^-1 - I) F_ext term (model notes, erratum 7). This controller is that M_d = Lambda
//! case: it outputs the task-space force F = K (x_d - x) + B (x_d_dot - x_dot), with
//! B = 2 zeta sqrt(K Lambda) per axis from a configured effective mass Lambda (diagonal, *estimate*).
//! Rotational stiffness is zero (no torque command), translational gains are diagonal in the body
//! frame {B}. Joint-space mapping (J^T, mu) is the arm driver's business; the plant applies F directly.

// Per-axis / per-arm index loops mirror the equations (x, y, z components) more clearly than
// iterator chains.
#![allow(clippy::needless_range_loop)]

pub mod joint;
pub mod node;

use std::fmt;

use serde::{Deserialize, Serialize};

/// Index of the left / right arm in `[left, right]` arrays.
pub const LEFT: usize = 0;
pub const RIGHT: usize = 1;

/// Why the controller refused an input or a config.
#[derive(Debug, Clone, PartialEq)]
pub enum ArmError {
    /// NaN or infinite input.
    NonFinite { field: &'static str, arm: usize },
    /// A target or hand position outside the reachable workspace.
    OutOfWorkspace {
        field: &'static str,
        arm: usize,
        distance_m: f64,
        max_m: f64,
    },
    /// A config value out of range.
    InvalidConfig {
        name: &'static str,
        value: f64,
        reason: &'static str,
    },
}

impl fmt::Display for ArmError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let side = |a: &usize| if *a == LEFT { "left" } else { "right" };
        match self {
            ArmError::NonFinite { field, arm } => {
                write!(f, "non-finite {field} of the {} arm", side(arm))
            }
            ArmError::OutOfWorkspace {
                field,
                arm,
                distance_m,
                max_m,
            } => write!(
                f,
                "{field} of the {} arm is {distance_m:.3} m from the shoulder centre (max {max_m} m)",
                side(arm)
            ),
            ArmError::InvalidConfig {
                name,
                value,
                reason,
            } => write!(f, "invalid arm config {name} = {value}: {reason}"),
        }
    }
}

impl std::error::Error for ArmError {}

/// Impedance gains and limits, per axis `[x, y, z]` of {B}, the same for both arms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImpedanceConfig {
    /// K_d (model notes: Kx = Ky 300-500, Kz about 1000 N/m).
    pub stiffness_n_per_m: [f64; 3],
    /// Damping ratio zeta (0.7-1).
    pub damping_ratio: f64,
    /// Damping ratio of the lateral (y) axis, if not `damping_ratio`. The robot (about 93 kg)
    /// hangs on the two arms' lateral springs, a 2.9 rad/s mode that zeta designed on the hand's
    /// 4 kg damps at only about 0.2: a heavy chair's yaw-rate step rang through it (40 tuning
    /// plants: overshoot_w p90 23 %, worst 42 %). Both laws use it: the joint law on its design
    /// inertia (Lambda_v raised to `effective_mass_kg`), in the {B}-aligned impedance frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lateral_damping_ratio: Option<f64>,
    /// Effective task-space mass Lambda = M_d per axis (*estimate*).
    pub effective_mass_kg: [f64; 3],
    /// Saturation of the commanded force per axis.
    pub force_limit_n: [f64; 3],
    /// Hands and targets farther than this from the shoulder centre are rejected.
    pub workspace_radius_m: f64,
}

impl Default for ImpedanceConfig {
    fn default() -> Self {
        Self {
            stiffness_n_per_m: [400.0, 400.0, 1000.0],
            damping_ratio: 0.8,
            lateral_damping_ratio: Some(1.2),
            effective_mass_kg: [4.0, 4.0, 4.0],
            force_limit_n: [60.0, 60.0, 80.0],
            workspace_radius_m: 1.2,
        }
    }
}

impl ImpedanceConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), ArmError> {
        for (name, values) in [
            ("stiffness_n_per_m", self.stiffness_n_per_m),
            ("effective_mass_kg", self.effective_mass_kg),
            ("force_limit_n", self.force_limit_n),
        ] {
            for v in values {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(ArmError::InvalidConfig {
                        name,
                        value: v,
                        reason: "must be finite and >= 0",
                    });
                }
            }
        }
        for (name, value) in [
            ("damping_ratio", self.damping_ratio),
            (
                "lateral_damping_ratio",
                self.lateral_damping_ratio.unwrap_or(0.0),
            ),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ArmError::InvalidConfig {
                    name,
                    value,
                    reason: "must be finite and >= 0",
                });
            }
        }
        if !(self.workspace_radius_m.is_finite() && self.workspace_radius_m > 0.0) {
            return Err(ArmError::InvalidConfig {
                name: "workspace_radius_m",
                value: self.workspace_radius_m,
                reason: "must be finite and > 0",
            });
        }
        Ok(())
    }

    /// B_d = 2 zeta sqrt(K Lambda) per axis.
    pub fn damping_ns_per_m(&self) -> [f64; 3] {
        let mut b = [0.0; 3];
        for (k, bk) in b.iter_mut().enumerate() {
            let zeta = match (k, self.lateral_damping_ratio) {
                (1, Some(z)) => z,
                _ => self.damping_ratio,
            };
            *bk = 2.0 * zeta * (self.stiffness_n_per_m[k] * self.effective_mass_kg[k]).sqrt();
        }
        b
    }
}

/// Measured hand state in {B} (origin at the shoulder centre, yawed with the body, z vertical).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmInput {
    pub hand_pos_body_m: [[f64; 3]; 2],
    pub hand_vel_body_mps: [[f64; 3]; 2],
}

/// End-effector targets in {B}.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmTarget {
    pub pos_body_m: [[f64; 3]; 2],
    /// Desired velocities; `None` means a fixed target (zero velocity).
    pub vel_body_mps: Option<[[f64; 3]; 2]>,
}

/// Commanded task-space force each hand exerts (on the handle), {B}.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmOutput {
    pub force_body_n: [[f64; 3]; 2],
    /// Whether any axis of the arm hit its force limit.
    pub saturated: [bool; 2],
}

/// The impedance controller (stateless: nothing to hand over on hot-swap besides the config).
#[derive(Debug, Clone, PartialEq)]
pub struct ImpedanceController {
    config: ImpedanceConfig,
    damping_ns_per_m: [f64; 3],
}

impl ImpedanceController {
    pub fn new(config: ImpedanceConfig) -> Result<Self, ArmError> {
        config.validate()?;
        let damping_ns_per_m = config.damping_ns_per_m();
        Ok(Self {
            config,
            damping_ns_per_m,
        })
    }

    pub fn config(&self) -> &ImpedanceConfig {
        &self.config
    }

    /// Damping actually used per axis.
    pub fn damping_ns_per_m(&self) -> [f64; 3] {
        self.damping_ns_per_m
    }

    /// F = K (x_d - x) + B (x_d_dot - x_dot), saturated per axis.
    pub fn step(&self, input: &ArmInput, target: &ArmTarget) -> Result<ArmOutput, ArmError> {
        let zero = [[0.0; 3]; 2];
        let vel_d = target.vel_body_mps.unwrap_or(zero);
        for arm in [LEFT, RIGHT] {
            let checks: [(&'static str, &[f64; 3]); 4] = [
                ("hand position", &input.hand_pos_body_m[arm]),
                ("hand velocity", &input.hand_vel_body_mps[arm]),
                ("target position", &target.pos_body_m[arm]),
                ("target velocity", &vel_d[arm]),
            ];
            for (field, v) in checks {
                if v.iter().any(|c| !c.is_finite()) {
                    return Err(ArmError::NonFinite { field, arm });
                }
            }
            for (field, p) in [
                ("hand position", &input.hand_pos_body_m[arm]),
                ("target position", &target.pos_body_m[arm]),
            ] {
                let d = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                if d > self.config.workspace_radius_m {
                    return Err(ArmError::OutOfWorkspace {
                        field,
                        arm,
                        distance_m: d,
                        max_m: self.config.workspace_radius_m,
                    });
                }
            }
        }
        let mut out = ArmOutput::default();
        for arm in [LEFT, RIGHT] {
            for k in 0..3 {
                let f = self.config.stiffness_n_per_m[k]
                    * (target.pos_body_m[arm][k] - input.hand_pos_body_m[arm][k])
                    + self.damping_ns_per_m[k] * (vel_d[arm][k] - input.hand_vel_body_mps[arm][k]);
                let lim = self.config.force_limit_n[k];
                if f.abs() > lim {
                    out.saturated[arm] = true;
                }
                out.force_body_n[arm][k] = f.clamp(-lim, lim);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn handles() -> [[f64; 3]; 2] {
        [[0.35, 0.225, -0.515], [0.35, -0.225, -0.515]]
    }

    #[test]
    fn spring_law_per_axis() {
        let c = ImpedanceController::new(ImpedanceConfig::default()).unwrap();
        let mut hands = handles();
        hands[LEFT][0] -= 0.02; // compressed 2 cm in x
        hands[RIGHT][2] += 0.01; // 1 cm high
        let out = c
            .step(
                &ArmInput {
                    hand_pos_body_m: hands,
                    hand_vel_body_mps: [[0.0; 3]; 2],
                },
                &ArmTarget {
                    pos_body_m: handles(),
                    vel_body_mps: None,
                },
            )
            .unwrap();
        assert!((out.force_body_n[LEFT][0] - 8.0).abs() < 1e-9);
        assert!((out.force_body_n[RIGHT][2] + 10.0).abs() < 1e-9);
        assert_eq!(out.force_body_n[LEFT][1], 0.0);
        assert_eq!(out.saturated, [false, false]);
    }

    #[test]
    fn damping_from_effective_mass_and_ratio() {
        let c = ImpedanceController::new(ImpedanceConfig {
            lateral_damping_ratio: None,
            ..Default::default()
        })
        .unwrap();
        let b = c.damping_ns_per_m();
        // 2 * 0.8 * sqrt(400 * 4) = 64 N s/m; z: 2 * 0.8 * sqrt(1000 * 4).
        assert!((b[0] - 64.0).abs() < 1e-9);
        assert!((b[2] - 1.6 * 4000f64.sqrt()).abs() < 1e-9);
        let out = c
            .step(
                &ArmInput {
                    hand_pos_body_m: handles(),
                    hand_vel_body_mps: [[0.1, 0.0, 0.0], [0.0; 3]],
                },
                &ArmTarget {
                    pos_body_m: handles(),
                    vel_body_mps: Some([[0.0; 3], [0.0, -0.05, 0.0]]),
                },
            )
            .unwrap();
        assert!((out.force_body_n[LEFT][0] + 6.4).abs() < 1e-9);
        assert!((out.force_body_n[RIGHT][1] + 3.2).abs() < 1e-9);
    }

    #[test]
    fn the_lateral_damping_ratio_sets_the_y_axis_only() {
        let cfg = ImpedanceConfig {
            lateral_damping_ratio: Some(1.2),
            ..Default::default()
        };
        let b = cfg.damping_ns_per_m();
        let plain = ImpedanceConfig {
            lateral_damping_ratio: None,
            ..Default::default()
        }
        .damping_ns_per_m();
        // 2 * 1.2 * sqrt(400 * 4) = 96 N s/m on y; x and z as without it.
        assert!((b[1] - 96.0).abs() < 1e-9, "{b:?}");
        assert_eq!((b[0], b[2]), (plain[0], plain[2]));
        let bad = ImpedanceConfig {
            lateral_damping_ratio: Some(f64::NAN),
            ..Default::default()
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("lateral_damping_ratio"), "{e}");
    }

    #[test]
    fn closed_loop_mass_spring_damper_has_configured_damping_ratio() {
        // A point mass Lambda driven by the law must ring with the configured zeta: check the
        // overshoot of a 5 cm step against exp(-pi zeta / sqrt(1 - zeta^2)).
        let cfg = ImpedanceConfig::default();
        let c = ImpedanceController::new(cfg.clone()).unwrap();
        let m = cfg.effective_mass_kg[0];
        let (mut x, mut v) = (0.30, 0.0);
        let mut target = handles();
        target[LEFT][0] = 0.35;
        let mut peak: f64 = 0.0;
        let dt = 1e-4;
        for _ in 0..20_000 {
            let mut hands = handles();
            hands[LEFT][0] = x;
            let mut vel = [[0.0; 3]; 2];
            vel[LEFT][0] = v;
            let f = c
                .step(
                    &ArmInput {
                        hand_pos_body_m: hands,
                        hand_vel_body_mps: vel,
                    },
                    &ArmTarget {
                        pos_body_m: target,
                        vel_body_mps: None,
                    },
                )
                .unwrap()
                .force_body_n[LEFT][0];
            v += f / m * dt;
            x += v * dt;
            peak = peak.max(x - 0.35);
        }
        let z = cfg.damping_ratio;
        let expected = 0.05 * (-std::f64::consts::PI * z / (1.0 - z * z).sqrt()).exp();
        assert!(
            (peak - expected).abs() < 0.05 * expected,
            "peak {peak} vs {expected}"
        );
        assert!((x - 0.35).abs() < 1e-4);
    }

    #[test]
    fn saturation_per_axis() {
        let c = ImpedanceController::new(ImpedanceConfig::default()).unwrap();
        let mut target = handles();
        target[RIGHT][0] += 0.5; // 200 N demanded in x
        target[RIGHT][1] += 0.05; // 20 N in y, within limits
        let out = c
            .step(
                &ArmInput {
                    hand_pos_body_m: handles(),
                    hand_vel_body_mps: [[0.0; 3]; 2],
                },
                &ArmTarget {
                    pos_body_m: target,
                    vel_body_mps: None,
                },
            )
            .unwrap();
        assert_eq!(out.force_body_n[RIGHT][0], 60.0);
        assert!((out.force_body_n[RIGHT][1] - 20.0).abs() < 1e-9);
        assert_eq!(out.saturated, [false, true]);
    }

    #[test]
    fn bad_input_rejected() {
        let c = ImpedanceController::new(ImpedanceConfig::default()).unwrap();
        let mut input = ArmInput {
            hand_pos_body_m: handles(),
            hand_vel_body_mps: [[0.0; 3]; 2],
        };
        let target = ArmTarget {
            pos_body_m: handles(),
            vel_body_mps: None,
        };
        input.hand_vel_body_mps[RIGHT][2] = f64::NAN;
        let e = c.step(&input, &target).unwrap_err();
        assert_eq!(
            e,
            ArmError::NonFinite {
                field: "hand velocity",
                arm: RIGHT
            }
        );
        assert!(e.to_string().contains("right arm"));
        input.hand_vel_body_mps[RIGHT][2] = 0.0;
        let mut far = target;
        far.pos_body_m[LEFT] = [2.0, 0.0, 0.0];
        assert!(matches!(
            c.step(&input, &far),
            Err(ArmError::OutOfWorkspace { arm: LEFT, .. })
        ));
        let mut nan_vel = target;
        nan_vel.vel_body_mps = Some([[f64::INFINITY, 0.0, 0.0], [0.0; 3]]);
        assert!(c.step(&input, &nan_vel).is_err());
        assert!(
            ImpedanceController::new(ImpedanceConfig {
                damping_ratio: f64::NAN,
                ..Default::default()
            })
            .is_err()
        );
    }

    #[test]
    fn config_serde_defaults() {
        let cfg: ImpedanceConfig =
            serde_json::from_str(r#"{"stiffness_n_per_m": [300, 300, 900]}"#).unwrap();
        assert_eq!(cfg.stiffness_n_per_m, [300.0, 300.0, 900.0]);
        assert_eq!(cfg.damping_ratio, 0.8);
    }
}
