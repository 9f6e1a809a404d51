//! Deploy manifests: which processes to start, with what, where, pinned how.
//!
//! ```toml
//! [run]
//! bus = "apf"                       # bus root (APF_BUS); default: $APF_BUS or "apf"
//!
//! [[budget]]                        # budgets beyond the robot profile's (see below)
//! name = "observation"
//! stage = "observation"
//! percentile = 99.0
//! limit_ns = 1_000_000
//!
//! [[process]]
//! name = "sim"
//! command = "apf:sim"               # "apf:<service>" = built into this binary; else a program
//! args = ["--pty-dir", "{run_dir}/dev"]
//! cpu = 1                           # passed as --cpu to the service
//! priority = 80                     # passed as --priority (SCHED_FIFO) to the service
//! ready_file = "{run_dir}/dev/ready" # wait for this file before starting the next process
//! restart = { max = 3, backoff_ms = 200, window_s = 600 } # 3 restarts per 10 minutes
//! ```
//!
//! The robot profile (`rt/robots/*.toml`) is the file the built-in services are given
//! with `--profile`; every process that names one names the same. Its budgets (inference,
//! action delay, control jitter) are judged at the end of the run before the manifest's own;
//! a `[[budget]]` on one of those stages is refused. Its `[cpus]` give each process without a
//! `cpu` its core (both is refused), and `{devices.NAME}` in an argument is its `[devices]`
//! entry. `apf up` prints which profile it runs.
//!
//! Every value is checked before any child starts (timeouts within (0, 600] s, restart
//! limits bounded), and so are the configs of the built-in `control` and `inference` services
//! (`--config`): `apf up` refuses a bad one with exit status 2, naming the file and key.
//!
//! In strings, `{run_dir}` is this run's directory (logs, device links), `{repo}` the source
//! tree the binary was built from, `{manifest_dir}` the manifest's folder.

use anyhow::{Context, bail};
use rt::budget::Budget;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The built-in manifest: the whole process set against the simulated robot on its gantry.
pub const BUILTIN_SIM: &str = include_str!("../manifests/sim.toml");

/// A parsed manifest.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Run-wide settings.
    #[serde(default)]
    pub run: RunSection,
    /// Latency budgets judged at the end of the run.
    #[serde(default, rename = "budget")]
    pub budgets: Vec<Budget>,
    /// Processes, started in order, stopped in reverse order.
    #[serde(rename = "process")]
    pub processes: Vec<ProcessSpec>,
    /// The robot profile the set's processes name with `--profile` (one for the whole set);
    /// its budgets are at the head of `budgets` (see [`Manifest::load`]).
    #[serde(skip)]
    pub profile: Option<robots::RobotProfile>,
}

/// `[run]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Bus root.
    pub bus: Option<String>,
    /// Seconds to wait for a process's ready file.
    pub ready_timeout_s: Option<f64>,
    /// Seconds from SIGTERM to SIGKILL at stop.
    pub stop_timeout_s: Option<f64>,
    /// A simulator's run summary (JSON, written when it stops, e.g. `apf-sim-mujoco
    /// --summary`), copied into the report's `sim` block. Substitutions apply.
    pub sim_summary: Option<String>,
}

/// Restart policy of one process.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestartPolicy {
    /// Restarts allowed within any `window_s`; past them the supervisor gives up on the
    /// process. A crash last week does not count against one today.
    pub max: u32,
    /// Delay before the first restart, doubled after each (within the window).
    pub backoff_ms: u64,
    /// The window restarts are counted in, s (default 600: `max` restarts per 10 minutes).
    #[serde(default = "default_restart_window_s")]
    pub window_s: f64,
}

fn default_restart_window_s() -> f64 {
    600.0
}

impl Default for RestartPolicy {
    fn default() -> Self {
        RestartPolicy {
            max: 3,
            backoff_ms: 200,
            window_s: default_restart_window_s(),
        }
    }
}

/// One `[[process]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessSpec {
    /// Unique name (logs go to `{run_dir}/logs/<name>.log`).
    pub name: String,
    /// `apf:<service>` or a program (path, or name on PATH).
    pub command: String,
    /// Arguments.
    #[serde(default)]
    pub args: Vec<String>,
    /// Core for the service's real-time thread.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority for the service's real-time thread.
    pub priority: Option<u8>,
    /// Wait for this file to exist before starting the next process.
    pub ready_file: Option<String>,
    /// Restart policy.
    #[serde(default)]
    pub restart: RestartPolicy,
}

/// Where a manifest came from, for substitutions and error messages.
#[derive(Debug, Clone)]
pub struct Origin {
    /// File name (or "built-in sim manifest").
    pub name: String,
    /// Folder for `{manifest_dir}`.
    pub dir: PathBuf,
}

impl Manifest {
    /// Loads a manifest file, or the built-in one when `path` is `None`.
    pub fn load(path: Option<&Path>) -> anyhow::Result<(Manifest, Origin)> {
        let (text, origin) = match path {
            Some(p) => (
                std::fs::read_to_string(p)
                    .with_context(|| format!("cannot read manifest {}", p.display()))?,
                Origin {
                    name: p.display().to_string(),
                    dir: p
                        .parent()
                        .map(Path::to_path_buf)
                        .unwrap_or_else(|| PathBuf::from(".")),
                },
            ),
            None => (
                BUILTIN_SIM.to_string(),
                Origin {
                    name: "built-in sim manifest".to_string(),
                    dir: repo_dir().join("tools/apf/manifests"),
                },
            ),
        };
        let mut m = Manifest::parse(&text, &origin.name)?;
        m.take_profile(&origin)?;
        Ok((m, origin))
    }

    /// The policy config of the set's `apf:inference` process (its `--config`), substituted.
    pub fn policy_config(&self, run_dir: &Path, origin: &Origin) -> Option<PathBuf> {
        let p = self
            .processes
            .iter()
            .find(|p| p.command == "apf:inference")?;
        let i = p.args.iter().position(|a| a == "--config")?;
        Some(PathBuf::from(substitute(
            p.args.get(i + 1)?,
            run_dir,
            origin,
        )))
    }

    /// Loads the copy of a manifest `apf up` keeps in its run folder (`run_dir/manifest.toml`),
    /// resolving `{manifest_dir}` (and so its robot profile) against the folder of the manifest
    /// it was copied from, `origin_name` as `run.json` records it.
    pub fn load_copy(copy: &Path, origin_name: &str) -> anyhow::Result<(Manifest, Origin)> {
        let text = std::fs::read_to_string(copy)
            .with_context(|| format!("cannot read manifest {}", copy.display()))?;
        let source = Path::new(origin_name);
        let dir = if source.is_file() {
            source
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from("."))
        } else {
            // The built-in manifest.
            repo_dir().join("tools/apf/manifests")
        };
        let origin = Origin {
            name: origin_name.to_string(),
            dir,
        };
        let mut m = Manifest::parse(&text, &origin.name)?;
        m.take_profile(&origin)?;
        Ok((m, origin))
    }

    /// Finds the robot profile the processes name (`--profile PATH` or `--profile=PATH` of the
    /// built-in services; every process that names one must name the same file), loads it,
    /// and puts its budgets before the manifest's own: a manifest `[[budget]]` on a stage the
    /// profile budgets is refused, naming both (a budget is stated once, in the profile).
    pub fn take_profile(&mut self, origin: &Origin) -> anyhow::Result<()> {
        let Some(path) = self.named_profile(origin)? else {
            if let Some((i, p)) = self
                .processes
                .iter()
                .enumerate()
                .find(|(_, p)| p.args.iter().any(|a| a.contains("{devices.")))
            {
                bail!(
                    "manifest {}: process[{i}] ({}) names a {{devices.…}} device, and no process \
                     names the robot profile (--profile) that says which",
                    origin.name,
                    p.name
                );
            }
            return Ok(());
        };
        let profile = robots::RobotProfile::load(&path)
            .with_context(|| format!("manifest {}", origin.name))?;
        self.apply_layout(&profile, origin)?;
        self.merge_budgets(&profile, origin)?;
        self.profile = Some(profile);
        Ok(())
    }

    /// The robot profile the built-in services name (`--profile PATH`/`--profile=PATH`), if
    /// any; refused when two name different files or one names a file in the run folder.
    fn named_profile(&self, origin: &Origin) -> anyhow::Result<Option<PathBuf>> {
        let mut named: Option<(String, PathBuf)> = None;
        for (i, p) in self.processes.iter().enumerate() {
            if !p.command.starts_with("apf:") {
                continue;
            }
            for (j, a) in p.args.iter().enumerate() {
                let value = if a == "--profile" {
                    p.args.get(j + 1)
                } else {
                    a.strip_prefix("--profile=").map(|_| a)
                };
                let Some(value) = value else { continue };
                let value = value.strip_prefix("--profile=").unwrap_or(value);
                if value.contains("{run_dir}") {
                    bail!(
                        "manifest {}: process[{i}] ({}) names a robot profile in the run folder \
                         ({value}); a profile is a file of the set, not of a run",
                        origin.name,
                        p.name
                    );
                }
                let path = PathBuf::from(substitute(value, Path::new("/nonexistent"), origin));
                let place = format!("process[{i}] ({})", p.name);
                match &named {
                    Some((first, prev)) if *prev != path => bail!(
                        "manifest {}: {first} runs with robot profile {} and {place} with {}: a \
                         set runs one robot",
                        origin.name,
                        prev.display(),
                        path.display()
                    ),
                    Some(_) => {}
                    None => named = Some((place, path)),
                }
            }
        }
        Ok(named.map(|(_, path)| path))
    }

    /// The profile's CPU layout and devices: each process's CPU from `cpus` (refused when the
    /// manifest states it too), each `{devices.NAME}` in its arguments replaced.
    fn apply_layout(
        &mut self,
        profile: &robots::RobotProfile,
        origin: &Origin,
    ) -> anyhow::Result<()> {
        for (i, p) in self.processes.iter_mut().enumerate() {
            if let Some(&cpu) = profile.cpus.get(&p.name) {
                if p.cpu.is_some() {
                    bail!(
                        "manifest {}: process[{i}] ({}).cpu is also robot profile {}'s \
                         `cpus.{}`: state it once, in the profile",
                        origin.name,
                        p.name,
                        profile.origin(),
                        p.name
                    );
                }
                p.cpu = Some(cpu);
            }
            for (j, a) in p.args.iter_mut().enumerate() {
                let place = format!("process[{i}] ({}).args[{j}]", p.name);
                substitute_devices(a, &place, profile, origin)?;
            }
        }
        Ok(())
    }

    /// Puts the profile's budgets before the manifest's own; a manifest budget on a stage the
    /// profile budgets is refused.
    fn merge_budgets(
        &mut self,
        profile: &robots::RobotProfile,
        origin: &Origin,
    ) -> anyhow::Result<()> {
        let from_profile = rt::budget::of_profile(profile);
        for b in &self.budgets {
            if let Some(p) = from_profile.iter().find(|p| p.stage == b.stage) {
                bail!(
                    "manifest {}: [[budget]] '{}' on stage '{}' is also robot profile {}'s \
                     (`budgets.{}_ms`): state it once, in the profile",
                    origin.name,
                    b.name,
                    b.stage,
                    profile.origin(),
                    p.name
                );
            }
        }
        let own = std::mem::take(&mut self.budgets);
        self.budgets = from_profile.into_iter().chain(own).collect();
        Ok(())
    }

    /// Parses and validates manifest text.
    pub fn parse(text: &str, origin: &str) -> anyhow::Result<Manifest> {
        let m: Manifest =
            toml::from_str(text).with_context(|| format!("manifest {origin} is not valid"))?;
        if m.processes.is_empty() {
            bail!("manifest {origin}: no [[process]] entries");
        }
        let mut names = std::collections::HashSet::new();
        for (i, p) in m.processes.iter().enumerate() {
            if p.name.is_empty()
                || !p
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_".contains(c))
            {
                bail!(
                    "manifest {origin}: process[{i}].name `{}` must be non-empty [A-Za-z0-9_-]",
                    p.name
                );
            }
            if !names.insert(p.name.clone()) {
                bail!(
                    "manifest {origin}: process[{i}].name `{}` is used twice",
                    p.name
                );
            }
            if let Some(prio) = p.priority
                && !(1..=99).contains(&prio)
            {
                bail!(
                    "manifest {origin}: process[{i}] ({}).priority {prio} is not in 1..=99",
                    p.name
                );
            }
        }
        // Every value a run will turn into a duration is checked here, before any child starts.
        let seconds = |key: &str, v: Option<f64>, max: f64| -> anyhow::Result<()> {
            match v {
                Some(v) if !(v.is_finite() && v > 0.0 && v <= max) => {
                    bail!("manifest {origin}: {key} = {v} must be within (0, {max}] s")
                }
                _ => Ok(()),
            }
        };
        seconds("run.ready_timeout_s", m.run.ready_timeout_s, 600.0)?;
        seconds("run.stop_timeout_s", m.run.stop_timeout_s, 600.0)?;
        for (i, p) in m.processes.iter().enumerate() {
            let key = format!("process[{i}] ({}).restart", p.name);
            seconds(
                &format!("{key}.window_s"),
                Some(p.restart.window_s),
                86_400.0,
            )?;
            if p.restart.backoff_ms > 600_000 {
                bail!(
                    "manifest {origin}: {key}.backoff_ms = {} must be at most 600000 (10 min)",
                    p.restart.backoff_ms
                );
            }
            if p.restart.max > 1_000 {
                bail!(
                    "manifest {origin}: {key}.max = {} must be at most 1000",
                    p.restart.max
                );
            }
        }
        for (i, b) in m.budgets.iter().enumerate() {
            b.validate()
                .with_context(|| format!("manifest {origin}: budget[{i}]"))?;
        }
        Ok(m)
    }
}

/// The source tree this binary was built from; when that tree is gone (moved or renamed
/// after the build: cargo does not rebuild for a new path), the one the binary lies in
/// (`<tree>/target/release/apf`), else the one the working directory is in.
pub fn repo_dir() -> PathBuf {
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    if let Ok(dir) = built.canonicalize()
        && is_source_tree(&dir)
    {
        return dir;
    }
    let exe = std::env::current_exe().ok();
    let cwd = std::env::current_dir().ok();
    exe.iter()
        .chain(cwd.iter())
        .flat_map(|start| start.ancestors())
        .find(|dir| is_source_tree(dir))
        .map(Path::to_path_buf)
        .unwrap_or(built)
}

/// `dir` holds this project's robot profiles and built-in manifest.
fn is_source_tree(dir: &Path) -> bool {
    dir.join("rt/robots/agile_pf.toml").is_file()
        && dir.join("tools/apf/manifests/sim.toml").is_file()
}

/// Replaces `{run_dir}`, `{repo}` and `{manifest_dir}` in `s`.
pub fn substitute(s: &str, run_dir: &Path, origin: &Origin) -> String {
    substitute_in(s, run_dir, &repo_dir(), origin)
}

/// [`substitute`] with `repo` for `{repo}`.
pub fn substitute_in(s: &str, run_dir: &Path, repo: &Path, origin: &Origin) -> String {
    s.replace("{run_dir}", &run_dir.display().to_string())
        .replace("{repo}", &repo.display().to_string())
        .replace("{manifest_dir}", &origin.dir.display().to_string())
}

/// Replaces each `{devices.NAME}` in one argument (at `place`, e.g. `process[0] (x).args[1]`)
/// with the profile's device NAME; an unclosed one or a device the profile lacks is refused.
fn substitute_devices(
    a: &mut String,
    place: &str,
    profile: &robots::RobotProfile,
    origin: &Origin,
) -> anyhow::Result<()> {
    while let Some(start) = a.find("{devices.") {
        let end = a[start..].find('}').map(|e| start + e).with_context(|| {
            format!("manifest {}: {place}: an unclosed {{devices.", origin.name)
        })?;
        let name = a[start + "{devices.".len()..end].to_string();
        let Some(device) = profile.devices.get(&name) else {
            bail!(
                "manifest {}: {place} names device `{name}`, which robot profile {} does not \
                 list (it has: {})",
                origin.name,
                profile.origin(),
                profile
                    .devices
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        };
        a.replace_range(start..=end, device);
    }
    Ok(())
}

/// Refuses what the set's built-in services would refuse at start
/// ([`crate::services::check_config`]: their files and keys, a policy the robot does not
/// take, and a robot that would stand up without an operator: `auto_enable`/`auto_recover` on
/// a robot's profile), before anything starts. `apf up`, `apf systemd` and `apf bundle` ask
/// it; `repo` stands for `{repo}`. The error names the manifest and the process.
pub fn check_services(
    m: &Manifest,
    origin: &Origin,
    run_dir: &Path,
    repo: &Path,
) -> anyhow::Result<()> {
    for p in &m.processes {
        if let Some(service) = p.command.strip_prefix("apf:") {
            let args: Vec<String> = p
                .args
                .iter()
                .map(|a| substitute_in(a, run_dir, repo, origin))
                .collect();
            crate::services::check_config(service, &args)
                .with_context(|| format!("manifest {}: process `{}`", origin.name, p.name))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_source_tree_is_the_one_with_the_profiles_and_the_builtin_manifest() {
        let repo = repo_dir();
        assert!(is_source_tree(&repo), "{}", repo.display());
        assert!(!is_source_tree(&repo.join("rt")));
        let elsewhere = tempfile::tempdir().unwrap();
        assert!(!is_source_tree(elsewhere.path()));
        std::fs::create_dir_all(elsewhere.path().join("rt/robots")).unwrap();
        std::fs::create_dir_all(elsewhere.path().join("tools/apf/manifests")).unwrap();
        std::fs::write(elsewhere.path().join("rt/robots/agile_pf.toml"), "").unwrap();
        assert!(!is_source_tree(elsewhere.path()), "the manifest is missing");
        std::fs::write(elsewhere.path().join("tools/apf/manifests/sim.toml"), "").unwrap();
        assert!(is_source_tree(elsewhere.path()));
    }

    #[test]
    fn the_builtin_manifest_parses() {
        let (m, _) = Manifest::load(None).unwrap();
        assert!(m.processes.iter().any(|p| p.name == "control"));
        assert!(
            m.budgets
                .iter()
                .any(|b| b.stage == "action_delay" && b.percentile == 100.0)
        );
    }

    #[test]
    fn the_robot_manifest_runs_no_simulator_never_enables_itself_and_keeps_off_the_usb_cores() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/agile_pf_rdkx5.toml");
        let (m, origin) = Manifest::load(Some(&path)).unwrap();
        let names: Vec<&str> = m.processes.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["logger", "sensing", "inference", "control"]);
        assert!(!m.processes.iter().any(|p| p.command.contains("sim")));
        let get = |n: &str| m.processes.iter().find(|p| p.name == n).unwrap();
        let control = get("control");
        assert!(
            !control.args.iter().any(|a| a == "--auto-enable"),
            "a robot's control waits for the operator: {:?}",
            control.args
        );
        let after = |p: &ProcessSpec, flag: &str| {
            let i = p.args.iter().position(|a| a == flag).unwrap();
            p.args[i + 1].clone()
        };
        assert!(after(control, "--board").starts_with("/dev/"));
        assert!(after(get("sensing"), "--imu").starts_with("/dev/"));
        assert!(after(control, "--estop-file").contains("{run_dir}"));
        // 8 cores; USB interrupts and the system on 0-1; each real-time process alone.
        let rt: Vec<usize> = ["sensing", "inference", "control"]
            .iter()
            .map(|n| get(n).cpu.unwrap())
            .collect();
        assert!(rt.iter().all(|&c| (2..8).contains(&c)), "{rt:?}");
        let mut unique = rt.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), rt.len(), "{rt:?}");
        assert!(get("control").priority > get("sensing").priority);
        assert!(get("sensing").priority > get("inference").priority);
        // The configs it names load (after substitution, from this tree).
        for p in &m.processes {
            let args: Vec<String> = p
                .args
                .iter()
                .map(|a| substitute(a, Path::new("/tmp/run"), &origin))
                .collect();
            if let Some(service) = p.command.strip_prefix("apf:") {
                crate::services::check_config(service, &args).unwrap();
            }
        }
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let e = Manifest::parse(
            "[[process]]\nname = \"a\"\ncommand = \"x\"\ncpuu = 1\n",
            "m.toml",
        )
        .unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("m.toml") && msg.contains("cpuu"), "{msg}");
        let e = Manifest::parse(
            "[[process]]\nname = \"a\"\ncommand = \"x\"\n[[process]]\nname = \"a\"\ncommand = \"y\"\n",
            "m.toml",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("used twice"));
        let e = Manifest::parse(
            "[[process]]\nname = \"a\"\ncommand = \"x\"\npriority = 120\n",
            "m.toml",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("priority 120"));
    }

    #[test]
    fn the_profile_gives_the_budgets_once_and_a_set_runs_one_robot() {
        let (m, _) = Manifest::load(None).unwrap();
        let p = m
            .profile
            .as_ref()
            .expect("the built-in set names a profile");
        assert_eq!(p.name, "agile_pf_sim");
        assert_eq!(m.budgets.len(), 3);
        let origin = Origin {
            name: "t.toml".into(),
            dir: repo_dir().join("rt/robots"),
        };
        let with = |extra: &str, second: &str| {
            format!(
                "{extra}[[process]]\nname = \"a\"\ncommand = \"apf:control\"\nargs = \
                 [\"--profile\", \"{{manifest_dir}}/tron1.toml\"]\n[[process]]\nname = \"b\"\n\
                 command = \"apf:inference\"\nargs = [\"--profile={{manifest_dir}}/{second}\"]\n"
            )
        };
        let mut m = Manifest::parse(&with("", "tron1.toml"), "t.toml").unwrap();
        m.take_profile(&origin).unwrap();
        assert_eq!(m.profile.as_ref().unwrap().name, "tron1_sim");
        let mut m = Manifest::parse(&with("", "agile_pf.toml"), "t.toml").unwrap();
        let e = format!("{:#}", m.take_profile(&origin).unwrap_err());
        assert!(
            e.contains("one robot") && e.contains("process[1] (b)"),
            "{e}"
        );
        let extra = "[[budget]]\nname = \"ad\"\nstage = \"action_delay\"\npercentile = 99.0\n\
                     limit_ns = 1000\n";
        let mut m = Manifest::parse(&with(extra, "tron1.toml"), "t.toml").unwrap();
        let e = format!("{:#}", m.take_profile(&origin).unwrap_err());
        assert!(
            e.contains("'ad'") && e.contains("budgets.action_delay_ms"),
            "{e}"
        );
    }

    #[test]
    fn the_profile_gives_devices_and_cores_and_a_core_stated_twice_is_refused() {
        let (m, _) = Manifest::load(None).unwrap();
        let get = |n: &str| m.processes.iter().find(|p| p.name == n).unwrap();
        assert_eq!(get("control").cpu, Some(1));
        assert_eq!(get("sim").cpu, Some(0));
        assert!(
            get("control")
                .args
                .contains(&"{run_dir}/dev/board".to_string())
        );
        assert!(
            get("sensing")
                .args
                .contains(&"{run_dir}/dev/imu".to_string())
        );
        let origin = Origin {
            name: "t.toml".into(),
            dir: repo_dir().join("rt/robots"),
        };
        let text = |cpu: &str, device: &str| {
            format!(
                "[[process]]\nname = \"control\"\ncommand = \"apf:control\"\n{cpu}args = \
                 [\"--profile\", \"{{manifest_dir}}/tron1.toml\", \"--board\", \"{device}\"]\n"
            )
        };
        let mut m = Manifest::parse(&text("cpu = 1\n", "{devices.board}"), "t.toml").unwrap();
        let e = format!("{:#}", m.take_profile(&origin).unwrap_err());
        assert!(
            e.contains("process[0] (control).cpu") && e.contains("`cpus.control`"),
            "{e}"
        );
        let mut m = Manifest::parse(&text("", "{devices.boards}"), "t.toml").unwrap();
        let e = format!("{:#}", m.take_profile(&origin).unwrap_err());
        assert!(
            e.contains("device `boards`") && e.contains("board, imu, joystick"),
            "{e}"
        );
        let m = Manifest::parse(
            "[[process]]\nname = \"a\"\ncommand = \"apf:sensing\"\nargs = [\"{devices.imu}\"]\n",
            "t.toml",
        );
        let e = format!("{:#}", m.unwrap().take_profile(&origin).unwrap_err());
        assert!(e.contains("no process names the robot profile"), "{e}");
    }

    #[test]
    fn substitutions_fill_the_run_dir() {
        let o = Origin {
            name: "m".into(),
            dir: PathBuf::from("/etc/apf"),
        };
        let s = substitute("{run_dir}/dev/imu:{manifest_dir}", Path::new("/tmp/r"), &o);
        assert_eq!(s, "/tmp/r/dev/imu:/etc/apf");
    }
}
