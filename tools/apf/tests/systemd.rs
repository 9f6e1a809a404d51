//! `apf systemd MANIFEST --out DIR` on the built-in sim manifest: every unit parses, has the
//! keys the robot needs (pinning, FIFO, memory locking, RemoveIPC=no, restart policy, bus),
//! is ordered after the previous process, and `systemd-analyze verify` (when installed)
//! has nothing to say about it.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

const APF: &str = env!("CARGO_BIN_EXE_apf");

/// section -> key -> values (a key may repeat).
type Unit = BTreeMap<String, BTreeMap<String, Vec<String>>>;

fn parse_unit(path: &Path) -> Unit {
    let text = std::fs::read_to_string(path).unwrap();
    let mut unit = Unit::new();
    let mut section = None;
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if let Some(s) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            section = Some(s.to_string());
            unit.entry(s.to_string()).or_default();
            continue;
        }
        let (k, v) = line
            .split_once('=')
            .unwrap_or_else(|| panic!("{}:{}: not key=value: {line}", path.display(), n + 1));
        let s = section
            .clone()
            .unwrap_or_else(|| panic!("{}:{}: key outside a section", path.display(), n + 1));
        unit.get_mut(&s)
            .unwrap()
            .entry(k.to_string())
            .or_default()
            .push(v.to_string());
    }
    unit
}

fn one<'u>(u: &'u Unit, section: &str, key: &str) -> &'u str {
    let v = u
        .get(section)
        .and_then(|s| s.get(key))
        .unwrap_or_else(|| panic!("no {section}.{key} in {u:#?}"));
    assert_eq!(v.len(), 1, "{section}.{key} given {} times", v.len());
    &v[0]
}

#[test]
fn units_for_the_sim_manifest_parse_and_carry_the_robot_settings() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("units");
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/sim.toml");
    let o = Command::new(APF)
        .arg("systemd")
        .arg(&manifest)
        .arg("--out")
        .arg(&out)
        .args(["--run-dir", "/run/apf/run", "--bus", "robot"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let names = ["logger", "sim", "sensing", "inference", "control"];
    let apf = Path::new(APF).canonicalize().unwrap();

    for (i, name) in names.iter().enumerate() {
        let u = parse_unit(&out.join(format!("apf-{name}.service")));
        let exec = one(&u, "Service", "ExecStart");
        let words: Vec<&str> = exec.split_whitespace().collect();
        assert_eq!(Path::new(words[0]), apf, "absolute apf path: {exec}");
        assert_eq!(words[1..3], ["service", name], "{exec}");
        assert!(!exec.contains('{'), "unresolved substitution: {exec}");
        assert_eq!(one(&u, "Service", "LimitMEMLOCK"), "infinity");
        assert_eq!(one(&u, "Service", "LimitRTPRIO"), "99");
        assert_eq!(one(&u, "Service", "RemoveIPC"), "no");
        assert_eq!(one(&u, "Service", "Restart"), "on-failure");
        assert_eq!(one(&u, "Service", "RestartSec"), "200ms");
        let env = &u["Service"]["Environment"];
        assert!(env.contains(&"APF_BUS=robot".to_string()), "{env:?}");
        assert!(
            env.contains(&"APF_RUN_DIR=/run/apf/run".to_string()),
            "{env:?}"
        );
        // The bus's private folder, the one root's `apf` commands use too.
        assert!(
            env.contains(&"APF_RUNTIME_DIR=/run/apf".to_string()),
            "{env:?}"
        );
        assert_eq!(one(&u, "Install", "WantedBy"), "apf.target");
        // Each unit lists itself in the set's registry first, pid and start time, and takes
        // itself out when it stops (shm_types::trust; the script is run below).
        let post = &u["Service"]["ExecStartPost"];
        assert!(
            post[0].starts_with("/bin/sh -c \"mkdir -p '/run/apf/run/pids' && ")
                && post[0].ends_with(&format!("'/run/apf/run/pids/{name}.pid'\"")),
            "{post:?}"
        );
        assert_eq!(
            one(&u, "Service", "ExecStopPost"),
            format!("/bin/rm -f /run/apf/run/pids/{name}.pid")
        );
        registers_like_apf_up(&post[0], "/run/apf/run/pids", name);
        if i == 0 {
            assert!(!u["Unit"].contains_key("After"));
        } else {
            let prev = format!("apf-{}.service", names[i - 1]);
            assert_eq!(one(&u, "Unit", "After"), prev);
            assert_eq!(one(&u, "Unit", "Wants"), prev);
        }
        // --cpu in the manifest: CPUAffinity= and --cpu on the command line agree.
        let cpu = one(&u, "Service", "CPUAffinity");
        assert!(exec.contains(&format!("--cpu {cpu}")), "{exec}");
        match u["Service"].get("CPUSchedulingPriority") {
            Some(p) => {
                assert_eq!(one(&u, "Service", "CPUSchedulingPolicy"), "fifo");
                assert!(exec.contains(&format!("--priority {}", p[0])), "{exec}");
            }
            None => assert!(!exec.contains("--priority"), "{exec}"),
        }
    }
    let control = parse_unit(&out.join("apf-control.service"));
    assert_eq!(one(&control, "Service", "CPUAffinity"), "1");
    assert_eq!(one(&control, "Service", "CPUSchedulingPriority"), "80");
    assert!(
        one(&control, "Service", "ExecStart").contains("--board /run/apf/run/dev/board"),
        "the run folder substitution"
    );
    let sim = parse_unit(&out.join("apf-sim.service"));
    let post = &sim["Service"]["ExecStartPost"];
    assert!(
        post.len() == 2 && post[1].contains("/run/apf/run/dev/ready"),
        "the sim's ready file gates the next unit, after its pid is listed: {post:?}"
    );
    let inference = parse_unit(&out.join("apf-inference.service"));
    assert_eq!(one(&inference, "Service", "CPUSchedulingPriority"), "50");
    let logger = parse_unit(&out.join("apf-logger.service"));
    assert!(!logger["Service"].contains_key("CPUSchedulingPolicy"));

    let target = parse_unit(&out.join("apf.target"));
    let wants: Vec<&str> = one(&target, "Unit", "Wants").split_whitespace().collect();
    let expected: Vec<String> = names.iter().map(|n| format!("apf-{n}.service")).collect();
    assert_eq!(wants, expected);

    // systemd's own parser, when this machine has it: it prints a line naming the file for
    // every unknown key, bad value or missing executable (its exit code stays 0 for some).
    if let Some(complaints) = verify_complaints(&out) {
        assert!(
            complaints.is_empty(),
            "systemd-analyze verify complains: {complaints:?}"
        );
        eprintln!("systemd-analyze verify: no complaints");
    }
}

/// `systemd-analyze verify` on the units in `out`: every line it prints about them, or None
/// when this machine has no systemd-analyze.
/// Runs a unit's registering `ExecStartPost=` line (as systemd would hand it to the shell,
/// `$MAINPID` set) for a live process whose command name holds spaces and parentheses, with
/// its folder `pids` moved to a scratch one: the file it leaves must be the entry `apf up`
/// writes for that process (`shm_types::trust::Registered`), and nothing else beside it.
fn registers_like_apf_up(line: &str, pids: &str, name: &str) {
    let script = line
        .strip_prefix("/bin/sh -c \"")
        .and_then(|l| l.strip_suffix('"'))
        .unwrap_or_else(|| panic!("not one quoted sh -c word: {line}"));
    // systemd's unquoting of the word: \" and \\ inside it, $$ and %% for a $ and a %.
    let script = script
        .replace("\\\"", "\"")
        .replace("\\\\", "\\")
        .replace("$$", "$")
        .replace("%%", "%");
    let scratch = tempfile::tempdir().unwrap();
    let dir = scratch.path().join("pids");
    let script = script.replace(pids, &dir.display().to_string());
    assert!(!script.contains(pids), "{script}");
    // `sleep` under a name that looks like the stat fields after it.
    let odd = scratch.path().join("a) b (c");
    std::fs::copy("/bin/sleep", &odd).unwrap();
    let mut child = Command::new(&odd).arg("30").spawn().unwrap();
    let o = Command::new("/bin/sh")
        .args(["-c", &script])
        .env("MAINPID", child.id().to_string())
        .output()
        .unwrap();
    let text = std::fs::read_to_string(dir.join(format!("{name}.pid")));
    let want = shm_types::trust::Registered::of(child.id());
    let _ = child.kill();
    let _ = child.wait();
    assert!(o.status.success(), "{script}: {o:?}");
    let got = shm_types::trust::Registered::parse(&text.unwrap());
    assert!(want.is_some());
    assert_eq!(got, want, "{script}");
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        1,
        "a temporary file is left"
    );
}

fn verify_complaints(out: &Path) -> Option<Vec<String>> {
    let files: Vec<_> = std::fs::read_dir(out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let v = match Command::new("systemd-analyze")
        .arg("verify")
        .args(&files)
        .current_dir(out)
        .output()
    {
        Ok(v) => v,
        Err(e) => {
            eprintln!("SKIP systemd-analyze verify: not available here ({e})");
            return None;
        }
    };
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&v.stdout),
        String::from_utf8_lossy(&v.stderr)
    );
    Some(
        text.lines()
            .filter(|l| l.contains(&out.display().to_string()) || l.contains("apf-"))
            .map(str::to_string)
            .collect(),
    )
}

#[test]
fn units_for_an_unprivileged_user_drop_root_and_own_the_bus_folders() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("units");
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/sim.toml");
    let o = Command::new(APF)
        .arg("systemd")
        .arg(&manifest)
        .arg("--out")
        .arg(&out)
        .args(["--bus", "robot", "--user", "apfrobot"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("sudo -u apfrobot env APF_RUNTIME_DIR=/run/apf apf estop --bus robot"),
        "the operator is told how to reach the bus: {stderr}"
    );
    for name in ["logger", "sim", "sensing", "inference", "control"] {
        let u = parse_unit(&out.join(format!("apf-{name}.service")));
        assert_eq!(one(&u, "Service", "User"), "apfrobot");
        assert_eq!(one(&u, "Service", "SupplementaryGroups"), "dialout input");
        assert_eq!(one(&u, "Service", "NoNewPrivileges"), "yes");
        assert_eq!(
            u["Service"]["ExecStartPre"],
            [
                "+/usr/bin/install -d -m 0700 -o apfrobot /run/apf",
                "+/usr/bin/install -d -m 0700 -o apfrobot /run/apf/run"
            ]
        );
    }
    if let Some(complaints) = verify_complaints(&out) {
        assert!(
            complaints.is_empty(),
            "systemd-analyze verify: {complaints:?}"
        );
    }
    // A name that is not one, and root by name, are refused before any file is written.
    for bad in ["Robot\nUser=root", "root"] {
        let out = dir.path().join("refused");
        let o = Command::new(APF)
            .arg("systemd")
            .arg(&manifest)
            .arg("--out")
            .arg(&out)
            .args(["--user", bad])
            .output()
            .unwrap();
        assert!(!o.status.success(), "{bad:?} accepted");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains("--user"),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(!out.exists(), "{bad:?}: units written anyway");
    }
}
