//! Reading a run's recording (the recorder's JSON lines) back for metrics and plots.

use crate::error::{Error, Result};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// Messages per topic, in recording order: (stamp [s], message as JSON).
#[derive(Debug, Default)]
pub struct Recording {
    pub topics: BTreeMap<String, Vec<(f64, Value)>>,
    /// The file it was loaded from (metrics write per-run figures beside it).
    pub path: Option<std::path::PathBuf>,
    /// The run's seed, when the experiment runner knows it (seeded maps).
    pub seed: Option<u64>,
    /// What the command line told the metrics (`experiment navigate --map`: the user's map).
    pub context: Option<Value>,
}

/// Where every service writes its resolved settings, `<service>.json`, relative to the run folder.
pub const SETTINGS_DIR: &str = "settings";

impl Recording {
    /// The resolved settings that service `service` of this recording's run wrote into the run
    /// folder, if it did.
    pub fn settings_of<T: serde::de::DeserializeOwned>(&self, service: &str) -> Option<Result<T>> {
        let dir = self.path.as_ref()?.parent()?;
        let p = dir.join(SETTINGS_DIR).join(format!("{service}.json"));
        p.exists().then(|| {
            let text = std::fs::read_to_string(&p).map_err(Error::io("reading", &p))?;
            serde_json::from_str(&text).map_err(Error::parse(&p))
        })
    }

    /// As [`Recording::settings_of`], failing when the run wrote none (a recording without its
    /// run folder cannot say what ran).
    pub fn settings<T: serde::de::DeserializeOwned>(&self, service: &str) -> Result<T> {
        self.settings_of(service).unwrap_or_else(|| {
            Err(Error::recording(format!(
                "the run of {} left no {SETTINGS_DIR}/{service}.json (its settings) beside it",
                self.path
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| "this recording".into())
            )))
        })
    }

    /// The resolved plant (the sim's settings) of the run this recording belongs to.
    pub fn sim_settings(&self) -> Result<sim::settings::SimSettings> {
        self.settings("sim")
    }

    /// Loads a JSON-lines recording. A damaged line (e.g. the last one of a killed run) ends the
    /// read with the messages before it, and is reported by line number.
    pub fn load(path: &Path) -> Result<(Self, Option<String>)> {
        let text = std::fs::read_to_string(path).map_err(Error::io("reading", path))?;
        let mut rec = Recording {
            path: Some(path.to_path_buf()),
            ..Default::default()
        };
        let mut damage = None;
        for (i, line) in text.lines().enumerate() {
            if line.is_empty() {
                continue;
            }
            let v: Value = match serde_json::from_str(line) {
                Ok(v) => v,
                Err(e) => {
                    damage = Some(format!(
                        "{}:{}: {e}; read the {} lines before it",
                        path.display(),
                        i + 1,
                        i
                    ));
                    break;
                }
            };
            let (Some(t), Some(topic), Some(msg)) =
                (v["t"].as_i64(), v["topic"].as_str(), v.get("msg"))
            else {
                damage = Some(format!("{}:{}: not a recorder line", path.display(), i + 1));
                break;
            };
            rec.topics
                .entry(topic.to_string())
                .or_default()
                .push((t as f64 * 1e-9, msg.clone()));
        }
        Ok((rec, damage))
    }

    pub fn topic(&self, name: &str) -> &[(f64, Value)] {
        self.topics.get(name).map(Vec::as_slice).unwrap_or(&[])
    }

    /// A numeric series of `topic` at a JSON pointer (e.g. "/lean_rad/0").
    pub fn series(&self, topic: &str, pointer: &str) -> Vec<(f64, f64)> {
        self.topic(topic)
            .iter()
            .filter_map(|(t, m)| m.pointer(pointer).and_then(Value::as_f64).map(|v| (*t, v)))
            .collect()
    }
}

pub use stats::{median, quantile};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncated_recording_reads_up_to_damage() {
        let dir = std::env::temp_dir().join(format!("rec_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("r.jsonl");
        std::fs::write(
            &p,
            "{\"t\":1000000,\"topic\":\"a\",\"msg\":{\"x\":[1.5]}}\n{\"t\":2000000,\"topic\":\"a\",\"msg\":{\"x\":[2.5]}}\n{\"t\":3000",
        )
        .unwrap();
        let (r, damage) = Recording::load(&p).unwrap();
        assert_eq!(r.series("a", "/x/0"), vec![(0.001, 1.5), (0.002, 2.5)]);
        assert!(damage.unwrap().contains(":3:"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
