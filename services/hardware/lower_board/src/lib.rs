//! The DM-MC02 lower board's logic, in `no_std` Rust with no allocation: one implementation of
//! the protocol between the host computer and the board, used by the host's drivers
//! (`devices`), by the simulator's board, and by the firmware
//! (`services/hardware/lower_board/firmware`).
//!
//! | module | what |
//! | --- | --- |
//! | [`cobs`] | Consistent Overhead Byte Stuffing, the framing on the USB byte stream |
//! | [`crc`] | CRC-32C, the frames' checksum |
//! | [`protocol`] | the host ↔ board messages, encoder, streaming decoder (`PROTOCOL.md`) |
//! | [`mit`] | the MIT CAN codec the board speaks to the EC-A8112 actuators |
//! | [`board`] | the board's state machine: command timeout, motor modes, zeroing, faults, feedback |
//!
//! Nothing here touches hardware or a clock: bytes and times go in, frames come out. Every
//! float from outside is checked before use and every conversion saturates explicitly.
#![cfg_attr(not(test), no_std)]

pub mod board;
pub mod cobs;
pub mod crc;
pub mod mit;
pub mod protocol;
