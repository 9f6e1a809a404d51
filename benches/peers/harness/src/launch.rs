//! Launching one implementation and watching its processes.

use peers_common::record::StageFile;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// One implementation: the commands that start it.
#[derive(Debug)]
pub struct Impl {
    /// Name in the table.
    pub name: String,
    /// Commands started in this order (each a program and its arguments).
    pub commands: Vec<Vec<String>>,
    /// Why it cannot run (a build that failed), when it cannot.
    pub unavailable: Option<String>,
    /// Where its binaries are.
    pub bin: PathBuf,
}

impl Impl {
    /// The implementation `name` with its binaries in `bin`. A file `bin/<name>.unavailable`
    /// (written by run.sh when a build failed) makes it a row with that text.
    pub fn named(name: &str, bin: &Path) -> anyhow::Result<Impl> {
        let b = |p: &str| bin.join(p).display().to_string();
        let stages = |prog: &str| {
            ["sink", "control", "policy", "sensor"]
                .iter()
                .map(|s| vec![b(prog), (*s).to_string()])
                .collect::<Vec<_>>()
        };
        let commands = match name {
            "bare" => stages("peers-bare"),
            "ours" => stages("peers-ours"),
            "dora" => vec![vec![b("dora"), "run".into(), "{dir}/dataflow.yml".into()]],
            "copper" => vec![vec![b("peers-copper")]],
            // The receiving process first, as every row starts its consumers first.
            "copper-mp" => ["back", "front"]
                .iter()
                .map(|r| vec![b("peers-copper-mp"), (*r).to_string()])
                .collect(),
            _ => anyhow::bail!("unknown implementation '{name}'"),
        };
        let note = bin.join(format!("{name}.unavailable"));
        let unavailable = std::fs::read_to_string(&note).ok();
        Ok(Impl {
            name: name.to_string(),
            commands,
            unavailable,
            bin: bin.to_path_buf(),
        })
    }
}

/// One process of the implementation, as `/proc` last showed it.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ProcStat {
    /// Program and first argument.
    pub name: String,
    /// CPU time over its life, percent of one core.
    pub cpu_pct: f64,
    /// Peak resident set, KiB.
    pub rss_kib: u64,
}

/// One row of the table.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Row {
    /// Implementation.
    pub name: String,
    /// `quiet` or `hog`.
    pub load: String,
    /// Each stage's result file.
    pub stages: BTreeMap<String, StageFile>,
    /// Every process of the tree.
    pub procs: Vec<ProcStat>,
    /// Host steal over the run, percent of the machine.
    pub steal_pct: f64,
    /// Wall time of the run, s.
    pub wall_s: f64,
    /// What went wrong, if anything.
    pub error: Option<String>,
}

#[derive(Debug, Clone, Default)]
struct Seen {
    name: String,
    ticks: u64,
    hwm_kib: u64,
    first: Option<Instant>,
    last: Option<Instant>,
}

/// Runs `imp` for `seconds` measured seconds with its files in `dir`.
pub fn run_one(imp: &Impl, load: &str, seconds: u64, dir: &Path) -> Row {
    let mut row = Row {
        name: imp.name.clone(),
        load: load.to_string(),
        ..Row::default()
    };
    if let Some(why) = &imp.unavailable {
        row.error = Some(why.trim().to_string());
        return row;
    }
    let before = rt::host::CpuTimes::read().ok();
    let start = Instant::now();
    match watch(imp, seconds, dir) {
        Ok(seen) => row.procs = seen.into_values().map(proc_stat).collect(),
        Err(e) => row.error = Some(format!("{e:#}")),
    }
    row.wall_s = start.elapsed().as_secs_f64();
    if let (Some(b), Ok(a)) = (before, rt::host::CpuTimes::read()) {
        let d = a.since(&b);
        row.steal_pct = d.steal_pct();
    }
    for stage in ["sensor", "policy", "control", "sink"] {
        let path = dir.join(format!("{stage}.json"));
        match std::fs::read_to_string(&path).map(|t| serde_json::from_str::<StageFile>(&t)) {
            Ok(Ok(f)) => {
                row.stages.insert(stage.to_string(), f);
            }
            _ if row.error.is_none() => {
                row.error = Some(format!("no result file {}", path.display()));
            }
            _ => {}
        }
    }
    row
}

fn proc_stat(s: Seen) -> ProcStat {
    let life = match (s.first, s.last) {
        (Some(f), Some(l)) => l.duration_since(f).as_secs_f64(),
        _ => 0.0,
    };
    let hz = rt::host::clock_ticks_per_s() as f64;
    ProcStat {
        name: s.name,
        cpu_pct: if life > 0.5 {
            100.0 * s.ticks as f64 / hz / life
        } else {
            0.0
        },
        rss_kib: s.hwm_kib,
    }
}

fn spawn(imp: &Impl, seconds: u64, dir: &Path) -> anyhow::Result<Vec<Child>> {
    let launch_ns = peers_common::timing::monotonic_ns();
    let dir_s = dir.display().to_string();
    let tag = format!("peers{}", std::process::id());
    if imp.name == "dora" {
        write_dataflow(&imp.bin, dir, seconds, launch_ns)?;
    }
    let mut children = Vec::new();
    for words in &imp.commands {
        let words: Vec<String> = words.iter().map(|w| w.replace("{dir}", &dir_s)).collect();
        let mut cmd = Command::new(&words[0]);
        cmd.args(&words[1..])
            .current_dir(dir)
            .env(peers_common::OUT_ENV, dir)
            .env(peers_common::SECONDS_ENV, seconds.to_string())
            .env(peers_common::LAUNCH_ENV, launch_ns.to_string())
            .env("PEERS_TAG", &tag)
            .stdout(std::fs::File::create(dir.join("stdout.txt"))?)
            .stderr(std::fs::File::create(
                dir.join(format!("stderr-{}.txt", children.len())),
            )?);
        let child = cmd
            .spawn()
            .map_err(|e| anyhow::anyhow!("cannot start {}: {e}", words[0]))?;
        children.push(child);
    }
    Ok(children)
}

/// The dora dataflow: one node per stage, the sensor on dora's 2 ms timer.
fn write_dataflow(bin: &Path, dir: &Path, seconds: u64, launch_ns: u64) -> anyhow::Result<()> {
    let node = bin.join("peers-dora").display().to_string();
    let env = format!(
        "    env:\n      {}: \"{}\"\n      {}: \"{seconds}\"\n      {}: \"{launch_ns}\"\n",
        peers_common::OUT_ENV,
        dir.display(),
        peers_common::SECONDS_ENV,
        peers_common::LAUNCH_ENV
    );
    let stage = |id: &str, inputs: &str, outputs: &str| {
        format!(
            "  - id: {id}\n    path: {node}\n    args: {id}\n    inputs:\n{inputs}    outputs: [{outputs}]\n{env}"
        )
    };
    let text = [
        "nodes:\n".to_string(),
        stage(
            "sensor",
            "      tick: dora/timer/millis/2\n",
            "imu, imu_policy",
        ),
        stage("policy", "      imu: sensor/imu_policy\n", "action"),
        stage(
            "control",
            "      imu: sensor/imu\n      action: policy/action\n",
            "command",
        ),
        stage("sink", "      command: control/command\n", ""),
    ]
    .concat();
    std::fs::write(dir.join("dataflow.yml"), text)?;
    Ok(())
}

fn watch(imp: &Impl, seconds: u64, dir: &Path) -> anyhow::Result<BTreeMap<u32, Seen>> {
    let mut children = spawn(imp, seconds, dir)?;
    let roots: Vec<u32> = children.iter().map(Child::id).collect();
    let deadline = Instant::now() + Duration::from_secs(seconds + 90);
    let mut seen: BTreeMap<u32, Seen> = BTreeMap::new();
    let mut failed = None;
    loop {
        sample_tree(&roots, &mut seen);
        let mut running = 0;
        for c in &mut children {
            match c.try_wait() {
                Ok(None) => running += 1,
                Ok(Some(st)) if !st.success() && failed.is_none() => {
                    failed = Some(format!("process {} exited with {st}", c.id()));
                }
                _ => {}
            }
        }
        if running == 0 {
            break;
        }
        if Instant::now() > deadline {
            for c in &mut children {
                // SAFETY: signalling a child this harness started.
                unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            }
            failed.get_or_insert_with(|| "did not finish in time; stopped".to_string());
            for c in &mut children {
                let _ = c.wait();
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    match failed {
        Some(f) => Err(anyhow::anyhow!("{f} (see {}/stderr-*.txt)", dir.display())),
        None => Ok(seen),
    }
}

/// Every process under `roots` (the roots too), read from `/proc`.
fn sample_tree(roots: &[u32], seen: &mut BTreeMap<u32, Seen>) {
    let mut parent = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return;
    };
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        if let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat"))
            && let Some(ppid) = stat
                .rsplit_once(')')
                .and_then(|(_, rest)| rest.split_whitespace().nth(1))
                .and_then(|s| s.parse::<u32>().ok())
        {
            parent.insert(pid, ppid);
        }
    }
    let now = Instant::now();
    for (&pid, _) in parent.iter() {
        let mut p = pid;
        let mut ours = roots.contains(&p);
        while !ours && let Some(&pp) = parent.get(&p) {
            if pp <= 1 {
                break;
            }
            p = pp;
            ours = roots.contains(&p);
        }
        if ours {
            update(pid, now, seen);
        }
    }
}

fn update(pid: u32, now: Instant, seen: &mut BTreeMap<u32, Seen>) {
    let Ok(ticks) = rt::host::process_cpu_ticks(Some(pid), false) else {
        return;
    };
    let hwm = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0);
    let s = seen.entry(pid).or_default();
    // A process seen between fork and exec has no command line yet: ask again next time.
    if s.name.is_empty() || s.name == format!("pid{pid}") {
        s.name = process_name(pid);
    }
    s.first.get_or_insert(now);
    s.last = Some(now);
    s.ticks = s.ticks.max(ticks);
    s.hwm_kib = s.hwm_kib.max(hwm);
}

fn process_name(pid: u32) -> String {
    let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    let words: Vec<String> = cmdline
        .split(|b| *b == 0)
        .filter(|w| !w.is_empty())
        .map(|w| String::from_utf8_lossy(w).into_owned())
        .collect();
    let prog = words
        .first()
        .map(|w| {
            PathBuf::from(w)
                .file_name()
                .map_or(w.clone(), |f| f.to_string_lossy().into_owned())
        })
        .unwrap_or_else(|| format!("pid{pid}"));
    match words.get(1) {
        Some(a) if !a.starts_with('-') && !a.contains('/') => format!("{prog} {a}"),
        _ => prog,
    }
}

/// The CPU hog: one busy process per core, normal scheduling, until dropped.
pub struct Hog {
    children: Vec<Child>,
}

impl Hog {
    /// Starts one spinning process per online core.
    pub fn start() -> anyhow::Result<Hog> {
        let me = std::env::current_exe()?;
        let mut children = Vec::new();
        for _ in 0..rt::host::online_cpus() {
            children.push(Command::new(&me).arg("hog").spawn()?);
        }
        Ok(Hog { children })
    }
}

impl Drop for Hog {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Spins forever (the hog's body).
pub fn spin_forever() -> anyhow::Result<()> {
    let mut x: u64 = 1;
    loop {
        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
    }
}
