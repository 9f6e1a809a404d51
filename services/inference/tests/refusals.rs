//! What the service refuses, and how it says so: config keys unknown or out of range, models
//! whose inputs or outputs disagree with the config, a missing ONNX Runtime library, an engine
//! the build leaves out; and at run
//! time, NaN / infinite / out-of-range actions flagged and counted, never marked valid.

mod common;

use common::*;
use inference::backend::BackendKind;
use inference::policy::{Policy, PolicyLoadError};
use shm_types::action_flags;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Writes `text` as a config in `dir` (model paths in it are absolute or relative to `dir`).
fn write_config(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("policy.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The shipped Agile-PF config, edited by `edit`, written into `dir` with absolute model paths.
fn agile_pf_edited(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(policies().join("agile_pf.toml")).unwrap();
    let fixtures = fixtures().display().to_string();
    let text = text.replace("../fixtures", &fixtures);
    write_config(dir, &edit(text))
}

fn load_err(config: &Path, kind: BackendKind) -> String {
    match Policy::load(config, kind) {
        Ok(_) => panic!("{kind}: {} loaded but should be refused", config.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_mentions(msg: &str, needles: &[&str]) {
    for n in needles {
        assert!(msg.contains(n), "error '{msg}' does not mention '{n}'");
    }
}

#[test]
fn an_unknown_config_key_is_refused_naming_the_key_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let config = agile_pf_edited(dir.path(), |t| {
        t.replace("[history]\n", "[history]\nlenght = 5\n")
    });
    let msg = load_err(&config, BackendKind::Mlp);
    assert_mentions(&msg, &["policy.toml", "lenght"]);
}

#[test]
fn out_of_range_values_are_refused_naming_the_key() {
    let cases: [(&str, &str, &str, &str); 5] = [
        (
            "rate_hz = 50.0",
            "rate_hz = 5000.0",
            "policy.rate_hz",
            "5000",
        ),
        ("length = 5", "length = 0", "history.length", "outside"),
        (
            "clip = 100.0\nlast_action",
            "clip = -1.0\nlast_action",
            "action.clip",
            "> 0",
        ),
        (
            "default_joint_pos_rad = [0.0, 0.35, 0.7, 0.0, 0.35, 0.7]",
            "default_joint_pos_rad = [0.0, 0.35, 0.7]",
            "robot.default_joint_pos_rad",
            "3 elements, 6 expected",
        ),
        (
            "[action.torque_limit]\n",
            "[action.torque_limit]\nmax_torque_nm = 0.0\n",
            "action.torque_limit.max_torque_nm",
            "> 0",
        ),
    ];
    for (from, to, key, why) in cases {
        let dir = tempfile::tempdir().unwrap();
        let config = agile_pf_edited(dir.path(), |t| {
            assert!(t.contains(from), "agile_pf.toml contains '{from}'");
            t.replacen(from, to, 1)
        });
        let msg = load_err(&config, BackendKind::Mlp);
        assert_mentions(&msg, &["policy.toml", key, why]);
    }
}

/// The torque-aware clamp of `config` loaded on `robot` (None: without a profile).
fn clamp_on(config: &Path, robot: Option<&robots::RobotProfile>) -> Result<[f32; 6], String> {
    let loaded = inference::PolicyConfig::load(config)
        .and_then(|l| l.for_robot(robot))
        .map_err(|e| e.to_string())?;
    let clamp = loaded
        .config
        .torque_limit()
        .map_err(|(k, r)| format!("{k}: {r}"))?;
    Ok(clamp.expect("agile_pf.toml has the clamp").max_torque_nm)
}

#[test]
fn the_clamp_takes_the_profiles_torque_limits_unless_the_policy_states_a_lower_one() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = policies().join("agile_pf.toml");
    let mut profile = robot("agile_pf");
    profile.limits[2].torque_nm = 60.0;
    assert_eq!(
        clamp_on(&shipped, Some(&profile)).unwrap(),
        [90.0, 90.0, 60.0, 90.0, 90.0, 90.0],
        "the profile's limit, per joint"
    );
    // The limit the policy was trained with, below the actuators': kept.
    let own = |v: &str| {
        agile_pf_edited(dir.path(), |t| {
            t.replace(
                "[action.torque_limit]\n",
                &format!("[action.torque_limit]\nmax_torque_nm = {v}\n"),
            )
        })
    };
    assert_eq!(clamp_on(&own("50.0"), Some(&profile)).unwrap(), [50.0; 6]);
    // Above the actuators' at one joint: refused, naming the file, key, joint and the
    // profile's value.
    let msg = clamp_on(&own("80.0"), Some(&profile)).unwrap_err();
    assert_mentions(
        &msg,
        &[
            "policy.toml",
            "action.torque_limit.max_torque_nm",
            "80 N·m at joint 2 (l_knee)",
            "'agile_pf'",
            "60 N·m",
            "torque_nm",
        ],
    );
    // Without a profile, the policy's own limit is all there is ...
    assert_eq!(clamp_on(&own("80.0"), None).unwrap(), [80.0; 6]);
    // ... and without either, the policy is refused naming the key.
    let msg = clamp_on(&shipped, None).unwrap_err();
    assert_mentions(
        &msg,
        &["action.torque_limit.max_torque_nm", "missing", "--profile"],
    );
    let msg = load_err(&shipped, BackendKind::Mlp);
    assert_mentions(
        &msg,
        &[
            "agile_pf.toml",
            "action.torque_limit.max_torque_nm",
            "--profile",
        ],
    );
}

#[test]
fn model_inputs_and_outputs_that_disagree_with_the_config_are_refused_on_every_backend() {
    // (edit, what the error must name)
    let cases: [(&str, &str, &[&str]); 4] = [
        // History of 4 instead of 5: the encoder input gets 108 elements, the model wants 135.
        (
            "length = 5",
            "length = 4",
            &["encoder", "obs_history", "108", "135"],
        ),
        // An input name the graph does not have.
        (
            "name = \"obs_history\"",
            "name = \"history_in\"",
            &["encoder", "history_in", "obs_history"],
        ),
        // An output size that disagrees (the reference encoder's latent has 16).
        ("size = 16", "size = 8", &["encoder", "implicit", "8", "16"]),
        // An output name the graph does not have.
        (
            "name = \"actions\"\nsize = 6",
            "name = \"act\"\nsize = 6",
            &["actor", "act", "actions"],
        ),
    ];
    for kind in BackendKind::built() {
        for (from, to, needles) in cases {
            let dir = tempfile::tempdir().unwrap();
            let config = agile_pf_edited(dir.path(), |t| {
                assert!(t.contains(from), "agile_pf.toml contains '{from}'");
                let t = t.replacen(from, to, 1);
                // Keep the action source consistent with a renamed output.
                if to.starts_with("name = \"act\"") {
                    t.replace("source = \"actor.actions\"", "source = \"actor.act\"")
                } else {
                    t
                }
            });
            let msg = load_err(&config, kind);
            assert_mentions(&msg, needles);
            let e = Policy::load(&config, kind).unwrap_err();
            assert!(
                matches!(e, PolicyLoadError::Mismatch { .. }),
                "{kind}: {from} -> {to}: a mismatch, got {e:?}"
            );
        }
    }
}

#[test]
fn a_missing_model_file_is_refused_naming_the_key_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let config = agile_pf_edited(dir.path(), |t| {
        t.replace("agile_pf_actor.onnx", "no_such_actor.onnx")
    });
    let msg = load_err(&config, BackendKind::Ort);
    assert_mentions(&msg, &["models[1].file", "no_such_actor.onnx"]);
}

fn check_with_runtime(lib: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_apf-inference"))
        .args(["--check", "--backend", "ort", "--config"])
        .arg(policies().join("agile_pf.toml"))
        .arg("--profile")
        .arg(crate_dir().join("../../rt/robots/agile_pf_sim.toml"))
        .env("ORT_DYLIB_PATH", lib)
        .output()
        .unwrap()
}

#[test]
fn a_missing_or_broken_onnx_runtime_is_a_clear_error_not_a_crash() {
    // In a child process: the runtime is loaded once per process.
    let out = check_with_runtime(Path::new("/nonexistent/libonnxruntime.so.1.32.0"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert_mentions(
        &stderr,
        &["ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so", "tract"],
    );

    // A file that is not a shared library.
    let out = check_with_runtime(&policies().join("agile_pf.toml"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert_mentions(&stderr, &["cannot load ONNX Runtime", "agile_pf.toml"]);

    // And tract needs no runtime at all (in a build with it).
    let out = Command::new(env!("CARGO_BIN_EXE_apf-inference"))
        .args(["--check", "--backend", "tract", "--config"])
        .arg(policies().join("agile_pf.toml"))
        .arg("--profile")
        .arg(crate_dir().join("../../rt/robots/agile_pf_sim.toml"))
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if cfg!(feature = "tract") {
        assert!(out.status.success(), "tract --check: {stderr}");
    } else {
        assert!(
            !out.status.success(),
            "tract --check without tract: {stderr}"
        );
        assert_mentions(&stderr, &[TRACT_REFUSAL[0], TRACT_REFUSAL[1]]);
    }
}

/// What a refused `--backend tract` says in a build without the `tract` feature: the feature,
/// and the command that builds it in.
const TRACT_REFUSAL: [&str; 2] = [
    "the `tract` feature",
    "cargo run --release -p apf --features tract",
];

#[test]
fn tract_is_refused_naming_the_feature_in_a_build_without_it() {
    if cfg!(feature = "tract") {
        // Built in: nothing to refuse (the other tests run it).
        assert!(BackendKind::Tract.is_built());
        return;
    }
    assert!(!BackendKind::Tract.is_built());
    assert_eq!(
        BackendKind::built().collect::<Vec<_>>(),
        [BackendKind::Ort, BackendKind::Mlp]
    );
    // The library: loading a policy on tract.
    let msg = load_err(&policies().join("agile_pf.toml"), BackendKind::Tract);
    assert_mentions(
        &msg,
        &[
            "agile_pf.toml",
            "encoder",
            "tract",
            TRACT_REFUSAL[0],
            TRACT_REFUSAL[1],
        ],
    );
    // The command line refuses it while parsing, before any model loads, and so does the
    // check a launcher makes first.
    let args = ["--config=/nonexistent/policy.toml", "--backend", "tract"].map(String::from);
    let msg = format!("{:#}", inference::check_args(&args).unwrap_err());
    assert_mentions(
        &msg,
        &["--backend", "tract", TRACT_REFUSAL[0], TRACT_REFUSAL[1]],
    );
    let out = Command::new(env!("CARGO_BIN_EXE_apf-inference"))
        .args(&args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "clap's usage error: {stderr}");
    assert_mentions(&stderr, &TRACT_REFUSAL);
    // Auto and the built-in engines still parse.
    for ok in ["auto", "ort", "mlp"] {
        let args = ["--config=x.toml", "--backend", ok].map(String::from);
        assert!(inference::check_args(&args).is_ok(), "{ok}");
    }
}

#[test]
fn the_mlp_backend_needs_no_runtime_beside_tract_and_names_a_bad_kernel_choice() {
    let check = |kernel: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_apf-inference"));
        cmd.args(["--check", "--backend", "mlp", "--config"])
            .arg(policies().join("agile_pf.toml"))
            .arg("--profile")
            .arg(crate_dir().join("../../rt/robots/agile_pf_sim.toml"))
            .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so");
        match kernel {
            Some(k) => cmd.env(inference::backend::KERNEL_ENV, k),
            None => cmd.env_remove(inference::backend::KERNEL_ENV),
        };
        cmd.output().unwrap()
    };
    for kernel in [None, Some("portable")] {
        let out = check(kernel);
        let stderr = String::from_utf8_lossy(&out.stderr);
        if cfg!(feature = "tract") {
            // Checked against tract instead of the runtime.
            assert!(out.status.success(), "mlp --check ({kernel:?}): {stderr}");
        } else {
            // Nothing to check it against: refused, naming the runtime and the way to tract.
            assert_eq!(
                out.status.code(),
                Some(1),
                "mlp --check ({kernel:?}): {stderr}"
            );
            assert_mentions(
                &stderr,
                &["ORT_DYLIB_PATH", TRACT_REFUSAL[0], TRACT_REFUSAL[1]],
            );
        }
    }
    let out = check(Some("sse9"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert_mentions(&stderr, &["APF_MLP_KERNEL", "sse9", "portable", "avx2"]);
}

/// actions = sqrt(q − q0): a negative joint angle gives NaN, a large one an out-of-range action.
fn sqrt_config(dir: &Path) -> PathBuf {
    let model = fixtures().join("sqrt_actor.onnx");
    write_config(
        dir,
        &format!(
            r#"
[policy]
name = "sqrt"
rate_hz = 50.0
[robot]
default_joint_pos_rad = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
[observation]
[[observation.terms]]
kind = "joint_pos"
[[models]]
name = "actor"
file = "{}"
[[models.inputs]]
name = "obs"
parts = ["observation"]
[[models.outputs]]
name = "actions"
size = 6
[action]
source = "actor.actions"
scale = 1.0
clip = 1.0
"#,
            model.display()
        ),
    )
}

#[test]
fn nan_inf_and_out_of_range_actions_are_flagged_counted_and_never_valid_on_every_backend() {
    let dir = tempfile::tempdir().unwrap();
    let config = sqrt_config(dir.path());
    for kind in BackendKind::built() {
        let mut p = Policy::load(&config, kind).unwrap();
        let frame = |q: f32| inference::observation::SensorFrame {
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            q_rad: [q, 0.25, 0.25, 0.25, 0.25, 0.25],
            ..Default::default()
        };
        let ok = p.step(&frame(0.25));
        assert_eq!(ok.flags, action_flags::VALID, "{kind}");
        assert!((ok.q_target_rad[0] - 0.5).abs() < 1e-6, "{kind}");

        // sqrt(-1): the model emits NaN.
        let nan = p.step(&frame(-1.0));
        assert_eq!(nan.flags, action_flags::NON_FINITE, "{kind}: NaN output");
        assert!(!nan.is_valid());
        assert!(nan.q_target_rad.iter().all(|q| *q == 0.0));

        // An infinite sensor reading never reaches the model.
        let inf = p.step(&frame(f32::INFINITY));
        assert_eq!(inf.flags, action_flags::NON_FINITE, "{kind}: inf input");

        // sqrt(4) = 2 > clip 1: out of range, clipped targets, not valid.
        let far = p.step(&frame(4.0));
        assert_eq!(
            far.flags,
            action_flags::OUT_OF_RANGE,
            "{kind}: out of range"
        );
        assert!(!far.is_valid());
        assert_eq!(far.raw[0], 1.0, "{kind}: clipped to the action clip");

        let back = p.step(&frame(0.25));
        assert!(
            back.is_valid(),
            "{kind}: sane inputs give valid actions again"
        );

        let c = p.counters();
        assert_eq!(
            (c.steps, c.valid, c.non_finite, c.out_of_range, c.run_errors),
            (5, 2, 2, 1, 0),
            "{kind}: {c:?}"
        );
    }
}
