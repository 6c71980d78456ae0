fn main() -> std::process::ExitCode {
    tap::main()
}
