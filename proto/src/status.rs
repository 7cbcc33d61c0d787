//! The status document: the JSON payload of a status response (`RequestKind::Status`).

use serde::{Deserialize, Serialize};

/// What `didsee status` reports: the JSON payload of a status response.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DaemonStatus {
    pub protocol_version: u16,
    pub pid: u32,
    pub backend: String,
    pub service: String,
    pub uptime_s: f64,
    pub max_clients: usize,
    pub connected_clients: usize,
    pub requests_served: u64,
    pub requests_rejected: u64,
    /// The rejected requests per status name (`InvalidDimensions`, ...).
    #[serde(default)]
    pub requests_rejected_by_status: std::collections::BTreeMap<String, u64>,
    /// Requests dropped because their client had gone before they ran.
    pub requests_dropped: u64,
    /// Streaming mode: topic, frames completed, frames dropped (newest frame won), frames
    /// answered with an error status (not counted as completed).
    pub stream_topic: Option<String>,
    pub stream_frames_completed: u64,
    pub stream_frames_dropped: u64,
    #[serde(default)]
    pub stream_frames_rejected: u64,
}
