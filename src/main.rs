//! The `modarm` binary.
fn main() {}
