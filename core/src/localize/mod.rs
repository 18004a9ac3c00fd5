//! Onboard localization of one camera image against a database: query preparation (undistort and
//! resample to the database camera), global retrieval, local matching per candidate, PnP with RANSAC
//! and refinement, acceptance, and conversion to WGS84 with an uncertainty.
//!
//! Each onboard stage's code is in the file named like its service and process: `capture.rs`
//! (query camera and preparation), `global_encode.rs`, `retrieve.rs` (retrieval and re-ranking),
//! `local_match.rs`, `pnp.rs` (pose, acceptance, the choice of a fix). `config.rs` holds the settings; this file the result types and [`Localizer`], all stages in one process (`geoloc localize`, evaluation);
//! the multi-process pipeline (`services/`) wraps the same functions.

mod capture;
mod config;
mod global_encode;
mod local_match;
mod pnp;
mod retrieve;
pub mod uncertainty;

pub use crate::db::MapError;
pub use capture::*;
pub use config::*;
pub use global_encode::*;
pub use local_match::*;
pub use pnp::*;
pub use retrieve::*;
pub use uncertainty::{AttitudePrior, ErrorTerms};

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Matrix3;
use opencv::core::Mat;
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, Pose};
use crate::db::Database;
use crate::features::LocalFeatures;
use crate::geodesy::{EnuFrame, Geodetic};
use crate::image::RgbImage;
use crate::onnx::file_sha256;
use crate::Error;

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

/// The onboard localizer in one process: the stage components over one open database.
pub struct Localizer {
    pub db: Database,
    pub cfg: LocalizerConfig,
    encoder: QueryEncoder,
    matcher: CandidateMatcher,
    frame: EnuFrame,
}

impl Localizer {
    /// Opens a database and the backends it was built with (checking the model hashes).
    pub fn open(db_dir: &Path, cfg: LocalizerConfig) -> Result<Self, Error> {
        cfg.validate()?;
        let db = Database::open(db_dir)?;
        let encoder = QueryEncoder::new(&db, &cfg)?;
        let matcher = CandidateMatcher::new(&db, &cfg)?;
        let frame = EnuFrame::new(db.manifest.origin);
        Ok(Self {
            db,
            cfg,
            encoder,
            matcher,
            frame,
        })
    }

    /// The database camera (prepared images must have its size).
    pub fn camera(&self) -> Camera {
        self.db.manifest.camera
    }

    /// The local ENU frame of the database.
    pub fn frame(&self) -> &EnuFrame {
        &self.frame
    }

    /// Local features and global descriptor of a prepared image.
    pub fn describe(
        &mut self,
        img: &RgbImage,
        mask: Option<&[bool]>,
        t: &mut StageTimes,
    ) -> Result<(LocalFeatures, Vec<f32>), Error> {
        self.encoder.encode(img.view(), mask, t)
    }

    /// Localizes a prepared image (database camera, undistorted). `prior` is a recent position (ENU)
    /// to search near first; without a fix there, the whole database is searched.
    pub fn localize(
        &mut self,
        img: &RgbImage,
        mask: Option<&[bool]>,
        prior: Option<[f64; 3]>,
        attitude: Option<&AttitudePrior>,
    ) -> Result<Fix, Error> {
        let cam = self.camera();
        if img.width != cam.width as usize || img.height != cam.height as usize {
            return Err(Error::Image(format!(
                "prepared image is {}x{}, the database camera {}x{}",
                img.width, img.height, cam.width, cam.height
            )));
        }
        let mut times = StageTimes::default();
        let (f, g) = self.describe(img, mask, &mut times)?;
        if let Some(p) = prior {
            let near = views_near(&self.db, p, self.cfg.prior_radius_m);
            if !near.is_empty() {
                let fix = self.solve(&f, &g, Some(&near), self.cfg.top_n, times, attitude)?;
                if fix.status == "ok" {
                    return Ok(fix);
                }
            }
        }
        self.solve(&f, &g, None, self.cfg.top_n, times, attitude)
    }

    /// Retrieval, matching and PnP for given query features.
    pub fn solve(
        &mut self,
        f: &LocalFeatures,
        g: &[f32],
        subset: Option<&[usize]>,
        top_n: usize,
        mut times: StageTimes,
        attitude: Option<&AttitudePrior>,
    ) -> Result<Fix, Error> {
        let s = Instant::now();
        let cands = retrieve_candidates(
            &self.db,
            &self.cfg,
            &f.keypoints,
            &f.descriptors,
            g,
            top_n,
            subset,
        )?;
        times.retrieve_ms = s.elapsed().as_secs_f64() * 1e3;
        let (results, _) = self.match_candidates(f, &cands, attitude)?;
        times.match_ms = results.iter().map(|r| r.match_ms).sum();
        times.pnp_ms = results.iter().map(|r| r.pnp_ms).sum();
        Ok(self.choose(results, times))
    }

    /// Matches and solves a frame's candidates through the cascade ([`match_cascade`]).
    pub fn match_candidates(
        &mut self,
        f: &LocalFeatures,
        retrieved: &Retrieved,
        attitude: Option<&AttitudePrior>,
    ) -> Result<(Vec<CandidateResult>, CascadeExit), Error> {
        let (db, cfg, matcher) = (&self.db, &self.cfg, &mut self.matcher);
        let (tried, exit) = match_cascade(cfg, retrieved, f.keypoints.len(), |view, k, _| {
            let c = matcher.match_view(db, &f.keypoints[..k], &f.descriptors.head(k), view)?;
            Ok::<_, Error>(((), Some(solve_candidate(db, cfg, &c, attitude)?)))
        })?;
        // Every candidate is solved here: each match has its verdict.
        Ok((tried.into_iter().filter_map(|(_, r)| r).collect(), exit))
    }

    /// Picks the accepted candidate with the most inliers.
    pub fn choose(&self, results: Vec<CandidateResult>, times: StageTimes) -> Fix {
        choose(&self.db, &self.cfg, &self.frame, results, times)
    }
}
