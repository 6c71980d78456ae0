//! The world outlives the simulator's process: what the sim writes to its checkpoint every tick
//! in real time and hands over in a hot-swap ([`SimCheckpoint`]), and the checks before a
//! successor uses it. A checkpoint of another run's plant (other truth files, load, seed) or of
//! another version of this code is refused, and the successor starts the world afresh.

use crate::plant::{PlantInputs, PlantSnapshot};
use serde::{Deserialize, Serialize};

/// Bumped when [`SimCheckpoint`]'s layout changes.
pub const CHECKPOINT_VERSION: u32 = 1;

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
    pub fn encode(&self) -> Result<Vec<u8>, String> {
        shared_types::codec::encode(self).map_err(|e| e.to_string())
    }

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
        let c = SimCheckpoint {
            version: CHECKPOINT_VERSION,
            fingerprint: fingerprint(&"plant a"),
            t0_ns: Some(5),
            last_stamp_ns: Some(1_000_005),
            carry: PlantInputs::default(),
            arm_was_fresh: true,
            plant: plant.snapshot(),
        };
        let bytes = c.encode().unwrap();
        assert_eq!(SimCheckpoint::decode(&bytes, c.fingerprint).unwrap(), c);
        let e = SimCheckpoint::decode(&bytes, fingerprint(&"plant b")).unwrap_err();
        assert!(e.contains("another plant"), "{e}");
        assert!(SimCheckpoint::decode(&bytes[..bytes.len() / 2], c.fingerprint).is_err());
    }
}
