//! Logs go to stderr as plain lines; the orchestrator prefixes them with the service name and
//! stores them. `BALLBOT_LOG` (or `RUST_LOG`) sets the filter, default `info`.

pub fn init(service: &str) {
    use tracing_subscriber::EnvFilter;
    let filter = std::env::var("BALLBOT_LOG")
        .or_else(|_| std::env::var("RUST_LOG"))
        .unwrap_or_else(|_| "info".into());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::new(filter))
        .with_writer(std::io::stderr)
        .with_target(false)
        .without_time()
        .with_ansi(false)
        .try_init();
    // iceoryx2 logs through its own logger: keep it to warnings so it does not drown ours.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);
    tracing::debug!(service, "logging initialised");
}
