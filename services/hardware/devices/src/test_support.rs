//! Test doubles the drivers' unit tests share: a clock the test sets and a transport that
//! hands out scripted chunks.

use crate::Clock;
use std::cell::Cell;
use std::collections::VecDeque;
use std::io::{self, Read};
use std::rc::Rc;

/// A clock the test sets (clones share the time).
#[derive(Clone)]
pub(crate) struct SetClock(pub(crate) Rc<Cell<u64>>);

impl Clock for SetClock {
    fn now_ns(&self) -> u64 {
        self.0.get()
    }
    /// Jumps to the deadline (the drivers never sleep on their clock; a test might).
    fn sleep_until(&self, deadline_ns: u64) {
        self.0.set(self.0.get().max(deadline_ns));
    }
}

/// Hands out one queued chunk per read (the rest of a chunk longer than the buffer on the
/// next), then "no data" (a timeout) until the next chunk.
pub(crate) struct Chunks(pub(crate) VecDeque<Vec<u8>>);

impl Read for Chunks {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let Some(mut c) = self.0.pop_front() else {
            return Err(io::ErrorKind::TimedOut.into());
        };
        if c.len() > buf.len() {
            self.0.push_front(c.split_off(buf.len()));
        }
        buf[..c.len()].copy_from_slice(&c);
        Ok(c.len())
    }
}
