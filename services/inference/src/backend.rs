//! The inference backends behind one trait: ONNX Runtime (through `ort`, loaded at run time),
//! tract (pure Rust, for machines where no runtime can be installed; only with the crate's
//! `tract` feature, see [`BackendKind::is_built`]) and mlp (a built-in engine for
//! multi-layer-perceptron graphs, the fastest at batch 1: [`MlpBackend`]). Which one runs a
//! policy: [`crate::select`].
//!
//! A backend owns its input and output buffers: the caller writes inputs in place, calls
//! [`Backend::run`], and reads outputs in place. Every input and output is `f32`; dynamic
//! dimensions (a batch axis) are fixed to 1 at load time.

use std::path::{Path, PathBuf};

mod mlp;
mod onnx_runtime;
#[cfg(feature = "tract")]
mod tract;

pub use mlp::{KERNEL_ENV, Kernel, MlpBackend, UnknownKernel};
pub use onnx_runtime::{
    OrtBackend, RUNTIME_ENV, find_onnxruntime, onnxruntime_libraries_in, onnxruntime_library,
};
#[cfg(feature = "tract")]
pub use tract::TractBackend;

/// How to get tract into a build that leaves it out, for its refusal.
pub const TRACT_REBUILD: &str = "rebuild with the `tract` feature: `cargo run --release -p apf \
     --features tract -- ...` (apf-inference alone: `cargo build --release -p inference \
     --features tract`)";

/// Which engine runs a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// ONNX Runtime.
    Ort,
    /// tract.
    Tract,
    /// The built-in MLP engine.
    Mlp,
}

impl BackendKind {
    /// Every kind.
    pub const ALL: [BackendKind; 3] = [BackendKind::Ort, BackendKind::Tract, BackendKind::Mlp];

    /// In this build: tract only with the crate's `tract` feature, the others always.
    pub fn is_built(self) -> bool {
        match self {
            BackendKind::Tract => cfg!(feature = "tract"),
            BackendKind::Ort | BackendKind::Mlp => true,
        }
    }

    /// `Ok` when [`BackendKind::is_built`], else the refusal saying how to rebuild.
    pub fn check_built(self) -> Result<(), NotBuilt> {
        if self.is_built() {
            Ok(())
        } else {
            Err(NotBuilt(self))
        }
    }

    /// The kinds in this build, in [`BackendKind::ALL`]'s order.
    pub fn built() -> impl Iterator<Item = BackendKind> {
        BackendKind::ALL.into_iter().filter(|k| k.is_built())
    }

    /// Name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Ort => "ort",
            BackendKind::Tract => "tract",
            BackendKind::Mlp => "mlp",
        }
    }
}

impl std::str::FromStr for BackendKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "ort" | "onnxruntime" => Ok(BackendKind::Ort),
            "tract" => Ok(BackendKind::Tract),
            "mlp" => Ok(BackendKind::Mlp),
            _ => Err(format!(
                "unknown backend '{s}': use 'ort', 'tract' or 'mlp'"
            )),
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An engine this build leaves out was asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("backend {0} is not in this build: {rebuild}", rebuild = TRACT_REBUILD)]
pub struct NotBuilt(pub BackendKind);

/// Name and shape of one model input or output.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// Name in the graph.
    pub name: String,
    /// Shape, dynamic dimensions fixed to 1.
    pub shape: Vec<usize>,
}

impl TensorSpec {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True for a zero-element tensor.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A model failed at run time. Small and `Copy`: it is counted on the hot path, not logged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RunError {
    /// ONNX Runtime returned an error.
    #[error("ONNX Runtime failed to run the model")]
    Ort,
    /// tract returned an error.
    #[error("tract failed to run the model")]
    Tract,
    /// An output came back with another number of elements than at load time.
    #[error("a model output has an unexpected size")]
    OutputSize,
}

/// A model could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ModelLoadError {
    /// The ONNX Runtime library was not found or could not be loaded.
    #[error("{0}")]
    Runtime(String),
    /// The engine refused the file.
    #[error("{backend} cannot load model {file}: {detail}")]
    Engine {
        /// Backend.
        backend: BackendKind,
        /// Model file.
        file: PathBuf,
        /// The engine's message.
        detail: String,
    },
    /// The engine is not in this build.
    #[error("model {file}: {reason}")]
    NotBuilt {
        /// Model file.
        file: PathBuf,
        /// Which engine, and how to rebuild.
        reason: NotBuilt,
    },
    /// An input or output is not a float32 tensor of known rank.
    #[error("model {file}: {what} '{name}' is {found}; only float32 tensors are supported")]
    Unsupported {
        /// Model file.
        file: PathBuf,
        /// "input" or "output".
        what: &'static str,
        /// Its name.
        name: String,
        /// What it is.
        found: String,
    },
}

/// One loaded model.
pub trait Backend: Send {
    /// Which engine this is.
    fn kind(&self) -> BackendKind;
    /// The model's inputs, in graph order.
    fn inputs(&self) -> &[TensorSpec];
    /// The model's outputs, in graph order.
    fn outputs(&self) -> &[TensorSpec];
    /// Buffer of input `i`, to be written before [`Backend::run`].
    fn input_mut(&mut self, i: usize) -> &mut [f32];
    /// Input `i` as last written.
    fn input(&self, i: usize) -> &[f32];
    /// Runs the model on the current inputs.
    fn run(&mut self) -> Result<(), RunError>;
    /// Output `i` of the last run.
    fn output(&self, i: usize) -> &[f32];
}

impl std::fmt::Debug for dyn Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Backend")
            .field("kind", &self.kind())
            .field("inputs", &self.inputs())
            .field("outputs", &self.outputs())
            .finish()
    }
}

/// Loads `file` with the chosen engine (one intra-op thread); an engine this build leaves out
/// is [`ModelLoadError::NotBuilt`].
pub fn load_model(kind: BackendKind, file: &Path) -> Result<Box<dyn Backend>, ModelLoadError> {
    Ok(match kind {
        BackendKind::Ort => Box::new(OrtBackend::load(file)?),
        #[cfg(feature = "tract")]
        BackendKind::Tract => Box::new(TractBackend::load(file)?),
        #[cfg(not(feature = "tract"))]
        BackendKind::Tract => {
            return Err(ModelLoadError::NotBuilt {
                file: file.to_path_buf(),
                reason: NotBuilt(kind),
            });
        }
        BackendKind::Mlp => Box::new(MlpBackend::load(file)?),
    })
}
