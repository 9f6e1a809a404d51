//! The plan: the graph's nodes turned into steps over one arena, a bias `Add` or an
//! activation after a dense layer fused into it when nothing else reads the layer's output.

use super::MlpBackend;
use super::engine_error;
use super::kernel::{Act, Dense, Kernel, LANES};
use super::onnx::{Constant, ONNX_FLOAT, attr_f, attr_i, constant};
use crate::backend::{ModelLoadError, TensorSpec};
use crate::onnx_proto as pb;
use std::collections::HashMap;
use std::path::Path;

#[derive(Debug, Clone, Copy)]
pub(super) struct Slot {
    pub(super) offset: usize,
    pub(super) len: usize,
}

impl Slot {
    pub(super) fn padded(self) -> usize {
        self.len.div_ceil(LANES) * LANES
    }
}

/// What one step computes.
#[derive(Debug)]
pub(super) enum Op {
    Dense(Dense),
    /// `y = x + c`.
    AddConst(Vec<f32>),
    Unary(Act),
}

/// One operation of the plan: `op` from `src` into `dst`.
#[derive(Debug)]
pub(super) struct Step {
    pub(super) op: Op,
    pub(super) src: Slot,
    pub(super) dst: Slot,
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

/// Turns the graph's nodes into steps over one arena.
pub(super) struct Builder<'a> {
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

/// A graph input's shape: it must be a float tensor of known rank; a symbolic dimension is
/// the batch axis of exported policies, one sample.
fn input_shape(file: &Path, input: &pb::ValueInfoProto) -> Result<Vec<usize>, ModelLoadError> {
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
    Ok(shape
        .dim
        .iter()
        .map(|d| match d.value {
            Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) if v > 0 => v as usize,
            _ => 1,
        })
        .collect())
}

impl<'a> Builder<'a> {
    pub(super) fn new(
        file: &'a Path,
        graph: &'a pb::GraphProto,
    ) -> Result<Builder<'a>, ModelLoadError> {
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
            b.add_input(input)?;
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

    /// A runtime input of the graph: a float tensor of known rank, given its slot.
    fn add_input(&mut self, input: &pb::ValueInfoProto) -> Result<(), ModelLoadError> {
        let shape = input_shape(self.file, input)?;
        let slot = self.alloc(shape.iter().product());
        self.input_slots.push(slot);
        self.input_specs.push(TensorSpec {
            name: input.name.clone(),
            shape: shape.clone(),
        });
        self.values.insert(
            input.name.clone(),
            Value {
                slot,
                shape,
                dense_step: None,
            },
        );
        Ok(())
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

    /// A step computing `op` element-wise from `x` into a new value of `x`'s size.
    fn elementwise(
        &mut self,
        node: &pb::NodeProto,
        x: Value,
        shape: Vec<usize>,
        op: Op,
    ) -> Result<(), ModelLoadError> {
        let dst = self.alloc(x.slot.len);
        self.steps.push(Step {
            op,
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

    pub(super) fn node(&mut self, node: &'a pb::NodeProto) -> Result<(), ModelLoadError> {
        if !node.domain.is_empty() && node.domain != "ai.onnx" {
            return Err(self.refuse(node, &format!("domain '{}'", node.domain)));
        }
        match node.op_type.as_str() {
            "MatMul" => self.matmul(node),
            "Gemm" => self.gemm(node),
            "Add" => self.add(node),
            _ => self.activation(node),
        }
    }

    /// `MatMul` by a constant matrix: a dense layer.
    fn matmul(&mut self, node: &'a pb::NodeProto) -> Result<(), ModelLoadError> {
        let (x, w, _) = self.split(node)?;
        let [n_in, n_out] = w.dims[..] else {
            return Err(self.refuse(node, "weights are not a matrix"));
        };
        let w = w.data.clone();
        self.dense(node, x, n_in, n_out, &w, None)
    }

    /// `Gemm` with a constant B (and C): a dense layer, `alpha` and `beta` folded in.
    fn gemm(&mut self, node: &'a pb::NodeProto) -> Result<(), ModelLoadError> {
        if attr_i(node, "transA", 0) != 0 {
            return Err(self.refuse(node, "transA = 1"));
        }
        let (alpha, beta) = (attr_f(node, "alpha", 1.0), attr_f(node, "beta", 1.0));
        let (a, b) = match node.input.as_slice() {
            [a, b] | [a, b, _] => (a, b),
            _ => return Err(self.refuse(node, "expects two or three operands")),
        };
        let (Some(x), Some(w)) = (self.values.get(a).cloned(), self.constants.get(b.as_str()))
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

    /// `Add` of a constant: into the dense layer before it as its bias, when it can be.
    fn add(&mut self, node: &'a pb::NodeProto) -> Result<(), ModelLoadError> {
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
        self.elementwise(node, x, shape, Op::AddConst(c))
    }

    /// An element-wise activation: into the dense layer before it, when it can be.
    fn activation(&mut self, node: &'a pb::NodeProto) -> Result<(), ModelLoadError> {
        let act = match node.op_type.as_str() {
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
        let shape = x.shape.clone();
        self.elementwise(node, x, shape, Op::Unary(act))
    }

    pub(super) fn finish(self, kernel: Kernel) -> Result<MlpBackend, ModelLoadError> {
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
