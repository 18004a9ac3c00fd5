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
    /// Gaussian sigma (query pixels) applied before resampling: anti-aliasing when the query
    /// camera has finer pixels than the database camera.
    pre_sigma: f64,
    /// Gaussian sigma (database-camera pixels) applied after resampling: resolution matching.
    post_sigma: f64,
}

/// Blur (database-camera pixels) that brings a sharp query to the detail of the database's renders.
/// A view rendered at height `h` and tilt `t` from an ortho of `r` m per pixel shows a texel as
/// `rho = r * f * sin(t) / h` pixels; bilinear texture lookup blurs it to a sigma of about
/// `0.41 rho` (a triangle kernel of width `rho`). A real photo has about 0.5 px of blur, so the query
/// gets the difference. `rho` is the median over the database's altitudes and tilts (the vehicle's
/// height is not known before the fix). 0 where the renders are sharper than their pixels.
pub fn resolution_match_sigma(db: &crate::db::Manifest) -> f64 {
    let Some(r) = db.map_resolution_m.filter(|r| *r > 0.0) else {
        return 0.0;
    };
    let f = db.camera.fx.min(db.camera.fy);
    let mut rho: Vec<f64> = db
        .grid
        .altitudes_agl_m
        .iter()
        .flat_map(|&h| {
            db.grid
                .tilts_deg
                .iter()
                .map(move |&t| r * f * t.to_radians().sin().max(0.1) / h.max(1.0))
        })
        .collect();
    rho.sort_by(f64::total_cmp);
    let Some(&m) = rho.get(rho.len() / 2) else {
        return 0.0;
    };
    ((0.41 * m).powi(2) - 0.25).max(0.0).sqrt()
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
        // Anti-aliasing: a query pixel pitch finer than the target's by s needs sigma 0.5 sqrt(s^2 - 1).
        let s = (query.camera.fx / target.fx).min(query.camera.fy / target.fy);
        let pre_sigma = if s > 1.05 {
            0.5 * (s * s - 1.0).sqrt()
        } else {
            0.0
        };
        Ok(Self {
            query,
            target,
            map1,
            map2,
            mask,
            pre_sigma,
            post_sigma: 0.0,
        })
    }

    /// The preparer for a database: anti-aliasing, and with `match_resolution` the query is also
    /// brought to the detail of the database's renders ([`resolution_match_sigma`]).
    pub fn for_database(
        query: QueryCamera,
        db: &crate::db::Manifest,
        match_resolution: bool,
    ) -> Result<Self, Error> {
        let mut p = Self::new(query, db.camera)?;
        if match_resolution {
            p.post_sigma = resolution_match_sigma(db);
        }
        Ok(p)
    }

    /// Blur after resampling (database-camera pixels; 0 = none).
    pub fn resolution_sigma(&self) -> f64 {
        self.post_sigma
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
        let mut src = img.to_mat_rgb()?;
        if self.pre_sigma > 0.0 {
            let mut b = Mat::default();
            imgproc::gaussian_blur_def(&src, &mut b, Size::new(0, 0), self.pre_sigma)?;
            src = b;
        }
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
        if self.post_sigma > 0.0 {
            let mut b = Mat::default();
            imgproc::gaussian_blur_def(&dst, &mut b, Size::new(0, 0), self.post_sigma)?;
            dst = b;
        }
        RgbImage::new(
            self.target.width as usize,
            self.target.height as usize,
            dst.data_bytes()?.to_vec(),
        )
    }
}

/// Top-`n` views by inner product of the (L2-normalised) global descriptors, most similar first,
/// as `(view, similarity)`. Only the database's retrievable views take part (see
/// [`crate::db::RetrievalRule`]): a view that sees no map has a degenerate vector whose L2 distance
/// to any query (1.0) would beat every real view less than 0.5 similar, the normal case for a real
/// photo against a render; by inner product such a vector scores 0 and is left out anyway.
/// `subset` restricts the search to some views. A partial selection, not a full sort.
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
    let sim = |i: usize| {
        let row = &m[i * g..(i + 1) * g];
        let s = row.iter().zip(query).map(|(a, b)| a * b).sum::<f32>();
        if s.is_nan() {
            f32::NEG_INFINITY
        } else {
            s
        }
    };
    let mut d: Vec<(usize, f32)> = match subset {
        Some(s) => s
            .par_iter()
            .filter(|&&i| db.is_retrievable(i))
            .map(|&i| (i, sim(i)))
            .collect(),
        None => db
            .retrievable()
            .par_iter()
            .with_min_len(256)
            .map(|&i| (i, sim(i)))
            .collect(),
    };
    // Most similar first (NaN was mapped to -inf, so this is a total order).
    let order = |a: &(usize, f32), b: &(usize, f32)| b.1.total_cmp(&a.1);
    let k = n.min(d.len());
    if k == 0 {
        return Vec::new();
    }
    if k < d.len() {
        d.select_nth_unstable_by(k - 1, order);
        d.truncate(k);
    }
    d.sort_by(order);
    d
}

/// Cheap re-ranking of a long retrieval list: for each view, mutual nearest neighbours (ratio 0.9)
/// between an even subsample of the query's keypoints and the view's strongest stored keypoints,
/// then a RANSAC PnP on their stored 3D points; views are ordered by that inlier count (ties by
/// retrieval similarity) and the first `keep` returned. Global descriptors of a real photo and a
/// render are only loosely similar, so the right view is often in the top 30-50 but not the top 3;
/// geometry sorts it to the front at a fraction of the learned matcher's cost.
pub fn rerank(
    db: &Database,
    cfg: &LocalizerConfig,
    keypoints: &[[f32; 2]],
    descriptors: &features::Descriptors,
    cands: &[(usize, f32)],
    keep: usize,
) -> Result<Vec<(usize, f32)>, Error> {
    let nq = keypoints.len();
    let k = cfg.rerank_keypoints.max(16);
    let qi: Vec<usize> = if nq <= k {
        (0..nq).collect()
    } else {
        (0..k).map(|i| i * nq / k).collect()
    };
    let qd = descriptors.select(&qi);
    let cam = db.manifest.camera;
    // Tier 1 (every view): mutual nearest neighbours.
    let mut tier1: Vec<Tier1> = cands
        .par_iter()
        .map(|&(view, sim)| -> Result<_, Error> {
            let kps = db.keypoints(view);
            let mut vi: Vec<usize> = (0..kps.len()).collect();
            vi.sort_by(|&a, &b| kps[b].score.total_cmp(&kps[a].score));
            vi.truncate(k);
            let vd = db.descriptors(view).select(&vi);
            let pairs = mutual_nn(&qd, &vd, 0.9)?;
            let o = db.pose(view).position;
            let p3 = pairs
                .iter()
                .map(|&(_, j)| {
                    let r = &kps[vi[j]];
                    [r.x as f64 - o[0], r.y as f64 - o[1], r.z as f64 - o[2]]
                })
                .collect();
            let p2 = pairs
                .iter()
                .map(|&(i, _)| {
                    let q = keypoints[qi[i]];
                    [q[0] as f64, q[1] as f64]
                })
                .collect();
            Ok((view, sim, p3, p2))
        })
        .collect::<Result<_, _>>()?;
    tier1.sort_by(|a, b| b.2.len().cmp(&a.2.len()).then(b.1.total_cmp(&a.1)));
    // Tier 2 (the views with most mutual matches): RANSAC PnP inliers on their 3D points.
    let verify = (keep + 3).min(tier1.len());
    let mut scored: Vec<(usize, f32, usize, usize)> = tier1[..verify]
        .par_iter()
        .map(|(view, sim, p3, p2)| -> Result<_, Error> {
            let inl = ransac_inliers(&cam, p3, p2, cfg.ransac_reproj_px, 100)?;
            Ok((*view, *sim, inl, p3.len()))
        })
        .collect::<Result<_, _>>()?;
    scored.sort_by(|a, b| b.2.cmp(&a.2).then(b.3.cmp(&a.3)).then(b.1.total_cmp(&a.1)));
    Ok(scored
        .into_iter()
        .map(|(v, s, _, _)| (v, s))
        .chain(tier1[verify..].iter().map(|t| (t.0, t.1)))
        .take(keep)
        .collect())
}

/// A view's mutual matches in re-ranking: view, similarity, 3D points (relative to the view's
/// camera), query pixels.
type Tier1 = (usize, f32, Vec<[f64; 3]>, Vec<[f64; 2]>);

/// Inliers of a plain RANSAC PnP (EPnP, no refinement): the cheap geometric score of re-ranking.
fn ransac_inliers(
    cam: &Camera,
    p3: &[[f64; 3]],
    p2: &[[f64; 2]],
    px: f64,
    iterations: i32,
) -> Result<usize, Error> {
    if p3.len() < 6 || p3.len() != p2.len() {
        return Ok(0);
    }
    let obj: Vector<Point3f> = p3
        .iter()
        .map(|p| Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32))
        .collect();
    let img: Vector<Point2f> = p2
        .iter()
        .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
        .collect();
    let (mut rvec, mut tvec, mut inl) = (Mat::default(), Mat::default(), Mat::default());
    let ok = calib3d::solve_pnp_ransac(
        &obj,
        &img,
        &k_mat(cam)?,
        &Mat::default(),
        &mut rvec,
        &mut tvec,
        false,
        iterations,
        px as f32,
        0.99,
        &mut inl,
        calib3d::SOLVEPNP_AP3P,
    )?;
    Ok(if ok { inl.rows().max(0) as usize } else { 0 })
}

/// Mutual nearest neighbours with a ratio test. Float descriptors go through one matrix product
/// (squared L2 = |a|^2 + |b|^2 - 2 a.b), binary ones through the Hamming matcher.
fn mutual_nn(
    a: &features::Descriptors,
    b: &features::Descriptors,
    ratio: f32,
) -> Result<Vec<(usize, usize)>, Error> {
    use features::Descriptors::Float;
    let (
        Float { dim, data: da },
        Float {
            dim: db_,
            data: dbb,
        },
    ) = (a, b)
    else {
        return crate::matcher::NearestNeighbourMatcher { ratio }.match_descriptors(a, b);
    };
    let (m, n) = (a.len(), b.len());
    if *dim != *db_ || m == 0 || n == 0 {
        return Ok(Vec::new());
    }
    // ndarray's dot is matrixmultiply's blocked SGEMM (nalgebra's dynamic product is not blocked).
    let (Ok(ma), Ok(mb)) = (
        ndarray::ArrayView2::from_shape((m, *dim), da),
        ndarray::ArrayView2::from_shape((n, *dim), dbb),
    ) else {
        return Ok(Vec::new());
    };
    // n x m, row j = view descriptor j against every query row (contiguous).
    let dots = mb.dot(&ma.t());
    let na: Vec<f32> = ma.rows().into_iter().map(|r| r.dot(&r)).collect();
    let nb: Vec<f32> = mb.rows().into_iter().map(|r| r.dot(&r)).collect();
    let r2 = ratio * ratio;
    // Walk `dots` row by row (view descriptor j), keeping each query row's best two and each view
    // descriptor's best query row.
    let (mut b1, mut b2, mut bj) = (vec![f32::MAX; m], vec![f32::MAX; m], vec![0usize; m]);
    let mut best_b = vec![(f32::MAX, 0usize); n];
    for (j, col) in dots.rows().into_iter().enumerate() {
        for (i, &dot) in col.iter().enumerate() {
            let x = na[i] + nb[j] - 2.0 * dot;
            if x < b1[i] {
                b2[i] = b1[i];
                b1[i] = x;
                bj[i] = j;
            } else if x < b2[i] {
                b2[i] = x;
            }
            if x < best_b[j].0 {
                best_b[j] = (x, i);
            }
        }
    }
    let fwd: Vec<(usize, f32, f32)> = (0..m).map(|i| (bj[i], b1[i], b2[i])).collect();
    Ok(fwd
        .iter()
        .enumerate()
        .filter(|(i, (j, b1, b2))| best_b[*j].1 == *i && *b1 < r2 * *b2)
        .map(|(i, (j, _, _))| (i, *j))
        .collect())
}

/// Retrieval as the localizer runs it: the top `n` by global similarity, or with re-ranking
/// (`cfg.rerank_pool > n`) the best `n` of the top `rerank_pool` after [`rerank`].
pub fn retrieve_candidates(
    db: &Database,
    cfg: &LocalizerConfig,
    keypoints: &[[f32; 2]],
    descriptors: &features::Descriptors,
    global: &[f32],
    n: usize,
    subset: Option<&[usize]>,
) -> Result<Vec<(usize, f32)>, Error> {
    if cfg.rerank_pool > n {
        let pool = retrieve(db, global, cfg.rerank_pool, subset);
        rerank(db, cfg, keypoints, descriptors, &pool, n)
    } else {
        Ok(retrieve(db, global, n, subset))
    }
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
    /// Acceptance rule: "geometric" (default: evidence and flight envelope, see [`Acceptance`]) or
    /// "published" (most inliers with a correction of at most twice the grid spacing).
    pub acceptance: String,
    /// Reject a fix farther than this from its candidate's pose (m). The published rule's gate
    /// (default there: twice the grid spacing); the geometric rule applies it only when set.
    pub max_correction_m: Option<f64>,
    /// The geometric rule's thresholds.
    pub accept: Acceptance,
    /// With a prior fix, first search views within this horizontal radius (m) of it.
    pub prior_radius_m: f64,
    /// Keypoints extracted from the query (default: the database's per-view count).
    pub query_max_keypoints: Option<usize>,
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
            ransac_reproj_px: 3.0,
            ransac_iterations: 1000,
            min_inliers: 15,
            pnp_method: "epnp".into(),
            early_accept_inliers: None,
            acceptance: "geometric".into(),
            max_correction_m: None,
            accept: Acceptance::default(),
            prior_radius_m: 150.0,
            query_max_keypoints: None,
            match_resolution: true,
            models_dir: None,
            threads: None,
        }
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
    /// Largest 1-sigma horizontal uncertainty from the PnP Jacobian (m).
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
        inlier_ratio: f64::NAN,
        spread: f64::NAN,
        overlap: f64::NAN,
        height_above_ground_m: f64::NAN,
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
    let published = cfg.acceptance == "published";
    let max_correction = if published {
        Some(
            cfg.max_correction_m
                .unwrap_or(2.0 * db.manifest.grid.spacing_m),
        )
    } else {
        cfg.max_correction_m
    };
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
            let pose = Pose::from_rotation([centre.x, centre.y, centre.z], &p.r_world_from_cam);
            res.pose = Some(pose);
            res.correction_m = (centre - origin).norm();
            res.position_cov = p.cov;
            evidence(db, &cam, c, &p, &pose, &mut res)?;
            res.reject = if p.inliers < cfg.min_inliers {
                Some("too_few_inliers")
            } else if max_correction.is_some_and(|m| res.correction_m > m) {
                Some("correction_too_large")
            } else if published {
                None
            } else {
                geometric_reject(db, &cfg.accept, &pose, &res)
            };
        }
    }
    res.pnp_ms = s.elapsed().as_secs_f64() * 1e3;
    Ok(res)
}

/// Fills the evidence fields of a candidate with a PnP solution.
fn evidence(
    db: &Database,
    cam: &Camera,
    c: &Correspondences,
    p: &PnpSolution,
    pose: &Pose,
    res: &mut CandidateResult,
) -> Result<(), Error> {
    res.inlier_ratio = p.inliers as f64 / c.pts2.len().max(1) as f64;
    // Convex hull of the inlier pixels.
    let hull_in: Vector<Point2f> = p
        .inlier_idx
        .iter()
        .map(|&i| Point2f::new(c.pts2[i][0] as f32, c.pts2[i][1] as f32))
        .collect();
    res.spread = if hull_in.len() >= 3 {
        let mut hull = Vector::<Point2f>::new();
        imgproc::convex_hull(&hull_in, &mut hull, false, true)?;
        imgproc::contour_area(&hull, false)? / (cam.width as f64 * cam.height as f64)
    } else {
        0.0
    };
    res.overlap = footprint_overlap(db, c.view, pose);
    let mut zs: Vec<f64> = p.inlier_idx.iter().map(|&i| c.pts3[i][2]).collect();
    zs.sort_by(f64::total_cmp);
    if let Some(&zm) = zs.get(zs.len() / 2) {
        res.height_above_ground_m = pose.position[2] - zm;
    }
    Ok(())
}

/// Share of view `view`'s stored 3D points that a database-camera at `pose` sees inside its image:
/// how much of the view's ground footprint the pose's own footprint covers (used by the acceptance
/// rule for a solved pose, and by the evaluation for the truth pose).
pub fn footprint_overlap(db: &Database, view: usize, pose: &Pose) -> f64 {
    let cam = db.manifest.camera;
    let r_cw = pose.r_world_from_cam().transpose();
    let c = Vector3::from(pose.position);
    let kps = db.keypoints(view);
    let (w, h) = (cam.width as f64 - 0.5, cam.height as f64 - 0.5);
    let seen = kps
        .iter()
        .filter(|k| {
            let q = r_cw * (Vector3::new(k.x as f64, k.y as f64, k.z as f64) - c);
            cam.project(&q)
                .is_some_and(|(u, v)| u >= -0.5 && v >= -0.5 && u <= w && v <= h)
        })
        .count();
    seen as f64 / kps.len().max(1) as f64
}

/// `x >= min`, false for NaN (evidence that could not be measured never passes).
fn at_least(x: f64, min: f64) -> bool {
    x >= min
}

/// The geometric acceptance rule's verdict on a candidate with a pose (`None` = accepted).
fn geometric_reject(
    db: &Database,
    a: &Acceptance,
    pose: &Pose,
    r: &CandidateResult,
) -> Option<&'static str> {
    let g = &db.manifest.grid;
    let lo_alt = g
        .altitudes_agl_m
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    let hi_alt = g.altitudes_agl_m.iter().copied().fold(0.0, f64::max);
    let lo_tilt = g.tilts_deg.iter().copied().fold(90.0, f64::min);
    let sigma_h = r
        .position_cov
        .map(|c| (c[(0, 0)] + c[(1, 1)]).max(0.0).sqrt());
    let agl = r.height_above_ground_m;
    if !at_least(r.inlier_ratio, a.min_inlier_ratio) {
        Some("low_inlier_ratio")
    } else if !at_least(r.spread, a.min_inlier_spread) {
        Some("inliers_clustered")
    } else if !at_least(r.overlap, a.min_footprint_overlap) {
        Some("footprint_mismatch")
    } else if !at_least(agl, f64::MIN_POSITIVE)
        || (lo_alt.is_finite() && agl < a.height_factor[0] * lo_alt)
        || (hi_alt > 0.0 && agl > a.height_factor[1] * hi_alt)
    {
        Some("height_outside_envelope")
    } else if pose.tilt_deg < lo_tilt - a.max_tilt_below_db_deg {
        Some("tilt_outside_envelope")
    } else if sigma_h.is_none_or(|s| !at_least(a.max_sigma_h_m, s)) {
        Some("uncertain")
    } else {
        None
    }
}

/// Picks the accepted candidate with the most inliers and converts it to WGS84. Under the
/// geometric rule, a second accepted candidate with nearly as many inliers somewhere else makes
/// the frame ambiguous (no fix): two places explain the image about equally well.
pub fn choose(
    db: &Database,
    cfg: &LocalizerConfig,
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
    let ambiguous = best.is_some_and(|b| {
        cfg.acceptance != "published"
            && results.iter().enumerate().any(|(j, r)| {
                let (Some(p), Some(q)) = (r.pose, results[b].pose) else {
                    return false;
                };
                j != b
                    && r.reject.is_none()
                    && r.inliers as f64 >= cfg.accept.ambiguity_ratio * results[b].inliers as f64
                    && dist3(p.position, q.position) > cfg.accept.ambiguity_m
            })
    });
    let best = if ambiguous { None } else { best };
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
            } else if ambiguous {
                "ambiguous".into()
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

fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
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
        choose(&self.db, &self.cfg, &self.frame, results, times)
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
    /// Indices (into the input points) of the inliers after refinement.
    pub inlier_idx: Vec<usize>,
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
        inlier_idx: inliers,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_mutual_nn_equals_the_reference_matcher() {
        let mut s = 99u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 10_000) as f32 / 10_000.0 - 0.5
        };
        let dim = 16;
        let a: Vec<f32> = (0..120 * dim).map(|_| rnd()).collect();
        // b holds noisy copies of the first 60 rows of a, then unrelated rows.
        let mut b: Vec<f32> = a[..60 * dim].iter().map(|x| x + 0.05 * rnd()).collect();
        b.extend((0..40 * dim).map(|_| rnd()));
        let (da, db) = (
            features::Descriptors::Float { dim, data: a },
            features::Descriptors::Float { dim, data: b },
        );
        let fast = mutual_nn(&da, &db, 0.9).expect("fast");
        let reference = crate::matcher::NearestNeighbourMatcher { ratio: 0.9 }
            .match_descriptors(&da, &db)
            .expect("reference");
        assert_eq!(fast, reference);
        assert!(
            fast.len() >= 50 && fast.iter().filter(|(i, j)| i == j).count() >= 50,
            "the noisy copies match back: {} pairs",
            fast.len()
        );
    }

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
