//! The operator dashboard: an axum server that is a Zenoh client of the mesh. It learns who is
//! online from liveliness tokens, keeps the drones' telemetry, the workers' status and the
//! answers (bounded in memory, with their history in an embedded database, [`store`]), serves
//! them as JSON and Server-Sent Events, and publishes the operator's intents once on the key of
//! their target, for the routers to fan out. The Insight intents standing on each key are also
//! served to drones that join later (a queryable on the intent keys, announced by the
//! dashboard's liveliness token). Operators log in ([`auth`]); every intent decision goes to an
//! audit log.

mod api;
pub mod auth;
pub mod client;
mod metrics;
mod page;
pub mod state;
pub mod store;
#[cfg(test)]
mod store_tests;
#[cfg(test)]
mod tests;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use avery_mesh::{Declared, Mesh, Presence};
use avery_protocol::{keys, Message};
use tokio::sync::broadcast;

pub use api::{router, IntentRequest};
pub use auth::{Role, Security, Users};
pub use state::{AuditEntry, Event, FleetState};
pub use store::{Retention, Store, StoreError, StoreStats};

/// Why the dashboard could not start.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Mesh failure.
    #[error(transparent)]
    Mesh(#[from] avery_mesh::Error),
    /// The store.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The dashboard's id is not a valid key chunk.
    #[error("dashboard id {0:?}: ids are 1 to 64 of [A-Za-z0-9_-]")]
    Id(String),
    /// The HTTP listener.
    #[error("http {addr}: {source}")]
    Http {
        /// Address.
        addr: String,
        /// Cause.
        source: std::io::Error,
    },
}

/// What the dashboard declared on its session (undeclared by [`Dashboard::close`]).
#[derive(Default)]
struct Declarations {
    subscribers: Vec<Declared>,
    queryable: Option<Declared>,
    token: Option<Declared>,
}

/// Fleet events kept in the store.
const STORED_EVENTS: &[&str] = &[
    "uav_online",
    "uav_offline",
    "worker_joined",
    "worker_left",
    "tier_switch",
    "no_feasible_tier",
];

/// The shared state behind every handler.
pub struct Dashboard {
    id: String,
    session: Mesh,
    state: Mutex<FleetState>,
    store: Store,
    events: broadcast::Sender<Event>,
    malformed: AtomicU64,
    forged: AtomicU64,
    warnings: avery_mesh::LogLimit,
    store_warnings: avery_mesh::LogLimit,
    declared: Mutex<Declarations>,
}

impl Dashboard {
    /// Starts from what `store` kept, then, through `session` (a client of the routers),
    /// subscribes to the mesh, declares the queryable of the standing intents and, last, the
    /// liveliness token `avery/v1/alive/dashboard/{id}` that tells drones to ask it.
    pub async fn start(session: Mesh, id: &str, store: Store) -> Result<Arc<Self>, Error> {
        keys::check_id("dashboard", id).map_err(|_| Error::Id(id.chars().take(80).collect()))?;
        let mut state = FleetState::default();
        let snapshot = store.snapshot()?;
        state.restore(snapshot, store.retention(), avery_mesh::now_ms());
        let (events, _) = broadcast::channel(4096);
        let dash = Arc::new(Self {
            id: id.to_string(),
            session: session.clone(),
            state: Mutex::new(state),
            store,
            events,
            malformed: Default::default(),
            forged: Default::default(),
            warnings: avery_mesh::LogLimit::per_second(),
            store_warnings: avery_mesh::LogLimit::per_second(),
            declared: Mutex::new(Declarations::default()),
        });
        // Zenoh's waits are safe on tokio's multi-threaded runtime (it moves them off the
        // executor); the dashboard runs on no other.
        let mut declared = Declarations::default();
        for key in [
            keys::ALL_TELEMETRY,
            keys::ALL_ANSWERS,
            keys::ALL_WORKER_STATUS,
        ] {
            let d = Arc::downgrade(&dash);
            declared
                .subscribers
                .push(session.subscribe(key, move |sample| {
                    if let Some(d) = d.upgrade() {
                        d.ingest(sample.key(), sample.payload());
                    }
                })?);
        }
        type IdOf = fn(&str) -> Option<String>;
        let watched: [(&str, bool, IdOf); 2] = [
            (keys::ALL_ALIVE_UAVS, true, keys::alive_uav_id),
            (keys::ALL_ALIVE_WORKERS, false, keys::alive_worker_id),
        ];
        for (key, uav, id_of) in watched {
            let d = Arc::downgrade(&dash);
            declared
                .subscribers
                .push(session.watch_alive(key, move |key, presence| {
                    if let (Some(d), Some(id)) = (d.upgrade(), id_of(key)) {
                        d.alive(&id, uav, presence == Presence::Up);
                    }
                })?);
        }
        // The queryable first and the token last: a drone that sees the token can already ask.
        let d = Arc::downgrade(&dash);
        declared.queryable = Some(session.serve(keys::ALL_INTENTS, move |query| {
            let Some(d) = d.upgrade() else { return };
            for (key, bytes) in d.standing_replies(query.key()) {
                if let Err(e) = query.reply(&key, bytes) {
                    d.warn(format_args!(
                        "dashboard: could not reply with the intent standing on {key}: {e}"
                    ));
                }
            }
        })?);
        declared.token = Some(session.declare_alive(&keys::alive_dashboard(id))?);
        *dash.declared.lock().expect("declarations lock") = declared;
        Ok(dash)
    }

    /// The id in the dashboard's liveliness token.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The history.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// The encoded intents standing on the intent keys that intersect `selector` (a key
    /// expression): for each key, its last accepted Insight intent, while it has not expired.
    /// Context questions are one-shot and never replayed.
    pub fn standing_replies(&self, selector: &str) -> Vec<(String, Vec<u8>)> {
        let standing = self
            .state
            .lock()
            .expect("state lock")
            .standing_for(avery_mesh::now_ms(), |key| {
                avery_mesh::intersects(selector, key)
            });
        standing
            .into_iter()
            .filter_map(|(key, intent)| {
                Some((key, avery_protocol::encode(&Message::Intent(intent)).ok()?))
            })
            .collect()
    }

    /// A drone's (`uav`) or a worker's token appeared (`online`) or went away.
    fn alive(&self, id: &str, uav: bool, online: bool) {
        let now = avery_mesh::now_ms();
        let ev = {
            let mut s = self.state.lock().expect("state lock");
            let (ev, group) = if uav {
                let ev = s.uav_alive(id, online);
                (
                    ev,
                    s.uavs.get(id).map(|u| u.group.clone()).unwrap_or_default(),
                )
            } else {
                (s.worker_alive(id, online), String::new())
            };
            let stored = self
                .store
                .put_member(if uav { "uav" } else { "worker" }, id, &group, now)
                .and_then(|()| self.store.put_event(now, &ev));
            self.stored(stored);
            ev
        };
        let _ = self.events.send(ev);
    }

    /// Takes in one message from the mesh, as its subscribers do: `key` is where it was put,
    /// `bytes` its payload. Any bytes at all: what does not decode is counted and refused
    /// (never a panic).
    pub fn ingest(&self, key: &str, bytes: &[u8]) {
        let message = match avery_protocol::decode(bytes) {
            Ok(m) => m,
            Err(e) => {
                self.malformed.fetch_add(1, Ordering::Relaxed);
                self.warn(format_args!(
                    "dashboard: refused a message on {}: {e}",
                    clip(key)
                ));
                return;
            }
        };
        // The routers let only worker `w` put on answer keys ending in `/w`: an answer (or a
        // busy reply) that names another worker than its key is forged (or misrouted), and is
        // not counted.
        let named = match &message {
            Message::Answer(a) => Some(("an answer", a.worker.as_str())),
            Message::Busy(b) => Some(("a busy reply", b.worker.as_str())),
            _ => None,
        };
        if let Some((what, worker)) = named {
            if keys::answer_worker(key).as_deref() != Some(worker) {
                self.forged.fetch_add(1, Ordering::Relaxed);
                self.warn(format_args!("dashboard: refused {what} from worker {worker:?} on {}: the key names another worker", clip(key)));
                return;
            }
        }
        // The routers let a drone put only under its own id and a worker only its own status:
        // a body that names someone else is refused, so no one can add drones or workers to
        // the view (and the store) by the thousand.
        let owner = match &message {
            Message::Telemetry(t) => Some(("telemetry", t.uav.as_str(), keys::uav_of(key))),
            Message::WorkerStatus(w) => {
                Some(("a worker status", w.worker.as_str(), keys::worker_of(key)))
            }
            _ => None,
        };
        if let Some((what, named, by_key)) = owner {
            if by_key.as_deref() != Some(named) {
                self.forged.fetch_add(1, Ordering::Relaxed);
                self.warn(format_args!(
                    "dashboard: refused {what} for {named:?} on {}: the key names another",
                    clip(key)
                ));
                return;
            }
        }
        let now = avery_mesh::now_ms();
        let events = {
            let mut s = self.state.lock().expect("state lock");
            // Queued under the lock, so the store keeps the order the view has.
            match message {
                Message::Telemetry(t) => {
                    let group_before = s.uavs.get(&t.uav).map(|u| u.group.clone());
                    let (uav, group) = (t.uav.clone(), t.group.clone());
                    let events = s.telemetry(t);
                    if group_before.as_ref() != Some(&group) {
                        let r = self.store.put_member("uav", &uav, &group, now);
                        self.stored(r);
                    }
                    for ev in events.iter().filter(|e| STORED_EVENTS.contains(&e.kind)) {
                        let r = self.store.put_event(now, ev);
                        self.stored(r);
                    }
                    events
                }
                Message::WorkerStatus(w) => vec![s.worker_status(w)],
                Message::Answer(a) => {
                    let (uav, packet_id, id) = (a.uav.clone(), a.packet_id, a.id.clone());
                    let ev = s.answer(a, now);
                    if ev.is_some() {
                        // The bytes as they came: the answer, its mask and preview, exactly.
                        let r = self
                            .store
                            .put_answer(now, uav, packet_id, id, bytes.to_vec());
                        self.stored(r);
                    }
                    ev.into_iter().collect()
                }
                Message::Busy(b) => {
                    s.busy(&b);
                    Vec::new()
                }
                Message::Intent(_) | Message::Context(_) | Message::Insight(_) => Vec::new(),
            }
        };
        for ev in events {
            let _ = self.events.send(ev);
        }
    }

    /// Logs (at most once a second) a record the store could not take.
    fn stored(&self, r: Result<(), StoreError>) {
        if let Err(e) = r {
            if let Some(held) = self.store_warnings.admit() {
                tracing::error!("dashboard: not recorded: {e} ({held} more in the last second)");
            }
        }
    }

    /// A warning about the mesh's traffic, at most one line a second (a flood of bad
    /// messages must not flood the log too).
    fn warn(&self, msg: std::fmt::Arguments<'_>) {
        if let Some(suppressed) = self.warnings.admit() {
            if suppressed > 0 {
                tracing::warn!("{msg} ({suppressed} more refused in the last second)");
            } else {
                tracing::warn!("{msg}");
            }
        }
    }

    /// Messages refused since the start: undecodable, and answers or busy replies on another
    /// worker's key.
    pub fn refused(&self) -> (u64, u64) {
        (
            self.malformed.load(Ordering::Relaxed),
            self.forged.load(Ordering::Relaxed),
        )
    }

    /// A snapshot of the state (tests, the demo's printout).
    pub fn with_state<T>(&self, f: impl FnOnce(&FleetState) -> T) -> T {
        f(&self.state.lock().expect("state lock"))
    }

    /// Live events.
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.events.subscribe()
    }

    /// Resolves once everything recorded so far is committed to the store.
    pub async fn flush(&self) -> Result<(), StoreError> {
        self.store.committed().await
    }

    /// Leaves the mesh (token, queryable and subscribers undeclared), commits everything
    /// queued and closes the store. The state stays readable. Idempotent.
    pub async fn close(&self) -> Result<(), StoreError> {
        let declared = std::mem::take(&mut *self.declared.lock().expect("declarations lock"));
        // Dropping undeclares: the token first, so no drone asks a queryable that is going.
        drop(declared.token);
        drop(declared.queryable);
        drop(declared.subscribers);
        let flushed = self.store.committed().await;
        // Nothing is left queued: the writer stops at once.
        self.store.close();
        match flushed {
            Err(StoreError::Closed) => Ok(()),
            r => r,
        }
    }
}

/// A key as a log line shows it (a peer chooses it: bounded).
fn clip(key: &str) -> &str {
    let mut end = key.len().min(200);
    while !key.is_char_boundary(end) {
        end -= 1;
    }
    &key[..end]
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
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| Error::Http {
            addr: addr.to_string(),
            source,
        })?;
    let local = listener.local_addr().map_err(|source| Error::Http {
        addr: addr.to_string(),
        source,
    })?;
    security.bound_to(local);
    if let Some(tx) = bound {
        let _ = tx.send(local);
    }
    tracing::info!(
        "dashboard on http://{local}/ (hosts {:?}, {} users)",
        security.allowed_hosts,
        security.users.len()
    );
    // The peer address feeds the per-address login limit.
    let app = router(dash.clone(), Arc::new(security))
        .into_make_service_with_connect_info::<SocketAddr>();
    let served = axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
        .map_err(|source| Error::Http {
            addr: local.to_string(),
            source,
        });
    // Whatever was queued when the server stopped reaches the disk.
    if let Err(e) = dash.flush().await {
        tracing::error!("dashboard: the last records may not be saved: {e}");
    }
    served
}
