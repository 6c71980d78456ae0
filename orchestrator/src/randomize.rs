//! Randomized plants: an experiment file's `[randomize]` table draws, per seed, the values of the
//! simulator's truth (the chair's load, geometry and floor, the robot's mass properties and drive
//! friction, the sensors' error levels) so that figures hold on plants nobody tuned for.
//!
//! ```toml
//! [randomize]
//! measurement_std_m = 0.005      # the robot's tape measure on a drawn chair geometry
//! [randomize.draw]               # "table.key" of the sim's truth files = a distribution
//! "load.mass_kg" = { uniform = [10.0, 130.0] }
//! "load.inertia_com_kgm2" = { uniform = [0.06, 0.11], times = "load.mass_kg" }  # m k^2
//! "ballbot.body_com_height_m" = { normal = [0.84, 0.02], min = 0.78, max = 0.90 }
//! ```
//!
//! Each key draws from its own stream, seeded by the run's seed and the key's name: adding a key
//! to the file does not change the others' draws. The drawn values go to the sim as a plant
//! overlay (`--plant <run>/plant.toml`); a drawn chair geometry is what the robot would measure on
//! that chair, so the services that read the nominal chair file get a copy with the drawn geometry
//! plus a measurement error (`<run>/chair_measured.toml`). Nothing else of the truth reaches them.

use indexmap::IndexMap;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Tables a draw may name (the sim's plant overlay).
pub const TABLES: &[&str] = sim::settings::PLANT_OVERLAY_TABLES;

/// One distribution.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dist {
    /// Uniform in [lo, hi].
    pub uniform: Option<[f64; 2]>,
    /// Normal [mean, std].
    pub normal: Option<[f64; 2]>,
    /// Clamp the draw from below / above.
    pub min: Option<f64>,
    pub max: Option<f64>,
    /// The value is the draw times this other key's drawn value (e.g. inertia = m k^2).
    pub times: Option<String>,
}

/// `[randomize]` of an experiment file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomizeSpec {
    /// Standard deviation of the robot's measurement of each drawn chair length, m.
    #[serde(default)]
    pub measurement_std_m: f64,
    /// "table.key" = distribution.
    #[serde(default)]
    pub draw: IndexMap<String, Dist>,
}

/// The values one seed drew, in the file's order.
pub type Draws = IndexMap<String, f64>;

impl RandomizeSpec {
    /// Checks every key and distribution; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.measurement_std_m.is_finite() && (0.0..=0.05).contains(&self.measurement_std_m)) {
            return Err(format!(
                "randomize.measurement_std_m = {}: must be within [0, 0.05] m",
                self.measurement_std_m
            ));
        }
        for (key, d) in &self.draw {
            let at = |m: String| format!("randomize.draw.\"{key}\": {m}");
            let Some((table, field)) = key.split_once('.') else {
                return Err(at(
                    "the key must be \"table.key\" (e.g. \"load.mass_kg\")".into()
                ));
            };
            if !TABLES.contains(&table) || field.is_empty() {
                return Err(at(format!(
                    "unknown table '{table}' (the sim's plant tables: {})",
                    TABLES.join(", ")
                )));
            }
            match (d.uniform, d.normal) {
                (Some([lo, hi]), None) => {
                    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                        return Err(at(format!("uniform = [{lo}, {hi}]: needs finite lo <= hi")));
                    }
                }
                (None, Some([mean, std])) => {
                    if !(mean.is_finite() && std.is_finite() && std >= 0.0) {
                        return Err(at(format!(
                            "normal = [{mean}, {std}]: needs a finite mean and std >= 0"
                        )));
                    }
                }
                _ => {
                    return Err(at(
                        "give exactly one of uniform = [lo, hi], normal = [mean, std]".into(),
                    ));
                }
            }
            for (name, v) in [("min", d.min), ("max", d.max)] {
                if v.is_some_and(|v| !v.is_finite()) {
                    return Err(at(format!("{name} must be finite")));
                }
            }
            if let (Some(lo), Some(hi)) = (d.min, d.max)
                && lo > hi
            {
                return Err(at(format!("min {lo} > max {hi}")));
            }
            if let Some(t) = &d.times {
                match self.draw.get(t) {
                    None => return Err(at(format!("times = \"{t}\": no such draw"))),
                    Some(o) if o.times.is_some() => {
                        return Err(at(format!(
                            "times = \"{t}\": that draw is itself a product"
                        )));
                    }
                    _ => {}
                }
            }
        }
        Ok(())
    }

    /// Whether a chair geometry is drawn (the robot then measures it).
    pub fn draws_geometry(&self) -> bool {
        self.draw.keys().any(|k| k.starts_with("geometry."))
    }

    /// The plant of `seed`.
    pub fn draw(&self, seed: u64) -> Draws {
        let mut base: Draws = IndexMap::new();
        for (key, d) in &self.draw {
            let mut rng = key_rng(seed, key);
            let x = match (d.uniform, d.normal) {
                (Some([lo, hi]), _) => lo + (hi - lo) * rng.uniform(),
                (_, Some([mean, std])) => mean + rng.normal(std),
                _ => f64::NAN,
            };
            let x = x.max(d.min.unwrap_or(f64::NEG_INFINITY));
            let x = x.min(d.max.unwrap_or(f64::INFINITY));
            base.insert(key.clone(), x);
        }
        let mut out = base.clone();
        for (key, d) in &self.draw {
            if let Some(t) = &d.times {
                out.insert(key.clone(), base[key] * base[t]);
            }
        }
        out
    }

    /// What the robot measures of a drawn chair: each drawn `geometry.*` length plus a measurement
    /// error (its own stream).
    pub fn measure_geometry(&self, seed: u64, draws: &Draws) -> IndexMap<String, f64> {
        draws
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("geometry.").map(|f| (k, f, v)))
            .map(|(k, f, v)| {
                let mut rng = key_rng(seed, &format!("measured {k}"));
                (f.to_string(), v + rng.normal(self.measurement_std_m))
            })
            .collect()
    }
}

/// The RNG of one key: seeded by the run's seed and the key's name (FNV-1a), independent of the
/// other keys.
fn key_rng(seed: u64, key: &str) -> sim::Rng {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    sim::Rng::new(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ h)
}

/// The draws as a TOML overlay (`[table] key = value`).
pub fn overlay_toml(draws: &Draws) -> String {
    let mut tables: IndexMap<&str, Vec<(&str, f64)>> = IndexMap::new();
    for (k, v) in draws {
        if let Some((t, f)) = k.split_once('.') {
            tables.entry(t).or_default().push((f, *v));
        }
    }
    let mut s = String::from(
        "# The plant this run drew (experiment [randomize]); the sim applies it over its truth files.\n",
    );
    for (t, kv) in tables {
        s.push_str(&format!("\n[{t}]\n"));
        for (k, v) in kv {
            s.push_str(&format!("{k} = {v:?}\n"));
        }
    }
    s
}

/// Writes the plant overlay and, where the geometry is drawn, the measured chair file (the nominal
/// chair file with its `[geometry]` replaced) into `run_dir`. Returns (overlay, measured chair).
pub fn write_run_files(
    spec: &RandomizeSpec,
    seed: u64,
    draws: &Draws,
    nominal_chair: Option<&Path>,
    run_dir: &Path,
) -> crate::error::Result<(PathBuf, Option<PathBuf>)> {
    use crate::error::Error;
    std::fs::create_dir_all(run_dir).map_err(Error::io("creating", run_dir))?;
    let plant = run_dir.join("plant.toml");
    std::fs::write(&plant, overlay_toml(draws)).map_err(Error::io("writing", &plant))?;
    if !spec.draws_geometry() {
        return Ok((plant, None));
    }
    let mut geometry: toml::Table = match nominal_chair {
        Some(p) => {
            let src = std::fs::read_to_string(p).map_err(Error::io("reading", p))?;
            let doc: toml::Table = toml::from_str(&src).map_err(Error::parse(p))?;
            doc.get("geometry")
                .and_then(|g| g.as_table())
                .cloned()
                .unwrap_or_default()
        }
        None => toml::Table::new(),
    };
    for (k, v) in spec.measure_geometry(seed, draws) {
        geometry.insert(k, toml::Value::Float(v));
    }
    let mut doc = toml::Table::new();
    doc.insert("geometry".into(), toml::Value::Table(geometry));
    let measured = run_dir.join("chair_measured.toml");
    let text = format!(
        "# The drawn chair as the robot measured it (tape measure, std {} m): the nominal chair file of this run.\n{}",
        spec.measurement_std_m,
        toml::to_string(&doc).map_err(Error::parse(&measured))?
    );
    std::fs::write(&measured, text).map_err(Error::io("writing", &measured))?;
    Ok((plant, Some(measured)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(src: &str) -> RandomizeSpec {
        #[derive(Deserialize)]
        struct F {
            randomize: RandomizeSpec,
        }
        toml::from_str::<F>(src).unwrap().randomize
    }

    const SRC: &str = r#"
[randomize]
measurement_std_m = 0.005
[randomize.draw]
"load.mass_kg" = { uniform = [10.0, 130.0] }
"load.inertia_com_kgm2" = { uniform = [0.06, 0.11], times = "load.mass_kg" }
"geometry.handle_spacing_m" = { uniform = [0.40, 0.50] }
"ballbot.body_com_height_m" = { normal = [0.84, 0.05], min = 0.80, max = 0.86 }
"#;

    #[test]
    fn draws_are_seeded_per_key_within_their_ranges() {
        let s = spec(SRC);
        s.validate().unwrap();
        let a = s.draw(1001);
        assert_eq!(a, s.draw(1001), "same seed, same plant");
        assert_ne!(a, s.draw(1002));
        let mut masses = Vec::new();
        for seed in 0..500 {
            let d = s.draw(seed);
            let m = d["load.mass_kg"];
            assert!((10.0..=130.0).contains(&m));
            let k2 = d["load.inertia_com_kgm2"] / m;
            assert!((0.06..=0.11).contains(&k2), "inertia is m k^2");
            assert!((0.80..=0.86).contains(&d["ballbot.body_com_height_m"]));
            masses.push(m);
        }
        let mean = masses.iter().sum::<f64>() / masses.len() as f64;
        assert!((mean - 70.0).abs() < 6.0, "uniform mean {mean}");
        // A new key does not change the draws of the others.
        let more = spec(&format!(
            "{SRC}\"friction.scrub_torque_nm\" = {{ uniform = [1.0, 5.0] }}\n"
        ));
        let b = more.draw(1001);
        assert_eq!(b["load.mass_kg"], a["load.mass_kg"]);
        assert_eq!(b.len(), a.len() + 1);
    }

    #[test]
    fn bad_specs_name_the_key() {
        for (src, want) in [
            ("\"mass_kg\" = { uniform = [1.0, 2.0] }", "table.key"),
            (
                "\"chair.mass_kg\" = { uniform = [1.0, 2.0] }",
                "unknown table 'chair'",
            ),
            ("\"load.mass_kg\" = { uniform = [2.0, 1.0] }", "lo <= hi"),
            ("\"load.mass_kg\" = { normal = [1.0, -1.0] }", "std >= 0"),
            ("\"load.mass_kg\" = { min = 1.0 }", "exactly one"),
            (
                "\"load.x\" = { uniform = [1.0, 2.0], times = \"load.y\" }",
                "no such draw",
            ),
        ] {
            let s = spec(&format!("[randomize.draw]\n{src}\n"));
            let e = s.validate().unwrap_err();
            assert!(e.contains(want), "{src}: {e}");
            assert!(e.starts_with("randomize.draw."), "{e}");
        }
    }

    #[test]
    fn run_files_hold_the_draws_and_the_measured_geometry() {
        let s = spec(SRC);
        let d = s.draw(7);
        let dir = std::env::temp_dir().join(format!("randomize-{}", std::process::id()));
        let nominal = dir.join("chair.toml");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            &nominal,
            "[geometry]\ntrack_width_m = 0.55\nhandle_spacing_m = 0.45\n",
        )
        .unwrap();
        let (plant, measured) = write_run_files(&s, 7, &d, Some(&nominal), &dir).unwrap();
        let p: toml::Table = toml::from_str(&std::fs::read_to_string(plant).unwrap()).unwrap();
        assert_eq!(p["load"]["mass_kg"].as_float(), Some(d["load.mass_kg"]));
        let m: toml::Table =
            toml::from_str(&std::fs::read_to_string(measured.unwrap()).unwrap()).unwrap();
        let spacing = m["geometry"]["handle_spacing_m"].as_float().unwrap();
        let truth = d["geometry.handle_spacing_m"];
        assert!(
            spacing != truth && (spacing - truth).abs() < 0.03,
            "{spacing} vs {truth}"
        );
        assert_eq!(
            m["geometry"]["track_width_m"].as_float(),
            Some(0.55),
            "undrawn keys stay"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
