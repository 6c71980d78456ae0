//! `teleop` service binary (code in the `teleop` crate).
fn main() -> std::process::ExitCode {
    teleop::node::main()
}
