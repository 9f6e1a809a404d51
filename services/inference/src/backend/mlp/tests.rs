//! Whole graphs through the engine: written as ONNX, loaded, run against the other engines in
//! the build (ONNX Runtime, and tract with the `tract` feature), or refused.

use super::*;

/// A deterministic pseudo-random sequence in [-1, 1).
pub(super) fn values(n: usize, seed: u64) -> Vec<f32> {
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

/// Small ONNX graphs written with ONNX's protobuf messages.
mod onnx {
    use crate::onnx_proto as pb;

    pub fn tensor(name: &str, dims: &[i64], data: &[f32]) -> pb::TensorProto {
        pb::TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: super::super::onnx::ONNX_FLOAT,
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
                    elem_type: super::super::onnx::ONNX_FLOAT,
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

    pub fn node(op: &str, inputs: &[&str], output: &str, attrs: &[(&str, Attr)]) -> pb::NodeProto {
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
fn gemm_graphs_with_every_activation_run_like_the_other_engines() {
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
    let references: Vec<_> = BackendKind::built()
        .filter(|k| *k != BackendKind::Mlp)
        .collect();
    assert!(references.contains(&BackendKind::Ort), "{references:?}");
    let mut kernels = vec![Kernel::Portable];
    if Kernel::detect() == Kernel::Avx2Fma {
        kernels.push(Kernel::Avx2Fma);
    }
    for reference in references {
        let mut want = crate::backend::load_model(reference, &path).unwrap();
        for kernel in &kernels {
            let mut mlp = MlpBackend::load_with(&path, *kernel).unwrap();
            assert_eq!(mlp.inputs(), want.inputs());
            assert_eq!(mlp.outputs(), want.outputs());
            for seed in 0..5 {
                let x: Vec<f32> = values(20, 100 + seed).iter().map(|v| v * 4.0).collect();
                mlp.input_mut(0).copy_from_slice(&x);
                want.input_mut(0).copy_from_slice(&x);
                mlp.run().unwrap();
                want.run().unwrap();
                for o in 0..2 {
                    for (got, w) in mlp.output(o).iter().zip(want.output(o)) {
                        assert!(
                            (got - w).abs() <= 1e-5 * (1.0 + w.abs()),
                            "{kernel:?} against {reference} output {o}: {got} vs {w}"
                        );
                    }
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
