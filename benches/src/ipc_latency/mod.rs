//! One-way IPC latency between two processes: iceoryx2 (polled and event wake-up), a Unix
//! domain socket and UDP on loopback, for `shm_types::JointState` and a 4 KiB payload.
//!
//! The measuring process receives; for each case it opens the receiving end, then starts
//! itself again (`current_exe() __peer ...`) as the sender, pinned to another core. The sender
//! sends at a fixed rate on absolute deadlines ([`rt::periodic::PeriodicLoop`]) and stamps
//! each message with [`shm_types::monotonic_ns`] just before the send call; the receiver
//! stamps it again once the payload is in its own memory, and records the difference in an
//! HDR histogram. Warm-up messages are sent first and not measured.
//!
//! Sender wake-up: by default the sender sleeps in `clock_nanosleep` until each deadline and
//! sends straight after waking. With `--spin-us N` every case also runs a second time, right
//! after the first, with a sender that sleeps until N µs before the deadline and busy-waits the
//! rest ([`rt::periodic::PeriodicLoop::with_spin_ns`]), so the send runs on a CPU that is
//! already awake; those cases are marked `+spinN` and compared only with each other.
//!
//! Scheduling: with `--priority N` the sender and the *blocking* receivers run SCHED_FIFO N.
//! The polled receiver stays SCHED_OTHER unless `--fifo-poll` is given, because a thread
//! spinning at RT priority on a 2-core machine is throttled by the kernel
//! (`sched_rt_runtime_us`), which shows up as lost or multi-millisecond samples.
//!
//! Contention: every case records how contended the machine was while it ran (steal, and CPU
//! used outside this process and its sender, [`rt::host::Contention`]); the table shows it
//! per row and the JSON stores it per case.

pub mod message;
pub mod report;
pub mod transport;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use report::{CaseResult, Grant, Machine, PeerReport, Report, Settings};
use rt::clock::MonotonicClock;
use rt::periodic::PeriodicLoop;
use rt::thread::RtSetup;
use shm_types::monotonic_ns;
use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::Duration;
use transport::{PayloadKind, Recorder, Rendezvous, Step, Transport, WAIT_SLICE};

/// Command line.
#[derive(Debug, Parser)]
#[command(
    name = "ipc_latency",
    about = "One-way IPC latency between two pinned processes: iceoryx2 polled / event, Unix \
             socket, UDP loopback; prints p50/p99/p99.9/max per case"
)]
pub struct Cli {
    #[command(subcommand)]
    peer: Option<Hidden>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Debug, Subcommand)]
enum Hidden {
    /// The sending process of one case (started by the benchmark itself).
    #[command(name = "__peer", hide = true)]
    Peer(PeerArgs),
}

/// Options of a benchmark run.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Measured samples per case.
    #[arg(long, default_value_t = 12_000)]
    pub count: u64,
    /// Warm-up samples per case, sent before the measured ones and not recorded.
    #[arg(long, default_value_t = 200)]
    pub warmup: u64,
    /// Send rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// Core of the sending process.
    #[arg(long, default_value_t = 0)]
    pub cpu_pub: usize,
    /// Core of the receiving thread.
    #[arg(long, default_value_t = 1)]
    pub cpu_sub: usize,
    /// Both cores at once, `PUB,SUB` (overrides --cpu-pub/--cpu-sub).
    #[arg(long, value_parser = parse_cpu_pair)]
    pub cpu: Option<(usize, usize)>,
    /// Do not pin either process.
    #[arg(long)]
    pub no_pin: bool,
    /// SCHED_FIFO priority (1..=99) for the sender and the blocking receivers.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub priority: Option<u8>,
    /// Also run the spinning iox2-poll receiver at SCHED_FIFO (expect RT throttling on 2 cores).
    #[arg(long, requires = "priority")]
    pub fifo_poll: bool,
    /// `mlockall` in both processes (needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK).
    #[arg(long)]
    pub mlock: bool,
    /// Hold a PM QoS request of at most this idle-exit latency (µs, `/dev/cpu_dma_latency`,
    /// system-wide) for the whole run, as `cyclictest` does: keeps idle cores out of deep
    /// idle states (needs root; warns and goes on without).
    #[arg(long)]
    pub cpu_latency_us: Option<u32>,
    /// Also run every case with a sender that sleeps until this many µs before each deadline
    /// and busy-waits to it before sending (the send then runs on a warm CPU, not straight
    /// out of `clock_nanosleep`); each such case runs right after its sleeping baseline.
    #[arg(long)]
    pub spin_us: Option<u32>,
    /// Transports to run, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = Transport::ALL)]
    pub transports: Vec<Transport>,
    /// Payloads to run, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = PayloadKind::ALL)]
    pub payloads: Vec<PayloadKind>,
    /// Also write the results as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// How long the sender keeps its ports open after the last message, ms.
    #[arg(long, default_value_t = 50, hide = true)]
    pub linger_ms: u64,
    /// Passed by `cargo bench` to harness-less benches; ignored.
    #[arg(long, hide = true)]
    pub bench: bool,
}

#[derive(Debug, Clone, Args)]
struct PeerArgs {
    #[arg(long, value_enum)]
    transport: Transport,
    #[arg(long, value_enum)]
    payload: PayloadKind,
    #[arg(long)]
    count: u64,
    #[arg(long)]
    warmup: u64,
    #[arg(long)]
    rate: f64,
    #[arg(long)]
    cpu: Option<usize>,
    #[arg(long)]
    priority: Option<u8>,
    #[arg(long)]
    mlock: bool,
    #[arg(long)]
    root: String,
    #[arg(long, default_value = "")]
    addr: String,
    #[arg(long)]
    linger_ms: u64,
    /// Spin this long before each deadline instead of sleeping to it, µs (0: sleep only).
    #[arg(long, default_value_t = 0)]
    spin_us: u32,
}

fn parse_cpu_pair(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("'{s}': expected PUB,SUB, e.g. 0,1"))?;
    let a = a.trim().parse().map_err(|e| format!("'{a}': {e}"))?;
    let b = b.trim().parse().map_err(|e| format!("'{b}': {e}"))?;
    Ok((a, b))
}

impl RunArgs {
    fn cpus(&self) -> (Option<usize>, Option<usize>) {
        if self.no_pin {
            return (None, None);
        }
        let (p, s) = self.cpu.unwrap_or((self.cpu_pub, self.cpu_sub));
        (Some(p), Some(s))
    }

    fn period_ns(&self) -> u64 {
        (1e9 / self.rate).round() as u64
    }
}

/// Entry point of both the `ipc_latency` binary and the `ipc_latency` bench.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.peer {
        Some(Hidden::Peer(args)) => peer(&args),
        None => run(&cli.run),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ipc_latency: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn validate(args: &RunArgs) -> Result<()> {
    if !(args.rate.is_finite() && args.rate > 0.0 && args.rate <= 100_000.0) {
        bail!("--rate {} Hz: expected 0 < rate <= 100000", args.rate);
    }
    if args.count == 0 {
        bail!("--count must be at least 1");
    }
    if args.transports.is_empty() || args.payloads.is_empty() {
        bail!("no case selected (--transports / --payloads)");
    }
    if let Some(us) = args.spin_us
        && (us == 0 || u64::from(us) * 1_000 >= args.period_ns())
    {
        bail!(
            "--spin-us {us}: expected 0 < spin < the send period ({} us at {} Hz)",
            args.period_ns() / 1_000,
            args.rate
        );
    }
    Ok(())
}

/// Runs every selected case and prints the table; fails if a case could not run.
pub fn run(args: &RunArgs) -> Result<()> {
    validate(args)?;
    let _cpu_latency = args
        .cpu_latency_us
        .and_then(|us| match rt::thread::hold_cpu_latency(us) {
            Ok(g) => {
                println!(
                    "cpu latency: holding a PM QoS request of <= {us} us (/dev/cpu_dma_latency)"
                );
                Some(g)
            }
            Err(e) => {
                eprintln!("warning: {e}");
                None
            }
        });
    let machine = Machine::describe();
    let (cpu_pub, cpu_sub) = args.cpus();
    // Sender modes: sleeping (the baseline), then spinning if asked, adjacent per transport so
    // both see the same machine.
    let modes: Vec<Option<u32>> = std::iter::once(None)
        .chain(args.spin_us.map(Some))
        .collect();
    let cases: Vec<(Transport, PayloadKind, Option<u32>)> = args
        .payloads
        .iter()
        .flat_map(|p| args.transports.iter().map(move |t| (*t, *p)))
        .flat_map(|(t, p)| modes.iter().map(move |m| (t, p, *m)))
        .collect();
    let per_case_s = (args.warmup + args.count) as f64 / args.rate;
    println!(
        "ipc_latency: one-way latency, two processes, {} samples per case (+{} warm-up) at {} Hz; \
         {} cases, ~{:.0} s",
        args.count,
        args.warmup,
        args.rate,
        cases.len(),
        per_case_s * cases.len() as f64
    );
    println!(
        "machine: {}, {} logical CPUs, kernel {}, clocksource {}, sched_rt_runtime_us {}, \
         loadavg {}",
        machine.cpu_model,
        machine.logical_cpus,
        machine.kernel,
        machine.clocksource,
        machine.sched_rt_runtime_us,
        machine.loadavg_at_start
    );
    let pin = |c: Option<usize>| c.map_or("not pinned".to_string(), |c| format!("CPU {c}"));
    println!(
        "asked: sender {}, receiver {}; {}",
        pin(cpu_pub),
        pin(cpu_sub),
        match (args.priority, args.fifo_poll) {
            (None, _) => "no SCHED_FIFO (--priority N to ask)".to_string(),
            (Some(p), false) => format!(
                "SCHED_FIFO {p} for the sender and the blocking receivers; the spinning \
                 iox2-poll receiver stays SCHED_OTHER (RT throttling on 2 cores)"
            ),
            (Some(p), true) => format!("SCHED_FIFO {p} for everything, spinning receiver too"),
        }
    );
    println!(
        "sender wake-up: clock_nanosleep to each deadline{}",
        args.spin_us.map_or(String::new(), |us| format!(
            "; and, in the +spin{us} cases, clock_nanosleep to {us} us before it, then a busy \
             wait to it"
        ))
    );
    let mut results = Vec::with_capacity(cases.len());
    for (idx, (t, p, spin_us)) in cases.iter().copied().enumerate() {
        eprint!(
            "  {:<18} {:<11} ... ",
            report::case_name(t, spin_us),
            p.name()
        );
        let started = monotonic_ns();
        // The case's window: its receiving thread and its sender, reaped inside run_case.
        let meter = crate::contention::start(&format!("case {}", t.name()));
        let mut r = run_case(args, idx, t, p, spin_us);
        r.contention = crate::contention::finish(meter, &format!("case {}", t.name()));
        eprintln!(
            "{:.1} s{}",
            (monotonic_ns() - started) as f64 / 1e9,
            r.error
                .as_deref()
                .map_or(String::new(), |e| format!(" FAILED: {e}"))
        );
        results.push(r);
    }
    report::fill_ratios(&mut results);
    println!();
    print!("{}", report::table(&results));
    println!(
        "latency = receive time (payload in the receiver's memory) - send time (stamped just \
         before the send call), CLOCK_MONOTONIC; sender/receiver = core and policy granted; \
         steal%/outside% = CPU stolen by the hypervisor / used outside the case's two \
         processes, % of all {} cores over the case",
        machine.logical_cpus
    );
    let mut warned = std::collections::BTreeSet::new();
    for r in &results {
        for w in r.receiver.warnings.iter().chain(&r.sender.grant.warnings) {
            if warned.insert(w.clone()) {
                println!("warning: {w}");
            }
        }
        if r.sender.spin_late > 0 {
            println!(
                "note: {} {}: {} wake-ups came after the deadline, past the {} us spin window",
                report::case_name(r.transport, r.sender_spin_us),
                r.payload.name(),
                r.sender.spin_late,
                r.sender_spin_us.unwrap_or(0)
            );
        }
        if r.sender.overruns > 0 || r.sender.send_errors > 0 || r.out_of_order > 0 {
            println!(
                "note: {} {}: sender missed {} periods, {} send errors; {} out-of-order, {} \
                 receive errors",
                report::case_name(r.transport, r.sender_spin_us),
                r.payload.name(),
                r.sender.overruns,
                r.sender.send_errors,
                r.out_of_order,
                r.receive_errors
            );
        }
    }
    for g in report::goal_lines(&results) {
        println!("{g}");
    }
    if crate::contention::any_contended(results.iter().map(|r| r.contention.as_ref())) {
        println!("{}", crate::contention::CONTENDED_NOTE);
    }
    if let Some(path) = &args.json {
        let report = Report {
            machine,
            settings: Settings {
                count: args.count,
                warmup: args.warmup,
                rate_hz: args.rate,
                cpu_pub,
                cpu_sub,
                priority: args.priority,
                fifo_poll: args.fifo_poll,
                mlock: args.mlock,
                spin_us: args.spin_us,
                command: std::env::args().collect::<Vec<_>>().join(" "),
            },
            cases: results.clone(),
        };
        let text = serde_json::to_string_pretty(&report).context("serialising the results")?;
        std::fs::write(path, text + "\n")
            .with_context(|| format!("writing the results to {}", path.display()))?;
        println!("results written to {}", path.display());
    }
    let failed = results.iter().filter(|r| r.error.is_some()).count();
    if failed > 0 {
        bail!("{failed} of {} cases failed", results.len());
    }
    Ok(())
}

/// Runs one case in a fresh thread (so each case gets exactly the policy it asks for).
fn run_case(
    args: &RunArgs,
    idx: usize,
    t: Transport,
    p: PayloadKind,
    spin_us: Option<u32>,
) -> CaseResult {
    let fifo_requested = args.priority.is_some() && (!t.spins() || args.fifo_poll);
    let a = args.clone();
    let joined = std::thread::Builder::new()
        .name(format!("rx-{}", t.name()))
        .spawn(move || receive_case(&a, idx, t, p, spin_us, fifo_requested))
        .map_err(anyhow::Error::from)
        .and_then(|h| {
            h.join()
                .map_err(|_| anyhow::anyhow!("the receiving thread panicked"))
        });
    let mut r = match joined.and_then(|r| r) {
        Ok(r) => r,
        Err(e) => CaseResult::failed(t, p, args.count, format!("{e:#}")),
    };
    r.sender_spin_us = spin_us;
    r
}

/// Stops the receive loop when the sender has exited (and everything is drained) or the
/// case overran its deadline. Looks at the child at most every 20 ms.
struct Watch {
    deadline_ns: u64,
    next_check_ns: u64,
    timed_out: bool,
}

impl Watch {
    fn should_stop(&mut self, child: &mut Child) -> bool {
        let now = monotonic_ns();
        if now < self.next_check_ns {
            return false;
        }
        self.next_check_ns = now + 20_000_000;
        if now > self.deadline_ns {
            self.timed_out = true;
            return true;
        }
        !matches!(child.try_wait(), Ok(None))
    }
}

fn receive_case(
    args: &RunArgs,
    idx: usize,
    t: Transport,
    p: PayloadKind,
    spin_us: Option<u32>,
    fifo_requested: bool,
) -> Result<CaseResult> {
    let (cpu_pub, cpu_sub) = args.cpus();
    let outcome = RtSetup {
        cpu: cpu_sub,
        fifo_priority: if fifo_requested { args.priority } else { None },
        lock_memory: args.mlock,
        prefault_stack_bytes: 256 * 1024,
    }
    .apply();
    let pid = std::process::id();
    let root = format!("apf-bench-{pid}-{idx}");
    let uds_name = format!("apf-ipc-latency-{pid}-{idx}");
    let (mut source, at) = transport::open_source(t, p, &root, &uds_name)
        .with_context(|| format!("opening the receiving end of {} {}", t.name(), p.name()))?;
    let mut child = spawn_peer(args, t, p, &at, cpu_pub, spin_us)?;

    let mut rec = Recorder::new(args.warmup, args.count);
    let expected_ns = (args.warmup + args.count) * args.period_ns();
    let mut watch = Watch {
        deadline_ns: monotonic_ns() + expected_ns + expected_ns / 2 + 10_000_000_000,
        next_check_ns: 0,
        timed_out: false,
    };
    if t.spins() {
        let mut empty: u32 = 0;
        loop {
            match source.poll(&mut rec) {
                Step::Got => {
                    if rec.done() {
                        break;
                    }
                }
                Step::Empty => {
                    empty = empty.wrapping_add(1);
                    if empty.is_multiple_of(1024) && watch.should_stop(&mut child) {
                        break;
                    }
                    core::hint::spin_loop();
                }
            }
        }
    } else {
        loop {
            match source.wait(&mut rec, WAIT_SLICE) {
                Step::Got => {
                    if rec.done() {
                        break;
                    }
                }
                Step::Empty => {
                    if watch.should_stop(&mut child) {
                        break;
                    }
                }
            }
        }
    }
    // Whatever is still queued belongs to this case.
    while source.poll(&mut rec) == Step::Got {}

    if watch.timed_out {
        let _ = child.kill();
    }
    let status = child.wait().context("waiting for the sending process")?;
    let mut out = String::new();
    if let Some(mut s) = child.stdout.take() {
        s.read_to_string(&mut out)
            .context("reading the sending process's report")?;
    }
    let sender: Option<PeerReport> = out.lines().rev().find_map(|l| serde_json::from_str(l).ok());

    let mut r = CaseResult::from_histogram(t, p, args.count, rec.histogram());
    r.out_of_order = rec.out_of_order();
    r.receive_errors = rec.errors();
    r.receiver = Grant::from_outcome(&outcome, fifo_requested);
    r.sender = sender.clone().unwrap_or_default();
    if watch.timed_out {
        r.error = Some(format!(
            "timed out after receiving {} of {} samples",
            rec.received(),
            args.count
        ));
    } else if !status.success() || sender.is_none() {
        r.error = Some(format!("the sending process ended with {status}"));
    }
    Ok(r)
}

fn spawn_peer(
    args: &RunArgs,
    t: Transport,
    p: PayloadKind,
    at: &Rendezvous,
    cpu_pub: Option<usize>,
    spin_us: Option<u32>,
) -> Result<Child> {
    let exe = std::env::current_exe().context("locating this executable to start the sender")?;
    let mut cmd = Command::new(&exe);
    cmd.arg("__peer")
        .args(["--transport", t.name()])
        .args(["--payload", p.name()])
        .args(["--count", &args.count.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--rate", &args.rate.to_string()])
        .args(["--root", &at.root])
        .args(["--addr", &at.addr])
        .args(["--linger-ms", &args.linger_ms.to_string()]);
    if let Some(c) = cpu_pub {
        cmd.args(["--cpu", &c.to_string()]);
    }
    if let Some(prio) = args.priority {
        cmd.args(["--priority", &prio.to_string()]);
    }
    if args.mlock {
        cmd.arg("--mlock");
    }
    if let Some(us) = spin_us {
        cmd.args(["--spin-us", &us.to_string()]);
    }
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting the sender {} __peer", exe.display()))
}

/// Allows the calling thread on every configured CPU again.
///
/// The sender is forked from the receiver's thread and inherits its one-CPU affinity, and
/// `rt::thread::pin_current_thread` only offers the CPUs of the current mask
/// (`core_affinity::get_core_ids`), so pinning to the sender's own core would be refused.
fn widen_affinity() {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) }.clamp(1, 1024) as usize;
    // SAFETY: an all-zero cpu_set_t is the empty set; CPU_SET stays inside the set because
    // n <= 1024 = CPU_SETSIZE; sched_setaffinity reads exactly size_of::<cpu_set_t>() bytes.
    // Failure leaves the old mask, and the pinning that follows then reports it.
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for cpu in 0..n {
            libc::CPU_SET(cpu, &mut set);
        }
        libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

/// The sending process of one case.
fn peer(args: &PeerArgs) -> Result<()> {
    if args.cpu.is_some() {
        // Inherited from the receiver's pinned thread; see `widen_affinity`.
        widen_affinity();
    }
    let outcome = RtSetup {
        cpu: args.cpu,
        fifo_priority: args.priority,
        lock_memory: args.mlock,
        prefault_stack_bytes: 256 * 1024,
    }
    .apply();
    let at = Rendezvous {
        root: args.root.clone(),
        addr: args.addr.clone(),
    };
    let mut sink = transport::open_sink(args.transport, args.payload, &at).with_context(|| {
        format!(
            "opening the sending end of {} {}",
            args.transport.name(),
            args.payload.name()
        )
    })?;
    let period_ns = (1e9 / args.rate).round() as u64;
    let spin_ns = u64::from(args.spin_us) * 1_000;
    anyhow::ensure!(
        spin_ns < period_ns,
        "--spin-us {} is not below the period",
        args.spin_us
    );
    let mut lp = PeriodicLoop::new(MonotonicClock, period_ns).with_spin_ns(spin_ns);
    let total = args.warmup + args.count;
    let mut send_errors = 0;
    let mut spin_late = 0;
    let mut send_call = rt::latency::new_histogram();
    for seq in 1..=total {
        let tick = lp.wait_next();
        if spin_ns > 0 && tick.spun_ns == 0 && seq > args.warmup {
            spin_late += 1;
        }
        let t0 = monotonic_ns();
        if sink.send(seq).is_err() {
            send_errors += 1;
        }
        if seq > args.warmup {
            rt::latency::record_clamped(&mut send_call, monotonic_ns() - t0);
        }
    }
    // Keep the ports open until the receiver has surely drained the last message.
    std::thread::sleep(Duration::from_millis(args.linger_ms));
    let report = PeerReport {
        grant: Grant::from_outcome(&outcome, args.priority.is_some()),
        sent: total,
        send_errors,
        overruns: lp.missed(),
        spin_late,
        send_call_p50_ns: send_call.value_at_quantile(0.5),
        send_call_p99_ns: send_call.value_at_quantile(0.99),
    };
    println!(
        "{}",
        serde_json::to_string(&report).context("serialising the sender's report")?
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_pairs_parse_and_override_the_single_flags() {
        assert_eq!(parse_cpu_pair("0,1"), Ok((0, 1)));
        assert_eq!(parse_cpu_pair(" 3 , 2 "), Ok((3, 2)));
        assert!(parse_cpu_pair("1").is_err());
        let cli = Cli::try_parse_from(["x", "--cpu", "1,0", "--cpu-pub", "5"]).unwrap();
        assert_eq!(cli.run.cpus(), (Some(1), Some(0)));
        let cli = Cli::try_parse_from(["x", "--no-pin"]).unwrap();
        assert_eq!(cli.run.cpus(), (None, None));
    }

    #[test]
    fn cargo_bench_flag_is_accepted_and_defaults_cover_every_case() {
        let cli = Cli::try_parse_from(["x", "--bench"]).unwrap();
        assert!(cli.peer.is_none());
        assert_eq!(cli.run.transports, Transport::ALL);
        assert_eq!(cli.run.payloads, PayloadKind::ALL);
        assert_eq!(cli.run.period_ns(), 1_000_000);
    }

    #[test]
    fn fifo_for_the_spinning_receiver_needs_a_priority_and_bad_rates_are_refused() {
        assert!(Cli::try_parse_from(["x", "--fifo-poll"]).is_err());
        assert!(Cli::try_parse_from(["x", "--priority", "0"]).is_err());
        let cli = Cli::try_parse_from(["x", "--rate", "0"]).unwrap();
        assert!(validate(&cli.run).is_err());
    }

    #[test]
    fn the_spin_window_must_fit_in_the_period() {
        let ok = Cli::try_parse_from(["x", "--spin-us", "50"]).unwrap();
        assert_eq!(ok.run.spin_us, Some(50));
        validate(&ok.run).unwrap();
        for bad in [["x", "--spin-us", "0"], ["x", "--spin-us", "1000"]] {
            let cli = Cli::try_parse_from(bad).unwrap();
            let e = validate(&cli.run).unwrap_err().to_string();
            assert!(e.contains("--spin-us"), "{e}");
        }
    }
}
