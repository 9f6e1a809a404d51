//! A peer process for the bus tests: publishes or receives every message type, or tries to
//! open the bus with another layout version.

use anyhow::{Context, bail};
use apf_tests::{ProbeMessage, check_received};
use clap::{Parser, Subcommand};
use shm_types::*;
use std::io::Write;
use std::time::{Duration, Instant};

#[derive(Parser)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Publish `count` samples of every message type, 1 ms apart.
    Publish {
        #[arg(long)]
        count: u64,
    },
    /// Receive `count` samples of every type from the publisher id `from`, then exit 0.
    Receive {
        #[arg(long)]
        count: u64,
        #[arg(long)]
        from: u32,
    },
    /// Open every service claiming `layout_version`; report the outcome.
    Open {
        #[arg(long)]
        layout_version: u32,
    },
}

/// Publisher id this probe stamps.
const PROBE_ID: PublisherId = PublisherId::TOOL.instance(1);

macro_rules! all_types {
    ($mac:ident, $($arg:expr),*) => {{
        $mac!(ImuSample, imu, $($arg),*);
        $mac!(JoystickState, joystick, $($arg),*);
        $mac!(JointState, joint_state, $($arg),*);
        $mac!(JointCommand, joint_command, $($arg),*);
        $mac!(PolicyAction, policy_action, $($arg),*);
        $mac!(ControlStatus, control_status, $($arg),*);
        $mac!(LatencySnapshot, latency, $($arg),*);
        $mac!(Heartbeat, heartbeat, $($arg),*);
        $mac!(SwapRequest, swap_request, $($arg),*);
    }};
}

struct Rx<M: ProbeMessage> {
    sub: Subscriber<M>,
    next: u64,
}

impl<M: ProbeMessage> Rx<M> {
    fn poll(&mut self, from: PublisherId, start_ns: u64) -> anyhow::Result<()> {
        while let Some(m) = self.sub.recv().map_err(|e| anyhow::anyhow!("{e}"))? {
            let i = check_received(&m, from, start_ns, monotonic_ns())
                .map_err(|e| anyhow::anyhow!(e))?;
            if i != self.next {
                bail!("{}: expected sample {}, got {}", M::TOPIC, self.next, i);
            }
            self.next += 1;
        }
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    match args.cmd {
        Cmd::Publish { count } => {
            let bus = Bus::from_env("probe-pub")?;
            let mut imu = bus.imu()?.publisher(PROBE_ID)?;
            let mut joy = bus.joystick()?.publisher(PROBE_ID)?;
            let mut js = bus.joint_state()?.publisher(PROBE_ID)?;
            let mut jc = bus.joint_command()?.publisher(PROBE_ID)?;
            let mut pa = bus.policy_action()?.publisher(PROBE_ID)?;
            let mut cs = bus.control_status()?.publisher(PROBE_ID)?;
            let mut lat = bus.latency()?.publisher(PROBE_ID)?;
            let mut hb = bus.heartbeat()?.publisher(PROBE_ID)?;
            let mut sr = bus.swap_request()?.publisher(PROBE_ID)?;
            for i in 0..count {
                let sampled = monotonic_ns();
                imu.publish(ImuSample::probe(i), sampled)?;
                joy.publish(JoystickState::probe(i), sampled)?;
                js.publish(JointState::probe(i), sampled)?;
                jc.publish(JointCommand::probe(i), sampled)?;
                pa.publish(PolicyAction::probe(i), sampled)?;
                cs.publish(ControlStatus::probe(i), sampled)?;
                lat.publish(LatencySnapshot::probe(i), sampled)?;
                hb.publish(Heartbeat::probe(i), sampled)?;
                sr.publish(SwapRequest::probe(i), sampled)?;
                std::thread::sleep(Duration::from_millis(1));
            }
            // Stay alive until the receiver had time to read (samples live in our memory).
            std::thread::sleep(Duration::from_millis(200));
        }
        Cmd::Receive { count, from } => {
            let start = monotonic_ns();
            let bus = Bus::from_env("probe-sub")?;
            let from = PublisherId(from);
            let mut rx = (
                Rx::<ImuSample> {
                    sub: bus.imu()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<JoystickState> {
                    sub: bus.joystick()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<JointState> {
                    sub: bus.joint_state()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<JointCommand> {
                    sub: bus.joint_command()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<PolicyAction> {
                    sub: bus.policy_action()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<ControlStatus> {
                    sub: bus.control_status()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<LatencySnapshot> {
                    sub: bus.latency()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<Heartbeat> {
                    sub: bus.heartbeat()?.subscriber(512)?,
                    next: 0,
                },
                Rx::<SwapRequest> {
                    sub: bus.swap_request()?.subscriber(512)?,
                    next: 0,
                },
            );
            println!("ready");
            std::io::stdout().flush()?;
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                rx.0.poll(from, start)?;
                rx.1.poll(from, start)?;
                rx.2.poll(from, start)?;
                rx.3.poll(from, start)?;
                rx.4.poll(from, start)?;
                rx.5.poll(from, start)?;
                rx.6.poll(from, start)?;
                rx.7.poll(from, start)?;
                rx.8.poll(from, start)?;
                let got = [
                    rx.0.next, rx.1.next, rx.2.next, rx.3.next, rx.4.next, rx.5.next, rx.6.next,
                    rx.7.next, rx.8.next,
                ];
                if got.iter().all(|n| *n == count) {
                    println!("received {count} of each of {} types", got.len());
                    return Ok(());
                }
                if Instant::now() > deadline {
                    bail!("timed out; received per type: {got:?}");
                }
                std::thread::sleep(Duration::from_micros(200));
            }
        }
        Cmd::Open { layout_version } => {
            let root = std::env::var("APF_BUS").context("APF_BUS must be set")?;
            let bus = Bus::with_layout_version(&root, "probe-open", layout_version)?;
            macro_rules! open_one {
                ($ty:ty, $svc:ident, $bus:expr) => {
                    if let Err(e) = $bus.$svc() {
                        eprintln!("{e}");
                        std::process::exit(3);
                    }
                };
            }
            all_types!(open_one, bus);
            println!("opened all services");
        }
    }
    Ok(())
}
