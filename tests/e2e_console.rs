//! End to end in a real browser: Debian's Chromium, driven by playwright-core, logs in at the
//! console's login page (a wrong password first), enables the arm, sends a MoveJ in degrees and
//! sees the joint readouts arrive; then a viewer logs in and its move is refused by the console.

mod support;

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

use support::System;

#[test]
fn console_page_moves_the_arm_in_chromium() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/browser");
    assert!(
        std::path::Path::new(dir).join("node_modules/playwright-core").exists(),
        "playwright-core is not installed: run `npm ci --prefix tests/browser` (bash .ci/setup does it)"
    );
    assert!(
        std::path::Path::new("/usr/bin/chromium").exists(),
        "Chromium is not installed: apt-get install chromium (bash .ci/setup does it)"
    );
    let shot = format!("{}/console.png", env!("CARGO_TARGET_TMPDIR"));
    let mut node = Command::new("node")
        .arg(format!("{dir}/console.mjs"))
        .arg(&shot)
        .env("MODARM_CONSOLE_USER", "admin")
        .env("MODARM_CONSOLE_PASSWORD", support::ADMIN_PASSWORD)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("node runs");
    // Chromium starts first, so that its start-up load is over before the system runs.
    let mut stdout = BufReader::new(node.stdout.take().expect("piped"));
    let mut first = String::new();
    stdout.read_line(&mut first).expect("node prints");
    assert_eq!(first.trim(), "browser ready", "Chromium did not start");
    let sys = System::start(3);
    let mut stdin = node.stdin.take().expect("piped");
    writeln!(stdin, "{}", sys.addr("console")).expect("url to node");
    drop(stdin);
    let out = node.wait_with_output().expect("node ends");
    let mut text = String::new();
    std::io::Read::read_to_string(&mut stdout, &mut text).expect("node output");
    text += &String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "the browser scenario failed (screenshot {shot}):\n{text}\nservices' log: {}",
        System::log_problems(3, 30)
    );
    assert!(text.contains("wrong password refused"), "{text}");
    assert!(text.contains("logged in as admin"), "{text}");
    assert!(text.contains("joints shown"), "{text}");
    assert!(text.contains("viewer's move refused"), "{text}");
    sys.stop();
}
