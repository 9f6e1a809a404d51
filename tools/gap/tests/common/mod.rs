//! What the end-to-end tests share: the binary, and the check that `apf gap simulate`'s CSV
//! gives a report's held-out figures back.

use std::path::Path;
use std::process::Command;

/// The `apf-gap` binary of this build.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_apf-gap"))
}

/// Held-out RMS per joint and model over the rows of a `simulate` CSV marked held out, against
/// the report's figures (`suffix`: "" block-wise, "_free_run").
pub fn assert_reproduces(report: &serde_json::Value, csv: &Path, suffix: &str) {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[..4], ["recording", "t", "block", "heldout"]);
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let held: Vec<&Vec<&str>> = rows.iter().filter(|r| r[3] == "1").collect();
    assert!(!held.is_empty());
    let joints = report["joints"].as_object().unwrap();
    for (name, j) in joints {
        let q = col(&format!("{name}.q"));
        for model in ["nominal", "aligned", "corrected"] {
            let m = col(&format!("{name}.{model}"));
            let sse: f64 = held
                .iter()
                .map(|r| {
                    let (a, b): (f64, f64) = (r[m].parse().unwrap(), r[q].parse().unwrap());
                    (a - b) * (a - b)
                })
                .sum();
            let rms = (sse / held.len() as f64).sqrt();
            let want = j[format!("rms_{model}{suffix}")].as_f64().unwrap();
            assert!(
                (rms - want).abs() <= 1e-6,
                "{name} {model}{suffix}: {rms} from the CSV, {want} in the report"
            );
        }
    }
}
