//! Every message of the mesh. Field names are part of the wire contract (postcard encodes by
//! position: append fields only with a new envelope version).

use serde::{Deserialize, Serialize};

use crate::keys::Target;
use crate::tensor::{MaskRle, Q8Rows};

/// Operator intent level (the paper's Context-level / Insight-level).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Level {
    /// A text answer suffices.
    Context,
    /// Precise spatial grounding (a mask) is needed.
    Insight,
}

/// Mission goal (Algorithm 1's Select phase).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Goal {
    /// Highest-fidelity feasible tier.
    PrioritizeAccuracy,
    /// Highest-throughput feasible tier.
    PrioritizeThroughput,
}

/// An operator's request, fanned out by the routers to its target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Intent {
    /// Unique id (a key chunk).
    pub id: String,
    /// Who it is for.
    pub target: Target,
    /// The operator's words.
    pub prompt: String,
    /// Context or Insight level (classified, or the operator's override).
    pub level: Level,
    /// Mission goal.
    pub goal: Goal,
    /// Minimum update rate `F_I`, packets per second.
    pub min_rate_pps: f32,
    /// Minimum fidelity `Q_I` (Average IoU in `[0, 1]`), Insight only.
    pub min_fidelity: Option<f32>,
    /// When the operator sent it, ms since the Unix epoch.
    pub issued_at_ms: u64,
    /// Insight intents: stream for this long, then stop (None: until replaced).
    pub duration_s: Option<f32>,
    /// The operator who issued it (the dashboard's logged-in user; version 5).
    pub operator: String,
}

/// A point on the Earth (WGS 84), as an autopilot reports it (version 7).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoPoint {
    /// Latitude, degrees north, in `[-90, 90]`.
    pub lat_deg: f64,
    /// Longitude, degrees east, in `[-180, 180]`.
    pub lon_deg: f64,
    /// Altitude above the take-off point, metres (MAVLink's `relative_alt`).
    pub alt_m: f32,
}

/// CLIP-style features of one frame, one byte per value (per-row 8-bit codes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContextFeatures {
    /// `[projection_dim]` pooled embedding.
    pub pooled: Q8Rows,
    /// `[tokens, width]` last hidden states, one row per token.
    pub tokens: Q8Rows,
}

/// Context stream: what a drone sends often.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContextPacket {
    /// Sending drone.
    pub uav: String,
    /// Frame counter of that drone.
    pub frame_id: u64,
    /// Capture time, ms since the Unix epoch.
    pub captured_at_ms: u64,
    /// The intent being answered, if any (Context intents).
    pub intent_id: Option<String>,
    /// That intent's prompt, so workers need no state.
    pub prompt: Option<String>,
    /// CLIP features.
    pub features: ContextFeatures,
    /// Optional small JPEG of the frame (at most [`crate::MAX_PREVIEW_BYTES`]).
    pub preview_jpeg: Option<Vec<u8>>,
    /// Edge compute time for this packet, ms.
    pub edge_ms: f32,
    /// Unique among this drone's packets, across restarts (version 6): what an answer names,
    /// so a drone and a dashboard keep exactly one answer per packet.
    pub packet_id: u64,
    /// Addressed packets: answer before this (ms since the Unix epoch) or not at all; past it
    /// the drone has handed the packet to another worker (version 6).
    pub deadline_ms: Option<u64>,
    /// Where the drone was when it captured the frame, if it knows (version 7).
    pub position: Option<GeoPoint>,
}

/// Insight stream: compressed split activation plus CLIP features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InsightPacket {
    /// Sending drone.
    pub uav: String,
    /// Frame counter of that drone.
    pub frame_id: u64,
    /// Capture time, ms since the Unix epoch.
    pub captured_at_ms: u64,
    /// The Insight intent this answers.
    pub intent_id: String,
    /// That intent's prompt, so workers need no state.
    pub prompt: String,
    /// Tier name (e.g. `high_accuracy`).
    pub tier: String,
    /// Block after which the encoder was split.
    pub split_block: u16,
    /// The quantized bottleneck latent, its model's raw `QP` layout range-coded (`crate::latent`).
    pub latent_coded: Vec<u8>,
    /// CLIP features of the same frame.
    pub features: ContextFeatures,
    /// Optional small JPEG of the frame.
    pub preview_jpeg: Option<Vec<u8>>,
    /// Edge compute time for this packet, ms.
    pub edge_ms: f32,
    /// Unique among this drone's packets, across restarts (version 6).
    pub packet_id: u64,
    /// Answer before this (ms since the Unix epoch) or not at all (version 6).
    pub deadline_ms: Option<u64>,
    /// Where the drone was when it captured the frame, if it knows (version 7).
    pub position: Option<GeoPoint>,
}

/// What an answer carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum AnswerBody {
    /// A sentence.
    Text(String),
    /// A mask (and the model's short reply).
    Mask {
        /// The sentence that goes with it.
        text: String,
        /// The mask, losslessly.
        mask: MaskRle,
    },
}

/// A worker's answer to one packet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Answer {
    /// Unique id.
    pub id: String,
    /// Drone whose packet this answers.
    pub uav: String,
    /// Intent answered.
    pub intent_id: String,
    /// Frame answered.
    pub frame_id: u64,
    /// Worker that answered.
    pub worker: String,
    /// Tier of the Insight packet (None for Context).
    pub tier: Option<String>,
    /// Text or mask.
    pub body: AnswerBody,
    /// Capture time of the frame, ms since the Unix epoch.
    pub captured_at_ms: u64,
    /// When the answer was made, ms since the Unix epoch.
    pub answered_at_ms: u64,
    /// Server compute time, ms.
    pub server_ms: f32,
    /// The answered frame's preview, passed on from the packet (so a mask can be drawn over it).
    pub preview_jpeg: Option<Vec<u8>>,
    /// The packet answered ([`ContextPacket::packet_id`], version 6).
    pub packet_id: u64,
    /// Where the answered frame was captured, passed on from the packet (version 7).
    pub position: Option<GeoPoint>,
}

/// A worker's "not now" for one packet, on the packet's answer key: its queue is full, so the
/// drone hands the packet to another worker at once instead of waiting for its deadline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Busy {
    /// Drone whose packet this is.
    pub uav: String,
    /// The packet refused.
    pub packet_id: u64,
    /// Worker that refused it.
    pub worker: String,
    /// Packets waiting at that worker.
    pub queue_depth: u32,
    /// When, ms since the Unix epoch.
    pub at_ms: u64,
}

/// A drone's state, about once a second.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// Drone.
    pub uav: String,
    /// Group.
    pub group: String,
    /// When, ms since the Unix epoch.
    pub at_ms: u64,
    /// Estimated uplink bandwidth, Mbps.
    pub bandwidth_mbps: f32,
    /// Active stream.
    pub stream: Level,
    /// Active Insight tier, if any.
    pub tier: Option<String>,
    /// True when an Insight intent is active but no tier is feasible.
    pub no_feasible_tier: bool,
    /// Achieved packets per second (averaged over the last 4 s).
    pub pps: f32,
    /// Median edge compute time, ms.
    pub edge_ms: f32,
    /// Packets waiting for the link.
    pub queue_depth: u32,
    /// Active intent, if any.
    pub intent_id: Option<String>,
    /// The link model's own rate (what an oracle would sense), Mbps, after the bandwidth scale.
    pub link_mbps: Option<f32>,
    /// Bandwidth the smallest admissible tier would need, when none is feasible.
    pub needed_mbps: Option<f32>,
    /// Live workers this drone dispatches to.
    pub workers: u32,
    /// Packets sent and not answered yet.
    pub unanswered: u32,
    /// Packets handed to another worker because theirs left, missed its deadline or was busy.
    pub redispatched: u64,
    /// Messages refused since start (malformed intents or answers, answers from a worker the
    /// packet was never sent to), version 6.
    pub refused: u64,
    /// Busy replies from workers since start (version 6).
    pub busy_replies: u64,
    /// Where the drone is (version 7; None without a fix).
    pub position: Option<GeoPoint>,
    /// Heading, degrees clockwise from true north, in `[0, 360)` (version 7).
    pub heading_deg: Option<f32>,
    /// Battery left, percent (version 7; None when the autopilot does not know).
    pub battery_percent: Option<f32>,
    /// Battery voltage, volts (version 7).
    pub battery_v: Option<f32>,
}

/// A tail worker's load, about once a second.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerStatus {
    /// Worker.
    pub worker: String,
    /// When, ms since the Unix epoch.
    pub at_ms: u64,
    /// Packets answered since start.
    pub processed: u64,
    /// Malformed or unusable packets refused since start.
    pub malformed: u64,
    /// Packets waiting to be processed.
    pub queue_depth: u32,
    /// Fraction of the last second spent computing, in `[0, 1]`.
    pub busy: f32,
    /// Median server compute time over recent packets, ms.
    pub server_ms: f32,
    /// Packets refused because the queue was full, each answered with [`Busy`] (version 6).
    pub busy_refusals: u64,
    /// Packets dropped unanswered because their deadline had passed (the drone re-sent them).
    pub expired: u64,
}
