//! The dashboard's history on disk, in an embedded database ([redb]: pure Rust, copy-on-write
//! B-trees, a checksum on every page and a two-slot commit header, so a crash leaves the last
//! commit whole): the answers (the protocol's own bytes, so masks and previews come back
//! exactly), the intents sent (with the one each replaced), the audit log, fleet events (drones
//! and workers coming and going, tier switches, no feasible tier) and the members seen.
//!
//! Zenoh callbacks and handlers only queue records (a bounded queue, never a wait); one writer
//! thread commits them in batches (one transaction per ~50 ms or [`BATCH_RECORDS`] records), so
//! the database never slows the live feed. [`Store::committed`] resolves once everything queued
//! before it is committed (an intent's 200 waits for it). Retention ([`Retention`]) is applied
//! at open and every minute: records older than the age limit go, and the oldest answers past
//! the count limit. Closing (or dropping) the store commits everything queued first.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avery_protocol::{Answer, Intent};
use redb::{
    Database, ReadableDatabase, ReadableTable, ReadableTableMetadata, TableDefinition, TableHandle,
};
use serde::{Deserialize, Serialize};

use crate::auth::Role;
use crate::state::{AuditEntry, Event, StoredAnswer, MAX_ANSWERS, MAX_AUDIT};

/// The database file inside the data directory.
pub const FILE: &str = "dashboard.redb";
/// What the `meta` table's `format` says: which layout of tables this is.
const FORMAT: &str = "avery-dashboard-store/1";
/// Records queued for the writer at most; past it a record is dropped and counted.
pub const QUEUE: usize = 16_384;
/// Records in one transaction at most.
pub const BATCH_RECORDS: usize = 256;
/// How long the writer gathers records after the first one before it commits.
const BATCH_WINDOW: Duration = Duration::from_millis(50);
/// How often retention runs (it also runs at open).
const PRUNE_EVERY: Duration = Duration::from_secs(60);
/// Cache of the database's pages.
const CACHE_BYTES: usize = 64 << 20;

const META: TableDefinition<&str, &str> = TableDefinition::new("meta");
/// seq → (received at, `avery_protocol::encode(&Message::Answer(..))`).
const ANSWERS: TableDefinition<u64, (u64, &[u8])> = TableDefinition::new("answers");
/// seq → (received at, uav, packet id, answer id): what retention and the start read.
const ANSWER_META: TableDefinition<u64, (u64, &str, u64, &str)> =
    TableDefinition::new("answer_meta");
/// (uav, packet id) → seq: one answer per packet.
const ANSWER_BY_PACKET: TableDefinition<(&str, u64), u64> =
    TableDefinition::new("answer_by_packet");
/// answer id → seq (the newest with that id).
const ANSWER_BY_ID: TableDefinition<&str, u64> = TableDefinition::new("answer_by_id");
/// seq → (issued at, JSON `{intent, replaces}`).
const INTENTS: TableDefinition<u64, (u64, &str)> = TableDefinition::new("intents");
/// seq → (at, JSON of the [`AuditEntry`]).
const AUDIT: TableDefinition<u64, (u64, &str)> = TableDefinition::new("audit");
/// seq → (at, JSON `{at_ms, kind, data}`).
const EVENTS: TableDefinition<u64, (u64, &str)> = TableDefinition::new("events");
/// `uav/{id}` or `worker/{id}` → (last seen, group).
const MEMBERS: TableDefinition<&str, (u64, &str)> = TableDefinition::new("members");

/// How much history the store keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Retention {
    /// Records older than this go (answers by the time they were received).
    pub keep: Duration,
    /// Answers kept at most (the oldest go first); fleet events too.
    pub max_answers: u64,
}

impl Retention {
    /// `keep_days` days and `max_answers` answers.
    pub fn new(keep_days: u32, max_answers: u64) -> Self {
        Self {
            keep: Duration::from_secs(u64::from(keep_days) * 86_400),
            max_answers,
        }
    }

    fn cutoff(&self, now_ms: u64) -> u64 {
        now_ms.saturating_sub(u64::try_from(self.keep.as_millis()).unwrap_or(u64::MAX))
    }
}

impl Default for Retention {
    /// 30 days, 100,000 answers.
    fn default() -> Self {
        Self::new(30, 100_000)
    }
}

/// Why the store could not open or do what was asked.
#[derive(Debug, Clone, thiserror::Error)]
pub enum StoreError {
    /// No `--data` and no user data directory.
    #[error("this user has no data directory (neither $XDG_DATA_HOME nor $HOME is set): give --data DIR")]
    NoDataDir,
    /// The directory or file could not be made or opened.
    #[error("{path}: {detail}")]
    Io {
        /// The path.
        path: PathBuf,
        /// What the OS said.
        detail: String,
    },
    /// Another process (or this one) has the file open.
    #[error("{path} is open in another dashboard: give each dashboard its own --data")]
    InUse {
        /// The file.
        path: PathBuf,
    },
    /// Not a redb file, or a damaged one.
    #[error("{path} is not a dashboard store or is damaged ({detail}): move it away, or give another --data")]
    Unreadable {
        /// The file.
        path: PathBuf,
        /// What redb found.
        detail: String,
    },
    /// A redb database of something else.
    #[error("{path} is a database of something else (tables {tables:?}), not a dashboard store: give another --data")]
    Foreign {
        /// The file.
        path: PathBuf,
        /// The tables it has.
        tables: Vec<String>,
    },
    /// A dashboard store of another layout.
    #[error("{path} is a dashboard store of format {found:?}; this dashboard reads {FORMAT:?}")]
    Format {
        /// The file.
        path: PathBuf,
        /// Its format.
        found: String,
    },
    /// A read or a commit failed.
    #[error("the dashboard's store: {0}")]
    Db(String),
    /// The store was closed.
    #[error("the dashboard's store is closed")]
    Closed,
    /// The writer is behind by [`QUEUE`] records.
    #[error("the dashboard's store is behind ({QUEUE} records queued): nothing more is recorded until it catches up")]
    Full,
}

fn db_err(e: impl Into<redb::Error>) -> StoreError {
    StoreError::Db(e.into().to_string())
}

/// What the writer has done since the store opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StoreStats {
    /// Records committed.
    pub committed: u64,
    /// Transactions (batches) committed.
    pub batches: u64,
    /// Records dropped before the writer saw them (queue full, or the store closed).
    pub dropped: u64,
    /// Records lost to a failed commit.
    pub failed: u64,
    /// Answers not written because the store already had one for their packet.
    pub duplicates: u64,
    /// Records removed by retention.
    pub pruned: u64,
    /// Stored records that could not be read back at open (skipped).
    pub unreadable: u64,
}

#[derive(Default)]
struct Counters {
    committed: AtomicU64,
    batches: AtomicU64,
    dropped: AtomicU64,
    failed: AtomicU64,
    duplicates: AtomicU64,
    pruned: AtomicU64,
    unreadable: AtomicU64,
}

/// One thing to write.
enum Record {
    Answer {
        received_at_ms: u64,
        uav: String,
        packet_id: u64,
        id: String,
        bytes: Vec<u8>,
    },
    Intent {
        at_ms: u64,
        json: String,
    },
    Audit {
        at_ms: u64,
        json: String,
    },
    Event {
        at_ms: u64,
        json: String,
    },
    Member {
        key: String,
        at_ms: u64,
        group: String,
    },
}

type Ack = Box<dyn FnOnce(Result<(), StoreError>) + Send>;
type PruneAck = Box<dyn FnOnce(Result<u64, StoreError>) + Send>;

enum Op {
    Put(Record),
    /// Commit what came before, then call back.
    Flush(Ack),
    /// Run retention now (at this time, ms since the epoch), then call back.
    Prune(u64, PruneAck),
}

/// An intent as stored: the intent itself and the one it replaced on its key.
#[derive(Serialize, Deserialize)]
struct IntentRecord {
    intent: Intent,
    replaces: Option<String>,
}

/// [`AuditEntry`] with owned strings, to read it back.
#[derive(Deserialize)]
struct AuditRecord {
    at_ms: u64,
    user: String,
    role: Role,
    target: String,
    prompt: String,
    level: Option<String>,
    intent_id: Option<String>,
    key: Option<String>,
    outcome: String,
    replaces: Option<String>,
    detail: Option<String>,
}

impl AuditRecord {
    fn entry(self) -> AuditEntry {
        let level = self
            .level
            .as_deref()
            .map(|l| if l == "insight" { "insight" } else { "context" });
        let outcome = ["accepted", "forbidden", "rate_limited", "failed"]
            .into_iter()
            .find(|o| *o == self.outcome)
            .unwrap_or("unknown");
        AuditEntry {
            at_ms: self.at_ms,
            user: self.user,
            role: self.role,
            target: self.target,
            prompt: self.prompt,
            level,
            intent_id: self.intent_id,
            key: self.key,
            outcome,
            replaces: self.replaces,
            detail: self.detail,
        }
    }
}

/// What a dashboard starts from: the store's view, bounded as the live one is.
#[derive(Debug, Default)]
pub(crate) struct Snapshot {
    /// The newest [`MAX_ANSWERS`] answers, oldest first.
    pub answers: Vec<StoredAnswer>,
    /// Every stored answer's (uav, packet id, received at), oldest first.
    pub answer_keys: Vec<(String, u64, u64)>,
    /// Every stored intent and the one it replaced, oldest first.
    pub intents: Vec<(Intent, Option<String>)>,
    /// The newest [`MAX_AUDIT`] audit entries, oldest first.
    pub audit: Vec<AuditEntry>,
    /// Drones seen: (id, group).
    pub uavs: Vec<(String, String)>,
    /// Workers seen.
    pub workers: Vec<String>,
}

/// Next key of each sequence table.
#[derive(Debug, Clone, Copy, Default)]
struct Seqs {
    answers: u64,
    intents: u64,
    audit: u64,
    events: u64,
}

/// The dashboard's database and its writer thread.
pub struct Store {
    path: Option<PathBuf>,
    retention: Retention,
    db: RwLock<Option<Arc<Database>>>,
    tx: Mutex<Option<SyncSender<Op>>>,
    writer: Mutex<Option<JoinHandle<()>>>,
    counters: Arc<Counters>,
    /// A temporary data directory, removed when the database is closed.
    tmp: Mutex<Option<tempfile::TempDir>>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("path", &self.path)
            .field("retention", &self.retention)
            .finish()
    }
}

impl Store {
    /// The default data directory: `avery/dashboard` under the user's data directory
    /// (`$XDG_DATA_HOME`, else `~/.local/share` on Linux).
    pub fn default_dir() -> Result<PathBuf, StoreError> {
        Ok(dirs::data_dir()
            .ok_or(StoreError::NoDataDir)?
            .join("avery")
            .join("dashboard"))
    }

    /// Opens (or creates) the store in `dir` (made if missing, mode 0700), applies retention,
    /// and starts the writer.
    pub fn open(dir: &Path, retention: Retention) -> Result<Self, StoreError> {
        let io = |e: std::io::Error| StoreError::Io {
            path: dir.to_path_buf(),
            detail: e.to_string(),
        };
        let mut builder = std::fs::DirBuilder::new();
        builder.recursive(true);
        #[cfg(unix)]
        std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
        builder.create(dir).map_err(io)?;
        let path = dir.join(FILE);
        let opened = std::panic::catch_unwind(|| {
            redb::Builder::new()
                .set_cache_size(CACHE_BYTES)
                // Every page's checksum is verified at open: a damaged file is an error here,
                // not a panic later.
                .set_check_integrity_on_open(true)
                .create(&path)
        });
        let db = match opened {
            Ok(Ok(db)) => db,
            Ok(Err(redb::DatabaseError::DatabaseAlreadyOpen)) => {
                return Err(StoreError::InUse { path })
            }
            Ok(Err(redb::DatabaseError::Storage(redb::StorageError::Io(e))))
                if path.is_dir() || e.kind() == std::io::ErrorKind::PermissionDenied =>
            {
                return Err(StoreError::Io {
                    path,
                    detail: e.to_string(),
                });
            }
            Ok(Err(e)) => {
                return Err(StoreError::Unreadable {
                    path,
                    detail: e.to_string(),
                })
            }
            Err(_) => {
                return Err(StoreError::Unreadable {
                    path,
                    detail: "redb could not read it".into(),
                })
            }
        };
        Self::start(db, Some(path), retention)
    }

    /// A store in a new temporary directory, removed when the store closes (the demo's).
    pub fn temporary(retention: Retention) -> Result<Self, StoreError> {
        let tmp = tempfile::Builder::new()
            .prefix("avery-dashboard-")
            .tempdir()
            .map_err(|e| StoreError::Io {
                path: std::env::temp_dir(),
                detail: e.to_string(),
            })?;
        let store = Self::open(tmp.path(), retention)?;
        *store.tmp.lock().expect("store lock") = Some(tmp);
        Ok(store)
    }

    /// A store in memory only (tests, benchmarks): nothing survives the process.
    pub fn in_memory(retention: Retention) -> Result<Self, StoreError> {
        let db = redb::Builder::new()
            .create_with_backend(redb::backends::InMemoryBackend::new())
            .map_err(db_err)?;
        Self::start(db, None, retention)
    }

    fn start(
        db: Database,
        path: Option<PathBuf>,
        retention: Retention,
    ) -> Result<Self, StoreError> {
        let shown = path.clone().unwrap_or_else(|| PathBuf::from("(memory)"));
        let checked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(
            || -> Result<Seqs, StoreError> {
                init(&db, &shown)?;
                let pruned = prune(&db, retention, avery_mesh::now_ms())?;
                if pruned > 0 {
                    tracing::info!("dashboard store: retention removed {pruned} records");
                }
                seqs(&db)
            },
        ));
        let seqs = match checked {
            Ok(Ok(s)) => s,
            Ok(Err(StoreError::Db(detail))) => {
                return Err(StoreError::Unreadable {
                    path: shown,
                    detail,
                })
            }
            Ok(Err(e)) => return Err(e),
            Err(_) => {
                return Err(StoreError::Unreadable {
                    path: shown,
                    detail: "redb could not read it".into(),
                })
            }
        };
        let db = Arc::new(db);
        let counters = Arc::new(Counters::default());
        let (tx, rx) = mpsc::sync_channel(QUEUE);
        let writer = {
            let (db, counters) = (db.clone(), counters.clone());
            std::thread::Builder::new()
                .name("dashboard-store".into())
                .spawn(move || write_loop(&db, &rx, retention, seqs, &counters))
                .map_err(|e| StoreError::Io {
                    path: shown.clone(),
                    detail: format!("starting the writer thread: {e}"),
                })?
        };
        Ok(Self {
            path,
            retention,
            db: RwLock::new(Some(db)),
            tx: Mutex::new(Some(tx)),
            writer: Mutex::new(Some(writer)),
            counters,
            tmp: Mutex::new(None),
        })
    }

    /// The database file (`None` in memory).
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// The retention in force.
    pub fn retention(&self) -> Retention {
        self.retention
    }

    /// What the writer has done.
    pub fn stats(&self) -> StoreStats {
        let c = &self.counters;
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        StoreStats {
            committed: l(&c.committed),
            batches: l(&c.batches),
            dropped: l(&c.dropped),
            failed: l(&c.failed),
            duplicates: l(&c.duplicates),
            pruned: l(&c.pruned),
            unreadable: l(&c.unreadable),
        }
    }

    fn offer(&self, op: Op) -> Result<(), StoreError> {
        let tx = self.tx.lock().expect("store queue lock");
        let Some(tx) = tx.as_ref() else {
            self.counters.dropped.fetch_add(1, Ordering::Relaxed);
            return Err(StoreError::Closed);
        };
        match tx.try_send(op) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.counters.dropped.fetch_add(1, Ordering::Relaxed);
                Err(StoreError::Full)
            }
            Err(TrySendError::Disconnected(_)) => {
                self.counters.dropped.fetch_add(1, Ordering::Relaxed);
                Err(StoreError::Closed)
            }
        }
    }

    /// Queues an answer (`bytes`: its encoded message, as it came from the mesh).
    pub(crate) fn put_answer(
        &self,
        received_at_ms: u64,
        uav: String,
        packet_id: u64,
        id: String,
        bytes: Vec<u8>,
    ) -> Result<(), StoreError> {
        self.offer(Op::Put(Record::Answer {
            received_at_ms,
            uav,
            packet_id,
            id,
            bytes,
        }))
    }

    /// Queues an intent sent, with the one it replaced.
    pub(crate) fn put_intent(
        &self,
        intent: &Intent,
        replaces: Option<String>,
    ) -> Result<(), StoreError> {
        let at_ms = intent.issued_at_ms;
        let json = serde_json::to_string(&IntentRecord {
            intent: intent.clone(),
            replaces,
        })
        .map_err(|e| StoreError::Db(e.to_string()))?;
        self.offer(Op::Put(Record::Intent { at_ms, json }))
    }

    /// Queues an audit entry.
    pub(crate) fn put_audit(&self, e: &AuditEntry) -> Result<(), StoreError> {
        let json = serde_json::to_string(e).map_err(|e| StoreError::Db(e.to_string()))?;
        self.offer(Op::Put(Record::Audit {
            at_ms: e.at_ms,
            json,
        }))
    }

    /// Queues a fleet event.
    pub(crate) fn put_event(&self, at_ms: u64, ev: &Event) -> Result<(), StoreError> {
        let json =
            serde_json::json!({"at_ms": at_ms, "kind": ev.kind, "data": ev.data}).to_string();
        self.offer(Op::Put(Record::Event { at_ms, json }))
    }

    /// Queues a member seen (`kind`: `uav` or `worker`).
    pub(crate) fn put_member(
        &self,
        kind: &str,
        id: &str,
        group: &str,
        at_ms: u64,
    ) -> Result<(), StoreError> {
        self.offer(Op::Put(Record::Member {
            key: format!("{kind}/{id}"),
            at_ms,
            group: group.to_string(),
        }))
    }

    /// Resolves once everything queued before this call is committed (or its commit failed).
    pub fn committed(
        &self,
    ) -> impl std::future::Future<Output = Result<(), StoreError>> + Send + 'static {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let queued = self.offer(Op::Flush(Box::new(move |r| {
            let _ = tx.send(r);
        })));
        async move {
            queued?;
            rx.await.unwrap_or(Err(StoreError::Closed))
        }
    }

    /// Blocks until everything queued before this call is committed (waits for room in the
    /// queue, unlike the writes).
    pub fn flush(&self) -> Result<(), StoreError> {
        let (tx, rx) = mpsc::channel();
        self.send_blocking(Op::Flush(Box::new(move |r| {
            let _ = tx.send(r);
        })))?;
        rx.recv().unwrap_or(Err(StoreError::Closed))
    }

    /// Runs retention now as if it were `now_ms` (after everything queued); returns the records removed.
    pub fn prune_at(&self, now_ms: u64) -> Result<u64, StoreError> {
        let (tx, rx) = mpsc::channel();
        self.send_blocking(Op::Prune(
            now_ms,
            Box::new(move |r| {
                let _ = tx.send(r);
            }),
        ))?;
        rx.recv().unwrap_or(Err(StoreError::Closed))
    }

    fn send_blocking(&self, op: Op) -> Result<(), StoreError> {
        let tx = self
            .tx
            .lock()
            .expect("store queue lock")
            .clone()
            .ok_or(StoreError::Closed)?;
        tx.send(op).map_err(|_| StoreError::Closed)
    }

    /// Commits everything queued, stops the writer and closes the file (a later write is
    /// dropped and counted). Idempotent.
    pub fn close(&self) {
        let tx = self.tx.lock().expect("store queue lock").take();
        drop(tx);
        if let Some(writer) = self.writer.lock().expect("store writer lock").take() {
            if writer.join().is_err() {
                tracing::error!("dashboard store: the writer thread panicked");
            }
        }
        // Waits for readers; the last reference closes the file.
        self.db.write().expect("store lock").take();
        if let Some(tmp) = self.tmp.lock().expect("store lock").take() {
            let path = tmp.path().to_path_buf();
            if let Err(e) = tmp.close() {
                tracing::warn!(
                    "dashboard store: could not remove the temporary {}: {e}",
                    path.display()
                );
            }
        }
    }

    fn read<T>(&self, f: impl FnOnce(&Database) -> Result<T, StoreError>) -> Result<T, StoreError> {
        let db = self.db.read().expect("store lock");
        let db = db.as_ref().ok_or(StoreError::Closed)?;
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(db)))
            .unwrap_or_else(|_| Err(StoreError::Db("redb could not read a page".into())))
    }

    /// The stored answer with this id (the newest, if several), for one no longer in memory.
    pub fn answer(&self, id: &str) -> Result<Option<StoredAnswer>, StoreError> {
        self.read(|db| {
            let r = db.begin_read().map_err(db_err)?;
            let Some(seq) = r
                .open_table(ANSWER_BY_ID)
                .map_err(db_err)?
                .get(id)
                .map_err(db_err)?
                .map(|g| g.value())
            else {
                return Ok(None);
            };
            let answers = r.open_table(ANSWERS).map_err(db_err)?;
            let Some(g) = answers.get(seq).map_err(db_err)? else {
                return Ok(None);
            };
            let (received_at_ms, bytes) = g.value();
            Ok(decode_answer(bytes).map(|answer| StoredAnswer {
                answer,
                received_at_ms,
            }))
        })
    }

    /// Whether the store has an answer to this packet.
    pub fn has_answer(&self, uav: &str, packet_id: u64) -> Result<bool, StoreError> {
        self.read(|db| {
            Ok(db
                .begin_read()
                .map_err(db_err)?
                .open_table(ANSWER_BY_PACKET)
                .map_err(db_err)?
                .get((uav, packet_id))
                .map_err(db_err)?
                .is_some())
        })
    }

    /// How many answers are stored.
    pub fn answer_count(&self) -> Result<u64, StoreError> {
        self.read(|db| {
            db.begin_read()
                .map_err(db_err)?
                .open_table(ANSWER_META)
                .map_err(db_err)?
                .len()
                .map_err(db_err)
        })
    }

    /// The newest `limit` fleet events (`{at_ms, kind, data}`), newest first.
    pub fn events(&self, limit: usize) -> Result<Vec<serde_json::Value>, StoreError> {
        self.read(|db| {
            let r = db.begin_read().map_err(db_err)?;
            let t = r.open_table(EVENTS).map_err(db_err)?;
            let mut out = Vec::new();
            for item in t.iter().map_err(db_err)?.rev().take(limit) {
                let (_, v) = item.map_err(db_err)?;
                out.push(serde_json::from_str(v.value().1).unwrap_or(serde_json::Value::Null));
            }
            Ok(out)
        })
    }

    /// What a dashboard starting on this store shows.
    pub(crate) fn snapshot(&self) -> Result<Snapshot, StoreError> {
        let mut unreadable = 0u64;
        let snap = self.read(|db| {
            let r = db.begin_read().map_err(db_err)?;
            let mut s = Snapshot::default();
            let answers = r.open_table(ANSWERS).map_err(db_err)?;
            for item in answers.iter().map_err(db_err)?.rev().take(MAX_ANSWERS) {
                let (_, v) = item.map_err(db_err)?;
                let (received_at_ms, bytes) = v.value();
                match decode_answer(bytes) {
                    Some(answer) => s.answers.push(StoredAnswer {
                        answer,
                        received_at_ms,
                    }),
                    None => unreadable += 1,
                }
            }
            s.answers.reverse();
            for item in r
                .open_table(ANSWER_META)
                .map_err(db_err)?
                .iter()
                .map_err(db_err)?
            {
                let (_, v) = item.map_err(db_err)?;
                let (at, uav, packet_id, _) = v.value();
                s.answer_keys.push((uav.to_string(), packet_id, at));
            }
            for item in r
                .open_table(INTENTS)
                .map_err(db_err)?
                .iter()
                .map_err(db_err)?
            {
                let (_, v) = item.map_err(db_err)?;
                match serde_json::from_str::<IntentRecord>(v.value().1) {
                    Ok(i) => s.intents.push((i.intent, i.replaces)),
                    Err(_) => unreadable += 1,
                }
            }
            for item in r
                .open_table(AUDIT)
                .map_err(db_err)?
                .iter()
                .map_err(db_err)?
                .rev()
                .take(MAX_AUDIT)
            {
                let (_, v) = item.map_err(db_err)?;
                match serde_json::from_str::<AuditRecord>(v.value().1) {
                    Ok(a) => s.audit.push(a.entry()),
                    Err(_) => unreadable += 1,
                }
            }
            s.audit.reverse();
            for item in r
                .open_table(MEMBERS)
                .map_err(db_err)?
                .iter()
                .map_err(db_err)?
            {
                let (k, v) = item.map_err(db_err)?;
                let (_, group) = v.value();
                match k.value().split_once('/') {
                    Some(("uav", id)) => s.uavs.push((id.to_string(), group.to_string())),
                    Some(("worker", id)) => s.workers.push(id.to_string()),
                    _ => unreadable += 1,
                }
            }
            Ok(s)
        })?;
        if unreadable > 0 {
            tracing::warn!(
                "dashboard store: {unreadable} stored records could not be read back (skipped)"
            );
            self.counters
                .unreadable
                .fetch_add(unreadable, Ordering::Relaxed);
        }
        Ok(snap)
    }
}

impl Drop for Store {
    fn drop(&mut self) {
        self.close();
    }
}

/// A stored answer, of this version or the one before positions (an upgrade keeps them).
fn decode_answer(bytes: &[u8]) -> Option<Answer> {
    avery_protocol::decode_stored_answer(bytes).ok()
}

/// Checks the format (or stamps a new file) and makes every table.
fn init(db: &Database, path: &Path) -> Result<(), StoreError> {
    let w = db.begin_write().map_err(db_err)?;
    {
        let tables: Vec<String> = w
            .list_tables()
            .map_err(db_err)?
            .map(|t| t.name().to_string())
            .collect();
        let mut meta = w.open_table(META).map_err(db_err)?;
        let format = meta
            .get("format")
            .map_err(db_err)?
            .map(|g| g.value().to_string());
        match format {
            Some(f) if f == FORMAT => {}
            Some(found) => {
                return Err(StoreError::Format {
                    path: path.to_path_buf(),
                    found,
                })
            }
            None if !tables.is_empty() => {
                return Err(StoreError::Foreign {
                    path: path.to_path_buf(),
                    tables,
                })
            }
            None => {
                meta.insert("format", FORMAT).map_err(db_err)?;
            }
        }
        w.open_table(ANSWERS).map_err(db_err)?;
        w.open_table(ANSWER_META).map_err(db_err)?;
        w.open_table(ANSWER_BY_PACKET).map_err(db_err)?;
        w.open_table(ANSWER_BY_ID).map_err(db_err)?;
        w.open_table(INTENTS).map_err(db_err)?;
        w.open_table(AUDIT).map_err(db_err)?;
        w.open_table(EVENTS).map_err(db_err)?;
        w.open_table(MEMBERS).map_err(db_err)?;
    }
    w.commit().map_err(db_err)
}

fn seqs(db: &Database) -> Result<Seqs, StoreError> {
    let r = db.begin_read().map_err(db_err)?;
    let next = |t: Option<u64>| t.map_or(0, |k| k + 1);
    let last2 = |d: TableDefinition<u64, (u64, &str)>| -> Result<u64, StoreError> {
        Ok(next(
            r.open_table(d)
                .map_err(db_err)?
                .last()
                .map_err(db_err)?
                .map(|(k, _)| k.value()),
        ))
    };
    Ok(Seqs {
        answers: next(
            r.open_table(ANSWERS)
                .map_err(db_err)?
                .last()
                .map_err(db_err)?
                .map(|(k, _)| k.value()),
        ),
        intents: last2(INTENTS)?,
        audit: last2(AUDIT)?,
        events: last2(EVENTS)?,
    })
}

/// Applies `retention` at `now_ms` in one transaction; returns the records removed.
fn prune(db: &Database, retention: Retention, now_ms: u64) -> Result<u64, StoreError> {
    let cutoff = retention.cutoff(now_ms);
    let w = db.begin_write().map_err(db_err)?;
    let mut removed = 0u64;
    {
        let mut meta = w.open_table(ANSWER_META).map_err(db_err)?;
        let mut answers = w.open_table(ANSWERS).map_err(db_err)?;
        let mut by_packet = w.open_table(ANSWER_BY_PACKET).map_err(db_err)?;
        let mut by_id = w.open_table(ANSWER_BY_ID).map_err(db_err)?;
        let mut left = meta.len().map_err(db_err)?;
        let mut doomed = Vec::new();
        for item in meta.iter().map_err(db_err)? {
            let (k, v) = item.map_err(db_err)?;
            let (at, uav, packet_id, id) = v.value();
            if at >= cutoff && left <= retention.max_answers {
                break;
            }
            doomed.push((k.value(), uav.to_string(), packet_id, id.to_string()));
            left -= 1;
        }
        for (seq, uav, packet_id, id) in doomed {
            meta.remove(seq).map_err(db_err)?;
            answers.remove(seq).map_err(db_err)?;
            // The indexes may already point at a newer answer with the same key.
            if by_packet
                .get((uav.as_str(), packet_id))
                .map_err(db_err)?
                .map(|g| g.value())
                == Some(seq)
            {
                by_packet
                    .remove((uav.as_str(), packet_id))
                    .map_err(db_err)?;
            }
            if by_id.get(id.as_str()).map_err(db_err)?.map(|g| g.value()) == Some(seq) {
                by_id.remove(id.as_str()).map_err(db_err)?;
            }
            removed += 1;
        }
        for (def, max) in [
            (INTENTS, u64::MAX),
            (AUDIT, u64::MAX),
            (EVENTS, retention.max_answers),
        ] {
            let mut t = w.open_table(def).map_err(db_err)?;
            let mut left = t.len().map_err(db_err)?;
            let mut doomed = Vec::new();
            for item in t.iter().map_err(db_err)? {
                let (k, v) = item.map_err(db_err)?;
                if v.value().0 >= cutoff && left <= max {
                    break;
                }
                doomed.push(k.value());
                left -= 1;
            }
            for k in doomed {
                t.remove(k).map_err(db_err)?;
                removed += 1;
            }
        }
        let mut members = w.open_table(MEMBERS).map_err(db_err)?;
        let mut gone = Vec::new();
        for item in members.iter().map_err(db_err)? {
            let (k, v) = item.map_err(db_err)?;
            if v.value().0 < cutoff {
                gone.push(k.value().to_string());
            }
        }
        for k in gone {
            members.remove(k.as_str()).map_err(db_err)?;
            removed += 1;
        }
    }
    w.commit().map_err(db_err)?;
    Ok(removed)
}

/// Writes one batch in one transaction; returns the answers skipped as duplicates.
fn commit(db: &Database, batch: &[Record], seqs: &mut Seqs) -> Result<u64, StoreError> {
    let mut next = *seqs;
    let mut duplicates = 0;
    let w = db.begin_write().map_err(db_err)?;
    {
        let mut answers = w.open_table(ANSWERS).map_err(db_err)?;
        let mut meta = w.open_table(ANSWER_META).map_err(db_err)?;
        let mut by_packet = w.open_table(ANSWER_BY_PACKET).map_err(db_err)?;
        let mut by_id = w.open_table(ANSWER_BY_ID).map_err(db_err)?;
        let mut intents = w.open_table(INTENTS).map_err(db_err)?;
        let mut audit = w.open_table(AUDIT).map_err(db_err)?;
        let mut events = w.open_table(EVENTS).map_err(db_err)?;
        let mut members = w.open_table(MEMBERS).map_err(db_err)?;
        let mut latest_member: BTreeMap<&str, (u64, &str)> = BTreeMap::new();
        for r in batch {
            match r {
                Record::Answer {
                    received_at_ms,
                    uav,
                    packet_id,
                    id,
                    bytes,
                } => {
                    if by_packet
                        .get((uav.as_str(), *packet_id))
                        .map_err(db_err)?
                        .is_some()
                    {
                        duplicates += 1;
                        continue;
                    }
                    let seq = next.answers;
                    next.answers += 1;
                    answers
                        .insert(seq, (*received_at_ms, bytes.as_slice()))
                        .map_err(db_err)?;
                    meta.insert(
                        seq,
                        (*received_at_ms, uav.as_str(), *packet_id, id.as_str()),
                    )
                    .map_err(db_err)?;
                    by_packet
                        .insert((uav.as_str(), *packet_id), seq)
                        .map_err(db_err)?;
                    by_id.insert(id.as_str(), seq).map_err(db_err)?;
                }
                Record::Intent { at_ms, json } => {
                    intents
                        .insert(next.intents, (*at_ms, json.as_str()))
                        .map_err(db_err)?;
                    next.intents += 1;
                }
                Record::Audit { at_ms, json } => {
                    audit
                        .insert(next.audit, (*at_ms, json.as_str()))
                        .map_err(db_err)?;
                    next.audit += 1;
                }
                Record::Event { at_ms, json } => {
                    events
                        .insert(next.events, (*at_ms, json.as_str()))
                        .map_err(db_err)?;
                    next.events += 1;
                }
                Record::Member { key, at_ms, group } => {
                    latest_member.insert(key.as_str(), (*at_ms, group.as_str()));
                }
            }
        }
        for (k, v) in latest_member {
            members.insert(k, v).map_err(db_err)?;
        }
    }
    w.commit().map_err(db_err)?;
    *seqs = next;
    Ok(duplicates)
}

fn write_loop(
    db: &Database,
    rx: &Receiver<Op>,
    retention: Retention,
    mut seqs: Seqs,
    counters: &Counters,
) {
    let warnings = avery_mesh::LogLimit::per_second();
    let mut batch: Vec<Record> = Vec::with_capacity(BATCH_RECORDS);
    let mut acks: Vec<Ack> = Vec::new();
    let mut prunes: Vec<(u64, PruneAck)> = Vec::new();
    let mut next_prune = Instant::now() + PRUNE_EVERY;
    let mut open = true;
    while open {
        let take = |op: Op,
                    batch: &mut Vec<Record>,
                    acks: &mut Vec<Ack>,
                    prunes: &mut Vec<(u64, PruneAck)>| match op {
            Op::Put(r) => batch.push(r),
            Op::Flush(ack) => acks.push(ack),
            Op::Prune(at, ack) => prunes.push((at, ack)),
        };
        match rx.recv_timeout(next_prune.saturating_duration_since(Instant::now())) {
            Ok(op) => take(op, &mut batch, &mut acks, &mut prunes),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => open = false,
        }
        // Gather for a while after the first record, unless someone waits for the commit.
        let until = Instant::now() + BATCH_WINDOW;
        while open
            && !batch.is_empty()
            && batch.len() < BATCH_RECORDS
            && acks.is_empty()
            && prunes.is_empty()
        {
            match rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
                Ok(op) => take(op, &mut batch, &mut acks, &mut prunes),
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => open = false,
            }
        }
        let result = if batch.is_empty() {
            Ok(())
        } else {
            let n = batch.len() as u64;
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                commit(db, &batch, &mut seqs)
            }))
            .unwrap_or_else(|_| Err(StoreError::Db("the commit panicked".into())));
            batch.clear();
            match r {
                Ok(dups) => {
                    counters.duplicates.fetch_add(dups, Ordering::Relaxed);
                    counters.committed.fetch_add(n - dups, Ordering::Relaxed);
                    counters.batches.fetch_add(1, Ordering::Relaxed);
                    Ok(())
                }
                Err(e) => {
                    counters.failed.fetch_add(n, Ordering::Relaxed);
                    if let Some(held) = warnings.admit() {
                        tracing::error!("dashboard store: lost {n} records: {e} ({held} more failures in the last second)");
                    }
                    Err(e)
                }
            }
        };
        for ack in acks.drain(..) {
            ack(result.clone());
        }
        let due = Instant::now() >= next_prune;
        if due || !prunes.is_empty() {
            let at = prunes.last().map_or_else(avery_mesh::now_ms, |(at, _)| *at);
            let r =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| prune(db, retention, at)))
                    .unwrap_or_else(|_| Err(StoreError::Db("retention panicked".into())));
            match &r {
                Ok(n) => {
                    counters.pruned.fetch_add(*n, Ordering::Relaxed);
                }
                Err(e) => tracing::error!("dashboard store: retention failed: {e}"),
            }
            for (_, ack) in prunes.drain(..) {
                ack(r.clone());
            }
            if due {
                next_prune = Instant::now() + PRUNE_EVERY;
            }
        }
    }
}
