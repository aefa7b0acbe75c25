//! The tail worker: stateless, start as many as you like. It subscribes to the packets drones
//! address to it (`avery/v1/uav/*/{context,insight}/{worker}`), finishes the split model (the
//! encoder's tail after the bottleneck, the reasoner, the mask decoder) and publishes a text or
//! mask answer on `avery/v1/answer/{uav}/{intent}`. Its liveliness token, declared after its
//! subscriptions, is how drones learn it can take work. Malformed packets are counted, logged
//! and skipped: one bad packet never stops a worker.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avery_mesh::zenoh::{Session, Wait};
use avery_mesh::{Inbox, LogLimit, Stream};
use avery_model::AveryModel;
use avery_protocol::{keys, Answer, AnswerBody, ContextPacket, InsightPacket, MaskRle, Message, WorkerStatus};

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
    /// Packets dropped because the queue was full.
    pub dropped: AtomicU64,
    /// Packets waiting.
    pub queue_depth: AtomicUsize,
}

/// A running worker.
pub struct WorkerHandle {
    id: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    stats: Arc<WorkerStats>,
    session: Session,
}

impl WorkerHandle {
    /// The worker id.
    pub fn id(&self) -> &str {
        &self.id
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
        if let Err(e) = self.session.close().wait() {
            tracing::warn!(worker = %self.id, "closing the session: {e}");
        }
    }
}

struct Received {
    key: String,
    bytes: Vec<u8>,
}

/// Starts worker `id` with its own session from `zenoh_config`.
pub fn spawn(id: &str, zenoh_config: avery_mesh::zenoh::Config, model: Arc<AveryModel>) -> Result<WorkerHandle, Error> {
    keys::check_id("worker", id).map_err(|e| Error::Config(e.to_string()))?;
    let session = avery_mesh::open(zenoh_config)?;
    let stats = Arc::new(WorkerStats::default());
    let stop = Arc::new(AtomicBool::new(false));
    // Drones keep at most a few packets in flight per worker; the bound is a safety net.
    let (inbox, rx) = Inbox::<Received>::bounded(256);
    let mut subscribers = Vec::new();
    let dropped_log = Arc::new(LogLimit::per_second());
    for key in keys::work_for(id) {
        let (inbox, stats, log) = (inbox.clone(), stats.clone(), dropped_log.clone());
        let sub = session
            .declare_subscriber(key)
            .callback(move |sample| {
                stats.queue_depth.fetch_add(1, Ordering::SeqCst);
                if !inbox.offer(Received { key: sample.key_expr().to_string(), bytes: sample.payload().to_bytes().into_owned() }) {
                    stats.queue_depth.fetch_sub(1, Ordering::SeqCst);
                    stats.dropped.fetch_add(1, Ordering::Relaxed);
                    if let Some(held) = log.admit() {
                        tracing::error!("worker queue full: dropped a packet on {} ({held} more dropped since the last line)", sample.key_expr());
                    }
                }
            })
            .wait()
            .map_err(|e| avery_mesh::Error::Zenoh(e.to_string()))?;
        subscribers.push(sub);
    }
    // The token goes last: a drone that sees it can already reach the subscriptions above.
    let token = session.liveliness().declare_token(keys::alive_worker(id)).wait().map_err(|e| avery_mesh::Error::Zenoh(e.to_string()))?;
    let thread = {
        let (session, stop, stats, id) = (session.clone(), stop.clone(), stats.clone(), id.to_string());
        std::thread::Builder::new()
            .name(format!("worker-{id}"))
            .spawn(move || {
                let _keep = (subscribers, token);
                serve(&session, &id, &model, &rx, &stats, &stop);
            })
            .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
    };
    tracing::info!(worker = %id, "worker up");
    Ok(WorkerHandle { id: id.to_string(), stop, thread: Some(thread), stats, session })
}

fn serve(session: &Session, id: &str, model: &AveryModel, rx: &Receiver<Received>, stats: &WorkerStats, stop: &AtomicBool) {
    let mut next_status = Instant::now();
    let mut busy = Duration::ZERO;
    let mut window_start = Instant::now();
    let mut recent_ms: VecDeque<f32> = VecDeque::new();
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
            };
            if let Ok(bytes) = avery_protocol::encode(&Message::WorkerStatus(status)) {
                let _ = avery_mesh::put(session, &keys::worker_status(id), bytes, Stream::Telemetry);
            }
            next_status = Instant::now() + Duration::from_secs(1);
            window_start = Instant::now();
            busy = Duration::ZERO;
        }
        let received = match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        stats.queue_depth.fetch_sub(1, Ordering::SeqCst);
        let started = Instant::now();
        match answer(model, id, &received.key, &received.bytes) {
            Ok(answer) => {
                let key = keys::answer(&answer.uav, &answer.intent_id, &answer.worker);
                match avery_protocol::encode(&Message::Answer(answer)) {
                    Ok(bytes) => match avery_mesh::put(session, &key, bytes, Stream::Answer) {
                        Ok(()) => {
                            stats.processed.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => tracing::error!(worker = %id, "publishing the answer on {key}: {e}"),
                    },
                    Err(e) => tracing::error!(worker = %id, "encoding the answer: {e}"),
                }
            }
            Err(e) => {
                let n = stats.malformed.fetch_add(1, Ordering::Relaxed) + 1;
                // Every refusal is counted; the log stays readable under a flood of garbage.
                if n <= 20 || n.is_power_of_two() {
                    tracing::warn!(worker = %id, refused = n, "refused a packet on {} ({} bytes): {e}", received.key, received.bytes.len());
                }
            }
        }
        let spent = started.elapsed();
        busy += spent;
        if recent_ms.len() == 64 {
            recent_ms.pop_front();
        }
        recent_ms.push_back(spent.as_secs_f32() * 1e3);
    }
    tracing::info!(worker = %id, "worker stopped");
}

/// A stable answer id for one packet (a re-sent packet gets the same id, so consumers can
/// drop the duplicate).
pub fn answer_id(uav: &str, intent: &str, frame_id: u64) -> String {
    // FNV-1a: stable across builds and platforms.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in uav.bytes().chain([0]).chain(intent.bytes()).chain([0]).chain(frame_id.to_le_bytes()) {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("a{h:016x}")
}

/// Finishes the model on one received packet: the answer to publish, or why not.
pub fn answer(model: &AveryModel, worker: &str, key: &str, bytes: &[u8]) -> Result<Answer, PacketError> {
    let started = Instant::now();
    let message = avery_protocol::decode(bytes)?;
    let key_uav = keys::id_after(key, &format!("{}/uav", keys::ROOT));
    let (uav, intent_id, frame_id, tier, captured_at_ms, body, preview) = match message {
        Message::Context(p) => {
            check_sender(&key_uav, &p.uav)?;
            let body = context_answer(model, &p)?;
            let intent = p.intent_id.clone().ok_or_else(|| PacketError::Unexpected("a Context packet with no question was addressed to a worker".into()))?;
            (p.uav, intent, p.frame_id, None, p.captured_at_ms, body, p.preview_jpeg)
        }
        Message::Insight(p) => {
            check_sender(&key_uav, &p.uav)?;
            let body = insight_answer(model, &p)?;
            (p.uav, p.intent_id, p.frame_id, Some(p.tier), p.captured_at_ms, body, p.preview_jpeg)
        }
        other => return Err(PacketError::Unexpected(format!("a {} message on a work key", message_kind(&other)))),
    };
    Ok(Answer {
        id: answer_id(&uav, &intent_id, frame_id),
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
    })
}

fn check_sender(key_uav: &Option<String>, packet_uav: &str) -> Result<(), PacketError> {
    match key_uav {
        Some(k) if k == packet_uav => Ok(()),
        _ => Err(PacketError::Unexpected(format!("packet from {packet_uav:?} on a key of {key_uav:?}"))),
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
    }
}

fn context_answer(model: &AveryModel, p: &ContextPacket) -> Result<AnswerBody, PacketError> {
    let prompt = p.prompt.as_deref().ok_or_else(|| PacketError::Unexpected("a Context packet with no question".into()))?;
    let features = avery_packets::features_from_wire(model, &p.features, model.device())?;
    Ok(AnswerBody::Text(model.answer(prompt, &features)?.text))
}

/// The server half of the split on one Insight packet: the mask and the model's reply.
pub fn insight_mask(model: &AveryModel, p: &InsightPacket) -> Result<(avery_model::MaskPrediction, String), PacketError> {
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
