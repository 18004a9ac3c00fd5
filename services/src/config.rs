//! The pipeline config (`PIPELINE.toml`), shared by the stages and the launcher. Unknown keys are
//! errors; relative paths are relative to the config file; every default is here. (Over 500 lines:
//! each section's keys, defaults, validation and tests are kept together in one place.)

use std::path::{Path, PathBuf};

pub use crate::autopilot::{Autopilot, Output};
use geoloc_core::localize::LocalizerConfig;
use geoloc_ipc_types::Stage;
use serde::{Deserialize, Serialize};

// The localizer's limits are the messages' capacities.
const _: () = assert!(geoloc_core::localize::MAX_KEYPOINTS == geoloc_ipc_types::MAX_KEYPOINTS);
const _: () = assert!(geoloc_core::localize::MAX_TOP_N <= geoloc_ipc_types::MAX_CANDIDATES);

/// The whole config.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    pub pipeline: PipelineSection,
    /// `[localize]`: the localizer's settings, the same struct, names, defaults and checks as
    /// `geoloc localize`'s flags (`geoloc_core::localize::LocalizerConfig`; `models_dir` is
    /// relative to the config's folder; `[stages.X] threads` overrides `threads` per stage).
    #[serde(default)]
    pub localize: LocalizerConfig,
    pub stages: StagesSection,
    /// The flight-controller bridge; present = the launcher starts the `mavlink` stage.
    pub mavlink: Option<MavlinkSection>,
    /// The live map view; present = the launcher starts the `view` process (`geoloc launch
    /// --view ADDR` starts it without this section).
    pub view: Option<ViewSection>,
    #[serde(skip)]
    pub base_dir: PathBuf,
}

/// `[view]`: the live map view for field tests (services/src/stages/view/).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSection {
    /// Address and port the page is served on (`127.0.0.1:8080`, loopback by default: the page
    /// shows where the vehicle is; give another interface's address only on a trusted network).
    #[serde(default = "default_view_listen")]
    pub listen: String,
    /// Browsers served at once (each its own thread and connection); more are refused with 503.
    #[serde(default = "default_view_clients")]
    pub max_clients: usize,
}

fn default_view_listen() -> String {
    "127.0.0.1:8080".into()
}
fn default_view_clients() -> usize {
    4
}

impl ViewSection {
    /// The listening address, checked.
    pub fn addr(&self) -> Result<std::net::SocketAddr, Refusal> {
        self.listen.parse().map_err(|_| {
            Refusal::Setting(format!(
                "[view] listen = {:?}: not an address and port such as 127.0.0.1:8080 or [::1]:8080",
                self.listen
            ))
        })
    }

    fn validate(&self) -> Result<(), Refusal> {
        self.addr()?;
        if self.max_clients == 0 || self.max_clients > 64 {
            return Err("[view] max_clients must be in 1..=64".into());
        }
        Ok(())
    }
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

/// `[mavlink]`: the flight-controller bridge (see launch/README.md for the autopilot parameters).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MavlinkSection {
    /// `serial:/dev/ttyTHS0:921600`, `udpout:HOST:PORT`, `udpin:ADDR:PORT`, `tcpout:HOST:PORT` or
    /// `tcpin:ADDR:PORT` (rust-mavlink's address syntax).
    pub endpoint: String,
    /// The flight controller's firmware, `ardupilot`, `px4` or `generic` (required): each sends
    /// exactly the frames, fields and rates that autopilot's source accepts, and an output it would
    /// drop is refused (`autopilot.rs` names the rules and their sources).
    pub autopilot: Option<Autopilot>,
    /// What the autopilot receives: `gps_input` (ArduPilot, GPS1_TYPE = 14), `vision_position`
    /// (VISION_POSITION_ESTIMATE, ArduPilot or PX4 external navigation), `odometry` (ODOMETRY, PX4
    /// or ArduPilot) or `global_vision` (GLOBAL_VISION_POSITION_ESTIMATE, ArduPilot).
    #[serde(default = "default_output")]
    pub output: Output,
    /// Our MAVLink system id (the vehicle's, normally 1) and component id (197 = visual-inertial
    /// odometry).
    #[serde(default = "default_system")]
    pub system_id: u8,
    #[serde(default = "default_component")]
    pub component_id: u8,
    /// The autopilot's system id (target of SET_GPS_GLOBAL_ORIGIN).
    #[serde(default = "default_system")]
    pub target_system: u8,
    /// Output rate of the fused messages (Hz, 5..=50).
    #[serde(default = "default_out_rate")]
    pub rate_hz: f64,
    /// Horizontal 1-sigma above which no position is claimed (GPS_INPUT says no fix; the other
    /// messages are not sent).
    #[serde(default = "default_max_sigma")]
    pub max_sigma_h_m: f64,
    /// HDOP = horizontal accuracy / this (m): ArduPilot's GPS_HDOP_GOOD (1.4) then passes below
    /// 1.4 x uere_m of 1-sigma accuracy.
    #[serde(default = "default_uere")]
    pub uere_m: f64,
    /// Camera mount: optical axis pitched this far below the body's forward axis (90 = nadir,
    /// image top toward the nose), then yawed clockwise by `camera_yaw_deg`.
    #[serde(default = "default_cam_pitch")]
    pub camera_pitch_deg: f64,
    #[serde(default)]
    pub camera_yaw_deg: f64,
    /// A fix whose optical axis differs from the one the autopilot's attitude predicts by more
    /// than this is refused (0 = no check; needs ATTITUDE from the autopilot).
    #[serde(default = "default_attitude_check")]
    pub attitude_check_deg: f64,
    /// 1-sigma (deg, per axis) of the camera's gravity direction from the autopilot's ATTITUDE and
    /// the mount: the pnp stage solves with it as the attitude prior (it decides between poses the
    /// matches explain about equally well, and refuses a solve more than 3.72 sigma off); 0 = the
    /// solve ignores the autopilot's attitude.
    #[serde(default = "default_attitude_prior")]
    pub attitude_prior_sigma_deg: f64,
    /// A fix whose altitude departs from the barometric altitude by more than this, after the
    /// baro's offset (learned from accepted fixes) is removed, is refused (0 = no check).
    #[serde(default = "default_baro_check")]
    pub baro_check_m: f64,
    /// Filter: white-noise acceleration, horizontal and vertical (m/s^2, 1 sigma).
    #[serde(default = "default_accel")]
    pub accel_sigma_mps2: f64,
    #[serde(default = "default_vaccel")]
    pub vertical_accel_sigma_mps2: f64,
    /// Filter: the hardest acceleration the vehicle sustains (m/s^2): a fix that only a manoeuvre
    /// explains is followed, one that no manoeuvre up to this explains is gated.
    #[serde(default = "default_max_accel")]
    pub max_accel_mps2: f64,
    /// Filter: gate on the squared Mahalanobis distance (3 dof; 16.27 = 99.9 %).
    #[serde(default = "default_gate")]
    pub gate_chi2: f64,
    /// Filter: how late a fix may arrive and still be fused at its capture time (s).
    #[serde(default = "default_history")]
    pub history_s: f64,
    /// Filter: an extra 1-sigma error (m, per axis) added in quadrature to every fix's claimed
    /// uncertainty, which already holds the map's errors from the database's manifest (default 0).
    pub map_sigma_m: Option<f64>,
    /// Filter: smallest 1-sigma error credited to a fix (m).
    #[serde(default = "default_floor")]
    pub fix_sigma_floor_m: f64,
    /// GNSS check (spoofing and jamming alarm, with the autopilot's GPS_RAW_INT): a GNSS fix
    /// farther from ours than this many sigmas of both (Mahalanobis, 2 dof; 0 = off) ...
    #[serde(default = "default_gnss_sigma")]
    pub gnss_check_sigma: f64,
    /// ... for this long raises the alarm; no 3D GNSS fix for this long is a loss.
    #[serde(default = "default_gnss_hold")]
    pub gnss_check_s: f64,
    /// Seconds between SET_GPS_GLOBAL_ORIGIN repeats in the local-frame modes.
    #[serde(default = "default_origin_interval")]
    pub origin_interval_s: f64,
}

fn default_output() -> Output {
    Output::GpsInput
}
fn default_system() -> u8 {
    1
}
fn default_component() -> u8 {
    197
}
fn default_out_rate() -> f64 {
    10.0
}
fn default_max_sigma() -> f64 {
    50.0
}
fn default_uere() -> f64 {
    3.0
}
fn default_cam_pitch() -> f64 {
    90.0
}
fn default_attitude_prior() -> f64 {
    2.0
}
fn default_attitude_check() -> f64 {
    15.0
}
fn default_baro_check() -> f64 {
    20.0
}
fn default_accel() -> f64 {
    geoloc_core::filter::FilterConfig::default().accel_sigma_mps2
}
fn default_vaccel() -> f64 {
    geoloc_core::filter::FilterConfig::default().vertical_accel_sigma_mps2
}
fn default_max_accel() -> f64 {
    geoloc_core::filter::FilterConfig::default().max_accel_mps2
}
fn default_gate() -> f64 {
    geoloc_core::filter::FilterConfig::default().gate_chi2
}
fn default_history() -> f64 {
    geoloc_core::filter::FilterConfig::default().history_s
}
fn default_floor() -> f64 {
    geoloc_core::filter::FilterConfig::default().fix_sigma_floor_m
}
fn default_gnss_sigma() -> f64 {
    5.0
}
fn default_gnss_hold() -> f64 {
    2.0
}
fn default_origin_interval() -> f64 {
    10.0
}

impl MavlinkSection {
    /// The autopilot (always set once the config is validated).
    pub fn autopilot(&self) -> Autopilot {
        self.autopilot.unwrap_or(Autopilot::Generic)
    }

    fn validate(&self) -> Result<(), Refusal> {
        let kinds = [
            "serial:",
            "udpout:",
            "udpin:",
            "udpbcast:",
            "tcpout:",
            "tcpin:",
        ];
        if !kinds.iter().any(|k| self.endpoint.starts_with(k)) {
            return Err(format!(
                "[mavlink] endpoint '{}' must start with one of {}",
                self.endpoint,
                kinds.join(" ")
            )
            .into());
        }
        if !(5.0..=50.0).contains(&self.rate_hz) {
            return Err("[mavlink] rate_hz must be in 5..=50".into());
        }
        let positive = [
            ("max_sigma_h_m", self.max_sigma_h_m),
            ("uere_m", self.uere_m),
            ("accel_sigma_mps2", self.accel_sigma_mps2),
            ("vertical_accel_sigma_mps2", self.vertical_accel_sigma_mps2),
            ("gate_chi2", self.gate_chi2),
            ("max_accel_mps2", self.max_accel_mps2),
            ("history_s", self.history_s),
            ("origin_interval_s", self.origin_interval_s),
            ("gnss_check_s", self.gnss_check_s),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("[mavlink] {k} must be a positive number").into());
            }
        }
        for (k, v) in [
            ("attitude_check_deg", self.attitude_check_deg),
            ("attitude_prior_sigma_deg", self.attitude_prior_sigma_deg),
            ("baro_check_m", self.baro_check_m),
            ("fix_sigma_floor_m", self.fix_sigma_floor_m),
            ("map_sigma_m", self.map_sigma_m.unwrap_or(0.0)),
            ("gnss_check_sigma", self.gnss_check_sigma),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("[mavlink] {k} must be >= 0").into());
            }
        }
        if !(0.0..=90.0).contains(&self.camera_pitch_deg) {
            return Err("[mavlink] camera_pitch_deg must be in 0..=90".into());
        }
        let Some(autopilot) = self.autopilot else {
            return Err(
                "[mavlink] autopilot is required: \"ardupilot\", \"px4\" or \"generic\" (the frames, \
                 fields and rates each accepts differ; see launch/README.md)"
                    .into(),
            );
        };
        autopilot.check(self.output, self.rate_hz)?;
        if self.output.is_gnss() {
            let baud = self
                .endpoint
                .strip_prefix("serial:")
                .and_then(|r| r.rsplit_once(':'))
                .and_then(|(_, b)| b.parse::<f64>().ok())
                .ok_or_else(|| {
                    format!(
                        "[mavlink] output = \"{}\" (GPS emulation) needs endpoint = \"serial:PATH:BAUD\", not '{}'",
                        self.output.name(),
                        self.endpoint
                    )
                })?;
            // 10 bits a byte (8N1), at most 80 % of the line.
            let need = self.output.bytes_per_fix() as f64 * self.rate_hz * 10.0;
            if need > 0.8 * baud {
                return Err(format!(
                    "[mavlink] {} at rate_hz = {} needs about {need:.0} baud; the port runs at {baud}: \
                     raise the baud rate (and the flight controller's) or lower rate_hz",
                    self.output.name(),
                    self.rate_hz
                ).into());
            }
        }
        Ok(())
    }
}

/// This machine's cores.
fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// A localizer setting written in `[pipeline]`, where earlier versions read eleven of them (some
/// under other names): refused with where it goes now, rather than as an unknown key.
fn moved_to_localize(text: &str) -> Result<(), Refusal> {
    let Ok(doc) = text.parse::<toml::Table>() else {
        return Ok(()); // the typed parse reports the syntax error with its position
    };
    let Some(p) = doc.get("pipeline").and_then(|p| p.as_table()) else {
        return Ok(());
    };
    let keys = serde_json::to_value(LocalizerConfig::default()).unwrap_or_default();
    if let Some(k) = p.keys().find(|k| keys.get(k.as_str()).is_some()) {
        return Err(format!(
            "[pipeline] {k}: the localizer's settings are in [localize] now (`{k} = ...` there, \
             as `geoloc localize --{}`)",
            k.replace('_', "-")
        )
        .into());
    }
    Ok(())
}

/// Why a pipeline config was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// (The I/O error is in the message, not a `source`, so that a chain prints it once.)
    #[error("cannot read {path}: {err}")]
    Read { path: PathBuf, err: std::io::Error },
    /// The file's text was refused.
    #[error("{path}: {why}")]
    InFile { path: PathBuf, why: Refusal },
    /// A text (not read from a file) was refused.
    #[error("{0}")]
    Invalid(Refusal),
}

/// What in a config's text was refused. (The causes are in the messages, not `source`s, so that
/// a chain prints each once.)
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    /// Not TOML, or a key or value of the wrong type (with its position).
    #[error("{0}")]
    Toml(#[from] toml::de::Error),
    /// A localizer setting out of its range.
    #[error("[localize] {0}")]
    Localize(#[from] geoloc_core::error::InvalidSetting),
    /// An output or rate the chosen autopilot would drop.
    #[error("{0}")]
    Autopilot(#[from] crate::autopilot::Unsupported),
    /// A setting out of its range or at odds with another: the message names its `[section]` and
    /// key.
    #[error("{0}")]
    Setting(String),
}

impl From<String> for Refusal {
    fn from(why: String) -> Self {
        Refusal::Setting(why)
    }
}

impl From<&str> for Refusal {
    fn from(why: &str) -> Self {
        Refusal::Setting(why.to_string())
    }
}

impl PipelineConfig {
    /// Reads and validates a config file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|err| ConfigError::Read {
            path: path.to_path_buf(),
            err,
        })?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let base = std::path::absolute(&base).unwrap_or(base);
        Self::parse(&text, &base, cores()).map_err(|why| ConfigError::InFile {
            path: path.to_path_buf(),
            why,
        })
    }

    /// Parses and validates for this machine (its cores).
    pub fn from_str(text: &str, base: &Path) -> Result<Self, ConfigError> {
        Self::from_str_for_cores(text, base, cores())
    }

    /// Parses and validates for a machine with `ncpu` cores (a config checked before it is
    /// installed on the vehicle).
    pub fn from_str_for_cores(text: &str, base: &Path, ncpu: usize) -> Result<Self, ConfigError> {
        Self::parse(text, base, ncpu).map_err(ConfigError::Invalid)
    }

    /// Parses and validates; the message names the section and key.
    fn parse(text: &str, base: &Path, ncpu: usize) -> Result<Self, Refusal> {
        moved_to_localize(text)?;
        let mut c: PipelineConfig = toml::from_str(text)?;
        c.base_dir = base.to_path_buf();
        c.localize.validate()?;
        let p = &c.pipeline;
        if !(p.rate_hz > 0.0 && p.rate_hz <= 1000.0) {
            return Err("[pipeline] rate_hz must be in (0, 1000]".into());
        }
        if p.repeat && p.source_kind != SourceKind::Dir {
            return Err(format!(
                "[pipeline] repeat = true needs source_kind = \"dir\" (a {} source cannot be replayed)",
                p.source_kind.name()
            ).into());
        }
        if p.max_in_flight == 0 || p.max_in_flight > geoloc_ipc_types::BUFFER {
            return Err(format!(
                "[pipeline] max_in_flight must be in 1..={}",
                geoloc_ipc_types::BUFFER
            )
            .into());
        }
        if p.instance.is_empty()
            || !p
                .instance
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
        {
            return Err("[pipeline] instance must be letters, digits, '_' or '-'".into());
        }
        if !(p.frame_timeout_s.is_finite() && p.frame_timeout_s > 0.0) {
            return Err("[pipeline] frame_timeout_s must be a positive number of seconds".into());
        }
        for s in Stage::every() {
            let st = c.stages.get(s);
            let name = s.name();
            if !(st.hang_timeout_s.is_finite() && st.hang_timeout_s > 0.0) {
                return Err(format!(
                    "[stages.{name}] hang_timeout_s must be a positive number of seconds"
                )
                .into());
            }
            if !(st.restart_window_s.is_finite() && st.restart_window_s >= 0.0) {
                return Err(format!(
                    "[stages.{name}] restart_window_s must be a number of seconds >= 0"
                )
                .into());
            }
            if st.threads == Some(0) {
                return Err(format!("[stages.{name}] threads must be at least 1").into());
            }
        }
        if let Some(m) = c.mavlink.as_mut() {
            // `udp:`/`tcp:` (as ground stations write them) mean sending to that address.
            for (short, long) in [("udp:", "udpout:"), ("tcp:", "tcpout:")] {
                if let Some(rest) = m.endpoint.strip_prefix(short) {
                    m.endpoint = format!("{long}{rest}");
                }
            }
            m.validate()?;
        }
        if let Some(v) = &c.view {
            v.validate()?;
        }
        for s in Stage::every() {
            let st = c.stages.get(s);
            if let Some(&bad) = st.cores.iter().find(|&&k| k >= ncpu) {
                return Err(format!(
                    "[stages.{}] core {bad} does not exist (this machine has cores 0..{})",
                    s.name(),
                    ncpu - 1
                )
                .into());
            }
            if st.replicas != 1 && !s.can_replicate() {
                return Err(format!(
                    "[stages.{}] replicas: only global-encode, local-match and pnp may have replicas",
                    s.name()
                ).into());
            }
            if !(1..=geoloc_ipc_types::MAX_REPLICAS).contains(&st.replicas) {
                return Err(format!(
                    "[stages.{}] replicas must be 1 to {}, not {}",
                    s.name(),
                    geoloc_ipc_types::MAX_REPLICAS,
                    st.replicas
                )
                .into());
            }
            if st.replicas > 1
                && !st.cores.is_empty()
                && !st.cores.len().is_multiple_of(st.replicas)
            {
                return Err(format!(
                    "[stages.{}] {} cores cannot be split evenly over {} replicas (give a multiple, or none)",
                    s.name(),
                    st.cores.len(),
                    st.replicas
                ).into());
            }
            if st.realtime_priority.is_some_and(|p| !(1..=99).contains(&p)) {
                return Err(
                    format!("[stages.{}] realtime_priority must be in 1..=99", s.name()).into(),
                );
            }
            if !st.gpus.is_empty() && st.execution_provider == geoloc_core::onnx::Provider::Cpu {
                return Err(format!(
                    "[stages.{}] gpus needs execution_provider = \"cuda\" or \"tensorrt\"",
                    s.name()
                )
                .into());
            }
        }
        Ok(c)
    }

    /// The cores replica `k` of a stage is pinned to (its share of `cores`; empty: no pinning).
    pub fn replica_cores(&self, s: Stage, k: usize) -> Vec<usize> {
        let st = self.stages.get(s);
        let n = st.replicas.max(1);
        let per = st.cores.len() / n;
        if per == 0 {
            return st.cores.clone();
        }
        st.cores.iter().skip(k * per).take(per).copied().collect()
    }

    /// The GPU (CUDA device id) replica `k` of a stage runs on (`gpus[k % len]`, default 0).
    pub fn replica_gpu(&self, s: Stage, k: usize) -> u32 {
        let g = &self.stages.get(s).gpus;
        if g.is_empty() {
            0
        } else {
            g[k % g.len()]
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "[pipeline]\ndb = \"db\"\nsource = \"q\"\nout = \"o\"\n[stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n";

    fn with(mavlink: &str) -> Result<PipelineConfig, ConfigError> {
        PipelineConfig::from_str(&format!("{BASE}[mavlink]\n{mavlink}\n"), Path::new("/tmp"))
    }

    #[test]
    fn mavlink_section_defaults_aliases_and_errors() {
        let c = PipelineConfig::from_str(BASE, Path::new("/tmp")).expect("no bridge");
        assert!(c.mavlink.is_none());
        let m = with("endpoint = \"udp:127.0.0.1:14550\"\nautopilot = \"ardupilot\"")
            .expect("defaults")
            .mavlink
            .expect("section");
        assert_eq!(m.endpoint, "udpout:127.0.0.1:14550");
        assert_eq!(m.output, Output::GpsInput);
        assert_eq!(m.autopilot(), Autopilot::Ardupilot);
        assert_eq!((m.system_id, m.component_id, m.rate_hz), (1, 197, 10.0));
        for (bad, why) in [
            ("endpoint = \"/dev/ttyTHS0\"", "must start with"),
            ("endpoint = \"tcp:h:1\"", "autopilot is required"),
            (
                "endpoint = \"tcp:h:1\"\nautopilot = \"px4\"\noutput = \"gps_input\"",
                "mavlink_receiver.cpp",
            ),
            (
                "endpoint = \"tcp:h:1\"\nautopilot = \"inav\"",
                "unknown variant",
            ),
            (
                "endpoint = \"serial:/dev/ttyTHS0:921600\"\nautopilot = \"ardupilot\"\noutput = \"gps\"",
                "unknown variant",
            ),
            ("endpoint = \"tcp:h:1\"\nrate_hz = 2.0", "rate_hz"),
            ("endpoint = \"tcp:h:1\"\ngate_chi2 = -1.0", "gate_chi2"),
            (
                "endpoint = \"tcp:h:1\"\ncamera_pitch_deg = 120.0",
                "camera_pitch_deg",
            ),
            ("endpoint = \"tcp:h:1\"\nbogus = 1", "unknown field"),
        ] {
            let e = with(bad).expect_err(bad);
            assert!(e.to_string().contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn each_replica_gets_its_gpu_and_gpus_need_a_gpu_provider() {
        let cfg = |stage: &str| {
            PipelineConfig::from_str(
                &BASE.replace(
                    "[stages.local-match]\n",
                    &format!("[stages.local-match]\n{stage}\n"),
                ),
                Path::new("/tmp"),
            )
        };
        let c = cfg("replicas = 3\nexecution_provider = \"cuda\"\ngpus = [2, 5]").expect("valid");
        let gpus: Vec<u32> = (0..3)
            .map(|k| c.replica_gpu(Stage::LocalMatch, k))
            .collect();
        assert_eq!(gpus, [2, 5, 2]);
        assert_eq!(c.replica_gpu(Stage::GlobalEncode, 0), 0, "default device 0");
        let e = cfg("gpus = [0]").expect_err("cpu with gpus");
        assert!(
            e.to_string().contains("gpus needs execution_provider"),
            "{e}"
        );
    }
}
