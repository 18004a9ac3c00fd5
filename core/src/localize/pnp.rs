//! Stage "pnp": pose of each candidate (RANSAC PnP, refinement, covariance), the acceptance
//! evidence, and the choice of one fix per frame.

use std::time::Instant;

use nalgebra::{Matrix3, Vector3, Vector6};
use opencv::core::{Mat, Point2f, Point3f, Vector, CV_64F};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};

use crate::camera::{Camera, Pose};
use crate::db::{Database, MapError};
use crate::geodesy::EnuFrame;
use crate::Error;

use super::config::{Acceptance, AcceptanceRule, LocalizerConfig, PnpMethod};
use super::types::{dist3, k_mat, CandidateResult, Correspondences, Fix, StageTimes, Status};
use super::uncertainty::{
    centre_of, design_effect, hypothesis_weights, map_cov, other_minima, refine_lm, residuals,
    robust_cost, rot_from_rvec, sigma_h, split_cov, AttitudePrior, ErrorTerms, Linearisation,
    Minimum,
};

/// Stage "pnp": pose from one candidate's correspondences and its acceptance.
pub fn solve_candidate(
    db: &Database,
    cfg: &LocalizerConfig,
    c: &Correspondences,
    attitude: Option<&AttitudePrior>,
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
        terms: None,
        match_ms: c.match_ms,
        pnp_ms: 0.0,
        reject: None,
    };
    if c.pts2.len() < cfg.min_inliers.max(6) {
        res.reject = Some(Status::TooFewMatches);
        res.pnp_ms = s.elapsed().as_secs_f64() * 1e3;
        return Ok(res);
    }
    let method = match cfg.pnp {
        PnpMethod::Ap3p => calib3d::SOLVEPNP_AP3P,
        PnpMethod::Sqpnp => calib3d::SOLVEPNP_SQPNP,
        PnpMethod::Epnp => calib3d::SOLVEPNP_EPNP,
    };
    let published = cfg.acceptance == AcceptanceRule::Published;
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
        cfg.ransac_px,
        cfg.ransac_iters,
        method,
    )? {
        None => res.reject = Some(Status::PnpFailed),
        Some(mut p) => {
            let map = cfg.map_error.apply(MapError::of(&db.manifest));
            let tau = inlier_threshold(cfg.ransac_px);
            let model = assess(&cam, &mut p, &pts3, &c.pts2, &map, attitude, tau)?;
            res.inliers = p.inliers;
            let centre = p.centre + origin;
            let pose = Pose::from_rotation([centre.x, centre.y, centre.z], &p.r_world_from_cam);
            res.pose = Some(pose);
            res.correction_m = (centre - origin).norm();
            res.position_cov = model.map(|m| m.0);
            res.terms = model.map(|m| m.1);
            evidence(db, &cam, c, &p, &pose, &mut res)?;
            let attitude_off = match (attitude, res.terms) {
                (Some(a), Some(t)) => t.attitude_deg > ATTITUDE_GATE_SIGMAS * a.sigma_deg,
                _ => false,
            };
            res.reject = if p.inliers < cfg.min_inliers {
                Some(Status::TooFewInliers)
            } else if attitude_off {
                Some(Status::AttitudeMismatch)
            } else if max_correction.is_some_and(|m| res.correction_m > m) {
                Some(Status::CorrectionTooLarge)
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
) -> Option<Status> {
    let g = &db.manifest.grid;
    let lo_alt = g
        .altitudes_agl_m
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    let hi_alt = g.altitudes_agl_m.iter().copied().fold(0.0, f64::max);
    let lo_tilt = g.tilts_deg.iter().copied().fold(90.0, f64::min);
    let sigma_h = r.position_cov.map(|c| sigma_h(&c));
    let agl = r.height_above_ground_m;
    if !at_least(r.inlier_ratio, a.min_inlier_ratio) {
        Some(Status::LowInlierRatio)
    } else if !at_least(r.spread, a.min_inlier_spread) {
        Some(Status::InliersClustered)
    } else if !at_least(r.overlap, a.min_footprint_overlap) {
        Some(Status::FootprintMismatch)
    } else if !at_least(agl, f64::MIN_POSITIVE)
        || (lo_alt.is_finite() && agl < a.min_height_factor * lo_alt)
        || (hi_alt > 0.0 && agl > a.max_height_factor * hi_alt)
    {
        Some(Status::HeightOutsideEnvelope)
    } else if pose.tilt_deg < lo_tilt - a.max_tilt_below_db_deg {
        Some(Status::TiltOutsideEnvelope)
    } else if sigma_h.is_none_or(|s| !at_least(a.max_sigma_h_m, s)) {
        Some(Status::Uncertain)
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
        cfg.acceptance != AcceptanceRule::Published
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
    let uncertain = best.is_some_and(|b| fix_uncertain(cfg, &results, b));
    let best = if ambiguous || uncertain { None } else { best };
    let mut fix = Fix {
        status: Status::Rejected,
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
            fix.status = Status::Ok;
            fix.pose = r.pose;
            fix.geodetic = r.pose.map(|p| frame.to_geodetic(p.position));
            fix.inliers = r.inliers;
            fix.candidate = Some(r.view);
            fix.candidate_pose = Some(db.pose(r.view));
            if let Some(c) = r.position_cov {
                let c = c + candidate_spread(&results, i);
                fix.sigma_h_m = Some(sigma_h(&c));
                fix.sigma_v_m = Some(c[(2, 2)].max(0.0).sqrt());
            }
        }
        None => {
            fix.status = if results.is_empty() {
                Status::NoCandidates
            } else if ambiguous {
                Status::Ambiguous
            } else if uncertain {
                Status::Uncertain
            } else {
                // The reason of the candidate that came closest.
                results
                    .iter()
                    .max_by_key(|r| (r.inliers, r.matches))
                    .and_then(|r| r.reject)
                    .unwrap_or(Status::Rejected)
            };
            fix.inliers = results.iter().map(|r| r.inliers).max().unwrap_or(0);
        }
    }
    fix.candidates = results;
    fix
}

/// The geometric rule's bound on the uncertainty applied to what the fix would claim, the spread
/// between the accepted candidates included: accepted candidates that disagree widely make the
/// frame uncertain even when each alone was certain enough.
fn fix_uncertain(cfg: &LocalizerConfig, results: &[CandidateResult], best: usize) -> bool {
    cfg.acceptance != AcceptanceRule::Published
        && results[best]
            .position_cov
            .map(|c| sigma_h(&(c + candidate_spread(results, best))))
            .is_some_and(|s| s > cfg.accept.max_sigma_h_m)
}

/// The measured spread between the chosen candidate and the other accepted candidates that agree
/// with it: each is the same frame solved against another render (another view position and
/// heading), so their differences measure what depends on the render rather than the map (its
/// sampling of the ground, occlusions, the appearance at that view angle). Covariance of one
/// solution: the mean of d d^T / 2 over the differences d (each holds two solutions' errors); zero
/// with fewer than two accepted candidates.
pub fn candidate_spread(results: &[CandidateResult], best: usize) -> Matrix3<f64> {
    let Some(b) = results.get(best).and_then(|r| r.pose) else {
        return Matrix3::zeros();
    };
    let mut s = Matrix3::zeros();
    let mut n = 0usize;
    for (j, r) in results.iter().enumerate() {
        let Some(p) = r.pose.filter(|_| j != best && r.reject.is_none()) else {
            continue;
        };
        let d = Vector3::from(p.position) - Vector3::from(b.position);
        s += d * d.transpose() / 2.0;
        n += 1;
    }
    if n == 0 {
        s
    } else {
        s / n as f64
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
    /// The pose as OpenCV's (rvec, tvec), world (shifted) to camera.
    pub params: Vector6<f64>,
    /// Covariance of the centre from the reprojection scatter alone (independent pixel noise).
    pub cov: Option<Matrix3<f64>>,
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
    let (mut rv, mut tv) = (Mat::default(), Mat::default());
    rvec.convert_to(&mut rv, CV_64F, 1.0, 0.0)?;
    tvec.convert_to(&mut tv, CV_64F, 1.0, 0.0)?;
    let (r, t) = (rv.data_typed::<f64>()?, tv.data_typed::<f64>()?);
    if r.len() != 3 || t.len() != 3 {
        return Ok(None);
    }
    let p0 = Vector6::new(r[0], r[1], r[2], t[0], t[1], t[2]);
    let Some(p) = refine_lm(cam, pts3, pts2, &idx, &p0) else {
        return Ok(None);
    };
    // Inliers after refinement, at the RANSAC threshold.
    let all: Vec<usize> = (0..pts3.len()).collect();
    let res_all = residuals(cam, &p, pts3, pts2, &all);
    let inliers: Vec<usize> = all
        .iter()
        .copied()
        .filter(|&i| {
            (res_all[2 * i].powi(2) + res_all[2 * i + 1].powi(2)).sqrt()
                <= inlier_threshold(reproj_px)
        })
        .collect();
    let rcw = rot_from_rvec(&Vector3::new(p[0], p[1], p[2]));
    let centre = centre_of(&p);
    let cov = (inliers.len() > 6)
        .then(|| Linearisation::at(cam, &p, pts3, pts2, &inliers))
        .flatten()
        .map(|l| l.centre_cov(l.sigma2()));
    Ok(Some(PnpSolution {
        centre,
        r_world_from_cam: rcw.transpose(),
        params: p,
        inliers: inliers.len(),
        cov,
        inlier_idx: inliers,
    }))
}

/// Inliers after refinement: residual at most 1.5 x the RANSAC threshold (px).
pub fn inlier_threshold(ransac_px: f64) -> f64 {
    ransac_px.max(1e-6) * 1.5
}

/// Gate of the attitude prior: a solved gravity farther than this many prior sigmas from the
/// prior's is refused (sqrt of the 99.9 % point of chi-square with 2 degrees of freedom).
pub const ATTITUDE_GATE_SIGMAS: f64 = 3.72;

/// The error model of a solution ([`super::uncertainty`]): looks for other local minima on the
/// solution's inliers, moves the solution to the most probable hypothesis (reprojection error and,
/// with one, the attitude prior), and returns the position covariance a fix claims with its terms.
/// `None` when the solve cannot be linearised (then the candidate is refused as uncertain).
pub fn assess(
    cam: &Camera,
    sol: &mut PnpSolution,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    map: &MapError,
    attitude: Option<&AttitudePrior>,
    tau: f64,
) -> Result<Option<(Matrix3<f64>, ErrorTerms)>, Error> {
    let idx = sol.inlier_idx.clone();
    if idx.len() <= 6 {
        return Ok(None);
    }
    let Some(lin0) = Linearisation::at(cam, &sol.params, pts3, pts2, &idx) else {
        return Ok(None);
    };
    let s2 = lin0.sigma2().max(1e-6);
    let pix: Vec<[f64; 2]> = idx.iter().map(|&i| pts2[i]).collect();
    let deff = design_effect(cam, &pix, &lin0.base);
    let (cost0, _) = robust_cost(cam, &sol.params, pts3, pts2, tau);
    let mut hyps = vec![Minimum {
        p: sol.params,
        cost: cost0,
        inliers: idx.clone(),
    }];
    hyps.extend(other_minima(cam, &sol.params, pts3, pts2, &idx, tau));
    let att = |p: &Vector6<f64>| {
        let r_wc = rot_from_rvec(&Vector3::new(p[0], p[1], p[2])).transpose();
        attitude.map_or(f64::NAN, |a| a.angle_deg(&r_wc))
    };
    let chi2: Vec<f64> = hyps
        .iter()
        .map(|h| {
            let a = attitude.map_or(0.0, |a| (att(&h.p) / a.sigma_deg.max(1e-3)).powi(2));
            (h.cost - cost0) / (s2 * deff) + a
        })
        .collect();
    let w = hypothesis_weights(&chi2);
    let best = (0..hyps.len())
        .max_by(|&a, &b| w[a].total_cmp(&w[b]))
        .unwrap_or(0);
    let idx = hyps[best].inliers.clone();
    let lin = if best == 0 {
        lin0
    } else {
        let p = hyps[best].p;
        let Some(l) = Linearisation::at(cam, &p, pts3, pts2, &idx) else {
            return Ok(None);
        };
        sol.params = p;
        sol.centre = centre_of(&p);
        sol.r_world_from_cam = rot_from_rvec(&Vector3::new(p[0], p[1], p[2])).transpose();
        sol.inliers = idx.len();
        sol.inlier_idx = idx.clone();
        l
    };
    let cb = centre_of(&hyps[best].p);
    let mut alt = Matrix3::zeros();
    let mut farthest: f64 = 0.0;
    for (h, &wk) in hyps.iter().zip(&w) {
        let d = centre_of(&h.p) - cb;
        alt += d * d.transpose() * wk;
        if wk >= 0.01 {
            farthest = farthest.max(d.norm());
        }
    }
    let s2b = lin.sigma2().max(1e-6);
    let pnp = lin.centre_cov(s2b);
    let map_c = map_cov(cam, &lin, &sol.params, pts3, pts2, &idx, map);
    let split = split_cov(cam, &sol.params, pts3, pts2, &idx, s2b * deff);
    let total = pnp * deff + map_c + alt + split;
    sol.cov = Some(pnp);
    let terms = ErrorTerms {
        pnp_h_m: sigma_h(&pnp),
        design_effect: deff,
        map_h_m: sigma_h(&map_c),
        split_h_m: sigma_h(&split),
        alternatives_h_m: sigma_h(&alt),
        alternative_m: farthest,
        attitude_deg: att(&sol.params),
    };
    Ok(Some((total, terms)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepted_candidates_that_disagree_widely_leave_the_fix_uncertain() {
        let cand = |x: f64, inliers: usize| CandidateResult {
            view: inliers,
            matches: 60,
            inliers,
            pose: Some(Pose {
                position: [x, 0.0, 70.0],
                heading_deg: 0.0,
                tilt_deg: 45.0,
                roll_deg: 0.0,
            }),
            correction_m: 1.0,
            inlier_ratio: 0.7,
            spread: 0.2,
            overlap: 0.5,
            height_above_ground_m: 70.0,
            position_cov: Some(Matrix3::identity()),
            terms: None,
            match_ms: 0.0,
            pnp_ms: 0.0,
            reject: None,
        };
        let cfg = LocalizerConfig::default();
        // The most inliers 11.5 m from two that agree: not ambiguous (33 < 0.8 x 43), but the
        // fix's spread is 11.5 / sqrt(2) m per axis.
        let split = [cand(11.5, 43), cand(0.0, 33), cand(0.4, 26)];
        assert!(fix_uncertain(&cfg, &split, 0));
        // Candidates that agree within a metre: certain (sigma_h 1.4 m with the identity cov).
        let agree = [cand(0.8, 43), cand(0.0, 33), cand(0.4, 26)];
        assert!(!fix_uncertain(&cfg, &agree, 0));
        let published = LocalizerConfig {
            acceptance: AcceptanceRule::Published,
            ..LocalizerConfig::default()
        };
        assert!(!fix_uncertain(&published, &split, 0));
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
