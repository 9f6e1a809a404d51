//! Control's tick as a stage ([`rt::stage::Stage`]), ticked on absolute deadlines by a
//! periodic [`rt::stage::Driver`] that measures each tick's work.
//!
//! Every tick, in order: read the inputs (the newest joint state, IMU sample and joystick
//! state, a swap request, the policy's actions, waiting a bounded time for a due one, then the
//! operator's commands), let the tick lock follow the IMU, step the safety machine, build the
//! command, write it to the actuators, record the latency samples, publish the status. The
//! lock's correction moves the driver's next deadlines ([`Stage::deadline_shift_ns`]). After a
//! stop request (or the run's duration) the stage damps for 100 ms, then ends.
//!
//! None of it logs, allocates or takes a lock: latency samples and missed-tick reports leave
//! through wait-free rings, the status through the outbox thread.

use crate::actuators::Actuators;
use crate::command::{self, Demand};
use crate::config::ControlConfig;
use crate::report::{MissReport, Phase, TickPhases};
use crate::safety::{Decision, Inputs, SafetyMachine};
use crate::swap::ActionFilter;
use rt::clock::Clock;
use rt::latency::{LatencyAggregator, StageRecorder};
use rt::periodic::{MissCause, WorkCost};
use rt::stage::{Flow, Stage, StageReport, Tick};
use shm_types::*;
use std::sync::atomic::Ordering;

/// After a stop request the stage keeps damping this long, so the motors are safe, then ends.
const SHUTDOWN_DAMPING_NS: u64 = 100_000_000;

/// The ports the tick reads and writes; the stage owns them.
pub struct Ports<A> {
    /// IMU samples (projected gravity, freshness; the tick lock's clock).
    pub imu: Subscriber<ImuSample>,
    /// Joystick state (enable, e-stop, mode buttons).
    pub joystick: Subscriber<JoystickState>,
    /// The policies' actions.
    pub actions: Subscriber<PolicyAction>,
    /// Their arrival signal (`shm_types::arrival`), which a tick waiting for its action
    /// sleeps on; `None`: the wait polls the topic on the stage's clock.
    pub action_arrivals: Option<shm_types::ArrivalListener>,
    /// Where commands go and feedback comes from.
    pub actuators: A,
    /// Control's status, through the outbox thread.
    pub status: rt::outbox::Outbox<ControlStatus>,
}

/// What the helper threads hand the tick, read without a lock.
pub struct Links<'a> {
    /// The swap request listener's mailbox.
    pub swap: &'a crate::swap::Listener,
    /// The contract verdicts (`None`: no profile, every policy counts).
    pub contracts: Option<&'a crate::contract::ContractBook>,
    /// The operator command listener's shared counts and latch.
    pub operator: &'a crate::operator::Listener,
    /// The operator commands it checked, in order.
    pub operator_rx: rtrb::Consumer<u32>,
    /// Missed-tick reports, to the reporter thread (a full ring drops the report, not the tick).
    pub misses: rtrb::Producer<MissReport>,
}

impl<A> core::fmt::Debug for Ports<A> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Ports").finish_non_exhaustive()
    }
}

impl core::fmt::Debug for Links<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Links")
            .field("contracts", &self.contracts.is_some())
            .finish_non_exhaustive()
    }
}

/// The latency stages the tick records.
pub struct Recorders {
    jitter: StageRecorder,
    delay: StageRecorder,
    a2t: StageRecorder,
    /// The action delay's own parts besides `a2t`: sensor age, observation, inference,
    /// publish, tick → write.
    parts: [StageRecorder; 5],
    compute: StageRecorder,
    js_age: StageRecorder,
    lock: StageRecorder,
    /// How long a policy tick waited for its due action (`crate::wait`).
    wait: StageRecorder,
}

impl core::fmt::Debug for Recorders {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Recorders").finish_non_exhaustive()
    }
}

impl Recorders {
    /// Registers every stage of [`stages`] the tick records with `agg` (the reporter
    /// thread's).
    pub fn register(agg: &mut LatencyAggregator) -> Recorders {
        Recorders {
            jitter: agg.stage(stages::CONTROL_JITTER, 4096),
            delay: agg.stage(stages::ACTION_DELAY, 1024),
            a2t: agg.stage(stages::ACTION_TO_TICK, 1024),
            parts: [
                stages::DELAY_SENSOR_AGE,
                stages::DELAY_OBSERVATION,
                stages::DELAY_INFERENCE,
                stages::DELAY_PUBLISH,
                stages::TICK_TO_WRITE,
            ]
            .map(|name| agg.stage(name, 1024)),
            compute: agg.stage(stages::CONTROL_COMPUTE, 4096),
            js_age: agg.stage(stages::JOINT_STATE_AGE, 4096),
            lock: agg.stage(stages::TICK_LOCK_ERROR, 4096),
            wait: agg.stage(stages::ACTION_WAIT, 1024),
        }
    }
}

/// How the stage's run goes besides its config.
#[derive(Debug)]
pub struct Plan {
    /// When the stage was built (the safety machine's start, the first status's stamp).
    pub now_ns: u64,
    /// The tick grid's start (for the missed-tick reports' time since start).
    pub grid_start_ns: u64,
    /// Stop at this time as at a stop request (`None`: only at the request).
    pub end_ns: Option<u64>,
    /// Start with a software e-stop latched.
    pub estop_latched: bool,
    /// The trajectory player that stands in for the policy (see [`crate::excite`]).
    pub excite: Option<crate::excite::Player>,
    /// Ticks made slow on purpose (`--inject-overrun`).
    pub inject: Option<OverrunInjection>,
    /// The tick with this index panics (`--inject-panic tick:N`).
    pub panic_tick: Option<u64>,
}

/// The newest of every input, carried from tick to tick.
#[derive(Default)]
struct Latest {
    joint_state: Option<JointState>,
    imu_sample: Option<ImuSample>,
    joy: JoystickState,
    joystick_seen_ns: Option<u64>,
    action: Option<PolicyAction>,
}

/// The operator's commands one tick took.
#[derive(Default)]
struct OperatorCommands {
    enable: bool,
    estop: bool,
    estop_release: bool,
}

/// What the run counted about its own ticks: the driver's counts as they stood at each
/// wake-up, where each tick's time went, and the costliest tick.
#[derive(Default)]
struct TickLog {
    /// Ticks and missed deadlines up to this tick (what the driver counts, kept here from
    /// each tick's own misses so the status has them on the tick).
    counts: StageReport,
    /// Where this tick's time goes; at a wake-up still the previous tick's.
    phases: TickPhases,
    /// The previous tick's index.
    last_index: u64,
    /// Ticks that blocked in a system call.
    blocked_ticks: u64,
    /// The costliest tick so far: index, work, phases.
    worst: Option<(u64, WorkCost, TickPhases)>,
    /// When the stop request (or the duration's end) was first seen.
    shutdown_since: Option<u64>,
}

impl TickLog {
    /// Counts `tick` as the driver does: its misses by their cause.
    fn count<C>(&mut self, tick: &Tick<'_, C>) {
        self.counts.ticks += 1;
        self.counts.missed += tick.missed;
        match tick.cause {
            Some(MissCause::Overrun) => self.counts.overrun_misses += tick.missed,
            Some(MissCause::LateWakeup) => self.counts.late_wakeup_misses += tick.missed,
            None => {}
        }
    }

    /// What the previous tick's work cost, once it is known.
    fn account(&mut self, work: WorkCost) {
        self.blocked_ticks += u64::from(work.blocked);
        if self
            .worst
            .is_none_or(|(_, w, _)| work.own_ns() > w.own_ns())
        {
            self.worst = Some((self.last_index, work, self.phases));
        }
    }
}

/// Control's tick: the ports, the helpers' ends, the safety machine, the lock and the wait,
/// and what one tick carries to the next.
pub struct ControlStage<'a, A: Actuators> {
    cfg: &'a ControlConfig,
    ports: Ports<A>,
    links: Links<'a>,
    rec: Recorders,
    plan: Plan,
    machine: SafetyMachine,
    filter: ActionFilter,
    /// The tick grid's lock to the IMU.
    lock: crate::lock::TickLock,
    /// When a policy tick waits for its action.
    wait: crate::wait::ActionWait,
    latest: Latest,
    log: TickLog,
    /// The lock's step this tick, for the driver's next deadlines.
    shift_ns: i64,
    stale_action_ns: u64,
    swap_seen: u32,
    /// Swap requests naming a policy control is not receiving (counted with the refused
    /// operator commands); a swap follows only a policy whose actions are arriving.
    refused_swaps: u64,
    send_failures_in_row: u32,
    last_policy: u32,
    swaps: u64,
    excite_seq: u64,
    status: ControlStatus,
}

impl<A: Actuators> core::fmt::Debug for ControlStage<'_, A> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ControlStage")
            .field("state", &self.machine.state())
            .field("ticks", &self.log.counts.ticks)
            .finish_non_exhaustive()
    }
}

impl<'a, A: Actuators> ControlStage<'a, A> {
    /// The stage for `cfg`, passive, its first status ready for [`Stage::start`].
    pub fn new(
        cfg: &'a ControlConfig,
        ports: Ports<A>,
        links: Links<'a>,
        rec: Recorders,
        plan: Plan,
    ) -> ControlStage<'a, A> {
        let period = cfg.period_ns();
        let machine =
            SafetyMachine::new(cfg.clone(), plan.now_ns).with_estop_latched(plan.estop_latched);
        let status = ControlStatus {
            state: machine.state() as u32,
            reason: machine.reason() as u32,
            state_since_ns: machine.since_ns(),
            ..Default::default()
        };
        ControlStage {
            cfg,
            ports,
            links,
            rec,
            machine,
            filter: ActionFilter::default(),
            lock: crate::lock::TickLock::new(cfg.lock(), period),
            wait: crate::wait::ActionWait::new(cfg.action_wait_ns(), period),
            latest: Latest::default(),
            log: TickLog::default(),
            shift_ns: 0,
            stale_action_ns: (cfg.stale_action_ms * 1e6) as u64,
            swap_seen: 0,
            refused_swaps: 0,
            send_failures_in_row: 0,
            last_policy: 0,
            swaps: 0,
            excite_seq: 0,
            status,
            plan,
        }
    }

    /// The safety machine (its state, reason and counters).
    pub fn machine(&self) -> &SafetyMachine {
        &self.machine
    }

    /// The last status the tick published.
    pub fn status(&self) -> &ControlStatus {
        &self.status
    }

    /// Logs the end of the run: the ticks, the costliest one (with `last_work`, the last
    /// tick's, which no tick was handed: [`rt::stage::Driver::last_work`]), the lock and the
    /// action waits. At normal priority, after the driver returned.
    pub fn log_end(&mut self, last_work: Option<WorkCost>, report: &StageReport) {
        if let Some(w) = last_work {
            self.log.account(w);
        }
        if let Some((index, w, p)) = self.log.worst {
            tracing::info!(
                "{} ticks, {} of them blocked in a system call; the costliest was tick {index}: \
                 {} µs wall, {} µs CPU{} ({p})",
                report.ticks,
                self.log.blocked_ticks,
                w.wall_ns / 1_000,
                w.cpu_ns / 1_000,
                if w.blocked { ", blocked" } else { "" },
            );
        }
        let lock = &self.lock;
        tracing::info!(
            "tick lock {}: {}, phase error {} µs, lead {} µs, {} losses of the IMU",
            if self.cfg.lock_to_imu { "on" } else { "off" },
            lock_states::name(lock.state().code()),
            lock.phase_error_ns() / 1_000,
            lock.lead_ns() / 1_000,
            lock.losses()
        );
        let waits = self.wait.counts();
        tracing::info!(
            "action wait {} µs at most: {} policy ticks waited for their action, {} found it, {} \
             went on without",
            self.cfg.action_wait_ns() / 1_000,
            waits.waits,
            waits.found,
            waits.timeouts
        );
    }

    /// What the status outbox sent, dropped and failed (read after the outbox thread ended).
    pub fn status_stats(&self) -> rt::outbox::OutboxStats {
        self.ports.status.stats()
    }

    /// The wake-up's bookkeeping: the injected panic, the jitter, the previous tick's cost, a
    /// missed-tick report, the counts.
    fn begin<C>(&mut self, tick: &Tick<'_, C>) {
        if self.plan.panic_tick == Some(tick.index) {
            panic!("--inject-panic: tick {} panics on purpose", tick.index);
        }
        self.rec.jitter.record(tick.lateness_ns);
        if let Some(work) = tick.last_work {
            self.log.account(work);
        }
        if let Some(cause) = tick.cause {
            // Logged by the reporter thread; a full ring drops the report, not the tick.
            let _ = self.links.misses.push(MissReport {
                missed: tick.missed,
                index: tick.index,
                since_start_ns: tick.woke_ns.saturating_sub(self.plan.grid_start_ns),
                cause,
                last_work: tick.last_work.unwrap_or_default(),
                last_phases: self.log.phases,
                lateness_ns: tick.lateness_ns,
            });
        }
        self.log.count(tick);
        self.log.last_index = tick.index;
        self.log.phases.start(tick.woke_ns);
    }

    /// Whether the run is ending (a stop request, or the duration is up); notes when it began.
    fn stopping(&mut self, now: u64, stop_requested: bool) -> bool {
        let stopping = stop_requested || self.plan.end_ns.is_some_and(|e| now >= e);
        if stopping && self.log.shutdown_since.is_none() {
            self.log.shutdown_since = Some(now);
        }
        stopping
    }

    /// Whether control may follow `policy_id`: its contract matches the robot profile, or
    /// there is no profile.
    fn contract_ok(&self, policy_id: u32) -> bool {
        self.links
            .contracts
            .is_none_or(|b| b.verdict(policy_id) == crate::contract::Verdict::Matches)
    }

    /// Step 1: the newest of every input (feedback, IMU, joystick, a swap request, policy
    /// actions or the excitation player, operator commands), as the safety machine's inputs.
    fn read_inputs<C: Clock>(&mut self, clock: &C, now: u64, stopping: bool) -> Inputs {
        self.read_sensors();
        self.take_swap_request(now);
        if !self.take_actions() {
            self.await_due_action(clock, now);
        }
        // Operator commands after the actions: an e-stop sent while the tick waited for one
        // is taken by this tick.
        let commands = self.take_operator_commands();
        self.excite_action(now);
        self.log.phases.mark(Phase::Actions);
        let latest = &self.latest;
        Inputs {
            now_ns: now,
            read_ns: clock.now_ns(),
            joint_state: latest.joint_state,
            imu_sample_ns: latest.imu_sample.map(|s| s.header.sample_time_ns),
            gravity_body: latest
                .imu_sample
                .map_or([f32::NAN; 3], |s| s.projected_gravity()),
            action: latest.action,
            buttons: if latest.joy.connected != 0 {
                latest.joy.buttons
            } else {
                0
            },
            estop_command: commands.estop,
            estop_release: commands.estop_release,
            enable_command: commands.enable,
            joystick_seen_ns: latest.joystick_seen_ns,
            send_failures_in_row: self.send_failures_in_row,
            shutdown: stopping,
        }
    }

    /// The actuators' feedback, the newest IMU sample and joystick state.
    fn read_sensors(&mut self) {
        let latest = &mut self.latest;
        if let Some(js) = self.ports.actuators.poll() {
            latest.joint_state = Some(js);
        }
        self.log.phases.mark(Phase::Feedback);
        if let Ok(Some(s)) = self.ports.imu.latest() {
            latest.imu_sample = Some(s);
        }
        if let Ok(Some(j)) = self.ports.joystick.latest() {
            latest.joy = j;
            if j.connected != 0 {
                latest.joystick_seen_ns = Some(j.header.publish_time_ns);
            }
        }
        self.log.phases.mark(Phase::Sensors);
    }

    /// A swap request first: the switch happens at this tick boundary (`crate::swap`).
    fn take_swap_request(&mut self, now: u64) {
        let Some(policy_id) = self.links.swap.mailbox().take(&mut self.swap_seen) else {
            return;
        };
        if policy_id != 0 && !self.contract_ok(policy_id) {
            // Never switch to a policy whose contract was not checked or was refused.
            self.refused_swaps += 1;
            return;
        }
        match self.filter.request(policy_id, now, self.stale_action_ns) {
            crate::swap::Requested::Switched(Some(a)) => self.latest.action = Some(a),
            crate::swap::Requested::Switched(None) => {}
            crate::swap::Requested::Refused => self.refused_swaps += 1,
        }
    }

    /// Reads every policy action that arrived; returns whether a new one was taken.
    fn take_actions(&mut self) -> bool {
        let mut taken = false;
        while let Ok(Some(a)) = self.ports.actions.recv() {
            if self.plan.excite.is_none()
                && let Some(a) = self.filter.offer(a)
            {
                if self.contract_ok(a.policy_id) {
                    // Its sample → publish cost places the locked tick.
                    let (sampled, published) = (a.header.sample_time_ns, a.header.publish_time_ns);
                    if sampled > 0 && published >= sampled {
                        self.lock.action_cost(published - sampled);
                    }
                    self.wait.took(a.policy_id, a.header.seq, sampled);
                    self.latest.action = Some(a);
                    taken = true;
                } else {
                    self.status.unchecked_actions += 1;
                }
            }
        }
        taken
    }

    /// A policy tick whose action is due and not yet there waits for it, sleeping between
    /// reads, a bounded time (`crate::wait`).
    fn await_due_action<C: Clock>(&mut self, clock: &C, now: u64) {
        if self.plan.excite.is_some() || self.machine.state() != SafetyState::Policy {
            return;
        }
        let Some(until) = self.wait.due(now) else {
            return;
        };
        // Signals of actions already read would only end the first sleep early.
        if let Some(l) = &self.ports.action_arrivals {
            l.clear();
        }
        let mut t = clock.now_ns();
        let found = loop {
            if self.take_actions() {
                break true;
            }
            if t >= until {
                break false;
            }
            match &self.ports.action_arrivals {
                // Until the signal, looking at the topic every `RECHECK_NS` still (a policy
                // process that never signals is then later, not missed).
                Some(l) => {
                    let _ = l.wait(std::time::Duration::from_nanos(
                        (until - t).min(crate::wait::RECHECK_NS),
                    ));
                }
                None => clock.sleep_until((t + crate::wait::POLL_NS).min(until)),
            }
            t = clock.now_ns();
        };
        self.wait.ended(found);
        self.rec.wait.record(clock.now_ns().saturating_sub(now));
    }

    /// The operator's commands the listener checked since the last tick.
    fn take_operator_commands(&mut self) -> OperatorCommands {
        let mut taken = OperatorCommands::default();
        while let Ok(code) = self.links.operator_rx.pop() {
            match code {
                operator_commands::ENABLE => taken.enable = true,
                operator_commands::ESTOP => taken.estop = true,
                operator_commands::ESTOP_RELEASE => taken.estop_release = true,
                _ => continue,
            }
            self.status.operator_commands += 1;
        }
        taken
    }

    /// The excitation player's action in place of a policy's (see `crate::excite`).
    fn excite_action(&mut self, now: u64) {
        let Some(player) = self.plan.excite.as_mut() else {
            return;
        };
        // A fresh, valid action each tick once stand-up is done; the machine and the
        // command builder judge and clamp it like any policy's. In damping too, with the
        // stand pose (never applied there): the player is always ready, and an automatic
        // recovery from a starved input waits for a fresh action, as it would for a
        // policy's. The recovery stands up again and the player starts over, ramp first.
        let machine = &self.machine;
        let damping = machine.state() == SafetyState::Damping;
        if damping {
            player.restart();
        }
        let standing = damping
            || machine.state() == SafetyState::Policy
            || (machine.state() == SafetyState::StandUp
                && now.saturating_sub(machine.since_ns()) as f64 / 1e9 >= self.cfg.stand_up_s);
        if standing {
            self.excite_seq += 1;
            let mut a = PolicyAction {
                policy_id: crate::excite::EXCITE_POLICY_ID,
                flags: action_flags::VALID,
                q_target_rad: if damping {
                    self.cfg.stand_pose_rad
                } else {
                    player.targets(now)
                },
                ..Default::default()
            };
            a.header.seq = self.excite_seq;
            a.header.sample_time_ns = now;
            a.header.publish_time_ns = now;
            self.latest.action = Some(a);
        }
    }

    /// Step 2: the lock's step for the IMU sample this tick read (see `crate::lock`): how far
    /// to move the next deadlines.
    fn follow_imu(&mut self, deadline_ns: u64) -> i64 {
        let sample = self
            .latest
            .imu_sample
            .map(|s| (s.header.seq, s.header.sample_time_ns));
        let shift = self.lock.on_tick(deadline_ns, sample);
        if self.lock.tracked() {
            self.rec
                .lock
                .record(self.lock.phase_error_ns().unsigned_abs());
        }
        shift
    }

    /// Step 4: the joint command for the machine's decision, stamped with the action it
    /// carries out (or the tick).
    fn build_command(&mut self, now: u64, index: u64, decision: &Decision) -> JointCommand {
        self.links
            .operator
            .shared()
            .latched
            .store(self.machine.estop_latched(), Ordering::Relaxed);
        let state = self.latest.joint_state.unwrap_or_default();
        let mut cmd = command::build(self.cfg, decision.demand, &state);
        cmd.tick = index;
        if let (Demand::Track(_), Some(a)) = (decision.demand, self.latest.action)
            && self.machine.state() == SafetyState::Policy
        {
            cmd.policy_id = a.policy_id;
            cmd.action_seq = a.header.seq;
            cmd.header.sample_time_ns = a.header.sample_time_ns;
        } else {
            cmd.header.sample_time_ns = now;
        }
        cmd
    }

    /// Step 5: the command to the actuators; returns when it was written (0: it failed).
    fn write(&mut self, cmd: &JointCommand) -> u64 {
        let written = match self.ports.actuators.send(cmd) {
            Ok(t) => {
                self.send_failures_in_row = 0;
                t
            }
            Err(_) => {
                // Counted and published; a run of them is a fault on the next tick.
                self.send_failures_in_row = self.send_failures_in_row.saturating_add(1);
                self.status.send_failures += 1;
                0
            }
        };
        self.log.phases.mark(Phase::Send);
        written
    }

    /// Step 6: the latency samples of this tick (the action delay and its parts for a new
    /// action, the joint state's age, the tick's work) and the policy swaps.
    fn record<C: Clock>(&mut self, clock: &C, now: u64, written: u64, decision: &Decision) {
        if let Some(a) = decision.new_action {
            self.record_action(now, written, &a);
        }
        if let Some(js) = &self.latest.joint_state {
            self.rec
                .js_age
                .record(now.saturating_sub(js.header.sample_time_ns));
        }
        let work_ns = clock.now_ns().saturating_sub(now);
        self.rec.compute.record(work_ns);
    }

    /// The delay of an action at its first use, and its parts.
    fn record_action(&mut self, now: u64, written: u64, a: &PolicyAction) {
        // The tick's wake-up, or the action's publication if the tick waited for it: the
        // parts still add up to the delay (action → tick, then tick → write, from here).
        let taken_at = now.max(a.header.publish_time_ns);
        if written > 0 {
            self.rec
                .delay
                .record(written.saturating_sub(a.header.sample_time_ns));
            // The parts, from the action's own stamps (an action from an older policy
            // process without them, or with stamps out of order, is left out).
            let stamps = [
                a.header.sample_time_ns,
                a.obs_start_ns,
                a.obs_built_ns,
                a.inference_end_ns,
                a.header.publish_time_ns,
            ];
            if stamps[0] > 0 && stamps.windows(2).all(|w| w[0] <= w[1]) {
                for k in 0..4 {
                    self.rec.parts[k].record(stamps[k + 1] - stamps[k]);
                }
                self.rec.parts[4].record(written.saturating_sub(taken_at));
            }
        }
        self.rec
            .a2t
            .record(taken_at.saturating_sub(a.header.publish_time_ns));
        if self.last_policy != 0 && a.policy_id != self.last_policy {
            self.swaps += 1;
        }
        self.last_policy = a.policy_id;
    }

    /// Step 7: the status (state, reason, faults, counters, the lock), to the outbox.
    fn publish_status(&mut self, now: u64, decision: &Decision) {
        let machine = &self.machine;
        let c = machine.counters();
        let counts = self.log.counts;
        let status = &mut self.status;
        status.state = machine.state() as u32;
        status.reason = machine.reason() as u32;
        status.fault_flags = decision.faults;
        status.active_policy_id = self.last_policy;
        status.state_since_ns = machine.since_ns();
        status.ticks = counts.ticks;
        status.missed_ticks = counts.missed;
        status.overrun_ticks = counts.overrun_misses;
        status.late_wakeup_ticks = counts.late_wakeup_misses;
        status.estop_latched = u32::from(machine.estop_latched());
        status.enable_source = machine.enable_source();
        let commands = self.links.operator.shared();
        status.rejected_commands = commands.rejected.load(Ordering::Relaxed)
            + commands.dropped.load(Ordering::Relaxed)
            + self.links.swap.dropped()
            + self.refused_swaps;
        status.stale_actions = c.stale_actions + c.too_old_actions;
        status.invalid_actions = c.invalid_actions;
        status.policy_swaps = self.swaps;
        let ports = &self.ports;
        status.link_reopens = ports.actuators.link_reopens();
        status.lock_state = self.lock.state().code();
        status.lock_phase_error_ns =
            self.lock
                .phase_error_ns()
                .clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
        status.lock_lead_ns = self.lock.lead_ns();
        status.lock_losses = self.lock.losses();
        status.foreign_samples = ports.imu.rejected().total()
            + ports.joystick.rejected().total()
            + ports.actions.rejected().total()
            + ports.actuators.rejected();
        self.ports.status.publish(*status, now);
        self.log.phases.mark(Phase::Status);
    }

    /// `--inject-overrun`: every so many ticks, busy-wait after the command and status went
    /// out.
    fn inject_overrun<C: Clock>(&self, clock: &C, index: u64) {
        if let Some(inj) = self.plan.inject
            && index.is_multiple_of(inj.every_ticks)
        {
            clock.spin_until(clock.now_ns() + inj.busy_us * 1_000);
        }
    }
}

impl<A: Actuators, C: Clock> Stage<C> for ControlStage<'_, A> {
    /// The first status says where the machine starts (passive), before any input arrives.
    fn start(&mut self, _clock: &C) -> anyhow::Result<()> {
        self.ports.status.publish(self.status, self.plan.now_ns);
        Ok(())
    }

    fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
        self.begin(tick);
        let now = tick.woke_ns;
        let stopping = self.stopping(now, tick.stop_requested);
        let inputs = self.read_inputs(tick.clock, now, stopping);
        self.shift_ns = self.follow_imu(tick.deadline_ns);
        let decision = self.machine.step(&inputs);
        let cmd = self.build_command(now, tick.index, &decision);
        self.log.phases.mark(Phase::Decide);
        let written = self.write(&cmd);
        self.record(tick.clock, now, written, &decision);
        self.publish_status(now, &decision);
        self.inject_overrun(tick.clock, tick.index);
        // After a stop request, keep damping for a while so the motors are safe, then leave.
        if self
            .log
            .shutdown_since
            .is_some_and(|t| now.saturating_sub(t) > SHUTDOWN_DAMPING_NS)
        {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }

    fn deadline_shift_ns(&mut self) -> i64 {
        std::mem::take(&mut self.shift_ns)
    }
}

/// `--inject-overrun EVERY:MICROS`: a deliberately slow tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OverrunInjection {
    /// Every this many ticks (>= 1).
    pub every_ticks: u64,
    /// Busy-wait this long, µs (1..=1 000 000).
    pub busy_us: u64,
}

/// Stage names this process publishes.
pub mod stages {
    /// Wake-up lateness of the control tick.
    pub const CONTROL_JITTER: &str = "control_jitter";
    /// Command written − sample time of the observation behind the action (first use).
    pub const ACTION_DELAY: &str = "action_delay";
    /// Action published → control tick that consumed it.
    pub const ACTION_TO_TICK: &str = "action_to_tick";
    /// Action delay, part 1: the newest sensor sample → the policy step began.
    pub const DELAY_SENSOR_AGE: &str = "delay_sensor_age";
    /// Part 2: building the observation.
    pub const DELAY_OBSERVATION: &str = "delay_observation";
    /// Part 3: the models.
    pub const DELAY_INFERENCE: &str = "delay_inference";
    /// Part 4: inference end → the action published.
    pub const DELAY_PUBLISH: &str = "delay_publish";
    /// Part 6 (part 5 is [`ACTION_TO_TICK`]): the consuming tick's wake-up → its command
    /// written.
    pub const TICK_TO_WRITE: &str = "tick_to_write";
    /// The parts of [`ACTION_DELAY`] in order: for every applied action they add up to it
    /// exactly (each from the action's own stamps and the tick's).
    pub const ACTION_DELAY_PARTS: [&str; 6] = [
        DELAY_SENSOR_AGE,
        DELAY_OBSERVATION,
        DELAY_INFERENCE,
        DELAY_PUBLISH,
        ACTION_TO_TICK,
        TICK_TO_WRITE,
    ];
    /// Work of one tick (wake-up → command written).
    pub const CONTROL_COMPUTE: &str = "control_compute";
    /// The tick lock's phase error, absolute, per IMU sample while locked (`crate::lock`).
    pub const TICK_LOCK_ERROR: &str = "tick_lock_error";
    /// Age of the joint state at the tick.
    pub const JOINT_STATE_AGE: &str = "joint_state_age";
    /// A policy tick's wait for its due action, wake-up → the action read or the bound
    /// (`crate::wait`; only ticks that waited).
    pub const ACTION_WAIT: &str = "action_wait";
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::actuators::ActuatorError;
    use crate::lock::TickLock;
    use rt::clock::MockClock;
    use rt::periodic::PeriodicLoop;
    use rt::stage::Driver;
    use std::sync::atomic::AtomicBool;
    use std::sync::{Arc, Mutex};

    const P: u64 = 2_000_000;
    /// The mock clock's start (the grid's too): a grid moved earlier needs room below it.
    const T0: u64 = 1_000_000_000;

    /// Actuators that write down each command (its tick and mode) and can take long on one
    /// tick's write (on the mock clock), as a blocked serial write would.
    struct Fake {
        clock: MockClock,
        sent: Arc<Mutex<Vec<(u64, CommandMode)>>>,
        slow_write: Option<(u64, u64)>,
    }

    impl Actuators for Fake {
        fn send(&mut self, cmd: &JointCommand) -> Result<u64, ActuatorError> {
            if let Some((tick, ns)) = self.slow_write
                && tick == cmd.tick
            {
                self.clock.advance(ns);
            }
            self.sent.lock().unwrap().push((cmd.tick, cmd.mode()));
            Ok(self.clock.now_ns())
        }
        fn poll(&mut self) -> Option<JointState> {
            None
        }
    }

    /// A bus of the test's own (pid and time in the name: a recycled pid's leftovers are
    /// another bus).
    fn bus(tag: &str) -> Bus {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        Bus::new(
            &format!("apf-control-stage-{tag}-{}-{nanos}", std::process::id()),
            "control-stage-test",
        )
        .unwrap()
    }

    /// The stage on a test bus with its two listeners, ticked under a mock clock from `T0`;
    /// before each tick an IMU sample is published that arrived on the IMU's own 2 ms grid,
    /// `imu_phase_ns` after the tick grid's, and the stop flag is set at tick `stop_at`.
    struct Run {
        deadlines: Vec<u64>,
        /// (seq, arrival) of the IMU sample each tick read.
        samples: Vec<(u64, u64)>,
        report: StageReport,
        status: ControlStatus,
        state: SafetyState,
        sent: Vec<(u64, CommandMode)>,
        misses: Vec<MissReport>,
    }

    struct Ticked<'a> {
        stage: ControlStage<'a, Fake>,
        imu: Publisher<ImuSample>,
        imu_phase_ns: u64,
        deadlines: Vec<u64>,
        samples: Vec<(u64, u64)>,
        stop: Arc<AtomicBool>,
        stop_at: usize,
    }

    impl Stage<MockClock> for Ticked<'_> {
        fn start(&mut self, clock: &MockClock) -> anyhow::Result<()> {
            self.stage.start(clock)
        }
        fn process(&mut self, tick: &Tick<'_, MockClock>) -> Flow {
            let d = tick.deadline_ns;
            let arrival = d - (d + P - self.imu_phase_ns) % P;
            let h = self.imu.publish(ImuSample::default(), arrival).unwrap();
            self.samples.push((h.seq, arrival));
            self.deadlines.push(d);
            if self.deadlines.len() == self.stop_at {
                self.stop.store(true, Ordering::Relaxed);
            }
            self.stage.process(tick)
        }
        fn deadline_shift_ns(&mut self) -> i64 {
            Stage::<MockClock>::deadline_shift_ns(&mut self.stage)
        }
    }

    fn run(
        cfg: &ControlConfig,
        imu_phase_ns: u64,
        stop_at: usize,
        slow_write: Option<(u64, u64)>,
        late_wakeups: &[u64],
    ) -> Run {
        let bus = bus(&format!("{imu_phase_ns}-{stop_at}"));
        let clock = MockClock::new(T0);
        let sent = Arc::new(Mutex::new(Vec::new()));
        let swap = crate::swap::Listener::spawn(bus.root(), None).unwrap();
        let (operator, operator_rx) =
            crate::operator::Listener::spawn(bus.root(), 500_000_000, None, false, None).unwrap();
        let (misses, mut miss_rx) = rtrb::RingBuffer::<MissReport>::new(64);
        let mut outbox = rt::outbox::OutboxBuilder::new();
        let status = outbox.topic(PublisherId::CONTROL, 256, |bus, id| {
            bus.control_status()?.publisher(id)
        });
        let outbox_thread = outbox
            .spawn_helper(bus.root(), "control-stage-outbox")
            .unwrap();
        let imu = bus.imu().unwrap().publisher(PublisherId::TOOL).unwrap();
        let ports = Ports {
            imu: bus.imu().unwrap().subscriber(1).unwrap(),
            joystick: bus.joystick().unwrap().subscriber(1).unwrap(),
            actions: bus.policy_action().unwrap().subscriber(8).unwrap(),
            action_arrivals: None,
            actuators: Fake {
                clock: clock.clone(),
                sent: sent.clone(),
                slow_write,
            },
            status,
        };
        // As control does before its first tick (`crate::service::run`).
        ports.imu.connect().unwrap();
        let links = Links {
            swap: &swap,
            contracts: None,
            operator: &operator,
            operator_rx,
            misses,
        };
        let plan = Plan {
            now_ns: T0,
            grid_start_ns: T0,
            end_ns: None,
            estop_latched: false,
            excite: None,
            inject: None,
            panic_tick: None,
        };
        let rec = Recorders::register(&mut LatencyAggregator::new());
        let stop = Arc::new(AtomicBool::new(false));
        let mut ticked = Ticked {
            stage: ControlStage::new(cfg, ports, links, rec, plan),
            imu,
            imu_phase_ns,
            deadlines: Vec::new(),
            samples: Vec::new(),
            stop: stop.clone(),
            stop_at,
        };
        for late in late_wakeups {
            clock.push_lateness(*late);
        }
        let mut driver = Driver::periodic(PeriodicLoop::starting_at(clock, P, T0));
        let report = driver.run(&mut ticked, &stop).unwrap();
        drop(outbox_thread);
        let mut reports = Vec::new();
        while let Ok(m) = miss_rx.pop() {
            reports.push(m);
        }
        Run {
            deadlines: ticked.deadlines,
            samples: ticked.samples,
            report,
            status: *ticked.stage.status(),
            state: ticked.stage.machine().state(),
            sent: sent.lock().unwrap().clone(),
            misses: reports,
        }
    }

    /// The lock's correction reaches the driver: each deadline is the one before plus a
    /// period plus exactly the step the lock computed for that tick (a lock of the same
    /// config fed the same samples), and the grid ends locked at `arrival + lead`.
    #[test]
    fn the_tick_lock_moves_the_drivers_next_deadline_by_its_own_step() {
        let cfg = ControlConfig::default();
        assert!(cfg.lock_to_imu, "the lock is on by default");
        let r = run(&cfg, 700_000, 300, None, &[]);
        let mut lock = TickLock::new(cfg.lock(), P);
        let mut moved = 0;
        for k in 0..r.deadlines.len() - 1 {
            let shift = lock.on_tick(r.deadlines[k], Some(r.samples[k]));
            moved += u64::from(shift != 0);
            assert_eq!(
                r.deadlines[k + 1] as i64,
                r.deadlines[k] as i64 + P as i64 + shift,
                "tick {k}"
            );
        }
        assert!(moved > 10, "the grid was moved ({moved} steps)");
        let (last, (_, arrival)) = (r.deadlines.last().unwrap(), r.samples.last().unwrap());
        let lead = r.status.lock_lead_ns;
        assert_eq!(lead, lock.lead_ns());
        assert!(
            (last - arrival).abs_diff(lead) < 5_000,
            "the tick falls {} µs after the sample, the lead is {} µs",
            (last - arrival) / 1_000,
            lead / 1_000
        );
        assert_eq!(r.status.lock_state, lock_states::LOCKED);
        assert_eq!(r.report.missed, 0);
    }

    /// The status counts the ticks and the missed deadlines by cause as the driver does; each
    /// miss is reported with the previous tick's cost; a stop request damps for 100 ms, then
    /// the stage ends.
    #[test]
    fn misses_are_counted_by_cause_and_a_stop_damps_before_the_stage_ends() {
        let cfg = ControlConfig {
            lock_to_imu: false,
            ..ControlConfig::default()
        };
        // Tick 5's write takes 7 ms (an overrun: the deadlines of ticks 6 and 7 pass, tick 8
        // runs at once); the 10th sleep wakes 6.5 ms late (a late wake-up: two more pass).
        let mut late = vec![0; 9];
        late.push(6_500_000);
        let r = run(&cfg, 0, 20, Some((5, 7_000_000)), &late);
        assert_eq!(r.report.overrun_misses, 2);
        assert_eq!(r.report.late_wakeup_misses, 2);
        let s = &r.status;
        assert_eq!(
            (
                s.ticks,
                s.missed_ticks,
                s.overrun_ticks,
                s.late_wakeup_ticks
            ),
            (
                r.report.ticks,
                r.report.missed,
                r.report.overrun_misses,
                r.report.late_wakeup_misses
            )
        );
        let causes: Vec<(u64, MissCause)> = r.misses.iter().map(|m| (m.missed, m.cause)).collect();
        assert_eq!(
            causes,
            [(2, MissCause::Overrun), (2, MissCause::LateWakeup)]
        );
        // The stop was set during tick 20; from the next tick on the stage damps, and ends on
        // the first tick more than 100 ms after the first that saw the stop.
        let stopped_at = r.deadlines[20];
        let last = *r.deadlines.last().unwrap();
        assert_eq!(last - stopped_at, SHUTDOWN_DAMPING_NS + P);
        // Never enabled, it stays passive through the stop, a command every tick.
        assert_eq!(r.state, SafetyState::Passive);
        assert_eq!(r.sent.len() as u64, r.report.ticks, "one command a tick");
        assert!(r.sent.windows(2).all(|w| w[0].0 < w[1].0), "in tick order");
    }
}
