//! `apf bundle --manifest ROBOT.toml --out apf-rdkx5.tar.gz`: everything the robot needs, in
//! one archive, with the script that installs it.
//!
//! ```text
//! apf-rdkx5/
//!   install.sh        checks SHA256SUMS, copies prefix/ to the prefix and the units to
//!                     /etc/systemd/system (or under --root DIR); never starts the set
//!   SHA256SUMS        every other file of the bundle
//!   bundle.toml       what it is: target, prefix, manifest, the apf that made it
//!   prefix/           becomes the install prefix (/opt/apf by default)
//!     bin/apf         the apf binary for the target (debug info stripped unless --keep-debug)
//!     lib/libonnxruntime.so.*   ONNX Runtime for the target
//!     ROBOT.toml      the manifest, every file it names rewritten to {manifest_dir}/...
//!     services/...    each file the manifest names (configs, policy models, maps), at its
//!                     place in the source tree; files from outside it under external/<path>
//!   systemd/          `apf systemd` of the installed manifest: one unit per process and
//!                     apf.target, ORT_DYLIB_PATH set to the bundled library
//! ```
//!
//! The installed tree is relocatable (the manifest's paths are relative to it), the units are
//! made for the prefix given here. Everything is checked before the archive is written: the
//! binary's and the library's ELF machine against the target, the manifest and every config and
//! model it names (the way `apf up` and `inference` load them), and, in the staged tree, that
//! every path of the rewritten manifest resolves inside it. A manifest that stands the robot up
//! without an operator (`--auto-enable`) is refused unless `--allow-auto-enable`.

use crate::inputs::{Input, InputKind, Slot, manifest_inputs};
use crate::manifest::{Manifest, Origin, repo_dir};
use crate::systemd;
use anyhow::{Context, bail, ensure};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Component, Path, PathBuf};

/// `apf bundle` arguments.
#[derive(Debug, clap::Args)]
pub struct BundleArgs {
    /// The robot's deploy manifest (TOML).
    #[arg(long)]
    pub manifest: PathBuf,
    /// Rust target the robot runs (its binary and ONNX Runtime must be built for it).
    #[arg(long, default_value = "aarch64-unknown-linux-gnu")]
    pub target: String,
    /// The archive to write (.tar.gz); its name without the extension is the bundle's folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Install prefix on the robot.
    #[arg(long, default_value = "/opt/apf")]
    pub prefix: PathBuf,
    /// The apf binary to bundle (default: the release build for the target,
    /// `TARGET_DIR/TARGET/robot/apf`).
    #[arg(long)]
    pub apf: Option<PathBuf>,
    /// ONNX Runtime library for the target (default: aarch64, the one tools/scripts/cross.sh
    /// fetched into .venv-aarch64/onnxruntime/; this machine's target, the one inference uses).
    #[arg(long)]
    pub onnxruntime: Option<PathBuf>,
    /// Bundle the binary as built, with its debug info (larger; line numbers in backtraces).
    #[arg(long)]
    pub keep_debug: bool,
    /// How the units run (install.sh checks that --user exists on the robot).
    #[command(flatten)]
    pub units: systemd::UnitOptions,
    /// Bundle a manifest whose processes pass --auto-enable (a simulator setting: the robot
    /// would stand up without an operator's enable).
    #[arg(long)]
    pub allow_auto_enable: bool,
}

/// A target the bundle can be made for.
#[derive(Debug, Clone, Copy)]
struct Arch {
    /// `uname -m` on it, and the start of its Rust target triple.
    name: &'static str,
    /// ELF `e_machine`.
    elf_machine: u16,
}

const ARCHES: [Arch; 2] = [
    Arch {
        name: "aarch64",
        elf_machine: 0xB7,
    },
    Arch {
        name: "x86_64",
        elf_machine: 0x3E,
    },
];

fn arch_of(target: &str) -> anyhow::Result<Arch> {
    let arch = ARCHES
        .iter()
        .find(|a| target.starts_with(&format!("{}-", a.name)))
        .with_context(|| {
            format!(
                "--target {target}: bundles are made for aarch64-unknown-linux-gnu (the RDKX5) \
                 or x86_64-unknown-linux-gnu"
            )
        })?;
    ensure!(
        target.contains("-linux-"),
        "--target {target}: the robot runs Linux (aarch64-unknown-linux-gnu)"
    );
    Ok(*arch)
}

/// The `e_machine` of a 64-bit little-endian ELF file.
pub fn elf_machine(path: &Path) -> anyhow::Result<u16> {
    let mut head = [0u8; 20];
    let mut f =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    std::io::Read::read_exact(&mut f, &mut head)
        .with_context(|| format!("{} is too short for an ELF file", path.display()))?;
    ensure!(
        &head[..4] == b"\x7fELF" && head[4] == 2 && head[5] == 1,
        "{} is not a 64-bit little-endian ELF file",
        path.display()
    );
    Ok(u16::from_le_bytes([head[18], head[19]]))
}

fn check_machine(what: &str, path: &Path, arch: Arch) -> anyhow::Result<()> {
    let machine = elf_machine(path).with_context(|| format!("{what} {}", path.display()))?;
    if machine != arch.elf_machine {
        let found = ARCHES
            .iter()
            .find(|a| a.elf_machine == machine)
            .map_or(format!("e_machine {machine:#x}"), |a| a.name.to_string());
        bail!(
            "{what} {} is built for {found}, not {} (e_machine {machine:#x}, expected {:#x})",
            path.display(),
            arch.name,
            arch.elf_machine
        );
    }
    Ok(())
}

/// `a/./b/../c` → `a/c`; `None` when `..` climbs above the start.
fn normalize(path: &Path) -> Option<PathBuf> {
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                if !out.pop() {
                    return None;
                }
            }
            other => out.push(other),
        }
    }
    Some(out)
}

/// The relative path from folder `from` to `to` (both relative, normalised).
fn relative(from: &Path, to: &Path) -> PathBuf {
    let f: Vec<_> = from.components().collect();
    let t: Vec<_> = to.components().collect();
    let common = f.iter().zip(&t).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..f.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c);
    }
    out
}

/// Where a source file goes, relative to the prefix: its place in the source tree, or
/// `external/<its absolute path>` for a file from elsewhere.
fn place_in_prefix(canonical: &Path, repo: &Path) -> PathBuf {
    match canonical.strip_prefix(repo) {
        Ok(rel) => rel.to_path_buf(),
        Err(_) => Path::new("external").join(canonical.strip_prefix("/").unwrap_or(canonical)),
    }
}

/// The files of the prefix, by their place in it.
#[derive(Default)]
struct Placed {
    /// Place → canonical source.
    by_place: BTreeMap<PathBuf, PathBuf>,
}

impl Placed {
    /// Places a source file; the same file twice is one place.
    fn add(&mut self, source: &Path, repo: &Path) -> anyhow::Result<PathBuf> {
        let canonical = source
            .canonicalize()
            .with_context(|| format!("cannot resolve {}", source.display()))?;
        let place = place_in_prefix(&canonical, repo);
        if let Some(prev) = self.by_place.insert(place.clone(), canonical.clone()) {
            ensure!(
                prev == canonical,
                "{} and {} would both be installed as {}",
                prev.display(),
                canonical.display(),
                place.display()
            );
        }
        Ok(place)
    }
}

/// A policy config's copy, its model paths made to point at the models' places.
fn placed_policy_config(
    config: &Path,
    config_place: &Path,
    models: &[PathBuf],
    placed: &mut Placed,
    repo: &Path,
) -> anyhow::Result<(String, bool)> {
    let text = std::fs::read_to_string(config)
        .with_context(|| format!("cannot read {}", config.display()))?;
    let mut doc: toml_edit::DocumentMut = text
        .parse()
        .with_context(|| format!("{} is not TOML", config.display()))?;
    let dir = config_place.parent().unwrap_or(Path::new(""));
    let mut rewritten = false;
    let tables = doc
        .get_mut("models")
        .and_then(|m| m.as_array_of_tables_mut())
        .with_context(|| format!("{}: no [[models]]", config.display()))?;
    ensure!(
        tables.len() == models.len(),
        "{}: {} [[models]], {} resolved",
        config.display(),
        tables.len(),
        models.len()
    );
    for (i, (table, model)) in tables.iter_mut().zip(models).enumerate() {
        let model_place = placed.add(model, repo)?;
        let written = table
            .get("file")
            .and_then(|f| f.as_str())
            .with_context(|| format!("{}: models[{i}].file is not a string", config.display()))?;
        let keeps = !Path::new(written).is_absolute()
            && normalize(&dir.join(written)).as_deref() == Some(model_place.as_path());
        if !keeps {
            let rel = relative(dir, &model_place);
            table["file"] = toml_edit::value(rel.display().to_string());
            rewritten = true;
        }
    }
    Ok((if rewritten { doc.to_string() } else { text }, rewritten))
}

/// `apf bundle`.
pub fn run(args: BundleArgs) -> anyhow::Result<()> {
    let arch = arch_of(&args.target)?;
    let prefix = checked_prefix(&args.prefix)?;
    let (out_name, name) = bundle_name(&args.out)?;

    // The manifest and every file it names, as apf up would read them.
    let (m, origin) = Manifest::load(Some(&args.manifest))?;
    check_bundleable(&m, &origin, args.allow_auto_enable)?;
    // What the services would refuse at start (a robot that would stand up without an
    // operator among it), refused before anything is staged.
    crate::manifest::check_services(&m, &origin, Path::new("/run/apf/run"), &repo_dir())?;
    let inputs = manifest_inputs(&m, &origin)?;
    // The units' settings, checked before anything is staged.
    let mut target = args
        .units
        .target(prefix.join("bin/apf"), prefix.clone(), &m, Vec::new())?;

    // The binary and the runtime library, for the target.
    let apf = apf_binary(&args, arch)?;
    let (onnxruntime, ort_name) = onnxruntime_library(&args, arch)?;

    // Stage the tree beside the archive, so a failure leaves nothing half-written.
    let out_dir = match args.out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let staging = tempfile::Builder::new()
        .prefix(".apf-bundle-")
        .tempdir_in(&out_dir)
        .with_context(|| format!("cannot make a staging folder in {}", out_dir.display()))?;
    let root = staging.path().join(&name);
    let pre = root.join("prefix");

    let (manifest_file, staged_manifest) = stage_manifest(&args, &inputs, &origin, &prefix, &pre)?;
    let (staged_apf, staged_ort) =
        stage_binaries(&args, arch, &pre, &apf, &onnxruntime, &ort_name)?;
    let staged = check_self_contained(&staged_manifest, &pre)?;

    // The units, for the installed manifest.
    let installed_origin = Origin {
        name: manifest_file.display().to_string(),
        dir: prefix.clone(),
    };
    target.env.push((
        "ORT_DYLIB_PATH".to_string(),
        prefix.join("lib").join(&ort_name).display().to_string(),
    ));
    let units = systemd::write_units(&staged, &installed_origin, &target, &root.join("systemd"))?;
    for u in &units {
        set_mode(u, 0o644)?;
    }
    write_install_files(&args, &root, &name, &prefix, arch, &manifest_file, &target)?;

    // SHA256SUMS of everything else, then the archive.
    let files = write_sums(&root)?;
    let partial = out_dir.join(format!(".{out_name}.partial"));
    write_archive(staging.path(), &name, &partial)?;
    std::fs::rename(&partial, &args.out)
        .with_context(|| format!("cannot write {}", args.out.display()))?;

    let summary = Summary {
        files: files.len() + 1,
        staged_apf: &staged_apf,
        staged_ort: &staged_ort,
        prefix: &prefix,
        manifest_file: &manifest_file,
        out_name: &out_name,
        name: &name,
    };
    print_summary(&args, &summary);
    Ok(())
}

/// The normalized `--prefix`: an absolute folder other than /.
fn checked_prefix(prefix: &Path) -> anyhow::Result<PathBuf> {
    ensure!(
        prefix.is_absolute() && normalize(prefix).is_some_and(|p| p != Path::new("/")),
        "--prefix {} must be an absolute folder other than /",
        prefix.display()
    );
    Ok(normalize(prefix).unwrap_or_else(|| prefix.to_path_buf()))
}

/// The archive's file name and the bundle's folder name (the file name without .tar.gz/.tgz).
fn bundle_name(out: &Path) -> anyhow::Result<(String, String)> {
    let out_name = out
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let name = out_name
        .strip_suffix(".tar.gz")
        .or_else(|| out_name.strip_suffix(".tgz"))
        .filter(|n| !n.is_empty() && !n.starts_with('.'))
        .with_context(|| format!("--out {}: name it NAME.tar.gz", out.display()))?
        .to_string();
    Ok((out_name, name))
}

/// Refuses a manifest a robot must not run: a process passing --auto-enable (unless allowed)
/// or one running the MuJoCo simulator, which a bundle does not carry.
fn check_bundleable(m: &Manifest, origin: &Origin, allow_auto_enable: bool) -> anyhow::Result<()> {
    for (i, p) in m.processes.iter().enumerate() {
        if !allow_auto_enable && p.args.iter().any(|a| a == "--auto-enable") {
            bail!(
                "manifest {}: process[{i}] ({}) passes --auto-enable: on a robot the set must wait \
                 for an operator's `apf enable`. Remove it (or, for a simulator bundle, pass \
                 --allow-auto-enable)",
                origin.name,
                p.name
            );
        }
        if p.command == "apf:sim-mujoco" {
            bail!(
                "manifest {}: process[{i}] ({}) runs apf:sim-mujoco; a bundle carries no MuJoCo \
                 (the robot's apf is built without it)",
                origin.name,
                p.name
            );
        }
    }
    Ok(())
}

/// The apf binary to bundle (`--apf`, else the robot build for the target), checked for its
/// machine.
fn apf_binary(args: &BundleArgs, arch: Arch) -> anyhow::Result<PathBuf> {
    let apf = match &args.apf {
        Some(p) => p.clone(),
        None => {
            let target_dir = std::env::var_os("CARGO_TARGET_DIR")
                .map(PathBuf::from)
                .unwrap_or_else(|| repo_dir().join("target"));
            let p = target_dir.join(&args.target).join("robot/apf");
            ensure!(
                p.is_file(),
                "no {}: build it first with `cargo build --profile robot -p apf --no-default-features \
                 --features bridge --target {}` (tools/scripts/cross.sh sets the aarch64 build up), or pass --apf",
                p.display(),
                args.target
            );
            p
        }
    };
    check_machine("--apf", &apf, arch)?;
    Ok(apf)
}

/// The ONNX Runtime library to bundle and its file name, checked for its machine and name.
fn onnxruntime_library(args: &BundleArgs, arch: Arch) -> anyhow::Result<(PathBuf, String)> {
    let onnxruntime = match &args.onnxruntime {
        Some(p) => p.clone(),
        None if arch.name == std::env::consts::ARCH => inference::find_onnxruntime()
            .map_err(anyhow::Error::msg)
            .context("--onnxruntime not given")?,
        None => {
            let dir = repo_dir().join(format!(".venv-{}/onnxruntime", arch.name));
            inference::onnxruntime_libraries_in(&dir)
                .pop()
                .with_context(|| {
                    format!(
                        "no libonnxruntime.so* in {}: run tools/scripts/cross.sh (it fetches ONNX \
                         Runtime for {}), or pass --onnxruntime",
                        dir.display(),
                        arch.name
                    )
                })?
        }
    };
    check_machine("--onnxruntime", &onnxruntime, arch)?;
    let ort_name = onnxruntime
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .filter(|n| n.starts_with("libonnxruntime.so"))
        .with_context(|| {
            format!(
                "--onnxruntime {} is not named libonnxruntime.so*",
                onnxruntime.display()
            )
        })?;
    Ok((onnxruntime, ort_name))
}

/// Where the manifest's files go in the prefix, and what changes in the manifest and the
/// policy configs for it.
#[derive(Default)]
struct Placement {
    /// The prefix's files.
    placed: Placed,
    /// (process, slot, new argument) for each file the manifest names.
    rewrites: Vec<(usize, Slot, String)>,
    /// The text of each placed policy config, by its place.
    policy_texts: BTreeMap<PathBuf, String>,
}

/// Places the manifest's files (and the bases of its profiles and the models of its policies)
/// in the prefix.
fn place_inputs(inputs: &[Input], repo: &Path) -> anyhow::Result<Placement> {
    let mut out = Placement::default();
    for input in inputs {
        if input.kind == InputKind::Device {
            continue;
        }
        let place = out.placed.add(&input.path, repo)?;
        out.rewrites.push((
            input.process,
            input.slot,
            format!("{}{{manifest_dir}}/{}", input.flag_prefix, place.display()),
        ));
        if let InputKind::Profile { bases } = &input.kind {
            // At their source-tree places, so the relative `base` paths hold.
            for b in bases {
                out.placed.add(b, repo)?;
            }
        }
        if let InputKind::PolicyConfig { models } = &input.kind {
            let (text, rewritten) =
                placed_policy_config(&input.path, &place, models, &mut out.placed, repo)?;
            if rewritten {
                eprintln!(
                    "apf bundle: {}: model paths rewritten to their installed places (its policy \
                     id changes with its text)",
                    input.path.display()
                );
            }
            out.policy_texts.insert(place, text);
        }
    }
    Ok(out)
}

/// Copies the placed files into the staged prefix (policy configs as rewritten), keeping
/// whether each is executable.
fn copy_placed(placement: &Placement, pre: &Path) -> anyhow::Result<()> {
    for (place, source) in &placement.placed.by_place {
        let dest = pre.join(place);
        std::fs::create_dir_all(dest.parent().unwrap_or(pre))?;
        match placement.policy_texts.get(place) {
            Some(text) => std::fs::write(&dest, text)?,
            None => {
                std::fs::copy(source, &dest)
                    .with_context(|| format!("cannot copy {} into the bundle", source.display()))?;
            }
        }
        let executable =
            std::os::unix::fs::PermissionsExt::mode(&std::fs::metadata(source)?.permissions())
                & 0o111
                != 0;
        set_mode(&dest, if executable { 0o755 } else { 0o644 })?;
    }
    Ok(())
}

/// Stages the manifest's files and the rewritten manifest in the prefix; returns the
/// manifest's file name and its staged path.
fn stage_manifest(
    args: &BundleArgs,
    inputs: &[Input],
    origin: &Origin,
    prefix: &Path,
    pre: &Path,
) -> anyhow::Result<(PathBuf, PathBuf)> {
    let placement = place_inputs(inputs, &repo_dir())?;
    let manifest_file = args
        .manifest
        .file_name()
        .map(PathBuf::from)
        .context("--manifest has no file name")?;
    ensure!(
        !placement.placed.by_place.contains_key(&manifest_file),
        "the manifest's name {} is also a file it names",
        manifest_file.display()
    );
    copy_placed(&placement, pre)?;
    let manifest_text = rewritten_manifest(
        &args.manifest,
        &placement.rewrites,
        origin,
        &args.target,
        prefix,
    )?;
    let staged_manifest = pre.join(&manifest_file);
    std::fs::write(&staged_manifest, &manifest_text)?;
    set_mode(&staged_manifest, 0o644)?;
    Ok((manifest_file, staged_manifest))
}

/// Stages bin/apf (stripped unless --keep-debug) and lib/ORT_NAME in the prefix; returns
/// their staged paths.
fn stage_binaries(
    args: &BundleArgs,
    arch: Arch,
    pre: &Path,
    apf: &Path,
    onnxruntime: &Path,
    ort_name: &str,
) -> anyhow::Result<(PathBuf, PathBuf)> {
    std::fs::create_dir_all(pre.join("bin"))?;
    std::fs::create_dir_all(pre.join("lib"))?;
    let staged_apf = pre.join("bin/apf");
    if args.keep_debug {
        std::fs::copy(apf, &staged_apf)?;
    } else {
        strip_debug(apf, &staged_apf, arch)?;
    }
    set_mode(&staged_apf, 0o755)?;
    let staged_ort = pre.join("lib").join(ort_name);
    std::fs::copy(onnxruntime, &staged_ort)?;
    set_mode(&staged_ort, 0o644)?;
    Ok((staged_apf, staged_ort))
}

/// Loads the staged manifest and checks that it stands on its own: every file it names
/// resolves inside the staged prefix.
fn check_self_contained(staged_manifest: &Path, pre: &Path) -> anyhow::Result<Manifest> {
    let (staged, staged_origin) =
        Manifest::load(Some(staged_manifest)).context("the bundle's own manifest does not load")?;
    let staged_pre = pre.canonicalize()?;
    for input in manifest_inputs(&staged, &staged_origin)
        .context("the bundle's own manifest names a file it lacks")?
    {
        let mut files = vec![input.path.clone()];
        match &input.kind {
            InputKind::Device => continue,
            InputKind::PolicyConfig { models } => files.extend(models.iter().cloned()),
            InputKind::Profile { bases } => files.extend(bases.iter().cloned()),
            InputKind::File => {}
        }
        for f in files {
            ensure!(
                f.canonicalize()?.starts_with(&staged_pre),
                "the bundle's manifest names {} ({}), outside the bundle",
                f.display(),
                input.place(&staged)
            );
        }
    }
    Ok(staged)
}

/// Writes install.sh and bundle.toml at the bundle's root.
fn write_install_files(
    args: &BundleArgs,
    root: &Path,
    name: &str,
    prefix: &Path,
    arch: Arch,
    manifest_file: &Path,
    target: &systemd::Target,
) -> anyhow::Result<()> {
    let install = root.join("install.sh");
    std::fs::write(
        &install,
        install_script(name, prefix, arch, manifest_file, target),
    )?;
    set_mode(&install, 0o755)?;
    let info = root.join("bundle.toml");
    std::fs::write(
        &info,
        format!(
            "# What this bundle is; install.sh puts prefix/ into `prefix` and systemd/ into \
             /etc/systemd/system.\nformat = 1\nname = {name:?}\ntarget = {:?}\nprefix = {:?}\n\
             manifest = {:?}\nsource_manifest = {:?}\nmade_by = \"apf {}\"\n",
            args.target,
            prefix.display().to_string(),
            prefix.join(manifest_file).display().to_string(),
            args.manifest.display().to_string(),
            env!("CARGO_PKG_VERSION"),
        ),
    )?;
    set_mode(&info, 0o644)
}

/// Writes SHA256SUMS of every file under the root; returns the files it lists.
fn write_sums(root: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let files = walk(root)?;
    let mut sums = String::new();
    for f in &files {
        let rel = f.strip_prefix(root)?;
        sums.push_str(&format!("{}  {}\n", sha256_hex(f)?, rel.display()));
    }
    std::fs::write(root.join("SHA256SUMS"), sums)?;
    set_mode(&root.join("SHA256SUMS"), 0o644)?;
    Ok(files)
}

/// What the finished bundle holds, for the closing lines.
struct Summary<'a> {
    /// Files in the bundle, SHA256SUMS included.
    files: usize,
    /// The staged apf binary.
    staged_apf: &'a Path,
    /// The staged ONNX Runtime library.
    staged_ort: &'a Path,
    /// The install prefix.
    prefix: &'a Path,
    /// The manifest's file name in the prefix.
    manifest_file: &'a Path,
    /// The archive's file name.
    out_name: &'a str,
    /// The bundle's folder name.
    name: &'a str,
}

/// Prints the archive's path on stdout and, on stderr, what it holds and how to install it.
fn print_summary(args: &BundleArgs, s: &Summary<'_>) {
    let size = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
    println!("{}", args.out.display());
    eprintln!(
        "apf bundle: {} for {} ({} files, {:.1} MB; apf {:.1} MB, ONNX Runtime {:.1} MB), \
         prefix {}, manifest {}",
        args.out.display(),
        args.target,
        s.files,
        size(&args.out) as f64 / 1e6,
        size(s.staged_apf) as f64 / 1e6,
        size(s.staged_ort) as f64 / 1e6,
        s.prefix.display(),
        s.prefix.join(s.manifest_file).display()
    );
    eprintln!(
        "apf bundle: on the robot: tar xzf {} && sudo {}/install.sh, then \
         {}/bin/apf doctor --manifest {}",
        s.out_name,
        s.name,
        s.prefix.display(),
        s.prefix.join(s.manifest_file).display()
    );
}

fn set_mode(path: &Path, mode: u32) -> anyhow::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("cannot set the mode of {}", path.display()))
}

/// The manifest's text with the rewritten paths, comments kept, and a header that says so.
fn rewritten_manifest(
    path: &Path,
    rewrites: &[(usize, Slot, String)],
    origin: &Origin,
    target: &str,
    prefix: &Path,
) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read manifest {}", path.display()))?;
    let mut doc: toml_edit::DocumentMut = text
        .parse()
        .with_context(|| format!("manifest {} is not TOML", origin.name))?;
    let processes = doc
        .get_mut("process")
        .and_then(|p| p.as_array_of_tables_mut())
        .with_context(|| format!("manifest {}: no [[process]]", origin.name))?;
    for (i, slot, value) in rewrites {
        let table = processes
            .get_mut(*i)
            .with_context(|| format!("manifest {}: no process[{i}]", origin.name))?;
        match slot {
            Slot::Command => table["command"] = toml_edit::value(value.as_str()),
            Slot::Arg(j) => {
                let args = table
                    .get_mut("args")
                    .and_then(|a| a.as_array_mut())
                    .with_context(|| format!("manifest {}: process[{i}].args", origin.name))?;
                args.replace(*j, value.as_str());
            }
        }
    }
    // What else names the source tree now names the installed one.
    for table in processes.iter_mut() {
        if let Some(ready) = table.get("ready_file").and_then(|r| r.as_str())
            && ready.contains("{repo}")
        {
            let moved = ready.replace("{repo}", "{manifest_dir}");
            table["ready_file"] = toml_edit::value(moved);
        }
    }
    let out = doc.to_string();
    Ok(format!(
        "# Bundled by `apf bundle` (apf {}) for {target}, to be installed in {}, from\n\
         # {}. Every file this set reads is beside this manifest ({{manifest_dir}}).\n{out}",
        env!("CARGO_PKG_VERSION"),
        prefix.display(),
        origin.name,
    ))
}

/// Copies an executable without its debug info (`objcopy --strip-debug`; the symbols stay, so
/// a backtrace still names functions).
fn strip_debug(from: &Path, to: &Path, arch: Arch) -> anyhow::Result<()> {
    let tool = if arch.name == std::env::consts::ARCH {
        "objcopy".to_string()
    } else {
        format!("{}-linux-gnu-objcopy", arch.name)
    };
    let status = std::process::Command::new(&tool)
        .arg("--strip-debug")
        .arg(from)
        .arg(to)
        .status()
        .with_context(|| {
            format!(
                "cannot run {tool} to strip the debug info (binutils; tools/scripts/cross.sh \
                 installs the aarch64 one), or pass --keep-debug"
            )
        })?;
    ensure!(
        status.success(),
        "{tool} --strip-debug {} failed ({status})",
        from.display()
    );
    Ok(())
}

/// Every file under `dir`, sorted.
fn walk(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("cannot list {}", d.display()))? {
            let e = e?;
            if e.file_type()?.is_dir() {
                stack.push(e.path());
            } else {
                out.push(e.path());
            }
        }
    }
    out.sort();
    Ok(out)
}

fn sha256_hex(path: &Path) -> anyhow::Result<String> {
    let mut f =
        std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Writes `base/name` as a gzipped tar: folders then files in name order, owned by root, with
/// their modes, dated `SOURCE_DATE_EPOCH` if set (reproducible), else now.
fn write_archive(base: &Path, name: &str, out: &Path) -> anyhow::Result<()> {
    let mtime = std::env::var("SOURCE_DATE_EPOCH")
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs())
        });
    let file =
        std::fs::File::create(out).with_context(|| format!("cannot create {}", out.display()))?;
    let gz = flate2::write::GzEncoder::new(
        std::io::BufWriter::new(file),
        flate2::Compression::default(),
    );
    let mut tar = tar::Builder::new(gz);
    let root = base.join(name);
    let files = walk(&root)?;
    let mut dirs: Vec<PathBuf> = files
        .iter()
        .flat_map(|f| {
            f.ancestors()
                .skip(1)
                .take_while(|a| a.starts_with(&root))
                .map(Path::to_path_buf)
                .collect::<Vec<_>>()
        })
        .collect();
    dirs.sort();
    dirs.dedup();
    let header = |size: u64, mode: u32, kind: tar::EntryType| {
        let mut h = tar::Header::new_gnu();
        h.set_size(size);
        h.set_mode(mode);
        h.set_mtime(mtime);
        h.set_uid(0);
        h.set_gid(0);
        h.set_entry_type(kind);
        h
    };
    for d in &dirs {
        let mut h = header(0, 0o755, tar::EntryType::Directory);
        tar.append_data(&mut h, d.strip_prefix(base)?, std::io::empty())?;
    }
    for f in &files {
        use std::os::unix::fs::PermissionsExt;
        let meta = std::fs::metadata(f)?;
        let mut h = header(
            meta.len(),
            meta.permissions().mode() & 0o777,
            tar::EntryType::Regular,
        );
        let reader = std::fs::File::open(f)?;
        tar.append_data(&mut h, f.strip_prefix(base)?, reader)
            .with_context(|| format!("cannot add {} to the archive", f.display()))?;
    }
    let gz = tar.into_inner()?;
    let mut w = gz.finish()?;
    w.flush()?;
    w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
    Ok(())
}

/// install.sh, with the prefix, the target and the units' user baked in.
fn install_script(
    name: &str,
    prefix: &Path,
    arch: Arch,
    manifest: &Path,
    target: &systemd::Target,
) -> String {
    include_str!("bundle_install.sh")
        .replace("@NAME@", name)
        .replace("@MANIFEST@", &manifest.display().to_string())
        .replace("@GROUPS@", &target.device_groups.join(","))
        .replace("@PREFIX@", &prefix.display().to_string())
        .replace("@ARCH@", arch.name)
        .replace("@USER@", target.user.as_deref().unwrap_or(""))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_normalise_and_relate() {
        assert_eq!(
            normalize(Path::new("a/./b/../c")),
            Some(PathBuf::from("a/c"))
        );
        assert_eq!(normalize(Path::new("a/../..")), None);
        assert_eq!(
            relative(
                Path::new("services/inference/policies"),
                Path::new("services/inference/fixtures/m.onnx")
            ),
            PathBuf::from("../fixtures/m.onnx")
        );
        assert_eq!(
            relative(Path::new(""), Path::new("a/b")),
            PathBuf::from("a/b")
        );
        assert_eq!(
            place_in_prefix(Path::new("/home/u/p.toml"), Path::new("/work/main")),
            PathBuf::from("external/home/u/p.toml")
        );
        assert_eq!(
            place_in_prefix(
                Path::new("/work/main/services/x.toml"),
                Path::new("/work/main")
            ),
            PathBuf::from("services/x.toml")
        );
    }

    #[test]
    fn targets_are_aarch64_or_x86_64_linux() {
        assert_eq!(
            arch_of("aarch64-unknown-linux-gnu").unwrap().elf_machine,
            0xB7
        );
        assert_eq!(
            arch_of("x86_64-unknown-linux-gnu").unwrap().elf_machine,
            0x3E
        );
        assert!(arch_of("thumbv7em-none-eabihf").is_err());
        assert!(arch_of("aarch64-apple-darwin").is_err());
    }

    #[test]
    fn elf_machines_are_read_and_non_elf_files_refused() {
        let exe = std::env::current_exe().unwrap();
        let host = arch_of(&format!("{}-unknown-linux-gnu", std::env::consts::ARCH)).unwrap();
        assert_eq!(elf_machine(&exe).unwrap(), host.elf_machine);
        let dir = tempfile::tempdir().unwrap();
        let txt = dir.path().join("x");
        std::fs::write(&txt, "#!/bin/sh\necho not an ELF file at all\n").unwrap();
        assert!(format!("{:#}", elf_machine(&txt).unwrap_err()).contains("not a 64-bit"));
        let other = ARCHES.iter().find(|a| a.name != host.name).unwrap();
        let e = format!("{:#}", check_machine("--apf", &exe, *other).unwrap_err());
        assert!(e.contains(&format!("built for {}", host.name)), "{e}");
    }
}
