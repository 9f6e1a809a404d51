//! A helper thread that lives as long as its owner: dropping the [`Background`] raises the
//! thread's stop flag and joins it. The set's listeners (control's operator and swap
//! listeners, [`crate::PeerWatch`]) each poll a topic or a folder on one.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

/// A running helper thread; stops and is joined when dropped.
#[derive(Debug)]
pub struct Background {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Background {
    /// Spawns thread `name` running `body(stop)`; `body` must return soon after `stop` is set
    /// (it polls it between its waits).
    pub fn spawn(
        name: &str,
        body: impl FnOnce(&AtomicBool) + Send + 'static,
    ) -> std::io::Result<Background> {
        let stop = Arc::new(AtomicBool::new(false));
        let handle = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name(name.to_string())
                .spawn(move || body(&stop))?
        };
        Ok(Background {
            stop,
            handle: Some(handle),
        })
    }

    /// Whether `stop` asks the thread to end (for bodies: `while !Background::stopping(stop)`).
    pub fn stopping(stop: &AtomicBool) -> bool {
        stop.load(Ordering::Relaxed)
    }
}

impl Drop for Background {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU32;

    #[test]
    fn dropping_it_stops_and_joins_the_thread() {
        let turns = Arc::new(AtomicU32::new(0));
        let ended = Arc::new(AtomicBool::new(false));
        let b = {
            let (turns, ended) = (turns.clone(), ended.clone());
            Background::spawn("test-background", move |stop| {
                while !Background::stopping(stop) {
                    turns.fetch_add(1, Ordering::Relaxed);
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                ended.store(true, Ordering::Relaxed);
            })
            .unwrap()
        };
        while turns.load(Ordering::Relaxed) < 3 {
            std::thread::yield_now();
        }
        assert!(!ended.load(Ordering::Relaxed));
        drop(b);
        // Joined: the body has returned by the time the drop does.
        assert!(ended.load(Ordering::Relaxed));
    }
}
