//! Helpers shared by the service nodes (the thin `node.rs` of each service crate):
//!
//! * [`ConfigFile`]: a TOML parameter file made of named tables (`[ballbot]`, `[balancer]`, ...).
//!   Each service reads only its own tables, every table of the file must be one the file kind
//!   knows (so a misspelt `[balancr]` is an error, not silently ignored), missing keys take the
//!   defaults, and every error names the file, the line and the dotted key, like the pipeline
//!   configuration of the orchestrator.
//! * [`Throttle`]: a warning that repeats at most once a second (a 500 Hz loop must not flood
//!   the log with the same bad input).
//! * [`exit_on`]: the exit code of a node's run.
//! * [`overlay`]: values of an overlay file's table replace a loaded table key by key (the
//!   experiment runner's drawn plant, `--plant`).
//! * [`nominal`]: the robot's nominal description (`[robot]`, the chair's `[geometry]`), one source
//!   for every service.
//! * [`node`]: the [`Node`] trait every service implements, and the generic [`main`] of its
//!   one-line executable.

pub mod node;
pub mod nominal;

pub use node::{Declaration, Node, NodeArgs, Port, Ports, main};

use serde::Serialize;
use serde::de::{DeserializeOwned, DeserializeSeed, IgnoredAny, MapAccess, Visitor};
use std::fmt;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

/// A configuration error with its location.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub file: PathBuf,
    pub line: Option<usize>,
    pub key: String,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
        }
        if !self.key.is_empty() {
            write!(f, ": {}", self.key)?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for ConfigError {}

impl From<ConfigError> for runtime::Error {
    fn from(e: ConfigError) -> Self {
        runtime::Error::config(e)
    }
}

/// An error of an algorithm crate about a file's values (the file named, the error kept as the
/// source); `(defaults)` when the service runs without a file.
#[derive(Debug)]
pub struct FileError {
    pub file: Option<PathBuf>,
    pub source: Box<dyn std::error::Error + Send + Sync + 'static>,
}

impl fmt::Display for FileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.file {
            Some(p) => write!(f, "{}: {}", p.display(), self.source),
            None => write!(f, "(defaults): {}", self.source),
        }
    }
}

impl std::error::Error for FileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(self.source.as_ref())
    }
}

/// `.map_err(nodekit::in_file(path))`: the configuration error of `path`'s values.
pub fn in_file<E: std::error::Error + Send + Sync + 'static>(
    path: Option<&Path>,
) -> impl FnOnce(E) -> runtime::Error {
    let file = path.map(Path::to_path_buf);
    move |e| {
        runtime::Error::config(FileError {
            file,
            source: Box::new(e),
        })
    }
}

/// Line (1-based) of a byte offset.
pub fn line_of(src: &str, offset: usize) -> usize {
    src[..offset.min(src.len())]
        .bytes()
        .filter(|b| *b == b'\n')
        .count()
        + 1
}

/// The dotted key at a byte offset: the enclosing `[table]` plus the `key =` of that line.
pub fn key_at(src: &str, offset: usize) -> String {
    let before = &src[..offset.min(src.len())];
    let line_start = before.rfind('\n').map(|i| i + 1).unwrap_or(0);
    let line = src[line_start..].lines().next().unwrap_or("");
    let table = before
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('[') && l.ends_with(']'))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').to_string())
        .unwrap_or_default();
    let header = line.trim_start().starts_with('[');
    let k = line.split('=').next().map(str::trim).unwrap_or("");
    match (table.is_empty(), k.is_empty() || header) {
        (true, _) => k.to_string(),
        (false, true) => table,
        (false, false) => format!("{table}.{k}"),
    }
}

/// Header line of `[table]` (or `[[table]]`), if present.
fn table_line(src: &str, table: &str) -> Option<usize> {
    src.lines()
        .position(|l| {
            let t = l.trim();
            t == format!("[{table}]") || t == format!("[[{table}]]")
        })
        .map(|i| i + 1)
}

/// A parameter file: named top-level tables, read one table at a time.
#[derive(Debug, Clone)]
pub struct ConfigFile {
    path: PathBuf,
    src: String,
}

struct Section<'a, T> {
    name: &'a str,
    _t: PhantomData<T>,
}

impl<'de, T: serde::Deserialize<'de>> Visitor<'de> for Section<'_, T> {
    type Value = Option<T>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "a table of tables")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Option<T>, A::Error> {
        let mut out = None;
        while let Some(k) = map.next_key::<String>()? {
            if k == self.name {
                out = Some(map.next_value::<T>()?);
            } else {
                map.next_value::<IgnoredAny>()?;
            }
        }
        Ok(out)
    }
}

impl<'de, T: serde::Deserialize<'de>> DeserializeSeed<'de> for Section<'_, T> {
    type Value = Option<T>;
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<Option<T>, D::Error> {
        d.deserialize_map(self)
    }
}

impl ConfigFile {
    /// Reads `path` and checks that every top-level key is one of `known_tables` (a table).
    pub fn load(path: &Path, known_tables: &[&str]) -> Result<Self, ConfigError> {
        let src = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: path.into(),
            line: None,
            key: String::new(),
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(path, src, known_tables)
    }

    /// As `load`, from a string (`path` only names it in errors).
    pub fn parse(path: &Path, src: String, known_tables: &[&str]) -> Result<Self, ConfigError> {
        let f = Self {
            path: path.into(),
            src,
        };
        let table: toml::Table = toml::from_str(&f.src).map_err(|e| f.toml_error(&e))?;
        for (k, v) in &table {
            if !known_tables.contains(&k.as_str()) {
                return Err(ConfigError {
                    file: f.path.clone(),
                    line: table_line(&f.src, k).or_else(|| f.key_line(k)),
                    key: k.clone(),
                    message: format!(
                        "unknown table (this file may hold: {})",
                        known_tables.join(", ")
                    ),
                });
            }
            if !v.is_table() {
                return Err(ConfigError {
                    file: f.path.clone(),
                    line: f.key_line(k),
                    key: k.clone(),
                    message: format!("must be a table [{k}], not a {}", v.type_str()),
                });
            }
        }
        Ok(f)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn key_line(&self, key: &str) -> Option<usize> {
        self.src
            .lines()
            .position(|l| l.split('=').next().map(str::trim) == Some(key))
            .map(|i| i + 1)
    }

    fn toml_error(&self, e: &toml::de::Error) -> ConfigError {
        ConfigError {
            file: self.path.clone(),
            line: e.span().map(|s| line_of(&self.src, s.start)),
            key: e
                .span()
                .map(|s| key_at(&self.src, s.start))
                .unwrap_or_default(),
            message: e.message().to_string(),
        }
    }

    /// The table `[name]` as `T`; defaults when the file has no such table, and for missing keys
    /// when `T` is `#[serde(default)]`.
    pub fn section<T: DeserializeOwned + Default>(&self, name: &str) -> Result<T, ConfigError> {
        let de = toml::Deserializer::parse(&self.src).map_err(|e| self.toml_error(&e))?;
        let seed = Section::<T> {
            name,
            _t: PhantomData,
        };
        match seed.deserialize(de) {
            Ok(v) => Ok(v.unwrap_or_default()),
            Err(e) => Err(self.toml_error(&e)),
        }
    }

    /// Whether the file has a top-level table `name`.
    pub fn has_table(&self, name: &str) -> bool {
        toml::from_str::<toml::Table>(&self.src)
            .is_ok_and(|t| t.get(name).is_some_and(|v| v.is_table()))
    }

    /// Whether `[table]` sets `key` (dotted sub-tables allowed: `sim.initial`).
    pub fn has_key(&self, table: &str, key: &str) -> bool {
        let Ok(t) = toml::from_str::<toml::Table>(&self.src) else {
            return false;
        };
        let mut cur = &t;
        for part in table.split('.') {
            match cur.get(part).and_then(|v| v.as_table()) {
                Some(n) => cur = n,
                None => return false,
            }
        }
        cur.contains_key(key)
    }

    /// An error about `table.key` (a value the algorithm crate rejected), located at the key's
    /// line when the file sets it, else at the table's header.
    pub fn invalid(&self, table: &str, key: &str, message: impl fmt::Display) -> ConfigError {
        let header = table_line(&self.src, table);
        let line = header.and_then(|h| {
            self.src
                .lines()
                .enumerate()
                .skip(h)
                .take_while(|(_, l)| !l.trim_start().starts_with('['))
                .find(|(_, l)| l.split('=').next().map(str::trim) == Some(key))
                .map(|(i, _)| i + 1)
        });
        ConfigError {
            file: self.path.clone(),
            line: line.or(header),
            key: if key.is_empty() {
                table.to_string()
            } else {
                format!("{table}.{key}")
            },
            message: message.to_string(),
        }
    }
}

/// Merges `over` into `base`, recursively for sub-tables.
fn merge_table(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_table(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// `base` with the keys of `[table]` of the overlay file replaced (None, or no such table: `base`
/// unchanged). A key that `T` does not have, or a value of the wrong type, is an error naming the
/// overlay file and the key.
pub fn overlay<T: Serialize + DeserializeOwned>(
    base: T,
    over: Option<&ConfigFile>,
    table: &str,
) -> Result<T, ConfigError> {
    let Some(f) = over else {
        return Ok(base);
    };
    let Ok(root) = toml::from_str::<toml::Table>(&f.src) else {
        return Err(f.invalid(table, "", "not a TOML file"));
    };
    let mut cur = &root;
    for part in table.split('.') {
        match cur.get(part).and_then(|v| v.as_table()) {
            Some(t) => cur = t,
            None => return Ok(base),
        }
    }
    let mut merged = match toml::Table::try_from(&base) {
        Ok(t) => t,
        Err(e) => return Err(f.invalid(table, "", format!("cannot overlay: {e}"))),
    };
    merge_table(&mut merged, cur);
    T::deserialize(toml::Value::Table(merged)).map_err(|e| {
        let msg = e.message().to_string();
        // serde names the offending field in backquotes.
        let key = msg.split('`').nth(1).unwrap_or("");
        f.invalid(table, key, msg.clone())
    })
}

/// Reads `[name]` from an optional file: defaults without a file.
pub fn section_or_default<T: DeserializeOwned + Default>(
    file: Option<&ConfigFile>,
    name: &str,
) -> Result<T, ConfigError> {
    match file {
        Some(f) => f.section(name),
        None => Ok(T::default()),
    }
}

/// Loads an optional file.
pub fn load_optional(
    path: Option<&Path>,
    known_tables: &[&str],
) -> Result<Option<ConfigFile>, ConfigError> {
    path.map(|p| ConfigFile::load(p, known_tables)).transpose()
}

/// An error about `table.key` of `file` ([`ConfigFile::invalid`]), or of the built-in defaults
/// when the service runs without a file.
pub fn invalid_in(
    file: Option<&ConfigFile>,
    table: &str,
    key: &str,
    message: impl fmt::Display,
) -> ConfigError {
    match file {
        Some(f) => f.invalid(table, key, message),
        None => ConfigError {
            file: PathBuf::from("(built-in defaults)"),
            line: None,
            key: if key.is_empty() {
                table.to_string()
            } else {
                format!("{table}.{key}")
            },
            message: message.to_string(),
        },
    }
}

/// Checks that `value` is finite and within `[min, max]`; the error names the key.
pub fn check_range(
    file: Option<&ConfigFile>,
    table: &str,
    key: &str,
    value: f64,
    min: f64,
    max: f64,
) -> Result<(), ConfigError> {
    if value.is_finite() && value >= min && value <= max {
        return Ok(());
    }
    Err(invalid_in(
        file,
        table,
        key,
        format!("{value} is out of range [{min}, {max}]"),
    ))
}

/// A warning that repeats at most once per second of wall time, counting what it suppressed.
#[derive(Debug, Default)]
pub struct Throttle {
    last_ns: u64,
    suppressed: u64,
}

impl Throttle {
    pub fn warn(&mut self, msg: impl FnOnce() -> String) {
        let now = runtime::clock::wall_ns();
        if self.last_ns == 0 || now.saturating_sub(self.last_ns) >= 1_000_000_000 {
            let m = msg();
            if self.suppressed > 0 {
                tracing::warn!("{m} ({} similar suppressed)", self.suppressed);
            } else {
                tracing::warn!("{m}");
            }
            self.last_ns = now;
            self.suppressed = 0;
        } else {
            self.suppressed += 1;
        }
    }
}

/// Exit status of a node: 0 after a clean stop (signal or end of a lockstep run), 1 on error,
/// with the error on stderr (the orchestrator stores it in the service's log).
pub fn exit_on(r: runtime::Result<runtime::RunOutcome>, what: &str) -> std::process::ExitCode {
    match r {
        Ok(o) => {
            tracing::info!("{what} stopped: {o:?}");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("{what} failed: {e}");
            eprintln!("{what}: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, serde::Serialize, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        gain_n_per_m: f64,
    }

    #[derive(Debug, Default, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Outer {
        rate_hz: f64,
        inner: Inner,
    }

    const SRC: &str = "# comment\n[other]\nx = 1\n\n[outer]\nrate_hz = 500.0\n\n[outer.inner]\ngain_n_per_m = 3.0\n";

    fn file(src: &str) -> Result<ConfigFile, ConfigError> {
        ConfigFile::parse(Path::new("f.toml"), src.to_string(), &["other", "outer"])
    }

    #[derive(Debug, Default, serde::Serialize, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Plant {
        mass_kg: f64,
        com_x_m: f64,
        inner: Inner,
    }

    #[test]
    fn an_overlay_replaces_only_its_keys_and_names_unknown_ones() {
        let base = Plant {
            mass_kg: 79.4,
            com_x_m: 0.2,
            inner: Inner { gain_n_per_m: 1.0 },
        };
        let over = |src: &str| {
            ConfigFile::parse(Path::new("plant.toml"), src.to_string(), &["load", "other"]).unwrap()
        };
        let o = over("[load]\nmass_kg = 55.0\n[load.inner]\ngain_n_per_m = 2.0\n");
        let got = overlay(base, Some(&o), "load").unwrap();
        assert_eq!(
            got,
            Plant {
                mass_kg: 55.0,
                com_x_m: 0.2,
                inner: Inner { gain_n_per_m: 2.0 }
            }
        );
        // A table the overlay does not have leaves the value as it was.
        let same = overlay(Plant::default(), Some(&o), "other").unwrap();
        assert_eq!(same, Plant::default());
        let bad = over("[load]\nmas_kg = 55.0\n");
        let e = overlay(Plant::default(), Some(&bad), "load").unwrap_err();
        assert_eq!((e.line, e.key.as_str()), (Some(2), "load.mas_kg"), "{e}");
        let bad = over("[load]\nmass_kg = \"heavy\"\n");
        assert!(overlay(Plant::default(), Some(&bad), "load").is_err());
    }

    #[test]
    fn reads_one_table_with_defaults() {
        let f = file(SRC).unwrap();
        let o: Outer = f.section("outer").unwrap();
        assert_eq!(
            o,
            Outer {
                rate_hz: 500.0,
                inner: Inner { gain_n_per_m: 3.0 }
            }
        );
        let missing: Inner = f.section("absent").unwrap();
        assert_eq!(missing, Inner::default());
        assert!(f.has_key("outer.inner", "gain_n_per_m"));
        assert!(!f.has_key("outer", "gain_n_per_m"));
    }

    #[test]
    fn errors_name_file_line_and_key() {
        let e = file(&SRC.replace("gain_n_per_m = 3.0", "gain_n_per_m = \"x\""))
            .unwrap()
            .section::<Outer>("outer")
            .unwrap_err();
        assert_eq!(
            (e.line, e.key.as_str()),
            (Some(9), "outer.inner.gain_n_per_m"),
            "{e}"
        );
        let e = file(&SRC.replace("rate_hz = 500.0", "rate_hz = 500.0\nbogus = 1"))
            .unwrap()
            .section::<Outer>("outer")
            .unwrap_err();
        assert_eq!(e.line, Some(7), "{e}");
        assert!(
            e.to_string()
                .starts_with("f.toml:7: outer.bogus: unknown field `bogus`"),
            "{e}"
        );
        let e = file(&SRC.replace("[other]", "[othr]")).unwrap_err();
        assert_eq!((e.line, e.key.as_str()), (Some(2), "othr"), "{e}");
        let e = file("[outer\n").unwrap_err();
        assert_eq!(e.line, Some(1), "{e}");
        let f = file(SRC).unwrap();
        let e = f.invalid("outer.inner", "gain_n_per_m", "must be > 0");
        assert_eq!(
            e.to_string(),
            "f.toml:9: outer.inner.gain_n_per_m: must be > 0"
        );
        let e = check_range(Some(&f), "outer", "rate_hz", f64::NAN, 1.0, 2.0).unwrap_err();
        assert_eq!(e.line, Some(6), "{e}");
    }
}
