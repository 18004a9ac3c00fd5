//! `[stages.NAME]`: each stage's cores, replicas, threads, execution provider and restart policy.

use std::path::PathBuf;

use geoloc_ipc_types::Stage;
use serde::{Deserialize, Serialize};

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
    /// CPU cores to pin the process to (empty: no pinning). With replicas, the list is split into
    /// equal consecutive groups, one per replica (`replicas = 2`, `cores = [2, 3, 4, 5]`: replica 0
    /// on 2-3, replica 1 on 4-5).
    #[serde(default)]
    pub cores: Vec<usize>,
    /// Processes of this stage (global-encode, local-match and pnp; 1 to 4). Frames are spread over
    /// them by sequence number (replica k takes the frames with sequence % replicas == k), each
    /// restarts on its own, and the sink publishes the results in sequence order.
    #[serde(default = "default_replicas")]
    pub replicas: usize,
    #[serde(default = "default_restart")]
    pub restart: RestartPolicy,
    /// At most this many restarts within `restart_window_s`; one more failure stops the pipeline.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// The window of `max_restarts` and of the back-off: a stage that has run without failing for
    /// this long starts again from the first delay (a vehicle runs for hours; rare faults must
    /// never add up to a stop).
    #[serde(default = "default_restart_window")]
    pub restart_window_s: f64,
    /// Restart delay; doubles with every death within 10 s of a start (a crash loop), up to 5 s.
    #[serde(default = "default_backoff")]
    pub backoff_ms: u64,
    /// A stage silent (no heartbeat) this long is considered hung and restarted.
    #[serde(default = "default_hang")]
    pub hang_timeout_s: f64,
    /// ONNX Runtime execution provider for the stages with networks (global-encode, local-match):
    /// `cpu`, `cuda` or `tensorrt`. A provider that does not load (e.g. a CPU-only ONNX Runtime) is an
    /// error when the stage starts, never a silent fallback to the CPU.
    #[serde(default)]
    pub execution_provider: geoloc_core::onnx::Provider,
    /// TensorRT engine cache folder (relative to the config); engines are built once and reused.
    pub trt_cache_dir: Option<PathBuf>,
    /// Let TensorRT use fp16 kernels (`tensorrt` stages; off by default: the features then differ
    /// from the database's fp32 ones by fp16 rounding, so measure it first, `perf/gpu.sh`).
    #[serde(default)]
    pub trt_fp16: bool,
    /// GPUs (CUDA device ids) of a `cuda` or `tensorrt` stage; replica k runs on `gpus[k % len]`
    /// (`replicas = 2`, `gpus = [0, 1]`: one GPU each). Default: device 0.
    #[serde(default)]
    pub gpus: Vec<u32>,
    /// SCHED_FIFO priority (1..=99) where the system permits it (CAP_SYS_NICE or an rtprio limit);
    /// without permission the stage warns and runs with normal scheduling.
    pub realtime_priority: Option<i32>,
    /// Threads for the stage's compute (ONNX Runtime intra-op threads).
    pub threads: Option<usize>,
}

fn default_replicas() -> usize {
    1
}

fn default_restart() -> RestartPolicy {
    RestartPolicy::OnFailure
}
fn default_max_restarts() -> u32 {
    5
}
fn default_restart_window() -> f64 {
    60.0
}
fn default_backoff() -> u64 {
    200
}
fn default_hang() -> f64 {
    30.0
}

impl Default for StageSection {
    fn default() -> Self {
        Self {
            cores: Vec::new(),
            replicas: default_replicas(),
            restart: default_restart(),
            max_restarts: default_max_restarts(),
            restart_window_s: default_restart_window(),
            backoff_ms: default_backoff(),
            hang_timeout_s: default_hang(),
            execution_provider: Default::default(),
            trt_cache_dir: None,
            trt_fp16: false,
            gpus: Vec::new(),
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
    /// The bridge's process settings (optional; it runs only with a `[mavlink]` section).
    #[serde(default)]
    pub mavlink: StageSection,
    /// The live view's process settings (optional; it runs only with `[view]` or `--view`).
    #[serde(default)]
    pub view: StageSection,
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
            Stage::Mavlink => &self.mavlink,
            Stage::View => &self.view,
        }
    }
}
