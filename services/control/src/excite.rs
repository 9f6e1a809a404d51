//! Excitation mode: play a joint trajectory (`apf gap excite` writes one) on the hung robot,
//! so the logger records what the sim-to-real gap tool needs.
//!
//! The trajectory stands in for the policy: each tick the player makes a fresh, valid action
//! whose targets are the trajectory's, and the safety machine and the command builder treat it
//! like any other action. So every watchdog (stale joint state or IMU, motor fault, tilt),
//! every joint, torque and speed clamp stays in force, and any fault ends in damping.
//!
//! Before the first sample the player ramps from the stand pose to the trajectory's start over
//! `ramp_s`; after the last one it holds the last sample. A trajectory that leaves the joint
//! limits or jumps more than [`MAX_JUMP_RAD`] between rows is refused at load, with the row and
//! joint. Steps smaller than that are allowed (they are part of an excitation): the command
//! builder's torque and speed limits shape the motion.

use crate::config::ControlConfig;
use shm_types::JOINT_COUNT;
use std::path::Path;

/// Largest change of a target between two rows, rad. Steps are part of an excitation (the PD
/// and the command builder's speed limit shape the motion), but a bigger jump is a broken file.
pub const MAX_JUMP_RAD: f32 = 0.5;

/// Policy id of actions made by the player (shown in the status and the log).
pub const EXCITE_POLICY_ID: u32 = 0xE8C1_7E00;

/// Why a trajectory was refused.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    /// The file could not be read.
    #[error("cannot read trajectory {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The content is wrong.
    #[error("trajectory {path}: {what}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong, naming the row and column.
        what: String,
    },
}

/// Joint targets over time, every row inside the limits.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Sample times, s, strictly increasing from the first.
    pub t_s: Vec<f64>,
    /// Targets per sample, rad, in the robot profile's joint order.
    pub q_rad: Vec<[f32; JOINT_COUNT]>,
}

impl Trajectory {
    /// Reads a CSV with a header row: `t` and any of `<joint>.q_des` (other columns are
    /// ignored; a joint without a column holds `hold_rad`).
    pub fn load(
        path: &Path,
        cfg: &ControlConfig,
        hold_rad: [f32; JOINT_COUNT],
    ) -> Result<Trajectory, TrajectoryError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| TrajectoryError::Read {
            path: name.clone(),
            source,
        })?;
        Self::parse(&text, cfg, hold_rad)
            .map_err(|what| TrajectoryError::Invalid { path: name, what })
    }

    /// [`Trajectory::load`] on text.
    pub fn parse(
        text: &str,
        cfg: &ControlConfig,
        hold_rad: [f32; JOINT_COUNT],
    ) -> Result<Trajectory, String> {
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let (t_col, cols) = columns(lines.next().ok_or("empty file")?)?;
        let mut traj = Trajectory {
            t_s: Vec::new(),
            q_rad: Vec::new(),
        };
        for (row, line) in lines.enumerate() {
            let row = row + 2; // 1-based, after the header
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let t = number(&fields, row, t_col, "t")?;
            if let Some(&prev) = traj.t_s.last()
                && t <= prev
            {
                return Err(format!("row {row}: t = {t} does not increase"));
            }
            let q = targets(&fields, row, &cols, &cfg.limits, hold_rad)?;
            if let Some(qp) = traj.q_rad.last() {
                check_jump(row, qp, &q)?;
            }
            traj.t_s.push(t);
            traj.q_rad.push(q);
        }
        if traj.t_s.is_empty() {
            return Err("no samples".into());
        }
        Ok(traj)
    }

    /// Length, s.
    pub fn duration_s(&self) -> f64 {
        self.t_s.last().copied().unwrap_or(0.0) - self.t_s.first().copied().unwrap_or(0.0)
    }

    /// Targets at `t` s from the first sample, linearly interpolated; held at the ends.
    pub fn at(&self, t: f64) -> [f32; JOINT_COUNT] {
        let t = t + self.t_s[0];
        let k = self.t_s.partition_point(|&s| s <= t);
        if k == 0 {
            return self.q_rad[0];
        }
        if k == self.t_s.len() {
            return self.q_rad[k - 1];
        }
        let (t0, t1) = (self.t_s[k - 1], self.t_s[k]);
        let a = ((t - t0) / (t1 - t0)) as f32;
        let mut q = [0.0; JOINT_COUNT];
        for j in 0..JOINT_COUNT {
            q[j] = self.q_rad[k - 1][j] + a * (self.q_rad[k][j] - self.q_rad[k - 1][j]);
        }
        q
    }
}

/// Plays a trajectory from a start time: ramp from `from_rad`, then the samples, then hold.
#[derive(Debug, Clone)]
pub struct Player {
    traj: Trajectory,
    from_rad: [f32; JOINT_COUNT],
    ramp_s: f64,
    start_ns: Option<u64>,
}

impl Player {
    /// A player that ramps from `from_rad` (the stand pose) over `ramp_s`.
    pub fn new(traj: Trajectory, from_rad: [f32; JOINT_COUNT], ramp_s: f64) -> Player {
        Player {
            traj,
            from_rad,
            ramp_s: ramp_s.max(0.0),
            start_ns: None,
        }
    }

    /// The next [`Player::targets`] call starts over: ramp from the stand pose, then the
    /// trajectory from its beginning (after a damping, which ends in a fresh stand-up).
    pub fn restart(&mut self) {
        self.start_ns = None;
    }

    /// Targets for `now_ns`; the first call starts the clock.
    pub fn targets(&mut self, now_ns: u64) -> [f32; JOINT_COUNT] {
        let start = *self.start_ns.get_or_insert(now_ns);
        let t = now_ns.saturating_sub(start) as f64 / 1e9;
        if t < self.ramp_s {
            // Smooth (cosine) ramp: zero velocity at both ends.
            let a = (0.5 - 0.5 * (std::f64::consts::PI * t / self.ramp_s).cos()) as f32;
            let first = self.traj.q_rad[0];
            let mut q = [0.0; JOINT_COUNT];
            for j in 0..JOINT_COUNT {
                q[j] = self.from_rad[j] + a * (first[j] - self.from_rad[j]);
            }
            q
        } else {
            self.traj.at(t - self.ramp_s)
        }
    }

    /// Whether the whole trajectory has been played at `now_ns`.
    pub fn finished(&self, now_ns: u64) -> bool {
        self.start_ns.is_some_and(|s| {
            now_ns.saturating_sub(s) as f64 / 1e9 >= self.ramp_s + self.traj.duration_s()
        })
    }
}

/// The header's `t` column and each joint's `<joint>.q_des` column (`None`: not given).
fn columns(header: &str) -> Result<(usize, Vec<Option<usize>>), String> {
    let header: Vec<&str> = header.split(',').map(str::trim).collect();
    let t_col = header
        .iter()
        .position(|h| *h == "t")
        .ok_or("no `t` column")?;
    let cols: Vec<Option<usize>> = robots::agile_pf_joint_names()
        .iter()
        .map(|j| header.iter().position(|h| *h == format!("{j}.q_des")))
        .collect();
    if cols.iter().all(Option::is_none) {
        return Err(format!(
            "no `<joint>.q_des` column for any of {}",
            robots::agile_pf_joint_names().join(", ")
        ));
    }
    Ok((t_col, cols))
}

/// Field `i` of row `row`, a finite number (`what` names it in the error).
fn number(fields: &[&str], row: usize, i: usize, what: &str) -> Result<f64, String> {
    let f = fields
        .get(i)
        .ok_or_else(|| format!("row {row}: no `{what}` value"))?;
    let v: f64 = f
        .parse()
        .map_err(|_| format!("row {row}: `{what}` = `{f}` is not a number"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("row {row}: `{what}` is not finite"))
    }
}

/// The row's joint targets inside the joint limits; a joint without a column holds
/// `hold_rad`.
fn targets(
    fields: &[&str],
    row: usize,
    cols: &[Option<usize>],
    limits: &[crate::config::JointLimits; JOINT_COUNT],
    hold_rad: [f32; JOINT_COUNT],
) -> Result<[f32; JOINT_COUNT], String> {
    let mut q = hold_rad;
    for j in 0..JOINT_COUNT {
        if let Some(c) = cols[j] {
            let name = format!("{}.q_des", robots::agile_pf_joint_names()[j]);
            let v = number(fields, row, c, &name)? as f32;
            let lim = &limits[j];
            if v < lim.q_min_rad || v > lim.q_max_rad {
                return Err(format!(
                    "row {row}: `{name}` = {v} rad is outside the joint limits [{}, {}]",
                    lim.q_min_rad, lim.q_max_rad
                ));
            }
            q[j] = v;
        }
    }
    Ok(q)
}

/// No joint moves more than [`MAX_JUMP_RAD`] from the previous row.
fn check_jump(row: usize, prev: &[f32; JOINT_COUNT], q: &[f32; JOINT_COUNT]) -> Result<(), String> {
    for j in 0..JOINT_COUNT {
        let jump = (q[j] - prev[j]).abs();
        if jump > MAX_JUMP_RAD {
            return Err(format!(
                "row {row}: `{}.q_des` jumps {jump:.2} rad from the previous row (at most {MAX_JUMP_RAD})",
                robots::agile_pf_joint_names()[j]
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const STAND: [f32; 6] = [0.0, 0.8, 1.6, 0.0, 0.8, 1.6];

    fn cfg() -> ControlConfig {
        ControlConfig::default()
    }

    #[test]
    fn columns_are_found_by_name_and_missing_joints_hold() {
        let t = Trajectory::parse(
            "t,l_knee.q_des,extra\n0.0,1.0,9\n0.5,1.2,9\n",
            &cfg(),
            STAND,
        )
        .unwrap();
        assert_eq!(t.q_rad.len(), 2);
        assert_eq!(t.q_rad[1][2], 1.2);
        assert_eq!(t.q_rad[1][1], 0.8, "l_hip_pitch holds the stand pose");
        let mid = t.at(0.25);
        assert!((mid[2] - 1.1).abs() < 1e-6);
        assert_eq!(t.at(10.0)[2], 1.2);
        assert_eq!(t.at(-1.0)[2], 1.0);
    }

    #[test]
    fn refusals_name_the_row_and_joint() {
        let e = Trajectory::parse("t,l_knee.q_des\n0,1.0\n0.1,3.0\n", &cfg(), STAND).unwrap_err();
        assert!(
            e.contains("row 3") && e.contains("l_knee") && e.contains("limits"),
            "{e}"
        );
        let e = Trajectory::parse("t,l_knee.q_des\n0,0.2\n0.01,1.2\n", &cfg(), STAND).unwrap_err();
        assert!(e.contains("jumps"), "{e}");
        assert!(Trajectory::parse("t,l_knee.q_des\n0,0.2\n0.01,0.6\n", &cfg(), STAND).is_ok());
        let e = Trajectory::parse("t,l_knee.q_des\n0,0.2\n0,0.3\n", &cfg(), STAND).unwrap_err();
        assert!(e.contains("does not increase"), "{e}");
        let e = Trajectory::parse("t,l_knee.q_des\n0,NaN\n", &cfg(), STAND).unwrap_err();
        assert!(e.contains("row 2"), "{e}");
        let e = Trajectory::parse("time,x\n0,1\n", &cfg(), STAND).unwrap_err();
        assert!(e.contains("`t`"), "{e}");
        let e = Trajectory::parse("t,x\n0,1\n", &cfg(), STAND).unwrap_err();
        assert!(e.contains("q_des"), "{e}");
    }

    #[test]
    fn the_player_ramps_from_the_stand_pose_then_plays_then_holds() {
        let t = Trajectory::parse("t,l_knee.q_des\n0,1.0\n1,1.5\n", &cfg(), STAND).unwrap();
        let mut p = Player::new(t, STAND, 1.0);
        let s = 1_000_000_000u64;
        assert_eq!(p.targets(s)[2], 1.6, "starts at the stand pose");
        let half = p.targets(s + 500_000_000)[2];
        assert!((half - 1.3).abs() < 1e-5, "{half}");
        assert!((p.targets(s + 1_000_000_000)[2] - 1.0).abs() < 1e-6);
        assert!((p.targets(s + 1_500_000_000)[2] - 1.25).abs() < 1e-6);
        assert!(!p.finished(s + 1_500_000_000));
        assert!((p.targets(s + 5_000_000_000)[2] - 1.5).abs() < 1e-6);
        assert!(p.finished(s + 2_000_000_000));
    }
}
