//! Onboard localization of one camera image against a database: query preparation (undistort and
//! resample to the database camera), global retrieval, local matching per candidate, PnP with RANSAC
//! and refinement, acceptance, and conversion to WGS84 with an uncertainty.
//!
//! Each onboard stage's code is in the file named like its service and process: `capture.rs`
//! (query camera and preparation), `global_encode.rs`, `retrieve.rs` (retrieval and re-ranking),
//! `local_match.rs`, `pnp.rs` (pose, acceptance, the choice of a fix). This file holds the settings,
//! the result types and [`Localizer`], all stages in one process (`geoloc localize`, evaluation);
//! the multi-process pipeline (`services/`) wraps the same functions.

mod capture;
mod global_encode;
mod local_match;
mod pnp;
mod retrieve;
pub mod uncertainty;

pub use crate::db::MapError;
pub use capture::*;
pub use global_encode::*;
pub use local_match::*;
pub use pnp::*;
pub use retrieve::*;
pub use uncertainty::{AttitudePrior, ErrorTerms, MapErrorOverride};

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

/// Settings of the localizer; every default is the published method's or stated here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LocalizerConfig {
    /// Candidates from retrieval (published: 3).
    pub top_n: usize,
    /// Re-rank this many retrieved views by a cheap geometric check ([`rerank`]) and keep the best
    /// `top_n`; 0 (or not more than `top_n`) = the published top-n by global similarity.
    pub rerank_pool: usize,
    /// Keypoints per side in the re-ranking check.
    pub rerank_keypoints: usize,
    /// Global retrieval: "auto" (the database's compact index when it has one, else the exact
    /// scan), "exact" (inner product with every f32 descriptor, the reference) or "index".
    pub retrieval: String,
    /// Inverted lists searched per query with the compact index (0 = the index's default).
    pub nprobe: usize,
    /// RANSAC reprojection threshold in pixels (published: 1.0; 3.0 measured faster and more accurate
    /// with XFeat on the Autzen flight, see perf/results).
    pub ransac_reproj_px: f64,
    /// RANSAC iterations (published: 1000).
    pub ransac_iterations: i32,
    /// Fewest PnP inliers for a fix.
    pub min_inliers: usize,
    /// Minimal solver inside RANSAC: "epnp", "ap3p" or "sqpnp".
    pub pnp_method: String,
    /// Stop trying further candidates once one is accepted with at least this many inliers
    /// (latency option; `None` = try all top-n as the published method does).
    pub early_accept_inliers: Option<usize>,
    /// The matching cascade ([`match_cascade`]): the first candidate is matched with the strongest
    /// `cascade_keypoints` query keypoints; when PnP accepts it and the re-ranking's geometry of the
    /// other views corroborates it ([`corroborated`]), the frame's other candidates are not matched.
    /// Otherwise every candidate is matched with every query keypoint, exactly as with `false`.
    /// Off under the "published" acceptance rule (which compares every top-n candidate).
    pub cascade: bool,
    /// Query keypoints of the cascade's first match (default: half the query's, at least 64).
    pub cascade_keypoints: Option<usize>,
    /// Acceptance rule: "geometric" (default: evidence and flight envelope, see [`Acceptance`]) or
    /// "published" (most inliers with a correction of at most twice the grid spacing).
    pub acceptance: String,
    /// Reject a fix farther than this from its candidate's pose (m). The published rule's gate
    /// (default there: twice the grid spacing); the geometric rule applies it only when set.
    pub max_correction_m: Option<f64>,
    /// The geometric rule's thresholds.
    pub accept: Acceptance,
    /// The integrator's overrides of the database's map error (co-registration, surface-model
    /// height error) that every fix's uncertainty includes ([`uncertainty`]).
    pub map_error: MapErrorOverride,
    /// With a prior fix, first search views within this horizontal radius (m) of it.
    pub prior_radius_m: f64,
    /// Keypoints extracted from the query (default: the database's per-view count).
    pub query_max_keypoints: Option<usize>,
    /// Stored keypoints per database view the matcher uses, the strongest by score (default: all
    /// the database holds). With `query_max_keypoints` the keypoint budget of the learned matcher,
    /// whose cost grows with both sides.
    pub view_max_keypoints: Option<usize>,
    /// Bring the query to the effective resolution of the database's renders before extracting
    /// features ([`resolution_match_sigma`]).
    pub match_resolution: bool,
    /// Folder with the ONNX models (default: where the database's models were).
    pub models_dir: Option<PathBuf>,
    /// ONNX Runtime threads (default: all cores).
    pub threads: Option<usize>,
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        Self {
            top_n: 3,
            rerank_pool: 40,
            rerank_keypoints: 256,
            retrieval: "auto".into(),
            nprobe: 0,
            ransac_reproj_px: 3.0,
            ransac_iterations: 1000,
            min_inliers: 15,
            pnp_method: "epnp".into(),
            early_accept_inliers: None,
            cascade: true,
            cascade_keypoints: None,
            acceptance: "geometric".into(),
            max_correction_m: None,
            accept: Acceptance::default(),
            map_error: MapErrorOverride::default(),
            prior_radius_m: 150.0,
            query_max_keypoints: None,
            view_max_keypoints: None,
            match_resolution: true,
            models_dir: None,
            threads: None,
        }
    }
}

impl LocalizerConfig {
    /// The early exit: a candidate accepted with at least `early_accept_inliers` inliers ends the
    /// matching of its frame (in one process and in the pipeline's local-match alike).
    pub fn ends_matching(&self, r: &CandidateResult) -> bool {
        r.reject.is_none() && self.early_accept_inliers.is_some_and(|n| r.inliers >= n)
    }

    /// Query keypoints of the cascade's first match for a frame with `query_n` keypoints (`None`:
    /// no cascade).
    pub fn cascade_budget(&self, query_n: usize) -> Option<usize> {
        (self.cascade && self.acceptance != "published").then(|| {
            self.cascade_keypoints
                .unwrap_or((query_n / 2).max(64))
                .min(query_n)
        })
    }
}

/// Thresholds of the geometric acceptance rule. A PnP solution is a fix only if every check holds;
/// none depends on the grid spacing, and the flight envelope comes from the database's own manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Acceptance {
    /// Fewest inliers / matches. Matches of a wrong view are mostly inconsistent, so RANSAC keeps a
    /// small share of them; a right view keeps most.
    pub min_inlier_ratio: f64,
    /// Fewest share of the image covered by the convex hull of the inliers. Inliers bunched in a
    /// corner constrain the pose badly (and are how a local repeated pattern fakes a solution).
    pub min_inlier_spread: f64,
    /// Fewest share of the candidate view's stored 3D points that the solved camera sees in its
    /// image: the solved pose's ground footprint must overlap the view it was matched with.
    pub min_footprint_overlap: f64,
    /// Solved height above the ground it sees (camera height minus the median inlier height), as a
    /// factor range of the database's altitudes: [lo x lowest, hi x highest].
    pub height_factor: [f64; 2],
    /// Solved tilt at most this far below the database's lowest tilt (deg; tilt is at most 90).
    pub max_tilt_below_db_deg: f64,
    /// Largest 1-sigma horizontal uncertainty of the error model (m): of each candidate, and of the
    /// fix with the spread between the accepted candidates (`choose`).
    pub max_sigma_h_m: f64,
    /// Two accepted candidates farther apart than this (m) with inlier counts within
    /// `ambiguity_ratio` of each other make the frame ambiguous: no fix.
    pub ambiguity_m: f64,
    pub ambiguity_ratio: f64,
}

impl Default for Acceptance {
    fn default() -> Self {
        Self {
            min_inlier_ratio: 0.2,
            min_inlier_spread: 0.03,
            min_footprint_overlap: 0.15,
            height_factor: [0.1, 4.0],
            max_tilt_below_db_deg: 30.0,
            max_sigma_h_m: 5.0,
            ambiguity_m: 10.0,
            ambiguity_ratio: 0.8,
        }
    }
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
