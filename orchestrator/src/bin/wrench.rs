fn main() -> std::process::ExitCode {
    wrench::node::main()
}
