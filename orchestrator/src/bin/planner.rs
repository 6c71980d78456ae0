//! `planner` service binary (code in the `planner` crate).
fn main() -> std::process::ExitCode {
    nodekit::main::<planner::node::PlannerNode>()
}
