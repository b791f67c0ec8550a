//! The settings the end-to-end tests and the scenario runner's systems run
//! with instead of the design's values: `tests/relaxed.env` says which and
//! why. This file is also compiled into the test crate (`tests/support`), so
//! both read the list the same way.

/// Each `NAME=value` of tests/relaxed.env, the caller's environment winning.
pub fn relaxed_env() -> Vec<(String, String)> {
    include_str!("../tests/relaxed.env")
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| {
            (
                k.to_string(),
                std::env::var(k).unwrap_or_else(|_| v.to_string()),
            )
        })
        .collect()
}
