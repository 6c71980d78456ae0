//! Metric sets of the plant and balancing experiments (`balance-hold`, `lean-step`).

use super::MetricSet;

pub const SETS: &[MetricSet] = &[];
