//! Inverse kinematics held to the paper's test: solve, substitute back into FK, on many poses.

use std::f64::consts::{FRAC_PI_2, PI};

use kinematics::{AnalyticSolutions, Assembly, IkOptions, Solver, Task, Unreachable};
use nalgebra::UnitQuaternion;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_q(arm: &Assembly, rng: &mut ChaCha8Rng) -> Vec<f64> {
    arm.joints()
        .iter()
        .map(|j| rng.random_range(j.lower..j.upper))
        .collect()
}

/// The generating configuration `q` is among `solutions`, each solution's
/// FK is `target`, and they come nearest `seed` first.
fn assert_solves(
    arm: &Assembly,
    solutions: &[kinematics::IkSolution],
    q: &[f64],
    target: &nalgebra::Isometry3<f64>,
    seed: &[f64],
) {
    assert!(solutions.iter().any(|s| s.q.iter().zip(q).all(|(a, b)| {
        let d = (a - b).rem_euclid(2.0 * PI);
        d.min(2.0 * PI - d) < 1e-6
    })));
    let mut last = -1.0;
    for s in solutions {
        let x = arm.fk(&s.q);
        assert!((x.translation.vector - target.translation.vector).norm() < 1e-9);
        assert!(x.rotation.angle_to(&target.rotation) < 1e-6);
        let d: f64 = s.q.iter().zip(seed).map(|(a, b)| (a - b) * (a - b)).sum();
        assert!(d >= last);
        last = d;
    }
}

#[test]
fn paper_arm_returns_every_solution_verified_and_ordered() {
    let arm = Assembly::builtin("paper-6dof").unwrap();
    assert_eq!(arm.ik_solver(), Solver::Analytic);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut eight = 0;
    for _ in 0..2000 {
        let q = random_q(&arm, &mut rng);
        let target = arm.fk(&q);
        let seed = vec![0.0; 6];
        let res = arm.ik(&target, &seed);
        assert_eq!(res.solver, Solver::Analytic);
        assert!(res.unreachable.is_none(), "{q:?}: {:?}", res.unreachable);
        assert!(!res.solutions.is_empty() && res.solutions.len() <= 8);
        if res.solutions.len() == 8 {
            eight += 1;
        }
        assert_solves(&arm, &res.solutions, &q, &target, &seed);
        for s in &res.solutions {
            assert!(s.q.iter().all(|v| v.is_finite()));
            assert!(s.within_limits);
        }
    }
    assert!(eight > 1000, "only {eight} poses gave 8 solutions");
}

#[test]
fn singular_poses_give_defined_continuous_choices() {
    let arm = Assembly::builtin("paper-6dof").unwrap();
    // θ5 = 0: only θ4 + θ6 is defined; the seed's θ4 is kept.
    let q = [0.3, -0.9, 1.2, 0.7, 0.0, -0.4];
    let seed = [0.0, -0.8, 1.0, 0.5, 0.2, 0.0];
    let res = arm.ik(&arm.fk(&q), &seed);
    assert!(!res.solutions.is_empty());
    for s in &res.solutions {
        assert!(s.q.iter().all(|v| v.is_finite()));
        assert!(s.position_error < 1e-9 && s.orientation_error < 1e-6);
    }
    assert!(
        (res.solutions[0].q[3] - 0.5).abs() < 1e-9,
        "{:?}",
        res.solutions[0].q
    );
    // Wrist centre on the base axis (arm straight up): the seed's θ1 is kept.
    let up = [0.0, -FRAC_PI_2, FRAC_PI_2, 0.0, 0.6, 0.0];
    let seed = [0.25, -1.5, 1.5, 0.0, 0.5, 0.0];
    let res = arm.ik(&arm.fk(&up), &seed);
    assert!(!res.solutions.is_empty());
    assert!(
        (res.solutions[0].q[0] - 0.25).abs() < 1e-9,
        "{:?}",
        res.solutions[0].q
    );
    for s in &res.solutions {
        assert!(s.q.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn out_of_reach_says_by_how_much() {
    let arm = Assembly::builtin("paper-6dof").unwrap();
    let target = nalgebra::Isometry3::translation(0.0, 0.0, 1.2);
    let res = arm.ik(&target, &[0.0; 6]);
    assert!(res.solutions.is_empty());
    match res.unreachable {
        Some(Unreachable::OutOfReach { by }) => assert!((by - 0.25).abs() < 1e-6, "{by}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn reduced_arms_solve_their_task_and_say_the_rest() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for (name, task) in [
        ("ref-4dof", Task::PositionPitch),
        ("ref-5dof", Task::PositionPitchRoll),
    ] {
        let arm = Assembly::builtin(name).unwrap();
        assert_eq!(arm.ik_solver(), Solver::Analytic);
        for _ in 0..500 {
            let q = random_q(&arm, &mut rng);
            let target = arm.fk(&q);
            let res = arm.ik(&target, &vec![0.0; arm.dof()]);
            assert_eq!(res.task, task);
            assert!(
                res.unreachable.is_none(),
                "{name} {q:?} {:?}",
                res.unreachable
            );
            assert!((1..=4).contains(&res.solutions.len()));
            for s in &res.solutions {
                assert!(s.position_error < 1e-9 && s.orientation_error < 1e-6);
            }
            // Tilt the target about its own tool axis' normal in a way the
            // arm cannot follow: a yaw out of the arm's plane.
            let twisted = target
                * nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), 0.3);
            let res = arm.ik(&twisted, &vec![0.0; arm.dof()]);
            if name == "ref-4dof" {
                match &res.unreachable {
                    Some(Unreachable::Orientation { error, nearest, .. }) => {
                        assert!(*error > 1e-3);
                        assert!(nearest.iter().all(|s| s.position_error < 1e-9));
                    }
                    other => panic!("{other:?}"),
                }
                assert!(res.solutions.is_empty());
            }
        }
    }
}

#[test]
fn numeric_solver_runs_where_no_planes_apply() {
    let arm = Assembly::builtin("ref-7dof").unwrap();
    assert_eq!(arm.ik_solver(), Solver::Numeric);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let seed = vec![0.0; 7];
    let mut ok = 0;
    for _ in 0..300 {
        let q = random_q(&arm, &mut rng);
        let res = arm.ik(&arm.fk(&q), &seed);
        assert_eq!(res.solver, Solver::Numeric);
        if let Some(s) = res.solutions.first() {
            ok += 1;
            assert!(s.position_error <= 1e-6 && s.orientation_error <= 1e-6);
            assert!(s.within_limits);
            assert!(res.iterations > 0);
        }
    }
    assert!(ok >= 299, "{ok}/300");
}

#[test]
fn numeric_solver_agrees_with_analytic_on_the_paper_arm() {
    let arm = Assembly::builtin("paper-6dof").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let opts = IkOptions::default();
    for _ in 0..200 {
        let q = random_q(&arm, &mut rng);
        let target = arm.fk(&q);
        let res = arm.ik_numeric(&target, &[0.0; 6], &opts);
        let s = res.solutions.first().expect("numeric solution");
        let x = arm.fk(&s.q);
        assert!((x.translation.vector - target.translation.vector).norm() <= 1e-6);
    }
}

/// Link modules that together shift the chain 60 mm along local x:
/// Ry(90°)·Tz(60)·Ry(−90°), each Ry built from Rz and Rx turns.
const ALONG_X_60: &str = "[[module]]\nlink = \"tube\"\ntheta_deg = 90.0\nbeta_deg = -90.0\n\n[[module]]\nlink = \"tube\"\ntheta_deg = -90.0\nh_mm = 60.0\n\n[[module]]\nlink = \"tube\"\ntheta_deg = 90.0\nbeta_deg = 90.0\n\n[[module]]\nlink = \"tube\"\ntheta_deg = -90.0\n\n";

/// Link modules that shift the chain 40 mm along local y: Rx(−90°)·Tz(40)·Rx(90°).
const ALONG_Y_40: &str = "[[module]]\nlink = \"tube\"\nbeta_deg = -90.0\nh_mm = 40.0\n\n[[module]]\nlink = \"tube\"\nbeta_deg = 90.0\n\n";

#[test]
fn the_solver_follows_the_structure_not_the_name() {
    // paper-6dof under another name, with other lengths and a lateral
    // shoulder offset, is still solved in closed form.
    let text = include_str!("../data/assemblies/paper-6dof.toml")
        .replace("name = \"paper-6dof\"", "name = \"my-arm\"")
        .replace("l_mm = 420.0", "l_mm = 500.0")
        .replace("h_mm = 310.0", "h_mm = 280.0")
        .replace(
            "[[module]]\njoint = \"swing\"\nname = \"j3\"",
            &format!("{}[[module]]\njoint = \"swing\"\nname = \"j3\"", ALONG_X_60),
        );
    let arm =
        Assembly::from_toml_str(&text, "my-arm.toml", &kinematics::Catalog::builtin()).unwrap();
    assert_eq!(arm.name(), "my-arm");
    assert_eq!(arm.ik_solver(), Solver::Analytic);
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for _ in 0..300 {
        let q = random_q(&arm, &mut rng);
        let target = arm.fk(&q);
        let res = arm.ik(&target, &[0.0; 6]);
        assert!(res.unreachable.is_none(), "{q:?}");
        for s in &res.solutions {
            let x = arm.fk(&s.q);
            assert!((x.translation.vector - target.translation.vector).norm() < 1e-9);
        }
    }
    // Without a spherical wrist the closed form does not apply and the
    // numerical solver takes over.
    let offset = include_str!("../data/assemblies/paper-6dof.toml").replace(
        "[[module]]\njoint = \"swing\"\nname = \"j5\"",
        &format!("{}[[module]]\njoint = \"swing\"\nname = \"j5\"", ALONG_Y_40),
    );
    let arm =
        Assembly::from_toml_str(&offset, "offset.toml", &kinematics::Catalog::builtin()).unwrap();
    assert_eq!(arm.ik_solver(), Solver::Numeric);
}

#[test]
fn arms_with_skewed_axes_are_solved_in_closed_form_too() {
    // paper-6dof tilted on its base (30° about its axis, 20° over) and
    // with its forearm twisted 25° before j4: no joint axis is a
    // coordinate axis, so every turn of the closed form takes the general
    // path, and every solution must still check against a plain FK.
    let text = include_str!("../data/assemblies/paper-6dof.toml")
        .replace(
            "payload_kg = 1.0\n",
            "payload_kg = 1.0\n\n[[module]]\nlink = \"tube\"\ntheta_deg = 30.0\nbeta_deg = 20.0\n",
        )
        .replace(
            "[[module]]\njoint = \"rotary\"\nname = \"j4\"",
            "[[module]]\nlink = \"tube\"\ntheta_deg = 25.0\n\n[[module]]\njoint = \"rotary\"\nname = \"j4\"",
        );
    let arm =
        Assembly::from_toml_str(&text, "skewed.toml", &kinematics::Catalog::builtin()).unwrap();
    assert_eq!(arm.ik_solver(), Solver::Analytic);
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let mut eight = 0;
    for _ in 0..500 {
        let q = random_q(&arm, &mut rng);
        let target = arm.fk(&q);
        let seed = random_q(&arm, &mut rng);
        let res = arm.ik(&target, &seed);
        assert_eq!(res.solver, Solver::Analytic);
        assert!(res.unreachable.is_none(), "{q:?}: {:?}", res.unreachable);
        eight += usize::from(res.solutions.len() == 8);
        assert_solves(&arm, &res.solutions, &q, &target, &seed);
    }
    assert!(eight > 250, "only {eight} poses gave 8 solutions");
}

proptest::proptest! {
    #[test]
    fn every_analytic_solution_round_trips_through_fk(
        t in proptest::array::uniform6(-PI..PI),
        s in proptest::array::uniform6(-PI..PI),
    ) {
        let arm = Assembly::builtin("paper-6dof").unwrap();
        let target = arm.fk(&t);
        let res = arm.ik(&target, &s);
        proptest::prop_assert!(res.unreachable.is_none());
        for sol in &res.solutions {
            proptest::prop_assert!(sol.q.iter().all(|v| v.is_finite()));
            let x = arm.fk(&sol.q);
            proptest::prop_assert!((x.translation.vector - target.translation.vector).norm() < 1e-9);
            proptest::prop_assert!(sol.orientation_error < 1e-9);
        }
    }
}

#[test]
fn the_allocation_free_entry_point_gives_the_vec_api_answer() {
    let opts = IkOptions::default();
    // One buffer for every call: nothing of an earlier answer may leak.
    let mut out = AnalyticSolutions::new();
    let mut rng = ChaCha8Rng::seed_from_u64(29);
    for name in ["paper-6dof", "ref-4dof", "ref-5dof"] {
        let arm = Assembly::builtin(name).unwrap();
        for k in 0..400 {
            let q = random_q(&arm, &mut rng);
            let mut target = arm.fk(&q);
            match k % 4 {
                // Out of reach.
                1 => target.translation.vector *= 10.0,
                // An orientation a reduced arm cannot take.
                2 => target.rotation *= UnitQuaternion::from_euler_angles(0.3, -0.2, 0.4),
                _ => {}
            }
            let seed = random_q(&arm, &mut rng);
            let res = arm.ik_analytic(&target, &seed, &opts).unwrap();
            assert!(arm.ik_analytic_into(&target, &seed, &opts, &mut out));
            assert_eq!(out.task(), res.task);
            assert_eq!(out.to_result(), res);
            let fixed: Vec<_> = out.solutions().iter().map(|s| s.to_solution()).collect();
            assert_eq!(fixed, res.solutions, "{name} {q:?}");
            match &res.unreachable {
                Some(Unreachable::OutOfReach { by }) => {
                    assert_eq!(out.out_of_reach_by(), Some(*by));
                    assert!(out.solutions().is_empty() && out.nearest().is_empty());
                }
                Some(Unreachable::Orientation { nearest, .. }) => {
                    let fixed: Vec<_> = out.nearest().iter().map(|s| s.to_solution()).collect();
                    assert_eq!(&fixed, nearest);
                }
                Some(other) => panic!("analytic IK gave {other:?}"),
                None => assert!(out.nearest().is_empty() && out.out_of_reach_by().is_none()),
            }
            assert_eq!(out.residual(), res.residual);
            // The errors the check reports are those of a plain world-frame FK.
            for s in out.solutions().iter().chain(out.nearest()) {
                assert_eq!(s.joints().len(), arm.dof());
                assert!(s.q[arm.dof()..].iter().all(|&v| v == 0.0));
                let x = arm.fk(s.joints());
                let pe = (x.translation.vector - target.translation.vector).norm();
                let re = (target.rotation * x.rotation.inverse()).angle();
                assert!((s.position_error - pe).abs() < 1e-12, "{pe} {s:?}");
                assert!((s.orientation_error - re).abs() < 1e-9, "{re} {s:?}");
            }
        }
    }
    // No decomposition: false and an empty answer.
    let seven = Assembly::builtin("ref-7dof").unwrap();
    let target = seven.fk(&[0.1; 7]);
    assert!(!seven.ik_analytic_into(&target, &[0.0; 7], &opts, &mut out));
    assert!(out.solutions().is_empty());
}
