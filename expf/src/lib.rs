//! `expf` of every element of a slice, with the very bits libm gives one element at a time.
//!
//! Training is deterministic bit for bit (a rerun reproduces the shipped weights byte for
//! byte), so a faster exponential must not round differently from the one the weights were
//! trained with: Rust's `f32::exp`, which is glibc's `expf`. Since 2.28 glibc computes it with
//! ARM's optimized-routines algorithm (a 32-entry table of `2^(i/32)` and a cubic in double
//! precision), and on a CPU with AVX2 and FMA its ifunc picks `__expf_fma`, that C compiled with
//! fused multiply-adds. [`exp_in_place`] runs `__expf_fma`'s instruction sequence (read off its
//! disassembly: which products are fused, which are not) on eight lanes at once, and gives glibc's
//! `+0` below `log(2^-150)` (masked attention scores, confident mask logits); a chunk with a NaN,
//! an infinity, an overflow or a value in the band where glibc reports underflow takes libm's own
//! scalar path.
//!
//! Whether the lanes agree with this process's libm is checked once, at first use, on probe
//! values spread over every exponent ([`simd_matches_libm`]); on another libm, or a CPU without
//! AVX2 and FMA, [`exp_in_place`] is the scalar loop. The equality over all 2^32 inputs is checked
//! by `cargo run --release -p avery-expf --example exhaustive`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

/// Off: [`exp_in_place`] is the scalar loop whatever the CPU (benchmarks time one against the
/// other in one process).
static LANES_WANTED: AtomicBool = AtomicBool::new(true);

/// Lets [`exp_in_place`] use the lanes where they match libm (`true`, the default) or never.
pub fn set_lanes_wanted(on: bool) {
    LANES_WANTED.store(on, Ordering::Relaxed);
}

/// Whether [`exp_in_place`] may use the lanes ([`set_lanes_wanted`]).
pub fn lanes_wanted() -> bool {
    LANES_WANTED.load(Ordering::Relaxed)
}

/// `x.exp()` for every element, in place: the same bits as the scalar loop.
pub fn exp_in_place(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if lanes_wanted() && simd_matches_libm() {
        // SAFETY: `simd_matches_libm` is true only where AVX2 and FMA were detected at run time.
        unsafe { x86::exp_in_place(xs) };
        return;
    }
    scalar_exp_in_place(xs);
}

/// libm's `expf` one element at a time (the reference, and the fallback).
pub fn scalar_exp_in_place(xs: &mut [f32]) {
    for x in xs {
        *x = x.exp();
    }
}

/// Whether [`exp_in_place`] runs eight lanes at a time here: the CPU has AVX2 and FMA and the lanes
/// gave libm's bits on every probe value (decided once per process).
pub fn simd_matches_libm() -> bool {
    static MATCHES: OnceLock<bool> = OnceLock::new();
    *MATCHES.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            let probes = probe_values();
            let mut lanes = probes.clone();
            // SAFETY: AVX2 and FMA were just detected.
            unsafe { x86::exp_in_place(&mut lanes) };
            let mut reference = probes;
            scalar_exp_in_place(&mut reference);
            return lanes
                .iter()
                .zip(&reference)
                .all(|(a, b)| a.to_bits() == b.to_bits());
        }
        false
    })
}

/// Values the lanes must get right before they are trusted: a stride through all 2^32 bit
/// patterns (every sign and exponent, NaNs and infinities included) and a dense sweep of the
/// range the algorithm computes, `|x| < 88`, where the table index and the cubic's rounding vary.
pub fn probe_values() -> Vec<f32> {
    let mut v: Vec<f32> = (0..1u64 << 16)
        .map(|i| f32::from_bits((i * 65_537) as u32))
        .collect();
    v.extend((0..1 << 15).map(|i| -104.0 + 193.0 * i as f32 / (1 << 15) as f32));
    v.extend([
        0.0,
        -0.0,
        88.0,
        -88.0,
        87.99999,
        -87.99999,
        88.72283,
        88.72284,
        -103.27892,
        -103.27893,
        -103.97207,
        -103.97208,
        -1e9,
        -f32::MAX,
    ]);
    v.extend([
        f32::MIN_POSITIVE,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
    ]);
    v
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// glibc's `__exp2f_data.tab`: `bits(2^(i/32)) - (i << 47)`.
    static TABLE: [u64; 32] = [
        0x3ff0000000000000,
        0x3fefd9b0d3158574,
        0x3fefb5586cf9890f,
        0x3fef9301d0125b51,
        0x3fef72b83c7d517b,
        0x3fef54873168b9aa,
        0x3fef387a6e756238,
        0x3fef1e9df51fdee1,
        0x3fef06fe0a31b715,
        0x3feef1a7373aa9cb,
        0x3feedea64c123422,
        0x3feece086061892d,
        0x3feebfdad5362a27,
        0x3feeb42b569d4f82,
        0x3feeab07dd485429,
        0x3feea47eb03a5585,
        0x3feea09e667f3bcd,
        0x3fee9f75e8ec5f74,
        0x3feea11473eb0187,
        0x3feea589994cce13,
        0x3feeace5422aa0db,
        0x3feeb737b0cdc5e5,
        0x3feec49182a3f090,
        0x3feed503b23e255d,
        0x3feee89f995ad3ad,
        0x3feeff76f2fb5e47,
        0x3fef199bdd85529c,
        0x3fef3720dcef9069,
        0x3fef5818dcfba487,
        0x3fef7c97337b9b5f,
        0x3fefa4afa2a490da,
        0x3fefd0765b6e4540,
    ];
    /// `32 / ln 2`, the shift that rounds to an integer, and the cubic's coefficients scaled by
    /// powers of 32, as in `__exp2f_data`.
    const INV_LN2_N: f64 = f64::from_bits(0x4047_1547_652b_82fe); // 0x1.71547652b82fep+5
    const SHIFT: f64 = f64::from_bits(0x4338_0000_0000_0000); // 0x1.8p+52
    const C0: f64 = f64::from_bits(0x3ebc_6af8_4b91_2394); // 0x1.c6af84b912394p-5 / 32^3
    const C1: f64 = f64::from_bits(0x3f2e_bfce_50fa_c4f3); // 0x1.ebfce50fac4f3p-3 / 32^2
    const C2: f64 = f64::from_bits(0x3f96_2e42_ff0c_52d6); // 0x1.62e42ff0c52d6p-1 / 32

    /// Four lanes of `__expf_fma` for `|x| < 88`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp4(x: __m128) -> __m128 {
        let xd = _mm256_cvtps_pd(x);
        let inv = _mm256_set1_pd(INV_LN2_N);
        let shift = _mm256_set1_pd(SHIFT);
        // kd = round(x N / ln 2) through the shift, the product fused with the add.
        let kd = _mm256_fmadd_pd(inv, xd, shift);
        let ki = _mm256_castpd_si256(kd);
        let kd = _mm256_sub_pd(kd, shift);
        // r = x N / ln 2 - kd, fused.
        let r = _mm256_fmsub_pd(inv, xd, kd);
        // The table by four scalar loads: on AMD's Zen a gather costs more than the rest of
        // the lane's arithmetic.
        let mut ks = [0u64; 4];
        // SAFETY: `ks` holds four u64, an unaligned store.
        unsafe { _mm256_storeu_si256(ks.as_mut_ptr().cast::<__m256i>(), ki) };
        let entry = |k: u64| TABLE[(k & 31) as usize] as i64;
        let t = _mm256_set_epi64x(entry(ks[3]), entry(ks[2]), entry(ks[1]), entry(ks[0]));
        let s = _mm256_castsi256_pd(_mm256_add_epi64(t, _mm256_slli_epi64::<47>(ki)));
        let z = _mm256_fmadd_pd(r, _mm256_set1_pd(C0), _mm256_set1_pd(C1));
        let r2 = _mm256_mul_pd(r, r);
        let y = _mm256_fmadd_pd(r, _mm256_set1_pd(C2), _mm256_set1_pd(1.0));
        let y = _mm256_fmadd_pd(z, r2, y);
        _mm256_cvtpd_ps(_mm256_mul_pd(y, s))
    }

    /// glibc computes `x` in `[log 2^-149, log 2^128]` by the table and the cubic (for `|x| >= 88`
    /// after its special cases) and returns `+0` below `log 2^-150`, `-inf` included.
    const ORDINARY_LO: f32 = f32::from_bits(0xc2ce_8ecf); // -0x1.9d1d9ep6
    const ORDINARY_HI: f32 = f32::from_bits(0x42b1_7217); // 0x1.62e42ep6
    const ZERO_BELOW: f32 = f32::from_bits(0xc2cf_f1b4); // -0x1.9fe368p6

    /// `exp` of four lanes, when each is ordinary or gives `+0`; `None` when any must take
    /// libm's path (NaN, `+inf`, overflow, the band where glibc reports underflow).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp4_or_none(x: __m128) -> Option<__m128> {
        let ordinary = _mm_and_ps(
            _mm_cmp_ps::<_CMP_GE_OQ>(x, _mm_set1_ps(ORDINARY_LO)),
            _mm_cmp_ps::<_CMP_LE_OQ>(x, _mm_set1_ps(ORDINARY_HI)),
        );
        let zero = _mm_cmp_ps::<_CMP_LT_OQ>(x, _mm_set1_ps(ZERO_BELOW));
        if _mm_movemask_ps(_mm_or_ps(ordinary, zero)) != 0xf {
            return None;
        }
        // The zero lanes computed garbage from their (finite or infinite) inputs; clear them.
        Some(_mm_andnot_ps(zero, exp4(x)))
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn exp_in_place(xs: &mut [f32]) {
        let mut chunks = xs.chunks_exact_mut(8);
        for chunk in &mut chunks {
            // SAFETY: a chunk holds 8 floats; unaligned loads and stores.
            let (lo, hi) = unsafe {
                (
                    _mm_loadu_ps(chunk.as_ptr()),
                    _mm_loadu_ps(chunk.as_ptr().add(4)),
                )
            };
            let (Some(lo), Some(hi)) = (exp4_or_none(lo), exp4_or_none(hi)) else {
                super::scalar_exp_in_place(chunk);
                continue;
            };
            // SAFETY: as the loads.
            unsafe {
                _mm_storeu_ps(chunk.as_mut_ptr(), lo);
                _mm_storeu_ps(chunk.as_mut_ptr().add(4), hi);
            }
        }
        super::scalar_exp_in_place(chunks.into_remainder());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(values: &[f32]) {
        let mut got = values.to_vec();
        exp_in_place(&mut got);
        for (&v, g) in values.iter().zip(&got) {
            assert_eq!(
                g.to_bits(),
                v.exp().to_bits(),
                "exp({v:e}) = {g:e}, libm {:e}",
                v.exp()
            );
        }
    }

    #[test]
    fn every_probe_and_a_stride_through_every_float_give_libms_bits() {
        check(&probe_values());
        // A second stride, offset from the probes' so it tests values the check never saw.
        let stride: Vec<f32> = (0..1u64 << 20)
            .map(|i| f32::from_bits((i * 4093 + 7) as u32))
            .collect();
        check(&stride);
    }

    #[test]
    fn slices_of_every_length_keep_their_tails() {
        for n in 0..40 {
            let values: Vec<f32> = (0..n).map(|i| i as f32 * 0.37 - 5.0).collect();
            check(&values);
        }
        // Special lanes inside a chunk of ordinary ones.
        check(&[1.0, 2.0, 100.0, -3.0, f32::NAN, 0.5, -200.0, 7.0, 88.0, 1.5]);
        // Chunks the lanes take whole: ordinary values beside ones that give +0.
        check(&[
            -1e9,
            0.5,
            f32::NEG_INFINITY,
            -104.0,
            3.0,
            -150.0,
            -90.0,
            88.5,
            -1.0,
            -103.0,
            -f32::MAX,
            2.0,
            -0.0,
            0.0,
            -1e-30,
            60.0,
        ]);
    }

    #[test]
    fn the_lanes_are_in_use_where_the_cpu_allows() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && cfg!(target_env = "gnu")
        {
            assert!(
                simd_matches_libm(),
                "AVX2 + FMA and glibc, yet the lanes disagree with libm's expf"
            );
        }
    }
}
