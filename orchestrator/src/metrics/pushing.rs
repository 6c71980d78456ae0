//! Metric sets of the pushing experiments (`step-empty`, `step-loaded`, `max-speed`, `turn-in-place`, smoothness, compliance).

use super::MetricSet;

pub const SETS: &[MetricSet] = &[];
