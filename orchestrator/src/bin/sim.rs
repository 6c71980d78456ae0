fn main() -> std::process::ExitCode {
    sim::node::main()
}
