//! Shared harness of the end-to-end tests: unique bus roots, child processes that are killed
//! when a test fails, watchdogs instead of sleeps, and deterministic sample messages.
//!
//! Tests here start real processes that talk over real iceoryx2 shared memory; nothing is
//! mocked. Each test gets its own bus root (`APF_BUS`) so tests run in parallel.

use shm_types::*;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A bus root no other test (or running process set) uses.
pub fn unique_root(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "apf-test-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A child process killed on drop, so a failing assertion leaves nothing running.
#[derive(Debug)]
pub struct ChildGuard(pub Option<Child>);

impl ChildGuard {
    /// Spawns `cmd` with piped stdout/stderr.
    pub fn spawn(cmd: &mut Command) -> std::io::Result<ChildGuard> {
        let child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn()?;
        Ok(ChildGuard(Some(child)))
    }

    /// Waits up to `timeout` for exit; kills the child and errors on time-out.
    pub fn wait_output(mut self, timeout: Duration) -> anyhow::Result<std::process::Output> {
        let child = self.0.as_mut().expect("child present until waited");
        let deadline = Instant::now() + timeout;
        loop {
            if child.try_wait()?.is_some() {
                let child = self.0.take().expect("checked above");
                return Ok(child.wait_with_output()?);
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let child = self.0.take().expect("checked above");
                let out = child.wait_with_output()?;
                anyhow::bail!(
                    "child did not exit within {timeout:?}; stderr:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Polls `f` until it returns `Some` or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() > deadline {
            return None;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

fn f(i: u64, k: u64) -> f32 {
    (i * 10 + k) as f32 * 0.5
}

/// A deterministic message of each type for sample `i`: receivers rebuild it and compare.
pub trait ProbeMessage: Message + PartialEq {
    /// The `i`-th sample (header left default: the publisher stamps it).
    fn probe(i: u64) -> Self;
}

impl ProbeMessage for ImuSample {
    fn probe(i: u64) -> Self {
        ImuSample {
            quat_wxyz: [f(i, 0), f(i, 1), f(i, 2), f(i, 3)],
            gyro_rad_s: [f(i, 4), f(i, 5), f(i, 6)],
            accel_m_s2: [f(i, 7), f(i, 8), 9.81],
            device_time_us: i * 2000,
            crc_errors: i as u32,
            framing_errors: 2 * i as u32,
            ..Default::default()
        }
    }
}

impl ProbeMessage for SwapRequest {
    fn probe(i: u64) -> Self {
        SwapRequest {
            policy_id: 0x1000 + i as u32,
            from_policy_id: 0x2000 + 3 * i as u32,
            ..Default::default()
        }
    }
}

impl ProbeMessage for JoystickState {
    fn probe(i: u64) -> Self {
        JoystickState {
            vx_m_s: f(i, 0),
            vy_m_s: -f(i, 1),
            yaw_rate_rad_s: f(i, 2),
            buttons: (i % 8) as u32,
            connected: 1,
            ..Default::default()
        }
    }
}

impl ProbeMessage for JointState {
    fn probe(i: u64) -> Self {
        let mut m = JointState {
            board_time_us: i * 2000,
            crc_errors: i as u32,
            ..Default::default()
        };
        for (j, s) in m.joints.iter_mut().enumerate() {
            let j = j as u64;
            *s = JointSample {
                q_rad: f(i, j),
                dq_rad_s: -f(i, j),
                torque_nm: f(i, j + 1),
                temperature_c: 30.0 + j as f32,
                status: joint_status::ANSWERED,
                error_code: j as u32,
            };
        }
        m
    }
}

impl ProbeMessage for JointCommand {
    fn probe(i: u64) -> Self {
        let mut m = JointCommand {
            mode: CommandMode::PositionPd as u32,
            policy_id: 7,
            action_seq: i,
            tick: 10 * i,
            ..Default::default()
        };
        for (j, t) in m.joints.iter_mut().enumerate() {
            let j = j as u64;
            *t = JointTarget {
                q_des_rad: f(i, j),
                dq_des_rad_s: 0.0,
                kp_nm_rad: 30.0,
                kd_nm_s_rad: 1.5,
                tau_ff_nm: f(i, j + 2),
            };
        }
        m
    }
}

impl ProbeMessage for PolicyAction {
    fn probe(i: u64) -> Self {
        PolicyAction {
            raw: [f(i, 0), f(i, 1), f(i, 2), f(i, 3), f(i, 4), f(i, 5)],
            q_target_rad: [f(i, 6), f(i, 7), f(i, 8), f(i, 9), f(i, 10), f(i, 11)],
            policy_id: 42,
            flags: action_flags::VALID,
            obs_built_ns: i,
            inference_start_ns: i + 1,
            inference_end_ns: i + 2,
            ..Default::default()
        }
    }
}

impl ProbeMessage for ControlStatus {
    fn probe(i: u64) -> Self {
        ControlStatus {
            state: SafetyState::Policy as u32,
            reason: StateReason::StandUpDone as u32,
            fault_flags: fault_flags::TILT,
            active_policy_id: 42,
            state_since_ns: i,
            ticks: i,
            missed_ticks: 7,
            overrun_ticks: 3,
            late_wakeup_ticks: 4,
            stale_actions: 1,
            invalid_actions: 2,
            policy_swaps: 3,
            ..Default::default()
        }
    }
}

impl ProbeMessage for LatencySnapshot {
    fn probe(i: u64) -> Self {
        LatencySnapshot {
            stage: fixed_str("inference"),
            count: i,
            min_ns: 1,
            p50_ns: 2,
            p90_ns: 3,
            p99_ns: 4,
            p999_ns: 5,
            max_ns: 6,
            mean_ns: 2,
            interval_count: i,
            interval_ns: 100_000_000,
            ..Default::default()
        }
    }
}

impl ProbeMessage for Heartbeat {
    fn probe(i: u64) -> Self {
        Heartbeat {
            process: fixed_str("probe"),
            pid: 1234,
            state: 0,
            started_ns: i,
            ..Default::default()
        }
    }
}

/// Checks that a received sample is the `probe(i)` message with a sane header, where `i`
/// is taken from its sequence number (seq = i + 1). Returns a description of what is wrong.
pub fn check_received<M: ProbeMessage>(
    m: &M,
    expected_publisher: PublisherId,
    not_before_ns: u64,
    not_after_ns: u64,
) -> Result<u64, String> {
    let h = *m.header();
    if h.seq == 0 {
        return Err(format!("{}: seq 0", M::TOPIC));
    }
    let i = h.seq - 1;
    let mut expected = M::probe(i);
    *expected.header_mut() = h;
    if *m != expected {
        return Err(format!("{}: payload of seq {} differs", M::TOPIC, h.seq));
    }
    if h.layout_version != LAYOUT_VERSION {
        return Err(format!("{}: layout version {}", M::TOPIC, h.layout_version));
    }
    if h.publisher != expected_publisher {
        return Err(format!("{}: publisher {:?}", M::TOPIC, h.publisher));
    }
    if h.sample_time_ns > h.publish_time_ns {
        return Err(format!("{}: sampled after it was published", M::TOPIC));
    }
    if h.publish_time_ns < not_before_ns || h.publish_time_ns > not_after_ns {
        return Err(format!(
            "{}: publish time {} outside [{not_before_ns}, {not_after_ns}]",
            M::TOPIC,
            h.publish_time_ns
        ));
    }
    Ok(i)
}
