fn main() -> std::process::ExitCode {
    nodekit::main::<scripted::node::ScriptedNode>()
}
