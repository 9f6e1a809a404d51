//! The bus's errors, in a module of their own: the bus and its folders (`place`) both return
//! them and neither imports the other for them.

/// Errors opening the bus or one of its services.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The iceoryx2 node could not be created.
    #[error("cannot create the iceoryx2 node '{node}': {detail}")]
    Node {
        /// Node name.
        node: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A bus or service name or an attribute was not representable.
    #[error("invalid bus or service name or attribute {0}")]
    InvalidName(String),
    /// A folder of the bus is not a private folder of this user (see [`crate::place`]).
    #[error(
        "refusing the bus folder {path}: it {problem}. Remove it, or set APF_RUNTIME_DIR to a \
         folder of your own"
    )]
    UnsafeFolder {
        /// The folder.
        path: std::path::PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// Files or folders of the bus belong to another user: someone made them before this set.
    #[error(
        "refusing bus '{bus}': {count} of its resources belong to another user: {resources}. \
         Ask their owner or an administrator to remove them, or use another bus name"
    )]
    Squatted {
        /// The bus name.
        bus: String,
        /// The first few, with their owner's uid.
        resources: String,
        /// How many there are.
        count: usize,
    },
    /// The service exists with another layout version: the processes were built from different
    /// versions of `shm_types` and must not exchange data.
    #[error(
        "service '{service}' was created with message layout version {found}, this process uses \
         version {ours}: rebuild and restart every process of the set from one version"
    )]
    LayoutMismatch {
        /// Service name.
        service: String,
        /// Version found on the existing service.
        found: String,
        /// This process's version.
        ours: u32,
    },
    /// Opening or creating the service failed.
    #[error("cannot open or create service '{service}': {detail}")]
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A publisher or subscriber port could not be created.
    #[error("cannot create a {port} on '{service}': {detail}")]
    Port {
        /// "publisher" or "subscriber".
        port: &'static str,
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
}

/// Errors on the hot path: small and `Copy`, no strings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PublishError {
    /// No sample could be loaned (all in use by slow subscribers).
    #[error("no shared-memory sample could be loaned")]
    Loan,
    /// The sample could not be delivered.
    #[error("the sample could not be sent")]
    Send,
    /// Receiving failed (connection corrupted).
    #[error("the sample could not be received")]
    Receive,
    /// A connection to a peer could not be made (its memory could not be opened in time).
    #[error("a connection to a peer port could not be established")]
    Connect,
}
