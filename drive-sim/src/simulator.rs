//! The whole simulated field level: one drive per joint, the plant, the environment and injected faults, advanced in lock step.
//!
//! Pure like its parts: frames in, frames out, one fixed step at a time. The
//! service wraps it in a bus task and a real-time step loop.

use kinematics::{rpy_from_rotation, Assembly, Payload};
use nalgebra::Vector3;
use proto::canopen::CanFrame;
use proto::hmi::TcpPose;
use proto::sim::{
    FaultRequest, ForceRequest, ObstacleRequest, PayloadRequest, PlantJoint, PlantState,
};

use crate::drive::{Actuation, Drive, DriveSpec, Micros};
use crate::environment::Environment;
use crate::injection::{condition_of, FaultInjector};
use crate::plant::Plant;

/// The drives, the arm and its world.
#[derive(Debug, Clone)]
pub struct Simulator {
    /// The arm's physics.
    plant: Plant,
    /// One drive per joint, node = index + 1.
    drives: Vec<Drive>,
    /// Forces and obstacles.
    environment: Environment,
    /// Injected faults.
    injector: FaultInjector,
    /// Simulated time, µs.
    now: Micros,
    /// Fixed step, µs.
    step_us: Micros,
    /// Drive commands of the step, kept to avoid allocating per step.
    commands: Vec<Actuation>,
    /// External joint torques of the step, kept to avoid allocating per step.
    tau_ext: Vec<f64>,
    /// Frames received from the bus.
    frames_in: u64,
    /// Plant steps run.
    steps: u64,
}

impl Simulator {
    /// Drives for every joint of `assembly` on a plant stepped every `step_us`.
    pub fn new(assembly: Assembly, seed: u64, step_us: Micros, rpdo_timeout_us: Micros) -> Self {
        let plant = Plant::new(assembly, step_us as f64 * 1e-6, seed);
        let drives = plant
            .assembly()
            .joints()
            .iter()
            .enumerate()
            .map(|(i, j)| {
                Drive::new(DriveSpec::from_joint(
                    i,
                    j,
                    plant.inertia_seen(i),
                    rpdo_timeout_us,
                ))
            })
            .collect::<Vec<_>>();
        let n = drives.len();
        Simulator {
            plant,
            drives,
            environment: Environment::new(),
            injector: FaultInjector::new(seed),
            now: 0,
            step_us,
            commands: vec![Actuation::default(); n],
            tau_ext: vec![0.0; n],
            frames_in: 0,
            steps: 0,
        }
    }

    /// Boots every drive: each sends its boot-up.
    pub fn boot(&mut self, out: &mut Vec<CanFrame>) {
        for i in 0..self.drives.len() {
            let start = out.len();
            let sense = self.plant.sense(i);
            // The drive reads its encoder before it latches its target.
            self.drives[i].step(self.now, 0.0, sense, &mut Vec::new());
            self.drives[i].boot(self.now, out);
            self.injector
                .filter_outgoing(self.drives[i].node(), out, start);
        }
    }

    /// Feeds one frame from the bus to every drive as it stands after the
    /// last step; their answers go to `out`.
    pub fn on_frame(&mut self, frame: &CanFrame, out: &mut Vec<CanFrame>) {
        self.on_frame_at(frame, 0.0, out);
    }

    /// Feeds one frame that arrived `arrival_offset_s` seconds after the
    /// last step to every drive; their answers go to `out`. A drive samples
    /// a SYNC's positions at the instant its clock puts the SYNC at,
    /// carrying the plant along its velocity there.
    pub fn on_frame_at(
        &mut self,
        frame: &CanFrame,
        arrival_offset_s: f64,
        out: &mut Vec<CanFrame>,
    ) {
        self.frames_in += 1;
        let arrival_us = self.now as f64 + arrival_offset_s * 1e6;
        let plant = &self.plant;
        for (i, d) in self.drives.iter_mut().enumerate() {
            let node = d.node();
            if self.injector.drop_incoming(node) {
                continue;
            }
            let start = out.len();
            let sense_at = |offset: f64| plant.sense_at(i, offset);
            d.on_frame_at(frame, self.now, arrival_us, Some(&sense_at), out);
            self.injector.filter_outgoing(node, out, start);
        }
    }

    /// Advances one fixed step; frames the drives send on their own (heartbeats, EMCY) go to `out`.
    pub fn step(&mut self, out: &mut Vec<CanFrame>) {
        self.now += self.step_us;
        let dt = self.plant.step_size();
        for (i, d) in self.drives.iter_mut().enumerate() {
            let start = out.len();
            self.commands[i] = d.step(self.now, dt, self.plant.sense(i), out);
            self.injector.filter_outgoing(d.node(), out, start);
        }
        self.tau_ext.iter_mut().for_each(|t| *t = 0.0);
        let time = self.plant.time();
        self.environment.joint_torques(
            self.plant.assembly(),
            self.plant.q(),
            self.plant.dq(),
            time,
            &mut self.tau_ext,
        );
        self.plant.step(&self.commands, &self.tau_ext);
        self.steps += 1;
    }

    /// Simulated time, µs.
    pub fn now(&self) -> Micros {
        self.now
    }

    /// The drives.
    pub fn drives(&self) -> &[Drive] {
        &self.drives
    }

    /// The plant.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Frames received from the bus.
    pub fn frames_in(&self) -> u64 {
        self.frames_in
    }

    /// Plant steps run.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Frames the fault injector dropped and corrupted.
    pub fn injected(&self) -> (u64, u64) {
        (self.injector.dropped(), self.injector.corrupted())
    }

    /// Whether every drive has sent its boot-up.
    pub fn booted(&self) -> bool {
        self.drives.iter().all(Drive::booted)
    }

    /// Injects a fault; EMCY frames it causes go to `out`. Refused requests change nothing.
    pub fn inject(&mut self, request: FaultRequest, out: &mut Vec<CanFrame>) -> Result<(), String> {
        FaultInjector::validate(&request, self.drives.len())?;
        if let (Some(condition), Some(joint)) = (condition_of(request.kind), request.joint) {
            let j = usize::from(joint) - 1;
            match condition {
                crate::drive::Condition::PowerLoss => self.plant.set_powered(j, false),
                crate::drive::Condition::BrakeFailure => self.plant.set_brake_failed(j, true),
                _ => {}
            }
            let start = out.len();
            self.drives[j].set_condition(condition, true, self.now, out);
            self.injector.filter_outgoing(joint, out, start);
        }
        self.injector.add(request);
        Ok(())
    }

    /// Clears every injected fault; drives stay faulted until the master resets them.
    pub fn clear_faults(&mut self, out: &mut Vec<CanFrame>) {
        for f in self.injector.clear() {
            if let (Some(condition), Some(joint)) = (condition_of(f.kind), f.joint) {
                let j = usize::from(joint) - 1;
                self.plant.set_powered(j, true);
                self.plant.set_brake_failed(j, false);
                self.drives[j].set_condition(condition, false, self.now, out);
            }
        }
    }

    /// Applies an external wrench for its duration.
    pub fn add_force(&mut self, request: ForceRequest) -> Result<(), String> {
        self.environment.add_force(request, self.plant.time())
    }

    /// Places an obstacle; returns its id.
    pub fn add_obstacle(&mut self, request: ObstacleRequest) -> Result<u64, String> {
        self.environment.add_obstacle(request)
    }

    /// Removes an obstacle; false when there is none with that id.
    pub fn remove_obstacle(&mut self, id: u64) -> bool {
        self.environment.remove_obstacle(id)
    }

    /// Sets the payload at the flange.
    pub fn set_payload(&mut self, request: &PayloadRequest) -> Result<(), String> {
        if !(request.mass_kg.is_finite() && (0.0..=50.0).contains(&request.mass_kg)) {
            return Err(format!(
                "mass_kg {} is outside [0, 50]; give the payload's mass in kg",
                request.mass_kg
            ));
        }
        let com = Vector3::from(request.com);
        if !(request.com.iter().all(|c| c.is_finite()) && com.norm() <= 2.0) {
            return Err("com must be finite and within 2 m of the flange".into());
        }
        self.plant.set_payload(Payload {
            mass: request.mass_kg,
            com,
        });
        Ok(())
    }

    /// The true state of everything, for `GET /api/state`.
    pub fn state(&self) -> PlantState {
        let p = &self.plant;
        let joints = self
            .drives
            .iter()
            .enumerate()
            .map(|(i, d)| PlantJoint {
                node: d.node(),
                q: p.q()[i],
                dq: p.dq()[i],
                tau_sensor: p.tau_sensor()[i],
                brake_engaged: p.brake_engaged(i),
                drive_state: d.state().name().to_string(),
                nmt_state: d.nmt().name().to_string(),
                fault: d.trip().map(|t| t.name().to_string()),
            })
            .collect();
        let flange = p.flange();
        let payload = p.payload();
        PlantState {
            time: p.time(),
            joints,
            flange: TcpPose {
                position: flange.translation.vector.into(),
                rpy: rpy_from_rotation(&flange.rotation.to_rotation_matrix()),
            },
            forces: self.environment.forces(),
            obstacles: self.environment.obstacles().to_vec(),
            faults: self.injector.faults().to_vec(),
            payload: PayloadRequest {
                mass_kg: payload.mass,
                com: payload.com.into(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::canopen::{
        counts_to_rad, rad_to_counts, sync_frame, Cob, NmtCommand, NmtState, Rpdo1, Tpdo1,
    };

    /// Runs a minimal master against the simulator for `cycles` 2 ms bus cycles.
    fn master_cycles(sim: &mut Simulator, cycles: usize, cw: u16, targets: &[i32]) -> Vec<Tpdo1> {
        let mut tpdo = vec![Tpdo1::default(); targets.len()];
        let mut out = Vec::new();
        for c in 0..cycles {
            if c % 50 == 0 {
                sim.on_frame(&NmtState::Operational.heartbeat(127), &mut out);
            }
            for (i, t) in targets.iter().enumerate() {
                let f = Rpdo1 {
                    controlword: cw,
                    target_position: *t,
                }
                .frame(i as u8 + 1);
                sim.on_frame(&f, &mut out);
            }
            sim.on_frame(&sync_frame(), &mut out);
            for f in out.drain(..) {
                if let Cob::Tpdo1(n) = Cob::of(&f) {
                    tpdo[usize::from(n) - 1] = Tpdo1::decode(&f).unwrap();
                }
            }
            for _ in 0..4 {
                sim.step(&mut out);
            }
        }
        tpdo
    }

    #[test]
    fn enabled_drives_track_a_static_target_to_a_tenth_of_a_milliradian() {
        let mut sim = Simulator::new(Assembly::builtin("paper-6dof").unwrap(), 1, 500, 20_000);
        let mut out = Vec::new();
        sim.boot(&mut out);
        assert_eq!(out.len(), 6);
        sim.on_frame(&NmtCommand::Start.frame(0), &mut out);
        let start: Vec<i32> = sim.plant().q().iter().map(|q| rad_to_counts(*q)).collect();
        for cw in [0x06, 0x07, 0x0F] {
            master_cycles(&mut sim, 10, cw, &start);
        }
        assert!(sim
            .drives()
            .iter()
            .all(|d| d.state().name() == "operation_enabled"));
        let goal: Vec<i32> = start
            .iter()
            .enumerate()
            .map(|(i, c)| {
                c + rad_to_counts(0.05 * (i as f64 + 1.0) * if i % 2 == 0 { 1.0 } else { -1.0 })
            })
            .collect();
        // Move there as a master would: a ramp over 0.5 s, then hold 1.5 s.
        for k in 1..=250 {
            let step: Vec<i32> = start
                .iter()
                .zip(&goal)
                .map(|(a, b)| a + ((b - a) as f64 * k as f64 / 250.0) as i32)
                .collect();
            master_cycles(&mut sim, 1, 0x0F, &step);
        }
        let tpdo = master_cycles(&mut sim, 750, 0x0F, &goal);
        for i in 0..6 {
            let err = (sim.plant().q()[i] - counts_to_rad(goal[i])).abs();
            assert!(err < 1e-4, "joint {} is {err} rad off", i + 1);
            assert!(
                (tpdo[i].position_actual - goal[i]).abs() <= 8,
                "joint {}",
                i + 1
            );
            assert!(!sim.plant().brake_engaged(i));
        }
        assert!(sim.drives().iter().all(|d| d.trip().is_none()));
    }

    #[test]
    fn a_jump_in_target_moves_at_the_speed_limit_at_most() {
        let mut sim = Simulator::new(Assembly::builtin("paper-6dof").unwrap(), 3, 500, 20_000);
        let mut out = Vec::new();
        sim.boot(&mut out);
        sim.on_frame(&NmtCommand::Start.frame(0), &mut out);
        let start: Vec<i32> = sim.plant().q().iter().map(|q| rad_to_counts(*q)).collect();
        for cw in [0x06, 0x07, 0x0F] {
            master_cycles(&mut sim, 10, cw, &start);
        }
        let mut goal = start.clone();
        goal[0] += rad_to_counts(0.5);
        let vmax = sim.plant().assembly().joints()[0].max_speed;
        let mut fastest: f64 = 0.0;
        for _ in 0..400 {
            master_cycles(&mut sim, 1, 0x0F, &goal);
            fastest = fastest.max(sim.plant().dq()[0].abs());
        }
        assert!(fastest > 0.9 * vmax, "it did move: {fastest}");
        assert!(
            fastest < 1.05 * vmax,
            "{fastest} rad/s against a limit of {vmax}"
        );
        assert!((sim.plant().q()[0] - counts_to_rad(goal[0])).abs() < 1e-4);
        assert!(sim.drives()[0].trip().is_none());
    }
}
