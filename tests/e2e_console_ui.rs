//! End to end in a real browser: Debian's Chromium, driven by playwright-core
//! (tests/browser/console-ui.mjs), uses the operator console against a real `modarm up`: a wrong
//! password is refused, the admin logs in, enables, jogs a joint, sends a MoveJ and sees the 3D
//! view's joint values arrive, teaches two waypoints, saves them, runs them and sees the
//! progress reach done, pauses and resumes a run, hand-guides from the force panel and goes
//! back to position, triggers the emergency stop and sees its alarm, and a viewer's move is
//! refused (and sees the program and force controls disabled). Screenshots of the main
//! views go to `$CARGO_TARGET_TMPDIR/screenshots`.
//!
//! A browser that cannot start fails this test; it never skips.

mod support;

use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Command, Stdio};

use support::System;

/// `System::start` tag of this test (30..39 belong to the console UI tests).
const TAG: u8 = 30;
/// The first administrator's password that tests/support gives `modarm up`.
const ADMIN_PASSWORD: &str = "e2e-admin";

#[test]
fn operator_console_in_chromium() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/browser");
    assert!(
        std::path::Path::new(dir)
            .join("node_modules/playwright-core")
            .exists(),
        "playwright-core is not installed: run `npm ci --prefix tests/browser` (bash .ci/setup does it)"
    );
    assert!(
        std::path::Path::new("/usr/bin/chromium").exists(),
        "Chromium is not installed: apt-get install chromium (bash .ci/setup does it)"
    );
    if !upper_hmi::assets::BUILT_WITH_NODE {
        panic!("this modarm was built without Node.js, so it has no console app to test: install nodejs and npm (bash .ci/setup) and build again");
    }
    let shots = format!("{}/screenshots", env!("CARGO_TARGET_TMPDIR"));
    // Only this run's screenshots: a failed step from an earlier run must not linger.
    let _ = std::fs::remove_dir_all(&shots);
    let mut node = Command::new("node")
        .arg(format!("{dir}/console-ui.mjs"))
        .arg(&shots)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("node runs (apt-get install nodejs; bash .ci/setup does it)");
    // Chromium starts first, so that its start-up load is over before the system runs.
    let mut stdout = BufReader::new(node.stdout.take().expect("piped"));
    let mut first = String::new();
    stdout.read_line(&mut first).expect("node prints");
    if first.trim() != "browser ready" {
        let _ = node.kill();
        let mut err = String::new();
        let _ = node.stderr.take().expect("piped").read_to_string(&mut err);
        panic!("Chromium did not start: {first}{err}");
    }
    let sys = System::start(TAG);
    let mut stdin = node.stdin.take().expect("piped");
    writeln!(stdin, "{}", sys.addr("console").trim_end_matches('/')).expect("url to node");
    writeln!(stdin, "{ADMIN_PASSWORD}").expect("password to node");
    drop(stdin);
    let out = node.wait_with_output().expect("node ends");
    let mut text = String::new();
    stdout.read_to_string(&mut text).expect("node output");
    text += &String::from_utf8_lossy(&out.stderr);
    println!("{text}");
    assert!(
        out.status.success(),
        "the console scenario failed (screenshots in {shots}):\n{text}\nservices' log: {}",
        System::log_problems(TAG, 30)
    );
    for step in [
        "wrong password refused",
        "log in",
        "3D view loads the arm",
        "enable",
        "jog a joint and see the readout change",
        "MoveJ and the 3D view follows",
        "IK preview lists the solutions and one is the current pose",
        "a held jog stops when the window loses focus",
        "teach two waypoints",
        "save and load the program",
        "run the program and see it finish",
        "pause and resume the program",
        "force panel: hand guide, then Position",
        "emergency stop (Escape) and its alarm",
        "simulator: place a table and see it",
        "plots render",
        "builder: start from paper-6dof, check, FK, show in 3D",
        "tablet layout keeps the emergency stop in view",
        "a viewer's move is refused",
    ] {
        assert!(
            text.contains(&format!("step: {step} ok")),
            "step {step:?} did not pass:\n{text}"
        );
    }
    sys.stop();
}
