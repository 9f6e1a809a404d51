//! The safety state machine: passive → stand-up → policy, and damping from anywhere.
//!
//! Pure logic, driven once per control tick with what the tick observed ([`Inputs`]); it
//! returns what to command ([`Demand`]) and records every transition with its reason. Damping
//! is latched: only an operator reset (joystick mode button) returns to passive, and only once
//! the fault that caused it has cleared. With `auto_recover` (the simulator's config), damping
//! entered because an input went stale (a crashed process the supervisor restarts) is left by
//! itself once every input has been fresh for `recover_hold_s`: damping → stand-up (from where
//! the joints are) → policy. E-stop, motor faults, tilt, invalid actions and shutdown stay
//! latched.
//!
//! The operator is in the loop: the robot leaves passive only on an enable (the joystick's
//! enable button, an `apf enable` command, or `auto_enable` in the simulator), and a software
//! e-stop (`apf estop`) is latched: it holds damping (or zero torque, `estop_mode`) from the
//! tick it arrives on, blocks every way out of damping, and after its release the robot stays
//! in its safe mode until a fresh enable. While the joystick is the enable source, losing it is
//! a fault (`joystick_timeout_ms`).

use crate::command::Demand;
use crate::config::{ControlConfig, EstopMode};
use shm_types::{
    JOINT_COUNT, JointState, PolicyAction, SafetyState, StateReason, buttons, enable_sources,
    fault_flags, joint_status,
};

/// What one control tick observed.
#[derive(Debug, Clone, Copy, Default)]
pub struct Inputs {
    /// Tick time, ns: ages are measured from it.
    pub now_ns: u64,
    /// When the inputs had all been read (>= `now_ns`; 0 reads as `now_ns`). A sample read
    /// during the tick may be stamped after `now_ns` (the tick's own feedback read is); only a
    /// stamp past `read_ns` by more than [`shm_types::FUTURE_STAMP_TOLERANCE_NS`] is from the
    /// future, which makes it stale, never young.
    pub read_ns: u64,
    /// Newest joint state and when it arrived (its header sample time), if any ever did.
    pub joint_state: Option<JointState>,
    /// Sample time of the newest IMU sample, if any.
    pub imu_sample_ns: Option<u64>,
    /// Projected gravity in the body frame of the newest IMU sample ((0, 0, −1) upright).
    pub gravity_body: [f32; 3],
    /// Newest policy action, if any (already filtered to the active policy).
    pub action: Option<PolicyAction>,
    /// Joystick buttons held now.
    pub buttons: u32,
    /// A software e-stop command arrived this tick (`apf estop`); the machine latches it.
    pub estop_command: bool,
    /// A software e-stop release arrived this tick (`apf estop --release`).
    pub estop_release: bool,
    /// An operator's enable command arrived this tick (`apf enable`).
    pub enable_command: bool,
    /// Publish time of the newest joystick sample that said the pad was connected, if any.
    pub joystick_seen_ns: Option<u64>,
    /// Command writes that failed in a row, up to the previous tick.
    pub send_failures_in_row: u32,
    /// Orderly shutdown requested.
    pub shutdown: bool,
}

/// One recorded state change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    /// When, ns.
    pub at_ns: u64,
    /// Entered state.
    pub state: SafetyState,
    /// Why.
    pub reason: StateReason,
}

/// Counters the report and the status message carry.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Distinct actions that arrived stale (never applied).
    pub stale_actions: u64,
    /// Distinct actions flagged invalid (never applied).
    pub invalid_actions: u64,
    /// Distinct actions older than the action-delay budget at first use (never applied).
    pub too_old_actions: u64,
    /// Actions applied.
    pub applied_actions: u64,
}

/// What the tick should do, and what it applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The command demand.
    pub demand: Demand,
    /// The action first applied on this tick (for the action-delay stage), if any.
    pub new_action: Option<PolicyAction>,
    /// Faults active this tick ([`fault_flags`]).
    pub faults: u32,
}

/// The state machine.
#[derive(Debug, Clone)]
pub struct SafetyMachine {
    cfg: ControlConfig,
    state: SafetyState,
    reason: StateReason,
    since_ns: u64,
    stand_from: [f32; JOINT_COUNT],
    held_targets: [f32; JOINT_COUNT],
    last_action_seq: (u32, u64),
    /// The action stand-up's previous tick saw: at the end of stand-up, one that was already
    /// there waited for the pose and is passed over, so the first action of the policy state
    /// is one that arrived on that tick, not one that sat for up to a policy period.
    stand_up_seen: (u32, u64),
    last_applied_publish_ns: u64,
    silent_frames: [u32; JOINT_COUNT],
    last_joint_seq: u64,
    prev_buttons: u32,
    fresh_since_ns: Option<u64>,
    estop_latched: bool,
    enable_source: u32,
    counters: Counters,
    transitions: TransitionLog,
}

/// The newest [`TransitionLog::CAPACITY`] transitions in a fixed ring: recording one on the
/// tick never allocates, however long control runs or however often the state flaps.
#[derive(Debug, Clone)]
struct TransitionLog {
    ring: [Transition; TransitionLog::CAPACITY],
    /// Transitions recorded so far (the newest is at `(total - 1) % CAPACITY`).
    total: u64,
}

impl TransitionLog {
    const CAPACITY: usize = 64;

    fn new(first: Transition) -> TransitionLog {
        let mut log = TransitionLog {
            ring: [first; Self::CAPACITY],
            total: 0,
        };
        log.push(first);
        log
    }

    fn push(&mut self, t: Transition) {
        self.ring[(self.total % Self::CAPACITY as u64) as usize] = t;
        self.total += 1;
    }

    /// Oldest first.
    fn to_vec(&self) -> Vec<Transition> {
        let n = self.total.min(Self::CAPACITY as u64);
        (self.total - n..self.total)
            .map(|i| self.ring[(i % Self::CAPACITY as u64) as usize])
            .collect()
    }
}

impl SafetyMachine {
    /// Starts passive at `now_ns`.
    pub fn new(cfg: ControlConfig, now_ns: u64) -> SafetyMachine {
        let stand = cfg.stand_pose_rad;
        SafetyMachine {
            cfg,
            state: SafetyState::Passive,
            reason: StateReason::None,
            since_ns: now_ns,
            stand_from: stand,
            held_targets: stand,
            last_action_seq: (0, 0),
            stand_up_seen: (0, 0),
            last_applied_publish_ns: 0,
            silent_frames: [0; JOINT_COUNT],
            last_joint_seq: 0,
            prev_buttons: 0,
            fresh_since_ns: None,
            estop_latched: false,
            enable_source: enable_sources::NONE,
            counters: Counters::default(),
            transitions: TransitionLog::new(Transition {
                at_ns: now_ns,
                state: SafetyState::Passive,
                reason: StateReason::None,
            }),
        }
    }

    /// Starts with a software e-stop latched (one that was latched when an earlier control
    /// process stopped): the first tick enters damping, and only a release and an enable
    /// leave it.
    pub fn with_estop_latched(mut self, latched: bool) -> SafetyMachine {
        self.estop_latched = latched;
        self
    }

    /// A software e-stop is latched.
    pub fn estop_latched(&self) -> bool {
        self.estop_latched
    }

    /// Where the current enable came from ([`enable_sources`]); cleared in passive.
    pub fn enable_source(&self) -> u32 {
        self.enable_source
    }

    /// Current state.
    pub fn state(&self) -> SafetyState {
        self.state
    }
    /// Reason for the current state.
    pub fn reason(&self) -> StateReason {
        self.reason
    }
    /// When the current state was entered.
    pub fn since_ns(&self) -> u64 {
        self.since_ns
    }
    /// Counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }
    /// The newest transitions (up to 64), oldest first. Copies: call it off the tick.
    pub fn transitions(&self) -> Vec<Transition> {
        self.transitions.to_vec()
    }

    /// Transitions recorded since the start (also those the ring no longer holds).
    pub fn transition_count(&self) -> u64 {
        self.transitions.total
    }

    fn enter(&mut self, state: SafetyState, reason: StateReason, now_ns: u64) {
        if state == self.state && reason == self.reason {
            return;
        }
        self.state = state;
        self.reason = reason;
        self.since_ns = now_ns;
        self.fresh_since_ns = None;
        if state == SafetyState::Passive {
            self.enable_source = enable_sources::NONE;
        }
        self.transitions.push(Transition {
            at_ns: now_ns,
            state,
            reason,
        });
    }

    /// Time from `t_ns` to `now_ns`, ms (0 if `t_ns` is later): the machine's own times.
    fn age_ms(now_ns: u64, t_ns: u64) -> f64 {
        now_ns.saturating_sub(t_ns) as f64 / 1e6
    }

    /// Age of an input's stamp at the tick, ms: infinite (stale, whatever the limit) for a
    /// stamp further in the future than [`shm_types::FUTURE_STAMP_TOLERANCE_NS`] past the time
    /// the inputs were read, so a false stamp can never make a sample young.
    fn input_age_ms(inp: &Inputs, t_ns: u64) -> f64 {
        let read = inp.read_ns.max(inp.now_ns);
        match shm_types::stamp_age_ns(read, t_ns) {
            Some(_) => Self::age_ms(inp.now_ns, t_ns),
            None => f64::INFINITY,
        }
    }

    /// Faults of the sensors and motors this tick, with the reason of the first.
    fn sensor_faults(&mut self, inp: &Inputs) -> (u32, StateReason) {
        let mut flags = 0;
        let mut first = StateReason::None;
        let mut raise = |flag: u32, reason: StateReason, first: &mut StateReason| {
            flags |= flag;
            if *first == StateReason::None {
                *first = reason;
            }
        };
        match &inp.joint_state {
            Some(js)
                if Self::input_age_ms(inp, js.header.sample_time_ns)
                    <= self.cfg.stale_joint_state_ms =>
            {
                if js.header.seq != self.last_joint_seq {
                    self.last_joint_seq = js.header.seq;
                    for (j, s) in js.joints.iter().enumerate() {
                        if s.status & joint_status::ANSWERED != 0 {
                            self.silent_frames[j] = 0;
                        } else {
                            self.silent_frames[j] = self.silent_frames[j].saturating_add(1);
                        }
                    }
                }
                let faulted = js.joints.iter().enumerate().any(|(j, s)| {
                    s.status & (joint_status::FAULT | joint_status::TIMEOUT) != 0
                        || self.silent_frames[j] >= self.cfg.motor_silent_frames
                        || !s.q_rad.is_finite()
                        || !s.dq_rad_s.is_finite()
                });
                if faulted {
                    raise(
                        fault_flags::MOTOR_FAULT,
                        StateReason::MotorFault,
                        &mut first,
                    );
                }
            }
            _ => raise(
                fault_flags::STALE_JOINT_STATE,
                StateReason::StaleJointState,
                &mut first,
            ),
        }
        match inp.imu_sample_ns {
            Some(t) if Self::input_age_ms(inp, t) <= self.cfg.stale_imu_ms => {
                let g = inp.gravity_body;
                let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
                let cos_tilt = if norm > 0.0 { -g[2] / norm } else { f32::NAN };
                let limit = self.cfg.tilt_limit_deg.to_radians().cos();
                // NaN (no gravity vector) counts as tilted.
                if cos_tilt.is_nan() || cos_tilt < limit {
                    raise(fault_flags::TILT, StateReason::Tilt, &mut first);
                }
            }
            _ => raise(fault_flags::STALE_IMU, StateReason::StaleImu, &mut first),
        }
        (flags, first)
    }

    /// Runs one tick: the faults, the transitions that win from every state, then the state's
    /// own step, and the e-stop's safe mode over what it demands.
    pub fn step(&mut self, inp: &Inputs) -> Decision {
        let now = inp.now_ns;
        let pressed = inp.buttons & !self.prev_buttons;
        self.prev_buttons = inp.buttons;
        let (mut faults, sensor_reason) = self.faults(inp);
        self.overriding_transitions(inp, faults, now);
        let mut new_action = None;
        let demand = match self.state {
            SafetyState::Passive => self.passive_step(inp, pressed, faults, now),
            SafetyState::StandUp | SafetyState::Policy => {
                let (demand, applied) = self.driving_step(inp, &mut faults, sensor_reason, now);
                new_action = applied;
                demand
            }
            SafetyState::Damping => self.damping_step(inp, pressed, faults, now),
        };
        Decision {
            demand: self.in_safe_mode(demand),
            new_action,
            faults,
        }
    }

    /// This tick's fault flags and the reason the first of them gives: the inputs' (stale,
    /// tilted, a motor's fault), an e-stop (the joystick's, or latched by a command, which
    /// this also latches or releases), a lost actuator link, a lost joystick that enabled.
    fn faults(&mut self, inp: &Inputs) -> (u32, StateReason) {
        let (mut faults, mut sensor_reason) = self.sensor_faults(inp);
        // A release and an e-stop on one tick: the e-stop wins.
        if inp.estop_release {
            self.estop_latched = false;
        }
        if inp.estop_command {
            self.estop_latched = true;
        }
        if inp.buttons & buttons::ESTOP != 0 || self.estop_latched {
            faults |= fault_flags::ESTOP;
        }
        // The board says it timed out our commands and damps on its own while we think we
        // drive: what it applies is not what we send.
        let board_timed_out = matches!(self.state, SafetyState::StandUp | SafetyState::Policy)
            && faults & fault_flags::STALE_JOINT_STATE == 0
            && inp.joint_state.as_ref().is_some_and(|js| {
                js.joints
                    .iter()
                    .any(|j| j.status & joint_status::BOARD_TIMEOUT != 0)
            });
        if inp.send_failures_in_row >= self.cfg.max_send_failures || board_timed_out {
            faults |= fault_flags::ACTUATOR_LINK;
            if sensor_reason == StateReason::None {
                sensor_reason = StateReason::ActuatorLink;
            }
        }
        if self.enable_source == enable_sources::JOYSTICK
            && matches!(self.state, SafetyState::StandUp | SafetyState::Policy)
            && inp
                .joystick_seen_ns
                .is_none_or(|t| Self::input_age_ms(inp, t) > self.cfg.joystick_timeout_ms)
        {
            faults |= fault_flags::JOYSTICK_LOST;
            if sensor_reason == StateReason::None {
                sensor_reason = StateReason::JoystickLost;
            }
        }
        (faults, sensor_reason)
    }

    /// What moves to damping from every state: a shutdown, the joystick's e-stop, a latched
    /// e-stop; and a damping on a stale input that the failing writes make a lost link.
    fn overriding_transitions(&mut self, inp: &Inputs, faults: u32, now: u64) {
        // E-stop and shutdown win from every state.
        if inp.shutdown && self.state != SafetyState::Passive {
            self.enter(SafetyState::Damping, StateReason::Shutdown, now);
        } else if inp.buttons & buttons::ESTOP != 0 && self.state != SafetyState::Damping {
            self.enter(SafetyState::Damping, StateReason::EStopJoystick, now);
        } else if self.estop_latched
            && !(self.state == SafetyState::Damping
                && matches!(
                    self.reason,
                    StateReason::EStopCommand | StateReason::Shutdown
                ))
        {
            // Also over a damping of another reason: an automatic recovery from it must not
            // stand the robot up under a latched e-stop.
            self.enter(SafetyState::Damping, StateReason::EStopCommand, now);
        }

        // A damping entered on a stale input (the joint state goes stale first when the board
        // link drops) becomes a lost link once the writes keep failing: no automatic
        // recovery may stand the robot up when the link comes back; an operator must.
        if faults & fault_flags::ACTUATOR_LINK != 0
            && self.state == SafetyState::Damping
            && Self::recoverable(self.reason)
        {
            self.enter(SafetyState::Damping, StateReason::ActuatorLink, now);
        }
    }

    /// Passive: stands up on an enable (the joystick's button, a command, or the automatic
    /// one once the inputs have settled) when nothing is faulted.
    fn passive_step(&mut self, inp: &Inputs, pressed: u32, faults: u32, now: u64) -> Demand {
        let source = if pressed & buttons::ENABLE != 0 {
            enable_sources::JOYSTICK
        } else if inp.enable_command {
            enable_sources::COMMAND
        } else if self.cfg.auto_enable {
            enable_sources::AUTO
        } else {
            enable_sources::NONE
        };
        // An automatic enable, like an automatic recovery, waits until every input
        // has been fresh for a while (`auto_enable_hold_s`): the first ticks of a starting set
        // meet feedback delayed while its processes start (a CI run and 1 of 8 local
        // start-ups damped on a stale joint state 30-50 ms into a stand-up entered on
        // control's first tick). An operator's enable acts at once.
        let settled = source != enable_sources::AUTO || {
            if faults == 0 && inp.joint_state.is_some() {
                let since = *self.fresh_since_ns.get_or_insert(now);
                Self::age_ms(now, since) >= self.cfg.auto_enable_hold_s * 1e3
            } else {
                self.fresh_since_ns = None;
                false
            }
        };
        if source == enable_sources::NONE || faults != 0 || inp.shutdown || !settled {
            return Demand::Passive;
        }
        let Some(js) = &inp.joint_state else {
            return Demand::Passive;
        };
        for j in 0..JOINT_COUNT {
            self.stand_from[j] = js.joints[j].q_rad;
        }
        let reason = if source == enable_sources::AUTO {
            StateReason::None
        } else {
            StateReason::Operator
        };
        self.enter(SafetyState::StandUp, reason, now);
        self.enable_source = source;
        self.stand_up_demand(now)
    }

    /// Stand-up and policy: a fault damps (with `sensor_reason`); stand-up interpolates to
    /// the pose, then enters policy on a fresh, valid action; policy tracks its actions.
    /// Returns the demand and the action first applied on this tick.
    fn driving_step(
        &mut self,
        inp: &Inputs,
        faults: &mut u32,
        sensor_reason: StateReason,
        now: u64,
    ) -> (Demand, Option<PolicyAction>) {
        if *faults != 0 {
            self.enter(SafetyState::Damping, sensor_reason, now);
            return (Demand::Damping, None);
        }
        if self.state == SafetyState::StandUp {
            let demand = self.stand_up_demand(now);
            let done = Self::age_ms(now, self.since_ns) >= self.cfg.stand_up_s * 1e3;
            let seen = inp.action.map(|a| (a.policy_id, a.header.seq));
            let waited = seen.is_some_and(|k| k == self.stand_up_seen);
            self.stand_up_seen = seen.unwrap_or_default();
            if !done {
                return (demand, None);
            }
            // Enter policy on a new, valid action: one that came since the previous tick;
            // hold the pose until then. Actions computed during stand-up (the one that sat
            // there since an earlier tick, or any too old to apply) are passed over without
            // counting: nobody was waiting on them.
            if let Some(a) = inp.action
                && (waited
                    || Self::input_age_ms(inp, a.header.sample_time_ns)
                        + self.cfg.action_write_margin_ms
                        > self.cfg.action_delay_budget_ms)
            {
                self.last_action_seq = (a.policy_id, a.header.seq);
            }
            return match self.judge_action(inp, faults) {
                ActionVerdict::Apply(a) => {
                    self.enter(SafetyState::Policy, StateReason::StandUpDone, now);
                    (Demand::Track(self.held_targets), Some(a))
                }
                _ => (demand, None),
            };
        }
        match self.judge_action(inp, faults) {
            ActionVerdict::Apply(a) => (Demand::Track(self.held_targets), Some(a)),
            ActionVerdict::Hold => (Demand::Track(self.held_targets), None),
            ActionVerdict::Fault(reason) => {
                self.enter(SafetyState::Damping, reason, now);
                (Demand::Damping, None)
            }
        }
    }

    /// Damping, latched: the mode button resets to passive once nothing is faulted; an enable
    /// command stands up from where the joints are (the reset and the enable in one operator
    /// act); with `auto_recover`, a damping on a stale input stands up again once every input
    /// has been fresh for `recover_hold_s`.
    fn damping_step(&mut self, inp: &Inputs, pressed: u32, faults: u32, now: u64) -> Demand {
        if pressed & buttons::MODE != 0 && faults == 0 && !inp.shutdown {
            self.enter(SafetyState::Passive, StateReason::Operator, now);
            Demand::Passive
        } else if inp.enable_command
            && faults == 0
            && !inp.shutdown
            && let Some(js) = &inp.joint_state
        {
            for j in 0..JOINT_COUNT {
                self.stand_from[j] = js.joints[j].q_rad;
            }
            self.last_applied_publish_ns = 0;
            self.enter(SafetyState::StandUp, StateReason::Operator, now);
            self.enable_source = enable_sources::COMMAND;
            self.stand_up_demand(now)
        } else if self.cfg.auto_recover
            && Self::recoverable(self.reason)
            && faults == 0
            && !inp.shutdown
            && self.action_fresh(inp)
            && let Some(js) = &inp.joint_state
        {
            let since = *self.fresh_since_ns.get_or_insert(now);
            if Self::age_ms(now, since) >= self.cfg.recover_hold_s * 1e3 {
                for j in 0..JOINT_COUNT {
                    self.stand_from[j] = js.joints[j].q_rad;
                }
                // The last applied action belongs to the time before the fault.
                self.last_applied_publish_ns = 0;
                self.enter(SafetyState::StandUp, StateReason::None, now);
                self.stand_up_demand(now)
            } else {
                Demand::Damping
            }
        } else {
            self.fresh_since_ns = None;
            Demand::Damping
        }
    }

    /// An e-stop holds the motors in the configured safe mode (also after its release, until
    /// the enable).
    fn in_safe_mode(&self, demand: Demand) -> Demand {
        if self.state == SafetyState::Damping
            && matches!(
                self.reason,
                StateReason::EStopCommand | StateReason::EStopJoystick
            )
            && self.cfg.estop_mode == EstopMode::ZeroTorque
        {
            Demand::Passive
        } else {
            demand
        }
    }

    /// Damping reasons an automatic recovery may clear: inputs that went stale, which a
    /// restarted process makes fresh again. Everything else needs an operator.
    pub fn recoverable(reason: StateReason) -> bool {
        matches!(
            reason,
            StateReason::StaleAction
                | StateReason::StaleJointState
                | StateReason::StaleImu
                | StateReason::ActionTooOld
        )
    }

    /// A valid action published within the stale limit is there (checked in damping, where
    /// actions are not applied).
    fn action_fresh(&self, inp: &Inputs) -> bool {
        inp.action.is_some_and(|a| {
            a.is_valid()
                && Self::input_age_ms(inp, a.header.publish_time_ns) <= self.cfg.stale_action_ms
        })
    }

    fn stand_up_demand(&self, now: u64) -> Demand {
        let t = (Self::age_ms(now, self.since_ns) / (self.cfg.stand_up_s * 1e3)).clamp(0.0, 1.0);
        // Smooth start and stop: s(t) = (1 − cos πt) / 2.
        let s = ((1.0 - (std::f64::consts::PI * t).cos()) / 2.0) as f32;
        let mut q = [0.0; JOINT_COUNT];
        for j in 0..JOINT_COUNT {
            q[j] = self.stand_from[j] + s * (self.cfg.stand_pose_rad[j] - self.stand_from[j]);
        }
        Demand::Track(q)
    }

    fn judge_action(&mut self, inp: &Inputs, faults: &mut u32) -> ActionVerdict {
        let now = inp.now_ns;
        let Some(a) = inp.action else {
            return self.stale_or_hold(now, faults);
        };
        let key = (a.policy_id, a.header.seq);
        let is_new = key != self.last_action_seq;
        if is_new {
            self.last_action_seq = key;
            if !a.is_valid() {
                self.counters.invalid_actions += 1;
                *faults |= fault_flags::INVALID_ACTION;
                return ActionVerdict::Fault(StateReason::InvalidAction);
            }
            if Self::input_age_ms(inp, a.header.publish_time_ns) > self.cfg.stale_action_ms {
                self.counters.stale_actions += 1;
                return self.stale_or_hold(now, faults);
            }
            if Self::input_age_ms(inp, a.header.sample_time_ns) + self.cfg.action_write_margin_ms
                > self.cfg.action_delay_budget_ms
            {
                // Never applied: computed from data older than the policy was trained for.
                self.counters.too_old_actions += 1;
                return self.stale_or_hold(now, faults);
            }
            self.held_targets = a.q_target_rad;
            self.last_applied_publish_ns = a.header.publish_time_ns;
            self.counters.applied_actions += 1;
            return ActionVerdict::Apply(a);
        }
        self.stale_or_hold(now, faults)
    }

    fn stale_or_hold(&mut self, now: u64, faults: &mut u32) -> ActionVerdict {
        let last = self.last_applied_publish_ns;
        let since = if last == 0 { self.since_ns } else { last };
        if Self::age_ms(now, since) > self.cfg.stale_action_ms && self.state == SafetyState::Policy
        {
            *faults |= fault_flags::STALE_ACTION;
            ActionVerdict::Fault(StateReason::StaleAction)
        } else {
            ActionVerdict::Hold
        }
    }
}

enum ActionVerdict {
    Apply(PolicyAction),
    Hold,
    Fault(StateReason),
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use shm_types::{Header, action_flags};

    const MS: u64 = 1_000_000;

    fn joints(now: u64, seq: u64, q: [f32; 6]) -> JointState {
        let mut js = JointState {
            header: Header {
                seq,
                sample_time_ns: now,
                ..Default::default()
            },
            ..Default::default()
        };
        for j in 0..6 {
            js.joints[j].q_rad = q[j];
            js.joints[j].status = joint_status::ANSWERED;
        }
        js
    }

    fn action(seq: u64, sample: u64, publish: u64, q: [f32; 6]) -> PolicyAction {
        PolicyAction {
            header: Header {
                seq,
                sample_time_ns: sample,
                publish_time_ns: publish,
                ..Default::default()
            },
            q_target_rad: q,
            policy_id: 1,
            flags: action_flags::VALID,
            ..Default::default()
        }
    }

    struct Sim {
        m: SafetyMachine,
        now: u64,
        seq: u64,
    }

    /// The simulator's setting: enabled without an operator (most tests start from there).
    fn sim_config() -> ControlConfig {
        ControlConfig {
            auto_enable: true,
            auto_enable_hold_s: 0.0,
            ..Default::default()
        }
    }

    impl Sim {
        fn new() -> Sim {
            Sim::with(sim_config())
        }
        fn with(cfg: ControlConfig) -> Sim {
            Sim {
                m: SafetyMachine::new(cfg, 0),
                now: 0,
                seq: 0,
            }
        }
        fn inputs(&mut self) -> Inputs {
            self.seq += 1;
            Inputs {
                now_ns: self.now,
                joint_state: Some(joints(self.now, self.seq, [0.0; 6])),
                imu_sample_ns: Some(self.now),
                gravity_body: [0.0, 0.0, -1.0],
                ..Default::default()
            }
        }
        /// Runs ticks of 2 ms for `ms`, with a fresh action every 20 ms.
        fn run(&mut self, ms: u64, with_actions: bool, f: impl Fn(&mut Inputs)) -> Decision {
            let mut last = None;
            let end = self.now + ms * MS;
            while self.now < end {
                self.now += 2 * MS;
                let mut inp = self.inputs();
                if with_actions {
                    let k = self.now / (20 * MS);
                    let t = k * 20 * MS;
                    inp.action = Some(action(k, t.saturating_sub(MS), t, [0.1; 6]));
                }
                f(&mut inp);
                last = Some(self.m.step(&inp));
            }
            last.unwrap()
        }
    }

    #[test]
    fn an_automatic_enable_waits_for_every_input_to_be_fresh_for_the_hold() {
        let cfg = ControlConfig {
            auto_enable_hold_s: 0.5,
            ..sim_config()
        };
        let mut s = Sim::with(cfg);
        // Fresh inputs for 300 ms, then a stale IMU: the hold starts over.
        s.run(300, false, |_| {});
        assert_eq!(s.m.state(), SafetyState::Passive);
        s.run(10, false, |i| i.imu_sample_ns = Some(0));
        assert_eq!(s.m.state(), SafetyState::Passive);
        s.run(400, false, |_| {});
        assert_eq!(s.m.state(), SafetyState::Passive, "the hold restarted");
        s.run(120, false, |_| {});
        assert_eq!(s.m.state(), SafetyState::StandUp);
        assert_eq!(s.m.enable_source(), enable_sources::AUTO);

        // An operator's enable does not wait.
        let cfg = ControlConfig {
            auto_enable: false,
            auto_enable_hold_s: 0.5,
            ..sim_config()
        };
        let mut s = Sim::with(cfg);
        s.run(4, false, |i| i.enable_command = true);
        assert_eq!(s.m.state(), SafetyState::StandUp);
        assert_eq!(s.m.enable_source(), enable_sources::COMMAND);
    }

    #[test]
    fn starts_passive_stands_up_then_runs_the_policy() {
        let mut s = Sim::new();
        assert_eq!(s.m.state(), SafetyState::Passive);
        let d = s.run(4, false, |_| {});
        assert_eq!(s.m.state(), SafetyState::StandUp);
        assert!(matches!(d.demand, Demand::Track(_)));
        // Halfway through the stand-up the target is between start and stand pose.
        let d = s.run(1000, false, |_| {});
        if let Demand::Track(q) = d.demand {
            assert!(q[2] > 0.3 && q[2] < 1.3, "{q:?}");
        } else {
            panic!("{d:?}");
        }
        // Done, but no action: hold the stand pose.
        let d = s.run(1100, false, |_| {});
        assert_eq!(s.m.state(), SafetyState::StandUp);
        assert_eq!(
            d.demand,
            Demand::Track(ControlConfig::default().stand_pose_rad)
        );
        // Actions arrive: policy.
        let d = s.run(40, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Policy);
        assert_eq!(d.demand, Demand::Track([0.1; 6]));
        let states: Vec<_> = s.m.transitions().iter().map(|t| t.state).collect();
        assert_eq!(
            states,
            [
                SafetyState::Passive,
                SafetyState::StandUp,
                SafetyState::Policy
            ]
        );
    }

    #[test]
    fn the_policy_starts_on_an_action_that_came_since_the_last_tick_not_one_that_waited() {
        let mut s = Sim::new();
        s.run(4, false, |_| {});
        assert_eq!(s.m.state(), SafetyState::StandUp);
        let stand_up_ms = (ControlConfig::default().stand_up_s * 1e3) as u64;
        // Actions every 20 ms through the stand-up; it ends 10 ms after the last one came.
        let mut seq = 0;
        while s.now + 2 * MS < s.m.since_ns() + stand_up_ms * MS {
            s.now += 2 * MS;
            let mut inp = s.inputs();
            let k = s.now / (20 * MS);
            seq = k;
            inp.action = Some(action(
                k,
                (k * 20 * MS).saturating_sub(MS),
                k * 20 * MS,
                [0.1; 6],
            ));
            s.m.step(&inp);
        }
        assert_eq!(s.m.state(), SafetyState::StandUp);
        // Done now, and the newest action has sat there for ticks: passed over, the pose held.
        let waited = action(
            seq,
            (seq * 20 * MS).saturating_sub(MS),
            seq * 20 * MS,
            [0.1; 6],
        );
        for _ in 0..3 {
            s.now += 2 * MS;
            let mut inp = s.inputs();
            inp.action = Some(waited);
            let d = s.m.step(&inp);
            assert_eq!(s.m.state(), SafetyState::StandUp);
            assert_eq!(d.new_action, None);
            assert_eq!(
                d.demand,
                Demand::Track(ControlConfig::default().stand_pose_rad)
            );
        }
        // The next one comes: policy, on it.
        s.now += 2 * MS;
        let mut inp = s.inputs();
        let next = action(seq + 1, s.now - MS, s.now - MS / 2, [0.2; 6]);
        inp.action = Some(next);
        let d = s.m.step(&inp);
        assert_eq!(s.m.state(), SafetyState::Policy);
        assert_eq!(d.new_action.map(|a| a.header.seq), Some(seq + 1));
        assert_eq!(d.demand, Demand::Track([0.2; 6]));
        assert_eq!(
            s.m.counters().too_old_actions,
            0,
            "passed over, not counted"
        );
    }

    fn to_policy() -> Sim {
        let mut s = Sim::new();
        s.run(2200, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Policy);
        s
    }

    #[test]
    fn a_stopped_policy_ends_in_damping_within_the_stale_limit() {
        let mut s = to_policy();
        let stop = s.now;
        s.run(100, false, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
        assert_eq!(s.m.reason(), StateReason::StaleAction);
        let t = s.m.since_ns() - stop;
        assert!(t <= 42 * MS + 20 * MS, "damping after {} ms", t / MS);
    }

    const HOUR: u64 = 3_600_000_000_000;

    #[test]
    fn by_default_only_the_operators_enable_leaves_passive() {
        let mut s = Sim::new();
        s.m = SafetyMachine::new(ControlConfig::default(), 0);
        // Every input fresh, actions flowing, for 3 s: no operator, no motion.
        let d = s.run(3000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Passive);
        assert_eq!(d.demand, Demand::Passive);
        // The operator presses enable (an edge of the button): stand-up.
        s.run(4, true, |i| {
            i.buttons = buttons::ENABLE;
            i.joystick_seen_ns = Some(i.now_ns);
        });
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::StandUp, StateReason::Operator)
        );
    }

    #[test]
    fn an_action_stamped_in_the_future_is_stale_not_young_and_the_policy_still_times_out() {
        let mut s = to_policy();
        let last_good = s.now;
        let stale_before = s.m.counters().stale_actions;
        // One action stamped an hour ahead (sample and publish), then no more: an age clamped
        // at 0 would hold it as fresh for an hour.
        let t = s.now + 2 * MS;
        let future = action(999, t + HOUR, t + HOUR, [0.7; 6]);
        let d = s.run(100, false, |i| i.action = Some(future));
        assert_eq!(s.m.state(), SafetyState::Damping);
        assert_eq!(s.m.reason(), StateReason::StaleAction);
        assert_eq!(d.demand, Demand::Damping);
        assert_eq!(
            s.m.counters().stale_actions,
            stale_before + 1,
            "counted once"
        );
        // Never applied, and the stale limit ran from the last good action.
        assert_ne!(s.m.held_targets, [0.7; 6]);
        let t = s.m.since_ns() - last_good;
        assert!(t <= 42 * MS + 20 * MS, "damping after {} ms", t / MS);
    }

    #[test]
    fn sensor_samples_stamped_in_the_future_are_stale() {
        // IMU an hour ahead.
        let mut s = to_policy();
        s.run(10, true, |i| i.imu_sample_ns = Some(i.now_ns + HOUR));
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::Damping, StateReason::StaleImu)
        );
        // Joint state an hour ahead.
        let mut s = to_policy();
        s.run(10, true, |i| {
            if let Some(js) = i.joint_state.as_mut() {
                js.header.sample_time_ns = i.now_ns + HOUR;
            }
        });
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::Damping, StateReason::StaleJointState)
        );
        // Read 4 ms into a slow tick, a sample stamped 3 ms after the tick's start is not
        // from the future (the tick's own feedback read stamps so).
        let mut s = to_policy();
        s.run(100, true, |i| {
            i.read_ns = i.now_ns + 4 * MS;
            if let Some(js) = i.joint_state.as_mut() {
                js.header.sample_time_ns = i.now_ns + 3 * MS;
            }
        });
        assert_eq!(s.m.state(), SafetyState::Policy);
        // Within the tolerance ahead (a sample published after the tick read its clock):
        // fresh, nothing happens.
        let mut s = to_policy();
        s.run(100, true, |i| {
            let ahead = i.now_ns + shm_types::FUTURE_STAMP_TOLERANCE_NS;
            i.imu_sample_ns = Some(ahead);
            if let Some(js) = i.joint_state.as_mut() {
                js.header.sample_time_ns = ahead;
            }
        });
        assert_eq!(s.m.state(), SafetyState::Policy);
    }

    #[test]
    fn stale_inputs_motor_faults_and_tilt_each_damp_with_their_reason() {
        type Fault = Box<dyn Fn(&mut Inputs)>;
        let cases: Vec<(StateReason, Fault)> = vec![
            (
                StateReason::StaleImu,
                Box::new(|i| i.imu_sample_ns = Some(0)),
            ),
            (
                StateReason::StaleJointState,
                Box::new(|i| i.joint_state = None),
            ),
            (
                StateReason::MotorFault,
                Box::new(|i| {
                    if let Some(js) = i.joint_state.as_mut() {
                        js.joints[4].status = 0; // motor 4 stops answering
                    }
                }),
            ),
            (
                StateReason::Tilt,
                Box::new(|i| i.gravity_body = [0.0, -0.8, -0.5]),
            ),
            (
                StateReason::EStopJoystick,
                Box::new(|i| i.buttons = buttons::ESTOP),
            ),
            (
                StateReason::EStopCommand,
                Box::new(|i| i.estop_command = true),
            ),
            (
                StateReason::InvalidAction,
                Box::new(|i| {
                    if let Some(a) = i.action.as_mut() {
                        a.flags = action_flags::NON_FINITE;
                        a.header.seq += 1000;
                    }
                }),
            ),
        ];
        for (reason, fault) in cases {
            let mut s = to_policy();
            let d = s.run(40, true, &fault);
            assert_eq!(s.m.state(), SafetyState::Damping, "{reason:?}");
            assert_eq!(s.m.reason(), reason);
            assert_eq!(d.demand, Demand::Damping);
        }
    }

    #[test]
    fn an_action_that_would_cross_the_budget_during_the_tick_is_not_applied() {
        let mut s = to_policy();
        let applied = s.m.counters().applied_actions;
        // 19.5 ms old at wake-up: within 20 ms, but not with the 1 ms write margin.
        s.run(30, true, |i| {
            if let Some(a) = i.action.as_mut() {
                a.header.sample_time_ns = i.now_ns - 19_500_000;
                a.header.publish_time_ns = i.now_ns;
            }
        });
        assert_eq!(s.m.counters().applied_actions, applied);
        assert!(s.m.counters().too_old_actions >= 1);
    }

    #[test]
    fn an_action_older_than_the_budget_is_never_applied() {
        let mut s = to_policy();
        let applied = s.m.counters().applied_actions;
        // Actions now arrive computed from 25 ms old observations (the next one at +20 ms).
        let d = s.run(30, true, |i| {
            if let Some(a) = i.action.as_mut() {
                a.header.sample_time_ns = a.header.publish_time_ns.saturating_sub(25 * MS);
                a.q_target_rad = [0.5; 6];
            }
        });
        assert_eq!(s.m.counters().applied_actions, applied);
        assert!(s.m.counters().too_old_actions >= 1);
        assert_eq!(
            d.demand,
            Demand::Track([0.1; 6]),
            "held the last good targets"
        );
        // Persisting, it ends in damping.
        s.run(100, true, |i| {
            if let Some(a) = i.action.as_mut() {
                a.header.sample_time_ns = a.header.publish_time_ns.saturating_sub(25 * MS);
            }
        });
        assert_eq!(s.m.state(), SafetyState::Damping);
        assert_eq!(s.m.reason(), StateReason::StaleAction);
    }

    #[test]
    fn damping_is_latched_until_reset_with_faults_cleared() {
        let mut s = to_policy();
        s.run(10, true, |i| i.estop_command = true);
        assert_eq!(s.m.state(), SafetyState::Damping);
        s.run(100, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping, "latched");
        // Reset while the e-stop is held: refused.
        s.run(4, true, |i| {
            i.estop_command = true;
            i.buttons = buttons::MODE;
        });
        assert_eq!(s.m.state(), SafetyState::Damping);
        // A software e-stop stays latched after the command: still refused.
        s.run(4, true, |_| {});
        s.run(2, true, |i| i.buttons = buttons::MODE);
        assert_eq!(s.m.state(), SafetyState::Damping);
        s.run(4, true, |i| i.estop_release = true);
        s.run(2, true, |i| i.buttons = buttons::MODE);
        assert_eq!(s.m.state(), SafetyState::Passive);
    }

    fn operator_config() -> ControlConfig {
        ControlConfig::default()
    }

    /// A robot standing under the policy after an operator's `apf enable`.
    fn enabled_by_command() -> Sim {
        let mut s = Sim::new();
        s.m = SafetyMachine::new(operator_config(), 0);
        s.run(100, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Passive);
        s.run(2, true, |i| i.enable_command = true);
        assert_eq!(s.m.state(), SafetyState::StandUp);
        assert_eq!(s.m.reason(), StateReason::Operator);
        assert_eq!(s.m.enable_source(), enable_sources::COMMAND);
        s.run(2100, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Policy);
        s
    }

    #[test]
    fn command_writes_failing_in_a_row_damp_and_stay_latched() {
        let mut s = recovering();
        s.run(1000, true, |_| {});
        // Nine in a row: still driving.
        s.run(20, true, |i| i.send_failures_in_row = 9);
        assert_eq!(s.m.state(), SafetyState::Policy);
        let d = s.run(2, true, |i| i.send_failures_in_row = 10);
        assert_eq!(
            (s.m.state(), s.m.reason(), d.demand),
            (
                SafetyState::Damping,
                StateReason::ActuatorLink,
                Demand::Damping
            )
        );
        // The link comes back: no automatic recovery, an operator's enable is needed.
        s.run(3000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
        s.run(2, true, |i| i.enable_command = true);
        assert_eq!(s.m.state(), SafetyState::StandUp);
        // Passive with a dead link: it cannot be enabled.
        let mut s = Sim::new();
        s.m = SafetyMachine::new(operator_config(), 0);
        s.run(20, true, |i| {
            i.send_failures_in_row = 50;
            i.enable_command = true;
        });
        assert_eq!(s.m.state(), SafetyState::Passive);
    }

    #[test]
    fn the_boards_command_timeout_while_driving_damps_for_the_link() {
        let mut s = recovering();
        s.run(1000, true, |_| {});
        let timed_out = |i: &mut Inputs| {
            if let Some(js) = i.joint_state.as_mut() {
                for j in js.joints.iter_mut() {
                    j.status |= joint_status::BOARD_TIMEOUT;
                }
            }
        };
        s.run(1, true, timed_out);
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::Damping, StateReason::ActuatorLink)
        );
        // Latched: fresh inputs without the bit do not stand it up; an operator does.
        s.run(5000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
        s.run(2, true, |i| i.enable_command = true);
        assert_eq!(s.m.state(), SafetyState::StandUp);
        // In passive (a board that timed out while nobody commanded it) it is no fault.
        let mut s = Sim::new();
        s.m = SafetyMachine::new(operator_config(), 0);
        s.run(20, true, timed_out);
        assert_eq!(s.m.state(), SafetyState::Passive);
        s.run(2, true, |i| i.enable_command = true);
        assert_eq!(s.m.state(), SafetyState::StandUp);
    }

    #[test]
    fn a_stale_joint_state_damping_becomes_a_lost_link_when_writes_keep_failing() {
        let mut s = recovering();
        s.run(1000, true, |_| {});
        // The board goes: no feedback first (a recoverable damping), then the writes fail.
        s.run(30, true, |i| i.joint_state = None);
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::Damping, StateReason::StaleJointState)
        );
        s.run(20, true, |i| {
            i.joint_state = None;
            i.send_failures_in_row = 10;
        });
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::Damping, StateReason::ActuatorLink)
        );
        // The link is back and every input fresh: it stays damping until an operator enables.
        s.run(5000, true, |_| {});
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::Damping, StateReason::ActuatorLink)
        );
        s.run(2, true, |i| i.enable_command = true);
        assert_eq!(s.m.state(), SafetyState::StandUp);
    }

    #[test]
    fn the_transition_log_keeps_the_newest_64_without_growing() {
        let mut s = to_policy();
        // 100 e-stop / release / enable cycles: 2 transitions each (damping, stand-up).
        for _ in 0..100 {
            s.run(2, true, |i| i.estop_command = true);
            s.run(2, true, |i| i.estop_release = true);
            s.run(2, true, |i| i.enable_command = true);
        }
        let t = s.m.transitions();
        assert_eq!(t.len(), 64);
        assert_eq!(s.m.transition_count(), 3 + 200);
        assert_eq!(t.last().unwrap().state, SafetyState::StandUp);
        assert!(
            t.windows(2).all(|w| w[0].at_ns <= w[1].at_ns),
            "oldest first"
        );
    }

    #[test]
    fn a_software_estop_damps_on_its_tick_and_needs_a_release_and_a_fresh_enable() {
        let mut s = enabled_by_command();
        // The tick the e-stop arrives on already commands damping.
        let d = s.run(2, true, |i| i.estop_command = true);
        assert_eq!(d.demand, Demand::Damping);
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::Damping, StateReason::EStopCommand)
        );
        assert!(s.m.estop_latched());
        assert_ne!(d.faults & fault_flags::ESTOP, 0);
        // Neither an enable, the mode button, nor time leaves it while latched.
        s.run(100, true, |i| i.enable_command = true);
        s.run(4, true, |i| i.buttons = buttons::MODE);
        s.run(3000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
        // Released: still in the safe mode, no motion by itself.
        let d = s.run(2, true, |i| i.estop_release = true);
        assert!(!s.m.estop_latched());
        assert_eq!(d.demand, Demand::Damping);
        s.run(2000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
        // The fresh enable stands up from where the joints are.
        let d = s.run(2, true, |i| i.enable_command = true);
        assert_eq!(
            (s.m.state(), s.m.reason()),
            (SafetyState::StandUp, StateReason::Operator)
        );
        assert!(matches!(d.demand, Demand::Track(_)));
        // A release and an e-stop on one tick: latched.
        s.run(2, true, |i| {
            i.estop_release = true;
            i.estop_command = true;
        });
        assert!(s.m.estop_latched());
    }

    #[test]
    fn a_latched_estop_overrides_a_recoverable_damping_and_a_restart() {
        // Damping for a stale input with auto-recover, then an e-stop: the recovery must not
        // stand the robot up under it.
        let mut s = recovering();
        s.run(200, true, |i| i.imu_sample_ns = Some(0));
        assert_eq!(s.m.reason(), StateReason::StaleImu);
        s.run(2, true, |i| i.estop_command = true);
        assert_eq!(s.m.reason(), StateReason::EStopCommand);
        s.run(3000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
        // A control started latched (the latch file): damping from the first tick, whatever
        // auto_enable says, until release and enable.
        let mut s = Sim::new();
        s.m = SafetyMachine::new(sim_config(), 0).with_estop_latched(true);
        let d = s.run(2, true, |_| {});
        assert_eq!(
            (s.m.state(), s.m.reason(), d.demand),
            (
                SafetyState::Damping,
                StateReason::EStopCommand,
                Demand::Damping
            )
        );
        s.run(3000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
    }

    #[test]
    fn an_estop_can_be_set_to_zero_torque() {
        let mut s = enabled_by_command();
        s.m.cfg.estop_mode = crate::config::EstopMode::ZeroTorque;
        let d = s.run(2, true, |i| i.estop_command = true);
        assert_eq!(s.m.state(), SafetyState::Damping);
        assert_eq!(d.demand, Demand::Passive, "no torque at all");
        // A damping of another cause keeps its damping.
        let mut s = enabled_by_command();
        s.m.cfg.estop_mode = crate::config::EstopMode::ZeroTorque;
        let d = s.run(100, true, |i| i.imu_sample_ns = Some(0));
        assert_eq!(d.demand, Demand::Damping);
    }

    #[test]
    fn losing_the_joystick_that_enabled_the_robot_damps_after_the_timeout() {
        let joy = |i: &mut Inputs| i.joystick_seen_ns = Some(i.now_ns);
        let mut s = Sim::new();
        s.m = SafetyMachine::new(operator_config(), 0);
        s.run(20, true, joy);
        s.run(2, true, |i| {
            joy(i);
            i.buttons = buttons::ENABLE;
        });
        assert_eq!(s.m.enable_source(), enable_sources::JOYSTICK);
        s.run(2200, true, joy);
        assert_eq!(s.m.state(), SafetyState::Policy);
        // The pad goes quiet (disconnected, or sensing died): nothing for 300 ms is still
        // inside the timeout ...
        let gone = s.now;
        s.run(296, true, |i| i.joystick_seen_ns = Some(gone));
        assert_eq!(s.m.state(), SafetyState::Policy);
        // ... past it, damping.
        let d = s.run(10, true, |i| i.joystick_seen_ns = Some(gone));
        assert_eq!(
            (s.m.state(), s.m.reason(), d.demand),
            (
                SafetyState::Damping,
                StateReason::JoystickLost,
                Demand::Damping
            )
        );
        // Enabled by command, the joystick's absence is no fault.
        let mut s = enabled_by_command();
        s.run(1000, true, |i| i.joystick_seen_ns = None);
        assert_eq!(s.m.state(), SafetyState::Policy);
        // Nor with auto-enable (the simulator).
        let mut s = to_policy();
        s.run(1000, true, |_| {});
        assert_eq!(s.m.enable_source(), enable_sources::AUTO);
        assert_eq!(s.m.state(), SafetyState::Policy);
    }

    fn recovering() -> Sim {
        let cfg = ControlConfig {
            auto_recover: true,
            ..sim_config()
        };
        let mut s = Sim::new();
        s.m = SafetyMachine::new(cfg, 0);
        s.run(2200, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Policy);
        s
    }

    #[test]
    fn a_stale_input_recovers_through_stand_up_after_the_hold_time() {
        type Gone = Box<dyn Fn(&mut Inputs)>;
        let cases: Vec<(StateReason, Gone)> = vec![
            (StateReason::StaleAction, Box::new(|i| i.action = None)),
            (
                StateReason::StaleImu,
                Box::new(|i| i.imu_sample_ns = Some(0)),
            ),
            (
                StateReason::StaleJointState,
                Box::new(|i| i.joint_state = None),
            ),
        ];
        for (reason, gone) in cases {
            let mut s = recovering();
            // The input is gone for half a second (a crashed process and its restart).
            s.run(500, true, &gone);
            assert_eq!(s.m.state(), SafetyState::Damping, "{reason:?}");
            assert_eq!(s.m.reason(), reason);
            // Back, but not for the hold time yet: still damping.
            let back = s.now;
            s.run(900, true, |_| {});
            assert_eq!(s.m.state(), SafetyState::Damping, "{reason:?}: held");
            // A blip restarts the hold.
            s.run(2, true, &gone);
            s.run(900, true, |_| {});
            assert_eq!(s.m.state(), SafetyState::Damping, "{reason:?}: blip");
            s.run(200, true, |_| {});
            assert_eq!(s.m.state(), SafetyState::StandUp, "{reason:?}");
            let t = s.m.since_ns() - back;
            assert!(t >= 1900 * MS, "{reason:?}: recovered after {} ms", t / MS);
            // Stand-up, then policy again; never straight from damping to policy.
            s.run(2100, true, |_| {});
            assert_eq!(s.m.state(), SafetyState::Policy, "{reason:?}");
            let states: Vec<_> = s.m.transitions().iter().map(|t| t.state).collect();
            assert_eq!(
                &states[states.len() - 3..],
                [
                    SafetyState::Damping,
                    SafetyState::StandUp,
                    SafetyState::Policy
                ],
                "{reason:?}"
            );
        }
    }

    #[test]
    fn e_stop_motor_fault_tilt_and_invalid_actions_stay_latched_with_auto_recover() {
        type Fault = Box<dyn Fn(&mut Inputs)>;
        let cases: Vec<(StateReason, Fault)> = vec![
            (
                StateReason::EStopCommand,
                Box::new(|i| i.estop_command = true),
            ),
            (
                StateReason::MotorFault,
                Box::new(|i| {
                    if let Some(js) = i.joint_state.as_mut() {
                        js.joints[1].status |= joint_status::FAULT;
                    }
                }),
            ),
            (
                StateReason::Tilt,
                Box::new(|i| i.gravity_body = [0.0, -0.8, -0.5]),
            ),
            (
                StateReason::InvalidAction,
                Box::new(|i| {
                    if let Some(a) = i.action.as_mut() {
                        a.flags = action_flags::NON_FINITE;
                        a.header.seq += 1000;
                    }
                }),
            ),
        ];
        for (reason, fault) in cases {
            let mut s = recovering();
            s.run(40, true, &fault);
            assert_eq!(s.m.state(), SafetyState::Damping, "{reason:?}");
            assert_eq!(s.m.reason(), reason);
            s.run(3000, true, |_| {});
            assert_eq!(s.m.state(), SafetyState::Damping, "{reason:?} is latched");
        }
    }

    #[test]
    fn without_auto_recover_a_stale_input_stays_latched() {
        let mut s = to_policy();
        s.run(200, true, |i| i.action = None);
        assert_eq!(s.m.state(), SafetyState::Damping);
        s.run(3000, true, |_| {});
        assert_eq!(s.m.state(), SafetyState::Damping);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        /// Over random input sequences: damping is only left through passive, policy is only
        /// entered from stand-up, and a track demand never carries a non-finite target.
        #[test]
        fn random_inputs_never_break_the_state_rules(
            steps in proptest::collection::vec((0u8..15, any::<bool>(), -3.0f32..3.0), 1..300),
            auto_recover in any::<bool>(),
        ) {
            let cfg = ControlConfig { auto_recover, recover_hold_s: 0.01, ..sim_config() };
            let mut m = SafetyMachine::new(cfg, 0);
            let mut now = 0u64;
            let mut seq = 0u64;
            for (kind, flag, x) in steps {
                now += 2 * MS;
                seq += 1;
                let mut inp = Inputs {
                    now_ns: now,
                    joint_state: Some(joints(now, seq, [x; 6])),
                    imu_sample_ns: Some(now),
                    gravity_body: [0.0, 0.0, -1.0],
                    action: Some(action(now / (20 * MS), now - MS, now, [x; 6])),
                    ..Default::default()
                };
                match kind {
                    0 => inp.joint_state = None,
                    1 => inp.imu_sample_ns = None,
                    2 => inp.buttons = buttons::ESTOP,
                    3 => inp.buttons = buttons::MODE,
                    4 => inp.buttons = buttons::ENABLE,
                    5 => if let Some(a) = inp.action.as_mut() { a.q_target_rad[0] = f32::NAN; a.flags = action_flags::NON_FINITE },
                    6 => inp.action = None,
                    7 => inp.gravity_body = [1.0, 0.0, 0.0],
                    8 => if let Some(j) = inp.joint_state.as_mut() { j.joints[0].q_rad = f32::NAN },
                    9 => inp.estop_command = flag,
                    10 => inp.estop_release = flag,
                    11 => inp.enable_command = flag,
                    12 => inp.joystick_seen_ns = flag.then_some(now),
                    _ => {}
                }
                let latched_before = m.estop_latched();
                let before = m.state();
                let before_reason = m.reason();
                let d = m.step(&inp);
                let after = m.state();
                if before == SafetyState::Damping {
                    // Left through passive, through stand-up on an operator's enable command,
                    // or (auto-recovery) through stand-up from a stale input only.
                    let recovered = auto_recover
                        && after == SafetyState::StandUp
                        && SafetyMachine::recoverable(before_reason);
                    let enabled = inp.enable_command && after == SafetyState::StandUp;
                    prop_assert!(
                        matches!(after, SafetyState::Damping | SafetyState::Passive)
                            || recovered
                            || enabled,
                        "{before:?}({before_reason:?}) -> {after:?}"
                    );
                }
                // A latched e-stop (one not released on this tick) never lets the robot move.
                if m.estop_latched() {
                    prop_assert_eq!(after, SafetyState::Damping);
                    prop_assert_eq!(d.demand, Demand::Damping);
                }
                if latched_before && !inp.estop_release {
                    prop_assert!(m.estop_latched(), "only a release clears the latch");
                }
                if after == SafetyState::Policy {
                    prop_assert!(matches!(before, SafetyState::StandUp | SafetyState::Policy));
                }
                if let Demand::Track(q) = d.demand {
                    prop_assert!(q.iter().all(|v| v.is_finite()));
                    prop_assert!(matches!(after, SafetyState::StandUp | SafetyState::Policy));
                }
                if after == SafetyState::Damping {
                    prop_assert_eq!(d.demand, Demand::Damping);
                }
            }
        }
    }
}
