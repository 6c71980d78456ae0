//! `tap record`: topics to an MCAP file (like `ros2 bag record`).

use super::*;

impl Tap {
    pub(super) fn record(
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
}

/// A recording's subscriptions and the channel each writes to.
struct RecordSession {
    rec: Recorder,
    subs: Vec<Sub>,
    chans: Vec<u16>,
}

impl RecordSession {
    /// Subscribes to `names`, then creates `out` with a channel per topic.
    pub(super) fn start(probe: &Probe, out: &Path, names: &[String], wait: bool) -> Result<Self> {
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

    pub(super) fn add(&mut self, s: Sub) -> Result {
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
