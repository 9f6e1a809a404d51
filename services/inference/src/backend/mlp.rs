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
//! Kernels: AVX2 + FMA on x86-64 when the CPU has them (checked at load), NEON on aarch64
//! (baseline there: the RDKX5's Cortex-A55), else portable code the compiler vectorises (SSE2
//! on x86-64). The intrinsics kernels compute the same sums in the same order, the portable one
//! in a slightly different order; the reference tests hold every kernel to the same tolerance
//! as ONNX Runtime and tract.
//!
//! Anything else in a graph (convolutions, recurrent cells, two runtime operands) is refused at
//! load with the node's name and op; such a model runs on `ort` or `tract`.
//!
//! The parts: `kernel` (the dense layer, its packing and the portable kernel, and which kernel
//! runs), `avx2` and `neon` (the intrinsics kernels), `onnx` (reading constants and attributes
//! out of [`crate::onnx_proto`]'s messages), `plan` (turning the graph into steps over one arena, fusing bias and
//! activation into the dense layer before them).

#[cfg(target_arch = "x86_64")]
mod avx2;
mod kernel;
#[cfg(target_arch = "aarch64")]
mod neon;
mod onnx;
mod plan;
#[cfg(test)]
mod tests;

pub use kernel::{KERNEL_ENV, Kernel, UnknownKernel};

use super::{Backend, BackendKind, ModelLoadError, TensorSpec};
use plan::{Builder, Op, Slot, Step};
use prost::Message as _;
use std::path::Path;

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
        if !Kernel::available().contains(&kernel) {
            return Err(engine_error(
                file,
                format!("this CPU cannot run the {} kernel", kernel.name()),
            ));
        }
        let bytes =
            std::fs::read(file).map_err(|e| engine_error(file, format!("cannot read it: {e}")))?;
        let model = crate::onnx_proto::ModelProto::decode(bytes.as_slice())
            .map_err(|e| engine_error(file, format!("not an ONNX model: {e}")))?;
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

// The accessors read alike in the three engines (mlp.rs, onnx_runtime.rs, tract.rs): each keeps
// its tensors in its own type (ONNX Runtime's tensors, plain vectors), only the slices match.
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
