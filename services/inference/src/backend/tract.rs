//! tract: a pure-Rust ONNX engine, for machines where ONNX Runtime cannot be installed.

use super::{Backend, BackendKind, ModelLoadError, RunError, TensorSpec};
use std::path::Path;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::DimLike;
use tract_onnx::tract_core::plan::SimpleState;
use tract_onnx::tract_hir::infer::Factoid;

type Plan = TypedSimplePlan;

/// A model run by tract.
pub struct TractBackend {
    state: TypedSimpleState,
    _plan: Arc<Plan>,
    input_specs: Vec<TensorSpec>,
    output_specs: Vec<TensorSpec>,
    inputs: Vec<Vec<f32>>,
    outputs: Vec<Vec<f32>>,
}

impl std::fmt::Debug for TractBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TractBackend")
            .field("inputs", &self.input_specs)
            .field("outputs", &self.output_specs)
            .finish()
    }
}

fn engine_error(file: &Path, e: impl std::fmt::Display) -> ModelLoadError {
    ModelLoadError::Engine {
        backend: BackendKind::Tract,
        file: file.to_path_buf(),
        detail: format!("{e:#}"),
    }
}

impl TractBackend {
    /// Parses, types (dynamic dimensions fixed to 1) and optimises `file`.
    pub fn load(file: &Path) -> Result<TractBackend, ModelLoadError> {
        let mut model = tract_onnx::onnx()
            .model_for_path(file)
            .map_err(|e| engine_error(file, e))?;
        let n_inputs = model.inputs.len();
        if n_inputs == 0 || n_inputs > crate::config::MAX_MODEL_INPUTS {
            return Err(engine_error(
                file,
                format!(
                    "{n_inputs} inputs; 1..={} supported",
                    crate::config::MAX_MODEL_INPUTS
                ),
            ));
        }
        let input_specs = fix_inputs(file, &mut model)?;
        let output_names: Vec<String> = model
            .outputs
            .iter()
            .map(|o| {
                model
                    .outlet_label(*o)
                    .map(str::to_string)
                    .unwrap_or_else(|| model.node(o.node).name.clone())
            })
            .collect();
        let typed = model.into_optimized().map_err(|e| engine_error(file, e))?;
        let output_specs = output_specs(file, &typed, output_names)?;
        let plan = typed.into_runnable().map_err(|e| engine_error(file, e))?;
        let state = SimpleState::new(&plan).map_err(|e| engine_error(file, e))?;
        let inputs = input_specs.iter().map(|s| vec![0.0; s.len()]).collect();
        let outputs = output_specs.iter().map(|s| vec![0.0; s.len()]).collect();
        Ok(TractBackend {
            state,
            _plan: plan,
            input_specs,
            output_specs,
            inputs,
            outputs,
        })
    }
}

/// Each input must be a float tensor of known rank; its shape is fixed (a symbolic dimension
/// to 1) so that tract can type the model. Returns the inputs' specs.
fn fix_inputs(file: &Path, model: &mut InferenceModel) -> Result<Vec<TensorSpec>, ModelLoadError> {
    let mut input_specs = Vec::with_capacity(model.inputs.len());
    for i in 0..model.inputs.len() {
        let outlet = model.inputs[i];
        let name = model.node(outlet.node).name.clone();
        let fact = model
            .input_fact(i)
            .map_err(|e| engine_error(file, e))?
            .clone();
        let unsupported = |found: String| ModelLoadError::Unsupported {
            file: file.to_path_buf(),
            what: "input",
            name: name.clone(),
            found,
        };
        match fact.datum_type.concretize() {
            Some(DatumType::F32) => {}
            other => return Err(unsupported(format!("of type {other:?}"))),
        }
        let Some(dims) = fact.shape.concretize() else {
            return Err(unsupported("of unknown rank".to_string()));
        };
        // A symbolic dimension is the batch axis of exported policies: one sample.
        let shape: Vec<usize> = dims.iter().map(|d| d.to_usize().unwrap_or(1)).collect();
        model
            .set_input_fact(i, f32::fact(&shape).into())
            .map_err(|e| engine_error(file, e))?;
        input_specs.push(TensorSpec { name, shape });
    }
    Ok(input_specs)
}

/// The typed model's outputs, which must be float tensors, named `names`.
fn output_specs(
    file: &Path,
    typed: &TypedModel,
    names: Vec<String>,
) -> Result<Vec<TensorSpec>, ModelLoadError> {
    let mut output_specs = Vec::with_capacity(names.len());
    for (i, name) in names.into_iter().enumerate() {
        let fact = typed.output_fact(i).map_err(|e| engine_error(file, e))?;
        if fact.datum_type != DatumType::F32 {
            return Err(ModelLoadError::Unsupported {
                file: file.to_path_buf(),
                what: "output",
                name,
                found: format!("of type {:?}", fact.datum_type),
            });
        }
        let shape: Vec<usize> = fact
            .shape
            .iter()
            .map(|d| d.to_usize().unwrap_or(1))
            .collect();
        output_specs.push(TensorSpec { name, shape });
    }
    Ok(output_specs)
}

// The accessors read alike in the three engines (mlp.rs, onnx_runtime.rs, tract.rs): each keeps
// its tensors in its own type (ONNX Runtime's tensors, plain vectors), only the slices match.
impl Backend for TractBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Tract
    }

    fn inputs(&self) -> &[TensorSpec] {
        &self.input_specs
    }

    fn outputs(&self) -> &[TensorSpec] {
        &self.output_specs
    }

    fn input_mut(&mut self, i: usize) -> &mut [f32] {
        &mut self.inputs[i]
    }

    fn input(&self, i: usize) -> &[f32] {
        &self.inputs[i]
    }

    fn run(&mut self) -> Result<(), RunError> {
        let mut values: TVec<TValue> = TVec::new();
        for (spec, buf) in self.input_specs.iter().zip(&self.inputs) {
            let t = Tensor::from_shape(&spec.shape, buf).map_err(|_| RunError::Tract)?;
            values.push(t.into_tvalue());
        }
        let out = self.state.run(values).map_err(|_| RunError::Tract)?;
        for (k, buf) in self.outputs.iter_mut().enumerate() {
            let data = out
                .get(k)
                .ok_or(RunError::OutputSize)?
                .try_as_plain_ram()
                .and_then(|v| v.as_slice::<f32>())
                .map_err(|_| RunError::Tract)?;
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
