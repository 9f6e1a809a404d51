//! Which engine runs a policy when `--backend` is not given, and why: the built-in MLP engine on
//! a graph it runs and reproduces (checked against ONNX Runtime at load), ONNX Runtime on a graph
//! it cannot run or whose actions it does not reproduce to 1e-5; a forced `mlp` on either is an
//! error naming the policy config. Real ONNX files, written here with ONNX's protobuf messages ([`inference::onnx_proto`]).

mod common;

use common::*;
use inference::backend::BackendKind;
use inference::onnx_proto as pb;
use inference::select::{self, BackendRequest, ChoiceReason, FrameSource, MLP_TOLERANCE};
use prost::Message as _;
use std::path::{Path, PathBuf};

/// The shipped Agile-PF config with absolute model paths, the actor replaced by `actor` when
/// given, and `extra` appended; written into `dir`.
fn agile_pf_with(dir: &Path, actor: Option<&Path>, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(policies().join("agile_pf.toml")).unwrap();
    let mut text = text.replace("../fixtures", &fixtures().display().to_string());
    if let Some(actor) = actor {
        let shipped = format!("{}/agile_pf_actor.onnx", fixtures().display());
        assert!(text.contains(&shipped));
        text = text.replace(&shipped, &actor.display().to_string());
    }
    let path = dir.join("policy.toml");
    std::fs::write(&path, text + extra).unwrap();
    path
}

fn read_actor() -> pb::ModelProto {
    let bytes = std::fs::read(fixtures().join("agile_pf_actor.onnx")).unwrap();
    pb::ModelProto::decode(bytes.as_slice()).unwrap()
}

fn write_model(dir: &Path, name: &str, m: &pb::ModelProto) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, m.encode_to_vec()).unwrap();
    path
}

fn floats_of(t: &pb::TensorProto) -> Vec<f32> {
    t.raw_data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn set_floats(t: &mut pb::TensorProto, v: &[f32]) {
    t.raw_data = v.iter().flat_map(|x| x.to_le_bytes()).collect();
}

/// The shipped actor with its last layer's weights changed by `edit` (the initializer feeding
/// the graph's last MatMul or Gemm).
fn actor_with_last_weights(dir: &Path, name: &str, edit: impl Fn(&mut Vec<f32>)) -> PathBuf {
    let mut m = read_actor();
    let g = m.graph.as_mut().unwrap();
    let last = g
        .node
        .iter()
        .rev()
        .find(|n| n.op_type == "MatMul" || n.op_type == "Gemm")
        .expect("the actor has a dense layer");
    let w = last.input[1].clone();
    let t = g.initializer.iter_mut().find(|t| t.name == w).unwrap();
    assert!(
        !t.raw_data.is_empty(),
        "the fixtures keep weights as raw data"
    );
    let mut v = floats_of(t);
    edit(&mut v);
    set_floats(t, &v);
    write_model(dir, name, &m)
}

/// The shipped actor with a Softplus after its output: an op ONNX Runtime runs and the MLP
/// engine does not.
fn actor_with_softplus(dir: &Path) -> PathBuf {
    let mut m = read_actor();
    let g = m.graph.as_mut().unwrap();
    let out = g.output[0].name.clone();
    let inner = format!("{out}_before_softplus");
    for n in &mut g.node {
        for o in &mut n.output {
            if *o == out {
                *o = inner.clone();
            }
        }
    }
    g.node.push(pb::NodeProto {
        name: "softplus_out".into(),
        op_type: "Softplus".into(),
        input: vec![inner],
        output: vec![out],
        ..Default::default()
    });
    write_model(dir, "softplus_actor.onnx", &m)
}

fn profile() -> robots::RobotProfile {
    robots::RobotProfile::load(&crate_dir().join("../../rt/robots/agile_pf_sim.toml")).unwrap()
}

#[test]
fn a_graph_the_mlp_engine_runs_and_reproduces_runs_on_it() {
    let loaded = load_on(&policies().join("agile_pf.toml"), "agile_pf");
    let p = profile();
    let (policy, choice) = select::choose(&loaded, BackendRequest::Auto, Some(&p)).unwrap();
    assert_eq!(policy.backend(), BackendKind::Mlp);
    assert_eq!(choice.kind, BackendKind::Mlp);
    assert_eq!(choice.reason, ChoiceReason::MlpMatches);
    let c = choice.check.as_ref().unwrap();
    assert_eq!(c.reference, BackendKind::Ort);
    assert_eq!(c.frames, select::GENERATED_FRAMES);
    assert_eq!(c.source, FrameSource::Generated(Some(p.name.clone())));
    assert!(c.passed() && c.max_abs_delta <= MLP_TOLERANCE, "{c:?}");
    let line = choice.line();
    assert!(
        line.starts_with("backend mlp:") && line.contains("against ort"),
        "{line}"
    );
    // The check's steps are not the run's: the chosen policy starts with clean counters.
    assert_eq!(policy.counters().steps, 0);
    // The same frames every load: the same figure.
    let (_, again) = select::choose(&loaded, BackendRequest::Auto, Some(&p)).unwrap();
    assert_eq!(again.check.unwrap().max_abs_delta, c.max_abs_delta);
    // Forced, the MLP engine passes the same check and says it was forced.
    let (policy, forced) =
        select::choose(&loaded, BackendRequest::Forced(BackendKind::Mlp), None).unwrap();
    assert_eq!(policy.backend(), BackendKind::Mlp);
    assert_eq!(forced.reason, ChoiceReason::Forced);
    assert_eq!(forced.check.unwrap().source, FrameSource::Generated(None));
    // Forcing another engine runs it, unchecked.
    let (policy, ort) =
        select::choose(&loaded, BackendRequest::Forced(BackendKind::Ort), None).unwrap();
    assert_eq!(
        (policy.backend(), ort.reason),
        (BackendKind::Ort, ChoiceReason::Forced)
    );
    assert!(ort.check.is_none());
}

#[test]
fn recorded_check_frames_named_by_the_config_are_used_and_bad_ones_refused() {
    let dir = tempfile::tempdir().unwrap();
    let frames = fixtures().join("reference_agile_pf.json");
    let config = agile_pf_with(
        dir.path(),
        None,
        &format!("\n[backend]\ncheck_frames = \"{}\"\n", frames.display()),
    );
    let loaded = load_on(&config, "agile_pf");
    let (_, choice) = select::choose(&loaded, BackendRequest::Auto, None).unwrap();
    assert_eq!(choice.kind, BackendKind::Mlp);
    let c = choice.check.unwrap();
    let recorded = load_reference("reference_agile_pf.json")["steps"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(c.frames, recorded);
    assert_eq!(c.source, FrameSource::Recorded(frames));

    // A file that is not frames: an error naming the config, the key and the file.
    let bad = dir.path().join("frames.json");
    std::fs::write(&bad, r#"{"steps": [{"frame": {"quat": [1, 0, 0, 0]}}]}"#).unwrap();
    let config = agile_pf_with(
        dir.path(),
        None,
        &format!("\n[backend]\ncheck_frames = \"{}\"\n", bad.display()),
    );
    let loaded = load_on(&config, "agile_pf");
    let e = select::choose(&loaded, BackendRequest::Auto, None)
        .unwrap_err()
        .to_string();
    for want in ["policy.toml", "backend.check_frames", "frames.json", "quat"] {
        assert!(e.contains(want), "{want}: {e}");
    }
}

#[test]
fn a_graph_the_mlp_engine_cannot_run_runs_on_ort_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let actor = actor_with_softplus(dir.path());
    let config = agile_pf_with(dir.path(), Some(&actor), "");
    let loaded = load_on(&config, "agile_pf");
    let (policy, choice) = select::choose(&loaded, BackendRequest::Auto, None).unwrap();
    assert_eq!(policy.backend(), BackendKind::Ort);
    assert_eq!(choice.reason, ChoiceReason::MlpCannotRun);
    assert!(choice.check.is_none());
    let line = choice.line();
    assert!(
        line.starts_with("backend ort:")
            && line.contains("Softplus")
            && line.contains("cannot run"),
        "{line}"
    );
    // Forced: an error naming the policy config and the node.
    let e = select::choose(&loaded, BackendRequest::Forced(BackendKind::Mlp), None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&config.display().to_string()) && e.contains("Softplus"),
        "{e}"
    );
}

#[test]
fn a_tampered_weight_fails_the_check_against_the_untampered_policy() {
    let dir = tempfile::tempdir().unwrap();
    let tampered = actor_with_last_weights(dir.path(), "tampered.onnx", |w| w[7] += 1e-2);
    let shipped = load_on(&policies().join("agile_pf.toml"), "agile_pf");
    let sub = dir.path().join("t");
    std::fs::create_dir(&sub).unwrap();
    let loaded = load_on(&agile_pf_with(&sub, Some(&tampered), ""), "agile_pf");
    let frames = select::check_frames(&shipped, None).unwrap();
    let mut candidate = inference::Policy::from_loaded(loaded, BackendKind::Mlp).unwrap();
    let mut reference = inference::Policy::from_loaded(shipped.clone(), BackendKind::Ort).unwrap();
    let c = select::compare(&mut candidate, &mut reference, &frames);
    assert!(!c.passed() && c.max_abs_delta > MLP_TOLERANCE, "{c:?}");
    assert!(c.describe().contains("> 1e-5"), "{}", c.describe());
    // The untampered pair passes on the same frames.
    let mut candidate = inference::Policy::from_loaded(shipped.clone(), BackendKind::Mlp).unwrap();
    let c = select::compare(&mut candidate, &mut reference, &frames);
    assert!(c.passed(), "{c:?}");
}

#[test]
fn weights_the_engines_round_differently_beyond_the_tolerance_are_refused_for_mlp() {
    // The last layer scaled up 10^4: actions of ~10^3, where one float32 rounding step is
    // ~10^-4, so the engines' different summation orders leave them further apart than 1e-5.
    let dir = tempfile::tempdir().unwrap();
    let actor = actor_with_last_weights(dir.path(), "scaled.onnx", |w| {
        w.iter_mut().for_each(|x| *x *= 1e4)
    });
    let config = agile_pf_with(dir.path(), Some(&actor), "");
    let loaded = load_on(&config, "agile_pf");
    let (policy, choice) = select::choose(&loaded, BackendRequest::Auto, None).unwrap();
    assert_eq!(policy.backend(), BackendKind::Ort);
    assert_eq!(choice.reason, ChoiceReason::MlpDiffers);
    let c = choice.check.as_ref().unwrap();
    assert!(c.max_abs_delta > MLP_TOLERANCE, "{c:?}");
    assert_eq!(
        policy.counters().steps,
        0,
        "the check's steps are forgotten"
    );
    let line = choice.line();
    assert!(
        line.starts_with("backend ort:") && line.contains("differ"),
        "{line}"
    );
    let e = select::choose(&loaded, BackendRequest::Forced(BackendKind::Mlp), None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&config.display().to_string()) && e.contains("--backend mlp refused"),
        "{e}"
    );
}
