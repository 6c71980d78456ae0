//! The in-process recorder: a lockstep participant (or a real-time loop) that writes every
//! message of the chosen topics as JSON lines. In lockstep the file is deterministic: messages are
//! taken as visible at each tick (the same rule as every input), sorted by (stamp, topic, seq),
//! and the wall-clock publish time is zeroed, so the same config and seed give the same bytes.
//! The loop only copies the messages out; a writer thread formats and writes them (JSON costs
//! microseconds per message, and in lockstep every tick waits for the recorder's acknowledgement).

use crate::error::{Error, Result};
use runtime::context::RuntimeArgs;
use runtime::signals::ShutdownFlag;
use runtime::{ClockMode, Context, Input, LoopSpec, Tick};
use shared_types::{Message, MessageVisitor, visit_type};
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::Duration;

/// Rate of the recorder's drain cycle.
pub const RECORDER_RATE_HZ: f64 = 100.0;
pub const RECORDER_NAME: &str = "recorder";

/// A message copied out of shared memory, formatted later by the writer thread.
type Line = Box<dyn FnOnce() -> String + Send>;

/// Sort key (stamp, topic index, seq) and the deferred line.
type Entry = (i64, usize, u64, Line);

/// Batches in flight to the writer: bounded, so a slow disk slows the run instead of growing
/// memory without limit (nothing is dropped).
const WRITER_QUEUE_BATCHES: usize = 256;

trait Stream {
    fn take(&mut self, tick: &Tick, out: &mut Vec<Entry>) -> runtime::Result<()>;
}

struct TypedStream<T: Message> {
    index: usize,
    topic: Arc<str>,
    input: Input<T>,
}

impl<T: Message> Stream for TypedStream<T> {
    fn take(&mut self, tick: &Tick, out: &mut Vec<Entry>) -> runtime::Result<()> {
        for (m, _) in self.input.take_all(tick)? {
            let h = *m.header();
            let topic = self.topic.clone();
            let line: Line = Box::new(move || {
                format!(
                    "{{\"t\":{},\"topic\":\"{}\",\"msg\":{}}}",
                    h.stamp_ns,
                    topic,
                    shared_types::registry::deterministic_json(&m)
                )
            });
            out.push((h.stamp_ns, self.index, h.seq, line));
        }
        Ok(())
    }
}

/// Formats and writes sorted batches until the channel closes; returns the lines written.
fn write_lines(
    batches: std::sync::mpsc::Receiver<Vec<Entry>>,
    mut w: std::io::BufWriter<std::fs::File>,
) -> std::io::Result<u64> {
    let mut n = 0;
    for batch in batches {
        for (_, _, _, line) in batch {
            w.write_all(line().as_bytes())?;
            w.write_all(b"\n")?;
            n += 1;
        }
    }
    w.flush()?;
    Ok(n)
}

struct Opener<'a> {
    ctx: &'a Context,
    topic: String,
    index: usize,
}

impl MessageVisitor for Opener<'_> {
    type Output = runtime::Result<Box<dyn Stream>>;
    fn visit<T: Message>(self) -> Self::Output {
        let spec = shared_types::topics::find(&self.topic).expect("validated topic");
        let input = self.ctx.input_named::<T>(
            &self.topic,
            &spec.qos,
            spec.qos.max_buffer,
            Duration::MAX,
        )?;
        Ok(Box::new(TypedStream {
            index: self.index,
            topic: self.topic.into(),
            input,
        }))
    }
}

/// Shared progress of a running recorder.
#[derive(Default)]
pub struct Progress {
    /// Simulated time of the last drained tick [ns].
    pub stamp_ns: AtomicI64,
    pub messages: AtomicU64,
    /// CLOCK_REALTIME of the first and the latest drain: the realtime factor is measured
    /// between them, so process start-up is not counted.
    pub first_wall_ns: AtomicU64,
    pub last_wall_ns: AtomicU64,
    /// Stamp of the first drain: real-time stamps are CLOCK_MONOTONIC, not from 0.
    pub first_stamp_ns: AtomicI64,
    /// Lockstep: participants the clock master dropped, as it last announced.
    pub lockstep_dropped: std::sync::atomic::AtomicU32,
}

impl Progress {
    /// After a drain of the tick stamped `stamp_ns`: `total` messages so far.
    fn drained(&self, stamp_ns: i64, total: u64, lockstep_dropped: u32) {
        let now = runtime::clock::wall_ns();
        if self
            .first_wall_ns
            .compare_exchange(0, now, Ordering::Relaxed, Ordering::Relaxed)
            .is_ok()
        {
            self.first_stamp_ns.store(stamp_ns, Ordering::Relaxed);
        }
        self.last_wall_ns.store(now, Ordering::Relaxed);
        self.stamp_ns.store(stamp_ns, Ordering::Relaxed);
        self.messages.store(total, Ordering::Relaxed);
        self.lockstep_dropped
            .store(lockstep_dropped, Ordering::Relaxed);
    }

    /// Simulated time covered so far [ns].
    pub fn elapsed_sim_ns(&self) -> i64 {
        self.stamp_ns.load(Ordering::Relaxed) - self.first_stamp_ns.load(Ordering::Relaxed)
    }

    /// Simulated seconds per wall-clock second between the first and the latest drain.
    pub fn realtime_factor(&self) -> f64 {
        let wall = self
            .last_wall_ns
            .load(Ordering::Relaxed)
            .saturating_sub(self.first_wall_ns.load(Ordering::Relaxed));
        let sim = self.elapsed_sim_ns().max(0) as f64;
        if wall == 0 { 0.0 } else { sim / wall as f64 }
    }
}

pub struct RecorderSpec {
    pub domain: String,
    pub mode: ClockMode,
    pub base_rate_hz: f64,
    pub topics: Vec<String>,
    pub out: PathBuf,
}

/// One stream per recorded topic, typed from the catalogue.
fn open_streams(ctx: &Context, topics: &[String]) -> Result<Vec<Box<dyn Stream>>> {
    let mut streams = Vec::new();
    for (i, t) in topics.iter().enumerate() {
        let type_name = shared_types::topics::find(t)
            .ok_or_else(|| Error::invalid(format!("record: unknown topic '{t}'")))?
            .type_name;
        let s = visit_type(
            type_name,
            Opener {
                ctx,
                topic: t.clone(),
                index: i,
            },
        )
        .ok_or_else(|| Error::invalid(format!("record: no decoder for type '{type_name}'")))?
        .map_err(Error::runtime(format!("recording topic '{t}'")))?;
        streams.push(s);
    }
    Ok(streams)
}

/// Runs the recorder until the lockstep run ends or `shutdown` is set. Call on its own thread:
/// iceoryx2 ipc ports are not Send, so everything is created here.
pub fn run(spec: RecorderSpec, shutdown: ShutdownFlag, progress: Arc<Progress>) -> Result<u64> {
    let args = RuntimeArgs {
        domain: Some(spec.domain.clone()),
        lockstep: spec.mode == ClockMode::Lockstep,
        realtime: spec.mode == ClockMode::Realtime,
        name: Some(RECORDER_NAME.into()),
        base_rate_hz: Some(spec.base_rate_hz),
        ..Default::default()
    };
    let ctx = Context::with_shutdown(RECORDER_NAME, &args, shutdown)
        .map_err(Error::runtime("starting the recorder"))?;
    let mut streams = open_streams(&ctx, &spec.topics)?;
    let file = std::fs::File::create(&spec.out).map_err(Error::io("creating", &spec.out))?;
    let (to_writer, batches) = std::sync::mpsc::sync_channel::<Vec<Entry>>(WRITER_QUEUE_BATCHES);
    let writer = std::thread::Builder::new()
        .name("recorder-writer".into())
        .spawn(move || write_lines(batches, std::io::BufWriter::new(file)))
        .map_err(Error::io("starting the writer thread of", &spec.out))?;
    let mut batch: Vec<Entry> = Vec::new();
    let mut total = 0u64;
    // False once the writer stopped (an I/O error, reported when it is joined).
    let mut writer_alive = true;
    let mut send_batch = |batch: &mut Vec<Entry>| -> u64 {
        batch.sort_by_key(|a| (a.0, a.1, a.2));
        let n = batch.len() as u64;
        if writer_alive && n > 0 && to_writer.send(std::mem::take(batch)).is_err() {
            writer_alive = false;
        }
        batch.clear();
        n
    };
    let outcome = ctx.run(LoopSpec::periodic(RECORDER_RATE_HZ), |tick| {
        for s in streams.iter_mut() {
            s.take(tick, &mut batch)?;
        }
        total += send_batch(&mut batch);
        progress.drained(tick.stamp_ns, total, ctx.lockstep_dropped());
        Ok(())
    });
    // The end-of-run message carries the final count.
    progress
        .lockstep_dropped
        .store(ctx.lockstep_dropped(), Ordering::Relaxed);
    // Whatever was published up to the end of the run, including the last tick's outputs.
    let end = Tick {
        index: u64::MAX,
        stamp_ns: i64::MAX,
        period_ns: 0,
        cycle: 0,
        mode: spec.mode,
    };
    for s in streams.iter_mut() {
        s.take(&end, &mut batch)
            .map_err(Error::runtime("taking the last messages"))?;
    }
    total += send_batch(&mut batch);
    drop(to_writer);
    let written = writer
        .join()
        .map_err(|_| Error::invalid("the recorder's writer thread panicked"))?
        .map_err(Error::io("writing", &spec.out))?;
    debug_assert_eq!(written, total);
    outcome.map_err(Error::runtime("the recorder's loop"))?;
    progress.messages.store(written, Ordering::Relaxed);
    Ok(written)
}
