//! `apf plot-walk TRACE.csv --out FILE.svg`: base velocity against the command over a walk,
//! from the base trace `apf-sim-mujoco --trace` writes (`{run_dir}/sim/trace.csv` under the
//! TRON1 manifest). Time counts from the hoist's release. SVG, so it needs no fonts.

use anyhow::{Context, bail};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Arguments of `apf plot-walk`.
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// The base trace (CSV from `apf-sim-mujoco --trace`).
    pub trace: PathBuf,
    /// Where to write the plot (SVG).
    #[arg(long)]
    pub out: PathBuf,
    /// Title above the plot.
    #[arg(
        long,
        default_value = "TRON1 walk through the apf process set (MuJoCo)"
    )]
    pub title: String,
}

/// The columns of a trace the plot needs, from the release on.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Walk {
    /// Time since the release, s.
    pub t_s: Vec<f64>,
    /// Forward velocity (heading frame), m/s.
    pub v_forward_mps: Vec<f64>,
    /// Commanded forward velocity, m/s.
    pub cmd_vx_mps: Vec<f64>,
    /// Yaw rate, rad/s.
    pub yaw_rate_radps: Vec<f64>,
    /// Commanded yaw rate, rad/s.
    pub cmd_yaw_rate_radps: Vec<f64>,
}

impl Walk {
    /// Parses trace CSV text (`name` in errors); rows while the hoist held the base, and
    /// after the run's orderly stop (column `driving` 0, where the trace has it), are left
    /// out.
    pub fn parse(text: &str, name: &str) -> anyhow::Result<Walk> {
        let mut lines = text.lines();
        let header: Vec<&str> = lines
            .next()
            .with_context(|| format!("{name}: empty"))?
            .split(',')
            .collect();
        let col = |n: &str| {
            header
                .iter()
                .position(|h| *h == n)
                .with_context(|| format!("{name}: no `{n}` column (not an apf-sim-mujoco trace?)"))
        };
        let (t, v, cv, w, cw, h) = (
            col("t_s")?,
            col("v_forward_mps")?,
            col("cmd_vx_mps")?,
            col("yaw_rate_radps")?,
            col("cmd_yaw_rate_radps")?,
            col("hoisted")?,
        );
        let driving = header.iter().position(|h| *h == "driving");
        let mut walk = Walk::default();
        let mut t0 = None;
        for (i, line) in lines.enumerate() {
            let f: Vec<&str> = line.split(',').collect();
            let num = |c: usize| -> anyhow::Result<f64> {
                f.get(c)
                    .and_then(|s| s.parse::<f64>().ok())
                    .with_context(|| {
                        format!(
                            "{name}: line {}: column {} is not a number",
                            i + 2,
                            header[c]
                        )
                    })
            };
            if num(h)? != 0.0 || driving.map(num).transpose()? == Some(0.0) {
                continue;
            }
            let ts = num(t)?;
            let t0 = *t0.get_or_insert(ts);
            walk.t_s.push(ts - t0);
            walk.v_forward_mps.push(num(v)?);
            walk.cmd_vx_mps.push(num(cv)?);
            walk.yaw_rate_radps.push(num(w)?);
            walk.cmd_yaw_rate_radps.push(num(cw)?);
        }
        if walk.t_s.len() < 2 {
            bail!("{name}: fewer than two rows after the hoist let go");
        }
        Ok(walk)
    }
}

/// Draws `walk` to `out` (SVG): forward velocity and yaw rate, each against its command.
pub fn draw(walk: &Walk, out: &Path, title: &str) -> anyhow::Result<()> {
    let root = SVGBackend::new(out, (960, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 22))?;
    let panels = root.split_evenly((2, 1));
    let t_max = walk.t_s.last().copied().unwrap_or(1.0);
    let series = [
        (
            &walk.v_forward_mps,
            &walk.cmd_vx_mps,
            "forward velocity, m/s",
            "base (heading frame)",
        ),
        (
            &walk.yaw_rate_radps,
            &walk.cmd_yaw_rate_radps,
            "yaw rate, rad/s",
            "base (gyro z)",
        ),
    ];
    for (panel, (actual, cmd, y_label, name)) in panels.iter().zip(series) {
        let lo = actual
            .iter()
            .chain(cmd.iter())
            .copied()
            .fold(f64::INFINITY, f64::min);
        let hi = actual
            .iter()
            .chain(cmd.iter())
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let pad = 0.1 * (hi - lo).max(0.1);
        let mut chart = ChartBuilder::on(panel)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .x_desc("time since release, s")
            .y_desc(y_label)
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                walk.t_s.iter().copied().zip(actual.iter().copied()),
                BLUE.stroke_width(1),
            ))?
            .label(name)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(LineSeries::new(
                walk.t_s.iter().copied().zip(cmd.iter().copied()),
                RED.stroke_width(2),
            ))?
            .label("command")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// `apf plot-walk`.
pub fn run(args: &PlotArgs) -> anyhow::Result<()> {
    let name = args.trace.display().to_string();
    let text = std::fs::read_to_string(&args.trace)
        .with_context(|| format!("cannot read trace {name}"))?;
    let walk = Walk::parse(&text, &name)?;
    draw(&walk, &args.out, &args.title)?;
    eprintln!(
        "apf plot-walk: {} rows, {:.1} s after the release, written to {}",
        walk.t_s.len(),
        walk.t_s.last().copied().unwrap_or(0.0),
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "t_s,x_m,y_m,z_m,vx_world_mps,vy_world_mps,vz_world_mps,v_forward_mps,v_left_mps,yaw_rate_radps,hoisted,cmd_vx_mps,cmd_yaw_rate_radps,driving";

    fn trace() -> String {
        let mut s = format!("{HEADER}\n");
        for k in 0..200 {
            let t = k as f64 * 0.01;
            let hoisted = u8::from(k < 50);
            let driving = u8::from(k < 190);
            let cmd = if t >= 1.0 { 0.5 } else { 0.0 };
            s.push_str(&format!(
                "{t:.4},0,0,0.8,0,0,0,{:.4},0,0.01,{hoisted},{cmd},0,{driving}\n",
                cmd * 0.9
            ));
        }
        s
    }

    #[test]
    fn the_trace_is_read_from_the_release_on() {
        let w = Walk::parse(&trace(), "t.csv").unwrap();
        // Rows 50..190: released, before the stop.
        assert_eq!(w.t_s.len(), 140);
        assert_eq!(w.t_s[0], 0.0);
        assert!((w.t_s[139] - 1.39).abs() < 1e-9);
        assert_eq!(w.cmd_vx_mps[139], 0.5);
        assert!((w.v_forward_mps[139] - 0.45).abs() < 1e-9);
    }

    #[test]
    fn a_file_that_is_not_a_trace_names_what_is_missing() {
        let e = Walk::parse("a,b\n1,2\n", "x.csv").unwrap_err().to_string();
        assert!(e.contains("x.csv") && e.contains("t_s"), "{e}");
        let bad = trace().replace("0.01,1,", "0.01,yes,");
        let e = Walk::parse(&bad, "x.csv").unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("hoisted"), "{e}");
    }

    #[test]
    fn it_draws_an_svg_with_both_panels() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("walk.svg");
        draw(&Walk::parse(&trace(), "t.csv").unwrap(), &out, "test walk").unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..60.min(svg.len())]);
        assert!(svg.contains("test walk") && svg.contains("yaw rate, rad/s"));
        assert!(svg.matches("<polyline").count() >= 4, "four lines");
    }
}
