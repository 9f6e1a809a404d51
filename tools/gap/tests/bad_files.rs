//! Bad files are refused, not read forever: `apf-gap diagnose` on an oversized file, a
//! recording of more rows than its cap, a time column that is NaN, 1e300 or decreasing, or
//! one that jumps further than its rows can justify, exits with an error naming the file and
//! what is wrong. (Without the bounds the time jump kept the simulation stepping without end.)

use std::path::{Path, PathBuf};

use gap::selftest::{SelftestConfig, make_case};

// Shared with the other end-to-end tests; this one uses only the binary.
#[allow(dead_code)]
mod common;
use common::bin;

/// A plant and a good recording of it in `dir`.
fn good_case(dir: &Path) -> (PathBuf, String) {
    let cfg = SelftestConfig {
        duration_s: 6.0,
        joints: 1,
        rate_hz: 200.0,
    };
    let case = make_case(None, 3, &cfg);
    let plant = dir.join("plant.toml");
    std::fs::write(
        &plant,
        case.plant.to_toml_string(case.control.0, case.control.1),
    )
    .unwrap();
    (plant, case.fit.to_csv())
}

/// `csv` with the time of every data row from `from_row` (1-based) on changed by `f`.
fn with_times(csv: &str, from_row: usize, f: impl Fn(f64) -> String) -> String {
    let mut out = String::new();
    for (i, line) in csv.lines().enumerate() {
        if i >= from_row
            && let Some((t, rest)) = line.split_once(',')
        {
            out.push_str(&format!("{},{rest}\n", f(t.parse().unwrap())));
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// Runs `diagnose` on `csv` (written to `name`) with `extra` arguments; its stderr, having
/// checked it failed.
fn diagnose_refuses(dir: &Path, plant: &Path, name: &str, csv: &str, extra: &[&str]) -> String {
    let data = dir.join(name);
    std::fs::write(&data, csv).unwrap();
    let out = bin()
        .args(["diagnose", "--threads", "1", "--plant"])
        .arg(plant)
        .arg("--data")
        .arg(&data)
        .arg("--json")
        .arg(dir.join(format!("{name}.json")))
        .args(extra)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "{name}: diagnose succeeded\n{err}");
    assert!(
        err.contains(name),
        "{name}: the error does not name the file:\n{err}"
    );
    err
}

#[test]
fn a_time_jump_the_rows_cannot_carry_is_refused_naming_the_row() {
    let dir = tempfile::tempdir().unwrap();
    let (plant, csv) = good_case(dir.path());
    // From data row 500 on, a million seconds later: still increasing, finite, in range.
    let jumped = with_times(&csv, 500, |t| format!("{:.6}", t + 1e6));
    let err = diagnose_refuses(dir.path(), &plant, "jump.csv", &jumped, &[]);
    assert!(
        err.contains("data row 500, column `t`") && err.contains("time column corrupt"),
        "{err}"
    );
}

#[test]
fn non_finite_huge_or_decreasing_time_is_refused_naming_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let (plant, csv) = good_case(dir.path());
    // Data row 10 is line 11.
    for (name, t, says) in [
        (
            "nan.csv",
            "NaN",
            "line 11, column `t`: `NaN` is not a finite number",
        ),
        (
            "huge.csv",
            "1e300",
            "line 11, column `t`: 1e300 s is outside",
        ),
        ("back.csv", "-1", "line 11, column `t`: -1.0 s is not after"),
    ] {
        let bad = with_time_at(&csv, 10, t);
        let err = diagnose_refuses(dir.path(), &plant, name, &bad, &[]);
        assert!(err.contains(says), "{name}: {err}");
    }
}

/// `csv` with the time of data row `row` (1-based) replaced by `t`.
fn with_time_at(csv: &str, row: usize, t: &str) -> String {
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    let rest = lines[row].split_once(',').unwrap().1.to_string();
    lines[row] = format!("{t},{rest}");
    lines.join("\n") + "\n"
}

#[test]
fn files_and_recordings_beyond_their_caps_are_refused_naming_the_cap() {
    let dir = tempfile::tempdir().unwrap();
    let (plant, csv) = good_case(dir.path());
    let err = diagnose_refuses(
        dir.path(),
        &plant,
        "big.csv",
        &csv,
        &["--max-file-bytes", "1000"],
    );
    assert!(
        err.contains("1000-byte cap") && err.contains("--max-file-bytes"),
        "{err}"
    );
    let err = diagnose_refuses(dir.path(), &plant, "long.csv", &csv, &["--max-rows", "100"]);
    assert!(
        err.contains("more than 100 data rows") && err.contains("--max-rows"),
        "{err}"
    );
}
