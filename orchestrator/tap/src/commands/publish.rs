//! `tap pub`: publish a message given as JSON, once or at a rate.

use super::*;

impl Tap {
    pub(super) fn publish(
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
}
