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
    /// A joint has `q_des` but not `q`.
    #[error("joint `{joint}` has a `{joint}.q_des` column but no `{joint}.{column}`")]
    MissingColumn {
        /// Joint name.
        joint: String,
        /// Missing column suffix.
        column: String,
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
    #[error("line {line}: t does not increase")]
    TimeNotIncreasing {
        /// Line number.
        line: usize,
    },
    /// Fewer than two data rows.
    #[error("fewer than two data rows")]
    TooShort,
}

fn unquote(s: &str) -> &str {
    let s = s.trim();
    s.strip_prefix('"')
        .and_then(|x| x.strip_suffix('"'))
        .unwrap_or(s)
}

impl Recording {
    /// Parse CSV text. Never panics.
    pub fn parse_csv(text: &str) -> Result<Self, CsvReadError> {
        let mut lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty());
        let (_, header) = lines.next().ok_or(CsvReadError::Empty)?;
        let cols: Vec<&str> = header.split(',').map(unquote).collect();
        for (i, c) in cols.iter().enumerate() {
            if cols[..i].contains(c) {
                return Err(CsvReadError::DuplicateColumn((*c).to_string()));
            }
        }
        let find = |name: &str| cols.iter().position(|c| *c == name);
        let t_col = find("t").ok_or(CsvReadError::MissingTime)?;
        struct Cols {
            name: String,
            q_des: usize,
            q: usize,
            dq: Option<usize>,
            tau: Option<usize>,
            dq_des: Option<usize>,
            tau_ff: Option<usize>,
        }
        let mut jcols = Vec::new();
        for c in &cols {
            if let Some(name) = c.strip_suffix(".q_des")
                && !name.is_empty()
            {
                let q = find(&format!("{name}.q")).ok_or_else(|| CsvReadError::MissingColumn {
                    joint: name.to_string(),
                    column: "q".into(),
                })?;
                jcols.push(Cols {
                    name: name.to_string(),
                    q_des: find(c).unwrap_or(0),
                    q,
                    dq: find(&format!("{name}.dq")),
                    tau: find(&format!("{name}.tau")),
                    dq_des: find(&format!("{name}.dq_des")),
                    tau_ff: find(&format!("{name}.tau_ff")),
                });
            }
        }
        if jcols.is_empty() {
            return Err(CsvReadError::NoJoints);
        }
        let mut t_s = Vec::new();
        let mut joints: Vec<JointSeries> = jcols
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
            .collect();
        let mut fields: Vec<&str> = Vec::with_capacity(cols.len());
        for (idx, line) in lines {
            let line_no = idx + 1;
            fields.clear();
            fields.extend(line.split(',').map(unquote));
            if fields.len() != cols.len() {
                return Err(CsvReadError::FieldCount {
                    line: line_no,
                    expected: cols.len(),
                    found: fields.len(),
                });
            }
            let num = |i: usize| -> Result<f64, CsvReadError> {
                fields[i]
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| CsvReadError::BadNumber {
                        line: line_no,
                        column: cols[i].to_string(),
                        text: fields[i].chars().take(40).collect(),
                    })
            };
            let t = num(t_col)?;
            if let Some(&last) = t_s.last()
                && t <= last
            {
                return Err(CsvReadError::TimeNotIncreasing { line: line_no });
            }
            t_s.push(t);
            for (c, j) in jcols.iter().zip(joints.iter_mut()) {
                j.q_des_rad.push(num(c.q_des)?);
                j.q_rad.push(num(c.q)?);
                if let (Some(i), Some(v)) = (c.dq, j.dq_rad_s.as_mut()) {
                    v.push(num(i)?);
                }
                for (col, v) in [
                    (c.tau, j.tau_nm.as_mut()),
                    (c.dq_des, j.dq_des_rad_s.as_mut()),
                    (c.tau_ff, j.tau_ff_nm.as_mut()),
                ] {
                    if let (Some(i), Some(v)) = (col, v) {
                        v.push(num(i)?);
                    }
                }
            }
        }
        if t_s.len() < 2 {
            return Err(CsvReadError::TooShort);
        }
        Ok(Recording { t_s, joints })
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
                column: "q".into()
            }
        );
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,1,2\n0.1,nan,2\n").unwrap_err();
        assert!(e.to_string().contains("line 3, column `a.q_des`"), "{e}");
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,1,2\n0,1,2\n").unwrap_err();
        assert_eq!(e, CsvReadError::TimeNotIncreasing { line: 3 });
        let e = Recording::parse_csv("t,a.q_des,a.q\n0,1\n").unwrap_err();
        assert!(matches!(e, CsvReadError::FieldCount { line: 2, .. }));
        assert_eq!(
            Recording::parse_csv("x,a.q\n").unwrap_err(),
            CsvReadError::MissingTime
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
