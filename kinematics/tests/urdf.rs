//! URDF export read back by urdf-rs (a parser this project did not write): same FK as ours.

use kinematics::Assembly;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// FK from the parsed URDF alone: chain each joint's origin and axis motion.
fn urdf_fk(robot: &urdf_rs::Robot, q: &[f64]) -> Isometry3<f64> {
    let mut x = Isometry3::identity();
    let mut link = "base_link".to_string();
    let mut k = 0;
    while let Some(j) = robot.joints.iter().find(|j| j.parent.link == link) {
        let o = &j.origin;
        let rot = UnitQuaternion::from_euler_angles(o.rpy[0], o.rpy[1], o.rpy[2]);
        x *= Isometry3::from_parts(Translation3::new(o.xyz[0], o.xyz[1], o.xyz[2]), rot);
        let axis = Vector3::new(j.axis.xyz[0], j.axis.xyz[1], j.axis.xyz[2]);
        match j.joint_type {
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                x *= UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), q[k]);
                k += 1;
            }
            urdf_rs::JointType::Prismatic => {
                x *= Translation3::from(axis * q[k]);
                k += 1;
            }
            _ => {}
        }
        link = j.child.link.clone();
    }
    assert_eq!(k, q.len(), "every joint is in the chain");
    x
}

#[test]
fn urdf_parses_back_with_the_same_kinematics() {
    for name in Assembly::builtin_names() {
        let arm = Assembly::builtin(name).unwrap();
        let text = arm.urdf();
        let robot =
            urdf_rs::read_from_string(&text).unwrap_or_else(|e| panic!("{name}: {e}\n{text}"));
        assert_eq!(robot.name, name);
        for (joint, spec) in robot
            .joints
            .iter()
            .filter(|j| j.joint_type != urdf_rs::JointType::Fixed)
            .zip(arm.joints())
        {
            assert_eq!(joint.name, spec.name);
            assert!((joint.limit.lower - spec.lower).abs() < 1e-12);
            assert!((joint.limit.upper - spec.upper).abs() < 1e-12);
        }
        let total: f64 = robot.links.iter().map(|l| l.inertial.mass.value).sum();
        assert!(
            total > 5.0,
            "{name}: inertials carry the arm's mass ({total} kg)"
        );
        for k in 0..50 {
            let q: Vec<f64> = (0..arm.dof())
                .map(|i| ((k * 5 + i * 3) as f64 * 0.77).sin() * 2.8)
                .collect();
            let ours = arm.fk(&q);
            let theirs = urdf_fk(&robot, &q);
            assert!(
                (ours.translation.vector - theirs.translation.vector).norm() < 1e-9,
                "{name}"
            );
            assert!(ours.rotation.angle_to(&theirs.rotation) < 1e-7, "{name}");
        }
    }
}
