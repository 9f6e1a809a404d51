//! The files a manifest needs: what `apf bundle` packs and `apf doctor --manifest` checks.
//!
//! A process's program and each of its arguments is looked at once, as one word, or as the
//! value of a `--flag=value` word:
//! - a word that names `{repo}` or `{manifest_dir}` is a file the set reads (a config, a
//!   joystick map, a program); it must exist and be a regular file, else the manifest is
//!   refused naming the process and the argument;
//! - an absolute path that names an existing regular file is one too (a policy kept outside
//!   the source tree); `/dev/...` names a device, checked on the robot, never packed;
//! - a word under `{run_dir}` is made by the run (logs, links, the e-stop latch): not an input;
//! - anything else (numbers, flags, names) is not a path.
//!
//! The `--config` of `apf:inference` is a policy config: its model files are inputs too,
//! resolved as the service resolves them (relative to the config). The `--profile` of a
//! built-in service is a robot profile: the base profiles it names are inputs too.

use crate::manifest::{Manifest, Origin, ProcessSpec, repo_dir};
use anyhow::{Context, bail};
use std::path::PathBuf;

/// Where in a manifest a path is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slot {
    /// `process[i].command`.
    Command,
    /// `process[i].args[j]`.
    Arg(usize),
}

/// What a path is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InputKind {
    /// A file read as it is.
    File,
    /// `apf:inference --config`: a policy config, with the model files it names (resolved).
    PolicyConfig {
        /// Its model files, in `models` order.
        models: Vec<PathBuf>,
    },
    /// `--profile` of a built-in service: a robot profile, with the base profiles it is laid
    /// over (resolved, nearest first).
    Profile {
        /// Its bases.
        bases: Vec<PathBuf>,
    },
    /// A device node (`/dev/...`): on the robot, not in a bundle.
    Device,
}

/// One path a manifest names.
#[derive(Debug, Clone)]
pub struct Input {
    /// Index of the process in the manifest.
    pub process: usize,
    /// Where it is written.
    pub slot: Slot,
    /// `--flag=` when the path is the value of such a word, else "".
    pub flag_prefix: String,
    /// The path with `{repo}` and `{manifest_dir}` substituted.
    pub path: PathBuf,
    /// What it is.
    pub kind: InputKind,
}

impl Input {
    /// `process[2] (inference).args[1]`, for messages.
    pub fn place(&self, m: &Manifest) -> String {
        let p = &m.processes[self.process];
        match self.slot {
            Slot::Command => format!("process[{}] ({}).command", self.process, p.name),
            Slot::Arg(j) => format!("process[{}] ({}).args[{j}]", self.process, p.name),
        }
    }
}

/// Splits `--flag=value` into ("--flag=", "value"); other words are all value.
pub fn split_flag(word: &str) -> (&str, &str) {
    if word.starts_with("--")
        && let Some(eq) = word.find('=')
    {
        return word.split_at(eq + 1);
    }
    ("", word)
}

/// `{repo}` and `{manifest_dir}` substituted; `None` for a word under `{run_dir}`.
fn substitute_static(word: &str, origin: &Origin) -> Option<String> {
    if word.contains("{run_dir}") {
        return None;
    }
    Some(
        word.replace("{repo}", &repo_dir().display().to_string())
            .replace("{manifest_dir}", &origin.dir.display().to_string()),
    )
}

/// Every file and device the manifest's processes name, in manifest order.
pub fn manifest_inputs(m: &Manifest, origin: &Origin) -> anyhow::Result<Vec<Input>> {
    let mut out = Vec::new();
    for (i, p) in m.processes.iter().enumerate() {
        for (slot, word) in process_words(p) {
            let (flag_prefix, value) = split_flag(word);
            let Some(resolved) = substitute_static(value, origin) else {
                continue;
            };
            let templated = value.contains("{repo}") || value.contains("{manifest_dir}");
            let path = PathBuf::from(&resolved);
            let mut input = Input {
                process: i,
                slot,
                flag_prefix: flag_prefix.to_string(),
                path: path.clone(),
                kind: InputKind::File,
            };
            if path.starts_with("/dev") {
                input.kind = InputKind::Device;
                out.push(input);
                continue;
            }
            if templated {
                check_regular_file(&input, m, origin)?;
            } else if !(path.is_absolute() && path.is_file()) {
                continue;
            }
            input.kind = file_kind(&input, p, m, origin)?;
            out.push(input);
        }
    }
    Ok(out)
}

/// The words of a process that may name a path: its program (unless a built-in service)
/// and each argument.
fn process_words(p: &ProcessSpec) -> Vec<(Slot, &str)> {
    let mut words: Vec<(Slot, &str)> = Vec::new();
    if !p.command.starts_with("apf:") {
        words.push((Slot::Command, p.command.as_str()));
    }
    words.extend(
        p.args
            .iter()
            .enumerate()
            .map(|(j, a)| (Slot::Arg(j), a.as_str())),
    );
    words
}

/// Refuses an input path that cannot be read or is not a regular file.
fn check_regular_file(input: &Input, m: &Manifest, origin: &Origin) -> anyhow::Result<()> {
    let path = &input.path;
    let meta = std::fs::metadata(path).with_context(|| {
        format!(
            "manifest {}: {} names {}, which cannot be read",
            origin.name,
            input.place(m),
            path.display()
        )
    })?;
    if !meta.is_file() {
        bail!(
            "manifest {}: {} names {}, which is not a regular file",
            origin.name,
            input.place(m),
            path.display()
        );
    }
    Ok(())
}

/// What a file input of process `p` is: a built-in service's `--profile` (with its bases),
/// `apf:inference --config` (with its models), else a plain file.
fn file_kind(
    input: &Input,
    p: &ProcessSpec,
    m: &Manifest,
    origin: &Origin,
) -> anyhow::Result<InputKind> {
    let service = p.command.strip_prefix("apf:");
    let after = |flag: &str| match input.slot {
        Slot::Arg(j) => {
            input.flag_prefix == format!("{flag}=")
                || (input.flag_prefix.is_empty() && j > 0 && p.args[j - 1] == flag)
        }
        Slot::Command => false,
    };
    let mut kind = InputKind::File;
    if service.is_some() && after("--profile") {
        let profile = robots::RobotProfile::load(&input.path)
            .with_context(|| format!("manifest {}: {}", origin.name, input.place(m)))?;
        kind = InputKind::Profile {
            bases: profile.bases,
        };
    }
    if service == Some("inference") && after("--config") {
        let loaded = inference::PolicyConfig::load(&input.path)
            .with_context(|| format!("manifest {}: {}", origin.name, input.place(m)))?;
        kind = InputKind::PolicyConfig {
            models: loaded.model_files,
        };
    }
    Ok(kind)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flag_words_split_at_the_first_equals_sign() {
        assert_eq!(split_flag("--config=a=b"), ("--config=", "a=b"));
        assert_eq!(split_flag("--config"), ("", "--config"));
        assert_eq!(split_flag("/x=y"), ("", "/x=y"));
    }

    #[test]
    fn the_robot_manifest_names_its_configs_models_and_devices() {
        let path = repo_dir().join("tools/apf/manifests/agile_pf_rdkx5.toml");
        let (m, origin) = Manifest::load(Some(&path)).unwrap();
        let inputs = manifest_inputs(&m, &origin).unwrap();
        let devices: Vec<_> = inputs
            .iter()
            .filter(|i| i.kind == InputKind::Device)
            .map(|i| i.path.display().to_string())
            .collect();
        assert_eq!(devices, ["/dev/ttyUSB0", "/dev/input/js0", "/dev/ttyACM0"]);
        let policy = inputs
            .iter()
            .find_map(|i| match &i.kind {
                InputKind::PolicyConfig { models } => Some((i, models)),
                _ => None,
            })
            .expect("the inference config is a policy config");
        assert!(policy.0.path.ends_with("policies/agile_pf.toml"));
        assert_eq!(policy.1.len(), 2, "encoder and actor");
        assert!(policy.1.iter().all(|f| f.is_file()));
        assert!(inputs.iter().any(
            |i| i.kind == InputKind::File && i.path.ends_with("services/control/control.toml")
        ));
        // {run_dir}/... (the log folder, the e-stop latch) is made by the run.
        assert!(
            inputs
                .iter()
                .all(|i| !i.path.display().to_string().contains("run_dir"))
        );
    }

    #[test]
    fn a_templated_path_that_does_not_exist_is_refused_naming_its_place() {
        let text = r#"
[[process]]
name = "control"
command = "apf:control"
args = ["--config", "{manifest_dir}/nope.toml"]
"#;
        let m = Manifest::parse(text, "t.toml").unwrap();
        let origin = Origin {
            name: "t.toml".into(),
            dir: std::env::temp_dir(),
        };
        let e = format!("{:#}", manifest_inputs(&m, &origin).unwrap_err());
        assert!(e.contains("process[0] (control).args[1]"), "{e}");
        assert!(e.contains("nope.toml"), "{e}");
    }

    #[test]
    fn a_policy_given_as_flag_equals_value_is_a_policy_config() {
        let text = r#"
[[process]]
name = "inference"
command = "apf:inference"
args = ["--config={repo}/services/inference/policies/agile_pf.toml", "--backend", "mlp"]
"#;
        let m = Manifest::parse(text, "t.toml").unwrap();
        let origin = Origin {
            name: "t.toml".into(),
            dir: std::env::temp_dir(),
        };
        let inputs = manifest_inputs(&m, &origin).unwrap();
        assert_eq!(inputs.len(), 1);
        assert_eq!(inputs[0].flag_prefix, "--config=");
        assert!(matches!(&inputs[0].kind, InputKind::PolicyConfig { models } if models.len() == 2));
    }
}
