//! `[pipeline]`: the database, the source and its rate, the output folder, the clock.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `[pipeline]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineSection {
    /// The database directory.
    pub db: PathBuf,
    /// Capture source: a query-set directory (camera.toml, images/, optional truth.csv), a video file,
    /// or a V4L2 device (`/dev/video0` or an index), per `source_kind`.
    pub source: PathBuf,
    /// `dir` (default), `video` or `v4l2`.
    #[serde(default)]
    pub source_kind: SourceKind,
    /// Calibration (a camera.toml) for `video` and `v4l2` sources.
    pub camera: Option<PathBuf>,
    /// Stop after this many frames (with `repeat`: frames sent in all, the images replayed).
    pub max_frames: Option<usize>,
    /// Replay a `dir` source from its first image after its last, forever or until `max_frames`
    /// (soak tests and benchmarks); sequence numbers keep increasing, image indices wrap.
    #[serde(default)]
    pub repeat: bool,
    /// `fast`: as fast as the pipeline goes, at most `max_in_flight` frames in the pipeline, none
    /// dropped; `realtime`: frames at `rate_hz`, a stage that falls behind drops the oldest.
    #[serde(default)]
    pub mode: Mode,
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    #[serde(default = "default_in_flight")]
    pub max_in_flight: usize,
    /// A frame without a pose after this long is counted as dropped.
    #[serde(default = "default_frame_timeout")]
    pub frame_timeout_s: f64,
    /// Output folder of the sink (poses.csv, timings.csv, trace.json, summary.json).
    pub out: PathBuf,
    /// Separates pipelines on one machine: service names and the iceoryx2 file prefix.
    #[serde(default = "default_instance")]
    pub instance: String,
    /// Search near the last fix first.
    #[serde(default)]
    pub tracking: bool,
    /// With replicas: longest a fix waits for an older frame still in another replica before it
    /// is published anyway (ms; 0 = publish in arrival order).
    #[serde(default = "default_reorder_ms")]
    pub reorder_ms: u64,
    /// Wake-ups: `event` (block on iceoryx2 events) or `poll` (busy polling, lowest latency).
    #[serde(default)]
    pub wakeup: Wakeup,
}

fn default_reorder_ms() -> u64 {
    1000
}

/// Where the frames come from: a folder of images (`dir`), a video file (`video`) or a V4L2
/// device (`v4l2`). A closed choice: anything else is refused when the config is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    #[default]
    Dir,
    Video,
    V4l2,
}

impl SourceKind {
    /// The config's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Dir => "dir",
            Self::Video => "video",
            Self::V4l2 => "v4l2",
        }
    }
}

/// How frames flow: `fast` (as fast as the pipeline goes, at most `max_in_flight` frames in the
/// pipeline, none dropped) or `realtime` (frames at `rate_hz`, the newest wins).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    #[default]
    Fast,
    Realtime,
}

/// How a stage waits for input: `event` (blocks on iceoryx2 events) or `poll` (busy polling).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wakeup {
    #[default]
    Event,
    Poll,
}
fn default_rate() -> f64 {
    2.0
}
fn default_in_flight() -> usize {
    3
}
fn default_frame_timeout() -> f64 {
    20.0
}
fn default_instance() -> String {
    "default".into()
}
