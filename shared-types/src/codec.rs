//! The one place that knows which binary serialization the project uses (hot-swap state
//! snapshots, recorder side files). bincode 1.3.3 is pinned: 3.0.0 is a tombstone and the crate is
//! unmaintained (RUSTSEC-2025-0141); switching to postcard or wincode only touches this file.

use serde::{Serialize, de::DeserializeOwned};

/// Error of an encode/decode, with the serializer's own message.
#[derive(Debug)]
pub struct CodecError(pub String);

impl std::fmt::Display for CodecError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "codec error: {}", self.0)
    }
}
impl std::error::Error for CodecError {}

pub fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, CodecError> {
    bincode::serialize(value).map_err(|e| CodecError(e.to_string()))
}

/// As [`encode`], into `buf` (cleared first): a loop that encodes every tick keeps its buffer.
pub fn encode_into<T: Serialize>(value: &T, buf: &mut Vec<u8>) -> Result<(), CodecError> {
    buf.clear();
    bincode::serialize_into(&mut *buf, value).map_err(|e| CodecError(e.to_string()))
}

/// Decoding bounds the allocation by the input length, so a corrupt length prefix cannot make
/// us allocate gigabytes.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    use bincode::Options;
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .allow_trailing_bytes()
        .with_limit(bytes.len() as u64 + 64)
        .deserialize(bytes)
        .map_err(|e| CodecError(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_corrupt_input() {
        let v: (u32, Vec<f64>, String) = (7, vec![1.0, -2.5], "ekf".into());
        let b = encode(&v).unwrap();
        let back: (u32, Vec<f64>, String) = decode(&b).unwrap();
        assert_eq!(v, back);
        // A huge length prefix must fail cleanly instead of allocating.
        let mut bad = b.clone();
        bad[4..12].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode::<(u32, Vec<f64>, String)>(&bad).is_err());
        assert!(decode::<(u32, Vec<f64>, String)>(&b[..5]).is_err());
    }
}
