//! `tap list`: every topic of the domain with its type, size, publishers, subscribers (and rates).

use super::*;

impl Tap {
    pub(super) fn list(&self, rates: bool, rate_time: f64) -> Result {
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

    pub(super) fn topics(&self) -> Result<Vec<TopicInfo>> {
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
    pub(super) fn count<T>(v: &Option<Vec<T>>) -> String {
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
