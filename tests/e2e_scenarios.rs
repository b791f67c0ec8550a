//! The scenario library, run by `modarm scenario run` against systems it starts
//! itself; and the runner's own checks, which must fail.

mod support;

use std::process::Command;

use serde_json::Value;

fn run(paths: &[&str], tag: &str) -> (bool, Vec<Value>, String, String) {
    let dir = env!("CARGO_TARGET_TMPDIR");
    let json = format!("{dir}/scenarios-{tag}.json");
    let junit = format!("{dir}/scenarios-{tag}.xml");
    let out = Command::new(env!("CARGO_BIN_EXE_modarm"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("scenario")
        .arg("run")
        .args(paths)
        .args(["--json", &json, "--junit", &junit])
        .args(["--logs", &format!("{dir}/scenario-logs-{tag}")])
        .output()
        .expect("modarm runs");
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    let results: Vec<Value> = std::fs::read_to_string(&json)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let xml = std::fs::read_to_string(&junit).unwrap_or_default();
    (out.status.success(), results, xml, text)
}

#[test]
fn the_scenario_library_passes() {
    let (ok, results, xml, text) = run(&["tests/scenarios"], "library");
    assert!(ok, "scenarios failed:\n{text}");
    let files = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/scenarios"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "toml"))
        })
        .count();
    assert_eq!(
        results.len(),
        files,
        "one result per scenario file:\n{text}"
    );
    assert!(results.iter().all(|r| r["passed"] == Value::Bool(true)));
    assert!(
        xml.contains(&format!("tests=\"{files}\" failures=\"0\"")),
        "{xml}"
    );
    println!("{text}");
}

#[test]
fn the_runner_fails_what_does_not_hold() {
    let (ok, results, xml, text) = run(&["tests/scenarios/must-fail"], "must-fail");
    assert!(!ok, "the must-fail scenarios passed:\n{text}");
    assert_eq!(results.len(), 2, "{text}");
    for r in &results {
        assert_eq!(r["passed"], Value::Bool(false), "{r}");
    }
    let failure = |name: &str| {
        results
            .iter()
            .find(|r| r["file"].as_str().is_some_and(|f| f.ends_with(name)))
            .and_then(|r| r["failure"].as_str())
            .unwrap_or_default()
            .to_string()
    };
    let pose = failure("wrong-pose.toml");
    assert!(
        pose.contains("step 4 (wait)") && pose.contains("joints"),
        "{pose}"
    );
    let error = failure("wrong-error.toml");
    assert!(
        error.contains("answered ok, expected error unknown_op"),
        "{error}"
    );
    assert!(xml.contains("failures=\"2\""), "{xml}");
}

#[test]
fn scenarios_run_through_a_running_consoles_api_with_target() {
    let sys = support::System::start(41);
    let dir = env!("CARGO_TARGET_TMPDIR");
    let json = format!("{dir}/scenarios-target.json");
    let out = Command::new(env!("CARGO_BIN_EXE_modarm"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["scenario", "run", "--target", &sys.addr("console")])
        .args([
            "--user",
            "admin",
            "--password",
            "e2e-admin",
            "--json",
            &json,
        ])
        .args([
            "tests/scenarios/05-emergency-stops.toml",
            "tests/scenarios/06a-kill-master-pc.toml",
        ])
        .output()
        .expect("modarm runs");
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    let results: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("results written"))
            .expect("results are JSON");
    assert_eq!(results.len(), 2, "{text}");
    // Requests over the console's WebSocket and drive-sim's faults through
    // its proxy: the emergency-stop scenario passes as it does locally.
    assert_eq!(results[0]["passed"], Value::Bool(true), "{text}");
    // A step that needs the processes cannot run through a console: it fails
    // with the reason, it is not skipped.
    assert_eq!(results[1]["passed"], Value::Bool(false), "{text}");
    let why = results[1]["failure"].as_str().unwrap_or_default();
    assert!(
        why.contains("needs a system the runner starts itself"),
        "{why}"
    );
    assert!(!out.status.success());
    sys.stop();
}
