//! One shape for every service: a [`Node`] declares what it reads and writes ([`Ports`], from the
//! topic catalogue), resolves its settings from its command line and files without touching
//! iceoryx2, opens its ports, says when its loop runs ([`LoopSpec`]) and does one [`Node::step`]
//! per tick; what it hands a hot-swap successor is its [`Node::snapshot`]. [`main`] runs any node,
//! so that each executable is one line:
//!
//! ```ignore
//! fn main() -> std::process::ExitCode {
//!     nodekit::main::<my_estimator::Node>()
//! }
//! ```
//!
//! Every node binary also answers `--describe`: it prints its [`Declaration`] (its ports with
//! these arguments, as JSON) and exits without starting; the orchestrator checks a pipeline's
//! wiring with it before anything runs. Its resolved settings are written to `--settings-out`, or
//! to `$BALLBOT_SETTINGS_DIR/<instance>.json` (the orchestrator points it into the run folder):
//! the metrics read the settings a run had there, never the services' command lines.
//!
//! A node that the orchestrator runs needs nothing else: one crate with a `Node` impl and a
//! one-line binary, and an entry in a pipeline file (see ARCHITECTURE.md, "Adding a service").

use runtime::checkpoint::Checkpoint;
use runtime::context::RuntimeArgs;
use runtime::{Context, Handover, Launch, LoopSpec, RunOutcome, Tick};
use serde::{Deserialize, Serialize};
use shared_types::{Message, Topic};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The flags every node binary takes besides its own (flattened into its clap parser).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct NodeArgs {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Print what this service reads and writes with these arguments (JSON) and exit
    #[arg(long)]
    pub describe: bool,
    /// Write the resolved settings to this JSON file [default: $BALLBOT_SETTINGS_DIR/<instance>.json]
    #[arg(long)]
    pub settings_out: Option<PathBuf>,
}

/// Where the orchestrator asks every service to write its resolved settings.
pub const SETTINGS_DIR_ENV: &str = "BALLBOT_SETTINGS_DIR";

/// One topic a node reads or writes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Port {
    pub topic: String,
    /// The message type's versioned name (`ballbot/<Name>/vN`).
    pub type_name: String,
    /// Outputs: how often it is published (0: on events). Inputs: the catalogue's rate.
    pub rate_hz: f64,
    /// Inputs only: the node runs without a producer of this topic (its docs say what it does
    /// then), so a pipeline need not have one.
    #[serde(default)]
    pub optional: bool,
}

impl Port {
    fn of<T: Message>(topic: &Topic<T>, rate_hz: f64, optional: bool) -> Self {
        Self {
            topic: topic.spec.name.to_string(),
            type_name: T::TYPE_NAME.to_string(),
            rate_hz,
            optional,
        }
    }
}

/// What a node reads and writes, and how often it runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ports {
    /// The loop rate.
    pub rate_hz: f64,
    pub inputs: Vec<Port>,
    pub outputs: Vec<Port>,
}

impl Ports {
    /// A node whose loop runs at `rate_hz`.
    pub fn new(rate_hz: f64) -> Self {
        Self {
            rate_hz,
            inputs: Vec::new(),
            outputs: Vec::new(),
        }
    }

    /// An input the node needs a producer for.
    pub fn input<T: Message>(mut self, topic: &Topic<T>) -> Self {
        self.inputs.push(Port::of(topic, topic.spec.rate_hz, false));
        self
    }

    /// An input the node runs without (a command source it may lack, an event from tools).
    pub fn optional_input<T: Message>(mut self, topic: &Topic<T>) -> Self {
        self.inputs.push(Port::of(topic, topic.spec.rate_hz, true));
        self
    }

    /// An output published every cycle, at the loop rate.
    pub fn output<T: Message>(self, topic: &Topic<T>) -> Self {
        let rate = self.rate_hz;
        self.output_at(topic, rate)
    }

    /// An output published at its own rate (0: on events).
    pub fn output_at<T: Message>(mut self, topic: &Topic<T>, rate_hz: f64) -> Self {
        self.outputs.push(Port::of(topic, rate_hz, false));
        self
    }

    /// Whether the node declares `topic` with `type_name` as an output (or else an input).
    pub fn declares(&self, topic: &str, type_name: &str, output: bool) -> bool {
        let list = if output { &self.outputs } else { &self.inputs };
        list.iter()
            .any(|p| p.topic == topic && p.type_name == type_name)
    }
}

/// What `--describe` prints: one service instance and its ports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Declaration {
    /// The instance name (the pipeline's service name).
    pub service: String,
    /// The node it runs ([`Node::NAME`]).
    pub node: String,
    #[serde(flatten)]
    pub ports: Ports,
}

/// A service of the pipeline: its command line, settings, ports, loop and state.
pub trait Node: Sized {
    /// Default instance name and log target; the executable's name.
    const NAME: &'static str;
    /// The command line, with [`NodeArgs`] flattened in.
    type Args: clap::Parser;
    /// Everything the node runs with, resolved from its command line, files and launch: written
    /// to the run folder for the metrics.
    type Settings: Serialize;

    fn node_args(args: &Self::Args) -> &NodeArgs;

    /// Resolves and checks the settings (files, defaults, ranges). No IPC: `--describe` runs it.
    fn settings(args: Self::Args, launch: &Launch) -> runtime::Result<Self::Settings>;

    /// The topics it reads and writes with these settings, from the catalogue.
    fn ports(settings: &Self::Settings) -> Ports;

    /// Opens the ports it declared and builds its state.
    fn open(ctx: &Context, settings: Self::Settings) -> runtime::Result<Self>;

    /// When its step runs (a rate; a trigger input; watched inputs).
    fn loop_spec(&self) -> runtime::Result<LoopSpec>;

    /// One cycle; outputs are stamped with `tick`.
    fn step(&mut self, tick: &Tick) -> runtime::Result<()>;

    /// What a hot-swap hands the successor (default: nothing, it starts afresh).
    fn snapshot(&self) -> Result<Vec<u8>, String> {
        Ok(Vec::new())
    }

    /// Continues from a predecessor's snapshot; an error leaves the node as it was (the swap is
    /// then rolled back).
    fn restore(&mut self, _snapshot: &[u8]) -> Result<(), String> {
        Ok(())
    }

    /// A pre-started spare takes over: its primary is gone and its loop starts now (default:
    /// nothing; the simulator resumes the world's checkpoint here).
    fn took_over(&mut self) {}

    /// In real time, keep [`Node::snapshot`] outside the process after every published tick
    /// (`runtime::checkpoint`, `/dev/shm/bb_<domain>_<instance>.checkpoint`), so that a restarted
    /// instance, or a spare taking over, continues with [`Node::resume`] instead of starting
    /// afresh (false: it starts afresh).
    const RESUMES: bool = false;

    /// Continues from the killed instance's newest checkpoint, which is as old as its last
    /// published tick (a hung instance's: as old as the hang). Default: [`Node::restore`]. An
    /// error leaves the node as it was: it then starts afresh.
    fn resume(&mut self, state: &[u8]) -> Result<(), String> {
        self.restore(state)
    }

    /// After the loop ended (a last summary in the log).
    fn stopped(&mut self) {}
}

/// The executable of a node: `--describe`, or run until a signal (or the end of a lockstep run).
/// Exit status 0 after a clean stop, 1 on error (named on stderr).
pub fn main<N: Node>() -> ExitCode {
    let args = <N::Args as clap::Parser>::parse();
    if N::node_args(&args).describe {
        return match describe::<N>(args) {
            Ok(d) => {
                println!(
                    "{}",
                    serde_json::to_string(&d).expect("a declaration serializes")
                );
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("{}: {e}", N::NAME);
                ExitCode::FAILURE
            }
        };
    }
    runtime::logging::init(N::NAME);
    crate::exit_on(run::<N>(args), N::NAME)
}

/// The declaration of a node with these arguments (what `--describe` prints).
pub fn describe<N: Node>(args: N::Args) -> runtime::Result<Declaration> {
    let launch = Launch::resolve(N::NAME, &N::node_args(&args).rt)?;
    let service = launch.service.clone();
    let settings = N::settings(args, &launch)?;
    Ok(Declaration {
        service,
        node: N::NAME.to_string(),
        ports: N::ports(&settings),
    })
}

/// Runs a node: settings, ports, loop.
pub fn run<N: Node>(args: N::Args) -> runtime::Result<RunOutcome> {
    let node_args = N::node_args(&args).clone();
    let launch = Launch::resolve(N::NAME, &node_args.rt)?;
    let settings = N::settings(args, &launch)?;
    let dir = std::env::var_os(SETTINGS_DIR_ENV).map(PathBuf::from);
    if let Some(path) = settings_path(&node_args, &launch.service, dir) {
        write_settings(&path, &settings)?;
    }
    let ports = N::ports(&settings);
    let ctx = Context::launch(launch)?;
    let mut node = N::open(&ctx, settings)?;
    check_opened(&ctx, &ports)?;
    let spec = node.loop_spec()?;
    let checkpoint = (N::RESUMES && ctx.mode() == runtime::ClockMode::Realtime)
        .then(|| Checkpoint::open(ctx.domain(), ctx.service_name()))
        .transpose()?;
    let mut running = Running {
        node: &mut node,
        checkpoint,
        was_publishing: false,
        warn: crate::Throttle::default(),
    };
    // A spare resumes when it takes over: the checkpoint of now is stale by then.
    if ctx.generation() > 0 && !ctx.is_spare() {
        running.resume();
    }
    let outcome = ctx.run_handover(spec, &mut running, |r, tick| {
        r.node.step(tick)?;
        r.write_checkpoint(ctx.publishing());
        Ok(())
    });
    node.stopped();
    outcome
}

/// `--settings-out`, else `<dir>/<instance>.json` (`dir`: `$BALLBOT_SETTINGS_DIR`), else none.
fn settings_path(args: &NodeArgs, service: &str, dir: Option<PathBuf>) -> Option<PathBuf> {
    args.settings_out
        .clone()
        .or_else(|| dir.map(|d| d.join(format!("{service}.json"))))
}

/// Writes resolved settings as JSON (the directory is created).
pub fn write_settings<S: Serialize>(path: &Path, settings: &S) -> runtime::Result<()> {
    let what = || format!("writing the settings to {}", path.display());
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(runtime::Error::io(what()))?;
    }
    let json = serde_json::to_string_pretty(settings).map_err(|e| runtime::Error::Io {
        what: what(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(path, json).map_err(runtime::Error::io(what()))
}

/// A node must open what it declares and nothing else: the pipeline's wiring check trusts the
/// declarations.
fn check_opened(ctx: &Context, ports: &Ports) -> runtime::Result<()> {
    let opened = ctx.opened_ports();
    for p in &opened {
        if !ports.declares(&p.topic, p.type_name, p.output) {
            return Err(runtime::Error::Setting(format!(
                "{} opened '{}' ({}) as an {} but does not declare it (Node::ports)",
                ctx.service_name(),
                p.topic,
                p.type_name,
                if p.output { "output" } else { "input" }
            )));
        }
    }
    for (list, output) in [(&ports.inputs, false), (&ports.outputs, true)] {
        for d in list {
            if !opened
                .iter()
                .any(|p| p.topic == d.topic && p.output == output)
            {
                return Err(runtime::Error::Setting(format!(
                    "{} declares the {} '{}' but did not open it (Node::ports)",
                    ctx.service_name(),
                    if output { "output" } else { "input" },
                    d.topic
                )));
            }
        }
    }
    Ok(())
}

/// The node as the runtime's hot-swap sees it, with its checkpoint ([`Node::RESUMES`]).
struct Running<'a, N> {
    node: &'a mut N,
    checkpoint: Option<Checkpoint>,
    /// Published at the last tick: an instance that starts publishing (a swap's new half, a
    /// standby that took over) continues the writers' sequence first, or its writes would be
    /// read as older than what its predecessor wrote meanwhile.
    was_publishing: bool,
    warn: crate::Throttle,
}

impl<N: Node> Running<'_, N> {
    /// A restarted instance: the predecessor's newest checkpoint, if there is a valid one.
    fn resume(&mut self) {
        let Some(c) = self.checkpoint.as_mut() else {
            return;
        };
        c.continue_sequence();
        match c.newest() {
            None => tracing::warn!("restarted without a checkpoint: starting afresh"),
            Some((_, state)) => match self.node.resume(&state) {
                Ok(()) => tracing::info!(
                    "resumed the predecessor's state from its checkpoint ({} bytes)",
                    state.len()
                ),
                Err(why) => tracing::warn!("checkpoint not used: {why}; starting afresh"),
            },
        }
    }

    /// After a tick: the state for a successor, if this instance publishes.
    fn write_checkpoint(&mut self, publishing: bool) {
        let Some(c) = self.checkpoint.as_mut() else {
            return;
        };
        if !publishing {
            self.was_publishing = false;
            return;
        }
        if !self.was_publishing {
            c.continue_sequence();
            self.was_publishing = true;
        }
        let written = self
            .node
            .snapshot()
            .and_then(|state| c.write(&state).map_err(|e| e.to_string()));
        if let Err(e) = written {
            self.warn.warn(|| format!("checkpoint not written: {e}"));
        }
    }
}

impl<N: Node> Handover for Running<'_, N> {
    fn snapshot(&self) -> Result<Vec<u8>, String> {
        self.node.snapshot()
    }
    fn restore(&mut self, snapshot: &[u8]) -> Result<(), String> {
        self.node.restore(snapshot)
    }
    fn took_over(&mut self) {
        self.node.took_over();
        self.resume();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::topics::{BALL_TORQUE, BODY_DISTURBANCE, ROBOT_STATE};

    #[test]
    fn ports_take_names_types_and_rates_from_the_catalogue() {
        let p = Ports::new(500.0)
            .input(&ROBOT_STATE)
            .optional_input(&BODY_DISTURBANCE)
            .output(&BALL_TORQUE);
        assert_eq!(p.inputs[0].topic, "robot/state");
        assert_eq!(p.inputs[0].type_name, "ballbot/BallbotState/v2");
        assert!(!p.inputs[0].optional && p.inputs[1].optional);
        assert_eq!(p.outputs[0].rate_hz, 500.0);
        assert!(p.declares("robot/ball_torque", "ballbot/BallTorque/v1", true));
        assert!(!p.declares("robot/ball_torque", "ballbot/BallTorque/v1", false));
        let d = Declaration {
            service: "b".into(),
            node: "balancer".into(),
            ports: p,
        };
        let text = serde_json::to_string(&d).unwrap();
        assert_eq!(serde_json::from_str::<Declaration>(&text).unwrap(), d);
    }

    #[test]
    fn the_settings_path_is_the_flag_else_the_run_folder() {
        let mut a = NodeArgs::default();
        assert_eq!(settings_path(&a, "sim", None), None);
        let dir = Some(PathBuf::from("/run/x/settings"));
        assert_eq!(
            settings_path(&a, "sim2", dir.clone()),
            Some(PathBuf::from("/run/x/settings/sim2.json"))
        );
        a.settings_out = Some("/tmp/s.json".into());
        assert_eq!(
            settings_path(&a, "sim", dir),
            Some(PathBuf::from("/tmp/s.json"))
        );
    }
}
