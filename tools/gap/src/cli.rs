//! The `apf gap` subcommands: `diagnose`, `simulate`, `selftest`, `excite`.
//!
//! `apf` mounts [`GapCommand`] as its `gap` subcommand and calls [`run`]; the `apf-gap`
//! binary of this crate runs the same commands on its own.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, bail};

use crate::data::{
    DEFAULT_MAX_FILE_BYTES, DEFAULT_MAX_ROWS, JointColumns, Recording, read_text_capped,
};
use crate::diagnose::{DiagnoseOptions, diagnose};
use crate::effects::Effect;
use crate::excite::{ExciteConfig, JointRange, excitation, to_csv};
use crate::plant::{Input, ParamKey, Plant};
use crate::report::Report;
use crate::selftest::{Integrator, SelftestConfig, describe, make_case_with, score};

/// `apf gap …`
#[derive(Debug, clap::Subcommand)]
pub enum GapCommand {
    /// Say where the sim-to-real gap lies, which effect causes it, and how far it shrinks.
    Diagnose(DiagnoseArgs),
    /// Write a report's simulated trajectories (nominal, aligned, corrected) per joint, block by
    /// block as the held-out score is computed, or as one free run per recording.
    Simulate(SimulateArgs),
    /// Write a report's identified joint parameters into a MuJoCo model (armature, damping,
    /// friction loss, motor gear and force range) and into the simulators' config (every
    /// actuator key per joint, delay and encoder offset included).
    Export(ExportArgs),
    /// Diagnose generated data with a hidden effect, blind, and score the answer.
    Selftest(SelftestArgs),
    /// Write an excitation trajectory (sine segments 1–3 Hz, chirp, steps) for the joints.
    Excite(ExciteArgs),
}

/// The caps on what `diagnose` and `simulate` read: a file beyond them is refused, naming the
/// cap and its flag, not read without end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct InputCaps {
    /// Refuse a file (recording, plant, report) larger than this many bytes.
    #[arg(long, default_value_t = DEFAULT_MAX_FILE_BYTES)]
    pub max_file_bytes: u64,
    /// Refuse a recording of more data rows than this.
    #[arg(long, default_value_t = DEFAULT_MAX_ROWS)]
    pub max_rows: usize,
}

impl Default for InputCaps {
    fn default() -> Self {
        InputCaps {
            max_file_bytes: DEFAULT_MAX_FILE_BYTES,
            max_rows: DEFAULT_MAX_ROWS,
        }
    }
}

/// `apf gap diagnose`
#[derive(Debug, clap::Args)]
pub struct DiagnoseArgs {
    /// Plant model (`PLANT.toml`). Given once, it is every recording's; given once per
    /// recording (the `--data` files, then the `--heldout` ones), the first is the model and
    /// each gives its recording's PD (`rate_hz`, per joint `kp`, `kd`).
    #[arg(long, required = true, num_args = 1..)]
    pub plant: Vec<PathBuf>,
    /// Fit recordings: CSV from `apf log export`, or the logger's MCAP files (joints read from
    /// `joint_state` and `joint_command`). Each is its own recording.
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Held-out recordings; without them, interleaved blocks of each fit recording are held
    /// out.
    #[arg(long, num_args = 1..)]
    pub heldout: Vec<PathBuf>,
    /// Where to write the JSON report.
    #[arg(long)]
    pub json: PathBuf,
    /// Where to write the HTML report with plots.
    #[arg(long)]
    pub html: Option<PathBuf>,
    /// Worker threads (default: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// `--max-file-bytes`, `--max-rows`.
    #[command(flatten)]
    pub caps: InputCaps,
}

/// `apf gap simulate`
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Plant model(s) the report was made with, as `diagnose` took them.
    #[arg(long, required = true, num_args = 1..)]
    pub plant: Vec<PathBuf>,
    /// The diagnosis's JSON report (`OUT.json`): the models and the blocks.
    #[arg(long)]
    pub report: PathBuf,
    /// Recordings to simulate (the diagnosis's `--data` to reproduce its figures).
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// The diagnosis's `--heldout` recordings, when it had them.
    #[arg(long, num_args = 1..)]
    pub heldout: Vec<PathBuf>,
    /// Where to write the trajectories (CSV: `recording` (0.. over `--data`, then
    /// `--heldout`), `t`, `block`, `heldout`, `validation`, then per joint `<joint>.q`, `.q_des`,
    /// `.nominal`, `.aligned`, `.corrected`, and with `--mjcf` `.mujoco`).
    #[arg(long)]
    pub out: PathBuf,
    /// One simulation per recording from its first sample instead of block by block.
    #[arg(long)]
    pub free_run: bool,
    /// `--max-file-bytes`, `--max-rows`.
    #[command(flatten)]
    pub caps: InputCaps,
    /// Also replay the recordings in this MuJoCo model (fixed base, joints by the robot's
    /// names; e.g. `apf gap export`'s output): a `<joint>.mujoco` column, and its held-out
    /// RMS beside the report's corrected one.
    #[cfg(feature = "mujoco")]
    #[arg(long)]
    pub mjcf: Option<PathBuf>,
    /// The simulator config that drives the MuJoCo replay (actuators, delays, encoder
    /// offsets: `apf gap export --sim-out`); default the shipped tools/sim/sim.toml.
    #[cfg(feature = "mujoco")]
    #[arg(long, requires = "mjcf")]
    pub sim_config: Option<PathBuf>,
}

/// `apf gap export`
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The diagnosis's JSON report (`OUT.json`): its nominal and corrected models.
    #[arg(long)]
    pub report: PathBuf,
    /// The MuJoCo model (MJCF) the nominal describes; with `--out`.
    #[arg(long, requires = "out")]
    pub mjcf: Option<PathBuf>,
    /// Where to write the model with the corrected joints.
    #[arg(long, requires = "mjcf")]
    pub out: Option<PathBuf>,
    /// The simulator config the nominal describes (default: the shipped
    /// tools/sim/sim.toml).
    #[arg(long)]
    pub sim_config: Option<PathBuf>,
    /// Where to write the simulator config with a `[joints.<name>]` table per corrected joint
    /// (for `apf-sim --config` and `apf-sim-mujoco --config`).
    #[arg(long)]
    pub sim_out: Option<PathBuf>,
}

/// `apf gap selftest`
#[derive(Debug, clap::Args)]
pub struct SelftestArgs {
    /// Effects to hide: `all` (every effect and the no-effect cases), `none` (nothing hidden,
    /// the tool's own integrator), `clean-euler4k` / `clean-euler1k` (nothing hidden, data from
    /// an independent semi-implicit Euler integrator at 4 / 1 kHz), or effect names.
    #[arg(long, default_value = "all", value_delimiter = ',')]
    pub effect: Vec<String>,
    /// Random cases per effect.
    #[arg(long, default_value_t = 3)]
    pub cases: u64,
    /// First seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Fit recording length, s.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Joints (first n of the robot's six).
    #[arg(long, default_value_t = 6)]
    pub joints: usize,
    /// Write every case's plant, data and answer into this folder.
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// Write the scores as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `apf gap excite`
#[derive(Debug, clap::Args)]
pub struct ExciteArgs {
    /// Plant model: joints, velocity limits and `q_min`/`q_max` (and optional `q_home`).
    #[arg(long)]
    pub plant: PathBuf,
    /// Where to write the trajectory CSV (`t`, `<joint>.q_des`).
    #[arg(long)]
    pub out: PathBuf,
    /// Joints to move (default: all in the plant); the others hold home.
    #[arg(long, value_delimiter = ',')]
    pub joints: Vec<String>,
    /// Largest excursion from home, rad.
    #[arg(long, default_value_t = 0.25)]
    pub amplitude: f64,
    /// Sample rate, Hz.
    #[arg(long, default_value_t = 200.0)]
    pub rate_hz: f64,
    /// Total duration, s (the segments are scaled to fit).
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
}

/// A progress bar on stderr, drawn only on a terminal and at most ten times a second.
#[derive(Debug)]
pub struct Bar {
    enabled: bool,
    last: Mutex<Option<Instant>>,
}

impl Bar {
    /// A bar that draws when stderr is a terminal.
    pub fn new() -> Self {
        Bar {
            enabled: std::io::stderr().is_terminal(),
            last: Mutex::new(None),
        }
    }

    /// Draw `fraction` with a note.
    pub fn update(&self, fraction: f64, note: &str) {
        if !self.enabled {
            return;
        }
        let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        if last.is_some_and(|l| now.duration_since(l).as_millis() < 100) && fraction < 1.0 {
            return;
        }
        *last = Some(now);
        let width = 30;
        let filled = ((fraction.clamp(0.0, 1.0)) * width as f64).round() as usize;
        let note: String = note.chars().take(40).collect();
        eprint!(
            "\r[{}{}] {:3.0}% {note:<40}",
            "#".repeat(filled),
            ".".repeat(width - filled),
            100.0 * fraction
        );
        let _ = std::io::stderr().flush();
    }

    /// Clear the line.
    pub fn finish(&self) {
        if self.enabled {
            eprint!("\r{:80}\r", "");
        }
    }
}

impl Default for Bar {
    fn default() -> Self {
        Self::new()
    }
}

/// A text file, refused beyond `max_bytes` (see [`read_text_capped`]).
fn read_capped(path: &Path, max_bytes: u64) -> anyhow::Result<String> {
    read_text_capped(path, max_bytes, "--max-file-bytes")
}

/// A text file of a command without `--max-file-bytes`: refused beyond the default cap.
fn read(path: &Path) -> anyhow::Result<String> {
    read_capped(path, DEFAULT_MAX_FILE_BYTES)
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn load_plant(path: &Path, max_bytes: u64) -> anyhow::Result<Plant> {
    let plant = Plant::from_toml_str(&read_capped(path, max_bytes)?)
        .with_context(|| format!("plant file {}", path.display()))?;
    for k in &plant.ignored_keys {
        tracing::warn!(file = %path.display(), key = %k, "key is not part of the plant model; ignored");
    }
    Ok(plant)
}

/// A recording file: the logger's MCAP (by its magic bytes), exported as `apf log export`
/// does, or a CSV.
/// The joints are those with a desired angle, or under a torque-input plant those with a
/// commanded torque (`by`).
fn load_recording(path: &Path, caps: InputCaps, by: JointColumns) -> anyhow::Result<Recording> {
    const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let mut head = [0u8; 8];
    let is_mcap = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok_and(|_| head == MCAP_MAGIC);
    if is_mcap {
        // The logger's reader reads the file itself: its length is checked first.
        let len = std::fs::metadata(path)
            .with_context(|| format!("reading {}", path.display()))?
            .len();
        if len > caps.max_file_bytes {
            bail!(
                "{}: {len} bytes, larger than the {}-byte cap (--max-file-bytes raises it)",
                path.display(),
                caps.max_file_bytes
            );
        }
        let (text, summary) = logger::export_csv(path, &[])
            .with_context(|| format!("reading the joints of {}", path.display()))?;
        if summary.truncated {
            tracing::warn!(file = %path.display(), rows = summary.rows,
                "the MCAP file ends in a truncated tail: read up to it");
        }
        return Recording::parse_csv_with(&text, caps.max_rows, by)
            .with_context(|| format!("{} (as apf log export writes it)", path.display()));
    }
    Recording::parse_csv_with(&read_capped(path, caps.max_file_bytes)?, caps.max_rows, by)
        .with_context(|| format!("CSV {}", path.display()))
}

/// The recordings and plants of a `diagnose` or `simulate` command: the main plant, every
/// recording, and each recording's own plant when one was given per recording.
struct Loaded {
    plant: Plant,
    pds: Vec<Plant>,
    fit: Vec<Recording>,
    heldout: Vec<Recording>,
}

impl Loaded {
    fn load(
        plants: &[PathBuf],
        data: &[PathBuf],
        heldout: &[PathBuf],
        caps: InputCaps,
    ) -> anyhow::Result<Loaded> {
        let files = data.len() + heldout.len();
        if plants.len() != 1 && plants.len() != files {
            bail!(
                "--plant: give one plant file, or one per recording ({files}: the --data files \
                 then the --heldout ones), not {}",
                plants.len()
            );
        }
        let plant = load_plant(&plants[0], caps.max_file_bytes)?;
        let pds = if plants.len() > 1 {
            plants
                .iter()
                .map(|p| load_plant(p, caps.max_file_bytes))
                .collect::<anyhow::Result<_>>()?
        } else {
            Vec::new()
        };
        let by = match plant.input {
            Input::Position => JointColumns::Desired,
            Input::Torque => JointColumns::Torque,
        };
        let mut loaded = Loaded {
            plant,
            pds,
            fit: data
                .iter()
                .map(|p| load_recording(p, caps, by))
                .collect::<anyhow::Result<_>>()?,
            heldout: heldout
                .iter()
                .map(|p| load_recording(p, caps, by))
                .collect::<anyhow::Result<_>>()?,
        };
        // Every simulation steps over its recording's whole span at its plant's rate: a span
        // its rows cannot justify (a jump of the time column) is refused here.
        let recordings = loaded.fit.iter().chain(loaded.heldout.iter());
        for (i, (r, path)) in recordings.zip(data.iter().chain(heldout)).enumerate() {
            let rate_hz = loaded
                .pds
                .get(i)
                .map_or(loaded.plant.rate_hz, |p| p.rate_hz);
            r.check_ticks(rate_hz, crate::plant::MAX_TICKS_PER_ROW)
                .with_context(|| format!("recording {}", path.display()))?;
        }
        // A logger file carries every joint of the robot; the plant names the ones to study.
        let mut skipped: Vec<String> = Vec::new();
        let plant = &loaded.plant;
        for r in loaded.fit.iter_mut().chain(loaded.heldout.iter_mut()) {
            r.joints.retain(|j| {
                let keep = plant.joint(&j.name).is_some();
                if !keep && !skipped.contains(&j.name) {
                    skipped.push(j.name.clone());
                }
                keep
            });
        }
        for name in skipped {
            tracing::warn!(joint = %name, plant = %plants[0].display(),
                "joint in the data has no [joints.{name}] table in the plant file; skipped");
        }
        if loaded.fit[0].joints.is_empty() {
            bail!(
                "{}: no joint of the first --data file has a table in the plant file {}",
                data[0].display(),
                plants[0].display()
            );
        }
        Ok(loaded)
    }

    fn recordings(&self) -> crate::diagnose::Recordings<'_> {
        let pd = |i: usize| self.pds.get(i);
        let n = self.fit.len();
        crate::diagnose::Recordings {
            fit: self
                .fit
                .iter()
                .enumerate()
                .map(|(i, data)| crate::diagnose::RecordingInput { data, pd: pd(i) })
                .collect(),
            heldout: self
                .heldout
                .iter()
                .enumerate()
                .map(|(i, data)| crate::diagnose::RecordingInput {
                    data,
                    pd: pd(n + i),
                })
                .collect(),
        }
    }
}

/// Run one `apf gap` command. `Ok(false)`: it ran but found a failure (a selftest case).
pub fn run(cmd: GapCommand) -> anyhow::Result<bool> {
    match cmd {
        GapCommand::Diagnose(a) => run_diagnose(a).map(|_| true),
        GapCommand::Simulate(a) => run_simulate(a).map(|_| true),
        GapCommand::Export(a) => run_export(a).map(|_| true),
        GapCommand::Selftest(a) => run_selftest(a),
        GapCommand::Excite(a) => run_excite(a).map(|_| true),
    }
}

fn run_diagnose(a: DiagnoseArgs) -> anyhow::Result<()> {
    let loaded = Loaded::load(&a.plant, &a.data, &a.heldout, a.caps)?;
    let plant = &loaded.plant;
    let fit = &loaded.fit[0];
    for j in &plant.joints {
        if fit.joint(&j.name).is_none() {
            tracing::warn!(joint = %j.name, "plant joint has no columns in the data; skipped");
        }
    }
    let opts = DiagnoseOptions {
        threads: a.threads,
        ..DiagnoseOptions::default()
    };
    let bar = Bar::new();
    let start = Instant::now();
    let recordings = loaded.recordings();
    let d =
        crate::diagnose::diagnose_recordings(plant, &recordings, &opts, &|f, w| bar.update(f, w))
            .with_context(|| format!("diagnosing {}", names(&a.data)))?;
    bar.finish();
    let report = Report::from_diagnosis(&d);
    write(&a.json, &report.to_json())?;
    if let Some(h) = &a.html {
        write(h, &crate::html::render(&d, &recordings.data()))?;
    }
    eprintln!("{}", d.heldout.describe());
    eprintln!("{}", crate::diagnose::roles_text(&d.blocks));
    eprintln!("{}", d.summary());
    for e in &d.effects {
        eprintln!(
            "  {:<12} {:<40} {} = {:.5}  held-out rms {:.5} -> {:.5} rad",
            e.effect.name(),
            e.joints.join(","),
            e.effect.key().as_str(),
            e.value,
            e.heldout_rms.before,
            e.heldout_rms.after
        );
    }
    eprintln!(
        "held-out rms: nominal {:.5} rad, corrected {:.5} rad ({:.1} s)",
        d.heldout_rms.before,
        d.heldout_rms.after,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// File names for a message: `a.csv, b.csv`.
fn names(paths: &[PathBuf]) -> String {
    paths
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

fn run_export(a: ExportArgs) -> anyhow::Result<()> {
    if a.mjcf.is_none() && a.sim_out.is_none() {
        anyhow::bail!(
            "nothing to write: give --mjcf MODEL.xml --out ALIGNED.xml, --sim-out FILE, or both"
        );
    }
    let report: serde_json::Value = serde_json::from_str(&read(&a.report)?)
        .with_context(|| format!("report {}: not JSON", a.report.display()))?;
    let models = crate::report::models_from_json(&report)
        .with_context(|| format!("report {}", a.report.display()))?;
    let report_name = a.report.display().to_string();
    for (joint, list) in crate::export::changes(&models) {
        if list.is_empty() {
            eprintln!("{joint}: nothing changed from the nominal");
        }
    }
    if let (Some(mjcf), Some(out)) = (&a.mjcf, &a.out) {
        let e = crate::export::export_mjcf(
            &read(mjcf)?,
            &mjcf.display().to_string(),
            &models,
            &report_name,
        )?;
        write(out, &e.xml)?;
        eprintln!("wrote {} (from {}):", out.display(), mjcf.display());
        for w in &e.written {
            eprintln!("  {w}");
        }
        for w in &e.not_in_mjcf {
            eprintln!("  not in MJCF (in the comment block and the sim config): {w}");
        }
    }
    if let Some(sim_out) = &a.sim_out {
        let (text, name) = match &a.sim_config {
            Some(p) => (read(p)?, p.display().to_string()),
            None => (
                sim::config::SHIPPED_TOML.to_string(),
                sim::config::SHIPPED_PATH.to_string(),
            ),
        };
        let e = crate::export::export_sim_config(&text, &name, &models, &report_name)?;
        write(sim_out, &e.toml)?;
        eprintln!("wrote {} (over {name}):", sim_out.display());
        for w in &e.written {
            eprintln!("  {w}");
        }
        for w in &e.not_applied {
            eprintln!("  not applied: {w}");
        }
    }
    Ok(())
}

fn run_simulate(a: SimulateArgs) -> anyhow::Result<()> {
    let loaded = Loaded::load(&a.plant, &a.data, &a.heldout, a.caps)?;
    let report: serde_json::Value =
        serde_json::from_str(&read_capped(&a.report, a.caps.max_file_bytes)?)
            .with_context(|| format!("report {}: not JSON", a.report.display()))?;
    let models = crate::report::models_from_json(&report)
        .with_context(|| format!("report {}", a.report.display()))?;
    let h = &report["heldout"];
    warn_heldout_differs(&a.report, h, !loaded.heldout.is_empty());
    let opts = report_options(&a.report, h)?;
    let recordings = loaded.recordings();
    let sim =
        crate::diagnose::simulate_models(&loaded.plant, &recordings, &opts, &models, a.free_run)
            .with_context(|| format!("simulating {}", names(&a.data)))?;
    #[cfg(feature = "mujoco")]
    let mujoco = mujoco_replay(&a, &loaded, &recordings, &models, &sim)?;
    #[cfg(feature = "mujoco")]
    let extra = mujoco.as_ref().map(|m| m.q.as_slice());
    #[cfg(not(feature = "mujoco"))]
    let extra = None;
    write(
        &a.out,
        &simulated_csv(&sim, &models, &recordings.data(), extra),
    )?;
    let mode = if a.free_run { "free-run" } else { "block-wise" };
    eprintln!(
        "wrote {} ({mode}; {} joints)",
        a.out.display(),
        models.len()
    );
    print_against_report(&report, &models, &sim.heldout_rms, a.free_run);
    #[cfg(feature = "mujoco")]
    if let (Some(m), Some(mjcf)) = (&mujoco, &a.mjcf) {
        let suffix = if a.free_run { "_free_run" } else { "" };
        eprintln!("in MuJoCo ({}), {mode}:", mjcf.display());
        eprintln!(
            "{:<20} {:>14} {:>18} {:>8}",
            "joint", "held-out rms", "report corrected", "ratio"
        );
        for ((name, _), rms) in models.iter().zip(&m.heldout_rms) {
            let reported = report["joints"][name][format!("rms_corrected{suffix}")].as_f64();
            eprintln!(
                "{name:<20} {rms:>14.6} {:>18} {:>8}",
                reported.map_or("-".into(), |r| format!("{r:.6}")),
                reported.map_or("-".into(), |r| format!("{:.3}", rms / r))
            );
        }
    }
    Ok(())
}

/// Warns when the held-out data given is not the kind the report held out (`h`: its
/// `heldout` object): its figures will not be reproduced.
fn warn_heldout_differs(report: &Path, h: &serde_json::Value, heldout_given: bool) {
    match (h["source"].as_str().unwrap_or(""), heldout_given) {
        ("file", false) => tracing::warn!(
            report = %report.display(),
            "the report's held-out data was a separate file: pass it with --heldout to \
             reproduce the report's held-out figures"
        ),
        ("split", true) => tracing::warn!(
            report = %report.display(),
            "the report held out blocks of its fit file, not a separate file: its held-out \
             figures will not be reproduced with --heldout"
        ),
        _ => {}
    }
}

/// The diagnosis options the report's blocks were made with (`h`: its `heldout` object).
fn report_options(report: &Path, h: &serde_json::Value) -> anyhow::Result<DiagnoseOptions> {
    let defaults = DiagnoseOptions::default();
    let block_s = h["block_s"]
        .as_f64()
        .filter(|b| b.is_finite() && *b > 0.0)
        .with_context(|| {
            format!(
                "report {}: `heldout.block_s` missing or not a positive number",
                report.display()
            )
        })?;
    Ok(DiagnoseOptions {
        block_s,
        heldout_every: h["every"]
            .as_u64()
            .map_or(defaults.heldout_every, |e| e as usize),
        ..defaults
    })
}

/// `--mjcf`: the report's models replayed in MuJoCo (refused for a torque-driven plant).
#[cfg(feature = "mujoco")]
fn mujoco_replay(
    a: &SimulateArgs,
    loaded: &Loaded,
    recordings: &crate::diagnose::Recordings<'_>,
    models: &[(String, crate::diagnose::ModelSet)],
    sim: &crate::diagnose::Simulated,
) -> anyhow::Result<Option<crate::mujoco::MujocoRun>> {
    match &a.mjcf {
        Some(_) if loaded.plant.input == Input::Torque => bail!(
            "--mjcf: the plant {} is driven by the logged torque (control.input = \"torque\"); \
             the MuJoCo replay drives the position PD alone: compare in the gap tool's own \
             plant (`apf gap simulate` without --mjcf)",
            a.plant[0].display()
        ),
        Some(mjcf) => {
            let config = match &a.sim_config {
                Some(p) => sim::config::SimConfig::load(p)?,
                None => sim::config::SimConfig::shipped(),
            };
            Ok(Some(crate::mujoco::replay(
                mjcf,
                &config,
                &loaded.plant,
                recordings,
                models,
                sim,
                a.free_run,
            )?))
        }
        None => Ok(None),
    }
}

/// The simulated held-out RMS per joint and model beside the report's, and the largest
/// difference.
fn print_against_report(
    report: &serde_json::Value,
    models: &[(String, crate::diagnose::ModelSet)],
    heldout_rms: &[[f64; 3]],
    free_run: bool,
) {
    let mode = if free_run { "free-run" } else { "block-wise" };
    let suffix = if free_run { "_free_run" } else { "" };
    eprintln!(
        "{:<20} {:<10} {:>14} {:>14} {:>10}",
        "joint", "model", "held-out rms", "report", "|diff|"
    );
    let mut worst: f64 = 0.0;
    for ((name, _), rms) in models.iter().zip(heldout_rms) {
        for (mi, model) in crate::diagnose::ModelSet::NAMES.iter().enumerate() {
            let reported = report["joints"][name][format!("rms_{model}{suffix}")].as_f64();
            let diff = reported.map(|r| (r - rms[mi]).abs());
            if let Some(d) = diff {
                worst = worst.max(d);
            }
            eprintln!(
                "{name:<20} {model:<10} {:>14.9} {:>14} {:>10}",
                rms[mi],
                reported.map_or("-".into(), |r| format!("{r:.9}")),
                diff.map_or("-".into(), |d| format!("{d:.2e}"))
            );
        }
    }
    eprintln!("largest difference from the report's {mode} held-out figures: {worst:.2e} rad");
}

/// The CSV of [`run_simulate`]: one row per sample of each recording.
fn simulated_csv(
    sim: &crate::diagnose::Simulated,
    models: &[(String, crate::diagnose::ModelSet)],
    recs: &[&Recording],
    mujoco: Option<&[Vec<Vec<f64>>]>,
) -> String {
    use std::fmt::Write as _;
    let mut s = String::from("recording,t,block,heldout,validation");
    for (name, _) in models {
        for col in ["q", "q_des", "nominal", "aligned", "corrected"] {
            let _ = write!(s, ",{name}.{col}");
        }
        if mujoco.is_some() {
            let _ = write!(s, ",{name}.mujoco");
        }
    }
    s.push('\n');
    for (ri, r) in recs.iter().enumerate() {
        let series: Vec<_> = models
            .iter()
            .map(|(n, _)| r.joint(n).expect("checked by simulate_models"))
            .collect();
        for i in 0..r.t_s.len() {
            let block = sim.block_of[ri][i];
            let held = block.is_some_and(|b| sim.blocks[b].heldout);
            let valid = block.is_some_and(|b| sim.blocks[b].validation);
            let _ = write!(
                s,
                "{ri},{},{},{},{}",
                r.t_s[i],
                block.map_or(String::new(), |b| b.to_string()),
                u8::from(held),
                u8::from(valid)
            );
            for (j, js) in series.iter().enumerate() {
                let q = &sim.q[ri][j];
                let _ = write!(
                    s,
                    ",{},{},{},{},{}",
                    js.q_rad[i], js.q_des_rad[i], q[0][i], q[1][i], q[2][i]
                );
                if let Some(m) = mujoco {
                    let _ = write!(s, ",{}", m[ri][j][i]);
                }
            }
            s.push('\n');
        }
    }
    s
}

fn run_selftest(a: SelftestArgs) -> anyhow::Result<bool> {
    let hidden = selftest_cases(&a.effect)?;
    let cfg = SelftestConfig {
        duration_s: a.duration,
        joints: a.joints,
        ..SelftestConfig::default()
    };
    if let Some(k) = &a.keep {
        std::fs::create_dir_all(k).with_context(|| format!("creating {}", k.display()))?;
    }
    let opts = DiagnoseOptions::default();
    let mut rows = Vec::new();
    let mut failed = 0;
    println!(
        "{:<14} {:>4} {:<56} {:>6} {:>6} {:>8} {:>8} {:>6}  found",
        "hidden", "seed", "truth", "effect", "joints", "param", "gap_red", "secs"
    );
    for &(h, integrator, name) in &hidden {
        for c in 0..a.cases {
            let seed = a.seed + c;
            let case = make_case_with(h, integrator, seed, &cfg);
            let start = Instant::now();
            let d = diagnose(
                &case.plant,
                &case.fit,
                case.heldout.as_ref(),
                &opts,
                &|_, _| {},
            )
            .context("selftest diagnosis")?;
            let secs = start.elapsed().as_secs_f64();
            let s = score(&case, &d, &opts);
            if !s.passed {
                failed += 1;
            }
            let truth = describe(&case);
            println!(
                "{:<14} {:>4} {:<56} {:>6} {:>6} {:>7.1}% {:>7.0}% {:>6.1}  {}{}",
                name,
                seed,
                truth.chars().take(56).collect::<String>(),
                if s.effect_ok { "ok" } else { "WRONG" },
                if s.joints_ok { "ok" } else { "WRONG" },
                100.0 * s.param_err.min(9.99),
                100.0 * s.gap_reduction,
                secs,
                if s.passed { "" } else { "FAIL " },
                s.found
            );
            if let Some(k) = &a.keep {
                keep_case(&k.join(format!("{name}-{seed}")), &case, &d, &truth)?;
            }
            rows.push(serde_json::json!({
                "hidden": name, "seed": seed, "truth": truth,
                "effect_ok": s.effect_ok, "joints_ok": s.joints_ok,
                "param_err": s.param_err, "gap_reduction": s.gap_reduction,
                "passed": s.passed, "found": s.found, "seconds": secs,
            }));
        }
    }
    let total = rows.len();
    println!("selftest: {} passed, {failed} failed", total - failed);
    if let Some(p) = &a.json {
        write(p, &serde_json::to_string_pretty(&rows).unwrap_or_default())?;
    }
    Ok(failed == 0)
}

/// `--effect`'s names as the cases to make: the hidden effect (if any), the integrator that
/// makes the data, the case's name. `all` is every effect, `none` and the clean cases.
fn selftest_cases(effects: &[String]) -> anyhow::Result<Vec<(Option<Effect>, Integrator, &str)>> {
    let mut hidden: Vec<(Option<Effect>, Integrator, &str)> = Vec::new();
    for name in effects {
        match name.as_str() {
            "all" => {
                hidden.extend(
                    Effect::ALL
                        .iter()
                        .map(|e| (Some(*e), Integrator::Own, e.name())),
                );
                hidden.push((None, Integrator::Own, "none"));
                hidden.extend(Integrator::CLEAN.iter().map(|(n, i)| (None, *i, *n)));
            }
            "none" => hidden.push((None, Integrator::Own, "none")),
            n => match Integrator::CLEAN.iter().find(|(c, _)| *c == n) {
                Some((c, i)) => hidden.push((None, *i, c)),
                None => {
                    let e = Effect::parse(n).with_context(|| {
                        format!(
                            "--effect: unknown effect `{n}` (all, none, clean-euler4k, \
                             clean-euler1k or an effect name)"
                        )
                    })?;
                    hidden.push((Some(e), Integrator::Own, e.name()));
                }
            },
        }
    }
    Ok(hidden)
}

/// Writes a case and its diagnosis into `dir`: the plant file, the recordings, the answer,
/// the report and its HTML (`selftest --keep`).
fn keep_case(
    dir: &std::path::Path,
    case: &crate::selftest::Case,
    d: &crate::diagnose::Diagnosis,
    truth: &str,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    write(
        &dir.join("plant.toml"),
        &case.plant.to_toml_string(case.control.0, case.control.1),
    )?;
    write(&dir.join("fit.csv"), &case.fit.to_csv())?;
    if let Some(hd) = &case.heldout {
        write(&dir.join("heldout.csv"), &hd.to_csv())?;
    }
    write(&dir.join("answer.txt"), &format!("{truth}\n"))?;
    write(&dir.join("out.json"), &Report::from_diagnosis(d).to_json())?;
    write(
        &dir.join("report.html"),
        &crate::html::render(
            d,
            &std::iter::once(&case.fit)
                .chain(case.heldout.as_ref())
                .collect::<Vec<_>>(),
        ),
    )?;
    Ok(())
}

fn run_excite(a: ExciteArgs) -> anyhow::Result<()> {
    let plant = load_plant(&a.plant, DEFAULT_MAX_FILE_BYTES)?;
    let mut ranges = Vec::new();
    let mut names = Vec::new();
    for j in &plant.joints {
        let (lo, hi) = j.limits_rad.with_context(|| {
            format!(
                "plant file {}: [joints.{}] needs q_min and q_max to keep the excitation inside \
                 the joint limits",
                a.plant.display(),
                j.name
            )
        })?;
        let home = j.home_rad.unwrap_or(0.5 * (lo + hi));
        let moving = a.joints.is_empty() || a.joints.contains(&j.name);
        let vlim = j.nominal_model().get(ParamKey::VelocityLimit);
        ranges.push(JointRange {
            home_rad: home,
            lo_rad: lo,
            hi_rad: hi,
            velocity_limit_rad_s: vlim,
        });
        names.push((j.name.clone(), moving));
    }
    for j in &a.joints {
        if !names.iter().any(|(n, _)| n == j) {
            bail!("--joints: `{j}` has no table in {}", a.plant.display());
        }
    }
    let cfg = ExciteConfig {
        rate_hz: a.rate_hz,
        amplitude_rad: a.amplitude,
        ..ExciteConfig::short(a.duration)
    };
    let (t, mut cols) = excitation(&cfg, &ranges).context("building the excitation")?;
    for (i, (_, moving)) in names.iter().enumerate() {
        if !moving {
            cols[i].iter_mut().for_each(|q| *q = ranges[i].home_rad);
        }
    }
    let names: Vec<String> = names.into_iter().map(|n| n.0).collect();
    write(&a.out, &to_csv(&names, &t, &cols))?;
    eprintln!(
        "wrote {} ({} samples, {:.1} s, {} joints)",
        a.out.display(),
        t.len(),
        cfg.duration_s(),
        names.len()
    );
    Ok(())
}
