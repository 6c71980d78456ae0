//! `pusher` service binary (code in the `pusher` crate).
fn main() -> std::process::ExitCode {
    nodekit::main::<pusher::node::PusherNode>()
}
