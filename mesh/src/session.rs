//! The one Zenoh session of a process, behind the mesh's own types: nothing outside this crate
//! names zenoh. Every declaration returns a [`Declared`] that undeclares when dropped, every
//! error is [`Error::Zenoh`], and every put carries its [`Stream`]'s quality of service.
//!
//! Everything here blocks (zenoh's `Wait`): agents and workers are plain threads, and the
//! dashboard declares from tokio's multi-threaded runtime (zenoh moves the wait off the
//! executor). [`Mesh::put_async`] is for request handlers.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::time::Duration;

use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::{Error, Stream};

fn zerr(e: impl std::fmt::Display) -> Error {
    Error::Zenoh(e.to_string())
}

/// A Zenoh configuration being built: from a file, or from the built-in ones
/// ([`crate::router_config`], [`crate::client_config`]).
#[derive(Debug, Clone, Default)]
pub struct Config(pub(crate) zenoh::Config);

impl Config {
    /// Loads a zenoh JSON5 configuration file.
    pub fn from_file(path: &Path) -> Result<Self, Error> {
        zenoh::Config::from_file(path)
            .map(Config)
            .map_err(|e| Error::Config {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
    }

    /// Sets `key` (a path such as `connect/retry`) to a JSON5 value.
    pub fn set(&mut self, key: &str, json5: &str) -> Result<(), Error> {
        self.0.insert_json5(key, json5).map_err(|e| Error::Config {
            path: PathBuf::from("<built-in>"),
            message: format!("{key}: {e}"),
        })
    }

    /// The JSON of `key`, if it is set.
    pub fn get_json(&self, key: &str) -> Result<String, Error> {
        self.0.get_json(key).map_err(|e| Error::Config {
            path: PathBuf::from("<config>"),
            message: format!("{key}: {e}"),
        })
    }
}

/// Something declared on the mesh (a subscription, a liveliness token or watch, a queryable):
/// undeclared when dropped.
#[must_use = "dropping it undeclares it"]
pub struct Declared(#[allow(dead_code)] Box<dyn Send + Sync>);

impl std::fmt::Debug for Declared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Declared")
    }
}

/// One message as it arrived.
#[derive(Debug)]
pub struct Sample<'a> {
    key: &'a str,
    payload: Cow<'a, [u8]>,
}

impl Sample<'_> {
    /// The key it was put on.
    pub fn key(&self) -> &str {
        self.key
    }

    /// Its bytes.
    pub fn payload(&self) -> &[u8] {
        &self.payload
    }
}

/// A liveliness token appearing or going away.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Presence {
    /// The token is declared (its process is up).
    Up,
    /// The token is gone (its process stopped, or its session was lost).
    Down,
}

/// A query to a [`Mesh::serve`] queryable.
pub struct Query(zenoh::query::Query);

impl Query {
    /// The key expression asked for.
    pub fn key(&self) -> &str {
        self.0.key_expr().as_str()
    }

    /// Replies with `payload` on `key` (which must intersect the query's).
    pub fn reply(&self, key: &str, payload: Vec<u8>) -> Result<(), Error> {
        self.0.reply(key, payload).wait().map_err(zerr)
    }
}

/// Whether two key expressions have a key in common (`false` when either is malformed).
pub fn intersects(a: &str, b: &str) -> bool {
    match (
        zenoh::key_expr::KeyExpr::try_from(a),
        zenoh::key_expr::KeyExpr::try_from(b),
    ) {
        (Ok(a), Ok(b)) => a.intersects(&b),
        _ => false,
    }
}

/// A typed publisher: one key, one stream, declared once.
pub struct Publisher {
    publisher: zenoh::pubsub::Publisher<'static>,
}

impl Publisher {
    /// Puts `payload` with the publisher's stream's quality of service.
    pub fn put(&self, payload: Vec<u8>) -> Result<(), Error> {
        self.publisher.put(payload).wait().map_err(zerr)
    }
}

/// This process's session on the mesh. Clones share it.
#[derive(Clone)]
pub struct Mesh {
    session: zenoh::Session,
}

impl std::fmt::Debug for Mesh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Mesh({})", self.session.zid())
    }
}

fn qos(stream: Stream) -> (CongestionControl, Priority, bool) {
    match stream {
        Stream::Intent => (CongestionControl::Block, Priority::InteractiveHigh, true),
        Stream::Context => (CongestionControl::Drop, Priority::InteractiveLow, true),
        Stream::Question => (CongestionControl::Block, Priority::InteractiveLow, true),
        Stream::Insight => (CongestionControl::Block, Priority::DataHigh, false),
        Stream::Answer => (CongestionControl::Block, Priority::Data, false),
        Stream::Busy => (CongestionControl::Drop, Priority::InteractiveLow, true),
        Stream::Telemetry => (CongestionControl::Drop, Priority::DataLow, false),
    }
}

impl Mesh {
    /// Opens a session (blocking until a router answers, for clients).
    pub fn open(config: Config) -> Result<Self, Error> {
        Ok(Self {
            session: zenoh::open(config.0).wait().map_err(zerr)?,
        })
    }

    /// Closes the session: its declarations go with it.
    pub fn close(&self) -> Result<(), Error> {
        self.session.close().wait().map_err(zerr)
    }

    /// A put of `payload` on `key` with the quality of service of `stream`, to wait or await.
    fn put_builder<'a>(
        &'a self,
        key: &'a str,
        payload: Vec<u8>,
        stream: Stream,
    ) -> zenoh::session::SessionPutBuilder<'a, 'a> {
        let (cc, prio, express) = qos(stream);
        self.session
            .put(key, payload)
            .congestion_control(cc)
            .priority(prio)
            .express(express)
    }

    /// Puts `payload` on `key` with the quality of service of `stream`.
    pub fn put(&self, key: &str, payload: Vec<u8>, stream: Stream) -> Result<(), Error> {
        self.put_builder(key, payload, stream).wait().map_err(zerr)
    }

    /// [`Mesh::put`] for async code (the dashboard's request handlers).
    pub async fn put_async(
        &self,
        key: &str,
        payload: Vec<u8>,
        stream: Stream,
    ) -> Result<(), Error> {
        self.put_builder(key, payload, stream).await.map_err(zerr)
    }

    /// A publisher for one key and stream, declared once and used for every put.
    pub fn publisher(&self, key: &str, stream: Stream) -> Result<Publisher, Error> {
        let (cc, prio, express) = qos(stream);
        let publisher = self
            .session
            .declare_publisher(key.to_string())
            .congestion_control(cc)
            .priority(prio)
            .express(express)
            .wait()
            .map_err(zerr)?;
        Ok(Publisher { publisher })
    }

    /// Calls `on` for every message put on keys matching `key`, on Zenoh's receive thread (so
    /// it must not block: hand work on through an [`crate::Inbox`]).
    pub fn subscribe(
        &self,
        key: &str,
        on: impl Fn(Sample<'_>) + Send + Sync + 'static,
    ) -> Result<Declared, Error> {
        let subscriber = self
            .session
            .declare_subscriber(key.to_string())
            .callback(move |s| {
                on(Sample {
                    key: s.key_expr().as_str(),
                    payload: s.payload().to_bytes(),
                })
            })
            .wait()
            .map_err(zerr)?;
        Ok(Declared(Box::new(subscriber)))
    }

    /// Declares the liveliness token `key`: who watches it sees this process up until the
    /// token is dropped or the session is lost.
    pub fn declare_alive(&self, key: &str) -> Result<Declared, Error> {
        let token = self
            .session
            .liveliness()
            .declare_token(key.to_string())
            .wait()
            .map_err(zerr)?;
        Ok(Declared(Box::new(token)))
    }

    /// Calls `on` for every liveliness token matching `key` that appears or goes, those
    /// already up included.
    pub fn watch_alive(
        &self,
        key: &str,
        on: impl Fn(&str, Presence) + Send + Sync + 'static,
    ) -> Result<Declared, Error> {
        let subscriber = self
            .session
            .liveliness()
            .declare_subscriber(key.to_string())
            .history(true)
            .callback(move |s| {
                let presence = match s.kind() {
                    SampleKind::Put => Presence::Up,
                    SampleKind::Delete => Presence::Down,
                };
                on(s.key_expr().as_str(), presence)
            })
            .wait()
            .map_err(zerr)?;
        Ok(Declared(Box::new(subscriber)))
    }

    /// Answers queries on keys matching `key` with `on` (which replies through the query).
    pub fn serve(
        &self,
        key: &str,
        on: impl Fn(Query) + Send + Sync + 'static,
    ) -> Result<Declared, Error> {
        let queryable = self
            .session
            .declare_queryable(key.to_string())
            .callback(move |q| on(Query(q)))
            .wait()
            .map_err(zerr)?;
        Ok(Declared(Box::new(queryable)))
    }

    /// Asks the queryables matching `key` and waits for every reply (at most `timeout`):
    /// (key, payload) of each, errors skipped.
    pub fn ask_all(&self, key: &str, timeout: Duration) -> Result<Vec<(String, Vec<u8>)>, Error> {
        let replies = self
            .session
            .get(key.to_string())
            .timeout(timeout)
            .wait()
            .map_err(zerr)?;
        let mut out = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(s) = reply.result() {
                out.push((
                    s.key_expr().to_string(),
                    s.payload().to_bytes().into_owned(),
                ));
            }
        }
        Ok(out)
    }

    /// The liveliness tokens matching `key` that are up now (the routers answer within 2 s).
    pub fn alive_now(&self, key: &str) -> Result<Vec<String>, Error> {
        let replies = self
            .session
            .liveliness()
            .get(key.to_string())
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(zerr)?;
        let mut out = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(s) = reply.result() {
                out.push(s.key_expr().to_string());
            }
        }
        Ok(out)
    }

    /// Asks the queryables matching `key`; `on` gets each reply's sample (errors are skipped)
    /// until `timeout`.
    pub fn ask(
        &self,
        key: &str,
        timeout: Duration,
        on: impl Fn(Sample<'_>) + Send + Sync + 'static,
    ) -> Result<(), Error> {
        self.session
            .get(key.to_string())
            .timeout(timeout)
            .callback(move |reply| {
                if let Ok(s) = reply.result() {
                    on(Sample {
                        key: s.key_expr().as_str(),
                        payload: s.payload().to_bytes(),
                    })
                }
            })
            .wait()
            .map_err(zerr)
    }
}
