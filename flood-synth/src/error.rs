//! The crate's error type.

use std::path::PathBuf;

/// Errors of flood-synth. Generation itself cannot fail; configuration checks, parsing and the
/// export do.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A scene size outside the supported range.
    #[error(
        "invalid scene size {width}x{height}: each side must be between {min} and {max} pixels"
    )]
    InvalidSize {
        /// Requested width.
        width: u32,
        /// Requested height.
        height: u32,
        /// Smallest supported side.
        min: u32,
        /// Largest supported side.
        max: u32,
    },
    /// A split name that is not `train`, `val` or `test`.
    #[error("unknown split {0:?} (expected train, val or test)")]
    UnknownSplit(String),
    /// A file-system error while exporting.
    #[error("I/O error at {path}: {source}")]
    Io {
        /// The file or directory concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// JSON serialisation failed.
    #[error("JSON error: {0}")]
    Json(#[from] serde_json::Error),
    /// Image encoding failed.
    #[error("image encoding error: {0}")]
    Image(#[from] image::ImageError),
}
