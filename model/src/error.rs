//! The one error type of the model crate.

/// Everything that can go wrong while building, loading or running the model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor operation failed (shape mismatch, missing tensor in a checkpoint, ...).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A split point outside `0..=depth` was asked for.
    #[error("split point k = {k} is outside 0..={depth} for this encoder")]
    SplitOutOfRange {
        /// The requested split point.
        k: usize,
        /// The encoder depth.
        depth: usize,
    },
    /// An input tensor or payload has the wrong shape.
    #[error("bad shape for {what}: expected {expected}, got {got}")]
    BadShape {
        /// What was being checked.
        what: &'static str,
        /// The expected shape, in words.
        expected: String,
        /// The shape received.
        got: String,
    },
    /// No bottleneck was built for the requested tier.
    #[error("no bottleneck for tier {0:?} in this model (known tiers: {1})")]
    UnknownTier(String, String),
    /// A configuration is inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A quantized payload cannot be decoded.
    #[error("malformed quantized payload: {0}")]
    Payload(String),
    /// No configuration of that name.
    #[error("unknown --config {0:?} (known: avery-tiny, sam-vit-b, sam-vit-h)")]
    UnknownConfig(String),
    /// A weights file that is not there.
    #[error("no weights at {}: pass --weights FILE or train them with `avery train`", .0.display())]
    NoWeights(std::path::PathBuf),
    /// Reading or writing a weights file failed.
    #[error("weights file {path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// Result with the model crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
