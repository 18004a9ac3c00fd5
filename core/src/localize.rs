//! Onboard localization of one camera image against a database: query preparation (undistort and
//! resample to the database camera), global retrieval, local matching per candidate, PnP with RANSAC
//! and refinement, acceptance, and conversion to WGS84 with an uncertainty.
//!
//! The stage functions ([`QueryPreparer::prepare`], [`retrieve`], [`Localizer`] methods) are what the
//! multi-process pipeline wraps; this module only knows about images, features and the database.

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use opencv::core::{Mat, Point2f, Point3f, Scalar, Size, TermCriteria, Vector, CV_32FC1, CV_64F};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, Pose};
use crate::db::Database;
use crate::features::{
    self, FeatureConfig, GlobalKind, ImageDescriptor, LocalExtractor, LocalFeatures,
};
use crate::geodesy::{EnuFrame, Geodetic};
use crate::image::RgbImage;
use crate::matcher::{matcher_file, matcher_for, MatchSide, Matcher};
use crate::onnx::{file_sha256, EffnetDescriptor};
use crate::Error;

/// A real camera: pinhole intrinsics plus OpenCV distortion (k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QueryCamera {
    pub camera: Camera,
    pub dist: [f64; 5],
}

/// Undistorts query images and resamples them onto the database camera (precomputed maps).
pub struct QueryPreparer {
    query: QueryCamera,
    target: Camera,
    map1: Mat,
    map2: Mat,
    mask: Vec<bool>,
}

fn k_mat(c: &Camera) -> Result<Mat, Error> {
    Ok(Mat::from_slice_2d(&[
        [c.fx, 0.0, c.cx],
        [0.0, c.fy, c.cy],
        [0.0, 0.0, 1.0],
    ])?)
}

impl QueryPreparer {
    /// Maps from the database camera's pixels into the query image. Refuses a query camera that does
    /// not cover at least 97 % of the database camera's view.
    pub fn new(query: QueryCamera, target: Camera) -> Result<Self, Error> {
        let kq = k_mat(&query.camera)?;
        let kt = k_mat(&target)?;
        let dist = Mat::from_slice(&query.dist)?.try_clone()?;
        let (mut map1, mut map2) = (Mat::default(), Mat::default());
        let size = Size::new(target.width as i32, target.height as i32);
        calib3d::init_undistort_rectify_map(
            &kq,
            &dist,
            &Mat::default(),
            &kt,
            size,
            CV_32FC1,
            &mut map1,
            &mut map2,
        )?;
        let mx = map1.data_typed::<f32>()?;
        let my = map2.data_typed::<f32>()?;
        let (qw, qh) = (query.camera.width as f32, query.camera.height as f32);
        let mask: Vec<bool> = mx
            .iter()
            .zip(my)
            .map(|(&x, &y)| x >= 0.0 && y >= 0.0 && x <= qw - 1.0 && y <= qh - 1.0)
            .collect();
        let cover = mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64;
        if cover < 0.97 {
            return Err(Error::Config(format!(
                "the query camera ({}x{}, hfov {:.1} deg) covers only {:.0} % of the database camera's view ({}x{}, hfov {:.1} deg): \
                 it cannot be mapped onto it; rebuild the database for a narrower camera",
                query.camera.width,
                query.camera.height,
                query.camera.hfov_deg(),
                cover * 100.0,
                target.width,
                target.height,
                target.hfov_deg()
            )));
        }
        Ok(Self {
            query,
            target,
            map1,
            map2,
            mask,
        })
    }

    /// The database camera.
    pub fn target(&self) -> &Camera {
        &self.target
    }

    /// Pixels of the prepared image that come from the query image.
    pub fn mask(&self) -> &[bool] {
        &self.mask
    }

    /// Undistorts and resamples one query image.
    pub fn prepare(&self, img: &RgbImage) -> Result<RgbImage, Error> {
        let c = &self.query.camera;
        if img.width != c.width as usize || img.height != c.height as usize {
            return Err(Error::Image(format!(
                "wrong size: {}x{}, the query camera is {}x{}",
                img.width, img.height, c.width, c.height
            )));
        }
        let src = img.to_mat_rgb()?;
        let mut dst = Mat::default();
        imgproc::remap(
            &src,
            &mut dst,
            &self.map1,
            &self.map2,
            imgproc::INTER_LINEAR,
            opencv::core::BORDER_CONSTANT,
            Scalar::all(0.0),
        )?;
        RgbImage::new(
            self.target.width as usize,
            self.target.height as usize,
            dst.data_bytes()?.to_vec(),
        )
    }
}

/// Top-`n` views by L2 distance of (L2-normalised) global descriptors, nearest first. `subset`
/// restricts the search to some views. A partial selection, not a full sort.
pub fn retrieve(
    db: &Database,
    query: &[f32],
    n: usize,
    subset: Option<&[usize]>,
) -> Vec<(usize, f32)> {
    let g = db.manifest.features.global_dim;
    if query.len() != g || n == 0 {
        return Vec::new();
    }
    let m = db.global_matrix();
    let dist = |i: usize| {
        let row = &m[i * g..(i + 1) * g];
        row.iter()
            .zip(query)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
    };
    let mut d: Vec<(usize, f32)> = match subset {
        Some(s) => s.par_iter().map(|&i| (i, dist(i))).collect(),
        None => (0..db.len())
            .into_par_iter()
            .with_min_len(256)
            .map(|i| (i, dist(i)))
            .collect(),
    };
    let k = n.min(d.len());
    if k == 0 {
        return Vec::new();
    }
    if k < d.len() {
        d.select_nth_unstable_by(k - 1, |a, b| a.1.total_cmp(&b.1));
        d.truncate(k);
    }
    d.sort_by(|a, b| a.1.total_cmp(&b.1));
    d
}

/// Settings of the localizer; every default is the published method's or stated here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LocalizerConfig {
    /// Candidates from retrieval (published: 3).
    pub top_n: usize,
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
    /// Reject a fix farther than this from its candidate's pose (m); default twice the grid spacing.
    pub max_correction_m: Option<f64>,
    /// With a prior fix, first search views within this horizontal radius (m) of it.
    pub prior_radius_m: f64,
    /// Keypoints extracted from the query (default: the database's per-view count).
    pub query_max_keypoints: Option<usize>,
    /// Folder with the ONNX models (default: where the database's models were).
    pub models_dir: Option<PathBuf>,
    /// ONNX Runtime threads (default: all cores).
    pub threads: Option<usize>,
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        Self {
            top_n: 3,
            ransac_reproj_px: 3.0,
            ransac_iterations: 1000,
            min_inliers: 15,
            pnp_method: "epnp".into(),
            early_accept_inliers: None,
            max_correction_m: None,
            prior_radius_m: 150.0,
            query_max_keypoints: None,
            models_dir: None,
            threads: None,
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
    /// 3x3 covariance of the camera position (ENU m^2) from the PnP Jacobian.
    pub position_cov: Option<Matrix3<f64>>,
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
    /// 1-sigma horizontal and vertical position uncertainty (m): measurement-noise covariance from the
    /// PnP Jacobian; it does not include errors of the map's 3D points.
    pub sigma_h_m: Option<f64>,
    pub sigma_v_m: Option<f64>,
    pub times: StageTimes,
    /// Every candidate tried, in retrieval order.
    pub candidates: Vec<CandidateResult>,
}

enum GlobalBackend {
    Vlad(crate::vlad::Codebook),
    Effnet(EffnetDescriptor),
}

fn model_path(dir: &Option<PathBuf>, recorded: &Option<PathBuf>, name: &str) -> PathBuf {
    match (dir, recorded) {
        (Some(d), _) => d.join(name),
        (None, Some(r)) => r
            .parent()
            .map(|p| p.join(name))
            .unwrap_or_else(|| PathBuf::from(name)),
        (None, None) => PathBuf::from(name),
    }
}

fn resolve_threads(t: Option<usize>) -> usize {
    t.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2)
    })
}

/// Checks that a model file exists and is the one the database was built with.
fn check_model(db: &Database, p: &Path) -> Result<(), Error> {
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

/// Stage "global-encode": local features and the global descriptor of a prepared query image,
/// with exactly the backends and settings the database was built with.
pub struct QueryEncoder {
    extractor: Box<dyn LocalExtractor>,
    global: GlobalBackend,
}

impl QueryEncoder {
    /// The encoder for a database.
    pub fn new(db: &Database, cfg: &LocalizerConfig) -> Result<Self, Error> {
        let fi = &db.manifest.features;
        let threads = resolve_threads(cfg.threads);
        let mut fc: FeatureConfig = fi.config.clone();
        fc.threads = threads;
        fc.max_keypoints = cfg.query_max_keypoints.unwrap_or(fc.max_keypoints);
        if let Some(name) = fc.local.model_file() {
            let p = model_path(&cfg.models_dir, &fi.config.local_model, name);
            check_model(db, &p)?;
            fc.local_model = Some(p);
        }
        let global = match fc.global {
            GlobalKind::Vlad => {
                GlobalBackend::Vlad(db.codebook().cloned().ok_or_else(|| Error::Database {
                    path: db.dir.clone(),
                    msg: "VLAD database without codebook.bin".into(),
                })?)
            }
            GlobalKind::Effnet => {
                let p = model_path(
                    &cfg.models_dir,
                    &fi.config.global_model,
                    "effnet_lite0_gem.onnx",
                );
                check_model(db, &p)?;
                GlobalBackend::Effnet(EffnetDescriptor::new(&p, threads)?)
            }
        };
        Ok(Self {
            extractor: features::local_extractor(&fc)?,
            global,
        })
    }

    /// Local features and global descriptor; fills `local_ms` and `global_ms` of `t`.
    pub fn encode(
        &mut self,
        img: &RgbImage,
        mask: Option<&[bool]>,
        t: &mut StageTimes,
    ) -> Result<(LocalFeatures, Vec<f32>), Error> {
        let s = Instant::now();
        let f = self.extractor.extract(img, mask)?;
        t.local_ms = s.elapsed().as_secs_f64() * 1e3;
        let s = Instant::now();
        let g = match &mut self.global {
            GlobalBackend::Vlad(cb) => cb.aggregate(&f),
            GlobalBackend::Effnet(e) => e.describe(img)?,
        };
        t.global_ms = s.elapsed().as_secs_f64() * 1e3;
        Ok((f, g))
    }
}

/// 2D query keypoints matched to the stored 3D points of one database view.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Correspondences {
    pub view: usize,
    /// Query pixels.
    pub pts2: Vec<[f64; 2]>,
    /// ENU points (m).
    pub pts3: Vec<[f64; 3]>,
    pub match_ms: f64,
}

/// Stage "local-match": matches query features against database views.
pub struct CandidateMatcher {
    matcher: Box<dyn Matcher>,
    /// Database keypoints and decoded descriptors, cached per view on first use (bounded).
    cache: std::collections::HashMap<usize, (Vec<[f32; 2]>, features::Descriptors)>,
}

const MATCH_CACHE_VIEWS: usize = 4096;

impl CandidateMatcher {
    /// The matcher of a database's feature family.
    pub fn new(db: &Database, cfg: &LocalizerConfig) -> Result<Self, Error> {
        let fi = &db.manifest.features;
        let kind = fi.config.local;
        let model =
            matcher_file(kind).map(|n| model_path(&cfg.models_dir, &fi.config.local_model, n));
        if let Some(p) = &model {
            if !p.is_file() {
                return Err(Error::Model {
                    path: p.clone(),
                    msg: "matcher not found: pass the folder holding the models (--models-dir)"
                        .into(),
                });
            }
        }
        Ok(Self {
            matcher: matcher_for(kind, model.as_deref(), resolve_threads(cfg.threads))?,
            cache: Default::default(),
        })
    }

    /// Matches query features `(keypoints, descriptors)` with view `view`.
    pub fn match_view(
        &mut self,
        db: &Database,
        keypoints: &[[f32; 2]],
        descriptors: &features::Descriptors,
        view: usize,
    ) -> Result<Correspondences, Error> {
        let cam = db.manifest.camera;
        let s = Instant::now();
        if self.cache.len() >= MATCH_CACHE_VIEWS && !self.cache.contains_key(&view) {
            self.cache.clear();
        }
        let (dk, dd) = self.cache.entry(view).or_insert_with(|| {
            let k: Vec<[f32; 2]> = db.keypoints(view).iter().map(|k| [k.u, k.v]).collect();
            (k, db.descriptors(view))
        });
        let (w, h) = (cam.width as usize, cam.height as usize);
        let pairs = self.matcher.match_pair(
            MatchSide {
                keypoints,
                descriptors,
                width: w,
                height: h,
            },
            MatchSide {
                keypoints: dk,
                descriptors: dd,
                width: w,
                height: h,
            },
        )?;
        let kps = db.keypoints(view);
        Ok(Correspondences {
            view,
            pts2: pairs
                .iter()
                .map(|&(i, _)| [keypoints[i][0] as f64, keypoints[i][1] as f64])
                .collect(),
            pts3: pairs
                .iter()
                .map(|&(_, j)| [kps[j].x as f64, kps[j].y as f64, kps[j].z as f64])
                .collect(),
            match_ms: s.elapsed().as_secs_f64() * 1e3,
        })
    }
}

/// Stage "pnp": pose from one candidate's correspondences and its acceptance.
pub fn solve_candidate(
    db: &Database,
    cfg: &LocalizerConfig,
    c: &Correspondences,
) -> Result<CandidateResult, Error> {
    let cam = db.manifest.camera;
    let s = Instant::now();
    let cand = db.pose(c.view);
    let origin = Vector3::from(cand.position);
    let pts3: Vec<Vector3<f64>> = c
        .pts3
        .iter()
        .map(|p| Vector3::new(p[0], p[1], p[2]) - origin)
        .collect();
    let mut res = CandidateResult {
        view: c.view,
        matches: c.pts2.len(),
        inliers: 0,
        pose: None,
        correction_m: f64::NAN,
        position_cov: None,
        match_ms: c.match_ms,
        pnp_ms: 0.0,
        reject: None,
    };
    if c.pts2.len() < cfg.min_inliers.max(6) {
        res.reject = Some("too_few_matches");
        res.pnp_ms = s.elapsed().as_secs_f64() * 1e3;
        return Ok(res);
    }
    let method = match cfg.pnp_method.as_str() {
        "ap3p" => calib3d::SOLVEPNP_AP3P,
        "sqpnp" => calib3d::SOLVEPNP_SQPNP,
        _ => calib3d::SOLVEPNP_EPNP,
    };
    let max_correction = cfg
        .max_correction_m
        .unwrap_or(2.0 * db.manifest.grid.spacing_m);
    match solve_pnp(
        &cam,
        &pts3,
        &c.pts2,
        cfg.ransac_reproj_px,
        cfg.ransac_iterations,
        method,
    )? {
        None => res.reject = Some("pnp_failed"),
        Some(p) => {
            res.inliers = p.inliers;
            let centre = p.centre + origin;
            res.pose = Some(Pose::from_rotation(
                [centre.x, centre.y, centre.z],
                &p.r_world_from_cam,
            ));
            res.correction_m = (centre - origin).norm();
            res.position_cov = p.cov;
            if p.inliers < cfg.min_inliers {
                res.reject = Some("too_few_inliers");
            } else if res.correction_m > max_correction {
                res.reject = Some("correction_too_large");
            }
        }
    }
    res.pnp_ms = s.elapsed().as_secs_f64() * 1e3;
    Ok(res)
}

/// Picks the accepted candidate with the most inliers and converts it to WGS84.
pub fn choose(
    db: &Database,
    frame: &EnuFrame,
    results: Vec<CandidateResult>,
    times: StageTimes,
) -> Fix {
    let best = results
        .iter()
        .enumerate()
        .filter(|(_, r)| r.reject.is_none())
        .max_by_key(|(_, r)| r.inliers)
        .map(|(i, _)| i);
    let mut fix = Fix {
        status: String::new(),
        pose: None,
        geodetic: None,
        inliers: 0,
        candidate: None,
        candidate_pose: None,
        sigma_h_m: None,
        sigma_v_m: None,
        times,
        candidates: Vec::new(),
    };
    match best {
        Some(i) => {
            let r = &results[i];
            fix.status = "ok".into();
            fix.pose = r.pose;
            fix.geodetic = r.pose.map(|p| frame.to_geodetic(p.position));
            fix.inliers = r.inliers;
            fix.candidate = Some(r.view);
            fix.candidate_pose = Some(db.pose(r.view));
            if let Some(c) = r.position_cov {
                fix.sigma_h_m = Some((c[(0, 0)] + c[(1, 1)]).max(0.0).sqrt());
                fix.sigma_v_m = Some(c[(2, 2)].max(0.0).sqrt());
            }
        }
        None => {
            fix.status = if results.is_empty() {
                "no_candidates".into()
            } else {
                // The reason of the candidate that came closest.
                results
                    .iter()
                    .max_by_key(|r| (r.inliers, r.matches))
                    .and_then(|r| r.reject)
                    .unwrap_or("rejected")
                    .into()
            };
            fix.inliers = results.iter().map(|r| r.inliers).max().unwrap_or(0);
        }
    }
    fix.candidates = results;
    fix
}

/// Views within `radius` (horizontal m) of `p`.
pub fn views_near(db: &Database, p: [f64; 3], radius: f64) -> Vec<usize> {
    let r2 = radius * radius;
    (0..db.len())
        .filter(|&i| {
            let q = db.pose(i).position;
            (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= r2
        })
        .collect()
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
        self.encoder.encode(img, mask, t)
    }

    /// Localizes a prepared image (database camera, undistorted). `prior` is a recent position (ENU)
    /// to search near first; without a fix there, the whole database is searched.
    pub fn localize(
        &mut self,
        img: &RgbImage,
        mask: Option<&[bool]>,
        prior: Option<[f64; 3]>,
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
                let fix = self.solve(&f, &g, Some(&near), self.cfg.top_n, times)?;
                if fix.status == "ok" {
                    return Ok(fix);
                }
            }
        }
        self.solve(&f, &g, None, self.cfg.top_n, times)
    }

    /// Retrieval, matching and PnP for given query features.
    pub fn solve(
        &mut self,
        f: &LocalFeatures,
        g: &[f32],
        subset: Option<&[usize]>,
        top_n: usize,
        mut times: StageTimes,
    ) -> Result<Fix, Error> {
        let s = Instant::now();
        let cands = retrieve(&self.db, g, top_n, subset);
        times.retrieve_ms = s.elapsed().as_secs_f64() * 1e3;
        let mut results = Vec::with_capacity(cands.len());
        for &(view, _) in &cands {
            let r = self.try_candidate(f, view)?;
            let done = r.reject.is_none()
                && self
                    .cfg
                    .early_accept_inliers
                    .is_some_and(|n| r.inliers >= n);
            results.push(r);
            if done {
                break;
            }
        }
        times.match_ms = results.iter().map(|r| r.match_ms).sum();
        times.pnp_ms = results.iter().map(|r| r.pnp_ms).sum();
        Ok(self.choose(results, times))
    }

    /// Picks the accepted candidate with the most inliers.
    pub fn choose(&self, results: Vec<CandidateResult>, times: StageTimes) -> Fix {
        choose(&self.db, &self.frame, results, times)
    }

    /// Matches the query against one view and solves PnP.
    pub fn try_candidate(
        &mut self,
        f: &LocalFeatures,
        view: usize,
    ) -> Result<CandidateResult, Error> {
        let c = self
            .matcher
            .match_view(&self.db, &f.keypoints, &f.descriptors, view)?;
        solve_candidate(&self.db, &self.cfg, &c)
    }
}

/// A PnP solution (world frame shifted by the caller's origin).
#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    pub centre: Vector3<f64>,
    pub r_world_from_cam: Matrix3<f64>,
    pub inliers: usize,
    pub cov: Option<Matrix3<f64>>,
}

fn rot_from_rvec(r: &Vector3<f64>) -> Matrix3<f64> {
    *nalgebra::Rotation3::from_scaled_axis(*r).matrix()
}

fn residuals(
    cam: &Camera,
    p: &Vector6<f64>,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    idx: &[usize],
) -> Vec<f64> {
    let r = rot_from_rvec(&Vector3::new(p[0], p[1], p[2]));
    let t = Vector3::new(p[3], p[4], p[5]);
    let mut out = Vec::with_capacity(idx.len() * 2);
    for &i in idx {
        let q = r * pts3[i] + t;
        let (u, v) = cam.project(&q).unwrap_or((f64::NAN, f64::NAN));
        out.push(u - pts2[i][0]);
        out.push(v - pts2[i][1]);
    }
    out
}

/// OpenCV RANSAC PnP (EPnP hypotheses), Levenberg-Marquardt refinement on the inliers, and the
/// position covariance from the reprojection Jacobian (residual variance x (J^T J)^-1).
pub fn solve_pnp(
    cam: &Camera,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    reproj_px: f64,
    iterations: i32,
    method: i32,
) -> Result<Option<PnpSolution>, Error> {
    if pts3.len() < 6 || pts3.len() != pts2.len() {
        return Ok(None);
    }
    let obj: Vector<Point3f> = pts3
        .iter()
        .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
        .collect();
    let img: Vector<Point2f> = pts2
        .iter()
        .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
        .collect();
    let k = k_mat(cam)?;
    let dist = Mat::default();
    let (mut rvec, mut tvec, mut inl) = (Mat::default(), Mat::default(), Mat::default());
    let ok = calib3d::solve_pnp_ransac(
        &obj,
        &img,
        &k,
        &dist,
        &mut rvec,
        &mut tvec,
        false,
        iterations,
        reproj_px as f32,
        0.999,
        &mut inl,
        method,
    )?;
    if !ok || inl.empty() {
        return Ok(None);
    }
    let idx: Vec<usize> = inl
        .data_typed::<i32>()?
        .iter()
        .map(|&i| i as usize)
        .collect();
    if idx.len() < 6 {
        return Ok(None);
    }
    let o_in: Vector<Point3f> = idx.iter().map(|&i| obj.get(i)).collect::<Result<_, _>>()?;
    let i_in: Vector<Point2f> = idx.iter().map(|&i| img.get(i)).collect::<Result<_, _>>()?;
    let crit = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        30,
        1e-10,
    )?;
    let mut rv = Mat::default();
    let mut tv = Mat::default();
    rvec.convert_to(&mut rv, CV_64F, 1.0, 0.0)?;
    tvec.convert_to(&mut tv, CV_64F, 1.0, 0.0)?;
    calib3d::solve_pnp_refine_lm(&o_in, &i_in, &k, &dist, &mut rv, &mut tv, crit)?;
    let r = rv.data_typed::<f64>()?;
    let t = tv.data_typed::<f64>()?;
    if r.len() != 3 || t.len() != 3 || r.iter().chain(t).any(|v| !v.is_finite()) {
        return Ok(None);
    }
    let p = Vector6::new(r[0], r[1], r[2], t[0], t[1], t[2]);
    // Inliers after refinement, at the RANSAC threshold.
    let all: Vec<usize> = (0..pts3.len()).collect();
    let res_all = residuals(cam, &p, pts3, pts2, &all);
    let inliers: Vec<usize> = all
        .iter()
        .copied()
        .filter(|&i| {
            (res_all[2 * i].powi(2) + res_all[2 * i + 1].powi(2)).sqrt()
                <= reproj_px.max(1e-6) * 1.5
        })
        .collect();
    let rcw = rot_from_rvec(&Vector3::new(p[0], p[1], p[2]));
    let tt = Vector3::new(p[3], p[4], p[5]);
    let centre = -(rcw.transpose() * tt);
    // Covariance of the camera centre by numeric Jacobians.
    let cov = (inliers.len() > 6).then(|| {
        let base = residuals(cam, &p, pts3, pts2, &inliers);
        let n = base.len();
        let mut jt = nalgebra::DMatrix::<f64>::zeros(6, n);
        for k in 0..6 {
            let mut q = p;
            let h = if k < 3 { 1e-6 } else { 1e-4 };
            q[k] += h;
            let r1 = residuals(cam, &q, pts3, pts2, &inliers);
            for (j, (a, b)) in r1.iter().zip(&base).enumerate() {
                jt[(k, j)] = (a - b) / h;
            }
        }
        let jtj: Matrix6<f64> = Matrix6::from_iterator((&jt * jt.transpose()).iter().copied());
        let sigma2 = base.iter().map(|r| r * r).sum::<f64>() / (n as f64 - 6.0).max(1.0);
        let cp = jtj.try_inverse()? * sigma2;
        let mut jc = nalgebra::Matrix3x6::<f64>::zeros();
        let c0 = centre;
        for k in 0..6 {
            let mut q = p;
            let h = if k < 3 { 1e-6 } else { 1e-4 };
            q[k] += h;
            let rk = rot_from_rvec(&Vector3::new(q[0], q[1], q[2]));
            let ck = -(rk.transpose() * Vector3::new(q[3], q[4], q[5]));
            for a in 0..3 {
                jc[(a, k)] = (ck[a] - c0[a]) / h;
            }
        }
        Some(jc * cp * jc.transpose())
    });
    Ok(Some(PnpSolution {
        centre,
        r_world_from_cam: rcw.transpose(),
        inliers: inliers.len(),
        cov: cov.flatten(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pnp_recovers_a_known_pose_with_outliers() {
        let cam = Camera::from_hfov(640, 480, 80.0).expect("camera");
        let pose = Pose {
            position: [3.0, -4.0, 70.0],
            heading_deg: 40.0,
            tilt_deg: 50.0,
            roll_deg: 2.0,
        };
        let (mut p3, mut p2) = (Vec::new(), Vec::new());
        let mut s = 12345u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 10_000) as f64 / 10_000.0
        };
        while p3.len() < 200 {
            let (u, v) = (rnd() * 639.0, rnd() * 479.0);
            let ray = pose.r_world_from_cam() * cam.ray(u, v);
            if ray.z >= -1e-3 {
                continue;
            }
            let ground = 5.0 * rnd();
            let t = (ground - 70.0) / ray.z;
            let w = Vector3::from(pose.position) + ray * t;
            p3.push(w);
            let outlier = p3.len() % 4 == 0;
            p2.push(if outlier {
                [rnd() * 639.0, rnd() * 479.0]
            } else {
                [u, v]
            });
        }
        let sol = solve_pnp(&cam, &p3, &p2, 1.0, 1000, calib3d::SOLVEPNP_EPNP)
            .expect("pnp")
            .expect("solution");
        let c = sol.centre;
        assert!((c - Vector3::from(pose.position)).norm() < 1e-3, "{c:?}");
        assert!(
            sol.inliers >= 150 && sol.inliers <= 151,
            "inliers {}",
            sol.inliers
        );
        let est = Pose::from_rotation([c.x, c.y, c.z], &sol.r_world_from_cam);
        assert!(
            (est.heading_deg - 40.0).abs() < 1e-3
                && (est.tilt_deg - 50.0).abs() < 1e-3
                && (est.roll_deg - 2.0).abs() < 1e-3
        );
        let cov = sol.cov.expect("cov");
        assert!(
            cov[(0, 0)] >= 0.0 && cov[(0, 0)].sqrt() < 0.01,
            "exact data give a tiny covariance: {cov}"
        );
    }
}
