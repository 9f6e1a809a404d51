//! Our protocol between the host computer (RDKX5) and the DM-MC02 lower board over USB CDC
//! serial: the `lower_board` crate's `protocol` module (one implementation for the host, the
//! simulator's board and the firmware), re-exported here where the drivers use it. The
//! normative description is `services/hardware/lower_board/PROTOCOL.md`.

pub use ::lower_board::protocol::*;
