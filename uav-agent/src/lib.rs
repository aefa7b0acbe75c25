//! The UAV agent: one per drone. A camera loop feeds two streams. The Context stream (CLIP
//! features and a small preview) runs at its own rate; the Insight stream (the encoder's first
//! block, compressed by the tier's bottleneck) runs while an Insight intent is active, at the
//! tier and rate the onboard controller (Algorithm 1 over the LUT) picks from the bandwidth it
//! senses. Every byte leaves through a trace-shaped link model, and the bandwidth is estimated
//! from those transmissions (or read from the trace, the paper's oracle mode).
//!
//! Threads: a control thread (camera, model head, controller, dispatch) and an uplink thread
//! (link model, then Zenoh). Zenoh callbacks only hand events over through a bounded [`Inbox`].

mod camera;
mod dispatch;
pub mod sim;

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avery_lut::{decide, Decision, Inputs, Lut, MissionGoal};
use avery_mesh::zenoh::sample::SampleKind;
use avery_mesh::zenoh::{Session, Wait};
use avery_mesh::{Inbox, LogLimit, Stream};
use avery_model::AveryModel;
use avery_protocol::{keys, Goal, Intent, Level, Message, Target, Telemetry};
use avery_uplink::{BandwidthMode, Estimator, Link, Trace};

pub use camera::{preview_jpeg, Camera, FrameSource};
pub use dispatch::{Answered, Assignment, Dispatcher, Job};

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
    /// Events dropped because the control thread fell behind.
    pub events_dropped: AtomicU64,
}

/// A running agent.
pub struct AgentHandle {
    id: String,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    stats: Arc<AgentStats>,
    session: Session,
}

impl AgentHandle {
    /// The drone id.
    pub fn id(&self) -> &str {
        &self.id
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
        if let Err(e) = self.session.close().wait() {
            tracing::warn!(uav = %self.id, "closing the session: {e}");
        }
    }
}

enum Event {
    Intent(Box<Intent>),
    /// An answer whose key names `worker` as its author.
    Answered {
        frame: u64,
        worker: String,
    },
    /// An answer that could not be attributed (malformed, another drone's, or a body naming
    /// another worker than its key).
    BadAnswer(String),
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
    seconds: f64,
    done_s: f64,
}

struct Outgoing {
    key: String,
    payload: Arc<Vec<u8>>,
    stream: Stream,
    kind: Kind,
}

/// Starts a drone: opens its own Zenoh session with `zenoh_config` (a client of the routers),
/// announces it, and runs until [`AgentHandle::stop`].
pub fn spawn(config: AgentConfig, zenoh_config: avery_mesh::zenoh::Config, model: Arc<AveryModel>, lut: Lut) -> Result<AgentHandle, Error> {
    keys::check_id("uav", &config.id).map_err(|e| Error::Config(e.to_string()))?;
    keys::check_id("group", &config.group).map_err(|e| Error::Config(e.to_string()))?;
    lut.check_model(&model.config().name).map_err(|e| Error::Config(e.to_string()))?;
    for t in &lut.tiers {
        model.bottleneck(&t.name).map_err(|e| Error::Config(format!("LUT tier {}: {e}", t.name)))?;
    }
    if !(config.context_pps.is_finite() && config.context_pps > 0.0 && config.max_insight_pps.is_finite() && config.max_insight_pps > 0.0) {
        return Err(Error::Config("context and Insight rates must be positive".into()));
    }
    let link = Link::new(config.link.trace.clone(), config.link.time_scale, config.link.bandwidth_scale).map_err(|e| Error::Config(e.to_string()))?.repeating();
    let camera = Camera::new(config.source.clone(), model.config().image.img_size as u32)?;

    let session = avery_mesh::open(zenoh_config)?;
    let stats = Arc::new(AgentStats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let (events, event_rx) = Inbox::<Event>::bounded(4096);

    // Subscriptions first, the liveliness token last: whoever sees the token can reach us.
    let mut subscribers = Vec::new();
    let refused_log = Arc::new(LogLimit::per_second());
    for key in keys::intent_subscriptions(&config.id, &config.group) {
        let (ev, st, me, group, log) = (events.clone(), stats.clone(), config.id.clone(), config.group.clone(), refused_log.clone());
        let sub = session
            .declare_subscriber(key)
            .callback(move |sample| match avery_protocol::decode(&sample.payload().to_bytes()) {
                Ok(Message::Intent(i)) if addressed_to(&i.target, &me, &group) => {
                    ev.offer(Event::Intent(Box::new(i)));
                }
                Ok(other) => {
                    st.intents_refused.fetch_add(1, Ordering::Relaxed);
                    if let Some(held) = log.admit() {
                        tracing::warn!(uav = %me, "refused a message on {}: {} ({held} more refused since the last line)", sample.key_expr(), kind_name(&other));
                    }
                }
                Err(e) => {
                    st.intents_refused.fetch_add(1, Ordering::Relaxed);
                    if let Some(held) = log.admit() {
                        tracing::warn!(uav = %me, "refused a malformed intent on {}: {e} ({held} more refused since the last line)", sample.key_expr());
                    }
                }
            })
            .wait()
            .map_err(|e| avery_mesh::Error::Zenoh(e.to_string()))?;
        subscribers.push(sub);
    }
    let (ev, me) = (events.clone(), config.id.clone());
    let answers = session
        .declare_subscriber(keys::answers_of(&config.id))
        .callback(move |sample| {
            // The routers let worker `w` put only on answer keys ending in `w`, so the key says
            // who answered; the dispatcher then accepts it only from a worker it addressed.
            let worker = keys::answer_worker(sample.key_expr().as_str());
            match (avery_protocol::decode(&sample.payload().to_bytes()), worker) {
                (Ok(Message::Answer(a)), Some(w)) if a.uav == me && a.worker == w => ev.offer(Event::Answered { frame: a.frame_id, worker: w }),
                _ => ev.offer(Event::BadAnswer(sample.key_expr().to_string())),
            };
        })
        .wait()
        .map_err(|e| avery_mesh::Error::Zenoh(e.to_string()))?;
    let ev = events.clone();
    let workers = session
        .liveliness()
        .declare_subscriber(keys::ALL_ALIVE_WORKERS)
        .history(true)
        .callback(move |sample| {
            let Some(w) = keys::id_after(sample.key_expr().as_str(), &format!("{}/alive/worker", keys::ROOT)) else { return };
            ev.offer(match sample.kind() {
                SampleKind::Put => Event::WorkerUp(w),
                SampleKind::Delete => Event::WorkerDown(w),
            });
        })
        .wait()
        .map_err(|e| avery_mesh::Error::Zenoh(e.to_string()))?;
    let token = session.liveliness().declare_token(keys::alive_uav(&config.id)).wait().map_err(|e| avery_mesh::Error::Zenoh(e.to_string()))?;

    let id = config.id.clone();
    let (out_tx, out_rx) = std::sync::mpsc::sync_channel::<Outgoing>(8);
    let queued = Arc::new(AtomicUsize::new(0));
    let clock = Instant::now();
    let uplink = {
        let (session, stop, queued, events, link, id) = (session.clone(), stop.clone(), queued.clone(), events.clone(), link.clone(), config.id.clone());
        std::thread::Builder::new()
            .name(format!("uplink-{id}"))
            .spawn(move || uplink_loop(&session, link, clock, out_rx, &events, &queued, &stop, &id))
            .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
    };
    let control = {
        let (session, stop, stats) = (session.clone(), stop.clone(), stats.clone());
        let dropped = events.dropped();
        let mut ctl = Control::new(config, model, lut, link, camera, clock);
        std::thread::Builder::new()
            .name(format!("agent-{}", ctl.cfg.id))
            .spawn(move || {
                let _keep = (subscribers, answers, workers, token);
                ctl.run(&session, &event_rx, &out_tx, &queued, &stats, &stop);
                stats.events_dropped.store(dropped.get(), Ordering::Relaxed);
            })
            .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
    };
    Ok(AgentHandle { id, stop, threads: vec![control, uplink], stats, session })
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
    }
}

#[allow(clippy::too_many_arguments)]
fn uplink_loop(
    session: &Session,
    mut link: Link,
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
        let (start, done) = link.send(out.payload.len(), now);
        // Hold the packet for as long as the radio would take to carry it.
        while clock.elapsed().as_secs_f64() < done {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            let left = done - clock.elapsed().as_secs_f64();
            std::thread::sleep(Duration::from_secs_f64(left.clamp(0.0, 0.05)));
        }
        if let Err(e) = avery_mesh::put(session, &out.key, out.payload.to_vec(), out.stream) {
            tracing::warn!(uav = %id, "publishing on {}: {e}", out.key);
        }
        queued.fetch_sub(1, Ordering::SeqCst);
        events.offer(Event::Sent(Sent { kind: out.kind, bytes: out.payload.len(), seconds: done - start, done_s: done }));
    }
}

/// Achieved packets per second are averaged over this many seconds.
const PPS_WINDOW_S: f64 = 4.0;

/// Context questions waiting for a frame, at most.
const MAX_QUESTIONS: usize = 32;

struct ActiveInsight {
    intent: Intent,
    until_s: Option<f64>,
}

/// The control thread's state.
struct Control {
    cfg: AgentConfig,
    model: Arc<AveryModel>,
    lut: Lut,
    oracle: Link,
    camera: Camera,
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
    next_context_s: f64,
    next_insight_s: f64,
    next_telemetry_s: f64,
    /// Refused answers log one line a second, with a count of the rest.
    refusals: LogLimit,
}

impl Control {
    fn new(cfg: AgentConfig, model: Arc<AveryModel>, lut: Lut, oracle: Link, camera: Camera, clock: Instant) -> Self {
        let estimator = Estimator::new(cfg.estimator_window).with_max_age(cfg.estimator_max_age_s);
        Self {
            cfg,
            model,
            lut,
            oracle,
            camera,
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
            next_context_s: 0.0,
            next_insight_s: 0.0,
            next_telemetry_s: 1.0,
            refusals: LogLimit::per_second(),
        }
    }

    fn now(&self) -> f64 {
        self.clock.elapsed().as_secs_f64()
    }

    fn run(&mut self, session: &Session, events: &Receiver<Event>, out: &SyncSender<Outgoing>, queued: &AtomicUsize, stats: &AgentStats, stop: &AtomicBool) {
        tracing::info!(uav = %self.cfg.id, group = %self.cfg.group, "agent up");
        while !stop.load(Ordering::Relaxed) {
            match events.recv_timeout(Duration::from_millis(10)) {
                Ok(ev) => {
                    self.handle(ev, out, queued, stats);
                    while let Ok(ev) = events.try_recv() {
                        self.handle(ev, out, queued, stats);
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

    fn handle(&mut self, ev: Event, out: &SyncSender<Outgoing>, queued: &AtomicUsize, stats: &AgentStats) {
        match ev {
            Event::Intent(i) => {
                stats.intents.fetch_add(1, Ordering::Relaxed);
                tracing::info!(uav = %self.cfg.id, intent = %i.id, operator = %i.operator, level = ?i.level, prompt = %i.prompt, "intent");
                match i.level {
                    Level::Context => {
                        // Each question gets its own answer; a burst of them waits in line.
                        if self.questions.len() == MAX_QUESTIONS {
                            let old = self.questions.pop_front().expect("full");
                            tracing::warn!(uav = %self.cfg.id, intent = %old.id, "too many questions waiting: dropped the oldest");
                        }
                        self.questions.push_back(*i);
                    }
                    Level::Insight => {
                        if let Some(old) = &self.insight {
                            // Ending or replacing a standing intent is an operator's act: say whose.
                            tracing::info!(uav = %self.cfg.id, replaced = %old.intent.id, by = %i.id, operator = %i.operator, "standing Insight intent replaced");
                        }
                        let until_s = i.duration_s.map(|d| self.now() + d as f64);
                        self.insight = Some(ActiveInsight { intent: *i, until_s });
                        self.next_insight_s = 0.0;
                    }
                }
            }
            Event::Answered { frame, worker } => match self.dispatcher.answered(frame, &worker) {
                Answered::Accepted => {
                    stats.answers.fetch_add(1, Ordering::Relaxed);
                }
                Answered::Duplicate => {
                    stats.duplicate_answers.fetch_add(1, Ordering::Relaxed);
                }
                Answered::NotAddressed => {
                    stats.refused_answers.fetch_add(1, Ordering::Relaxed);
                    if let Some(held) = self.refusals.admit() {
                        tracing::warn!(uav = %self.cfg.id, "refused an answer to frame {frame} from {worker}, which was never sent it ({held} more refused since the last line)");
                    }
                }
            },
            Event::BadAnswer(key) => {
                stats.refused_answers.fetch_add(1, Ordering::Relaxed);
                if let Some(held) = self.refusals.admit() {
                    tracing::warn!(uav = %self.cfg.id, "refused a malformed or misattributed answer on {key} ({held} more refused since the last line)");
                }
            }
            Event::WorkerUp(w) => {
                tracing::info!(uav = %self.cfg.id, worker = %w, "worker joined");
                let moves = self.dispatcher.worker_joined(&w);
                self.resend(moves, out, queued);
            }
            Event::WorkerDown(w) => {
                tracing::warn!(uav = %self.cfg.id, worker = %w, "worker left; handing its packets to the others");
                let moves = self.dispatcher.worker_left(&w);
                self.resend(moves, out, queued);
            }
            Event::Sent(s) => {
                self.estimator.record_at(s.bytes, s.seconds, s.done_s);
                self.delivered.push_back((s.done_s, s.kind));
                match s.kind {
                    Kind::Context => stats.context_sent.fetch_add(1, Ordering::Relaxed),
                    Kind::Insight => stats.insight_sent.fetch_add(1, Ordering::Relaxed),
                };
            }
        }
    }

    fn resend(&self, moves: Vec<Assignment>, out: &SyncSender<Outgoing>, queued: &AtomicUsize) {
        for a in moves {
            let Some(job) = self.dispatcher.job(a.frame_id) else { continue };
            let (key, stream, kind) = if job.insight {
                (keys::insight_work(&self.cfg.id, &a.worker), Stream::Insight, Kind::Insight)
            } else {
                (keys::context_work(&self.cfg.id, &a.worker), Stream::Question, Kind::Context)
            };
            queued.fetch_add(1, Ordering::SeqCst);
            if out.send(Outgoing { key, payload: job.payload.clone(), stream, kind }).is_err() {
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

    /// Algorithm 1 over the LUT, with each tier's size raised by what this drone adds to a
    /// packet beyond the profiled payload (prompt, preview), as measured on its own packets.
    fn decide(&self, intent: &Intent, now: f64) -> Decision {
        let Some(b) = self.sensed_mbps(now) else {
            // No sample yet: probe with the smallest tier.
            let smallest = self.lut.tiers.iter().min_by(|a, b| a.payload_bytes_mean.total_cmp(&b.payload_bytes_mean));
            return Decision::Insight { tier: smallest.map(|t| t.name.clone()).unwrap_or_default(), pps: 0.0 };
        };
        let mut lut = self.lut.clone();
        for t in &mut lut.tiers {
            t.payload_bytes_mean += self.overhead_bytes;
        }
        let goal = match intent.goal {
            Goal::PrioritizeAccuracy => MissionGoal::Accuracy,
            Goal::PrioritizeThroughput => MissionGoal::Throughput,
        };
        let inputs = Inputs {
            bandwidth_mbps: b,
            level: avery_lut::Level::Insight,
            goal,
            min_rate_pps: intent.min_rate_pps as f64,
            min_fidelity: intent.min_fidelity.map(f64::from),
        };
        decide(&lut, &inputs)
    }

    fn step(&mut self, session: &Session, out: &SyncSender<Outgoing>, queued: &AtomicUsize, stats: &AgentStats) -> Result<(), Error> {
        let now = self.now();
        while self.delivered.front().is_some_and(|&(t, _)| t < now - PPS_WINDOW_S) {
            self.delivered.pop_front();
        }
        if self.insight.as_ref().is_some_and(|a| a.until_s.is_some_and(|u| now >= u)) {
            let done = self.insight.take().expect("checked");
            tracing::info!(uav = %self.cfg.id, intent = %done.intent.id, "Insight intent ended");
        }
        let decision = self.insight.as_ref().map(|a| self.decide(&a.intent, now));
        let tier = match &decision {
            Some(Decision::Insight { tier, .. }) => Some(tier.clone()),
            _ => None,
        };
        if tier != self.tier {
            if self.tier.is_some() && tier.is_some() {
                stats.tier_switches.fetch_add(1, Ordering::Relaxed);
            }
            match (&decision, &tier) {
                (Some(Decision::NoFeasibleTier { best_pps, needed_mbps }), _) => {
                    tracing::warn!(uav = %self.cfg.id, best_pps, needed_mbps, "no feasible Insight tier; serving Context")
                }
                (_, Some(t)) => tracing::info!(uav = %self.cfg.id, from = ?self.tier, to = %t, "Insight tier"),
                _ => {}
            }
            self.tier = tier.clone();
        }
        self.decision = decision;

        // A question rides on the next Context frame, addressed to a worker.
        if !self.questions.is_empty() && queued.load(Ordering::SeqCst) < 2 {
            let q = self.questions.pop_front().expect("checked");
            let (frame_id, frame) = self.camera.capture()?;
            stats.frames.fetch_add(1, Ordering::Relaxed);
            let started = Instant::now();
            let features = self.model.context_features(&frame).map_err(model_err)?;
            let mut packet =
                avery_packets::context_packet(&self.cfg.id, frame_id, avery_mesh::now_ms(), Some((&q.id, &q.prompt)), &features, 0.0).map_err(model_err)?;
            packet.edge_ms = ms(started);
            packet.preview_jpeg = self.preview(&frame);
            self.note_edge(packet.edge_ms);
            let payload = Arc::new(avery_protocol::encode(&Message::Context(packet)).map_err(model_err)?);
            self.submit(Job { frame_id, insight: false, payload }, out, queued);
        }

        // The standing Context stream, thinned to a tenth of the bandwidth while Insight runs.
        if now >= self.next_context_s && queued.load(Ordering::SeqCst) < 2 {
            let (frame_id, frame) = self.camera.capture()?;
            stats.frames.fetch_add(1, Ordering::Relaxed);
            let started = Instant::now();
            let features = self.model.context_features(&frame).map_err(model_err)?;
            let mut packet = avery_packets::context_packet(&self.cfg.id, frame_id, avery_mesh::now_ms(), None, &features, 0.0).map_err(model_err)?;
            packet.edge_ms = ms(started);
            packet.preview_jpeg = self.preview(&frame);
            let payload = avery_protocol::encode(&Message::Context(packet)).map_err(model_err)?;
            self.last_context_bytes = payload.len();
            let mut interval = 1.0 / self.cfg.context_pps;
            if let (Some(Decision::Insight { .. }), Some(b)) = (&self.decision, self.sensed_mbps(now)) {
                if b > 0.0 {
                    interval = interval.max(self.last_context_bytes as f64 * 8.0 / (0.1 * b * 1e6));
                }
            }
            self.next_context_s = now + interval;
            queued.fetch_add(1, Ordering::SeqCst);
            let o = Outgoing { key: keys::context(&self.cfg.id), payload: Arc::new(payload), stream: Stream::Context, kind: Kind::Context };
            if out.send(o).is_err() {
                queued.fetch_sub(1, Ordering::SeqCst);
            }
        }

        // The Insight stream: one frame at a time on the link, so what is sent is fresh.
        if let (Some(Decision::Insight { tier, .. }), Some(active)) = (&self.decision, &self.insight) {
            let ready = now >= self.next_insight_s && queued.load(Ordering::SeqCst) == 0 && self.dispatcher.in_flight() < self.cfg.max_in_flight;
            if ready {
                let (tier, intent) = (tier.clone(), active.intent.clone());
                let (frame_id, frame) = self.camera.capture()?;
                stats.frames.fetch_add(1, Ordering::Relaxed);
                let started = Instant::now();
                let features = self.model.context_features(&frame).map_err(model_err)?;
                let latent = self.model.insight_head(&frame, &tier).map_err(model_err)?;
                let edge = ms(started);
                let mut packet = avery_packets::insight_packet(
                    &self.model,
                    &self.cfg.id,
                    frame_id,
                    avery_mesh::now_ms(),
                    &intent.id,
                    &intent.prompt,
                    &tier,
                    &latent,
                    &features,
                    edge,
                )
                .map_err(model_err)?;
                packet.preview_jpeg = self.preview(&frame);
                self.note_edge(edge);
                let payload = avery_protocol::encode(&Message::Insight(packet)).map_err(model_err)?;
                if let Some(row) = self.lut.tier(&tier) {
                    let extra = payload.len() as f64 - row.payload_bytes_mean;
                    self.overhead_bytes = if self.overhead_bytes == 0.0 { extra.max(0.0) } else { 0.8 * self.overhead_bytes + 0.2 * extra.max(0.0) };
                }
                self.next_insight_s = now + 1.0 / self.cfg.max_insight_pps;
                self.submit(Job { frame_id, insight: true, payload: Arc::new(payload) }, out, queued);
            }
        }

        if now >= self.next_telemetry_s {
            self.next_telemetry_s = now + 1.0;
            let t = self.telemetry(now, queued, stats);
            match avery_protocol::encode(&Message::Telemetry(t)) {
                Ok(bytes) => {
                    if let Err(e) = avery_mesh::put(session, &keys::telemetry(&self.cfg.id), bytes, Stream::Telemetry) {
                        tracing::debug!(uav = %self.cfg.id, "telemetry: {e}");
                    }
                }
                Err(e) => tracing::warn!(uav = %self.cfg.id, "telemetry: {e}"),
            }
        }
        Ok(())
    }

    fn submit(&mut self, job: Job, out: &SyncSender<Outgoing>, queued: &AtomicUsize) {
        let frame_id = job.frame_id;
        if let Some(a) = self.dispatcher.submit(job) {
            self.resend(vec![a], out, queued);
        } else {
            tracing::debug!(uav = %self.cfg.id, frame_id, "no worker up; the packet waits");
        }
    }

    fn preview(&self, frame: &image::RgbImage) -> Option<Vec<u8>> {
        (self.cfg.preview_px > 0).then(|| preview_jpeg(frame, self.cfg.preview_px, avery_protocol::MAX_PREVIEW_BYTES)).flatten()
    }

    fn note_edge(&mut self, ms: f32) {
        if self.edge_ms.len() == 32 {
            self.edge_ms.pop_front();
        }
        self.edge_ms.push_back(ms);
    }

    fn telemetry(&self, now: f64, queued: &AtomicUsize, stats: &AgentStats) -> Telemetry {
        let insight = matches!(self.decision, Some(Decision::Insight { .. }));
        let kind = if insight { Kind::Insight } else { Kind::Context };
        // Over a few seconds: at ~0.5 packets/s a one-second count would read 0, 1, 0, 1.
        let window = PPS_WINDOW_S.min(now).max(1.0);
        let pps = (self.delivered.iter().filter(|(_, k)| *k == kind).count() as f64 / window) as f32;
        let mut edge: Vec<f32> = self.edge_ms.iter().copied().collect();
        edge.sort_by(f32::total_cmp);
        let needed = match &self.decision {
            Some(Decision::NoFeasibleTier { needed_mbps, .. }) => needed_mbps.map(|m| m as f32),
            _ => None,
        };
        let _ = stats;
        Telemetry {
            uav: self.cfg.id.clone(),
            group: self.cfg.group.clone(),
            at_ms: avery_mesh::now_ms(),
            bandwidth_mbps: self.sensed_mbps(now).unwrap_or(0.0) as f32,
            stream: if insight { Level::Insight } else { Level::Context },
            tier: self.tier.clone(),
            no_feasible_tier: matches!(self.decision, Some(Decision::NoFeasibleTier { .. })),
            pps,
            edge_ms: edge.get(edge.len() / 2).copied().unwrap_or(0.0),
            queue_depth: queued.load(Ordering::SeqCst) as u32,
            intent_id: self.insight.as_ref().map(|a| a.intent.id.clone()),
            link_mbps: Some(self.oracle.rate_mbps(now) as f32),
            needed_mbps: needed,
            workers: self.dispatcher.workers() as u32,
            unanswered: self.dispatcher.unanswered() as u32,
            redispatched: self.dispatcher.redispatched,
        }
    }
}

fn ms(since: Instant) -> f32 {
    since.elapsed().as_secs_f32() * 1e3
}

fn model_err(e: impl std::fmt::Display) -> Error {
    Error::Model(e.to_string())
}
