//! The UAV agent: one per drone. A camera loop feeds two streams. The Context stream (CLIP
//! features and a small preview) runs at its own rate; the Insight stream (the encoder's first
//! block, compressed by the tier's bottleneck) runs while an Insight intent is active, at the
//! tier and rate the onboard controller (Algorithm 1 over the LUT) picks from the bandwidth it
//! senses. Every byte leaves through a trace-shaped link model, and the bandwidth is estimated
//! from those transmissions (or read from the trace, the paper's oracle mode).
//!
//! Threads: a control thread (camera, model head, controller, dispatch) and an uplink thread
//! (link model, then Zenoh). Zenoh callbacks only hand events over through a bounded [`Inbox`].
//!
//! Nothing is lost to timing: when a dashboard's liveliness token appears (at start, too) the
//! drone asks it for the intents standing on its three intent keys, so a drone that joins or
//! restarts late resumes what the fleet is doing; every addressed packet has a deadline, and
//! one a worker misses goes to another worker.

mod camera;
mod congestion;
mod dispatch;
pub mod interface;
pub mod sim;

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avery_flight::{Flight, FlightPlan, Pose};
use avery_lut::{Decision, Lut, MissionGoal};
use avery_mesh::{Inbox, LogLimit, Stream};
use avery_mesh::{Mesh, Presence};
use avery_model::AveryModel;
use avery_protocol::{keys, Goal, Intent, Level, Message, Target, Telemetry};
use avery_uplink::{BandwidthMode, Controller, Estimator, Link, Request, Schedule, Trace};

/// Where a drone is (the settings of [`AgentConfig::flight`]).
pub use avery_flight as flight;
pub use camera::{preview_jpeg, Camera, EdgePool, FrameSource};
pub use dispatch::{Answered, Assignment, Dispatcher, Job};

/// Why a message on an intent key was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IntentRefusal {
    /// It did not decode.
    #[error("a malformed intent: {0}")]
    Malformed(#[from] avery_protocol::Error),
    /// It decoded as something else.
    #[error("{0} on an intent key")]
    NotAnIntent(&'static str),
    /// An intent for another drone or group.
    #[error("an intent for {0}, not this drone")]
    NotAddressed(String),
}

/// What a drone makes of the bytes on one of its intent keys: the intent, if it is one for
/// drone `uav` of `group` (the routers deliver only those keys, but a key is not a promise).
pub fn accept_intent(bytes: &[u8], uav: &str, group: &str) -> Result<Intent, IntentRefusal> {
    match avery_protocol::decode(bytes)? {
        Message::Intent(i) if addressed_to(&i.target, uav, group) => Ok(i),
        Message::Intent(i) => Err(IntentRefusal::NotAddressed(i.target.to_string())),
        other => Err(IntentRefusal::NotAnIntent(kind_name(&other))),
    }
}

/// Why an agent could not start.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A frame could not be read.
    #[error("frame source {path}: {message}")]
    Frame {
        /// File or folder.
        path: std::path::PathBuf,
        /// Why.
        message: String,
    },
    /// Mesh failure.
    #[error(transparent)]
    Mesh(#[from] avery_mesh::Error),
    /// A setting out of range, or a LUT for another model.
    #[error("{0}")]
    Config(String),
    /// The model or packet layer failed.
    #[error("{0}")]
    Model(String),
}

/// The trace-driven uplink.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    /// Bandwidth trace (looped).
    pub trace: Trace,
    /// Trace seconds per wall second.
    pub time_scale: f64,
    /// Multiplier on the trace's rates (see [`Lut::paper_bandwidth_scale`]).
    pub bandwidth_scale: f64,
}

/// One drone's settings.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    /// Drone id (a key chunk).
    pub id: String,
    /// Group (a key chunk).
    pub group: String,
    /// Frames.
    pub source: FrameSource,
    /// Uplink model.
    pub link: LinkConfig,
    /// Oracle (the trace) or estimated bandwidth.
    pub bandwidth: BandwidthMode,
    /// Context packets per second when no Insight intent runs.
    pub context_pps: f64,
    /// Upper bound on Insight packets per second (the link usually binds first).
    pub max_insight_pps: f64,
    /// Side of the preview JPEG in pixels; 0 sends none.
    pub preview_px: u32,
    /// Samples in the bandwidth estimator's window.
    pub estimator_window: usize,
    /// Samples older than this (wall seconds) leave the window.
    pub estimator_max_age_s: f64,
    /// Insight packets sent and not yet answered before the camera waits.
    pub max_in_flight: usize,
    /// Which controller picks the Insight tier (Algorithm 1 unless told).
    pub controller: Controller,
    /// When the trace's time 0 is (default: when the agent starts), so that drones started
    /// one after another play one trace in step; before it the trace's first rate holds.
    pub trace_starts_at: Option<Instant>,
    /// Seconds between telemetry messages.
    pub telemetry_interval_s: f64,
    /// A real uplink (`--link kernel`): the interface whose transmit counter says when a packet
    /// has left. Packets then go out at once (the link model only sets their deadlines and the
    /// telemetry's `link_mbps`) and the estimator measures the interface.
    pub uplink_device: Option<String>,
    /// Where the drone is: stamped on telemetry and on every frame sent (none unless told).
    pub flight: FlightPlan,
}

impl AgentConfig {
    /// Defaults for drone `id` of `group` on `trace`.
    pub fn new(id: &str, group: &str, source: FrameSource, link: LinkConfig) -> Self {
        Self {
            id: id.to_string(),
            group: group.to_string(),
            source,
            link,
            bandwidth: BandwidthMode::Estimated,
            context_pps: 1.0,
            max_insight_pps: 10.0,
            preview_px: 64,
            estimator_window: 5,
            estimator_max_age_s: 3.0,
            max_in_flight: 4,
            controller: Controller::Alg1,
            trace_starts_at: None,
            telemetry_interval_s: 1.0,
            uplink_device: None,
            flight: FlightPlan::Unknown,
        }
    }
}

/// Counters an agent keeps (read them while it runs).
#[derive(Debug, Default)]
pub struct AgentStats {
    /// Frames captured.
    pub frames: AtomicU64,
    /// Context packets through the link.
    pub context_sent: AtomicU64,
    /// Insight packets through the link.
    pub insight_sent: AtomicU64,
    /// Intents accepted.
    pub intents: AtomicU64,
    /// Messages on intent keys refused (malformed, or not for this drone).
    pub intents_refused: AtomicU64,
    /// Answers to this drone's packets.
    pub answers: AtomicU64,
    /// Answers to packets already answered.
    pub duplicate_answers: AtomicU64,
    /// Answers refused: not from a worker the packet was sent to, or malformed.
    pub refused_answers: AtomicU64,
    /// Insight tier changes.
    pub tier_switches: AtomicU64,
    /// Standing intents received from a dashboard's replay (late join, restart).
    pub intents_replayed: AtomicU64,
    /// Packets handed to another worker (theirs left, was busy or missed the deadline).
    pub redispatched: AtomicU64,
    /// Deadlines workers missed.
    pub deadlines_missed: AtomicU64,
    /// Busy replies from workers.
    pub busy_replies: AtomicU64,
    /// Events dropped because the control thread fell behind.
    pub events_dropped: AtomicU64,
    /// Bytes through the link (both streams).
    pub bytes_sent: AtomicU64,
    /// Insight packets through the link, by tier.
    pub insight_by_tier: Mutex<BTreeMap<String, u64>>,
    /// Packets sent and not yet answered, plus those waiting for a worker.
    pub unanswered: AtomicU64,
    /// Seconds from a packet leaving the link to its accepted answer.
    pub answer_latency: avery_metrics::SecondsHistogram,
    /// The last [`RECENT_LATENCIES`] of those, seconds (for exact percentiles).
    pub recent_latencies: Mutex<VecDeque<f64>>,
    /// When the last intent was accepted, ms since the epoch (0: none yet).
    pub last_intent_ms: AtomicU64,
    /// Intents for this drone that its session received (live ones, before the control thread
    /// applies them; a repeat counts again).
    pub intents_received: AtomicU64,
    /// When the last of those arrived, ms since the epoch (0: none yet); set before the count.
    pub last_intent_received_ms: AtomicU64,
}

/// Answer latencies an agent keeps for percentiles.
pub const RECENT_LATENCIES: usize = 4096;

/// The drone's Prometheus metrics, `avery_agent_*`, read from `stats` when scraped.
pub fn metrics(stats: &Arc<AgentStats>) -> Arc<avery_metrics::Exposition> {
    let mut m = avery_metrics::Metrics::new("agent");
    let counters: [avery_metrics::AtomicCounter<AgentStats>; 14] = [
        ("frames", "Frames captured.", |s| &s.frames),
        (
            "context_packets",
            "Context packets through the link.",
            |s| &s.context_sent,
        ),
        (
            "insight_packets",
            "Insight packets through the link.",
            |s| &s.insight_sent,
        ),
        ("bytes_sent", "Bytes through the link, both streams.", |s| {
            &s.bytes_sent
        }),
        ("intents", "Intents accepted.", |s| &s.intents),
        ("intents_refused", "Messages on intent keys refused.", |s| {
            &s.intents_refused
        }),
        (
            "intents_replayed",
            "Standing intents received from a dashboard.",
            |s| &s.intents_replayed,
        ),
        ("answers", "Answers accepted (one per packet).", |s| {
            &s.answers
        }),
        (
            "duplicate_answers",
            "Answers to packets answered already.",
            |s| &s.duplicate_answers,
        ),
        (
            "refused_answers",
            "Answers refused: not from a worker the packet was sent to, or malformed.",
            |s| &s.refused_answers,
        ),
        ("tier_switches", "Insight tier changes.", |s| {
            &s.tier_switches
        }),
        ("redispatched", "Packets handed to another worker.", |s| {
            &s.redispatched
        }),
        ("deadlines_missed", "Deadlines workers missed.", |s| {
            &s.deadlines_missed
        }),
        ("busy_replies", "Busy replies from workers.", |s| {
            &s.busy_replies
        }),
    ];
    m.atomic_counters(stats, &counters);
    let s = stats.clone();
    m.counters(
        "insight_packets_by_tier",
        "Insight packets through the link, by tier.",
        "tier",
        move || {
            let by_tier = s.insight_by_tier.lock().expect("stats lock");
            by_tier.iter().map(|(t, n)| (t.clone(), *n)).collect()
        },
    );
    let s = stats.clone();
    m.gauge(
        "unanswered_packets",
        "Packets sent and not yet answered, plus those waiting for a worker.",
        move || s.unanswered.load(Ordering::Relaxed) as f64,
    );
    m.seconds(
        "answer_latency",
        "From a packet leaving the link to its accepted answer.",
        &stats.answer_latency.0,
    );
    m.build()
}

/// A running agent.
pub struct AgentHandle {
    id: String,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    stats: Arc<AgentStats>,
    session: Mesh,
}

impl AgentHandle {
    /// The drone id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Its Prometheus metrics, read from its counters when scraped.
    pub fn metrics(&self) -> Arc<avery_metrics::Exposition> {
        metrics(&self.stats)
    }

    /// Its counters.
    pub fn stats(&self) -> &AgentStats {
        &self.stats
    }

    /// Stops the threads, withdraws the liveliness token and closes the session.
    pub fn stop(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        if let Err(e) = self.session.close() {
            tracing::warn!(uav = %self.id, "closing the session: {e}");
        }
    }
}

enum Event {
    /// An intent, live or replayed by a dashboard (`replayed`).
    Intent(Box<Intent>, bool),
    /// An answer whose key names `worker` as its author.
    Answered {
        packet_id: u64,
        worker: String,
    },
    /// A worker had no room for a packet.
    Busy {
        packet_id: u64,
        worker: String,
        queue_depth: u32,
    },
    /// A dashboard's token appeared: ask it for the standing intents.
    DashboardUp(String),
    /// An answer that could not be attributed (malformed, another drone's, or a body naming
    /// another worker than its key).
    BadAnswer(String),
    /// A reply to a query for standing intents that was not an intent for this drone.
    BadIntent(String),
    WorkerUp(String),
    WorkerDown(String),
    Sent(Sent),
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Context,
    Insight,
}

struct Sent {
    kind: Kind,
    bytes: usize,
    /// What the estimator learns: bytes over seconds the link was busy with them (none when
    /// the send could not be timed, a one-frame packet on a real link).
    sample: Option<(usize, f64)>,
    done_s: f64,
    /// An addressed packet: its id, worker and deadline (agent seconds).
    work: Option<(u64, String, f64)>,
}

enum Payload {
    /// Ready to send.
    Encoded(Vec<u8>),
    /// An addressed packet: the uplink stamps its deadline, `budget_s` after it leaves the link.
    Work {
        message: Arc<Message>,
        packet_id: u64,
        worker: String,
        budget_s: f64,
    },
}

struct Outgoing {
    key: String,
    payload: Payload,
    stream: Stream,
    kind: Kind,
}

/// The control thread looks at its timers at least this often, seconds.
const MAX_IDLE_S: f64 = 0.05;

/// The longest a worker is given for a packet, seconds.
const MAX_BUDGET_S: f64 = 10.0;

/// A packet refused as busy is offered again no sooner than this.
const BUSY_RETRY_S: f64 = 0.25;

/// The deadline the worker sees is this much earlier than the one the drone acts on, so an
/// answer published just in time is not raced by a re-sent copy.
const DEADLINE_GUARD_S: f64 = 0.25;

/// Starts a drone: opens its own Zenoh session with `zenoh_config` (a client of the routers),
/// announces it, and runs until [`AgentHandle::stop`].
pub fn spawn(
    config: AgentConfig,
    zenoh_config: avery_mesh::Config,
    model: Arc<AveryModel>,
    lut: Lut,
) -> Result<AgentHandle, Error> {
    keys::check_id("uav", &config.id).map_err(|e| Error::Config(e.to_string()))?;
    keys::check_id("group", &config.group).map_err(|e| Error::Config(e.to_string()))?;
    lut.check_model(&model.config().name)
        .map_err(|e| Error::Config(e.to_string()))?;
    for t in &lut.tiers {
        model
            .bottleneck(&t.name)
            .map_err(|e| Error::Config(format!("LUT tier {}: {e}", t.name)))?;
    }
    if !(config.context_pps.is_finite()
        && config.context_pps > 0.0
        && config.max_insight_pps.is_finite()
        && config.max_insight_pps > 0.0
        && config.telemetry_interval_s.is_finite()
        && config.telemetry_interval_s > 0.0)
    {
        return Err(Error::Config(
            "context and Insight rates and the telemetry interval must be positive".into(),
        ));
    }
    let link = Link::new(
        config.link.trace.clone(),
        config.link.time_scale,
        config.link.bandwidth_scale,
    )
    .map_err(|e| Error::Config(e.to_string()))?
    .repeating();
    let camera = Camera::new(config.source.clone(), model.config().image.img_size as u32)?;
    let flight = config
        .flight
        .start()
        .map_err(|e| Error::Config(e.to_string()))?;

    let session = avery_mesh::open(zenoh_config)?;
    let stats = Arc::new(AgentStats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let (events, event_rx) = Inbox::<Event>::bounded(4096);

    // Subscriptions first, the liveliness token last: whoever sees the token can reach us.
    let mut subscribers = Vec::new();
    let refused_log = Arc::new(LogLimit::per_second());
    for key in keys::intent_subscriptions(&config.id, &config.group) {
        let (ev, st, me, group, log) = (
            events.clone(),
            stats.clone(),
            config.id.clone(),
            config.group.clone(),
            refused_log.clone(),
        );
        let sub = session.subscribe(&key, move |sample| {
            match accept_intent(sample.payload(), &me, &group) {
                Ok(i) => {
                    st.last_intent_received_ms
                        .store(avery_mesh::now_ms(), Ordering::Relaxed);
                    st.intents_received.fetch_add(1, Ordering::Release);
                    ev.offer(Event::Intent(Box::new(i), false));
                }
                Err(e) => {
                    st.intents_refused.fetch_add(1, Ordering::Relaxed);
                    if let Some(held) = log.admit() {
                        tracing::warn!(uav = %me, "refused {e} on {} ({held} more refused since the last line)", sample.key());
                    }
                }
            }
        })?;
        subscribers.push(sub);
    }
    let (ev, me) = (events.clone(), config.id.clone());
    let answers = session.subscribe(&keys::answers_of(&config.id), move |sample| {
        // The routers let worker `w` put only on answer keys ending in `w`, so the key says
        // who answered; the dispatcher then accepts it only from a worker it addressed.
        let worker = keys::answer_worker(sample.key());
        match (avery_protocol::decode(sample.payload()), worker) {
            (Ok(Message::Answer(a)), Some(w)) if a.uav == me && a.worker == w => {
                ev.offer(Event::Answered {
                    packet_id: a.packet_id,
                    worker: w,
                })
            }
            (Ok(Message::Busy(b)), Some(w)) if b.uav == me && b.worker == w => {
                ev.offer(Event::Busy {
                    packet_id: b.packet_id,
                    worker: w,
                    queue_depth: b.queue_depth,
                })
            }
            _ => ev.offer(Event::BadAnswer(sample.key().to_string())),
        };
    })?;
    let ev = events.clone();
    let workers = session.watch_alive(keys::ALL_ALIVE_WORKERS, move |key, presence| {
        let Some(w) = keys::alive_worker_id(key) else {
            return;
        };
        ev.offer(match presence {
            Presence::Up => Event::WorkerUp(w),
            Presence::Down => Event::WorkerDown(w),
        });
    })?;
    let ev = events.clone();
    let dashboards = session.watch_alive(keys::ALL_ALIVE_DASHBOARDS, move |key, presence| {
        if let (Presence::Up, Some(d)) = (presence, keys::alive_dashboard_id(key)) {
            ev.offer(Event::DashboardUp(d));
        }
    })?;
    let token = session.declare_alive(&keys::alive_uav(&config.id))?;

    let id = config.id.clone();
    let (out_tx, out_rx) = std::sync::mpsc::sync_channel::<Outgoing>(8);
    let queued = Arc::new(AtomicUsize::new(0));
    let device = config
        .uplink_device
        .as_deref()
        .map(interface::TxCounter::open)
        .transpose()?;
    let clock = Instant::now();
    let link = match config.trace_starts_at {
        Some(at) if at >= clock => link.starting_at((at - clock).as_secs_f64()),
        Some(at) => link.starting_at(-(clock - at).as_secs_f64()),
        None => link,
    };
    let uplink = {
        let (session, stop, queued, events, link, id) = (
            session.clone(),
            stop.clone(),
            queued.clone(),
            events.clone(),
            link.clone(),
            config.id.clone(),
        );
        std::thread::Builder::new()
            .name(format!("uplink-{id}"))
            .spawn(move || {
                uplink_loop(
                    &session, link, device, clock, out_rx, &events, &queued, &stop, &id,
                )
            })
            .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
    };
    let control = {
        let (session, stop, stats) = (session.clone(), stop.clone(), stats.clone());
        let dropped = events.dropped();
        let mut ctl = Control::new(
            config,
            model,
            lut,
            link,
            Sensors { camera, flight },
            clock,
            events.clone(),
        );
        std::thread::Builder::new()
            .name(format!("agent-{}", ctl.cfg.id))
            .spawn(move || {
                let _keep = (subscribers, answers, workers, dashboards, token);
                ctl.run(&session, &event_rx, &out_tx, &queued, &stats, &stop);
                stats.events_dropped.store(dropped.get(), Ordering::Relaxed);
            })
            .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
    };
    Ok(AgentHandle {
        id,
        stop,
        threads: vec![control, uplink],
        stats,
        session,
    })
}

fn addressed_to(target: &Target, me: &str, group: &str) -> bool {
    match target {
        Target::Fleet => true,
        Target::Group(g) => g == group,
        Target::Uav(u) => u == me,
    }
}

fn kind_name(m: &Message) -> &'static str {
    match m {
        Message::Intent(_) => "an intent for another drone",
        Message::Context(_) => "a Context packet",
        Message::Insight(_) => "an Insight packet",
        Message::Answer(_) => "an answer",
        Message::Telemetry(_) => "telemetry",
        Message::WorkerStatus(_) => "a worker status",
        Message::Busy(_) => "a busy reply",
    }
}

#[allow(clippy::too_many_arguments)]
fn uplink_loop(
    session: &Mesh,
    mut link: Link,
    device: Option<interface::TxCounter>,
    clock: Instant,
    rx: Receiver<Outgoing>,
    events: &Inbox<Event>,
    queued: &AtomicUsize,
    stop: &AtomicBool,
    id: &str,
) {
    loop {
        let out = match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(o) => o,
            Err(RecvTimeoutError::Timeout) if !stop.load(Ordering::Relaxed) => continue,
            Err(_) => return,
        };
        let now = clock.elapsed().as_secs_f64();
        let (mut bytes, work) = match out.payload {
            Payload::Encoded(b) => (b, None),
            Payload::Work {
                message,
                packet_id,
                worker,
                budget_s,
            } => {
                let mut m = (*message).clone();
                // A provisional deadline for the size (a timestamp's varint is 6 bytes until 2109).
                set_deadline(&mut m, avery_mesh::now_ms());
                match avery_protocol::encode(&m) {
                    Ok(b) => (b, Some((m, packet_id, worker, budget_s))),
                    Err(e) => {
                        tracing::error!(uav = %id, "encoding packet {packet_id}: {e}");
                        queued.fetch_sub(1, Ordering::SeqCst);
                        continue;
                    }
                }
            }
        };
        let (start, done) = link.send(bytes.len(), now);
        // The deadline counts from when the packet leaves the link: the model knows when; a real
        // link's packet is still under way, so it gets the model's time twice, plus a second.
        let leaves_s = if device.is_none() {
            done
        } else {
            done + (done - now) + 1.0
        };
        let work = work.map(|(mut m, packet_id, worker, budget_s)| {
            let deadline_s = leaves_s + budget_s;
            set_deadline(
                &mut m,
                avery_mesh::now_ms()
                    + ((deadline_s - now - DEADLINE_GUARD_S).max(0.0) * 1e3) as u64,
            );
            if let Ok(b) = avery_protocol::encode(&m) {
                bytes = b;
            }
            (packet_id, worker, deadline_s)
        });
        let len = bytes.len();
        let put = |bytes: Vec<u8>| {
            // A plain put, not a declared publisher per work key: with declared publishers a
            // loaded machine answered packets twice (ARCHITECTURE.md, "The mesh wall").
            if let Err(e) = session.put(&out.key, bytes, out.stream) {
                tracing::warn!(uav = %id, "publishing on {}: {e}", out.key);
            }
        };
        let (sent_bytes, done, sample) = match &device {
            // The model: hold the packet for as long as the radio would take to carry it.
            None => {
                while clock.elapsed().as_secs_f64() < done {
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                    let left = done - clock.elapsed().as_secs_f64();
                    std::thread::sleep(Duration::from_secs_f64(left.clamp(0.0, 0.05)));
                }
                put(bytes);
                (len, done, Some((len, done - start)))
            }
            // A real link: out at once, sent when the interface has carried as much.
            Some(counter) => {
                let before = counter.read().unwrap_or(0);
                let start = clock.elapsed().as_secs_f64();
                put(bytes);
                let c = counter.wait_for(before, len as u64, interface::tcp_unsent_bytes, || {
                    stop.load(Ordering::Relaxed)
                });
                tracing::debug!(uav = %id, len, carried = c.bytes, seconds = c.seconds, sustained = ?c.sustained, "sent on {}", counter.device());
                (
                    c.bytes as usize,
                    start + c.seconds,
                    c.sustained.map(|(b, s)| (b as usize, s)),
                )
            }
        };
        queued.fetch_sub(1, Ordering::SeqCst);
        events.offer(Event::Sent(Sent {
            kind: out.kind,
            bytes: sent_bytes,
            sample,
            done_s: done,
            work,
        }));
    }
}

fn set_deadline(m: &mut Message, deadline_ms: u64) {
    match m {
        Message::Context(p) => p.deadline_ms = Some(deadline_ms),
        Message::Insight(p) => p.deadline_ms = Some(deadline_ms),
        _ => {}
    }
}

/// Achieved packets per second are averaged over this many seconds.
const PPS_WINDOW_S: f64 = 4.0;

/// Questions sent and not answered at most (with the Insight stream's, within the dispatcher's
/// line of 16, so none is dropped there); the rest wait for a frame.
const QUESTIONS_IN_FLIGHT: usize = 12;

/// Context questions waiting for a frame, at most.
const MAX_QUESTIONS: usize = 32;

struct ActiveInsight {
    intent: Intent,
    until_s: Option<f64>,
}

/// What the control thread reads the world through: the camera, and where the drone is.
struct Sensors {
    camera: Camera,
    flight: Flight,
}

/// The control thread's state.
struct Control {
    cfg: AgentConfig,
    model: Arc<AveryModel>,
    lut: Lut,
    oracle: Link,
    camera: Camera,
    flight: Flight,
    clock: Instant,
    estimator: Estimator,
    dispatcher: Dispatcher,
    questions: VecDeque<Intent>,
    insight: Option<ActiveInsight>,
    decision: Option<Decision>,
    tier: Option<String>,
    delivered: VecDeque<(f64, Kind)>,
    edge_ms: VecDeque<f32>,
    last_context_bytes: usize,
    overhead_bytes: f64,
    /// The sending policy (tier, probing, the Context interval), shared with the replay.
    schedule: Schedule,
    next_insight_s: f64,
    next_telemetry_s: f64,
    /// Refused answers log one line a second, with a count of the rest.
    refusals: LogLimit,
    /// Where replies to this drone's queries land.
    events: Inbox<Event>,
    /// Packet ids are `boot_ms * 1e6 + n`: unique across restarts (a restart takes far longer
    /// than a millisecond per million packets).
    boot_ms: u64,
    next_packet: u64,
    /// The last intents seen (one arrives live and replayed, or from two dashboards).
    seen_intents: VecDeque<String>,
    /// When each pending packet last left the link (agent seconds), for the latency estimate.
    sent_at: std::collections::BTreeMap<u64, f64>,
    /// Smoothed time from a packet leaving the link to its answer, seconds.
    latency_s: Option<f64>,
    /// How many Insight packets the workers may hold, and the hold after a busy reply.
    window: congestion::Window,
}

/// An intent seen this recently is not applied twice.
const SEEN_INTENTS: usize = 256;

impl Control {
    fn new(
        cfg: AgentConfig,
        model: Arc<AveryModel>,
        lut: Lut,
        oracle: Link,
        sensors: Sensors,
        clock: Instant,
        events: Inbox<Event>,
    ) -> Self {
        let Sensors { camera, flight } = sensors;
        let window = congestion::Window::new(cfg.max_in_flight);
        let estimator = Estimator::new(cfg.estimator_window).with_max_age(cfg.estimator_max_age_s);
        let schedule = Schedule::new(cfg.context_pps).with_controller(cfg.controller);
        Self {
            cfg,
            model,
            lut,
            oracle,
            camera,
            flight,
            clock,
            estimator,
            dispatcher: Dispatcher::new(16),
            questions: VecDeque::new(),
            insight: None,
            decision: None,
            tier: None,
            delivered: VecDeque::new(),
            edge_ms: VecDeque::new(),
            last_context_bytes: 0,
            overhead_bytes: 0.0,
            schedule,
            next_insight_s: 0.0,
            next_telemetry_s: 1.0,
            refusals: LogLimit::per_second(),
            events,
            boot_ms: avery_mesh::now_ms(),
            next_packet: 0,
            seen_intents: VecDeque::new(),
            sent_at: Default::default(),
            latency_s: None,
            window,
        }
    }

    fn now(&self) -> f64 {
        self.clock.elapsed().as_secs_f64()
    }

    /// Where the drone is now.
    fn pose(&self) -> Pose {
        self.flight.pose(self.now())
    }

    fn run(
        &mut self,
        session: &Mesh,
        events: &Receiver<Event>,
        out: &SyncSender<Outgoing>,
        queued: &AtomicUsize,
        stats: &AgentStats,
        stop: &AtomicBool,
    ) {
        tracing::info!(uav = %self.cfg.id, group = %self.cfg.group, "agent up");
        while !stop.load(Ordering::Relaxed) {
            let sleep = self.until_due(queued.load(Ordering::SeqCst));
            match events.recv_timeout(sleep) {
                Ok(ev) => {
                    self.handle(ev, session, out, queued, stats);
                    while let Ok(ev) = events.try_recv() {
                        self.handle(ev, session, out, queued, stats);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if let Err(e) = self.step(session, out, queued, stats) {
                tracing::error!(uav = %self.cfg.id, "camera loop: {e}");
                std::thread::sleep(Duration::from_millis(200));
            }
        }
        tracing::info!(uav = %self.cfg.id, "agent stopped");
    }

    /// How long the control thread may wait for an event: until its next timer (a frame it
    /// may take, telemetry, a packet's deadline or hold, the end of the Insight intent), at
    /// most [`MAX_IDLE_S`]. Its events (answers, sends, intents, workers) wake it sooner, so
    /// a timer whose frame is blocked (by the link or the window) is left out: the event that
    /// unblocks it wakes the thread. 100 drones polling every 10 ms cost the fleet bench a
    /// third of a core.
    fn until_due(&self, queued: usize) -> Duration {
        let now = self.now();
        let mut due = now + MAX_IDLE_S;
        let mut consider = |t: f64| due = due.min(t);
        if self.question_may_go(queued) {
            consider(now);
        }
        if queued < 2 {
            if let Some(t) = self.schedule.next_context_s() {
                consider(t);
            }
        }
        if let (Some(Decision::Insight { .. }), Some(active)) = (&self.decision, &self.insight) {
            if let Some(t) = self.insight_free_at(queued) {
                consider(t);
            }
            if let Some(until) = active.until_s {
                consider(until);
            }
        }
        consider(self.next_telemetry_s);
        if let Some(t) = self.dispatcher.next_due_s() {
            consider(t);
        }
        Duration::from_secs_f64((due - now).clamp(0.001, MAX_IDLE_S))
    }

    /// Whether a waiting question may go out (with `queued` packets on the link).
    fn question_may_go(&self, queued: usize) -> bool {
        !self.questions.is_empty()
            && queued < 2
            && self.dispatcher.unanswered() < QUESTIONS_IN_FLIGHT
    }

    /// When the next Insight frame may go (with `queued` packets on the link): one frame at a
    /// time on the link, within the window, after its hold and the frame interval; `None`
    /// while the link or the window is full (a send or an answer reopens it).
    fn insight_free_at(&self, queued: usize) -> Option<f64> {
        if queued > 0 {
            return None;
        }
        let hold = self.window.free_at(self.dispatcher.unanswered())?;
        Some(self.next_insight_s.max(hold))
    }

    fn handle(
        &mut self,
        ev: Event,
        session: &Mesh,
        out: &SyncSender<Outgoing>,
        queued: &AtomicUsize,
        stats: &AgentStats,
    ) {
        match ev {
            Event::Intent(i, replayed) => self.intent(*i, replayed, stats),
            Event::DashboardUp(dashboard) => self.ask_for_standing_intents(session, &dashboard),
            Event::Answered { packet_id, worker } => {
                match self.dispatcher.answered(packet_id, &worker) {
                    Answered::Accepted => {
                        stats.answers.fetch_add(1, Ordering::Relaxed);
                        self.window.answered();
                        if let Some(sent) = self.sent_at.remove(&packet_id) {
                            let took = (self.now() - sent).max(0.0);
                            stats.answer_latency.0.observe(took);
                            let mut recent = stats.recent_latencies.lock().expect("stats lock");
                            if recent.len() == RECENT_LATENCIES {
                                recent.pop_front();
                            }
                            recent.push_back(took);
                            self.latency_s =
                                Some(self.latency_s.map_or(took, |l| 0.8 * l + 0.2 * took));
                        }
                    }
                    Answered::Duplicate => {
                        stats.duplicate_answers.fetch_add(1, Ordering::Relaxed);
                    }
                    Answered::NotAddressed => {
                        stats.refused_answers.fetch_add(1, Ordering::Relaxed);
                        if let Some(held) = self.refusals.admit() {
                            tracing::warn!(uav = %self.cfg.id, "refused an answer to packet {packet_id} from {worker}, which was never sent it ({held} more refused since the last line)");
                        }
                    }
                }
            }
            Event::Busy {
                packet_id,
                worker,
                queue_depth,
            } => {
                // Its queue drains in about `queue_depth` tail times: come back then (later
                // for each busy reply since the last answer), and take no new frame meanwhile.
                let now = self.now();
                let hold_s = self.window.busy_hold(congestion::busy_hold_s(
                    queue_depth,
                    self.tail_s(true),
                    packet_id,
                    BUSY_RETRY_S,
                ));
                self.window.congested(now, hold_s, self.rtt_s());
                let moved = self.dispatcher.busy(packet_id, &worker, now, hold_s);
                tracing::debug!(uav = %self.cfg.id, %worker, packet_id, to = ?moved.as_ref().map(|a| &a.worker), "worker busy");
                self.resend(moved.into_iter().collect(), out, queued);
            }
            Event::BadAnswer(key) => {
                stats.refused_answers.fetch_add(1, Ordering::Relaxed);
                if let Some(held) = self.refusals.admit() {
                    tracing::warn!(uav = %self.cfg.id, "refused a malformed or misattributed answer on {key} ({held} more refused since the last line)");
                }
            }
            Event::BadIntent(why) => {
                stats.intents_refused.fetch_add(1, Ordering::Relaxed);
                if let Some(held) = self.refusals.admit() {
                    tracing::warn!(uav = %self.cfg.id, "refused a replayed intent: {why} ({held} more refused since the last line)");
                }
            }
            Event::WorkerUp(w) => {
                tracing::info!(uav = %self.cfg.id, worker = %w, "worker joined");
                let moves = self.dispatcher.worker_joined(&w, self.now());
                self.resend(moves, out, queued);
            }
            Event::WorkerDown(w) => {
                tracing::warn!(uav = %self.cfg.id, worker = %w, "worker left; its packets go to the others unless it is back within {} s", dispatch::LEFT_GRACE_S);
                self.dispatcher.worker_left(&w, self.now());
            }
            Event::Sent(s) => {
                if let Some((bytes, seconds)) = s.sample {
                    self.estimator.record_at(bytes, seconds, s.done_s);
                    if seconds > 0.0 {
                        self.schedule.observe(bytes as f64 * 8.0 / seconds / 1e6);
                    }
                }
                self.delivered.push_back((s.done_s, s.kind));
                if s.kind == Kind::Insight {
                    self.schedule.delivered(s.done_s);
                }
                if let Some((packet_id, worker, deadline_s)) = s.work {
                    self.dispatcher.sent(packet_id, &worker, deadline_s);
                    self.sent_at.insert(packet_id, s.done_s);
                }
                stats
                    .bytes_sent
                    .fetch_add(s.bytes as u64, Ordering::Relaxed);
                match s.kind {
                    Kind::Context => stats.context_sent.fetch_add(1, Ordering::Relaxed),
                    Kind::Insight => {
                        if let Some(tier) = &self.tier {
                            let mut by_tier = stats.insight_by_tier.lock().expect("stats lock");
                            *by_tier.entry(tier.clone()).or_default() += 1;
                        }
                        stats.insight_sent.fetch_add(1, Ordering::Relaxed)
                    }
                };
            }
        }
    }

    /// A live or replayed intent. Each intent applies once; an Insight intent replaces the
    /// standing one only if it was issued later (a replay may arrive after a newer live one).
    fn intent(&mut self, i: Intent, replayed: bool, stats: &AgentStats) {
        if self.seen_intents.contains(&i.id) {
            return;
        }
        if self.seen_intents.len() == SEEN_INTENTS {
            self.seen_intents.pop_front();
        }
        self.seen_intents.push_back(i.id.clone());
        stats.intents.fetch_add(1, Ordering::Relaxed);
        stats
            .last_intent_ms
            .store(avery_mesh::now_ms(), Ordering::Relaxed);
        if replayed {
            stats.intents_replayed.fetch_add(1, Ordering::Relaxed);
        }
        tracing::info!(uav = %self.cfg.id, intent = %i.id, operator = %i.operator, level = ?i.level, replayed, prompt = %i.prompt, "intent");
        match i.level {
            // A question is asked once, of the drones up when it is asked; dashboards do not replay them.
            Level::Context if replayed => {}
            Level::Context => {
                // Each question gets its own answer; a burst of them waits in line.
                if self.questions.len() == MAX_QUESTIONS {
                    let old = self.questions.pop_front().expect("full");
                    tracing::warn!(uav = %self.cfg.id, intent = %old.id, "too many questions waiting: dropped the oldest");
                }
                self.questions.push_back(i);
            }
            Level::Insight => {
                if let Some(old) = &self.insight {
                    if old.intent.issued_at_ms > i.issued_at_ms {
                        tracing::info!(uav = %self.cfg.id, intent = %i.id, standing = %old.intent.id, "an older intent than the standing one: ignored");
                        return;
                    }
                    // Ending or replacing a standing intent is an operator's act: say whose.
                    tracing::info!(uav = %self.cfg.id, replaced = %old.intent.id, by = %i.id, operator = %i.operator, "standing Insight intent replaced");
                }
                // A replayed intent has run for a while already: only what is left of it.
                let age_s = if replayed {
                    avery_mesh::now_ms().saturating_sub(i.issued_at_ms) as f64 / 1e3
                } else {
                    0.0
                };
                let left_s = i.duration_s.map(|d| d as f64 - age_s);
                if left_s.is_some_and(|l| l <= 0.0) {
                    tracing::info!(uav = %self.cfg.id, intent = %i.id, "a replayed intent that has ended: ignored");
                    return;
                }
                let until_s = left_s.map(|l| self.now() + l);
                self.insight = Some(ActiveInsight { intent: i, until_s });
                self.next_insight_s = 0.0;
            }
        }
    }

    /// Asks `dashboard` (whose token just appeared) for the intents standing on this drone's
    /// three intent keys; the replies arrive as events.
    fn ask_for_standing_intents(&self, session: &Mesh, dashboard: &str) {
        tracing::debug!(uav = %self.cfg.id, %dashboard, "asking for the standing intents");
        for key in keys::intent_subscriptions(&self.cfg.id, &self.cfg.group) {
            let (ev, me, group) = (
                self.events.clone(),
                self.cfg.id.clone(),
                self.cfg.group.clone(),
            );
            let asked = session.ask(&key, Duration::from_secs(5), move |sample| {
                match accept_intent(sample.payload(), &me, &group) {
                    Ok(i) => ev.offer(Event::Intent(Box::new(i), true)),
                    Err(e) => ev.offer(Event::BadIntent(e.to_string())),
                };
            });
            if let Err(e) = asked {
                tracing::warn!(uav = %self.cfg.id, "asking {dashboard} for the intents on {key}: {e}");
            }
        }
    }

    /// How long a worker has to answer a packet once it leaves the link: twice what the last
    /// answers took, or (before any) the tier's profiled tail time for each packet ahead of it
    /// at that worker, plus the network's share; never less than half a second.
    fn budget_s(&self, job: &Job, worker: &str) -> f64 {
        let ahead = self.dispatcher.outstanding(worker).max(1) as f64;
        let expected = self
            .latency_s
            .unwrap_or(0.0)
            .max(self.tail_s(job.insight) * ahead);
        (0.25 + 2.0 * expected).clamp(0.5, MAX_BUDGET_S)
    }

    /// A worker's time for one packet: the slowest profiled tier's tail for Insight.
    fn tail_s(&self, insight: bool) -> f64 {
        if insight {
            self.lut
                .tiers
                .iter()
                .filter_map(|t| t.tail_ms)
                .fold(0.0, f64::max)
                / 1e3
        } else {
            0.05
        }
    }

    /// The round trip the congestion window counts in: the smoothed answer latency.
    fn rtt_s(&self) -> f64 {
        self.latency_s.unwrap_or(0.5)
    }

    fn resend(&mut self, moves: Vec<Assignment>, out: &SyncSender<Outgoing>, queued: &AtomicUsize) {
        for a in moves {
            let Some(job) = self.dispatcher.job(a.packet_id) else {
                continue;
            };
            let (key, stream, kind) = if job.insight {
                (
                    keys::insight_work(&self.cfg.id, &a.worker),
                    Stream::Insight,
                    Kind::Insight,
                )
            } else {
                (
                    keys::context_work(&self.cfg.id, &a.worker),
                    Stream::Question,
                    Kind::Context,
                )
            };
            let budget_s = self.budget_s(job, &a.worker);
            let payload = Payload::Work {
                message: job.message.clone(),
                packet_id: a.packet_id,
                worker: a.worker,
                budget_s,
            };
            queued.fetch_add(1, Ordering::SeqCst);
            if out
                .send(Outgoing {
                    key,
                    payload,
                    stream,
                    kind,
                })
                .is_err()
            {
                queued.fetch_sub(1, Ordering::SeqCst);
            }
        }
    }

    fn sensed_mbps(&self, now: f64) -> Option<f64> {
        match self.cfg.bandwidth {
            BandwidthMode::Oracle => Some(self.oracle.rate_mbps(now)),
            BandwidthMode::Estimated => self.estimator.estimate_mbps(),
        }
    }

    /// Algorithm 1 over the LUT (`avery_uplink::Schedule`), with each tier's size raised by what
    /// this drone adds to a packet beyond the profiled payload (prompt, preview), as measured on
    /// its own packets.
    fn decide(&mut self, intent: &Intent, now: f64) -> Decision {
        let request = Request {
            goal: match intent.goal {
                Goal::PrioritizeAccuracy => MissionGoal::Accuracy,
                Goal::PrioritizeThroughput => MissionGoal::Throughput,
            },
            min_rate_pps: intent.min_rate_pps as f64,
            min_fidelity: intent.min_fidelity.map(f64::from),
        };
        let sensed = self.sensed_mbps(now);
        // The next Insight packet leaves once its frame is encoded.
        let start = now + self.edge_median_ms() / 1e3;
        self.schedule
            .decide_at(&self.lut, &request, sensed, self.overhead_bytes, start)
            .decision
    }

    /// The Context features of a frame: from the shared pool when the frames come from one.
    fn context_features(
        &self,
        frame_id: u64,
        frame: &image::RgbImage,
    ) -> avery_model::Result<avery_model::ContextFeatures> {
        match &self.cfg.source {
            FrameSource::Pool(pool) => pool.context_features(&self.model, frame_id),
            _ => self.model.context_features(frame),
        }
    }

    /// Tier `tier`'s Insight packet of a frame for `intent`, the edge time in it: the frame's
    /// coded packet from the shared pool when the frames come from one.
    fn insight_packet(
        &self,
        frame_id: u64,
        frame: &image::RgbImage,
        tier: &str,
        intent: &Intent,
    ) -> Result<avery_protocol::InsightPacket, avery_packets::Error> {
        let started = Instant::now();
        let mut packet = match &self.cfg.source {
            FrameSource::Pool(pool) => pool.insight_packet(&self.model, frame_id, tier)?,
            _ => {
                let features = self.model.context_features(frame)?;
                let latent = self.model.insight_head(frame, tier)?;
                avery_packets::insight_packet(
                    &self.model,
                    "",
                    0,
                    0,
                    "",
                    "",
                    tier,
                    &latent,
                    &features,
                    0.0,
                )?
            }
        };
        packet.uav = self.cfg.id.clone();
        packet.frame_id = frame_id;
        packet.captured_at_ms = avery_mesh::now_ms();
        packet.intent_id = intent.id.clone();
        packet.prompt = intent.prompt.clone();
        packet.edge_ms = ms(started);
        Ok(packet)
    }

    fn step(
        &mut self,
        session: &Mesh,
        out: &SyncSender<Outgoing>,
        queued: &AtomicUsize,
        stats: &AgentStats,
    ) -> Result<(), Error> {
        let now = self.now();
        while self
            .delivered
            .front()
            .is_some_and(|&(t, _)| t < now - PPS_WINDOW_S)
        {
            self.delivered.pop_front();
        }
        let missed = self.dispatcher.deadlines_missed;
        let late = self.dispatcher.expire(now);
        if self.dispatcher.deadlines_missed > missed {
            // The worker's line is longer than the budget said: give the next ones twice as
            // long (the estimate comes back down as answers return) and send less.
            self.latency_s =
                Some((2.0 * self.latency_s.unwrap_or(self.tail_s(true))).min(MAX_BUDGET_S / 2.0));
            self.window.congested(now, 0.0, self.rtt_s());
        }
        if !late.is_empty() {
            tracing::debug!(uav = %self.cfg.id, packets = late.len(), "deadline missed: handed over");
            self.resend(late, out, queued);
        }
        stats
            .redispatched
            .store(self.dispatcher.redispatched, Ordering::Relaxed);
        stats
            .unanswered
            .store(self.dispatcher.unanswered() as u64, Ordering::Relaxed);
        stats
            .deadlines_missed
            .store(self.dispatcher.deadlines_missed, Ordering::Relaxed);
        stats
            .busy_replies
            .store(self.dispatcher.busy_replies, Ordering::Relaxed);
        // Forget send times of packets long gone (answered by nobody, dropped while waiting).
        if self.sent_at.len() > 4 * SEEN_INTENTS {
            let dispatcher = &self.dispatcher;
            self.sent_at.retain(|f, _| dispatcher.job(*f).is_some());
        }
        if self
            .insight
            .as_ref()
            .is_some_and(|a| a.until_s.is_some_and(|u| now >= u))
        {
            let done = self.insight.take().expect("checked");
            tracing::info!(uav = %self.cfg.id, intent = %done.intent.id, "Insight intent ended");
        }
        let intent = self.insight.as_ref().map(|a| a.intent.clone());
        let decision = match intent {
            Some(intent) => Some(self.decide(&intent, now)),
            None => {
                self.schedule.stop_insight();
                None
            }
        };
        let tier = match &decision {
            Some(Decision::Insight { tier, .. }) => Some(tier.clone()),
            _ => None,
        };
        if tier != self.tier {
            if self.tier.is_some() && tier.is_some() {
                stats.tier_switches.fetch_add(1, Ordering::Relaxed);
            }
            match (&decision, &tier) {
                (
                    Some(Decision::NoFeasibleTier {
                        best_pps,
                        needed_mbps,
                    }),
                    _,
                ) => {
                    tracing::warn!(uav = %self.cfg.id, best_pps, needed_mbps, "no feasible Insight tier; serving Context")
                }
                (_, Some(t)) => {
                    tracing::info!(uav = %self.cfg.id, from = ?self.tier, to = %t, "Insight tier")
                }
                _ => {}
            }
            self.tier = tier.clone();
        }
        self.decision = decision;

        // A question rides on the next Context frame, addressed to a worker.
        if self.question_may_go(queued.load(Ordering::SeqCst)) {
            let q = self.questions.pop_front().expect("checked");
            let (frame_id, frame) = self.camera.capture()?;
            let position = self.pose().position;
            stats.frames.fetch_add(1, Ordering::Relaxed);
            let started = Instant::now();
            let features = self.context_features(frame_id, &frame).map_err(model_err)?;
            let mut packet = avery_packets::context_packet(
                &self.cfg.id,
                frame_id,
                avery_mesh::now_ms(),
                Some((&q.id, &q.prompt)),
                &features,
                0.0,
            )
            .map_err(model_err)?;
            packet.position = position;
            packet.edge_ms = ms(started);
            packet.preview_jpeg = self.preview(&frame);
            self.note_edge(packet.edge_ms);
            packet.packet_id = self.packet_id();
            self.submit(
                Job {
                    packet_id: packet.packet_id,
                    insight: false,
                    message: Arc::new(Message::Context(packet)),
                },
                out,
                queued,
            );
        }

        // The standing Context stream, thinned to a tenth of the bandwidth while Insight runs.
        if self.schedule.context_due(now) && queued.load(Ordering::SeqCst) < 2 {
            let (frame_id, frame) = self.camera.capture()?;
            let position = self.pose().position;
            stats.frames.fetch_add(1, Ordering::Relaxed);
            let started = Instant::now();
            let features = self.context_features(frame_id, &frame).map_err(model_err)?;
            let mut packet = avery_packets::context_packet(
                &self.cfg.id,
                frame_id,
                avery_mesh::now_ms(),
                None,
                &features,
                0.0,
            )
            .map_err(model_err)?;
            packet.position = position;
            packet.edge_ms = ms(started);
            packet.preview_jpeg = self.preview(&frame);
            packet.packet_id = self.packet_id();
            let payload = avery_protocol::encode(&Message::Context(packet)).map_err(model_err)?;
            self.last_context_bytes = payload.len();
            let insight_running = matches!(self.decision, Some(Decision::Insight { .. }));
            let sensed = self.sensed_mbps(now);
            self.schedule.context_sent(
                now,
                self.last_context_bytes as f64,
                insight_running,
                sensed,
            );
            queued.fetch_add(1, Ordering::SeqCst);
            let o = Outgoing {
                key: keys::context(&self.cfg.id),
                payload: Payload::Encoded(payload),
                stream: Stream::Context,
                kind: Kind::Context,
            };
            if out.send(o).is_err() {
                queued.fetch_sub(1, Ordering::SeqCst);
            }
        }

        // The Insight stream: one frame at a time on the link, so what is sent is fresh.
        if let (Some(Decision::Insight { tier, .. }), Some(active)) =
            (&self.decision, &self.insight)
        {
            // Unanswered, not just in flight: while no worker is reachable (a router restart)
            // the camera waits rather than line up packets the dispatcher would have to drop.
            let ready = self
                .insight_free_at(queued.load(Ordering::SeqCst))
                .is_some_and(|t| now >= t);
            if ready {
                let (tier, intent) = (tier.clone(), active.intent.clone());
                let (frame_id, frame) = self.camera.capture()?;
                let position = self.pose().position;
                stats.frames.fetch_add(1, Ordering::Relaxed);
                let mut packet = self
                    .insight_packet(frame_id, &frame, &tier, &intent)
                    .map_err(model_err)?;
                let edge = packet.edge_ms;
                packet.preview_jpeg = self.preview(&frame);
                packet.position = position;
                packet.packet_id = self.packet_id();
                // Its size with a deadline set, as it will travel.
                packet.deadline_ms = Some(avery_mesh::now_ms());
                self.note_edge(edge);
                let message = Message::Insight(packet);
                let payload = avery_protocol::encode(&message).map_err(model_err)?;
                if let Some(row) = self.lut.tier(&tier) {
                    let extra = payload.len() as f64 - row.payload_bytes_mean;
                    self.overhead_bytes = if self.overhead_bytes == 0.0 {
                        extra.max(0.0)
                    } else {
                        0.8 * self.overhead_bytes + 0.2 * extra.max(0.0)
                    };
                }
                self.next_insight_s = now + 1.0 / self.cfg.max_insight_pps;
                let packet_id = match &message {
                    Message::Insight(p) => p.packet_id,
                    _ => unreachable!("built above"),
                };
                self.submit(
                    Job {
                        packet_id,
                        insight: true,
                        message: Arc::new(message),
                    },
                    out,
                    queued,
                );
            }
        }

        if now >= self.next_telemetry_s {
            self.next_telemetry_s = now + self.cfg.telemetry_interval_s;
            let t = self.telemetry(now, queued, stats);
            match avery_protocol::encode(&Message::Telemetry(t)) {
                Ok(bytes) => {
                    if let Err(e) =
                        session.put(&keys::telemetry(&self.cfg.id), bytes, Stream::Telemetry)
                    {
                        tracing::debug!(uav = %self.cfg.id, "telemetry: {e}");
                    }
                }
                Err(e) => tracing::warn!(uav = %self.cfg.id, "telemetry: {e}"),
            }
        }
        Ok(())
    }

    fn submit(&mut self, job: Job, out: &SyncSender<Outgoing>, queued: &AtomicUsize) {
        let packet_id = job.packet_id;
        if let Some(a) = self.dispatcher.submit(job, self.now()) {
            self.resend(vec![a], out, queued);
        } else {
            tracing::debug!(uav = %self.cfg.id, packet_id, "no worker up; the packet waits");
        }
    }

    fn packet_id(&mut self) -> u64 {
        self.next_packet += 1;
        self.boot_ms
            .saturating_mul(1_000_000)
            .saturating_add(self.next_packet)
    }

    fn preview(&self, frame: &image::RgbImage) -> Option<Vec<u8>> {
        (self.cfg.preview_px > 0)
            .then(|| {
                preview_jpeg(
                    frame,
                    self.cfg.preview_px,
                    avery_protocol::MAX_PREVIEW_BYTES,
                )
            })
            .flatten()
    }

    /// The median of the recent edge compute times, ms (0 before the first).
    fn edge_median_ms(&self) -> f64 {
        let mut v: Vec<f32> = self.edge_ms.iter().copied().collect();
        v.sort_by(f32::total_cmp);
        v.get(v.len() / 2).map_or(0.0, |&m| m as f64)
    }

    fn note_edge(&mut self, ms: f32) {
        if self.edge_ms.len() == 32 {
            self.edge_ms.pop_front();
        }
        self.edge_ms.push_back(ms);
    }

    fn telemetry(&self, now: f64, queued: &AtomicUsize, stats: &AgentStats) -> Telemetry {
        let insight = matches!(self.decision, Some(Decision::Insight { .. }));
        let kind = if insight {
            Kind::Insight
        } else {
            Kind::Context
        };
        // Over a few seconds: at ~0.5 packets/s a one-second count would read 0, 1, 0, 1.
        let window = PPS_WINDOW_S.min(now).max(1.0);
        let pps =
            (self.delivered.iter().filter(|(_, k)| *k == kind).count() as f64 / window) as f32;
        let needed = match &self.decision {
            Some(Decision::NoFeasibleTier { needed_mbps, .. }) => needed_mbps.map(|m| m as f32),
            _ => None,
        };
        let pose = self.flight.pose(now);
        Telemetry {
            uav: self.cfg.id.clone(),
            group: self.cfg.group.clone(),
            at_ms: avery_mesh::now_ms(),
            bandwidth_mbps: self.sensed_mbps(now).unwrap_or(0.0) as f32,
            stream: if insight {
                Level::Insight
            } else {
                Level::Context
            },
            tier: self.tier.clone(),
            no_feasible_tier: matches!(self.decision, Some(Decision::NoFeasibleTier { .. })),
            pps,
            edge_ms: self.edge_median_ms() as f32,
            queue_depth: queued.load(Ordering::SeqCst) as u32,
            intent_id: self.insight.as_ref().map(|a| a.intent.id.clone()),
            link_mbps: Some(self.oracle.rate_mbps(now) as f32),
            needed_mbps: needed,
            workers: self.dispatcher.workers() as u32,
            unanswered: self.dispatcher.unanswered() as u32,
            redispatched: self.dispatcher.redispatched,
            refused: stats.intents_refused.load(Ordering::Relaxed)
                + stats.refused_answers.load(Ordering::Relaxed),
            busy_replies: self.dispatcher.busy_replies,
            position: pose.position,
            heading_deg: pose.heading_deg,
            battery_percent: pose.battery_percent,
            battery_v: pose.battery_v,
        }
    }
}

fn ms(since: Instant) -> f32 {
    since.elapsed().as_secs_f32() * 1e3
}

fn model_err(e: impl std::fmt::Display) -> Error {
    Error::Model(e.to_string())
}
