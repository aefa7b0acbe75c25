//! The versioned envelope and strict, bounded decoding.

use serde::{Deserialize, Serialize};

use crate::messages::{
    Answer, AnswerBody, Busy, ContextFeatures, ContextPacket, GeoPoint, InsightPacket, Intent,
    Telemetry, WorkerStatus,
};
use crate::tensor::MaskRle;
use crate::{keys, Error};

/// Version of the envelope and of every message layout in it (4: the Insight latent range-coded
/// under a context model, `crate::latent`; 3 sent it zstd-compressed; 5 added the operator; 6
/// packet ids, deadlines, [`Busy`] and refusal counters; 7 positions, heading and battery).
pub const VERSION: u16 = 7;

/// Anything that travels on the mesh.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Message {
    /// An operator intent.
    Intent(Intent),
    /// A Context packet.
    Context(ContextPacket),
    /// An Insight packet.
    Insight(InsightPacket),
    /// An answer.
    Answer(Answer),
    /// Telemetry.
    Telemetry(Telemetry),
    /// A worker's load.
    WorkerStatus(WorkerStatus),
    /// A worker's refusal of one packet for want of room.
    Busy(Busy),
}

#[derive(Serialize, Deserialize)]
struct Envelope<M> {
    version: u16,
    message: M,
}

/// Encodes a message in the current envelope.
pub fn encode(message: &Message) -> Result<Vec<u8>, Error> {
    let bytes = postcard::to_stdvec(&Envelope {
        version: VERSION,
        message,
    })
    .map_err(|e| Error::Encode(e.to_string()))?;
    if bytes.len() > crate::MAX_MESSAGE_BYTES {
        return Err(Error::TooLarge {
            what: "message",
            limit: crate::MAX_MESSAGE_BYTES,
        });
    }
    Ok(bytes)
}

/// Decodes and validates a message: size cap first, then version, then layout, then content.
pub fn decode(bytes: &[u8]) -> Result<Message, Error> {
    check_size(bytes)?;
    let (version, _) =
        postcard::take_from_bytes::<u16>(bytes).map_err(|e| Error::Decode(e.to_string()))?;
    if version != VERSION {
        return Err(Error::Version {
            got: version,
            expected: VERSION,
        });
    }
    let envelope: Envelope<Message> =
        postcard::from_bytes(bytes).map_err(|e| Error::Decode(e.to_string()))?;
    validate(&envelope.message)?;
    Ok(envelope.message)
}

/// Decodes an answer as a store keeps it: the current envelope, or a version-6 answer (from
/// before positions) read as one with no position, so an upgrade loses no stored answers.
pub fn decode_stored_answer(bytes: &[u8]) -> Result<Answer, Error> {
    check_size(bytes)?;
    let (version, rest) =
        postcard::take_from_bytes::<u16>(bytes).map_err(|e| Error::Decode(e.to_string()))?;
    let message = match version {
        VERSION => decode(bytes)?,
        6 => {
            // Postcard writes an enum's variant as its index; 3 is `Message::Answer`.
            let (variant, rest) =
                postcard::take_from_bytes::<u32>(rest).map_err(|e| Error::Decode(e.to_string()))?;
            if variant != 3 {
                return Err(Error::Content(format!(
                    "a version-6 message of variant {variant}, not an answer"
                )));
            }
            let old: AnswerV6 =
                postcard::from_bytes(rest).map_err(|e| Error::Decode(e.to_string()))?;
            let message = Message::Answer(old.into());
            validate(&message)?;
            message
        }
        got => {
            return Err(Error::Version {
                got,
                expected: VERSION,
            })
        }
    };
    match message {
        Message::Answer(a) => Ok(a),
        _ => Err(Error::Content(
            "a stored message that is not an answer".into(),
        )),
    }
}

fn check_size(bytes: &[u8]) -> Result<(), Error> {
    if bytes.len() > crate::MAX_MESSAGE_BYTES {
        return Err(Error::TooLarge {
            what: "message",
            limit: crate::MAX_MESSAGE_BYTES,
        });
    }
    Ok(())
}

/// [`Answer`] as version 6 laid it out.
#[derive(Deserialize)]
struct AnswerV6 {
    id: String,
    uav: String,
    intent_id: String,
    frame_id: u64,
    worker: String,
    tier: Option<String>,
    body: AnswerBodyV6,
    captured_at_ms: u64,
    answered_at_ms: u64,
    server_ms: f32,
    preview_jpeg: Option<Vec<u8>>,
    packet_id: u64,
}

#[derive(Deserialize)]
enum AnswerBodyV6 {
    Text(String),
    Mask { text: String, mask: MaskRle },
}

impl From<AnswerV6> for Answer {
    fn from(a: AnswerV6) -> Self {
        Answer {
            id: a.id,
            uav: a.uav,
            intent_id: a.intent_id,
            frame_id: a.frame_id,
            worker: a.worker,
            tier: a.tier,
            body: match a.body {
                AnswerBodyV6::Text(t) => AnswerBody::Text(t),
                AnswerBodyV6::Mask { text, mask } => AnswerBody::Mask { text, mask },
            },
            captured_at_ms: a.captured_at_ms,
            answered_at_ms: a.answered_at_ms,
            server_ms: a.server_ms,
            preview_jpeg: a.preview_jpeg,
            packet_id: a.packet_id,
            position: None,
        }
    }
}

/// Decompresses a zstd frame that must hold exactly `expected` bytes (never more is allocated).
pub fn decompress_exact(frame: &[u8], expected: usize) -> Result<Vec<u8>, Error> {
    let out =
        zstd::bulk::decompress(frame, expected).map_err(|e| Error::Compression(e.to_string()))?;
    if out.len() != expected {
        return Err(Error::Shape(format!(
            "{} bytes after decompression, expected {expected}",
            out.len()
        )));
    }
    Ok(out)
}

/// Decompresses a zstd frame of at most `limit` bytes.
pub fn decompress_bounded(frame: &[u8], limit: usize) -> Result<Vec<u8>, Error> {
    zstd::bulk::decompress(frame, limit)
        .map_err(|e| Error::Compression(format!("{e} (limit {limit} bytes)")))
}

fn check_features(f: &ContextFeatures) -> Result<(), Error> {
    if f.pooled.shape.len() != 1 || f.tokens.shape.len() != 2 {
        return Err(Error::Shape(format!(
            "context features: pooled {:?}, tokens {:?}",
            f.pooled.shape, f.tokens.shape
        )));
    }
    f.pooled.check()?;
    f.tokens.check()?;
    Ok(())
}

fn check_preview(p: &Option<Vec<u8>>) -> Result<(), Error> {
    match p {
        Some(p) if p.len() > crate::MAX_PREVIEW_BYTES => Err(Error::TooLarge {
            what: "preview",
            limit: crate::MAX_PREVIEW_BYTES,
        }),
        _ => Ok(()),
    }
}

fn check_text(what: &'static str, s: &str) -> Result<(), Error> {
    if s.len() > crate::MAX_TEXT_BYTES {
        return Err(Error::TooLarge {
            what,
            limit: crate::MAX_TEXT_BYTES,
        });
    }
    Ok(())
}

fn check_position(p: &Option<GeoPoint>) -> Result<(), Error> {
    let Some(p) = p else { return Ok(()) };
    if !(p.lat_deg.is_finite() && (-90.0..=90.0).contains(&p.lat_deg)) {
        return Err(Error::Content(format!(
            "latitude {} must be in [-90, 90]",
            p.lat_deg
        )));
    }
    if !(p.lon_deg.is_finite() && (-180.0..=180.0).contains(&p.lon_deg)) {
        return Err(Error::Content(format!(
            "longitude {} must be in [-180, 180]",
            p.lon_deg
        )));
    }
    check_range("alt_m", Some(p.alt_m), -1.0e5, 1.0e5)
}

fn check_range(what: &str, v: Option<f32>, lo: f32, hi: f32) -> Result<(), Error> {
    match v {
        Some(x) if !(x.is_finite() && (lo..=hi).contains(&x)) => Err(Error::Content(format!(
            "{what} {x} must be in [{lo}, {hi}]"
        ))),
        _ => Ok(()),
    }
}

fn validate(m: &Message) -> Result<(), Error> {
    match m {
        Message::Intent(i) => {
            keys::check_id("intent", &i.id)?;
            keys::check_id("operator", &i.operator)?;
            i.target.check()?;
            check_text("prompt", &i.prompt)?;
            if i.prompt.trim().is_empty() {
                return Err(Error::Content("empty prompt".into()));
            }
            if !(i.min_rate_pps.is_finite() && i.min_rate_pps >= 0.0) {
                return Err(Error::Content(format!(
                    "min_rate_pps {} must be a finite number >= 0",
                    i.min_rate_pps
                )));
            }
            if let Some(q) = i.min_fidelity {
                if !(0.0..=1.0).contains(&q) {
                    return Err(Error::Content(format!(
                        "min_fidelity {q} must be in [0, 1]"
                    )));
                }
            }
            if let Some(d) = i.duration_s {
                if !(d.is_finite() && d > 0.0) {
                    return Err(Error::Content(format!(
                        "duration_s {d} must be a finite number > 0"
                    )));
                }
            }
        }
        Message::Context(c) => {
            keys::check_id("uav", &c.uav)?;
            if let Some(id) = &c.intent_id {
                keys::check_id("intent", id)?;
            }
            if let Some(p) = &c.prompt {
                check_text("prompt", p)?;
            }
            check_features(&c.features)?;
            check_preview(&c.preview_jpeg)?;
            check_position(&c.position)?;
        }
        Message::Insight(p) => {
            keys::check_id("uav", &p.uav)?;
            keys::check_id("intent", &p.intent_id)?;
            keys::check_id("tier", &p.tier)?;
            check_text("prompt", &p.prompt)?;
            check_features(&p.features)?;
            check_preview(&p.preview_jpeg)?;
            check_position(&p.position)?;
            if p.latent_coded.is_empty() {
                return Err(Error::Content("empty latent".into()));
            }
        }
        Message::Answer(a) => {
            keys::check_id("answer", &a.id)?;
            keys::check_id("uav", &a.uav)?;
            keys::check_id("intent", &a.intent_id)?;
            keys::check_id("worker", &a.worker)?;
            check_preview(&a.preview_jpeg)?;
            check_position(&a.position)?;
            match &a.body {
                AnswerBody::Text(t) => check_text("answer text", t)?,
                AnswerBody::Mask { text, mask } => {
                    check_text("answer text", text)?;
                    mask.decode()?;
                }
            }
        }
        Message::Telemetry(t) => {
            keys::check_id("uav", &t.uav)?;
            keys::check_id("group", &t.group)?;
            check_position(&t.position)?;
            check_range("heading_deg", t.heading_deg, 0.0, 360.0)?;
            check_range("battery_percent", t.battery_percent, 0.0, 100.0)?;
            check_range("battery_v", t.battery_v, 0.0, 1000.0)?;
        }
        Message::WorkerStatus(w) => keys::check_id("worker", &w.worker)?,
        Message::Busy(b) => {
            keys::check_id("uav", &b.uav)?;
            keys::check_id("worker", &b.worker)?;
        }
    }
    Ok(())
}

impl InsightPacket {
    /// The latent's raw `QP` bytes (`avery_model::QuantizedLatent::to_bytes`), decoded with the
    /// size cap checked against the header before any work.
    pub fn latent_bytes(&self) -> Result<Vec<u8>, Error> {
        self.latent_bytes_within(crate::MAX_LATENT_BYTES)
    }

    /// [`Self::latent_bytes`], refusing before any work a latent whose raw bytes would pass
    /// `limit` (a worker knows its tier's size, so a forged header costs it nothing).
    pub fn latent_bytes_within(&self, limit: usize) -> Result<Vec<u8>, Error> {
        crate::latent::decode(&self.latent_coded, limit.min(crate::MAX_LATENT_BYTES))
    }

    /// Codes raw `QP` bytes for [`Self::latent_coded`]; anything else is refused.
    pub fn compress_latent(raw: &[u8]) -> Result<Vec<u8>, Error> {
        crate::latent::encode(raw)
    }
}

/// A decoded Answer's mask pixels (convenience for consumers).
pub fn answer_mask(a: &Answer) -> Option<Result<Vec<u8>, Error>> {
    match &a.body {
        AnswerBody::Mask { mask, .. } => Some(mask.decode()),
        AnswerBody::Text(_) => None,
    }
}
