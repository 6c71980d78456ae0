fn main() -> std::process::ExitCode {
    stubs::plant::main()
}
