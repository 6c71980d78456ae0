//! MCAP recording and tolerant reading.
//!
//! Layout of our files: one channel per topic, message encoding `json`, schema encoding
//! `jsonschema` (named by the versioned type name): Foxglove, Lichtblick and Rerun open this
//! directly. Channel metadata keeps what replay needs to recreate the iceoryx2 service:
//! `type_name`, `size`, `alignment`.
//!
//! Times: `log_time` = header `wall_ns` (CLOCK_REALTIME at publish, so the viewers show real
//! dates and a channel's log times never go backwards for one publisher), `publish_time` =
//! header `stamp_ns` (simulated time, clamped at 0), `sequence` = header `seq` (low 32 bits).
//! Replay reproduces the original timing from `log_time`. Unknown types (no header) use the
//! receive time for both.
//!
//! Crash safety: the writer closes its chunk and flushes to the OS every `FLUSH_INTERVAL`, so a
//! SIGKILL loses at most that much; the file then lacks its summary and footer, which the
//! reader here (and `mcap`'s own with `IgnoreEndMagic`) tolerates.

use crate::error::{Error, PayloadError, Result};
use mcap::read::ChunkReader;
use mcap::records::Record;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub const FLUSH_INTERVAL: Duration = Duration::from_millis(100);

/// What a channel carries.
#[derive(Debug, Clone)]
pub struct ChannelDesc {
    pub topic: String,
    pub type_name: String,
    pub size: usize,
    pub alignment: usize,
}

pub struct Recorder {
    w: mcap::Writer<BufWriter<File>>,
    /// The file, for errors.
    path: PathBuf,
    last_flush: Instant,
}

impl Recorder {
    pub fn create(path: &Path) -> Result<Self> {
        let f = File::create(path).map_err(Error::io("creating", path))?;
        let w = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .chunk_size(Some(1 << 20))
            .create(BufWriter::new(f))
            .map_err(Error::mcap("starting the recording", path))?;
        Ok(Self {
            w,
            path: path.to_path_buf(),
            last_flush: Instant::now(),
        })
    }

    /// Adds a channel with its JSON schema; returns its id.
    pub fn add_channel(&mut self, c: &ChannelDesc, schema: &serde_json::Value) -> Result<u16> {
        let data = serde_json::to_vec(schema)
            .map_err(PayloadError::json("encoding the schema", ""))
            .map_err(Error::decode("recording", &c.topic))?;
        let sid = self
            .w
            .add_schema(&c.type_name, "jsonschema", &data)
            .map_err(Error::mcap(
                format!("adding schema {}", c.type_name),
                &self.path,
            ))?;
        let mut meta = BTreeMap::new();
        meta.insert("type_name".to_string(), c.type_name.clone());
        meta.insert("size".to_string(), c.size.to_string());
        meta.insert("alignment".to_string(), c.alignment.to_string());
        self.w
            .add_channel(sid, &c.topic, "json", &meta)
            .map_err(Error::mcap(
                format!("adding channel {}", c.topic),
                &self.path,
            ))
    }

    pub fn write(
        &mut self,
        channel: u16,
        seq: u64,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result {
        let h = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: seq as u32,
            log_time,
            publish_time,
        };
        self.w
            .write_to_known_channel(&h, data)
            .map_err(Error::mcap("writing a message", &self.path))?;
        self.flush_if_due()
    }

    /// Closes the chunk and hands the bytes to the OS if the flush interval passed.
    pub fn flush_if_due(&mut self) -> Result {
        if self.last_flush.elapsed() >= FLUSH_INTERVAL {
            self.last_flush = Instant::now();
            self.w
                .flush()
                .map_err(Error::mcap("flushing", &self.path))?;
        }
        Ok(())
    }

    /// Writes the summary and footer.
    pub fn finish(mut self) -> Result {
        self.w
            .finish()
            .map_err(Error::mcap("finishing", &self.path))?;
        Ok(())
    }
}

/// One message read back.
#[derive(Debug, Clone)]
pub struct ReadMessage {
    pub channel: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// Where and why reading stopped early.
#[derive(Debug, Clone, PartialEq)]
pub struct Damage {
    pub offset: u64,
    pub reason: String,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stopped at byte {}: {}", self.offset, self.reason)
    }
}

#[derive(Debug, Default)]
pub struct Recording {
    pub channels: HashMap<u16, ChannelDesc>,
    pub schemas: HashMap<u16, (String, String, Vec<u8>)>,
    pub messages: Vec<ReadMessage>,
    /// None for a complete, undamaged file.
    pub damage: Option<Damage>,
}

/// A step of reading a file; Err is why reading stops there (the damage's reason).
type Reading<T = ()> = std::result::Result<T, String>;

#[derive(Default)]
struct Acc {
    rec: Recording,
    /// channel id -> schema id, resolved once all records are in.
    chan_schema: HashMap<u16, u16>,
}

impl Acc {
    /// Takes one record; Err(reason) stops the read.
    fn take(&mut self, r: Record<'_>) -> Reading {
        match r {
            Record::Schema { header, data } => {
                self.rec
                    .schemas
                    .insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(c) => {
                let meta_num = |k: &str| c.metadata.get(k).and_then(|v| v.parse::<usize>().ok());
                let type_name = c.metadata.get("type_name").cloned().unwrap_or_default();
                self.chan_schema.insert(c.id, c.schema_id);
                self.rec.channels.insert(
                    c.id,
                    ChannelDesc {
                        topic: c.topic,
                        type_name,
                        size: meta_num("size").unwrap_or(0),
                        alignment: meta_num("alignment").unwrap_or(1),
                    },
                );
            }
            Record::Message { header, data } => {
                if !self.rec.channels.contains_key(&header.channel_id) {
                    return Err(format!(
                        "message on undeclared channel {}",
                        header.channel_id
                    ));
                }
                self.rec.messages.push(ReadMessage {
                    channel: header.channel_id,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data: data.into_owned(),
                });
            }
            _ => {}
        }
        Ok(())
    }

    fn finish(mut self) -> Recording {
        // A foreign file without our metadata: fall back to the schema name as the type.
        for (id, c) in self.rec.channels.iter_mut() {
            if c.type_name.is_empty()
                && let Some((name, _, _)) = self
                    .chan_schema
                    .get(id)
                    .and_then(|s| self.rec.schemas.get(s))
            {
                c.type_name = name.clone();
            }
        }
        self.rec
    }
}

/// Reads an MCAP file up to the first damage (truncation, corrupt record, CRC mismatch).
pub fn read_bytes(buf: &[u8]) -> Recording {
    let mut acc = Acc::default();
    if !buf.starts_with(mcap::MAGIC) {
        return acc.stop(0, "not an MCAP file (bad magic)".into());
    }
    let mut off = mcap::MAGIC.len();
    loop {
        let (op, body) = match next_record(buf, off) {
            Ok(r) => r,
            Err(reason) => return acc.stop(off, reason),
        };
        match acc.take_top(buf, off, op, body) {
            Ok(Next::More) => off += RECORD_HEADER + body.len(),
            Ok(Next::End) => return acc.finish(),
            Err((at, reason)) => return acc.stop(at, reason),
        }
    }
}

/// Opcode (1 byte) and length (u64) before each record's body.
const RECORD_HEADER: usize = 9;

/// The opcode and body of the top-level record at `off`, or why there is none.
fn next_record(buf: &[u8], off: usize) -> Reading<(u8, &[u8])> {
    if off == buf.len() {
        return Err("the file ends without a footer (the recording was interrupted)".into());
    }
    if buf.len() - off < RECORD_HEADER {
        return Err(format!(
            "a record header is cut off ({} of 9 bytes)",
            buf.len() - off
        ));
    }
    let op = buf[off];
    let len = u64::from_le_bytes(buf[off + 1..off + 9].try_into().unwrap_or([0; 8]));
    let avail = (buf.len() - off - RECORD_HEADER) as u64;
    if len > avail {
        return Err(format!(
            "record 0x{op:02x} of {len} bytes is cut off after {avail} bytes"
        ));
    }
    let body_at = off + RECORD_HEADER;
    Ok((op, &buf[body_at..body_at + len as usize]))
}

/// Whether reading goes on after a top-level record.
enum Next {
    More,
    End,
}

impl Acc {
    /// The recording read so far, with where and why reading stopped.
    fn stop(self, offset: usize, reason: String) -> Recording {
        let mut r = self.finish();
        r.damage = Some(Damage {
            offset: offset as u64,
            reason,
        });
        r
    }

    /// Applies the top-level record `op`/`body` found at `off` of `buf`; `End` at a footer
    /// followed by the end magic, Err((offset, reason)) where reading must stop.
    fn take_top(
        &mut self,
        buf: &[u8],
        off: usize,
        op: u8,
        body: &[u8],
    ) -> std::result::Result<Next, (usize, String)> {
        let rec = mcap::parse_record(op, body)
            .map_err(|e| (off, format!("corrupt record 0x{op:02x}: {e}")))?;
        match rec {
            Record::Chunk { header, data } => self.take_chunk(header, &data).map_err(|e| (off, e)),
            Record::Footer(_) => {
                let end = off + RECORD_HEADER + body.len();
                if !buf[end..].starts_with(mcap::MAGIC) {
                    return Err((end, "the end magic is missing".into()));
                }
                return Ok(Next::End);
            }
            other => self.take(other).map_err(|e| (off, e)),
        }?;
        Ok(Next::More)
    }

    /// Takes a chunk's records, all or nothing: the CRC is checked at the chunk's end, so
    /// records of a corrupt chunk are only applied once the whole chunk read cleanly.
    fn take_chunk(&mut self, header: mcap::records::ChunkHeader, data: &[u8]) -> Reading {
        let reader =
            ChunkReader::new(header, data).map_err(|e| format!("unreadable chunk: {e}"))?;
        let records: Vec<_> = reader
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| format!("corrupt chunk: {e}"))?;
        for r in records {
            self.take(r)?;
        }
        Ok(())
    }
}

pub fn read_file(path: &Path) -> Result<Recording> {
    let buf = std::fs::read(path).map_err(Error::io("reading", path))?;
    Ok(read_bytes(&buf))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_file(dir: &Path, n: u64) -> std::path::PathBuf {
        let p = dir.join("t.mcap");
        let mut r = Recorder::create(&p).unwrap();
        let c = ChannelDesc {
            topic: "a/b".into(),
            type_name: "x/T/v1".into(),
            size: 4,
            alignment: 4,
        };
        let id = r
            .add_channel(&c, &serde_json::json!({"type": "object"}))
            .unwrap();
        for i in 0..n {
            r.write(id, i, 1000 + i, i, format!("{{\"i\":{i}}}").as_bytes())
                .unwrap();
            // Force several chunks so truncation has a boundary to stop at.
            if i % 10 == 9 {
                r.w.flush().unwrap();
            }
        }
        r.finish().unwrap();
        p
    }

    #[test]
    fn complete_file_reads_fully() {
        let d = std::env::temp_dir().join(format!("tap-mcap-{}-a", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = sample_file(&d, 35);
        let r = read_file(&p).unwrap();
        assert!(r.damage.is_none(), "{:?}", r.damage);
        assert_eq!(r.messages.len(), 35);
        let c = &r.channels[&r.messages[0].channel];
        assert_eq!(
            (c.topic.as_str(), c.type_name.as_str(), c.size),
            ("a/b", "x/T/v1", 4)
        );
        assert_eq!(r.messages[34].log_time, 1034);
        // The mcap crate's own reader agrees, schema included.
        let buf = std::fs::read(&p).unwrap();
        let msgs: Vec<_> = mcap::MessageStream::new(&buf)
            .unwrap()
            .collect::<std::result::Result<_, _>>()
            .unwrap();
        assert_eq!(msgs.len(), 35);
        assert_eq!(
            msgs[0].channel.schema.as_ref().unwrap().encoding,
            "jsonschema"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn truncated_and_corrupt_files_read_up_to_the_damage() {
        let d = std::env::temp_dir().join(format!("tap-mcap-{}-b", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = sample_file(&d, 35);
        let full = std::fs::read(&p).unwrap();
        let whole = read_bytes(&full).messages.len();
        // Cut in the middle: some whole chunks survive, the damage offset is before the cut.
        let cut = full.len() / 2;
        let r = read_bytes(&full[..cut]);
        let dmg = r.damage.clone().unwrap();
        assert!(
            dmg.offset <= cut as u64 && dmg.reason.contains("cut off"),
            "{dmg}"
        );
        assert!(!r.messages.is_empty() && r.messages.len() < whole);
        assert!(
            r.messages.len().is_multiple_of(10),
            "whole chunks only: {}",
            r.messages.len()
        );
        // Corrupt one message inside the second chunk (data is uncompressed): its CRC fails,
        // the first chunk's 10 messages survive and the damage points at the second chunk.
        let mut bad = full.clone();
        let at = full.windows(8).position(|w| w == b"{\"i\":15}").unwrap();
        bad[at + 5] = b'7';
        let r2 = read_bytes(&bad);
        let d2 = r2.damage.unwrap();
        assert!(d2.reason.contains("corrupt chunk"), "{d2}");
        assert!(d2.offset < at as u64);
        assert_eq!(r2.messages.len(), 10);
        assert_eq!(read_bytes(b"hello").damage.unwrap().offset, 0);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
