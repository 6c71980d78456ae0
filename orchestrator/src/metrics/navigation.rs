//! Metric sets of the navigation experiments (`navigate`, `navigate-random`).

use super::MetricSet;

pub const SETS: &[MetricSet] = &[];
