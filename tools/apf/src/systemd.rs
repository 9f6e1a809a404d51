//! `apf systemd MANIFEST [--out DIR]`: the process set as systemd units, for the robot.
//!
//! One `apf-<name>.service` per `[[process]]` plus `apf.target` that wants them all. Each unit
//! runs the same command line `apf up` would (`<apf> service <name> ARGS --cpu N --priority
//! P`, substitutions resolved for a fixed run folder, `/run/apf/run` by default), pinned with
//! `CPUAffinity=`, under `SCHED_FIFO` when the manifest gives a priority, with the memory
//! locking and real-time limits the services ask for, `RemoveIPC=no` (iceoryx2 keeps its
//! shared memory between processes of one user; systemd must not remove it when a unit
//! stops), `Restart=on-failure` with the manifest's backoff, its output in the journal
//! (`journalctl -u apf-<name>`), and `APF_BUS` and `APF_RUNTIME_DIR` (the private folder of
//! the bus, `/run/apf` by default) set. Units are ordered in manifest order (`After=`/`Wants=`
//! on the previous one), so systemd starts them in that order and stops them in reverse:
//! control first (it goes to damping on SIGTERM), the logger last. A ready file becomes an
//! `ExecStartPost=` wait, so the next unit starts only once it exists, as under `apf up`.
//!
//! The units run as an unprivileged user, `apf` unless `--user` names another (`--user root`
//! runs them as root, with a warning): `User=`, `NoNewPrivileges=`, the device groups as
//! `SupplementaryGroups=`; `LimitRTPRIO=` and `LimitMEMLOCK=` let it take SCHED_FIFO and
//! lock its memory without any capability. systemd makes the bus's runtime folder and the
//! run folder for it (`RuntimeDirectory=` under `/run`, `StateDirectory=` under `/var/lib`),
//! the user's and mode 0700, which is what `shm_types::place` asks of a private folder. Every
//! unit names the same folders and keeps them when it stops (`RuntimeDirectoryPreserve=yes`):
//! systemd would otherwise remove a runtime folder the other units of the set still use, and
//! the run folder's recordings with it.
//!
//! This module only writes text files; it never calls systemctl or touches /etc.

use crate::manifest::{Manifest, Origin, ProcessSpec};
use anyhow::Context;
use std::path::{Path, PathBuf};

/// What the units are generated for.
#[derive(Debug, Clone)]
pub struct Target {
    /// Absolute path of the apf binary on the robot.
    pub apf: PathBuf,
    /// Run folder (`{run_dir}`).
    pub run_dir: PathBuf,
    /// Source tree or install folder (`{repo}`).
    pub repo: PathBuf,
    /// Bus root.
    pub bus: String,
    /// The runtime folder holding the bus (`APF_RUNTIME_DIR`, see `shm_types::place`).
    pub runtime_dir: PathBuf,
    /// Unprivileged user the units run as (`None`: root, asked for by name).
    pub user: Option<String>,
    /// Supplementary groups of `user` for its devices (serial ports, joystick).
    pub device_groups: Vec<String>,
    /// More environment for every unit (`KEY`, `VALUE`), e.g. `ORT_DYLIB_PATH`.
    pub env: Vec<(String, String)>,
}

/// Parses `KEY=VALUE` (`KEY`: a letter or `_`, then letters, digits or `_`).
pub fn parse_env(word: &str) -> anyhow::Result<(String, String)> {
    let (key, value) = word
        .split_once('=')
        .with_context(|| format!("--env '{word}' is not KEY=VALUE"))?;
    let mut chars = key.chars();
    anyhow::ensure!(
        chars
            .next()
            .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && chars.all(|c| c.is_ascii_alphanumeric() || c == '_'),
        "--env '{word}': '{key}' is not an environment variable name"
    );
    anyhow::ensure!(
        !key.starts_with("APF_"),
        "--env '{word}': APF_* variables are the units' own (bus, run folder, process)"
    );
    Ok((key.to_string(), value.to_string()))
}

/// A user or group name as systemd and `useradd` accept it: `[a-z_][a-z0-9_-]*`, at most 31
/// characters (it lands unquoted in unit files and on an `install -o` line).
pub fn check_account_name(what: &str, name: &str) -> anyhow::Result<()> {
    let mut chars = name.chars();
    let first_ok = chars
        .next()
        .is_some_and(|c| c.is_ascii_lowercase() || c == '_');
    let rest_ok =
        chars.all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-');
    anyhow::ensure!(
        first_ok && rest_ok && name.len() <= 31,
        "{what} '{name}' is not a user or group name (a lowercase letter or '_', then lowercase \
         letters, digits, '_' or '-', at most 31 characters)"
    );
    anyhow::ensure!(
        name != "root",
        "{what} 'root' is not a name for an unprivileged account"
    );
    Ok(())
}

/// The user the units run as when `--user` names none.
pub const DEFAULT_USER: &str = "apf";

/// Which of systemd's per-unit folders a path is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DirKind {
    /// `RuntimeDirectory=`: under `/run`, gone at reboot.
    Runtime,
    /// `StateDirectory=`: under `/var/lib`, kept across reboots.
    State,
}

impl DirKind {
    /// The directive's name without `Directory=` (`Runtime`, `State`).
    fn key(self) -> &'static str {
        match self {
            DirKind::Runtime => "Runtime",
            DirKind::State => "State",
        }
    }
}

/// The folder `dir` as one of systemd's per-unit folders: its kind and its path relative to
/// `/run` or `/var/lib`. Refused elsewhere (systemd makes no other folder a unit's, owned by
/// its user, with a mode), and when `dir` is the base itself or has `.`/`..` in it.
pub fn unit_dir(flag: &str, dir: &Path) -> anyhow::Result<(DirKind, String)> {
    use std::path::Component;
    for (kind, base) in [(DirKind::Runtime, "/run"), (DirKind::State, "/var/lib")] {
        let Ok(rel) = dir.strip_prefix(base) else {
            continue;
        };
        let mut words = Vec::new();
        for c in rel.components() {
            match c {
                Component::Normal(w) => words.push(w.to_string_lossy().into_owned()),
                _ => anyhow::bail!("{flag} {}: '..' is not allowed in it", dir.display()),
            }
        }
        anyhow::ensure!(
            !words.is_empty(),
            "{flag} {}: a folder under {base}, not {base} itself",
            dir.display()
        );
        let rel = words.join("/");
        anyhow::ensure!(
            !rel.contains(|c: char| c.is_whitespace() || "\\\"'%$".contains(c)),
            "{flag} {}: a folder name without spaces, quotes, '\\', '%' or '$' (it is one word \
             of a unit's {}Directory= line)",
            dir.display(),
            kind.key()
        );
        return Ok((kind, rel));
    }
    anyhow::bail!(
        "{flag} {}: the units' folders are made by systemd (RuntimeDirectory=, StateDirectory=), \
         so they must be under /run (gone at reboot) or /var/lib (kept)",
        dir.display()
    )
}

/// Unit file name of a process.
pub fn unit_name(process: &str) -> String {
    format!("apf-{process}.service")
}

/// Name of the target that groups the set.
pub const TARGET: &str = "apf.target";

/// Quotes one word of an `ExecStart=` line (systemd.service "Command lines").
fn quote(word: &str) -> String {
    let escaped = word
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('%', "%%")
        .replace('$', "$$");
    if escaped.is_empty() || escaped.contains(|c: char| c.is_whitespace() || c == '\'') {
        format!("\"{escaped}\"")
    } else {
        escaped
    }
}

fn subst(s: &str, t: &Target, origin: &Origin) -> String {
    s.replace("{run_dir}", &t.run_dir.display().to_string())
        .replace("{repo}", &t.repo.display().to_string())
        .replace("{manifest_dir}", &origin.dir.display().to_string())
}

/// Resolves a program name on PATH (systemd wants absolute paths to be unambiguous).
fn resolve_program(p: &str) -> String {
    if p.contains('/') {
        return p.to_string();
    }
    std::env::var_os("PATH")
        .and_then(|path| {
            std::env::split_paths(&path)
                .map(|d| d.join(p))
                .find(|c| c.is_file())
        })
        .map_or(p.to_string(), |c| c.display().to_string())
}

/// The command line of one process, as words.
pub fn command_words(spec: &ProcessSpec, t: &Target, origin: &Origin) -> Vec<String> {
    let mut words = match spec.command.strip_prefix("apf:") {
        Some(service) => vec![
            t.apf.display().to_string(),
            "service".to_string(),
            service.to_string(),
        ],
        None => vec![resolve_program(&subst(&spec.command, t, origin))],
    };
    words.extend(spec.args.iter().map(|a| subst(a, t, origin)));
    if let Some(cpu) = spec.cpu {
        words.extend(["--cpu".to_string(), cpu.to_string()]);
    }
    if let Some(p) = spec.priority {
        words.extend(["--priority".to_string(), p.to_string()]);
    }
    words
}

/// The folders' directives: the bus's runtime folder and the run folder, made by systemd
/// before the unit starts, the user's, mode 0700. Checked in [`UnitOptions::target`]; a
/// folder outside `/run` and `/var/lib` (a hand-made [`Target`]) is left out.
fn unit_dirs_text(t: &Target) -> String {
    let mut runtime: Vec<String> = Vec::new();
    let mut state: Vec<String> = Vec::new();
    for dir in [&t.runtime_dir, &t.run_dir] {
        match unit_dir("", dir) {
            Ok((DirKind::Runtime, rel)) if !runtime.contains(&rel) => runtime.push(rel),
            Ok((DirKind::State, rel)) if !state.contains(&rel) => state.push(rel),
            _ => {}
        }
    }
    let mut u = String::new();
    if !runtime.is_empty() {
        u.push_str(&format!(
            "RuntimeDirectory={}\nRuntimeDirectoryMode=0700\n",
            runtime.join(" ")
        ));
        u.push_str(
            "# Every unit of the set shares these: keep them when one stops (systemd removes a\n\
             # unit's runtime folders at its stop otherwise, under the others' feet); a reboot\n\
             # clears them.\n\
             RuntimeDirectoryPreserve=yes\n",
        );
    }
    if !state.is_empty() {
        u.push_str(&format!(
            "StateDirectory={}\nStateDirectoryMode=0700\n",
            state.join(" ")
        ));
    }
    u
}

/// One unit file's text.
pub fn service_unit(
    m: &Manifest,
    i: usize,
    t: &Target,
    origin: &Origin,
    manifest_name: &str,
) -> String {
    let spec = &m.processes[i];
    let mut u = unit_section_text(m, i, manifest_name);
    u.push_str("\n[Service]\nType=simple\n");
    u.push_str(&user_text(t));
    u.push_str(&unit_dirs_text(t));
    let words: Vec<String> = command_words(spec, t, origin)
        .iter()
        .map(|w| quote(w))
        .collect();
    u.push_str(&format!("ExecStart={}\n", words.join(" ")));
    u.push_str(&registry_text(spec, t));
    if let Some(ready) = &spec.ready_file {
        let ready = subst(ready, t, origin);
        // Like `apf up`: the next process starts once this one's ready file exists.
        u.push_str(&format!(
            "ExecStartPost=/bin/sh -c {}\n",
            quote(&format!("while [ ! -e '{ready}' ]; do sleep 0.05; done"))
        ));
        u.push_str(&format!(
            "TimeoutStartSec={}\n",
            m.run.ready_timeout_s.unwrap_or(20.0).ceil() as u64
        ));
    }
    u.push_str(&format!(
        "StandardOutput=journal\nStandardError=journal\nSyslogIdentifier={}\n",
        unit_name(&spec.name).trim_end_matches(".service")
    ));
    u.push_str(&environment_text(spec, t));
    u.push_str(&scheduling_text(m, spec));
    u.push_str(&format!("\n[Install]\nWantedBy={TARGET}\n"));
    u
}

/// The unit file's head: the generated-by line, the --auto-enable warning and the `[Unit]`
/// section (order after the previous process, start limits for the restart backoff).
fn unit_section_text(m: &Manifest, i: usize, manifest_name: &str) -> String {
    let spec = &m.processes[i];
    let mut u = String::new();
    u.push_str(&format!(
        "# Generated by `apf systemd {manifest_name}`; regenerate instead of editing.\n"
    ));
    if spec.args.iter().any(|a| a == "--auto-enable") {
        u.push_str(
            "# WARNING: --auto-enable: this process stands the robot up without an operator's\n\
             # enable, also after systemd restarts it (a simulator setting). Remove it from the\n\
             # manifest for a robot.\n",
        );
    }
    u.push_str("[Unit]\n");
    u.push_str(&format!(
        "Description=Agile-PF {} ({})\n",
        spec.name, spec.command
    ));
    u.push_str(&format!("PartOf={TARGET}\n"));
    if i > 0 {
        let prev = unit_name(&m.processes[i - 1].name);
        u.push_str(&format!("After={prev}\nWants={prev}\n"));
    }
    // restart.max restarts in a window long enough for the doubling backoff.
    let r = spec.restart;
    let backoff_total_ms: u64 = (0..r.max.min(16))
        .map(|k| r.backoff_ms.saturating_mul(1 << k))
        .sum();
    u.push_str(&format!(
        "StartLimitBurst={}\nStartLimitIntervalSec={}\n",
        r.max + 1,
        (backoff_total_ms / 1000 + 60)
    ));
    u
}

/// Who the unit runs as: the user, its device groups and no new privileges, or root.
fn user_text(t: &Target) -> String {
    let mut u = String::new();
    match &t.user {
        Some(user) => {
            u.push_str(&format!("User={user}\n"));
            if !t.device_groups.is_empty() {
                u.push_str(&format!(
                    "SupplementaryGroups={}\n",
                    t.device_groups.join(" ")
                ));
            }
            u.push_str("NoNewPrivileges=yes\n");
        }
        None => {
            u.push_str(
                "# Runs as root (asked for with --user root): without it the units run as an\n\
                 # unprivileged user.\n",
            );
        }
    }
    u
}

/// The directives that list the process in the set's registry when it starts and unlist it
/// when it stops.
fn registry_text(spec: &ProcessSpec, t: &Target) -> String {
    // The set's registry (shm_types::trust): the other processes believe this one's samples
    // once it is listed, pid and start time (field 22 of its stat, counted after the last
    // ')': the command name may hold spaces and parentheses), as `apf up` lists each child
    // it starts; written beside and renamed, so no reader sees half of it. Unlisted when it
    // stops, so its pid, once reused, is nobody's.
    let pids = t.run_dir.join("pids");
    let mut u = format!(
        "ExecStartPost=/bin/sh -c {}\n",
        quote(&format!(
            "mkdir -p '{d}' && s=$(cat /proc/$MAINPID/stat) && s=${{s##*)}} && set -- $s && \
             echo \"$MAINPID start=${{20}}\" > '{d}/{n}.pid.tmp' && mv '{d}/{n}.pid.tmp' \
             '{d}/{n}.pid'",
            d = pids.display(),
            n = spec.name
        ))
    );
    u.push_str(&format!(
        "ExecStopPost=/bin/rm -f {}\n",
        quote(
            &pids
                .join(format!("{}.pid", spec.name))
                .display()
                .to_string()
        )
    ));
    u
}

/// The process's environment: the bus, its folders, its name and the target's extra
/// variables.
fn environment_text(spec: &ProcessSpec, t: &Target) -> String {
    let mut u = format!("Environment=APF_BUS={}\n", quote(&t.bus));
    u.push_str(&format!(
        "Environment=APF_RUNTIME_DIR={}\n",
        quote(&t.runtime_dir.display().to_string())
    ));
    u.push_str(&format!(
        "Environment=APF_RUN_DIR={}\n",
        quote(&t.run_dir.display().to_string())
    ));
    u.push_str(&format!("Environment=APF_PROCESS={}\n", quote(&spec.name)));
    for (key, value) in &t.env {
        u.push_str(&format!(
            "Environment={}\n",
            quote(&format!("{key}={value}"))
        ));
    }
    u
}

/// CPU, real-time priority and limits, and how the unit restarts and stops.
fn scheduling_text(m: &Manifest, spec: &ProcessSpec) -> String {
    let mut u = String::new();
    if let Some(cpu) = spec.cpu {
        u.push_str(&format!("CPUAffinity={cpu}\n"));
    }
    if let Some(p) = spec.priority {
        u.push_str(&format!(
            "CPUSchedulingPolicy=fifo\nCPUSchedulingPriority={p}\n"
        ));
    }
    u.push_str("LimitMEMLOCK=infinity\nLimitRTPRIO=99\n");
    u.push_str("# iceoryx2 shares memory between the set's processes: never remove it at stop.\n");
    u.push_str("RemoveIPC=no\n");
    u.push_str(&format!(
        "Restart=on-failure\nRestartSec={}ms\n",
        spec.restart.backoff_ms
    ));
    u.push_str("KillSignal=SIGTERM\n");
    u.push_str(&format!(
        "TimeoutStopSec={}\n",
        m.run.stop_timeout_s.unwrap_or(3.0).ceil() as u64
    ));
    u
}

/// The target's text.
pub fn target_unit(m: &Manifest, manifest_name: &str) -> String {
    let units: Vec<String> = m.processes.iter().map(|p| unit_name(&p.name)).collect();
    format!(
        "# Generated by `apf systemd {manifest_name}`; regenerate instead of editing.\n\
         [Unit]\nDescription=Agile-PF process set ({manifest_name})\nWants={w}\nAfter={w}\n\n\
         [Install]\nWantedBy=multi-user.target\n",
        w = units.join(" ")
    )
}

/// Writes every unit into `out`; returns the files written.
pub fn write_units(
    m: &Manifest,
    origin: &Origin,
    t: &Target,
    out: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create unit folder {}", out.display()))?;
    let mut written = Vec::new();
    for i in 0..m.processes.len() {
        let path = out.join(unit_name(&m.processes[i].name));
        std::fs::write(&path, service_unit(m, i, t, origin, &origin.name))
            .with_context(|| format!("cannot write {}", path.display()))?;
        written.push(path);
    }
    let path = out.join(TARGET);
    std::fs::write(&path, target_unit(m, &origin.name))
        .with_context(|| format!("cannot write {}", path.display()))?;
    written.push(path);
    Ok(written)
}

/// How the units run on the robot: the options `apf systemd` and `apf bundle` share.
#[derive(Debug, clap::Args)]
pub struct UnitOptions {
    /// Run folder on the robot (`{run_dir}`), under /run or /var/lib (systemd makes it).
    #[arg(long, default_value = "/run/apf/run")]
    pub run_dir: PathBuf,
    /// Private runtime folder holding the bus on the robot (`APF_RUNTIME_DIR`); the `apf`
    /// commands of the operator must see the same one. Under /run (systemd makes it).
    #[arg(long, default_value = "/run/apf")]
    pub runtime_dir: PathBuf,
    /// Bus root (default: the manifest's, else "apf").
    #[arg(long)]
    pub bus: Option<String>,
    /// The unprivileged user the set runs as; SCHED_FIFO and memory locking come from the
    /// units' LimitRTPRIO/LimitMEMLOCK, no capability needed. "root" runs it as root (not
    /// recommended: a warning says so).
    #[arg(long, default_value = DEFAULT_USER)]
    pub user: String,
    /// The groups the user joins for its devices (serial ports: dialout; joystick: input),
    /// comma-separated; "" for none (and with --user root).
    #[arg(long, value_delimiter = ',', default_value = "dialout,input")]
    pub device_groups: Vec<String>,
}

impl UnitOptions {
    /// The checked [`Target`] for binary `apf` and install folder `repo`, on the bus the
    /// options or else the manifest name.
    pub fn target(
        &self,
        apf: PathBuf,
        repo: PathBuf,
        m: &Manifest,
        env: Vec<(String, String)>,
    ) -> anyhow::Result<Target> {
        anyhow::ensure!(
            apf.is_absolute(),
            "--apf {} must be an absolute path (systemd runs it from /)",
            apf.display()
        );
        let user = match self.user.as_str() {
            "root" => None,
            name => {
                check_account_name("--user", name)?;
                Some(name.to_string())
            }
        };
        let device_groups: Vec<String> = self
            .device_groups
            .iter()
            .filter(|g| !g.is_empty() && user.is_some())
            .cloned()
            .collect();
        for g in &device_groups {
            check_account_name("--device-groups", g)?;
        }
        for (flag, dir) in [
            ("--run-dir", &self.run_dir),
            ("--runtime-dir", &self.runtime_dir),
        ] {
            anyhow::ensure!(
                dir.is_absolute(),
                "{flag} {} must be an absolute path",
                dir.display()
            );
        }
        let (kind, _) = unit_dir("--runtime-dir", &self.runtime_dir)?;
        anyhow::ensure!(
            kind == DirKind::Runtime,
            "--runtime-dir {}: the bus's folder must be under /run (its sockets and records \
             must not outlive a reboot)",
            self.runtime_dir.display()
        );
        unit_dir("--run-dir", &self.run_dir)?;
        Ok(Target {
            apf,
            run_dir: self.run_dir.clone(),
            repo,
            bus: self
                .bus
                .clone()
                .or(m.run.bus.clone())
                .unwrap_or_else(|| "apf".to_string()),
            runtime_dir: self.runtime_dir.clone(),
            user,
            device_groups,
            env,
        })
    }
}

/// `apf systemd` arguments.
#[derive(Debug, clap::Args)]
pub struct SystemdArgs {
    /// Deploy manifest (TOML).
    pub manifest: PathBuf,
    /// Folder to write the units into.
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    /// apf binary on the robot (default: this binary's absolute path).
    #[arg(long)]
    pub apf: Option<PathBuf>,
    /// Source tree / install folder on the robot (`{repo}`; default: this binary's).
    #[arg(long)]
    pub repo: Option<PathBuf>,
    /// How the units run.
    #[command(flatten)]
    pub units: UnitOptions,
    /// More environment for every unit, KEY=VALUE (repeatable), e.g.
    /// ORT_DYLIB_PATH=/opt/apf/lib/libonnxruntime.so.1.32.0.
    #[arg(long = "env", value_name = "KEY=VALUE")]
    pub env: Vec<String>,
}

/// `apf systemd`.
pub fn run(args: SystemdArgs) -> anyhow::Result<()> {
    let (m, origin) = Manifest::load(Some(&args.manifest))?;
    let apf = match args.apf {
        Some(p) => p,
        None => std::env::current_exe()
            .and_then(|p| p.canonicalize())
            .context("cannot find the apf binary itself; pass --apf")?,
    };
    let env = args
        .env
        .iter()
        .map(|w| parse_env(w))
        .collect::<anyhow::Result<_>>()?;
    let repo = args.repo.unwrap_or_else(crate::manifest::repo_dir);
    // What the services would refuse at start, refused before a unit is written: the files
    // at `--repo` when they are here, else this source tree's (the bundle's case).
    let files = if repo.is_dir() {
        repo.clone()
    } else {
        crate::manifest::repo_dir()
    };
    crate::manifest::check_services(&m, &origin, Path::new("/run/apf/run"), &files)?;
    let t = args.units.target(apf, repo, &m, env)?;
    let written = write_units(&m, &origin, &t, &args.out)?;
    for p in &written {
        println!("{}", p.display());
    }
    match &t.user {
        Some(user) => eprintln!(
            "apf systemd: the units run as '{user}'; the operator's commands must too, on the \
             same folders: sudo -u {user} env APF_RUNTIME_DIR={} APF_RUN_DIR={} apf estop --bus {}",
            t.runtime_dir.display(),
            t.run_dir.display(),
            t.bus
        ),
        None => eprintln!(
            "apf systemd: WARNING: --user root: the units run as root, every process of the set \
             with root's rights (leave --user out to run them as '{DEFAULT_USER}')"
        ),
    }
    eprintln!(
        "apf systemd: {} units for bus '{}'; install with: sudo cp {}/apf*.service {}/{TARGET} /etc/systemd/system/ && sudo systemctl daemon-reload && sudo systemctl start {TARGET}",
        written.len(),
        t.bus,
        args.out.display(),
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_are_quoted_for_systemd() {
        assert_eq!(quote("/run/apf/dev"), "/run/apf/dev");
        assert_eq!(quote("a b"), "\"a b\"");
        assert_eq!(quote("50%"), "50%%");
        assert_eq!(quote("$HOME"), "$$HOME");
        assert_eq!(quote(""), "\"\"");
    }

    #[test]
    fn the_builtin_manifest_becomes_ordered_pinned_units() {
        let (m, origin) = Manifest::load(None).unwrap();
        let t = Target {
            apf: PathBuf::from("/usr/local/bin/apf"),
            run_dir: PathBuf::from("/run/apf/run"),
            repo: PathBuf::from("/opt/apf"),
            bus: "apf".into(),
            runtime_dir: PathBuf::from("/run/apf"),
            user: None,
            device_groups: Vec::new(),
            env: Vec::new(),
        };
        let i = m
            .processes
            .iter()
            .position(|p| p.name == "control")
            .unwrap();
        let u = service_unit(&m, i, &t, &origin, "sim.toml");
        assert!(u.contains("ExecStart=/usr/local/bin/apf service control --config /opt/apf/services/control/control.toml --profile /opt/apf/rt/robots/agile_pf_sim.toml --auto-enable --auto-recover --estop-file /run/apf/run/estop --board /run/apf/run/dev/board --cpu 1 --priority 80\n"), "{u}");
        assert!(u.contains("# WARNING: --auto-enable"), "{u}");
        assert!(u.contains("CPUAffinity=1\n"));
        assert!(u.contains("CPUSchedulingPolicy=fifo\nCPUSchedulingPriority=80\n"));
        assert!(u.contains("After=apf-inference.service\nWants=apf-inference.service\n"));
        let sim = m.processes.iter().position(|p| p.name == "sim").unwrap();
        let u = service_unit(&m, sim, &t, &origin, "sim.toml");
        assert!(
            u.contains("ExecStartPost=/bin/sh -c \"while [ ! -e '/run/apf/run/dev/ready' ]"),
            "{u}"
        );
        let u = service_unit(&m, 0, &t, &origin, "sim.toml");
        assert!(
            !u.contains("After="),
            "the first unit waits for nothing:\n{u}"
        );
        assert!(!u.contains("CPUScheduling"), "no priority, no FIFO:\n{u}");
        assert!(u.contains("# Runs as root"), "{u}");
        assert!(!u.contains("User="), "{u}");
        // As root too, systemd makes the folders private (a 0755 one is refused by the bus).
        assert!(
            u.contains("\nRuntimeDirectory=apf apf/run\nRuntimeDirectoryMode=0700\n"),
            "{u}"
        );
    }

    #[test]
    fn with_a_user_the_units_drop_root_and_systemd_makes_the_bus_folders_theirs() {
        let (m, origin) = Manifest::load(None).unwrap();
        let t = Target {
            apf: PathBuf::from("/usr/local/bin/apf"),
            run_dir: PathBuf::from("/run/apf/run"),
            repo: PathBuf::from("/opt/apf"),
            bus: "apf".into(),
            runtime_dir: PathBuf::from("/run/apf"),
            user: Some("robot".into()),
            device_groups: vec!["dialout".into(), "input".into()],
            env: vec![(
                "ORT_DYLIB_PATH".into(),
                "/opt/apf/lib/libonnxruntime.so.1.32.0".into(),
            )],
        };
        for i in 0..m.processes.len() {
            let u = service_unit(&m, i, &t, &origin, "sim.toml");
            assert!(u.contains("\nUser=robot\n"), "{u}");
            assert!(u.contains("\nSupplementaryGroups=dialout input\n"), "{u}");
            assert!(u.contains("\nNoNewPrivileges=yes\n"), "{u}");
            // systemd makes both folders, the runtime folder first, the user's and private;
            // a stopping unit leaves them to the others.
            assert!(
                u.contains("\nRuntimeDirectory=apf apf/run\nRuntimeDirectoryMode=0700\n"),
                "{u}"
            );
            assert!(u.contains("\nRuntimeDirectoryPreserve=yes\n"), "{u}");
            assert!(!u.contains("StateDirectory"), "{u}");
            assert!(
                !u.contains("mkdir -p /") && !u.contains("ExecStartPre"),
                "{u}"
            );
            assert!(!u.contains("# Runs as root"), "{u}");
            // Its output goes to the journal under the unit's name.
            let name = &m.processes[i].name;
            assert!(
                u.contains(&format!(
                    "\nStandardOutput=journal\nStandardError=journal\nSyslogIdentifier=apf-{name}\n"
                )),
                "{u}"
            );
            // Real-time without a capability: the limits stay.
            assert!(u.contains("LimitRTPRIO=99\n") && u.contains("LimitMEMLOCK=infinity\n"));
            assert!(
                u.contains("\nEnvironment=ORT_DYLIB_PATH=/opt/apf/lib/libonnxruntime.so.1.32.0\n"),
                "{u}"
            );
        }
        // A run folder under /var/lib is a state folder: kept across reboots.
        let t = Target {
            run_dir: PathBuf::from("/var/lib/apf/run"),
            ..t
        };
        let u = service_unit(&m, 0, &t, &origin, "sim.toml");
        assert!(
            u.contains("\nRuntimeDirectory=apf\nRuntimeDirectoryMode=0700\n"),
            "{u}"
        );
        assert!(
            u.contains("\nStateDirectory=apf/run\nStateDirectoryMode=0700\n"),
            "{u}"
        );
    }

    #[test]
    fn the_units_folders_are_systemds_own_under_run_or_var_lib() {
        assert_eq!(
            unit_dir("--run-dir", Path::new("/run/apf/run")).unwrap(),
            (DirKind::Runtime, "apf/run".to_string())
        );
        assert_eq!(
            unit_dir("--run-dir", Path::new("/var/lib/apf/run/")).unwrap(),
            (DirKind::State, "apf/run".to_string())
        );
        for bad in [
            "/tmp/apf",
            "/run",
            "/var/lib",
            "/run/../etc",
            "/run/a b",
            "/run/50%",
            "/runx/apf",
            "/home/robot/run",
        ] {
            let e = unit_dir("--run-dir", Path::new(bad))
                .unwrap_err()
                .to_string();
            assert!(e.contains("--run-dir") && e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn the_default_user_is_unprivileged_and_root_must_be_named() {
        let (m, _) = Manifest::load(None).unwrap();
        let opts = |user: &str, runtime: &str, run: &str| UnitOptions {
            run_dir: PathBuf::from(run),
            runtime_dir: PathBuf::from(runtime),
            bus: None,
            user: user.to_string(),
            device_groups: vec!["dialout".into(), "input".into()],
        };
        let target = |o: UnitOptions| {
            o.target(
                PathBuf::from("/usr/bin/apf"),
                PathBuf::from("/opt/apf"),
                &m,
                Vec::new(),
            )
        };
        let t = target(opts(DEFAULT_USER, "/run/apf", "/run/apf/run")).unwrap();
        assert_eq!(t.user.as_deref(), Some("apf"));
        assert_eq!(t.device_groups, ["dialout", "input"]);
        let t = target(opts("root", "/run/apf", "/run/apf/run")).unwrap();
        assert_eq!(t.user, None);
        assert!(t.device_groups.is_empty(), "root needs no device groups");
        // The bus's folder must not outlive a reboot; neither folder may be outside systemd's.
        for (runtime, run) in [
            ("/var/lib/apf", "/run/apf/run"),
            ("/tmp/apf", "/run/apf/run"),
            ("/run/apf", "/tmp/run"),
        ] {
            assert!(
                target(opts("apf", runtime, run)).is_err(),
                "{runtime} {run}"
            );
        }
    }

    #[test]
    fn extra_environment_is_a_variable_name_and_never_the_units_own() {
        assert_eq!(
            parse_env("ORT_DYLIB_PATH=/a b/c=d").unwrap(),
            ("ORT_DYLIB_PATH".to_string(), "/a b/c=d".to_string())
        );
        for bad in ["NOEQUALS", "=x", "1A=x", "A B=x", "A\nB=x", "APF_BUS=other"] {
            assert!(parse_env(bad).is_err(), "{bad:?} accepted");
        }
        // A value with a space is quoted as one assignment.
        assert_eq!(quote("A=b c"), "\"A=b c\"");
    }

    #[test]
    fn account_names_that_could_break_a_unit_are_refused() {
        for ok in ["robot", "_apf", "apf-ops", "a1"] {
            check_account_name("--user", ok).unwrap();
        }
        for bad in [
            "",
            "Robot",
            "1abc",
            "a b",
            "a\nUser=root",
            "a;b",
            "root",
            "..",
            "$USER",
            "averyveryveryveryverylongname_32",
        ] {
            let e = check_account_name("--user", bad).unwrap_err().to_string();
            assert!(e.contains("--user"), "{bad:?}: {e}");
        }
    }
}
