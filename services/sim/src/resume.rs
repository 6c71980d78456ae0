//! The world outlives the simulator's process: what the sim writes to its checkpoint every tick
//! in real time and hands over in a hot-swap ([`SimCheckpoint`]), and the checks before a
//! successor uses it. A checkpoint of another run's plant (other truth files, load, seed) or of
//! another version of this code is refused, and the successor starts the world afresh.

use crate::plant::{PlantInputs, PlantSnapshot, PlantSnapshotRef};
use serde::{Deserialize, Serialize};

/// Bumped when [`SimCheckpoint`]'s layout changes.
pub const CHECKPOINT_VERSION: u32 = 2;

/// The simulator's state between two ticks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimCheckpoint {
    pub version: u32,
    /// Of the run's resolved plant settings ([`fingerprint`]).
    pub fingerprint: u64,
    /// Stamp of plant time 0 and of the last tick integrated.
    pub t0_ns: Option<i64>,
    pub last_stamp_ns: Option<i64>,
    /// Commands that arrived on a tick without integration.
    pub carry: PlantInputs,
    pub arm_was_fresh: bool,
    pub plant: PlantSnapshot,
}

/// [`SimCheckpoint`] as the running sim writes it: borrowed, the same bytes.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SimCheckpointRef<'a> {
    pub version: u32,
    pub fingerprint: u64,
    pub t0_ns: Option<i64>,
    pub last_stamp_ns: Option<i64>,
    pub carry: PlantInputs,
    pub arm_was_fresh: bool,
    pub plant: PlantSnapshotRef<'a>,
}

impl SimCheckpointRef<'_> {
    /// Into `buf` (cleared first).
    pub fn encode_into(&self, buf: &mut Vec<u8>) -> Result<(), String> {
        shared_types::codec::encode_into(self, buf).map_err(|e| e.to_string())
    }
}

/// FNV-1a of the resolved settings as JSON: equal settings, equal fingerprint.
pub fn fingerprint<T: Serialize>(settings: &T) -> u64 {
    let json = serde_json::to_vec(settings).unwrap_or_default();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in json {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl SimCheckpoint {
    /// Decodes and checks a checkpoint for a plant with settings fingerprint `expected`.
    pub fn decode(bytes: &[u8], expected: u64) -> Result<Self, String> {
        let c: Self = shared_types::codec::decode(bytes)
            .map_err(|e| format!("the checkpoint does not decode ({e})"))?;
        if c.version != CHECKPOINT_VERSION {
            return Err(format!(
                "the checkpoint is of version {}, this sim writes {CHECKPOINT_VERSION}",
                c.version
            ));
        }
        if c.fingerprint != expected {
            return Err("the checkpoint is of another plant (truth files, load or seed)".into());
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::{Plant, PlantConfig};

    #[test]
    fn a_checkpoint_round_trips_and_another_plants_is_refused() {
        let plant = Plant::new(PlantConfig::default()).unwrap();
        let written = SimCheckpointRef {
            version: CHECKPOINT_VERSION,
            fingerprint: fingerprint(&"plant a"),
            t0_ns: Some(5),
            last_stamp_ns: Some(1_000_005),
            carry: PlantInputs::default(),
            arm_was_fresh: true,
            plant: plant.snapshot(),
        };
        let mut bytes = vec![1, 2, 3];
        written.encode_into(&mut bytes).unwrap();
        let c = SimCheckpoint::decode(&bytes, written.fingerprint).unwrap();
        // The borrowed form decodes as the owned one, field for field.
        assert_eq!(c.plant.state.as_slice(), written.plant.state);
        assert_eq!(&c.plant.sensors, written.plant.sensors);
        assert_eq!(&c.plant.watchdog, written.plant.watchdog);
        assert_eq!(
            (c.t0_ns, c.last_stamp_ns, c.arm_was_fresh),
            (Some(5), Some(1_000_005), true)
        );
        let e = SimCheckpoint::decode(&bytes, fingerprint(&"plant b")).unwrap_err();
        assert!(e.contains("another plant"), "{e}");
        assert!(SimCheckpoint::decode(&bytes[..bytes.len() / 2], c.fingerprint).is_err());
    }
}
