//! Whether this machine lets a process raise its scheduling priority the
//! way `modarm up` starts the cyclic services (`chrt -f N`, `nice -n N`).
//! Also compiled into `tests/field_independent.rs`, which starts the
//! services itself.

use std::process::{Command, Stdio};

/// Whether `program flags… true` runs and succeeds here.
pub fn allowed<S: AsRef<std::ffi::OsStr>>(program: &str, flags: &[S]) -> bool {
    Command::new(program)
        .args(flags)
        .arg("true")
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}
