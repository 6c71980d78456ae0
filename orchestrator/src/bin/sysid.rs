//! `sysid` service binary (code in the `sysid` crate).
fn main() -> std::process::ExitCode {
    nodekit::main::<sysid::node::SysidNode>()
}
