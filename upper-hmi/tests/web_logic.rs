//! The browser app's own logic, without a browser: `node --test` over `upper-hmi/web/test`
//! (the programs view's controls and progress in `src/program.js`, the force panel's
//! requests, controls and wrench in `src/force.js`). Node.js builds the app, so it is here;
//! without it this test fails and says how to install it.

use std::process::Command;

#[test]
fn the_web_apps_logic_passes_its_node_tests() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/web");
    let out = Command::new(std::env::var("MODARM_NODE").unwrap_or_else(|_| "node".into()))
        .args(["--test", "test/"])
        .current_dir(dir)
        .output()
        .expect("node runs the web app's tests: apt-get install nodejs (bash .ci/setup does it), or set MODARM_NODE");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "the web app's tests failed:\n{text}");
    let passed: usize = text
        .lines()
        .find_map(|l| l.strip_prefix("# pass "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or(0);
    assert!(
        passed >= 9,
        "expected the web app's tests to run, saw {passed} pass:\n{text}"
    );
}
