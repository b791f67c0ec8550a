//! Telemetry and the assembly as the HMI link describes them, built from a cycle snapshot.

use kinematics::{rpy_from_rotation, Assembly, JointKind};
use nalgebra::Rotation3;
use proto::canopen::Statusword;
use proto::hmi::{
    AssemblyInfo, BusTelemetry, ForceTelemetry, JointInfo, JointTelemetry, OperatorState, TcpPose,
    Telemetry,
};
use proto::modbus::MAX_JOINTS;

use crate::controller::Snapshot;
use crate::supervisor::{emcy_name, fault_code_name};

/// The assembly as `welcome` and `get_assembly` carry it.
pub fn assembly_info(a: &Assembly) -> AssemblyInfo {
    AssemblyInfo {
        name: a.name().to_owned(),
        dof: a.dof(),
        joints: a
            .joints()
            .iter()
            .map(|j| JointInfo {
                name: j.name.clone(),
                kind: match j.kind {
                    JointKind::Rotary => "rotary",
                    JointKind::Swing => "swing",
                    JointKind::Prismatic => "prismatic",
                }
                .into(),
                size: j.size.clone(),
                lower: j.lower,
                upper: j.upper,
                max_speed: j.max_speed,
                rated_torque: j.rated_torque,
                peak_torque: j.peak_torque,
            })
            .collect(),
    }
}

/// The flange pose at joint positions `q` (one per joint).
pub fn pose(a: &Assembly, q: &[f64]) -> TcpPose {
    let (r, p) = a.fk_parts(q);
    TcpPose {
        position: [p.x, p.y, p.z],
        rpy: rpy_from_rotation(&Rotation3::from_matrix_unchecked(r)),
    }
}

/// Active faults as `code: message` lines.
pub fn faults(s: &Snapshot, dof: usize) -> Vec<String> {
    let mut out = Vec::new();
    if s.estop_latched {
        out.push("emergency_stop: latched; send estop_release, then reset".into());
    }
    if let Some(c) = s.fault {
        out.push(format!("supervisor: {c}"));
    }
    if let Some(fb) = &s.feedback {
        if fb.fault == proto::modbus::FaultCode::EmergencyStop as u16
            && s.state == OperatorState::ProtectiveStop
        {
            out.push(format!(
                "quick_stop: motion-ctrl holds the drives in quick stop for the protective stop (its fault code {}); send reset",
                fb.fault
            ));
        } else if fb.fault != 0 {
            out.push(format!(
                "{}: motion-ctrl fault code {}",
                fault_code_name(fb.fault),
                fb.fault
            ));
        }
        for (j, jf) in fb.joints.iter().take(dof).enumerate() {
            if jf.drive_error != 0 {
                out.push(format!(
                    "0x{:04X}: joint {} drive: {}",
                    jf.drive_error,
                    j + 1,
                    emcy_name(jf.drive_error)
                ));
            }
        }
    }
    out
}

/// One telemetry message from a snapshot; `tau_ext` is the collision
/// detector's filtered external torque estimate.
pub fn telemetry(seq: u64, s: &Snapshot, a: &Assembly) -> Telemetry {
    let n = a.dof().min(MAX_JOINTS);
    let q = &s.measured.q[..n];
    let joints = (0..n)
        .map(|j| JointTelemetry {
            q: s.measured.q[j],
            dq: s.measured.dq[j],
            tau: s.measured.tau[j],
            tau_ext: if s.feedback.is_some() {
                s.tau_ext[j]
            } else {
                0.0
            },
            drive: if s.feedback.is_some() {
                Statusword(s.measured.drive_status[j]).state().name().into()
            } else {
                "unknown".into()
            },
        })
        .collect();
    Telemetry {
        seq,
        time: s.time,
        state: s.state,
        joints,
        tcp: pose(a, q),
        faults: faults(s, n),
        bus: s.feedback.map(|fb| BusTelemetry {
            status: fb.status.0,
            fault: fb.fault,
            cycle: fb.cycle,
            joints_found: fb.joints_found,
            load: f64::from(fb.bus_load) / 1000.0,
            master_cycles: s.cycles,
            master_misses: s.misses,
        }),
        program: s.program.map(|p| p.to_wire()),
        force: Some(ForceTelemetry {
            mode: s.force.mode,
            wrench: if s.feedback.is_some() {
                s.force.wrench
            } else {
                [0.0; 6]
            },
            setpoint_n: s.force.setpoint_n,
        }),
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::controller::{Controller, LinkInput};
    use crate::planner::Planner;
    use proto::canopen::{emcy_code, Cia402State};
    use proto::hmi::OperatorState;
    use proto::modbus::{to_micro, Feedback, StatusWord};

    #[test]
    fn telemetry_carries_pose_drive_names_and_faults() {
        let a = Assembly::builtin("paper-6dof").unwrap();
        let mut c = Controller::new(
            std::sync::Arc::new(a.clone()),
            Planner::new(&a),
            crate::collision::thresholds(&a, 15.0),
        );
        let q = [
            0.0,
            -std::f64::consts::FRAC_PI_2,
            std::f64::consts::FRAC_PI_2,
            0.0,
            0.0,
            0.0,
        ];
        let mut fb = Feedback {
            status: StatusWord(StatusWord::BUS_OK),
            joints_found: 6,
            bus_load: 650,
            ..Default::default()
        };
        for j in 0..6 {
            fb.joints[j].position = to_micro(q[j]);
            fb.joints[j].drive_status = Cia402State::SwitchOnDisabled.status_bits();
        }
        fb.joints[1].drive_error = emcy_code::ENCODER;
        c.update(LinkInput::Feedback(&fb), 0.002);
        let t = telemetry(3, &c.snapshot(), &a);
        assert_eq!(t.seq, 3);
        assert_eq!(t.state, OperatorState::Fault);
        assert_eq!(t.joints.len(), 6);
        assert_eq!(t.joints[0].drive, "switch_on_disabled");
        let expect = a.fk(&q);
        assert!((t.tcp.position[2] - expect.translation.z).abs() < 1e-5);
        assert!(t
            .faults
            .iter()
            .any(|f| f.contains("0x7305") && f.contains("encoder")));
        assert_eq!(t.bus.unwrap().load, 0.65);
        // The straight-up arm (KINEMATICS.md §2) reaches 950 mm.
        assert!((t.tcp.position[2] - 0.95).abs() < 1e-3, "{:?}", t.tcp);
    }

    #[test]
    fn the_assembly_info_lists_every_joint() {
        let a = Assembly::builtin("paper-6dof").unwrap();
        let info = assembly_info(&a);
        assert_eq!(info.dof, 6);
        assert_eq!(info.joints.len(), 6);
        assert_eq!(info.joints[0].kind, "rotary");
        assert_eq!(info.joints[1].kind, "swing");
    }
}
