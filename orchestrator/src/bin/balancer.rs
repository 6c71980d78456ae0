fn main() -> std::process::ExitCode {
    nodekit::main::<balancer::node::BalancerNode>()
}
