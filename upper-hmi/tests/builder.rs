//! The kinematics endpoints for the 3D view and the assembly builder, over real sockets.

mod common;

use common::*;
use serde_json::{json, Value};

async fn paper_console() -> (Console, String, FakeMaster) {
    let mut info = assembly();
    info.name = "paper-6dof".into();
    let master = FakeMaster::start_with(info).await;
    let console = Console::start(master.addr, TOKEN).await;
    let cookie = console.user("vw", "viewer").await;
    console.linked_browser_with(&cookie).await;
    (console, cookie, master)
}

/// The paper arm as the builder describes it, from `GET /api/assemblies`.
async fn paper_spec(console: &Console, cookie: &str) -> Value {
    let a = console.get_as("/api/assemblies", cookie).await.expect(200);
    let list = a.json()["assemblies"].as_array().unwrap().clone();
    let names: Vec<&str> = list.iter().map(|x| x["name"].as_str().unwrap()).collect();
    assert!(
        names.contains(&"paper-6dof") && names.contains(&"ref-7dof"),
        "{names:?}"
    );
    list.into_iter()
        .find(|x| x["name"] == "paper-6dof")
        .unwrap()["assembly"]
        .clone()
}

#[tokio::test]
async fn the_running_arms_urdf_and_the_catalog_are_served_to_any_role() {
    let (console, viewer, _m) = paper_console().await;
    let a = console.get_as("/api/urdf", &viewer).await.expect(200);
    assert!(a.content_type.unwrap().starts_with("application/xml"));
    assert!(
        a.body.contains("<robot") && a.body.contains("j6"),
        "{}",
        &a.body[..200]
    );
    assert_eq!(
        console.http("GET", "/api/urdf", None, None).await.status,
        401
    );

    let c = console.get_as("/api/catalog", &viewer).await.json();
    assert!(
        c["joints"]["J110"]["rated_torque_nm"].as_f64().unwrap() > 0.0,
        "{c}"
    );
    assert!(c["links"]["perpendicular"].is_object(), "{c}");
    console.stop().await;

    // An assembly the console does not know has no URDF here, and says where to get one.
    let (_master, console) = master_and_console().await;
    let (cookie, _b) = console.linked_browser().await;
    let a = console.get_as("/api/urdf", &cookie).await;
    let a = a.expect_error(404, "not_found");
    assert!(
        a.body.contains("test-2dof") && a.body.contains("builder"),
        "{}",
        a.body
    );
    console.stop().await;
}

#[tokio::test]
async fn the_builder_checks_computes_and_exports_an_assembly() {
    let (console, viewer, _m) = paper_console().await;
    let spec = paper_spec(&console, &viewer).await;

    let a = console
        .post_as("/api/builder/check", &viewer, spec.clone())
        .await
        .expect(200);
    let v = a.json();
    assert_eq!(
        (v["valid"].clone(), v["dof"].clone()),
        (json!(true), json!(6)),
        "{v}"
    );
    assert!((v["joints"][0]["upper"].as_f64().unwrap() - std::f64::consts::PI).abs() < 1e-9);

    // FK at zero: the paper arm's flange (KINEMATICS.md: a2 = 420, d4 = 310, d6 = 220 mm),
    // and IK back to a set of joints that reaches the same pose.
    let q = json!([0.3, -1.2, 1.0, 0.4, 0.5, -0.6]);
    let a = console
        .post_as(
            "/api/builder/fk",
            &viewer,
            json!({"assembly": spec, "joints": q}),
        )
        .await
        .expect(200);
    let pose = a.json();
    assert_eq!(pose["frames"].as_array().unwrap().len(), 6);
    let a = console
        .post_as(
            "/api/builder/ik",
            &viewer,
            json!({"assembly": spec, "target": {"position": pose["position"], "rpy": pose["rpy"]}}),
        )
        .await
        .expect(200);
    let ik = a.json();
    let sols = ik["solutions"].as_array().unwrap();
    assert!(!sols.is_empty(), "{ik}");
    for s in sols {
        let a = console
            .post_as(
                "/api/builder/fk",
                &viewer,
                json!({"assembly": spec, "joints": s["q"]}),
            )
            .await
            .json();
        for k in 0..3 {
            let d = a["position"][k].as_f64().unwrap() - pose["position"][k].as_f64().unwrap();
            assert!(d.abs() < 1e-6, "solution {s} misses by {d} m on axis {k}");
        }
    }

    let a = console
        .post_as("/api/builder/urdf", &viewer, spec.clone())
        .await;
    assert_eq!(a.status, 200);
    assert!(a.body.contains("<robot"));
    let a = console
        .post_as("/api/builder/export", &viewer, spec.clone())
        .await
        .expect(200);
    assert!(
        a.body.contains("[[module]]") && a.body.contains("name = \"paper-6dof\""),
        "{}",
        a.body
    );
    console.stop().await;
}

#[tokio::test]
async fn the_builder_says_what_is_wrong_with_a_description() {
    let (console, viewer, _m) = paper_console().await;
    let mut spec = paper_spec(&console, &viewer).await;
    spec["modules"][0]["size"] = json!("J999");
    let a = console
        .post_as("/api/builder/check", &viewer, spec.clone())
        .await;
    assert_eq!(a.status, 200);
    let v = a.json();
    assert_eq!(v["valid"], false);
    assert!(v["errors"][0].as_str().unwrap().contains("J999"), "{v}");
    for path in ["/api/builder/urdf", "/api/builder/export"] {
        let a = console.post_as(path, &viewer, spec.clone()).await;
        assert_eq!(
            (a.status, a.code()),
            (422, "invalid_assembly".into()),
            "{path}: {}",
            a.body
        );
    }
    let a = console
        .post_as(
            "/api/builder/check",
            &viewer,
            json!({"name": "x", "mods": []}),
        )
        .await;
    let a = a.expect_error(400, "bad_request");
    assert!(a.body.contains("modules"), "{}", a.body);

    let good = paper_spec(&console, &viewer).await;
    let a = console
        .post_as(
            "/api/builder/fk",
            &viewer,
            json!({"assembly": good, "joints": [0.0]}),
        )
        .await;
    assert_eq!(a.status, 400);
    assert!(a.body.contains("6 joints"), "{}", a.body);
    let a = console
        .http("POST", "/api/builder/check", None, Some(good))
        .await;
    assert_eq!(a.status, 401);
    console.stop().await;
}
