//! A service's state kept outside its process, so that a restarted instance resumes where the
//! killed one was: a file in shared memory (`/dev/shm/bb_<domain>_<name>.checkpoint`, tmpfs) with
//! two slots written in turn. A slot is [magic, version, sequence, length, FNV-1a hash, bytes]; a
//! reader takes the valid slot with the higher sequence, so an instance killed in the middle of a
//! write leaves the previous checkpoint readable. The pipeline's end removes the file
//! ([`crate::Domain::remove_all`]), as does a clean stop of its owner.

use crate::domain::Domain;
use crate::error::{Error, Result};
use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::PathBuf;

const MAGIC: u64 = 0x6262_636b_7074_0001; // "bbckpt" v1
const HEADER_LEN: usize = 8 + 8 + 8 + 8;
/// The largest state a checkpoint holds.
pub const MAX_STATE_LEN: usize = 64 * 1024 - HEADER_LEN;
const SLOT_LEN: u64 = (HEADER_LEN + MAX_STATE_LEN) as u64;

/// The checkpoint file of service `name` in `domain`.
pub fn path(domain: &Domain, name: &str) -> PathBuf {
    PathBuf::from("/dev/shm").join(format!("bb_{}_{name}.checkpoint", domain.name()))
}

/// Every checkpoint file of `domain` (for its removal at the end of a pipeline).
pub fn files(domain: &Domain) -> Vec<PathBuf> {
    std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name().is_some_and(|n| {
                        // The domain's own, not domain "a_b"'s when this is "a".
                        let n = n.to_string_lossy();
                        n.ends_with(".checkpoint") && domain.owns_file_name(&n)
                    })
                })
                .collect()
        })
        .unwrap_or_default()
}

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A service's checkpoint file, open for writing and reading.
pub struct Checkpoint {
    file: File,
    path: PathBuf,
    seq: u64,
    /// The slot being written (kept: a checkpoint is written every tick).
    buf: Vec<u8>,
}

impl Checkpoint {
    /// Opens (creating it if need be) the checkpoint of `name` in `domain`; what a previous
    /// instance wrote stays readable until the next [`Checkpoint::write`]s overwrite it.
    pub fn open(domain: &Domain, name: &str) -> Result<Self> {
        let path = path(domain, name);
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(Error::io(format!(
                "opening the checkpoint {}",
                path.display()
            )))?;
        let mut c = Self {
            file,
            path,
            seq: 0,
            buf: Vec::with_capacity(HEADER_LEN + 4096),
        };
        // Writes continue the previous instance's sequence, so they are read as newer.
        c.seq = c.newest().map_or(0, |(seq, _)| seq);
        Ok(c)
    }

    /// Continues the newest writer's sequence (a spare opened the file long before it writes):
    /// its next write is read as newer than what the dead instance left.
    pub fn continue_sequence(&mut self) {
        self.seq = self.newest().map_or(0, |(seq, _)| seq);
    }

    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Writes `state` into the older slot.
    pub fn write(&mut self, state: &[u8]) -> Result<()> {
        if state.len() > MAX_STATE_LEN {
            return Err(Error::Setting(format!(
                "checkpoint of {} bytes exceeds the {MAX_STATE_LEN} bytes of {}",
                state.len(),
                self.path.display()
            )));
        }
        self.seq += 1;
        let buf = &mut self.buf;
        buf.clear();
        buf.extend_from_slice(&MAGIC.to_le_bytes());
        buf.extend_from_slice(&self.seq.to_le_bytes());
        buf.extend_from_slice(&(state.len() as u64).to_le_bytes());
        buf.extend_from_slice(&fnv1a(state).to_le_bytes());
        buf.extend_from_slice(state);
        let offset = (self.seq % 2) * SLOT_LEN;
        self.file
            .write_all_at(&self.buf, offset)
            .map_err(Error::io(format!(
                "writing the checkpoint {}",
                self.path.display()
            )))
    }

    /// The newest valid state: (sequence, bytes); `None` if no slot holds one.
    pub fn newest(&self) -> Option<(u64, Vec<u8>)> {
        (0..2)
            .filter_map(|slot| self.read_slot(slot))
            .max_by_key(|(seq, _)| *seq)
    }

    fn read_slot(&self, slot: u64) -> Option<(u64, Vec<u8>)> {
        let mut header = [0u8; HEADER_LEN];
        self.file.read_exact_at(&mut header, slot * SLOT_LEN).ok()?;
        let word = |i: usize| u64::from_le_bytes(header[i * 8..i * 8 + 8].try_into().unwrap());
        let (magic, seq, len, hash) = (word(0), word(1), word(2) as usize, word(3));
        if magic != MAGIC || len > MAX_STATE_LEN {
            return None;
        }
        let mut state = vec![0u8; len];
        self.file
            .read_exact_at(&mut state, slot * SLOT_LEN + HEADER_LEN as u64)
            .ok()?;
        (fnv1a(&state) == hash).then_some((seq, state))
    }

    /// Removes the file (a clean stop: nothing to resume).
    pub fn remove(self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn domain(tag: &str) -> Domain {
        Domain::new(&format!("ckpt{}{tag}", std::process::id())).unwrap()
    }

    #[test]
    fn a_new_instance_reads_the_newest_state_and_a_torn_slot_is_skipped() {
        let d = domain("a");
        let mut c = Checkpoint::open(&d, "sim").unwrap();
        assert!(c.newest().is_none());
        c.write(b"first").unwrap();
        c.write(b"second").unwrap();
        drop(c);
        // The successor sees the last write and continues the sequence.
        let mut c = Checkpoint::open(&d, "sim").unwrap();
        assert_eq!(c.newest().unwrap().1, b"second");
        c.write(b"third").unwrap();
        assert_eq!(c.newest().unwrap().1, b"third");
        // A write cut by a SIGKILL: one byte of the newest slot's state is wrong.
        let (seq, _) = c.newest().unwrap();
        let offset = (seq % 2) * SLOT_LEN + HEADER_LEN as u64;
        c.file.write_all_at(b"X", offset).unwrap();
        assert_eq!(c.newest().unwrap().1, b"second", "the older slot is used");
        assert_eq!(files(&d), vec![c.path().to_path_buf()]);
        c.remove();
        assert!(files(&d).is_empty());
    }

    #[test]
    fn an_oversized_state_is_refused_with_the_file_named() {
        let d = domain("b");
        let mut c = Checkpoint::open(&d, "sim").unwrap();
        let e = c
            .write(&vec![0u8; MAX_STATE_LEN + 1])
            .unwrap_err()
            .to_string();
        assert!(e.contains("checkpoint") && e.contains(".checkpoint"), "{e}");
        c.remove();
    }
}
