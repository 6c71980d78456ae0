//! The subcommands.

use crate::decode::{self, Codec, codec_for};
use crate::mcapio::{self, ChannelDesc, Recorder};
use crate::resolve::{self, Sub, subscribe};
use crate::stats::{DropCounter, Window};
use crate::{Cli, Cmd, StatArgs};
use runtime::Domain;
use runtime::clock::{monotonic_ns, wall_ns};
use runtime::discovery::{Probe, TypeInfo};
use runtime::raw::{RawPublisher, Waiter};
use runtime::signals::ShutdownFlag;
use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::time::{Duration, Instant};

type R<T = ()> = Result<T, String>;

struct Tap {
    probe: Probe,
    shutdown: ShutdownFlag,
}

pub fn run(cli: Cli) -> R {
    let domain = Domain::resolve(cli.domain.as_deref()).map_err(|e| e.to_string())?;
    let shutdown =
        ShutdownFlag::install().map_err(|e| format!("installing signal handlers: {e}"))?;
    let probe = Probe::new(&domain, "tap").map_err(|e| e.to_string())?;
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

fn deadline(duration: Option<f64>) -> R<Option<Instant>> {
    match duration {
        None => Ok(None),
        Some(d) if d.is_finite() && d >= 0.0 => {
            Ok(Some(Instant::now() + Duration::from_secs_f64(d)))
        }
        Some(d) => Err(format!(
            "--duration {d} must be a non-negative number of seconds"
        )),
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
        mut f: impl FnMut(Ev<'_>) -> R<bool>,
    ) -> R {
        let waiter = Waiter::new().map_err(|e| e.to_string())?;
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
                waiter.wait(&refs, t).map_err(|e| e.to_string())?;
            }
            for (i, s) in subs.iter_mut().enumerate() {
                loop {
                    let Some(sample) = s.sub.receive().map_err(|e| e.to_string())? else {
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

    fn list(&self, rates: bool, rate_time: f64) -> R {
        let topics = self.probe.topics().map_err(|e| e.to_string())?;
        if topics.is_empty() {
            if !self.probe.pipeline_running().map_err(|e| e.to_string())? {
                return Err(resolve::no_pipeline(&self.probe));
            }
            emit(&format!(
                "no topics in domain '{}'\n",
                self.probe.domain().name()
            ));
            return Ok(());
        }
        let mut rate = HashMap::new();
        if rates {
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
            for (s, (n, a, b)) in subs.iter().zip(seen) {
                let r = if n >= 2 && b > a {
                    (n - 1) as f64 / ((b - a) as f64 * 1e-9)
                } else {
                    0.0
                };
                rate.insert(s.topic().to_string(), r);
            }
        }
        let mut out = format!(
            "{:<28} {:<32} {:>8} {:>4} {:>4}{}\n",
            "TOPIC",
            "TYPE",
            "SIZE",
            "PUB",
            "SUB",
            if rates { "      RATE" } else { "" }
        );
        let count = |v: &Option<Vec<_>>| {
            v.as_ref()
                .map(|v| v.len().to_string())
                .unwrap_or("?".into())
        };
        for t in &topics {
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
                t.subscribers
                    .as_ref()
                    .map(|v| v.len().to_string())
                    .unwrap_or("?".into()),
            ));
            if rates {
                out.push_str(&format!(
                    " {:>9.1} Hz",
                    rate.get(&t.name).copied().unwrap_or(0.0)
                ));
            }
            out.push('\n');
        }
        emit(&out);
        Ok(())
    }

    fn info(&self, topic: &str) -> R {
        let running = self.probe.topics().map_err(|e| e.to_string())?;
        let live = running.iter().find(|t| t.name == topic);
        let spec = shared_types::topics::find(topic);
        if live.is_none() && spec.is_none() {
            return Err(resolve::unknown_topic(&self.probe, topic, &running));
        }
        let (type_name, size, align) = match (live, spec) {
            (Some(l), _) => (l.payload.name.clone(), l.payload.size, l.payload.alignment),
            (None, Some(s)) => {
                let c = decode::registered(s.type_name).ok_or("catalogue type not registered")?;
                (s.type_name.to_string(), c.size(), c.alignment())
            }
            (None, None) => unreachable!("checked above"),
        };
        let codec = codec_for(&type_name, size, align);
        let mut o = String::new();
        o.push_str(&format!("topic:   {topic}\n"));
        o.push_str(&format!(
            "type:    {type_name} ({size} bytes, alignment {align}){}\n",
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
        match live {
            Some(l) => {
                let q = &l.qos;
                o.push_str(&format!(
                    "qos:     history {}, max buffer {}, max borrowed {}, max publishers {}, max subscribers {}, max nodes {}, safe overflow {}{}\n",
                    q.history,
                    q.max_buffer,
                    q.max_borrowed,
                    q.max_publishers,
                    q.max_subscribers,
                    q.max_nodes,
                    if q.safe_overflow { "yes" } else { "no" },
                    if l.has_event { ", with event service" } else { "" }
                ));
            }
            None => {
                let q = spec.map(|s| s.qos).unwrap_or(shared_types::Qos::CONTROL);
                o.push_str(&format!(
                    "qos:     (catalogue) history {}, max buffer {}, buffer {}, max publishers {}, max subscribers {}, max nodes {}\n",
                    q.history, q.max_buffer, q.buffer, q.max_publishers, q.max_subscribers, q.max_nodes
                ));
            }
        }
        if codec.has_header() {
            o.push_str("layout:\n");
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
        }
        match live {
            None => o.push_str(&format!(
                "status:  not running in domain '{}'\n",
                self.probe.domain().name()
            )),
            Some(l) => {
                let who = |p: &runtime::discovery::Participant| {
                    format!(
                        "{} (pid {}{})",
                        p.node,
                        p.pid,
                        if p.alive { "" } else { ", DEAD" }
                    )
                };
                o.push_str("participants:\n");
                match &l.publishers {
                    Some(v) if !v.is_empty() => o.push_str(&format!(
                        "  publishers:  {}\n",
                        v.iter().map(who).collect::<Vec<_>>().join(", ")
                    )),
                    Some(_) => o.push_str("  publishers:  none\n"),
                    None => o.push_str("  publishers:  unknown\n"),
                }
                match &l.subscribers {
                    Some(v) if !v.is_empty() => o.push_str(&format!(
                        "  subscribers: {}\n",
                        v.iter()
                            .map(|(p, b)| format!("{} buffer {b}", who(p)))
                            .collect::<Vec<_>>()
                            .join(", ")
                    )),
                    Some(_) => o.push_str("  subscribers: none\n"),
                    None => o.push_str("  subscribers: unknown\n"),
                }
                o.push_str(&format!(
                    "  nodes:       {}\n",
                    if l.nodes.is_empty() {
                        "none".to_string()
                    } else {
                        l.nodes.iter().map(who).collect::<Vec<_>>().join(", ")
                    }
                ));
            }
        }
        emit(&o);
        Ok(())
    }

    fn echo(
        &self,
        topic: &str,
        count: Option<u64>,
        json: bool,
        field: Option<&str>,
        duration: Option<f64>,
        wait: bool,
    ) -> R {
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
            let line = match (field, json) {
                (Some(path), _) => {
                    let v = sub.codec.to_json(bytes)?;
                    match decode::field(&v, path) {
                        Some(x) if json => format!("{x}\n"),
                        Some(Value::String(s)) => format!("{s}\n"),
                        Some(x) => format!("{x}\n"),
                        None => {
                            field_err = Some(format!(
                                "'{path}' is not a field of {}; fields: {}",
                                sub.codec.type_name(),
                                decode::field_names(&*sub.codec).join(", ")
                            ));
                            return Ok(false);
                        }
                    }
                }
                (None, true) => format!("{}\n", sub.codec.to_json(bytes)?),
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

    fn stat_loop(&self, a: &StatArgs, delay: bool) -> R {
        if !(a.every.is_finite() && a.every > 0.0) {
            return Err(format!(
                "--every {} must be a positive number of seconds",
                a.every
            ));
        }
        let mut subs = subscribe(&self.probe, &a.topics, None, a.wait)?;
        if delay && let Some(s) = subs.iter().find(|s| !s.codec.has_header()) {
            return Err(format!(
                "'{}' carries '{}', which tap cannot decode: no header, so no publish stamp to measure delay from",
                s.topic(),
                s.codec.type_name()
            ));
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

    fn hz(&self, a: &StatArgs) -> R {
        self.stat_loop(a, false)
    }

    fn delay(&self, a: &StatArgs) -> R {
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
    ) -> R {
        let running = self.probe.topics().map_err(|e| e.to_string())?;
        let ty = match (
            running.iter().find(|t| t.name == topic),
            shared_types::topics::find(topic),
        ) {
            (Some(l), _) => l.payload.clone(),
            (None, Some(s)) => {
                let c = decode::registered(s.type_name).ok_or("catalogue type not registered")?;
                TypeInfo {
                    name: s.type_name.into(),
                    size: c.size(),
                    alignment: c.alignment(),
                }
            }
            (None, None) => return Err(resolve::unknown_topic(&self.probe, topic, &running)),
        };
        let codec = codec_for(&ty.name, ty.size, ty.alignment);
        let v: Value = serde_json::from_str(json).map_err(|e| {
            format!(
                "bad JSON for '{topic}': {e}; {} fields: {}",
                ty.name,
                decode::field_names(&*codec).join(", ")
            )
        })?;
        let template = crate::validate::message(topic, &*codec, &v)?;
        let rate = if once {
            None
        } else {
            Some(rate.unwrap_or(1.0))
        };
        if let Some(r) = rate
            && !(r.is_finite() && r > 0.0 && r <= 100_000.0)
        {
            return Err(format!("--rate {r} must be in (0, 100000] Hz"));
        }
        let mut publisher =
            RawPublisher::open(&self.probe, topic, &ty).map_err(|e| e.to_string())?;
        if once {
            // A one-shot goal must reach its consumer: wait for one to be connected.
            let t0 = Instant::now();
            while publisher.subscriber_count() == 0 && t0.elapsed() < Duration::from_millis(wait_ms)
            {
                if self.shutdown.requested() {
                    return Ok(());
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            if publisher.subscriber_count() == 0 {
                eprintln!("tap: no subscriber on '{topic}' after {wait_ms} ms; publishing anyway");
            }
        }
        let base = decode::header(&*codec, &template).unwrap_or_default();
        let mut seq = 0u64;
        let limit = if once { Some(1) } else { count };
        let period = rate.map(|r| Duration::from_secs_f64(1.0 / r));
        let mut next = Instant::now();
        loop {
            if self.shutdown.requested() || limit.is_some_and(|l| seq >= l) {
                break;
            }
            let mut bytes = template.clone();
            seq += 1;
            // Stamped like a real-time service: sequence from 1, sim time = CLOCK_MONOTONIC,
            // wall clock at send; generation and flags as given (no-op for unknown types).
            let mut h = base;
            h.seq = seq;
            h.stamp_ns = monotonic_ns();
            h.wall_ns = wall_ns();
            decode::set_header(&*codec, &mut bytes, h);
            publisher.send(&bytes).map_err(|e| e.to_string())?;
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
        // Keep the publisher a moment so consumers that drain once per cycle still find the
        // sample (history keeps it only while the publisher exists).
        self.sleep_interruptible(Duration::from_millis(300));
        eprintln!("tap: published {seq} message(s) on '{topic}'");
        Ok(())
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
        out: &std::path::Path,
        topics: &[String],
        all: bool,
        duration: Option<f64>,
        wait: bool,
    ) -> R {
        let mut names: Vec<String> = if all {
            let t = self.probe.topics().map_err(|e| e.to_string())?;
            if t.is_empty() && !self.probe.pipeline_running().map_err(|e| e.to_string())? {
                return Err(resolve::no_pipeline(&self.probe));
            }
            t.into_iter().map(|t| t.name).collect()
        } else {
            topics.to_vec()
        };
        if names.is_empty() && !all {
            return Err("name the topics to record, or pass --all".into());
        }
        let mut seen = std::collections::HashSet::new();
        names.retain(|n| seen.insert(n.clone()));
        let mut subs = subscribe(&self.probe, &names, None, wait)?;
        let mut rec = Recorder::create(out)?;
        let mut chans = Vec::new();
        for s in &subs {
            chans.push(add_channel(&mut rec, s)?);
        }
        eprintln!(
            "tap: recording {} topic(s) to {}",
            subs.len(),
            out.display()
        );
        let start = Instant::now();
        let until = deadline(duration)?;
        let mut write_err = None;
        let mut next_discovery = Instant::now() + Duration::from_secs(1);
        loop {
            self.pump(&mut subs, until, |ev| {
                let r = match ev {
                    Ev::Msg {
                        i,
                        sub,
                        bytes,
                        recv_wall,
                    } => write_msg(&mut rec, chans[i], sub, bytes, recv_wall),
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
                break;
            }
            // --all: pick up topics that appeared since (a service started late).
            next_discovery = Instant::now() + Duration::from_secs(1);
            let known: Vec<String> = subs.iter().map(|s| s.topic().to_string()).collect();
            let new: Vec<String> = self
                .probe
                .topics()
                .map_err(|e| e.to_string())?
                .into_iter()
                .map(|t| t.name)
                .filter(|n| !known.contains(n))
                .collect();
            if !new.is_empty() {
                for s in subscribe(&self.probe, &new, None, true)? {
                    chans.push(add_channel(&mut rec, &s)?);
                    eprintln!("tap: now also recording '{}'", s.topic());
                    subs.push(s);
                }
            }
        }
        let fin = rec.finish();
        let secs = start.elapsed().as_secs_f64();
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
        for s in &subs {
            o.push_str(&format!(
                "{:<28} {:>10} {:>8}\n",
                s.topic(),
                s.drops.received,
                s.drops.dropped
            ));
        }
        emit(&o);
        if let Some(e) = write_err {
            return Err(format!(
                "{}: {e} (the file holds everything up to the error)",
                out.display()
            ));
        }
        fin.map_err(|e| format!("{}: {e}", out.display()))
    }

    fn replay(&self, file: &std::path::Path, speed: f64, looping: bool, only: &[String]) -> R {
        if !(speed.is_finite() && speed > 0.0) {
            return Err(format!("--speed {speed} must be a positive number"));
        }
        let rec = mcapio::read_file(file)?;
        if let Some(d) = &rec.damage {
            eprintln!(
                "tap: {}: {d}; replaying the {} message(s) before it",
                file.display(),
                rec.messages.len()
            );
        }
        let in_file: Vec<&str> = rec.channels.values().map(|c| c.topic.as_str()).collect();
        for t in only {
            if !in_file.contains(&t.as_str()) {
                let m = resolve::close_matches(t, in_file.iter().copied());
                return Err(format!(
                    "topic '{t}' is not in {}{}",
                    file.display(),
                    if m.is_empty() {
                        format!("; it has: {}", in_file.join(", "))
                    } else {
                        format!("; did you mean: {}?", m.join(", "))
                    }
                ));
            }
        }
        // Publishers per channel (topics sorted for a stable setup order).
        let mut ids: Vec<u16> = rec
            .channels
            .iter()
            .filter(|(_, c)| only.is_empty() || only.contains(&c.topic))
            .map(|(id, _)| *id)
            .collect();
        ids.sort_by_key(|id| rec.channels[id].topic.clone());
        let mut pubs: BTreeMap<u16, (Box<dyn Codec>, RawPublisher)> = BTreeMap::new();
        for id in ids {
            let c = &rec.channels[&id];
            if c.size == 0 {
                return Err(format!(
                    "channel '{}' of {} has no payload size: not a tap recording",
                    c.topic,
                    file.display()
                ));
            }
            let codec = codec_for(&c.type_name, c.size, c.alignment);
            let ty = TypeInfo {
                name: c.type_name.clone(),
                size: c.size,
                alignment: c.alignment,
            };
            let p = RawPublisher::open(&self.probe, &c.topic, &ty)
                .map_err(|e| format!("replaying '{}': {e}", c.topic))?;
            pubs.insert(id, (codec, p));
        }
        let mut msgs: Vec<&mcapio::ReadMessage> = rec
            .messages
            .iter()
            .filter(|m| pubs.contains_key(&m.channel))
            .collect();
        msgs.sort_by_key(|m| m.log_time);
        let Some(t0) = msgs.first().map(|m| m.log_time) else {
            return Err(format!("{}: no messages to replay", file.display()));
        };
        let t_last = msgs.last().map(|m| m.log_time).unwrap_or(t0);
        eprintln!(
            "tap: replaying {} message(s) on {} topic(s), {:.2} s of recording at x{speed}",
            msgs.len(),
            pubs.len(),
            (t_last - t0) as f64 * 1e-9
        );
        let mut sent = 0u64;
        let started = Instant::now();
        'outer: loop {
            let start = Instant::now();
            for m in &msgs {
                if self.shutdown.requested() {
                    break 'outer;
                }
                let due = start + Duration::from_secs_f64((m.log_time - t0) as f64 * 1e-9 / speed);
                let now = Instant::now();
                if due > now {
                    self.sleep_interruptible(due - now);
                    if self.shutdown.requested() {
                        break 'outer;
                    }
                }
                let (codec, p) = pubs.get_mut(&m.channel).ok_or("channel vanished")?;
                let v: Value = serde_json::from_slice(&m.data).map_err(|e| {
                    format!("message {} on '{}' is not JSON: {e}", m.sequence, p.topic())
                })?;
                let mut bytes = codec
                    .parse_json(&v)
                    .map_err(|e| format!("message on '{}': {e}", p.topic()))?;
                decode::set_wall_ns(&**codec, &mut bytes, wall_ns());
                p.send(&bytes).map_err(|e| e.to_string())?;
                sent += 1;
            }
            if !looping {
                break;
            }
        }
        self.sleep_interruptible(Duration::from_millis(200));
        emit(&format!(
            "replayed {sent} message(s) on {} topic(s) in {:.2} s\n",
            pubs.len(),
            started.elapsed().as_secs_f64()
        ));
        Ok(())
    }
}

fn add_channel(rec: &mut Recorder, s: &Sub) -> R<u16> {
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

fn write_msg(rec: &mut Recorder, chan: u16, sub: &Sub, bytes: &[u8], recv_wall: u64) -> R {
    let v = sub.codec.to_json(bytes)?;
    let data = serde_json::to_vec(&v).map_err(|e| e.to_string())?;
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
