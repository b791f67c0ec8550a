//! End to end in a real browser: Debian's Chromium, driven by playwright-core, enables the arm
//! from the console page, sends a MoveJ in degrees and sees the joint readouts arrive.

mod support;

use std::process::Command;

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
    let sys = System::start(3);
    let shot = format!("{}/console.png", env!("CARGO_TARGET_TMPDIR"));
    let out = Command::new("node")
        .arg(format!("{dir}/console.mjs"))
        .arg(sys.addr("console"))
        .arg(&shot)
        .output()
        .expect("node runs");
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "the browser scenario failed (screenshot {shot}):\n{text}"
    );
    assert!(text.contains("joints shown"), "{text}");
    sys.stop();
}
