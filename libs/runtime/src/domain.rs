//! Domains: one iceoryx2 prefix per pipeline, so pipelines (and parallel tests) never see each
//! other's topics. The orchestrator passes its domain to every child in `BALLBOT_DOMAIN`.

use crate::error::{Error, Result};
use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// Environment variable carrying the domain to child processes.
pub const DOMAIN_ENV: &str = "BALLBOT_DOMAIN";
pub const DEFAULT_DOMAIN: &str = "ballbot";

#[derive(Debug, Clone)]
pub struct Domain {
    name: String,
    config: Config,
}

impl Domain {
    /// Validates the name: 1-32 of `[A-Za-z0-9_-]`, because it becomes part of file names in
    /// /dev/shm and /tmp/iceoryx2.
    pub fn new(name: &str) -> Result<Self> {
        let ok = !name.is_empty()
            && name.len() <= 32
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !ok {
            return Err(Error::Setting(format!(
                "invalid domain name '{name}': use 1-32 characters from [A-Za-z0-9_-]"
            )));
        }
        // Built from defaults, never from ./config/iceoryx2.toml: our top-level config/ directory
        // sits on the path iceoryx2 would read it from.
        let mut config = Config::default();
        let prefix = format!("bb_{name}_");
        config.global.prefix = FileName::new(prefix.as_bytes())
            .map_err(|e| Error::Setting(format!("domain '{name}' is not a valid prefix: {e:?}")))?;
        Ok(Self {
            name: name.to_string(),
            config,
        })
    }

    /// `--domain` if given, else `BALLBOT_DOMAIN`, else the default domain.
    pub fn resolve(cli: Option<&str>) -> Result<Self> {
        match cli {
            Some(n) => Self::new(n),
            None => match std::env::var(DOMAIN_ENV) {
                Ok(n) => Self::new(&n),
                Err(_) => Self::new(DEFAULT_DOMAIN),
            },
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The file-name prefix of this domain's iceoryx2 resources.
    pub fn prefix(&self) -> String {
        format!("bb_{}_", self.name)
    }

    /// Files of this domain still present in /dev/shm or /tmp/iceoryx2 (what a pipeline that
    /// cleaned up after itself leaves: nothing).
    pub fn leftover_files(&self) -> Vec<std::path::PathBuf> {
        let prefix = self.prefix();
        let mut out = Vec::new();
        let mut stack = vec![
            std::path::PathBuf::from("/dev/shm"),
            std::path::PathBuf::from("/tmp/iceoryx2"),
        ];
        while let Some(dir) = stack.pop() {
            let Ok(rd) = std::fs::read_dir(&dir) else {
                continue;
            };
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if e.file_name().to_string_lossy().starts_with(&prefix) {
                    out.push(p);
                }
            }
        }
        out
    }

    pub fn iceoryx_config(&self) -> &Config {
        &self.config
    }

    pub(crate) fn node(&self, name: &str) -> Result<Node<ipc::Service>> {
        let node_name = NodeName::new(name)
            .map_err(|e| Error::Setting(format!("invalid node name '{name}': {e:?}")))?;
        NodeBuilder::new()
            .name(&node_name)
            .config(&self.config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(crate::error::ipc(format!(
                "creating iceoryx2 node '{name}' in domain '{}'",
                self.name
            )))
    }

    /// Removes the resources of dead nodes of this domain through the iceoryx2 API (never by
    /// deleting files). Returns how many dead nodes were cleaned.
    pub fn cleanup_dead_nodes(&self) -> Result<usize> {
        let mut dead = Vec::new();
        Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                dead.push(view);
            }
            CallbackProgression::Continue
        })
        .map_err(crate::error::ipc("listing nodes"))?;
        let mut cleaned = 0;
        for view in dead {
            if view
                .blocking_remove_stale_resources(std::time::Duration::from_millis(200))
                .is_ok()
            {
                cleaned += 1;
            }
        }
        Ok(cleaned)
    }

    /// Alive nodes of the domain: (node name, pid).
    pub fn alive_nodes(&self) -> Result<Vec<(String, i32)>> {
        let mut out = Vec::new();
        Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Alive(view) = state
                && let Some(d) = view.details().as_ref()
            {
                out.push((d.name().to_string(), d.process_id().value()));
            }
            CallbackProgression::Continue
        })
        .map_err(crate::error::ipc("listing nodes"))?;
        Ok(out)
    }

    /// Final cleanup of a domain nobody uses any more: dead nodes, then the persistent global
    /// management segment iceoryx2 keeps per prefix. Only call this once every process of the
    /// domain has exited (the orchestrator after reaping its children, tests at the end).
    pub fn remove_all(&self) -> Result<()> {
        self.cleanup_dead_nodes()?;
        if !self.alive_nodes()?.is_empty() {
            return Err(Error::Setting(format!(
                "domain '{}' still has live nodes; not removing it",
                self.name
            )));
        }
        // SAFETY: checked just above that no process uses the domain any more.
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&self.config) }
            .map_err(crate::error::ipc("removing the global management segment"))?;
        // The services' checkpoints: the pipeline is over, nothing will resume from them.
        for f in crate::checkpoint::files(self) {
            let _ = std::fs::remove_file(f);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_names() {
        assert!(Domain::new("ok_name-1").is_ok());
        for bad in ["", "has space", "a/b", "x".repeat(33).as_str(), "ü"] {
            let e = Domain::new(bad).unwrap_err().to_string();
            assert!(e.contains("invalid domain name"), "{e}");
        }
    }
}
