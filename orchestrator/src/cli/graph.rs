//! `orchestrator graph [CONFIG]`: a pipeline's dataflow from its services' declarations (their
//! binaries' `--describe`), checked; `--topic-table`: ARCHITECTURE.md's topic table over every
//! shipped pipeline.

use crate::config::PipelineConfig;
use crate::wiring;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline TOML
    #[arg(default_value = super::DEFAULT_PIPELINE)]
    pub config: PathBuf,
    /// Only the Mermaid flowchart (paste it into a Markdown file)
    #[arg(long)]
    pub mermaid: bool,
    /// Print the topic table of ARCHITECTURE.md, generated from the declarations of every shipped
    /// pipeline (config/pipeline.toml, config/stub.toml, config/pipelines/*.toml)
    #[arg(long, conflicts_with = "mermaid")]
    pub topic_table: bool,
    /// With --topic-table: rewrite the table in this file (between its markers) instead
    #[arg(long, requires = "topic_table", value_name = "FILE")]
    pub write: Option<PathBuf>,
}

pub fn main(args: Args) -> ExitCode {
    if args.topic_table {
        return topic_table(args.write.as_deref());
    }
    let cfg = match PipelineConfig::load(&args.config) {
        Ok(c) => c,
        Err(e) => return super::fail(e),
    };
    let flow = match wiring::dataflow(&cfg) {
        Ok(f) => f,
        Err(e) => return super::fail(e),
    };
    if args.mermaid {
        print!("{}", wiring::mermaid(&flow));
    } else {
        println!("{}", wiring::text(&flow));
        println!("```mermaid\n{}```", wiring::mermaid(&flow));
    }
    match wiring::check(&flow) {
        Ok(()) => ExitCode::SUCCESS,
        Err(problems) => {
            eprintln!(
                "orchestrator: {}: the wiring check fails:",
                cfg.file.display()
            );
            for p in problems {
                eprintln!("  - {p}");
            }
            ExitCode::from(1)
        }
    }
}

/// The shipped pipelines, in a fixed order.
pub fn shipped_pipelines() -> crate::error::Result<Vec<PathBuf>> {
    let mut files = vec![
        PathBuf::from(super::DEFAULT_PIPELINE),
        PathBuf::from("config/stub.toml"),
    ];
    let dir = Path::new("config/pipelines");
    let mut more: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(crate::error::Error::io(
            "listing (run from the repository root)",
            dir,
        ))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    more.sort();
    files.extend(more);
    Ok(files)
}

fn topic_table(write: Option<&Path>) -> ExitCode {
    let mut flows = Vec::new();
    let files = match shipped_pipelines() {
        Ok(f) => f,
        Err(e) => return super::fail(e),
    };
    for f in files {
        let flow = PipelineConfig::load(&f)
            .map_err(crate::error::Error::from)
            .and_then(|c| wiring::dataflow(&c));
        match flow {
            Ok(d) => flows.push(d),
            Err(e) => return super::fail(format!("{}: {e}", f.display())),
        }
    }
    let table = wiring::topic_table(&flows);
    let Some(path) = write else {
        print!("{table}");
        return ExitCode::SUCCESS;
    };
    let doc = match std::fs::read_to_string(path) {
        Ok(d) => d,
        Err(e) => return super::fail(format!("{}: {e}", path.display())),
    };
    let Some(new) = wiring::replace_table(&doc, &table) else {
        return super::fail(format!(
            "{}: no topic-table markers ({} ... {})",
            path.display(),
            wiring::TABLE_BEGIN,
            wiring::TABLE_END
        ));
    };
    match std::fs::write(path, new) {
        Ok(()) => {
            println!("orchestrator: topic table of {} rewritten", path.display());
            ExitCode::SUCCESS
        }
        Err(e) => super::fail(format!("{}: {e}", path.display())),
    }
}
