//! What this robot's board is wired to. Change it here for another robot, rebuild, flash.

use lower_board::board::{BoardConfig, MotorSlot};
use lower_board::mit::MotorLimits;

/// The firmware's version as BoardInfo reports it (keep equal to Cargo.toml's `version`).
pub const FIRMWARE_VERSION: [u8; 3] = [0, 1, 0];

const fn slot(bus: u8, id: u8) -> MotorSlot {
    MotorSlot {
        bus,
        id,
        limits: MotorLimits::EC_A8112,
    }
}

/// Agile-PF: the left leg's three actuators on FDCAN1 (bus 0, ids 1..3), the right leg's on
/// FDCAN2 (bus 1, ids 4..6), in the project's joint order (`l_hip_abad`, `l_hip_pitch`,
/// `l_knee`, `r_hip_abad`, `r_hip_pitch`, `r_knee`). Three motors per bus keep a cycle's CAN
/// time near 0.8 ms (PROTOCOL.md section 11).
pub const BOARD: BoardConfig = BoardConfig {
    motors: [
        slot(0, 1),
        slot(0, 2),
        slot(0, 3),
        slot(1, 4),
        slot(1, 5),
        slot(1, 6),
    ],
    firmware_version: FIRMWARE_VERSION,
    // Three command/reply pairs on a 1 Mbit/s bus are at most 0.81 ms of wire time.
    reply_timeout_us: 1_000,
    idle_cycle_us: 10_000,
};

/// Whether the board's switched 24 V outputs (PC14 `POWER_24V_1`, PC13 `POWER_24V_2`) are
/// switched on at boot. Off: the actuators of Agile-PF take their power from the battery
/// directly, not through the board. Set it only if your motors hang off these outputs; the
/// board then powers them before it can talk to them, and their own start-up decides what
/// they do until the first frame.
pub const POWER_24V_AT_BOOT: bool = false;

/// The independent watchdog's timeout, µs: the board loop pets it at every wake-up (at least
/// every [`MAX_SLEEP_US`]); a hung loop resets the chip, which boots into damping.
pub const WATCHDOG_US: u32 = 50_000;

/// The board loop sleeps at most this long, µs.
pub const MAX_SLEEP_US: u64 = 5_000;
