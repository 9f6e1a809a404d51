//! Reading an ONNX graph's constants (initializers) and node attributes.

use super::engine_error;
use crate::backend::ModelLoadError;
use crate::onnx_proto as pb;
use std::path::Path;

/// ONNX's FLOAT element type.
pub(super) const ONNX_FLOAT: i32 = 1;

/// A constant tensor of the graph (an initializer).
pub(super) struct Constant {
    pub(super) dims: Vec<usize>,
    pub(super) data: Vec<f32>,
}

/// The constant `t`, checked: float32, its data inside the file, as many values as its shape.
pub(super) fn constant(file: &Path, t: &pb::TensorProto) -> Result<Constant, ModelLoadError> {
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

/// Float attribute `name` of `node`, or `default`.
pub(super) fn attr_f(node: &pb::NodeProto, name: &str, default: f32) -> f32 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.f)
}

/// Integer attribute `name` of `node`, or `default`.
pub(super) fn attr_i(node: &pb::NodeProto, name: &str, default: i64) -> i64 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.i)
}
