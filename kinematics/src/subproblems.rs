//! The geometric subproblems the configuration-plane IK reduces to (Paden–Kahan, with least-squares fall-backs).

use nalgebra::{Matrix3, Vector3};

/// Below this a vector counts as zero and a trigonometric equation as
/// degenerate (every angle solves it).
pub(crate) const EPS: f64 = 1e-10;

/// `rot(k, θ)·p` for a unit axis `k` (Rodrigues).
#[inline]
pub(crate) fn rot(k: &Vector3<f64>, theta: f64, p: &Vector3<f64>) -> Vector3<f64> {
    let (s, c) = crate::trig::sin_cos(theta);
    p * c + k.cross(p) * s + k * (k.dot(p) * (1.0 - c))
}

/// The rotation matrix `rot(k, θ)` for a unit axis `k` (Rodrigues).
#[inline]
pub(crate) fn rotation(k: &Vector3<f64>, theta: f64) -> Matrix3<f64> {
    let (s, c) = crate::trig::sin_cos(theta);
    let kx = Matrix3::new(0.0, -k.z, k.y, k.z, 0.0, -k.x, -k.y, k.x, 0.0);
    Matrix3::identity() * c + kx * s + k * k.transpose() * (1.0 - c)
}

/// Solutions of `a·cos θ + b·sin θ = c`: two, one (tangent), none exact
/// (then the least-squares angle, flagged), or every angle (`None`).
#[inline]
fn trig(a: f64, b: f64, c: f64) -> Option<([f64; 2], usize, bool)> {
    let r = a.hypot(b);
    if r < EPS {
        return None;
    }
    let phi = crate::trig::atan2(b, a);
    let x = c / r;
    if x.abs() > 1.0 {
        return Some((
            [phi + if x > 0.0 { 0.0 } else { std::f64::consts::PI }, 0.0],
            1,
            false,
        ));
    }
    let d = crate::trig::atan2((1.0 - x * x).max(0.0).sqrt(), x);
    if d < EPS {
        return Some(([phi, 0.0], 1, true));
    }
    Some(([phi + d, phi - d], 2, true))
}

/// Subproblem 1: θ with `rot(k, θ)·p1 = p2`, least squares; `None` when
/// `p1` lies on the axis (every θ).
#[inline]
pub(crate) fn sp1(k: &Vector3<f64>, p1: &Vector3<f64>, p2: &Vector3<f64>) -> Option<f64> {
    let a = p1 - k * k.dot(p1);
    let b = p2 - k * k.dot(p2);
    if a.norm() < EPS || b.norm() < EPS {
        return None;
    }
    Some(crate::trig::atan2(k.dot(&a.cross(&b)), a.dot(&b)))
}

/// Subproblem 3: θ with `‖rot(k, θ)·p1 − p2‖ = d`. Returns the angles, how
/// many, and whether they are exact (else the least-squares one).
#[inline]
pub(crate) fn sp3(
    k: &Vector3<f64>,
    p1: &Vector3<f64>,
    p2: &Vector3<f64>,
    d: f64,
) -> Option<([f64; 2], usize, bool)> {
    let p1p = p1 - k * k.dot(p1);
    let a = p2.dot(&p1p);
    let b = p2.dot(&k.cross(p1));
    let c = (p1.norm_squared() + p2.norm_squared() - d * d) / 2.0 - p2.dot(k) * k.dot(p1);
    trig(a, b, c)
}

/// Subproblem 4: θ with `hᵀ·rot(k, θ)·p = d`, as for [`sp3`].
#[inline]
pub(crate) fn sp4(
    h: &Vector3<f64>,
    k: &Vector3<f64>,
    p: &Vector3<f64>,
    d: f64,
) -> Option<([f64; 2], usize, bool)> {
    let pp = p - k * k.dot(p);
    trig(h.dot(&pp), h.dot(&k.cross(p)), d - h.dot(k) * k.dot(p))
}

/// Subproblem 2: (θ1, θ2) with `rot(k1, θ1)·p1 = rot(k2, θ2)·p2` for
/// non-parallel unit axes. Up to two pairs; `None` when either vector lies
/// on its axis (a free angle).
pub(crate) fn sp2(
    k1: &Vector3<f64>,
    p1: &Vector3<f64>,
    k2: &Vector3<f64>,
    p2: &Vector3<f64>,
) -> Option<([(f64, f64); 2], usize)> {
    let mu = k1.dot(k2);
    let s2 = 1.0 - mu * mu;
    let (a1, a2) = (k1.dot(p1), k2.dot(p2));
    let alpha = (a1 - mu * a2) / s2;
    let beta = (a2 - mu * a1) / s2;
    let n = k1.cross(k2);
    let g2 = (p1.norm_squared() - alpha * alpha - beta * beta - 2.0 * alpha * beta * mu)
        / n.norm_squared();
    let base = k1 * alpha + k2 * beta;
    let solve =
        |c: Vector3<f64>| -> Option<(f64, f64)> { Some((sp1(k1, p1, &c)?, sp1(k2, p2, &c)?)) };
    if g2 <= EPS * EPS {
        let one = solve(base)?;
        return Some(([one, one], 1));
    }
    let g = g2.sqrt();
    Some(([solve(base + n * g)?, solve(base - n * g)?], 2))
}
