//! Rigid-body dynamics of an assembly: gravity, inverse dynamics (RNEA), mass matrix, forward dynamics.

// The small dense solves below read as the textbook index formulas.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, Matrix3, Vector3};

use crate::assembly::{turn_z, Assembly, Body, Payload, MAX_JOINTS};

/// Gravitational acceleration, m/s², along −z of the world.
pub const GRAVITY: f64 = 9.81;

/// Per-joint working values of one RNEA pass, kept on the stack.
#[derive(Clone, Copy)]
struct Pass {
    r: Matrix3<f64>,
    p: Vector3<f64>,
    f: Vector3<f64>,
    n: Vector3<f64>,
}

const ZERO_PASS: Pass = Pass {
    r: Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    p: Vector3::new(0.0, 0.0, 0.0),
    f: Vector3::new(0.0, 0.0, 0.0),
    n: Vector3::new(0.0, 0.0, 0.0),
};

impl Assembly {
    /// The body of joint `i`, with the payload added to the last one.
    #[inline]
    fn body(&self, i: usize, payload: &Payload) -> Body {
        let mut b = self.bodies[i];
        if i + 1 == self.bodies.len() {
            let com = self.tool_t + self.tool_r * payload.com;
            b.add(payload.mass, com, Matrix3::zeros());
        }
        b
    }

    /// Recursive Newton–Euler: the joint torques (forces for prismatic
    /// joints) that give accelerations `ddq` at `q`, `dq` with `payload`,
    /// written to `tau`. `gravity` is the acceleration of free fall (use
    /// [`GRAVITY`], or 0 for the inertial part alone). Does not allocate.
    pub fn rnea_into(
        &self,
        q: &[f64],
        dq: &[f64],
        ddq: &[f64],
        payload: &Payload,
        gravity: f64,
        tau: &mut [f64],
    ) {
        let n = self.dof();
        assert!(
            q.len() == n && dq.len() == n && ddq.len() == n && tau.len() == n,
            "rnea needs one value per joint in q, dq, ddq and tau"
        );
        let z = Vector3::z();
        let mut pass = [ZERO_PASS; MAX_JOINTS];
        // Gravity enters as an upward acceleration of the base.
        let mut w = Vector3::zeros();
        let mut dw = Vector3::zeros();
        let mut a = Vector3::new(0.0, 0.0, gravity);
        for i in 0..n {
            let link = &self.chain[i];
            let mut r = link.pre_r;
            let mut p = link.pre_t;
            if link.prismatic {
                p += link.pre_r.column(2) * q[i];
            } else {
                turn_z(&mut r, q[i]);
            }
            let rt = r.transpose();
            let wp = rt * w;
            let dwp = rt * dw;
            let ap = rt * (a + dw.cross(&p) + w.cross(&w.cross(&p)));
            if link.prismatic {
                w = wp;
                dw = dwp;
                a = ap + 2.0 * w.cross(&(z * dq[i])) + z * ddq[i];
            } else {
                w = wp + z * dq[i];
                dw = dwp + wp.cross(&(z * dq[i])) + z * ddq[i];
                a = ap;
            }
            let b = self.body(i, payload);
            let ac = a + dw.cross(&b.com) + w.cross(&w.cross(&b.com));
            let force = ac * b.mass;
            let iw = b.inertia * w;
            let moment = b.inertia * dw + w.cross(&iw) + b.com.cross(&force);
            pass[i] = Pass {
                r,
                p,
                f: force,
                n: moment,
            };
        }
        let mut f_child = Vector3::zeros();
        let mut n_child = Vector3::zeros();
        for i in (0..n).rev() {
            let (f, m) = if i + 1 < n {
                let child = &pass[i + 1];
                let fc = child.r * f_child;
                (
                    pass[i].f + fc,
                    pass[i].n + child.r * n_child + child.p.cross(&fc),
                )
            } else {
                (pass[i].f, pass[i].n)
            };
            let drive = self.joints()[i].armature * ddq[i];
            tau[i] = drive + if self.chain[i].prismatic { f.z } else { m.z };
            f_child = f;
            n_child = m;
        }
    }

    /// Inverse dynamics with gravity: the torques for `ddq` at `q`, `dq`.
    pub fn inverse_dynamics(
        &self,
        q: &[f64],
        dq: &[f64],
        ddq: &[f64],
        payload: &Payload,
    ) -> Vec<f64> {
        let mut tau = vec![0.0; self.dof()];
        self.rnea_into(q, dq, ddq, payload, GRAVITY, &mut tau);
        tau
    }

    /// Torques that hold the arm still at `q` with `payload`, without
    /// allocating.
    pub fn gravity_torques_into(&self, q: &[f64], payload: &Payload, tau: &mut [f64]) {
        let zero = [0.0; MAX_JOINTS];
        let n = self.dof();
        self.rnea_into(q, &zero[..n], &zero[..n], payload, GRAVITY, tau);
    }

    /// Torques that hold the arm still at `q` with the assembly's default
    /// payload (g = 9.81 m/s² along −z).
    pub fn gravity_torques(&self, q: &[f64]) -> Vec<f64> {
        let mut tau = vec![0.0; self.dof()];
        self.gravity_torques_into(q, &self.payload(), &mut tau);
        tau
    }

    /// Joint-space mass matrix M(q), one RNEA per column.
    pub fn mass_matrix(&self, q: &[f64], payload: &Payload) -> DMatrix<f64> {
        let n = self.dof();
        let mut m = DMatrix::zeros(n, n);
        let mut buf = [[0.0; MAX_JOINTS]; MAX_JOINTS];
        self.mass_matrix_into(q, payload, &mut buf);
        for i in 0..n {
            for j in 0..n {
                m[(i, j)] = buf[i][j];
            }
        }
        m
    }

    fn mass_matrix_into(
        &self,
        q: &[f64],
        payload: &Payload,
        m: &mut [[f64; MAX_JOINTS]; MAX_JOINTS],
    ) {
        let n = self.dof();
        let zero = [0.0; MAX_JOINTS];
        let mut e = [0.0; MAX_JOINTS];
        let mut col = [0.0; MAX_JOINTS];
        for j in 0..n {
            e[j] = 1.0;
            self.rnea_into(q, &zero[..n], &e[..n], payload, 0.0, &mut col[..n]);
            e[j] = 0.0;
            for i in 0..n {
                m[i][j] = col[i];
            }
        }
    }

    /// Forward dynamics for the simulator: the accelerations that torques
    /// `tau` give at `q`, `dq` with `payload`, under gravity, written to
    /// `ddq`. Solves M(q)·ddq = tau − RNEA(q, dq, 0) by Cholesky; does not
    /// allocate.
    pub fn forward_dynamics_into(
        &self,
        q: &[f64],
        dq: &[f64],
        tau: &[f64],
        payload: &Payload,
        ddq: &mut [f64],
    ) {
        let n = self.dof();
        let zero = [0.0; MAX_JOINTS];
        let mut bias = [0.0; MAX_JOINTS];
        self.rnea_into(q, dq, &zero[..n], payload, GRAVITY, &mut bias[..n]);
        let mut m = [[0.0; MAX_JOINTS]; MAX_JOINTS];
        self.mass_matrix_into(q, payload, &mut m);
        // Cholesky M = L·Lᵀ in place (M is symmetric positive definite for
        // any chain with mass beyond its first joint).
        for j in 0..n {
            let mut d = m[j][j];
            for k in 0..j {
                d -= m[j][k] * m[j][k];
            }
            let d = d.max(1e-12).sqrt();
            m[j][j] = d;
            for i in j + 1..n {
                let mut s = m[i][j];
                for k in 0..j {
                    s -= m[i][k] * m[j][k];
                }
                m[i][j] = s / d;
            }
        }
        let mut y = [0.0; MAX_JOINTS];
        for i in 0..n {
            let mut s = tau[i] - bias[i];
            for k in 0..i {
                s -= m[i][k] * y[k];
            }
            y[i] = s / m[i][i];
        }
        for i in (0..n).rev() {
            let mut s = y[i];
            for k in i + 1..n {
                s -= m[k][i] * ddq[k];
            }
            ddq[i] = s / m[i][i];
        }
    }

    /// Forward dynamics: the accelerations that torques `tau` give.
    pub fn forward_dynamics(
        &self,
        q: &[f64],
        dq: &[f64],
        tau: &[f64],
        payload: &Payload,
    ) -> Vec<f64> {
        let mut ddq = vec![0.0; self.dof()];
        self.forward_dynamics_into(q, dq, tau, payload, &mut ddq);
        ddq
    }

    /// Kinetic energy ½·dqᵀ·M(q)·dq, J.
    pub fn kinetic_energy(&self, q: &[f64], dq: &[f64], payload: &Payload) -> f64 {
        let m = self.mass_matrix(q, payload);
        let v = nalgebra::DVector::from_column_slice(dq);
        0.5 * v.dot(&(&m * &v))
    }

    /// Potential energy of every moving body in gravity, J (zero at z = 0).
    pub fn potential_energy(&self, q: &[f64], payload: &Payload) -> f64 {
        self.joint_frames(q)
            .iter()
            .enumerate()
            .map(|(i, (r, p))| {
                let b = self.body(i, payload);
                b.mass * GRAVITY * (p + r * b.com).z
            })
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn configs(n: usize, count: usize) -> Vec<Vec<f64>> {
        // A fixed, spread set of configurations without a random generator.
        (0..count)
            .map(|k| {
                (0..n)
                    .map(|i| ((k * 7 + i * 13) as f64 * 0.61).sin() * 2.5)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn gravity_is_the_gradient_of_potential_energy() {
        for name in ["paper-6dof", "ref-7dof", "ref-4dof"] {
            let a = Assembly::builtin(name).unwrap();
            let pl = a.payload();
            for q in configs(a.dof(), 5) {
                let g = a.gravity_torques(&q);
                for i in 0..a.dof() {
                    let h = 1e-6;
                    let mut qp = q.clone();
                    let mut qm = q.clone();
                    qp[i] += h;
                    qm[i] -= h;
                    let fd =
                        (a.potential_energy(&qp, &pl) - a.potential_energy(&qm, &pl)) / (2.0 * h);
                    assert!(
                        (fd - g[i]).abs() < 1e-5,
                        "{name} joint {i}: {fd} vs {}",
                        g[i]
                    );
                }
            }
        }
    }

    #[test]
    fn stretched_arm_gravity_matches_hand_calculation() {
        // paper-6dof at θ = 0 with the base turned: the payload alone at
        // (0.42, 0, 0.53) loads joint 2 by m·g·0.42 about +y; joint 1 never
        // carries gravity.
        let a = Assembly::builtin("paper-6dof").unwrap();
        let q = [0.0; 6];
        let mut with = [0.0; 6];
        let mut without = [0.0; 6];
        a.gravity_torques_into(&q, &Payload::at_flange(1.0), &mut with);
        a.gravity_torques_into(&q, &Payload::at_flange(0.0), &mut without);
        assert!(with[0].abs() < 1e-12);
        // Gravity pulls the payload down; holding it about +y needs −m·g·x.
        assert!(
            (with[1] - without[1] + GRAVITY * 0.42).abs() < 1e-9,
            "{}",
            with[1] - without[1]
        );
    }

    #[test]
    fn forward_dynamics_inverts_inverse_dynamics() {
        let a = Assembly::builtin("ref-7dof").unwrap();
        let pl = a.payload();
        for q in configs(7, 4) {
            let dq: Vec<f64> = q.iter().map(|v| v * 0.3).collect();
            let ddq: Vec<f64> = q.iter().map(|v| v.cos()).collect();
            let tau = a.inverse_dynamics(&q, &dq, &ddq, &pl);
            let back = a.forward_dynamics(&q, &dq, &tau, &pl);
            for i in 0..7 {
                assert!(
                    (back[i] - ddq[i]).abs() < 1e-8,
                    "{i}: {} vs {}",
                    back[i],
                    ddq[i]
                );
            }
        }
    }

    #[test]
    fn mass_matrix_is_symmetric_positive_definite() {
        let a = Assembly::builtin("paper-6dof").unwrap();
        for q in configs(6, 5) {
            let m = a.mass_matrix(&q, &a.payload());
            assert!((&m - m.transpose()).norm() < 1e-10);
            assert!(m.clone().cholesky().is_some());
        }
    }

    #[test]
    fn a_free_swinging_arm_keeps_its_energy() {
        // RK4 on the frictionless arm with zero torque: total energy must
        // stay put to integration accuracy.
        let a = Assembly::builtin("paper-6dof").unwrap();
        let pl = a.payload();
        let n = a.dof();
        let mut q = vec![0.3, -0.8, 1.1, 0.4, -0.6, 0.2];
        let mut dq = vec![0.0; n];
        let tau = vec![0.0; n];
        let energy =
            |q: &[f64], dq: &[f64]| a.kinetic_energy(q, dq, &pl) + a.potential_energy(q, &pl);
        let e0 = energy(&q, &dq);
        let dt = 1e-3;
        let deriv = |q: &[f64], dq: &[f64]| (dq.to_vec(), a.forward_dynamics(q, dq, &tau, &pl));
        let axpy = |x: &[f64], k: &[f64], s: f64| {
            x.iter().zip(k).map(|(a, b)| a + s * b).collect::<Vec<_>>()
        };
        for _ in 0..1000 {
            let (k1q, k1v) = deriv(&q, &dq);
            let (k2q, k2v) = deriv(&axpy(&q, &k1q, dt / 2.0), &axpy(&dq, &k1v, dt / 2.0));
            let (k3q, k3v) = deriv(&axpy(&q, &k2q, dt / 2.0), &axpy(&dq, &k2v, dt / 2.0));
            let (k4q, k4v) = deriv(&axpy(&q, &k3q, dt), &axpy(&dq, &k3v, dt));
            for i in 0..n {
                q[i] += dt / 6.0 * (k1q[i] + 2.0 * k2q[i] + 2.0 * k3q[i] + k4q[i]);
                dq[i] += dt / 6.0 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i]);
            }
        }
        let moved: f64 = dq.iter().map(|v| v.abs()).sum();
        assert!(moved > 0.5, "the arm should have swung");
        let e1 = energy(&q, &dq);
        assert!((e1 - e0).abs() < 1e-6 * (1.0 + e0.abs()), "{e0} → {e1}");
    }

    #[test]
    fn power_balance_under_torque() {
        // d/dt (T + V) = dqᵀ·tau, checked by a central difference in time.
        let a = Assembly::builtin("ref-5dof").unwrap();
        let pl = a.payload();
        let q = vec![0.2, -0.4, 0.9, 0.3, 0.1];
        let dq = vec![0.5, -0.2, 0.3, 0.7, -0.4];
        let tau = vec![1.0, -2.0, 0.5, 0.3, 0.2];
        let ddq = a.forward_dynamics(&q, &dq, &tau, &pl);
        let h = 1e-6;
        let step = |s: f64| {
            let qs: Vec<f64> = (0..5)
                .map(|i| q[i] + s * dq[i] + 0.5 * s * s * ddq[i])
                .collect();
            let vs: Vec<f64> = (0..5).map(|i| dq[i] + s * ddq[i]).collect();
            a.kinetic_energy(&qs, &vs, &pl) + a.potential_energy(&qs, &pl)
        };
        let de = (step(h) - step(-h)) / (2.0 * h);
        let power: f64 = dq.iter().zip(&tau).map(|(a, b)| a * b).sum();
        assert!((de - power).abs() < 1e-5, "{de} vs {power}");
    }
}
