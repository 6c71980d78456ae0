//! `planner` service binary (code in the `planner` crate).
fn main() -> std::process::ExitCode {
    planner::node::main()
}
