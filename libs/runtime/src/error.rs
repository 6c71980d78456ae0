use std::fmt;

/// Any error kept as the cause of another (`source()` walks the chain).
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Errors of the runtime and of the services' start-up and loops. Each names what it was doing
/// and on which topic or setting; where another error caused it, that error is its `source()`.
#[derive(Debug)]
pub enum Error {
    /// A launch setting (environment variable, argument, loop rate, domain or topic name) is
    /// invalid: the message names it and says why.
    Setting(String),
    /// The service's configuration (its files, its parameters) could not be loaded or was
    /// refused; the source names the file, key or parameter.
    Config(BoxError),
    /// An iceoryx2 call failed; `what` says which and on which topic.
    Ipc { what: String, source: BoxError },
    /// A topic exists with another payload type or incompatible QoS.
    TopicMismatch { topic: String, detail: String },
    /// Operating-system I/O of the service (its terminal, a settings file) failed.
    Io {
        what: String,
        source: std::io::Error,
    },
    /// The service's own step failed: `what` it was doing, and why.
    Step { what: String, source: BoxError },
    /// The lockstep protocol broke (e.g. the master never came).
    Lockstep(String),
}

impl Error {
    /// A configuration error with its cause (`.map_err(Error::config)`).
    pub fn config(source: impl Into<BoxError>) -> Self {
        Error::Config(source.into())
    }

    /// A failed step: what it was doing, and the cause.
    pub fn step(what: impl Into<String>, source: impl Into<BoxError>) -> Self {
        Error::Step {
            what: what.into(),
            source: source.into(),
        }
    }

    /// An I/O failure: what it was doing, and the cause.
    pub fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> Self {
        let what = what.into();
        move |source| Error::Io { what, source }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Setting(m) => write!(f, "configuration error: {m}"),
            Error::Config(e) => write!(f, "configuration error: {e}"),
            Error::Ipc { what, source } => write!(f, "{what}: {source}"),
            Error::TopicMismatch { topic, detail } => {
                write!(f, "topic '{topic}' does not match this binary: {detail}")
            }
            Error::Io { what, source } => write!(f, "{what}: {source}"),
            Error::Step { what, source } => write!(f, "step failed: {what}: {source}"),
            Error::Lockstep(m) => write!(f, "lockstep: {m}"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Config(e) | Error::Ipc { source: e, .. } | Error::Step { source: e, .. } => {
                Some(e.as_ref())
            }
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// Like [`ipc`] with the description built only on error: hot paths (every publish and receive)
/// must not format a string per call.
pub(crate) fn ipc_lazy<E: std::error::Error + Send + Sync + 'static>(
    what: impl FnOnce() -> String,
) -> impl FnOnce(E) -> Error {
    move |e| Error::Ipc {
        what: what(),
        source: Box::new(e),
    }
}

pub(crate) fn ipc<E: std::error::Error + Send + Sync + 'static>(
    what: impl Into<String>,
) -> impl FnOnce(E) -> Error {
    let what = what.into();
    ipc_lazy(move || what)
}

/// An iceoryx2 failure that is not an error value of its own (an empty result): `detail` says
/// what was found instead.
pub(crate) fn ipc_detail(what: impl Into<String>, detail: impl Into<String>) -> Error {
    Error::Ipc {
        what: what.into(),
        source: detail.into().into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_are_kept() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let e = Error::io("writing settings/sim.json")(io);
        assert_eq!(e.to_string(), "writing settings/sim.json: gone");
        let src = std::error::Error::source(&e).expect("a source");
        assert_eq!(src.to_string(), "gone");
        let e = Error::config("bad gain");
        assert_eq!(e.to_string(), "configuration error: bad gain");
        assert!(std::error::Error::source(&e).is_some());
        assert!(std::error::Error::source(&Error::Setting("x".into())).is_none());
    }
}
