fn main() -> std::process::ExitCode {
    arm::node::main()
}
