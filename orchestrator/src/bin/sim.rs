fn main() -> std::process::ExitCode {
    nodekit::main::<sim::node::SimNode>()
}
