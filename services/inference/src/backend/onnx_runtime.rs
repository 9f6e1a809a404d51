//! ONNX Runtime through `ort`, with the runtime library loaded at run time.

use super::{Backend, BackendKind, ModelLoadError, RunError, TensorSpec};
use ort::environment::Environment;
use ort::memory::Allocator;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{HasSelectedOutputs, OutputSelector, RunOptions, Session};
use ort::value::{Tensor, TensorElementType, ValueType};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Environment variable naming the ONNX Runtime library (`libonnxruntime.so.1.xx`).
pub const RUNTIME_ENV: &str = "ORT_DYLIB_PATH";

/// The way on without ONNX Runtime, ending its errors: tract, which needs no library (in a
/// build without it, the command that builds it in).
#[cfg(feature = "tract")]
const WITHOUT_RUNTIME: &str = "use the tract backend (--backend tract)";
#[cfg(not(feature = "tract"))]
const WITHOUT_RUNTIME: &str = "use the tract backend (--backend tract), which this build leaves \
     out: build it in with the `tract` feature (`cargo run --release -p apf --features tract -- \
     ...`)";

/// Finds the ONNX Runtime library: `$ORT_DYLIB_PATH` if set, else one beside the running
/// binary in `../lib/` (an install from `apf bundle`: `<prefix>/bin/apf`,
/// `<prefix>/lib/libonnxruntime.so.*`), else the one the PyPI wheel put into `<workspace>/.venv`
/// (installed by `tools/scripts/setup.sh`).
pub fn find_onnxruntime() -> Result<PathBuf, String> {
    if let Some(p) = std::env::var_os(RUNTIME_ENV) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(format!(
                "{RUNTIME_ENV}={} does not name a file: point it at libonnxruntime.so (ONNX \
                 Runtime >= 1.31), unset it to use the one tools/scripts/setup.sh installs, or \
                 {WITHOUT_RUNTIME}",
                p.display()
            ))
        };
    }
    if let Some(lib) = std::env::current_exe()
        .ok()
        .and_then(|exe| Some(exe.parent()?.parent()?.join("lib")))
        && let Some(found) = onnxruntime_libraries_in(&lib).into_iter().next_back()
    {
        return Ok(found);
    }
    let venv = crate::config::workspace_root().join(".venv");
    let found = venv_libraries(&venv);
    found.into_iter().next_back().ok_or_else(|| {
        format!(
            "ONNX Runtime not found: no {RUNTIME_ENV} and no libonnxruntime.so* under {}/lib/\
             python3*/site-packages/onnxruntime/capi. Run tools/scripts/setup.sh (it installs \
             the onnxruntime wheel there), set {RUNTIME_ENV}, or {WITHOUT_RUNTIME}",
            venv.display()
        )
    })
}

/// Every `libonnxruntime.so*` in a venv, sorted by name (the last is the newest version).
fn venv_libraries(venv: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(lib) = std::fs::read_dir(venv.join("lib")) else {
        return out;
    };
    for py in lib.flatten() {
        if py.file_name().to_string_lossy().starts_with("python3") {
            out.extend(onnxruntime_libraries_in(
                &py.path().join("site-packages/onnxruntime/capi"),
            ));
        }
    }
    out.sort();
    out
}

/// Every `libonnxruntime.so*` file in `dir`, sorted by name (the last is the newest version);
/// none when `dir` cannot be read.
pub fn onnxruntime_libraries_in(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("libonnxruntime.so")
        })
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    out.sort();
    out
}

static ENVIRONMENT: OnceLock<Result<(Environment, PathBuf), String>> = OnceLock::new();

/// The process's one ONNX Runtime environment (ONNX Runtime allows only one), loading the
/// library on first use.
fn environment() -> Result<&'static Environment, ModelLoadError> {
    ENVIRONMENT
        .get_or_init(|| {
            let path = find_onnxruntime()?;
            let builder = ort::init_from(&path).map_err(|e| {
                format!(
                    "cannot load ONNX Runtime from {}: {e} (run tools/scripts/setup.sh, set \
                     {RUNTIME_ENV} to an ONNX Runtime >= 1.31, or {WITHOUT_RUNTIME})",
                    path.display()
                )
            })?;
            let env = builder
                .with_name("apf-inference")
                .with_telemetry(false)
                .build()
                .map_err(|e| format!("cannot create the ONNX Runtime environment: {e}"))?;
            Ok((env, path))
        })
        .as_ref()
        .map(|(env, _)| env)
        .map_err(|e| ModelLoadError::Runtime(e.clone()))
}

/// The ONNX Runtime library this process loaded (after the first model load), for reports.
pub fn onnxruntime_library() -> Option<String> {
    match ENVIRONMENT.get() {
        Some(Ok((_, path))) => Some(path.display().to_string()),
        _ => None,
    }
}

/// A model run by ONNX Runtime on one thread.
pub struct OrtBackend {
    session: Session,
    run_options: RunOptions<HasSelectedOutputs>,
    inputs: Vec<Tensor<f32>>,
    input_specs: Vec<TensorSpec>,
    output_specs: Vec<TensorSpec>,
    outputs: Vec<Vec<f32>>,
}

impl std::fmt::Debug for OrtBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OrtBackend")
            .field("inputs", &self.input_specs)
            .field("outputs", &self.output_specs)
            .finish()
    }
}

fn engine_error(file: &Path, e: impl std::fmt::Display) -> ModelLoadError {
    ModelLoadError::Engine {
        backend: BackendKind::Ort,
        file: file.to_path_buf(),
        detail: e.to_string(),
    }
}

fn spec_of(
    file: &Path,
    what: &'static str,
    name: &str,
    ty: &ValueType,
) -> Result<TensorSpec, ModelLoadError> {
    let unsupported = |found: String| ModelLoadError::Unsupported {
        file: file.to_path_buf(),
        what,
        name: name.to_string(),
        found,
    };
    match ty {
        ValueType::Tensor {
            ty: TensorElementType::Float32,
            shape,
            ..
        } => Ok(TensorSpec {
            name: name.to_string(),
            // A dynamic dimension (-1) is the batch axis of exported policies: one sample.
            shape: shape
                .iter()
                .map(|d| if *d < 0 { 1 } else { *d as usize })
                .collect(),
        }),
        other => Err(unsupported(format!("{other:?}"))),
    }
}

impl OrtBackend {
    /// Loads `file` with full graph optimisation and one intra-op and one inter-op thread.
    pub fn load(file: &Path) -> Result<OrtBackend, ModelLoadError> {
        let env = environment()?;
        let session = Session::builder(env)
            .map_err(|e| engine_error(file, e))?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| engine_error(file, e))?
            .with_intra_threads(1)
            .map_err(|e| engine_error(file, e))?
            .with_inter_threads(1)
            .map_err(|e| engine_error(file, e))?
            .commit_from_file(file)
            .map_err(|e| engine_error(file, e))?;
        let input_specs = session
            .inputs()
            .iter()
            .map(|o| spec_of(file, "input", o.name(), o.dtype()))
            .collect::<Result<Vec<_>, _>>()?;
        let output_specs = session
            .outputs()
            .iter()
            .map(|o| spec_of(file, "output", o.name(), o.dtype()))
            .collect::<Result<Vec<_>, _>>()?;
        if input_specs.is_empty() || input_specs.len() > crate::config::MAX_MODEL_INPUTS {
            return Err(engine_error(
                file,
                format!(
                    "{} inputs; 1..={} supported",
                    input_specs.len(),
                    crate::config::MAX_MODEL_INPUTS
                ),
            ));
        }
        let inputs = input_specs
            .iter()
            .map(|s| Tensor::from_array((s.shape.clone(), vec![0.0f32; s.len()])))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| engine_error(file, e))?;
        // Outputs are written into tensors allocated once, reused by every run.
        let mut selector = OutputSelector::default();
        for s in &output_specs {
            let t = Tensor::<f32>::new(&Allocator::default(), s.shape.clone())
                .map_err(|e| engine_error(file, e))?;
            selector = selector.preallocate(s.name.clone(), t);
        }
        let run_options = RunOptions::new()
            .map_err(|e| engine_error(file, e))?
            .with_outputs(selector);
        let outputs = output_specs.iter().map(|s| vec![0.0; s.len()]).collect();
        Ok(OrtBackend {
            session,
            run_options,
            inputs,
            input_specs,
            output_specs,
            outputs,
        })
    }
}

// The accessors read alike in the three engines (mlp.rs, onnx_runtime.rs, tract.rs): each keeps
// its tensors in its own type (ONNX Runtime's tensors, plain vectors), only the slices match.
impl Backend for OrtBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Ort
    }

    fn inputs(&self) -> &[TensorSpec] {
        &self.input_specs
    }

    fn outputs(&self) -> &[TensorSpec] {
        &self.output_specs
    }

    fn input_mut(&mut self, i: usize) -> &mut [f32] {
        self.inputs[i].extract_tensor_mut().1
    }

    fn input(&self, i: usize) -> &[f32] {
        self.inputs[i].extract_tensor().1
    }

    fn run(&mut self) -> Result<(), RunError> {
        let i = &self.inputs;
        let result = match i.len() {
            1 => self
                .session
                .run_with_options(ort::inputs![&i[0]], &self.run_options),
            2 => self
                .session
                .run_with_options(ort::inputs![&i[0], &i[1]], &self.run_options),
            3 => self
                .session
                .run_with_options(ort::inputs![&i[0], &i[1], &i[2]], &self.run_options),
            _ => self
                .session
                .run_with_options(ort::inputs![&i[0], &i[1], &i[2], &i[3]], &self.run_options),
        };
        let outputs = result.map_err(|_| RunError::Ort)?;
        for (k, buf) in self.outputs.iter_mut().enumerate() {
            let (_, data) = outputs[k]
                .try_extract_tensor::<f32>()
                .map_err(|_| RunError::Ort)?;
            if data.len() != buf.len() {
                return Err(RunError::OutputSize);
            }
            buf.copy_from_slice(data);
        }
        Ok(())
    }

    fn output(&self, i: usize) -> &[f32] {
        &self.outputs[i]
    }
}
