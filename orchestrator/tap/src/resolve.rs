//! Turning topic names from the command line into subscriptions, with errors that say what is
//! wrong: an unknown topic names its close matches, a missing pipeline is called that.

use crate::decode::{Codec, codec_for};
use crate::error::{Error, Result};
use crate::stats::DropCounter;
use runtime::discovery::{Probe, TopicInfo};
use runtime::raw::RawSubscriber;

/// Levenshtein distance (topic names are short).
pub fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != *cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

/// Up to 5 candidates close to `name`: small edit distance, or sharing the last path segment.
pub fn close_matches<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let limit = (name.chars().count() / 3).max(2);
    let tail = name.rsplit('/').next().unwrap_or(name);
    let mut scored: Vec<(usize, String)> = candidates
        .into_iter()
        .filter_map(|c| {
            let d = edit_distance(name, c);
            let same_tail = !tail.is_empty() && c.rsplit('/').next() == Some(tail);
            (d <= limit || same_tail || c.contains(name)).then(|| (d, c.to_string()))
        })
        .collect();
    scored.sort();
    scored.dedup_by(|a, b| a.1 == b.1);
    scored.into_iter().take(5).map(|(_, c)| c).collect()
}

pub fn no_pipeline(probe: &Probe) -> Error {
    Error::Unavailable(format!(
        "no running pipeline in domain '{}': no live iceoryx2 node is attached to it \
         (start the pipeline, choose the domain with --domain or BALLBOT_DOMAIN, or pass --wait)",
        probe.domain().name()
    ))
}

/// The error for a topic that neither runs nor is in the catalogue.
pub fn unknown_topic(probe: &Probe, name: &str, running: &[TopicInfo]) -> Error {
    let mut names: Vec<&str> = running.iter().map(|t| t.name.as_str()).collect();
    names.extend(shared_types::topics::CATALOGUE.iter().map(|s| s.name));
    let m = close_matches(name, names);
    let mut msg = format!(
        "unknown topic '{name}' in domain '{}'",
        probe.domain().name()
    );
    if m.is_empty() {
        msg.push_str("; run `tap list` to see the topics");
    } else {
        msg.push_str(&format!("; did you mean: {}?", m.join(", ")));
    }
    if running.is_empty() && !probe.pipeline_running().unwrap_or(false) {
        msg.push_str(" (and no pipeline is running in this domain)");
    }
    Error::Unavailable(msg)
}

/// Whether a live node is attached to the domain.
pub fn pipeline_running(probe: &Probe) -> Result<bool> {
    probe
        .pipeline_running()
        .map_err(Error::runtime("looking for a running pipeline"))
}

/// The names of the domain's running topics.
pub fn running_topics(probe: &Probe) -> Result<Vec<String>> {
    Ok(probe
        .topics()
        .map_err(Error::runtime("listing the domain's topics"))?
        .into_iter()
        .map(|t| t.name)
        .collect())
}

/// `names` without repeats, in their first order.
pub fn unique(names: &[String]) -> Vec<String> {
    let mut seen = std::collections::HashSet::new();
    names.iter().filter(|n| seen.insert(*n)).cloned().collect()
}

/// One subscription with its decoder and drop counter.
pub struct Sub {
    pub sub: RawSubscriber,
    pub codec: Box<dyn Codec>,
    pub drops: DropCounter,
}

impl Sub {
    pub fn topic(&self) -> &str {
        self.sub.topic()
    }
}

/// Subscribes to each topic. A running topic is opened as it is; a catalogue topic that does not
/// run yet is created with its catalogue type and QoS (waiting for its publisher), but only if a
/// pipeline runs or `wait` is set, so that a mistyped domain is reported, not waited on.
/// `buffer: None` asks for the topic's largest queue (nothing lost unless tap falls far behind).
pub fn subscribe(
    probe: &Probe,
    topics: &[String],
    buffer: Option<usize>,
    wait: bool,
) -> Result<Vec<Sub>> {
    let running = probe
        .topics()
        .map_err(Error::runtime("listing the domain's topics"))?;
    let mut out = Vec::new();
    for t in topics {
        let exists = running.iter().any(|r| &r.name == t);
        let create_as = if exists {
            None
        } else if let Some(spec) = shared_types::topics::find(t) {
            if !wait && !pipeline_running(probe)? {
                return Err(no_pipeline(probe));
            }
            Some(spec.type_name)
        } else {
            return Err(unknown_topic(probe, t, &running));
        };
        let sub = RawSubscriber::open(probe, t, buffer.unwrap_or(usize::MAX), create_as)
            .map_err(Error::runtime(format!("subscribing to '{t}'")))?;
        if create_as.is_some() || sub.publisher_count() == 0 {
            eprintln!("tap: '{t}' has no publisher yet; waiting for one");
        }
        let ty = sub.payload_type().clone();
        out.push(Sub {
            codec: codec_for(&ty.name, ty.size, ty.alignment),
            sub,
            drops: DropCounter::default(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_and_matches() {
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "abc"), 3);
        let cands = [
            "robot/state",
            "robot/ball_torque",
            "chair/odom",
            "truth/robot",
        ];
        assert_eq!(close_matches("robot/stat", cands)[0], "robot/state");
        assert_eq!(
            close_matches("robt/ball_torque", cands),
            vec!["robot/ball_torque"]
        );
        assert_eq!(close_matches("odom", cands), vec!["chair/odom"]);
        assert!(close_matches("zzzzzzzz", cands).is_empty());
    }
}
