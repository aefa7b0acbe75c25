//! Zenoh plumbing shared by the AVERY processes: configurations (the `router-config/` files and
//! the built-in loopback ones), the embedded router, the quality of service of each stream, and
//! the bounded hand-off from Zenoh's receive threads to ours.
//!
//! Everything here is blocking (zenoh's `Wait`), so agents and workers are plain threads; the
//! dashboard uses the same sessions from tokio.

pub mod acl;
pub mod local;
mod session;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::Arc;

pub use session::{intersects, Config, Declared, Mesh, Presence, Publisher, Query, Sample};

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
    /// A link would not be mutual TLS (or `--insecure` was mixed with TLS).
    #[error("{0}")]
    Insecure(String),
    /// The PKI folder or identity.
    #[error(transparent)]
    Pki(#[from] avery_pki::Error),
    /// The fleet description.
    #[error(transparent)]
    Fleet(#[from] acl::FleetError),
}

/// The `router-config/` folder of this repository.
pub fn router_config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("router-config")
}

/// Loads a zenoh JSON5 configuration file.
pub fn load_config(path: &Path) -> Result<Config, Error> {
    Config::from_file(path)
}

fn set(config: &mut Config, key: &str, json5: &str) -> Result<(), Error> {
    config.set(key, json5)
}

/// How a process's links are secured.
#[derive(Debug, Clone)]
pub enum Transport {
    /// Mutual TLS with an identity of the mesh's PKI: the default, and the only mode in which
    /// routers enforce access control.
    Tls(avery_pki::IdentityFiles),
    /// Plain TCP with no authentication or access control: only with an explicit `--insecure`.
    InsecureTcp,
}

impl Transport {
    /// Mutual TLS as `id`, from the PKI folder `dir` (`avery pki init`).
    pub fn from_pki(dir: &Path, id: &str) -> Result<Self, Error> {
        Ok(Transport::Tls(avery_pki::Pki::open(dir)?.identity(id)?))
    }

    /// The locator scheme of this transport's endpoints: `tls` or `tcp`.
    pub fn scheme(&self) -> &'static str {
        match self {
            Transport::Tls(_) => "tls",
            Transport::InsecureTcp => "tcp",
        }
    }

    /// `SCHEME/127.0.0.1:PORT`.
    pub fn loopback(&self, port: u16) -> String {
        format!("{}/127.0.0.1:{port}", self.scheme())
    }

    /// Refuses an endpoint of the other scheme (plain `tcp/` under TLS above all).
    pub fn check_endpoint(&self, endpoint: &str) -> Result<(), Error> {
        let scheme = endpoint.split_once('/').map(|(s, _)| s).unwrap_or("");
        match (self, scheme) {
            (Transport::Tls(_), "tls") | (Transport::InsecureTcp, "tcp") => Ok(()),
            (Transport::Tls(_), _) => {
                Err(Error::Insecure(format!("endpoint {endpoint:?} is not mutual TLS: use tls/HOST:PORT (plain tcp/ only with --insecure)")))
            }
            (Transport::InsecureTcp, _) => {
                Err(Error::Insecure(format!("endpoint {endpoint:?}: --insecure speaks plain tcp/ only; drop --insecure and give --pki for tls/")))
            }
        }
    }

    /// Applies this transport to `config`: checks every listen and connect endpoint's scheme
    /// and, for TLS, points Zenoh at the identity's files with mutual authentication.
    pub fn apply(&self, config: &mut Config) -> Result<(), Error> {
        let mode: String = config
            .get_json("mode")
            .ok()
            .and_then(|m| serde_json::from_str(&m).ok())
            .unwrap_or_else(|| "peer".into());
        for key in ["listen/endpoints", "connect/endpoints"] {
            let json = config.get_json(key)?;
            let mut value: serde_json::Value =
                serde_json::from_str(&json).unwrap_or(serde_json::Value::Null);
            // Zenoh's defaults differ by mode ({router: [...], peer: [...]}): only this mode's count.
            if value.is_object() {
                value = value.get(&mode).cloned().unwrap_or(serde_json::Value::Null);
            }
            for endpoint in strings(&value) {
                self.check_endpoint(&endpoint)?;
            }
        }
        match self {
            Transport::Tls(id) => {
                let path = |p: &Path| {
                    serde_json::to_string(&p.display().to_string()).expect("strings serialize")
                };
                set(
                    config,
                    "transport/link/tls/root_ca_certificate",
                    &path(&id.ca),
                )?;
                for side in ["listen", "connect"] {
                    set(
                        config,
                        &format!("transport/link/tls/{side}_certificate"),
                        &path(&id.cert),
                    )?;
                    set(
                        config,
                        &format!("transport/link/tls/{side}_private_key"),
                        &path(&id.key),
                    )?;
                }
                set(config, "transport/link/tls/enable_mtls", "true")?;
                set(config, "transport/link/tls/verify_name_on_connect", "true")?;
            }
            Transport::InsecureTcp => {
                tracing::warn!("INSECURE: plain TCP, no authentication, no access control: anyone who reaches the router can read and command the mesh");
                set(config, "access_control/enabled", "false")?;
            }
        }
        Ok(())
    }
}

fn strings(v: &serde_json::Value) -> Vec<String> {
    match v {
        serde_json::Value::String(s) => vec![s.clone()],
        serde_json::Value::Array(a) => a.iter().flat_map(strings).collect(),
        serde_json::Value::Object(o) => o.values().flat_map(strings).collect(),
        _ => Vec::new(),
    }
}

/// The embedded router of one machine: listens on `endpoint` (e.g. `tls/127.0.0.1:7447`),
/// no multicast or gossip scouting, and, under TLS, `fleet`'s access control.
pub fn router_config(
    endpoint: &str,
    transport: &Transport,
    fleet: Option<&acl::Fleet>,
) -> Result<Config, Error> {
    let mut c = Config::default();
    set(&mut c, "mode", "\"router\"")?;
    set(
        &mut c,
        "listen/endpoints",
        &serde_json::to_string(&[endpoint]).expect("strings serialize"),
    )?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    if let (Transport::Tls(_), Some(fleet)) = (transport, fleet) {
        set(
            &mut c,
            "access_control",
            &fleet.access_control().to_string(),
        )?;
    }
    transport.apply(&mut c)?;
    Ok(c)
}

/// A client of the routers at `endpoints`. It waits for a router that is not up yet and
/// reconnects after a router restart, so processes start in any order.
pub fn client_config(endpoints: &[String], transport: &Transport) -> Result<Config, Error> {
    let mut c = Config::default();
    set(&mut c, "mode", "\"client\"")?;
    set(
        &mut c,
        "connect/endpoints",
        &serde_json::to_string(endpoints).expect("strings serialize"),
    )?;
    set(&mut c, "connect/timeout_ms", "-1")?;
    set(&mut c, "connect/exit_on_failure", "false")?;
    set(
        &mut c,
        "connect/retry",
        "{period_init_ms: 200, period_max_ms: 2000, period_increase_factor: 2}",
    )?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    transport.apply(&mut c)?;
    Ok(c)
}

/// Opens a session (blocking until a router answers, for clients).
pub fn open(config: Config) -> Result<Mesh, Error> {
    Mesh::open(config)
}

/// The embedded router: a router-mode session held for as long as this value lives.
pub struct Router {
    session: Mesh,
}

impl Router {
    /// Starts a router from `config` (which must say `mode: "router"`).
    pub fn start(config: Config) -> Result<Self, Error> {
        Ok(Self {
            session: open(config)?,
        })
    }

    /// The router's own session.
    pub fn session(&self) -> &Mesh {
        &self.session
    }

    /// Stops the router.
    pub fn close(self) -> Result<(), Error> {
        self.session.close()
    }
}

/// How each kind of traffic travels (the Zenoh 1.10 facts in ARCHITECTURE.md): large Insight
/// packets block rather than drop, on a priority of their own so they never stall the small,
/// latency-sensitive Context packets, which may drop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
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
    /// A worker's busy reply, sent from Zenoh's receive thread: it must never block.
    Busy,
    /// Telemetry and worker status: the next one replaces a lost one.
    Telemetry,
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
        Self {
            tx: self.tx.clone(),
            dropped: self.dropped.clone(),
        }
    }
}

impl<T: Send + 'static> Inbox<T> {
    /// A queue of `capacity` messages and its receiving end.
    pub fn bounded(capacity: usize) -> (Self, Receiver<T>) {
        let (tx, rx) = std::sync::mpsc::sync_channel(capacity.max(1));
        (
            Self {
                tx,
                dropped: Arc::new(DropCounter::default()),
            },
            rx,
        )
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

    /// Hands `item` over without blocking, or gives it back when the queue is full or closed
    /// (counted as a drop), so the caller can say no to its sender.
    pub fn offer_or_return(&self, item: T) -> Option<T> {
        match self.tx.try_send(item) {
            Ok(()) => None,
            Err(TrySendError::Full(item)) | Err(TrySendError::Disconnected(item)) => {
                self.dropped.0.fetch_add(1, Ordering::Relaxed);
                Some(item)
            }
        }
    }

    /// The drop counter (shared by clones).
    pub fn dropped(&self) -> Arc<DropCounter> {
        self.dropped.clone()
    }
}

/// Lets one log line through per period and counts the ones held back, so a flood of bad or
/// forged messages (each refused and counted) cannot flood the log. Shared by callbacks.
#[derive(Debug)]
pub struct LogLimit {
    every: std::time::Duration,
    state: std::sync::Mutex<(Option<std::time::Instant>, u64)>,
}

impl LogLimit {
    /// At most one line a second.
    pub fn per_second() -> Self {
        Self::every(std::time::Duration::from_secs(1))
    }

    /// At most one line per `every`.
    pub fn every(every: std::time::Duration) -> Self {
        Self {
            every,
            state: std::sync::Mutex::new((None, 0)),
        }
    }

    /// `Some(n)` when this event may be logged (`n` events were held back since the last
    /// line), `None` when it is held back.
    pub fn admit(&self) -> Option<u64> {
        self.admit_at(std::time::Instant::now())
    }

    /// [`LogLimit::admit`] at `now` (tests).
    pub fn admit_at(&self, now: std::time::Instant) -> Option<u64> {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        match st.0 {
            Some(last) if now.saturating_duration_since(last) < self.every => {
                st.1 += 1;
                None
            }
            _ => {
                let held = st.1;
                *st = (Some(now), 0);
                Some(held)
            }
        }
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// A free TCP port on 127.0.0.1 (for tests and the demo's `--router auto`).
pub fn free_loopback_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

#[cfg(test)]
mod tests {
    use super::LogLimit;
    use std::time::{Duration, Instant};

    #[test]
    fn one_line_a_period_and_a_count_of_the_rest() {
        let limit = LogLimit::per_second();
        let t0 = Instant::now();
        assert_eq!(limit.admit_at(t0), Some(0));
        let held = (1..1000)
            .filter(|i| limit.admit_at(t0 + Duration::from_micros(*i)).is_some())
            .count();
        assert_eq!(held, 0, "a burst inside the second logs nothing more");
        assert_eq!(
            limit.admit_at(t0 + Duration::from_secs(1)),
            Some(999),
            "the next line says how many were held back"
        );
        assert_eq!(limit.admit_at(t0 + Duration::from_millis(1500)), None);
    }
}
