//! `teleop` service binary (code in the `teleop` crate).
fn main() -> std::process::ExitCode {
    nodekit::main::<teleop::node::TeleopNode>()
}
