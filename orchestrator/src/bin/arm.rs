fn main() -> std::process::ExitCode {
    nodekit::main::<arm::node::ArmNode>()
}
