//! Zenoh plumbing shared by the AVERY processes: configurations (the `router-config/` files and
//! the built-in loopback ones), the embedded router, the quality of service of each stream, and
//! the bounded hand-off from Zenoh's receive threads to ours.
//!
//! Everything here is blocking (zenoh's `Wait`), so agents and workers are plain threads; the
//! dashboard uses the same sessions from tokio.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::Arc;

pub use zenoh;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Session, Wait};

/// Why the mesh could not be used.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Zenoh refused the configuration.
    #[error("zenoh configuration {path}: {message}")]
    Config {
        /// The file (or `<built-in>`).
        path: PathBuf,
        /// Zenoh's message.
        message: String,
    },
    /// A zenoh operation failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn zerr(e: impl std::fmt::Display) -> Error {
    Error::Zenoh(e.to_string())
}

/// The `router-config/` folder of this repository.
pub fn router_config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("router-config")
}

/// Loads a zenoh JSON5 configuration file.
pub fn load_config(path: &Path) -> Result<zenoh::Config, Error> {
    zenoh::Config::from_file(path).map_err(|e| Error::Config { path: path.to_path_buf(), message: e.to_string() })
}

fn set(config: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), Error> {
    config.insert_json5(key, json5).map_err(|e| Error::Config { path: PathBuf::from("<built-in>"), message: format!("{key}: {e}") })
}

/// The embedded router of one machine: listens on `endpoint` (e.g. `tcp/127.0.0.1:7447`),
/// no multicast or gossip scouting.
pub fn router_config(endpoint: &str) -> Result<zenoh::Config, Error> {
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", "\"router\"")?;
    set(&mut c, "listen/endpoints", &serde_json::to_string(&[endpoint]).expect("strings serialize"))?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    Ok(c)
}

/// A client of the routers at `endpoints`. It waits for a router that is not up yet and
/// reconnects after a router restart, so processes start in any order.
pub fn client_config(endpoints: &[String]) -> Result<zenoh::Config, Error> {
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", "\"client\"")?;
    set(&mut c, "connect/endpoints", &serde_json::to_string(endpoints).expect("strings serialize"))?;
    set(&mut c, "connect/timeout_ms", "-1")?;
    set(&mut c, "connect/exit_on_failure", "false")?;
    set(&mut c, "connect/retry", "{period_init_ms: 200, period_max_ms: 2000, period_increase_factor: 2}")?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    Ok(c)
}

/// Opens a session (blocking until a router answers, for clients).
pub fn open(config: zenoh::Config) -> Result<Session, Error> {
    zenoh::open(config).wait().map_err(zerr)
}

/// The embedded router: a router-mode session held for as long as this value lives.
pub struct Router {
    session: Session,
}

impl Router {
    /// Starts a router from `config` (which must say `mode: "router"`).
    pub fn start(config: zenoh::Config) -> Result<Self, Error> {
        Ok(Self { session: open(config)? })
    }

    /// The router's own session.
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Stops the router.
    pub fn close(self) -> Result<(), Error> {
        self.session.close().wait().map_err(zerr)
    }
}

/// How each kind of traffic travels (the Zenoh 1.10 facts in ARCHITECTURE.md): large Insight
/// packets block rather than drop, on a priority of their own so they never stall the small,
/// latency-sensitive Context packets, which may drop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Operator intents: small, must arrive.
    Intent,
    /// Standing Context packets (the next one replaces a lost one).
    Context,
    /// A Context packet that carries an operator's question: small, must arrive.
    Question,
    /// Insight packets (up to megabytes).
    Insight,
    /// Answers.
    Answer,
    /// Telemetry and worker status: the next one replaces a lost one.
    Telemetry,
}

impl Stream {
    fn qos(self) -> (CongestionControl, Priority, bool) {
        match self {
            Stream::Intent => (CongestionControl::Block, Priority::InteractiveHigh, true),
            Stream::Context => (CongestionControl::Drop, Priority::InteractiveLow, true),
            Stream::Question => (CongestionControl::Block, Priority::InteractiveLow, true),
            Stream::Insight => (CongestionControl::Block, Priority::DataHigh, false),
            Stream::Answer => (CongestionControl::Block, Priority::Data, false),
            Stream::Telemetry => (CongestionControl::Drop, Priority::DataLow, false),
        }
    }
}

/// Puts `payload` on `key` with the quality of service of `stream`.
pub fn put(session: &Session, key: &str, payload: Vec<u8>, stream: Stream) -> Result<(), Error> {
    let (cc, prio, express) = stream.qos();
    session.put(key, payload).congestion_control(cc).priority(prio).express(express).wait().map_err(zerr)
}

/// Counts what a bounded [`Inbox`] had to drop.
#[derive(Debug, Default)]
pub struct DropCounter(AtomicU64);

impl DropCounter {
    /// Messages dropped so far.
    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// A bounded queue fed from a Zenoh callback: the callback never blocks Zenoh's receive
/// thread; when the queue is full the newest message is dropped and counted.
pub struct Inbox<T> {
    tx: SyncSender<T>,
    dropped: Arc<DropCounter>,
}

impl<T> Clone for Inbox<T> {
    fn clone(&self) -> Self {
        Self { tx: self.tx.clone(), dropped: self.dropped.clone() }
    }
}

impl<T: Send + 'static> Inbox<T> {
    /// A queue of `capacity` messages and its receiving end.
    pub fn bounded(capacity: usize) -> (Self, Receiver<T>) {
        let (tx, rx) = std::sync::mpsc::sync_channel(capacity.max(1));
        (Self { tx, dropped: Arc::new(DropCounter::default()) }, rx)
    }

    /// Hands `item` over without blocking; `false` if it was dropped (queue full or closed).
    pub fn offer(&self, item: T) -> bool {
        match self.tx.try_send(item) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped.0.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// The drop counter (shared by clones).
    pub fn dropped(&self) -> Arc<DropCounter> {
        self.dropped.clone()
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// A free TCP port on 127.0.0.1 (for tests and the demo's `--router auto`).
pub fn free_loopback_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// [`put`] for async callers (the dashboard).
pub async fn put_async(session: &Session, key: &str, payload: Vec<u8>, stream: Stream) -> Result<(), Error> {
    let (cc, prio, express) = stream.qos();
    session.put(key, payload).congestion_control(cc).priority(prio).express(express).await.map_err(zerr)
}
