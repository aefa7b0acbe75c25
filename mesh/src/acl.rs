//! Zenoh access control from one description of the fleet. Every router of a deployment gets
//! the same rules, made here, so they cannot drift apart; subjects are matched by the common
//! name of their TLS certificate (mutual TLS), and everything not allowed is denied.
//!
//! Least privilege per role (the ingress side is what a member may send, the egress side what
//! its router may deliver to it):
//! - a drone puts only under `avery/v1/uav/<id>/**` and declares only `avery/v1/alive/uav/<id>`;
//!   it subscribes only to its three intent keys and its own answers (and busy replies), queries
//!   only its intent keys (a dashboard replies with the intents standing there), and watches the
//!   workers' and dashboards' liveliness;
//! - a worker subscribes only to work addressed to it, puts only answers on its own chunk
//!   (`avery/v1/answer/*/*/<id>`) and its status, and declares only `avery/v1/alive/worker/<id>`;
//! - a dashboard alone puts intents and answers queries for them, declares a token under
//!   `avery/v1/alive/dashboard/*`, and reads telemetry, answers, worker status, previews and
//!   liveliness;
//! - routers are infrastructure: they relay the whole `avery/v1/**` space for their members,
//!   whose own router already enforced the rules above.
//!
//! Every member may be told which subscribers exist (egress `declare_subscriber` on
//! `avery/v1/**`): Zenoh clients filter their puts by matching subscribers, and a declaration
//! carries no data.

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use avery_protocol::keys;

/// A drone of the fleet.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UavEntry {
    /// Its id (certificate common name).
    pub id: String,
    /// Its group (it may hear that group's intents).
    pub group: String,
}

/// An identity that speaks for many telemetry-only simulated drones (`<prefix>-...`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulatorEntry {
    /// Its id (certificate common name).
    pub id: String,
    /// The simulated drones' ids start with `<prefix>-`.
    pub prefix: String,
    /// Their group.
    pub group: String,
}

/// A router of the deployment (the file `router-config/<file>` is generated for it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterEntry {
    /// Its id (certificate common name).
    pub id: String,
    /// The generated configuration's file name (in `router-config/`).
    pub file: String,
    /// What it does, for the file's header.
    pub about: String,
    /// Where it listens (`tls/ADDRESS:PORT`).
    pub listen: Vec<String>,
    /// Upstream routers it connects to.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Gossip scouting between routers (multicast scouting is always off).
    #[serde(default)]
    pub gossip: bool,
}

impl RouterEntry {
    /// A router known by its id alone (one whose file is not shipped: the demo's, the tests').
    pub fn named(id: &str) -> Self {
        Self {
            id: id.into(),
            file: String::new(),
            about: String::new(),
            listen: Vec::new(),
            connect: Vec::new(),
            gossip: false,
        }
    }
}

/// Every identity of a deployment, by role: the one description the routers' access control
/// is generated from (`router-config/fleet.json`).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fleet {
    /// Drones.
    #[serde(default)]
    pub uavs: Vec<UavEntry>,
    /// Tail workers.
    #[serde(default)]
    pub workers: Vec<String>,
    /// Dashboards (the only members that may put intents).
    #[serde(default)]
    pub dashboards: Vec<String>,
    /// Simulators of telemetry-only drones.
    #[serde(default)]
    pub simulators: Vec<SimulatorEntry>,
    /// Routers.
    #[serde(default)]
    pub routers: Vec<RouterEntry>,
    /// Where the generated router files expect the PKI folder (`avery pki init --dir`).
    #[serde(default = "default_pki_dir")]
    pub pki_dir: String,
}

fn default_pki_dir() -> String {
    "/etc/avery/pki".into()
}

/// Why a fleet description is unusable.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    /// Not valid JSON of the expected shape.
    #[error("{path}: {message}")]
    Parse {
        /// File.
        path: String,
        /// What serde said.
        message: String,
    },
    /// An id is not one key chunk.
    #[error("fleet: {0}")]
    BadId(String),
    /// The same id twice (access control would merge two members' rights).
    #[error("fleet: the id {0:?} appears twice; every identity needs its own")]
    Duplicate(String),
}

impl Fleet {
    /// Reads a fleet description (JSON).
    pub fn load(path: &std::path::Path) -> Result<Self, FleetError> {
        let text = std::fs::read_to_string(path).map_err(|e| FleetError::Parse {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        let fleet: Fleet = serde_json::from_str(&text).map_err(|e| FleetError::Parse {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        fleet.check()?;
        Ok(fleet)
    }

    /// Every id (certificate common name) with its role.
    pub fn identities(&self) -> Vec<(avery_pki::Role, String)> {
        use avery_pki::Role;
        let mut out: Vec<(Role, String)> = self
            .uavs
            .iter()
            .map(|u| (Role::Uav, u.id.clone()))
            .collect();
        out.extend(self.simulators.iter().map(|s| (Role::Uav, s.id.clone())));
        out.extend(self.workers.iter().map(|w| (Role::Worker, w.clone())));
        out.extend(self.dashboards.iter().map(|d| (Role::Dashboard, d.clone())));
        out.extend(self.routers.iter().map(|r| (Role::Router, r.id.clone())));
        out
    }

    /// Checks ids (one key chunk each, no id twice).
    pub fn check(&self) -> Result<(), FleetError> {
        let mut seen = std::collections::BTreeSet::new();
        let bad = |e: avery_protocol::Error| FleetError::BadId(e.to_string());
        for (_, id) in self.identities() {
            keys::check_id("identity", &id).map_err(bad)?;
            if !seen.insert(id.clone()) {
                return Err(FleetError::Duplicate(id));
            }
        }
        for u in &self.uavs {
            keys::check_id("group", &u.group).map_err(bad)?;
        }
        for s in &self.simulators {
            keys::check_id("prefix", &s.prefix).map_err(bad)?;
            keys::check_id("group", &s.group).map_err(bad)?;
        }
        Ok(())
    }

    /// The `access_control` section every router of this fleet runs.
    pub fn access_control(&self) -> Value {
        let mut acl = Acl::default();
        for u in &self.uavs {
            acl.uav(&u.id, &u.group);
        }
        for s in &self.simulators {
            // A simulator only sends telemetry and liveliness for its family of ids.
            let ids = keys::ids_with_prefix(&s.prefix);
            acl.member(
                &s.id,
                "sim",
                &[
                    (IN, &["put"], vec![keys::telemetry(&ids)]),
                    (IN, &["liveliness_token"], vec![keys::alive_uav(&ids)]),
                ],
            );
        }
        for w in &self.workers {
            let work = keys::work_for(w).to_vec();
            acl.member(
                w,
                "worker",
                &[
                    (IN, &["declare_subscriber"], work.clone()),
                    (OUT, &["put"], work),
                    (
                        IN,
                        &["put"],
                        vec![keys::answers_by(w), keys::worker_status(w)],
                    ),
                    (IN, &["liveliness_token"], vec![keys::alive_worker(w)]),
                ],
            );
        }
        let reads: Vec<String> = [
            keys::ALL_TELEMETRY,
            keys::ALL_ANSWERS,
            keys::ALL_WORKER_STATUS,
            keys::ALL_CONTEXT,
            keys::ALL_INTENTS,
        ]
        .map(String::from)
        .to_vec();
        acl.role(
            &self.dashboards,
            "dashboard",
            &[
                (IN, &["put"], vec![keys::ALL_INTENTS.into()]),
                // It answers drones' queries for the standing intents, and says it is up.
                (
                    IN,
                    &["declare_queryable", "reply"],
                    vec![keys::ALL_INTENTS.into()],
                ),
                (OUT, &["query"], vec![keys::ALL_INTENTS.into()]),
                (
                    IN,
                    &["liveliness_token"],
                    vec![keys::ALL_ALIVE_DASHBOARDS.into()],
                ),
                (IN, &["declare_subscriber"], reads.clone()),
                (OUT, &["put"], reads),
                (
                    IN,
                    &["declare_liveliness_subscriber", "liveliness_query"],
                    vec![keys::ALL_ALIVE.into()],
                ),
                (OUT, &["liveliness_token"], vec![keys::ALL_ALIVE.into()]),
            ],
        );
        let routers: Vec<String> = self.routers.iter().map(|r| r.id.clone()).collect();
        acl.role(
            &routers,
            "router",
            &[(
                BOTH,
                &[
                    "put",
                    "delete",
                    "declare_subscriber",
                    "query",
                    "declare_queryable",
                    "reply",
                    "liveliness_token",
                    "declare_liveliness_subscriber",
                    "liveliness_query",
                ],
                vec![keys::ALL.into()],
            )],
        );
        json!({
            "enabled": true,
            "default_permission": "deny",
            "rules": acl.rules,
            "subjects": acl.subjects,
            "policies": acl.policies,
        })
    }

    /// The configuration of one of the fleet's routers, as `router-config/` ships it: mutual
    /// TLS with the identity `<id>` of the PKI folder `pki_dir`, the fleet's access control.
    pub fn router_file(&self, router: &RouterEntry) -> String {
        let pki = &self.pki_dir;
        let config = json!({
            "mode": "router",
            "listen": {"endpoints": router.listen},
            "connect": {"endpoints": router.connect, "timeout_ms": -1, "exit_on_failure": false},
            "scouting": {"multicast": {"enabled": false}, "gossip": {"enabled": router.gossip}},
            "transport": {"link": {"tls": {
                "root_ca_certificate": format!("{pki}/ca.pem"),
                "listen_certificate": format!("{pki}/{}.pem", router.id),
                "listen_private_key": format!("{pki}/{}.key", router.id),
                "connect_certificate": format!("{pki}/{}.pem", router.id),
                "connect_private_key": format!("{pki}/{}.key", router.id),
                "enable_mtls": true,
                "verify_name_on_connect": true,
            }}},
            "access_control": self.access_control(),
        });
        let mut out = String::new();
        for line in router.about.lines() {
            out.push_str(&format!("// {line}\n"));
        }
        out.push_str(&format!(
            "// Mutual TLS with the identity {id:?} of {pki} (`avery pki init`), access control for the fleet\n\
             // of router-config/fleet.json, default deny. GENERATED by `avery router-config generate`: edit\n\
             // fleet.json and regenerate (a test fails if this file and fleet.json disagree).\n\
             // Run: zenohd -c router-config/{file}   (or: avery router --config router-config/{file} --pki {pki} --id {id})\n",
            id = router.id,
            file = router.file,
        ));
        out.push_str(&serde_json::to_string_pretty(&config).expect("json values serialize"));
        out.push('\n');
        out
    }
}

type Flow = &'static [&'static str];
const IN: Flow = &["ingress"];
const OUT: Flow = &["egress"];
const BOTH: Flow = &["ingress", "egress"];

#[derive(Default)]
struct Acl {
    rules: Vec<Value>,
    subjects: Vec<Value>,
    policies: Vec<Value>,
}

impl Acl {
    /// One subject (`names`, a role's common names) and its rules.
    fn role(&mut self, names: &[String], tag: &str, grants: &[(Flow, &[&str], Vec<String>)]) {
        if names.is_empty() {
            return;
        }
        let subject = format!("{tag}:{}", names.join(","));
        self.subjects
            .push(json!({"id": subject, "cert_common_names": names}));
        let mut rule_ids = Vec::new();
        for (i, (flows, messages, key_exprs)) in grants.iter().enumerate() {
            let id = format!("{subject}#{i}");
            self.rules.push(json!({"id": id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": key_exprs}));
            rule_ids.push(id);
        }
        // Every member may learn which subscribers exist (clients filter their puts by them).
        let id = format!("{subject}#subscribers");
        self.rules.push(json!({"id": id, "permission": "allow", "flows": OUT, "messages": ["declare_subscriber"], "key_exprs": [keys::ALL]}));
        rule_ids.push(id);
        self.policies
            .push(json!({"rules": rule_ids, "subjects": [subject]}));
    }

    fn member(&mut self, id: &str, tag: &str, grants: &[(Flow, &[&str], Vec<String>)]) {
        self.role(&[id.to_string()], tag, grants)
    }

    fn uav(&mut self, id: &str, group: &str) {
        let intents: Vec<String> = keys::intent_subscriptions(id, group).to_vec();
        let hears: Vec<String> = intents
            .iter()
            .cloned()
            .chain([keys::answers_of(id)])
            .collect();
        self.member(
            id,
            "uav",
            &[
                (IN, &["put"], vec![keys::uav_all(id)]),
                (IN, &["liveliness_token"], vec![keys::alive_uav(id)]),
                (IN, &["declare_subscriber"], hears.clone()),
                (OUT, &["put"], hears),
                // A drone that joins late asks a dashboard for the intents standing on its keys.
                (IN, &["query"], intents.clone()),
                (OUT, &["reply"], intents),
                (
                    IN,
                    &["declare_liveliness_subscriber", "liveliness_query"],
                    vec![
                        keys::ALL_ALIVE_WORKERS.into(),
                        keys::ALL_ALIVE_DASHBOARDS.into(),
                    ],
                ),
                (
                    OUT,
                    &["liveliness_token"],
                    vec![
                        keys::ALL_ALIVE_WORKERS.into(),
                        keys::ALL_ALIVE_DASHBOARDS.into(),
                    ],
                ),
            ],
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fleet() -> Fleet {
        Fleet {
            uavs: vec![UavEntry {
                id: "uav-1".into(),
                group: "north".into(),
            }],
            workers: vec!["worker-1".into()],
            dashboards: vec!["dashboard".into()],
            ..Fleet::default()
        }
    }

    #[test]
    fn the_rules_load_as_zenoh_access_control_and_default_to_deny() {
        let mut c = zenoh::Config::default();
        c.insert_json5("access_control", &fleet().access_control().to_string())
            .unwrap();
        let acl = fleet().access_control();
        assert_eq!(acl["default_permission"], "deny");
        assert_eq!(acl["subjects"].as_array().unwrap().len(), 3);
    }

    #[test]
    fn a_duplicate_or_bad_id_is_refused() {
        let mut f = fleet();
        f.workers.push("uav-1".into());
        assert!(matches!(f.check(), Err(FleetError::Duplicate(_))));
        let mut f = fleet();
        f.dashboards.push("a/b".into());
        assert!(matches!(f.check(), Err(FleetError::BadId(_))));
    }
}
