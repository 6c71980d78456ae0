fn main() -> std::process::ExitCode {
    nodekit::main::<mass_rls::node::MassRlsNode>()
}
