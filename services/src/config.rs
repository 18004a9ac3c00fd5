//! The pipeline config (`PIPELINE.toml`), shared by the stages and the launcher. Unknown keys are
//! errors; relative paths are relative to the config file; every default is here.

use std::path::{Path, PathBuf};

use geoloc_ipc_types::Stage;
use serde::{Deserialize, Serialize};

/// The whole config.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    pub pipeline: PipelineSection,
    pub stages: StagesSection,
    #[serde(skip)]
    pub base_dir: PathBuf,
}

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
    #[serde(default = "default_source_kind")]
    pub source_kind: String,
    /// Calibration (a camera.toml) for `video` and `v4l2` sources.
    pub camera: Option<PathBuf>,
    /// Stop after this many frames.
    pub max_frames: Option<usize>,
    /// `fast`: as fast as the pipeline goes, at most `max_in_flight` frames in the pipeline, none
    /// dropped; `realtime`: frames at `rate_hz`, a stage that falls behind drops the oldest.
    #[serde(default = "default_mode")]
    pub mode: String,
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
    pub models_dir: Option<PathBuf>,
    #[serde(default = "default_top_n")]
    pub top_n: usize,
    /// Search near the last fix first.
    #[serde(default)]
    pub tracking: bool,
    /// Acceptance rule: `geometric` (default) or `published` (see `geoloc localize --help`).
    #[serde(default = "default_acceptance")]
    pub acceptance: String,
    /// Retrieved views re-ranked by the cheap geometric check before matching (0 = off).
    #[serde(default = "default_rerank")]
    pub rerank: usize,
    /// Wake-ups: `event` (block on iceoryx2 events) or `poll` (busy polling, lowest latency).
    #[serde(default = "default_wakeup")]
    pub wakeup: String,
}

fn default_acceptance() -> String {
    "geometric".into()
}

fn default_rerank() -> usize {
    geoloc_core::localize::LocalizerConfig::default().rerank_pool
}

fn default_source_kind() -> String {
    "dir".into()
}
fn default_mode() -> String {
    "fast".into()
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
fn default_top_n() -> usize {
    3
}
fn default_wakeup() -> String {
    "event".into()
}

/// When the launcher restarts a stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    OnFailure,
    Always,
}

/// `[stages.NAME]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSection {
    /// CPU cores to pin the process to (empty: no pinning).
    #[serde(default)]
    pub cores: Vec<usize>,
    #[serde(default = "default_restart")]
    pub restart: RestartPolicy,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// First restart delay; doubles per restart up to 5 s.
    #[serde(default = "default_backoff")]
    pub backoff_ms: u64,
    /// A stage silent (no heartbeat) this long is considered hung and restarted.
    #[serde(default = "default_hang")]
    pub hang_timeout_s: f64,
    /// ONNX Runtime execution provider for the stages with networks (global-encode, local-match):
    /// `cpu`, `cuda` or `tensorrt`. A provider that does not load (e.g. a CPU-only ONNX Runtime) is an
    /// error when the stage starts, never a silent fallback to the CPU.
    #[serde(default = "default_ep")]
    pub execution_provider: String,
    /// TensorRT engine cache folder (relative to the config); engines are built once and reused.
    pub trt_cache_dir: Option<PathBuf>,
    /// SCHED_FIFO priority (1..=99) where the system permits it (CAP_SYS_NICE or an rtprio limit);
    /// without permission the stage warns and runs with normal scheduling.
    pub realtime_priority: Option<i32>,
    /// Threads for the stage's compute (ONNX Runtime intra-op threads).
    pub threads: Option<usize>,
}

fn default_restart() -> RestartPolicy {
    RestartPolicy::OnFailure
}
fn default_max_restarts() -> u32 {
    5
}
fn default_backoff() -> u64 {
    200
}
fn default_hang() -> f64 {
    30.0
}
fn default_ep() -> String {
    "cpu".into()
}

impl Default for StageSection {
    fn default() -> Self {
        Self {
            cores: Vec::new(),
            restart: default_restart(),
            max_restarts: default_max_restarts(),
            backoff_ms: default_backoff(),
            hang_timeout_s: default_hang(),
            execution_provider: default_ep(),
            trt_cache_dir: None,
            realtime_priority: None,
            threads: None,
        }
    }
}

/// `[stages]`: every stage must be present.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StagesSection {
    pub capture: StageSection,
    #[serde(rename = "global-encode")]
    pub global_encode: StageSection,
    pub retrieve: StageSection,
    #[serde(rename = "local-match")]
    pub local_match: StageSection,
    pub pnp: StageSection,
    pub sink: StageSection,
}

impl StagesSection {
    /// The section of a stage.
    pub fn get(&self, s: Stage) -> &StageSection {
        match s {
            Stage::Capture => &self.capture,
            Stage::GlobalEncode => &self.global_encode,
            Stage::Retrieve => &self.retrieve,
            Stage::LocalMatch => &self.local_match,
            Stage::Pnp => &self.pnp,
            Stage::Sink => &self.sink,
        }
    }
}

impl PipelineConfig {
    /// Reads and validates a config file.
    pub fn from_file(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let base = std::path::absolute(&base).unwrap_or(base);
        Self::from_str(&text, &base).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Parses and validates.
    pub fn from_str(text: &str, base: &Path) -> Result<Self, String> {
        let mut c: PipelineConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        c.base_dir = base.to_path_buf();
        let p = &c.pipeline;
        if p.mode != "fast" && p.mode != "realtime" {
            return Err(format!(
                "[pipeline] mode must be fast or realtime, not '{}'",
                p.mode
            ));
        }
        if !matches!(p.source_kind.as_str(), "dir" | "video" | "v4l2") {
            return Err(format!(
                "[pipeline] source_kind must be dir, video or v4l2, not '{}'",
                p.source_kind
            ));
        }
        if p.acceptance != "geometric" && p.acceptance != "published" {
            return Err(format!(
                "[pipeline] acceptance must be geometric or published, not '{}'",
                p.acceptance
            ));
        }
        if p.wakeup != "event" && p.wakeup != "poll" {
            return Err(format!(
                "[pipeline] wakeup must be event or poll, not '{}'",
                p.wakeup
            ));
        }
        if !(p.rate_hz > 0.0 && p.rate_hz <= 1000.0) {
            return Err("[pipeline] rate_hz must be in (0, 1000]".into());
        }
        if p.max_in_flight == 0 || p.max_in_flight > geoloc_ipc_types::BUFFER {
            return Err(format!(
                "[pipeline] max_in_flight must be in 1..={}",
                geoloc_ipc_types::BUFFER
            ));
        }
        if p.top_n == 0 || p.top_n > geoloc_ipc_types::MAX_CANDIDATES {
            return Err(format!(
                "[pipeline] top_n must be in 1..={}",
                geoloc_ipc_types::MAX_CANDIDATES
            ));
        }
        if p.instance.is_empty()
            || !p
                .instance
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
        {
            return Err("[pipeline] instance must be letters, digits, '_' or '-'".into());
        }
        let ncpu = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        for s in Stage::ALL {
            let st = c.stages.get(s);
            if let Some(&bad) = st.cores.iter().find(|&&k| k >= ncpu) {
                return Err(format!(
                    "[stages.{}] core {bad} does not exist (this machine has cores 0..{})",
                    s.name(),
                    ncpu - 1
                ));
            }
            if st.realtime_priority.is_some_and(|p| !(1..=99).contains(&p)) {
                return Err(format!(
                    "[stages.{}] realtime_priority must be in 1..=99",
                    s.name()
                ));
            }
            if !matches!(st.execution_provider.as_str(), "cpu" | "cuda" | "tensorrt") {
                return Err(format!(
                    "[stages.{}] execution_provider must be cpu, cuda or tensorrt",
                    s.name()
                ));
            }
        }
        Ok(c)
    }

    /// A config path resolved against the config's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }
}
