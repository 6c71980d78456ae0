fn main() -> std::process::ExitCode {
    nodekit::main::<stubs::plant::StubPlant>()
}
