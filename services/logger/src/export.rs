//! `apf log export FILE --topics ... --out X.csv`: selected topics as one CSV table, in the
//! format the gap-diagnosis tool reads (`tools/gap/README.md`): column `t` (seconds from the first row),
//! then per joint `<joint>.q_des`, `<joint>.q`, `<joint>.dq`, `<joint>.tau` (commanded),
//! joint names from the recording's channel metadata (the logger's `--profile`; a file that
//! states none is read with the Agile-PF names, `robots::agile_pf_joint_names`).
//!
//! One row per message of the base topic (`joint_state` when selected, else the first topic),
//! at its header sample time. Every other topic is sample-and-hold: its newest message
//! published at or before the row time. Rows before every selected topic has a message are
//! left out. `<joint>.tau` = kp·(q_des − q) + kd·(dq_des − dq) + tau_ff with the command's gains
//! and the row's measured state (0 when the command mode is `disabled`). Topics other than
//! joint state and command are flattened: one column per numeric field, `<topic>.<path>`.

use crate::topics::{BUS_TOPICS, JointNames, TOPIC_PREFIX, recorded_joint_names};
use anyhow::Context as _;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// Default topics: what the gap tool needs.
pub const DEFAULT_TOPICS: [&str; 2] = ["joint_command", "joint_state"];

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportSummary {
    /// Data rows.
    pub rows: usize,
    /// Column names, `t` first.
    pub columns: Vec<String>,
    /// The file ended in a truncated tail (exported up to it).
    pub truncated: bool,
}

struct Msg {
    sample_ns: u64,
    publish_ns: u64,
    value: Value,
}

/// Accepts `joint_state` or `/apf/joint_state`.
fn normalise(topic: &str) -> anyhow::Result<&'static str> {
    let t = topic.strip_prefix(TOPIC_PREFIX).unwrap_or(topic);
    BUS_TOPICS.iter().copied().find(|b| *b == t).ok_or_else(|| {
        anyhow::anyhow!(
            "unknown topic '{topic}': use one of {}",
            BUS_TOPICS.join(", ")
        )
    })
}

/// The selected topics' messages, by topic, in publish order.
struct Recorded {
    by_topic: BTreeMap<&'static str, Vec<Msg>>,
    /// The file ended in a truncated tail.
    truncated: bool,
    /// The joint names the joint channels state (the Agile-PF names when none does).
    joint_names: JointNames,
}

fn read_topics(file: &Path, topics: &[&'static str]) -> anyhow::Result<Recorded> {
    let buf = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let stream =
        mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
            .with_context(|| format!("{} is not an MCAP file", file.display()))?;
    let mut out: BTreeMap<&'static str, Vec<Msg>> =
        topics.iter().map(|t| (*t, Vec::new())).collect();
    let mut truncated = false;
    let mut joint_names: Option<JointNames> = None;
    for m in stream {
        let Ok(m) = m else {
            truncated = true;
            break;
        };
        let Some(t) = m.channel.topic.strip_prefix(TOPIC_PREFIX) else {
            continue;
        };
        let Some(list) = out.iter_mut().find(|(k, _)| **k == t).map(|(_, v)| v) else {
            continue;
        };
        if joint_names.is_none() && (t == "joint_state" || t == "joint_command") {
            joint_names = recorded_joint_names(&m.channel.metadata)
                .map_err(|e| anyhow::anyhow!("{}: {}: {e}", file.display(), m.channel.topic))?;
        }
        let value: Value = serde_json::from_slice(&m.data).with_context(|| {
            format!(
                "{}: a message on {} is not JSON",
                file.display(),
                m.channel.topic
            )
        })?;
        let sample_ns = value["header"]["sample_time_ns"]
            .as_u64()
            .unwrap_or(m.log_time);
        list.push(Msg {
            sample_ns,
            publish_ns: m.publish_time,
            value,
        });
    }
    for list in out.values_mut() {
        list.sort_by_key(|m| m.publish_ns);
    }
    let joint_names = match joint_names {
        Some(n) => n,
        None => crate::topics::joint_names(None)?,
    };
    Ok(Recorded {
        by_topic: out,
        truncated,
        joint_names,
    })
}

fn num(v: &Value) -> f64 {
    match v {
        Value::Number(n) => n.as_f64().unwrap_or(f64::NAN),
        Value::Bool(b) => f64::from(u8::from(*b)),
        _ => f64::NAN,
    }
}

fn flatten(prefix: &str, v: &Value, out: &mut Vec<(String, f64)>) {
    match v {
        Value::Object(o) => {
            for (k, x) in o {
                flatten(&format!("{prefix}.{k}"), x, out);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                flatten(&format!("{prefix}.{i}"), x, out);
            }
        }
        Value::String(_) => {}
        other => out.push((prefix.to_string(), num(other))),
    }
}

/// Writes the CSV. `topics` empty means [`DEFAULT_TOPICS`].
pub fn export(file: &Path, topics: &[String], out: &Path) -> anyhow::Result<ExportSummary> {
    let w = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    export_to(file, topics, std::io::BufWriter::new(w))
        .with_context(|| format!("exporting to {}", out.display()))
}

/// The CSV [`export`] writes, as text (what `apf gap diagnose --data run.mcap` reads).
pub fn export_csv(file: &Path, topics: &[String]) -> anyhow::Result<(String, ExportSummary)> {
    let mut buf = Vec::new();
    let summary = export_to(file, topics, &mut buf)?;
    let text = String::from_utf8(buf).context("the export is not UTF-8")?;
    Ok((text, summary))
}

fn export_to<W: std::io::Write>(
    file: &Path,
    topics: &[String],
    mut w: W,
) -> anyhow::Result<ExportSummary> {
    let selected = selected_topics(topics)?;
    let recorded = read_topics(file, &selected)?;
    let data = &recorded.by_topic;
    let base = if selected.contains(&"joint_state") {
        "joint_state"
    } else {
        selected[0]
    };
    let held: Vec<&'static str> = selected.iter().copied().filter(|t| *t != base).collect();
    let mut cursor: BTreeMap<&str, usize> = held.iter().map(|t| (*t, 0usize)).collect();

    let mut columns: Option<Vec<String>> = None;
    let mut rows = 0usize;
    let mut t0 = None;
    for m in &data[base] {
        let t = m.sample_ns;
        let current = held_at(data, &held, &mut cursor, t);
        if current.len() < held.len() {
            continue;
        }
        let mut row: Vec<(String, f64)> = Vec::new();
        let start = *t0.get_or_insert(t);
        row.push(("t".into(), t.saturating_sub(start) as f64 / 1e9));
        // The joint topics' messages of this row: the base's own, or the held one.
        let of = |topic: &str| {
            if base == topic {
                Some(&m.value)
            } else {
                current.get(topic).copied()
            }
        };
        joint_columns(
            &recorded.joint_names,
            of("joint_state"),
            of("joint_command"),
            &mut row,
        );
        for topic in &selected {
            if *topic == "joint_state" || *topic == "joint_command" {
                continue;
            }
            let v = if *topic == base {
                &m.value
            } else {
                current[topic]
            };
            flatten(topic, v, &mut row);
        }
        let what = || format!("{}: a {base} message at {t} ns", file.display());
        write_row(&mut w, &mut columns, &row, what)?;
        rows += 1;
    }
    w.flush().context("writing the CSV")?;
    if rows == 0 {
        anyhow::bail!(
            "{}: no rows to export: {} has no message after every other selected topic ({}) \
             had one",
            file.display(),
            base,
            held.join(", ")
        );
    }
    Ok(ExportSummary {
        rows,
        columns: columns.unwrap_or_default(),
        truncated: recorded.truncated,
    })
}

/// Writes one row, after the header line (its column names, which every row must match) when
/// it is the first; `what` names the row's message in the error.
fn write_row<W: std::io::Write>(
    w: &mut W,
    columns: &mut Option<Vec<String>>,
    row: &[(String, f64)],
    what: impl Fn() -> String,
) -> anyhow::Result<()> {
    match columns {
        None => {
            let names: Vec<String> = row.iter().map(|(n, _)| n.clone()).collect();
            writeln!(w, "{}", names.join(","))?;
            *columns = Some(names);
        }
        Some(cols) if cols.len() != row.len() => anyhow::bail!(
            "{} has {} fields, the first had {}",
            what(),
            row.len(),
            cols.len()
        ),
        Some(_) => {}
    }
    let line: Vec<String> = row.iter().map(|(_, v)| format!("{v}")).collect();
    writeln!(w, "{}", line.join(","))?;
    Ok(())
}

/// `--topics` as bus topics, each once, in the order given ([`DEFAULT_TOPICS`] when none).
fn selected_topics(topics: &[String]) -> anyhow::Result<Vec<&'static str>> {
    let given: Vec<&str> = if topics.is_empty() {
        DEFAULT_TOPICS.to_vec()
    } else {
        topics
            .iter()
            .flat_map(|t| t.split(','))
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .collect()
    };
    let mut selected: Vec<&'static str> = Vec::new();
    for t in given {
        let t = normalise(t)?;
        if !selected.contains(&t) {
            selected.push(t);
        }
    }
    Ok(selected)
}

/// Each held topic's newest message published at or before `t` (a topic with none yet is
/// missing); `cursor` moves forward through each topic's list.
fn held_at<'a>(
    data: &'a BTreeMap<&'static str, Vec<Msg>>,
    held: &[&'static str],
    cursor: &mut BTreeMap<&str, usize>,
    t: u64,
) -> BTreeMap<&'static str, &'a Value> {
    let mut current = BTreeMap::new();
    for h in held {
        let list = &data[*h];
        let c = cursor.get_mut(h).expect("cursor per held topic");
        while *c < list.len() && list[*c].publish_ns <= t {
            *c += 1;
        }
        if *c > 0 {
            current.insert(*h, &list[*c - 1].value);
        }
    }
    current
}

/// Per joint: `<joint>.q_des` (with a command), `<joint>.q` and `<joint>.dq` (with a state),
/// `<joint>.tau` (with both: the command's PD law on the measured state, 0 when disabled).
fn joint_columns(
    names: &JointNames,
    state: Option<&Value>,
    cmd: Option<&Value>,
    row: &mut Vec<(String, f64)>,
) {
    for (j, name) in names.iter().enumerate() {
        let s = state.map(|s| &s["joints"][j]);
        let c = cmd.map(|c| &c["joints"][j]);
        if let Some(c) = c {
            row.push((format!("{name}.q_des"), num(&c["q_des_rad"])));
        }
        if let Some(s) = s {
            row.push((format!("{name}.q"), num(&s["q_rad"])));
            row.push((format!("{name}.dq"), num(&s["dq_rad_s"])));
        }
        if let (Some(c), Some(s), Some(cmd)) = (c, s, cmd) {
            let tau = if cmd["mode"].as_u64() == Some(0) {
                0.0
            } else {
                num(&c["kp_nm_rad"]) * (num(&c["q_des_rad"]) - num(&s["q_rad"]))
                    + num(&c["kd_nm_s_rad"]) * (num(&c["dq_des_rad_s"]) - num(&s["dq_rad_s"]))
                    + num(&c["tau_ff_nm"])
            };
            row.push((format!("{name}.tau"), tau));
        }
    }
}
