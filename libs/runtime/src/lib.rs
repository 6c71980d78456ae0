//! The one place services touch iceoryx2.
//!
//! A service builds a [`Context`] (domain, clock mode, generation: from the orchestrator's
//! environment or the command line), opens typed [`Publisher`]s and [`Input`]s on topics of the
//! `shared-types` catalogue, and hands its step function to [`Context::run`], which drives it on
//! one of two clocks with the same code path:
//!
//! * real time: a fixed-rate interval, or the arrival of a trigger input, against CLOCK_MONOTONIC;
//! * lockstep: simulated time announced by the clock master; every participant due at tick k reads
//!   the inputs stamped before k, publishes outputs stamped k and acknowledges, and the master
//!   advances once all due participants are done (or a wall-clock timeout has passed, so a dead
//!   participant cannot freeze the run).
//!
//! The runtime also publishes a health topic per service, owns SIGINT/SIGTERM through signal-hook
//! (iceoryx2's own handlers are disabled because they do not chain), and isolates pipelines by
//! iceoryx2 prefix ("domain").

pub mod checkpoint;
pub mod clock;
pub mod context;
pub mod control;
pub mod discovery;
pub mod domain;
pub mod error;
pub mod health;
pub mod lockstep;
pub mod logging;
pub mod pubsub;
pub mod raw;
pub mod signals;
pub mod swap;
pub mod timer;

pub use clock::{ClockMode, Tick};
pub use context::{Context, Handover, Launch, LoopSpec, OpenedPort, RunOutcome};
pub use domain::Domain;
pub use error::{Error, Result};
pub use pubsub::{Freshness, Input, Publisher, Subscriber};
