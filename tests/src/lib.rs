//! Helpers for the end-to-end tests: locating the binaries, a unique iceoryx2 domain per test,
//! starting processes and killing exactly those (by pid, never by name), and checking that a
//! domain leaves nothing behind in /dev/shm or /tmp/iceoryx2.

pub use shared_types::control::{ControlReply, ControlRequest};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The workspace root (tests run with the package directory as working directory).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// A binary of the workspace, built by `cargo test --workspace` (the orchestrator package owns
/// every executable and has integration tests, which makes cargo build them all) next to this
/// test executable's `deps/` directory.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps");
    let p = dir.join(name);
    assert!(
        p.is_file(),
        "binary {} is missing: build the workspace first (cargo build --workspace --bins)",
        p.display()
    );
    p
}

/// A domain unique to this test and process, cleaned up on drop.
pub struct TestDomain {
    pub name: String,
    children: Vec<Child>,
}

impl TestDomain {
    pub fn new(test: &str) -> Self {
        let mut name = format!("e2e{}_{test}", std::process::id());
        name.truncate(32);
        Self {
            name,
            children: Vec::new(),
        }
    }

    pub fn domain(&self) -> runtime::Domain {
        runtime::Domain::new(&self.name).expect("valid test domain")
    }

    /// Starts `bin` in this domain; the process is killed by pid when the domain drops.
    pub fn spawn(&mut self, bin_name: &str, args: &[&str], env: &[(&str, &str)]) -> u32 {
        let child = Command::new(bin(bin_name))
            .args(args)
            .env("BALLBOT_DOMAIN", &self.name)
            .env("BALLBOT_LOG", "warn")
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {bin_name}: {e}"));
        let pid = child.id();
        self.children.push(child);
        pid
    }

    /// Starts `bin` in this domain with its stderr lines sent to the returned channel (for tools
    /// that print what they do there); killed by pid when the domain drops.
    pub fn spawn_watched(
        &mut self,
        bin_name: &str,
        args: &[&str],
    ) -> (u32, std::sync::mpsc::Receiver<String>) {
        use std::io::BufRead;
        let mut child = Command::new(bin(bin_name))
            .args(args)
            .env("BALLBOT_DOMAIN", &self.name)
            .env("BALLBOT_LOG", "warn")
            .current_dir(workspace_root())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {bin_name}: {e}"));
        let err = child.stderr.take().expect("piped stderr");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(err).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        let pid = child.id();
        self.children.push(child);
        (pid, rx)
    }

    /// Starts the orchestrator on this domain in the background (stopped by pid on drop).
    pub fn spawn_orchestrator(&mut self, args: &[&str], log: &Path) -> u32 {
        let out = std::fs::File::create(log).expect("orchestrator log file");
        let err = out.try_clone().expect("log file");
        let child = Command::new(bin("orchestrator"))
            .args(args)
            .args(["--domain", &self.name])
            .current_dir(workspace_root())
            .env("BALLBOT_LOG", "info")
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("starting the orchestrator");
        let pid = child.id();
        self.children.push(child);
        pid
    }

    /// `orchestrator run PIPELINE --realtime --duration S --quiet --out OUT` on this domain, its
    /// output in `OUT/orch.log` (stopped by pid on drop).
    pub fn spawn_realtime_run(&mut self, pipeline: &str, duration_s: u32, out: &Path) -> u32 {
        let duration = duration_s.to_string();
        let out_dir = out.to_string_lossy();
        self.spawn_orchestrator(
            &[
                "run",
                pipeline,
                "--realtime",
                "--duration",
                &duration,
                "--quiet",
                "--out",
                &out_dir,
            ],
            &out.join("orch.log"),
        )
    }

    /// Waits for a run of [`TestDomain::spawn_realtime_run`] to end and asserts it exited
    /// cleanly (its log in the message); returns that log.
    pub fn expect_clean_exit(&mut self, orch: u32, out: &Path, timeout: Duration) -> String {
        let status = self.wait(orch, timeout);
        let log = std::fs::read_to_string(out.join("orch.log")).unwrap_or_default();
        assert!(status.is_some_and(|s| s.success()), "orchestrator:\n{log}");
        log
    }

    /// A control-channel request to this domain's orchestrator.
    pub fn control(&self, req: &ControlRequest) -> ControlReply {
        runtime::control::request(&self.domain(), req, Duration::from_secs(5))
            .expect("control request")
    }

    /// Requests a hot-swap of `service` with `--set` overrides (and another binary if given) and
    /// waits up to `timeout` for it to end: (the new instance is the service, what happened), or
    /// the orchestrator's refusal.
    pub fn swap(
        &self,
        service: &str,
        set: &[&str],
        bin: Option<&str>,
        timeout: Duration,
    ) -> Result<(bool, String), String> {
        let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
        let id = runtime::control::start_swap(&self.domain(), service, bin, &set)
            .expect("control request")?;
        Ok(runtime::control::wait_for_swap(&self.domain(), id, timeout)
            .unwrap_or_else(|e| panic!("swap {id} of {service}: {e}")))
    }

    /// Waits until the orchestrator answers and `pred(status)` holds (the status as JSON, as
    /// `orchestrator status --json` prints it).
    pub fn wait_status(
        &self,
        timeout: Duration,
        pred: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let t0 = Instant::now();
        let mut last = serde_json::Value::Null;
        while t0.elapsed() < timeout {
            if let Ok(ControlReply::Status { status }) = runtime::control::request(
                &self.domain(),
                &ControlRequest::Status,
                Duration::from_secs(2),
            ) {
                let v = serde_json::to_value(&status).expect("status serializes");
                if pred(&v) {
                    return v;
                }
                last = v;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("status condition not met within {timeout:?}; last status: {last}");
    }

    pub fn child(&mut self, pid: u32) -> &mut Child {
        self.children
            .iter_mut()
            .find(|c| c.id() == pid)
            .expect("a child of this test")
    }

    pub fn signal(&mut self, pid: u32, sig: i32) {
        let _ = self.child(pid);
        // SAFETY: kill(2) on a pid this test started and has not reaped.
        unsafe { libc::kill(pid as i32, sig) };
    }

    /// Waits for a child to exit (None on timeout).
    pub fn wait(&mut self, pid: u32, timeout: Duration) -> Option<ExitStatus> {
        let t0 = Instant::now();
        let c = self.child(pid);
        while t0.elapsed() < timeout {
            if let Ok(Some(s)) = c.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    /// Stops every child (SIGTERM, then SIGKILL) and removes the domain's resources.
    pub fn shutdown(&mut self) {
        for c in self.children.iter_mut() {
            if let Ok(None) = c.try_wait() {
                // SAFETY: our own child.
                unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            }
        }
        let t0 = Instant::now();
        for c in self.children.iter_mut() {
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    _ if t0.elapsed() > Duration::from_secs(3) => {
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                    _ => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        }
        self.children.clear();
        self.kill_orphans();
        let _ = self.domain().remove_all();
    }

    /// SIGKILLs every process still alive on the domain but this one: services an orchestrator
    /// this test killed left running (they are not our children). By pid, through pidfds.
    pub fn kill_orphans(&self) {
        orchestrator::launch::kill_orphans(&self.domain());
    }

    /// Files of this domain still present in /dev/shm or /tmp/iceoryx2.
    pub fn leftovers(&self) -> Vec<PathBuf> {
        self.domain().leftover_files()
    }
}

impl Drop for TestDomain {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// A scratch directory under the target dir, removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("ballbot-e2e-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("scratch dir");
        Self(p)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        // BALLBOT_KEEP_SCRATCH=1 keeps logs and recordings for a post-mortem.
        if std::env::var_os("BALLBOT_KEEP_SCRATCH").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// The service entry of a status document.
pub fn service<'a>(status: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    status["services"]
        .as_array()
        .and_then(|a| a.iter().find(|s| s["name"] == name))
        .unwrap_or(&serde_json::Value::Null)
}

/// Writes a variant of `config/stub.toml` with `extra` TOML appended to the controller's table.
pub fn stub_config(dir: &Path, controller_extra: &str, record: bool) -> PathBuf {
    let mut s = std::fs::read_to_string(workspace_root().join("config/stub.toml"))
        .expect("config/stub.toml");
    if !record {
        s = s.replace(
            "record = [\"robot/state\", \"robot/ball_torque\"]",
            "record = []",
        );
    }
    if controller_extra.contains("args =") {
        s = s.replace("args = [\"--kp\", \"200\", \"--kd\", \"20\"]\n", "");
    }
    s = s.replace(
        "after = [\"stub-plant\"]",
        &format!("after = [\"stub-plant\"]\n{controller_extra}"),
    );
    let p = dir.join("pipeline.toml");
    std::fs::write(&p, s).expect("writing the test pipeline");
    p
}

/// Runs the orchestrator to completion with a timeout; returns (status, stdout, stderr).
pub fn orchestrator(args: &[&str], timeout: Duration) -> (ExitStatus, String, String) {
    let mut child = Command::new(bin("orchestrator"))
        .args(args)
        .current_dir(workspace_root())
        .env("BALLBOT_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting the orchestrator");
    let t0 = Instant::now();
    loop {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        if t0.elapsed() > timeout {
            // SAFETY: our own child; SIGTERM lets it stop its services in order.
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            let out = child.wait_with_output().expect("orchestrator output");
            panic!(
                "orchestrator {args:?} did not finish within {timeout:?}\nstdout:\n{}\nstderr:\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let out = child.wait_with_output().expect("orchestrator output");
    (
        out.status,
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
