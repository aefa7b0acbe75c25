//! The operator dashboard: an axum server that is a Zenoh client of the mesh. It learns who is
//! online from liveliness tokens, keeps the drones' telemetry, the workers' status and the
//! answers (bounded), serves them as JSON and Server-Sent Events, and publishes the operator's
//! intents once on the key of their target, for the routers to fan out. Operators log in
//! ([`auth`]); every intent decision goes to an audit log.

mod api;
pub mod auth;
pub mod client;
mod page;
pub mod state;
#[cfg(test)]
mod tests;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use avery_mesh::zenoh::sample::SampleKind;
use avery_mesh::zenoh::Session;
use avery_protocol::{keys, Message};
use tokio::sync::broadcast;

pub use api::{router, IntentRequest};
pub use auth::{Role, Security, Users};
pub use state::{AuditEntry, Event, FleetState};

/// Why the dashboard could not start.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Mesh failure.
    #[error(transparent)]
    Mesh(#[from] avery_mesh::Error),
    /// The HTTP listener.
    #[error("http {addr}: {source}")]
    Http {
        /// Address.
        addr: String,
        /// Cause.
        source: std::io::Error,
    },
}

/// The shared state behind every handler.
pub struct Dashboard {
    session: Session,
    state: Mutex<FleetState>,
    events: broadcast::Sender<Event>,
    malformed: AtomicU64,
    forged: AtomicU64,
    warnings: LogLimit,
    _subscriptions: Mutex<Vec<Box<dyn std::any::Any + Send + Sync>>>,
}

impl Dashboard {
    /// Subscribes to the mesh through `session` (a client of the routers).
    pub async fn start(session: Session) -> Result<Arc<Self>, Error> {
        let (events, _) = broadcast::channel(4096);
        let dash = Arc::new(Self {
            session: session.clone(),
            state: Mutex::new(FleetState::default()),
            events,
            malformed: Default::default(),
            forged: Default::default(),
            warnings: LogLimit::new(Duration::from_secs(1)),
            _subscriptions: Mutex::new(Vec::new()),
        });
        let z = |e: avery_mesh::zenoh::Error| Error::Mesh(avery_mesh::Error::Zenoh(e.to_string()));
        let mut subs: Vec<Box<dyn std::any::Any + Send + Sync>> = Vec::new();
        for key in [keys::ALL_TELEMETRY, keys::ALL_ANSWERS, keys::ALL_WORKER_STATUS] {
            let d = Arc::downgrade(&dash);
            let sub = session
                .declare_subscriber(key)
                .callback(move |sample| {
                    if let Some(d) = d.upgrade() {
                        d.on_message(&sample.payload().to_bytes(), sample.key_expr().as_str());
                    }
                })
                .await
                .map_err(z)?;
            subs.push(Box::new(sub));
        }
        for (key, uav) in [(keys::ALL_ALIVE_UAVS, true), (keys::ALL_ALIVE_WORKERS, false)] {
            let d = Arc::downgrade(&dash);
            let prefix = key.trim_end_matches("/*").to_string();
            let sub = session
                .liveliness()
                .declare_subscriber(key)
                .history(true)
                .callback(move |sample| {
                    let (Some(d), Some(id)) = (d.upgrade(), keys::id_after(sample.key_expr().as_str(), &prefix)) else { return };
                    let online = sample.kind() == SampleKind::Put;
                    let ev = {
                        let mut s = d.state.lock().expect("state lock");
                        if uav {
                            s.uav_alive(&id, online)
                        } else {
                            s.worker_alive(&id, online)
                        }
                    };
                    let _ = d.events.send(ev);
                })
                .await
                .map_err(z)?;
            subs.push(Box::new(sub));
        }
        *dash._subscriptions.lock().expect("subscriptions lock") = subs;
        Ok(dash)
    }

    fn on_message(&self, bytes: &[u8], key: &str) {
        let message = match avery_protocol::decode(bytes) {
            Ok(m) => m,
            Err(e) => {
                self.malformed.fetch_add(1, Ordering::Relaxed);
                self.warn(format_args!("dashboard: refused a message on {key}: {e}"));
                return;
            }
        };
        // The routers let only worker `w` put on answer keys ending in `/w`: an answer that
        // names another worker than its key is forged (or misrouted), and is not shown.
        if let Message::Answer(a) = &message {
            if keys::answer_worker(key).as_deref() != Some(a.worker.as_str()) {
                self.forged.fetch_add(1, Ordering::Relaxed);
                self.warn(format_args!("dashboard: refused an answer from worker {:?} on {key}: the key names another worker", a.worker));
                return;
            }
        }
        let events = {
            let mut s = self.state.lock().expect("state lock");
            match message {
                Message::Telemetry(t) => s.telemetry(t),
                Message::WorkerStatus(w) => vec![s.worker_status(w)],
                Message::Answer(a) => s.answer(a, avery_mesh::now_ms()).into_iter().collect(),
                _ => Vec::new(),
            }
        };
        for ev in events {
            let _ = self.events.send(ev);
        }
    }

    /// A warning about the mesh's traffic, at most one line a second (a flood of bad
    /// messages must not flood the log too).
    fn warn(&self, msg: std::fmt::Arguments<'_>) {
        if let Some(suppressed) = self.warnings.allow(Instant::now()) {
            if suppressed > 0 {
                tracing::warn!("{msg} ({suppressed} more refused in the last second)");
            } else {
                tracing::warn!("{msg}");
            }
        }
    }

    /// Messages refused since the start: undecodable, and answers on another worker's key.
    pub fn refused(&self) -> (u64, u64) {
        (self.malformed.load(Ordering::Relaxed), self.forged.load(Ordering::Relaxed))
    }

    /// A snapshot of the state (tests, the demo's printout).
    pub fn with_state<T>(&self, f: impl FnOnce(&FleetState) -> T) -> T {
        f(&self.state.lock().expect("state lock"))
    }

    /// Live events.
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.events.subscribe()
    }
}

/// At most one log line per `every`; counts what it held back.
struct LogLimit {
    every: Duration,
    state: Mutex<(Option<Instant>, u64)>,
}

impl LogLimit {
    fn new(every: Duration) -> Self {
        Self { every, state: Mutex::new((None, 0)) }
    }

    /// `Some(lines held back since the last one)` if a line may be written now.
    fn allow(&self, now: Instant) -> Option<u64> {
        let mut s = self.state.lock().expect("log limit lock");
        match s.0 {
            Some(last) if now.duration_since(last) < self.every => {
                s.1 += 1;
                None
            }
            _ => {
                let held = std::mem::take(&mut s.1);
                s.0 = Some(now);
                Some(held)
            }
        }
    }
}

/// Serves the dashboard on `addr` until `shutdown` resolves; `bound` gets the real address
/// (useful with port 0), whose host forms join `security`'s allowed hosts.
pub async fn serve(
    dash: Arc<Dashboard>,
    mut security: Security,
    addr: SocketAddr,
    bound: Option<tokio::sync::oneshot::Sender<SocketAddr>>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|source| Error::Http { addr: addr.to_string(), source })?;
    let local = listener.local_addr().map_err(|source| Error::Http { addr: addr.to_string(), source })?;
    security.bound_to(local);
    if let Some(tx) = bound {
        let _ = tx.send(local);
    }
    tracing::info!("dashboard on http://{local}/ (hosts {:?}, {} users)", security.allowed_hosts, security.users.len());
    // The peer address feeds the per-address login limit.
    let app = router(dash, Arc::new(security)).into_make_service_with_connect_info::<SocketAddr>();
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await.map_err(|source| Error::Http { addr: local.to_string(), source })
}
