//! tap's errors. Each variant says what was being done and on what (file, topic, socket); where
//! another error caused it, that error is kept as the `source()`, so nothing of the cause is
//! lost. Pure validation (a bad argument, a field that is not finite) is a message variant.

use std::fmt;
use std::path::{Path, PathBuf};

/// Any error kept as the cause of another.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why a payload (sample bytes, a message's JSON, a viewer's protocol message) does not fit what
/// it should be. It names no topic: the caller wraps it in [`Error::Decode`] or
/// [`Error::Protocol`].
#[derive(Debug)]
pub enum PayloadError {
    /// A check with no underlying error: a size, an unknown field, bad hex, a range.
    Invalid(String),
    /// serde_json refused: `what` was being done (may be empty), `hint` says what was expected
    /// (may be empty).
    Json {
        what: String,
        source: serde_json::Error,
        hint: String,
    },
    /// A consumer's own check refused the command (`what` says which, `source` why).
    Refused { what: String, source: BoxError },
}

impl PayloadError {
    pub fn invalid(what: impl Into<String>) -> Self {
        PayloadError::Invalid(what.into())
    }

    /// A serde_json failure while doing `what`, with a `hint` of the expected shape.
    pub fn json(
        what: impl Into<String>,
        hint: impl Into<String>,
    ) -> impl FnOnce(serde_json::Error) -> Self {
        let (what, hint) = (what.into(), hint.into());
        move |source| PayloadError::Json { what, source, hint }
    }
}

impl fmt::Display for PayloadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PayloadError::Invalid(m) => write!(f, "{m}"),
            PayloadError::Json { what, source, hint } => {
                if !what.is_empty() {
                    write!(f, "{what}: ")?;
                }
                write!(f, "{source}")?;
                if !hint.is_empty() {
                    write!(f, "; {hint}")?;
                }
                Ok(())
            }
            PayloadError::Refused { what, source } => write!(f, "{what}: {source}"),
        }
    }
}

impl std::error::Error for PayloadError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            PayloadError::Invalid(_) => None,
            PayloadError::Json { source, .. } => Some(source),
            PayloadError::Refused { source, .. } => Some(source.as_ref()),
        }
    }
}

#[derive(Debug)]
pub enum Error {
    /// A bad argument or request: the message says which and why.
    Usage(String),
    /// What was asked for is not there: no pipeline runs, an unknown topic (with close matches),
    /// a topic that is not in a recording.
    Unavailable(String),
    /// File-system I/O failed: `what` was done (reading, creating) on `path`.
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    /// Other operating-system I/O (sockets, threads, signal handlers): `what` it was for.
    Os {
        what: String,
        source: std::io::Error,
    },
    /// A runtime call (domain, discovery, a topic's port) failed: `what` it was for.
    Runtime {
        what: String,
        source: runtime::Error,
    },
    /// A message on `topic` does not fit its type or is refused; `what` was being done
    /// ("bad message for", "replaying message 3 on").
    Decode {
        what: String,
        topic: String,
        source: PayloadError,
    },
    /// Writing the MCAP file `path` failed while `what`.
    Mcap {
        what: String,
        path: PathBuf,
        source: mcap::McapError,
    },
    /// A recording cannot be replayed: `problem` says why.
    Recording { path: PathBuf, problem: String },
    /// The recording stopped on `source`; the file holds everything written before it.
    RecordingCut { source: Box<Error> },
    /// A viewer's WebSocket failed while `what` (handshake, reading, writing).
    WebSocket {
        what: &'static str,
        source: tungstenite::Error,
    },
    /// A viewer sent a protocol message we cannot parse.
    Protocol(PayloadError),
    /// A viewer's request is refused (a channel it did not advertise): the message says why.
    Client(String),
    /// The scene's map could not be resolved (`--map`, or the running planner's): `what` was done.
    Map { what: String, source: BoxError },
}

pub type Result<T = ()> = std::result::Result<T, Error>;

impl Error {
    /// A bad argument or request.
    pub fn usage(what: impl Into<String>) -> Self {
        Error::Usage(what.into())
    }

    /// A file-system failure on a path (`.map_err(Error::io("reading", &path))`).
    pub fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> Self + use<> {
        let path = path.to_path_buf();
        move |source| Error::Io { what, path, source }
    }

    /// Another OS failure, with what it was for.
    pub fn os(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> Self {
        let what = what.into();
        move |source| Error::Os { what, source }
    }

    /// A failed runtime call, with what it was for.
    pub fn runtime(what: impl Into<String>) -> impl FnOnce(runtime::Error) -> Self {
        let what = what.into();
        move |source| Error::Runtime { what, source }
    }

    /// A message on `topic` that does not fit, while doing `what`.
    pub fn decode(what: impl Into<String>, topic: &str) -> impl FnOnce(PayloadError) -> Self {
        let (what, topic) = (what.into(), topic.to_string());
        move |source| Error::Decode {
            what,
            topic,
            source,
        }
    }

    /// An MCAP write failure on `path` while `what`.
    pub fn mcap<W: Into<String>>(
        what: W,
        path: &Path,
    ) -> impl FnOnce(mcap::McapError) -> Self + use<W> {
        let (what, path) = (what.into(), path.to_path_buf());
        move |source| Error::Mcap { what, path, source }
    }

    /// A viewer's socket failed while `what`.
    pub fn websocket(what: &'static str) -> impl FnOnce(tungstenite::Error) -> Self {
        move |source| Error::WebSocket { what, source }
    }

    /// The scene's map failed while `what`.
    pub fn map<E: Into<BoxError>>(what: impl Into<String>) -> impl FnOnce(E) -> Self {
        let what = what.into();
        move |source| Error::Map {
            what,
            source: source.into(),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Usage(m) | Error::Unavailable(m) | Error::Client(m) => write!(f, "{m}"),
            Error::Io { what, path, source } => write!(f, "{what} {}: {source}", path.display()),
            Error::Os { what, source } => write!(f, "{what}: {source}"),
            Error::Runtime { what, source } => write!(f, "{what}: {source}"),
            Error::Decode {
                what,
                topic,
                source,
            } => write!(f, "{what} '{topic}': {source}"),
            Error::Mcap { what, path, source } => {
                write!(f, "{}: {what}: {source}", path.display())
            }
            Error::Recording { path, problem } => write!(f, "{}: {problem}", path.display()),
            Error::RecordingCut { source } => {
                write!(f, "{source} (the file holds everything up to the error)")
            }
            Error::WebSocket { what, source } => write!(f, "{what}: {source}"),
            Error::Protocol(e) => write!(f, "{e}"),
            Error::Map { what, source } => write!(f, "{what}: {source}"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Usage(_) | Error::Unavailable(_) | Error::Client(_) => None,
            Error::Recording { .. } => None,
            Error::Io { source, .. } | Error::Os { source, .. } => Some(source),
            Error::Runtime { source, .. } => Some(source),
            Error::Decode { source, .. } | Error::Protocol(source) => Some(source),
            Error::Mcap { source, .. } => Some(source),
            Error::RecordingCut { source } => Some(source.as_ref()),
            Error::WebSocket { source, .. } => Some(source),
            Error::Map { source, .. } => Some(source.as_ref()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn the_cause_is_kept_as_the_source_and_named_in_the_message() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let e = Error::io("reading", Path::new("/x/none.mcap"))(io);
        assert_eq!(e.to_string(), "reading /x/none.mcap: gone");
        assert_eq!(e.source().expect("the io error").to_string(), "gone");

        // Two levels: the topic, then the serde error with the expected fields.
        let serde = serde_json::from_str::<serde_json::Value>("{").unwrap_err();
        let serde_text = serde.to_string();
        let e = Error::decode("bad JSON for", "cmd/velocity")(PayloadError::json(
            "",
            "fields: v_mps",
        )(serde));
        assert_eq!(
            e.to_string(),
            format!("bad JSON for 'cmd/velocity': {serde_text}; fields: v_mps")
        );
        let payload = e.source().expect("the payload error");
        let json = payload.source().expect("the serde error");
        assert_eq!(json.to_string(), serde_text);

        let cut = Error::RecordingCut {
            source: Box::new(Error::usage("disk full")),
        };
        assert!(
            cut.to_string()
                .ends_with("(the file holds everything up to the error)")
        );
        assert_eq!(cut.source().unwrap().to_string(), "disk full");
        assert!(Error::usage("--speed 0").source().is_none());
    }
}
