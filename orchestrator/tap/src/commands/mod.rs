//! The subcommands of `tap`, one module each; this module holds what they share (the probe of
//! the domain, the shutdown flag, the receive pump, the deadline).

mod echo;
mod hz;
mod info;
mod list;
mod publish;
mod record;
mod replay;

use crate::decode::{self, Codec, codec_for};
use crate::error::{Error, PayloadError, Result};
use crate::mcapio::{self, ChannelDesc, Recorder};
use crate::resolve::{self, Sub, pipeline_running, running_topics, subscribe};
use crate::stats::{DropCounter, Window};
use crate::{Cli, Cmd, StatArgs};
use runtime::Domain;
use runtime::clock::wall_ns;
use runtime::discovery::{Participant, Probe, TopicInfo, TypeInfo};
use runtime::raw::{RawPublisher, Waiter};
use runtime::signals::ShutdownFlag;
use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

struct Tap {
    probe: Probe,
    shutdown: ShutdownFlag,
}

pub fn run(cli: Cli) -> Result {
    let domain =
        Domain::resolve(cli.domain.as_deref()).map_err(Error::runtime("choosing the domain"))?;
    let shutdown = ShutdownFlag::install().map_err(Error::os("installing signal handlers"))?;
    let probe = Probe::new(&domain, "tap").map_err(Error::runtime(format!(
        "opening domain '{}'",
        domain.name()
    )))?;
    let tap = Tap { probe, shutdown };
    match cli.cmd {
        Cmd::List { rates, rate_time } => tap.list(rates, rate_time),
        Cmd::Info { topic } => tap.info(&topic),
        Cmd::Echo {
            topic,
            count,
            json,
            field,
            duration,
            wait,
        } => tap.echo(&topic, count, json, field.as_deref(), duration, wait),
        Cmd::Hz(a) => tap.hz(&a),
        Cmd::Delay(a) => tap.delay(&a),
        Cmd::Pub {
            topic,
            json,
            rate,
            once,
            count,
            wait_ms,
        } => tap.publish(&topic, &json, rate, once, count, wait_ms),
        Cmd::Record {
            output,
            topics,
            all,
            duration,
            wait,
        } => tap.record(&output, &topics, all, duration, wait),
        Cmd::Replay {
            file,
            speed,
            looping,
            topics,
        } => tap.replay(&file, speed, looping, &topics),
        Cmd::Serve {
            topics,
            all: _,
            port,
            bind,
            map,
            odom_origin,
            scene_hz,
            backlog_kib,
            duration,
            wait,
        } => crate::serve::run(
            &tap.probe,
            &tap.shutdown,
            &crate::serve::ServeOptions {
                port,
                bind,
                topics,
                map,
                odom_origin,
                scene_hz,
                backlog_kib,
                duration,
                wait,
            },
        ),
    }
}

/// Writes a line to stdout; false once stdout is gone (`tap echo | head`), to stop quietly.
fn emit(s: &str) -> bool {
    let mut o = std::io::stdout().lock();
    o.write_all(s.as_bytes()).and_then(|_| o.flush()).is_ok()
}

pub(crate) fn deadline(duration: Option<f64>) -> Result<Option<Instant>> {
    match duration {
        None => Ok(None),
        Some(d) if d.is_finite() && d >= 0.0 => {
            Ok(Some(Instant::now() + Duration::from_secs_f64(d)))
        }
        Some(d) => Err(Error::Usage(format!(
            "--duration {d} must be a non-negative number of seconds"
        ))),
    }
}

enum Ev<'a> {
    Msg {
        i: usize,
        sub: &'a Sub,
        bytes: &'a [u8],
        recv_wall: u64,
    },
    Idle,
}

impl Tap {
    /// Waits for samples on `subs` and hands each to `f` (with drops already counted), and calls
    /// `f(Idle)` at least every 100 ms. Stops on a signal, at `until`, or when `f` returns false.
    fn pump(
        &self,
        subs: &mut [Sub],
        until: Option<Instant>,
        mut f: impl FnMut(Ev<'_>) -> Result<bool>,
    ) -> Result {
        let waiter = Waiter::new().map_err(Error::runtime("creating a waiter"))?;
        loop {
            if self.shutdown.requested() || until.is_some_and(|u| Instant::now() >= u) {
                return Ok(());
            }
            {
                let refs: Vec<_> = subs.iter().map(|s| &s.sub).collect();
                let mut t = Duration::from_millis(100);
                if let Some(u) = until {
                    t = t.min(u.saturating_duration_since(Instant::now()));
                }
                waiter
                    .wait(&refs, t)
                    .map_err(Error::runtime("waiting for samples"))?;
            }
            for (i, s) in subs.iter_mut().enumerate() {
                loop {
                    let received = s.sub.receive();
                    let Some(sample) = received
                        .map_err(Error::runtime(format!("receiving on '{}'", s.topic())))?
                    else {
                        break;
                    };
                    let recv_wall = wall_ns();
                    if let Some(h) = decode::header(&*s.codec, sample.bytes()) {
                        s.drops.observe(h.generation, h.seq);
                    } else {
                        s.drops.received += 1;
                    }
                    if !f(Ev::Msg {
                        i,
                        sub: s,
                        bytes: sample.bytes(),
                        recv_wall,
                    })? {
                        return Ok(());
                    }
                }
            }
            if !f(Ev::Idle)? {
                return Ok(());
            }
        }
    }

    fn sleep_interruptible(&self, d: Duration) {
        let end = Instant::now() + d;
        while !self.shutdown.requested() {
            let now = Instant::now();
            if now >= end {
                return;
            }
            std::thread::sleep((end - now).min(Duration::from_millis(50)));
        }
    }
}
