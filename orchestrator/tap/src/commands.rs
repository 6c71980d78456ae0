//! The subcommands.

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

    fn list(&self, rates: bool, rate_time: f64) -> Result {
        let topics = self.topics()?;
        if topics.is_empty() {
            if !pipeline_running(&self.probe)? {
                return Err(resolve::no_pipeline(&self.probe));
            }
            emit(&format!(
                "no topics in domain '{}'\n",
                self.probe.domain().name()
            ));
            return Ok(());
        }
        let rate = if rates {
            Some(self.measure_rates(&topics, rate_time)?)
        } else {
            None
        };
        emit(&list_table(&topics, rate.as_ref()));
        Ok(())
    }

    fn topics(&self) -> Result<Vec<TopicInfo>> {
        self.probe
            .topics()
            .map_err(Error::runtime("listing the domain's topics"))
    }

    /// Each topic's rate over `rate_time` seconds [Hz], from its publish stamps (receive times
    /// for unknown types).
    fn measure_rates(&self, topics: &[TopicInfo], rate_time: f64) -> Result<HashMap<String, f64>> {
        let names: Vec<String> = topics.iter().map(|t| t.name.clone()).collect();
        let mut subs = subscribe(&self.probe, &names, None, true)?;
        // (count, first, last) of publish stamps (or receive times for unknown types).
        let mut seen: Vec<(u64, u64, u64)> = vec![(0, 0, 0); subs.len()];
        self.pump(&mut subs, deadline(Some(rate_time))?, |ev| {
            if let Ev::Msg {
                i,
                sub,
                bytes,
                recv_wall,
            } = ev
            {
                let t = decode::header(&*sub.codec, bytes)
                    .map(|h| h.wall_ns)
                    .unwrap_or(recv_wall);
                let e = &mut seen[i];
                if e.0 == 0 {
                    e.1 = t;
                }
                e.0 += 1;
                e.2 = t;
            }
            Ok(true)
        })?;
        let mut rate = HashMap::new();
        for (s, (n, a, b)) in subs.iter().zip(seen) {
            let r = if n >= 2 && b > a {
                (n - 1) as f64 / ((b - a) as f64 * 1e-9)
            } else {
                0.0
            };
            rate.insert(s.topic().to_string(), r);
        }
        Ok(rate)
    }

    fn info(&self, topic: &str) -> Result {
        let running = self.topics()?;
        let live = running.iter().find(|t| t.name == topic);
        let spec = shared_types::topics::find(topic);
        let ty = self.topic_type(topic, &running)?;
        let codec = codec_for(&ty.name, ty.size, ty.alignment);
        let mut o = info_type(topic, &ty, &*codec, spec);
        o.push_str(&match live {
            Some(l) => info_live_qos(l),
            None => info_catalogue_qos(spec),
        });
        if codec.has_header() {
            o.push_str(&info_layout(&*codec));
        }
        o.push_str(&match live {
            Some(l) => info_participants(l),
            None => format!(
                "status:  not running in domain '{}'\n",
                self.probe.domain().name()
            ),
        });
        emit(&o);
        Ok(())
    }

    /// The payload type of `topic`: as it runs, else from the catalogue.
    fn topic_type(&self, topic: &str, running: &[TopicInfo]) -> Result<TypeInfo> {
        if let Some(l) = running.iter().find(|t| t.name == topic) {
            return Ok(l.payload.clone());
        }
        let Some(s) = shared_types::topics::find(topic) else {
            return Err(resolve::unknown_topic(&self.probe, topic, running));
        };
        let c = decode::registered(s.type_name).ok_or_else(|| {
            Error::Unavailable(format!(
                "catalogue type '{}' of '{topic}' is not registered",
                s.type_name
            ))
        })?;
        Ok(TypeInfo {
            name: s.type_name.into(),
            size: c.size(),
            alignment: c.alignment(),
        })
    }

    fn echo(
        &self,
        topic: &str,
        count: Option<u64>,
        json: bool,
        field: Option<&str>,
        duration: Option<f64>,
        wait: bool,
    ) -> Result {
        let mut subs = subscribe(&self.probe, &[topic.to_string()], None, wait)?;
        let mut n = 0u64;
        let mut field_err = None;
        self.pump(&mut subs, deadline(duration)?, |ev| {
            let Ev::Msg {
                sub,
                bytes,
                recv_wall,
                ..
            } = ev
            else {
                return Ok(true);
            };
            let to_json = |bytes| {
                sub.codec
                    .to_json(bytes)
                    .map_err(Error::decode("decoding a sample on", topic))
            };
            let line = match (field, json) {
                (Some(path), _) => {
                    let v = to_json(bytes)?;
                    match decode::field(&v, path) {
                        Some(x) if json => format!("{x}\n"),
                        Some(Value::String(s)) => format!("{s}\n"),
                        Some(x) => format!("{x}\n"),
                        None => {
                            field_err = Some(Error::Usage(format!(
                                "'{path}' is not a field of {}; fields: {}",
                                sub.codec.type_name(),
                                decode::field_names(&*sub.codec).join(", ")
                            )));
                            return Ok(false);
                        }
                    }
                }
                (None, true) => format!("{}\n", to_json(bytes)?),
                (None, false) => decode::human(topic, &*sub.codec, bytes, recv_wall),
            };
            if !emit(&line) {
                return Ok(false);
            }
            n += 1;
            Ok(count.is_none_or(|c| n < c))
        })?;
        match field_err {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn stat_loop(&self, a: &StatArgs, delay: bool) -> Result {
        if !(a.every.is_finite() && a.every > 0.0) {
            return Err(Error::Usage(format!(
                "--every {} must be a positive number of seconds",
                a.every
            )));
        }
        let mut subs = subscribe(&self.probe, &a.topics, None, a.wait)?;
        if delay && let Some(s) = subs.iter().find(|s| !s.codec.has_header()) {
            return Err(Error::Usage(format!(
                "'{}' carries '{}', which tap cannot decode: no header, so no publish stamp to measure delay from",
                s.topic(),
                s.codec.type_name()
            )));
        }
        let mut win: Vec<Window> = subs.iter().map(|_| Window::new(a.window)).collect();
        // Per topic: (generation, last publish stamp) for intervals.
        let mut last: Vec<Option<(u32, u64)>> = vec![None; subs.len()];
        let every = Duration::from_secs_f64(a.every);
        let mut next = Instant::now() + every;
        let names: Vec<String> = subs.iter().map(|s| s.topic().to_string()).collect();
        let until = deadline(a.duration)?;
        let report = |win: &[Window], drops: &[DropCounter], fin: bool| -> bool {
            let mut out = String::new();
            for (i, w) in win.iter().enumerate() {
                out.push_str(&stat_line(&names[i], w, &drops[i], delay, a.json, fin));
            }
            emit(&out)
        };
        let mut drops: Vec<DropCounter> = vec![DropCounter::default(); subs.len()];
        self.pump(&mut subs, until, |ev| match ev {
            Ev::Msg {
                i,
                sub,
                bytes,
                recv_wall,
            } => {
                drops[i] = sub.drops.clone();
                let h = decode::header(&*sub.codec, bytes);
                if delay {
                    if let Some(h) = h {
                        win[i].push((recv_wall as f64 - h.wall_ns as f64) * 1e-9);
                    }
                } else {
                    // Intervals between publish stamps: exact whatever tap's own scheduling;
                    // receive times only for types without a header.
                    let (g, t) = h
                        .map(|h| (h.generation, h.wall_ns))
                        .unwrap_or((0, recv_wall));
                    match last[i] {
                        Some((lg, lt)) if lg == g && t > lt => win[i].push((t - lt) as f64 * 1e-9),
                        Some((lg, _)) if lg != g => win[i].clear(),
                        _ => {}
                    }
                    last[i] = Some((g, t));
                }
                Ok(true)
            }
            Ev::Idle => {
                if Instant::now() >= next {
                    next += every;
                    return Ok(report(&win, &drops, false));
                }
                Ok(true)
            }
        })?;
        report(&win, &drops, true);
        Ok(())
    }

    fn hz(&self, a: &StatArgs) -> Result {
        self.stat_loop(a, false)
    }

    fn delay(&self, a: &StatArgs) -> Result {
        self.stat_loop(a, true)
    }

    fn publish(
        &self,
        topic: &str,
        json: &str,
        rate: Option<f64>,
        once: bool,
        count: Option<u64>,
        wait_ms: u64,
    ) -> Result {
        let ty = self.topic_type(topic, &self.topics()?)?;
        let codec = codec_for(&ty.name, ty.size, ty.alignment);
        let v = decode::parse_json_text(topic, &*codec, json.as_bytes())?;
        let template = crate::validate::message(topic, &*codec, &v)?;
        let rate = if once {
            None
        } else {
            Some(rate.unwrap_or(1.0))
        };
        if let Some(r) = rate
            && !(r.is_finite() && r > 0.0 && r <= 100_000.0)
        {
            return Err(Error::Usage(format!(
                "--rate {r} must be in (0, 100000] Hz"
            )));
        }
        let mut publisher = RawPublisher::open(&self.probe, topic, &ty)
            .map_err(Error::runtime(format!("publishing on '{topic}'")))?;
        if once && !self.wait_for_subscriber(&publisher, Duration::from_millis(wait_ms)) {
            return Ok(());
        }
        let sent = self.publish_loop(
            &mut publisher,
            &*codec,
            &template,
            if once { Some(1) } else { count },
            rate.map(|r| Duration::from_secs_f64(1.0 / r)),
        )?;
        // Keep the publisher a moment so consumers that drain once per cycle still find the
        // sample (history keeps it only while the publisher exists).
        self.sleep_interruptible(Duration::from_millis(300));
        eprintln!("tap: published {sent} message(s) on '{topic}'");
        Ok(())
    }

    /// A one-shot goal must reach its consumer: waits up to `wait` for one to be connected
    /// (publishing anyway after that). False when interrupted.
    fn wait_for_subscriber(&self, publisher: &RawPublisher, wait: Duration) -> bool {
        let t0 = Instant::now();
        while publisher.subscriber_count() == 0 && t0.elapsed() < wait {
            if self.shutdown.requested() {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if publisher.subscriber_count() == 0 {
            eprintln!(
                "tap: no subscriber on '{}' after {} ms; publishing anyway",
                publisher.topic(),
                wait.as_millis()
            );
        }
        true
    }

    /// Sends `template` up to `limit` times, one per `period` (back to back without one),
    /// stamped like a real-time service; returns how many were sent.
    fn publish_loop(
        &self,
        publisher: &mut RawPublisher,
        codec: &dyn Codec,
        template: &[u8],
        limit: Option<u64>,
        period: Option<Duration>,
    ) -> Result<u64> {
        let mut seq = 0u64;
        let mut next = Instant::now();
        while !(self.shutdown.requested() || limit.is_some_and(|l| seq >= l)) {
            let mut bytes = template.to_vec();
            seq += 1;
            decode::stamp_realtime(codec, &mut bytes, seq);
            publisher.send(&bytes).map_err(Error::runtime(format!(
                "publishing on '{}'",
                publisher.topic()
            )))?;
            if let Some(p) = period {
                next += p;
                let now = Instant::now();
                if next > now {
                    self.sleep_interruptible(next - now);
                } else {
                    next = now;
                }
            }
        }
        Ok(seq)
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

    fn record(
        &self,
        out: &Path,
        topics: &[String],
        all: bool,
        duration: Option<f64>,
        wait: bool,
    ) -> Result {
        let names = self.record_names(topics, all)?;
        let mut session = RecordSession::start(&self.probe, out, &names, wait)?;
        eprintln!(
            "tap: recording {} topic(s) to {}",
            session.subs.len(),
            out.display()
        );
        let start = Instant::now();
        let until = deadline(duration)?;
        let write_err = self.record_loop(&mut session, until, all)?;
        let RecordSession { rec, subs, .. } = session;
        let fin = rec.finish();
        emit(&record_summary(&subs, start.elapsed().as_secs_f64(), out));
        if let Some(e) = write_err {
            return Err(Error::RecordingCut {
                source: Box::new(e),
            });
        }
        fin
    }

    /// The topics to record: as named (once each), or every running one with `--all`.
    fn record_names(&self, topics: &[String], all: bool) -> Result<Vec<String>> {
        let names: Vec<String> = if all {
            let t = self.topics()?;
            if t.is_empty() && !pipeline_running(&self.probe)? {
                return Err(resolve::no_pipeline(&self.probe));
            }
            t.into_iter().map(|t| t.name).collect()
        } else {
            topics.to_vec()
        };
        if names.is_empty() && !all {
            return Err(Error::usage("name the topics to record, or pass --all"));
        }
        Ok(resolve::unique(&names))
    }

    /// Writes what arrives until a signal, `until`, or a write error, which is returned (the
    /// file is then finished with what it holds). With `all`, topics that appear are added.
    fn record_loop(
        &self,
        session: &mut RecordSession,
        until: Option<Instant>,
        all: bool,
    ) -> Result<Option<Error>> {
        let mut write_err = None;
        loop {
            let next_discovery = Instant::now() + Duration::from_secs(1);
            let RecordSession { rec, subs, chans } = &mut *session;
            self.pump(subs, until, |ev| {
                let r = match ev {
                    Ev::Msg {
                        i,
                        sub,
                        bytes,
                        recv_wall,
                    } => write_msg(rec, chans[i], sub, bytes, recv_wall),
                    Ev::Idle => rec.flush_if_due(),
                };
                match r {
                    Ok(()) => Ok(!(all && Instant::now() >= next_discovery)),
                    Err(e) => {
                        write_err = Some(e);
                        Ok(false)
                    }
                }
            })?;
            if write_err.is_some()
                || self.shutdown.requested()
                || until.is_some_and(|u| Instant::now() >= u)
            {
                return Ok(write_err);
            }
            self.record_new_topics(session)?;
        }
    }

    /// `--all`: picks up topics that appeared since (a service started late).
    fn record_new_topics(&self, session: &mut RecordSession) -> Result {
        let known: Vec<String> = session.subs.iter().map(|s| s.topic().to_string()).collect();
        let new: Vec<String> = running_topics(&self.probe)?
            .into_iter()
            .filter(|n| !known.contains(n))
            .collect();
        if !new.is_empty() {
            for s in subscribe(&self.probe, &new, None, true)? {
                let topic = s.topic().to_string();
                session.add(s)?;
                eprintln!("tap: now also recording '{topic}'");
            }
        }
        Ok(())
    }

    fn replay(&self, file: &Path, speed: f64, looping: bool, only: &[String]) -> Result {
        if !(speed.is_finite() && speed > 0.0) {
            return Err(Error::Usage(format!(
                "--speed {speed} must be a positive number"
            )));
        }
        let rec = mcapio::read_file(file)?;
        if let Some(d) = &rec.damage {
            eprintln!(
                "tap: {}: {d}; replaying the {} message(s) before it",
                file.display(),
                rec.messages.len()
            );
        }
        check_replay_topics(file, &rec, only)?;
        let mut pubs = self.replay_publishers(file, &rec, only)?;
        let mut msgs: Vec<&mcapio::ReadMessage> = rec
            .messages
            .iter()
            .filter(|m| pubs.contains_key(&m.channel))
            .collect();
        msgs.sort_by_key(|m| m.log_time);
        let (Some(first), Some(last)) = (msgs.first(), msgs.last()) else {
            return Err(Error::Recording {
                path: file.to_path_buf(),
                problem: "no messages to replay".into(),
            });
        };
        let (t0, t_last) = (first.log_time, last.log_time);
        eprintln!(
            "tap: replaying {} message(s) on {} topic(s), {:.2} s of recording at x{speed}",
            msgs.len(),
            pubs.len(),
            (t_last - t0) as f64 * 1e-9
        );
        let started = Instant::now();
        let sent = self.replay_loop(&msgs, t0, &mut pubs, speed, looping)?;
        self.sleep_interruptible(Duration::from_millis(200));
        emit(&format!(
            "replayed {sent} message(s) on {} topic(s) in {:.2} s\n",
            pubs.len(),
            started.elapsed().as_secs_f64()
        ));
        Ok(())
    }

    /// A publisher per replayed channel (set up in topic order, for a stable order).
    fn replay_publishers(
        &self,
        file: &Path,
        rec: &mcapio::Recording,
        only: &[String],
    ) -> Result<ReplayPublishers> {
        let mut ids: Vec<u16> = rec
            .channels
            .iter()
            .filter(|(_, c)| only.is_empty() || only.contains(&c.topic))
            .map(|(id, _)| *id)
            .collect();
        ids.sort_by_key(|id| rec.channels[id].topic.clone());
        let mut pubs = ReplayPublishers::new();
        for id in ids {
            let c = &rec.channels[&id];
            if c.size == 0 {
                return Err(Error::Recording {
                    path: file.to_path_buf(),
                    problem: format!(
                        "channel '{}' has no payload size: not a tap recording",
                        c.topic
                    ),
                });
            }
            let codec = codec_for(&c.type_name, c.size, c.alignment);
            let ty = TypeInfo {
                name: c.type_name.clone(),
                size: c.size,
                alignment: c.alignment,
            };
            let p = RawPublisher::open(&self.probe, &c.topic, &ty)
                .map_err(Error::runtime(format!("replaying '{}'", c.topic)))?;
            pubs.insert(id, (codec, p));
        }
        Ok(pubs)
    }

    /// Sends `msgs` (sorted by log time, the first at `t0`) with their recorded spacing scaled
    /// by 1/`speed`, over and over with `looping`; returns how many were sent.
    fn replay_loop(
        &self,
        msgs: &[&mcapio::ReadMessage],
        t0: u64,
        pubs: &mut ReplayPublishers,
        speed: f64,
        looping: bool,
    ) -> Result<u64> {
        let mut sent = 0u64;
        loop {
            let start = Instant::now();
            for m in msgs {
                if self.shutdown.requested() {
                    return Ok(sent);
                }
                let due = start + Duration::from_secs_f64((m.log_time - t0) as f64 * 1e-9 / speed);
                let now = Instant::now();
                if due > now {
                    self.sleep_interruptible(due - now);
                    if self.shutdown.requested() {
                        return Ok(sent);
                    }
                }
                let (codec, p) = pubs
                    .get_mut(&m.channel)
                    .expect("messages are filtered to channels with a publisher");
                replay_one(&**codec, p, m)?;
                sent += 1;
            }
            if !looping {
                return Ok(sent);
            }
        }
    }
}

/// The publishers of a replay, by channel id.
type ReplayPublishers = BTreeMap<u16, (Box<dyn Codec>, RawPublisher)>;

/// A recording's subscriptions and the channel each writes to.
struct RecordSession {
    rec: Recorder,
    subs: Vec<Sub>,
    chans: Vec<u16>,
}

impl RecordSession {
    /// Subscribes to `names`, then creates `out` with a channel per topic.
    fn start(probe: &Probe, out: &Path, names: &[String], wait: bool) -> Result<Self> {
        let subs = subscribe(probe, names, None, wait)?;
        let mut session = RecordSession {
            rec: Recorder::create(out)?,
            subs: Vec::new(),
            chans: Vec::new(),
        };
        for s in subs {
            session.add(s)?;
        }
        Ok(session)
    }

    fn add(&mut self, s: Sub) -> Result {
        self.chans.push(add_channel(&mut self.rec, &s)?);
        self.subs.push(s);
        Ok(())
    }
}

/// What `tap record` prints at the end: totals, then messages and drops per topic.
fn record_summary(subs: &[Sub], secs: f64, out: &Path) -> String {
    let total: u64 = subs.iter().map(|s| s.drops.received).sum();
    let total_drops: u64 = subs.iter().map(|s| s.drops.dropped).sum();
    let mut o = format!(
        "recorded {total} messages ({total_drops} dropped) on {} topic(s) in {secs:.2} s to {}\n{:<28} {:>10} {:>8}\n",
        subs.len(),
        out.display(),
        "TOPIC",
        "MESSAGES",
        "DROPS"
    );
    for s in subs {
        o.push_str(&format!(
            "{:<28} {:>10} {:>8}\n",
            s.topic(),
            s.drops.received,
            s.drops.dropped
        ));
    }
    o
}

/// `--topics` of a replay must be in the file.
fn check_replay_topics(file: &Path, rec: &mcapio::Recording, only: &[String]) -> Result {
    let in_file: Vec<&str> = rec.channels.values().map(|c| c.topic.as_str()).collect();
    for t in only {
        if !in_file.contains(&t.as_str()) {
            let m = resolve::close_matches(t, in_file.iter().copied());
            return Err(Error::Unavailable(format!(
                "topic '{t}' is not in {}{}",
                file.display(),
                if m.is_empty() {
                    format!("; it has: {}", in_file.join(", "))
                } else {
                    format!("; did you mean: {}?", m.join(", "))
                }
            )));
        }
    }
    Ok(())
}

/// Republishes one recorded message, re-stamped with the wall clock of now.
fn replay_one(codec: &dyn Codec, p: &mut RawPublisher, m: &mcapio::ReadMessage) -> Result {
    let topic = p.topic().to_string();
    let v: Value = serde_json::from_slice(&m.data)
        .map_err(PayloadError::json("not JSON", ""))
        .map_err(Error::decode(format!("message {} on", m.sequence), &topic))?;
    let mut bytes = codec
        .parse_json(&v)
        .map_err(Error::decode("replaying a message on", &topic))?;
    decode::set_wall_ns(codec, &mut bytes, wall_ns());
    p.send(&bytes)
        .map_err(Error::runtime(format!("replaying on '{topic}'")))
}

/// `tap info`: the topic, its type, doc and catalogue entry.
fn info_type(
    topic: &str,
    ty: &TypeInfo,
    codec: &dyn Codec,
    spec: Option<shared_types::topics::TopicSpec>,
) -> String {
    let mut o = format!("topic:   {topic}\n");
    o.push_str(&format!(
        "type:    {} ({} bytes, alignment {}){}\n",
        ty.name,
        ty.size,
        ty.alignment,
        if codec.has_header() {
            ""
        } else {
            " - not in the registry, shown as hex"
        }
    ));
    if !codec.doc().trim().is_empty() {
        o.push_str(&format!(
            "doc:     {}\n",
            codec.doc().trim().replace('\n', " ")
        ));
    }
    if let Some(s) = spec {
        o.push_str(&format!(
            "catalog: producer {}, nominal rate {} Hz{}\n",
            s.producer,
            s.rate_hz,
            if s.truth {
                ", TRUTH (evaluation only)"
            } else {
                ""
            }
        ));
    }
    o
}

fn info_live_qos(l: &TopicInfo) -> String {
    let q = &l.qos;
    format!(
        "qos:     history {}, max buffer {}, max borrowed {}, max publishers {}, max subscribers {}, max nodes {}, safe overflow {}{}\n",
        q.history,
        q.max_buffer,
        q.max_borrowed,
        q.max_publishers,
        q.max_subscribers,
        q.max_nodes,
        if q.safe_overflow { "yes" } else { "no" },
        if l.has_event {
            ", with event service"
        } else {
            ""
        }
    )
}

fn info_catalogue_qos(spec: Option<shared_types::topics::TopicSpec>) -> String {
    let q = spec.map(|s| s.qos).unwrap_or(shared_types::Qos::CONTROL);
    format!(
        "qos:     (catalogue) history {}, max buffer {}, buffer {}, max publishers {}, max subscribers {}, max nodes {}\n",
        q.history, q.max_buffer, q.buffer, q.max_publishers, q.max_subscribers, q.max_nodes
    )
}

/// The header and each field: offset, size, type, unit, doc.
fn info_layout(codec: &dyn Codec) -> String {
    let mut o = String::from("layout:\n");
    o.push_str(&format!(
        "  {:>6} {:>6}  {:<24} {:<18} {:<16} doc\n",
        "offset", "size", "field", "type", "unit"
    ));
    o.push_str(&format!(
        "  {:>6} {:>6}  {:<24} {:<18} {:<16} seq, stamp_ns (sim time), wall_ns (publish, CLOCK_REALTIME), generation, flags\n",
        0, 32, "header", "Header", ""
    ));
    for f in codec.fields() {
        o.push_str(&format!(
            "  {:>6} {:>6}  {:<24} {:<18} {:<16} {}\n",
            f.offset, f.size, f.name, f.ty, f.unit, f.doc
        ));
    }
    o
}

fn info_participants(l: &TopicInfo) -> String {
    fn who(p: &Participant) -> String {
        format!(
            "{} (pid {}{})",
            p.node,
            p.pid,
            if p.alive { "" } else { ", DEAD" }
        )
    }
    fn line(label: &str, v: Option<Vec<String>>) -> String {
        match v {
            Some(v) if !v.is_empty() => format!("  {label} {}\n", v.join(", ")),
            Some(_) => format!("  {label} none\n"),
            None => format!("  {label} unknown\n"),
        }
    }
    let mut o = String::from("participants:\n");
    let pubs = l.publishers.as_ref().map(|v| v.iter().map(who).collect());
    o.push_str(&line("publishers: ", pubs));
    let subs = l.subscribers.as_ref().map(|v| {
        v.iter()
            .map(|(p, b)| format!("{} buffer {b}", who(p)))
            .collect()
    });
    o.push_str(&line("subscribers:", subs));
    o.push_str(&format!(
        "  nodes:       {}\n",
        if l.nodes.is_empty() {
            "none".to_string()
        } else {
            l.nodes.iter().map(who).collect::<Vec<_>>().join(", ")
        }
    ));
    o
}

/// `tap list`'s table; a RATE column when rates were measured.
fn list_table(topics: &[TopicInfo], rate: Option<&HashMap<String, f64>>) -> String {
    let mut out = format!(
        "{:<28} {:<32} {:>8} {:>4} {:>4}{}\n",
        "TOPIC",
        "TYPE",
        "SIZE",
        "PUB",
        "SUB",
        if rate.is_some() { "      RATE" } else { "" }
    );
    fn count<T>(v: &Option<Vec<T>>) -> String {
        v.as_ref()
            .map(|v| v.len().to_string())
            .unwrap_or("?".into())
    }
    for t in topics {
        let known = if decode::registered(&t.payload.name).is_some() {
            ""
        } else {
            " (unknown)"
        };
        out.push_str(&format!(
            "{:<28} {:<32} {:>8} {:>4} {:>4}",
            t.name,
            format!("{}{known}", t.payload.name),
            t.payload.size,
            count(&t.publishers),
            count(&t.subscribers),
        ));
        if let Some(rate) = rate {
            out.push_str(&format!(
                " {:>9.1} Hz",
                rate.get(&t.name).copied().unwrap_or(0.0)
            ));
        }
        out.push('\n');
    }
    out
}

fn add_channel(rec: &mut Recorder, s: &Sub) -> Result<u16> {
    rec.add_channel(
        &ChannelDesc {
            topic: s.topic().to_string(),
            type_name: s.codec.type_name().to_string(),
            size: s.codec.size(),
            alignment: s.codec.alignment(),
        },
        &s.codec.schema(),
    )
}

fn write_msg(rec: &mut Recorder, chan: u16, sub: &Sub, bytes: &[u8], recv_wall: u64) -> Result {
    let data = sub
        .codec
        .to_json(bytes)
        .and_then(|v| {
            serde_json::to_vec(&v).map_err(PayloadError::json("encoding the sample as JSON", ""))
        })
        .map_err(Error::decode("recording a sample on", sub.topic()))?;
    match decode::header(&*sub.codec, bytes) {
        Some(h) => rec.write(chan, h.seq, h.wall_ns, h.stamp_ns.max(0) as u64, &data),
        None => rec.write(chan, sub.drops.received, recv_wall, recv_wall, &data),
    }
}

fn stat_line(
    topic: &str,
    w: &Window,
    drops: &DropCounter,
    delay: bool,
    as_json: bool,
    fin: bool,
) -> String {
    let s = w.summary();
    if as_json {
        let mut o = json!({"topic": topic, "n": w.len(), "received": drops.received, "dropped": drops.dropped, "final": fin});
        if let Some(s) = s {
            if delay {
                o["p50_ms"] = json!(s.p50 * 1e3);
                o["p99_ms"] = json!(s.p99 * 1e3);
                o["max_ms"] = json!(s.max * 1e3);
                o["mean_ms"] = json!(s.mean * 1e3);
            } else {
                o["rate_hz"] = json!(if s.mean > 0.0 { 1.0 / s.mean } else { 0.0 });
                o["mean_ms"] = json!(s.mean * 1e3);
                o["min_ms"] = json!(s.min * 1e3);
                o["max_ms"] = json!(s.max * 1e3);
                o["std_ms"] = json!(s.std * 1e3);
            }
        }
        return format!("{o}\n");
    }
    let Some(s) = s else {
        return format!("{topic}: no messages yet\n");
    };
    if delay {
        format!(
            "{topic}: delay p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  mean {:.3} ms  (n {}, dropped {})\n",
            s.p50 * 1e3,
            s.p99 * 1e3,
            s.max * 1e3,
            s.mean * 1e3,
            s.n,
            drops.dropped
        )
    } else {
        format!(
            "{topic}: rate {:.2} Hz  interval mean {:.3} ms  min {:.3} ms  max {:.3} ms  std {:.3} ms  (window {}, dropped {})\n",
            if s.mean > 0.0 { 1.0 / s.mean } else { 0.0 },
            s.mean * 1e3,
            s.min * 1e3,
            s.max * 1e3,
            s.std * 1e3,
            s.n,
            drops.dropped
        )
    }
}
