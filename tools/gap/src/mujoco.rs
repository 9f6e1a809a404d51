//! `apf gap simulate --mjcf`: a report's recordings replayed in a MuJoCo model, fixed base,
//! block by block as the report's held-out figures are computed ([`sim_mujoco::replay_block`]),
//! so an exported model (`apf gap export`) can be checked in the simulator that trains
//! policies. Built with the `mujoco` feature (on by default; the robot's build leaves it out).

use std::path::Path;

use anyhow::{Context, bail};
use sim::config::SimConfig;

use crate::diagnose::{ModelSet, Recordings, Simulated};
use crate::plant::Plant;

/// The MuJoCo trajectories and their held-out figures.
#[derive(Debug, Clone)]
pub struct MujocoRun {
    /// Per recording, per joint (the models' order): the simulated recorded angle per sample,
    /// rad (NaN outside every block when block-wise).
    pub q: Vec<Vec<Vec<f64>>>,
    /// Per joint: RMS over the held-out samples, rad.
    pub heldout_rms: Vec<f64>,
}

/// Replays `recordings` in the MJCF `mjcf` driven by the sim config `sim` (actuators, delays,
/// offsets), over the blocks of `blocks` (or, `free_run`, each recording once from its first
/// sample). Joints are found by the project's names; the PD is each recording's (`plant`, or
/// its own plant file).
pub fn replay(
    mjcf: &Path,
    sim: &SimConfig,
    plant: &Plant,
    recordings: &Recordings<'_>,
    models: &[(String, ModelSet)],
    blocks: &Simulated,
    free_run: bool,
) -> anyhow::Result<MujocoRun> {
    let mut robot = sim_mujoco::MjRobot::from_xml_file(mjcf, &sim_mujoco::ModelNames::default())
        .with_context(|| format!("MuJoCo model {}", mjcf.display()))?;
    if robot.is_floating() {
        bail!(
            "MuJoCo model {}: its base floats; the replay runs a hung robot (fixed base): \
             remove the free joint (or weld the base) for this check",
            mjcf.display()
        );
    }
    let index = robot_indices(models)?;
    let params = std::array::from_fn(|i| sim.actuator_of(i));
    let offsets_rad = sim.encoder_offsets_rad();
    let mut q = Vec::new();
    let mut sse = vec![0.0; models.len()];
    let mut n_held = 0usize;
    for (ri, input) in recordings.all().iter().enumerate() {
        let r = input.data;
        let pd = input.pd.unwrap_or(plant);
        let series = driven_series(r, models)?;
        let dq: Vec<Vec<f64>> = series.iter().map(|s| s.velocity(&r.t_s)).collect();
        let joints: Vec<sim_mujoco::ReplayJoint<'_>> = series
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let m = pd
                    .joint(&s.name)
                    .map_or(models[k].1.corrected, |j| j.nominal_model());
                sim_mujoco::ReplayJoint {
                    index: index[k],
                    q_des_rad: &s.q_des_rad,
                    q_rad: &s.q_rad,
                    dq_rad_s: &dq[k],
                    kp_nm_per_rad: m.kp_nm_per_rad,
                    kd_nms_per_rad: m.kd_nms_per_rad,
                }
            })
            .collect();
        let setup = sim_mujoco::ReplaySetup {
            params,
            offsets_rad,
            rate_hz: pd.rate_hz,
        };
        let mut out = vec![vec![f64::NAN; r.t_s.len()]; models.len()];
        let ranges: Vec<std::ops::Range<usize>> = if free_run {
            std::iter::once(0..r.t_s.len()).collect()
        } else {
            blocks
                .blocks
                .iter()
                .filter(|u| u.block.rec == ri)
                .map(|u| u.block.start..u.block.end)
                .collect()
        };
        for range in &ranges {
            let sim_q =
                sim_mujoco::replay_block(&mut robot, &setup, &r.t_s, &joints, range.clone());
            for (k, traj) in sim_q.into_iter().enumerate() {
                out[k][range.clone()].copy_from_slice(&traj);
            }
        }
        n_held += add_heldout_sse(blocks, ri, &series, &out, &mut sse);
        q.push(out);
    }
    let heldout_rms = sse
        .iter()
        .map(|s| (s / n_held.max(1) as f64).sqrt())
        .collect();
    Ok(MujocoRun { q, heldout_rms })
}

/// Each model joint's index among the robot's joints (the replay drives those).
fn robot_indices(models: &[(String, ModelSet)]) -> anyhow::Result<Vec<usize>> {
    let mut index = Vec::new();
    for (name, _) in models {
        let Some(i) = robots::agile_pf_joint_names()
            .iter()
            .position(|n| n == name)
        else {
            bail!(
                "joint `{name}` is not one of the robot's ({}): the MuJoCo replay drives those",
                robots::agile_pf_joint_names().join(", ")
            );
        };
        index.push(i);
    }
    Ok(index)
}

/// The recording's series of the models' joints; one that commands a desired velocity or a
/// feed-forward torque is refused (the replay drives the position PD alone).
fn driven_series<'r>(
    r: &'r crate::data::Recording,
    models: &[(String, ModelSet)],
) -> anyhow::Result<Vec<&'r crate::data::JointSeries>> {
    let series: Vec<_> = models
        .iter()
        .map(|(n, _)| r.joint(n).expect("checked by simulate_models"))
        .collect();
    if let Some(s) = series
        .iter()
        .find(|s| s.dq_des_rad_s.is_some() || s.tau_ff_nm.is_some())
    {
        bail!(
            "joint `{}`: the recording commands a desired velocity or a feed-forward torque \
             (`{0}.dq_des`, `{0}.tau_ff`); the MuJoCo replay drives the position PD alone: \
             compare in the gap tool's own plant (`apf gap simulate` without --mjcf)",
            s.name
        );
    }
    Ok(series)
}

/// Adds recording `ri`'s held-out squared errors (those of the held-out blocks, as the
/// report scores them) per joint into `sse`; the held-out samples counted.
fn add_heldout_sse(
    blocks: &Simulated,
    ri: usize,
    series: &[&crate::data::JointSeries],
    out: &[Vec<f64>],
    sse: &mut [f64],
) -> usize {
    let mut n = 0;
    for u in blocks
        .blocks
        .iter()
        .filter(|u| u.block.rec == ri && u.heldout)
    {
        let b = &u.block;
        n += b.end - b.start;
        for (k, s) in series.iter().enumerate() {
            sse[k] += (b.start..b.end)
                .map(|i| (out[k][i] - s.q_rad[i]).powi(2))
                .sum::<f64>();
        }
    }
    n
}
