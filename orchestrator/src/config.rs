//! Pipeline configuration (TOML). Errors name the file, the line and the key.

use serde::Deserialize;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use toml::Spanned;

/// A configuration error with its location (file, line, key): the one type every config uses.
pub use nodekit::ConfigError;
use nodekit::{key_at, line_of};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Realtime,
    Lockstep,
}

impl Mode {
    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Realtime => "realtime",
            Mode::Lockstep => "lockstep",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineSection {
    pub name: String,
    #[serde(default)]
    pub domain: Option<Spanned<String>>,
    #[serde(default = "default_mode")]
    pub mode: Mode,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// 0: until stopped.
    #[serde(default = "default_duration")]
    pub duration_s: Spanned<f64>,
    #[serde(default = "default_base_rate")]
    pub base_rate_hz: Spanned<f64>,
    /// The service that owns the lockstep clock (the simulator).
    pub clock_master: Spanned<String>,
    #[serde(default = "default_timeout")]
    pub lockstep_timeout_ms: u64,
    /// How long lockstep processes poll before they block (see runtime::lockstep).
    #[serde(default = "default_spin")]
    pub lockstep_spin_us: u64,
    /// Topics the orchestrator records in-process (JSON lines, deterministic in lockstep).
    #[serde(default)]
    pub record: Vec<Spanned<String>>,
    /// Topics that come from outside the pipeline (teleop in another terminal, a viewer through
    /// `tap serve`): the wiring check needs no producer for them.
    #[serde(default)]
    pub external: Vec<Spanned<String>>,
}

fn default_spin() -> u64 {
    runtime::lockstep::DEFAULT_SPIN_US
}
fn default_mode() -> Mode {
    Mode::Realtime
}
fn default_seed() -> u64 {
    1
}
fn default_duration() -> Spanned<f64> {
    Spanned::new(0..0, 0.0)
}
fn default_base_rate() -> Spanned<f64> {
    Spanned::new(0..0, 1000.0)
}
fn default_timeout() -> u64 {
    2000
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceSection {
    /// Executable: a name looked up next to the orchestrator, or a path.
    pub bin: Spanned<String>,
    #[serde(default)]
    pub args: Vec<String>,
    pub rate_hz: Spanned<f64>,
    /// Services that must be started before this one.
    #[serde(default)]
    pub after: Vec<Spanned<String>>,
    #[serde(default)]
    pub env: toml::Table,
    #[serde(default = "default_true")]
    pub enabled: bool,
    /// Restart policy: "always", "on-failure" (default) or "never".
    #[serde(default)]
    pub restart: Restart,
    /// First restart delay; doubles with each restart inside the window, up to the maximum.
    #[serde(default = "default_backoff_initial")]
    pub backoff_initial_ms: u64,
    #[serde(default = "default_backoff_max")]
    pub backoff_max_ms: u64,
    /// Restart intensity: at most this many restarts within `restart_window_s`.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_window")]
    pub restart_window_s: f64,
    /// Past its intensity a critical service brings the pipeline to a safe stop; a
    /// non-critical one is marked failed and the rest runs on.
    #[serde(default = "default_true")]
    pub critical: bool,
    /// No health message for this long means a hang: kill and restart (0 disables). Below
    /// 500 ms the service is asked for health messages at a fifth of it. Omitted: 1000 ms in
    /// real time, 5000 ms in lockstep (never less there; see [`Policy::health_deadline_ms`]).
    #[serde(default)]
    pub health_deadline_ms: Option<u64>,
    /// "one_for_one" (default) or "rest_for_one": restarting this service also restarts the
    /// services that depend on it (their state derives from it).
    #[serde(default)]
    pub group: Group,
    /// Real time only: run the service under SCHED_FIFO at this priority (1-99) so that other
    /// load on the machine cannot delay its loop; omitted = normal scheduling.
    #[serde(default)]
    pub rt_priority: Option<Spanned<i64>>,
    /// Real time only: keep a hot standby instance of this service (`true` / `false`); it runs
    /// muted on the same inputs, restores the primary's snapshot every `standby_sync_ticks`
    /// cycles and takes over at the next tick once the primary is gone. A value, so that a
    /// wrong type gets this key's own error.
    #[serde(default)]
    pub standby: Option<Spanned<toml::Value>>,
    /// Cycles between the primary's snapshots to its hot standby (default
    /// [`DEFAULT_STANDBY_SYNC_TICKS`]).
    #[serde(default)]
    pub standby_sync_ticks: Option<Spanned<i64>>,
}

/// Default cycles between a primary's snapshots to its hot standby: 10 (20 ms at 500 Hz). The
/// standby steps on the same inputs, so its state departs from the primary's only where it saw
/// another latest value of a non-trigger input (it ran late under load); a sync every 10 cycles
/// bounds such a difference to 20 ms of it, for a few microseconds of the primary's time per sync
/// after its outputs are out.
pub const DEFAULT_STANDBY_SYNC_TICKS: u64 = 10;

/// `standby` of a service: what waits beside its primary to replace it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Standby {
    /// `false` (default): a failed instance is restarted by spawning a new process.
    #[default]
    Off,
    /// `true` or `"hot"`: a second instance steps muted on the same inputs, synced with the
    /// primary's snapshot, and takes over at the next tick.
    Hot,
    /// `"spare"`: a pre-started process, ports open, blocked until the primary is gone; it then
    /// starts from its own fresh state, as a cold restart would, without the start-up.
    Spare,
}

impl Standby {
    pub fn as_str(&self) -> &'static str {
        match self {
            Standby::Off => "none",
            Standby::Hot => "hot standby",
            Standby::Spare => "spare",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    Always,
    #[default]
    OnFailure,
    Never,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Group {
    #[default]
    OneForOne,
    RestForOne,
}

/// Supervision policy of one service.
#[derive(Debug, Clone)]
pub struct Policy {
    pub restart: Restart,
    pub backoff_initial_ms: u64,
    pub backoff_max_ms: u64,
    pub max_restarts: u32,
    pub restart_window_s: f64,
    pub critical: bool,
    /// As configured; None: the mode's default ([`Policy::health_deadline_ms`]).
    pub health_deadline: Option<u64>,
    pub group: Group,
}

/// Health deadline of a service that does not set its own, real time, ms.
pub const REALTIME_HEALTH_DEADLINE_MS: u64 = 1000;
/// The same in lockstep, ms. Simulated time waits for wall time there: a participant starved of
/// the CPU for a second by other load on a shared machine has not hung, and killing it would make
/// the run invalid for nothing. A real hang is still caught, a few seconds later.
pub const LOCKSTEP_HEALTH_DEADLINE_MS: u64 = 5000;

impl Policy {
    /// The deadline in force for a pipeline in `mode` (0: hang detection off).
    /// A configured deadline holds in real time; in lockstep it is never shorter than the
    /// lockstep default, since there a participant waits for its tick as long as the slowest
    /// one takes (a 50 ms real-time deadline would kill a healthy balancer there).
    pub fn health_deadline_ms(&self, mode: Mode) -> u64 {
        match (self.health_deadline, mode) {
            (Some(0), _) => 0,
            (Some(d), Mode::Realtime) => d,
            (Some(d), Mode::Lockstep) => d.max(LOCKSTEP_HEALTH_DEADLINE_MS),
            (None, Mode::Realtime) => REALTIME_HEALTH_DEADLINE_MS,
            (None, Mode::Lockstep) => LOCKSTEP_HEALTH_DEADLINE_MS,
        }
    }
}

fn default_backoff_initial() -> u64 {
    5
}
fn default_backoff_max() -> u64 {
    2000
}
fn default_max_restarts() -> u32 {
    5
}
fn default_window() -> f64 {
    10.0
}

fn default_true() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPipeline {
    pipeline: PipelineSection,
    services: indexmap::IndexMap<String, ServiceSection>,
}

/// One service, validated.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    pub name: String,
    pub bin: String,
    pub args: Vec<String>,
    pub rate_hz: f64,
    pub after: Vec<String>,
    pub env: Vec<(String, String)>,
    pub policy: Policy,
    /// SCHED_FIFO priority in real time (1-99), if any.
    pub rt_priority: Option<u8>,
    /// Keep a hot standby or a pre-started spare (real time; in lockstep nothing is started,
    /// see ARCHITECTURE.md).
    pub standby: Standby,
    /// Cycles between the primary's snapshots to its standby.
    pub standby_sync_ticks: u64,
}

/// A validated pipeline, services in start order.
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    pub file: PathBuf,
    pub name: String,
    pub domain: Option<String>,
    pub mode: Mode,
    pub seed: u64,
    pub duration_s: f64,
    pub base_rate_hz: f64,
    pub clock_master: String,
    pub lockstep_timeout_ms: u64,
    pub lockstep_spin_us: u64,
    pub record: Vec<String>,
    /// Topics from outside the pipeline (no producer needed).
    pub external: Vec<String>,
    pub services: Vec<ServiceConfig>,
}

impl PipelineConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let src = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: path.into(),
            line: None,
            key: String::new(),
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(path, &src)
    }

    pub fn parse(path: &Path, src: &str) -> Result<Self, ConfigError> {
        let at = Located { path, src };
        let raw: RawPipeline = toml::from_str(src).map_err(|e| {
            let msg = e.message().to_string();
            let key = e.span().map(|s| key_at(src, s.start)).unwrap_or_default();
            at.err(e.span(), &key, msg)
        })?;
        let p = raw.pipeline;
        check_pipeline_table(&p, &at)?;
        let base = *p.base_rate_hz.get_ref();
        // Services are parsed one by one so an error can name the service.
        let mut services = Vec::new();
        let mut after_spans = Vec::new();
        for (name, s) in raw.services.iter().filter(|(_, s)| s.enabled) {
            let (svc, spans) = parse_service(name, s, base, p.clock_master.get_ref(), &at)?;
            services.push(svc);
            after_spans.push(spans);
        }
        check_references(&services, &after_spans, &p, &at)?;
        let services = start_order(services).map_err(|m| at.err(None, "services", m))?;
        Ok(Self {
            file: path.into(),
            name: p.name,
            domain: p.domain.map(|d| d.into_inner()),
            mode: p.mode,
            seed: p.seed,
            duration_s: *p.duration_s.get_ref(),
            base_rate_hz: base,
            clock_master: p.clock_master.into_inner(),
            lockstep_timeout_ms: p.lockstep_timeout_ms,
            lockstep_spin_us: p.lockstep_spin_us,
            record: p.record.into_iter().map(|r| r.into_inner()).collect(),
            external: p.external.into_iter().map(|r| r.into_inner()).collect(),
            services,
        })
    }

    pub fn service(&self, name: &str) -> Option<&ServiceConfig> {
        self.services.iter().find(|s| s.name == name)
    }
}

/// Where a pipeline file's errors point: the file, and its text for line numbers.
struct Located<'a> {
    path: &'a Path,
    src: &'a str,
}

type Span = std::ops::Range<usize>;
/// The services a service's `after` names, with where each is written.
type AfterSpans = Vec<(String, Option<Span>)>;

impl Located<'_> {
    fn err(&self, span: Option<Span>, key: &str, message: String) -> ConfigError {
        ConfigError {
            file: self.path.into(),
            line: span.map(|s| line_of(self.src, s.start)),
            key: key.to_string(),
            message,
        }
    }
}

/// The `[pipeline]` table's own values: base rate, duration, domain name.
fn check_pipeline_table(p: &PipelineSection, at: &Located<'_>) -> Result<(), ConfigError> {
    let base = *p.base_rate_hz.get_ref();
    if !(base.is_finite() && base > 0.0 && base <= 100_000.0) {
        return Err(at.err(
            Some(p.base_rate_hz.span()),
            "pipeline.base_rate_hz",
            format!("{base} Hz is out of range (0, 100000]"),
        ));
    }
    let dur = *p.duration_s.get_ref();
    if !(dur.is_finite() && dur >= 0.0) {
        return Err(at.err(
            Some(p.duration_s.span()),
            "pipeline.duration_s",
            format!("{dur} must be a non-negative number of seconds (0: until stopped)"),
        ));
    }
    if let Some(d) = &p.domain {
        runtime::Domain::new(d.get_ref())
            .map_err(|e| at.err(Some(d.span()), "pipeline.domain", e.to_string()))?;
    }
    Ok(())
}

// Long: one check per key of the table, in the file's order (each names its key and line).
/// One enabled `[services.NAME]` table, checked; with the spans of its `after` entries (for the
/// errors of [`check_references`]).
fn parse_service(
    name: &str,
    s: &ServiceSection,
    base: f64,
    clock_master: &str,
    at: &Located<'_>,
) -> Result<(ServiceConfig, AfterSpans), ConfigError> {
    let key = format!("services.{name}");
    let header_span = at.src.find(&format!("[services.{name}]")).map(|o| o..o + 1);
    // A default value has an empty span: point at the table's header instead.
    let span_or = |sp: Span| {
        if sp.start == sp.end {
            header_span.clone()
        } else {
            Some(sp)
        }
    };
    let rate = *s.rate_hz.get_ref();
    if !(rate.is_finite() && rate > 0.0) {
        return Err(at.err(
            span_or(s.rate_hz.span()),
            &format!("{key}.rate_hz"),
            format!("{rate} Hz must be positive"),
        ));
    }
    let ratio = base / rate;
    if (ratio - ratio.round()).abs() > 1e-6 || ratio.round() < 1.0 {
        return Err(at.err(
            span_or(s.rate_hz.span()),
            &format!("{key}.rate_hz"),
            format!(
                "{rate} Hz does not divide the base rate {base} Hz (lockstep needs a whole number of base ticks per cycle)"
            ),
        ));
    }
    if !(s.restart_window_s.is_finite() && s.restart_window_s > 0.0) {
        return Err(at.err(
            header_span.clone(),
            &format!("{key}.restart_window_s"),
            format!(
                "{} must be a positive number of seconds",
                s.restart_window_s
            ),
        ));
    }
    if s.bin.get_ref().trim().is_empty() {
        return Err(at.err(
            span_or(s.bin.span()),
            &format!("{key}.bin"),
            "is empty".into(),
        ));
    }
    let rt_priority = match &s.rt_priority {
        None => None,
        Some(p) => {
            let v = *p.get_ref();
            if !(1..=99).contains(&v) {
                return Err(at.err(
                    span_or(p.span()),
                    &format!("{key}.rt_priority"),
                    format!("{v} is not a SCHED_FIFO priority (1-99)"),
                ));
            }
            Some(v as u8)
        }
    };
    let (standby, standby_sync_ticks) = parse_standby(name, s, clock_master, &span_or, at)?;
    let env = service_env(&s.env, &key, header_span.clone(), at)?;
    let spans = s
        .after
        .iter()
        .map(|a| (a.get_ref().clone(), span_or(a.span())))
        .collect();
    let svc = ServiceConfig {
        name: name.to_string(),
        bin: s.bin.get_ref().clone(),
        args: s.args.clone(),
        rate_hz: rate,
        after: s.after.iter().map(|a| a.get_ref().clone()).collect(),
        env,
        rt_priority,
        standby,
        standby_sync_ticks,
        policy: Policy {
            restart: s.restart,
            backoff_initial_ms: s.backoff_initial_ms,
            backoff_max_ms: s.backoff_max_ms.max(s.backoff_initial_ms),
            max_restarts: s.max_restarts,
            restart_window_s: s.restart_window_s,
            critical: s.critical,
            health_deadline: s.health_deadline_ms,
            group: s.group,
        },
    };
    Ok((svc, spans))
}

/// `standby` and `standby_sync_ticks` of `[services.NAME]`, checked.
fn parse_standby(
    name: &str,
    s: &ServiceSection,
    clock_master: &str,
    span_or: &dyn Fn(Span) -> Option<Span>,
    at: &Located<'_>,
) -> Result<(Standby, u64), ConfigError> {
    let key = format!("services.{name}.standby");
    let standby = match &s.standby {
        None => Standby::Off,
        Some(v) => match v.get_ref() {
            toml::Value::Boolean(true) => Standby::Hot,
            toml::Value::Boolean(false) => Standby::Off,
            toml::Value::String(k) if k == "hot" => Standby::Hot,
            toml::Value::String(k) if k == "spare" => Standby::Spare,
            other => {
                return Err(at.err(
                    span_or(v.span()),
                    &key,
                    format!("must be true, false, \"hot\" or \"spare\", not {other}"),
                ));
            }
        },
    };
    // A spare of the world is fine: it does nothing until the primary is gone, then resumes
    // the world's checkpoint. A hot standby would be a second world running beside the first.
    if standby == Standby::Hot && name == clock_master {
        let span = s.standby.as_ref().and_then(|v| span_or(v.span()));
        return Err(at.err(
            span,
            &key,
            format!(
                "'{name}' is the clock master, the world: it cannot have a hot standby (a second world would not stay in step); use standby = \"spare\", which resumes the world's checkpoint when it takes over"
            ),
        ));
    }
    let sync = match &s.standby_sync_ticks {
        None => DEFAULT_STANDBY_SYNC_TICKS,
        Some(t) => {
            let v = *t.get_ref();
            if !(1..=10_000).contains(&v) {
                return Err(at.err(
                    span_or(t.span()),
                    &format!("services.{name}.standby_sync_ticks"),
                    format!("{v} must be a whole number of cycles in 1-10000"),
                ));
            }
            v as u64
        }
    };
    Ok((standby, sync))
}

/// A service's `env` table as strings (numbers and bools written out).
fn service_env(
    table: &toml::Table,
    key: &str,
    header_span: Option<Span>,
    at: &Located<'_>,
) -> Result<Vec<(String, String)>, ConfigError> {
    let mut env = Vec::new();
    for (k, v) in table {
        let v = match v {
            toml::Value::String(s) => s.clone(),
            toml::Value::Integer(i) => i.to_string(),
            toml::Value::Float(f) => f.to_string(),
            toml::Value::Boolean(b) => b.to_string(),
            other => {
                return Err(at.err(
                    header_span,
                    &format!("{key}.env.{k}"),
                    format!("must be a string, number or bool, not {}", other.type_str()),
                ));
            }
        };
        env.push((k.clone(), v));
    }
    Ok(env)
}

/// Names between tables: `after` entries and the clock master are services of the file (the
/// master at the base rate), recorded and external topics are in the catalogue.
fn check_references(
    services: &[ServiceConfig],
    after_spans: &[AfterSpans],
    p: &PipelineSection,
    at: &Located<'_>,
) -> Result<(), ConfigError> {
    if services.is_empty() {
        return Err(at.err(None, "services", "no enabled service".into()));
    }
    let names: BTreeSet<_> = services.iter().map(|s| s.name.clone()).collect();
    for (s, sp) in services.iter().zip(after_spans) {
        for (dep, span) in sp {
            if !names.contains(dep) {
                return Err(at.err(
                    span.clone(),
                    &format!("services.{}.after", s.name),
                    format!(
                        "unknown service '{dep}' (known: {})",
                        names.iter().cloned().collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
        }
    }
    let master = p.clock_master.get_ref();
    let base = *p.base_rate_hz.get_ref();
    if !names.contains(master) {
        return Err(at.err(
            Some(p.clock_master.span()),
            "pipeline.clock_master",
            format!("unknown service '{master}'"),
        ));
    }
    if let Some(m) = services.iter().find(|s| &s.name == master)
        && (m.rate_hz - base).abs() > 1e-9
    {
        return Err(at.err(
            Some(p.clock_master.span()),
            "pipeline.clock_master",
            format!(
                "'{master}' runs at {} Hz but the clock master must run at the base rate {base} Hz",
                m.rate_hz
            ),
        ));
    }
    for (key, list) in [
        ("pipeline.record", &p.record),
        ("pipeline.external", &p.external),
    ] {
        for r in list {
            if shared_types::topics::find(r.get_ref()).is_none() {
                return Err(at.err(
                    Some(r.span()),
                    key,
                    format!("unknown topic '{}'", r.get_ref()),
                ));
            }
        }
    }
    Ok(())
}

/// Topological order by `after`, ties in declaration order; a cycle is an error.
fn start_order(mut pending: Vec<ServiceConfig>) -> Result<Vec<ServiceConfig>, String> {
    let mut out: Vec<ServiceConfig> = Vec::new();
    while !pending.is_empty() {
        let pos = pending
            .iter()
            .position(|s| s.after.iter().all(|d| out.iter().any(|o| &o.name == d)));
        match pos {
            Some(i) => out.push(pending.remove(i)),
            None => {
                let names: Vec<_> = pending.iter().map(|s| s.name.as_str()).collect();
                return Err(format!("dependency cycle among {}", names.join(", ")));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = r#"
[pipeline]
name = "t"
clock_master = "plant"
record = ["robot/state"]

[services.ctl]
bin = "stub-controller"
rate_hz = 500
after = ["plant"]

[services.plant]
bin = "stub-plant"
rate_hz = 1000
"#;

    #[test]
    fn a_short_health_deadline_holds_in_real_time_and_is_floored_in_lockstep() {
        let cfg = parse(&OK.replace(
            "rate_hz = 500\n",
            "rate_hz = 500\nhealth_deadline_ms = 50\n",
        ))
        .expect("parses");
        let ctl = cfg.services.iter().find(|s| s.name == "ctl").expect("ctl");
        assert_eq!(ctl.policy.health_deadline_ms(Mode::Realtime), 50);
        assert_eq!(
            ctl.policy.health_deadline_ms(Mode::Lockstep),
            LOCKSTEP_HEALTH_DEADLINE_MS
        );
        let plant = cfg
            .services
            .iter()
            .find(|s| s.name == "plant")
            .expect("plant");
        assert_eq!(
            plant.policy.health_deadline_ms(Mode::Realtime),
            REALTIME_HEALTH_DEADLINE_MS
        );
    }

    fn parse(s: &str) -> Result<PipelineConfig, ConfigError> {
        PipelineConfig::parse(Path::new("p.toml"), s)
    }

    #[test]
    fn standby_is_a_bool_off_by_default_and_hot_is_refused_for_the_clock_master() {
        let c = parse(OK).unwrap();
        let ctl = c.service("ctl").unwrap();
        assert_eq!(ctl.standby, Standby::Off);
        assert_eq!(ctl.standby_sync_ticks, DEFAULT_STANDBY_SYNC_TICKS);
        let on = OK.replace(
            "after = [\"plant\"]",
            "after = [\"plant\"]\nstandby = true\nstandby_sync_ticks = 5",
        );
        let c = parse(&on).unwrap();
        let ctl = c.service("ctl").unwrap();
        assert_eq!(ctl.standby, Standby::Hot);
        assert_eq!(ctl.standby_sync_ticks, 5);
        let spare = OK.replace(
            "after = [\"plant\"]",
            "after = [\"plant\"]\nstandby = \"spare\"",
        );
        assert_eq!(
            parse(&spare).unwrap().service("ctl").unwrap().standby,
            Standby::Spare
        );
        let bad = OK.replace(
            "after = [\"plant\"]",
            "after = [\"plant\"]\nstandby = \"yes\"",
        );
        let e = parse(&bad).unwrap_err().to_string();
        assert!(
            e.contains("p.toml:11: services.ctl.standby") && e.contains("\"spare\", not \"yes\""),
            "{e}"
        );
        let zero = OK.replace(
            "after = [\"plant\"]",
            "after = [\"plant\"]\nstandby_sync_ticks = 0",
        );
        let e = parse(&zero).unwrap_err().to_string();
        assert!(e.contains("services.ctl.standby_sync_ticks"), "{e}");
        let master = OK.replace("rate_hz = 1000", "rate_hz = 1000\nstandby = true");
        let e = parse(&master).unwrap_err().to_string();
        assert!(
            e.contains("services.plant.standby") && e.contains("clock master"),
            "{e}"
        );
        // ... but a spare of the world is allowed: it resumes the checkpoint when it takes over.
        let master_spare = OK.replace("rate_hz = 1000", "rate_hz = 1000\nstandby = \"spare\"");
        assert_eq!(
            parse(&master_spare)
                .unwrap()
                .service("plant")
                .unwrap()
                .standby,
            Standby::Spare
        );
    }

    #[test]
    fn orders_by_dependencies() {
        let c = parse(OK).unwrap();
        let names: Vec<_> = c.services.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["plant", "ctl"]);
        assert_eq!(c.mode, Mode::Realtime);
    }

    #[test]
    fn errors_name_file_line_and_key() {
        let bad = OK.replace("rate_hz = 500", "rate_hz = 333");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.starts_with("p.toml:9: services.ctl.rate_hz:"), "{e}");
        let bad = OK.replace("after = [\"plant\"]", "after = [\"plnt\"]");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(
            e.contains(":10: services.ctl.after: unknown service 'plnt'"),
            "{e}"
        );
        let bad = OK.replace("bin = \"stub-plant\"", "bin = \"stub-plant\"\nbogus = 1");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.contains("services.plant") && e.contains("bogus"), "{e}");
        let bad = OK.replace("name = \"t\"", "name = \"t\"\nmode = \"fast\"");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.starts_with("p.toml:4"), "{e}");
        let bad = OK.replace("record = [\"robot/state\"]", "record = [\"robot/stat\"]");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(
            e.contains(":5: pipeline.record: unknown topic 'robot/stat'"),
            "{e}"
        );
    }

    #[test]
    fn rt_priority_is_a_fifo_priority_and_reaches_real_time_services_only() {
        let c = parse(&OK.replace("rate_hz = 1000", "rate_hz = 1000\nrt_priority = 60")).unwrap();
        let plant = c.services.iter().find(|s| s.name == "plant").unwrap();
        assert_eq!(plant.rt_priority, Some(60));
        let env = crate::launch::service_env(&c, plant, "d", 0, &[]);
        assert!(env.contains(&("BALLBOT_RT_PRIORITY".into(), "60".into())));
        let mut lock = c.clone();
        lock.mode = Mode::Lockstep;
        let env = crate::launch::service_env(&lock, plant, "d", 0, &[]);
        assert!(!env.iter().any(|(k, _)| k == "BALLBOT_RT_PRIORITY"));
        for bad in ["0", "100", "-3"] {
            let e = parse(&OK.replace(
                "rate_hz = 1000",
                &format!("rate_hz = 1000\nrt_priority = {bad}"),
            ))
            .unwrap_err()
            .to_string();
            assert!(
                e.contains("p.toml:15: services.plant.rt_priority") && e.contains("1-99"),
                "{e}"
            );
        }
    }

    #[test]
    fn detects_cycles() {
        let bad = OK.replace("rate_hz = 1000", "rate_hz = 1000\nafter = [\"ctl\"]");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.contains("dependency cycle"), "{e}");
    }
}
