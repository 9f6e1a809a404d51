//! How contended the machine was while a result was measured ([`rt::host`]), as the benches
//! of this crate print and store it: a meter per case that never stops a run when `/proc`
//! cannot be read, the table cells, and the closing note.

use rt::host::{Contention, ContentionMeter};

/// The line printed after the results when any of them was measured on a contended machine.
pub const CONTENDED_NOTE: &str = "note: measured on a CONTENDED machine (steal or outside CPU \
                                  above threshold): compare against the baseline of the same \
                                  run only";

/// Starts a window over this process and the children it will wait for; `None` (after a
/// warning naming `what`) when `/proc` cannot be read.
pub fn start(what: &str) -> Option<ContentionMeter> {
    ContentionMeter::start()
        .map_err(|e| eprintln!("warning: {what}: no contention figures ({e})"))
        .ok()
}

/// Ends a window started by [`start`] (reap the measured children first); `None` when it
/// never started or `/proc` cannot be read at the end.
pub fn finish(meter: Option<ContentionMeter>, what: &str) -> Option<Contention> {
    meter?
        .finish()
        .map_err(|e| eprintln!("warning: {what}: no contention figures ({e})"))
        .ok()
}

/// `contention: ...` for a result's report, `contention: unknown` without figures.
pub fn line(c: Option<&Contention>) -> String {
    match c {
        Some(c) => format!("contention: {c}"),
        None => "contention: unknown (/proc/stat unreadable)".to_string(),
    }
}

/// Headers of the cells of [`cells`].
pub const HEADERS: [&str; 3] = ["steal%", "outside%", "machine"];

/// Table cells: steal %, outside CPU %, `quiet` / `CONTENDED` (`-` without figures).
pub fn cells(c: Option<&Contention>) -> [String; 3] {
    match c {
        Some(c) => [
            format!("{:.1}", c.steal_pct),
            format!("{:.1}", c.outside_cpu_pct),
            c.verdict().to_string(),
        ],
        None => ["-".to_string(), "-".to_string(), "unknown".to_string()],
    }
}

/// Whether any of the results was measured on a contended machine.
pub fn any_contended<'a>(cs: impl IntoIterator<Item = Option<&'a Contention>>) -> bool {
    cs.into_iter().flatten().any(|c| c.contended)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt::host::CpuTimes;

    #[test]
    fn cells_and_lines_show_the_figures_or_say_they_are_unknown() {
        let after = CpuTimes {
            user: 300,
            idle: 670,
            steal: 30,
            ..Default::default()
        };
        let c = Contention::between(&CpuTimes::default(), &after, 100, 5.0);
        assert_eq!(cells(Some(&c)), ["3.0", "20.0", "CONTENDED"]);
        assert!(line(Some(&c)).starts_with("contention: steal 3.0 %"));
        assert_eq!(cells(None)[2], "unknown");
        assert!(line(None).contains("unknown"));
        assert!(any_contended([None, Some(&c)]));
        assert!(!any_contended([None]));
    }
}
