//! The orchestrator's errors: one enum for launching, supervising, recording and evaluating a
//! pipeline. Each variant says what was being done and on what (file, service, topic); where
//! another error caused it, that error is kept as the `source()` so nothing of the cause is lost.

use std::fmt;
use std::path::{Path, PathBuf};

pub use nodekit::ConfigError;

/// Any error kept as the cause of another.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

#[derive(Debug)]
pub enum Error {
    /// A pipeline or experiment file was refused: the error names the file, the line and the key.
    Config(ConfigError),
    /// File-system I/O of a run failed: `what` was done (reading, creating, writing) on `path`.
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    /// A file was read but its contents could not be parsed (TOML, JSON, a map).
    Parse { path: PathBuf, source: BoxError },
    /// A runtime call (iceoryx2 domain, topic, control channel) failed: `what` it was for.
    Runtime {
        what: String,
        source: runtime::Error,
    },
    /// A service's process: not found, not started, or it answered wrongly. `source` is the cause
    /// when there is one (an I/O error of the spawn, a malformed answer).
    Service {
        service: String,
        what: String,
        source: Option<BoxError>,
    },
    /// A service refused the configuration it would run with (`--describe` failed): `reason` is
    /// what it said. An experiment on drawn plants counts it as that seed's failure (a plant the
    /// robot cannot hold), any other run stops.
    RefusedConfig { service: String, reason: String },
    /// A library the orchestrator evaluates with (planner maps and footprints, the truth chair
    /// model, the plots) refused its input: `what` it was asked to do.
    Model { what: String, source: BoxError },
    /// The wiring check refused the pipeline `file`: each problem names the services and topics.
    Wiring {
        file: PathBuf,
        problems: Vec<String>,
    },
    /// A recording lacks what a metric needs or is damaged: the message names the topic or field.
    Recording(String),
    /// A request is invalid (an argument, an unknown name, a swap that cannot be done): the
    /// message says which and why.
    Invalid(String),
    /// SIGINT / SIGTERM arrived while the command ran.
    Interrupted,
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An I/O failure on a path (`.map_err(Error::io("creating", &dir))`).
    pub fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> Self + use<> {
        let path = path.to_path_buf();
        move |source| Error::Io { what, path, source }
    }

    /// A parse failure of a file's contents.
    pub fn parse<E: Into<BoxError>>(path: &Path) -> impl FnOnce(E) -> Self + use<E> {
        let path = path.to_path_buf();
        move |source| Error::Parse {
            path,
            source: source.into(),
        }
    }

    /// A failed runtime call, with what it was for.
    pub fn runtime(what: impl Into<String>) -> impl FnOnce(runtime::Error) -> Self {
        let what = what.into();
        move |source| Error::Runtime { what, source }
    }

    /// A service's process failed `what`, caused by `source`.
    pub fn service<E: Into<BoxError>, W: Into<String>>(
        service: &str,
        what: W,
    ) -> impl FnOnce(E) -> Self + use<E, W> {
        let (service, what) = (service.to_string(), what.into());
        move |source| Error::Service {
            service,
            what,
            source: Some(source.into()),
        }
    }

    /// A service's process failed `what`, with no further cause.
    pub fn service_msg(service: &str, what: impl Into<String>) -> Self {
        Error::Service {
            service: service.to_string(),
            what: what.into(),
            source: None,
        }
    }

    /// A library refused `what`.
    pub fn model<E: Into<BoxError>, W: Into<String>>(
        what: W,
    ) -> impl FnOnce(E) -> Self + use<E, W> {
        let what = what.into();
        move |source| Error::Model {
            what,
            source: source.into(),
        }
    }

    /// A recording lacks `what`.
    pub fn recording(what: impl Into<String>) -> Self {
        Error::Recording(what.into())
    }

    /// An invalid request.
    pub fn invalid(what: impl Into<String>) -> Self {
        Error::Invalid(what.into())
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Config(e) => write!(f, "{e}"),
            Error::Io { what, path, source } => write!(f, "{what} {}: {source}", path.display()),
            Error::Parse { path, source } => write!(f, "{}: {source}", path.display()),
            Error::Runtime { what, source } => write!(f, "{what}: {source}"),
            Error::Service {
                service,
                what,
                source,
            } => {
                write!(f, "service '{service}': {what}")?;
                match source {
                    Some(s) => write!(f, ": {s}"),
                    None => Ok(()),
                }
            }
            Error::RefusedConfig { service, reason } => {
                write!(
                    f,
                    "service '{service}': refuses its configuration: {reason}"
                )
            }
            Error::Model { what, source } => write!(f, "{what}: {source}"),
            Error::Wiring { file, problems } => write!(
                f,
                "{}: the wiring check fails (`orchestrator graph {}` draws it):\n  - {}",
                file.display(),
                file.display(),
                problems.join("\n  - ")
            ),
            Error::Recording(m) => write!(f, "recording: {m}"),
            Error::Invalid(m) => write!(f, "{m}"),
            Error::Interrupted => write!(f, "interrupted"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Config(e) => Some(e),
            Error::Io { source, .. } => Some(source),
            Error::Runtime { source, .. } => Some(source),
            Error::Parse { source, .. } | Error::Model { source, .. } => Some(source.as_ref()),
            Error::Service {
                source: Some(s), ..
            } => Some(s.as_ref()),
            _ => None,
        }
    }
}

impl From<ConfigError> for Error {
    fn from(e: ConfigError) -> Self {
        Error::Config(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn the_cause_is_kept_as_the_source_and_named_in_the_message() {
        let io = std::io::Error::new(std::io::ErrorKind::PermissionDenied, "denied");
        let e = Error::io("creating", Path::new("/x/run"))(io);
        assert_eq!(e.to_string(), "creating /x/run: denied");
        let src = e.source().expect("the io error is the source");
        assert_eq!(src.to_string(), "denied");

        let e = Error::service::<BoxError, _>("sim", "starting target/release/sim")(
            "no such file".into(),
        );
        assert_eq!(
            e.to_string(),
            "service 'sim': starting target/release/sim: no such file"
        );
        assert!(e.source().is_some());
        assert!(Error::recording("no truth/chair").source().is_none());
    }
}
