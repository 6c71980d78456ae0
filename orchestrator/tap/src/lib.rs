//! `tap`: inspect, record and replay the topics of a running pipeline (like `ros2 topic` and
//! `ros2 bag`). Every shared type is decoded through the `shared-types` registry (JSON with
//! `--json`); a payload type we do not know is shown as hex with its type name.
//!
//! tap never imports iceoryx2: discovery and type-erased ports come from `runtime::discovery`
//! and `runtime::raw`. Its subscribers use iceoryx2's safe overflow (the oldest queued sample is
//! dropped), so a paused or slow tap never slows a publisher; what it missed shows up as gaps in
//! the header sequence and is reported as drops.

pub mod commands;
pub mod decode;
pub mod error;
pub mod mcapio;
pub mod resolve;
pub mod scene;
pub mod serve;
pub mod stats;
pub mod validate;
pub mod ws;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "tap",
    about = "Inspect, record and replay the topics of a running pipeline"
)]
pub struct Cli {
    /// Domain (iceoryx2 prefix) of the pipeline [env: BALLBOT_DOMAIN, default: ballbot]
    #[arg(long, global = true)]
    pub domain: Option<String>,
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Every topic of the domain: type, payload size, publishers, subscribers
    List {
        /// Also measure each topic's rate for a short while
        #[arg(long)]
        rates: bool,
        /// How long to measure rates [s]
        #[arg(long, default_value_t = 1.0)]
        rate_time: f64,
    },
    /// Type, layout (fields and units), QoS and participants of a topic
    Info { topic: String },
    /// Print the messages of a topic
    Echo {
        topic: String,
        /// Stop after N messages
        #[arg(short = 'n', long)]
        count: Option<u64>,
        /// One JSON object per line
        #[arg(long)]
        json: bool,
        /// Print only this field (`lean_rad.0`, `header.seq`)
        #[arg(long)]
        field: Option<String>,
        /// Stop after this many seconds
        #[arg(long)]
        duration: Option<f64>,
        /// Wait for a catalogue topic even if no pipeline runs yet
        #[arg(long)]
        wait: bool,
    },
    /// Rate of one or more topics over a rolling window (from the publish stamps)
    Hz(StatArgs),
    /// Publish-to-receive latency from the header's wall-clock stamp (p50/p99/max)
    Delay(StatArgs),
    /// Publish a message given as JSON (missing fields take their defaults)
    Pub {
        topic: String,
        json: String,
        /// Publish repeatedly at this rate [Hz] (default 1 Hz)
        #[arg(long, conflicts_with = "once")]
        rate: Option<f64>,
        /// Publish one message, after waiting (up to --wait-ms) for a subscriber
        #[arg(long)]
        once: bool,
        /// Stop after N messages
        #[arg(short = 'n', long)]
        count: Option<u64>,
        /// With --once: how long to wait for a subscriber [ms]
        #[arg(long, default_value_t = 2000)]
        wait_ms: u64,
    },
    /// Record topics to an MCAP file (JSON-schema channels)
    Record {
        #[arg(short = 'o', long)]
        output: PathBuf,
        topics: Vec<String>,
        /// Every topic of the domain, including ones that appear later
        #[arg(long, conflicts_with = "topics")]
        all: bool,
        /// Stop after this many seconds
        #[arg(long)]
        duration: Option<f64>,
        /// Wait for catalogue topics even if no pipeline runs yet
        #[arg(long)]
        wait: bool,
    },
    /// Serve the topics live to Foxglove / Lichtblick (foxglove.websocket.v1), with a 3D scene
    /// (viz/scene, viz/tf); viewers may publish nav/goal and cmd/velocity
    Serve {
        /// Topics to serve [default: every topic of the domain, including ones that appear later]
        #[arg(conflicts_with = "all")]
        topics: Vec<String>,
        /// Every topic of the domain (the default when no topic is named)
        #[arg(long)]
        all: bool,
        /// TCP port (0: any free port, printed at start)
        #[arg(long, default_value_t = 8765)]
        port: u16,
        /// Address to listen on; 0.0.0.0 makes the bridge reachable from other machines
        #[arg(long, default_value = "127.0.0.1")]
        bind: String,
        /// Map of the scene (map_server YAML) [default: the running planner's map]
        #[arg(long)]
        map: Option<PathBuf>,
        /// Map pose x,y,heading of the odometry frame [default: the map scenario's start, as the planner]
        #[arg(long, value_parser = parse_pose, allow_hyphen_values = true, requires = "map")]
        odom_origin: Option<[f64; 3]>,
        /// Rate of the 3D scene [Hz]
        #[arg(long, default_value_t = 20.0)]
        scene_hz: f64,
        /// Data a client may fall behind by before its oldest messages are dropped [KiB]
        #[arg(long, default_value_t = 4096)]
        backlog_kib: usize,
        /// Stop after this many seconds
        #[arg(long)]
        duration: Option<f64>,
        /// Wait for catalogue topics even if no pipeline runs yet
        #[arg(long)]
        wait: bool,
    },
    /// Republish a recording with its original timing
    Replay {
        file: PathBuf,
        /// Time scale: 2 plays twice as fast
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Start over at the end until interrupted
        #[arg(long = "loop")]
        looping: bool,
        /// Only these topics
        #[arg(long, num_args = 1..)]
        topics: Vec<String>,
    },
}

#[derive(clap::Args, Debug, Clone)]
pub struct StatArgs {
    #[arg(required = true)]
    pub topics: Vec<String>,
    /// Samples in the rolling window
    #[arg(long, default_value_t = 1000)]
    pub window: usize,
    /// Seconds between reports
    #[arg(long, default_value_t = 1.0)]
    pub every: f64,
    /// Stop after this many seconds (prints a final report)
    #[arg(long)]
    pub duration: Option<f64>,
    /// Reports as JSON lines
    #[arg(long)]
    pub json: bool,
    /// Wait for catalogue topics even if no pipeline runs yet
    #[arg(long)]
    pub wait: bool,
}

/// `x,y,heading` in m, m, rad.
pub fn parse_pose(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!(
            "'{s}': expected x,y,heading (m, m, rad), e.g. 1.2,4.0,0"
        ));
    }
    let mut out = [0.0; 3];
    for (o, (p, what)) in out.iter_mut().zip(parts.iter().zip(["x", "y", "heading"])) {
        *o = p
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("'{s}': {what} '{p}' is not a finite number"))?;
    }
    Ok(out)
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match commands::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tap: {e}");
            ExitCode::FAILURE
        }
    }
}
