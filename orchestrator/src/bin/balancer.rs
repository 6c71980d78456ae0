fn main() -> std::process::ExitCode {
    balancer::node::main()
}
