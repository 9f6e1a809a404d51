//! The HTML report: one self-contained page with inline SVG plots (no scripts, no network).
//! Per joint: a time overlay (desired, real, nominal, corrected) where the nominal error is
//! largest, the error over the whole recording with held-out blocks shaded, Bode-style gain
//! and phase per band, and the error by regime.

use std::fmt::Write;

use crate::data::Recording;
use crate::diagnose::{Diagnosis, JointDiagnosis, worst_band, worst_regime};

const REAL: &str = "#111111";
const NOMINAL: &str = "#d62728";
const CORRECTED: &str = "#1f77b4";
const DESIRED: &str = "#999999";

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A plot area with linear or log-x axes.
struct Axes {
    w: f64,
    h: f64,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    logx: bool,
    svg: String,
}

const ML: f64 = 58.0;
const MR: f64 = 12.0;
const MT: f64 = 36.0;
const MB: f64 = 34.0;

fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).abs().max(1e-12);
    let raw = span / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= n as f64)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + 1e-9 * span {
        out.push(if t.abs() < 1e-12 * span { 0.0 } else { t });
        t += step;
    }
    out
}

/// Labels for a row of ticks, all with the same number of decimals (the fewest that show
/// every tick exactly), so an axis reads 0.0, 0.2, 0.4 rather than 0, 0.200, 0.400.
fn fmt_ticks(ticks: &[f64]) -> Vec<String> {
    let scale = ticks.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    let exact = |d: usize| {
        let k = 10f64.powi(d as i32);
        ticks
            .iter()
            .all(|t| ((t * k).round() / k - t).abs() <= 1e-9 * scale.max(1e-300))
    };
    match (0..=6).find(|&d| exact(d)) {
        Some(d) => ticks
            .iter()
            // `+ 0.0` turns −0 into 0.
            .map(|t| format!("{:.*}", d, t + 0.0))
            .collect(),
        None => ticks.iter().map(|t| format!("{t:.1e}")).collect(),
    }
}

impl Axes {
    #[allow(clippy::too_many_arguments)] // a plot has this many parts
    fn new(
        w: f64,
        h: f64,
        x: (f64, f64),
        y: (f64, f64),
        logx: bool,
        title: &str,
        xl: &str,
        yl: &str,
    ) -> Self {
        let (mut y0, mut y1) = y;
        if (y1 - y0).abs() < 1e-12 {
            y0 -= 1.0;
            y1 += 1.0;
        }
        let mut a = Axes {
            w,
            h,
            x0: x.0,
            x1: if x.1 > x.0 { x.1 } else { x.0 + 1.0 },
            y0,
            y1,
            logx,
            svg: String::new(),
        };
        a.frame(title);
        a.x_ticks(xl);
        a.y_ticks();
        a.axis_labels(xl, yl);
        a
    }

    /// The white page, the title and the plot's frame.
    fn frame(&mut self, title: &str) {
        let (w, h) = (self.w, self.h);
        let _ = write!(
            self.svg,
            "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' viewBox='0 0 {w} {h}' \
             font-family='sans-serif' font-size='11'><rect width='{w}' height='{h}' fill='white'/>\
             <text x='{}' y='14' text-anchor='middle' font-size='12' font-weight='bold'>{}</text>",
            w / 2.0,
            esc(title)
        );
        let (px0, px1, py0, py1) = (ML, w - MR, h - MB, MT);
        let _ = write!(
            self.svg,
            "<rect x='{px0}' y='{py1}' width='{}' height='{}' fill='none' stroke='#444'/>",
            px1 - px0,
            py0 - py1
        );
    }

    /// The x grid lines and tick labels (none without an x label; fixed ticks on a log axis).
    fn x_ticks(&mut self, xl: &str) {
        let logx = self.logx;
        let (py0, py1) = (self.h - MB, MT);
        let xt: Vec<f64> = if xl.is_empty() {
            Vec::new()
        } else if logx {
            [0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0, 7.0, 10.0]
                .into_iter()
                .filter(|v| *v >= self.x0 && *v <= self.x1)
                .collect()
        } else {
            nice_ticks(self.x0, self.x1, 6)
        };
        let labels = if logx {
            // Log ticks each take their own fewest decimals: 0.3, 0.5, 1, 2.
            xt.iter().map(|t| fmt_ticks(&[*t]).remove(0)).collect()
        } else {
            fmt_ticks(&xt)
        };
        for (t, label) in xt.into_iter().zip(labels) {
            let x = self.px(t);
            let _ = write!(
                self.svg,
                "<line x1='{x:.1}' y1='{py0}' x2='{x:.1}' y2='{py1}' stroke='#eee'/>\
                 <text x='{x:.1}' y='{}' text-anchor='middle'>{}</text>",
                py0 + 14.0,
                label
            );
        }
    }

    /// The y grid lines and tick labels.
    fn y_ticks(&mut self) {
        let (px0, px1) = (ML, self.w - MR);
        let yt = nice_ticks(self.y0, self.y1, 5);
        for (t, label) in yt.iter().zip(fmt_ticks(&yt)) {
            let y = self.py(*t);
            let _ = write!(
                self.svg,
                "<line x1='{px0}' y1='{y:.1}' x2='{px1}' y2='{y:.1}' stroke='#eee'/>\
                 <text x='{}' y='{:.1}' text-anchor='end'>{}</text>",
                px0 - 4.0,
                y + 4.0,
                label
            );
        }
    }

    /// The axes' labels, under the x axis and along the y axis.
    fn axis_labels(&mut self, xl: &str, yl: &str) {
        let h = self.h;
        let (px0, px1, py0, py1) = (ML, self.w - MR, self.h - MB, MT);
        let _ = write!(
            self.svg,
            "<text x='{}' y='{}' text-anchor='middle'>{}</text>\
             <text x='12' y='{}' text-anchor='middle' transform='rotate(-90 12 {})'>{}</text>",
            (px0 + px1) / 2.0,
            h - 4.0,
            esc(xl),
            (py0 + py1) / 2.0,
            (py0 + py1) / 2.0,
            esc(yl)
        );
    }

    fn px(&self, x: f64) -> f64 {
        let f = if self.logx {
            (x.max(1e-9).ln() - self.x0.ln()) / (self.x1.ln() - self.x0.ln())
        } else {
            (x - self.x0) / (self.x1 - self.x0)
        };
        ML + f * (self.w - ML - MR)
    }

    fn py(&self, y: f64) -> f64 {
        let f = (y - self.y0) / (self.y1 - self.y0);
        (self.h - MB) - f * (self.h - MB - MT)
    }

    fn line(&mut self, xs: &[f64], ys: &[f64], color: &str, width: f64, dash: bool) {
        let mut pts = String::new();
        for (x, y) in xs.iter().zip(ys) {
            let yc = y.clamp(self.y0, self.y1);
            let _ = write!(pts, "{:.1},{:.1} ", self.px(*x), self.py(yc));
        }
        let _ = write!(
            self.svg,
            "<polyline points='{pts}' fill='none' stroke='{color}' stroke-width='{width}'{}/>",
            if dash { " stroke-dasharray='4 3'" } else { "" }
        );
    }

    fn marker(&mut self, x: f64, y: f64, color: &str, shape: u8) {
        let (cx, cy) = (self.px(x), self.py(y.clamp(self.y0, self.y1)));
        let _ = match shape {
            0 => write!(
                self.svg,
                "<circle cx='{cx:.1}' cy='{cy:.1}' r='4' fill='{color}'/>"
            ),
            1 => write!(
                self.svg,
                "<rect x='{:.1}' y='{:.1}' width='7' height='7' fill='none' stroke='{color}' stroke-width='1.5'/>",
                cx - 3.5,
                cy - 3.5
            ),
            _ => write!(
                self.svg,
                "<path d='M{:.1},{:.1} l4,7 h-8 z' fill='none' stroke='{color}' stroke-width='1.5'/>",
                cx,
                cy - 4.0
            ),
        };
    }

    fn shade(&mut self, x0: f64, x1: f64) {
        let (a, b) = (self.px(x0), self.px(x1));
        let _ = write!(
            self.svg,
            "<rect x='{a:.1}' y='{MT}' width='{:.1}' height='{:.1}' fill='#f3e9c6'/>",
            (b - a).max(0.5),
            self.h - MT - MB
        );
    }

    fn legend(&mut self, items: &[(&str, &str)]) {
        let mut x = ML + 8.0;
        for (label, color) in items {
            let _ = write!(
                self.svg,
                "<line x1='{x}' y1='{}' x2='{}' y2='{}' stroke='{color}' stroke-width='3'/>\
                 <text x='{}' y='{}'>{}</text>",
                MT - 9.0,
                x + 16.0,
                MT - 9.0,
                x + 20.0,
                MT - 5.0,
                esc(label)
            );
            x += 28.0 + 6.5 * label.len() as f64;
        }
    }

    fn finish(mut self) -> String {
        self.svg.push_str("</svg>");
        self.svg
    }
}

fn range_of(series: &[&[f64]]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for s in series {
        for v in s.iter() {
            lo = lo.min(*v);
            hi = hi.max(*v);
        }
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = 0.06 * (hi - lo).max(1e-6);
    (lo - pad, hi + pad)
}

fn overlay(j: &JointDiagnosis, ji: usize, recs: &[&Recording], d: &Diagnosis) -> String {
    // Window: 3 s around the largest smoothed nominal error, in the first recording.
    let r = recs[0];
    let s = &r.joints[ji];
    let tr = &j.traces[0];
    let n = r.t_s.len();
    let err: Vec<f64> = (0..n).map(|i| (s.q_rad[i] - tr.nominal[i]).abs()).collect();
    let k = 20.min(n);
    let mut best = (0, 0.0);
    let mut acc: f64 = err[..k].iter().sum();
    for i in k..n {
        acc += err[i] - err[i - k];
        if acc > best.1 {
            best = (i - k / 2, acc);
        }
    }
    let dt = r.duration_s() / (n - 1) as f64;
    let half = (1.5 / dt) as usize;
    let a = best.0.saturating_sub(half);
    let b = (a + 2 * half).min(n);
    let t = &r.t_s[a..b];
    let yr = range_of(&[
        &s.q_des_rad[a..b],
        &s.q_rad[a..b],
        &tr.nominal[a..b],
        &tr.corrected[a..b],
    ]);
    let held = d
        .blocks
        .iter()
        .any(|u| u.heldout && u.block.rec == 0 && u.block.start <= best.0 && best.0 < u.block.end);
    let mut ax = Axes::new(
        620.0,
        260.0,
        (t[0], t[t.len() - 1]),
        yr,
        false,
        &format!(
            "{}: time overlay where the nominal error is largest{}",
            j.name,
            if held { " (held-out block)" } else { "" }
        ),
        "t [s]",
        "q [rad]",
    );
    ax.line(t, &s.q_des_rad[a..b], DESIRED, 1.2, true);
    ax.line(t, &s.q_rad[a..b], REAL, 2.6, false);
    ax.line(t, &tr.nominal[a..b], NOMINAL, 1.4, false);
    ax.line(t, &tr.corrected[a..b], CORRECTED, 1.4, true);
    ax.legend(&[
        ("desired", DESIRED),
        ("real", REAL),
        ("nominal", NOMINAL),
        ("corrected", CORRECTED),
    ]);
    ax.finish()
}

fn error_strip(j: &JointDiagnosis, ji: usize, recs: &[&Recording], d: &Diagnosis) -> String {
    let mut out = String::new();
    for (ri, r) in recs.iter().enumerate() {
        let s = &r
            .joints
            .iter()
            .find(|x| x.name == j.name)
            .unwrap_or(&r.joints[ji]);
        let tr = &j.traces[ri];
        let n = r.t_s.len();
        // Decimate to ~600 points: RMS per bucket.
        let bucket = (n / 600).max(1);
        let mut ts = Vec::new();
        let mut en = Vec::new();
        let mut ec = Vec::new();
        let mut i = 0;
        while i < n {
            let e = (i + bucket).min(n);
            let k = (e - i) as f64;
            ts.push(r.t_s[(i + e) / 2]);
            en.push(
                ((i..e)
                    .map(|x| (s.q_rad[x] - tr.nominal[x]).powi(2))
                    .sum::<f64>()
                    / k)
                    .sqrt(),
            );
            ec.push(
                ((i..e)
                    .map(|x| (s.q_rad[x] - tr.corrected[x]).powi(2))
                    .sum::<f64>()
                    / k)
                    .sqrt(),
            );
            i = e;
        }
        let top = en.iter().chain(&ec).cloned().fold(0.0, f64::max) * 1.1;
        let mut ax = Axes::new(
            620.0,
            200.0,
            (r.t_s[0], r.t_s[n - 1]),
            (0.0, top.max(1e-6)),
            false,
            &format!(
                "{}: error over the {}",
                j.name,
                if ri > 0 {
                    "held-out recording"
                } else if d.blocks.iter().any(|u| u.heldout && u.block.rec == ri) {
                    "fit recording (shaded: held-out blocks)"
                } else {
                    "fit recording"
                }
            ),
            "t [s]",
            "|error| [rad]",
        );
        for bl in d.blocks.iter().filter(|u| u.heldout).map(|u| &u.block) {
            if bl.rec == ri {
                ax.shade(r.t_s[bl.start], r.t_s[bl.end - 1]);
            }
        }
        ax.line(&ts, &en, NOMINAL, 1.2, false);
        ax.line(&ts, &ec, CORRECTED, 1.2, false);
        ax.legend(&[("nominal", NOMINAL), ("corrected", CORRECTED)]);
        out.push_str(&ax.finish());
    }
    out
}

fn bode(j: &JointDiagnosis) -> String {
    if j.bands.is_empty() {
        return "<p>No sine or chirp windows found: no frequency response.</p>".into();
    }
    let f: Vec<f64> = j.bands.iter().map(|b| b.freq_hz).collect();
    let fx = (
        (f.iter().cloned().fold(f64::INFINITY, f64::min) * 0.8).max(0.2),
        f.iter().cloned().fold(0.0, f64::max) * 1.25,
    );
    let series: Vec<(usize, &str, &str)> = vec![
        (0, "real", REAL),
        (1, "nominal", NOMINAL),
        (2, "corrected", CORRECTED),
    ];
    let gains: Vec<Vec<f64>> = series
        .iter()
        .map(|(k, ..)| j.bands.iter().map(|b| b.response[*k].gain_db()).collect())
        .collect();
    let phases: Vec<Vec<f64>> = series
        .iter()
        .map(|(k, ..)| j.bands.iter().map(|b| b.response[*k].phase_deg()).collect())
        .collect();
    let gr = range_of(&gains.iter().map(|v| v.as_slice()).collect::<Vec<_>>());
    let pr = range_of(&phases.iter().map(|v| v.as_slice()).collect::<Vec<_>>());
    let mut out = String::new();
    for (title, yl, data, yr) in [
        ("gain q/q_des per band", "gain [dB]", &gains, gr),
        ("phase q/q_des per band", "phase [deg]", &phases, pr),
    ] {
        let mut ax = Axes::new(
            305.0,
            230.0,
            fx,
            yr,
            true,
            &format!("{}: {title}", j.name),
            "f [Hz]",
            yl,
        );
        for (si, (_, _, color)) in series.iter().enumerate() {
            ax.line(&f, &data[si], color, 1.0, si == 0);
            for (x, y) in f.iter().zip(&data[si]) {
                ax.marker(*x, *y, color, si as u8);
            }
        }
        ax.legend(&[
            ("real", REAL),
            ("nominal", NOMINAL),
            ("corrected", CORRECTED),
        ]);
        out.push_str(&ax.finish());
    }
    out
}

fn regimes(j: &JointDiagnosis) -> String {
    let rows: Vec<(&str, f64, f64, f64)> = j
        .regimes
        .iter()
        .filter(|r| r.fraction > 0.0)
        .map(|r| (r.regime.short_label(), r.fraction, r.nominal, r.corrected))
        .collect();
    if rows.is_empty() {
        return String::new();
    }
    let top = rows.iter().map(|r| r.2.max(r.3)).fold(0.0, f64::max) * 1.15;
    let w = 320.0;
    let h = 230.0;
    let mut ax = Axes::new(
        w,
        h,
        (0.0, rows.len() as f64),
        (0.0, top.max(1e-6)),
        false,
        &format!("{}: rms error by regime (all data)", j.name),
        "",
        "rms [rad]",
    );
    // Replace numeric x ticks with labels: draw bars and names.
    for (i, (label, frac, rn, rc)) in rows.iter().enumerate() {
        let x0 = ax.px(i as f64 + 0.15);
        let x1 = ax.px(i as f64 + 0.5);
        let x2 = ax.px(i as f64 + 0.85);
        let base = ax.py(0.0);
        let _ = write!(
            ax.svg,
            "<rect x='{x0:.1}' y='{:.1}' width='{:.1}' height='{:.1}' fill='{NOMINAL}'/>\
             <rect x='{x1:.1}' y='{:.1}' width='{:.1}' height='{:.1}' fill='{CORRECTED}'/>\
             <rect x='{x0:.1}' y='{:.1}' width='{:.1}' height='14' fill='white'/>\
             <text x='{:.1}' y='{:.1}' text-anchor='middle' font-size='10'>{}</text>\
             <text x='{:.1}' y='{:.1}' text-anchor='middle' font-size='9'>{:.0}%</text>",
            ax.py(*rn),
            x1 - x0,
            base - ax.py(*rn),
            ax.py(*rc),
            x2 - x1,
            base - ax.py(*rc),
            base + 1.0,
            x2 - x0,
            (x0 + x2) / 2.0,
            base + 12.0,
            esc(label),
            (x0 + x2) / 2.0,
            base + 23.0,
            100.0 * frac
        );
    }
    ax.legend(&[("nominal", NOMINAL), ("corrected", CORRECTED)]);
    ax.finish()
}

/// Render the whole report.
pub fn render(d: &Diagnosis, recs: &[&Recording]) -> String {
    let mut h = String::new();
    head(&mut h, d);
    progression_table(&mut h, d);
    effects_table(&mut h, d);
    aligned_table(&mut h, d);
    joints_table(&mut h, d);
    for (ji, j) in d.joints.iter().enumerate() {
        joint_section(&mut h, j, ji, recs, d);
    }
    h.push_str("</body></html>");
    h
}

/// The page head and style, the title and the summary line.
fn head(h: &mut String, d: &Diagnosis) {
    h.push_str(
        "<!doctype html><html><head><meta charset='utf-8'><title>Sim-to-real gap report</title>\
         <style>body{font-family:sans-serif;max-width:1300px;margin:1em auto;color:#222}\
         table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:3px 7px;\
         font-size:13px;text-align:left}th{background:#f4f4f4}svg{margin:4px}\
         .joint{border-top:2px solid #888;margin-top:1.5em}</style></head><body>",
    );
    let _ = write!(
        h,
        "<h1>Sim-to-real gap report</h1><p><b>{}</b></p><p>{}. Data roles: {}. Held-out rms \
         over all joints: nominal {:.5} rad, corrected {:.5} rad ({:.0}% smaller).</p>",
        esc(&d.summary()),
        esc(&d.heldout.describe()),
        esc(&crate::diagnose::roles_text(&d.blocks)),
        d.heldout_rms.before,
        d.heldout_rms.after,
        100.0 * d.heldout_rms.reduction()
    );
}

/// The held-out RMS over all joints, stage by stage.
fn progression_table(h: &mut String, d: &Diagnosis) {
    h.push_str(
        "<h2>Held-out rms over all joints, step by step</h2><table><tr><th>model</th>\
         <th>joints</th><th>block-wise [rad]</th><th>free-run [rad]</th></tr>",
    );
    for st in &d.progression {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{:.5}</td><td>{:.5}</td></tr>",
            esc(&st.label),
            esc(&st.joints.join(", ")),
            st.heldout_rms,
            st.heldout_rms_free_run
        );
    }
    h.push_str(
        "</table><p>Block-wise: each block simulated from its own first recorded sample, as \
         the fit is scored. Free-run: each recording simulated once from its first sample, as \
         a training simulator runs. <i>aligned (refit)</i>: the ranged parameters as the \
         effects' refit left them, every effect out. A row with an effect is the corrected \
         model with the effects below it taken out. The report's <code>models</code> lists \
         every model a row scores.</p>",
    );
}

/// The effects found, main cause first.
fn effects_table(h: &mut String, d: &Diagnosis) {
    h.push_str("<h2>Effects (main cause first)</h2>");
    if d.effects.is_empty() {
        h.push_str("<p>No effect in the library explains the gap meaningfully.</p>");
    } else {
        h.push_str("<table><tr><th>effect</th><th>joints</th><th>value</th><th>95 % interval</th><th>not named within</th><th>fit rms before → after [rad]</th><th>held-out rms before → after [rad]</th><th>gap above noise removed</th><th>fit as well by</th></tr>");
        for e in &d.effects {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{} = {:.5} {}</td><td>{:.5} – {:.5}</td><td>{:.5} – {:.5} ({})</td><td>{:.5} → {:.5}</td><td>{:.5} → {:.5}</td><td>{:.0} %</td><td>{}</td></tr>",
                e.effect.name(),
                esc(&e.joints.join(", ")),
                e.effect.key().as_str(),
                e.value,
                e.effect.key().unit(),
                e.interval95.0,
                e.interval95.1,
                e.tolerance_interval.0,
                e.tolerance_interval.1,
                esc(&e.tolerance_rule),
                e.fit_rms.before,
                e.fit_rms.after,
                e.heldout_rms.before,
                e.heldout_rms.after,
                100.0 * e.gap_share,
                esc(&e
                    .alternatives
                    .iter()
                    .map(|a| a.name())
                    .collect::<Vec<_>>()
                    .join(", "))
            );
        }
        h.push_str("</table>");
    }
}

/// The ranged parameters as aligned (none given: nothing).
fn aligned_table(h: &mut String, d: &Diagnosis) {
    if !d.aligned.is_empty() {
        h.push_str("<h2>Aligned (parameters given as ranges)</h2><table><tr><th>joint</th><th>parameter</th><th>value</th><th>range</th><th></th></tr>");
        for a in &d.aligned {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{:.5} {}</td><td>{:.5} – {:.5}</td><td>{}</td></tr>",
                esc(&a.joint),
                a.key.as_str(),
                a.value,
                a.key.unit(),
                a.range.0,
                a.range.1,
                esc(&crate::diagnose::at_bound_text(a).unwrap_or_default())
            );
        }
        h.push_str("</table>");
    }
}

/// One row per joint: its held-out figures, noise, worst band and regime, lag.
fn joints_table(h: &mut String, d: &Diagnosis) {
    h.push_str("<h2>Joints</h2><table><tr><th>joint</th><th>held-out rms nominal</th><th>aligned</th><th>corrected</th><th>free-run nominal / aligned / corrected</th><th>noise</th><th>worst band</th><th>worst regime</th><th>lag</th></tr>");
    for j in &d.joints {
        let band = worst_band(&j.bands)
            .map(|b| format!("{:.2} Hz", b.freq_hz))
            .unwrap_or_else(|| "–".into());
        let reg = worst_regime(&j.regimes)
            .map(|r| r.regime.label().to_string())
            .unwrap_or_else(|| "–".into());
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{:.5}</td><td>{:.5}</td><td>{:.5}</td><td>{:.5} / {:.5} / {:.5}</td><td>{:.5}</td><td>{band}</td><td>{reg}</td><td>{:.1} ms</td></tr>",
            esc(&j.name),
            j.heldout_rms.nominal,
            j.heldout_rms.aligned,
            j.heldout_rms.corrected,
            j.heldout_free_run.nominal,
            j.heldout_free_run.aligned,
            j.heldout_free_run.corrected,
            j.noise_rad,
            // Rounded first, then `+ 0.0`: a lag of −0.01 ms prints as 0.0, not −0.0.
            (10_000.0 * j.lag_s).round() / 10.0 + 0.0
        );
    }
    h.push_str("</table>");
}

/// One joint's section: where its gap lies, its plots, its screening and its search.
fn joint_section(
    h: &mut String,
    j: &JointDiagnosis,
    ji: usize,
    recs: &[&Recording],
    d: &Diagnosis,
) {
    let _ = write!(
        h,
        "<div class='joint'><h2>{}</h2><p>{}</p>",
        esc(&j.name),
        esc(&j.where_text())
    );
    h.push_str(&overlay(j, ji, recs, d));
    h.push_str(&regimes(j));
    h.push_str("<br>");
    h.push_str(&bode(j));
    h.push_str("<br>");
    h.push_str(&error_strip(j, ji, recs, d));
    h.push_str("<h3>Each effect alone (first screening round, fit data)</h3><table><tr><th>effect</th><th>best value</th><th>rms [rad]</th></tr>");
    for s in &j.screen {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{} = {:.5}</td><td>{:.5}</td></tr>",
            s.effect.name(),
            s.effect.key().as_str(),
            s.value,
            s.rms
        );
    }
    h.push_str("</table><h3>Search</h3><table><tr><th>effect</th><th>value</th><th>fit rms</th><th>validation rms</th><th>kept</th></tr>");
    for s in &j.steps {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{:.5}</td><td>{:.5} → {:.5}</td><td>{:.5} → {:.5}</td><td>{}</td></tr>",
            s.effect.name(),
            s.value,
            s.fit_rms.before,
            s.fit_rms.after,
            s.validation_rms.before,
            s.validation_rms.after,
            if s.accepted {
                "yes"
            } else {
                "no: validation error did not fall enough"
            }
        );
    }
    if j.steps.is_empty() {
        h.push_str(if j.screen.is_empty() {
            "<tr><td colspan='5'>none: the fit error is already at the noise floor</td></tr>"
        } else {
            "<tr><td colspan='5'>none: no effect alone lowered the fit error meaningfully, \
             so none was tried on held-out data</td></tr>"
        });
    }
    h.push_str("</table></div>");
}
