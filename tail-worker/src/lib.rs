//! The tail worker: stateless, start as many as you like. It subscribes to the packets drones
//! address to it (`avery/v1/uav/*/{context,insight}/{worker}`), finishes the split model (the
//! encoder's tail after the bottleneck, the reasoner, the mask decoder) and publishes a text or
//! mask answer on `avery/v1/answer/{uav}/{intent}/{worker}`. Its liveliness token, declared after its
//! subscriptions, is how drones learn it can take work. Malformed packets are counted, logged
//! and skipped: one bad packet never stops a worker. A full queue answers a packet with a
//! `Busy` reply (the drone hands it to another worker at once), and a packet past its deadline
//! is dropped unanswered (the drone has re-sent it elsewhere), so a worker that hangs and
//! resumes adds no duplicate answer.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avery_mesh::Mesh;
use avery_mesh::{Inbox, LogLimit, Stream};
use avery_model::AveryModel;
use avery_protocol::{
    keys, Answer, AnswerBody, Busy, ContextPacket, InsightPacket, MaskRle, Message, WorkerStatus,
};

/// Why a worker could not start.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Mesh failure.
    #[error(transparent)]
    Mesh(#[from] avery_mesh::Error),
    /// A bad setting.
    #[error("{0}")]
    Config(String),
}

/// Why one packet was refused.
#[derive(Debug, thiserror::Error)]
pub enum PacketError {
    /// Did not decode.
    #[error(transparent)]
    Protocol(#[from] avery_protocol::Error),
    /// Does not fit the model.
    #[error(transparent)]
    Packet(#[from] avery_packets::Error),
    /// The model failed on it.
    #[error(transparent)]
    Model(#[from] avery_model::Error),
    /// Decodes, but is not what this key carries.
    #[error("{0}")]
    Unexpected(String),
}

/// Counters a worker keeps.
#[derive(Debug, Default)]
pub struct WorkerStats {
    /// Packets answered.
    pub processed: AtomicU64,
    /// Packets refused (malformed, wrong shape, wrong key).
    pub malformed: AtomicU64,
    /// Packets refused because the queue was full, each answered with a [`Busy`] reply.
    pub busy_refusals: AtomicU64,
    /// Packets dropped unanswered because their deadline passed (the drone re-sent them).
    pub expired: AtomicU64,
    /// Packets waiting.
    pub queue_depth: AtomicUsize,
    /// Seconds spent finishing one packet (decode, the model's tail, the answer).
    pub server_seconds: avery_metrics::SecondsHistogram,
    /// Time spent finishing packets, ns (its busy share over a window).
    pub busy_ns: AtomicU64,
    /// Insight packets finished together, per batch.
    pub batch_sizes: avery_metrics::CountHistogram,
    /// Model calls (a batch, or one packet).
    pub calls: AtomicU64,
    /// Packets finished in those calls (over `calls`: the mean batch).
    pub call_packets: AtomicU64,
}

/// The worker's Prometheus metrics, `avery_worker_*`, read from `stats` when scraped.
pub fn metrics(stats: &Arc<WorkerStats>) -> Arc<avery_metrics::Exposition> {
    let mut m = avery_metrics::Metrics::new("worker");
    let counters: [avery_metrics::AtomicCounter<WorkerStats>; 4] = [
        ("packets_answered", "Packets answered.", |s| &s.processed),
        (
            "packets_refused",
            "Packets refused: malformed, the wrong shape or on the wrong key.",
            |s| &s.malformed,
        ),
        (
            "busy_refusals",
            "Packets refused with a Busy reply because the queue was full.",
            |s| &s.busy_refusals,
        ),
        (
            "packets_expired",
            "Packets dropped unanswered past their deadline (the drone re-sent them).",
            |s| &s.expired,
        ),
    ];
    m.atomic_counters(stats, &counters);
    let s = stats.clone();
    m.gauge("queue_depth", "Packets waiting.", move || {
        s.queue_depth.load(Ordering::SeqCst) as f64
    });
    m.seconds(
        "packet",
        "Time to finish one packet: decode, the model's tail, the answer.",
        &stats.server_seconds.0,
    );
    m.histogram(
        "batch_size",
        "Insight packets finished together in one batch.",
        &stats.batch_sizes.0,
    );
    m.build()
}

/// A worker's settings.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Worker id (a key chunk, and its identity's common name).
    pub id: String,
    /// Packets waiting at most; past it a packet is refused with a [`Busy`] reply.
    pub queue: usize,
    /// Insight packets finished together at most (1: one at a time).
    pub max_batch: usize,
    /// How long a batch waits for more packets once its first is in hand.
    pub batch_wait: Duration,
}

impl WorkerConfig {
    /// Defaults for worker `id`.
    pub fn new(id: &str) -> Self {
        // Drones keep a few packets in flight per worker; a longer line only adds latency.
        Self {
            id: id.to_string(),
            queue: 32,
            max_batch: 1,
            batch_wait: Duration::from_millis(5),
        }
    }
}

/// A running worker.
pub struct WorkerHandle {
    id: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    stats: Arc<WorkerStats>,
    session: Mesh,
}

impl WorkerHandle {
    /// The worker id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Its Prometheus metrics, read from its counters when scraped.
    pub fn metrics(&self) -> Arc<avery_metrics::Exposition> {
        metrics(&self.stats)
    }

    /// Its counters.
    pub fn stats(&self) -> &WorkerStats {
        &self.stats
    }

    /// Stops cleanly: withdraws the token, finishes nothing more.
    pub fn stop(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if let Err(e) = self.session.close() {
            tracing::warn!(worker = %self.id, "closing the session: {e}");
        }
    }
}

/// The largest batch a worker may be told to make.
pub const MAX_BATCH: usize = 64;

/// A decoded packet waiting for the model.
struct Received {
    key: String,
    bytes: usize,
    message: Message,
}

/// Starts worker `id` with its own session from `zenoh_config`, with the default settings.
pub fn spawn(
    id: &str,
    zenoh_config: avery_mesh::Config,
    model: Arc<AveryModel>,
) -> Result<WorkerHandle, Error> {
    spawn_with(WorkerConfig::new(id), zenoh_config, model)
}

/// Starts a worker with `config`.
pub fn spawn_with(
    config: WorkerConfig,
    zenoh_config: avery_mesh::Config,
    model: Arc<AveryModel>,
) -> Result<WorkerHandle, Error> {
    let id = config.id.as_str();
    keys::check_id("worker", id).map_err(|e| Error::Config(e.to_string()))?;
    if config.queue == 0 {
        return Err(Error::Config(
            "the queue must hold at least one packet".into(),
        ));
    }
    if config.max_batch == 0 || config.max_batch > MAX_BATCH {
        return Err(Error::Config(format!(
            "a batch holds 1 to {MAX_BATCH} packets, not {}",
            config.max_batch
        )));
    }
    if config.batch_wait > Duration::from_secs(1) {
        return Err(Error::Config(format!(
            "a batch waits at most 1 s for its packets, not {:?}",
            config.batch_wait
        )));
    }
    let session = avery_mesh::open(zenoh_config)?;
    let stats = Arc::new(WorkerStats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let (inbox, rx) = Inbox::<Received>::bounded(config.queue);
    let mut subscribers = Vec::new();
    let logs = Arc::new(Logs::default());
    for key in keys::work_for(id) {
        let (inbox, stats, logs, session, me) = (
            inbox.clone(),
            stats.clone(),
            logs.clone(),
            session.clone(),
            id.to_string(),
        );
        let sub = session
            .clone()
            .subscribe(&key, move |sample| {
                let key = sample.key().to_string();
                let bytes = sample.payload();
                let message = match avery_protocol::decode(bytes) {
                    Ok(m @ (Message::Context(_) | Message::Insight(_))) => m,
                    Ok(other) => return refuse(&stats, &logs, &key, bytes.len(), &format!("a {} message on a work key", message_kind(&other))),
                    Err(e) => return refuse(&stats, &logs, &key, bytes.len(), &e.to_string()),
                };
                stats.queue_depth.fetch_add(1, Ordering::SeqCst);
                let Some(Received { message, .. }) = inbox.offer_or_return(Received { key: key.clone(), bytes: bytes.len(), message }) else { return };
                stats.queue_depth.fetch_sub(1, Ordering::SeqCst);
                // Full: say so to the drone, which hands the packet to another worker at once.
                let n = stats.busy_refusals.fetch_add(1, Ordering::Relaxed) + 1;
                let depth = stats.queue_depth.load(Ordering::SeqCst) as u32;
                if let Some((uav, intent, packet_id)) = work_of(&message) {
                    let busy = Busy { uav: uav.to_string(), packet_id, worker: me.clone(), queue_depth: depth, at_ms: avery_mesh::now_ms() };
                    if let Ok(bytes) = avery_protocol::encode(&Message::Busy(busy)) {
                        // Never block Zenoh's receive thread: a lost reply costs the drone its deadline, no more.
                        let _ = session.put(&keys::answer(uav, intent, &me), bytes, Stream::Busy);
                    }
                }
                if let Some(held) = logs.busy.admit() {
                    tracing::warn!(worker = %me, busy_refusals = n, "queue full ({depth} waiting): refused a packet on {key} with a busy reply ({held} more since the last line)");
                }
            })?;
        subscribers.push(sub);
    }
    // The token goes last: a drone that sees it can already reach the subscriptions above.
    let token = session.declare_alive(&keys::alive_worker(id))?;
    let batching = (config.max_batch, config.batch_wait);
    let thread = {
        let (session, stop, stats, id) =
            (session.clone(), stop.clone(), stats.clone(), id.to_string());
        std::thread::Builder::new()
            .name(format!("worker-{id}"))
            .spawn(move || {
                let _keep = (subscribers, token);
                serve(&session, &id, &model, &rx, &stats, &logs, &stop, &batching);
            })
            .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
    };
    tracing::info!(worker = %id, queue = config.queue, max_batch = config.max_batch, batch_wait = ?config.batch_wait, "worker up");
    Ok(WorkerHandle {
        id: id.to_string(),
        stop,
        thread: Some(thread),
        stats,
        session,
    })
}

/// One log line a second per kind of trouble, with a count of the rest.
#[derive(Debug)]
struct Logs {
    refused: LogLimit,
    busy: LogLimit,
    expired: LogLimit,
}

impl Default for Logs {
    fn default() -> Self {
        Self {
            refused: LogLimit::per_second(),
            busy: LogLimit::per_second(),
            expired: LogLimit::per_second(),
        }
    }
}

fn refuse(stats: &WorkerStats, logs: &Logs, key: &str, bytes: usize, why: &str) {
    let n = stats.malformed.fetch_add(1, Ordering::Relaxed) + 1;
    if let Some(held) = logs.refused.admit() {
        tracing::warn!(refused = n, "refused a packet on {key} ({bytes} bytes): {why} ({held} more refused since the last line)");
    }
}

/// The drone, intent and packet id of a work packet.
fn work_of(m: &Message) -> Option<(&str, &str, u64)> {
    match m {
        Message::Context(p) => Some((&p.uav, p.intent_id.as_deref()?, p.packet_id)),
        Message::Insight(p) => Some((&p.uav, &p.intent_id, p.packet_id)),
        _ => None,
    }
}

fn deadline_of(m: &Message) -> Option<u64> {
    match m {
        Message::Context(p) => p.deadline_ms,
        Message::Insight(p) => p.deadline_ms,
        _ => None,
    }
}

#[allow(clippy::too_many_arguments)]
fn serve(
    session: &Mesh,
    id: &str,
    model: &AveryModel,
    rx: &Receiver<Received>,
    stats: &WorkerStats,
    logs: &Logs,
    stop: &AtomicBool,
    &(max_batch, batch_wait): &(usize, Duration),
) {
    let mut next_status = Instant::now();
    let mut busy = Duration::ZERO;
    let mut window_start = Instant::now();
    let mut recent_ms: VecDeque<f32> = VecDeque::new();
    // Context packets that came while a batch was being gathered: next, in order.
    let mut held: VecDeque<Received> = VecDeque::new();
    // The status goes out once a second on one key: one publisher for all of them.
    let status_publisher = session.publisher(&keys::worker_status(id), Stream::Telemetry);
    if let Err(e) = &status_publisher {
        tracing::warn!(worker = %id, "no status publisher, so no status: {e}");
    }
    let expired = |key: &str, when: &str| {
        let n = stats.expired.fetch_add(1, Ordering::Relaxed) + 1;
        if let Some(held) = logs.expired.admit() {
            tracing::warn!(worker = %id, expired = n, "dropped a packet on {key} {when} its deadline: the drone has re-sent it ({held} more since the last line)");
        }
    };
    // Past its deadline the drone has handed the packet to another worker: answering it
    // too would only make a duplicate (a worker that was stopped, or fell far behind).
    let live = |r: &Received| {
        let past = deadline_of(&r.message).is_some_and(|d| avery_mesh::now_ms() > d);
        if past {
            expired(&r.key, "past");
        }
        !past
    };
    let take = |timeout: Duration| -> Result<Received, RecvTimeoutError> {
        let r = rx.recv_timeout(timeout)?;
        stats.queue_depth.fetch_sub(1, Ordering::SeqCst);
        Ok(r)
    };
    let publish = |key: &str,
                   bytes: usize,
                   deadline: Option<u64>,
                   result: Result<Answer, PacketError>| match result {
        Ok(_) if deadline.is_some_and(|d| avery_mesh::now_ms() > d) => {
            expired(key, "finished after")
        }
        Ok(answer) => {
            let key = keys::answer(&answer.uav, &answer.intent_id, &answer.worker);
            match avery_protocol::encode(&Message::Answer(answer)) {
                Ok(bytes) => match session.put(&key, bytes, Stream::Answer) {
                    Ok(()) => {
                        stats.processed.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => tracing::error!(worker = %id, "publishing the answer on {key}: {e}"),
                },
                Err(e) => tracing::error!(worker = %id, "encoding the answer: {e}"),
            }
        }
        Err(e) => refuse(stats, logs, key, bytes, &e.to_string()),
    };
    while !stop.load(Ordering::Relaxed) {
        if Instant::now() >= next_status {
            let elapsed = window_start.elapsed().as_secs_f32().max(1e-3);
            let mut sorted: Vec<f32> = recent_ms.iter().copied().collect();
            sorted.sort_by(f32::total_cmp);
            let status = WorkerStatus {
                worker: id.to_string(),
                at_ms: avery_mesh::now_ms(),
                processed: stats.processed.load(Ordering::Relaxed),
                malformed: stats.malformed.load(Ordering::Relaxed),
                queue_depth: stats.queue_depth.load(Ordering::SeqCst) as u32,
                busy: (busy.as_secs_f32() / elapsed).min(1.0),
                server_ms: sorted.get(sorted.len() / 2).copied().unwrap_or(0.0),
                busy_refusals: stats.busy_refusals.load(Ordering::Relaxed),
                expired: stats.expired.load(Ordering::Relaxed),
            };
            if let (Ok(publisher), Ok(bytes)) = (
                &status_publisher,
                avery_protocol::encode(&Message::WorkerStatus(status)),
            ) {
                let _ = publisher.put(bytes);
            }
            next_status = Instant::now() + Duration::from_secs(1);
            window_start = Instant::now();
            busy = Duration::ZERO;
        }
        let received = match held
            .pop_front()
            .map(Ok)
            .unwrap_or_else(|| take(Duration::from_millis(50)))
        {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        if !live(&received) {
            continue;
        }
        // An Insight packet gathers the Insight packets waiting, or coming within the batch's
        // wait, up to the batch's size; a Context packet met meanwhile waits its turn.
        let mut batch = vec![received];
        if max_batch > 1 && matches!(batch[0].message, Message::Insight(_)) {
            let until = Instant::now() + batch_wait;
            while batch.len() < max_batch {
                let Ok(r) = take(until.saturating_duration_since(Instant::now())) else {
                    break;
                };
                if !live(&r) {
                    continue;
                }
                match r.message {
                    Message::Insight(_) => batch.push(r),
                    _ => held.push_back(r),
                }
            }
        }
        let started = Instant::now();
        let n = batch.len();
        stats.calls.fetch_add(1, Ordering::Relaxed);
        stats.call_packets.fetch_add(n as u64, Ordering::Relaxed);
        if n == 1 {
            let r = batch.pop().expect("one packet");
            let deadline = deadline_of(&r.message);
            let result = answer_message(model, id, &r.key, r.message);
            publish(&r.key, r.bytes, deadline, result);
        } else {
            for (r, result) in batch.iter().zip(answer_insight_batch(model, id, &batch)) {
                publish(&r.key, r.bytes, deadline_of(&r.message), result);
            }
        }
        let spent = started.elapsed();
        stats.batch_sizes.0.observe(n as f64);
        for _ in 0..n {
            stats.server_seconds.0.observe(spent.as_secs_f64());
            if recent_ms.len() == 64 {
                recent_ms.pop_front();
            }
            recent_ms.push_back(spent.as_secs_f32() * 1e3);
        }
        stats
            .busy_ns
            .fetch_add(spent.as_nanos() as u64, Ordering::Relaxed);
        busy += spent;
    }
    tracing::info!(worker = %id, "worker stopped");
}

/// A stable answer id for one packet (a re-sent packet gets the same id, so consumers can
/// drop the duplicate).
pub fn answer_id(uav: &str, intent: &str, packet_id: u64) -> String {
    // FNV-1a: stable across builds and platforms.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in uav
        .bytes()
        .chain([0])
        .chain(intent.bytes())
        .chain([0])
        .chain(packet_id.to_le_bytes())
    {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("a{h:016x}")
}

/// Finishes the model on one received packet: the answer to publish, or why not.
pub fn answer(
    model: &AveryModel,
    worker: &str,
    key: &str,
    bytes: &[u8],
) -> Result<Answer, PacketError> {
    answer_message(model, worker, key, avery_protocol::decode(bytes)?)
}

/// [`answer`] on a decoded message.
pub fn answer_message(
    model: &AveryModel,
    worker: &str,
    key: &str,
    message: Message,
) -> Result<Answer, PacketError> {
    let started = Instant::now();
    let key_uav = keys::uav_of(key);
    let (uav, intent_id, frame_id, packet_id, tier, captured_at_ms, body, preview, position) =
        match message {
            Message::Context(p) => {
                check_sender(&key_uav, &p.uav)?;
                let body = context_answer(model, &p)?;
                let intent = p.intent_id.clone().ok_or_else(|| {
                    PacketError::Unexpected(
                        "a Context packet with no question was addressed to a worker".into(),
                    )
                })?;
                (
                    p.uav,
                    intent,
                    p.frame_id,
                    p.packet_id,
                    None,
                    p.captured_at_ms,
                    body,
                    p.preview_jpeg,
                    p.position,
                )
            }
            Message::Insight(p) => {
                check_sender(&key_uav, &p.uav)?;
                let body = insight_answer(model, &p)?;
                (
                    p.uav,
                    p.intent_id,
                    p.frame_id,
                    p.packet_id,
                    Some(p.tier),
                    p.captured_at_ms,
                    body,
                    p.preview_jpeg,
                    p.position,
                )
            }
            other => {
                return Err(PacketError::Unexpected(format!(
                    "a {} message on a work key",
                    message_kind(&other)
                )))
            }
        };
    Ok(Answer {
        id: answer_id(&uav, &intent_id, packet_id),
        uav,
        intent_id,
        frame_id,
        worker: worker.to_string(),
        tier,
        body,
        captured_at_ms,
        answered_at_ms: avery_mesh::now_ms(),
        server_ms: started.elapsed().as_secs_f32() * 1e3,
        preview_jpeg: preview,
        packet_id,
        position,
    })
}

/// [`answer`] on several work packets, Insight ones finished in one batch as a batching worker
/// does (`WorkerConfig::max_batch`); answer `i` is `items[i]`'s (key, bytes), and a packet
/// that fails fails alone.
pub fn answer_batch(
    model: &AveryModel,
    worker: &str,
    items: &[(&str, &[u8])],
) -> Vec<Result<Answer, PacketError>> {
    let mut out: Vec<Option<Result<Answer, PacketError>>> = Vec::with_capacity(items.len());
    let mut insight = Vec::new();
    let mut slots = Vec::new();
    for (i, (key, bytes)) in items.iter().enumerate() {
        match avery_protocol::decode(bytes) {
            Ok(message @ Message::Insight(_)) => {
                insight.push(Received {
                    key: key.to_string(),
                    bytes: bytes.len(),
                    message,
                });
                slots.push(i);
                out.push(None);
            }
            Ok(message) => out.push(Some(answer_message(model, worker, key, message))),
            Err(e) => out.push(Some(Err(e.into()))),
        }
    }
    for (i, a) in slots
        .into_iter()
        .zip(answer_insight_batch(model, worker, &insight))
    {
        out[i] = Some(a);
    }
    out.into_iter()
        .map(|a| a.expect("every item answered"))
        .collect()
}

/// [`answer_message`] on Insight packets finished in one batch
/// ([`AveryModel::finish_insight_batch`]): answer `i` is `batch[i]`'s, and a packet that fails
/// fails alone. Each answer's `server_ms` is the batch's.
fn answer_insight_batch(
    model: &AveryModel,
    worker: &str,
    batch: &[Received],
) -> Vec<Result<Answer, PacketError>> {
    let started = Instant::now();
    let prepared: Vec<Result<_, PacketError>> = batch
        .iter()
        .map(|r| {
            let Message::Insight(p) = &r.message else {
                return Err(PacketError::Unexpected(
                    "a batch holds Insight packets".into(),
                ));
            };
            check_sender(&keys::uav_of(&r.key), &p.uav)?;
            let latent = avery_packets::latent_from_packet(model, p)?;
            let features = avery_packets::features_from_wire(model, &p.features, model.device())?;
            Ok((p, latent, features))
        })
        .collect();
    let ready: Vec<usize> = (0..batch.len()).filter(|&i| prepared[i].is_ok()).collect();
    let items: Vec<avery_model::InsightItem> = ready
        .iter()
        .map(|&i| {
            let (p, latent, features) = prepared[i].as_ref().expect("ready");
            avery_model::InsightItem {
                latent,
                tier: &p.tier,
                prompt: &p.prompt,
                context: features,
            }
        })
        .collect();
    let mut finished = model.finish_insight_batch(&items).into_iter();
    let mut answers = Vec::with_capacity(batch.len());
    for r in prepared {
        let answer = r.and_then(|(p, _, _)| {
            let (mask, reply) = finished
                .next()
                .ok_or_else(|| PacketError::Unexpected("the batch lost a packet".into()))??;
            let mask = MaskRle::encode(mask.width as u32, mask.height as u32, &mask.mask)?;
            Ok(Answer {
                id: answer_id(&p.uav, &p.intent_id, p.packet_id),
                uav: p.uav.clone(),
                intent_id: p.intent_id.clone(),
                frame_id: p.frame_id,
                worker: worker.to_string(),
                tier: Some(p.tier.clone()),
                body: AnswerBody::Mask {
                    text: reply.text,
                    mask,
                },
                captured_at_ms: p.captured_at_ms,
                answered_at_ms: avery_mesh::now_ms(),
                server_ms: started.elapsed().as_secs_f32() * 1e3,
                preview_jpeg: p.preview_jpeg.clone(),
                packet_id: p.packet_id,
                position: p.position,
            })
        });
        answers.push(answer);
    }
    answers
}

fn check_sender(key_uav: &Option<String>, packet_uav: &str) -> Result<(), PacketError> {
    match key_uav {
        Some(k) if k == packet_uav => Ok(()),
        _ => Err(PacketError::Unexpected(format!(
            "packet from {packet_uav:?} on a key of {key_uav:?}"
        ))),
    }
}

fn message_kind(m: &Message) -> &'static str {
    match m {
        Message::Intent(_) => "intent",
        Message::Context(_) => "Context",
        Message::Insight(_) => "Insight",
        Message::Answer(_) => "answer",
        Message::Telemetry(_) => "telemetry",
        Message::WorkerStatus(_) => "worker status",
        Message::Busy(_) => "busy reply",
    }
}

fn context_answer(model: &AveryModel, p: &ContextPacket) -> Result<AnswerBody, PacketError> {
    let prompt = p
        .prompt
        .as_deref()
        .ok_or_else(|| PacketError::Unexpected("a Context packet with no question".into()))?;
    let features = avery_packets::features_from_wire(model, &p.features, model.device())?;
    Ok(AnswerBody::Text(model.answer(prompt, &features)?.text))
}

/// The server half of the split on one Insight packet: the mask and the model's reply.
pub fn insight_mask(
    model: &AveryModel,
    p: &InsightPacket,
) -> Result<(avery_model::MaskPrediction, String), PacketError> {
    let latent = avery_packets::latent_from_packet(model, p)?;
    let features = avery_packets::features_from_wire(model, &p.features, model.device())?;
    let embedding = model.insight_tail(&latent, &p.tier)?;
    let (mask, reply) = model.segment(&p.prompt, &features, &embedding)?;
    Ok((mask, reply.text))
}

fn insight_answer(model: &AveryModel, p: &InsightPacket) -> Result<AnswerBody, PacketError> {
    let (mask, text) = insight_mask(model, p)?;
    let mask = MaskRle::encode(mask.width as u32, mask.height as u32, &mask.mask)?;
    Ok(AnswerBody::Mask { text, mask })
}
