//! Recordings: the CSV that `apf log export` writes and `apf gap diagnose` reads.
//!
//! Header row; column `t` (seconds), then per joint `<joint>.q_des` and `<joint>.q` (rad),
//! optional `<joint>.dq` (rad/s) and `<joint>.tau` (N·m, commanded). Any joint names, any
//! column order; other columns are ignored.
//!
//! A drive commanded in MIT (impedance) mode, `τ = kp·(q_des − q) + kd·(dq_des − q̇) + τ_ff`,
//! also has its desired velocity `<joint>.dq_des` (rad/s) and feed-forward torque
//! `<joint>.tau_ff` (N·m): the other two fields of the command. A recording of a drive run on
//! torque alone has `tau_ff` with `kp = kd = 0` in its plant.
//!
//! A bad file is refused, never read without end: [`read_capped`] refuses a file larger than
//! its cap (checked on the file's length first, and again while reading, so a file that
//! grows meanwhile is still bounded), [`Recording::parse_csv_capped`] refuses more data rows
//! than its cap, and a time column that is not finite, outside ±[`MAX_TIME_S`] or not
//! strictly increasing is refused naming the line and the column; [`Recording::check_ticks`]
//! refuses a recording whose time span needs more PD ticks than its rows can justify (a jump
//! of the time column), which would otherwise keep a simulation stepping for ever.

use std::io::Read as _;
use std::path::Path;

/// Default cap on the size of a file the gap tool reads (`--max-file-bytes`): 1 GiB.
pub const DEFAULT_MAX_FILE_BYTES: u64 = 1 << 30;
/// Default cap on a recording's data rows (`--max-rows`): 5 million (2.8 h at 500 Hz).
pub const DEFAULT_MAX_ROWS: usize = 5_000_000;
/// Largest time value read, s (≈ 31 700 years): beyond it differences of times could overflow.
pub const MAX_TIME_S: f64 = 1e12;

/// `path` read whole, refused when larger than `max_bytes`: its length is checked before the
/// read, and the read itself stops after `max_bytes + 1` bytes (`Read::take`), so a file that
/// grows while it is read is still refused. `flag` is the option that raises the cap, named
/// in the error.
pub fn read_capped(path: &Path, max_bytes: u64, flag: &str) -> anyhow::Result<Vec<u8>> {
    use anyhow::Context as _;
    let too_big = |len: u64| {
        anyhow::anyhow!(
            "{}: {len} bytes or more, larger than the {max_bytes}-byte cap ({flag} raises it)",
            path.display()
        )
    };
    let file = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let len = file
        .metadata()
        .with_context(|| format!("reading {}", path.display()))?
        .len();
    if len > max_bytes {
        return Err(too_big(len));
    }
    let mut buf = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut buf)
        .with_context(|| format!("reading {}", path.display()))?;
    if buf.len() as u64 > max_bytes {
        return Err(too_big(buf.len() as u64));
    }
    Ok(buf)
}

/// [`read_capped`] as UTF-8 text.
pub fn read_text_capped(path: &Path, max_bytes: u64, flag: &str) -> anyhow::Result<String> {
    String::from_utf8(read_capped(path, max_bytes, flag)?)
        .map_err(|e| anyhow::anyhow!("{}: not UTF-8 text ({e})", path.display()))
}

/// One joint's columns.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSeries {
    /// Joint name (the column prefix).
    pub name: String,
    /// Desired angle, rad.
    pub q_des_rad: Vec<f64>,
    /// Recorded angle, rad.
    pub q_rad: Vec<f64>,
    /// Recorded velocity, rad/s, when logged.
    pub dq_rad_s: Option<Vec<f64>>,
    /// Commanded torque, N·m, when logged.
    pub tau_nm: Option<Vec<f64>>,
    /// Desired velocity of an MIT-mode command, rad/s, when logged (else 0).
    pub dq_des_rad_s: Option<Vec<f64>>,
    /// Feed-forward torque of an MIT-mode command, N·m, when logged (else 0).
    pub tau_ff_nm: Option<Vec<f64>>,
}

impl JointSeries {
    /// The joint's velocity per sample at times `t_s`: the logged `dq`, else the
    /// [`smoothed_derivative`] of the recorded angle (what block starts use).
    pub fn velocity(&self, t_s: &[f64]) -> Vec<f64> {
        self.dq_rad_s
            .clone()
            .unwrap_or_else(|| smoothed_derivative(t_s, &self.q_rad))
    }
}

/// A whole recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// Sample times, s, strictly increasing.
    pub t_s: Vec<f64>,
    /// Joints in column order of their `q_des`.
    pub joints: Vec<JointSeries>,
}

/// Why a CSV could not be read. Lines are 1-based, as an editor shows them.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CsvReadError {
    /// No header.
    #[error("empty file: no header row")]
    Empty,
    /// No `t` column.
    #[error("no `t` column in the header")]
    MissingTime,
    /// No `<joint>.q_des` column.
    #[error("no `<joint>.q_des` column in the header")]
    NoJoints,
    /// No `<joint>.tau` column where the joints are found by their commanded torque.
    #[error(
        "no `<joint>.tau` column in the header (a torque-input plant reads the commanded torque)"
    )]
    NoTorqueJoints,
    /// A joint has `q_des` (or, torque input, `tau`) but not `q`.
    #[error("joint `{joint}` has a `{joint}.{by}` column but no `{joint}.{column}`")]
    MissingColumn {
        /// Joint name.
        joint: String,
        /// Missing column suffix.
        column: String,
        /// The column suffix that made it a joint (`q_des` or `tau`).
        by: String,
    },
    /// Not CSV the reader can read (a quote left open, say).
    #[error("line {line}: not valid CSV ({why})")]
    Malformed {
        /// Line number.
        line: usize,
        /// What the CSV reader said.
        why: String,
    },
    /// Same column twice.
    #[error("column `{0}` appears twice")]
    DuplicateColumn(String),
    /// Wrong number of fields.
    #[error("line {line}: {found} fields, header has {expected}")]
    FieldCount {
        /// Line number.
        line: usize,
        /// Header field count.
        expected: usize,
        /// Fields on this line.
        found: usize,
    },
    /// A field that should be a finite number is not.
    #[error("line {line}, column `{column}`: `{text}` is not a finite number")]
    BadNumber {
        /// Line number.
        line: usize,
        /// Column name.
        column: String,
        /// The field.
        text: String,
    },
    /// Time does not increase.
    #[error(
        "line {line}, column `t`: {t:?} s is not after the previous row's {previous:?} s (time must increase)"
    )]
    TimeNotIncreasing {
        /// Line number.
        line: usize,
        /// The time on this line, s.
        t: f64,
        /// The time on the row before, s.
        previous: f64,
    },
    /// A time beyond ±[`MAX_TIME_S`].
    #[error("line {line}, column `t`: {t:?} s is outside ±1e12 s")]
    TimeOutOfRange {
        /// Line number.
        line: usize,
        /// The time, s.
        t: f64,
    },
    /// More data rows than the cap.
    #[error("line {line}: more than {max_rows} data rows, the cap (--max-rows raises it)")]
    TooManyRows {
        /// The line of the first row beyond the cap.
        line: usize,
        /// The cap.
        max_rows: usize,
    },
    /// Fewer than two data rows.
    #[error("fewer than two data rows")]
    TooShort,
}

/// A recording whose time span needs more PD ticks than its rows justify.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "data row {row}, column `t`: t jumps from {from_s:?} s to {to_s:?} s; the {rows} rows span {span_s:?} s, \
     {ticks:.3e} PD ticks at {rate_hz} Hz, more than {max_ticks_per_row} per row: is the time column corrupt?"
)]
pub struct TimeSpanError {
    /// The data row after the largest jump (1-based: the first row after the header is 1).
    pub row: usize,
    /// Time before the jump, s.
    pub from_s: f64,
    /// Time after it, s.
    pub to_s: f64,
    /// Data rows.
    pub rows: usize,
    /// First to last sample, s.
    pub span_s: f64,
    /// Ticks the span needs.
    pub ticks: f64,
    /// The PD rate, Hz.
    pub rate_hz: f64,
    /// The bound per row.
    pub max_ticks_per_row: u64,
}

/// Which columns make a joint: its desired angle (a position-commanded recording), or its
/// commanded torque (a torque-input recording, whose desired angle is optional).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointColumns {
    /// Every `<joint>.q_des` column is a joint (and needs `<joint>.q`).
    Desired,
    /// Every `<joint>.tau` column is a joint (and needs `<joint>.q`); a joint without
    /// `<joint>.q_des` gets its recorded angle there (not an input of a torque-input plant).
    Torque,
}

/// The column indices of one joint.
struct Cols {
    name: String,
    q_des: Option<usize>,
    q: usize,
    dq: Option<usize>,
    tau: Option<usize>,
    dq_des: Option<usize>,
    tau_ff: Option<usize>,
}

/// The joints of a header: per [`JointColumns`], each with its columns.
fn joint_columns(cols: &[String], by: JointColumns) -> Result<Vec<Cols>, CsvReadError> {
    let find = |name: &str| cols.iter().position(|c| c == name);
    let suffix = match by {
        JointColumns::Desired => ".q_des",
        JointColumns::Torque => ".tau",
    };
    let mut jcols = Vec::new();
    for c in cols {
        if let Some(name) = c.strip_suffix(suffix)
            && !name.is_empty()
        {
            let q = find(&format!("{name}.q")).ok_or_else(|| CsvReadError::MissingColumn {
                joint: name.to_string(),
                column: "q".into(),
                by: suffix[1..].to_string(),
            })?;
            jcols.push(Cols {
                name: name.to_string(),
                q_des: find(&format!("{name}.q_des")),
                q,
                dq: find(&format!("{name}.dq")),
                tau: find(&format!("{name}.tau")),
                dq_des: find(&format!("{name}.dq_des")),
                tau_ff: find(&format!("{name}.tau_ff")),
            });
        }
    }
    if jcols.is_empty() {
        return Err(match by {
            JointColumns::Desired => CsvReadError::NoJoints,
            JointColumns::Torque => CsvReadError::NoTorqueJoints,
        });
    }
    Ok(jcols)
}

/// Empty series for the joints of `jcols`.
fn empty_series(jcols: &[Cols]) -> Vec<JointSeries> {
    jcols
        .iter()
        .map(|c| JointSeries {
            name: c.name.clone(),
            q_des_rad: Vec::new(),
            q_rad: Vec::new(),
            dq_rad_s: c.dq.map(|_| Vec::new()),
            tau_nm: c.tau.map(|_| Vec::new()),
            dq_des_rad_s: c.dq_des.map(|_| Vec::new()),
            tau_ff_nm: c.tau_ff.map(|_| Vec::new()),
        })
        .collect()
}

/// The rows of a CSV text, as the `csv` crate reads them (quoted fields may hold commas,
/// fields are trimmed, blank lines skipped), each with its 1-based line.
struct Rows<'a> {
    text: &'a str,
    reader: csv::Reader<&'a [u8]>,
    record: csv::StringRecord,
}

impl<'a> Rows<'a> {
    fn new(text: &'a str) -> Self {
        let reader = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .trim(csv::Trim::All)
            .from_reader(text.as_bytes());
        Rows {
            text,
            reader,
            record: csv::StringRecord::new(),
        }
    }

    /// The editor line of a record at `p`: the reader counts from where it started looking,
    /// before the blank lines it skipped.
    fn line_of(&self, p: &csv::Position) -> usize {
        let rest = self.text.as_bytes().get(p.byte() as usize..).unwrap_or(&[]);
        let blank = rest
            .iter()
            .take_while(|b| b.is_ascii_whitespace())
            .filter(|b| **b == b'\n')
            .count();
        p.line() as usize + blank
    }

    /// The next row that is not blank, with its line; `None` at the end.
    fn next_row(&mut self) -> Result<Option<(usize, &csv::StringRecord)>, CsvReadError> {
        loop {
            let line = self.reader.position().line() as usize;
            match self.reader.read_record(&mut self.record) {
                Ok(false) => return Ok(None),
                Ok(true) => {}
                Err(e) => {
                    let line = e.position().map_or(line, |p| p.line() as usize);
                    return Err(CsvReadError::Malformed {
                        line,
                        why: e.to_string(),
                    });
                }
            }
            if self.record.iter().any(|f| !f.is_empty()) {
                let line = self.record.position().map_or(line, |p| self.line_of(p));
                return Ok(Some((line, &self.record)));
            }
        }
    }
}

/// The header row's column names, each once.
fn read_header(rows: &mut Rows<'_>) -> Result<Vec<String>, CsvReadError> {
    let cols: Vec<String> = match rows.next_row()? {
        Some((_, header)) => header.iter().map(str::to_string).collect(),
        None => return Err(CsvReadError::Empty),
    };
    for (i, c) in cols.iter().enumerate() {
        if cols[..i].contains(c) {
            return Err(CsvReadError::DuplicateColumn(c.clone()));
        }
    }
    Ok(cols)
}

/// One data row of a recording, its fields named by the header's columns.
struct Row<'r> {
    line: usize,
    fields: &'r csv::StringRecord,
    cols: &'r [String],
}

impl<'r> Row<'r> {
    /// The row at editor line `line`, refused unless it has a field per column.
    fn new(
        line: usize,
        fields: &'r csv::StringRecord,
        cols: &'r [String],
    ) -> Result<Self, CsvReadError> {
        if fields.len() != cols.len() {
            return Err(CsvReadError::FieldCount {
                line,
                expected: cols.len(),
                found: fields.len(),
            });
        }
        Ok(Row { line, fields, cols })
    }

    /// Field `i` as a finite number.
    fn num(&self, i: usize) -> Result<f64, CsvReadError> {
        let text = &self.fields[i];
        text.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| CsvReadError::BadNumber {
                line: self.line,
                column: self.cols[i].clone(),
                text: text.chars().take(40).collect(),
            })
    }

    /// The time in column `t_col`: within [`MAX_TIME_S`] and after the `previous` row's.
    fn time(&self, t_col: usize, previous: Option<f64>) -> Result<f64, CsvReadError> {
        let t = self.num(t_col)?;
        if t.abs() > MAX_TIME_S {
            return Err(CsvReadError::TimeOutOfRange { line: self.line, t });
        }
        if let Some(last) = previous
            && t <= last
        {
            return Err(CsvReadError::TimeNotIncreasing {
                line: self.line,
                t,
                previous: last,
            });
        }
        Ok(t)
    }

    /// Appends each joint's samples of this row (columns `jcols`) to its series in `joints`.
    fn push_joints(&self, jcols: &[Cols], joints: &mut [JointSeries]) -> Result<(), CsvReadError> {
        let num = |i: usize| self.num(i);
        for (c, j) in jcols.iter().zip(joints.iter_mut()) {
            let q = num(c.q)?;
            j.q_des_rad.push(c.q_des.map_or(Ok(q), num)?);
            j.q_rad.push(q);
            for (col, v) in [
                (c.dq, j.dq_rad_s.as_mut()),
                (c.tau, j.tau_nm.as_mut()),
                (c.dq_des, j.dq_des_rad_s.as_mut()),
                (c.tau_ff, j.tau_ff_nm.as_mut()),
            ] {
                if let (Some(i), Some(v)) = (col, v) {
                    v.push(num(i)?);
                }
            }
        }
        Ok(())
    }
}

impl Recording {
    /// Parse CSV text, at most [`DEFAULT_MAX_ROWS`] data rows. Never panics.
    pub fn parse_csv(text: &str) -> Result<Self, CsvReadError> {
        Self::parse_csv_capped(text, DEFAULT_MAX_ROWS)
    }

    /// Parse CSV text of at most `max_rows` data rows, a joint per `<joint>.q_des` column.
    /// Never panics.
    pub fn parse_csv_capped(text: &str, max_rows: usize) -> Result<Self, CsvReadError> {
        Self::parse_csv_with(text, max_rows, JointColumns::Desired)
    }

    /// Parse CSV text of at most `max_rows` data rows, the joints found `by` their desired
    /// angle or their commanded torque. Never panics.
    pub fn parse_csv_with(
        text: &str,
        max_rows: usize,
        by: JointColumns,
    ) -> Result<Self, CsvReadError> {
        let mut rows = Rows::new(text);
        let cols = read_header(&mut rows)?;
        let t_col = cols
            .iter()
            .position(|c| c == "t")
            .ok_or(CsvReadError::MissingTime)?;
        let jcols = joint_columns(&cols, by)?;
        let mut t_s = Vec::new();
        let mut joints = empty_series(&jcols);
        while let Some((line_no, fields)) = rows.next_row()? {
            if t_s.len() >= max_rows {
                return Err(CsvReadError::TooManyRows {
                    line: line_no,
                    max_rows,
                });
            }
            let row = Row::new(line_no, fields, &cols)?;
            let t = row.time(t_col, t_s.last().copied())?;
            t_s.push(t);
            row.push_joints(&jcols, &mut joints)?;
        }
        if t_s.len() < 2 {
            return Err(CsvReadError::TooShort);
        }
        Ok(Recording { t_s, joints })
    }

    /// Refuses a recording whose span, simulated at `rate_hz`, needs more than
    /// `max_ticks_per_row` PD ticks per data row: a simulation steps over the whole span, so a
    /// time column that jumps (a corrupt row, 1e300 s) would keep it stepping without end.
    /// Names the row of the largest jump.
    pub fn check_ticks(&self, rate_hz: f64, max_ticks_per_row: u64) -> Result<(), TimeSpanError> {
        let rows = self.t_s.len();
        let span_s = self.duration_s();
        let ticks = span_s * rate_hz;
        let bound = rows as f64 * max_ticks_per_row as f64;
        if ticks.is_finite() && ticks <= bound {
            return Ok(());
        }
        let (k, _) = self
            .t_s
            .windows(2)
            .enumerate()
            .map(|(k, w)| (k + 1, w[1] - w[0]))
            .fold(
                (1, f64::NEG_INFINITY),
                |best, x| if x.1 > best.1 { x } else { best },
            );
        Err(TimeSpanError {
            row: k + 1,
            from_s: self.t_s[k.saturating_sub(1)],
            to_s: self.t_s[k.min(rows - 1)],
            rows,
            span_s,
            ticks,
            rate_hz,
            max_ticks_per_row,
        })
    }

    /// Write as CSV in the same format.
    pub fn to_csv(&self) -> String {
        let mut s = String::from("t");
        for j in &self.joints {
            s.push_str(&format!(",{0}.q_des,{0}.q", j.name));
            if j.dq_rad_s.is_some() {
                s.push_str(&format!(",{}.dq", j.name));
            }
            if j.tau_nm.is_some() {
                s.push_str(&format!(",{}.tau", j.name));
            }
            if j.dq_des_rad_s.is_some() {
                s.push_str(&format!(",{}.dq_des", j.name));
            }
            if j.tau_ff_nm.is_some() {
                s.push_str(&format!(",{}.tau_ff", j.name));
            }
        }
        s.push('\n');
        for i in 0..self.t_s.len() {
            s.push_str(&format!("{:.6}", self.t_s[i]));
            for j in &self.joints {
                s.push_str(&format!(",{:.7},{:.7}", j.q_des_rad[i], j.q_rad[i]));
                if let Some(v) = &j.dq_rad_s {
                    s.push_str(&format!(",{:.5}", v[i]));
                }
                for v in [&j.tau_nm, &j.dq_des_rad_s, &j.tau_ff_nm]
                    .into_iter()
                    .flatten()
                {
                    s.push_str(&format!(",{:.5}", v[i]));
                }
            }
            s.push('\n');
        }
        s
    }

    /// The joint with this name.
    pub fn joint(&self, name: &str) -> Option<&JointSeries> {
        self.joints.iter().find(|j| j.name == name)
    }

    /// Duration from first to last sample, s.
    pub fn duration_s(&self) -> f64 {
        self.t_s.last().copied().unwrap_or(0.0) - self.t_s.first().copied().unwrap_or(0.0)
    }
}

/// Velocity estimate from recorded angles: local linear regression over ±3 samples
/// (a Savitzky–Golay slope), which keeps encoder noise from dominating.
pub fn smoothed_derivative(t_s: &[f64], q: &[f64]) -> Vec<f64> {
    let n = q.len();
    let half = 3usize;
    (0..n)
        .map(|i| {
            let a = i.saturating_sub(half);
            let b = (i + half + 1).min(n);
            let k = (b - a) as f64;
            if b - a < 2 {
                return 0.0;
            }
            let tm = t_s[a..b].iter().sum::<f64>() / k;
            let qm = q[a..b].iter().sum::<f64>() / k;
            let mut num = 0.0;
            let mut den = 0.0;
            for j in a..b {
                num += (t_s[j] - tm) * (q[j] - qm);
                den += (t_s[j] - tm).powi(2);
            }
            if den > 0.0 { num / den } else { 0.0 }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const CSV: &str = "t,l_knee.q_des,extra,l_knee.q,r_knee.q,r_knee.q_des,r_knee.tau,r_knee.tau_ff,r_knee.dq_des\n\
         0.0,0.1,x,0.0,0.5,0.6,1.0,0.25,-1.5\n\
         0.005,0.2,y,0.1,0.55,0.65,2.0,0.5,1.5\n";

    #[test]
    fn reads_any_order_and_optional_columns() {
        let r = Recording::parse_csv(CSV).unwrap();
        assert_eq!(r.t_s, vec![0.0, 0.005]);
        assert_eq!(r.joints.len(), 2);
        let k = r.joint("l_knee").unwrap();
        assert_eq!(k.q_des_rad, vec![0.1, 0.2]);
        assert_eq!(k.q_rad, vec![0.0, 0.1]);
        assert!(k.dq_rad_s.is_none() && k.tau_nm.is_none());
        let rk = r.joint("r_knee").unwrap();
        assert_eq!(rk.q_des_rad, vec![0.6, 0.65]);
        assert_eq!(rk.tau_nm.as_deref(), Some(&[1.0, 2.0][..]));
        assert_eq!(rk.tau_ff_nm.as_deref(), Some(&[0.25, 0.5][..]));
        assert_eq!(rk.dq_des_rad_s.as_deref(), Some(&[-1.5, 1.5][..]));
        assert!(k.tau_ff_nm.is_none() && k.dq_des_rad_s.is_none());
    }

    #[test]
    fn quoted_fields_may_hold_commas() {
        // A quoted header naming a column with a comma in it, and quoted numbers.
        let csv = "t,\"note, free text\",a.q_des,\"a.q\"\n\
                   0.0,\"x, y\",1.5,\" 2.5 \"\n\
                   0.1,\"\",1.0,\"3.0\"\n";
        let r = Recording::parse_csv(csv).unwrap();
        assert_eq!(r.t_s, vec![0.0, 0.1]);
        let a = r.joint("a").unwrap();
        assert_eq!(
            (a.q_des_rad.clone(), a.q_rad.clone()),
            (vec![1.5, 1.0], vec![2.5, 3.0])
        );
        // Split on every comma, the quoted one would shift the fields.
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,\"1,5\",2\n0.1,1,2\n").unwrap_err();
        assert!(
            e.to_string().contains("line 2, column `a.q_des`: `1,5`"),
            "{e}"
        );
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,1,2\n\n0.1,\"1,2\n").unwrap_err();
        assert!(matches!(e, CsvReadError::FieldCount { line: 4, .. }), "{e}");
    }

    #[test]
    fn torque_input_joints_are_found_by_their_torque_column() {
        let csv = "t,s.q,s.dq,s.tau,e.q,e.tau,other.q\n0,0.1,0.0,0.5,0.2,-0.5,9\n0.01,0.11,1.0,0.6,0.21,-0.4,9\n";
        let r = Recording::parse_csv_with(csv, 10, JointColumns::Torque).unwrap();
        let names: Vec<&str> = r.joints.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, ["s", "e"]);
        let s = r.joint("s").unwrap();
        assert_eq!(s.tau_nm.as_deref(), Some(&[0.5, 0.6][..]));
        // No desired angle: the recorded one stands in (a torque-input plant does not read it).
        assert_eq!(s.q_des_rad, s.q_rad);
        assert_eq!(
            Recording::parse_csv(csv).unwrap_err(),
            CsvReadError::NoJoints
        );
        let e = Recording::parse_csv_with("t,a.tau\n0,1\n0.1,1\n", 10, JointColumns::Torque)
            .unwrap_err();
        assert!(e.to_string().contains("`a.tau` column but no `a.q`"), "{e}");
        let e =
            Recording::parse_csv_with("t,a.q\n0,1\n0.1,1\n", 10, JointColumns::Torque).unwrap_err();
        assert_eq!(e, CsvReadError::NoTorqueJoints);
    }

    #[test]
    fn round_trips() {
        let r = Recording::parse_csv(CSV).unwrap();
        let back = Recording::parse_csv(&r.to_csv()).unwrap();
        assert_eq!(r, back);
    }

    #[test]
    fn errors_name_line_and_column() {
        let e = Recording::parse_csv("t,a.q_des\n0,1\n").unwrap_err();
        assert_eq!(
            e,
            CsvReadError::MissingColumn {
                joint: "a".into(),
                column: "q".into(),
                by: "q_des".into()
            }
        );
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,1,2\n0.1,nan,2\n").unwrap_err();
        assert!(e.to_string().contains("line 3, column `a.q_des`"), "{e}");
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,1,2\n0,1,2\n").unwrap_err();
        assert_eq!(
            e,
            CsvReadError::TimeNotIncreasing {
                line: 3,
                t: 0.0,
                previous: 0.0
            }
        );
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,1\n").unwrap_err();
        assert!(matches!(e, CsvReadError::FieldCount { line: 2, .. }));
        assert_eq!(
            Recording::parse_csv("x,a.q\n").unwrap_err(),
            CsvReadError::MissingTime
        );
    }

    #[test]
    fn bad_time_is_refused_naming_the_line_and_the_column() {
        for (t, says) in [
            ("nan", "line 3, column `t`: `nan` is not a finite number"),
            ("inf", "line 3, column `t`: `inf` is not a finite number"),
            ("1e300", "line 3, column `t`: 1e300 s is outside"),
            (
                "-0.5",
                "line 3, column `t`: -0.5 s is not after the previous row's 0.0 s",
            ),
        ] {
            let e = Recording::parse_csv(&format!("t,a.q_des,a.q\n0,1,2\n{t},1,2\n0.2,1,2\n"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(says), "{t}: {e}");
        }
    }

    #[test]
    fn rows_beyond_the_cap_are_refused() {
        let csv = "t,a.q_des,a.q\n0,1,2\n0.1,1,2\n0.2,1,2\n";
        assert!(Recording::parse_csv_capped(csv, 3).is_ok());
        let e = Recording::parse_csv_capped(csv, 2).unwrap_err();
        assert_eq!(
            e,
            CsvReadError::TooManyRows {
                line: 4,
                max_rows: 2
            }
        );
        assert!(e.to_string().contains("--max-rows"), "{e}");
    }

    #[test]
    fn a_time_jump_beyond_the_ticks_its_rows_justify_is_refused_naming_the_row() {
        let r = Recording::parse_csv("t,a.q_des,a.q\n0,1,2\n0.002,1,2\n1e6,1,2\n1000000.002,1,2\n")
            .unwrap();
        let e = r.check_ticks(500.0, 1000).unwrap_err();
        assert_eq!((e.row, e.from_s, e.to_s, e.rows), (3, 0.002, 1e6, 4));
        assert!(e.to_string().contains("data row 3, column `t`"), "{e}");
        // A steady recording passes, as does a gap its rows can carry.
        let ok = Recording::parse_csv("t,a.q_des,a.q\n0,1,2\n0.002,1,2\n1.0,1,2\n").unwrap();
        assert!(ok.check_ticks(500.0, 1000).is_ok());
    }

    #[test]
    fn files_beyond_the_cap_are_refused_naming_the_cap_and_its_flag() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.csv");
        std::fs::write(&path, vec![b'x'; 2000]).unwrap();
        assert_eq!(
            read_capped(&path, 2000, "--max-file-bytes").unwrap().len(),
            2000
        );
        let e = read_capped(&path, 1999, "--max-file-bytes")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("big.csv") && e.contains("1999-byte cap") && e.contains("--max-file-bytes"),
            "{e}"
        );
    }

    #[test]
    fn derivative_of_a_line_is_its_slope() {
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.005).collect();
        let q: Vec<f64> = t.iter().map(|t| 2.0 * t - 1.0).collect();
        for d in smoothed_derivative(&t, &q) {
            assert!((d - 2.0).abs() < 1e-9);
        }
    }

    proptest! {
        #[test]
        fn never_panics_on_arbitrary_text(s in "\\PC{0,300}") {
            let _ = Recording::parse_csv(&s);
        }

        #[test]
        fn never_panics_on_csv_like_text(
            rows in proptest::collection::vec(
                proptest::collection::vec("(-?[0-9]{0,3}(\\.[0-9]{0,3})?|nan|inf|x|)", 0..5), 0..6)
        ) {
            let mut s = String::from("t,j.q_des,j.q,j.dq\n");
            for r in rows {
                s.push_str(&r.join(","));
                s.push('\n');
            }
            let _ = Recording::parse_csv(&s);
        }
    }
}
