//! `tap replay`: an MCAP file back onto the topics (like `ros2 bag play`).

use super::*;

impl Tap {
    pub(super) fn replay(&self, file: &Path, speed: f64, looping: bool, only: &[String]) -> Result {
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
