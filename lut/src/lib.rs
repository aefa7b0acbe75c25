//! The System Lookup Table (LUT) of Insight tiers and the onboard controller over it.
//!
//! [`Lut`] is the file format (`lut/*.json`): one row per tier with its compression ratio, the
//! accuracy measured offline and the payload size. [`decide`] is the paper's Algorithm 1 (Sense,
//! Gate, Evaluate, Select) plus the fidelity floor `Q_I` of its system model: a pure function,
//! so the agent, the replay command and the tests run the very same decision.

mod controller;

pub use controller::{decide, max_rate_pps, required_mbps, Decision, Inputs, Level, MissionGoal};

use serde::{Deserialize, Serialize};

/// One profiled Insight tier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TierRow {
    /// Tier name (`high_accuracy`, `balanced`, `high_throughput`, ...).
    pub name: String,
    /// Compression ratio `r`.
    pub ratio: f64,
    /// Mean per-sample IoU, if measured.
    pub giou: Option<f64>,
    /// Cumulative IoU, if measured.
    pub ciou: Option<f64>,
    /// Average IoU (mean of gIoU and cIoU): the fidelity the controller ranks by.
    pub avg_iou: f64,
    /// Mean bytes of one Insight packet of this tier.
    pub payload_bytes_mean: f64,
    /// Largest Insight packet seen.
    pub payload_bytes_max: f64,
    /// Edge (drone) time of the head, ms, if measured.
    pub head_ms: Option<f64>,
    /// Server time of the tail, ms, if measured.
    pub tail_ms: Option<f64>,
}

/// A LUT file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lut {
    /// Model the rows were measured on; the agent refuses a LUT of another model.
    pub model: String,
    /// Where the numbers come from.
    pub source: String,
    /// Command that produced the file, if this project measured it.
    pub command: Option<String>,
    /// Commit that produced it.
    pub commit: Option<String>,
    /// Validation scenes `0..n` the accuracies were measured on, if measured here.
    #[serde(default)]
    pub val_scenes: Option<u64>,
    /// Mean bytes of one Context packet, if measured.
    pub context_payload_bytes: Option<f64>,
    /// The tiers.
    pub tiers: Vec<TierRow>,
}

/// Why a LUT cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Not valid JSON of the LUT layout.
    #[error("LUT is not valid: {0}")]
    Parse(#[from] serde_json::Error),
    /// Rows that make no sense.
    #[error("LUT is not valid: {0}")]
    Invalid(String),
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Measured on another model.
    #[error("LUT was measured on model {lut:?}, this agent runs {model:?}")]
    WrongModel {
        /// The LUT's model.
        lut: String,
        /// The running model.
        model: String,
    },
}

impl Lut {
    /// Parses and validates a LUT.
    pub fn from_json(text: &str) -> Result<Self, Error> {
        let lut: Lut = serde_json::from_str(text)?;
        lut.validate()?;
        Ok(lut)
    }

    /// Reads and validates a LUT file.
    pub fn load(path: &std::path::Path) -> Result<Self, Error> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text)
    }

    /// The paper's LISA-7B table, shipped as `lut/paper-lisa7b.json`.
    pub fn paper_lisa7b() -> Self {
        Self::from_json(include_str!("../paper-lisa7b.json"))
            .expect("the shipped paper LUT is valid")
    }

    /// Where the LUT for a model lives in the repository (`lut/<model>.json`): the one the agent
    /// loads by default.
    pub fn default_path(model: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("{model}.json"))
    }

    /// Writes the LUT as pretty JSON.
    pub fn save(&self, path: &std::path::Path) -> Result<(), Error> {
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(path, text + "\n").map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Refuses a LUT measured on another model.
    pub fn check_model(&self, model: &str) -> Result<(), Error> {
        if self.model != model {
            return Err(Error::WrongModel {
                lut: self.model.clone(),
                model: model.to_string(),
            });
        }
        Ok(())
    }

    fn validate(&self) -> Result<(), Error> {
        if self.tiers.is_empty() {
            return Err(Error::Invalid("no tiers".into()));
        }
        let mut names = std::collections::BTreeSet::new();
        for t in &self.tiers {
            if !names.insert(&t.name) {
                return Err(Error::Invalid(format!("tier {} appears twice", t.name)));
            }
            if !(t.ratio > 0.0 && t.ratio <= 1.0) {
                return Err(Error::Invalid(format!(
                    "tier {}: ratio {} outside (0, 1]",
                    t.name, t.ratio
                )));
            }
            if !(0.0..=1.0).contains(&t.avg_iou) {
                return Err(Error::Invalid(format!(
                    "tier {}: avg_iou {} outside [0, 1] (fractions, not percent)",
                    t.name, t.avg_iou
                )));
            }
            if !(t.payload_bytes_mean.is_finite()
                && t.payload_bytes_mean > 0.0
                && t.payload_bytes_max >= t.payload_bytes_mean)
            {
                return Err(Error::Invalid(format!(
                    "tier {}: payload sizes {} / {} are not positive with max >= mean",
                    t.name, t.payload_bytes_mean, t.payload_bytes_max
                )));
            }
        }
        Ok(())
    }

    /// The bandwidth scale that puts this LUT's feasibility boundaries where the paper's are:
    /// its largest tier over LISA-7B's High Accuracy (2.92 MB), so a trace in the paper's units
    /// drives a model with smaller packets.
    pub fn paper_bandwidth_scale(&self) -> f64 {
        let largest = self
            .tiers
            .iter()
            .map(|t| t.payload_bytes_mean)
            .fold(0.0, f64::max);
        let paper = Self::paper_lisa7b()
            .tiers
            .iter()
            .map(|t| t.payload_bytes_mean)
            .fold(0.0, f64::max);
        largest / paper
    }

    /// A tier by name.
    pub fn tier(&self, name: &str) -> Option<&TierRow> {
        self.tiers.iter().find(|t| t.name == name)
    }
}
