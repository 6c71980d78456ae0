//! The arm description as written in `config/arms.toml`: serde structs, the loader (errors name the
//! file, the line and the dotted key, as `libs/nodekit` reports config errors), the checks, and
//! the left arm as the mirror image of the right.
//!
//! The file keeps the URDF's conventions: a joint's `xyz_m` / `rpy_rad` place the child frame in the
//! parent frame (fixed-axis roll-pitch-yaw, R = Rz(yaw) Ry(pitch) Rx(roll)); a revolute joint turns
//! about `axis` of the child frame; a link's inertia is about its CoM, in the link frame.

use crate::DOF;
use crate::model::ArmModel;
use nalgebra::{Matrix3, Rotation3, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// An error in an arm description file, with its location.
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptionError {
    pub file: PathBuf,
    pub line: Option<usize>,
    /// Dotted key, array entries by index: `right.joint[3].lower_rad`.
    pub key: String,
    pub message: String,
}

impl fmt::Display for DescriptionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
        }
        if !self.key.is_empty() {
            write!(f, ": {}", self.key)?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for DescriptionError {}

/// Where in an [`ArmDescription`] a check failed (the loader turns it into a line).
#[derive(Debug, Clone, PartialEq)]
pub enum Location {
    /// A key of the arm's own table (`tool_link`, ...).
    Arm(&'static str),
    /// `joint[i].key`.
    Joint(usize, &'static str),
    /// `link[i].key`.
    Link(usize, &'static str),
}

/// A description that fails a check.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    pub at: Location,
    pub message: String,
}

impl fmt::Display for Invalid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.at {
            Location::Arm(k) => write!(f, "{k}: {}", self.message),
            Location::Joint(i, k) => write!(f, "joint[{i}].{k}: {}", self.message),
            Location::Link(i, k) => write!(f, "link[{i}].{k}: {}", self.message),
        }
    }
}

impl std::error::Error for Invalid {}

fn invalid(at: Location, message: impl Into<String>) -> Invalid {
    Invalid {
        at,
        message: message.into(),
    }
}

/// The whole file: where the arms sit on the body, and the right arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmsFile {
    pub mount: Mount,
    pub right: ArmDescription,
}

/// Placement of the description's base link on the robot body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// The URDF's base_link, on the ball's vertical axis, this far above the ball centre (the
    /// origin of the arm base frame {A}).
    pub base_link_above_ball_centre_m: f64,
}

/// One arm, as the URDF describes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmDescription {
    /// The link the chain hangs from (fixed to the body).
    pub base_link: String,
    /// The hand point (a link fixed on the last moving link, or the last moving link itself).
    pub tool_link: String,
    /// Coulomb friction is `friction_nm tanh(qd / coulomb_smoothing_radps)`.
    pub coulomb_smoothing_radps: f64,
    #[serde(rename = "joint")]
    pub joints: Vec<JointDescription>,
    #[serde(rename = "link")]
    pub links: Vec<LinkDescription>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointKind {
    Fixed,
    Revolute,
}

fn z_axis() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

/// A URDF joint. The limit and dynamics keys are required for a revolute joint and refused for a
/// fixed one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointDescription {
    pub name: String,
    pub parent: String,
    pub child: String,
    pub kind: JointKind,
    pub xyz_m: [f64; 3],
    pub rpy_rad: [f64; 3],
    /// Rotation axis in the child frame (URDF default 0 0 1).
    #[serde(default = "z_axis")]
    pub axis: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lower_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upper_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub effort_nm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_radps: Option<f64>,
    /// Viscous friction (URDF `damping`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damping_nms_per_rad: Option<f64>,
    /// Coulomb friction (URDF `friction`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction_nm: Option<f64>,
}

/// Inertia tensor entries (about the CoM, link frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inertia {
    pub xx: f64,
    pub xy: f64,
    pub xz: f64,
    pub yy: f64,
    pub yz: f64,
    pub zz: f64,
}

impl Inertia {
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.xx, self.xy, self.xz, self.xy, self.yy, self.yz, self.xz, self.yz, self.zz,
        )
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkDescription {
    pub name: String,
    pub mass_kg: f64,
    pub com_m: [f64; 3],
    pub inertia_kgm2: Inertia,
}

/// Joint limits and friction of a revolute joint, once checked.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct RevoluteFigures {
    pub lower_rad: f64,
    pub upper_rad: f64,
    pub effort_nm: f64,
    pub velocity_radps: f64,
    pub damping_nms_per_rad: f64,
    pub friction_nm: f64,
}

/// Rotation of fixed-axis roll-pitch-yaw angles (URDF).
pub fn rpy_matrix(rpy: [f64; 3]) -> Matrix3<f64> {
    Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]).into_inner()
}

/// The reflection about the sagittal x-z plane (y -> -y).
pub(crate) fn mirror_y() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0))
}

/// Left-arm names from right-arm names (the URDF's JRA*/RArm*/toolR; anything else gets `L_`).
pub(crate) fn mirror_name(name: &str) -> String {
    if name == "base_link" {
        return name.to_string();
    }
    let mut out = name.to_string();
    for (r, l) in [("JRA", "JLA"), ("RArm", "LArm"), ("toolR", "toolL")] {
        out = out.replace(r, l);
    }
    if out == name {
        format!("L_{name}")
    } else {
        out
    }
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl JointDescription {
    pub(crate) fn revolute_figures(&self, i: usize) -> Result<RevoluteFigures, Invalid> {
        let need = |v: Option<f64>, key: &'static str| {
            v.ok_or_else(|| invalid(Location::Joint(i, key), "a revolute joint needs this key"))
                .and_then(|x| {
                    if x.is_finite() {
                        Ok(x)
                    } else {
                        Err(invalid(
                            Location::Joint(i, key),
                            format!("{x} is not finite"),
                        ))
                    }
                })
        };
        let f = RevoluteFigures {
            lower_rad: need(self.lower_rad, "lower_rad")?,
            upper_rad: need(self.upper_rad, "upper_rad")?,
            effort_nm: need(self.effort_nm, "effort_nm")?,
            velocity_radps: need(self.velocity_radps, "velocity_radps")?,
            damping_nms_per_rad: need(self.damping_nms_per_rad, "damping_nms_per_rad")?,
            friction_nm: need(self.friction_nm, "friction_nm")?,
        };
        if f.lower_rad >= f.upper_rad {
            return Err(invalid(
                Location::Joint(i, "upper_rad"),
                format!(
                    "the upper limit {} must exceed the lower limit {}",
                    f.upper_rad, f.lower_rad
                ),
            ));
        }
        for (key, v, strict) in [
            ("effort_nm", f.effort_nm, true),
            ("velocity_radps", f.velocity_radps, true),
            ("damping_nms_per_rad", f.damping_nms_per_rad, false),
            ("friction_nm", f.friction_nm, false),
        ] {
            if v < 0.0 || (strict && v == 0.0) {
                let need = if strict { "> 0" } else { ">= 0" };
                return Err(invalid(
                    Location::Joint(i, key),
                    format!("{v} must be {need}"),
                ));
            }
        }
        Ok(f)
    }
}

impl ArmDescription {
    /// Checks the values and that the joints form one serial chain from `base_link` to
    /// `tool_link` with [`DOF`] revolute joints; returns the joint indices in chain order.
    pub fn validate(&self) -> Result<Vec<usize>, Invalid> {
        if !(self.coulomb_smoothing_radps.is_finite() && self.coulomb_smoothing_radps > 0.0) {
            return Err(invalid(
                Location::Arm("coulomb_smoothing_radps"),
                format!("{} must be finite and > 0", self.coulomb_smoothing_radps),
            ));
        }
        self.validate_links()?;
        self.validate_joints()?;
        let order = self.chain_order()?;
        self.validate_chain_covers_all(&order)?;
        Ok(order)
    }

    /// Each link: a unique name, a positive mass, a finite CoM and a physical inertia.
    fn validate_links(&self) -> Result<(), Invalid> {
        for (i, l) in self.links.iter().enumerate() {
            if self.links[..i].iter().any(|o| o.name == l.name) {
                return Err(invalid(
                    Location::Link(i, "name"),
                    format!("link {:?} is described twice", l.name),
                ));
            }
            if !(l.mass_kg.is_finite() && l.mass_kg > 0.0) {
                return Err(invalid(
                    Location::Link(i, "mass_kg"),
                    format!("{} must be finite and > 0", l.mass_kg),
                ));
            }
            if !finite3(&l.com_m) {
                return Err(invalid(Location::Link(i, "com_m"), "not finite"));
            }
            let m = l.inertia_kgm2.matrix();
            if m.iter().any(|x| !x.is_finite()) {
                return Err(invalid(Location::Link(i, "inertia_kgm2"), "not finite"));
            }
            // A physical inertia: positive definite and the triangle inequality of its principal
            // moments (each at most the sum of the other two).
            let e = SymmetricEigen::new(m).eigenvalues;
            let (a, b, c) = (e[0], e[1], e[2]);
            let tol = 1e-9 * (a.abs() + b.abs() + c.abs());
            if a <= 0.0
                || b <= 0.0
                || c <= 0.0
                || a + b < c - tol
                || a + c < b - tol
                || b + c < a - tol
            {
                return Err(invalid(
                    Location::Link(i, "inertia_kgm2"),
                    format!("not a physical inertia (principal moments {a:.3e}, {b:.3e}, {c:.3e})"),
                ));
            }
        }
        Ok(())
    }

    /// Each joint: a unique name, a finite origin, a revolute axis and figures (none on a fixed
    /// joint), and a described child link.
    fn validate_joints(&self) -> Result<(), Invalid> {
        for (i, j) in self.joints.iter().enumerate() {
            if self.joints[..i].iter().any(|o| o.name == j.name) {
                return Err(invalid(
                    Location::Joint(i, "name"),
                    format!("joint {:?} is defined twice", j.name),
                ));
            }
            if !finite3(&j.xyz_m) {
                return Err(invalid(Location::Joint(i, "xyz_m"), "not finite"));
            }
            if !finite3(&j.rpy_rad) {
                return Err(invalid(Location::Joint(i, "rpy_rad"), "not finite"));
            }
            match j.kind {
                JointKind::Revolute => {
                    let n = Vector3::from(j.axis).norm();
                    if !(n.is_finite() && n > 1e-9) {
                        return Err(invalid(
                            Location::Joint(i, "axis"),
                            "must be a finite non-zero vector",
                        ));
                    }
                    j.revolute_figures(i)?;
                }
                JointKind::Fixed => {
                    for (key, v) in [
                        ("lower_rad", j.lower_rad),
                        ("upper_rad", j.upper_rad),
                        ("effort_nm", j.effort_nm),
                        ("velocity_radps", j.velocity_radps),
                        ("damping_nms_per_rad", j.damping_nms_per_rad),
                        ("friction_nm", j.friction_nm),
                    ] {
                        if v.is_some() {
                            return Err(invalid(
                                Location::Joint(i, key),
                                "a fixed joint has no limits or friction",
                            ));
                        }
                    }
                }
            }
            if !self.links.iter().any(|l| l.name == j.child) {
                return Err(invalid(
                    Location::Joint(i, "child"),
                    format!("no [[link]] named {:?}", j.child),
                ));
            }
        }
        Ok(())
    }

    /// Walks the chain from the base to the tool: the joint indices in chain order.
    fn chain_order(&self) -> Result<Vec<usize>, Invalid> {
        let mut order = Vec::with_capacity(self.joints.len());
        let mut at = self.base_link.as_str();
        while at != self.tool_link {
            let mut children = self
                .joints
                .iter()
                .enumerate()
                .filter(|(_, j)| j.parent == at);
            let Some((i, j)) = children.next() else {
                return Err(invalid(
                    Location::Arm("tool_link"),
                    format!(
                        "{:?} is not reached from {:?}: no joint has parent {at:?}",
                        self.tool_link, self.base_link
                    ),
                ));
            };
            if let Some((k, _)) = children.next() {
                return Err(invalid(
                    Location::Joint(k, "parent"),
                    format!("{at:?} has two child joints: the arm must be a serial chain"),
                ));
            }
            if order.contains(&i) {
                return Err(invalid(
                    Location::Joint(i, "child"),
                    "the joints form a loop",
                ));
            }
            order.push(i);
            at = j.child.as_str();
        }
        Ok(order)
    }

    /// Every joint and link is on the chain, which has [`DOF`] revolute joints.
    fn validate_chain_covers_all(&self, order: &[usize]) -> Result<(), Invalid> {
        if let Some(i) = (0..self.joints.len()).find(|i| !order.contains(i)) {
            return Err(invalid(
                Location::Joint(i, "parent"),
                format!(
                    "joint {:?} is not on the chain from {:?} to {:?}",
                    self.joints[i].name, self.base_link, self.tool_link
                ),
            ));
        }
        if let Some(i) = self
            .links
            .iter()
            .position(|l| !self.joints.iter().any(|j| j.child == l.name))
        {
            return Err(invalid(
                Location::Link(i, "name"),
                format!("link {:?} is no joint's child", self.links[i].name),
            ));
        }
        let revolute = order
            .iter()
            .filter(|&&i| self.joints[i].kind == JointKind::Revolute)
            .count();
        if revolute != DOF {
            return Err(invalid(
                Location::Arm("joint"),
                format!("the chain has {revolute} revolute joints; this model needs {DOF}"),
            ));
        }
        Ok(())
    }

    /// The mirror image about the sagittal x-z plane (y -> -y), as a right-handed description.
    ///
    /// Every frame F of this arm becomes S F S with S = diag(1, -1, 1) (a proper rotation again:
    /// the frame's own y axis is flipped), so a point p of a link at local coordinates c lies at
    /// S p, local coordinates S c. A joint axis a (a pseudo-vector) becomes -S a: the mirrored arm
    /// at the *same* joint angles q is the mirror image of this arm at q, and the joint limits stay
    /// as they are. CoMs become S c, inertias S I S (xy and yz change sign).
    pub fn mirrored(&self) -> ArmDescription {
        let s = mirror_y();
        let joints = self
            .joints
            .iter()
            .map(|j| {
                let r = s * rpy_matrix(j.rpy_rad) * s;
                let (roll, pitch, yaw) = Rotation3::from_matrix_unchecked(r).euler_angles();
                JointDescription {
                    name: mirror_name(&j.name),
                    parent: mirror_name(&j.parent),
                    child: mirror_name(&j.child),
                    kind: j.kind,
                    xyz_m: [j.xyz_m[0], -j.xyz_m[1], j.xyz_m[2]],
                    rpy_rad: [roll, pitch, yaw],
                    axis: [-j.axis[0], j.axis[1], -j.axis[2]],
                    ..j.clone()
                }
            })
            .collect();
        let links = self
            .links
            .iter()
            .map(|l| LinkDescription {
                name: mirror_name(&l.name),
                mass_kg: l.mass_kg,
                com_m: [l.com_m[0], -l.com_m[1], l.com_m[2]],
                inertia_kgm2: Inertia {
                    xy: -l.inertia_kgm2.xy,
                    yz: -l.inertia_kgm2.yz,
                    ..l.inertia_kgm2
                },
            })
            .collect();
        ArmDescription {
            base_link: mirror_name(&self.base_link),
            tool_link: mirror_name(&self.tool_link),
            coulomb_smoothing_radps: self.coulomb_smoothing_radps,
            joints,
            links,
        }
    }

    /// Total mass of the described links.
    pub fn total_mass_kg(&self) -> f64 {
        self.links.iter().map(|l| l.mass_kg).sum()
    }
}

/// Both arms, built from one file.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmPair {
    pub left: ArmModel,
    pub right: ArmModel,
}

impl ArmPair {
    /// Height of the shoulders above the ball centre, the mean of both arms' first joints.
    pub fn shoulder_height_m(&self) -> f64 {
        0.5 * (self.left.shoulder_m().z + self.right.shoulder_m().z)
    }

    /// Checks that the arms sit where the robot description puts its shoulder centre (its
    /// `shoulder_height_m`, the origin of {B}): a mismatch would put every hand target, wrench
    /// and moment that crosses {A} <-> {B} off by the difference.
    pub fn check_shoulder_height(&self, robot_shoulder_height_m: f64) -> Result<(), String> {
        let arms = self.shoulder_height_m();
        if (arms - robot_shoulder_height_m).abs() > SHOULDER_HEIGHT_TOLERANCE_M {
            return Err(format!(
                "the arm description puts the shoulders {arms:.4} m above the ball centre, the \
                 robot description's shoulder_height_m is {robot_shoulder_height_m:.4} m (more \
                 than {SHOULDER_HEIGHT_TOLERANCE_M} m apart: change one, or the mount's \
                 base_link_above_ball_centre_m)"
            ));
        }
        Ok(())
    }
}

/// How far the arm file's shoulders may sit from the robot file's shoulder height.
pub const SHOULDER_HEIGHT_TOLERANCE_M: f64 = 0.005;

impl ArmsFile {
    /// Reads and checks a description file.
    pub fn load(path: &Path) -> Result<Self, DescriptionError> {
        let src = std::fs::read_to_string(path).map_err(|e| DescriptionError {
            file: path.into(),
            line: None,
            key: String::new(),
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(path, &src)
    }

    /// As [`ArmsFile::load`], from a string (`path` only names it in errors).
    pub fn parse(path: &Path, src: &str) -> Result<Self, DescriptionError> {
        let file: ArmsFile = toml::from_str(src).map_err(|e| {
            let at = e.span().map(|s| s.start);
            DescriptionError {
                file: path.into(),
                line: at.map(|o| line_of(src, o)),
                key: at.map(|o| key_at(src, o)).unwrap_or_default(),
                message: e.message().to_string(),
            }
        })?;
        let located = |table: &str, at: &Location, message: String| {
            let (line, key) = locate(src, table, at);
            DescriptionError {
                file: path.into(),
                line,
                key,
                message,
            }
        };
        let h = file.mount.base_link_above_ball_centre_m;
        if !(h.is_finite() && h.abs() <= 3.0) {
            return Err(located(
                "mount",
                &Location::Arm("base_link_above_ball_centre_m"),
                format!("{h} is out of range [-3, 3]"),
            ));
        }
        file.right
            .validate()
            .map_err(|e| located("right", &e.at, e.message))?;
        Ok(file)
    }

    /// The two arm models: the right as written, the left as its exact mirror image
    /// ([`ArmModel::mirrored`]). Fails only for a description that [`ArmsFile::parse`] would
    /// have refused (built by hand).
    pub fn arms(&self) -> Result<ArmPair, Invalid> {
        let right = ArmModel::new(&self.right, &self.mount)?;
        Ok(ArmPair {
            left: right.mirrored(),
            right,
        })
    }
}

/// Loads `config/arms.toml` (or another file of its form) and builds both arms.
pub fn load_arms(path: &Path) -> Result<ArmPair, DescriptionError> {
    let src = std::fs::read_to_string(path).map_err(|e| DescriptionError {
        file: path.into(),
        line: None,
        key: String::new(),
        message: format!("cannot read: {e}"),
    })?;
    let file = ArmsFile::parse(path, &src)?;
    file.arms().map_err(|e| {
        let (line, key) = locate(&src, "right", &e.at);
        DescriptionError {
            file: path.into(),
            line,
            key,
            message: e.message,
        }
    })
}

/// [`load_arms`], then [`ArmPair::check_shoulder_height`] against the robot file's
/// `shoulder_height_m`: what every process that builds the arms from the file needs. The error
/// names the file.
pub fn load_arms_at(path: &Path, robot_shoulder_height_m: f64) -> Result<ArmPair, String> {
    let pair = load_arms(path).map_err(|e| format!("arm description: {e}"))?;
    pair.check_shoulder_height(robot_shoulder_height_m)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(pair)
}

/// Line (1-based) of a byte offset.
fn line_of(src: &str, offset: usize) -> usize {
    src[..offset.min(src.len())]
        .bytes()
        .filter(|b| *b == b'\n')
        .count()
        + 1
}

fn header_of(line: &str) -> Option<(&str, bool)> {
    let t = line.split('#').next().unwrap_or("").trim();
    if let Some(inner) = t.strip_prefix("[[").and_then(|r| r.strip_suffix("]]")) {
        Some((inner.trim(), true))
    } else {
        t.strip_prefix('[')
            .and_then(|r| r.strip_suffix(']'))
            .map(|inner| (inner.trim(), false))
    }
}

fn key_of(line: &str) -> Option<&str> {
    let t = line.trim_start();
    if t.starts_with('#') || t.starts_with('[') {
        return None;
    }
    t.split_once('=').map(|(k, _)| k.trim())
}

/// The dotted key at a byte offset: the enclosing table (array entries by index) plus the `key =`
/// of that line.
fn key_at(src: &str, offset: usize) -> String {
    let line_no = line_of(src, offset) - 1;
    let mut table = String::new();
    let mut counts: Vec<(String, usize)> = Vec::new();
    for line in src.lines().take(line_no + 1) {
        if let Some((name, array)) = header_of(line) {
            table = if array {
                let n = match counts.iter_mut().find(|(k, _)| k == name) {
                    Some((_, n)) => {
                        *n += 1;
                        *n
                    }
                    None => {
                        counts.push((name.to_string(), 0));
                        0
                    }
                };
                format!("{name}[{n}]")
            } else {
                name.to_string()
            };
        }
    }
    let key = src.lines().nth(line_no).and_then(key_of).unwrap_or("");
    match (table.is_empty(), key.is_empty()) {
        (true, _) => key.to_string(),
        (false, true) => table,
        (false, false) => format!("{table}.{key}"),
    }
}

/// Line and dotted key of a check's location in the arm table `table` (`right`).
fn locate(src: &str, table: &str, at: &Location) -> (Option<usize>, String) {
    let (block, index, key) = match at {
        Location::Arm(k) => (table.to_string(), None, *k),
        Location::Joint(i, k) => (format!("{table}.joint"), Some(*i), *k),
        Location::Link(i, k) => (format!("{table}.link"), Some(*i), *k),
    };
    let dotted = match index {
        Some(i) => format!("{block}[{i}].{key}"),
        None => format!("{block}.{key}"),
    };
    // The header line of the block (the index-th `[[block]]`, or `[block]`).
    let mut seen = 0;
    let mut header = None;
    for (n, line) in src.lines().enumerate() {
        if let Some((name, array)) = header_of(line)
            && name == block
        {
            match index {
                Some(i) if array => {
                    if seen == i {
                        header = Some(n);
                        break;
                    }
                    seen += 1;
                }
                None if !array => {
                    header = Some(n);
                    break;
                }
                _ => {}
            }
        }
    }
    let Some(h) = header else {
        return (None, dotted);
    };
    let line = src
        .lines()
        .enumerate()
        .skip(h + 1)
        .take_while(|(_, l)| header_of(l).is_none())
        .find(|(_, l)| key_of(l) == Some(key))
        .map(|(n, _)| n + 1);
    (line.or(Some(h + 1)), dotted)
}
