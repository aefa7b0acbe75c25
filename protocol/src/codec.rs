//! The versioned envelope and strict, bounded decoding.

use serde::{Deserialize, Serialize};

use crate::messages::{
    Answer, AnswerBody, Busy, ContextFeatures, ContextPacket, InsightPacket, Intent, Telemetry,
    WorkerStatus,
};
use crate::{keys, Error};

/// Version of the envelope and of every message layout in it (4: the Insight latent range-coded
/// under a context model, `crate::latent`; 3 sent it zstd-compressed; 5 added the operator; 6
/// packet ids, deadlines, [`Busy`] and refusal counters).
pub const VERSION: u16 = 6;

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
    if bytes.len() > crate::MAX_MESSAGE_BYTES {
        return Err(Error::TooLarge {
            what: "message",
            limit: crate::MAX_MESSAGE_BYTES,
        });
    }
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
        }
        Message::Insight(p) => {
            keys::check_id("uav", &p.uav)?;
            keys::check_id("intent", &p.intent_id)?;
            keys::check_id("tier", &p.tier)?;
            check_text("prompt", &p.prompt)?;
            check_features(&p.features)?;
            check_preview(&p.preview_jpeg)?;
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
