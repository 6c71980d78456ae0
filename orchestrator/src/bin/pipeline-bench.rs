fn main() -> std::process::ExitCode {
    orchestrator::pipeline_bench::pipeline_main()
}
