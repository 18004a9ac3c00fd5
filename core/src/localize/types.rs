//! The localizer's shared types and helpers: what the stage files pass each other (candidates'
//! results, correspondences, fixes, timings) and the model and camera helpers they share. Every
//! stage file imports from here, never from `mod.rs`.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use opencv::core::Mat;
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, Pose};
use crate::db::Database;
use crate::geodesy::Geodetic;
use crate::onnx::file_sha256;
use crate::Error;

use super::uncertainty::ErrorTerms;

/// The 3x3 intrinsic matrix of a camera for OpenCV.
pub(crate) fn k_mat(c: &Camera) -> Result<Mat, Error> {
    Ok(Mat::from_slice_2d(&[
        [c.fx, 0.0, c.cx],
        [0.0, c.fy, c.cy],
        [0.0, 0.0, 1.0],
    ])?)
}

/// Wall-clock per stage of one frame (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    pub prepare_ms: f64,
    pub local_ms: f64,
    pub global_ms: f64,
    pub retrieve_ms: f64,
    pub match_ms: f64,
    pub pnp_ms: f64,
}

impl StageTimes {
    /// Sum of the stages.
    pub fn total_ms(&self) -> f64 {
        self.prepare_ms
            + self.local_ms
            + self.global_ms
            + self.retrieve_ms
            + self.match_ms
            + self.pnp_ms
    }
}

/// A fix's verdict: accepted (`Ok`) or why not. The discriminant is the code a pose message
/// carries between processes (`PoseMsg::reason`); codes are never reordered, new ones are appended.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Status {
    Ok = 0,
    NoCandidates = 1,
    TooFewMatches = 2,
    PnpFailed = 3,
    TooFewInliers = 4,
    CorrectionTooLarge = 5,
    Rejected = 6,
    LowInlierRatio = 7,
    InliersClustered = 8,
    FootprintMismatch = 9,
    HeightOutsideEnvelope = 10,
    TiltOutsideEnvelope = 11,
    Uncertain = 12,
    Ambiguous = 13,
    AttitudeMismatch = 14,
}

impl Status {
    /// Every status in code order.
    pub const ALL: [Status; 15] = [
        Status::Ok,
        Status::NoCandidates,
        Status::TooFewMatches,
        Status::PnpFailed,
        Status::TooFewInliers,
        Status::CorrectionTooLarge,
        Status::Rejected,
        Status::LowInlierRatio,
        Status::InliersClustered,
        Status::FootprintMismatch,
        Status::HeightOutsideEnvelope,
        Status::TiltOutsideEnvelope,
        Status::Uncertain,
        Status::Ambiguous,
        Status::AttitudeMismatch,
    ];

    /// The word poses.csv and the reports write.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::NoCandidates => "no_candidates",
            Status::TooFewMatches => "too_few_matches",
            Status::PnpFailed => "pnp_failed",
            Status::TooFewInliers => "too_few_inliers",
            Status::CorrectionTooLarge => "correction_too_large",
            Status::Rejected => "rejected",
            Status::LowInlierRatio => "low_inlier_ratio",
            Status::InliersClustered => "inliers_clustered",
            Status::FootprintMismatch => "footprint_mismatch",
            Status::HeightOutsideEnvelope => "height_outside_envelope",
            Status::TiltOutsideEnvelope => "tilt_outside_envelope",
            Status::Uncertain => "uncertain",
            Status::Ambiguous => "ambiguous",
            Status::AttitudeMismatch => "attitude_mismatch",
        }
    }

    /// The wire code.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// The status of a wire code (`None` for a code no build of this program wrote).
    pub fn from_code(code: u32) -> Option<Status> {
        Status::ALL.get(code as usize).copied()
    }

    /// Whether the fix was accepted.
    pub fn is_ok(self) -> bool {
        self == Status::Ok
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The PnP outcome for one candidate.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateResult {
    pub view: usize,
    pub matches: usize,
    pub inliers: usize,
    pub pose: Option<Pose>,
    /// Distance of the refined pose from the candidate's (m).
    pub correction_m: f64,
    /// Evidence for the acceptance rule (NaN where there is no pose): inliers / matches, convex-hull
    /// share of the image covered by the inliers, share of the candidate's 3D points the solved
    /// camera sees, solved height above the median inlier point (m).
    pub inlier_ratio: f64,
    pub spread: f64,
    pub overlap: f64,
    pub height_above_ground_m: f64,
    /// 3x3 covariance of the camera position (ENU m^2) that the fix claims: the error model of
    /// [`uncertainty`] (PnP scatter x design effect + the map's shared errors + other minima).
    pub position_cov: Option<Matrix3<f64>>,
    /// The terms of that covariance.
    pub terms: Option<ErrorTerms>,
    pub match_ms: f64,
    pub pnp_ms: f64,
    /// Why it was not accepted, if it was not.
    pub reject: Option<Status>,
}

/// A localization result.
#[derive(Debug, Clone, PartialEq)]
pub struct Fix {
    /// `Ok` or the reason there is no fix.
    pub status: Status,
    pub pose: Option<Pose>,
    pub geodetic: Option<Geodetic>,
    pub inliers: usize,
    pub candidate: Option<usize>,
    pub candidate_pose: Option<Pose>,
    /// 1-sigma horizontal (radial RMS) and vertical position uncertainty (m) of the error model
    /// ([`uncertainty`]): PnP scatter with its spatial correlation, the map's shared errors, and the
    /// other poses the matches explain nearly as well.
    pub sigma_h_m: Option<f64>,
    pub sigma_v_m: Option<f64>,
    pub times: StageTimes,
    /// Every candidate tried, in retrieval order.
    pub candidates: Vec<CandidateResult>,
}

/// A model file: in `dir` when given, else beside the model the database recorded.
pub(crate) fn model_path(dir: &Option<PathBuf>, recorded: &Option<PathBuf>, name: &str) -> PathBuf {
    match (dir, recorded) {
        (Some(d), _) => d.join(name),
        (None, Some(r)) => r
            .parent()
            .map(|p| p.join(name))
            .unwrap_or_else(|| PathBuf::from(name)),
        (None, None) => PathBuf::from(name),
    }
}

/// Threads for the ONNX sessions: as configured, else every core.
pub(crate) fn resolve_threads(t: Option<usize>) -> usize {
    t.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2)
    })
}

/// Checks that a model file exists and is the one the database was built with.
pub(crate) fn check_model(db: &Database, p: &Path) -> Result<(), Error> {
    if !p.is_file() {
        return Err(Error::Model {
            path: p.to_path_buf(),
            msg: "not found: pass the folder holding the database's models (--models-dir)".into(),
        });
    }
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    if let Some(want) = db.manifest.features.model_sha256.get(&name) {
        if &file_sha256(p)? != want {
            return Err(Error::Model {
                path: p.to_path_buf(),
                msg: "differs from the model the database was built with (SHA-256 mismatch)".into(),
            });
        }
    }
    Ok(())
}

/// 2D query keypoints matched to the stored 3D points of one database view: owned (from the
/// matcher) or borrowed in place from a matches message in shared memory.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Correspondences<'a> {
    pub view: usize,
    /// Query pixels.
    pub pts2: Cow<'a, [[f64; 2]]>,
    /// ENU points (m).
    pub pts3: Cow<'a, [[f64; 3]]>,
    pub match_ms: f64,
}

/// Distance between two ENU points (m).
pub(crate) fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::Status;

    #[test]
    fn a_status_code_reads_back_and_the_codes_keep_their_order() {
        for (k, s) in Status::ALL.into_iter().enumerate() {
            assert_eq!(s.code(), k as u32, "{s}: ALL is in code order");
            assert_eq!(Status::from_code(s.code()), Some(s));
        }
        assert_eq!(Status::from_code(Status::ALL.len() as u32), None);
        // The codes that pose messages and recorded flights carry.
        assert_eq!(Status::TooFewInliers.code(), 4);
        assert_eq!(Status::Uncertain.as_str(), "uncertain");
        assert_eq!(Status::AttitudeMismatch.code(), 14);
        let words: std::collections::BTreeSet<_> = Status::ALL.iter().map(|s| s.as_str()).collect();
        assert_eq!(words.len(), Status::ALL.len(), "one word per status");
    }
}
