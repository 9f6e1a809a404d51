//! Helpers the `apf` end-to-end tests share: what a failed run's logs said, and the safety
//! states of a run report. Each test binary uses some of them.
#![allow(dead_code)]

pub mod set;

use serde_json::Value;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

/// Held by every test that runs a real-time set (`apf up` of the simulated robot, or any set
/// with a SCHED_FIFO control): one such set at a time per test binary (cargo runs the binaries
/// themselves one after another). Two sets at once on this 2-core machine put two controls at
/// FIFO 80 on one core, and each starves the other's sensor inputs into a stale-input damping
/// no test asked for (seen in CI: the dead-IMU test; the full-disk test beside the
/// killed-logger test). Take it first thing in the test: `let _one =
/// common::one_set_at_a_time();`. A test that panicked while holding it does not poison it.
pub fn one_set_at_a_time() -> MutexGuard<'static, ()> {
    static ONE: Mutex<()> = Mutex::new(());
    ONE.lock().unwrap_or_else(|e| e.into_inner())
}

/// The last 15 lines of every process log of the run in `run_dir`, for a failure message.
pub fn logs_of(run_dir: &Path) -> String {
    let mut out = String::new();
    if let Ok(rd) = std::fs::read_dir(run_dir.join("logs")) {
        for e in rd.flatten() {
            let text = std::fs::read_to_string(e.path()).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            out.push_str(&format!("--- {}\n", e.path().display()));
            for l in tail.into_iter().rev() {
                out.push_str(l);
                out.push('\n');
            }
        }
    }
    out
}

/// Every WARN and ERROR line of every process log of a run, and each log's last line.
#[allow(dead_code)] // not every test binary prints them
pub fn warnings_of(run_dir: &Path) -> String {
    let mut out = String::new();
    if let Ok(rd) = std::fs::read_dir(run_dir.join("logs")) {
        for e in rd.flatten() {
            let text = std::fs::read_to_string(e.path()).unwrap_or_default();
            out.push_str(&format!("--- {}\n", e.path().display()));
            for l in text
                .lines()
                .filter(|l| l.contains("WARN") || l.contains("ERROR"))
                .chain(text.lines().last())
            {
                out.push_str(l);
                out.push('\n');
            }
        }
    }
    out
}

/// The safety states a run report lists, in order.
pub fn state_names(r: &Value) -> Vec<&str> {
    r["states"]
        .as_array()
        .map(|a| a.iter().filter_map(|s| s["state"].as_str()).collect())
        .unwrap_or_default()
}

/// The machine was busy during the run: the report's contention figures passed their
/// thresholds, or control was woken late (missed ticks that were not its own work).
pub fn host_interfered(r: &Value) -> bool {
    r["contention"]["contended"] == Value::Bool(true)
        || r["counters"]["late_wakeup_ticks"].as_u64().unwrap_or(0) > 0
}

/// The report's safety states as `(state, reason)`, with the episodes a busy host explains
/// taken out: a damping for a stale *sensor* input (IMU or joint state, which the simulator
/// and sensing feed, not the process under test) on a run where [`host_interfered`], with
/// control's own recovery after it (passive, stand-up) up to the state it returns to. Control damping then is it staying safe
/// through late wake-ups, which is what it must do; every other state stays in and is judged.
pub fn states_judged(r: &Value) -> Vec<(String, String)> {
    let all: Vec<(String, String)> = r["states"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|s| {
                    (
                        s["state"].as_str().unwrap_or("").to_string(),
                        s["reason"].as_str().unwrap_or("").to_string(),
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    if !host_interfered(r) {
        return all;
    }
    let mut out: Vec<(String, String)> = Vec::new();
    let mut skipping = false;
    for (state, reason) in all {
        if skipping && matches!(state.as_str(), "passive" | "stand_up") {
            continue;
        }
        skipping = false;
        if state == "damping" && matches!(reason.as_str(), "stale_imu" | "stale_joint_state") {
            eprintln!(
                "note: control damped for {reason} on a busy machine (contention {}, late \
                 wake-ups {}): stayed safe, not judged as a fault",
                r["contention"], r["counters"]["late_wakeup_ticks"]
            );
            skipping = true;
            continue;
        }
        // The state the episode interrupted, entered again: one entry, not two.
        if out.last().is_some_and(|(s, _)| *s == state) {
            continue;
        }
        out.push((state, reason));
    }
    out
}

/// Control missed no tick through its own work, and the report says how many it missed
/// through late wake-ups and how contended the machine was. Overruns are judged only when the
/// host stole less than [`rt::host::STEAL_CONTENDED_PCT`] of the machine over the run: on
/// this VM under steal, CPU time charged to control's thread includes the host's (CI, steal
/// 23.7 %: ticks of 3.0-3.7 ms CPU in a ~100 µs tty read), so no measurement here can tell an
/// overrun from the host's time then. On a quiet host every overrun fails the test.
pub fn assert_no_overruns(r: &Value, context: &str) {
    let c = &r["counters"];
    let (missed, overrun, late) = (
        c["missed_ticks"].as_u64(),
        c["overrun_ticks"].as_u64(),
        c["late_wakeup_ticks"].as_u64(),
    );
    assert!(
        missed.is_some() && overrun.is_some() && late.is_some(),
        "the report does not split missed ticks by cause: {c}"
    );
    assert_eq!(
        missed,
        Some(overrun.unwrap() + late.unwrap()),
        "missed ticks are not overruns + late wake-ups: {c}"
    );
    assert!(
        r["contention"]["steal_pct"].is_number() && r["contention"]["outside_cpu_pct"].is_number(),
        "the report carries no contention figures: {}",
        r["contention"]
    );
    eprintln!(
        "{context}: missed {} (overrun {}, late wake-up {}); machine {}",
        missed.unwrap(),
        overrun.unwrap(),
        late.unwrap(),
        r["contention"]
    );
    if host_stole(r) {
        eprintln!(
            "note: {context}: overruns not judged: the host stole {:.1} % of the machine \
             (threshold {} %). Under steal a thread's CPU time here includes the host's: CI \
             measured 3.0-3.7 ms of CPU in one ~100 µs tty read at 23.7 % steal. Control's \
             lines:\n{}",
            r["contention"]["steal_pct"].as_f64().unwrap_or(f64::NAN),
            rt::host::STEAL_CONTENDED_PCT,
            control_tick_lines(r)
        );
        return;
    }
    assert_eq!(
        overrun,
        Some(0),
        "control overran its own tick ({context}): {c}\ncontrol's log on its ticks:\n{}",
        control_tick_lines(r)
    );
}

/// The host stole at least [`rt::host::STEAL_CONTENDED_PCT`] of the machine over the run.
/// A thread's CPU time then cannot be told from the host's (see [`assert_no_overruns`]).
pub fn host_stole(r: &Value) -> bool {
    r["contention"]["steal_pct"]
        .as_f64()
        .is_some_and(|s| s >= rt::host::STEAL_CONTENDED_PCT)
}

/// Every budget of the report was judged on samples and has a verdict (whether it held is a
/// benchmark's question: on a busy shared machine it need not).
pub fn assert_budgets_judged(r: &Value) {
    let budgets = r["budgets"].as_array().expect("budgets in the report");
    assert!(!budgets.is_empty(), "no budget judged: {r}");
    for b in budgets {
        assert!(
            b["samples"].as_u64().unwrap_or(0) > 0,
            "budget without samples: {b}"
        );
        assert!(b["observed_ns"].as_u64().unwrap_or(0) > 0, "{b}");
        assert!(b["ok"].is_boolean(), "{b}");
        if b["ok"] == Value::Bool(false) {
            eprintln!(
                "note: budget {} missed ({} ns > {} ns) on a machine with contention {}",
                b["name"], b["observed_ns"], b["limit_ns"], r["contention"]
            );
        }
    }
    assert_eq!(
        r["budgets_ok"].as_bool(),
        Some(budgets.iter().all(|b| b["ok"] == Value::Bool(true))),
        "budgets_ok disagrees with the verdicts"
    );
}

/// Where the end-to-end tests leave one line per `apf up` run they judged (missed ticks by
/// cause and the machine's contention): `.ci/run` prints it after the tests, so a CI log says
/// under what conditions its runs passed.
pub const RUN_RECORD: &str = concat!(env!("CARGO_TARGET_TMPDIR"), "/apf-run-reports.jsonl");

/// Appends `r`'s counters and contention to [`RUN_RECORD`] (best effort: a record is for
/// reading, never a reason to fail).
pub fn record_run(r: &Value, context: &str) {
    use std::io::Write as _;
    let line = serde_json::json!({
        "run": context,
        "missed_ticks": r["counters"]["missed_ticks"],
        "overrun_ticks": r["counters"]["overrun_ticks"],
        "late_wakeup_ticks": r["counters"]["late_wakeup_ticks"],
        "contention": r["contention"],
    });
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(RUN_RECORD)
    {
        let _ = writeln!(f, "{line}");
    }
}

/// Control's own words on its missed ticks and its costliest tick (from `logs/control.log` of
/// the report's run folder), for a failure message.
pub fn control_tick_lines(r: &Value) -> String {
    let Some(dir) = r["run_dir"].as_str() else {
        return "(the report names no run folder)".to_string();
    };
    let path = Path::new(dir).join("logs/control.log");
    match std::fs::read_to_string(&path) {
        Ok(text) => text
            .lines()
            .filter(|l| l.contains("missed") || l.contains("costliest"))
            .collect::<Vec<_>>()
            .join("\n"),
        Err(e) => format!("({}: {e})", path.display()),
    }
}

/// Whether process `pid` runs: a zombie (exited, not reaped yet) counts as gone.
pub fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit_once(") ")
            .is_none_or(|(_, rest)| !rest.starts_with('Z'))
    })
}

/// Stops a set the test started with `apf up` (`child`): SIGINT, then waits up to `watchdog`
/// (a failure, with the set's logs, when it does not stop); `apf up` must exit 0, or 3 (a
/// budget a busy host missed: the run is still judged on its function).
pub fn interrupt_set(child: &mut std::process::Child, run_dir: &Path, watchdog: Duration) {
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > watchdog {
            let _ = child.kill();
            panic!("apf up did not stop\n{}", logs_of(run_dir));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up failed: {status}\n{}",
        logs_of(run_dir)
    );
}

/// Runs `apf ARGS --bus BUS` (the binary under test) and prints what it said.
pub fn apf_on_bus(bus: &str, args: &[&str]) -> std::process::Output {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_apf"))
        .args(args)
        .args(["--bus", bus])
        .output()
        .unwrap();
    println!(
        "apf {}: {}\n{}{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}
