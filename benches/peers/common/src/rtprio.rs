//! Pinning and priority with plain libc calls, for the implementations that use nothing of
//! this project's runtime (bare iceoryx2, dora, copper): the core, `SCHED_FIFO`, memory locked
//! as it is touched, 256 KiB of stack touched. The one difference from
//! `rt::thread::RtSetup::loop_thread` (which the project's own implementation uses): rt first
//! populates and locks every page mapped at the call (`MCL_CURRENT` alone), only later mappings
//! on touch; here every mapping, current ones too, is locked on touch (`MCL_ONFAULT`), the least
//! a peer would be given. That difference is most of the RSS gap in the table.

use crate::StageSettings;

/// Applies `s` to the calling thread; returns one line per refused step.
pub fn apply(s: StageSettings) -> Vec<String> {
    let mut warnings = Vec::new();
    // SAFETY: plain syscalls on the calling thread with valid, initialised arguments.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(s.cpu, &mut set);
        if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
            warnings.push(format!("pin to core {}: {}", s.cpu, errno()));
        }
        let param = libc::sched_param {
            sched_priority: i32::from(s.fifo_priority),
        };
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
            warnings.push(format!("SCHED_FIFO {}: {}", s.fifo_priority, errno()));
        }
        if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE | libc::MCL_ONFAULT) != 0 {
            warnings.push(format!("mlockall: {}", errno()));
        }
    }
    prefault_stack();
    for w in &warnings {
        eprintln!("peers: {w}; continuing without it");
    }
    warnings
}

fn errno() -> std::io::Error {
    std::io::Error::last_os_error()
}

#[inline(never)]
fn prefault_stack() {
    let mut buf = [0u8; 256 * 1024];
    for i in (0..buf.len()).step_by(4096) {
        // SAFETY: in-bounds volatile write to a local buffer.
        unsafe { std::ptr::write_volatile(&mut buf[i], 1) };
    }
    std::hint::black_box(&buf);
}
