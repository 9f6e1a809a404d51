//! `apf bundle`: the archive unpacks (with the system's tar, an independent reader) and
//! installs (its own install.sh) into a temporary root in which every path the units and the
//! manifest name exists, and the bundled apf's `doctor --manifest` accepts the installed set:
//! configs load, the policy runs a step with the bundled ONNX Runtime. A damaged bundle
//! installs nothing; a binary for another machine and a manifest that stands the robot up
//! without an operator are refused before anything is written.
//!
//! By default the bundle is made for this machine with the apf under test. The aarch64 check
//! (tools/scripts/cross-check.sh bundle) runs the same tests with
//! `APF_BUNDLE_TARGET=aarch64-unknown-linux-gnu APF_BUNDLE_APF=<the aarch64 release apf>`;
//! the bundled apf then runs under qemu-aarch64 (binfmt).

use std::path::{Path, PathBuf};
use std::process::Command;

const APF: &str = env!("CARGO_BIN_EXE_apf");
const PREFIX: &str = "/opt/apf";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The target and the apf to bundle: the aarch64 ones when the cross check asks for them.
fn target_and_apf() -> (String, PathBuf) {
    match (
        std::env::var("APF_BUNDLE_TARGET"),
        std::env::var_os("APF_BUNDLE_APF"),
    ) {
        (Ok(t), Some(apf)) => (t, PathBuf::from(apf)),
        _ => (
            format!("{}-unknown-linux-gnu", std::env::consts::ARCH),
            PathBuf::from(APF),
        ),
    }
}

fn bundle(manifest: &Path, out: &Path) -> std::process::Output {
    let (target, apf) = target_and_apf();
    Command::new(APF)
        .arg("bundle")
        .arg("--manifest")
        .arg(manifest)
        .arg("--out")
        .arg(out)
        .args(["--target", &target])
        .arg("--apf")
        .arg(&apf)
        .output()
        .unwrap()
}

fn text(out: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Unpacks with the system's tar and runs install.sh --root; returns the bundle folder.
fn unpack(archive: &Path, into: &Path) -> PathBuf {
    let st = Command::new("tar")
        .arg("-xzf")
        .arg(archive)
        .arg("-C")
        .arg(into)
        .status()
        .unwrap();
    assert!(st.success(), "tar could not unpack {}", archive.display());
    let name = archive
        .file_name()
        .unwrap()
        .to_string_lossy()
        .trim_end_matches(".tar.gz")
        .to_string();
    into.join(name)
}

/// Bundles `manifest` as `dir/NAME.tar.gz` (it must succeed) and unpacks it into `dir`;
/// returns the bundle folder and what `apf bundle` printed.
fn bundled(manifest: &Path, dir: &Path, name: &str) -> (PathBuf, String) {
    let archive = dir.join(format!("{name}.tar.gz"));
    let out = bundle(manifest, &archive);
    assert!(out.status.success(), "apf bundle failed:\n{}", text(&out));
    (unpack(&archive, dir), text(&out))
}

fn install(bundle_dir: &Path, root: &Path) -> std::process::Output {
    Command::new(bundle_dir.join("install.sh"))
        .arg("--root")
        .arg(root)
        .output()
        .unwrap()
}

/// Every absolute path under the prefix that a unit names (its program, its arguments, its
/// environment).
fn unit_paths(unit: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in unit.lines() {
        let Some((key, value)) = line.split_once('=') else {
            continue;
        };
        if !(key.starts_with("Exec") || key == "Environment") {
            continue;
        }
        for word in value.split([' ', '=', '"', '\'']) {
            if word.starts_with(PREFIX) {
                out.push(word.to_string());
            }
        }
    }
    out
}

/// A manifest of the robot's set whose policy lives outside the source tree and names its
/// models by absolute paths: the bundle must carry them and make the paths point inside.
fn outside_policy_manifest(dir: &Path) -> PathBuf {
    let policies = repo().join("services/inference/policies");
    let fixtures = repo()
        .join("services/inference/fixtures")
        .canonicalize()
        .unwrap();
    let cfg = std::fs::read_to_string(policies.join("agile_pf.toml")).unwrap();
    assert!(cfg.contains("file = \"../fixtures/"));
    let cfg = cfg.replace(
        "file = \"../fixtures/",
        &format!("file = \"{}/", fixtures.display()),
    );
    std::fs::create_dir_all(dir.join("mine")).unwrap();
    std::fs::write(dir.join("mine/policy.toml"), cfg).unwrap();
    let robot = std::fs::read_to_string(repo().join("tools/apf/manifests/agile_pf_rdkx5.toml"))
        .unwrap()
        .replace(
            "{repo}/services/inference/policies/agile_pf.toml",
            "{manifest_dir}/mine/policy.toml",
        );
    assert!(robot.contains("{manifest_dir}/mine/policy.toml"));
    let path = dir.join("robot.toml");
    std::fs::write(&path, robot).unwrap();
    path
}

fn check_installed(root: &Path, manifest_name: &str) {
    let prefix = root.join(PREFIX.trim_start_matches('/'));
    // The units: each path they name is in the installed tree; apf is executable.
    let units = root.join("etc/systemd/system");
    let mut names: Vec<String> = std::fs::read_dir(&units)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "apf-control.service",
            "apf-inference.service",
            "apf-logger.service",
            "apf-sensing.service",
            "apf.target"
        ]
    );
    let mut named = 0;
    for n in &names {
        let unit = std::fs::read_to_string(units.join(n)).unwrap();
        for p in unit_paths(&unit) {
            let inside = root.join(p.trim_start_matches('/'));
            assert!(inside.is_file(), "{n} names {p}, not installed:\n{unit}");
            named += 1;
        }
        if n.ends_with(".service") {
            assert!(
                unit.contains(&format!("ExecStart={PREFIX}/bin/apf service ")),
                "{unit}"
            );
            assert!(
                unit.contains(&format!(
                    "Environment=ORT_DYLIB_PATH={PREFIX}/lib/libonnxruntime.so"
                )),
                "{unit}"
            );
            assert!(!unit.contains("--auto-enable"), "{unit}");
        }
    }
    assert!(named >= 10, "only {named} paths in the units");
    let apf = prefix.join("bin/apf");
    let mode =
        std::os::unix::fs::PermissionsExt::mode(&std::fs::metadata(&apf).unwrap().permissions());
    assert_eq!(mode & 0o777, 0o755, "{}", apf.display());
    // The manifest names nothing outside the installed tree.
    let text = std::fs::read_to_string(prefix.join(manifest_name)).unwrap();
    let m: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .collect::<Vec<_>>()
        .join("\n");
    let source_tree = repo().canonicalize().unwrap().display().to_string();
    assert!(!m.contains("{repo}") && !m.contains(&source_tree), "{m}");
    for word in m.split('"').filter(|w| w.starts_with("{manifest_dir}/")) {
        let p = prefix.join(word.trim_start_matches("{manifest_dir}/"));
        assert!(p.is_file(), "the manifest names {word}, not installed");
    }
}

/// The set's user `apf` (no login, in its group and the device groups), the operators' group
/// and its sudoers rule, and the udev rules for the robot's devices, in an install root.
fn check_accounts_and_devices(root: &Path, said: &str) {
    let read = |p: &str| {
        std::fs::read_to_string(root.join(p)).unwrap_or_else(|e| panic!("{p}: {e}\n{said}"))
    };
    let passwd = read("etc/passwd");
    let users: Vec<&str> = passwd.lines().filter(|l| l.starts_with("apf:")).collect();
    assert_eq!(users.len(), 1, "{passwd}");
    let f: Vec<&str> = users[0].split(':').collect();
    assert_eq!(f[6], "/usr/sbin/nologin", "{passwd}");
    let group = read("etc/group");
    let line = |name: &str| {
        let found: Vec<&str> = group
            .lines()
            .filter(|l| l.starts_with(&format!("{name}:")))
            .collect();
        assert_eq!(found.len(), 1, "group {name}: {group}");
        found[0].to_string()
    };
    // Its own group is its primary one; it is a member of the device groups.
    assert_eq!(line("apf").split(':').nth(2), Some(f[3]), "{passwd}{group}");
    line("apf-operators");
    for g in ["dialout", "input"] {
        let members = line(g);
        assert!(
            members
                .rsplit(':')
                .next()
                .unwrap()
                .split(',')
                .any(|m| m == "apf"),
            "{members}"
        );
    }
    let sudo = read("etc/sudoers.d/apf-operators");
    assert!(
        sudo.contains(&format!(
            "%apf-operators ALL=(apf) NOPASSWD: {PREFIX}/bin/apf\n"
        )),
        "{sudo}"
    );
    // Only the set's own variables pass through sudo.
    assert!(
        sudo.contains(&format!(
            "Defaults!{PREFIX}/bin/apf env_keep += \"APF_RUNTIME_DIR APF_RUN_DIR APF_BUS\"\n"
        )),
        "{sudo}"
    );
    // The udev rules: a stable name for each device, read-write for the set's group; the
    // board's ids are the ones this repository's firmware announces.
    let rules = read("etc/udev/rules.d/60-apf.rules");
    let active: Vec<&str> = rules
        .lines()
        .filter(|l| !l.trim_start().starts_with('#') && !l.trim().is_empty())
        .collect();
    for name in ["apf-imu", "apf-board", "apf-joystick"] {
        let rule: Vec<&&str> = active
            .iter()
            .filter(|l| l.contains(&format!("SYMLINK+=\"{name}\"")))
            .collect();
        assert_eq!(rule.len(), 1, "{name}: {rules}");
        assert!(
            rule[0].contains("GROUP=\"apf\"") && rule[0].contains("MODE=\"0660\""),
            "{}",
            rule[0]
        );
    }
    let firmware =
        std::fs::read_to_string(repo().join("services/hardware/lower_board/firmware/src/main.rs"))
            .unwrap();
    let board = active.iter().find(|l| l.contains("apf-board")).unwrap();
    let vid_pid = |l: &str| {
        let id = |key: &str| {
            let rest = &l[l.find(key).unwrap() + key.len()..];
            u16::from_str_radix(&rest[..4], 16).unwrap()
        };
        (id("ATTRS{idVendor}==\""), id("ATTRS{idProduct}==\""))
    };
    let (vid, pid) = vid_pid(board);
    assert!(
        firmware.contains(&format!("embassy_usb::Config::new({vid:#06x}, {pid:#06x})")),
        "the board's rule matches {vid:04x}:{pid:04x}, which the firmware does not announce"
    );
    let product = board.split("ATTRS{product}==\"").nth(1).unwrap();
    let product = &product[..product.find('"').unwrap()];
    assert!(
        firmware.contains(&format!("device.product = Some(\"{product}\")")),
        "the board's rule matches product {product:?}, which the firmware does not announce"
    );
}

/// The bundled apf's doctor on the installed manifest (the bundled ONNX Runtime found beside
/// it, as on the robot).
fn installed_doctor(root: &Path, manifest_name: &str) -> String {
    let prefix = root.join(PREFIX.trim_start_matches('/'));
    let out = Command::new(prefix.join("bin/apf"))
        .arg("doctor")
        .arg("--manifest")
        .arg(prefix.join(manifest_name))
        .env_remove("ORT_DYLIB_PATH")
        .env_remove("APF_MLP_KERNEL")
        .output()
        .unwrap();
    let t = text(&out);
    assert!(
        out.status.success(),
        "the installed doctor refused the set:\n{t}"
    );
    t
}

#[test]
fn the_robot_bundle_installs_into_a_root_where_every_path_exists_and_its_doctor_passes() {
    let dir = tempfile::tempdir().unwrap();
    let robot = repo().join("tools/apf/manifests/agile_pf_rdkx5.toml");
    let (b, _) = bundled(&robot, dir.path(), "apf-robot");
    let info = std::fs::read_to_string(b.join("bundle.toml")).unwrap();
    assert!(
        info.contains(&format!("target = \"{}\"", target_and_apf().0)),
        "{info}"
    );
    let root = dir.path().join("root");
    // An image's account files: install.sh adds the set's user and groups to them.
    std::fs::create_dir_all(root.join("etc")).unwrap();
    std::fs::write(root.join("etc/passwd"), "root:x:0:0:root:/root:/bin/sh\n").unwrap();
    std::fs::write(root.join("etc/group"), "root:x:0:\ndialout:x:20:\n").unwrap();
    let inst = install(&b, &root);
    assert!(inst.status.success(), "install.sh failed:\n{}", text(&inst));
    check_installed(&root, "agile_pf_rdkx5.toml");
    check_accounts_and_devices(&root, &text(&inst));
    let d = installed_doctor(&root, "agile_pf_rdkx5.toml");
    let prefix = root.join(PREFIX.trim_start_matches('/'));
    assert!(
        d.contains(&format!(
            "inference ort: ONNX Runtime {}/lib/libonnxruntime.so",
            prefix.display()
        )),
        "{d}"
    );
    for line in [
        "inference check: ok: policy 'agile-pf-reference'",
        "control config: ok",
        "manifest: ok",
    ] {
        assert!(d.contains(line), "no '{line}' in:\n{d}");
    }
    // A second install keeps the first as .previous, and makes no account twice.
    let again = install(&b, &root);
    assert!(again.status.success(), "{}", text(&again));
    check_accounts_and_devices(&root, &text(&again));
    assert!(
        root.join("opt/apf.previous/bin/apf").is_file(),
        "{}",
        text(&again)
    );
}

#[test]
fn a_policy_from_outside_the_tree_is_carried_and_its_model_paths_point_inside() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = outside_policy_manifest(&dir.path().join("src"));
    let (b, said) = bundled(&manifest, dir.path(), "apf-mine");
    assert!(said.contains("model paths rewritten"), "{said}");
    let root = dir.path().join("root");
    let inst = install(&b, &root);
    assert!(inst.status.success(), "install.sh failed:\n{}", text(&inst));
    check_installed(&root, "robot.toml");
    // The policy sits under external/<its path>, its models by relative paths into the tree.
    let src_policy = dir
        .path()
        .join("src/mine/policy.toml")
        .canonicalize()
        .unwrap();
    let installed = root
        .join(PREFIX.trim_start_matches('/'))
        .join("external")
        .join(src_policy.strip_prefix("/").unwrap());
    let cfg = std::fs::read_to_string(&installed).unwrap();
    assert!(!cfg.contains("file = \"/"), "{cfg}");
    assert!(
        cfg.contains("services/inference/fixtures/agile_pf_actor.onnx"),
        "{cfg}"
    );
    let d = installed_doctor(&root, "robot.toml");
    assert!(d.contains("inference check: ok"), "{d}");
}

#[test]
fn a_damaged_bundle_installs_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let robot = repo().join("tools/apf/manifests/agile_pf_rdkx5.toml");
    let (b, _) = bundled(&robot, dir.path(), "apf-robot");
    // One changed gain in the control config.
    let cfg = b.join("prefix/services/control/control.toml");
    let mut t = std::fs::read_to_string(&cfg).unwrap();
    t.push_str("\n# altered\n");
    std::fs::write(&cfg, t).unwrap();
    let root = dir.path().join("root");
    let inst = install(&b, &root);
    assert!(!inst.status.success(), "a damaged bundle installed");
    assert!(text(&inst).contains("SHA256SUMS"), "{}", text(&inst));
    assert!(!root.join("opt/apf").exists(), "files were installed");
    assert!(!root.join("etc/systemd/system/apf.target").exists());
}

#[test]
fn a_binary_for_another_machine_or_a_set_that_stands_up_alone_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let archive = dir.path().join("apf-x.tar.gz");
    let robot = repo().join("tools/apf/manifests/agile_pf_rdkx5.toml");
    // This machine's apf as the other machine's.
    let other = if std::env::consts::ARCH == "aarch64" {
        "x86_64-unknown-linux-gnu"
    } else {
        "aarch64-unknown-linux-gnu"
    };
    let out = Command::new(APF)
        .args(["bundle", "--target", other, "--apf", APF, "--out"])
        .arg(&archive)
        .arg("--manifest")
        .arg(&robot)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        text(&out).contains(&format!("is built for {}", std::env::consts::ARCH)),
        "{}",
        text(&out)
    );
    // The simulator's manifest passes --auto-enable to control.
    let out = bundle(&repo().join("tools/apf/manifests/sim.toml"), &archive);
    assert!(!out.status.success());
    let t = text(&out);
    assert!(
        t.contains("--auto-enable") && t.contains("(control)"),
        "{t}"
    );
    assert!(
        !archive.exists(),
        "a refused bundle left {}",
        archive.display()
    );
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert!(left.is_empty(), "a refused bundle left files: {left:?}");
}
