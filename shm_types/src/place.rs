//! Where a bus lives: a private runtime folder per user, and inside it one iceoryx2 root per bus;
//! the bus's shared-memory segments in `/dev/shm` carry a name prefix of the user and the bus.
//!
//! Both name the bus by a key, 8 hex digits of a hash of the user's uid and the bus name, not
//! by the name itself:
//! iceoryx2 puts its event sockets under the root with a 45-byte name after the prefix, and a
//! Unix socket path has 108 bytes, so root and prefix together must stay short
//! ([`MAX_ROOT_AND_PREFIX`]) whatever the bus is called.
//!
//! This is the trust boundary against other users of the machine. iceoryx2 keeps a service's
//! description and its nodes' records under its root path, and creates its shared-memory
//! segments owner-only (0600). With the root inside a 0700 folder of the bus owner, another user
//! can neither find, open nor create a service of the bus: the operating system refuses. What
//! the OS does not prevent is squatting: another user creating, before the set starts, a folder
//! or a `/dev/shm` name the bus will use. [`BusPlace::prepare`] refuses to use a bus with any
//! such resource, naming it, and refuses a runtime or bus folder that is not a private folder of
//! ours (another owner, group or world access, a symlink).
//!
//! Within one user the boundary is the trusted pid set ([`crate::trust`]): the OS cannot tell
//! two processes of one user apart.

use crate::error::BusError;
use std::hash::Hasher as _;
use std::os::unix::fs::{DirBuilderExt, MetadataExt};
use std::path::{Path, PathBuf};

/// Environment variable overriding the runtime folder (see [`runtime_dir`]).
pub const RUNTIME_DIR_ENV: &str = "APF_RUNTIME_DIR";

/// Where Linux keeps POSIX shared memory.
pub const SHM_DIR: &str = "/dev/shm";

/// Longest bus name accepted (it is part of every service name).
pub const MAX_BUS_NAME: usize = 64;

/// Longest iceoryx2 root path plus prefix: an event socket is `<root><prefix><39 digits>.event`
/// and a Unix socket path holds 107 bytes.
pub const MAX_ROOT_AND_PREFIX: usize = 107 - 45;

/// This process's effective user id.
pub fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// The runtime folder of this user, in order: `$APF_RUNTIME_DIR`; `/run/apf` for root;
/// `$XDG_RUNTIME_DIR/apf`; `/run/user/<uid>/apf` when that user folder exists; else
/// `/tmp/apf-<uid>`. It holds the buses' iceoryx2 roots; [`BusPlace::prepare`] creates it 0700.
pub fn runtime_dir() -> PathBuf {
    if let Some(d) = std::env::var_os(RUNTIME_DIR_ENV).filter(|d| !d.is_empty()) {
        return PathBuf::from(d);
    }
    let uid = euid();
    if uid == 0 {
        return PathBuf::from("/run/apf");
    }
    if let Some(x) = std::env::var_os("XDG_RUNTIME_DIR").filter(|d| !d.is_empty()) {
        return Path::new(&x).join("apf");
    }
    let user = PathBuf::from(format!("/run/user/{uid}"));
    if std::fs::metadata(&user).is_ok_and(|m| m.is_dir() && m.uid() == uid) {
        return user.join("apf");
    }
    PathBuf::from(format!("/tmp/apf-{uid}"))
}

/// A file or folder of a bus that belongs to another user.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ForeignResource {
    /// Its path.
    pub path: PathBuf,
    /// Its owner's uid.
    pub owner: u32,
}

/// Where one bus's resources live, for the effective user of this process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusPlace {
    /// The bus name.
    pub bus: String,
    /// The runtime folder ([`runtime_dir`]).
    pub runtime: PathBuf,
    /// The bus's key: 8 hex digits of the FNV-1a hash of the uid and the bus name (two users'
    /// buses of one name are two buses).
    pub key: String,
    /// iceoryx2's root path for this bus: `<runtime>/bus/<key>/`.
    pub root: PathBuf,
    /// iceoryx2's prefix of every file it creates for this bus: `apf.<key>.`.
    pub prefix: String,
    /// The bus owner: this process's effective uid.
    pub uid: u32,
}

impl BusPlace {
    /// The place of bus `bus` in this user's runtime folder. Touches nothing.
    pub fn of(bus: &str) -> Result<BusPlace, BusError> {
        Self::in_runtime(bus, runtime_dir())
    }

    /// The place of bus `bus` in runtime folder `runtime`. Touches nothing.
    pub fn in_runtime(bus: &str, runtime: PathBuf) -> Result<BusPlace, BusError> {
        check_bus_name(bus)?;
        let uid = euid();
        let key = format!("{:08x}", fnv1a(format!("{uid}/{bus}").as_bytes()) as u32);
        let place = BusPlace {
            bus: bus.to_string(),
            root: runtime.join("bus").join(&key),
            prefix: format!("apf.{key}."),
            key,
            runtime,
            uid,
        };
        let len = place.root.as_os_str().len() + 1 + place.prefix.len();
        if len > MAX_ROOT_AND_PREFIX {
            return Err(BusError::UnsafeFolder {
                path: place.root,
                problem: format!(
                    "makes iceoryx2's socket paths too long ({len} of at most \
                     {MAX_ROOT_AND_PREFIX} bytes for root and prefix: a runtime folder of at \
                     most {} bytes fits)",
                    MAX_ROOT_AND_PREFIX - (len - place.runtime.as_os_str().len())
                ),
            });
        }
        Ok(place)
    }

    /// Creates the runtime, `bus` and bus folders 0700 where missing, and refuses (naming the
    /// path) one that is not a private folder of this user, or a bus with a resource owned by
    /// someone else.
    pub fn prepare(&self) -> Result<(), BusError> {
        let bus_dir = self.runtime.join("bus");
        for dir in [&self.runtime, &bus_dir, &self.root] {
            private_dir(dir, self.uid)?;
        }
        let foreign = self.foreign_resources();
        if !foreign.is_empty() {
            return Err(BusError::Squatted {
                bus: self.bus.clone(),
                resources: foreign
                    .iter()
                    .take(5)
                    .map(|f| format!("{} (uid {})", f.path.display(), f.owner))
                    .collect::<Vec<_>>()
                    .join(", "),
                count: foreign.len(),
            });
        }
        Ok(())
    }

    /// The iceoryx2 configuration of this bus: its root path and prefix, defaults otherwise.
    pub fn config(&self) -> Result<iceoryx2::config::Config, BusError> {
        use iceoryx2::prelude::{FileName, Path as IoxPath, SemanticString};
        let mut root = self.root.as_os_str().as_encoded_bytes().to_vec();
        root.push(b'/');
        let invalid = || BusError::InvalidName(self.root.display().to_string());
        let root = IoxPath::new(&root).map_err(|_| invalid())?;
        let prefix = FileName::new(self.prefix.as_bytes())
            .map_err(|_| BusError::InvalidName(self.prefix.clone()))?;
        let mut config = iceoryx2::config::Config::default();
        config.global.set_root_path(&root);
        config.global.prefix = prefix;
        Ok(config)
    }

    /// Removes what dead iceoryx2 nodes of this bus left behind (a process killed before it
    /// dropped its node: SIGKILL, a crash); the number of nodes cleaned. Live nodes are not
    /// touched.
    pub fn remove_dead_nodes(&self) -> Result<usize, BusError> {
        use iceoryx2::node::NodeState;
        use iceoryx2::prelude::*;
        let config = self.config()?;
        let mut cleaned = 0;
        let _ = Node::<ipc::Service>::list(&config, |state| {
            if let NodeState::Dead(view) = state
                && view.try_remove_stale_resources().is_ok()
            {
                cleaned += 1;
            }
            CallbackProgression::Continue
        });
        Ok(cleaned)
    }

    /// Makes this user's files of the bus in `/dev/shm` owner-only. iceoryx2 creates its
    /// node-counter segment (`*.global_mgmt`) world-writable for domains shared between users;
    /// this domain is one user's.
    pub fn restrict_shared_memory(&self) {
        use std::os::unix::fs::PermissionsExt;
        for path in self.own_shm_files() {
            if let Ok(m) = path.symlink_metadata()
                && m.is_file()
                && m.mode() & 0o077 != 0
            {
                let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600));
            }
        }
    }

    /// When no node of the bus is left (alive or dead), removes what iceoryx2 keeps after its
    /// last node (the node-counter segment, the empty `nodes/` and `services/` folders and the
    /// bus folder), so short-lived buses (tests, one-off tools) leave nothing behind. Only
    /// empty folders are removed: a process creating the bus at the same moment keeps what it
    /// made. Whether the bus's folder is gone.
    pub fn remove_if_unused(&self) -> bool {
        use iceoryx2::prelude::*;
        let Ok(config) = self.config() else {
            return false;
        };
        let mut nodes = 0usize;
        let listed = Node::<ipc::Service>::list(&config, |_| {
            nodes += 1;
            CallbackProgression::Stop
        });
        if nodes > 0 || (listed.is_err() && self.root.join("nodes").exists()) {
            return false;
        }
        for path in self.own_shm_files() {
            if path
                .file_name()
                .is_some_and(|n| n.as_encoded_bytes().ends_with(b".global_mgmt"))
            {
                let _ = std::fs::remove_file(&path);
            }
        }
        for d in [self.root.join("nodes"), self.root.join("services")] {
            let _ = std::fs::remove_dir(d);
        }
        std::fs::remove_dir(&self.root).is_ok()
    }

    /// This user's files of the bus in `/dev/shm`.
    fn own_shm_files(&self) -> Vec<PathBuf> {
        let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
            return Vec::new();
        };
        entries
            .flatten()
            .filter(|e| {
                e.file_name()
                    .as_encoded_bytes()
                    .starts_with(self.prefix.as_bytes())
            })
            .map(|e| e.path())
            .filter(|p| p.symlink_metadata().is_ok_and(|m| m.uid() == self.uid))
            .collect()
    }

    /// Every file or folder of this bus (under its root, and its names in `/dev/shm`) owned by
    /// another user.
    pub fn foreign_resources(&self) -> Vec<ForeignResource> {
        let mut out = Vec::new();
        foreign_under(&self.root, self.uid, &mut out, 0);
        if let Ok(entries) = std::fs::read_dir(SHM_DIR) {
            for e in entries.flatten() {
                if !e
                    .file_name()
                    .as_encoded_bytes()
                    .starts_with(self.prefix.as_bytes())
                {
                    continue;
                }
                if let Ok(m) = e.path().symlink_metadata()
                    && m.uid() != self.uid
                {
                    out.push(ForeignResource {
                        path: e.path(),
                        owner: m.uid(),
                    });
                }
            }
        }
        out
    }
}

/// 64-bit FNV-1a (the `fnv` crate's): a stable hash (the same in every process and build).
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h = fnv::FnvHasher::default();
    h.write(bytes);
    h.finish()
}

/// Bus names are one path component of letters, digits, `_` and `-`: no `.` (the prefix's
/// separator), no `/`, at most [`MAX_BUS_NAME`] bytes.
fn check_bus_name(bus: &str) -> Result<(), BusError> {
    let ok = !bus.is_empty()
        && bus.len() <= MAX_BUS_NAME
        && bus
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(BusError::InvalidName(format!(
            "{bus:?}: a bus name is 1 to {MAX_BUS_NAME} letters, digits, '_' or '-'"
        )))
    }
}

/// Creates `dir` 0700 if missing (its parent must exist); refuses it unless it is a real folder
/// owned by `uid` with no group or world access. For the runtime folder and the folders in it.
pub fn private_dir(dir: &Path, uid: u32) -> Result<(), BusError> {
    let refuse = |problem: String| BusError::UnsafeFolder {
        path: dir.to_path_buf(),
        problem,
    };
    let meta = match dir.symlink_metadata() {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            match std::fs::DirBuilder::new().mode(0o700).create(dir) {
                Ok(()) => {}
                // Another process of the set made it first: check it like any other.
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(refuse(format!("cannot be created: {e}"))),
            }
            dir.symlink_metadata()
                .map_err(|e| refuse(format!("cannot be read: {e}")))?
        }
        Err(e) => return Err(refuse(format!("cannot be read: {e}"))),
    };
    if meta.file_type().is_symlink() {
        return Err(refuse("is a symlink".to_string()));
    }
    if !meta.is_dir() {
        return Err(refuse("is not a folder".to_string()));
    }
    if meta.uid() != uid {
        return Err(refuse(format!(
            "belongs to uid {}, not to this user (uid {uid})",
            meta.uid()
        )));
    }
    let mode = meta.mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(refuse(format!(
            "has mode {mode:04o}: group or others may enter it (it must be 0700)"
        )));
    }
    Ok(())
}

fn foreign_under(dir: &Path, uid: u32, out: &mut Vec<ForeignResource>, depth: usize) {
    // iceoryx2's tree is two levels deep; a bound keeps a planted loop or deep tree harmless.
    if depth > 4 {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let Ok(m) = e.path().symlink_metadata() else {
            continue;
        };
        if m.uid() != uid {
            out.push(ForeignResource {
                path: e.path(),
                owner: m.uid(),
            });
        } else if m.is_dir() {
            foreign_under(&e.path(), uid, out, depth + 1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn bus_names_are_one_safe_component() {
        for good in ["apf", "apf-test-12-3", "a_b"] {
            assert!(check_bus_name(good).is_ok(), "{good}");
        }
        let long = "x".repeat(MAX_BUS_NAME + 1);
        for bad in ["", "a/b", "a.b", "..", "a b", long.as_str()] {
            assert!(check_bus_name(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_place_is_made_private_and_its_prefix_names_user_and_bus() {
        let tmp = tempfile::tempdir().unwrap();
        let runtime = tmp.path().join("rt");
        let p = BusPlace::in_runtime("b1", runtime.clone()).unwrap();
        // The key is stable: FNV-1a of "<uid>/b1", folded to 32 bits.
        let uid_b1 = format!("{}/b1", euid());
        assert_eq!(p.key, format!("{:08x}", fnv1a(uid_b1.as_bytes()) as u32));
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
        // Root's "apf" bus keeps the folder it had before the `fnv` crate.
        assert_eq!(fnv1a(b"0/apf"), 0x025c_a8ab_57b3_f2ad);
        assert_ne!(
            p.key,
            BusPlace::in_runtime("b2", runtime.clone()).unwrap().key
        );
        assert_eq!(p.prefix, format!("apf.{}.", p.key));
        assert_eq!(p.root, runtime.join("bus").join(&p.key));
        p.prepare().unwrap();
        for d in [&runtime, &runtime.join("bus"), &p.root] {
            let m = d.symlink_metadata().unwrap();
            assert_eq!(m.mode() & 0o777, 0o700, "{}", d.display());
        }
        // Twice is fine.
        p.prepare().unwrap();
    }

    #[test]
    fn a_runtime_folder_too_deep_for_iceoryx2s_sockets_is_refused() {
        let deep = PathBuf::from(format!("/tmp/{}", "d".repeat(40)));
        let e = BusPlace::in_runtime("b1", deep).unwrap_err().to_string();
        assert!(e.contains("too long"), "{e}");
        assert!(
            BusPlace::in_runtime(&"x".repeat(MAX_BUS_NAME), "/run/user/4294967294/apf".into())
                .is_ok()
        );
    }

    #[test]
    fn an_open_or_symlinked_folder_is_refused_by_name() {
        let tmp = tempfile::tempdir().unwrap();
        let runtime = tmp.path().join("rt");
        std::fs::create_dir(&runtime).unwrap();
        std::fs::set_permissions(&runtime, std::fs::Permissions::from_mode(0o755)).unwrap();
        let p = BusPlace::in_runtime("b1", runtime.clone()).unwrap();
        let e = p.prepare().unwrap_err().to_string();
        assert!(
            e.contains(&runtime.display().to_string()) && e.contains("0755"),
            "{e}"
        );

        std::fs::set_permissions(&runtime, std::fs::Permissions::from_mode(0o700)).unwrap();
        std::fs::create_dir(runtime.join("bus")).unwrap();
        std::fs::set_permissions(runtime.join("bus"), std::fs::Permissions::from_mode(0o700))
            .unwrap();
        std::os::unix::fs::symlink(tmp.path(), &p.root).unwrap();
        let e = p.prepare().unwrap_err().to_string();
        assert!(
            e.contains(&p.root.display().to_string()) && e.contains("symlink"),
            "{e}"
        );
    }

    #[test]
    fn a_resource_owned_by_another_user_is_named() {
        if euid() != 0 {
            eprintln!("SKIP: giving a file to another user needs root");
            return;
        }
        let tmp = tempfile::tempdir().unwrap();
        let p = BusPlace::in_runtime("b1", tmp.path().join("rt")).unwrap();
        p.prepare().unwrap();
        let planted = p.root.join("services");
        std::fs::create_dir(&planted).unwrap();
        std::os::unix::fs::chown(&planted, Some(65534), Some(65534)).unwrap();
        assert_eq!(
            p.foreign_resources(),
            vec![ForeignResource {
                path: planted.clone(),
                owner: 65534
            }]
        );
        let e = p.prepare().unwrap_err().to_string();
        assert!(
            e.contains(&planted.display().to_string()) && e.contains("65534"),
            "{e}"
        );
    }
}
