//! The policy loop as a [`Stage`] of the `rt` harness: each tick waits for its trigger (the
//! [`Scheduler`] paces the loop, so the stage runs free-running:
//! [`rt::stage::Driver::free_running`]), reads the newest inputs, builds the observation,
//! runs the models, publishes one [`PolicyAction`] and records the stages.
//!
//! [`StepStage::process`] runs on the real-time thread: it does not allocate, lock or log.
//! What the statistics thread logs and publishes goes through [`Shared`]'s atomics and the
//! latency recorders.

use crate::observation::SensorFrame;
use crate::policy::{ActionOutput, Policy, StepTimes};
use crate::protocol::{ShadowRole, heartbeat_state, joystick_command, stages};
use crate::schedule::{Schedule, Scheduler, Wake};
use rt::clock::MonotonicClock;
use rt::latency::{LatencyAggregator, StageRecorder};
use rt::stage::{Flow, Stage, Tick};
use shm_types::{
    ArrivalNotifier, ControlStatus, ImuSample, JointState, JoystickState, PolicyAction, Publisher,
    SafetyState, Subscriber, monotonic_ns,
};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};

/// What the loop thread tells the statistics thread.
#[derive(Debug, Default)]
pub struct Shared {
    /// A [`heartbeat_state`] code.
    pub state: AtomicU32,
    /// Actions published so far.
    pub published: AtomicU64,
    /// A shadow process was promoted (the statistics thread logs it once).
    pub promoted: AtomicBool,
}

/// What the loop counted.
#[derive(Debug, Default, Clone, Copy)]
pub struct LoopCounts {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks without an action because IMU or joint state was missing or stale.
    pub stale_ticks: u64,
    /// Actions published.
    pub published: u64,
    /// Publish failures.
    pub publish_errors: u64,
}

/// The topics the step reads, and the newest sample of each.
#[derive(Debug)]
pub struct Inputs {
    imu_sub: Subscriber<ImuSample>,
    joint_sub: Subscriber<JointState>,
    joy_sub: Subscriber<JoystickState>,
    status_sub: Subscriber<ControlStatus>,
    imu: Option<ImuSample>,
    joints: Option<JointState>,
    joy: Option<JoystickState>,
    status: Option<ControlStatus>,
}

impl Inputs {
    /// The four subscribers, nothing read yet.
    pub fn new(
        imu_sub: Subscriber<ImuSample>,
        joint_sub: Subscriber<JointState>,
        joy_sub: Subscriber<JoystickState>,
        status_sub: Subscriber<ControlStatus>,
    ) -> Inputs {
        Inputs {
            imu_sub,
            joint_sub,
            joy_sub,
            status_sub,
            imu: None,
            joints: None,
            joy: None,
            status: None,
        }
    }

    /// The observation's sensor frame from the newest IMU and joint state (`None` while one
    /// of them has never come), with the newer of their sample stamps.
    fn frame(&self, command: [f32; 3]) -> Option<Frame> {
        let (Some(i), Some(j)) = (self.imu.as_ref(), self.joints.as_ref()) else {
            return None;
        };
        let mut frame = SensorFrame {
            quat_wxyz: i.quat_wxyz,
            gyro_rad_s: i.gyro_rad_s,
            command,
            ..Default::default()
        };
        for (k, s) in j.joints.iter().enumerate() {
            frame.q_rad[k] = s.q_rad;
            frame.dq_rad_s[k] = s.dq_rad_s;
        }
        Some(Frame {
            frame,
            sample_time_ns: i.header.sample_time_ns.max(j.header.sample_time_ns),
            imu_seq: i.header.seq,
            joint_seq: j.header.seq,
        })
    }
}

/// One step's sensor frame and where it came from.
#[derive(Debug)]
struct Frame {
    frame: SensorFrame,
    /// The newer of the IMU's and the joint state's sample stamps.
    sample_time_ns: u64,
    imu_seq: u64,
    joint_seq: u64,
}

/// Reads `sub`'s newest sample into `slot`; if it is a new one (another `seq`), its sample
/// stamp (for sensing's topics: when the frame arrived).
fn take_newer<M: shm_types::Message>(sub: &Subscriber<M>, slot: &mut Option<M>) -> Option<u64> {
    match sub.latest() {
        Ok(Some(s)) => {
            let new = slot
                .as_ref()
                .is_none_or(|o| o.header().seq != s.header().seq);
            let at = s.header().sample_time_ns;
            *slot = Some(s);
            new.then_some(at)
        }
        _ => None,
    }
}

/// The latency stages the step records into (drained by the statistics thread).
#[derive(Debug)]
pub struct Recorders {
    observation: StageRecorder,
    inference: StageRecorder,
    sensor_age: StageRecorder,
    wakeup: StageRecorder,
}

impl Recorders {
    /// The step's four stages in `agg`.
    pub fn new(agg: &mut LatencyAggregator) -> Recorders {
        // 100 ms between drains at 50 Hz is 5 samples; the rings hold far more.
        Recorders {
            observation: agg.stage(stages::OBSERVATION, 1024),
            inference: agg.stage(stages::INFERENCE, 1024),
            sensor_age: agg.stage(stages::SENSOR_AGE, 1024),
            wakeup: agg.stage(stages::WAKEUP, 1024),
        }
    }

    /// One step's observation, inference and sensor age.
    fn record(&mut self, t: &StepTimes, sample_time_ns: u64) {
        self.observation
            .record(t.obs_built_ns.saturating_sub(t.obs_start_ns));
        self.inference
            .record(t.inference_end_ns.saturating_sub(t.inference_start_ns));
        self.sensor_age
            .record(t.obs_start_ns.saturating_sub(sample_time_ns));
    }
}

/// The limits a step judges its inputs by, and when the run ends.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// IMU or joint state older than this at a tick is stale: no action is published.
    pub max_sensor_age_ns: u64,
    /// A joystick sample (or control status) older than this is ignored.
    pub command_timeout_ns: u64,
    /// The loop ends at the first tick at or after this (`CLOCK_MONOTONIC`, ns).
    pub end_ns: Option<u64>,
}

/// The policy loop: one policy step per tick (see the module's documentation).
#[derive(Debug)]
pub struct StepStage {
    policy: Policy,
    sched: Scheduler<MonotonicClock>,
    counts: LoopCounts,
    inputs: Inputs,
    action_pub: Publisher<PolicyAction>,
    /// Raised after each action published, for control's wait (`shm_types::arrival`).
    action_arrivals: Option<ArrivalNotifier>,
    recorders: Recorders,
    shared: Arc<Shared>,
    limits: Limits,
    role: ShadowRole,
    /// The inputs were fresh at the last tick.
    was_fresh: bool,
    /// Steps since the episode began (0: the next step starts one).
    episode_step: u32,
}

impl StepStage {
    /// The loop over its ports, with `policy` stepped on `sched`'s wake-ups.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        policy: Policy,
        sched: Scheduler<MonotonicClock>,
        inputs: Inputs,
        action_pub: Publisher<PolicyAction>,
        recorders: Recorders,
        shared: Arc<Shared>,
        limits: Limits,
        shadow: bool,
    ) -> StepStage {
        let role = ShadowRole::new(shadow, policy.id());
        StepStage {
            policy,
            sched,
            counts: LoopCounts::default(),
            inputs,
            action_pub,
            action_arrivals: None,
            recorders,
            shared,
            limits,
            role,
            was_fresh: false,
            episode_step: 0,
        }
    }

    /// Raises `notifier` after each action published: control's tick waiting for its action
    /// sleeps on it instead of polling the topic.
    pub fn signal_arrivals(&mut self, notifier: ArrivalNotifier) {
        self.action_arrivals = Some(notifier);
    }

    /// The policy it steps.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// The scheduler and what it counted.
    pub fn scheduler(&self) -> &Scheduler<MonotonicClock> {
        &self.sched
    }

    /// What the loop counted.
    pub fn counts(&self) -> LoopCounts {
        self.counts
    }

    /// Sleeps (or polls for the trigger sample) until the step is due.
    fn wait_for_trigger(&mut self) -> Wake {
        let inputs = &mut self.inputs;
        match self.sched.timing().schedule {
            Schedule::OnImu | Schedule::Locked => self
                .sched
                .wait(|| take_newer(&inputs.imu_sub, &mut inputs.imu)),
            Schedule::OnJoints => self
                .sched
                .wait(|| take_newer(&inputs.joint_sub, &mut inputs.joints)),
            Schedule::Grid | Schedule::BeforeTick => self.sched.wait(|| None),
        }
    }

    /// The newest sample of every topic. Receive errors keep the last good value; staleness
    /// handles a dead connection. A control status that reports this policy active promotes
    /// a shadow candidate.
    fn read_inputs(&mut self) {
        let inputs = &mut self.inputs;
        if let Ok(Some(s)) = inputs.imu_sub.latest() {
            inputs.imu = Some(s);
        }
        if let Ok(Some(s)) = inputs.joint_sub.latest() {
            inputs.joints = Some(s);
        }
        if let Ok(Some(s)) = inputs.joy_sub.latest() {
            inputs.joy = Some(s);
        }
        if let Ok(Some(s)) = inputs.status_sub.latest() {
            if self.role.observe(&s) {
                self.shared.promoted.store(true, Ordering::Relaxed);
            }
            inputs.status = Some(s);
        }
    }

    /// Whether IMU and joint state are there and fresh at `now`; counts the ticks they are
    /// not, and when they go stale ends the episode (the next action after they come back
    /// starts a new one).
    fn inputs_fresh(&mut self, now: u64) -> bool {
        // A stamp from the future is never fresh (shm_types::stamp_age_ns).
        let fresh = |t: u64| shm_types::stamp_fresh(now, t, self.limits.max_sensor_age_ns);
        let (Some(i), Some(j)) = (self.inputs.imu.as_ref(), self.inputs.joints.as_ref()) else {
            self.counts.stale_ticks += 1;
            return false;
        };
        if !(fresh(i.header.sample_time_ns) && fresh(j.header.sample_time_ns)) {
            self.counts.stale_ticks += 1;
            if self.was_fresh {
                self.was_fresh = false;
                self.policy.reset();
                self.episode_step = 0;
                self.shared
                    .state
                    .store(heartbeat_state::STALE_INPUTS, Ordering::Relaxed);
            }
            return false;
        }
        if !self.was_fresh {
            self.was_fresh = true;
            self.shared
                .state
                .store(heartbeat_state::RUNNING, Ordering::Relaxed);
        }
        true
    }

    /// Control not applying policy actions: every tick starts an episode, so the first
    /// action control does apply comes from a freshly initialised history.
    fn reset_unless_applied(&mut self, now: u64) {
        if let Some(s) = self.inputs.status.as_ref()
            && shm_types::stamp_fresh(now, s.header.sample_time_ns, self.limits.command_timeout_ns)
            && s.state() != SafetyState::Policy
        {
            self.policy.reset();
            self.episode_step = 0;
        }
    }

    /// Publishes the step's action, stamped with the newest sensor sample's time.
    fn publish_action(&mut self, out: &ActionOutput, t: &StepTimes, f: &Frame) {
        let action = PolicyAction {
            raw: out.raw,
            q_target_rad: out.q_target_rad,
            policy_id: self.policy.id(),
            flags: out.flags | self.role.flags(),
            obs_start_ns: t.obs_start_ns,
            obs_built_ns: t.obs_built_ns,
            inference_start_ns: t.inference_start_ns,
            inference_end_ns: t.inference_end_ns,
            imu_seq: f.imu_seq,
            joint_seq: f.joint_seq,
            command: f.frame.command,
            episode_step: self.episode_step,
            ..Default::default()
        };
        self.episode_step = self.episode_step.saturating_add(1);
        match self.action_pub.publish(action, f.sample_time_ns) {
            Ok(_) => {
                self.counts.published += 1;
                if let Some(n) = self.action_arrivals.as_mut() {
                    n.notify();
                }
            }
            Err(_) => self.counts.publish_errors += 1,
        }
    }
}

impl Stage<MonotonicClock> for StepStage {
    fn process(&mut self, tick: &Tick<'_, MonotonicClock>) -> Flow {
        if tick.stop_requested || self.limits.end_ns.is_some_and(|e| tick.woke_ns >= e) {
            return Flow::Stop;
        }
        let wake = self.wait_for_trigger();
        let began = monotonic_ns();
        self.counts.ticks += 1;
        self.recorders.wakeup.record(wake.lateness_ns);
        self.read_inputs();
        let now = monotonic_ns();
        if !self.inputs_fresh(now) {
            return Flow::Continue;
        }
        self.reset_unless_applied(now);
        let command = joystick_command(
            self.inputs.joy.as_ref(),
            now,
            self.limits.command_timeout_ns,
        );
        let Some(f) = self.inputs.frame(command) else {
            return Flow::Continue;
        };
        let (out, t) = self.policy.step_timed(&f.frame, monotonic_ns);
        self.recorders.record(&t, f.sample_time_ns);
        self.publish_action(&out, &t, &f);
        self.sched.finished(&wake, began, monotonic_ns());
        self.shared
            .published
            .store(self.counts.published, Ordering::Relaxed);
        Flow::Continue
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::BackendKind;
    use crate::schedule::Timing;
    use shm_types::{Bus, PublisherId, action_flags};
    use std::path::Path;

    /// The stage over a real bus, the reference policy on the built-in engine, the grid
    /// schedule; the sensor publishers and the action subscriber for the test.
    struct Rig {
        stage: StepStage,
        shared: Arc<Shared>,
        agg: LatencyAggregator,
        imu_pub: Publisher<ImuSample>,
        joint_pub: Publisher<JointState>,
        actions: Subscriber<PolicyAction>,
        _bus: Bus,
    }

    fn rig(tag: &str) -> Rig {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        let robot =
            robots::RobotProfile::load(&dir.join("../../rt/robots/agile_pf_sim.toml")).unwrap();
        let policy = Policy::load_for_robot(
            &dir.join("policies/agile_pf.toml"),
            Some(&robot),
            BackendKind::Mlp,
        )
        .unwrap();
        let bus = Bus::new(&format!("apf-test-step-{tag}-{}", std::process::id()), "t").unwrap();
        let sub = |b: &Bus| {
            Inputs::new(
                b.imu().unwrap().subscriber(1).unwrap(),
                b.joint_state().unwrap().subscriber(1).unwrap(),
                b.joystick().unwrap().subscriber(1).unwrap(),
                b.control_status().unwrap().subscriber(1).unwrap(),
            )
        };
        let inputs = sub(&bus);
        let action_pub = bus
            .policy_action()
            .unwrap()
            .publisher(PublisherId::INFERENCE)
            .unwrap();
        let mut agg = LatencyAggregator::new();
        let recorders = Recorders::new(&mut agg);
        let shared = Arc::new(Shared::default());
        let timing = Timing {
            schedule: Schedule::Grid,
            ..Timing::default()
        };
        let sched = Scheduler::new(MonotonicClock, timing, policy.period_ns());
        let limits = Limits {
            max_sensor_age_ns: 1_000_000_000,
            command_timeout_ns: 500_000_000,
            end_ns: None,
        };
        let stage = StepStage::new(
            policy,
            sched,
            inputs,
            action_pub,
            recorders,
            shared.clone(),
            limits,
            false,
        );
        Rig {
            stage,
            shared,
            agg,
            imu_pub: bus
                .imu()
                .unwrap()
                .publisher(PublisherId::TOOL.instance(1))
                .unwrap(),
            joint_pub: bus
                .joint_state()
                .unwrap()
                .publisher(PublisherId::TOOL.instance(2))
                .unwrap(),
            actions: bus.policy_action().unwrap().subscriber(16).unwrap(),
            _bus: bus,
        }
    }

    impl Rig {
        /// One tick as the free-running driver gives it.
        fn tick(&mut self, stop_requested: bool) -> Flow {
            let index = self.stage.counts().ticks + 1;
            self.stage
                .process(&Tick::on_time(index, &MonotonicClock, stop_requested))
        }

        /// Publishes an IMU sample and a joint state sampled at `at`; their sequence numbers.
        fn sense(&mut self, at: u64) -> (u64, u64) {
            let imu = ImuSample {
                quat_wxyz: [1.0, 0.0, 0.0, 0.0],
                ..Default::default()
            };
            let mut js = JointState::default();
            for j in &mut js.joints {
                j.q_rad = 0.3;
            }
            let i = self.imu_pub.publish(imu, at).unwrap();
            let j = self.joint_pub.publish(js, at).unwrap();
            (i.seq, j.seq)
        }

        fn actions(&self) -> Vec<PolicyAction> {
            std::iter::from_fn(|| self.actions.recv().unwrap()).collect()
        }

        fn state(&self) -> u32 {
            self.shared.state.load(Ordering::Relaxed)
        }
    }

    #[test]
    fn a_tick_publishes_one_action_from_fresh_inputs_none_from_stale_and_restarts_the_episode() {
        let mut r = rig("episode");
        // Nothing sensed yet: a stale tick, no action.
        assert_eq!(r.tick(false), Flow::Continue);
        assert!(r.actions().is_empty());
        assert_eq!(
            (r.stage.counts().ticks, r.stage.counts().stale_ticks),
            (1, 1)
        );

        // Fresh inputs: one valid action per tick, stamped with their sequence numbers and
        // sample time, counting the episode's steps.
        let at = monotonic_ns();
        let (imu_seq, joint_seq) = r.sense(at);
        assert_eq!(r.tick(false), Flow::Continue);
        assert_eq!(r.tick(false), Flow::Continue);
        let got = r.actions();
        assert_eq!(got.len(), 2, "{got:?}");
        for (k, a) in got.iter().enumerate() {
            assert!(a.is_valid(), "{a:?}");
            assert_eq!(a.flags & action_flags::SHADOW, 0);
            assert_eq!((a.imu_seq, a.joint_seq), (imu_seq, joint_seq));
            assert_eq!(a.header.sample_time_ns, at);
            assert_eq!(a.policy_id, r.stage.policy().id());
            assert_eq!(a.episode_step, k as u32);
            assert!(a.obs_start_ns <= a.obs_built_ns && a.inference_start_ns <= a.inference_end_ns);
        }
        assert_eq!(r.state(), heartbeat_state::RUNNING);
        assert_eq!(r.shared.published.load(Ordering::Relaxed), 2);

        // Inputs 5 s old: stale, no action, the episode ends.
        r.sense(monotonic_ns() - 5_000_000_000);
        assert_eq!(r.tick(false), Flow::Continue);
        assert!(r.actions().is_empty());
        assert_eq!(r.state(), heartbeat_state::STALE_INPUTS);
        assert_eq!(r.stage.counts().stale_ticks, 2);

        // Fresh again: the next action starts a new episode.
        r.sense(monotonic_ns());
        assert_eq!(r.tick(false), Flow::Continue);
        let got = r.actions();
        assert_eq!(got.iter().map(|a| a.episode_step).collect::<Vec<_>>(), [0]);
        assert_eq!(r.state(), heartbeat_state::RUNNING);

        // A stop request ends the stage before another wait.
        assert_eq!(r.tick(true), Flow::Stop);
        let c = r.stage.counts();
        assert_eq!((c.ticks, c.published, c.publish_errors), (5, 3, 0));

        // Every step that published recorded its stages; every tick its wake-up.
        r.agg.drain();
        let n = |s: &str| r.agg.histogram(s).map_or(0, |h| h.len());
        assert_eq!(n(stages::INFERENCE), 3);
        assert_eq!(n(stages::OBSERVATION), 3);
        assert_eq!(n(stages::SENSOR_AGE), 3);
        assert_eq!(n(stages::WAKEUP), 5);
    }

    #[test]
    fn the_stage_ends_at_its_end_time_and_under_the_driver() {
        let mut r = rig("end");
        r.stage.limits.end_ns = Some(monotonic_ns());
        let report = rt::stage::Driver::free_running(MonotonicClock)
            .run(&mut r.stage, &AtomicBool::new(false))
            .unwrap();
        // The driver counts the tick that answered Stop; the stage ran no step.
        assert_eq!(report.ticks, 1);
        assert_eq!(r.stage.counts().ticks, 0);
        assert!(r.actions().is_empty());
    }
}
