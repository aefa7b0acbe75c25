//! The AVERY mesh protocol: every key expression ([`keys`]) and every message ([`Message`]),
//! encoded with postcard in a versioned envelope, tensor bytes zstd-compressed and the Insight
//! latent range-coded, decoded strictly:
//! a size cap before and after decompression, shapes and ids checked, a typed [`Error`] for
//! every failure, never a panic. Knows nothing of candle, zenoh or axum.

mod codec;
pub mod keys;
mod latent;
mod messages;
mod tensor;

pub use codec::{
    answer_mask, decode, decode_stored_answer, decompress_bounded, decompress_exact, encode,
    Message, VERSION,
};
pub use keys::Target;
pub use messages::{
    Answer, AnswerBody, Busy, ContextFeatures, ContextPacket, GeoPoint, Goal, InsightPacket,
    Intent, Level, Telemetry, WorkerStatus,
};
pub use tensor::{F16Tensor, MaskRle, Q8Rows};

/// Largest encoded message accepted (a ViT-H High Accuracy latent is ~2.7 MB).
pub const MAX_MESSAGE_BYTES: usize = 32 << 20;
/// Largest decompressed latent accepted.
pub const MAX_LATENT_BYTES: usize = 48 << 20;
/// Largest tensor or mask, in elements.
pub const MAX_TENSOR_ELEMENTS: usize = 16 << 20;
/// Largest frame preview.
pub const MAX_PREVIEW_BYTES: usize = 8 << 10;
/// Largest prompt or answer text.
pub const MAX_TEXT_BYTES: usize = 4 << 10;

/// Why a message was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// Envelope of another version.
    #[error("envelope version {got}, this build speaks {expected}")]
    Version {
        /// Received.
        got: u16,
        /// Spoken here.
        expected: u16,
    },
    /// Not a valid postcard layout.
    #[error("malformed message: {0}")]
    Decode(String),
    /// Could not be encoded.
    #[error("cannot encode: {0}")]
    Encode(String),
    /// Over a size cap.
    #[error("{what} is over the {limit}-byte limit")]
    TooLarge {
        /// What.
        what: &'static str,
        /// The cap.
        limit: usize,
    },
    /// zstd failed (corrupt frame, or output over the bound: a zstd bomb).
    #[error("decompression failed: {0}")]
    Compression(String),
    /// Sizes that do not agree.
    #[error("bad shape: {0}")]
    Shape(String),
    /// An id that is not one key chunk of `[A-Za-z0-9_-]`.
    #[error("bad {what} id {id:?}: use 1-64 of A-Z a-z 0-9 _ -")]
    BadId {
        /// Which id.
        what: &'static str,
        /// The offending value (cut).
        id: String,
    },
    /// A target that is not `fleet`, `group:<name>` or `uav:<id>`.
    #[error("bad target {0:?}: use \"fleet\", \"group:<name>\" or \"uav:<id>\"")]
    BadTarget(String),
    /// A value out of its range.
    #[error("invalid content: {0}")]
    Content(String),
}
