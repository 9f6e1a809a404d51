//! Recorded sensor sequences through both shipped configs and both backends: the observation
//! term by term, the history order, each model's inputs and outputs, and the action, against
//! the references computed by numpy in fixtures/make_fixtures.py (no Python runs here).

mod common;

use common::*;
use inference::backend::BackendKind;
use inference::policy::Policy;
use serde_json::Value;
use std::path::Path;

/// Observation and model inputs: float32 vs float64 arithmetic.
const OBS_ABS: f32 = 2e-5;
/// Model outputs and actions: float32 networks vs a float64 forward pass.
const NET_ABS: f32 = 2e-4;
const NET_REL: f32 = 2e-4;

/// The robot a reference was computed for: its config's name (`policies/tron1.toml` runs on
/// `rt/robots/tron1.toml`), whose torque limits the clamp takes.
fn robot_of(reference: &Value) -> robots::RobotProfile {
    let config = Path::new(reference["config"].as_str().unwrap());
    robot(config.file_stem().unwrap().to_str().unwrap())
}

fn replay(config: &Path, reference: &Value, kind: BackendKind) {
    let mut policy = Policy::load_for_robot(config, Some(&robot_of(reference)), kind)
        .unwrap_or_else(|e| panic!("{kind}: loading {}: {e}", config.display()));
    let layout = policy.observation().observation_layout();
    let steps = reference["steps"].as_array().unwrap();
    assert!(
        steps.len() >= 30,
        "a recorded sequence of at least 30 steps"
    );
    let mut resets = 0;
    for (k, step) in steps.iter().enumerate() {
        let at = |what: &str| format!("{kind} step {k}: {what}");
        if step["reset_before"].as_bool().unwrap() {
            policy.reset();
            resets += 1;
        }
        let frame = frame_of(&step["frame"]);
        let out = policy.step(&frame);

        // The observation, term by term: kind, position and values.
        let terms = step["terms"].as_array().unwrap();
        assert_eq!(layout.len(), terms.len(), "{}", at("term count"));
        let obs = policy.observation().observation();
        for ((kind_, range), t) in layout.iter().zip(terms) {
            assert_eq!(
                kind_.name(),
                t["kind"].as_str().unwrap(),
                "{}",
                at("term order")
            );
            assert_eq!(
                range.start as u64,
                t["start"].as_u64().unwrap(),
                "{}",
                at("term offset")
            );
            assert_close(
                &at(&format!("term {}", kind_.name())),
                &obs[range.clone()],
                &floats(&t["values"]),
                OBS_ABS,
                1e-6,
            );
        }
        assert_close(
            &at("observation"),
            obs,
            &floats(&step["observation"]),
            OBS_ABS,
            1e-6,
        );
        for (name, values) in step["groups"].as_object().unwrap() {
            let g = policy.observation().group(name).expect("group exists");
            assert_close(
                &at(&format!("group {name}")),
                g,
                &floats(values),
                OBS_ABS,
                1e-6,
            );
        }
        // Each model input (for the encoder: the history in its configured order).
        for (key, values) in step["model_inputs"].as_object().unwrap() {
            let (model, input) = key.split_once('.').unwrap();
            let got = policy
                .model_input(model, input)
                .expect("model input exists");
            assert_close(
                &at(&format!("input {key}")),
                got,
                &floats(values),
                NET_ABS,
                NET_REL,
            );
        }
        for (key, values) in step["model_outputs"].as_object().unwrap() {
            let (model, output) = key.split_once('.').unwrap();
            let got = policy
                .model_output(model, output)
                .expect("model output exists");
            assert_close(
                &at(&format!("output {key}")),
                got,
                &floats(values),
                NET_ABS,
                NET_REL,
            );
        }
        assert_close(
            &at("raw (clipped) action"),
            &out.raw,
            &floats(&step["raw"]),
            NET_ABS,
            NET_REL,
        );
        assert_close(
            &at("torque-clamped action"),
            &out.applied,
            &floats(&step["applied"]),
            NET_ABS,
            NET_REL,
        );
        assert_close(
            &at("q targets"),
            &out.q_target_rad,
            &floats(&step["q_target_rad"]),
            NET_ABS,
            NET_REL,
        );
        assert_close(
            &at("last action"),
            policy.last_action(),
            &floats(&step["last_action"]),
            NET_ABS,
            NET_REL,
        );
        assert_eq!(
            out.flags as u64,
            step["flags"].as_u64().unwrap(),
            "{}",
            at("flags")
        );
    }
    assert!(
        resets >= 1,
        "the sequence restarts an episode at least once"
    );
}

fn history_check(config: &Path, reference: &Value, order_newest_first: bool) {
    // Independent of the reference's model inputs: the encoder input's newest block is o_t.
    let mut policy =
        Policy::load_for_robot(config, Some(&robot_of(reference)), BackendKind::Ort).unwrap();
    let n = policy.observation().observation_size();
    let steps = reference["steps"].as_array().unwrap();
    let mut seen: Vec<Vec<f32>> = Vec::new();
    for step in steps.iter().take(8) {
        policy.step(&frame_of(&step["frame"]));
        seen.push(policy.observation().observation().to_vec());
    }
    let (model, input) = policy.config().config.models[0]
        .inputs
        .first()
        .map(|i| {
            (
                policy.config().config.models[0].name.clone(),
                i.name.clone(),
            )
        })
        .unwrap();
    let h = policy.model_input(&model, &input).unwrap().to_vec();
    let len = h.len() / n;
    for age in 0..len.min(seen.len()) {
        let block = if order_newest_first {
            age
        } else {
            len - 1 - age
        };
        let expected = &seen[seen.len() - 1 - age];
        assert_eq!(
            &h[block * n..(block + 1) * n],
            expected.as_slice(),
            "o_(t-{age})"
        );
    }
}

#[test]
fn agile_pf_reference_models_match_the_numpy_reference_on_every_backend() {
    let config = policies().join("agile_pf.toml");
    let reference = load_reference("reference_agile_pf.json");
    for kind in BackendKind::built() {
        replay(&config, &reference, kind);
    }
    history_check(&config, &reference, true);
}

#[test]
fn tron1_layout_with_stand_in_models_matches_the_numpy_reference_on_every_backend() {
    let dir = tempfile::tempdir().unwrap();
    let config = tron1_layout_config(dir.path());
    let reference = load_reference("reference_tron1_layout.json");
    for kind in BackendKind::built() {
        replay(&config, &reference, kind);
    }
    history_check(&config, &reference, false);
}

#[test]
fn the_vendor_tron1_policy_matches_its_reference_on_every_backend() {
    let Some(_) = vendor_policy_dir("the_vendor_tron1_policy_matches_its_reference") else {
        return;
    };
    let config = policies().join("tron1.toml");
    let reference = load_reference("reference_tron1_vendor.json");
    for kind in BackendKind::built() {
        replay(&config, &reference, kind);
    }
}
