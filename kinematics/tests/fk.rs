//! Forward kinematics against the paper: Table 1 and the product form of KINEMATICS.md §2.

use kinematics::{rotation_from_rpy, rpy_from_rotation, Assembly};
use nalgebra::{Rotation3, Vector3};
use proptest::prelude::*;

/// The paper's product form for the 6-DOF arm (KINEMATICS.md §2).
fn product_form(t: &[f64]) -> (Rotation3<f64>, Vector3<f64>) {
    let (a2, d4, d6) = (0.42, 0.31, 0.22);
    let rz = |a: f64| Rotation3::from_axis_angle(&Vector3::z_axis(), a);
    let ry = |a: f64| Rotation3::from_axis_angle(&Vector3::y_axis(), a);
    let r = rz(t[0]) * ry(t[1] + t[2]) * rz(t[3]) * ry(t[4]) * rz(t[5]);
    let p = rz(t[0])
        * (ry(t[1]) * Vector3::x() * a2
            + ry(t[1] + t[2]) * (Vector3::z() * d4 + rz(t[3]) * ry(t[4]) * Vector3::z() * d6));
    (r, p)
}

#[test]
fn paper_table_1() {
    let arm = Assembly::builtin("paper-6dof").unwrap();
    let rows: [([f64; 6], [f64; 6]); 4] = [
        ([0., -180., 90., 0., 0., 0.], [-950., 0., 0., 0., -90., 0.]),
        ([0., -90., 90., 0., 0., 0.], [0., 0., 950., 0., 0., 0.]),
        (
            [180., -90., 0., 0., 0., 0.],
            [530., 0., 420., 0., -90., -180.],
        ),
        ([-90., 0., 0., 0., 90., 0.], [0., -640., 310., 0., 90., 90.]),
    ];
    for (k, (theta, pose)) in rows.iter().enumerate() {
        let q: Vec<f64> = theta.iter().map(|d| d.to_radians()).collect();
        let x = arm.fk(&q);
        let p = x.translation.vector * 1000.0;
        for i in 0..3 {
            assert!(
                (p[i] - pose[i]).abs() < 1e-9,
                "row {}: position {p:?}",
                k + 1
            );
        }
        let want = rotation_from_rpy([
            pose[3].to_radians(),
            pose[4].to_radians(),
            pose[5].to_radians(),
        ]);
        let got = x.rotation.to_rotation_matrix();
        assert!(
            (got.matrix() - want.matrix()).norm() < 1e-9,
            "row {}: rotation",
            k + 1
        );
        // The printed angles come back too (γ = ±180° are one orientation).
        let rpy = rpy_from_rotation(&got);
        let back = rotation_from_rpy(rpy);
        assert!((back.matrix() - want.matrix()).norm() < 1e-9);
    }
}

proptest! {
    #[test]
    fn compiled_and_unified_fk_equal_the_product_form(
        t in prop::array::uniform6(-std::f64::consts::PI..std::f64::consts::PI)
    ) {
        let arm = Assembly::builtin("paper-6dof").unwrap();
        let (r, p) = product_form(&t);
        let x = arm.fk(&t);
        prop_assert!((x.translation.vector - p).norm() < 1e-9);
        prop_assert!((x.rotation.to_rotation_matrix().matrix() - r.matrix()).norm() < 1e-9);
        let m = arm.fk_unified(&t);
        let mr = Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned());
        let mp: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
        prop_assert!((mp - p).norm() < 1e-9);
        prop_assert!((mr.matrix() - r.matrix()).norm() < 1e-9);
    }

    #[test]
    fn compiled_fk_equals_the_unified_product_on_every_assembly(seed in 0u64..1000) {
        for name in Assembly::builtin_names() {
            let arm = Assembly::builtin(name).unwrap();
            let q: Vec<f64> = (0..arm.dof()).map(|i| ((seed as f64) * 0.37 + i as f64 * 1.3).sin() * 3.0).collect();
            let x = arm.fk(&q).to_homogeneous();
            prop_assert!((x - arm.fk_unified(&q)).norm() < 1e-9, "{}", name);
        }
    }
}

#[test]
fn reference_arms_stand_where_the_table_says() {
    let reach = |name: &str, q: &[f64]| Assembly::builtin(name).unwrap().fk(q).translation.vector;
    assert!((reach("ref-7dof", &[0.0; 7]) - Vector3::new(0.0, 0.0, 1.306)).norm() < 1e-12);
    assert!((reach("ref-4dof", &[0.0; 4]) - Vector3::new(0.42, 0.0, 0.53)).norm() < 1e-12);
    assert!((reach("ref-5dof", &[0.0; 5]) - Vector3::new(0.42, 0.0, 0.53)).norm() < 1e-12);
}

/// An arm the builtin ones do not cover: prismatic joints, connectors at
/// angles that are not multiples of 90° (so the compiled chain takes its
/// general rotation path, not a signed permutation) and a skewed flange.
const ODD_ARM: &str = r#"
name = "odd"
[[module]]
joint = "rotary"
name = "a"
size = "J110"
lower = -180
upper = 180
h_mm = 40
[[module]]
link = "tube"
theta_deg = 30
beta_deg = 20
h_mm = 100
l_mm = 15
[[module]]
joint = "prismatic"
name = "b"
size = "J90"
lower = 0
upper = 300
h_mm = 50
[[module]]
joint = "swing"
name = "c"
size = "J90"
reversed = true
l_mm = 200
lower = -170
upper = 170
[[module]]
link = "perpendicular"
theta_deg = -90
beta_deg = 90
[[module]]
joint = "prismatic"
name = "d"
size = "J70"
lower = -50
upper = 50
[[module]]
joint = "rotary"
name = "e"
size = "J70"
lower = -180
upper = 180
h_mm = 80
[[module]]
link = "flange"
theta_deg = 17
beta_deg = -35
h_mm = 12
"#;

proptest! {
    #[test]
    fn compiled_fk_equals_the_unified_product_with_prismatic_and_skewed_modules(
        q in prop::array::uniform5(-1.0f64..1.0)
    ) {
        let arm = Assembly::from_toml_str(ODD_ARM, "odd.toml", &kinematics::Catalog::builtin()).unwrap();
        // Prismatic strokes in metres inside their limits, angles in rad.
        let q = [q[0] * 3.0, 0.15 + q[1] * 0.15, q[2] * 2.9, q[3] * 0.05, q[4] * 3.0];
        let x = arm.fk(&q).to_homogeneous();
        let u = arm.fk_unified(&q);
        prop_assert!((x - u).norm() < 1e-9, "{x} {u}");
        let (r, p) = arm.fk_parts(&q);
        prop_assert!((r - u.fixed_view::<3, 3>(0, 0)).norm() < 1e-9);
        prop_assert!((p - u.fixed_view::<3, 1>(0, 3)).norm() < 1e-9);
    }
}
