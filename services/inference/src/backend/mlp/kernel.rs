//! The dense layer `y = act(x W + b)`: its weights repacked at load time into blocks of
//! [`BLOCK`] outputs in the order the kernel reads them, the portable kernel, the element-wise
//! functions, and which kernel runs ([`Kernel`]).

/// Outputs per weight block: four 8-lane registers.
pub(super) const BLOCK: usize = 32;
/// SIMD width (f32 lanes) every buffer is padded to.
pub(super) const LANES: usize = 8;

/// Which dense kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AVX2 + FMA intrinsics (x86-64 CPUs that have them).
    Avx2Fma,
    /// NEON intrinsics (every aarch64 CPU: NEON is part of its baseline).
    Neon,
    /// Plain Rust the compiler vectorises for the build target.
    Portable,
}

/// Environment variable that picks the kernel instead of the CPU check: `portable`, `avx2` or
/// `neon` (to compare them, or to rule the SIMD path out when chasing a numerical difference).
pub const KERNEL_ENV: &str = "APF_MLP_KERNEL";

/// [`KERNEL_ENV`] names no kernel.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{KERNEL_ENV}={0:?} is not a kernel: use 'portable', 'avx2' or 'neon' (or unset it)")]
pub struct UnknownKernel(pub String);

impl Kernel {
    /// Name, as [`KERNEL_ENV`] takes it.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx2Fma => "avx2",
            Kernel::Neon => "neon",
            Kernel::Portable => "portable",
        }
    }

    /// [`KERNEL_ENV`]'s choice when set, else [`Kernel::detect`].
    pub fn chosen() -> Result<Kernel, UnknownKernel> {
        match std::env::var(KERNEL_ENV) {
            Err(_) => Ok(Kernel::detect()),
            Ok(v) if v == "portable" => Ok(Kernel::Portable),
            Ok(v) if v == "avx2" => Ok(Kernel::Avx2Fma),
            Ok(v) if v == "neon" => Ok(Kernel::Neon),
            Ok(v) => Err(UnknownKernel(v)),
        }
    }

    /// The fastest kernel this CPU runs.
    pub fn detect() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Kernel::Avx2Fma;
            }
        }
        if cfg!(target_arch = "aarch64") {
            Kernel::Neon
        } else {
            Kernel::Portable
        }
    }

    /// Every kernel this CPU runs, fastest first (the portable one last, always there).
    pub fn available() -> Vec<Kernel> {
        let fastest = Kernel::detect();
        let mut all = vec![fastest];
        if fastest != Kernel::Portable {
            all.push(Kernel::Portable);
        }
        all
    }
}

/// An element-wise function.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Act {
    Identity,
    Relu,
    /// `x` for `x > 0`, else `alpha (e^x - 1)`.
    Elu(f32),
    /// `x` for `x >= 0`, else `alpha x`.
    LeakyRelu(f32),
    Tanh,
    Sigmoid,
    Sqrt,
}

impl Act {
    pub(super) fn scalar(self, x: f32) -> f32 {
        match self {
            Act::Identity => x,
            // Not `x.max(0.0)`: that turns NaN into 0, and a NaN must reach the output.
            Act::Relu => {
                if x < 0.0 {
                    0.0
                } else {
                    x
                }
            }
            Act::Elu(a) => {
                if x > 0.0 {
                    x
                } else {
                    a * x.exp_m1()
                }
            }
            Act::LeakyRelu(a) => {
                if x >= 0.0 {
                    x
                } else {
                    a * x
                }
            }
            Act::Tanh => x.tanh(),
            Act::Sigmoid => 1.0 / (1.0 + (-x).exp()),
            Act::Sqrt => x.sqrt(),
        }
    }
}

/// 32-byte aligned lanes, so the kernel's weight loads never split a cache line.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(32))]
pub(super) struct Lane(pub(super) [f32; LANES]);

/// One dense layer `y = act(x W + b)`, weights repacked for the kernel.
#[derive(Debug)]
pub(super) struct Dense {
    pub(super) n_in: usize,
    pub(super) n_out: usize,
    /// Blocks of up to [`BLOCK`] outputs; within a block, for each input `k`, the block's
    /// weights for `k` (width rounded up to [`LANES`], zero-padded).
    pub(super) packed: Vec<Lane>,
    /// `n_out` rounded up to [`LANES`], zero-padded.
    pub(super) bias: Vec<Lane>,
    pub(super) act: Act,
}

impl Dense {
    /// `w` row-major `[n_in][n_out]` (ONNX `MatMul`'s right operand).
    pub(super) fn new(n_in: usize, n_out: usize, w: &[f32], bias: Option<&[f32]>) -> Dense {
        debug_assert_eq!(w.len(), n_in * n_out);
        let lanes_out = n_out.div_ceil(LANES);
        let mut packed = Vec::with_capacity(n_in * lanes_out);
        let mut start = 0;
        while start < n_out {
            let width = (n_out - start).min(BLOCK).div_ceil(LANES);
            for k in 0..n_in {
                for l in 0..width {
                    let mut lane = Lane::default();
                    for (j, v) in lane.0.iter_mut().enumerate() {
                        let col = start + l * LANES + j;
                        if col < n_out {
                            *v = w[k * n_out + col];
                        }
                    }
                    packed.push(lane);
                }
            }
            start += BLOCK;
        }
        let mut b = vec![Lane::default(); lanes_out];
        if let Some(bias) = bias {
            for (i, v) in bias.iter().enumerate() {
                b[i / LANES].0[i % LANES] = *v;
            }
        }
        Dense {
            n_in,
            n_out,
            packed,
            bias: b,
            act: Act::Identity,
        }
    }

    pub(super) fn add_bias(&mut self, c: &[f32]) {
        for (i, v) in c.iter().enumerate() {
            self.bias[i / LANES].0[i % LANES] += *v;
        }
    }

    /// `y` holds `n_out` rounded up to [`LANES`] (the padding is written too).
    pub(super) fn run(&self, kernel: Kernel, x: &[f32], y: &mut [f32]) {
        debug_assert!(x.len() >= self.n_in && y.len() >= self.n_out.div_ceil(LANES) * LANES);
        match kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Kernel::Avx2Fma` is only chosen after the CPU was checked for AVX2 and
            // FMA (`Kernel::detect`, `MlpBackend::load_with`); the slices are as long as
            // asserted above.
            Kernel::Avx2Fma => unsafe { super::avx2::dense(self, &x[..self.n_in], y) },
            #[cfg(target_arch = "aarch64")]
            // SAFETY: NEON is part of every aarch64 target's baseline (the `neon` feature the
            // kernel is compiled with is always there).
            Kernel::Neon => unsafe { super::neon::dense(self, &x[..self.n_in], y) },
            _ => self.run_portable(&x[..self.n_in], y),
        }
    }

    fn run_portable(&self, x: &[f32], y: &mut [f32]) {
        self.blocks(y, |w, bias, out, width| {
            let mut acc = [0f32; BLOCK];
            for (k, &xk) in x.iter().enumerate() {
                for l in 0..width {
                    let lane = &w[k * width + l].0;
                    let a = &mut acc[l * LANES..(l + 1) * LANES];
                    for j in 0..LANES {
                        a[j] += xk * lane[j];
                    }
                }
            }
            for (i, y) in out.iter_mut().enumerate() {
                *y = self.act.scalar(acc[i] + bias[i / LANES].0[i % LANES]);
            }
        });
    }

    /// Calls `f(weights, bias, out, width)` for each block of up to [`BLOCK`] outputs, in
    /// order: the block's packed weights (`n_in * width` lanes), its bias and its outputs
    /// (`width` lanes each; `y` holds `n_out` rounded up to [`LANES`]). Every kernel walks
    /// the layer this way.
    #[inline(always)]
    pub(super) fn blocks(
        &self,
        y: &mut [f32],
        mut f: impl FnMut(&[Lane], &[Lane], &mut [f32], usize),
    ) {
        let mut start = 0;
        let mut at = 0;
        while start < self.n_out {
            let width = (self.n_out - start).min(BLOCK).div_ceil(LANES);
            f(
                &self.packed[at..at + self.n_in * width],
                &self.bias[start / LANES..start / LANES + width],
                &mut y[start..start + width * LANES],
                width,
            );
            at += self.n_in * width;
            start += BLOCK;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::mlp::tests::values;

    fn reference(n_in: usize, n_out: usize, w: &[f32], b: &[f32], x: &[f32], act: Act) -> Vec<f32> {
        (0..n_out)
            .map(|j| {
                let s: f64 = (0..n_in)
                    .map(|k| f64::from(x[k]) * f64::from(w[k * n_out + j]))
                    .sum();
                act.scalar((s + f64::from(b[j])) as f32)
            })
            .collect()
    }

    #[test]
    fn dense_layers_of_every_block_shape_match_a_plain_sum_on_every_kernel() {
        let kernels = Kernel::available();
        // Widths that fill whole blocks, partial blocks and partial lanes; odd and even
        // input counts (the AVX2 kernel pairs inputs).
        for (n_in, n_out) in [
            (135, 256),
            (46, 128),
            (128, 6),
            (1, 1),
            (7, 33),
            (36, 57),
            (300, 24),
        ] {
            let w = values(n_in * n_out, 1);
            let b = values(n_out, 2);
            let x: Vec<f32> = values(n_in, 3).iter().map(|v| v * 3.0).collect();
            for act in [
                Act::Identity,
                Act::Elu(1.0),
                Act::Elu(0.5),
                Act::Relu,
                Act::Tanh,
            ] {
                let want = reference(n_in, n_out, &w, &b, &x, act);
                for kernel in &kernels {
                    let mut d = Dense::new(n_in, n_out, &w, Some(&b));
                    d.act = act;
                    let mut y = vec![f32::NAN; n_out.div_ceil(LANES) * LANES];
                    d.run(*kernel, &x, &mut y);
                    for (j, (got, want)) in y.iter().zip(&want).enumerate() {
                        assert!(
                            (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "{kernel:?} {act:?} {n_in}x{n_out} out {j}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_nan_input_reaches_every_output_through_every_activation_on_every_kernel() {
        let kernels = Kernel::available();
        let (n_in, n_out) = (9, 40);
        let w = values(n_in * n_out, 4);
        let mut x = values(n_in, 5);
        x[3] = f32::NAN;
        for act in [
            Act::Identity,
            Act::Relu,
            Act::Elu(1.0),
            Act::LeakyRelu(0.1),
            Act::Tanh,
            Act::Sigmoid,
        ] {
            assert!(act.scalar(f32::NAN).is_nan(), "{act:?} (scalar)");
            for kernel in &kernels {
                let mut d = Dense::new(n_in, n_out, &w, None);
                d.act = act;
                let mut y = vec![0.0; n_out.div_ceil(LANES) * LANES];
                d.run(*kernel, &x, &mut y);
                assert!(
                    y[..n_out].iter().all(|v| v.is_nan()),
                    "{kernel:?} {act:?}: {y:?}"
                );
            }
        }
    }

    /// Worst |error| of `e^x - 1` over `x` in [-100, 0] (ELU uses `e^x - 1`: the absolute
    /// error is what reaches the next layer), with `exp8` computing 8 lanes at once.
    #[allow(dead_code)] // used on the targets with a vector exp
    fn worst_exp_m1_error(exp8: impl Fn([f32; 8]) -> [f32; 8]) -> f32 {
        let mut worst = 0f32;
        let mut x = -100.0f32;
        while x <= 0.0 {
            let xs = [
                x,
                x * 0.5,
                x * 0.25,
                x * 0.1,
                x * 0.01,
                x * 0.001,
                -0.0,
                x * 0.75,
            ];
            for (g, x) in exp8(xs).iter().zip(xs) {
                worst = worst.max((g - 1.0 - x.exp_m1()).abs());
            }
            x += 0.01;
        }
        worst
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_exp_matches_the_library_one_where_elu_uses_it() {
        if Kernel::detect() != Kernel::Avx2Fma {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        let worst = worst_exp_m1_error(|xs| {
            let mut got = [0f32; 8];
            // SAFETY: AVX2 + FMA checked above; both arrays hold 8 floats.
            unsafe {
                use std::arch::x86_64::*;
                _mm256_storeu_ps(
                    got.as_mut_ptr(),
                    super::super::avx2::exp(_mm256_loadu_ps(xs.as_ptr())),
                );
            }
            got
        });
        assert!(worst < 2e-7, "worst |error| of e^x - 1: {worst}");
    }

    #[cfg(target_arch = "aarch64")]
    #[test]
    fn the_neon_exp_matches_the_library_one_where_elu_uses_it() {
        let worst = worst_exp_m1_error(|xs| {
            let mut got = [0f32; 8];
            // SAFETY: NEON is baseline on aarch64; each half is 4 floats.
            unsafe {
                use std::arch::aarch64::*;
                for h in 0..2 {
                    let v = vld1q_f32(xs.as_ptr().add(4 * h));
                    vst1q_f32(got.as_mut_ptr().add(4 * h), super::super::neon::exp(v));
                }
            }
            got
        });
        assert!(worst < 2e-7, "worst |error| of e^x - 1: {worst}");
    }
}
