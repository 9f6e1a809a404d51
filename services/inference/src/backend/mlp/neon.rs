//! The NEON dense kernel and a vectorised ELU, for aarch64 (the RDKX5's Cortex-A55). NEON is
//! part of the aarch64 baseline: every aarch64 Linux CPU has it, so no runtime check.
//!
//! The same sums in the same order as the AVX2 kernel (even and odd inputs in two sets of
//! accumulators, added at the end, then the bias), in 4-lane registers: a [`LANES`]-wide lane
//! of the packed weights is two of them. It mirrors `avx2.rs` line for line on purpose (the
//! block walk itself is shared, `Dense::blocks`): a kernel generic over an instruction-set
//! trait would hide which instruction runs in the hot loop, which is the one thing a reader
//! of a kernel needs to see, and each file stays checkable against its ISA's manual.

use super::kernel::{Act, Dense, LANES};
use std::arch::aarch64::*;

/// f32 values per NEON register.
const QUAD: usize = 4;

/// `x` has `d.n_in` values, `y` room for `d.n_out` rounded up to [`LANES`]. (Safe to call on
/// any aarch64 CPU: `neon` is in the target's baseline; the attribute lets the intrinsics in.)
#[target_feature(enable = "neon")]
pub(super) fn dense(d: &Dense, x: &[f32], y: &mut [f32]) {
    assert!(x.len() == d.n_in && y.len() >= d.n_out.div_ceil(LANES) * LANES);
    d.blocks(y, |w, b, out, width| {
        let (w, b, out) = (
            w.as_ptr().cast::<f32>(),
            b.as_ptr().cast::<f32>(),
            out.as_mut_ptr(),
        );
        // SAFETY: `w` covers `n_in * width` lanes, `b` and `out` `width` lanes (the bias and
        // `y` are padded to whole lanes): `2 * width` registers each.
        unsafe {
            match width {
                4 => block::<8>(w, x, b, out, d.act),
                3 => block::<6>(w, x, b, out, d.act),
                2 => block::<4>(w, x, b, out, d.act),
                _ => block::<2>(w, x, b, out, d.act),
            }
        }
    });
}

/// One block of `Q` registers: for each input, broadcast it and multiply-add the block's
/// weights; two sets of accumulators (even and odd inputs) hide the FMA latency.
///
/// # Safety
/// `w` points at `x.len() * Q` readable registers' worth of f32, `bias` at `Q`, `out` at `Q`
/// writable ones.
#[target_feature(enable = "neon")]
#[inline]
unsafe fn block<const Q: usize>(
    w: *const f32,
    x: &[f32],
    bias: *const f32,
    out: *mut f32,
    act: Act,
) {
    let mut even = [vdupq_n_f32(0.0); Q];
    let mut odd = [vdupq_n_f32(0.0); Q];
    let n = x.len();
    let mut k = 0;
    // SAFETY (every load and store below): inside the `n * Q` registers of `w` and the `Q`
    // of `bias` and `out`, as the caller guarantees.
    unsafe {
        while k + 2 <= n {
            let x0 = vdupq_n_f32(*x.get_unchecked(k));
            let x1 = vdupq_n_f32(*x.get_unchecked(k + 1));
            let w0 = w.add(k * Q * QUAD);
            let w1 = w.add((k + 1) * Q * QUAD);
            for q in 0..Q {
                even[q] = vfmaq_f32(even[q], x0, vld1q_f32(w0.add(q * QUAD)));
                odd[q] = vfmaq_f32(odd[q], x1, vld1q_f32(w1.add(q * QUAD)));
            }
            k += 2;
        }
        if k < n {
            let x0 = vdupq_n_f32(*x.get_unchecked(k));
            let w0 = w.add(k * Q * QUAD);
            for q in 0..Q {
                even[q] = vfmaq_f32(even[q], x0, vld1q_f32(w0.add(q * QUAD)));
            }
        }
        for q in 0..Q {
            let s = vaddq_f32(vaddq_f32(even[q], odd[q]), vld1q_f32(bias.add(q * QUAD)));
            let o = out.add(q * QUAD);
            match act {
                Act::Identity => vst1q_f32(o, s),
                // FMAX gives NaN when either operand is NaN: NaN stays NaN.
                Act::Relu => vst1q_f32(o, vmaxq_f32(vdupq_n_f32(0.0), s)),
                Act::Elu(alpha) => vst1q_f32(o, elu(s, alpha)),
                other => {
                    let mut v = [0f32; QUAD];
                    vst1q_f32(v.as_mut_ptr(), s);
                    for (j, v) in v.iter().enumerate() {
                        *o.add(j) = other.scalar(*v);
                    }
                }
            }
        }
    }
}

/// ELU on 4 lanes: `x` where `x > 0` or NaN (a NaN must reach the output), else
/// `alpha (e^x - 1)`.
#[target_feature(enable = "neon")]
#[inline]
fn elu(x: float32x4_t, alpha: f32) -> float32x4_t {
    let zero = vdupq_n_f32(0.0);
    let em1 = vsubq_f32(exp(vminq_f32(x, zero)), vdupq_n_f32(1.0));
    // "Not <= 0": true for NaN lanes too, which then keep `x`.
    let keep = vmvnq_u32(vcleq_f32(x, zero));
    vbslq_f32(keep, x, vmulq_n_f32(em1, alpha))
}

/// `e^x` for `x <= 0` on 4 lanes: the AVX2 kernel's polynomial (Cephes, about 1 ulp; below
/// -87.3 the smallest normal, so `e^x - 1` is -1 to f32 precision).
#[target_feature(enable = "neon")]
#[inline]
pub(super) fn exp(x: float32x4_t) -> float32x4_t {
    let x = vmaxq_f32(x, vdupq_n_f32(-87.3));
    let n = vrndnq_f32(vmulq_n_f32(x, std::f32::consts::LOG2_E));
    let r = vfmsq_f32(x, n, vdupq_n_f32(0.693_359_4));
    let r = vfmsq_f32(r, n, vdupq_n_f32(-2.121_944_4e-4));
    let mut p = vdupq_n_f32(1.987_569_2e-4);
    for c in [
        1.398_2e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        0.5,
    ] {
        p = vfmaq_f32(vdupq_n_f32(c), p, r);
    }
    let r2 = vmulq_f32(r, r);
    let e = vaddq_f32(vfmaq_f32(r, p, r2), vdupq_n_f32(1.0));
    let pow2 = vreinterpretq_f32_s32(vshlq_n_s32::<23>(vaddq_s32(
        vcvtq_s32_f32(n),
        vdupq_n_s32(127),
    )));
    vmulq_f32(e, pow2)
}
