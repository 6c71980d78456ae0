fn main() -> std::process::ExitCode {
    scripted::node::main()
}
