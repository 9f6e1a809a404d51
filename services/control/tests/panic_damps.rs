//! Every exit path damps, a panic's too: control's tick panicking, or one of its helper
//! threads, sends the board a damping frame (what damping mode sends: kp 0, kd `damping_kd`,
//! no torque) before the process ends with exit 101. The test plays the lower board over a
//! pseudo-terminal; control runs passive (no inputs), so every command before the panic is a
//! `Disabled` one and a damping frame can only come from the panic path.

use devices::joint_bus::BoardEndpoint;
use devices::lower_board::{
    BoardInfo, COMMAND_TIMEOUT_MS, JointCommandFrame, JointMode, Message, PROTOCOL_VERSION,
};
use devices::serial::{NoWaitTty, pty_pair};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const CONTROL: &str = env!("CARGO_BIN_EXE_apf-control");
const WATCHDOG: Duration = Duration::from_secs(60);

/// What the board saw and how control ended.
struct Outcome {
    commands: Vec<JointCommandFrame>,
    code: Option<i32>,
    stderr: String,
}

/// Runs control against a board played here, with `--inject-panic inject`, until it exits.
fn run_control_until_it_panics(inject: &str) -> Outcome {
    let (master, path, slave) = pty_pair().unwrap();
    let master = NoWaitTty::new(master).unwrap();
    let exited = Arc::new(AtomicBool::new(false));
    let board = {
        let exited = exited.clone();
        std::thread::spawn(move || {
            let mut board = BoardEndpoint::new(master);
            let mut commands = Vec::new();
            let mut idle_after_exit = 0;
            loop {
                match board.poll() {
                    Ok(Some(frame)) => match frame.message {
                        Message::InfoRequest => {
                            board
                                .send(&Message::BoardInfo(BoardInfo {
                                    protocol_version: PROTOCOL_VERSION,
                                    joint_count: 6,
                                    firmware_version: [0, 1, 0],
                                    command_timeout_ms: COMMAND_TIMEOUT_MS,
                                    ..Default::default()
                                }))
                                .unwrap();
                        }
                        Message::JointCommand(c) => commands.push(c),
                        _ => {}
                    },
                    Ok(None) if exited.load(Ordering::Relaxed) => {
                        idle_after_exit += 1;
                        if idle_after_exit > 10 {
                            return commands;
                        }
                        std::thread::sleep(Duration::from_millis(1));
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(1)),
                    // Control's side closed: everything it wrote has been read.
                    Err(_) => return commands,
                }
            }
        })
    };
    let bus = format!(
        "apf-panic-damps-{}-{}",
        std::process::id(),
        inject.replace(':', "-")
    );
    let mut child = Command::new(CONTROL)
        .args([
            "--board",
            &path,
            "--board-wait-s",
            "5",
            "--inject-panic",
            inject,
        ])
        .env("APF_BUS", &bus)
        .env_remove("APF_RUN_DIR")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut stderr, &mut s);
        s
    });
    let started = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > WATCHDOG {
            let _ = child.kill();
            panic!("watchdog: control did not end after its injected panic");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    exited.store(true, Ordering::Relaxed);
    drop(slave);
    let commands = board.join().unwrap();
    Outcome {
        commands,
        code: status.code(),
        stderr: reader.join().unwrap(),
    }
}

/// The board's last word was the damping command of control's config (the defaults: no
/// `--config`), after nothing but `Disabled` ones (the hook writes it once more just before
/// the exit, so it may come twice).
fn assert_damped_last(o: &Outcome) {
    let kd = control::ControlConfig::default().damping_kd;
    let first_damping = o
        .commands
        .iter()
        .position(|c| c.joints[0].mode == JointMode::Damping)
        .unwrap_or_else(|| {
            panic!(
                "no damping frame among the {} commands the board received:\n{}",
                o.commands.len(),
                o.stderr
            )
        });
    let (before, damping) = o.commands.split_at(first_damping);
    assert!(!before.is_empty(), "control never ticked before the panic");
    assert!(
        before
            .iter()
            .all(|c| c.joints.iter().all(|j| j.mode == JointMode::Disabled)),
        "a passive control sent something else than Disabled before the panic:\n{}",
        o.stderr
    );
    assert!(damping.len() <= 2, "{} damping frames", damping.len());
    for c in damping {
        for j in &c.joints {
            assert_eq!(
                j.mode,
                JointMode::Damping,
                "after the damping: {c:?}\n{}",
                o.stderr
            );
            assert_eq!(
                (j.kp_nm_per_rad, j.kd_nm_s_per_rad, j.tau_ff_nm),
                (0.0, kd, 0.0),
                "{}",
                o.stderr
            );
        }
    }
}

#[test]
fn a_panic_in_the_tick_damps_the_board_and_ends_the_process_with_101() {
    let o = run_control_until_it_panics("tick:200");
    assert_eq!(o.code, Some(101), "{}", o.stderr);
    assert!(
        o.stderr.contains("thread 'main' panicked at")
            && o.stderr.contains("tick 200 panics on purpose"),
        "{}",
        o.stderr
    );
    assert_damped_last(&o);
}

#[test]
fn a_panic_in_a_helper_thread_damps_the_board_and_ends_the_process_with_101() {
    let o = run_control_until_it_panics("helper:300");
    assert_eq!(o.code, Some(101), "{}", o.stderr);
    assert!(
        o.stderr
            .contains("thread 'control-inject-panic' panicked at")
            && o.stderr.contains("a helper thread panics on purpose"),
        "{}",
        o.stderr
    );
    assert_damped_last(&o);
}
