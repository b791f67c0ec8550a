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

/// `rot(k, θ)·p` given `sin θ` and `cos θ`.
#[inline(always)]
pub(crate) fn rot_sc(k: &Vector3<f64>, s: f64, c: f64, p: &Vector3<f64>) -> Vector3<f64> {
    p * c + k.cross(p) * s + k * (k.dot(p) * (1.0 - c))
}

/// The rotation matrix `rot(k, θ)` for a unit axis `k` (Rodrigues).
#[inline]
pub(crate) fn rotation(k: &Vector3<f64>, theta: f64) -> Matrix3<f64> {
    let (s, c) = crate::trig::sin_cos(theta);
    rotation_sc(k, s, c)
}

/// The rotation matrix `rot(k, θ)` given `sin θ` and `cos θ`.
#[inline(always)]
pub(crate) fn rotation_sc(k: &Vector3<f64>, s: f64, c: f64) -> Matrix3<f64> {
    let kx = Matrix3::new(0.0, -k.z, k.y, k.z, 0.0, -k.x, -k.y, k.x, 0.0);
    Matrix3::identity() * c + kx * s + k * k.transpose() * (1.0 - c)
}

/// A unit joint axis and its shape, found once when the assembly loads:
/// most modular arms turn about signed coordinate axes at θ = 0 (their
/// connectors sit at multiples of 90°), where a turn is 4 multiplies and
/// 2 adds instead of Rodrigues' ≈ 25 operations. The shape is fixed per
/// assembly, so the `match` below is always predicted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct UnitAxis {
    /// The axis.
    pub(crate) v: Vector3<f64>,
    /// Which signed coordinate axis it is, if it is one.
    shape: Shape,
    /// Its sign along that axis (1 for a general axis).
    sign: f64,
}

/// The shape of a [`UnitAxis`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Shape {
    X,
    Y,
    Z,
    General,
}

impl UnitAxis {
    /// The axis `v` (unit), recognised as a signed coordinate axis when
    /// it is one to 1e-12 (and then snapped to it exactly).
    pub(crate) fn new(v: Vector3<f64>) -> UnitAxis {
        for (i, shape) in [Shape::X, Shape::Y, Shape::Z].into_iter().enumerate() {
            let rest = (0..3).filter(|&j| j != i).map(|j| v[j].abs()).sum::<f64>();
            if rest < 1e-12 && (v[i].abs() - 1.0).abs() < 1e-12 {
                let sign = v[i].signum();
                let mut e = Vector3::zeros();
                e[i] = sign;
                return UnitAxis { v: e, shape, sign };
            }
        }
        UnitAxis::general(v)
    }

    /// The axis `v` turned by Rodrigues' formula whatever its direction
    /// (what [`UnitAxis::new`] falls back to; the tests compare the two).
    pub(crate) fn general(v: Vector3<f64>) -> UnitAxis {
        UnitAxis {
            v,
            shape: Shape::General,
            sign: 1.0,
        }
    }

    /// The axis' shape.
    #[cfg(test)]
    pub(crate) fn shape(&self) -> Shape {
        self.shape
    }

    /// `rot(k, θ)·p` given `sin θ` and `cos θ` (as [`rot_sc`]).
    #[inline(always)]
    pub(crate) fn rot(&self, s: f64, c: f64, p: &Vector3<f64>) -> Vector3<f64> {
        // A turn by θ about −e is a turn by −θ about e.
        let s = s * self.sign;
        match self.shape {
            Shape::X => Vector3::new(p.x, c * p.y - s * p.z, s * p.y + c * p.z),
            Shape::Y => Vector3::new(c * p.x + s * p.z, p.y, c * p.z - s * p.x),
            Shape::Z => Vector3::new(c * p.x - s * p.y, s * p.x + c * p.y, p.z),
            Shape::General => rot_sc(&self.v, s, c, p),
        }
    }

    /// Subproblem 1 with the angle and its sine and cosine (as [`sp1_yx`], all taken).
    #[inline(always)]
    pub(crate) fn sp1_sc(&self, p1: &Vector3<f64>, p2: &Vector3<f64>) -> Option<Angle> {
        let (y, x, nn) = self.sp1_yx(p1, p2)?;
        let inv = 1.0 / nn.sqrt();
        Some((crate::trig::atan2(y, x), y * inv, x * inv))
    }

    /// [`UnitAxis::sp1_sc`] with the angle, its sine and cosine left to
    /// take (as [`sp1_yx`]).
    #[inline(always)]
    pub(crate) fn sp1_yx(&self, p1: &Vector3<f64>, p2: &Vector3<f64>) -> Option<Pending> {
        // The two components across the axis, in the order that makes
        // their 2-D cross product the turn about +e.
        let (a, b) = match self.shape {
            Shape::X => ((p1.y, p1.z), (p2.y, p2.z)),
            Shape::Y => ((p1.z, p1.x), (p2.z, p2.x)),
            Shape::Z => ((p1.x, p1.y), (p2.x, p2.y)),
            Shape::General => return sp1_yx(&self.v, p1, p2),
        };
        let (na, nb) = (a.0 * a.0 + a.1 * a.1, b.0 * b.0 + b.1 * b.1);
        if na < EPS * EPS || nb < EPS * EPS {
            return None;
        }
        let (y, x) = (self.sign * (a.0 * b.1 - a.1 * b.0), a.0 * b.0 + a.1 * b.1);
        Some((y, x, na * nb))
    }

    /// `m·k`: a signed column of `m` for a coordinate axis.
    #[inline(always)]
    pub(crate) fn through(&self, m: &Matrix3<f64>) -> Vector3<f64> {
        match self.shape {
            Shape::X => m.column(0) * self.sign,
            Shape::Y => m.column(1) * self.sign,
            Shape::Z => m.column(2) * self.sign,
            Shape::General => m * self.v,
        }
    }

    /// `k·p`.
    #[inline(always)]
    pub(crate) fn dot(&self, p: &Vector3<f64>) -> f64 {
        match self.shape {
            Shape::X => self.sign * p.x,
            Shape::Y => self.sign * p.y,
            Shape::Z => self.sign * p.z,
            Shape::General => self.v.dot(p),
        }
    }
}

/// An angle with its sine and cosine: `(θ, sin θ, cos θ)`.
pub(crate) type Angle = (f64, f64, f64);

/// An angle of subproblem 1 still to be taken, with its sine and cosine:
/// `(y, x, n)` for `θ = atan2(y, x)`, `sin θ = y/√n`, `cos θ = x/√n`
/// (`n = x² + y²`, the product of the two vectors' squared lengths across
/// the axis). The closed form collects these and takes several at once
/// ([`crate::trig::atan2_lanes`], [`unit_lanes`]).
pub(crate) type Pending = (f64, f64, f64);

/// `(y/√n, x/√n)` for every lane: the sines and cosines of [`Pending`]
/// angles, two lanes per SSE2 square root and division.
#[inline(always)]
pub(crate) fn unit_lanes<const N: usize>(
    y: &[f64; N],
    x: &[f64; N],
    n: &[f64; N],
) -> ([f64; N], [f64; N]) {
    let (mut s, mut c) = ([0.0; N], [0.0; N]);
    for i in 0..N {
        let inv = 1.0 / n[i].sqrt();
        (s[i], c[i]) = (y[i] * inv, x[i] * inv);
    }
    (s, c)
}

/// What [`trig_pairs`] finds: the solutions' `(sin θ, cos θ)`, how
/// many, and δ's `(y, x)`.
pub(crate) type TrigPairs = ([(f64, f64); 2], usize, (f64, f64));

/// Solutions of `a·cos θ + b·sin θ = c` as [`trig`] gives them, as
/// `φ ± δ` with `φ` the phase of `(a, b)`, whose sine and cosine are
/// `phi = (b/r, a/r)` with `r = √(a² + b²)`: the sines and cosines of the
/// solutions from the same square roots (no sine–cosine call), how many,
/// and `(y, x)` with `δ = atan2(y, x)`, left for the caller to take with
/// others. Where the line misses the circle the nearest point is `φ`
/// (δ = 0) or `φ + π` (δ = π); at a tangent, `φ` alone.
#[inline]
pub(crate) fn trig_pairs(r: f64, (sp, cp): (f64, f64), c: f64) -> Option<TrigPairs> {
    if r < EPS {
        return None;
    }
    let x = c / r;
    if x.abs() > 1.0 {
        return Some(if x > 0.0 {
            ([(sp, cp); 2], 1, (0.0, 1.0))
        } else {
            ([(-sp, -cp); 2], 1, (0.0, -1.0))
        });
    }
    let sd = (1.0 - x * x).max(0.0).sqrt();
    // δ = atan2(sd, x) < EPS, without the atan2 (sd ≥ 0; tan EPS = EPS
    // to far below the last bit).
    if sd < EPS * x {
        return Some(([(sp, cp); 2], 1, (0.0, 1.0)));
    }
    // φ ± δ by the angle-sum identities.
    Some((
        [
            (sp * x + cp * sd, cp * x - sp * sd),
            (sp * x - cp * sd, cp * x + sp * sd),
        ],
        2,
        (sd, x),
    ))
}

/// `(atan2(b, a), b/r, a/r, r)` with `r = √(a² + b²)`: the phase of
/// `a·cos θ + b·sin θ`.
#[inline]
pub(crate) fn phase(a: f64, b: f64) -> (Angle, f64) {
    let r = (a * a + b * b).sqrt();
    let inv = if r > 0.0 { 1.0 / r } else { 0.0 };
    ((crate::trig::atan2(b, a), b * inv, a * inv), r)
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
    if a.norm_squared() < EPS * EPS || b.norm_squared() < EPS * EPS {
        return None;
    }
    Some(crate::trig::atan2(k.dot(&a.cross(&b)), a.dot(&b)))
}

/// [`sp1`] with the angle, its sine and cosine left to take (see
/// [`Pending`]).
#[inline]
pub(crate) fn sp1_yx(k: &Vector3<f64>, p1: &Vector3<f64>, p2: &Vector3<f64>) -> Option<Pending> {
    let a = p1 - k * k.dot(p1);
    let b = p2 - k * k.dot(p2);
    let (na, nb) = (a.norm_squared(), b.norm_squared());
    if na < EPS * EPS || nb < EPS * EPS {
        return None;
    }
    let (y, x) = (k.dot(&a.cross(&b)), a.dot(&b));
    Some((y, x, na * nb))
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
