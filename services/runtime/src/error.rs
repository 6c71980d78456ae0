use std::fmt;

/// Errors of the runtime. Each names what it was doing and on which topic or setting.
#[derive(Debug)]
pub enum Error {
    /// A setting (environment, argument, domain name) is invalid.
    Config(String),
    /// An iceoryx2 call failed; `what` says which and on which topic.
    Ipc { what: String, detail: String },
    /// A topic exists with another payload type or incompatible QoS.
    TopicMismatch { topic: String, detail: String },
    /// The service's own step function failed.
    Step(String),
    /// The lockstep protocol broke (e.g. the master never came).
    Lockstep(String),
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Config(m) => write!(f, "configuration error: {m}"),
            Error::Ipc { what, detail } => write!(f, "{what}: {detail}"),
            Error::TopicMismatch { topic, detail } => {
                write!(f, "topic '{topic}' does not match this binary: {detail}")
            }
            Error::Step(m) => write!(f, "step failed: {m}"),
            Error::Lockstep(m) => write!(f, "lockstep: {m}"),
        }
    }
}

impl std::error::Error for Error {}

pub type Result<T> = std::result::Result<T, Error>;

/// Like [`ipc`] with the description built only on error: hot paths (every publish and receive)
/// must not format a string per call.
pub(crate) fn ipc_lazy<E: fmt::Debug>(what: impl FnOnce() -> String) -> impl FnOnce(E) -> Error {
    move |e| Error::Ipc {
        what: what(),
        detail: format!("{e:?}"),
    }
}

pub(crate) fn ipc<E: fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> Error {
    let what = what.into();
    ipc_lazy(move || what)
}
