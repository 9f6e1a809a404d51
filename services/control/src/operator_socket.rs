//! The operator's way in: a Unix socket in the run folder (`{run_dir}/operator.sock`) that
//! `apf enable`, `apf estop [--release]` and `apf swap-policy` talk to, and the only way an
//! enable, an e-stop release or a swap request of the operator's reaches control.
//!
//! Why a socket: the bus cannot tell who published a sample beyond its process, and any
//! process of the set's user may open it. A socket's peer credentials (`SO_PEERCRED`,
//! `SO_PEERGROUPS`) are the kernel's: control admits the set's own user, root, and members of
//! the group [`OPERATORS_GROUP`] when it exists, and refuses (and counts) everyone else. The
//! socket file is mode 0660, in that group when it exists, so the kernel already keeps other
//! accounts from connecting unless the run folder lets them reach it.
//!
//! Protocol: one request line, one reply line ([`Request`], [`Reply`]). An accepted command is
//! logged with the operator's uid and published from control's own process on the bus, where
//! control's listeners ([`crate::operator`], [`crate::swap`]) believe only the set's
//! processes; it is judged there like any command (an enable or a release too old is refused).
//! For a command, the reply waits until control's status shows it taken and what followed
//! (or the client's timeout); for a swap request, it says when the request went out, and the
//! swap tool watches the status itself (it is on the bus anyway).
//!
//! Off the tick: a helper thread of its own (normal scheduling, off the control CPU) with its own
//! bus node serves every client, non-blocking, so an e-stop never queues behind an enable
//! waiting for its result.

use anyhow::Context as _;
use shm_types::{Background, Bus, ControlStatus, PublisherId, SwapRequest, monotonic_ns};
use std::io::{Read as _, Write as _};
use std::os::fd::AsRawFd as _;
use std::os::unix::fs::{FileTypeExt as _, MetadataExt as _, PermissionsExt as _};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// The socket's file name in the run folder.
pub const SOCKET_FILE: &str = "operator.sock";

/// The group whose members may command the robot besides the set's own user and root.
pub const OPERATORS_GROUP: &str = "apf-operators";

/// Longest request line.
pub const MAX_LINE: usize = 256;

/// Longest a client may ask the reply to wait for control's status.
pub const MAX_WAIT: Duration = Duration::from_secs(600);

/// Clients served at once; more wait in the kernel's backlog.
const MAX_CLIENTS: usize = 16;

/// A client that sends no complete line within this is dropped.
const LINE_TIMEOUT: Duration = Duration::from_secs(2);

/// How often the thread looks at its clients.
const POLL: Duration = Duration::from_millis(1);

/// How long the publishers stay after their last use. They are made when a request comes:
/// each topic has few publisher slots (the swap request two), which a held one would take
/// for good; and they outlive the request well past the listeners' poll, so no sample is lost
/// with its publisher.
const LINGER: Duration = Duration::from_secs(5);

/// The thread's publishers, made on demand.
#[derive(Default)]
struct Ports {
    commands: Option<shm_types::Publisher<shm_types::OperatorCommand>>,
    swaps: Option<shm_types::Publisher<SwapRequest>>,
    last_use: Option<Instant>,
}

impl Ports {
    /// Drops the publishers once they were idle for [`LINGER`] and nothing waits on them.
    fn release_idle(&mut self, busy: bool) {
        if !busy && self.last_use.is_some_and(|t| t.elapsed() > LINGER) {
            *self = Ports::default();
        }
    }
}

/// The socket of a run folder.
pub fn socket_path(run_dir: &Path) -> PathBuf {
    run_dir.join(SOCKET_FILE)
}

/// One request line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// An operator command ([`shm_types::operator_commands`]); the reply waits up to `wait`
    /// for control's status to show it taken.
    Command {
        /// Its code.
        code: u32,
        /// How long the reply may wait.
        wait: Duration,
    },
    /// Follow `policy_id` ([`crate::swap`]); `from_policy_id` is the one driving before.
    Swap {
        /// The policy to follow.
        policy_id: u32,
        /// The policy the tool saw driving.
        from_policy_id: u32,
    },
}

impl Request {
    /// The line (without its newline): `enable 2000`, `estop 2000`, `estop-release 2000`
    /// (the wait in ms), `swap 0x1234abcd 0x5678ef01`.
    pub fn to_line(self) -> String {
        use shm_types::operator_commands::*;
        match self {
            Request::Command { code, wait } => {
                let word = match code {
                    ENABLE => "enable",
                    ESTOP => "estop",
                    ESTOP_RELEASE => "estop-release",
                    _ => "unknown",
                };
                format!("{word} {}", wait.as_millis())
            }
            Request::Swap {
                policy_id,
                from_policy_id,
            } => format!("swap {policy_id:#010x} {from_policy_id:#010x}"),
        }
    }

    /// Reads [`Request::to_line`]'s form; the reason otherwise.
    pub fn parse(line: &str) -> Result<Request, String> {
        use shm_types::operator_commands::*;
        let words: Vec<&str> = line.split_whitespace().collect();
        let id = |w: &str| {
            let v = match w.strip_prefix("0x") {
                Some(h) => u32::from_str_radix(h, 16),
                None => w.parse(),
            };
            v.map_err(|_| format!("'{w}' is not a policy id"))
        };
        match words.as_slice() {
            [word, ms] => {
                let code = match *word {
                    "enable" => ENABLE,
                    "estop" => ESTOP,
                    "estop-release" => ESTOP_RELEASE,
                    other => return Err(format!("unknown request '{other}'")),
                };
                let ms: u64 = ms
                    .parse()
                    .map_err(|_| format!("'{ms}' is not a wait in ms"))?;
                Ok(Request::Command {
                    code,
                    wait: Duration::from_millis(ms).min(MAX_WAIT),
                })
            }
            ["swap", to, from] => Ok(Request::Swap {
                policy_id: id(to)?,
                from_policy_id: id(from)?,
            }),
            _ => Err(format!(
                "not a request: '{}' (enable|estop|estop-release MS, or swap TO FROM)",
                line.trim()
            )),
        }
    }
}

/// What control answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The command was taken and control did what it asks.
    Done,
    /// The command was taken, and control is not where it leads (an enable under a latched
    /// e-stop or an active fault).
    TakenNotDone,
    /// Control's status did not show the command taken within the wait.
    NotTaken,
    /// The swap request went out on the bus.
    Sent,
}

impl Verdict {
    fn word(self) -> &'static str {
        match self {
            Verdict::Done => "done",
            Verdict::TakenNotDone => "taken",
            Verdict::NotTaken => "not-taken",
            Verdict::Sent => "sent",
        }
    }
}

/// One reply line: a verdict with control's status then, or a refusal with its reason.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// The request was carried out as far as `verdict` says.
    Answer {
        /// How far.
        verdict: Verdict,
        /// When control published the command or request, monotonic ns.
        issued_ns: u64,
        /// Control's newest status at the verdict (`None`: none yet).
        status: Option<StatusWords>,
    },
    /// Not carried out.
    Refused(String),
}

/// The status fields a reply carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StatusWords {
    /// `ControlStatus::state`.
    pub state: u32,
    /// `ControlStatus::reason`.
    pub reason: u32,
    /// `ControlStatus::estop_latched`.
    pub estop_latched: u32,
    /// `ControlStatus::fault_flags`.
    pub fault_flags: u32,
    /// `ControlStatus::enable_source`.
    pub enable_source: u32,
    /// `ControlStatus::state_since_ns`.
    pub state_since_ns: u64,
    /// `ControlStatus::operator_commands`.
    pub operator_commands: u64,
    /// `ControlStatus::rejected_commands`.
    pub rejected_commands: u64,
}

impl StatusWords {
    /// The fields of `s`.
    pub fn of(s: &ControlStatus) -> StatusWords {
        StatusWords {
            state: s.state,
            reason: s.reason,
            estop_latched: s.estop_latched,
            fault_flags: s.fault_flags,
            enable_source: s.enable_source,
            state_since_ns: s.state_since_ns,
            operator_commands: s.operator_commands,
            rejected_commands: s.rejected_commands,
        }
    }

    /// A status holding these fields (the others zero).
    pub fn status(self) -> ControlStatus {
        ControlStatus {
            state: self.state,
            reason: self.reason,
            estop_latched: self.estop_latched,
            fault_flags: self.fault_flags,
            enable_source: self.enable_source,
            state_since_ns: self.state_since_ns,
            operator_commands: self.operator_commands,
            rejected_commands: self.rejected_commands,
            ..Default::default()
        }
    }
}

impl Reply {
    /// The line (without its newline).
    pub fn to_line(&self) -> String {
        match self {
            Reply::Refused(why) => format!("refused {}", why.replace(['\n', '\r'], " ")),
            Reply::Answer {
                verdict,
                issued_ns,
                status,
            } => {
                let mut line = format!("{} issued_ns={issued_ns}", verdict.word());
                if let Some(s) = status {
                    line.push_str(&format!(
                        " state={} reason={} estop={} faults={} source={} since_ns={} taken={} \
                         rejected={}",
                        s.state,
                        s.reason,
                        s.estop_latched,
                        s.fault_flags,
                        s.enable_source,
                        s.state_since_ns,
                        s.operator_commands,
                        s.rejected_commands
                    ));
                }
                line
            }
        }
    }

    /// Reads [`Reply::to_line`]'s form; `None` for anything else.
    pub fn parse(line: &str) -> Option<Reply> {
        let line = line.trim_end_matches(['\n', '\r']);
        if let Some(why) = line.strip_prefix("refused ") {
            return Some(Reply::Refused(why.to_string()));
        }
        let mut words = line.split(' ');
        let verdict = match words.next()? {
            "done" => Verdict::Done,
            "taken" => Verdict::TakenNotDone,
            "not-taken" => Verdict::NotTaken,
            "sent" => Verdict::Sent,
            _ => return None,
        };
        let mut issued_ns = None;
        let mut s = StatusWords::default();
        let mut any_status = false;
        for w in words {
            let (k, v) = w.split_once('=')?;
            let v: u64 = v.parse().ok()?;
            let small = || u32::try_from(v).ok();
            match k {
                "issued_ns" => issued_ns = Some(v),
                "state" => s.state = small()?,
                "reason" => s.reason = small()?,
                "estop" => s.estop_latched = small()?,
                "faults" => s.fault_flags = small()?,
                "source" => s.enable_source = small()?,
                "since_ns" => s.state_since_ns = v,
                "taken" => s.operator_commands = v,
                "rejected" => s.rejected_commands = v,
                _ => return None,
            }
            any_status |= k != "issued_ns";
        }
        Some(Reply::Answer {
            verdict,
            issued_ns: issued_ns?,
            status: any_status.then_some(s),
        })
    }
}

/// Who a socket peer is, as the kernel says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerCred {
    /// Its pid (at connect time).
    pub pid: i32,
    /// Its effective uid.
    pub uid: u32,
    /// Its effective gid and supplementary groups.
    pub groups: Vec<u32>,
}

/// The kernel's credentials of the process at the other end of `sock` (`SO_PEERCRED`, and
/// `SO_PEERGROUPS` for its supplementary groups).
pub fn peer_cred(sock: &UnixStream) -> std::io::Result<PeerCred> {
    let fd = sock.as_raw_fd();
    let mut cred = libc::ucred {
        pid: 0,
        uid: 0,
        gid: 0,
    };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: `cred` is a writable ucred of `len` bytes; the kernel writes at most that.
    let r = unsafe {
        libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    let mut groups = vec![cred.gid];
    let mut buf = [0 as libc::gid_t; 256];
    let mut len = std::mem::size_of_val(&buf) as libc::socklen_t;
    // SAFETY: `buf` is writable for `len` bytes; the kernel writes at most that (or fails
    // with ERANGE, when the peer is in more groups than it holds).
    let r = unsafe {
        libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_PEERGROUPS,
            buf.as_mut_ptr().cast(),
            &mut len,
        )
    };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    let n = (len as usize / std::mem::size_of::<libc::gid_t>()).min(buf.len());
    groups.extend_from_slice(&buf[..n]);
    Ok(PeerCred {
        pid: cred.pid,
        uid: cred.uid,
        groups,
    })
}

/// The gid of group `name`, if the machine has it.
pub fn group_id(name: &str) -> Option<u32> {
    let cname = std::ffi::CString::new(name).ok()?;
    let mut grp: libc::group = unsafe { std::mem::zeroed() };
    let mut buf = vec![0 as libc::c_char; 16 * 1024];
    let mut out: *mut libc::group = std::ptr::null_mut();
    // SAFETY: every pointer is valid for the call; `buf` is as long as we say; `out` is set to
    // `&mut grp` or null. Nothing is read from `grp` unless `out` is non-null.
    let r = unsafe {
        libc::getgrnam_r(
            cname.as_ptr(),
            &mut grp,
            buf.as_mut_ptr(),
            buf.len(),
            &mut out,
        )
    };
    (r == 0 && !out.is_null()).then_some(grp.gr_gid)
}

/// Who may command the robot: root, the set's own user (`owner`), and a member of the
/// operators' group (`operators`, when it exists). `Ok` names the role, for the log.
pub fn admit(peer: &PeerCred, owner: u32, operators: Option<u32>) -> Result<&'static str, String> {
    if peer.uid == 0 {
        return Ok("root");
    }
    if peer.uid == owner {
        return Ok("the set's user");
    }
    if let Some(g) = operators
        && peer.groups.contains(&g)
    {
        return Ok(OPERATORS_GROUP);
    }
    Err(match operators {
        Some(g) => format!(
            "uid {} is neither the set's user (uid {owner}), root, nor in group {OPERATORS_GROUP} \
             (gid {g})",
            peer.uid
        ),
        None => format!(
            "uid {} is neither the set's user (uid {owner}) nor root (there is no group \
             {OPERATORS_GROUP} on this machine)",
            peer.uid
        ),
    })
}

/// A client being served.
struct Client {
    sock: UnixStream,
    peer: PeerCred,
    line: Vec<u8>,
    since: Instant,
    /// A command published and waiting for control's status: (code, issued, taken before,
    /// deadline).
    waiting: Option<(u32, u64, u64, Instant)>,
}

/// The thread that serves the socket; stops, and removes the socket, when dropped.
#[derive(Debug)]
pub struct Server {
    path: PathBuf,
    inode: (u64, u64),
    _thread: Background,
}

impl Server {
    /// Serves `{run_dir}/operator.sock` (replacing a socket a previous control left) from a
    /// helper thread with its own node on bus `root`, off the tick's core
    /// (`crate::listener::spawn_helper`). Returns once the socket is in place. Refused clients
    /// (not admitted, or an unreadable request) are counted in `counts.rejected`, with the
    /// refused commands. Spawn it after the tick's thread was pinned, so its core is known.
    pub fn spawn(
        run_dir: &Path,
        root: &str,
        counts: Arc<crate::operator::Shared>,
    ) -> anyhow::Result<Server> {
        let path = socket_path(run_dir);
        let listener = bind(&path)?;
        let meta = std::fs::symlink_metadata(&path)
            .with_context(|| format!("the operator socket {} is gone", path.display()))?;
        let inode = (meta.dev(), meta.ino());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let thread = {
            let root = root.to_string();
            crate::listener::spawn_helper("operator-socket", move |stop| {
                let opened = Bus::new(&root, "control-operator-socket")
                    .and_then(|bus| Ok((bus.control_status()?.subscriber(1)?, bus)));
                let (status, bus) = match opened {
                    Ok(p) => p,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(()));
                Serving {
                    ports: Ports::default(),
                    latest: None,
                    clients: Vec::new(),
                    // SAFETY: geteuid has no preconditions.
                    owner: unsafe { libc::geteuid() },
                    counts,
                    bus,
                    status,
                    listener,
                }
                .run(stop);
            })
            .context("starting the operator socket thread")?
        };
        ready_rx
            .recv()
            .context("the operator socket thread ended before it opened the bus")?
            .map_err(|e| anyhow::anyhow!("the operator socket cannot open the bus: {e}"))?;
        tracing::info!(
            "operator commands and swap requests: {} (the set's user, root{})",
            path.display(),
            match group_id(OPERATORS_GROUP) {
                Some(g) => format!(", group {OPERATORS_GROUP} (gid {g})"),
                None => format!("; no group {OPERATORS_GROUP} on this machine"),
            }
        );
        Ok(Server {
            path,
            inode,
            _thread: thread,
        })
    }

    /// The socket's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The socket thread's state: the listening socket, its bus ports and its clients (fields in
/// the order they are dropped: the publishers before the node).
struct Serving {
    ports: Ports,
    latest: Option<ControlStatus>,
    clients: Vec<Client>,
    /// The set's user.
    owner: u32,
    counts: Arc<crate::operator::Shared>,
    bus: Bus,
    /// Control's status, for the replies that wait for a command's effect.
    status: shm_types::Subscriber<ControlStatus>,
    listener: UnixListener,
}

impl Serving {
    /// Serves until `stop`: accepts clients, reads the status, answers each client whose
    /// request (or wait) is done, every [`POLL`].
    fn run(mut self, stop: &std::sync::atomic::AtomicBool) {
        while !Background::stopping(stop) {
            self.accept();
            if let Ok(Some(s)) = self.status.latest() {
                self.latest = Some(s);
            }
            let mut clients = std::mem::take(&mut self.clients);
            clients.retain_mut(|c| match self.answer(c) {
                Some(r) => {
                    let _ = c.sock.set_nonblocking(false);
                    let _ = c.sock.set_write_timeout(Some(Duration::from_millis(100)));
                    let _ = c.sock.write_all(format!("{}\n", r.to_line()).as_bytes());
                    false
                }
                None => true,
            });
            self.clients = clients;
            self.ports
                .release_idle(self.clients.iter().any(|c| c.waiting.is_some()));
            std::thread::sleep(POLL);
        }
    }

    /// Takes the clients waiting in the backlog, up to [`MAX_CLIENTS`] served at once.
    fn accept(&mut self) {
        while self.clients.len() < MAX_CLIENTS {
            let Ok((sock, _)) = self.listener.accept() else {
                break;
            };
            let peer = match sock.set_nonblocking(true).and_then(|()| peer_cred(&sock)) {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!("operator socket: a client's credentials: {e}");
                    continue;
                }
            };
            self.clients.push(Client {
                sock,
                peer,
                line: Vec::new(),
                since: Instant::now(),
                waiting: None,
            });
        }
    }

    /// The reply client `c` is due, if any yet: to its command's wait, or to its request
    /// line once complete (refused, and counted, when the peer is not admitted or the line
    /// is not a request).
    fn answer(&mut self, c: &mut Client) -> Option<Reply> {
        if let Some(w) = c.waiting {
            return wait_reply(w, self.latest.as_ref());
        }
        let line = match read_line(c) {
            Err(why) => return Some(Reply::Refused(why)),
            Ok(None) => return None,
            Ok(Some(line)) => line,
        };
        let operators = group_id(OPERATORS_GROUP);
        match admit(&c.peer, self.owner, operators)
            .and_then(|who| Request::parse(&line).map(|r| (who, r)))
        {
            Err(why) => {
                self.counts.rejected.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    "operator socket: refused '{}' from uid {} (pid {}): {why}",
                    line.trim(),
                    c.peer.uid,
                    c.peer.pid
                );
                Some(Reply::Refused(why))
            }
            Ok((who, req)) => {
                tracing::info!(
                    "operator socket: '{}' from uid {} ({who}, pid {})",
                    line.trim(),
                    c.peer.uid,
                    c.peer.pid
                );
                serve(
                    req,
                    self.latest.as_ref(),
                    &self.bus,
                    &mut self.ports,
                    &mut c.waiting,
                )
            }
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // Only our own socket: a newer control may have replaced it already.
        if std::fs::symlink_metadata(&self.path).is_ok_and(|m| (m.dev(), m.ino()) == self.inode) {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Binds a fresh socket at `path`, mode 0660, in [`OPERATORS_GROUP`] when it exists: made
/// under a temporary name and renamed into place, so it is never reachable with looser
/// permissions. A socket already at `path` (a previous control's) is replaced; anything else
/// there is refused.
fn bind(path: &Path) -> anyhow::Result<UnixListener> {
    if let Ok(m) = std::fs::symlink_metadata(path)
        && !m.file_type().is_socket()
    {
        anyhow::bail!(
            "{} exists and is not a socket: not replaced (remove it if it is stale)",
            path.display()
        );
    }
    let tmp = path.with_extension(format!("sock.{}.tmp", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let listener =
        UnixListener::bind(&tmp).with_context(|| format!("cannot bind {}", tmp.display()))?;
    let placed = (|| -> std::io::Result<()> {
        std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o660))?;
        if let Some(g) = group_id(OPERATORS_GROUP) {
            std::os::unix::fs::lchown(&tmp, None, Some(g))?;
        }
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = placed {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot put the socket at {}", path.display()));
    }
    listener.set_nonblocking(true)?;
    Ok(listener)
}

/// Reads what the client sent so far: `Ok(Some(line))` once it is complete, `Ok(None)` while
/// not yet, `Err` for a client to drop (too long, too slow, gone).
fn read_line(c: &mut Client) -> Result<Option<String>, String> {
    let mut buf = [0u8; MAX_LINE];
    loop {
        match c.sock.read(&mut buf) {
            Ok(0) => {
                if c.line.is_empty() {
                    return Err("no request".into());
                }
                break;
            }
            Ok(n) => {
                c.line.extend_from_slice(&buf[..n]);
                if c.line.len() > MAX_LINE {
                    return Err(format!("a request longer than {MAX_LINE} bytes"));
                }
                if c.line.contains(&b'\n') {
                    break;
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if c.since.elapsed() > LINE_TIMEOUT {
                    return Err(format!("no complete request within {LINE_TIMEOUT:?}"));
                }
                return Ok(None);
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.to_string()),
        }
    }
    let end = c
        .line
        .iter()
        .position(|b| *b == b'\n')
        .unwrap_or(c.line.len());
    String::from_utf8(c.line[..end].to_vec())
        .map(Some)
        .map_err(|_| "a request that is not UTF-8".into())
}

/// Carries out an admitted request: publishes it from control's process. A command then
/// waits for the status (`waiting` set, no reply yet); a swap request is answered at once.
fn serve(
    req: Request,
    latest: Option<&ControlStatus>,
    bus: &Bus,
    ports: &mut Ports,
    waiting: &mut Option<(u32, u64, u64, Instant)>,
) -> Option<Reply> {
    let id = PublisherId::CONTROL.instance(1);
    ports.last_use = Some(Instant::now());
    let now = monotonic_ns();
    match req {
        Request::Command { code, wait } => {
            let cmd = shm_types::OperatorCommand {
                command: code,
                ..Default::default()
            };
            if ports.commands.is_none() {
                match bus.operator_command().and_then(|t| t.publisher(id)) {
                    Ok(p) => ports.commands = Some(p),
                    Err(e) => return Some(Reply::Refused(format!("cannot publish it: {e}"))),
                }
            }
            match ports.commands.as_mut()?.publish(cmd, now) {
                Ok(_) => {
                    let before = latest.map_or(0, |s| s.operator_commands);
                    *waiting = Some((code, now, before, Instant::now() + wait));
                    None
                }
                Err(e) => Some(Reply::Refused(format!("cannot publish it: {e:?}"))),
            }
        }
        Request::Swap {
            policy_id,
            from_policy_id,
        } => {
            let r = SwapRequest {
                policy_id,
                from_policy_id,
                ..Default::default()
            };
            if ports.swaps.is_none() {
                match bus.swap_request().and_then(|t| t.publisher(id)) {
                    Ok(p) => ports.swaps = Some(p),
                    Err(e) => return Some(Reply::Refused(format!("cannot publish it: {e}"))),
                }
            }
            Some(match ports.swaps.as_mut()?.publish(r, now) {
                Ok(h) => Reply::Answer {
                    verdict: Verdict::Sent,
                    issued_ns: h.publish_time_ns,
                    status: latest.map(StatusWords::of),
                },
                Err(e) => Reply::Refused(format!("cannot publish it: {e:?}")),
            })
        }
    }
}

/// The reply to a command waiting for control's status, once there is one.
fn wait_reply(
    (code, issued_ns, before, deadline): (u32, u64, u64, Instant),
    latest: Option<&ControlStatus>,
) -> Option<Reply> {
    let taken = latest.filter(|s| s.operator_commands > before);
    let verdict = match taken {
        Some(s) if s.shows(code) => Verdict::Done,
        _ if Instant::now() < deadline => return None,
        Some(_) => Verdict::TakenNotDone,
        None => Verdict::NotTaken,
    };
    Some(Reply::Answer {
        verdict,
        issued_ns,
        status: latest.map(StatusWords::of),
    })
}

/// The client side: sends `req` to the socket at `path` and reads the reply, waiting at most
/// `wait` beyond the request's own wait.
pub fn request(path: &Path, req: Request, wait: Duration) -> std::io::Result<Reply> {
    let mut sock = UnixStream::connect(path)?;
    sock.set_write_timeout(Some(Duration::from_secs(2)))?;
    let own = match req {
        Request::Command { wait, .. } => wait,
        Request::Swap { .. } => Duration::ZERO,
    };
    sock.set_read_timeout(Some(own + wait))?;
    sock.write_all(format!("{}\n", req.to_line()).as_bytes())?;
    let mut text = String::new();
    let mut buf = [0u8; 1024];
    while !text.contains('\n') {
        let n = sock.read(&mut buf)?;
        if n == 0 {
            break;
        }
        text.push_str(&String::from_utf8_lossy(&buf[..n]));
        if text.len() > 64 * 1024 {
            break;
        }
    }
    Reply::parse(text.lines().next().unwrap_or("")).ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("not a reply: '{}'", text.trim()),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::operator_commands::*;

    #[test]
    fn requests_and_replies_read_back_and_junk_is_refused() {
        let ms = Duration::from_millis(1500);
        for r in [
            Request::Command {
                code: ENABLE,
                wait: ms,
            },
            Request::Command {
                code: ESTOP,
                wait: ms,
            },
            Request::Command {
                code: ESTOP_RELEASE,
                wait: ms,
            },
            Request::Swap {
                policy_id: 0xdead_beef,
                from_policy_id: 7,
            },
        ] {
            assert_eq!(Request::parse(&r.to_line()), Ok(r), "{}", r.to_line());
        }
        assert_eq!(
            Request::parse("swap 12 0x0c"),
            Ok(Request::Swap {
                policy_id: 12,
                from_policy_id: 12
            })
        );
        assert_eq!(
            Request::parse("enable 99999999999"),
            Ok(Request::Command {
                code: ENABLE,
                wait: MAX_WAIT
            })
        );
        for junk in [
            "",
            "enable",
            "stand-up 10",
            "enable x",
            "swap 1",
            "swap x 1",
            "estop 1 2",
        ] {
            assert!(Request::parse(junk).is_err(), "{junk:?}");
        }
        let s = StatusWords {
            state: 3,
            reason: 9,
            estop_latched: 1,
            fault_flags: 0x40,
            enable_source: 2,
            state_since_ns: 123_456_789_000,
            operator_commands: 4,
            rejected_commands: 2,
        };
        for r in [
            Reply::Answer {
                verdict: Verdict::Done,
                issued_ns: 5,
                status: Some(s),
            },
            Reply::Answer {
                verdict: Verdict::NotTaken,
                issued_ns: 5,
                status: None,
            },
            Reply::Answer {
                verdict: Verdict::TakenNotDone,
                issued_ns: 1,
                status: Some(StatusWords::default()),
            },
            Reply::Refused("uid 65534 is neither".into()),
        ] {
            assert_eq!(
                Reply::parse(&r.to_line()),
                Some(r.clone()),
                "{}",
                r.to_line()
            );
        }
        assert_eq!(StatusWords::of(&s.status()), s);
        assert_eq!(Reply::parse("done"), None, "no issue time");
        assert_eq!(Reply::parse("done issued_ns=1 state=x"), None);
        assert_eq!(Reply::parse("whatever issued_ns=1"), None);
        assert_eq!(
            Reply::Refused("a\nb".into()).to_line(),
            "refused a b",
            "one line"
        );
    }

    #[test]
    fn root_the_owner_and_the_operators_group_are_admitted_and_no_one_else() {
        let peer = |uid, groups: &[u32]| PeerCred {
            pid: 1,
            uid,
            groups: groups.to_vec(),
        };
        assert_eq!(admit(&peer(0, &[0]), 1000, None), Ok("root"));
        assert_eq!(
            admit(&peer(1000, &[1000]), 1000, None),
            Ok("the set's user")
        );
        assert_eq!(
            admit(&peer(1001, &[1001, 990]), 1000, Some(990)),
            Ok(OPERATORS_GROUP)
        );
        let err = admit(&peer(1001, &[1001, 991]), 1000, Some(990)).unwrap_err();
        assert!(err.contains("uid 1001") && err.contains("gid 990"), "{err}");
        let err = admit(&peer(65534, &[65534]), 1000, None).unwrap_err();
        assert!(err.contains("no group"), "{err}");
        // The set's user's group alone is not enough: the uid is what is checked.
        assert!(admit(&peer(1001, &[1000]), 1000, None).is_err());
    }

    #[test]
    fn the_kernel_names_a_socket_peer() {
        let (a, b) = UnixStream::pair().unwrap();
        let p = peer_cred(&a).unwrap();
        assert_eq!(p.pid as u32, std::process::id());
        // SAFETY: geteuid/getegid have no preconditions.
        assert_eq!(p.uid, unsafe { libc::geteuid() });
        assert!(p.groups.contains(&unsafe { libc::getegid() }));
        drop(b);
        assert_eq!(group_id("root"), Some(0));
        assert_eq!(group_id("no-such-group-here"), None);
    }

    #[test]
    fn the_socket_is_private_replaces_a_stale_one_and_refuses_other_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = socket_path(dir.path());
        let first = bind(&path).unwrap();
        drop(first);
        // A previous control's socket is replaced; the new one answers.
        let l = bind(&path).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o660);
        let _c = UnixStream::connect(&path).unwrap();
        let t0 = Instant::now();
        loop {
            if l.accept().is_ok() {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "never accepted");
            std::thread::sleep(Duration::from_millis(1));
        }
        // Nothing else is left in the folder.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        // A file that is not a socket is not replaced.
        let other = dir.path().join("x.sock");
        std::fs::write(&other, "keep").unwrap();
        assert!(bind(&other).is_err());
        assert_eq!(std::fs::read_to_string(&other).unwrap(), "keep");
    }

    #[test]
    fn a_command_reply_waits_for_the_status_to_show_it_taken() {
        let far = Instant::now() + Duration::from_secs(3600);
        let passive = ControlStatus {
            operator_commands: 3,
            ..Default::default()
        };
        // Not taken yet: no reply while the wait lasts.
        assert_eq!(wait_reply((ENABLE, 1, 3, far), Some(&passive)), None);
        assert_eq!(wait_reply((ENABLE, 1, 3, far), None), None);
        // Taken and shown.
        let standing = ControlStatus {
            operator_commands: 4,
            state: shm_types::SafetyState::StandUp as u32,
            enable_source: shm_types::enable_sources::COMMAND,
            ..Default::default()
        };
        let done = wait_reply((ENABLE, 1, 3, far), Some(&standing));
        assert!(
            matches!(
                done,
                Some(Reply::Answer {
                    verdict: Verdict::Done,
                    ..
                })
            ),
            "{done:?} for {standing:?}"
        );
        // The wait is over: taken but not done, or not taken at all.
        let past = Instant::now();
        let taken = ControlStatus {
            operator_commands: 4,
            estop_latched: 1,
            ..Default::default()
        };
        assert!(matches!(
            wait_reply((ENABLE, 1, 3, past), Some(&taken)),
            Some(Reply::Answer {
                verdict: Verdict::TakenNotDone,
                ..
            })
        ));
        assert!(matches!(
            wait_reply((ENABLE, 1, 3, past), Some(&passive)),
            Some(Reply::Answer {
                verdict: Verdict::NotTaken,
                ..
            })
        ));
    }
}
