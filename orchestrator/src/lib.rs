//! The orchestrator: launches the pipeline from TOML as separate processes, records it, runs the
//! paper's experiments. Every executable of the project is a bin of this package (the code of
//! each service lives in its own crate under `services/`).

pub mod bench;
pub mod chaos;
pub mod cli;
pub mod config;
pub mod error;
pub mod experiment;
pub mod launch;
pub mod metrics;
pub mod pipeline_bench;
pub mod plot;
pub mod randomize;
pub mod recorder;
pub mod recording;
pub mod run;
pub mod status_line;
pub mod supervisor;
pub mod wiring;
