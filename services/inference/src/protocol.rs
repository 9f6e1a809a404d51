//! What the inference process says on the bus besides its actions, shared by its loop
//! (`step`), its statistics thread (`stats`) and its set-up (`service`): the latency stage
//! names, the heartbeat codes, whether its actions are a hot-swap candidate's, and the
//! joystick's velocity command.

use shm_types::{JoystickState, action_flags};

/// How often the policy contract is published again, ns.
pub const CONTRACT_EVERY_NS: u64 = 1_000_000_000;

/// Stage names of the latency snapshots this process publishes.
pub mod stages {
    /// Observation building (read of the inputs excluded).
    pub const OBSERVATION: &str = "observation";
    /// All models of the graph, inputs copied in and outputs out.
    pub const INFERENCE: &str = "inference";
    /// Age of the newest sensor sample when the observation was built.
    pub const SENSOR_AGE: &str = "sensor_age";
    /// Wake-up lateness of the policy loop.
    pub const WAKEUP: &str = "inference_wakeup";
}

/// Heartbeat `state` codes.
pub mod heartbeat_state {
    /// Publishing actions.
    pub const RUNNING: u32 = 0;
    /// Waiting for the first fresh IMU and joint state.
    pub const WAITING_FOR_INPUTS: u32 = 1;
    /// Inputs went stale: not publishing.
    pub const STALE_INPUTS: u32 = 2;
}

/// Whether this process's actions carry [`action_flags::SHADOW`].
///
/// A process started with `--shadow` is a hot-swap candidate. Control ignores its actions
/// until a swap request names its policy, and from then on follows that policy whatever the
/// flag says. Once control reports this policy as the active one
/// ([`shm_types::ControlStatus::active_policy_id`], turned at the first applied action), the
/// process is the one driving: it drops the flag for good, so its actions read as active in
/// the log, on the monitor and to a control restarted without the swap request. Only the
/// policy's own id promotes it; `apf swap-policy` refuses to swap to the policy already
/// driving, so no other process can be active under the same id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShadowRole {
    shadow: bool,
    policy_id: u32,
}

impl ShadowRole {
    /// A role for `policy_id`, starting as shadow if `shadow`.
    pub fn new(shadow: bool, policy_id: u32) -> ShadowRole {
        ShadowRole { shadow, policy_id }
    }

    /// Notes a control status. Returns true when this status promoted the process (once).
    pub fn observe(&mut self, status: &shm_types::ControlStatus) -> bool {
        let promoted =
            self.shadow && self.policy_id != 0 && status.active_policy_id == self.policy_id;
        if promoted {
            self.shadow = false;
        }
        promoted
    }

    /// Still a candidate: actions are shadow.
    pub fn is_shadow(&self) -> bool {
        self.shadow
    }

    /// The flags to add to every action: [`action_flags::SHADOW`] or nothing.
    pub fn flags(&self) -> u32 {
        if self.shadow { action_flags::SHADOW } else { 0 }
    }
}

/// The velocity command from the newest joystick message at `now`: zero when there is none,
/// the pad is disconnected, or sensing stopped publishing for `timeout_ns`. Freshness is the
/// *publish* time: a stick held still sends no events, so its sample time stays at the last
/// movement while sensing keeps republishing it.
pub fn joystick_command(joy: Option<&JoystickState>, now_ns: u64, timeout_ns: u64) -> [f32; 3] {
    match joy {
        Some(js)
            if js.connected != 0
                && shm_types::stamp_fresh(now_ns, js.header.publish_time_ns, timeout_ns) =>
        {
            [js.vx_m_s, js.vy_m_s, js.yaw_rate_rad_s]
        }
        _ => [0.0; 3],
    }
}
