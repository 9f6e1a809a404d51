//! ONNX's protobuf messages (`ModelProto`, `GraphProto`, `NodeProto`, `TensorProto`, ...),
//! decoded and encoded by `prost`: the built-in MLP engine reads a model's graph through them,
//! and the tests write their small graphs with them. ONNX Runtime and tract read the files
//! themselves.
//!
//! `onnx_proto/onnx.rs` is generated, not written by hand: prost-build's output for ONNX's
//! schema `proto/onnx.proto3` (IR version 8), as tract-onnx 0.23 ships it (its
//! `src/prost/onnx.rs`, MIT OR Apache-2.0). Kept here so that the built-in engine reads a model
//! without building tract (the `tract` feature), and reads it exactly as it did through tract's
//! copy. To regenerate it: `prost_build::Config::new().out_dir(DIR).compile_protos(
//! &["proto/onnx.proto3"], &["proto/"])` with `protoc` on the path.
//!
//! ```
//! use inference::onnx_proto::ModelProto;
//! use prost::Message as _;
//!
//! let bytes = std::fs::read("fixtures/agile_pf_actor.onnx")?;
//! let model = ModelProto::decode(bytes.as_slice())?;
//! assert!(model.graph.is_some_and(|g| !g.node.is_empty()));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

// Generated code: its doc comments are ONNX's, its shapes prost's.
#![allow(clippy::all, missing_docs, rustdoc::all)]

include!("onnx_proto/onnx.rs");
