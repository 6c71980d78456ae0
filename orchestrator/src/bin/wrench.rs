fn main() -> std::process::ExitCode {
    nodekit::main::<wrench::node::WrenchNode>()
}
