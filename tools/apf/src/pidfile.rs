//! Pids read back from files are checked before they are signalled: a pid is reused once its
//! process is gone, and a file may outlive the process it names. A registry pid file
//! (`pids/*.pid`, `adopted/*.pid`) records its process's start time (`shm_types::trust::
//! Registered`): the pid is the file's process only if it still started then. A file without
//! one (`apf up`'s `processes.json`) is judged by when it was written: whoever wrote it knew
//! the process then; a process that took the pid later started after the write.

use std::path::Path;
use std::time::Duration;

/// The start time's granularity (a clock tick, 10 ms at 100 Hz) and rounding.
const SLACK: Duration = Duration::from_millis(30);

/// `Ok` when `pid` is the process `file` names; otherwise why not, for the log.
pub fn check(pid: i32, file: &Path) -> Result<(), String> {
    let pid_u = u32::try_from(pid).map_err(|_| format!("{pid} is not a pid"))?;
    if let Some(entry) = std::fs::read_to_string(file)
        .ok()
        .and_then(|t| shm_types::trust::Registered::parse(&t))
        .filter(|e| e.pid == pid_u)
    {
        return match shm_types::trust::process_start_ticks(pid_u) {
            None => Err(format!(
                "pid {pid} from {}: no such process",
                file.display()
            )),
            Some(t) if t != entry.start_ticks => Err(format!(
                "pid {pid} from {} is another process: it started at tick {t}, the file's at \
                 {} (the pid was reused)",
                file.display(),
                entry.start_ticks
            )),
            Some(_) => Ok(()),
        };
    }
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
        // A registry entry is judged on its start time, whatever the file's age.
        shm_types::trust::write_pid_file(&file, child.id()).unwrap();
        age(&file, Duration::from_secs(60));
        assert_eq!(check(pid, &file), Ok(()));
        let mut other = shm_types::trust::Registered::of(child.id()).unwrap();
        other.start_ticks += 1;
        std::fs::write(&file, other.to_text()).unwrap();
        let err = check(pid, &file).unwrap_err();
        assert!(err.contains("another process"), "{err}");
        let _ = child.kill();
        let _ = child.wait();
        // Gone: not signalled either.
        assert!(check(pid, &file).is_err());
        std::fs::write(&file, format!("{pid}\n")).unwrap();
        assert!(check(pid, &file).is_err());
        assert!(check(-5, &file).is_err());
    }
}
