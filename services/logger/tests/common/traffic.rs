//! Full-rate bus traffic for the logger's tests and benchmark, over real shared memory: IMU,
//! joint state, joint command and control status at 500 Hz, joystick at 100 Hz, policy actions
//! at 50 Hz, four latency stages and a heartbeat at 10 Hz, a policy swap request and an operator
//! command at 2 Hz (far more often than a real set sees either). Values are deterministic functions
//! of the tick, so a reader can check them.
#![allow(dead_code)]

use shm_types::{
    Bus, ControlStatus, Heartbeat, ImuSample, JointCommand, JointState, JoystickState,
    LatencySnapshot, OperatorCommand, PolicyAction, PublisherId, SwapRequest, fixed_str,
    monotonic_ns, operator_commands,
};
use std::time::{Duration, Instant};

/// Control period, ns.
pub const TICK_NS: u64 = 2_000_000;
/// Position gain in the generated commands.
pub const KP: f32 = 30.0;
/// Velocity gain.
pub const KD: f32 = 1.5;

/// q of joint `j` at tick `k`.
pub fn q(k: u64, j: usize) -> f32 {
    0.001 * k as f32 + j as f32
}
/// dq of joint `j` at tick `k`.
pub fn dq(k: u64, j: usize) -> f32 {
    0.5 + 0.01 * (k % 100) as f32 + j as f32
}
/// q_des of joint `j` in the command of tick `k`.
pub fn q_des(k: u64, j: usize) -> f32 {
    q(k, j) + 0.05
}
/// Feed-forward torque of joint `j` at tick `k`.
pub fn tau_ff(k: u64, j: usize) -> f32 {
    0.1 * j as f32 + 0.001 * (k % 7) as f32
}

/// Published per bus topic, in `logger::topics::BUS_TOPICS` order.
pub type Counts = [u64; 10];
/// Index of `swap_request` in [`Counts`].
pub const SWAP_REQUEST: usize = 8;
/// Index of `operator_command` in [`Counts`].
pub const OPERATOR_COMMAND: usize = 9;

/// Waits until a logger heartbeat (role LOGGER) arrives on `root`: its subscribers exist.
pub fn wait_for_logger(root: &str, watchdog: Duration) -> Result<(), String> {
    let bus = Bus::new(root, "logger-test-wait").map_err(|e| e.to_string())?;
    let hb = bus
        .heartbeat()
        .and_then(|s| s.subscriber(64))
        .map_err(|e| e.to_string())?;
    let deadline = Instant::now() + watchdog;
    while Instant::now() < deadline {
        while let Ok(Some(h)) = hb.recv() {
            if h.header.publisher.role() == PublisherId::LOGGER.role() {
                return Ok(());
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Err(format!(
        "no logger heartbeat on bus '{root}' within {watchdog:?}"
    ))
}

/// Publishes full-rate traffic on `root` for `duration`; returns what was published.
pub fn publish_full_rate(root: &str, duration: Duration) -> Counts {
    let bus = Bus::new(root, "logger-test-traffic").expect("bus");
    let tool = |i: u16| PublisherId::TOOL.instance(i);
    let mut imu = bus.imu().unwrap().publisher(tool(1)).unwrap();
    let mut joy = bus.joystick().unwrap().publisher(tool(2)).unwrap();
    let mut state = bus.joint_state().unwrap().publisher(tool(3)).unwrap();
    let mut cmd = bus.joint_command().unwrap().publisher(tool(4)).unwrap();
    let mut action = bus.policy_action().unwrap().publisher(tool(5)).unwrap();
    let mut status = bus.control_status().unwrap().publisher(tool(6)).unwrap();
    let mut latency = bus.latency().unwrap().publisher(tool(7)).unwrap();
    let mut heartbeat = bus.heartbeat().unwrap().publisher(tool(8)).unwrap();
    let mut swap = bus.swap_request().unwrap().publisher(tool(9)).unwrap();
    let mut operator = bus.operator_command().unwrap().publisher(tool(10)).unwrap();
    let mut n: Counts = [0; 10];
    let ticks = duration.as_nanos() as u64 / TICK_NS;
    let start = monotonic_ns();
    for k in 0..ticks {
        let deadline = start + k * TICK_NS;
        let now = monotonic_ns();
        if deadline > now {
            std::thread::sleep(Duration::from_nanos(deadline - now));
        }
        let t = monotonic_ns();
        let ok =
            |r: Result<shm_types::Header, shm_types::PublishError>, i: usize, n: &mut Counts| {
                r.expect("publish");
                n[i] += 1;
            };
        ok(
            imu.publish(
                ImuSample {
                    quat_wxyz: [1.0, 0.0, 0.0, 0.0],
                    gyro_rad_s: [0.01 * (k % 10) as f32, 0.0, 0.0],
                    device_time_us: k * 2000,
                    ..Default::default()
                },
                t,
            ),
            0,
            &mut n,
        );
        let mut js = JointState::default();
        for (j, s) in js.joints.iter_mut().enumerate() {
            s.q_rad = q(k, j);
            s.dq_rad_s = dq(k, j);
            s.torque_nm = 1.0;
        }
        js.board_time_us = k * 2000;
        ok(state.publish(js, t), 2, &mut n);
        let mut c = JointCommand {
            mode: shm_types::CommandMode::PositionPd as u32,
            tick: k,
            ..Default::default()
        };
        for (j, target) in c.joints.iter_mut().enumerate() {
            target.q_des_rad = q_des(k, j);
            target.dq_des_rad_s = 0.0;
            target.kp_nm_rad = KP;
            target.kd_nm_s_rad = KD;
            target.tau_ff_nm = tau_ff(k, j);
        }
        ok(cmd.publish(c, t), 3, &mut n);
        ok(
            status.publish(
                ControlStatus {
                    state: 2,
                    ticks: k,
                    ..Default::default()
                },
                t,
            ),
            5,
            &mut n,
        );
        if k % 5 == 0 {
            ok(
                joy.publish(
                    JoystickState {
                        vx_m_s: 0.5,
                        connected: 1,
                        ..Default::default()
                    },
                    t,
                ),
                1,
                &mut n,
            );
        }
        if k % 10 == 0 {
            ok(
                action.publish(
                    PolicyAction {
                        q_target_rad: [0.1; 6],
                        flags: shm_types::action_flags::VALID,
                        policy_id: 7,
                        ..Default::default()
                    },
                    t,
                ),
                4,
                &mut n,
            );
        }
        if k % 50 == 0 {
            for stage in ["imu_read", "inference", "control", "bus_write"] {
                ok(
                    latency.publish(
                        LatencySnapshot {
                            stage: fixed_str(stage),
                            count: k,
                            p50_ns: 1000,
                            ..Default::default()
                        },
                        t,
                    ),
                    6,
                    &mut n,
                );
            }
            ok(
                heartbeat.publish(
                    Heartbeat {
                        process: fixed_str("traffic"),
                        pid: std::process::id(),
                        ..Default::default()
                    },
                    t,
                ),
                7,
                &mut n,
            );
        }
        if k % 250 == 0 {
            ok(
                swap.publish(
                    SwapRequest {
                        policy_id: 7 + (k / 250) as u32,
                        from_policy_id: 7,
                        ..Default::default()
                    },
                    t,
                ),
                SWAP_REQUEST,
                &mut n,
            );
            ok(
                operator.publish(
                    OperatorCommand {
                        command: operator_commands::ESTOP,
                        ..Default::default()
                    },
                    t,
                ),
                OPERATOR_COMMAND,
                &mut n,
            );
        }
    }
    n
}
