//! The header every message starts with.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// Common header. It is the first field of every payload, so tools can read it from any sample.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[type_name("ballbot/Header/v1")]
pub struct Header {
    /// Per-publisher sequence number, starting at 1 for the first message of an instance.
    pub seq: u64,
    /// Simulated time the data refers to, in ns. Lockstep: tick * base period from 0.
    /// Real time: CLOCK_MONOTONIC, so every process agrees without coordination.
    pub stamp_ns: i64,
    /// CLOCK_REALTIME at publish, in ns since the Unix epoch (latency, recording).
    pub wall_ns: u64,
    /// Generation of the producing instance: bumped by every restart or hot-swap.
    pub generation: u32,
    /// Bit flags, see `FLAG_*`.
    pub flags: u32,
}

/// Set on messages the lockstep clock master published before it announced their tick: those
/// may be used within the same tick (sensor data), everything else only from the next tick on.
pub const FLAG_CLOCK_SOURCE: u32 = 1;

impl Header {
    pub fn stamp_s(&self) -> f64 {
        self.stamp_ns as f64 * 1e-9
    }
}
