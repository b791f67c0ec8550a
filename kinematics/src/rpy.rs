//! Orientation as (α, β, γ) in the paper's convention R = Rz(α)·Ry(β)·Rx(γ).

use nalgebra::{Rotation3, Vector3};

/// Angles (α, β, γ) in rad with `R = Rz(α)·Ry(β)·Rx(γ)`, as in the paper's
/// tables. At β = ±90° (gimbal lock) α is set to 0 and γ carries the whole
/// turn about the vertical, so the triple is always defined.
pub fn rpy_from_rotation(r: &Rotation3<f64>) -> [f64; 3] {
    let m = r.matrix();
    let cb = (m[(0, 0)] * m[(0, 0)] + m[(1, 0)] * m[(1, 0)]).sqrt();
    let beta = (-m[(2, 0)]).atan2(cb);
    if cb > 1e-9 {
        [m[(1, 0)].atan2(m[(0, 0)]), beta, m[(2, 1)].atan2(m[(2, 2)])]
    } else {
        // With α = 0, R = Ry(β)·Rx(γ): r11 = cos γ and r12 = −sin γ.
        [0.0, beta, (-m[(1, 2)]).atan2(m[(1, 1)])]
    }
}

/// The rotation `Rz(α)·Ry(β)·Rx(γ)` for angles (α, β, γ) in rad.
pub fn rotation_from_rpy(rpy: [f64; 3]) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), rpy[0])
        * Rotation3::from_axis_angle(&Vector3::y_axis(), rpy[1])
        * Rotation3::from_axis_angle(&Vector3::x_axis(), rpy[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_away_from_gimbal_lock() {
        let rpy = [0.3, -0.7, 2.1];
        let back = rpy_from_rotation(&rotation_from_rpy(rpy));
        for k in 0..3 {
            assert!((back[k] - rpy[k]).abs() < 1e-12);
        }
    }

    #[test]
    fn gimbal_lock_keeps_the_rotation() {
        for beta in [std::f64::consts::FRAC_PI_2, -std::f64::consts::FRAC_PI_2] {
            let r = rotation_from_rpy([0.4, beta, -1.0]);
            let back = rotation_from_rpy(rpy_from_rotation(&r));
            assert!((r.matrix() - back.matrix()).norm() < 1e-9);
        }
    }
}
