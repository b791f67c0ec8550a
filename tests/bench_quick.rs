//! `modarm bench --quick` runs end to end and reports every figure it promises.
//! It checks that the bench works, not how fast anything is.

use std::process::Command;

#[test]
fn the_quick_bench_measures_every_figure() {
    let out = Command::new(env!("CARGO_BIN_EXE_modarm"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["bench", "--quick", "--write", "-"])
        // A check that the bench runs: on this shared VM the design's
        // watchdogs may stop the arm under load, which the bench reports as a
        // finding and this test is not about. The collision stop stays on:
        // the bench measures it.
        .env("MODARM_WATCHDOG_CYCLES", "25")
        .env("MODARM_SIM_RPDO_TIMEOUT_MS", "100")
        .args([
            "--logs",
            &format!("{}/bench-logs", env!("CARGO_TARGET_TMPDIR")),
        ])
        .output()
        .expect("modarm runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bench failed:\n{stdout}\n{stderr}");
    for figure in [
        "FK paper-6dof",
        "analytic IK paper-6dof",
        "RNEA paper-6dof",
        "numerical IK paper-6dof",
        "numerical IK ref-7dof",
        "CPU of a core at rest",
        "CPU of a core while moving",
        "period jitter p50 / p99 / p99.9",
        "bus load",
        "stops during the",
        "master cycle 2 ms",
        "read of the feedback block",
        "enable sent → first RPDO1",
        "estop sent → every drive reports quick stop active (3 of 3)",
        "150 N push on the flange mid-move",
        "1 WebSocket client(s), moving",
        "10 WebSocket client(s): slowest client's rate",
        "bus cycle 1 ms",
    ] {
        let line = stdout
            .lines()
            .find(|l| l.contains(figure))
            .unwrap_or_else(|| panic!("no {figure:?} row:\n{stdout}"));
        assert!(
            !line.contains("NaN") && !line.contains("n/a"),
            "{figure} has no value: {line}"
        );
    }
    // Every console client got a telemetry stream (its rate is a figure).
    for l in stdout
        .lines()
        .filter(|l| l.contains("slowest client's rate"))
    {
        let hz: f64 = l
            .split('|')
            .nth(3)
            .and_then(|v| v.trim().split(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no rate in {l}"));
        assert!(
            hz > 1.0,
            "a console client got no telemetry stream ({hz} Hz): {l}"
        );
    }
    println!("{stdout}");
}
