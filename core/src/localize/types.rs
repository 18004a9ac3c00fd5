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
    pub reject: Option<&'static str>,
}

/// A localization result.
#[derive(Debug, Clone, PartialEq)]
pub struct Fix {
    /// "ok" or the reason there is no fix.
    pub status: String,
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
