//! `tap hz` and `tap delay`: a topic's rate and its latency, over a moving window.

use super::*;

impl Tap {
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

    pub(super) fn hz(&self, a: &StatArgs) -> Result {
        self.stat_loop(a, false)
    }

    pub(super) fn delay(&self, a: &StatArgs) -> Result {
        self.stat_loop(a, true)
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
