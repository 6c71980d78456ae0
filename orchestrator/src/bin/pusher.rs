//! `pusher` service binary (code in the `pusher` crate).
fn main() -> std::process::ExitCode {
    pusher::node::main()
}
