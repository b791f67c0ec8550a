//! The arm as a physical plant: rigid-body dynamics, motor limits, friction, brakes, encoders and torque sensors, integrated at a fixed step.
//!
//! The dynamics (mass matrix, Coriolis, gravity, payload, reflected rotor
//! inertia) come from `kinematics::Assembly::rnea_into`; this module adds
//! what the joint modules do on top of the rigid chain and integrates the
//! result. It is pure and deterministic for a seed: no clock, no I/O, and
//! no allocation in [`Plant::step`].

// The small dense solve below reads as the textbook index formulas.
#![allow(clippy::needless_range_loop)]

use kinematics::{Assembly, Payload, GRAVITY, MAX_JOINTS};
use nalgebra::Isometry3;
use proto::canopen::rad_to_counts;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::drive::{Actuation, Sense, BRAKE_DELAY_US};

/// Motor encoder resolution, counts per motor turn (the velocity loop's sensor).
pub const MOTOR_ENCODER_COUNTS: f64 = 4096.0;
/// Velocity below which an engaged brake is taken to hold the joint, rad/s.
const STICK_SPEED: f64 = 1e-4;
/// M(q) is recomputed every this many steps: over 2 ms at 2 kHz the arm's
/// inertia changes far less than its uncertainty, while the bias forces
/// (gravity, Coriolis) are recomputed every step.
const MASS_REFRESH_STEPS: u32 = 4;
/// Width of the smooth Coulomb friction, rad/s.
const COULOMB_WIDTH: f64 = 0.02;

/// The power-off brake of one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Brake {
    /// What the drive (or the loss of power) asks for.
    commanded: bool,
    /// Whether the brake is mechanically closed now.
    engaged: bool,
    /// When the command last changed, s; the brake follows after its delay.
    changed_at: f64,
    /// Torque it holds when closed, N·m; zero when it has failed.
    holding: f64,
}

/// Per-joint figures of the drive train beyond the rigid chain.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Train {
    /// Motor torque limit at the output, N·m.
    peak: f64,
    /// Speed limit, rad/s; the motor's torque falls to zero at 1.5× it.
    max_speed: f64,
    /// Viscous friction, N·m·s/rad.
    viscous: f64,
    /// Coulomb friction, N·m.
    coulomb: f64,
    /// Torque sensor noise, N·m (σ).
    noise: f64,
    /// Torque sensor range, ±N·m.
    sensor_range: f64,
    /// Reflected rotor inertia, kg·m²; the torque sensor does not see it.
    armature: f64,
    /// Gear ratio, for the motor encoder.
    gear_ratio: f64,
    /// Brake holding torque when intact, N·m.
    holding: f64,
}

/// The arm: joint states and the physics that moves them.
#[derive(Debug, Clone)]
pub struct Plant {
    /// The chain whose dynamics are integrated.
    assembly: Assembly,
    /// Number of joints.
    n: usize,
    /// Integration step, s.
    dt: f64,
    /// Simulated time, s.
    time: f64,
    /// Joint positions, rad.
    q: [f64; MAX_JOINTS],
    /// Joint velocities, rad/s.
    dq: [f64; MAX_JOINTS],
    /// Torque sensor readings, N·m (noise included).
    tau_sensor: [f64; MAX_JOINTS],
    /// Motor torque actually applied at the last step, N·m.
    motor: [f64; MAX_JOINTS],
    /// Brakes.
    brakes: [Brake; MAX_JOINTS],
    /// Drive-train figures.
    train: [Train; MAX_JOINTS],
    /// Whether each joint's power stage has power.
    powered: [bool; MAX_JOINTS],
    /// Load at the flange.
    payload: Payload,
    /// Noise source, seeded so a run repeats exactly.
    rng: ChaCha8Rng,
    /// Joint-space mass matrix M(q), refreshed every few steps.
    mass: [[f64; MAX_JOINTS]; MAX_JOINTS],
    /// Steps since `mass` was computed; 0 means it must be.
    mass_age: u32,
}

impl Plant {
    /// The arm at rest at the zero position (clamped into the limits), brakes closed.
    pub fn new(assembly: Assembly, step_s: f64, seed: u64) -> Plant {
        let n = assembly.dof();
        let mut q = [0.0; MAX_JOINTS];
        let mut train = [Train {
            peak: 0.0,
            max_speed: 1.0,
            viscous: 0.0,
            coulomb: 0.0,
            noise: 0.0,
            sensor_range: 0.0,
            armature: 0.0,
            gear_ratio: 1.0,
            holding: 0.0,
        }; MAX_JOINTS];
        let mut brakes = [Brake {
            commanded: true,
            engaged: true,
            changed_at: 0.0,
            holding: 0.0,
        }; MAX_JOINTS];
        for (i, j) in assembly.joints().iter().enumerate() {
            q[i] = 0.0f64.clamp(j.lower, j.upper);
            train[i] = Train {
                peak: j.peak_torque,
                max_speed: j.max_speed,
                // A harmonic drive loses a few per cent of its rated torque to
                // friction: 2 % Coulomb, and 1 % per rad/s viscous.
                viscous: 0.01 * j.rated_torque,
                coulomb: 0.02 * j.rated_torque,
                noise: j.torque_noise,
                sensor_range: 2.0 * j.peak_torque,
                armature: j.armature,
                gear_ratio: j.gear_ratio,
                holding: j.brake_holding_torque,
            };
            brakes[i].holding = j.brake_holding_torque;
        }
        let payload = assembly.payload();
        let mut plant = Plant {
            assembly,
            n,
            dt: step_s,
            time: 0.0,
            q,
            dq: [0.0; MAX_JOINTS],
            tau_sensor: [0.0; MAX_JOINTS],
            motor: [0.0; MAX_JOINTS],
            brakes,
            train,
            powered: [true; MAX_JOINTS],
            payload,
            rng: ChaCha8Rng::seed_from_u64(seed),
            mass: [[0.0; MAX_JOINTS]; MAX_JOINTS],
            mass_age: 0,
        };
        // Start with the sensors reading the gravity load the brakes hold.
        let mut g = [0.0; MAX_JOINTS];
        plant
            .assembly
            .gravity_torques_into(&plant.q[..n], &plant.payload, &mut g[..n]);
        plant.tau_sensor[..n].copy_from_slice(&g[..n]);
        plant
    }

    /// The chain.
    pub fn assembly(&self) -> &Assembly {
        &self.assembly
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.n
    }

    /// Integration step, s.
    pub fn step_size(&self) -> f64 {
        self.dt
    }

    /// Simulated time, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Joint positions, rad.
    pub fn q(&self) -> &[f64] {
        &self.q[..self.n]
    }

    /// Joint velocities, rad/s.
    pub fn dq(&self) -> &[f64] {
        &self.dq[..self.n]
    }

    /// Torque sensor readings, N·m.
    pub fn tau_sensor(&self) -> &[f64] {
        &self.tau_sensor[..self.n]
    }

    /// Whether joint `j`'s brake is closed.
    pub fn brake_engaged(&self, j: usize) -> bool {
        self.brakes[j].engaged
    }

    /// Flange pose in the base frame.
    pub fn flange(&self) -> Isometry3<f64> {
        self.assembly.fk(self.q())
    }

    /// The load at the flange.
    pub fn payload(&self) -> Payload {
        self.payload
    }

    /// Changes the load at the flange.
    pub fn set_payload(&mut self, payload: Payload) {
        self.payload = payload;
        self.mass_age = 0;
    }

    /// Computes M(q) column by column (one RNEA each, gravity and velocity off).
    fn refresh_mass(&mut self) {
        let n = self.n;
        let zero = [0.0; MAX_JOINTS];
        let mut e = [0.0; MAX_JOINTS];
        let mut col = [0.0; MAX_JOINTS];
        for j in 0..n {
            e[j] = 1.0;
            self.assembly.rnea_into(
                &self.q[..n],
                &zero[..n],
                &e[..n],
                &self.payload,
                0.0,
                &mut col[..n],
            );
            e[j] = 0.0;
            for i in 0..n {
                self.mass[i][j] = col[i];
            }
        }
    }

    /// Cuts or restores joint `j`'s power; without it the brake closes.
    pub fn set_powered(&mut self, j: usize, powered: bool) {
        self.powered[j] = powered;
    }

    /// Breaks or repairs joint `j`'s brake.
    pub fn set_brake_failed(&mut self, j: usize, failed: bool) {
        self.brakes[j].holding = if failed { 0.0 } else { self.train[j].holding };
    }

    /// The joint-space inertia joint `j` sees at the current pose, kg·m²:
    /// what a drive's position loop is tuned for.
    pub fn inertia_seen(&self, j: usize) -> f64 {
        let mut col = [0.0; MAX_JOINTS];
        let zero = [0.0; MAX_JOINTS];
        let mut e = [0.0; MAX_JOINTS];
        e[j] = 1.0;
        let n = self.n;
        self.assembly.rnea_into(
            &self.q[..n],
            &zero[..n],
            &e[..n],
            &self.payload,
            0.0,
            &mut col[..n],
        );
        col[j]
    }

    /// What joint `j`'s sensors read now.
    pub fn sense(&self, j: usize) -> Sense {
        let t = &self.train[j];
        let motor_step = std::f64::consts::TAU / (MOTOR_ENCODER_COUNTS * t.gear_ratio);
        Sense {
            counts: rad_to_counts(self.q[j]),
            motor_position: (self.q[j] / motor_step).round() * motor_step,
            torque: self.tau_sensor[j],
            brake_engaged: self.brakes[j].engaged,
        }
    }

    /// What joint `j`'s sensors read `offset_s` seconds from the plant's
    /// current time (either way, within a few steps): the encoders at the
    /// position the joint's velocity carries it to, the rest as now.
    pub fn sense_at(&self, j: usize, offset_s: f64) -> Sense {
        let mut s = self.sense(j);
        let q = self.q[j] + self.dq[j] * offset_s;
        let t = &self.train[j];
        let motor_step = std::f64::consts::TAU / (MOTOR_ENCODER_COUNTS * t.gear_ratio);
        s.counts = rad_to_counts(q);
        s.motor_position = (q / motor_step).round() * motor_step;
        s
    }

    /// Advances one step under the drives' commands and external joint torques `tau_ext`.
    pub fn step(&mut self, commands: &[Actuation], tau_ext: &[f64]) {
        let n = self.n;
        let dt = self.dt;
        self.time += dt;
        let brake_delay = BRAKE_DELAY_US as f64 * 1e-6;
        for i in 0..n {
            let b = &mut self.brakes[i];
            let want = commands[i].brake || !self.powered[i];
            if want != b.commanded {
                b.commanded = want;
                b.changed_at = self.time;
            }
            if b.engaged != b.commanded && self.time - b.changed_at >= brake_delay - 1e-9 {
                b.engaged = b.commanded;
            }
        }

        // Rigid-body terms: bias (gravity, Coulomb and centrifugal) and M(q).
        let zero = [0.0; MAX_JOINTS];
        let mut bias = [0.0; MAX_JOINTS];
        self.assembly.rnea_into(
            &self.q[..n],
            &self.dq[..n],
            &zero[..n],
            &self.payload,
            GRAVITY,
            &mut bias[..n],
        );
        // Generalised forces from the drive train.
        let mut force = [0.0; MAX_JOINTS];
        let mut train_torque = [0.0; MAX_JOINTS];
        let mut brake_torque = [0.0; MAX_JOINTS];
        let mut locked = [false; MAX_JOINTS];
        for i in 0..n {
            let t = &self.train[i];
            let v = self.dq[i];
            let mut u = if self.powered[i] {
                commands[i].torque.clamp(-t.peak, t.peak)
            } else {
                0.0
            };
            // Back-EMF: the torque available in the direction of motion falls
            // to zero at 1.5× the speed limit.
            if u * v > 0.0 {
                let limit = t.peak * (1.0 - v.abs() / (1.5 * t.max_speed)).max(0.0);
                u = u.clamp(-limit, limit);
            }
            self.motor[i] = u;
            let friction = t.viscous * v + t.coulomb * (v / COULOMB_WIDTH).tanh();
            train_torque[i] = u - friction + tau_ext.get(i).copied().unwrap_or(0.0);
            force[i] = train_torque[i] - bias[i];
            let b = &self.brakes[i];
            if b.engaged && b.holding > 0.0 {
                if v.abs() < STICK_SPEED {
                    locked[i] = true;
                } else {
                    brake_torque[i] = -b.holding * v.signum();
                    force[i] += brake_torque[i];
                }
            }
        }

        // An arm held still by every brake needs no mass matrix: each brake
        // carries its joint's whole load, if it can.
        let all_held = (0..n).all(|i| locked[i] && force[i].abs() <= self.brakes[i].holding);
        if all_held {
            self.mass_age = 0;
        } else if self.mass_age == 0 {
            self.refresh_mass();
        }
        if !all_held {
            self.mass_age = (self.mass_age + 1) % MASS_REFRESH_STEPS;
        }
        let m = self.mass;

        // Solve with the held joints fixed; a brake asked for more than it
        // holds lets its joint slip at the holding torque.
        let mut ddq = [0.0; MAX_JOINTS];
        for _ in 0..=n {
            solve_free(&m, &force, &locked, n, &mut ddq);
            let mut changed = false;
            for i in 0..n {
                if !locked[i] {
                    continue;
                }
                let mut need = -force[i];
                for k in 0..n {
                    need += m[i][k] * ddq[k];
                }
                let hold = self.brakes[i].holding;
                if need.abs() > hold {
                    locked[i] = false;
                    brake_torque[i] = hold * need.signum();
                    force[i] += brake_torque[i];
                    changed = true;
                } else {
                    brake_torque[i] = need;
                }
            }
            if !changed {
                break;
            }
        }

        // Semi-implicit Euler; a slipping brake that stops its joint catches it.
        for i in 0..n {
            let t = &self.train[i];
            let (v0, mut v1) = (self.dq[i], self.dq[i] + ddq[i] * dt);
            if locked[i] {
                v1 = 0.0;
                ddq[i] = 0.0;
            } else if self.brakes[i].engaged && self.brakes[i].holding > 0.0 && v0 * v1 < 0.0 {
                v1 = 0.0;
            }
            self.dq[i] = v1;
            self.q[i] += v1 * dt;
            // The torque disc sits between the gear output and the link: it
            // carries what the drive train passes on to the link, that is the
            // motor torque less gear friction, the brake's torque (the brake
            // sits on the motor side) and what accelerates the rotor. A wrench
            // on the link acts beyond the disc, so it shows up only through
            // the link's motion: τ_sensor = M_link·q̈ + c + g − τ_ext.
            let out = train_torque[i] - tau_ext.get(i).copied().unwrap_or(0.0) + brake_torque[i]
                - t.armature * ddq[i];
            let noise = t.noise * gaussian(&mut self.rng);
            self.tau_sensor[i] = (out + noise).clamp(-t.sensor_range, t.sensor_range);
        }
    }
}

/// Solves M_ff·a_f = f_f for the joints not locked (a = 0 for locked ones), in place, by Gaussian elimination.
fn solve_free(
    m: &[[f64; MAX_JOINTS]; MAX_JOINTS],
    f: &[f64; MAX_JOINTS],
    locked: &[bool; MAX_JOINTS],
    n: usize,
    out: &mut [f64; MAX_JOINTS],
) {
    let mut idx = [0usize; MAX_JOINTS];
    let mut k = 0;
    for i in 0..n {
        if !locked[i] {
            idx[k] = i;
            k += 1;
        }
    }
    *out = [0.0; MAX_JOINTS];
    let mut a = [[0.0; MAX_JOINTS]; MAX_JOINTS];
    let mut b = [0.0; MAX_JOINTS];
    for r in 0..k {
        for c in 0..k {
            a[r][c] = m[idx[r]][idx[c]];
        }
        b[r] = f[idx[r]];
    }
    // M is symmetric positive definite: elimination without pivoting is stable.
    for p in 0..k {
        let d = a[p][p].max(1e-12);
        for r in p + 1..k {
            let factor = a[r][p] / d;
            for c in p..k {
                a[r][c] -= factor * a[p][c];
            }
            b[r] -= factor * b[p];
        }
    }
    for r in (0..k).rev() {
        let mut s = b[r];
        for c in r + 1..k {
            s -= a[r][c] * out[idx[c]];
        }
        out[idx[r]] = s / a[r][r].max(1e-12);
    }
}

/// A standard normal sample (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plant() -> Plant {
        Plant::new(Assembly::builtin("paper-6dof").unwrap(), 0.0005, 1)
    }

    fn hold(n: usize) -> Vec<Actuation> {
        vec![
            Actuation {
                torque: 0.0,
                brake: true
            };
            n
        ]
    }

    #[test]
    fn brakes_hold_the_arm_against_gravity() {
        let mut p = plant();
        let q0 = p.q().to_vec();
        let cmd = hold(p.dof());
        for _ in 0..2000 {
            p.step(&cmd, &[0.0; 6]);
        }
        assert_eq!(p.q(), &q0[..]);
        assert!(p.dq().iter().all(|v| *v == 0.0));
    }

    #[test]
    fn a_wrench_on_the_link_shows_in_the_torque_disc_as_a_deviation_from_the_model() {
        // Held by its brakes the arm does not move, so the disc carries the
        // link's gravity load less what pushes the link: g − τ_ext.
        let mut p = plant();
        let cmd = hold(p.dof());
        let g = p.assembly().gravity_torques(p.q());
        let push = [0.0, 12.0, -5.0, 0.0, 2.0, 0.0];
        for _ in 0..200 {
            p.step(&cmd, &push);
        }
        for j in 0..6 {
            let expect = g[j] - push[j];
            let got = p.tau_sensor()[j];
            assert!((got - expect).abs() < 0.3, "joint {j}: {got} vs {expect}");
        }
    }

    #[test]
    fn a_failed_brake_lets_a_loaded_joint_fall() {
        let mut p = plant();
        let g = p.assembly().gravity_torques(p.q());
        let (j, _) = g
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .unwrap();
        let q0 = p.q()[j];
        p.set_brake_failed(j, true);
        let cmd = hold(p.dof());
        for _ in 0..1000 {
            p.step(&cmd, &[0.0; 6]);
        }
        assert!((p.q()[j] - q0).abs() > 0.01, "joint {j} did not move");
    }

    #[test]
    fn same_seed_same_run_and_sensor_noise_is_about_sigma() {
        let run = |seed| {
            let mut p = Plant::new(Assembly::builtin("paper-6dof").unwrap(), 0.0005, seed);
            let cmd = hold(6);
            let mut samples = Vec::new();
            for _ in 0..4000 {
                p.step(&cmd, &[0.0; 6]);
                samples.push(p.tau_sensor()[0]);
            }
            samples
        };
        let a = run(7);
        assert_eq!(a, run(7));
        assert_ne!(a, run(8));
        let mean = a.iter().sum::<f64>() / a.len() as f64;
        let sd = (a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
        assert!((0.04..0.06).contains(&sd), "σ = {sd}");
    }

    #[test]
    fn motor_torque_accelerates_a_released_joint_and_speed_is_bounded() {
        let mut p = plant();
        let mut cmd = hold(6);
        cmd[0] = Actuation {
            torque: 1000.0,
            brake: false,
        };
        for _ in 0..8000 {
            p.step(&cmd, &[0.0; 6]);
        }
        let vmax = p.assembly().joints()[0].max_speed;
        assert!(p.dq()[0] > 0.5 * vmax);
        assert!(p.dq()[0] < 1.5 * vmax, "{} rad/s", p.dq()[0]);
    }
}
