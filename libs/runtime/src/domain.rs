//! Domains: one iceoryx2 prefix per pipeline, so pipelines (and parallel tests) never see each
//! other's topics. The orchestrator passes its domain to every child in `BALLBOT_DOMAIN`.

use crate::error::{Error, Result};
use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// Environment variable carrying the domain to child processes.
pub const DOMAIN_ENV: &str = "BALLBOT_DOMAIN";
pub const DEFAULT_DOMAIN: &str = "ballbot";
/// iceoryx2's `subscriber_expired_connection_buffer` of every node of a domain (default 128).
pub const EXPIRED_CONNECTIONS_PER_SUBSCRIBER: usize = 8;
/// Overrides it (4-1024), for measuring against iceoryx2's default; children inherit it.
pub const EXPIRED_CONNECTIONS_ENV: &str = "BALLBOT_EXPIRED_CONNECTIONS";

fn expired_connections_per_subscriber() -> usize {
    match std::env::var(EXPIRED_CONNECTIONS_ENV) {
        Ok(v) => match v.parse::<usize>() {
            Ok(n) if (4..=1024).contains(&n) => n,
            _ => {
                tracing::warn!(
                    "{EXPIRED_CONNECTIONS_ENV}={v} is not a count from 4 to 1024: using {EXPIRED_CONNECTIONS_PER_SUBSCRIBER}"
                );
                EXPIRED_CONNECTIONS_PER_SUBSCRIBER
            }
        },
        Err(_) => EXPIRED_CONNECTIONS_PER_SUBSCRIBER,
    }
}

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
        // Every subscriber allocates its connection table for max_publishers plus this many
        // expired connections (publishers gone with samples still queued), about 3.6 KB each:
        // the default 128 made each subscriber 472 KB of heap, 8.5 MB of the orchestrator's
        // 22 MB. A restart or a hot-swap leaves one or two at a time; 8 (at least the 4 borrowed
        // samples a subscriber may hold, which iceoryx2 requires) keeps them with room to spare.
        // Were it full, iceoryx2 drops a drained one first, else the stale samples of one that no
        // sample is borrowed from (at most 4 can be), with a warning.
        config
            .defaults
            .publish_subscribe
            .subscriber_expired_connection_buffer = expired_connections_per_subscriber();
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
                } else if self.owns_file_name(&e.file_name().to_string_lossy()) {
                    out.push(p);
                }
            }
        }
        out
    }

    /// Whether a file name is one of this domain's, not another domain's whose name merely starts
    /// with ours ("a" and "a_b" share the prefix "bb_a_"). After the prefix iceoryx2 writes a
    /// 40-digit hex hash or a decimal id (a u128 holding pid and time: 16 digits or more in
    /// practice), or `node.details`; our checkpoints are `<service>.checkpoint`.
    pub(crate) fn owns_file_name(&self, name: &str) -> bool {
        let Some(rest) = name.strip_prefix(&self.prefix()) else {
            return false;
        };
        if rest == "node.details" {
            return true;
        }
        if let Some(service) = rest.strip_suffix(".checkpoint") {
            return !service.is_empty() && !service.contains(['_', '.']);
        }
        let token = rest.split(['_', '.']).next().unwrap_or_default();
        (token.len() == 40 && token.bytes().all(|b| b.is_ascii_hexdigit()))
            || (token.len() >= 16 && token.bytes().all(|b| b.is_ascii_digit()))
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
        Ok(self.clean_dead_nodes()?.0)
    }

    /// [`Self::cleanup_dead_nodes`], also counting the dead nodes whose cleanup failed this time:
    /// (cleaned, still dead).
    fn clean_dead_nodes(&self) -> Result<(usize, usize)> {
        let mut dead = Vec::new();
        Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                dead.push(view);
            }
            CallbackProgression::Continue
        })
        .map_err(crate::error::ipc("listing nodes"))?;
        let listed = dead.len();
        let mut cleaned = 0;
        for view in dead {
            let id = format!("{:?}", view.id());
            match view.blocking_remove_stale_resources(std::time::Duration::from_millis(200)) {
                Ok(()) => cleaned += 1,
                // Left for a later call (the supervisor's next round, or remove_all's retries).
                Err(e) => {
                    tracing::debug!("dead node {id} of '{}' not cleaned yet: {e:?}", self.name)
                }
            }
        }
        Ok((cleaned, listed - cleaned))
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
        // A dead node's cleanup can fail for a moment (a process exiting while it runs, another
        // cleaner holding the node's lock): retry for a while before leaving files behind.
        // A process that has just exited may still be listed alive for a moment, too.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(3);
        loop {
            let (_, dead) = self.clean_dead_nodes()?;
            let alive = self.alive_nodes()?;
            if dead == 0 && alive.is_empty() {
                break;
            }
            // Our own nodes will not go away by waiting.
            let ours = alive
                .iter()
                .any(|(_, pid)| *pid == std::process::id() as i32);
            if ours || std::time::Instant::now() > deadline {
                if !alive.is_empty() {
                    return Err(Error::Setting(format!(
                        "domain '{}' still has live nodes {alive:?}; not removing it",
                        self.name
                    )));
                }
                tracing::warn!(
                    "domain '{}': {dead} dead node(s) could not be cleaned up",
                    self.name
                );
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        // SAFETY: checked just above that no process uses the domain any more.
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&self.config) }
            .map_err(crate::error::ipc("removing the global management segment"))?;
        // The services' checkpoints: the pipeline is over, nothing will resume from them.
        for f in crate::checkpoint::files(self) {
            let _ = std::fs::remove_file(f);
        }
        self.sweep_unreachable_files();
        Ok(())
    }

    /// Deletes what iceoryx2's API cannot reach. A process killed while it created its node
    /// leaves the node's monitor in its "starting" state forever: such a node is never listed,
    /// so never cleaned (a chaos run's SIGKILL can land in that window). Only for
    /// [`Self::remove_all`], once no node of the domain is alive.
    fn sweep_unreachable_files(&self) {
        let left = self.leftover_files();
        if left.is_empty() {
            return;
        }
        tracing::warn!(
            "domain '{}': removing {} file(s) iceoryx2 could not clean (a process killed while it \
             created its node or a service): {left:?}",
            self.name,
            left.len()
        );
        for f in &left {
            let _ = std::fs::remove_file(f);
            // A node's own directory (/tmp/iceoryx2/nodes/<id>/) goes once empty.
            if let Some(dir) = f.parent()
                && dir.parent().is_some_and(|p| p.ends_with("nodes"))
            {
                let _ = std::fs::remove_dir(dir);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_of_a_domain_are_told_from_a_longer_domains() {
        let d = Domain::new("a").unwrap();
        let hash = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        let id = "158456729566074452897219740610";
        for ours in [
            format!("bb_a_{hash}.service"),
            format!("bb_a_{hash}_node.0_10_0.global_mgmt"),
            format!("bb_a_{id}.node_monitor"),
            "bb_a_node.details".to_string(),
            "bb_a_sim.checkpoint".to_string(),
        ] {
            assert!(d.owns_file_name(&ours), "{ours}");
        }
        // Domain "a_b" and domain "a_1234": their files start with "bb_a_" too.
        for theirs in [
            format!("bb_a_b_{hash}.service"),
            format!("bb_a_1234_{id}.node_monitor"),
            "bb_a_b_node.details".to_string(),
            "bb_a_b_sim.checkpoint".to_string(),
            format!("bb_ab_{hash}.service"),
        ] {
            assert!(!d.owns_file_name(&theirs), "{theirs}");
        }
    }

    /// Run by the test below in a process of its own: creates a node, puts its monitor back into
    /// the "starting" state (what a SIGKILL during `Node` creation leaves) and exits without
    /// dropping anything.
    #[test]
    #[ignore = "a helper process of remove_all_sweeps_a_node_killed_while_it_was_created"]
    fn helper_half_created_node() {
        use std::os::unix::fs::PermissionsExt;
        let Ok(name) = std::env::var("BB_TEST_HALF_NODE_DOMAIN") else {
            return;
        };
        let d = Domain::new(&name).unwrap();
        let node = d.node("half").unwrap();
        let context = d
            .leftover_files()
            .into_iter()
            .find(|p| p.to_string_lossy().ends_with(".node_monitor_context"))
            .expect("the node's monitor context file");
        // iceoryx2's "still initializing" mark: write-only for the owner.
        std::fs::set_permissions(&context, std::fs::Permissions::from_mode(0o200)).unwrap();
        std::mem::forget(node);
        std::process::exit(0);
    }

    #[test]
    fn remove_all_sweeps_a_node_killed_while_it_was_created() {
        let name = format!("halfnode-{}", std::process::id());
        let d = Domain::new(&name).unwrap();
        let status = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "domain::tests::helper_half_created_node",
                "--ignored",
            ])
            .env("BB_TEST_HALF_NODE_DOMAIN", &name)
            .stdout(std::process::Stdio::null())
            .status()
            .unwrap();
        assert!(status.success());
        // The scenario: files are there, yet iceoryx2 lists no node, alive or dead.
        assert!(!d.leftover_files().is_empty());
        assert!(d.alive_nodes().unwrap().is_empty());
        assert_eq!(d.clean_dead_nodes().unwrap(), (0, 0));
        d.remove_all().unwrap();
        assert!(d.leftover_files().is_empty(), "{:?}", d.leftover_files());
    }

    #[test]
    fn rejects_bad_names() {
        assert!(Domain::new("ok_name-1").is_ok());
        for bad in ["", "has space", "a/b", "x".repeat(33).as_str(), "ü"] {
            let e = Domain::new(bad).unwrap_err().to_string();
            assert!(e.contains("invalid domain name"), "{e}");
        }
    }
}
