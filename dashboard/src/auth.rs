//! Operator login and the guards in front of the API.
//!
//! Users live in a JSON file of argon2id PHC strings (`{"users": [{"user", "role",
//! "password_hash"}]}`). `POST /api/login` trades a user and password for a session token (32
//! bytes from the OS RNG, hex), returned in the body and as an HttpOnly, SameSite=Strict cookie;
//! every other `/api/*` route wants that token (`Authorization: Bearer` or the cookie). Failed
//! logins are limited per user and per client address. Every route checks the `Host` header
//! against the addresses the dashboard is bound to (a DNS-rebinding page sends its own host
//! name). Operators may send intents, at most `intent_burst` at once and `intents_per_minute`
//! on average; viewers only watch.

use std::collections::{HashMap, VecDeque};
use std::convert::Infallible;
use std::fmt;
use std::fs::File;
use std::io::Write;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use axum::extract::rejection::JsonRejection;
use axum::extract::{ConnectInfo, FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::api::{ApiError, App};
use crate::state::AuditEntry;

/// The session cookie's name.
pub const COOKIE: &str = "avery_session";
/// Failed logins allowed per user, and per client address, within [`LOGIN_WINDOW`].
pub const LOGIN_FAILURES: usize = 5;
/// The window over which failed logins count.
pub const LOGIN_WINDOW: Duration = Duration::from_secs(60);
/// How long a session lasts by default.
pub const SESSION_TTL: Duration = Duration::from_secs(12 * 3600);
/// Routes under `/api/` that need no session.
const PUBLIC: &[&str] = &["/api/login", "/api/openapi.json"];
/// Bounds on what strangers can make the dashboard remember.
const MAX_SESSIONS: usize = 10_000;
const MAX_TRACKED: usize = 10_000;
/// Password hashes verified at once (each is ~20 MiB and tens of ms of one core).
const CONCURRENT_VERIFIES: usize = 2;
/// Generated passwords: 32 symbols without look-alikes (l/1, o/0), 5 bits each.
const PASSWORD_ALPHABET: &[u8; 32] = b"abcdefghijkmnpqrstuvwxyz23456789";
const PASSWORD_LEN: usize = 20;

/// What is wrong with a users file, a user or a password.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The users file does not exist.
    #[error("users file {} not found: create one (avery dashboard writes one with a generated operator)", path.display())]
    Missing {
        /// The file.
        path: PathBuf,
    },
    /// Reading or writing the users file.
    #[error("users file {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The file is not the expected JSON.
    #[error("users file {}: bad JSON ({source}); expected {{\"users\": [{{\"user\": \"alice\", \"role\": \"operator\", \"password_hash\": \"$argon2id$v=19$...\"}}]}}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: serde_json::Error,
    },
    /// A problem with one entry of the file.
    #[error("users file {}: {problem}", path.display())]
    Entry {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: Box<Error>,
    },
    /// The file lists nobody.
    #[error("users file {} lists no users: nobody could log in", path.display())]
    NoUsers {
        /// The file.
        path: PathBuf,
    },
    /// A role other than `viewer` or `operator`.
    #[error("user {user:?}: role {role:?} is neither \"viewer\" nor \"operator\"")]
    Role {
        /// The user.
        user: String,
        /// The role given.
        role: String,
    },
    /// A password hash that is not an argon2id PHC string.
    #[error("user {user:?}: password_hash is not an argon2id PHC string like $argon2id$v=19$m=19456,t=2,p=1$SALT$HASH ({reason})")]
    Hash {
        /// The user.
        user: String,
        /// Why.
        reason: String,
    },
    /// The same user twice.
    #[error("user {user:?} is listed twice")]
    Duplicate {
        /// The user.
        user: String,
    },
    /// A user name that could not go into an intent.
    #[error("user name {user:?}: use 1 to 64 of A-Z a-z 0-9 _ - (it goes into every intent the user sends)")]
    UserName {
        /// The name given (clipped).
        user: String,
    },
    /// A password too weak to set.
    #[error("password for {user:?}: {reason}")]
    Password {
        /// The user.
        user: String,
        /// Why.
        reason: String,
    },
    /// Hashing failed (should not happen with valid parameters).
    #[error("hashing a password: {0}")]
    Hashing(String),
    /// The OS random number generator failed.
    #[error("the OS random number generator: {0}")]
    Random(String),
}

/// What a user may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Reads everything, sends nothing.
    Viewer,
    /// Also sends intents.
    Operator,
}

impl Role {
    /// `"viewer"` or `"operator"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Operator => "operator",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "viewer" => Ok(Role::Viewer),
            "operator" => Ok(Role::Operator),
            _ => Err(format!("role {s:?} is neither \"viewer\" nor \"operator\"")),
        }
    }
}

/// One user of the users file.
#[derive(Clone, Serialize)]
pub struct User {
    /// Name (1-64 of `[A-Za-z0-9_-]`).
    pub user: String,
    /// Role.
    pub role: Role,
    /// argon2id PHC string.
    pub password_hash: String,
}

impl fmt::Debug for User {
    // The hash stays out of logs.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("User")
            .field("user", &self.user)
            .field("role", &self.role)
            .finish_non_exhaustive()
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileIn {
    users: Vec<UserIn>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct UserIn {
    user: String,
    role: String,
    password_hash: String,
}

#[derive(Serialize)]
struct FileOut<'a> {
    users: &'a [User],
}

/// The users who may log in.
#[derive(Debug, Clone, Default)]
pub struct Users {
    users: Vec<User>,
    /// A hash with the first user's parameters, verified for unknown users so that they cost
    /// as much time as known ones.
    decoy: OnceLock<String>,
}

fn check_name(user: &str) -> Result<(), Error> {
    avery_protocol::keys::check_id("user", user).map_err(|_| Error::UserName {
        user: user.chars().take(80).collect(),
    })
}

fn check_hash(user: &str, hash: &str) -> Result<(), Error> {
    let bad = |reason: String| Error::Hash {
        user: user.to_string(),
        reason,
    };
    let parsed = PasswordHash::new(hash).map_err(|e| bad(e.to_string()))?;
    if parsed.algorithm != argon2::Algorithm::Argon2id.ident() {
        return Err(bad(format!("algorithm {}", parsed.algorithm)));
    }
    argon2::Params::try_from(&parsed).map_err(|e| bad(e.to_string()))?;
    if parsed.hash.is_none() || parsed.salt.is_none() {
        return Err(bad("no salt or hash".into()));
    }
    Ok(())
}

fn random_bytes<const N: usize>() -> Result<[u8; N], Error> {
    let mut b = [0u8; N];
    getrandom::fill(&mut b).map_err(|e| Error::Random(e.to_string()))?;
    Ok(b)
}

/// An argon2id PHC string of `password` (default parameters, a random 16-byte salt).
pub fn hash_password(password: &str) -> Result<String, Error> {
    hash_with(&Argon2::default(), password)
}

fn hash_with(argon: &Argon2<'_>, password: &str) -> Result<String, Error> {
    let salt = SaltString::encode_b64(&random_bytes::<16>()?)
        .map_err(|e| Error::Hashing(e.to_string()))?;
    Ok(argon
        .hash_password(password.as_bytes(), &salt)
        .map_err(|e| Error::Hashing(e.to_string()))?
        .to_string())
}

/// A random password of 20 symbols from 32 (100 bits), easy to read and type.
pub fn generate_password() -> Result<String, Error> {
    Ok(random_bytes::<PASSWORD_LEN>()?
        .iter()
        .map(|b| PASSWORD_ALPHABET[(b & 31) as usize] as char)
        .collect())
}

impl Users {
    /// Reads and checks a users file: every name valid and unique, every role known, every
    /// hash an argon2id PHC string, and at least one user.
    pub fn load(path: impl AsRef<Path>) -> Result<Users, Error> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| match source.kind() {
            std::io::ErrorKind::NotFound => Error::Missing {
                path: path.to_path_buf(),
            },
            _ => Error::Io {
                path: path.to_path_buf(),
                source,
            },
        })?;
        let file: FileIn = serde_json::from_str(&text).map_err(|source| Error::Json {
            path: path.to_path_buf(),
            source,
        })?;
        let entry = |problem: Error| Error::Entry {
            path: path.to_path_buf(),
            problem: Box::new(problem),
        };
        let mut users = Users::default();
        for u in file.users {
            check_name(&u.user).map_err(entry)?;
            let role = u.role.parse().map_err(|_| {
                entry(Error::Role {
                    user: u.user.clone(),
                    role: u.role.clone(),
                })
            })?;
            check_hash(&u.user, &u.password_hash).map_err(entry)?;
            if users.get(&u.user).is_some() {
                return Err(entry(Error::Duplicate { user: u.user }));
            }
            users.users.push(User {
                user: u.user,
                role,
                password_hash: u.password_hash,
            });
        }
        if users.users.is_empty() {
            return Err(Error::NoUsers {
                path: path.to_path_buf(),
            });
        }
        Ok(users)
    }

    /// Writes the file (readable by its owner only), replacing it whole.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), Error> {
        let path = path.as_ref();
        let io = |source| Error::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut text = serde_json::to_string_pretty(&FileOut { users: &self.users })
            .map_err(|e| io(e.into()))?;
        text.push('\n');
        // Written beside it and renamed, so a reader never sees half a file.
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "users.json".into());
        let tmp = path.with_file_name(format!(".{name}.tmp"));
        let mut f = private_file(&tmp, false).map_err(io)?;
        f.write_all(text.as_bytes())
            .and_then(|_| f.sync_all())
            .map_err(io)?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Adds a user with a new password (hashed here with argon2id).
    pub fn add(&mut self, user: &str, role: Role, password: &str) -> Result<(), Error> {
        check_name(user)?;
        if self.get(user).is_some() {
            return Err(Error::Duplicate {
                user: user.to_string(),
            });
        }
        if password.chars().count() < 8 {
            return Err(Error::Password {
                user: user.to_string(),
                reason: "use at least 8 characters".into(),
            });
        }
        let password_hash = hash_password(password)?;
        self.users.push(User {
            user: user.to_string(),
            role,
            password_hash,
        });
        Ok(())
    }

    /// One operator `user` with a generated password (returned, to show once).
    ///
    /// # Panics
    ///
    /// If `user` is not a valid name (1-64 of `[A-Za-z0-9_-]`) or the OS RNG fails.
    pub fn generated_operator(user: &str) -> (Users, String) {
        let password = generate_password().expect("the OS random number generator");
        let mut users = Users::default();
        users
            .add(user, Role::Operator, &password)
            .unwrap_or_else(|e| panic!("generated operator: {e}"));
        (users, password)
    }

    /// A user by name.
    pub fn get(&self, user: &str) -> Option<&User> {
        self.users.iter().find(|u| u.user == user)
    }

    /// Every user.
    pub fn iter(&self) -> impl Iterator<Item = &User> {
        self.users.iter()
    }

    /// How many users.
    pub fn len(&self) -> usize {
        self.users.len()
    }

    /// No users.
    pub fn is_empty(&self) -> bool {
        self.users.is_empty()
    }

    /// The user's role if `password` is theirs. Always verifies one hash (a decoy for an
    /// unknown user), so a wrong name takes as long as a wrong password; argon2's verify
    /// compares in constant time.
    pub fn verify(&self, user: &str, password: &str) -> Option<Role> {
        let found = self.get(user);
        let hash = match found {
            Some(u) => u.password_hash.as_str(),
            None => self.decoy(),
        };
        let ok = PasswordHash::new(hash).is_ok_and(|h| {
            Argon2::default()
                .verify_password(password.as_bytes(), &h)
                .is_ok()
        });
        found.filter(|_| ok).map(|u| u.role)
    }

    fn decoy(&self) -> &str {
        self.decoy.get_or_init(|| {
            let params = self
                .users
                .first()
                .and_then(|u| PasswordHash::new(&u.password_hash).ok())
                .and_then(|h| argon2::Params::try_from(&h).ok());
            let argon = Argon2::new(
                argon2::Algorithm::Argon2id,
                argon2::Version::V0x13,
                params.unwrap_or_default(),
            );
            let password = generate_password().unwrap_or_default();
            hash_with(&argon, &password).unwrap_or_default()
        })
    }
}

/// Creates `path` for writing, mode 0600 on Unix (truncating, or appending).
fn private_file(path: &Path, append: bool) -> std::io::Result<File> {
    let mut o = std::fs::OpenOptions::new();
    o.create(true);
    if append {
        o.append(true);
    } else {
        o.write(true).truncate(true);
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        o.mode(0o600);
        let f = o.open(path)?;
        // An older file keeps its mode through open(); tighten it.
        f.set_permissions(std::fs::Permissions::from_mode(0o600))?;
        Ok(f)
    }
    #[cfg(not(unix))]
    o.open(path)
}

/// The dashboard's security settings.
#[derive(Debug, Clone)]
pub struct Security {
    /// Who may log in.
    pub users: Users,
    /// `Host` headers served (`host:port`, lowercase; `host` alone for port 80). Anything else
    /// gets 421.
    pub allowed_hosts: Vec<String>,
    /// Each operator's average intent rate.
    pub intents_per_minute: u32,
    /// Intents an operator may send at once before the average applies.
    pub intent_burst: u32,
    /// Also append the audit log here, one JSON object a line.
    pub audit_file: Option<PathBuf>,
    /// How long a login lasts.
    pub session_ttl: Duration,
}

impl Security {
    /// Settings for a dashboard on `http_addr`: its loopback names allowed as hosts, 30 intents
    /// a minute per operator in bursts of 10, sessions of 12 hours, no audit file.
    pub fn new(users: Users, http_addr: SocketAddr) -> Self {
        // The decoy hash now, so that the first unknown user costs no more than later ones.
        users.decoy();
        Self {
            users,
            allowed_hosts: host_forms(http_addr),
            intents_per_minute: 30,
            intent_burst: 10,
            audit_file: None,
            session_ttl: SESSION_TTL,
        }
    }

    /// Also serves `host` (e.g. `"dashboard.example.org"` or `"10.0.0.5:8080"`).
    pub fn with_host(mut self, host: impl Into<String>) -> Self {
        let h = host.into().trim().to_ascii_lowercase();
        if !h.is_empty() && !self.allowed_hosts.contains(&h) {
            self.allowed_hosts.push(h);
        }
        self
    }

    /// Another intent rate per operator.
    pub fn with_intent_rate(mut self, per_minute: u32, burst: u32) -> Self {
        self.intents_per_minute = per_minute;
        self.intent_burst = burst;
        self
    }

    /// Appends the audit log to `path` too.
    pub fn with_audit_file(mut self, path: impl Into<PathBuf>) -> Self {
        self.audit_file = Some(path.into());
        self
    }

    /// The dashboard is bound to `addr` (maybe another port than asked, with port 0): its
    /// forms join the allowed hosts, those of port 0 leave.
    pub fn bound_to(&mut self, addr: SocketAddr) {
        self.allowed_hosts.retain(|h| !h.ends_with(":0"));
        for h in host_forms(addr) {
            if !self.allowed_hosts.contains(&h) {
                self.allowed_hosts.push(h);
            }
        }
    }

    /// Whether a request's `Host` header names this dashboard.
    pub fn host_allowed(&self, host: Option<&str>) -> bool {
        host.is_some_and(|h| {
            let h = h.trim().to_ascii_lowercase();
            self.allowed_hosts.contains(&h)
        })
    }
}

/// The `Host` headers a browser sends for a server on `addr`.
fn host_forms(addr: SocketAddr) -> Vec<String> {
    let port = addr.port();
    let ip = addr.ip();
    let mut names: Vec<String> = vec!["127.0.0.1".into(), "localhost".into()];
    if ip.is_unspecified() || ip == IpAddr::V6(std::net::Ipv6Addr::LOCALHOST) {
        names.push("[::1]".into());
    }
    if !ip.is_unspecified() && ip != IpAddr::V4(Ipv4Addr::LOCALHOST) {
        names.push(match ip {
            IpAddr::V4(v4) => v4.to_string(),
            IpAddr::V6(v6) => format!("[{v6}]"),
        });
    }
    let mut forms = Vec::new();
    for n in names {
        if port == 80 {
            forms.push(n.clone());
        }
        forms.push(format!("{n}:{port}"));
    }
    forms.dedup();
    forms
}

/// The logged-in user of a request (set by [`guard`]).
#[derive(Debug, Clone)]
pub(crate) struct Operator {
    pub user: String,
    pub role: Role,
}

struct Session {
    user: String,
    role: Role,
    expires: Instant,
}

struct Bucket {
    tokens: f64,
    at: Instant,
}

/// What the server remembers about logins, sessions and rates (in memory only).
pub(crate) struct Guard {
    sessions: Mutex<HashMap<String, Session>>,
    failures: Mutex<HashMap<String, VecDeque<Instant>>>,
    buckets: Mutex<HashMap<String, Bucket>>,
    verifying: tokio::sync::Semaphore,
    audit_file: Mutex<Option<File>>,
}

impl Guard {
    pub(crate) fn new() -> Self {
        Self {
            sessions: Mutex::default(),
            failures: Mutex::default(),
            buckets: Mutex::default(),
            verifying: tokio::sync::Semaphore::new(CONCURRENT_VERIFIES),
            audit_file: Mutex::new(None),
        }
    }

    fn failure_keys(user: &str, ip: Option<IpAddr>) -> Vec<String> {
        // Names are clipped so that long junk names cannot grow the table's keys.
        let mut keys = vec![format!(
            "user:{}",
            user.chars().take(64).collect::<String>()
        )];
        keys.extend(ip.map(|ip| format!("ip:{ip}")));
        keys
    }

    /// How long until the next attempt may be made, if `user` or `ip` failed too often.
    pub(crate) fn login_blocked(
        &self,
        user: &str,
        ip: Option<IpAddr>,
        now: Instant,
    ) -> Option<Duration> {
        let mut f = self.failures.lock().expect("failures lock");
        Self::failure_keys(user, ip)
            .iter()
            .filter_map(|k| {
                let q = f.get_mut(k)?;
                while q
                    .front()
                    .is_some_and(|t| now.duration_since(*t) >= LOGIN_WINDOW)
                {
                    q.pop_front();
                }
                (q.len() >= LOGIN_FAILURES).then(|| {
                    LOGIN_WINDOW.saturating_sub(now.duration_since(q[q.len() - LOGIN_FAILURES]))
                })
            })
            .max()
    }

    pub(crate) fn login_failed(&self, user: &str, ip: Option<IpAddr>, now: Instant) {
        let mut f = self.failures.lock().expect("failures lock");
        if f.len() >= MAX_TRACKED {
            f.retain(|_, q| {
                q.back()
                    .is_some_and(|t| now.duration_since(*t) < LOGIN_WINDOW)
            });
        }
        for k in Self::failure_keys(user, ip) {
            let q = f.entry(k).or_default();
            q.push_back(now);
            if q.len() > LOGIN_FAILURES {
                q.pop_front();
            }
        }
    }

    pub(crate) fn login_succeeded(&self, user: &str) {
        self.failures
            .lock()
            .expect("failures lock")
            .remove(&Self::failure_keys(user, None)[0]);
    }

    pub(crate) fn open_session(
        &self,
        user: &str,
        role: Role,
        ttl: Duration,
    ) -> Result<String, Error> {
        let token: String = random_bytes::<32>()?
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let now = Instant::now();
        let mut s = self.sessions.lock().expect("sessions lock");
        if s.len() >= MAX_SESSIONS {
            s.retain(|_, v| v.expires > now);
            if s.len() >= MAX_SESSIONS {
                let oldest = s
                    .iter()
                    .min_by_key(|(_, v)| v.expires)
                    .map(|(k, _)| k.clone());
                s.remove(&oldest.unwrap_or_default());
            }
        }
        s.insert(
            token.clone(),
            Session {
                user: user.to_string(),
                role,
                expires: now + ttl,
            },
        );
        Ok(token)
    }

    pub(crate) fn authenticate(&self, headers: &HeaderMap) -> Option<Operator> {
        let token = token_of(headers)?;
        let mut s = self.sessions.lock().expect("sessions lock");
        let session = s.get(&token)?;
        if session.expires <= Instant::now() {
            s.remove(&token);
            return None;
        }
        Some(Operator {
            user: session.user.clone(),
            role: session.role,
        })
    }

    pub(crate) fn close_session(&self, headers: &HeaderMap) -> Option<String> {
        let token = token_of(headers)?;
        self.sessions
            .lock()
            .expect("sessions lock")
            .remove(&token)
            .map(|s| s.user)
    }

    /// Takes one intent from `user`'s bucket, or says how long until one is there.
    pub(crate) fn take_intent(
        &self,
        user: &str,
        security: &Security,
        now: Instant,
    ) -> Result<(), Duration> {
        let cap = f64::from(security.intent_burst.max(1));
        let rate = f64::from(security.intents_per_minute) / 60.0;
        let mut buckets = self.buckets.lock().expect("buckets lock");
        let b = buckets.entry(user.to_string()).or_insert(Bucket {
            tokens: cap,
            at: now,
        });
        b.tokens = (b.tokens + rate * now.duration_since(b.at).as_secs_f64()).min(cap);
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else if rate > 0.0 {
            Err(Duration::from_secs_f64((1.0 - b.tokens) / rate))
        } else {
            Err(Duration::from_secs(3600))
        }
    }

    /// Appends an audit entry to the audit file, if there is one.
    pub(crate) fn append_audit(&self, security: &Security, entry: &AuditEntry) {
        let Some(path) = &security.audit_file else {
            return;
        };
        let mut f = self.audit_file.lock().expect("audit file lock");
        if f.is_none() {
            match private_file(path, true) {
                Ok(file) => *f = Some(file),
                Err(e) => {
                    tracing::error!(target: "audit", "cannot open the audit file {}: {e}", path.display());
                    return;
                }
            }
        }
        let mut line = serde_json::to_string(entry).unwrap_or_default();
        line.push('\n');
        if let Some(Err(e)) = f.as_mut().map(|file| file.write_all(line.as_bytes())) {
            tracing::error!(target: "audit", "cannot write the audit file {}: {e}", path.display());
            *f = None;
        }
    }
}

/// The session token of a request: `Authorization: Bearer TOKEN`, else the session cookie.
fn token_of(headers: &HeaderMap) -> Option<String> {
    let bearer = headers
        .get_all(header::AUTHORIZATION)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .find_map(|v| {
            let (scheme, token) = v.trim().split_once(' ')?;
            scheme
                .eq_ignore_ascii_case("bearer")
                .then(|| token.trim().to_string())
        });
    bearer.or_else(|| {
        headers
            .get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .find_map(|c| {
                c.trim()
                    .strip_prefix(COOKIE)?
                    .strip_prefix('=')
                    .map(str::to_string)
            })
    })
}

/// The client's address, where the server knows it (`ConnectInfo`; absent in in-process tests).
pub(crate) struct ClientIp(pub Option<IpAddr>);

impl<S: Send + Sync> FromRequestParts<S> for ClientIp {
    type Rejection = Infallible;
    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Infallible> {
        Ok(Self(
            parts
                .extensions
                .get::<ConnectInfo<SocketAddr>>()
                .map(|c| c.0.ip()),
        ))
    }
}

/// In front of every route: the `Host` check (421), then, for `/api/*` but login and the
/// OpenAPI document, and for `/metrics`, the session (401); the handlers find the user as an [`Operator`].
pub(crate) async fn guard(State(app): State<App>, mut req: Request, next: Next) -> Response {
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|h| h.to_str().ok());
    if !app.security.host_allowed(host) {
        let msg = format!(
            "this dashboard does not answer for host {:?}; open it at http://{}/",
            host.unwrap_or(""),
            app.security
                .allowed_hosts
                .iter()
                .find(|h| h.contains(':'))
                .map_or("127.0.0.1", |h| h.as_str())
        );
        return ApiError::new(StatusCode::MISDIRECTED_REQUEST, msg).into_response();
    }
    let path = req.uri().path();
    let guarded = (path.starts_with("/api/") && !PUBLIC.contains(&path)) || path == "/metrics";
    if guarded {
        match app.guard.authenticate(req.headers()) {
            Some(op) => {
                req.extensions_mut().insert(op);
            }
            None => {
                let mut r = ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "log in first: POST /api/login {\"user\": ..., \"password\": ...}, then send Authorization: Bearer TOKEN (or the session cookie); a session lasts 12 h",
                )
                .into_response();
                r.headers_mut().insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"avery\""),
                );
                return r;
            }
        }
    }
    next.run(req).await
}

/// The body of `POST /api/login`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LoginRequest {
    user: String,
    password: String,
}

fn cookie(token: &str, max_age_s: u64) -> HeaderValue {
    HeaderValue::from_str(&format!(
        "{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict; Max-Age={max_age_s}"
    ))
    .expect("hex token")
}

/// `POST /api/login`.
pub(crate) async fn login(
    State(app): State<App>,
    ClientIp(ip): ClientIp,
    body: Result<Json<LoginRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    let Json(req) = body.map_err(|r| {
        ApiError::new(
            r.status(),
            format!(
                "{}: send JSON like {{\"user\": \"alice\", \"password\": \"...\"}}",
                r.body_text()
            ),
        )
    })?;
    // The check runs under the permit, so no more than that many attempts pass it at once.
    let _permit = app
        .guard
        .verifying
        .acquire()
        .await
        .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()))?;
    if let Some(wait) = app.guard.login_blocked(&req.user, ip, Instant::now()) {
        let secs = wait.as_secs().max(1);
        tracing::warn!(user = %req.user.chars().take(64).collect::<String>(), ?ip, "dashboard: login refused, too many failures");
        return Err(ApiError::limited(
            secs,
            format!("too many failed logins for this user or from this address ({LOGIN_FAILURES} a minute): try again in {secs} s"),
        ));
    }
    let security = app.security.clone();
    let (user, password) = (req.user.clone(), req.password);
    // argon2 takes tens of ms of one core: off the async workers.
    let role = tokio::task::spawn_blocking(move || security.users.verify(&user, &password))
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    let Some(role) = role else {
        app.guard.login_failed(&req.user, ip, Instant::now());
        tracing::warn!(user = %req.user.chars().take(64).collect::<String>(), ?ip, "dashboard: failed login");
        return Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "wrong user or password",
        ));
    };
    app.guard.login_succeeded(&req.user);
    let ttl = app.security.session_ttl;
    let token = app
        .guard
        .open_session(&req.user, role, ttl)
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    tracing::info!(target: "audit", user = %req.user, %role, ?ip, "login");
    let body = Json(
        json!({"token": token, "user": req.user, "role": role, "expires_in_s": ttl.as_secs()}),
    );
    Ok(([(header::SET_COOKIE, cookie(&token, ttl.as_secs()))], body).into_response())
}

/// `POST /api/logout`: ends the session and clears the cookie.
pub(crate) async fn logout(State(app): State<App>, headers: HeaderMap) -> Response {
    if let Some(user) = app.guard.close_session(&headers) {
        tracing::info!(target: "audit", %user, "logout");
    }
    (
        [(header::SET_COOKIE, cookie("", 0))],
        Json(json!({"ok": true})),
    )
        .into_response()
}

/// `GET /api/session`: who is logged in.
pub(crate) async fn session(Extension(op): Extension<Operator>) -> Json<serde_json::Value> {
    Json(json!({"user": op.user, "role": op.role, "may_send_intents": op.role == Role::Operator}))
}
