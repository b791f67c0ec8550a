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
    // Round to the nearest quadrant without `f64::round` (a libm call on
    // baseline x86-64) and without a float-to-integer cast (saturating in
    // Rust, so several instructions): adding 1.5·2⁵² leaves no fraction
    // bits, so the sum is rounded to an integer whose low bits are the
    // quadrant (1.5·2⁵² is a multiple of 4), and subtracting it again
    // gives k exactly. |y| < 10⁶ here, far inside the trick's range.
    const ROUND: f64 = 6_755_399_441_055_744.0;
    let y = x * FRAC_2_PI;
    let shifted = y + ROUND;
    let k = shifted - ROUND;
    let quadrant = shifted.to_bits();
    let r = (x - k * PIO2_HI) - k * PIO2_LO;
    // Estrin's scheme: shallow dependency chains instead of Horner's.
    let z = r * r;
    let z2 = z * z;
    let z4 = z2 * z2;
    let ps = (S1 + z * S2) + z2 * (S3 + z * S4) + z4 * (S5 + z * S6);
    let pc = (C1 + z * C2) + z2 * (C3 + z * C4) + z4 * (C5 + z * C6);
    let s = r + r * z * ps;
    let c = 1.0 - 0.5 * z + z2 * pc;
    // The quadrant without a jump (random angles would mispredict it):
    // odd quadrants swap sine and cosine, quadrants 2 and 3 negate the
    // sine, 1 and 2 the cosine; done on the bits.
    let swap = 0u64.wrapping_sub(quadrant & 1);
    let (sb, cb) = (s.to_bits(), c.to_bits());
    let sin = (sb & !swap) | (cb & swap);
    let cos = (cb & !swap) | (sb & swap);
    (
        f64::from_bits(sin ^ ((quadrant & 2) << 62)),
        f64::from_bits(cos ^ (((quadrant + 1) & 2) << 62)),
    )
}

const ATAN_HI: [f64; 4] = [
    4.636_476_090_008_060_935_15e-01,
    std::f64::consts::FRAC_PI_4,
    9.827_937_232_473_290_540_82e-01,
    std::f64::consts::FRAC_PI_2,
];
const ATAN_LO: [f64; 4] = [
    2.269_877_745_296_168_709_24e-17,
    3.061_616_997_868_383_017_93e-17,
    1.390_331_103_123_099_845_16e-17,
    6.123_233_995_736_766_035_87e-17,
];
const AT: [f64; 11] = [
    3.333_333_333_333_293_180_27e-01,
    -1.999_999_999_987_648_324_76e-01,
    1.428_571_427_250_346_637_11e-01,
    -1.111_111_040_546_235_578_80e-01,
    9.090_887_133_436_506_561_96e-02,
    -7.691_876_205_044_829_994_95e-02,
    6.661_073_137_387_531_206_69e-02,
    -5.833_570_133_790_573_486_45e-02,
    4.976_877_994_615_932_360_17e-02,
    -3.653_157_274_421_691_552_70e-02,
    1.628_582_011_536_578_236_23e-02,
];
const PI_LO: f64 = 1.224_646_799_147_353_207_2e-16;

/// `atan x` for `x ≥ 0` (fdlibm's `atan`).
#[inline(always)]
fn atan_pos(x: f64) -> f64 {
    let (id, x) = if x < 0.4375 {
        (usize::MAX, x)
    } else if x < 0.6875 {
        (0, (2.0 * x - 1.0) / (2.0 + x))
    } else if x < 1.1875 {
        (1, (x - 1.0) / (x + 1.0))
    } else if x < 2.4375 {
        (2, (x - 1.5) / (1.0 + 1.5 * x))
    } else {
        (3, -1.0 / x)
    };
    let z = x * x;
    let w = z * z;
    let s1 = z * (AT[0] + w * (AT[2] + w * (AT[4] + w * (AT[6] + w * (AT[8] + w * AT[10])))));
    let s2 = w * (AT[1] + w * (AT[3] + w * (AT[5] + w * (AT[7] + w * AT[9]))));
    if id == usize::MAX {
        x - x * (s1 + s2)
    } else {
        ATAN_HI[id] - ((x * (s1 + s2) - ATAN_LO[id]) - x)
    }
}

/// `atan2(y, x)`, within an ulp or two of the standard library's (which is
/// a libm call); falls back to it for non-finite input and extreme ratios.
#[inline]
pub(crate) fn atan2(y: f64, x: f64) -> f64 {
    let (ax, ay) = (x.abs(), y.abs());
    if !(ax.is_finite() && ay.is_finite())
        || ax == 0.0
        || ay == 0.0
        || ay > ax * 1e15
        || ax > ay * 1e15
    {
        return y.atan2(x);
    }
    let a = atan_pos(ay / ax);
    let a = if x > 0.0 {
        a
    } else {
        std::f64::consts::PI - (a - PI_LO)
    };
    if y < 0.0 {
        -a
    } else {
        a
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

    #[test]
    fn atan2_agrees_with_the_standard_library() {
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let t = i as f64 * 3.1e-5 - 3.2;
            for r in [1e-9, 0.3, 1.0, 7.0, 1e6] {
                let (y, x) = (r * t.sin(), r * t.cos());
                worst = worst.max((super::atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 1e-15, "{worst}");
        for (y, x) in [
            (0.0, -1.0),
            (-0.0, -1.0),
            (1.0, 0.0),
            (0.0, 0.0),
            (1e-300, 1.0),
            (f64::NAN, 1.0),
        ] {
            let (a, b) = (super::atan2(y, x), f64::atan2(y, x));
            assert!(a == b || (a.is_nan() && b.is_nan()));
        }
    }
}
