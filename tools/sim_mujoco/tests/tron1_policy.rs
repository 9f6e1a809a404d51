//! Sim-to-sim check of the MuJoCo backend with a real trained policy, in one process: the LimX
//! TRON1 point-foot policy (from `../shared`, not ours) drives the TRON1 model through this
//! crate's `MjRobot` (IMU sensors, joints, hoist, kicks) with the observation, action and PD
//! recipe of the vendor's deploy code (`../shared/assets/limx-pf-tron1/ORIGIN.txt`).
//! It bypasses the runtime (no ptys, sensing, inference or control processes): it shows the
//! backend's conventions are right before the full process set runs on it.
//!
//! Script: on the hoist, 1 s blend to the stand pose; the policy starts and the hoist lets go;
//! stand 3 s; 0.5 m/s forward for 10 s; stop for 2 s. Each test checks the robot did not fall
//! and walked within 20% of the commanded 5 m, and prints what it did
//! (`cargo test -p sim_mujoco --test tron1_policy -- --nocapture`). Skips without `../shared`.

use std::path::Path;

use inference::{Backend, TractBackend};
use sim_mujoco::config::MujocoConfig;
use sim_mujoco::model::MjRobot;

const KP: f64 = 42.0;
const KD: f64 = 3.5;
const TAU_MAX: f64 = 80.0;
const ACTION_SCALE: f64 = 0.25;

/// What a walk did.
#[derive(Debug)]
struct Walk {
    distance_m: f64,
    fell_at_s: Option<f64>,
    /// RMS of forward (heading-frame) base velocity minus command, from 1 s into the walk to
    /// its end, sampled at the policy rate, m/s.
    vx_tracking_rms: f64,
}

/// The script with `delay_ms` of action delay and a sideways kick of `push_mps` 5 s into the
/// walk; `None` when the TRON1 files are absent.
fn walk(delay_ms: f64, push_mps: f64) -> anyhow::Result<Option<Walk>> {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = MujocoConfig::load(&here.join("configs/tron1_mujoco.toml"))?;
    let model = cfg.model_path().unwrap();
    let policy_dir = here.join(
        "../../../shared/assets/limx-pf-tron1/limxdynamics-rl-deploy-ros-cpp/PF_TRON1A/policy",
    );
    if !model.exists() || !policy_dir.exists() {
        eprintln!("skipped: TRON1 files not found under ../shared");
        return Ok(None);
    }
    let mut robot = MjRobot::from_xml_file(&model, &cfg.names)?;
    let mut encoder = TractBackend::load(&policy_dir.join("encoder.onnx"))?;
    let mut policy = TractBackend::load(&policy_dir.join("policy.onnx"))?;
    robot.place(cfg.initial.base_m, &cfg.initial.q_rad);
    let dt = robot.timestep_s();
    let steps_per_policy = (0.02 / dt).round() as usize;
    let delay_steps = (delay_ms * 1e-3 / dt).round() as usize;

    let mut history = [[0.0f32; 30]; 10];
    let mut history_filled = false;
    let mut last_action = [0.0f64; 6];
    let mut phase = 0.0f64;
    // q_des per step, through the action delay.
    let mut pending: std::collections::VecDeque<[f64; 6]> =
        std::collections::VecDeque::from(vec![[0.0; 6]; delay_steps + 1]);
    let (blend_s, stand_s, walk_s, stop_s) = (1.0, 3.0, 10.0, 2.0);
    let total_s = blend_s + stand_s + walk_s + stop_s;
    let n = (total_s / dt).round() as usize;
    let mut walk_start = [0.0; 3];
    let mut walk_end = [0.0; 3];
    let mut fell_at = None;
    let mut q_des = [0.0; 6];
    let (mut err2, mut err_n) = (0.0, 0usize);
    for k in 0..n {
        let t = k as f64 * dt;
        let q = robot.joint_q();
        let dq = robot.joint_dq();
        if t < blend_s {
            // The vendor's 1 s blend to the stand pose (all joints 0) on the hoist.
            let a = (t / blend_s).min(1.0);
            q_des = std::array::from_fn(|i| (1.0 - a) * cfg.initial.q_rad[i]);
        } else if k % steps_per_policy == 0 {
            if robot.hoist_engaged() {
                robot.set_hoist(false);
            }
            let cmd_vx = if t >= blend_s + stand_s && t < blend_s + stand_s + walk_s {
                0.5
            } else {
                0.0
            };
            if t >= blend_s + stand_s + 1.0 && t < blend_s + stand_s + walk_s {
                let [w, x, y, z] = robot.imu().quat_wxyz;
                let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
                let v = robot.base_velocity_mps();
                let forward = yaw.cos() * v[0] + yaw.sin() * v[1];
                err2 += (forward - cmd_vx).powi(2);
                err_n += 1;
            }
            let imu = robot.imu();
            let [w, x, y, z] = imu.quat_wxyz;
            // World (0, 0, -1) in the body frame: third row of R, negated.
            let g = [
                -(2.0 * (x * z - w * y)),
                -(2.0 * (y * z + w * x)),
                -(1.0 - 2.0 * (x * x + y * y)),
            ];
            phase += 0.04;
            if phase > 1.0 {
                phase = 0.0;
            }
            let mut obs = [0.0f32; 30];
            for i in 0..3 {
                obs[i] = (imu.gyro_radps[i] * 0.25) as f32;
                obs[3 + i] = g[i] as f32;
            }
            for i in 0..6 {
                obs[6 + i] = q[i] as f32;
                obs[12 + i] = (dq[i] * 0.05) as f32;
                obs[18 + i] = last_action[i] as f32;
            }
            let tp = 2.0 * std::f64::consts::PI * phase;
            obs[24] = tp.sin() as f32;
            obs[25] = tp.cos() as f32;
            obs[26..30].copy_from_slice(&[2.0, 0.5, 0.5, 0.1]);
            for o in &mut obs {
                *o = o.clamp(-100.0, 100.0);
            }
            if !history_filled {
                history = [obs; 10];
                history_filled = true;
            } else {
                history.rotate_left(1);
                history[9] = obs;
            }
            encoder.input_mut(0).copy_from_slice(history.as_flattened());
            encoder.run()?;
            let latent = encoder.output(0).to_vec();
            let input = policy.input_mut(0);
            input[..3].copy_from_slice(&latent[..3]);
            input[3..33].copy_from_slice(&obs);
            let scaled = [1.5 * cmd_vx, 0.0, 0.0].map(|c: f64| c.clamp(-1.0, 1.0) as f32);
            input[33..36].copy_from_slice(&scaled);
            policy.run()?;
            let out = policy.output(0);
            for i in 0..6 {
                let lo = ((-TAU_MAX + KD * dq[i]) / KP + q[i]) / ACTION_SCALE;
                let hi = ((TAU_MAX + KD * dq[i]) / KP + q[i]) / ACTION_SCALE;
                let a = f64::from(out[i]).clamp(-100.0, 100.0).clamp(lo, hi);
                last_action[i] = a;
                q_des[i] = ACTION_SCALE * a;
            }
        }
        if (t - (blend_s + stand_s)).abs() < 0.5 * dt {
            walk_start = robot.base_position_m();
        }
        if (t - (blend_s + stand_s + walk_s)).abs() < 0.5 * dt {
            walk_end = robot.base_position_m();
        }
        if push_mps != 0.0 && (t - (blend_s + stand_s + 5.0)).abs() < 0.5 * dt {
            robot.kick([0.0, push_mps, 0.0]);
        }
        pending.push_back(q_des);
        let target = pending.pop_front().unwrap();
        let tau: [f64; 6] = std::array::from_fn(|i| {
            (KP * (target[i] - q[i]) - KD * dq[i]).clamp(-TAU_MAX, TAU_MAX)
        });
        robot.step(&tau);
        if fell_at.is_none() && !robot.hoist_engaged() && robot.base_position_m()[2] < 0.4 {
            fell_at = Some(t);
        }
    }
    let d = ((walk_end[0] - walk_start[0]).powi(2) + (walk_end[1] - walk_start[1]).powi(2)).sqrt();
    let vx_tracking_rms = (err2 / err_n.max(1) as f64).sqrt();
    println!(
        "TRON1, action delay {delay_ms} ms, sideways kick {push_mps} m/s: walked {d:.2} m in {walk_s} s at 0.5 m/s commanded (mean {:.2} m/s, vx tracking rms {vx_tracking_rms:.3} m/s); fell: {}",
        d / walk_s,
        fell_at.map_or("no".to_owned(), |t| format!("at {t:.2} s"))
    );
    Ok(Some(Walk {
        distance_m: d,
        fell_at_s: fell_at,
        vx_tracking_rms,
    }))
}

fn check(delay_ms: f64, push_mps: f64) {
    let Some(w) = walk(delay_ms, push_mps).unwrap() else {
        return;
    };
    assert!(w.fell_at_s.is_none(), "{w:?}");
    assert!(
        (w.distance_m - 5.0).abs() <= 1.0,
        "{w:?}: not within 20% of 5 m"
    );
    // Stepping makes the base speed swing within each stride; the mean tracks.
    assert!(w.vx_tracking_rms < 0.25, "{w:?}");
}

#[test]
fn the_tron1_policy_walks_half_a_metre_per_second_on_the_mujoco_backend() {
    check(0.0, 0.0);
}

#[test]
fn it_still_walks_with_a_20_ms_action_delay() {
    check(20.0, 0.0);
}

#[test]
fn it_recovers_from_a_sideways_kick() {
    check(0.0, 0.5);
}
