//! The only crate that defines what crosses a process boundary in the onboard pipeline: the message
//! headers (plain `#[repr(C)]` data, `ZeroCopySend`, versioned type names, fixed capacities), the
//! service names, their QoS, and the attributes checked when a stage connects.
//!
//! Payloads are byte slices in shared memory (`[u8]`, 8-byte aligned) whose layout each header
//! describes; the image is written once by capture and read in place by the encoder.
//!
//! Shared memory per service (iceoryx2 keeps `publishers x (subscribers x buffer + loans + 1)` samples):
//! with [`MAX_PUBLISHERS`] = 2, [`MAX_SUBSCRIBERS`] = 3, [`BUFFER`] = 4 and [`MAX_LOANS`] = 2, about
//! 15 samples per publisher: 15 x 0.92 MB = 14 MB for 640x480 frames, 15 x 0.25 MB for features,
//! and a few KB for matches and poses.

use iceoryx2::prelude::*;

/// Pipeline stages, in data-flow order.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    Capture = 0,
    GlobalEncode = 1,
    Retrieve = 2,
    LocalMatch = 3,
    Pnp = 4,
    Sink = 5,
    /// The flight-controller bridge: follows the sink's `fixes`, not a frame stage (it has no
    /// stamps in [`FrameHeader`]; its latency is in its own `mavlink.csv`). Optional.
    Mavlink = 6,
    /// The live map view for field tests (`geoloc launch --view`): a read-only subscriber of the
    /// fixes and the autopilot's state that serves a web page. Optional, not a frame stage.
    View = 7,
}

impl Stage {
    /// The optional processes that follow the fixes (not frame stages).
    pub const OPTIONAL: [Stage; 2] = [Stage::Mavlink, Stage::View];

    /// Every frame stage in order (the optional [`Stage::OPTIONAL`] processes are not ones).
    pub const ALL: [Stage; STAGES] = [
        Stage::Capture,
        Stage::GlobalEncode,
        Stage::Retrieve,
        Stage::LocalMatch,
        Stage::Pnp,
        Stage::Sink,
    ];

    /// The stage's name in configs and traces.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Capture => "capture",
            Stage::GlobalEncode => "global-encode",
            Stage::Retrieve => "retrieve",
            Stage::LocalMatch => "local-match",
            Stage::Pnp => "pnp",
            Stage::Sink => "sink",
            Stage::Mavlink => "mavlink",
            Stage::View => "view",
        }
    }

    /// Whether the stage may run as several processes (`[stages.X] replicas`): the per-frame
    /// compute stages; capture, retrieve (tracking state) and sink (one output) may not.
    pub fn can_replicate(self) -> bool {
        matches!(self, Stage::GlobalEncode | Stage::LocalMatch | Stage::Pnp)
    }

    /// Every process role: the frame stages, then the optional ones.
    pub fn every() -> impl Iterator<Item = Stage> {
        Stage::ALL.into_iter().chain(Stage::OPTIONAL)
    }

    /// From a name (frame stages and the optional processes).
    pub fn from_name(s: &str) -> Option<Stage> {
        Stage::every().find(|st| st.name() == s)
    }
}

/// Number of stages a frame can pass.
pub const STAGES: usize = 6;
/// Most candidates a frame can carry.
pub const MAX_CANDIDATES: usize = 64;
/// Most re-ranking checks a candidates message carries (the strongest; re-ranking verifies top-n
/// + 3 views).
pub const MAX_EVIDENCE: usize = 16;
/// Most query keypoints.
pub const MAX_KEYPOINTS: usize = 4096;
/// Most processes of one stage (`[stages.X] replicas`, for global-encode, local-match and pnp).
pub const MAX_REPLICAS: usize = 4;
/// Publishers per service (every replica of a stage; a restarted one may briefly coexist with its
/// dead predecessor).
pub const MAX_PUBLISHERS: usize = MAX_REPLICAS + 1;
/// Subscribers per service (every replica of the next stage, a restarted twin, one observer).
pub const MAX_SUBSCRIBERS: usize = MAX_REPLICAS + 2;
/// Most iceoryx2 nodes of a pipeline instance (stages with their replicas, restarted twins, the
/// launcher, the bridge, observers).
pub const MAX_NODES: usize = 40;
/// The environment variable that tells a stage process which replica of its stage it is.
pub const REPLICA_ENV: &str = "GEOLOC_REPLICA";

/// The heartbeat event id of replica `replica` of `stage` (unique per process role).
pub fn heartbeat_id(stage: Stage, replica: usize) -> usize {
    stage as usize * MAX_REPLICAS + replica
}
/// Samples a subscriber buffers; when full the oldest is overwritten (latest wins).
pub const BUFFER: usize = 4;
/// Samples a publisher may hold loaned at once.
pub const MAX_LOANS: usize = 2;
/// Frames whose features local-match holds (in place, in shared memory) until their candidates
/// arrive from retrieve; the oldest held goes first when a newer one arrives.
pub const FEATURES_HELD: usize = BUFFER;

/// Samples one subscriber of the slice service `name` may hold at once: the features service's
/// subscribers hold [`FEATURES_HELD`] frames and the one being matched, every other one 2 (the
/// samples in hand). Every process opens a service with the same value.
pub fn max_borrowed(name: &str) -> usize {
    if name.ends_with("/features") {
        FEATURES_HELD + 1
    } else {
        2
    }
}

/// Per-frame header: sequence number, capture time and a start/end stamp per stage (monotonic
/// nanoseconds, 0 = not passed). Plain data: no heap, no pointers.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[type_name("geoloc.FrameHeader.v2")]
pub struct FrameHeader {
    pub sequence: u64,
    pub capture_ns: u64,
    pub stage_start_ns: [u64; STAGES],
    pub stage_end_ns: [u64; STAGES],
    /// Index of the image in its source (file order), for naming outputs.
    pub image_index: u32,
    /// Frames the source holds (0 = unbounded stream).
    pub total_frames: u32,
    /// 0 = fine; otherwise an [`ErrorCode`] set by the stage that failed the frame.
    pub error: u32,
    /// Which replica of each stage handled the frame: 4 bits per stage ([`FrameHeader::replica`]).
    pub replicas: u32,
}

impl FrameHeader {
    /// The replica of stage `s` that handled this frame (0 when the stage has one process).
    pub fn replica(&self, s: Stage) -> usize {
        ((self.replicas >> (4 * (s as u32 % 8))) & 0xf) as usize
    }

    /// Records that replica `k` of stage `s` handled this frame.
    pub fn set_replica(&mut self, s: Stage, k: usize) {
        let shift = 4 * (s as u32 % 8);
        self.replicas = (self.replicas & !(0xf << shift)) | (((k as u32) & 0xf) << shift);
    }

    /// Time a stage took, if it ran (always `None` for the bridge, which stamps no frame).
    pub fn stage_ns(&self, s: Stage) -> Option<u64> {
        let a = *self.stage_start_ns.get(s as usize)?;
        let b = *self.stage_end_ns.get(s as usize)?;
        (a != 0 && b >= a).then(|| b - a)
    }
}

/// Why a frame carries no result.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    None = 0,
    Unreadable = 1,
    WrongSize = 2,
    NoFeatures = 3,
    Internal = 4,
}

impl ErrorCode {
    /// The status text used in poses.csv.
    pub fn status(code: u32) -> &'static str {
        match code {
            1 => "unreadable",
            2 => "wrong size",
            3 => "no_features",
            4 => "stage_error",
            _ => "ok",
        }
    }
}

/// capture -> global-encode: the prepared (undistorted, database-camera) RGB image as the payload.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("geoloc.FrameMeta.v1")]
pub struct FrameMeta {
    pub header: FrameHeader,
    pub width: u32,
    pub height: u32,
}

/// global-encode -> retrieve and local-match: query features. Payload: `n` keypoints (2 x f32), then
/// `n` descriptors (`desc_bytes` each: f32 x dim, or packed bits), then the global descriptor
/// (f32 x `global_dim`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("geoloc.FeaturesMeta.v2")]
pub struct FeaturesMeta {
    pub header: FrameHeader,
    pub n: u32,
    /// Descriptor length in floats, or bytes when `binary` is 1.
    pub dim: u32,
    pub binary: u32,
    pub global_dim: u32,
}

/// The re-ranking's cheap solve of one view (`geoloc_core::localize::ViewEvidence`): its RANSAC
/// PnP inliers and the camera centre it puts the frame at (ENU m).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("geoloc.ViewCheck.v1")]
pub struct ViewCheck {
    pub view: u32,
    pub inliers: u32,
    pub centre: [f64; 3],
}

/// retrieve -> local-match: the frame's candidate views and the re-ranking's evidence on the views
/// it verified, for the matching cascade (no payload: local-match holds the frame's features from
/// the features service in place until these arrive).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("geoloc.CandidatesMeta.v2")]
pub struct CandidatesMeta {
    pub header: FrameHeader,
    pub n_candidates: u32,
    /// True when the candidates came from the tracking prior's neighbourhood.
    pub from_prior: u32,
    pub candidates: [u32; MAX_CANDIDATES],
    pub n_evidence: u32,
    pub evidence: [ViewCheck; MAX_EVIDENCE],
}

impl Default for CandidatesMeta {
    fn default() -> Self {
        Self {
            header: FrameHeader::default(),
            n_candidates: 0,
            from_prior: 0,
            candidates: [0; MAX_CANDIDATES],
            n_evidence: 0,
            evidence: [ViewCheck::default(); MAX_EVIDENCE],
        }
    }
}

impl FeaturesMeta {
    /// Bytes per descriptor.
    pub fn desc_bytes(&self) -> usize {
        if self.binary == 1 {
            self.dim as usize
        } else {
            (self.dim as usize).saturating_mul(4)
        }
    }

    /// Payload length in bytes; `None` when the header's counts overflow (never from a correct
    /// encoder: a hostile or corrupted header).
    pub fn payload_len(&self) -> Option<usize> {
        (self.n as usize)
            .checked_mul(self.desc_bytes().checked_add(8)?)?
            .checked_add((self.global_dim as usize).checked_mul(4)?)
    }
}

/// PnP's verdict on one candidate (`geoloc_core::localize::CandidateResult`) as plain data.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("geoloc.SolvedCandidate.v1")]
pub struct SolvedCandidate {
    pub view: u32,
    pub matches: u32,
    pub inliers: u32,
    /// 0 = accepted, else the reject code (`geoloc_core::localize::Status` discriminant).
    pub reject: u32,
    /// Bits: 1 = `pose` holds a solution, 2 = `cov`, 4 = `terms`.
    pub has: u32,
    pub _pad: u32,
    /// x, y, z (ENU m), heading, tilt, roll (deg).
    pub pose: [f64; 6],
    /// correction_m, inlier_ratio, spread, overlap, height_above_ground_m.
    pub evidence: [f64; 5],
    /// Position covariance, row-major (ENU m^2).
    pub cov: [f64; 9],
    /// The error model's terms in `ErrorTerms` field order.
    pub terms: [f64; 7],
    /// match_ms, pnp_ms.
    pub ms: [f64; 2],
}

/// local-match -> pnp: per candidate its correspondences. Payload: for each candidate in order,
/// `counts[i]` rows of 5 x f64 (u, v, x, y, z). With `solved` = 1, `first` is local-match's PnP
/// verdict on candidate 0 without an attitude prior (the cascade's first match, which decided the
/// frame): pnp uses it instead of solving the same correspondences again when it has no prior.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("geoloc.MatchesMeta.v2")]
pub struct MatchesMeta {
    pub header: FrameHeader,
    pub n_candidates: u32,
    pub solved: u32,
    pub candidates: [u32; MAX_CANDIDATES],
    pub counts: [u32; MAX_CANDIDATES],
    pub match_ms: [f32; MAX_CANDIDATES],
    pub first: SolvedCandidate,
}

impl Default for MatchesMeta {
    fn default() -> Self {
        Self {
            header: FrameHeader::default(),
            n_candidates: 0,
            solved: 0,
            candidates: [0; MAX_CANDIDATES],
            counts: [0; MAX_CANDIDATES],
            match_ms: [0.0; MAX_CANDIDATES],
            first: SolvedCandidate::default(),
        }
    }
}

/// pnp -> sink and any other program: the fix (a fixed-size message, no payload slice).
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[type_name("geoloc.PoseMsg.v1")]
pub struct PoseMsg {
    pub header: FrameHeader,
    /// 1 when there is a fix.
    pub ok: u32,
    /// Reason code when `ok` is 0: a `geoloc_core::localize::Status` discriminant.
    pub reason: u32,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
    pub heading_deg: f64,
    pub tilt_deg: f64,
    pub roll_deg: f64,
    /// Camera-to-ENU rotation (w, x, y, z).
    pub quaternion: [f64; 4],
    /// ENU position in the database's frame.
    pub enu: [f64; 3],
    pub sigma_h_m: f64,
    pub sigma_v_m: f64,
    pub inliers: u32,
    pub candidate: u32,
}

/// mavlink bridge -> any program: the autopilot's state as the bridge last received it (fixed size).
/// Every field group has the monotonic time it was received (`*_ns`, 0 = never received).
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[type_name("geoloc.AutopilotMsg.v2")]
pub struct AutopilotMsg {
    /// Monotonic time of this snapshot.
    pub stamp_ns: u64,
    /// ATTITUDE: roll, pitch, yaw (rad, NED body attitude) and its receive time.
    pub attitude_ns: u64,
    pub roll_rad: f32,
    pub pitch_rad: f32,
    pub yaw_rad: f32,
    pub _pad0: u32,
    /// ALTITUDE (`altitude_amsl`) or GLOBAL_POSITION_INT (`alt`): barometric altitude (m).
    pub altitude_ns: u64,
    pub altitude_amsl_m: f64,
    /// SYSTEM_TIME: the autopilot's UNIX time (us) and boot time (ms) when received.
    pub system_time_ns: u64,
    pub time_unix_us: u64,
    pub time_boot_ms: u32,
    /// 1 while the link delivers messages (a HEARTBEAT within the last 3 s).
    pub link_up: u32,
    /// Messages received, and bytes the parser skipped (garbage, bad CRC).
    pub messages: u64,
    pub bad_frames: u64,
    /// GPS_RAW_INT: receive time of the newest and its fix type (0 = none seen).
    pub gnss_ns: u64,
    pub gnss_fix_type: u32,
    /// The GNSS check against our fixes ([`GNSS_STATES`] code, 0 = no GNSS), the GNSS minus our
    /// position (m, horizontal) and that offset in sigmas of both.
    pub gnss_state: u32,
    pub gnss_offset_m: f32,
    pub gnss_offset_sigma: f32,
    /// The health the bridge reports in its HEARTBEAT ([`HEALTH_STATES`] code).
    pub health: u32,
    /// The bridge's filtered position at `stamp_ns` (ENU m of the database, what it sends the
    /// autopilot) and its 1-sigma horizontal error; `filter_ok` 0 before the filter has a state.
    pub filter_ok: u32,
    pub filtered_enu: [f64; 3],
    pub filtered_sigma_h_m: f64,
}

/// The bridge's health ([`AutopilotMsg::health`] = index): starting (HEARTBEAT STANDBY), active
/// (ACTIVE), lost (no accepted fix lately: CRITICAL), no_frames (nothing arrives: CRITICAL).
pub const HEALTH_STATES: [&str; 4] = ["starting", "active", "lost", "no_frames"];

/// States of the GNSS check ([`AutopilotMsg::gnss_state`] = index).
pub const GNSS_STATES: [&str; 5] = ["none", "agrees", "disagrees", "spoofing_alarm", "lost"];

/// Service names of one pipeline instance (`instance` keeps pipelines apart on one machine).
#[derive(Debug, Clone)]
pub struct ServiceNames {
    pub frames: String,
    pub features: String,
    pub candidates: String,
    pub matches: String,
    pub poses: String,
    /// The sink's republication of every fix, for other programs (flight controller bridges).
    pub fixes: String,
    /// The autopilot's state, published by the mavlink bridge ([`AutopilotMsg`]).
    pub autopilot: String,
    pub heartbeat: String,
}

impl ServiceNames {
    /// The names for an instance.
    pub fn new(instance: &str) -> Self {
        let n = |s: &str| format!("geoloc/{instance}/{s}");
        Self {
            frames: n("frames"),
            features: n("features"),
            candidates: n("candidates"),
            matches: n("matches"),
            poses: n("poses"),
            fixes: n("fixes"),
            autopilot: n("autopilot"),
            heartbeat: n("heartbeat"),
        }
    }

    /// The event service paired with a data service (wakes its subscriber).
    pub fn event_of(data: &str) -> String {
        format!("{data}.event")
    }
}

/// Attribute keys checked at connect time.
pub mod attr {
    /// The database id (`manifest.db_id`).
    pub const DB_ID: &str = "geoloc.db_id";
    /// Database camera `WIDTHxHEIGHT`.
    pub const IMAGE: &str = "geoloc.image";
    /// Descriptor `dim/global_dim/binary`.
    pub const DESCRIPTORS: &str = "geoloc.descriptors";
    /// The build id ([`crate::BUILD_ID`]).
    pub const BUILD: &str = "geoloc.build";
}

/// The id of this build: the package version and a hash of the sources that define and read
/// the messages (see `build.rs`). Services carry it as an attribute, so stages of different
/// builds never exchange data.
pub const BUILD_ID: &str = env!("GEOLOC_BUILD_ID");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headers_are_fixed_size_plain_data() {
        assert_eq!(
            std::mem::size_of::<FrameHeader>(),
            8 * (2 + 2 * STAGES) + 16
        );
        let mut h = FrameHeader {
            sequence: 7,
            ..Default::default()
        };
        assert_eq!(h.stage_ns(Stage::Retrieve), None);
        h.stage_start_ns[Stage::Retrieve as usize] = 100;
        h.stage_end_ns[Stage::Retrieve as usize] = 350;
        assert_eq!(h.stage_ns(Stage::Retrieve), Some(250));
        h.set_replica(Stage::LocalMatch, 3);
        h.set_replica(Stage::Pnp, 1);
        h.set_replica(Stage::LocalMatch, 2);
        assert_eq!(
            (
                h.replica(Stage::GlobalEncode),
                h.replica(Stage::LocalMatch),
                h.replica(Stage::Pnp)
            ),
            (0, 2, 1)
        );
        let ids: std::collections::BTreeSet<usize> = Stage::every()
            .flat_map(|s| (0..MAX_REPLICAS).map(move |k| heartbeat_id(s, k)))
            .collect();
        assert_eq!(
            ids.len(),
            (STAGES + Stage::OPTIONAL.len()) * MAX_REPLICAS,
            "heartbeat ids are unique"
        );
        assert!(
            ids.iter().all(|&i| i <= 64),
            "within the event service's id range"
        );
        let m = FeaturesMeta {
            n: 10,
            dim: 64,
            global_dim: 100,
            ..Default::default()
        };
        assert_eq!(m.payload_len(), Some(10 * (8 + 256) + 400));
        for s in Stage::ALL {
            assert_eq!(Stage::from_name(s.name()), Some(s));
        }
        assert_eq!(Stage::from_name("mavlink"), Some(Stage::Mavlink));
        assert_eq!(Stage::from_name("view"), Some(Stage::View));
        assert_eq!(h.stage_ns(Stage::View), None);
        assert_eq!(h.stage_ns(Stage::Mavlink), None);
    }
}
