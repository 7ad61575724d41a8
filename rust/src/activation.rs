//! A vectorized tanh, accurate to a few units in the last place.
//!
//! The forward pass of the paper's nets spends more time in tanh than in its products when
//! tanh comes from the C library (about half of `log_prob`'s time in a profile of the Swimmer
//! net). This one evaluates, without branches so
//! that the compiler vectorizes the loop,
//! - for |x| < 0.625, Cephes' rational form x + x·z·P(z)/Q(z) with z = x²;
//! - otherwise 1 − 2/(e^{2|x|} + 1) with the sign of x, where e^y = 2^k·e^r, |r| ≤ ln2/2, and
//!   e^r is its Taylor series to r¹³ (the first omitted term is below 4e-18), summed by
//!   Estrin's scheme.
//!
//! `rust/tests/activation.rs` bounds its error against the standard library's tanh.

/// Cephes tanh coefficients for |x| < 0.625 (peak relative error about 2.5e-16).
const P: [f64; 3] = [
    -9.643_991_794_250_523e-1,
    -9.928_772_310_019_186e1,
    -1.614_687_684_417_084_5e3,
];
const Q: [f64; 3] = [
    1.128_116_784_916_329_3e2,
    2.235_488_390_601_004_5e3,
    4.844_063_053_251_255e3,
];
/// Beyond this |x|, tanh(x) rounds to ±1 in f64.
const SATURATE: f64 = 22.0;
/// 1.5·2⁵²: adding it rounds a small double to the nearest integer, kept in the low mantissa bits.
const ROUNDER: f64 = 6_755_399_441_055_744.0;
/// ln 2 split in two, the high part with its low 32 bits zero so that k·LN2_HI is exact.
const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
/// 1/i! for i = 0..=13.
const INV_FACT: [f64; 14] = [
    1.0,
    1.0,
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5_040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
    1.0 / 6_227_020_800.0,
];
const LN2_LO: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76);

#[inline(always)]
fn tanh_one(x: f64) -> f64 {
    let a = x.abs().min(SATURATE);
    // Small branch: x + x z P(z) / Q(z), Q monic.
    let z = a * a;
    let p = (P[0] * z + P[1]) * z + P[2];
    let q = ((z + Q[0]) * z + Q[1]) * z + Q[2];
    // Both branches are `base + num / den`; choosing before the division saves one.
    // Large branch: e^{2a} = 2^k e^r.
    let y = 2.0 * a;
    let shifted = y * std::f64::consts::LOG2_E + ROUNDER;
    let k = shifted - ROUNDER;
    let r = (y - k * LN2_HI) - k * LN2_LO;
    // Estrin's scheme for Σ_{i≤13} r^i / i!: the same terms as Horner's rule with a dependency
    // chain of 4 products instead of 13, so that consecutive lanes overlap in the pipeline.
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let pair = |i: usize| INV_FACT[i] + INV_FACT[i + 1] * r;
    let q0 = pair(0) + pair(2) * r2;
    let q1 = pair(4) + pair(6) * r2;
    let q2 = pair(8) + pair(10) * r2;
    let q3 = pair(12);
    let e = (q0 + q1 * r4) + (q2 + q3 * r4) * r8;
    // 2^k from the integer in the low bits of `shifted`; k ≤ 64 here.
    let two_k = f64::from_bits(
        (shifted
            .to_bits()
            .wrapping_sub(ROUNDER.to_bits())
            .wrapping_add(1023))
            << 52,
    );
    let is_small = a < 0.625;
    let base = if is_small { a } else { 1.0 };
    let num = if is_small { a * z * p } else { -2.0 };
    let den = if is_small { q } else { e * two_k + 1.0 };
    let t = (base + num / den).copysign(x);
    // `min` above turned a NaN into 22; give the NaN back so that it is not hidden.
    if x.is_nan() {
        x
    } else {
        t
    }
}

#[inline(always)]
fn tanh_slice_portable(values: &mut [f64]) {
    values.iter_mut().for_each(|v| *v = tanh_one(*v));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn tanh_slice_avx2(values: &mut [f64]) {
    tanh_slice_portable(values);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn tanh_slice_avx512(values: &mut [f64]) {
    tanh_slice_portable(values);
}

/// Replaces every entry of `values` by its tanh. Uses AVX-512 or AVX2 where the CPU has them; all paths
/// do the same operations in the same order (no fused multiply-adds), so they agree bit for bit.
pub fn tanh_in_place(values: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx512() {
        // SAFETY: the CPU supports AVX-512F and what it implies (cpu::has_avx512).
        unsafe { tanh_slice_avx512(values) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { tanh_slice_avx2(values) };
        return;
    }
    tanh_slice_portable(values);
}

/// tanh of one value, as [`tanh_in_place`] computes it.
pub fn tanh(x: f64) -> f64 {
    tanh_one(x)
}

/// The tanh of the importance-weighted correction's passes ([`tanh_fma_in_place`]) for one value.
///
/// One formula over the whole line, with fused multiply-adds: with a = min(|x|, 22) and
/// y = 2a = k ln2 + r (|r| ≤ ln2/2, k an integer), e^y − 1 = 2^k (e^r − 1) + (2^k − 1), where
/// e^r − 1 = r + r² Σ_{i≤11} r^i/(i+2)! (Taylor to r¹³, the first omitted term below 4e-17 of
/// the sum, summed by Estrin's scheme), and tanh a = (e^y − 1) / (e^y − 1 + 2). Against
/// [`tanh_one`] this drops the rational branch and its selects (e^y − 1 has no cancellation
/// near 0, unlike 1 − 2/(e^y + 1)), and fuses every product with its sum: about half the
/// operations, one division kept. Each step rounds once: e^r − 1 to about an ulp relative, the
/// fused 2^k(e^r − 1) + (2^k − 1) once more (the sum is at least 0.41 times its larger term, so
/// the relative error grows at most 2.5-fold), and the quotient's relative error is the
/// numerator's times 2/(e^y + 1) ≤ 1 plus two roundings: a bound of about 5 ulp, 3 ulp
/// measured over a dense sweep (`rust/tests/activation.rs`).
///
/// `f64::mul_add` rounds once on every CPU, so this has the same bits everywhere (with a
/// software fma, and much slower, on CPUs without FMA).
#[inline(always)]
fn tanh_fma_one(x: f64) -> f64 {
    // Not `min`, which needs extra operations to drop a NaN: this keeps it, and every step
    // below carries it to the result.
    let abs = x.abs();
    let a = if SATURATE < abs { SATURATE } else { abs };
    let y = 2.0 * a;
    let shifted = y.mul_add(std::f64::consts::LOG2_E, ROUNDER);
    let k = shifted - ROUNDER;
    let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, y));
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    // Σ_{i≤11} r^i / (i + 2)!, by Estrin's scheme.
    let pair = |i: usize| INV_FACT[i + 3].mul_add(r, INV_FACT[i + 2]);
    let q0 = pair(2).mul_add(r2, pair(0));
    let q1 = pair(6).mul_add(r2, pair(4));
    let q2 = pair(10).mul_add(r2, pair(8));
    let q = q2.mul_add(r8, q1.mul_add(r4, q0));
    let expm1_r = r2.mul_add(q, r);
    // 2^k from the integer in the low bits of `shifted`; 0 ≤ k ≤ 64 here.
    let two_k = f64::from_bits(
        (shifted
            .to_bits()
            .wrapping_sub(ROUNDER.to_bits())
            .wrapping_add(1023))
            << 52,
    );
    let expm1_y = two_k.mul_add(expm1_r, two_k - 1.0);
    (expm1_y / (expm1_y + 2.0)).copysign(x)
}

#[inline(always)]
fn tanh_fma_slice_portable(values: &mut [f64]) {
    values.iter_mut().for_each(|v| *v = tanh_fma_one(*v));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tanh_fma_slice_avx2(values: &mut [f64]) {
    tanh_fma_slice_portable(values);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
fn tanh_fma_slice_avx512(values: &mut [f64]) {
    tanh_fma_slice_portable(values);
}

/// Replaces every entry of `values` by its tanh, by [`tanh_fma`]'s formula: for the passes of
/// `Policy::importance_terms` only, so that every other call keeps [`tanh_in_place`]'s bits.
/// Every path has the same bits (the fused operations round once on every CPU).
pub fn tanh_fma_in_place(values: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx512() {
        // SAFETY: the CPU supports AVX-512F and what it implies (cpu::has_avx512).
        unsafe { tanh_fma_slice_avx512(values) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above.
        unsafe { tanh_fma_slice_avx2(values) };
        return;
    }
    tanh_fma_slice_portable(values);
}

/// tanh of one value, as [`tanh_fma_in_place`] computes it (within about 5 ulp; see there).
pub fn tanh_fma(x: f64) -> f64 {
    tanh_fma_one(x)
}
