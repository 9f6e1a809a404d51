//! Control's helper threads ([`spawn_helper`]), and the bus listeners among them (swap
//! requests, policy contracts): each has its own bus node and subscriber off the control core,
//! drains what the topic kept before control's first tick, then drains on a poll period until
//! dropped.

use anyhow::Context as _;
use shm_types::{Background, Bus};
use std::time::Duration;

/// What a listener is.
pub(crate) struct Spec {
    /// Thread name.
    pub thread: &'static str,
    /// Its bus node's name.
    pub node: &'static str,
    /// What errors call it ("the swap request listener").
    pub what: &'static str,
    /// How often it drains.
    pub poll: Duration,
}

/// A helper thread of control ([`Background`]: stopped and joined when dropped) that runs
/// `body` after [`rt::thread::become_helper`], as [`rt::thread::spawn_helper`] does: normal
/// scheduling, off every core a real-time thread of the process was pinned to, no CPU number
/// given. Spawn it after the tick's thread was pinned (`crate::service::run`).
pub(crate) fn spawn_helper(
    name: &str,
    body: impl FnOnce(&std::sync::atomic::AtomicBool) + Send + 'static,
) -> std::io::Result<Background> {
    Background::spawn(name, move |stop| {
        rt::thread::become_helper();
        body(stop)
    })
}

/// Starts the listener `spec` on `root`, a helper thread ([`spawn_helper`]): it subscribes with `subscribe` on its own node, drains once, and this returns when that is
/// done (or with the reason it could not subscribe); after that it drains every `spec.poll`
/// until the returned thread is dropped.
pub(crate) fn spawn<S: 'static>(
    spec: Spec,
    root: &str,
    subscribe: impl FnOnce(&Bus) -> anyhow::Result<S> + Send + 'static,
    mut drain: impl FnMut(&S) + Send + 'static,
) -> anyhow::Result<Background> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let root = root.to_string();
    let Spec {
        thread,
        node,
        what,
        poll,
    } = spec;
    let handle = spawn_helper(thread, move |stop| {
        let subscribed = Bus::new(&root, node)
            .map_err(anyhow::Error::from)
            .and_then(|bus| Ok((subscribe(&bus)?, bus)));
        let (sub, _bus) = match subscribed {
            Ok(s) => s,
            Err(e) => {
                let _ = ready_tx.send(Err(format!("{e:#}")));
                return;
            }
        };
        drain(&sub);
        let _ = ready_tx.send(Ok(()));
        while !Background::stopping(stop) {
            std::thread::sleep(poll);
            drain(&sub);
        }
    })
    .with_context(|| format!("starting {what} thread"))?;
    ready_rx
        .recv()
        .with_context(|| format!("{what} thread ended before it subscribed"))?
        .map_err(|e| anyhow::anyhow!("{what} cannot subscribe: {e}"))?;
    Ok(handle)
}
