//! The `modarm fk`, `ik` and `urdf` subcommands run as a user would: the built binary, its output and exit code.

use std::process::Command;

fn modarm(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_modarm"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("modarm runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{e}: {text}"))
}

#[test]
fn fk_prints_table_1_row_4() {
    let (ok, out, err) = modarm(&[
        "fk",
        "--assembly",
        "paper-6dof",
        "--joints-deg",
        "-90,0,0,0,90,0",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v = json(&out);
    let p: Vec<f64> = serde_json::from_value(v["position_mm"].clone()).unwrap();
    assert!(
        (p[0] - 0.0).abs() < 1e-6 && (p[1] + 640.0).abs() < 1e-6 && (p[2] - 310.0).abs() < 1e-6,
        "{p:?}"
    );
    let rpy: Vec<f64> = serde_json::from_value(v["rpy_deg"].clone()).unwrap();
    assert!(
        (rpy[1] - 90.0).abs() < 1e-6 && (rpy[2] - 90.0).abs() < 1e-6,
        "{rpy:?}"
    );
    let m: Vec<Vec<f64>> = serde_json::from_value(v["matrix"].clone()).unwrap();
    assert_eq!(m.len(), 4);
    assert!((m[1][3] + 640.0).abs() < 1e-6);
    // Without --json a person reads it.
    let (ok, out, _) = modarm(&["fk", "--joints-deg", "0,-90,90,0,0,0"]);
    assert!(ok);
    assert!(out.contains("950.000"), "{out}");
}

#[test]
fn ik_prints_every_solution_and_they_check_out() {
    let (ok, out, err) = modarm(&[
        "ik",
        "--assembly",
        "paper-6dof",
        "--pose",
        "300,200,400,10,20,30",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v = json(&out);
    assert_eq!(v["solver"], "analytic");
    let sols = v["solutions"].as_array().unwrap();
    assert_eq!(sols.len(), 8);
    for s in sols {
        assert_eq!(s["within_limits"], true);
        assert!(s["position_error_mm"].as_f64().unwrap() < 1e-6);
        assert!(s["orientation_error_deg"].as_f64().unwrap() < 1e-6);
        let q: Vec<String> = s["joints_deg"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.to_string())
            .collect();
        let (ok, out, _) = modarm(&["fk", "--joints-deg", &q.join(","), "--json"]);
        assert!(ok);
        let p: Vec<f64> = serde_json::from_value(json(&out)["position_mm"].clone()).unwrap();
        assert!(
            (p[0] - 300.0).abs() < 1e-6
                && (p[1] - 200.0).abs() < 1e-6
                && (p[2] - 400.0).abs() < 1e-6
        );
    }
}

#[test]
fn ik_seed_orders_the_solutions() {
    let seed = "53.8825,-73.8221,-160.1344,44.3,-125.9063,-22.3955";
    let (ok, out, _) = modarm(&[
        "ik",
        "--pose",
        "300,200,400,10,20,30",
        "--seed-deg",
        seed,
        "--json",
    ]);
    assert!(ok);
    let first: Vec<f64> =
        serde_json::from_value(json(&out)["solutions"][0]["joints_deg"].clone()).unwrap();
    assert!((first[1] + 73.8221).abs() < 1e-3, "{first:?}");
}

#[test]
fn unreachable_pose_exits_non_zero_with_the_reason() {
    let (ok, out, err) = modarm(&["ik", "--pose", "0,0,1200,0,0,0", "--json"]);
    assert!(!ok);
    let v = json(&out);
    assert_eq!(v["solutions"].as_array().unwrap().len(), 0);
    assert!(
        v["reason"]
            .as_str()
            .unwrap()
            .contains("out of reach by 250.0 mm"),
        "{v}"
    );
    assert!(err.contains("out of reach"), "{err}");
    // A 4-DOF arm cannot take an arbitrary orientation.
    let (ok, out, _) = modarm(&[
        "ik",
        "--assembly",
        "ref-4dof",
        "--pose",
        "500,100,300,0,90,0",
        "--json",
    ]);
    assert!(!ok);
    let v = json(&out);
    assert_eq!(v["solutions"].as_array().unwrap().len(), 0);
    assert!(
        v["reason"]
            .as_str()
            .unwrap()
            .contains("orientation unreachable"),
        "{v}"
    );
}

#[test]
fn numeric_solver_serves_the_7dof_arm() {
    // A pose the arm takes (from its own FK), solved without a closed form.
    let (ok, out, _) = modarm(&[
        "fk",
        "--assembly",
        "ref-7dof",
        "--joints-deg",
        "20,30,-10,60,15,40,5",
        "--json",
    ]);
    assert!(ok);
    let v = json(&out);
    let p: Vec<f64> = serde_json::from_value(v["position_mm"].clone()).unwrap();
    let r: Vec<f64> = serde_json::from_value(v["rpy_deg"].clone()).unwrap();
    let pose = format!("{},{},{},{},{},{}", p[0], p[1], p[2], r[0], r[1], r[2]);
    let (ok, out, err) = modarm(&["ik", "--assembly", "ref-7dof", "--pose", &pose, "--json"]);
    assert!(ok, "{err}");
    let v = json(&out);
    assert_eq!(v["solver"], "numeric");
    assert!(v["solutions"][0]["position_error_mm"].as_f64().unwrap() <= 1e-3);
}

#[test]
fn urdf_and_assembly_paths() {
    let (ok, out, _) = modarm(&["urdf", "--assembly", "ref-5dof"]);
    assert!(ok);
    assert!(out.contains("<robot name=\"ref-5dof\">") && out.contains("type=\"revolute\""));
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/kinematics/data/assemblies/paper-6dof.toml"
    );
    let (ok, out, _) = modarm(&[
        "fk",
        "--assembly",
        path,
        "--joints-deg",
        "0,-90,90,0,0,0",
        "--json",
    ]);
    assert!(ok);
    assert!(out.contains("950"));
    let (ok, _, err) = modarm(&["fk", "--assembly", "no-such-arm", "--joints-deg", "0"]);
    assert!(!ok);
    assert!(err.contains("give a builtin name"), "{err}");
}
