//! The AVX2 + FMA dense kernel and a vectorised ELU.

use super::kernel::{Act, Dense, LANES};
use std::arch::x86_64::*;

/// # Safety
/// The CPU must have AVX2 and FMA; `x` has `d.n_in` values, `y` room for `d.n_out`
/// rounded up to 8.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dense(d: &Dense, x: &[f32], y: &mut [f32]) {
    d.blocks(y, |w, b, out, width| {
        let (w, b, out) = (
            w.as_ptr().cast::<f32>(),
            b.as_ptr().cast::<f32>(),
            out.as_mut_ptr(),
        );
        // SAFETY: `w` covers `n_in * width` lanes, `b` and `out` `width` lanes (the bias and
        // `y` are padded to whole lanes); the caller guarantees the features.
        unsafe {
            match width {
                4 => block::<4>(w, x, b, out, d.act),
                3 => block::<3>(w, x, b, out, d.act),
                2 => block::<2>(w, x, b, out, d.act),
                _ => block::<1>(w, x, b, out, d.act),
            }
        }
    });
}

/// One block of `R` lanes: for each input, broadcast it and multiply-add the block's
/// weights; two sets of accumulators (even and odd inputs) hide the FMA latency.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn block<const R: usize>(
    w: *const f32,
    x: &[f32],
    bias: *const f32,
    out: *mut f32,
    act: Act,
) {
    // SAFETY (whole body): loads stay inside the `x.len() * R` lanes of `w` (32-byte
    // aligned: `Lane`), `R` lanes of `bias` and `out`, as `dense` guarantees.
    unsafe {
        let mut even = [_mm256_setzero_ps(); R];
        let mut odd = [_mm256_setzero_ps(); R];
        let n = x.len();
        let mut k = 0;
        while k + 2 <= n {
            let x0 = _mm256_set1_ps(*x.get_unchecked(k));
            let x1 = _mm256_set1_ps(*x.get_unchecked(k + 1));
            let w0 = w.add(k * R * LANES);
            let w1 = w.add((k + 1) * R * LANES);
            for r in 0..R {
                even[r] = _mm256_fmadd_ps(x0, _mm256_load_ps(w0.add(r * LANES)), even[r]);
                odd[r] = _mm256_fmadd_ps(x1, _mm256_load_ps(w1.add(r * LANES)), odd[r]);
            }
            k += 2;
        }
        if k < n {
            let x0 = _mm256_set1_ps(*x.get_unchecked(k));
            let w0 = w.add(k * R * LANES);
            for r in 0..R {
                even[r] = _mm256_fmadd_ps(x0, _mm256_load_ps(w0.add(r * LANES)), even[r]);
            }
        }
        for r in 0..R {
            let s = _mm256_add_ps(
                _mm256_add_ps(even[r], odd[r]),
                _mm256_load_ps(bias.add(r * LANES)),
            );
            match act {
                Act::Identity => _mm256_storeu_ps(out.add(r * LANES), s),
                Act::Relu => {
                    // maxps returns its second operand when either is NaN: NaN stays NaN.
                    _mm256_storeu_ps(out.add(r * LANES), _mm256_max_ps(_mm256_setzero_ps(), s))
                }
                Act::Elu(alpha) => _mm256_storeu_ps(out.add(r * LANES), elu(s, alpha)),
                other => {
                    let mut v = [0f32; LANES];
                    _mm256_storeu_ps(v.as_mut_ptr(), s);
                    for (j, v) in v.iter().enumerate() {
                        *out.add(r * LANES + j) = other.scalar(*v);
                    }
                }
            }
        }
    }
}

/// ELU on 8 lanes: `x` where `x > 0` or NaN (a NaN must reach the output), else
/// `alpha (e^x - 1)`.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn elu(x: __m256, alpha: f32) -> __m256 {
    let zero = _mm256_setzero_ps();
    let neg = _mm256_min_ps(x, zero);
    let em1 = _mm256_sub_ps(exp(neg), _mm256_set1_ps(1.0));
    // "Not <= 0", unordered: true for NaN lanes, which then keep `x`.
    let positive = _mm256_cmp_ps::<_CMP_NLE_UQ>(x, zero);
    _mm256_blendv_ps(_mm256_mul_ps(_mm256_set1_ps(alpha), em1), x, positive)
}

/// `e^x` for `x <= 0` on 8 lanes (Cephes' single-precision polynomial, about 1 ulp;
/// below -87.3 the result is the smallest normal, i.e. `e^x - 1` is -1 to f32 precision).
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) fn exp(x: __m256) -> __m256 {
    let x = _mm256_max_ps(x, _mm256_set1_ps(-87.3));
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm256_set1_ps(1.987_569_2e-4);
    for c in [
        1.398_2e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        0.5,
    ] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let r2 = _mm256_mul_ps(r, r);
    let e = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
    let pow2 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_cvtps_epi32(n),
        _mm256_set1_epi32(127),
    )));
    _mm256_mul_ps(e, pow2)
}
