//! A fast sine–cosine pair for joint angles (fdlibm's kernels, one shared range reduction).
//!
//! `f64::sin_cos` costs about 14 ns here and forward kinematics needs one
//! per joint; this one is several times cheaper and within a few ulp of
//! it for the angles joints take (it falls back to the standard library
//! beyond ±10⁶ rad and for non-finite input).

// The constants are fdlibm's, digit for digit, so they can be checked
// against the source.
#![allow(clippy::excessive_precision)]

const FRAC_2_PI: f64 = std::f64::consts::FRAC_2_PI;
/// π/2 split in two (fdlibm's `pio2_1`, `pio2_1t`): k·PIO2_HI is exact for
/// the small k joint angles give.
const PIO2_HI: f64 = 1.570_796_326_734_125_614_17;
const PIO2_LO: f64 = 6.077_100_506_506_192_249_32e-11;

const S1: f64 = -1.666_666_666_666_663_243_48e-01;
const S2: f64 = 8.333_333_333_322_489_461_24e-03;
const S3: f64 = -1.984_126_982_985_794_931_34e-04;
const S4: f64 = 2.755_731_370_707_006_767_89e-06;
const S5: f64 = -2.505_076_025_340_686_341_95e-08;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;

const C1: f64 = 4.166_666_666_666_660_190_37e-02;
const C2: f64 = -1.388_888_888_887_410_957_49e-03;
const C3: f64 = 2.480_158_728_947_672_941_78e-05;
const C4: f64 = -2.755_731_435_139_066_330_35e-07;
const C5: f64 = 2.087_572_321_298_174_827_90e-09;
const C6: f64 = -1.135_964_755_778_819_482_65e-11;

/// `(sin x, cos x)`.
#[inline(always)]
pub(crate) fn sin_cos(x: f64) -> (f64, f64) {
    if x.is_nan() || x.abs() >= 1e6 {
        return x.sin_cos();
    }
    // Round to the nearest quadrant without `f64::round`, which is a libm
    // call on baseline x86-64.
    let y = x * FRAC_2_PI;
    let ki = (y + if y >= 0.0 { 0.5 } else { -0.5 }) as i64;
    let k = ki as f64;
    let r = (x - k * PIO2_HI) - k * PIO2_LO;
    // Estrin's scheme: shallow dependency chains instead of Horner's.
    let z = r * r;
    let z2 = z * z;
    let z4 = z2 * z2;
    let ps = (S1 + z * S2) + z2 * (S3 + z * S4) + z4 * (S5 + z * S6);
    let pc = (C1 + z * C2) + z2 * (C3 + z * C4) + z4 * (C5 + z * C6);
    let s = r + r * z * ps;
    let c = 1.0 - 0.5 * z + z2 * pc;
    match ki & 3 {
        0 => (s, c),
        1 => (c, -s),
        2 => (-s, -c),
        _ => (-c, s),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn agrees_with_the_standard_library() {
        let mut worst: f64 = 0.0;
        for i in -200_000..200_000 {
            let x = i as f64 * 1.234_567e-4 + (i % 7) as f64 * 1e-9;
            let (s, c) = super::sin_cos(x);
            let (s0, c0) = x.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        assert!(worst < 1e-15, "{worst}");
        let (s, c) = super::sin_cos(1e7);
        assert_eq!((s, c), 1e7f64.sin_cos());
    }
}
