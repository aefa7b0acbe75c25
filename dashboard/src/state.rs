//! What the dashboard knows of the mesh, built only from what the mesh publishes: liveliness
//! tokens (who is online), telemetry, worker status and answers (and, at start, what the
//! store kept of them). Bounded everywhere.

use std::collections::{BTreeMap, HashSet, VecDeque};

use crate::auth::Role;
use crate::store::{Retention, Snapshot};
use avery_protocol::{Answer, AnswerBody, Busy, GeoPoint, Intent, Level, Telemetry, WorkerStatus};
use serde::Serialize;
use serde_json::{json, Value};

/// Answers kept for `/api/answers`.
pub const MAX_ANSWERS: usize = 2000;
/// Intents kept for `/api/intents`.
pub const MAX_INTENTS: usize = 500;
/// Audit entries kept for `/api/audit`.
pub const MAX_AUDIT: usize = 10_000;
/// Telemetry samples kept per drone (the timeline).
pub const HISTORY: usize = 600;
/// Positions kept per drone for the map's trail (a minute at the usual 1 Hz).
pub const TRAIL: usize = 60;

/// One drone as the API shows it.
#[derive(Debug, Clone, Serialize)]
pub struct UavView {
    /// Drone id.
    pub id: String,
    /// Its group (from telemetry; empty until the first sample).
    pub group: String,
    /// Whether its liveliness token is up.
    pub online: bool,
    /// `"context"` or `"insight"`.
    pub stream: &'static str,
    /// Active Insight tier.
    pub tier: Option<String>,
    /// The drone's bandwidth estimate, Mbps.
    pub bandwidth_mbps: f32,
    /// The link model's rate, Mbps.
    pub link_mbps: Option<f32>,
    /// Achieved packets per second.
    pub pps: f32,
    /// Median edge compute time, ms.
    pub edge_ms: f32,
    /// Packets waiting for the link.
    pub queue_depth: u32,
    /// An Insight intent is active but no tier is feasible.
    pub no_feasible_tier: bool,
    /// Bandwidth the smallest admissible tier would need.
    pub needed_mbps: Option<f32>,
    /// Active Insight intent.
    pub intent_id: Option<String>,
    /// Packets sent and not answered.
    pub unanswered: u32,
    /// Messages the drone refused since it started (malformed, or answers from a worker it
    /// never sent the packet to).
    pub refused: u64,
    /// Busy replies the drone got from workers since it started.
    pub busy_replies: u64,
    /// Last telemetry, ms since the epoch.
    pub last_telemetry_ms: Option<u64>,
    /// Where it is (its last telemetry's position, if it had one).
    pub position: Option<GeoPoint>,
    /// Heading, degrees from true north.
    pub heading_deg: Option<f32>,
    /// Battery left, percent.
    pub battery_percent: Option<f32>,
    /// Battery voltage, volts.
    pub battery_v: Option<f32>,
    /// Its last [`TRAIL`] positions, oldest first, as `[lat, lon]`.
    pub trail: VecDeque<[f64; 2]>,
    /// The newest answer to this drone.
    pub last_answer: Option<Value>,
    #[serde(skip)]
    history: VecDeque<Telemetry>,
}

impl UavView {
    fn new(id: &str) -> Self {
        Self {
            id: id.to_string(),
            group: String::new(),
            online: false,
            stream: "context",
            tier: None,
            bandwidth_mbps: 0.0,
            link_mbps: None,
            pps: 0.0,
            edge_ms: 0.0,
            queue_depth: 0,
            no_feasible_tier: false,
            needed_mbps: None,
            intent_id: None,
            unanswered: 0,
            refused: 0,
            busy_replies: 0,
            last_telemetry_ms: None,
            position: None,
            heading_deg: None,
            battery_percent: None,
            battery_v: None,
            trail: VecDeque::new(),
            last_answer: None,
            history: VecDeque::new(),
        }
    }

    /// The timeline: `{t_ms, bandwidth_mbps, link_mbps, tier, pps, stream, position,
    /// battery_percent}` per telemetry sample.
    pub fn history(&self) -> Vec<Value> {
        self.history
            .iter()
            .map(|t| json!({"t_ms": t.at_ms, "bandwidth_mbps": t.bandwidth_mbps, "link_mbps": t.link_mbps, "tier": t.tier, "pps": t.pps, "stream": level(t.stream), "position": t.position, "battery_percent": t.battery_percent}))
            .collect()
    }
}

/// One worker as the API shows it.
#[derive(Debug, Clone, Serialize)]
pub struct WorkerView {
    /// Worker id.
    pub id: String,
    /// Whether its liveliness token is up.
    pub online: bool,
    /// Packets answered.
    pub processed: u64,
    /// Packets refused.
    pub malformed: u64,
    /// Packets waiting.
    pub queue_depth: u32,
    /// Fraction of the last second spent computing.
    pub busy: f32,
    /// Median server time, ms.
    pub server_ms: f32,
    /// Packets it refused for want of room (its status).
    pub busy_refusals: u64,
    /// Packets it dropped past their deadline (its status).
    pub expired: u64,
    /// Busy replies seen from it on the answer keys since this dashboard started.
    pub busy_replies: u64,
    /// Last status, ms since the epoch.
    pub last_status_ms: Option<u64>,
}

impl WorkerView {
    fn new(id: &str) -> Self {
        Self {
            id: id.to_string(),
            online: false,
            processed: 0,
            malformed: 0,
            queue_depth: 0,
            busy: 0.0,
            server_ms: 0.0,
            busy_refusals: 0,
            expired: 0,
            busy_replies: 0,
            last_status_ms: None,
        }
    }
}

/// An answer as stored.
#[derive(Debug, Clone)]
pub struct StoredAnswer {
    /// The answer.
    pub answer: Answer,
    /// When the dashboard received it.
    pub received_at_ms: u64,
}

impl StoredAnswer {
    /// The API's JSON of this answer.
    pub fn to_json(&self) -> Value {
        let a = &self.answer;
        let (kind, text) = match &a.body {
            AnswerBody::Text(t) => ("text", t.clone()),
            AnswerBody::Mask { text, .. } => ("mask", text.clone()),
        };
        let mask_url = (kind == "mask").then(|| format!("/api/answers/{}/mask.png", a.id));
        let (mask_width, mask_height, mask_pixels) = match &a.body {
            AnswerBody::Mask { mask, .. } => {
                let on = mask
                    .decode()
                    .map(|m| m.iter().filter(|&&v| v != 0).count())
                    .unwrap_or(0);
                (Some(mask.width), Some(mask.height), Some(on))
            }
            AnswerBody::Text(_) => (None, None, None),
        };
        json!({
            "id": a.id, "uav": a.uav, "intent_id": a.intent_id, "kind": kind, "text": text, "mask_url": mask_url,
            "preview_url": a.preview_jpeg.as_ref().map(|_| format!("/api/answers/{}/preview.jpg", a.id)),
            "overlay_url": (kind == "mask").then(|| format!("/api/answers/{}/overlay.png", a.id)),
            "created_at": a.answered_at_ms, "captured_at": a.captured_at_ms, "received_at": self.received_at_ms,
            "latency_ms": a.answered_at_ms.saturating_sub(a.captured_at_ms),
            "frame_id": a.frame_id, "worker": a.worker, "tier": a.tier, "server_ms": a.server_ms,
            "mask_width": mask_width, "mask_height": mask_height, "mask_pixels": mask_pixels,
            "position": a.position,
        })
    }
}

/// An intent the operator sent through this dashboard.
#[derive(Debug, Clone, Serialize)]
pub struct SentIntent {
    /// Id.
    pub id: String,
    /// Target as text.
    pub target: String,
    /// Prompt.
    pub prompt: String,
    /// `"context"` or `"insight"`.
    pub level: &'static str,
    /// When, ms since the epoch.
    pub issued_at: u64,
    /// The logged-in user who sent it.
    pub operator: String,
    /// The intent it replaced on the same key, if any.
    pub replaces: Option<String>,
}

impl SentIntent {
    /// What the API shows of `intent`, which replaced `replaces`.
    pub fn of(intent: &Intent, replaces: Option<String>) -> Self {
        Self {
            id: intent.id.clone(),
            target: intent.target.to_string(),
            prompt: intent.prompt.clone(),
            level: level(intent.level),
            issued_at: intent.issued_at_ms,
            operator: intent.operator.clone(),
            replaces,
        }
    }
}

/// Whether `intent` still stands at `now_ms`: no duration stands until replaced.
pub fn intent_live(intent: &Intent, now_ms: u64) -> bool {
    match intent.duration_s {
        None => true,
        Some(d) => {
            intent
                .issued_at_ms
                .saturating_add((f64::from(d) * 1000.0) as u64)
                > now_ms
        }
    }
}

/// The (uav, packet id) of every answer kept, with the store's retention, so a second answer
/// to a packet is dropped even across a restart.
#[derive(Debug)]
pub(crate) struct AnswerKeys {
    set: HashSet<(String, u64)>,
    order: VecDeque<(String, u64, u64)>,
    retention: Retention,
}

impl Default for AnswerKeys {
    fn default() -> Self {
        Self::new(Retention::default())
    }
}

impl AnswerKeys {
    pub(crate) fn new(retention: Retention) -> Self {
        Self {
            set: HashSet::new(),
            order: VecDeque::new(),
            retention,
        }
    }

    fn contains(&self, uav: &str, packet_id: u64) -> bool {
        self.set.contains(&(uav.to_string(), packet_id))
    }

    fn insert(&mut self, uav: &str, packet_id: u64, at_ms: u64, now_ms: u64) {
        if !self.set.insert((uav.to_string(), packet_id)) {
            return;
        }
        self.order.push_back((uav.to_string(), packet_id, at_ms));
        let cutoff = now_ms
            .saturating_sub(u64::try_from(self.retention.keep.as_millis()).unwrap_or(u64::MAX));
        while let Some((u, p, at)) = self.order.front() {
            if *at >= cutoff && self.order.len() as u64 <= self.retention.max_answers {
                break;
            }
            self.set.remove(&(u.clone(), *p));
            self.order.pop_front();
        }
    }

    /// How many packets are known to be answered.
    pub(crate) fn len(&self) -> usize {
        self.order.len()
    }
}

/// One intent an operator (or a viewer) tried to send, and what became of it.
#[derive(Debug, Clone, Serialize)]
pub struct AuditEntry {
    /// When, ms since the epoch.
    pub at_ms: u64,
    /// Who (the logged-in user).
    pub user: String,
    /// Their role.
    pub role: Role,
    /// Target as text (`fleet`, `group:g`, `uav:id`).
    pub target: String,
    /// The prompt (clipped to the protocol's text limit).
    pub prompt: String,
    /// `"context"` or `"insight"` (the level sent, or detected for a refused one).
    pub level: Option<&'static str>,
    /// The intent's id (accepted ones).
    pub intent_id: Option<String>,
    /// The key it was published on (accepted ones).
    pub key: Option<String>,
    /// `accepted`, `forbidden` (a viewer), `rate_limited`, or `failed` (the mesh refused it).
    pub outcome: &'static str,
    /// The standing intent on the same key that this one replaced.
    pub replaces: Option<String>,
    /// Why it failed, for `failed`.
    pub detail: Option<String>,
}

/// The dashboard's whole view.
#[derive(Debug, Default)]
pub struct FleetState {
    /// Drones by id.
    pub uavs: BTreeMap<String, UavView>,
    /// Workers by id.
    pub workers: BTreeMap<String, WorkerView>,
    /// Answers, oldest first.
    pub answers: VecDeque<StoredAnswer>,
    /// Intents sent, oldest first (bounded).
    pub intents: VecDeque<SentIntent>,
    /// Duplicate answers dropped (a second answer to one packet: re-sent after its deadline or
    /// after its worker left, or a worker that resumed).
    pub duplicate_answers: u64,
    /// Busy replies seen (every worker).
    pub busy_replies: u64,
    /// Every intent decision, oldest first (bounded by [`MAX_AUDIT`]).
    pub audit: VecDeque<AuditEntry>,
    /// The last accepted intent of each intent key, any level (what a new one `replaces`).
    pub standing: BTreeMap<String, String>,
    /// The last accepted Insight intent of each intent key: what the dashboard's queryable
    /// serves to a drone that joins late (while it has not expired).
    pub standing_insight: BTreeMap<String, Intent>,
    answer_keys: AnswerKeys,
}

/// A change worth telling the page about (SSE).
#[derive(Debug, Clone, Serialize)]
pub struct Event {
    /// `telemetry`, `answer`, `tier_switch`, `no_feasible_tier`, `uav_online`, `uav_offline`,
    /// `worker_joined`, `worker_left`, `worker_status`, `intent`.
    pub kind: &'static str,
    /// The payload.
    pub data: Value,
}

pub(crate) fn level(l: Level) -> &'static str {
    match l {
        Level::Context => "context",
        Level::Insight => "insight",
    }
}

impl FleetState {
    /// A drone's token appeared or went away.
    pub fn uav_alive(&mut self, id: &str, online: bool) -> Event {
        self.uavs
            .entry(id.to_string())
            .or_insert_with(|| UavView::new(id))
            .online = online;
        Event {
            kind: if online { "uav_online" } else { "uav_offline" },
            data: json!({"uav": id}),
        }
    }

    /// A worker's token appeared or went away.
    pub fn worker_alive(&mut self, id: &str, online: bool) -> Event {
        self.workers
            .entry(id.to_string())
            .or_insert_with(|| WorkerView::new(id))
            .online = online;
        Event {
            kind: if online {
                "worker_joined"
            } else {
                "worker_left"
            },
            data: json!({"worker": id}),
        }
    }

    /// A telemetry sample; also reports tier switches and feasibility changes.
    pub fn telemetry(&mut self, t: Telemetry) -> Vec<Event> {
        let u = self
            .uavs
            .entry(t.uav.clone())
            .or_insert_with(|| UavView::new(&t.uav));
        let mut events = Vec::new();
        if u.last_telemetry_ms.is_some() && u.tier != t.tier && t.tier.is_some() {
            events.push(Event { kind: "tier_switch", data: json!({"uav": t.uav, "from": u.tier, "to": t.tier, "bandwidth_mbps": t.bandwidth_mbps}) });
        }
        if t.no_feasible_tier && !u.no_feasible_tier {
            events.push(Event {
                kind: "no_feasible_tier",
                data: json!({"uav": t.uav, "intent_id": t.intent_id, "bandwidth_mbps": t.bandwidth_mbps, "needed_mbps": t.needed_mbps}),
            });
        }
        u.group = t.group.clone();
        u.stream = level(t.stream);
        u.tier = t.tier.clone();
        u.bandwidth_mbps = t.bandwidth_mbps;
        u.link_mbps = t.link_mbps;
        u.pps = t.pps;
        u.edge_ms = t.edge_ms;
        u.queue_depth = t.queue_depth;
        u.no_feasible_tier = t.no_feasible_tier;
        u.needed_mbps = t.needed_mbps;
        u.intent_id = t.intent_id.clone();
        u.unanswered = t.unanswered;
        u.refused = t.refused;
        u.busy_replies = t.busy_replies;
        u.last_telemetry_ms = Some(t.at_ms);
        u.position = t.position;
        u.heading_deg = t.heading_deg;
        u.battery_percent = t.battery_percent;
        u.battery_v = t.battery_v;
        if let Some(p) = t.position {
            let point = [p.lat_deg, p.lon_deg];
            if u.trail.back() != Some(&point) {
                if u.trail.len() == TRAIL {
                    u.trail.pop_front();
                }
                u.trail.push_back(point);
            }
        }
        let data = json!({
            "uav": t.uav, "group": t.group, "stream": level(t.stream), "tier": t.tier, "bandwidth_mbps": t.bandwidth_mbps,
            "link_mbps": t.link_mbps, "pps": t.pps, "edge_ms": t.edge_ms, "queue_depth": t.queue_depth,
            "no_feasible_tier": t.no_feasible_tier, "t_ms": t.at_ms, "position": t.position,
            "heading_deg": t.heading_deg, "battery_percent": t.battery_percent, "battery_v": t.battery_v,
        });
        if u.history.len() == HISTORY {
            u.history.pop_front();
        }
        u.history.push_back(t);
        events.push(Event {
            kind: "telemetry",
            data,
        });
        events
    }

    /// A worker's status.
    pub fn worker_status(&mut self, s: WorkerStatus) -> Event {
        let w = self
            .workers
            .entry(s.worker.clone())
            .or_insert_with(|| WorkerView::new(&s.worker));
        w.processed = s.processed;
        w.malformed = s.malformed;
        w.queue_depth = s.queue_depth;
        w.busy = s.busy;
        w.server_ms = s.server_ms;
        w.busy_refusals = s.busy_refusals;
        w.expired = s.expired;
        w.last_status_ms = Some(s.at_ms);
        Event {
            kind: "worker_status",
            data: serde_json::to_value(&*w).unwrap_or(Value::Null),
        }
    }

    /// A worker's busy reply.
    pub fn busy(&mut self, b: &Busy) {
        self.workers
            .entry(b.worker.clone())
            .or_insert_with(|| WorkerView::new(&b.worker))
            .busy_replies += 1;
        self.busy_replies += 1;
    }

    /// An answer; `None` for a second answer to the same packet (`uav`, `packet_id`), from any
    /// worker, kept or stored since.
    pub fn answer(&mut self, a: Answer, now_ms: u64) -> Option<Event> {
        if self.answer_keys.contains(&a.uav, a.packet_id) {
            self.duplicate_answers += 1;
            return None;
        }
        self.answer_keys.insert(&a.uav, a.packet_id, now_ms, now_ms);
        let stored = StoredAnswer {
            answer: a,
            received_at_ms: now_ms,
        };
        let json = stored.to_json();
        let u = self
            .uavs
            .entry(stored.answer.uav.clone())
            .or_insert_with(|| UavView::new(&stored.answer.uav));
        u.last_answer = Some(json.clone());
        if self.answers.len() == MAX_ANSWERS {
            self.answers.pop_front();
        }
        self.answers.push_back(stored);
        Some(Event {
            kind: "answer",
            data: json,
        })
    }

    /// Remembers an intent sent from here.
    pub fn sent(&mut self, i: SentIntent) -> Event {
        let data = serde_json::to_value(&i).unwrap_or(Value::Null);
        if self.intents.len() == MAX_INTENTS {
            self.intents.pop_front();
        }
        self.intents.push_back(i);
        Event {
            kind: "intent",
            data,
        }
    }

    /// Keeps an audit entry (the oldest go first past [`MAX_AUDIT`]).
    pub fn record_audit(&mut self, e: AuditEntry) {
        if self.audit.len() == MAX_AUDIT {
            self.audit.pop_front();
        }
        self.audit.push_back(e);
    }
}

impl FleetState {
    /// The view a dashboard starts from: what its store kept (members offline until their
    /// tokens reappear), bounded as the live view is.
    pub(crate) fn restore(&mut self, snap: Snapshot, retention: Retention, now_ms: u64) {
        self.answer_keys = AnswerKeys::new(retention);
        for (uav, packet_id, at) in &snap.answer_keys {
            self.answer_keys.insert(uav, *packet_id, *at, now_ms);
        }
        for (id, group) in snap.uavs {
            self.uavs
                .entry(id.clone())
                .or_insert_with(|| UavView::new(&id))
                .group = group;
        }
        for id in snap.workers {
            self.workers
                .entry(id.clone())
                .or_insert_with(|| WorkerView::new(&id));
        }
        for stored in snap.answers {
            let u = self
                .uavs
                .entry(stored.answer.uav.clone())
                .or_insert_with(|| UavView::new(&stored.answer.uav));
            u.last_answer = Some(stored.to_json());
            if self.answers.len() == MAX_ANSWERS {
                self.answers.pop_front();
            }
            self.answers.push_back(stored);
        }
        for (intent, replaces) in snap.intents {
            let key = intent.target.key();
            self.standing.insert(key.clone(), intent.id.clone());
            let sent = SentIntent::of(&intent, replaces);
            if intent.level == Level::Insight {
                self.standing_insight.insert(key, intent);
            }
            if self.intents.len() == MAX_INTENTS {
                self.intents.pop_front();
            }
            self.intents.push_back(sent);
        }
        for e in snap.audit {
            self.record_audit(e);
        }
    }

    /// The standing Insight intents at `now_ms` on the intent keys `matches` accepts.
    pub fn standing_for(
        &self,
        now_ms: u64,
        mut matches: impl FnMut(&str) -> bool,
    ) -> Vec<(String, Intent)> {
        self.standing_insight
            .iter()
            .filter(|(k, i)| intent_live(i, now_ms) && matches(k))
            .map(|(k, i)| (k.clone(), i.clone()))
            .collect()
    }

    /// Packets known to be answered (kept in the store's retention).
    pub fn answered_packets(&self) -> usize {
        self.answer_keys.len()
    }
}
