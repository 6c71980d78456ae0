fn main() -> std::process::ExitCode {
    stubs::controller::main()
}
