//! `apf slow-actions RUN`: where the slowest actions of a recorded run lost their time.
//!
//! The report's action delay says how long, not why. This reads the run's recording (the
//! logger's MCAP) and, for every action whose sample → take time is over a threshold, splits
//! it into what each side can show on its own:
//! - **sample late**: how much later the IMU sample was stamped on arrival than its neighbours
//!   say it was due (the IMU's own 500 Hz grid: `min(stamp - (prev + period), stamp - (next -
//!   period))`): a frame held on its way from the device (or the simulator) to sensing;
//! - **step**: sample stamp → action published (sensing, inference's wake-up, observation,
//!   network, publish);
//! - **tick late**: how much later the control tick that took the action woke than its
//!   neighbouring ticks say it was due (the same rule on the control grid);
//! - **waited**: the rest, the action waiting for a tick (it came after the tick meant for it,
//!   or the tick was placed late).
//!
//! The largest part names the action's cause. "Take" is when control's tick used the action:
//! its wake-up, or the action's arrival when the tick waited for it (as control counts
//! `action_to_tick`); the report's `action_delay` adds the write after it (`tick_to_write`).

use anyhow::{Context as _, bail};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// `apf slow-actions` arguments.
#[derive(Debug, clap::Args)]
pub struct SlowArgs {
    /// A run folder (`apf up --run-dir`; its `log/*.mcap`) or an MCAP file.
    pub run: PathBuf,
    /// Actions slower than this (sample → take), µs, are split.
    #[arg(long, default_value_t = 300.0)]
    pub over_us: f64,
    /// How many of the slowest to list.
    #[arg(long, default_value_t = 10)]
    pub list: usize,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Refuse a recording larger than this many bytes (it is read whole).
    #[arg(long, default_value_t = 4 << 30)]
    pub max_file_bytes: u64,
}

#[derive(Deserialize)]
struct Header {
    seq: u64,
    sample_time_ns: u64,
    publish_time_ns: u64,
}

#[derive(Deserialize)]
struct Stamped {
    header: Header,
}

#[derive(Deserialize)]
struct Action {
    header: Header,
    imu_seq: u64,
}

#[derive(Deserialize)]
struct Command {
    action_seq: u64,
    tick: u64,
}

#[derive(Deserialize)]
struct Status {
    header: Header,
    ticks: u64,
    missed_ticks: u64,
}

/// What the recording holds that the split needs.
#[derive(Default)]
struct Recording {
    /// IMU sample stamps by sequence number.
    imu: BTreeMap<u64, u64>,
    actions: Vec<Action>,
    /// The first tick that applied each action, by the action's sequence number.
    first_tick: HashMap<u64, u64>,
    /// Each tick's wake-up (its status's sample stamp), by tick number (missed ones counted,
    /// as a command's `tick`).
    tick_woke: BTreeMap<u64, u64>,
}

/// Why one action was slow, µs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Parts {
    /// Seconds into the recording (from its first IMU sample).
    pub at_s: f64,
    /// The action's sequence number.
    pub action_seq: u64,
    /// Sample stamp → take.
    pub delay_us: f64,
    pub sample_late_us: f64,
    pub step_us: f64,
    pub tick_late_us: f64,
    pub waited_us: f64,
}

impl Parts {
    /// The largest part's name.
    pub fn cause(&self) -> &'static str {
        let parts = [
            (self.sample_late_us, CAUSES[0]),
            (self.step_us, CAUSES[1]),
            (self.tick_late_us, CAUSES[2]),
            (self.waited_us, CAUSES[3]),
        ];
        parts
            .iter()
            .fold(parts[0], |best, p| if p.0 > best.0 { *p } else { best })
            .1
    }
}

/// The causes, in the order the table lists them.
pub const CAUSES: [&str; 4] = ["sample late", "step", "tick late", "waited"];

/// The split of a run's slow actions.
#[derive(Debug, Serialize)]
pub struct Split {
    pub file: PathBuf,
    /// Actions with a take time.
    pub actions: usize,
    /// Their mean sample → take time, µs (the report's delay parts before `tick_to_write`).
    pub mean_us: f64,
    pub over_us: f64,
    /// The slow ones' count by cause.
    pub causes: BTreeMap<&'static str, usize>,
    /// IMU frames late by more than `over_us` against their neighbours: of all frames, and
    /// of the frames whose sample an action used (frames that started a policy step).
    pub imu_late: ImuLate,
    /// The slow ones, slowest first.
    pub slow: Vec<Parts>,
}

/// How many IMU frames came late, by the IMU's own grid.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ImuLate {
    /// Frames late, of `frames`.
    pub late: usize,
    pub frames: usize,
    /// Of them, frames an action used, late, of `trigger_frames`.
    pub trigger_late: usize,
    pub trigger_frames: usize,
}

/// Counts `rec`'s IMU frames late by more than `over_ns` (see [`lateness`]).
fn imu_late(rec: &Recording, over_ns: u64) -> ImuLate {
    let Some(period) = period(&rec.imu) else {
        return ImuLate::default();
    };
    let late = |k: u64| lateness(&rec.imu, k, period) > over_ns;
    let triggers: std::collections::BTreeSet<u64> = rec
        .actions
        .iter()
        .map(|a| a.imu_seq)
        .filter(|k| rec.imu.contains_key(k))
        .collect();
    ImuLate {
        late: rec.imu.keys().filter(|&&k| late(k)).count(),
        frames: rec.imu.len(),
        trigger_late: triggers.iter().filter(|&&k| late(k)).count(),
        trigger_frames: triggers.len(),
    }
}

/// The recording of `run`: the file itself, or the one MCAP in its `log/` folder.
fn recording_file(run: &Path) -> anyhow::Result<PathBuf> {
    if run.is_file() {
        return Ok(run.to_path_buf());
    }
    let dir = run.join("log");
    let mut found: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("{} has no log/ folder of recordings", run.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    found.sort();
    match found.as_slice() {
        [one] => Ok(one.clone()),
        [] => bail!("{}: no .mcap recording", dir.display()),
        many => bail!(
            "{}: {} recordings; name one: {}",
            dir.display(),
            many.len(),
            many.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn read(file: &Path, max_bytes: u64) -> anyhow::Result<Recording> {
    let buf = gap::data::read_capped(file, max_bytes, "--max-file-bytes")?;
    let stream =
        mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
            .with_context(|| format!("{} is not an MCAP file", file.display()))?;
    let mut rec = Recording::default();
    for (index, m) in stream.enumerate() {
        // A cut-off last message (a run stopped hard) ends the reading; what came before
        // counts. Nothing readable at all is no recording.
        let m = match m {
            Ok(m) => m,
            Err(e) if index == 0 => bail!("{} is not an MCAP file: {e}", file.display()),
            Err(_) => break,
        };
        let what = || format!("{}: a message on {}", file.display(), m.channel.topic);
        match m.channel.topic.as_str() {
            "/apf/imu" => {
                let s: Stamped = serde_json::from_slice(&m.data).with_context(what)?;
                rec.imu.insert(s.header.seq, s.header.sample_time_ns);
            }
            "/apf/policy_action" => {
                rec.actions
                    .push(serde_json::from_slice(&m.data).with_context(what)?);
            }
            "/apf/joint_command" => {
                let c: Command = serde_json::from_slice(&m.data).with_context(what)?;
                if c.action_seq != 0 {
                    rec.first_tick.entry(c.action_seq).or_insert(c.tick);
                }
            }
            "/apf/control_status" => {
                let s: Status = serde_json::from_slice(&m.data).with_context(what)?;
                // A command's tick number counts the missed deadlines too.
                rec.tick_woke
                    .insert(s.ticks + s.missed_ticks, s.header.sample_time_ns);
            }
            _ => {}
        }
    }
    Ok(rec)
}

/// The median interval between successive entries of `stamps` (consecutive keys only), ns.
fn period(stamps: &BTreeMap<u64, u64>) -> Option<u64> {
    let mut d: Vec<u64> = stamps
        .iter()
        .zip(stamps.iter().skip(1))
        .filter(|((k0, _), (k1, _))| *k1 - *k0 == 1)
        .map(|((_, t0), (_, t1))| t1.saturating_sub(*t0))
        .collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    Some(*d.select_nth_unstable(mid).1)
}

/// How much later entry `k` came than its neighbours on a grid of `period` say it was due,
/// ns (0 when it was not late, or has no neighbour).
fn lateness(stamps: &BTreeMap<u64, u64>, k: u64, period: u64) -> u64 {
    let Some(&t) = stamps.get(&k) else { return 0 };
    let by_prev = k
        .checked_sub(1)
        .and_then(|p| stamps.get(&p))
        .map(|p| t as i128 - (*p + period) as i128);
    let by_next = stamps
        .get(&(k + 1))
        .map(|n| t as i128 - (*n as i128 - period as i128));
    match (by_prev, by_next) {
        (Some(a), Some(b)) => a.min(b).max(0) as u64,
        (Some(a), None) | (None, Some(a)) => a.max(0) as u64,
        (None, None) => 0,
    }
}

/// Actions taken by a tick, their mean sample → take time (µs), and every one slower than
/// `over_ns`, split.
struct Taken {
    n: usize,
    mean_us: f64,
    slow: Vec<Parts>,
}

/// Splits every action of `rec` slower than `over_ns`.
fn split(rec: &Recording, over_ns: u64) -> Taken {
    let (Some(imu_period), Some(tick_period)) = (period(&rec.imu), period(&rec.tick_woke)) else {
        return Taken {
            n: 0,
            mean_us: 0.0,
            slow: Vec::new(),
        };
    };
    let t0 = rec.imu.values().next().copied().unwrap_or(0);
    let us = |ns: u64| ns as f64 / 1e3;
    let mut n = 0;
    let mut sum_ns = 0u64;
    let mut slow = Vec::new();
    for a in &rec.actions {
        let Some(&tick) = rec.first_tick.get(&a.header.seq) else {
            continue;
        };
        let Some(&woke) = rec.tick_woke.get(&tick) else {
            continue;
        };
        n += 1;
        let sampled = a.header.sample_time_ns;
        let published = a.header.publish_time_ns.max(sampled);
        let taken = woke.max(published);
        let delay = taken - sampled;
        sum_ns += delay;
        if delay <= over_ns {
            continue;
        }
        let tick_late = lateness(&rec.tick_woke, tick, tick_period);
        slow.push(Parts {
            at_s: sampled.saturating_sub(t0) as f64 / 1e9,
            action_seq: a.header.seq,
            delay_us: us(delay),
            sample_late_us: us(lateness(&rec.imu, a.imu_seq, imu_period)),
            step_us: us(published - sampled),
            tick_late_us: us(tick_late.min(taken - published)),
            waited_us: us((taken - published).saturating_sub(tick_late)),
        });
    }
    slow.sort_by(|a, b| b.delay_us.total_cmp(&a.delay_us));
    Taken {
        n,
        mean_us: us(sum_ns) / n.max(1) as f64,
        slow,
    }
}

/// Reads `run`'s recording (at most `max_bytes`) and splits its actions slower than
/// `over_us`.
pub fn analyse(run: &Path, over_us: f64, max_bytes: u64) -> anyhow::Result<Split> {
    if !(over_us.is_finite() && over_us >= 0.0) {
        bail!("--over-us must be a finite number of µs >= 0, got {over_us}");
    }
    let file = recording_file(run)?;
    let rec = read(&file, max_bytes)?;
    if rec.actions.is_empty() {
        bail!(
            "{}: no policy actions recorded (a run that never reached the policy?)",
            file.display()
        );
    }
    let taken = split(&rec, (over_us * 1e3) as u64);
    let mut causes: BTreeMap<&'static str, usize> = CAUSES.iter().map(|c| (*c, 0)).collect();
    for p in &taken.slow {
        *causes.entry(p.cause()).or_default() += 1;
    }
    Ok(Split {
        imu_late: imu_late(&rec, (over_us * 1e3) as u64),
        file,
        actions: taken.n,
        mean_us: taken.mean_us,
        over_us,
        causes,
        slow: taken.slow,
    })
}

/// `apf slow-actions`.
pub fn run(args: &SlowArgs) -> anyhow::Result<()> {
    let s = analyse(&args.run, args.over_us, args.max_file_bytes)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    let pct = |k: usize| 100.0 * k as f64 / s.actions.max(1) as f64;
    println!(
        "{}: {} actions taken by a tick (mean {:.0} µs from sample to take); {} slower than {} \
         µs ({:.1} %)",
        s.file.display(),
        s.actions,
        s.mean_us,
        s.slow.len(),
        s.over_us,
        pct(s.slow.len())
    );
    for c in CAUSES {
        println!(
            "  {c:<12} {:>6}  ({:.1} % of actions)",
            s.causes[c],
            pct(s.causes[c])
        );
    }
    let l = s.imu_late;
    let of = |k: usize, n: usize| 100.0 * k as f64 / n.max(1) as f64;
    println!(
        "IMU frames late by more than {} µs: {} of {} ({:.2} %); of the {} that started a step, {} \
         ({:.2} %)",
        s.over_us,
        l.late,
        l.frames,
        of(l.late, l.frames),
        l.trigger_frames,
        l.trigger_late,
        of(l.trigger_late, l.trigger_frames)
    );
    if s.slow.is_empty() {
        return Ok(());
    }
    println!(
        "slowest {} (µs): at s, action, delay = step + tick late + waited; sample late",
        args.list.min(s.slow.len())
    );
    for p in s.slow.iter().take(args.list) {
        println!(
            "  {:>8.3} s  #{:<6} {:>7.0} = {:>6.0} + {:>6.0} + {:>6.0};  {:>6.0}  {}",
            p.at_s,
            p.action_seq,
            p.delay_us,
            p.step_us,
            p.tick_late_us,
            p.waited_us,
            p.sample_late_us,
            p.cause()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const US: u64 = 1_000;

    /// 50 Hz actions on a 500 Hz IMU and control grid: sample k at k·2 ms, the action 100 µs
    /// later, control's tick 200 µs after the sample.
    fn steady(n: u64) -> Recording {
        let mut rec = Recording::default();
        for k in 0..n * 10 {
            rec.imu.insert(k, 1_000_000 + k * 2_000 * US);
            rec.tick_woke
                .insert(k, 1_000_000 + k * 2_000 * US + 200 * US);
        }
        for i in 0..n {
            let k = i * 10 + 5;
            let sampled = rec.imu[&k];
            rec.actions.push(Action {
                header: Header {
                    seq: i + 1,
                    sample_time_ns: sampled,
                    publish_time_ns: sampled + 100 * US,
                },
                imu_seq: k,
            });
            rec.first_tick.insert(i + 1, k);
        }
        rec
    }

    #[test]
    fn a_steady_run_has_no_slow_action() {
        let t = split(&steady(20), 300 * US);
        assert_eq!(t.n, 20);
        assert!((t.mean_us - 200.0).abs() < 1e-9, "{}", t.mean_us);
        assert!(t.slow.is_empty(), "{:?}", t.slow);
    }

    #[test]
    fn each_cause_is_named_by_its_own_part() {
        let mut rec = steady(20);
        // Action 3's sample held 1.2 ms on its way: stamped late, the action misses its tick
        // and waits for the next.
        let k = 25;
        *rec.imu.get_mut(&k).unwrap() += 1_200 * US;
        let a = &mut rec.actions[2];
        a.header.sample_time_ns += 1_200 * US;
        a.header.publish_time_ns += 1_200 * US;
        rec.first_tick.insert(3, k + 1);
        // Action 6's tick woke 700 µs late.
        *rec.tick_woke.get_mut(&55).unwrap() += 700 * US;
        // Action 9's step took 600 µs; its tick waited for it.
        rec.actions[8].header.publish_time_ns += 500 * US;
        // Action 12 came after its tick and waited for the next one: a tick placed too early.
        rec.actions[11].header.publish_time_ns += 150 * US;
        rec.first_tick.insert(12, 116);
        let Taken { n, slow, .. } = split(&rec, 300 * US);
        assert_eq!(n, 20);
        let cause = |seq: u64| slow.iter().find(|p| p.action_seq == seq).map(Parts::cause);
        assert_eq!(cause(3), Some("sample late"), "{slow:?}");
        assert_eq!(cause(6), Some("tick late"), "{slow:?}");
        assert_eq!(cause(9), Some("step"), "{slow:?}");
        assert_eq!(cause(12), Some("waited"), "{slow:?}");
        assert_eq!(slow.len(), 4, "{slow:?}");
        // Slowest first, and the parts of each add up to its delay.
        assert!(slow.windows(2).all(|w| w[0].delay_us >= w[1].delay_us));
        for p in &slow {
            let sum = p.step_us + p.tick_late_us + p.waited_us;
            assert!((sum - p.delay_us).abs() < 1e-6, "{p:?}");
        }
        let late = slow.iter().find(|p| p.action_seq == 6).unwrap();
        assert!((late.tick_late_us - 700.0).abs() < 1e-6, "{late:?}");
        // Only action 3's frame was late, and an action used it.
        assert_eq!(
            imu_late(&rec, 300 * US),
            ImuLate {
                late: 1,
                frames: 200,
                trigger_late: 1,
                trigger_frames: 20
            }
        );
    }

    #[test]
    fn a_file_that_is_no_recording_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("notes.mcap");
        std::fs::write(&bad, "not a recording").unwrap();
        let e = analyse(&bad, 300.0, 1 << 20).unwrap_err();
        assert!(
            format!("{e:#}").contains("notes.mcap is not an MCAP file"),
            "{e:#}"
        );
        let e = analyse(dir.path(), 300.0, 1 << 20).unwrap_err();
        assert!(format!("{e:#}").contains("no log/ folder"), "{e:#}");
        let e = analyse(&bad, f64::NAN, 1 << 20).unwrap_err();
        assert!(format!("{e:#}").contains("--over-us"), "{e:#}");
        let e = analyse(&bad, 300.0, 4).unwrap_err();
        assert!(format!("{e:#}").contains("--max-file-bytes"), "{e:#}");
    }
}
