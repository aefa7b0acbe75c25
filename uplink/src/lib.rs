//! The drone's uplink when there is no radio: a bandwidth [`Trace`] (CSV `t_s,bandwidth_mbps`),
//! a [`Link`] whose rate follows it (a token bucket refilled at the trace's rate, time- and
//! bandwidth-scaled), an [`Estimator`] that infers the bandwidth from the drone's own
//! transmissions (harmonic mean of recent samples, as robust video-streaming controllers do),
//! [`Schedule`], the sending policy (tier choice, probing, the Context interval) that the agent
//! runs live and [`replay`] drives through a trace in simulated time.

mod estimator;
mod link;
pub mod rate;
mod replay;
mod schedule;
mod trace;

pub use estimator::Estimator;
pub use link::Link;
pub use replay::{replay, BandwidthMode, ReplayConfig, ReplayReport, ReplaySecond, ReplayTotals};
pub use schedule::{
    choose, Controller, Request, Schedule, Step, CONTEXT_SHARE_DURING_INSIGHT, ROBUST_ERRORS,
    UP_MARGIN,
};
pub use trace::Trace;

/// Why a trace or replay could not be used.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A line of the CSV is wrong.
    #[error("trace line {line}: {message}")]
    Trace {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A setting out of range.
    #[error("{0}")]
    Config(String),
}
