//! Pids read back from files are checked before they are signalled: a pid is reused once its
//! process is gone, and a file may outlive the process it names. A pid is the file's process
//! only if that process started before the file was last written: whoever wrote the file
//! (the supervisor at a spawn, the swap tool, `apf up`'s `processes.json`) knew the process
//! then; a process that took the pid later started after the write.

use std::path::Path;
use std::time::Duration;

/// The start time's granularity (a clock tick, 10 ms at 100 Hz) and rounding.
const SLACK: Duration = Duration::from_millis(30);

/// `Ok` when `pid` is the process `file` names; otherwise why not, for the log.
pub fn check(pid: i32, file: &Path) -> Result<(), String> {
    let pid_u = u32::try_from(pid).map_err(|_| format!("{pid} is not a pid"))?;
    let written = std::fs::metadata(file)
        .and_then(|m| m.modified())
        .map_err(|e| format!("cannot read when {} was written: {e}", file.display()))?;
    let started = rt::host::process_started_at(pid_u)
        .map_err(|e| format!("pid {pid} from {}: no such process ({e})", file.display()))?;
    if started > written + SLACK {
        return Err(format!(
            "pid {pid} from {} is another process: it started {:.3} s after the file was \
             written (the pid was reused)",
            file.display(),
            started
                .duration_since(written)
                .unwrap_or_default()
                .as_secs_f64()
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sets a file's modification time `back` into the past.
    fn age(file: &Path, back: Duration) {
        let t = std::time::SystemTime::now() - back;
        let f = std::fs::File::options().write(true).open(file).unwrap();
        f.set_modified(t).unwrap();
    }

    #[test]
    fn a_pid_reused_after_its_file_was_written_is_another_process() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("x.pid");
        let mut child = std::process::Command::new("sleep")
            .arg("30")
            .spawn()
            .unwrap();
        let pid = child.id() as i32;
        std::fs::write(&file, format!("{pid}\n")).unwrap();
        // Written after the child started: its file.
        assert_eq!(check(pid, &file), Ok(()));
        // The same file as if written a minute ago, before this child existed: a reuse.
        age(&file, Duration::from_secs(60));
        let err = check(pid, &file).unwrap_err();
        assert!(err.contains("another process"), "{err}");
        let _ = child.kill();
        let _ = child.wait();
        // Gone: not signalled either.
        assert!(check(pid, &file).is_err());
        assert!(check(-5, &file).is_err());
    }
}
