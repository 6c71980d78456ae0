//! Metric sets of the experiments: each turns a run's recording into named figures, the report
//! rows (our figure beside the paper's, with the definition used) and plots. One file per family
//! of experiments; `all()` is the registry the runner looks names up in.

pub mod arms;
pub mod comfort;
pub mod navigation;
pub mod pushing;
pub mod robot;

use crate::error::{Error, Result};
use crate::plot::{Panel, Series};
use crate::recording::Recording;
use std::collections::BTreeMap;

/// Figures and plots of one run.
#[derive(Debug, Default)]
pub struct Evaluated {
    pub metrics: BTreeMap<String, f64>,
    pub plots: Vec<(String, Vec<Panel>)>,
}

impl std::fmt::Debug for Panel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Panel({})", self.title)
    }
}

/// How a figure is judged over seeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sense {
    /// Smaller is better (errors, times, overshoots, leans): the worst seed is the largest.
    LowerBetter,
    /// Larger is better (success rates, clearances): the worst seed is the smallest.
    HigherBetter,
    /// Describes the run rather than grading it (a true mass, an estimate's value): no worst, and
    /// a missing value is not a failure.
    Descriptive,
}

pub struct MetricSet {
    pub name: &'static str,
    /// (key, paper's figure, our definition)
    pub rows: &'static [(&'static str, &'static str, &'static str)],
    /// Rows shown only where a run produced the figure (the handle wrench estimate's, which
    /// needs `chair/handle_wrench` in the recording).
    pub optional_rows: &'static [(&'static str, &'static str, &'static str)],
    pub notes: &'static str,
    /// Figures that are not [`Sense::LowerBetter`].
    pub senses: &'static [(&'static str, Sense)],
    /// Why a figure can come out NaN: the failure reason reported for that seed.
    pub why_nan: &'static [(&'static str, &'static str)],
    pub compute: fn(&Recording, f64) -> Result<Evaluated>,
}

const STUB_SETS: &[MetricSet] = &[MetricSet {
    name: "stub_balance",
    rows: &[
        (
            "max_lean_deg",
            "-",
            "max |lean| of the stub plant over the run (from robot/state)",
        ),
        ("rms_lean_deg", "-", "RMS lean over the run"),
        (
            "torque_msgs",
            "-",
            "number of torque commands recorded (500 Hz expected)",
        ),
    ],
    optional_rows: &[],
    notes: "Exercises the runner with the stub plant and controller; no paper figure.",
    senses: &[("torque_msgs", Sense::Descriptive)],
    why_nan: &[],
    compute: stub_balance,
}];

/// Every metric set of every family.
pub fn all() -> impl Iterator<Item = &'static MetricSet> {
    STUB_SETS
        .iter()
        .chain(robot::SETS)
        .chain(pushing::SETS)
        .chain(navigation::SETS)
        .chain(comfort::SETS)
        .chain(arms::SETS)
}

impl MetricSet {
    pub fn sense(&self, key: &str) -> Sense {
        if key == "realtime_factor" {
            return Sense::Descriptive;
        }
        self.senses
            .iter()
            .find(|(k, _)| *k == key)
            .map_or(Sense::LowerBetter, |(_, s)| *s)
    }

    /// The failure reason of a NaN figure.
    pub fn why_nan(&self, key: &str) -> String {
        match self.why_nan.iter().find(|(k, _)| *k == key) {
            Some((_, why)) => format!("{key}: {why}"),
            None => format!("{key}: could not be computed"),
        }
    }
}

pub fn lookup(name: &str) -> Option<&'static MetricSet> {
    all().find(|s| s.name == name)
}

pub fn names() -> Vec<&'static str> {
    all().map(|s| s.name).collect()
}

fn stub_balance(rec: &Recording, _duration_s: f64) -> Result<Evaluated> {
    let lean = rec.series("robot/state", "/lean_rad/0");
    if lean.is_empty() {
        return Err(Error::recording("no robot/state in the recording"));
    }
    let deg: Vec<(f64, f64)> = lean.iter().map(|(t, v)| (*t, v.to_degrees())).collect();
    let max = deg.iter().map(|(_, v)| v.abs()).fold(0.0, f64::max);
    let rms = (deg.iter().map(|(_, v)| v * v).sum::<f64>() / deg.len() as f64).sqrt();
    let torque = rec.series("robot/ball_torque", "/torque_nm/0");
    let mut ev = Evaluated::default();
    ev.metrics.insert("max_lean_deg".into(), max);
    ev.metrics.insert("rms_lean_deg".into(), rms);
    ev.metrics.insert("torque_msgs".into(), torque.len() as f64);
    ev.plots.push((
        "lean".into(),
        vec![
            Panel {
                title: "Stub plant lean".into(),
                x_label: "time [s]".into(),
                y_label: "lean [deg]".into(),
                series: vec![Series {
                    label: "lean".into(),
                    points: deg,
                    reference: false,
                }],
            },
            Panel {
                title: "Torque command".into(),
                x_label: "time [s]".into(),
                y_label: "torque [N m]".into(),
                series: vec![Series {
                    label: "torque".into(),
                    points: torque,
                    reference: false,
                }],
            },
        ],
    ));
    Ok(ev)
}
