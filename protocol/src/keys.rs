//! The key space of the mesh: the only place a key expression is spelled.
//!
//! ```text
//! avery/v1/uav/{uav}/context           standing Context packets (previews; no question)
//! avery/v1/uav/{uav}/context/{worker}  Context packets that carry a question, for one worker
//! avery/v1/uav/{uav}/insight/{worker}  Insight packets, for one worker
//! avery/v1/uav/{uav}/telemetry         telemetry, about once a second
//! avery/v1/worker/{worker}/status      a worker's load, about once a second
//! avery/v1/intent/fleet                intents for every drone
//! avery/v1/intent/group/{group}        intents for one group
//! avery/v1/intent/uav/{uav}            intents for one drone
//! avery/v1/answer/{uav}/{intent}/{worker}  answers (text or mask), on the answering worker's chunk
//! avery/v1/alive/uav/{uav}             liveliness tokens of drones
//! avery/v1/alive/worker/{worker}       liveliness tokens of workers
//! avery/v1/alive/dashboard/{dashboard} liveliness tokens of dashboards (which answer queries
//!                                      for the standing intents)
//! ```
//! A drone subscribes to the three intent keys that name it, so the routers, not the sender,
//! fan an intent out to one drone, a group or the fleet. Work is addressed: the drone picks one
//! live worker (from the `alive/worker/*` liveliness tokens) and puts the packet on that
//! worker's chunk, so exactly one worker gets it (see ARCHITECTURE.md, "Dispatch").

use crate::Error;

/// Root of every key.
pub const ROOT: &str = "avery/v1";

/// Checks a drone, group, worker or intent id: 1–64 of `[A-Za-z0-9_-]`, so it is one key
/// chunk with no wildcard or separator in it.
pub fn check_id(what: &'static str, id: &str) -> Result<(), Error> {
    let ok = !id.is_empty()
        && id.len() <= 64
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(Error::BadId {
            what,
            id: id.chars().take(80).collect(),
        })
    }
}

/// `avery/v1/uav/{uav}/context`.
pub fn context(uav: &str) -> String {
    format!("{ROOT}/uav/{uav}/context")
}

/// `avery/v1/uav/{uav}/context/{worker}`: a Context packet with a question, for one worker.
pub fn context_work(uav: &str, worker: &str) -> String {
    format!("{ROOT}/uav/{uav}/context/{worker}")
}

/// `avery/v1/uav/{uav}/insight/{worker}`: an Insight packet for one worker.
pub fn insight_work(uav: &str, worker: &str) -> String {
    format!("{ROOT}/uav/{uav}/insight/{worker}")
}

/// What a worker subscribes to: every drone's packets addressed to it.
pub fn work_for(worker: &str) -> [String; 2] {
    [
        format!("{ROOT}/uav/*/context/{worker}"),
        format!("{ROOT}/uav/*/insight/{worker}"),
    ]
}

/// `avery/v1/worker/{worker}/status`.
pub fn worker_status(worker: &str) -> String {
    format!("{ROOT}/worker/{worker}/status")
}

/// Every worker's status.
pub const ALL_WORKER_STATUS: &str = "avery/v1/worker/*/status";
/// Every Context packet (standing and addressed), for observers such as the dashboard.
pub const ALL_CONTEXT_ANY: &str = "avery/v1/uav/*/context/**";
/// Every Insight packet, for observers.
pub const ALL_INSIGHT_ANY: &str = "avery/v1/uav/*/insight/*";
/// Every Context packet addressed to a worker (those with a question).
pub const ALL_CONTEXT_WORK: &str = "avery/v1/uav/*/context/*";

/// `avery/v1/answer/{uav}/*/*`: the answers to one drone's packets, from any worker.
pub fn answers_of(uav: &str) -> String {
    format!("{ROOT}/answer/{uav}/*/*")
}

/// `avery/v1/uav/{uav}/telemetry`.
pub fn telemetry(uav: &str) -> String {
    format!("{ROOT}/uav/{uav}/telemetry")
}

/// Every drone's standing Context stream.
pub const ALL_CONTEXT: &str = "avery/v1/uav/*/context";
/// Every drone's telemetry.
pub const ALL_TELEMETRY: &str = "avery/v1/uav/*/telemetry";
/// Intents for the whole fleet.
pub const INTENT_FLEET: &str = "avery/v1/intent/fleet";
/// Every intent, whatever it addresses (for the dashboard's log).
pub const ALL_INTENTS: &str = "avery/v1/intent/**";
/// Every answer.
pub const ALL_ANSWERS: &str = "avery/v1/answer/**";
/// Liveliness of every drone.
pub const ALL_ALIVE_UAVS: &str = "avery/v1/alive/uav/*";
/// Liveliness of every worker.
pub const ALL_ALIVE_WORKERS: &str = "avery/v1/alive/worker/*";
/// Liveliness of every dashboard.
pub const ALL_ALIVE_DASHBOARDS: &str = "avery/v1/alive/dashboard/*";

/// `avery/v1/alive/dashboard/{dashboard}`: a dashboard is up and answers queries on the intent
/// keys with the intents standing there, so a drone that joins late (or restarts) gets them.
pub fn alive_dashboard(dashboard: &str) -> String {
    format!("{ROOT}/alive/dashboard/{dashboard}")
}

/// `avery/v1/intent/group/{group}`.
pub fn intent_group(group: &str) -> String {
    format!("{ROOT}/intent/group/{group}")
}

/// `avery/v1/intent/uav/{uav}`.
pub fn intent_uav(uav: &str) -> String {
    format!("{ROOT}/intent/uav/{uav}")
}

/// `avery/v1/answer/{uav}/{intent}/{worker}`: the worker's chunk is last, so access control can
/// let each worker put only on its own (and a reader knows who answered from the key alone).
pub fn answer(uav: &str, intent: &str, worker: &str) -> String {
    format!("{ROOT}/answer/{uav}/{intent}/{worker}")
}

/// The worker an answer key names (its last chunk), if the key is an answer key.
pub fn answer_worker(key: &str) -> Option<String> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/answer/")?;
    let mut chunks = rest.split('/');
    let (_uav, _intent, worker) = (chunks.next()?, chunks.next()?, chunks.next()?);
    if chunks.next().is_some() {
        return None;
    }
    check_id("worker", worker).ok()?;
    Some(worker.to_string())
}

/// `avery/v1/alive/uav/{uav}`.
pub fn alive_uav(uav: &str) -> String {
    format!("{ROOT}/alive/uav/{uav}")
}

/// `avery/v1/alive/worker/{worker}`.
pub fn alive_worker(worker: &str) -> String {
    format!("{ROOT}/alive/worker/{worker}")
}

/// The last chunk of a key (the id in `alive/...` and `uav/{id}/...` keys), if it is a valid id.
pub fn id_after(key: &str, prefix: &str) -> Option<String> {
    let rest = key.strip_prefix(prefix)?.strip_prefix('/')?;
    let id = rest.split('/').next()?;
    check_id("id", id).ok()?;
    Some(id.to_string())
}

/// The drone a drone's key names (`avery/v1/uav/{uav}/...`).
pub fn uav_of(key: &str) -> Option<String> {
    id_after(key, &format!("{ROOT}/uav"))
}

/// The worker a status key names (`avery/v1/worker/{worker}/status`).
pub fn worker_of(key: &str) -> Option<String> {
    id_after(key, &format!("{ROOT}/worker"))
}

/// The drone a drone's liveliness token names (`avery/v1/alive/uav/{uav}`).
pub fn alive_uav_id(key: &str) -> Option<String> {
    id_after(key, &format!("{ROOT}/alive/uav"))
}

/// The worker a worker's liveliness token names (`avery/v1/alive/worker/{worker}`).
pub fn alive_worker_id(key: &str) -> Option<String> {
    id_after(key, &format!("{ROOT}/alive/worker"))
}

/// The dashboard a dashboard's liveliness token names (`avery/v1/alive/dashboard/{id}`).
pub fn alive_dashboard_id(key: &str) -> Option<String> {
    id_after(key, &format!("{ROOT}/alive/dashboard"))
}

/// Who an intent is for.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Target {
    /// Every drone.
    Fleet,
    /// The drones of one group.
    Group(String),
    /// One drone.
    Uav(String),
}

impl Target {
    /// Parses `"fleet"`, `"group:<name>"` or `"uav:<id>"`.
    pub fn parse(s: &str) -> Result<Self, Error> {
        let t = match s.split_once(':') {
            None if s == "fleet" => Target::Fleet,
            Some(("group", g)) => Target::Group(g.to_string()),
            Some(("uav", u)) => Target::Uav(u.to_string()),
            _ => return Err(Error::BadTarget(s.chars().take(80).collect())),
        };
        t.check()?;
        Ok(t)
    }

    /// Checks the ids inside.
    pub fn check(&self) -> Result<(), Error> {
        match self {
            Target::Fleet => Ok(()),
            Target::Group(g) => check_id("group", g),
            Target::Uav(u) => check_id("uav", u),
        }
    }

    /// The key an intent for this target is published on.
    pub fn key(&self) -> String {
        match self {
            Target::Fleet => INTENT_FLEET.to_string(),
            Target::Group(g) => intent_group(g),
            Target::Uav(u) => intent_uav(u),
        }
    }
}

impl std::fmt::Display for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Target::Fleet => f.write_str("fleet"),
            Target::Group(g) => write!(f, "group:{g}"),
            Target::Uav(u) => write!(f, "uav:{u}"),
        }
    }
}

/// The intent keys a drone subscribes to.
pub fn intent_subscriptions(uav: &str, group: &str) -> [String; 3] {
    [
        INTENT_FLEET.to_string(),
        intent_group(group),
        intent_uav(uav),
    ]
}

/// Everything a drone publishes: `avery/v1/uav/{uav}/**`.
pub fn uav_all(uav: &str) -> String {
    format!("{ROOT}/uav/{uav}/**")
}

/// `avery/v1/answer/*/*/{worker}`: every answer one worker may give.
pub fn answers_by(worker: &str) -> String {
    format!("{ROOT}/answer/*/*/{worker}")
}

/// An id chunk that matches every id `{prefix}-...` (Zenoh's sub-chunk wildcard), for an
/// identity that speaks for a family of ids (the demo's simulated drones).
pub fn ids_with_prefix(prefix: &str) -> String {
    format!("{prefix}-$*")
}

/// The whole key space (`avery/v1/**`).
pub const ALL: &str = "avery/v1/**";
/// Every liveliness token (drones' and workers').
pub const ALL_ALIVE: &str = "avery/v1/alive/**";
