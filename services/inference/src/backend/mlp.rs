//! mlp: a small built-in engine for the graphs locomotion policies are, multi-layer perceptrons
//! (`MatMul`/`Gemm` with constant weights, `Add` of a constant, element-wise activations),
//! with the dense layers hand-vectorised for batch 1.
//!
//! Why it exists: a policy step is a few matrix-vector products over ~0.7 MB of weights.
//! General engines are built for matrix-matrix work and pay for it at batch 1 (ONNX Runtime
//! 42 µs, tract 54 µs per Agile-PF encoder + actor step on the 2-core EPYC VM, where reading
//! the weights takes 13 µs). Here each dense layer's weights are repacked at load time into
//! blocks of 32 outputs laid out in the order the kernel reads them, so one step streams every
//! weight exactly once, front to back, with the bias and activation applied in registers.
//!
//! Kernels: AVX2 + FMA on x86-64 when the CPU has them (checked at load), else portable code
//! the compiler vectorises (SSE2 on x86-64, NEON on aarch64 such as the RDKX5). Both compute
//! the same sums in a slightly different order; the reference tests hold both to the same
//! tolerance as ONNX Runtime and tract.
//!
//! Anything else in a graph (convolutions, recurrent cells, two runtime operands) is refused at
//! load with the node's name and op; such a model runs on `ort` or `tract`.

use super::{Backend, BackendKind, ModelLoadError, TensorSpec};
use std::collections::HashMap;
use std::path::Path;
use tract_onnx::pb;
use tract_onnx::prelude::Framework;

/// Outputs per weight block: four 8-lane registers.
const BLOCK: usize = 32;
/// SIMD width (f32 lanes) every buffer is padded to.
const LANES: usize = 8;

/// Which dense kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AVX2 + FMA intrinsics (x86-64 CPUs that have them).
    Avx2Fma,
    /// Plain Rust the compiler vectorises for the build target.
    Portable,
}

/// Environment variable that picks the kernel instead of the CPU check: `portable` or `avx2`
/// (to compare them, or to rule the SIMD path out when chasing a numerical difference).
pub const KERNEL_ENV: &str = "APF_MLP_KERNEL";

/// [`KERNEL_ENV`] names no kernel.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{KERNEL_ENV}={0:?} is not a kernel: use 'portable' or 'avx2' (or unset it)")]
pub struct UnknownKernel(pub String);

impl Kernel {
    /// Name, as [`KERNEL_ENV`] takes it.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx2Fma => "avx2",
            Kernel::Portable => "portable",
        }
    }

    /// [`KERNEL_ENV`]'s choice when set, else [`Kernel::detect`].
    pub fn chosen() -> Result<Kernel, UnknownKernel> {
        match std::env::var(KERNEL_ENV) {
            Err(_) => Ok(Kernel::detect()),
            Ok(v) if v == "portable" => Ok(Kernel::Portable),
            Ok(v) if v == "avx2" => Ok(Kernel::Avx2Fma),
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
        Kernel::Portable
    }
}

/// An element-wise function.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Act {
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
    fn scalar(self, x: f32) -> f32 {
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
struct Lane([f32; LANES]);

/// One dense layer `y = act(x W + b)`, weights repacked for the kernel.
#[derive(Debug)]
struct Dense {
    n_in: usize,
    n_out: usize,
    /// Blocks of up to [`BLOCK`] outputs; within a block, for each input `k`, the block's
    /// weights for `k` (width rounded up to [`LANES`], zero-padded).
    packed: Vec<Lane>,
    /// `n_out` rounded up to [`LANES`], zero-padded.
    bias: Vec<Lane>,
    act: Act,
}

impl Dense {
    /// `w` row-major `[n_in][n_out]` (ONNX `MatMul`'s right operand).
    fn new(n_in: usize, n_out: usize, w: &[f32], bias: Option<&[f32]>) -> Dense {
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

    fn add_bias(&mut self, c: &[f32]) {
        for (i, v) in c.iter().enumerate() {
            self.bias[i / LANES].0[i % LANES] += *v;
        }
    }

    /// `y` holds `n_out` rounded up to [`LANES`] (the padding is written too).
    fn run(&self, kernel: Kernel, x: &[f32], y: &mut [f32]) {
        debug_assert!(x.len() >= self.n_in && y.len() >= self.n_out.div_ceil(LANES) * LANES);
        match kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Kernel::Avx2Fma` is only chosen after the CPU was checked for AVX2 and
            // FMA (`Kernel::detect`, `MlpBackend::load_with`); the slices are as long as
            // asserted above.
            Kernel::Avx2Fma => unsafe { avx2::dense(self, &x[..self.n_in], y) },
            _ => self.run_portable(&x[..self.n_in], y),
        }
    }

    fn run_portable(&self, x: &[f32], y: &mut [f32]) {
        let mut start = 0;
        let mut at = 0;
        while start < self.n_out {
            let width = (self.n_out - start).min(BLOCK).div_ceil(LANES);
            let mut acc = [0f32; BLOCK];
            let w = &self.packed[at..at + self.n_in * width];
            for (k, &xk) in x.iter().enumerate() {
                for l in 0..width {
                    let lane = &w[k * width + l].0;
                    let a = &mut acc[l * LANES..(l + 1) * LANES];
                    for j in 0..LANES {
                        a[j] += xk * lane[j];
                    }
                }
            }
            for i in 0..width * LANES {
                let b = self.bias[(start + i) / LANES].0[i % LANES];
                y[start + i] = self.act.scalar(acc[i] + b);
            }
            at += self.n_in * width;
            start += BLOCK;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! The AVX2 + FMA dense kernel and a vectorised ELU.
    use super::{Act, BLOCK, Dense, LANES};
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU must have AVX2 and FMA; `x` has `d.n_in` values, `y` room for `d.n_out`
    /// rounded up to 8.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dense(d: &Dense, x: &[f32], y: &mut [f32]) {
        let mut start = 0;
        let mut at = 0;
        while start < d.n_out {
            let width = (d.n_out - start).min(BLOCK).div_ceil(LANES);
            let w = d.packed[at..at + d.n_in * width].as_ptr().cast::<f32>();
            let b = d.bias[start / LANES..].as_ptr().cast::<f32>();
            let out = y[start..start + width * LANES].as_mut_ptr();
            // SAFETY: `w` covers `n_in * width` lanes, `b` and `out` `width` lanes (the
            // bias and `y` are padded to whole lanes); the caller guarantees the features.
            unsafe {
                match width {
                    4 => block::<4>(w, x, b, out, d.act),
                    3 => block::<3>(w, x, b, out, d.act),
                    2 => block::<2>(w, x, b, out, d.act),
                    _ => block::<1>(w, x, b, out, d.act),
                }
            }
            at += d.n_in * width;
            start += BLOCK;
        }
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
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
        );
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
}

/// Where a value lives in the arena.
#[derive(Debug, Clone, Copy)]
struct Slot {
    offset: usize,
    len: usize,
}

impl Slot {
    fn padded(self) -> usize {
        self.len.div_ceil(LANES) * LANES
    }
}

#[derive(Debug)]
enum Op {
    Dense(Dense),
    /// `y = x + c`.
    AddConst(Vec<f32>),
    Unary(Act),
}

#[derive(Debug)]
struct Step {
    op: Op,
    src: Slot,
    dst: Slot,
}

/// A model run by the built-in MLP engine.
pub struct MlpBackend {
    kernel: Kernel,
    steps: Vec<Step>,
    arena: Vec<f32>,
    input_slots: Vec<Slot>,
    output_slots: Vec<Slot>,
    input_specs: Vec<TensorSpec>,
    output_specs: Vec<TensorSpec>,
}

impl std::fmt::Debug for MlpBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MlpBackend")
            .field("kernel", &self.kernel)
            .field("steps", &self.steps.len())
            .field("inputs", &self.input_specs)
            .field("outputs", &self.output_specs)
            .finish()
    }
}

fn engine_error(file: &Path, detail: impl Into<String>) -> ModelLoadError {
    ModelLoadError::Engine {
        backend: BackendKind::Mlp,
        file: file.to_path_buf(),
        detail: detail.into(),
    }
}

/// ONNX's FLOAT element type.
const ONNX_FLOAT: i32 = 1;

/// A constant tensor of the graph (an initializer).
struct Constant {
    dims: Vec<usize>,
    data: Vec<f32>,
}

fn constant(file: &Path, t: &pb::TensorProto) -> Result<Constant, ModelLoadError> {
    if t.data_type != ONNX_FLOAT {
        return Err(engine_error(
            file,
            format!(
                "initializer '{}' has ONNX type {}; only float32 is supported",
                t.name, t.data_type
            ),
        ));
    }
    if t.data_location == Some(pb::tensor_proto::DataLocation::External as i32) {
        return Err(engine_error(
            file,
            format!(
                "initializer '{}' keeps its data in an external file",
                t.name
            ),
        ));
    }
    let dims: Vec<usize> = t.dims.iter().map(|d| (*d).max(0) as usize).collect();
    let n: usize = dims.iter().product();
    if !t.raw_data.is_empty() && t.raw_data.len() != 4 * n {
        return Err(engine_error(
            file,
            format!(
                "initializer '{}' holds {} bytes for shape {dims:?} ({} float32s)",
                t.name,
                t.raw_data.len(),
                n
            ),
        ));
    }
    let data: Vec<f32> = if !t.raw_data.is_empty() {
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    } else {
        t.float_data.clone()
    };
    if data.len() != n {
        return Err(engine_error(
            file,
            format!(
                "initializer '{}' holds {} values for shape {dims:?}",
                t.name,
                data.len()
            ),
        ));
    }
    Ok(Constant { dims, data })
}

fn attr_f(node: &pb::NodeProto, name: &str, default: f32) -> f32 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.f)
}

fn attr_i(node: &pb::NodeProto, name: &str, default: i64) -> i64 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.i)
}

/// The broadcast shape of `a` and `b` when they are the same but for leading 1s (the longer
/// of the two), else `None`.
fn same_but_leading_ones(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let strip = |s: &[usize]| -> Vec<usize> { s.iter().copied().skip_while(|d| *d == 1).collect() };
    (strip(a) == strip(b)).then(|| {
        if a.len() >= b.len() {
            a.to_vec()
        } else {
            b.to_vec()
        }
    })
}

/// What the graph builder knows of a runtime value.
#[derive(Debug, Clone)]
struct Value {
    slot: Slot,
    shape: Vec<usize>,
    /// The step that wrote it, if a fusable dense layer.
    dense_step: Option<usize>,
}

impl MlpBackend {
    /// Loads `file` for the fastest kernel this CPU runs, or the one [`KERNEL_ENV`] names.
    pub fn load(file: &Path) -> Result<MlpBackend, ModelLoadError> {
        MlpBackend::load_with(
            file,
            Kernel::chosen().map_err(|e| engine_error(file, e.to_string()))?,
        )
    }

    /// Loads `file` for `kernel` (the portable one always works; AVX2 + FMA is refused on a
    /// CPU without them).
    pub fn load_with(file: &Path, kernel: Kernel) -> Result<MlpBackend, ModelLoadError> {
        if kernel == Kernel::Avx2Fma && Kernel::detect() != Kernel::Avx2Fma {
            return Err(engine_error(file, "this CPU has no AVX2 + FMA"));
        }
        let model = tract_onnx::onnx()
            .proto_model_for_path(file)
            .map_err(|e| engine_error(file, format!("{e:#}")))?;
        let graph = model
            .graph
            .as_ref()
            .ok_or_else(|| engine_error(file, "no graph"))?;
        let mut b = Builder::new(file, graph)?;
        for node in &graph.node {
            b.node(node)?;
        }
        b.finish(kernel)
    }

    /// The kernel in use.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }
}

/// Turns the graph's nodes into steps over one arena.
struct Builder<'a> {
    file: &'a Path,
    constants: HashMap<&'a str, Constant>,
    values: HashMap<String, Value>,
    consumers: HashMap<&'a str, usize>,
    graph_outputs: Vec<&'a str>,
    steps: Vec<Step>,
    arena_len: usize,
    input_slots: Vec<Slot>,
    input_specs: Vec<TensorSpec>,
}

impl<'a> Builder<'a> {
    fn new(file: &'a Path, graph: &'a pb::GraphProto) -> Result<Builder<'a>, ModelLoadError> {
        let mut constants = HashMap::new();
        for t in &graph.initializer {
            constants.insert(t.name.as_str(), constant(file, t)?);
        }
        let mut consumers: HashMap<&str, usize> = HashMap::new();
        for node in &graph.node {
            for i in &node.input {
                *consumers.entry(i.as_str()).or_default() += 1;
            }
        }
        let mut b = Builder {
            file,
            constants,
            values: HashMap::new(),
            consumers,
            graph_outputs: graph.output.iter().map(|o| o.name.as_str()).collect(),
            steps: Vec::new(),
            arena_len: 0,
            input_slots: Vec::new(),
            input_specs: Vec::new(),
        };
        // Old exporters list the initializers among the inputs too.
        let runtime_inputs: Vec<&pb::ValueInfoProto> = graph
            .input
            .iter()
            .filter(|i| !b.constants.contains_key(i.name.as_str()))
            .collect();
        for input in runtime_inputs {
            let unsupported = |found: String| ModelLoadError::Unsupported {
                file: file.to_path_buf(),
                what: "input",
                name: input.name.clone(),
                found,
            };
            let Some(pb::type_proto::Value::TensorType(t)) =
                input.r#type.as_ref().and_then(|t| t.value.as_ref())
            else {
                return Err(unsupported("not a tensor".into()));
            };
            if t.elem_type != ONNX_FLOAT {
                return Err(unsupported(format!("of ONNX type {}", t.elem_type)));
            }
            let Some(shape) = t.shape.as_ref() else {
                return Err(unsupported("of unknown rank".into()));
            };
            // A symbolic dimension is the batch axis of exported policies: one sample.
            let shape: Vec<usize> = shape
                .dim
                .iter()
                .map(|d| match d.value {
                    Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) if v > 0 => {
                        v as usize
                    }
                    _ => 1,
                })
                .collect();
            let slot = b.alloc(shape.iter().product());
            b.input_slots.push(slot);
            b.input_specs.push(TensorSpec {
                name: input.name.clone(),
                shape: shape.clone(),
            });
            b.values.insert(
                input.name.clone(),
                Value {
                    slot,
                    shape,
                    dense_step: None,
                },
            );
        }
        let n = b.input_specs.len();
        if n == 0 || n > crate::config::MAX_MODEL_INPUTS {
            return Err(engine_error(
                file,
                format!(
                    "{n} inputs; 1..={} supported",
                    crate::config::MAX_MODEL_INPUTS
                ),
            ));
        }
        Ok(b)
    }

    fn alloc(&mut self, len: usize) -> Slot {
        let slot = Slot {
            offset: self.arena_len,
            len,
        };
        self.arena_len += slot.padded();
        slot
    }

    fn refuse(&self, node: &pb::NodeProto, why: &str) -> ModelLoadError {
        engine_error(
            self.file,
            format!(
                "node '{}' ({}): {why}; the mlp backend runs multi-layer perceptrons only \
                 (MatMul/Gemm with constant weights, Add of a constant, Relu, LeakyRelu, Elu, \
                 Tanh, Sigmoid, Sqrt, Identity): use the ort or tract backend",
                node.name, node.op_type
            ),
        )
    }

    /// The node's runtime operand and constant operand, in either order.
    fn split<'n>(
        &self,
        node: &'n pb::NodeProto,
    ) -> Result<(Value, &Constant, &'n str), ModelLoadError> {
        let [a, c] = node.input.as_slice() else {
            return Err(self.refuse(node, "expects two operands"));
        };
        match (self.values.get(a), self.constants.get(c.as_str())) {
            (Some(v), Some(k)) => Ok((v.clone(), k, a.as_str())),
            _ => match (self.values.get(c), self.constants.get(a.as_str())) {
                (Some(v), Some(k)) if node.op_type == "Add" => Ok((v.clone(), k, c.as_str())),
                _ => Err(self.refuse(node, "needs one runtime operand and one constant")),
            },
        }
    }

    /// Whether `name`, written by a dense step, may take one more operation in place.
    fn fusable(&self, name: &str, v: &Value) -> Option<usize> {
        let i = v.dense_step?;
        (self.consumers.get(name) == Some(&1) && !self.graph_outputs.contains(&name)).then_some(i)
    }

    fn output(&mut self, node: &pb::NodeProto, v: Value) -> Result<(), ModelLoadError> {
        let [name] = node.output.as_slice() else {
            return Err(self.refuse(node, "expects one output"));
        };
        self.values.insert(name.clone(), v);
        Ok(())
    }

    fn dense(
        &mut self,
        node: &pb::NodeProto,
        x: Value,
        n_in: usize,
        n_out: usize,
        w: &[f32],
        bias: Option<&[f32]>,
    ) -> Result<(), ModelLoadError> {
        if n_in == 0 || n_out == 0 {
            return Err(self.refuse(node, &format!("weights of shape [{n_in}, {n_out}]")));
        }
        if x.slot.len != n_in || x.shape.last() != Some(&n_in) {
            return Err(self.refuse(
                node,
                &format!(
                    "input of shape {:?} against weights of {n_in} rows",
                    x.shape
                ),
            ));
        }
        let dst = self.alloc(x.slot.len / n_in * n_out);
        let mut shape = x.shape.clone();
        *shape.last_mut().expect("rank >= 1") = n_out;
        self.steps.push(Step {
            op: Op::Dense(Dense::new(n_in, n_out, w, bias)),
            src: x.slot,
            dst,
        });
        let step = self.steps.len() - 1;
        self.output(
            node,
            Value {
                slot: dst,
                shape,
                dense_step: Some(step),
            },
        )
    }

    fn node(&mut self, node: &'a pb::NodeProto) -> Result<(), ModelLoadError> {
        if !node.domain.is_empty() && node.domain != "ai.onnx" {
            return Err(self.refuse(node, &format!("domain '{}'", node.domain)));
        }
        match node.op_type.as_str() {
            "MatMul" => {
                let (x, w, _) = self.split(node)?;
                let [n_in, n_out] = w.dims[..] else {
                    return Err(self.refuse(node, "weights are not a matrix"));
                };
                let w = w.data.clone();
                self.dense(node, x, n_in, n_out, &w, None)
            }
            "Gemm" => {
                if attr_i(node, "transA", 0) != 0 {
                    return Err(self.refuse(node, "transA = 1"));
                }
                let (alpha, beta) = (attr_f(node, "alpha", 1.0), attr_f(node, "beta", 1.0));
                let (a, b) = match node.input.as_slice() {
                    [a, b] | [a, b, _] => (a, b),
                    _ => return Err(self.refuse(node, "expects two or three operands")),
                };
                let (Some(x), Some(w)) =
                    (self.values.get(a).cloned(), self.constants.get(b.as_str()))
                else {
                    return Err(self.refuse(node, "needs a runtime A and constant B"));
                };
                let [r, c] = w.dims[..] else {
                    return Err(self.refuse(node, "B is not a matrix"));
                };
                let (n_in, n_out) = if attr_i(node, "transB", 0) != 0 {
                    (c, r)
                } else {
                    (r, c)
                };
                let mut wt = vec![0f32; n_in * n_out];
                for k in 0..n_in {
                    for j in 0..n_out {
                        let v = if attr_i(node, "transB", 0) != 0 {
                            w.data[j * n_in + k]
                        } else {
                            w.data[k * n_out + j]
                        };
                        wt[k * n_out + j] = alpha * v;
                    }
                }
                let bias = match node.input.get(2).filter(|c| !c.is_empty()) {
                    None => None,
                    Some(c) => {
                        let Some(c) = self.constants.get(c.as_str()) else {
                            return Err(self.refuse(node, "C is not a constant"));
                        };
                        if c.data.len() != n_out {
                            return Err(self.refuse(node, "C is not one bias per output"));
                        }
                        Some(c.data.iter().map(|v| beta * v).collect::<Vec<f32>>())
                    }
                };
                self.dense(node, x, n_in, n_out, &wt, bias.as_deref())
            }
            "Add" => {
                let (x, c, name) = self.split(node)?;
                // Broadcasting only where it is element-wise: the shapes agree once leading
                // 1s are dropped (a bias [N] or [1, N] on a [1, N] value).
                let Some(shape) = same_but_leading_ones(&x.shape, &c.dims) else {
                    return Err(self.refuse(
                        node,
                        &format!(
                            "adds a constant of shape {:?} to a value of shape {:?}",
                            c.dims, x.shape
                        ),
                    ));
                };
                let c = c.data.clone();
                if let Some(i) = self.fusable(name, &x)
                    && let Op::Dense(d) = &mut self.steps[i].op
                    && d.act == Act::Identity
                {
                    d.add_bias(&c);
                    return self.output(node, Value { shape, ..x });
                }
                let dst = self.alloc(x.slot.len);
                self.steps.push(Step {
                    op: Op::AddConst(c),
                    src: x.slot,
                    dst,
                });
                self.output(
                    node,
                    Value {
                        slot: dst,
                        shape,
                        dense_step: None,
                    },
                )
            }
            op => {
                let act = match op {
                    "Identity" => Act::Identity,
                    "Relu" => Act::Relu,
                    "Elu" => Act::Elu(attr_f(node, "alpha", 1.0)),
                    "LeakyRelu" => Act::LeakyRelu(attr_f(node, "alpha", 0.01)),
                    "Tanh" => Act::Tanh,
                    "Sigmoid" => Act::Sigmoid,
                    "Sqrt" => Act::Sqrt,
                    _ => return Err(self.refuse(node, "unsupported op")),
                };
                let [name] = node.input.as_slice() else {
                    return Err(self.refuse(node, "expects one operand"));
                };
                let Some(x) = self.values.get(name).cloned() else {
                    return Err(self.refuse(node, &format!("operand '{name}' is not computed")));
                };
                if let Some(i) = self.fusable(name, &x)
                    && let Op::Dense(d) = &mut self.steps[i].op
                    && d.act == Act::Identity
                {
                    d.act = act;
                    // Nothing may be fused after an activation.
                    return self.output(
                        node,
                        Value {
                            dense_step: None,
                            ..x
                        },
                    );
                }
                let dst = self.alloc(x.slot.len);
                self.steps.push(Step {
                    op: Op::Unary(act),
                    src: x.slot,
                    dst,
                });
                self.output(
                    node,
                    Value {
                        slot: dst,
                        shape: x.shape,
                        dense_step: None,
                    },
                )
            }
        }
    }

    fn finish(self, kernel: Kernel) -> Result<MlpBackend, ModelLoadError> {
        let mut output_slots = Vec::new();
        let mut output_specs = Vec::new();
        for name in &self.graph_outputs {
            let v = self.values.get(*name).ok_or_else(|| {
                engine_error(
                    self.file,
                    format!("graph output '{name}' is not computed by any node"),
                )
            })?;
            output_slots.push(v.slot);
            output_specs.push(TensorSpec {
                name: (*name).to_string(),
                shape: v.shape.clone(),
            });
        }
        Ok(MlpBackend {
            kernel,
            steps: self.steps,
            arena: vec![0.0; self.arena_len],
            input_slots: self.input_slots,
            output_slots,
            input_specs: self.input_specs,
            output_specs,
        })
    }
}

/// `src` to read and `dst` to write, disjoint parts of one arena.
fn src_dst(arena: &mut [f32], src: Slot, dst: Slot) -> (&[f32], &mut [f32]) {
    let (s, d) = (
        src.offset..src.offset + src.padded(),
        dst.offset..dst.offset + dst.padded(),
    );
    if s.end <= d.start {
        let (a, b) = arena.split_at_mut(d.start);
        (&a[s], &mut b[..d.end - d.start])
    } else {
        debug_assert!(d.end <= s.start, "slots overlap");
        let (a, b) = arena.split_at_mut(s.start);
        (&b[..s.end - s.start], &mut a[d])
    }
}

impl Backend for MlpBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Mlp
    }

    fn inputs(&self) -> &[TensorSpec] {
        &self.input_specs
    }

    fn outputs(&self) -> &[TensorSpec] {
        &self.output_specs
    }

    fn input_mut(&mut self, i: usize) -> &mut [f32] {
        let s = self.input_slots[i];
        &mut self.arena[s.offset..s.offset + s.len]
    }

    fn input(&self, i: usize) -> &[f32] {
        let s = self.input_slots[i];
        &self.arena[s.offset..s.offset + s.len]
    }

    fn run(&mut self) -> Result<(), super::RunError> {
        for step in &self.steps {
            let (x, y) = src_dst(&mut self.arena, step.src, step.dst);
            match &step.op {
                Op::Dense(d) => d.run(self.kernel, x, y),
                Op::AddConst(c) => {
                    for ((y, x), c) in y.iter_mut().zip(x).zip(c) {
                        *y = x + c;
                    }
                }
                Op::Unary(act) => {
                    for (y, x) in y.iter_mut().zip(&x[..step.src.len]) {
                        *y = act.scalar(*x);
                    }
                }
            }
        }
        Ok(())
    }

    fn output(&self, i: usize) -> &[f32] {
        let s = self.output_slots[i];
        &self.arena[s.offset..s.offset + s.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic pseudo-random sequence in [-1, 1).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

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
    fn dense_layers_of_every_block_shape_match_a_plain_sum_on_both_kernels() {
        let mut kernels = vec![Kernel::Portable];
        if Kernel::detect() == Kernel::Avx2Fma {
            kernels.push(Kernel::Avx2Fma);
        }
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
    fn a_nan_input_reaches_every_output_through_every_activation_on_both_kernels() {
        let mut kernels = vec![Kernel::Portable];
        if Kernel::detect() == Kernel::Avx2Fma {
            kernels.push(Kernel::Avx2Fma);
        }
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

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vector_exp_matches_the_library_one_where_elu_uses_it() {
        if Kernel::detect() != Kernel::Avx2Fma {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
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
            let mut got = [0f32; 8];
            // SAFETY: AVX2 + FMA checked above; both arrays hold 8 floats.
            unsafe {
                use std::arch::x86_64::*;
                _mm256_storeu_ps(got.as_mut_ptr(), avx2::exp(_mm256_loadu_ps(xs.as_ptr())));
            }
            for (g, x) in got.iter().zip(xs) {
                // ELU uses e^x - 1: absolute error is what reaches the next layer.
                worst = worst.max((g - 1.0 - x.exp_m1()).abs());
            }
            x += 0.01;
        }
        assert!(worst < 2e-7, "worst |error| of e^x - 1: {worst}");
    }

    /// Small ONNX graphs written with tract's protobuf types.
    mod onnx {
        use tract_onnx::pb;

        pub fn tensor(name: &str, dims: &[i64], data: &[f32]) -> pb::TensorProto {
            pb::TensorProto {
                name: name.into(),
                dims: dims.to_vec(),
                data_type: super::ONNX_FLOAT,
                raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                ..Default::default()
            }
        }

        pub fn value(name: &str, dims: &[i64]) -> pb::ValueInfoProto {
            use pb::tensor_shape_proto::{Dimension, dimension::Value};
            pb::ValueInfoProto {
                name: name.into(),
                r#type: Some(pb::TypeProto {
                    value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                        elem_type: super::ONNX_FLOAT,
                        shape: Some(pb::TensorShapeProto {
                            dim: dims
                                .iter()
                                .map(|d| Dimension {
                                    value: Some(Value::DimValue(*d)),
                                    ..Default::default()
                                })
                                .collect(),
                        }),
                    })),
                    ..Default::default()
                }),
                ..Default::default()
            }
        }

        pub fn node(
            op: &str,
            inputs: &[&str],
            output: &str,
            attrs: &[(&str, Attr)],
        ) -> pb::NodeProto {
            pb::NodeProto {
                name: format!("{op}_{output}"),
                op_type: op.into(),
                input: inputs.iter().map(|s| (*s).into()).collect(),
                output: vec![output.into()],
                attribute: attrs
                    .iter()
                    .map(|(name, a)| match a {
                        Attr::F(f) => pb::AttributeProto {
                            name: (*name).into(),
                            r#type: 1,
                            f: *f,
                            ..Default::default()
                        },
                        Attr::I(i) => pb::AttributeProto {
                            name: (*name).into(),
                            r#type: 2,
                            i: *i,
                            ..Default::default()
                        },
                    })
                    .collect(),
                ..Default::default()
            }
        }

        pub enum Attr {
            F(f32),
            I(i64),
        }

        pub fn write(
            dir: &std::path::Path,
            name: &str,
            nodes: Vec<pb::NodeProto>,
            initializer: Vec<pb::TensorProto>,
            inputs: Vec<pb::ValueInfoProto>,
            outputs: Vec<pb::ValueInfoProto>,
        ) -> std::path::PathBuf {
            use prost::Message;
            let model = pb::ModelProto {
                ir_version: 8,
                opset_import: vec![pb::OperatorSetIdProto {
                    domain: String::new(),
                    version: 13,
                }],
                graph: Some(pb::GraphProto {
                    name: name.into(),
                    node: nodes,
                    initializer,
                    input: inputs,
                    output: outputs,
                    ..Default::default()
                }),
                ..Default::default()
            };
            let path = dir.join(format!("{name}.onnx"));
            std::fs::write(&path, model.encode_to_vec()).unwrap();
            path
        }
    }

    #[test]
    fn gemm_graphs_with_every_activation_run_like_tract() {
        use onnx::Attr::{F, I};
        let dir = tempfile::tempdir().unwrap();
        // x[1,20] -> Gemm(transB, alpha, beta) -> LeakyRelu -> MatMul -> Add -> Tanh
        //   -> Gemm -> Sigmoid (output "a"); and the Tanh output also goes through Relu,
        //   a constant Add after an activation (not fusable) and Identity (output "b").
        let path = onnx::write(
            dir.path(),
            "mixed",
            vec![
                onnx::node(
                    "Gemm",
                    &["x", "w1", "b1"],
                    "h1",
                    &[("transB", I(1)), ("alpha", F(0.5)), ("beta", F(2.0))],
                ),
                onnx::node("LeakyRelu", &["h1"], "a1", &[("alpha", F(0.1))]),
                onnx::node("MatMul", &["a1", "w2"], "h2", &[]),
                onnx::node("Add", &["b2", "h2"], "h2b", &[]),
                onnx::node("Tanh", &["h2b"], "a2", &[]),
                onnx::node("Gemm", &["a2", "w3"], "h3", &[]),
                onnx::node("Sigmoid", &["h3"], "a", &[]),
                onnx::node("Relu", &["a2"], "r", &[]),
                onnx::node("Add", &["r", "c"], "rc", &[]),
                onnx::node("Identity", &["rc"], "b", &[]),
            ],
            vec![
                onnx::tensor("w1", &[40, 20], &values(800, 11)),
                onnx::tensor("b1", &[40], &values(40, 12)),
                onnx::tensor("w2", &[40, 33], &values(40 * 33, 13)),
                onnx::tensor("b2", &[33], &values(33, 14)),
                onnx::tensor("w3", &[33, 5], &values(33 * 5, 15)),
                onnx::tensor("c", &[1, 33], &values(33, 16)),
            ],
            vec![onnx::value("x", &[1, 20])],
            vec![onnx::value("a", &[1, 5]), onnx::value("b", &[1, 33])],
        );
        let mut tract = crate::backend::TractBackend::load(&path).unwrap();
        let mut kernels = vec![Kernel::Portable];
        if Kernel::detect() == Kernel::Avx2Fma {
            kernels.push(Kernel::Avx2Fma);
        }
        for kernel in kernels {
            let mut mlp = MlpBackend::load_with(&path, kernel).unwrap();
            assert_eq!(mlp.inputs(), tract.inputs());
            assert_eq!(mlp.outputs(), tract.outputs());
            for seed in 0..5 {
                let x: Vec<f32> = values(20, 100 + seed).iter().map(|v| v * 4.0).collect();
                mlp.input_mut(0).copy_from_slice(&x);
                tract.input_mut(0).copy_from_slice(&x);
                mlp.run().unwrap();
                tract.run().unwrap();
                for o in 0..2 {
                    for (got, want) in mlp.output(o).iter().zip(tract.output(o)) {
                        assert!(
                            (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "{kernel:?} output {o}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn graphs_that_are_not_mlps_are_refused_naming_the_node_and_op() {
        let dir = tempfile::tempdir().unwrap();
        let msg = |path: &std::path::Path| MlpBackend::load(path).unwrap_err().to_string();
        // An op it does not run.
        let conv = onnx::write(
            dir.path(),
            "softmax",
            vec![onnx::node("Softmax", &["x"], "y", &[])],
            vec![],
            vec![onnx::value("x", &[1, 4])],
            vec![onnx::value("y", &[1, 4])],
        );
        let m = msg(&conv);
        for needle in [
            "Softmax_y",
            "Softmax",
            "unsupported op",
            "ort or tract",
            "softmax.onnx",
        ] {
            assert!(m.contains(needle), "'{needle}' in: {m}");
        }
        // Two runtime operands (attention-like): no constant weights.
        let two = onnx::write(
            dir.path(),
            "two",
            vec![onnx::node("MatMul", &["x", "z"], "y", &[])],
            vec![],
            vec![onnx::value("x", &[1, 4]), onnx::value("z", &[4, 4])],
            vec![onnx::value("y", &[1, 4])],
        );
        let m = msg(&two);
        assert!(m.contains("MatMul_y") && m.contains("constant"), "{m}");
        // Weights that do not fit the input.
        let bad = onnx::write(
            dir.path(),
            "bad",
            vec![onnx::node("MatMul", &["x", "w"], "y", &[])],
            vec![onnx::tensor("w", &[5, 3], &values(15, 1))],
            vec![onnx::value("x", &[1, 4])],
            vec![onnx::value("y", &[1, 3])],
        );
        let m = msg(&bad);
        assert!(m.contains("MatMul_y") && m.contains("5 rows"), "{m}");
        // A constant that would broadcast to another shape, not element-wise.
        let col = onnx::write(
            dir.path(),
            "col",
            vec![onnx::node("Add", &["x", "c"], "y", &[])],
            vec![onnx::tensor("c", &[4, 1], &values(4, 1))],
            vec![onnx::value("x", &[1, 4])],
            vec![onnx::value("y", &[4, 4])],
        );
        let m = msg(&col);
        assert!(m.contains("Add_y") && m.contains("[4, 1]"), "{m}");
        // An initializer whose bytes do not match its shape.
        let mut short = onnx::tensor("w", &[4, 3], &values(12, 1));
        short.raw_data.truncate(45);
        let torn = onnx::write(
            dir.path(),
            "torn",
            vec![onnx::node("MatMul", &["x", "w"], "y", &[])],
            vec![short],
            vec![onnx::value("x", &[1, 4])],
            vec![onnx::value("y", &[1, 3])],
        );
        let m = msg(&torn);
        assert!(m.contains("'w'") && m.contains("45 bytes"), "{m}");
    }
}
