//! The Foxglove live view's front door: one protocol, both of its names.
//!
//! The Foxglove SDK's server accepts a WebSocket upgrade only when the client offers the
//! subprotocol `foxglove.sdk.v1` (hard-coded in its handshake). The same protocol is offered
//! as `foxglove.websocket.v1` by the published client library `@foxglove/ws-protocol`, and so
//! by Lichtblick and PlotJuggler's Foxglove-bridge plugin, which the SDK answers with HTTP 400.
//!
//! So the SDK's server listens on an ephemeral loopback port and this front listens on the
//! address the operator gave. For each client it reads the HTTP upgrade request, and when the
//! client offers only `foxglove.websocket.v1` it asks the SDK for `foxglove.sdk.v1` and answers
//! the client with the name it offered; every other request goes through unchanged (so a
//! client that offers neither still gets the SDK's 400). After the upgrade it copies bytes both
//! ways untouched: the WebSocket frames are the SDK's own.
//!
//! Bounded: at most [`MAX_CLIENTS`] connections at once (two threads each; more are closed at
//! once), an upgrade request of at most [`MAX_HEAD_BYTES`] read within [`HEAD_TIMEOUT`].

use anyhow::Context as _;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

/// The subprotocol name the Foxglove SDK's server accepts.
pub const SDK_SUBPROTOCOL: &str = "foxglove.sdk.v1";
/// The name `@foxglove/ws-protocol` (Lichtblick, PlotJuggler) offers for the same protocol.
pub const WEBSOCKET_SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Connections served at once.
pub const MAX_CLIENTS: usize = 32;
/// Largest HTTP upgrade request or response head read.
pub const MAX_HEAD_BYTES: usize = 16 * 1024;
/// Time a client has to send its upgrade request (and the SDK to answer it).
pub const HEAD_TIMEOUT: Duration = Duration::from_secs(5);

const HEADER: &str = "sec-websocket-protocol";

/// The front's listener; dropping it stops accepting (open connections run to their end).
#[derive(Debug)]
pub struct FoxgloveFront {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FoxgloveFront {
    /// Listens on `host:port` and forwards each client to the SDK's server at `backend`.
    pub fn start(host: &str, port: u16, backend: SocketAddr) -> anyhow::Result<FoxgloveFront> {
        let listener = TcpListener::bind((host, port))
            .with_context(|| format!("listening on {host}:{port} for Foxglove clients"))?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        // Helpers (normal priority, off the forward's core when it is pinned), as every
        // thread below.
        let thread = rt::thread::spawn_helper("foxglove-front", move || {
            accept_loop(&listener, backend, &flag)
        })
        .context("starting the Foxglove front thread")?;
        Ok(FoxgloveFront {
            addr,
            stop,
            thread: Some(thread),
        })
    }

    /// The port clients connect to.
    pub fn port(&self) -> u16 {
        self.addr.port()
    }
}

impl Drop for FoxgloveFront {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Wake the blocking accept.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_millis(200));
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn accept_loop(listener: &TcpListener, backend: SocketAddr, stop: &AtomicBool) {
    let open = Arc::new(AtomicUsize::new(0));
    for conn in listener.incoming() {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let Ok(client) = conn else { continue };
        if open.load(Ordering::Relaxed) >= MAX_CLIENTS {
            tracing::warn!("Foxglove: {MAX_CLIENTS} clients already connected, one refused");
            continue;
        }
        open.fetch_add(1, Ordering::Relaxed);
        let count = open.clone();
        let spawned = rt::thread::spawn_helper("foxglove-client", move || {
            let peer = client.peer_addr().ok();
            if let Err(e) = serve(client, backend) {
                tracing::debug!("Foxglove client {peer:?}: {e:#}");
            }
            count.fetch_sub(1, Ordering::Relaxed);
        });
        if spawned.is_err() {
            open.fetch_sub(1, Ordering::Relaxed);
        }
    }
}

/// Reads an HTTP head (up to the blank line) and whatever followed it in the same reads.
fn read_head(s: &mut TcpStream) -> anyhow::Result<(Vec<u8>, Vec<u8>)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Ok((buf, rest));
        }
        anyhow::ensure!(
            buf.len() <= MAX_HEAD_BYTES,
            "HTTP head over {MAX_HEAD_BYTES} bytes"
        );
        let n = s.read(&mut chunk).context("reading the HTTP head")?;
        anyhow::ensure!(n > 0, "closed before the end of the HTTP head");
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// The subprotocols a request offers, over every `Sec-WebSocket-Protocol` header.
fn offered(headers: &[httparse::Header<'_>]) -> Vec<String> {
    headers
        .iter()
        .filter(|h| h.name.eq_ignore_ascii_case(HEADER))
        .filter_map(|h| std::str::from_utf8(h.value).ok())
        .flat_map(|v| v.split(','))
        .map(|p| p.trim().to_string())
        .filter(|p| !p.is_empty())
        .collect()
}

/// The head re-written with `Sec-WebSocket-Protocol: protocol` in place of the client's
/// (or the SDK's) value. `first_line` is the request or status line.
fn rewrite(first_line: &str, headers: &[httparse::Header<'_>], protocol: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(512);
    out.extend_from_slice(first_line.as_bytes());
    out.extend_from_slice(b"\r\n");
    for h in headers
        .iter()
        .filter(|h| !h.name.eq_ignore_ascii_case(HEADER))
    {
        out.extend_from_slice(h.name.as_bytes());
        out.extend_from_slice(b": ");
        out.extend_from_slice(h.value);
        out.extend_from_slice(b"\r\n");
    }
    out.extend_from_slice(format!("Sec-WebSocket-Protocol: {protocol}\r\n\r\n").as_bytes());
    out
}

/// The request to send the SDK, and the subprotocol name to answer the client with when it
/// differs from the SDK's.
fn request_for_sdk(head: &[u8]) -> anyhow::Result<(Vec<u8>, Option<&'static str>)> {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    let status = req
        .parse(head)
        .context("parsing the HTTP upgrade request")?;
    anyhow::ensure!(status.is_complete(), "incomplete HTTP upgrade request");
    let offers = offered(req.headers);
    if offers.iter().any(|p| p == SDK_SUBPROTOCOL)
        || !offers.iter().any(|p| p == WEBSOCKET_SUBPROTOCOL)
    {
        return Ok((head.to_vec(), None));
    }
    let line = format!(
        "{} {} HTTP/1.{}",
        req.method.unwrap_or("GET"),
        req.path.unwrap_or("/"),
        req.version.unwrap_or(1)
    );
    Ok((
        rewrite(&line, req.headers, SDK_SUBPROTOCOL),
        Some(WEBSOCKET_SUBPROTOCOL),
    ))
}

/// The SDK's answer with its subprotocol renamed to `answer_as`, when it accepted.
fn response_for_client(head: &[u8], answer_as: &str) -> anyhow::Result<Vec<u8>> {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut res = httparse::Response::new(&mut headers);
    let status = res.parse(head).context("parsing the SDK's HTTP response")?;
    anyhow::ensure!(
        status.is_complete(),
        "incomplete HTTP response from the SDK"
    );
    if !offered(res.headers).iter().any(|p| p == SDK_SUBPROTOCOL) {
        return Ok(head.to_vec());
    }
    let line = format!(
        "HTTP/1.{} {} {}",
        res.version.unwrap_or(1),
        res.code.unwrap_or(101),
        res.reason.unwrap_or("Switching Protocols")
    );
    Ok(rewrite(&line, res.headers, answer_as))
}

/// One client: the upgrade (renamed when needed), then bytes both ways until either closes.
fn serve(mut client: TcpStream, backend: SocketAddr) -> anyhow::Result<()> {
    client.set_read_timeout(Some(HEAD_TIMEOUT))?;
    let (head, early) = read_head(&mut client)?;
    let (request, answer_as) = request_for_sdk(&head)?;
    let mut sdk = TcpStream::connect_timeout(&backend, HEAD_TIMEOUT)
        .with_context(|| format!("connecting to the SDK's server at {backend}"))?;
    sdk.set_read_timeout(Some(HEAD_TIMEOUT))?;
    sdk.set_nodelay(true)?;
    client.set_nodelay(true)?;
    sdk.write_all(&request)?;
    sdk.write_all(&early)?;
    let (reply, after) = read_head(&mut sdk)?;
    let reply = match answer_as {
        Some(name) => response_for_client(&reply, name)?,
        None => reply,
    };
    client.write_all(&reply)?;
    client.write_all(&after)?;
    client.set_read_timeout(None)?;
    sdk.set_read_timeout(None)?;
    let (mut sdk_r, mut client_w) = (sdk.try_clone()?, client.try_clone()?);
    let down = rt::thread::spawn_helper("foxglove-down", move || {
        let _ = std::io::copy(&mut sdk_r, &mut client_w);
        let _ = client_w.shutdown(Shutdown::Both);
        let _ = sdk_r.shutdown(Shutdown::Both);
    })?;
    let _ = std::io::copy(&mut client, &mut sdk);
    let _ = sdk.shutdown(Shutdown::Both);
    let _ = client.shutdown(Shutdown::Both);
    let _ = down.join();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const LEGACY: &[u8] = b"GET /x HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n\
        Sec-WebSocket-Protocol: foxglove.websocket.v1\r\nSec-WebSocket-Key: abc\r\n\r\n";

    fn header(head: &[u8]) -> Vec<String> {
        let text = String::from_utf8(head.to_vec()).unwrap();
        text.lines()
            .filter(|l| l.to_ascii_lowercase().starts_with(HEADER))
            .map(str::to_string)
            .collect()
    }

    #[test]
    fn the_older_name_is_asked_of_the_sdk_and_answered_back() {
        let (req, answer) = request_for_sdk(LEGACY).unwrap();
        assert_eq!(answer, Some(WEBSOCKET_SUBPROTOCOL));
        assert_eq!(header(&req), ["Sec-WebSocket-Protocol: foxglove.sdk.v1"]);
        let text = String::from_utf8(req).unwrap();
        assert!(text.starts_with("GET /x HTTP/1.1\r\n"), "{text}");
        assert!(text.contains("Sec-WebSocket-Key: abc\r\n"), "{text}");
        assert!(text.ends_with("\r\n\r\n"), "{text}");
        let sdk = b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n\
            sec-websocket-protocol: foxglove.sdk.v1\r\nSec-WebSocket-Accept: z\r\n\r\n";
        let res = response_for_client(sdk, WEBSOCKET_SUBPROTOCOL).unwrap();
        assert_eq!(
            header(&res),
            ["Sec-WebSocket-Protocol: foxglove.websocket.v1"]
        );
        assert!(
            String::from_utf8(res)
                .unwrap()
                .starts_with("HTTP/1.1 101 Switching Protocols\r\n")
        );
    }

    #[test]
    fn other_requests_and_refusals_pass_unchanged() {
        for head in [
            &b"GET / HTTP/1.1\r\nSec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n"[..],
            &b"GET / HTTP/1.1\r\nSec-WebSocket-Protocol: something.else\r\n\r\n"[..],
            &b"GET / HTTP/1.1\r\nHost: x\r\n\r\n"[..],
        ] {
            assert_eq!(request_for_sdk(head).unwrap(), (head.to_vec(), None));
        }
        let refused = b"HTTP/1.1 400 Bad Request\r\ncontent-length: 3\r\n\r\n";
        assert_eq!(
            response_for_client(refused, WEBSOCKET_SUBPROTOCOL).unwrap(),
            refused.to_vec()
        );
    }
}
