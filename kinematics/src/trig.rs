//! A fast sine–cosine pair for joint angles (a table of 128 points on the circle and short series), a fast atan2 (fdlibm's kernel) and a branch-free atan2 over lanes that the compiler vectorises.
//!
//! `f64::sin_cos` costs about 14 ns here and forward kinematics needs one
//! per joint; this one is several times cheaper and within a few ulp of
//! it for the angles joints take (it falls back to the standard library
//! beyond ±5·10⁴ rad and for non-finite input).

// fdlibm's constants are digit for digit, so they can be checked against
// the source; the table's are Python's shortest round trip.
#![allow(clippy::excessive_precision)]

use std::f64::consts::{FRAC_1_PI, FRAC_1_SQRT_2};

/// π/2 split in two (fdlibm's `pio2_1`, `pio2_1t`); PIO2_HI has 33
/// significant bits.
const PIO2_HI: f64 = 1.570_796_326_734_125_614_17;
const PIO2_LO: f64 = 6.077_100_506_506_192_249_32e-11;
/// π/64 the same way (a power-of-two scaling, exact): k·PIO64_HI is exact
/// for |k| < 2²⁰, that is |x| < 5·10⁴.
const PIO64_HI: f64 = PIO2_HI / 32.0;
const PIO64_LO: f64 = PIO2_LO / 32.0;

/// `[sin(kπ/64), cos(kπ/64)]` for k = 0..128, the nearest doubles, from a
/// 70-digit decimal Taylor series (the zeros and ±1 exact).
#[rustfmt::skip]
const TABLE: [[f64; 2]; 128] = [
    [0.0, 1.0],
    [0.049067674327418015, 0.9987954562051724],
    [0.0980171403295606, 0.9951847266721969],
    [0.14673047445536175, 0.989176509964781],
    [0.19509032201612828, 0.9807852804032304],
    [0.2429801799032639, 0.970031253194544],
    [0.2902846772544624, 0.9569403357322088],
    [0.33688985339222005, 0.9415440651830208],
    [0.3826834323650898, 0.9238795325112867],
    [0.4275550934302821, 0.9039892931234433],
    [0.47139673682599764, 0.881921264348355],
    [0.5141027441932218, 0.8577286100002721],
    [0.5555702330196022, 0.8314696123025452],
    [0.5956993044924334, 0.8032075314806449],
    [0.6343932841636455, 0.773010453362737],
    [0.6715589548470184, 0.7409511253549591],
    [FRAC_1_SQRT_2, FRAC_1_SQRT_2],
    [0.7409511253549591, 0.6715589548470184],
    [0.773010453362737, 0.6343932841636455],
    [0.8032075314806449, 0.5956993044924334],
    [0.8314696123025452, 0.5555702330196022],
    [0.8577286100002721, 0.5141027441932218],
    [0.881921264348355, 0.47139673682599764],
    [0.9039892931234433, 0.4275550934302821],
    [0.9238795325112867, 0.3826834323650898],
    [0.9415440651830208, 0.33688985339222005],
    [0.9569403357322088, 0.2902846772544624],
    [0.970031253194544, 0.2429801799032639],
    [0.9807852804032304, 0.19509032201612828],
    [0.989176509964781, 0.14673047445536175],
    [0.9951847266721969, 0.0980171403295606],
    [0.9987954562051724, 0.049067674327418015],
    [1.0, 0.0],
    [0.9987954562051724, -0.049067674327418015],
    [0.9951847266721969, -0.0980171403295606],
    [0.989176509964781, -0.14673047445536175],
    [0.9807852804032304, -0.19509032201612828],
    [0.970031253194544, -0.2429801799032639],
    [0.9569403357322088, -0.2902846772544624],
    [0.9415440651830208, -0.33688985339222005],
    [0.9238795325112867, -0.3826834323650898],
    [0.9039892931234433, -0.4275550934302821],
    [0.881921264348355, -0.47139673682599764],
    [0.8577286100002721, -0.5141027441932218],
    [0.8314696123025452, -0.5555702330196022],
    [0.8032075314806449, -0.5956993044924334],
    [0.773010453362737, -0.6343932841636455],
    [0.7409511253549591, -0.6715589548470184],
    [FRAC_1_SQRT_2, -FRAC_1_SQRT_2],
    [0.6715589548470184, -0.7409511253549591],
    [0.6343932841636455, -0.773010453362737],
    [0.5956993044924334, -0.8032075314806449],
    [0.5555702330196022, -0.8314696123025452],
    [0.5141027441932218, -0.8577286100002721],
    [0.47139673682599764, -0.881921264348355],
    [0.4275550934302821, -0.9039892931234433],
    [0.3826834323650898, -0.9238795325112867],
    [0.33688985339222005, -0.9415440651830208],
    [0.2902846772544624, -0.9569403357322088],
    [0.2429801799032639, -0.970031253194544],
    [0.19509032201612828, -0.9807852804032304],
    [0.14673047445536175, -0.989176509964781],
    [0.0980171403295606, -0.9951847266721969],
    [0.049067674327418015, -0.9987954562051724],
    [0.0, -1.0],
    [-0.049067674327418015, -0.9987954562051724],
    [-0.0980171403295606, -0.9951847266721969],
    [-0.14673047445536175, -0.989176509964781],
    [-0.19509032201612828, -0.9807852804032304],
    [-0.2429801799032639, -0.970031253194544],
    [-0.2902846772544624, -0.9569403357322088],
    [-0.33688985339222005, -0.9415440651830208],
    [-0.3826834323650898, -0.9238795325112867],
    [-0.4275550934302821, -0.9039892931234433],
    [-0.47139673682599764, -0.881921264348355],
    [-0.5141027441932218, -0.8577286100002721],
    [-0.5555702330196022, -0.8314696123025452],
    [-0.5956993044924334, -0.8032075314806449],
    [-0.6343932841636455, -0.773010453362737],
    [-0.6715589548470184, -0.7409511253549591],
    [-FRAC_1_SQRT_2, -FRAC_1_SQRT_2],
    [-0.7409511253549591, -0.6715589548470184],
    [-0.773010453362737, -0.6343932841636455],
    [-0.8032075314806449, -0.5956993044924334],
    [-0.8314696123025452, -0.5555702330196022],
    [-0.8577286100002721, -0.5141027441932218],
    [-0.881921264348355, -0.47139673682599764],
    [-0.9039892931234433, -0.4275550934302821],
    [-0.9238795325112867, -0.3826834323650898],
    [-0.9415440651830208, -0.33688985339222005],
    [-0.9569403357322088, -0.2902846772544624],
    [-0.970031253194544, -0.2429801799032639],
    [-0.9807852804032304, -0.19509032201612828],
    [-0.989176509964781, -0.14673047445536175],
    [-0.9951847266721969, -0.0980171403295606],
    [-0.9987954562051724, -0.049067674327418015],
    [-1.0, 0.0],
    [-0.9987954562051724, 0.049067674327418015],
    [-0.9951847266721969, 0.0980171403295606],
    [-0.989176509964781, 0.14673047445536175],
    [-0.9807852804032304, 0.19509032201612828],
    [-0.970031253194544, 0.2429801799032639],
    [-0.9569403357322088, 0.2902846772544624],
    [-0.9415440651830208, 0.33688985339222005],
    [-0.9238795325112867, 0.3826834323650898],
    [-0.9039892931234433, 0.4275550934302821],
    [-0.881921264348355, 0.47139673682599764],
    [-0.8577286100002721, 0.5141027441932218],
    [-0.8314696123025452, 0.5555702330196022],
    [-0.8032075314806449, 0.5956993044924334],
    [-0.773010453362737, 0.6343932841636455],
    [-0.7409511253549591, 0.6715589548470184],
    [-FRAC_1_SQRT_2, FRAC_1_SQRT_2],
    [-0.6715589548470184, 0.7409511253549591],
    [-0.6343932841636455, 0.773010453362737],
    [-0.5956993044924334, 0.8032075314806449],
    [-0.5555702330196022, 0.8314696123025452],
    [-0.5141027441932218, 0.8577286100002721],
    [-0.47139673682599764, 0.881921264348355],
    [-0.4275550934302821, 0.9039892931234433],
    [-0.3826834323650898, 0.9238795325112867],
    [-0.33688985339222005, 0.9415440651830208],
    [-0.2902846772544624, 0.9569403357322088],
    [-0.2429801799032639, 0.970031253194544],
    [-0.19509032201612828, 0.9807852804032304],
    [-0.14673047445536175, 0.989176509964781],
    [-0.0980171403295606, 0.9951847266721969],
    [-0.049067674327418015, 0.9987954562051724],
];

/// `(sin x, cos x)`.
///
/// `x = k·π/64 + r` with k the nearest integer and |r| ≤ π/128; then
/// `sin x = sₖ·cos r + cₖ·sin r` and `cos x = cₖ·cos r − sₖ·sin r` with
/// `sₖ, cₖ` from the table. At |r| ≤ π/128 the series need only three
/// terms past the first (the next is below 10⁻¹⁷ of the result), so this
/// is about 25 operations, one table load and no quadrant logic: the table
/// covers the whole circle (k mod 128). fdlibm's kernels needed degree-13
/// and -14 polynomials on |r| ≤ π/4 and a quadrant fix-up.
#[inline(always)]
pub(crate) fn sin_cos(x: f64) -> (f64, f64) {
    if x.is_nan() || x.abs() >= 5e4 {
        return x.sin_cos();
    }
    // Round to the nearest k without `f64::round` (a libm call on
    // baseline x86-64) and without a float-to-integer cast (saturating in
    // Rust, so several instructions): adding 1.5·2⁵² leaves no fraction
    // bits, so the sum is rounded to an integer whose low bits are k mod
    // 128 (1.5·2⁵² is a multiple of 128), and subtracting it again gives k
    // exactly. |64·x/π| < 2²⁰ here, far inside the trick's range.
    const ROUND: f64 = 6_755_399_441_055_744.0;
    let shifted = x * (64.0 * FRAC_1_PI) + ROUND;
    let k = shifted - ROUND;
    let [sk, ck] = TABLE[(shifted.to_bits() & 127) as usize];
    let r = (x - k * PIO64_HI) - k * PIO64_LO;
    let z = r * r;
    let sin_r = r + r * z * (-1.0 / 6.0 + z * (1.0 / 120.0 - z * (1.0 / 5040.0)));
    // cos r − 1, kept apart from the 1 so that its digits survive.
    let cos_r_1 = z * (-0.5 + z * (1.0 / 24.0 - z * (1.0 / 720.0)));
    (
        sk + (sk * cos_r_1 + ck * sin_r),
        ck + (ck * cos_r_1 - sk * sin_r),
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

/// fdlibm's atan series of `x` (|x| < 7/16): `atan x = x − x·series(x)`.
#[inline(always)]
fn atan_series(x: f64) -> f64 {
    let z = x * x;
    let w = z * z;
    let s1 = z * (AT[0] + w * (AT[2] + w * (AT[4] + w * (AT[6] + w * (AT[8] + w * AT[10])))));
    let s2 = w * (AT[1] + w * (AT[3] + w * (AT[5] + w * (AT[7] + w * AT[9]))));
    s1 + s2
}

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
    let s = atan_series(x);
    if id == usize::MAX {
        x - x * s
    } else {
        ATAN_HI[id] - ((x * s - ATAN_LO[id]) - x)
    }
}

/// `atan2(y, x)`, within an ulp or two of the standard library's (which is
/// a libm call); falls back to it for non-finite input and extreme ratios.
/// Always inlined: a call spills every live floating-point register (the
/// x86-64 ABI keeps none across calls), and the closed form calls it
/// about 20 times with many values live.
#[inline(always)]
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

/// tan(π/8): above it (in the first octant) the reduction turns by π/4.
const TAN_PI_8: f64 = 0.414_213_562_373_095_048_8;
/// π/4 in two parts: `PIO4_HI` has 33 significant bits, so `k·PIO4_HI`
/// is exact for the whole `k` of [`atan2_lanes`] (0 to 4).
const PIO4_HI: f64 = PIO2_HI / 2.0;
const PIO4_LO: f64 = PIO2_LO / 2.0;
/// Above this either component falls back to the standard library (so
/// that `a + b` in the reduction cannot overflow), as does NaN.
const LANES_MAX: f64 = 1e300;
/// The least positive double (subnormal).
const TINY: f64 = 5e-324;

/// `atan2(y[i], x[i])` for every lane, without a branch per lane, written
/// so that the compiler evaluates two lanes per SSE2 instruction (baseline
/// x86-64). Within 2 ulp of the standard library's (the tests measure it
/// over quadrants, axes, signed zeros, tiny and huge magnitudes), with the
/// same signed zeros and ±π; a batch with a non-finite component or one
/// above 10³⁰⁰ falls back to the standard library for those lanes.
///
/// The octant is reduced by comparisons: with `a = min(|x|, |y|)` and
/// `b = max(|x|, |y|)`, `atan(a/b)` is `atan(a/b)` below tan(π/8) and
/// `π/4 + atan((a − b)/(a + b))` above (one division either way), so the
/// kernel only sees |u| ≤ tan(π/8), inside the range of fdlibm's degree-11
/// atan polynomial ([`AT`], |u| < 7/16). The quadrant then makes the
/// result `k·π/4 ± atan(u)` for a whole `k` from 0 to 4, added in two parts
/// so that the constant's rounding stays below the last bit, and the sign
/// is y's (atan2 is odd in y, signed zeros included).
#[inline(always)]
pub(crate) fn atan2_lanes<const N: usize>(y: [f64; N], x: [f64; N]) -> [f64; N] {
    let mut out = [0.0; N];
    let mut ok = true;
    for i in 0..N {
        let (ay, ax) = (y[i].abs(), x[i].abs());
        let swap = ay > ax;
        let a = if swap { ax } else { ay };
        let b = if swap { ay } else { ax };
        // b is the larger magnitude, and NaN if x is (a NaN y makes a and
        // the result NaN, as the standard library's): one test for every
        // lane that falls back.
        ok &= b <= LANES_MAX;
        let kb = if a > TAN_PI_8 * b { 1.0 } else { 0.0 };
        // (a − b)/(a + b) or a/b, blended by arithmetic (kb·b is b or 0,
        // exactly): as a select of two quotients the compiler would take
        // both divisions. b = 0 only at the origin (a = 0 too): the least
        // double instead (below any other b) makes u = 0.
        let num = a - kb * b;
        let den = b + kb * a;
        let den = if den < TINY { TINY } else { den };
        let u = num / den;
        // The first octant's angle is kb·π/4 + atan(u); the second's
        // π/2 − that; across the y axis (x's sign bit) π − that.
        let (k1, s1) = if swap { (2.0 - kb, -1.0) } else { (kb, 1.0) };
        let xs = 1.0f64.copysign(x[i]);
        let k = 2.0 - xs * (2.0 - k1);
        let v = (xs * s1) * u;
        let atan_v = v - v * atan_series(v);
        let r = k * PIO4_HI + (k * PIO4_LO + atan_v);
        out[i] = r.copysign(y[i]);
    }
    if !ok {
        lanes_fall_back(&y, &x, &mut out);
    }
    out
}

/// The lanes [`atan2_lanes`] leaves to the standard library. Out of line
/// and cold: the closed form inlines a batch per pass, and the fall-back
/// (non-finite or huge input, never on a reachable pose) would otherwise
/// be copied into each.
#[cold]
#[inline(never)]
fn lanes_fall_back(y: &[f64], x: &[f64], out: &mut [f64]) {
    for ((o, &y), &x) in out.iter_mut().zip(y).zip(x) {
        if !(y.abs() <= LANES_MAX && x.abs() <= LANES_MAX) {
            *o = y.atan2(x);
        }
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

    /// Units in the last place of `reference` by which `got` is off.
    fn ulps(got: f64, reference: f64) -> f64 {
        if got == reference {
            return 0.0;
        }
        let r = reference.abs();
        // The spacing of doubles at `reference` (2⁻¹⁰⁷⁴ among subnormals).
        let ulp = if r < f64::MIN_POSITIVE {
            f64::from_bits(1)
        } else {
            f64::from_bits(r.to_bits() & 0x7ff0_0000_0000_0000) * f64::EPSILON
        };
        (got - reference).abs() / ulp
    }

    /// Every lane of a batch of four against the standard library; the
    /// worst error in ulp.
    fn lanes_against_std(pairs: &[(f64, f64)]) -> f64 {
        let mut worst: f64 = 0.0;
        for chunk in pairs.chunks(4) {
            let mut y = [0.5; 4];
            let mut x = [0.25; 4];
            for (i, &(a, b)) in chunk.iter().enumerate() {
                (y[i], x[i]) = (a, b);
            }
            let got = super::atan2_lanes(y, x);
            for i in 0..chunk.len() {
                let want = y[i].atan2(x[i]);
                if want.is_nan() {
                    assert!(got[i].is_nan(), "atan2({}, {}) = {}", y[i], x[i], got[i]);
                    continue;
                }
                // Same sign, zeros included.
                assert_eq!(
                    got[i].is_sign_negative(),
                    want.is_sign_negative(),
                    "atan2({:e}, {:e}): {:e} against {:e}",
                    y[i],
                    x[i],
                    got[i],
                    want
                );
                let e = ulps(got[i], want);
                assert!(
                    e <= 2.0,
                    "atan2({:e}, {:e}): {:e} against {:e} ({e} ulp)",
                    y[i],
                    x[i],
                    got[i],
                    want
                );
                worst = worst.max(e);
            }
        }
        worst
    }

    #[test]
    fn atan2_lanes_is_within_2_ulp_of_the_standard_library() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut pairs = Vec::new();
        // Around the circle at several radii, through every octant and
        // both sides of each reduction's switch points.
        for i in 0..100_000 {
            let t = i as f64 * 6.4e-5 - 3.2;
            for r in [1e-300, 1e-9, 0.3, 1.0, 7.0, 1e6, 1e299] {
                pairs.push((r * t.sin(), r * t.cos()));
            }
        }
        // Random components, random signs, magnitudes from 1e-310
        // (subnormal) to 1e300 and ratios up to 10³⁰⁰ either way.
        for _ in 0..400_000 {
            let m = |rng: &mut rand_chacha::ChaCha8Rng| {
                let e: f64 = rng.random_range(-310.0..300.0);
                let s = if rng.random::<bool>() { 1.0 } else { -1.0 };
                s * rng.random_range(1.0..10.0) * 10f64.powf(e)
            };
            pairs.push((m(&mut rng), m(&mut rng)));
            // Nearly equal magnitudes (the second reduction's a − b).
            let a: f64 = rng.random_range(-1.0..1.0);
            pairs.push((a, a * (1.0 + rng.random_range(-1e-6..1e-6))));
            pairs.push((a * rng.random_range(0.41..0.42), -a));
        }
        // Axes, signed zeros, the origin, the diagonals, extremes and the
        // fall-backs (non-finite, above 10³⁰⁰).
        let specials = [
            0.0,
            -0.0,
            1.0,
            -1.0,
            f64::from_bits(1),
            -f64::from_bits(1),
            f64::MIN_POSITIVE,
            1e300,
            -1e300,
            1e301,
            f64::MAX,
            -f64::MAX,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        for &y in &specials {
            for &x in &specials {
                pairs.push((y, x));
            }
        }
        let worst = lanes_against_std(&pairs);
        eprintln!("worst {worst} ulp over {} pairs", pairs.len());
        assert!(worst <= 2.0, "{worst}");
        // The zeros and ±π exactly as the standard library gives them.
        for (y, x) in [
            (0.0, 1.0),
            (-0.0, 1.0),
            (0.0, -1.0),
            (-0.0, -1.0),
            (0.0, -0.0),
            (-0.0, 0.0),
        ] {
            let got = super::atan2_lanes([y], [x])[0];
            assert_eq!(got.to_bits(), y.atan2(x).to_bits(), "atan2({y}, {x})");
        }
        assert_eq!(
            super::atan2_lanes([1.0], [1.0])[0],
            std::f64::consts::FRAC_PI_4
        );
        assert_eq!(
            super::atan2_lanes([1.0], [0.0])[0],
            std::f64::consts::FRAC_PI_2
        );
    }
}
