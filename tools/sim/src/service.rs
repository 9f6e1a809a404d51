//! The `apf-sim` process: the gantry robot ([`crate::plant::GantryPlant`]) in real time
//! behind pseudo-terminals that speak the real device protocols (HiPNUC IMU, lower board,
//! optionally a Linux joystick), run by the device loop every simulator shares
//! ([`crate::plant::run`]); and the device side's parts: its command line (the fault flags),
//! the ptys' links, the `--dev-dir` folder, unplugging a device.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;

use crate::config::SimConfig;
use crate::faults::{DeadMotor, Dropout};
use crate::plant::GantryPlant;

/// Command line of `apf-sim`.
#[derive(Debug, Parser)]
#[command(
    name = "apf-sim",
    about = "Simulated Agile-PF on a gantry, behind device ptys"
)]
pub struct Args {
    /// `--cpu`, `--priority`, `--duration` (rt::node).
    #[command(flatten)]
    pub common: rt::node::CommonArgs,
    /// Configuration file (default: the shipped tools/sim/sim.toml, compiled in).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory for `imu`, `board` (and `joystick`) symlinks to the ptys, and `ready` last.
    #[arg(long)]
    pub dev_dir: Option<PathBuf>,
    /// Create the joystick pty even if the config does not.
    #[arg(long)]
    pub joystick: bool,
    /// IMU link: probability per byte of a flipped bit.
    #[arg(long)]
    pub imu_corrupt_rate: Option<f64>,
    /// IMU link: probability per frame of a drop.
    #[arg(long)]
    pub imu_drop_rate: Option<f64>,
    /// IMU link: added latency, ms.
    #[arg(long)]
    pub imu_latency_ms: Option<f64>,
    /// IMU silent: `FROM` or `FROM:UNTIL`, seconds.
    #[arg(long, value_parser = parse_dropout)]
    pub imu_dropout: Option<Dropout>,
    /// Board link: probability per byte of a flipped bit.
    #[arg(long)]
    pub board_corrupt_rate: Option<f64>,
    /// Board link: probability per frame of a drop.
    #[arg(long)]
    pub board_drop_rate: Option<f64>,
    /// Board link: added latency, ms.
    #[arg(long)]
    pub board_latency_ms: Option<f64>,
    /// The board's USB link unplugged: `FROM` or `FROM:UNTIL`, seconds (its pty closes; a new
    /// one appears under the `board` symlink at UNTIL).
    #[arg(long, value_parser = parse_dropout)]
    pub board_unplug: Option<Dropout>,
    /// The joystick unplugged: `FROM` or `FROM:UNTIL`, seconds (like `--board-unplug`).
    #[arg(long, value_parser = parse_dropout)]
    pub joystick_unplug: Option<Dropout>,
    /// A motor stops answering: `JOINT@SECONDS`, e.g. `2@1.5`.
    #[arg(long, value_parser = parse_dead_motor)]
    pub dead_motor: Option<DeadMotor>,
    /// Seed of the fault generator.
    #[arg(long)]
    pub fault_seed: Option<u64>,
}

fn parse_dropout(s: &str) -> Result<Dropout, String> {
    let num = |x: &str| {
        x.trim()
            .parse::<f64>()
            .map_err(|e| format!("`{x}` is not a number of seconds: {e}"))
    };
    match s.split_once(':') {
        Some((a, b)) => Ok(Dropout {
            from_s: num(a)?,
            until_s: Some(num(b)?),
        }),
        None => Ok(Dropout {
            from_s: num(s)?,
            until_s: None,
        }),
    }
}

fn parse_dead_motor(s: &str) -> Result<DeadMotor, String> {
    let (j, t) = s
        .split_once('@')
        .ok_or_else(|| format!("`{s}`: expected JOINT@SECONDS"))?;
    Ok(DeadMotor {
        joint: j.trim().parse().map_err(|e| format!("joint `{j}`: {e}"))?,
        from_s: t.trim().parse().map_err(|e| format!("time `{t}`: {e}"))?,
    })
}

impl Args {
    /// The configuration with the command line's fault switches applied and checked.
    pub fn resolve_config(&self) -> anyhow::Result<SimConfig> {
        let mut c = match &self.config {
            Some(p) => SimConfig::load(p)?,
            None => SimConfig::shipped(),
        };
        let f = &mut c.faults;
        let set = |dst: &mut f64, v: Option<f64>| {
            if let Some(v) = v {
                *dst = v;
            }
        };
        set(&mut f.imu_link.corrupt_rate, self.imu_corrupt_rate);
        set(&mut f.imu_link.drop_rate, self.imu_drop_rate);
        set(&mut f.imu_link.latency_ms, self.imu_latency_ms);
        set(&mut f.board_link.corrupt_rate, self.board_corrupt_rate);
        set(&mut f.board_link.drop_rate, self.board_drop_rate);
        set(&mut f.board_link.latency_ms, self.board_latency_ms);
        if self.imu_dropout.is_some() {
            f.imu_dropout = self.imu_dropout;
        }
        if self.dead_motor.is_some() {
            f.dead_motor = self.dead_motor;
        }
        if self.board_unplug.is_some() {
            f.board_unplug = self.board_unplug;
        }
        if self.joystick_unplug.is_some() {
            f.joystick_unplug = self.joystick_unplug;
        }
        if let Some(s) = self.fault_seed {
            f.seed = s;
        }
        if self.joystick {
            c.joystick.enabled = true;
        }
        let name = self
            .config
            .as_ref()
            .map_or(crate::config::SHIPPED_PATH.to_owned(), |p| {
                p.display().to_string()
            });
        c.validate().map_err(|(key, why)| {
            anyhow::anyhow!("sim config {name} (with command-line overrides): `{key}` {why}")
        })?;
        self.common.duration()?;
        Ok(c)
    }
}

/// `apf-sim ARGS...` (`args[0]` is the program name), as `apf service sim ARGS...` runs it.
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let args = Args::try_parse_from(args)?;
    run(&args)
}

fn run(args: &Args) -> anyhow::Result<()> {
    let config = args.resolve_config()?;
    let mut plant = GantryPlant::new(&config).context("robot model")?;
    crate::plant::run(
        "apf-sim",
        &config,
        &args.common,
        args.dev_dir.as_deref(),
        &mut plant,
        "",
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_flags_override_the_file_and_are_checked() {
        let a = Args::try_parse_from([
            "apf-sim",
            "--imu-corrupt-rate",
            "0.01",
            "--board-latency-ms",
            "5",
            "--imu-dropout",
            "1:2.5",
            "--dead-motor",
            "2@1.5",
        ])
        .unwrap();
        let c = a.resolve_config().unwrap();
        assert_eq!(c.faults.imu_link.corrupt_rate, 0.01);
        assert_eq!(c.faults.board_link.latency_ms, 5.0);
        assert_eq!(
            c.faults.imu_dropout,
            Some(Dropout {
                from_s: 1.0,
                until_s: Some(2.5)
            })
        );
        assert_eq!(
            c.faults.dead_motor,
            Some(DeadMotor {
                joint: 2,
                from_s: 1.5
            })
        );
        let bad = Args::try_parse_from(["apf-sim", "--imu-drop-rate", "1.5"]).unwrap();
        let e = bad.resolve_config().unwrap_err().to_string();
        assert!(e.contains("faults.imu_link.drop_rate"), "{e}");
        let bad = Args::try_parse_from(["apf-sim", "--dead-motor", "9@1"]).unwrap();
        let e = bad.resolve_config().unwrap_err().to_string();
        assert!(e.contains("faults.dead_motor.joint"), "{e}");
        assert!(Args::try_parse_from(["apf-sim", "--dead-motor", "2"]).is_err());
    }
}
