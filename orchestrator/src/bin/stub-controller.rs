fn main() -> std::process::ExitCode {
    nodekit::main::<stubs::controller::StubController>()
}
