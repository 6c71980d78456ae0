fn main() -> std::process::ExitCode {
    orchestrator::bench::restart_main()
}
