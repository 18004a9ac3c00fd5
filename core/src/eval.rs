//! Localization of a whole query set and its honest evaluation: `poses.csv`, `summary.json` (recall
//! within 5 m, RMSE, percentiles, latency, per top-n) and plots (trajectory over the map, altitude
//! against distance travelled).

use std::path::Path;
use std::time::Instant;

use opencv::core::{Mat, Point, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use serde::Serialize;

use crate::features::LocalFeatures;
use crate::geodesy::Geodetic;
use crate::image::RgbImage;
use crate::localize::{CandidateResult, Fix, Localizer, QueryPreparer, StageTimes};
use crate::queryset::QuerySet;
use crate::Error;

/// One row of the output.
#[derive(Debug, Clone)]
pub struct Row {
    pub image: String,
    pub fix: Option<Fix>,
    pub status: String,
    pub latency_ms: f64,
    /// ENU truth position, when known.
    pub truth_enu: Option<[f64; 3]>,
    pub err_3d_m: Option<f64>,
    pub err_2d_m: Option<f64>,
    /// With a truth attitude: 1-based rank, in the whole-database retrieval list (the first
    /// [`DIAG_RANKS`] views), of the first view whose ground footprint the truth camera sees
    /// (at least [`DIAG_OVERLAP`] of its 3D points in the truth image); `Some(0)` = none in the list.
    pub truth_rank: Option<usize>,
}

/// Length of the retrieval list the evaluation inspects for the truth's footprint.
pub const DIAG_RANKS: usize = 50;
/// Share of a view's 3D points inside the truth camera's image for it to count as "seeing" it.
pub const DIAG_OVERLAP: f64 = 0.3;
/// The k of the retrieval recall@k curve in `summary.json`.
pub const RECALL_KS: [usize; 8] = [1, 3, 5, 10, 20, 30, 40, 50];

/// Aggregate metrics for one top-n.
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    pub top_n: usize,
    pub queries: usize,
    pub accepted: usize,
    pub with_truth: usize,
    pub recall_5m: f64,
    pub rmse_3d_m: Option<f64>,
    pub rmse_2d_m: Option<f64>,
    pub median_err_3d_m: Option<f64>,
    pub p90_err_3d_m: Option<f64>,
    pub mean_latency_ms: f64,
    pub mean_stage_ms: StageTimes,
    /// Accept/reject as a classifier, over the frames with truth: accepted within 5 m, accepted
    /// 5-10 m off, accepted more than 10 m off (false accepts: the number that crashes an
    /// autopilot), and not accepted.
    pub correct_accepts: usize,
    pub marginal_accepts: usize,
    pub false_accepts: usize,
    pub rejected: usize,
    /// Why frames were not accepted (status -> frames).
    pub reject_reasons: std::collections::BTreeMap<String, usize>,
    /// How honest the claimed sigmas of the accepted fixes were (`None` without truth).
    pub calibration: Option<Calibration>,
}

/// Calibration of the claimed uncertainty over the accepted fixes with truth. sigma_h is the radial
/// RMS of the horizontal covariance: for an honest, isotropic Gaussian error the horizontal error is
/// within k sigma_h with probability 1 - exp(-k^2) (63.2 %, 98.2 %, 99.99 %); the vertical error
/// within k sigma_v with 68.3 %, 95.4 %, 99.7 %.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    pub fixes: usize,
    /// Share within 1, 2 and 3 sigma.
    pub within_sigma_h: [f64; 3],
    pub within_sigma_v: [f64; 3],
    /// What an honest sigma gives.
    pub expected_h: [f64; 3],
    pub expected_v: [f64; 3],
    /// Largest error / sigma.
    pub max_ratio_h: f64,
    pub max_ratio_v: f64,
    pub median_ratio_h: f64,
    pub median_sigma_h_m: f64,
    pub median_sigma_v_m: f64,
    /// Reliability diagram: per claimed probability, the share of fixes whose error is within the
    /// radius (horizontal) or interval (vertical) of that probability.
    pub reliability: Vec<ReliabilityPoint>,
}

/// One point of the reliability diagram.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ReliabilityPoint {
    pub claimed: f64,
    pub observed_h: f64,
    pub observed_v: f64,
}

/// Claimed probabilities of the reliability diagram.
pub const RELIABILITY_LEVELS: [f64; 10] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95];

/// Inverse of the standard normal CDF's two-sided interval: k with P(|z| <= k) = p (bisection on erf).
fn normal_half_width(p: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 10.0f64);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if erf(mid / std::f64::consts::SQRT_2) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The error function.
fn erf(x: f64) -> f64 {
    libm::erf(x)
}

/// Per accepted fix with truth: (horizontal error, sigma_h, vertical error, sigma_v).
type Claimed = (f64, f64, f64, f64);

fn claimed_errors(rows: &[Row]) -> Vec<Claimed> {
    rows.iter()
        .filter(|r| r.status == "ok")
        .filter_map(|r| {
            let f = r.fix.as_ref()?;
            let (p, t) = (f.pose?, r.truth_enu?);
            let eh = ((p.position[0] - t[0]).powi(2) + (p.position[1] - t[1]).powi(2)).sqrt();
            let ev = (p.position[2] - t[2]).abs();
            Some((eh, f.sigma_h_m?, ev, f.sigma_v_m?))
        })
        .collect()
}

/// The calibration of the rows' accepted fixes (`None` when none has truth and a sigma).
pub fn calibration(rows: &[Row]) -> Option<Calibration> {
    let e = claimed_errors(rows);
    if e.is_empty() {
        return None;
    }
    let n = e.len() as f64;
    let share = |f: &dyn Fn(&Claimed) -> bool| e.iter().filter(|x| f(x)).count() as f64 / n;
    let ratio = |a: f64, s: f64| if s > 0.0 { a / s } else { f64::INFINITY };
    let within_sigma_h = [1.0, 2.0, 3.0].map(|k| share(&|x| x.0 <= k * x.1));
    let within_sigma_v = [1.0, 2.0, 3.0].map(|k| share(&|x| x.2 <= k * x.3));
    let rh: Vec<f64> = e.iter().map(|x| ratio(x.0, x.1)).collect();
    let rv: Vec<f64> = e.iter().map(|x| ratio(x.2, x.3)).collect();
    let sh: Vec<f64> = e.iter().map(|x| x.1).collect();
    let sv: Vec<f64> = e.iter().map(|x| x.3).collect();
    let reliability = RELIABILITY_LEVELS
        .iter()
        .map(|&p| {
            let kh = (-(1.0 - p).ln()).sqrt();
            let kv = normal_half_width(p);
            ReliabilityPoint {
                claimed: p,
                observed_h: share(&|x| x.0 <= kh * x.1),
                observed_v: share(&|x| x.2 <= kv * x.3),
            }
        })
        .collect();
    Some(Calibration {
        fixes: e.len(),
        within_sigma_h,
        within_sigma_v,
        expected_h: [1.0, 2.0, 3.0].map(|k: f64| 1.0 - (-k * k).exp()),
        expected_v: [1.0, 2.0, 3.0].map(|k: f64| erf(k / std::f64::consts::SQRT_2)),
        max_ratio_h: rh.iter().copied().fold(0.0, f64::max),
        max_ratio_v: rv.iter().copied().fold(0.0, f64::max),
        median_ratio_h: percentile(&rh, 0.5).unwrap_or(f64::NAN),
        median_sigma_h_m: percentile(&sh, 0.5).unwrap_or(f64::NAN),
        median_sigma_v_m: percentile(&sv, 0.5).unwrap_or(f64::NAN),
        reliability,
    })
}

/// Retrieval diagnostics: share of frames with a truth attitude whose footprint-seeing view is
/// within the first k of the retrieval list.
#[derive(Debug, Clone, Serialize)]
pub struct RetrievalRecall {
    pub frames: usize,
    pub recall_at: std::collections::BTreeMap<usize, f64>,
}

/// Retrieval recall@k over rows.
pub fn retrieval_recall(rows: &[Row]) -> RetrievalRecall {
    let ranks: Vec<usize> = rows.iter().filter_map(|r| r.truth_rank).collect();
    let n = ranks.len();
    RetrievalRecall {
        frames: n,
        recall_at: RECALL_KS
            .iter()
            .map(|&k| {
                let hit = ranks.iter().filter(|&&r| r >= 1 && r <= k).count();
                (k, hit as f64 / n.max(1) as f64)
            })
            .collect(),
    }
}

fn percentile(v: &[f64], p: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    Some(s[((s.len() - 1) as f64 * p).round() as usize])
}

/// Metrics of the rows of one top-n.
pub fn metrics(top_n: usize, rows: &[Row]) -> Metrics {
    let acc: Vec<&Row> = rows.iter().filter(|r| r.status == "ok").collect();
    let e3: Vec<f64> = acc.iter().filter_map(|r| r.err_3d_m).collect();
    let e2: Vec<f64> = acc.iter().filter_map(|r| r.err_2d_m).collect();
    let with_truth = rows.iter().filter(|r| r.truth_enu.is_some()).count();
    let rmse = |v: &[f64]| {
        (!v.is_empty()).then(|| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt())
    };
    let timed: Vec<&StageTimes> = rows
        .iter()
        .filter_map(|r| r.fix.as_ref().map(|f| &f.times))
        .collect();
    let n = timed.len().max(1) as f64;
    let mut st = StageTimes::default();
    for t in &timed {
        st.prepare_ms += t.prepare_ms / n;
        st.local_ms += t.local_ms / n;
        st.global_ms += t.global_ms / n;
        st.retrieve_ms += t.retrieve_ms / n;
        st.match_ms += t.match_ms / n;
        st.pnp_ms += t.pnp_ms / n;
    }
    let truthed: Vec<&Row> = rows.iter().filter(|r| r.truth_enu.is_some()).collect();
    let ok_err = |lo: f64, hi: f64| {
        truthed
            .iter()
            .filter(|r| r.status == "ok" && r.err_3d_m.is_some_and(|e| e > lo && e <= hi))
            .count()
    };
    let mut reject_reasons = std::collections::BTreeMap::new();
    for r in rows.iter().filter(|r| r.status != "ok") {
        *reject_reasons.entry(r.status.clone()).or_insert(0) += 1;
    }
    Metrics {
        correct_accepts: ok_err(-1.0, 5.0),
        marginal_accepts: ok_err(5.0, 10.0),
        false_accepts: ok_err(10.0, f64::INFINITY),
        rejected: truthed.iter().filter(|r| r.status != "ok").count(),
        reject_reasons,
        calibration: calibration(rows),
        top_n,
        queries: rows.len(),
        accepted: acc.len(),
        with_truth,
        recall_5m: e3.iter().filter(|&&e| e <= 5.0).count() as f64 / with_truth.max(1) as f64,
        rmse_3d_m: rmse(&e3),
        rmse_2d_m: rmse(&e2),
        median_err_3d_m: percentile(&e3, 0.5),
        p90_err_3d_m: percentile(&e3, 0.9),
        mean_latency_ms: timed.iter().map(|t| t.total_ms()).sum::<f64>() / n,
        mean_stage_ms: st,
    }
}

/// The summary written to `summary.json`: the first top-n at the top level, every top-n in `per_top_n`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    #[serde(flatten)]
    pub main: Metrics,
    pub per_top_n: Vec<Metrics>,
    /// Where frames are lost before matching: the rank of the truth's view in retrieval.
    pub retrieval: RetrievalRecall,
    pub database: String,
    pub query_set: String,
}

fn clean(s: &str) -> String {
    s.replace([',', '\n', '\r'], ";")
}

/// 3D and horizontal distance (m) of an estimated pose from the truth, when both exist.
pub fn position_errors(
    pose: Option<crate::camera::Pose>,
    truth_enu: Option<[f64; 3]>,
) -> (Option<f64>, Option<f64>) {
    match (pose, truth_enu) {
        (Some(p), Some(t)) => {
            let d = [
                p.position[0] - t[0],
                p.position[1] - t[1],
                p.position[2] - t[2],
            ];
            (
                Some((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()),
                Some((d[0] * d[0] + d[1] * d[1]).sqrt()),
            )
        }
        _ => (None, None),
    }
}

/// Picks the fix for the first `n` candidates of each retrieval pass.
fn fix_for(loc: &Localizer, passes: &[Vec<CandidateResult>], n: usize, base: StageTimes) -> Fix {
    let mut fix = None;
    let mut times = base;
    for p in passes {
        let used: Vec<CandidateResult> = p.iter().take(n).cloned().collect();
        times.match_ms += used.iter().map(|r| r.match_ms).sum::<f64>();
        times.pnp_ms += used.iter().map(|r| r.pnp_ms).sum::<f64>();
        let f = loc.choose(used, times);
        let ok = f.status.is_ok();
        fix = Some(f);
        if ok {
            break;
        }
    }
    fix.unwrap_or_else(|| loc.choose(Vec::new(), times))
}

/// Localizes every image of a query set; returns rows per top-n (same order as `top_ns`).
pub fn run_query_set(
    loc: &mut Localizer,
    qs: &QuerySet,
    top_ns: &[usize],
    tracking: bool,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Vec<Row>>, Error> {
    let prep = QueryPreparer::for_database(qs.camera, &loc.db.manifest, loc.cfg.resolution_match)?;
    let max_n = top_ns.iter().copied().max().unwrap_or(3).max(1);
    let mut out: Vec<Vec<Row>> = vec![Vec::new(); top_ns.len()];
    let mut prior: Option<[f64; 3]> = None;
    for (k, path) in qs.images.iter().enumerate() {
        progress(k, qs.images.len());
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let truth_enu = qs.truth.get(&name).map(|t| {
            loc.frame().to_enu(Geodetic {
                lat_deg: t.lat,
                lon_deg: t.lon,
                alt_m: t.alt_m,
            })
        });
        let fail = |status: String| Row {
            image: name.clone(),
            fix: None,
            status,
            latency_ms: 0.0,
            truth_enu,
            err_3d_m: None,
            err_2d_m: None,
            truth_rank: None,
        };
        let t0 = Instant::now();
        let img = match RgbImage::read(path) {
            Ok(i) => i,
            Err(e) => {
                out.iter_mut()
                    .for_each(|o| o.push(fail(format!("unreadable: {}", clean(&e.to_string())))));
                continue;
            }
        };
        let prepared = match prep.prepare(&img) {
            Ok(p) => p,
            Err(e) => {
                out.iter_mut()
                    .for_each(|o| o.push(fail(clean(&e.to_string()).replace("image: ", ""))));
                continue;
            }
        };
        let mut base = StageTimes {
            prepare_ms: t0.elapsed().as_secs_f64() * 1e3,
            ..Default::default()
        };
        let (f, g): (LocalFeatures, Vec<f32>) =
            loc.describe(&prepared, Some(prep.mask()), &mut base)?;
        // Diagnostics: where in the whole-database retrieval list is a view the truth camera sees?
        let truth_pose = qs.truth.get(&name).and_then(|t| {
            Some(crate::camera::Pose {
                position: truth_enu?,
                heading_deg: t.heading_deg?,
                tilt_deg: t.tilt_deg?,
                roll_deg: t.roll_deg?,
            })
        });
        let truth_rank = truth_pose.map(|tp| {
            crate::localize::retrieve_global(&loc.db, &loc.cfg, &g, DIAG_RANKS, None)
                .unwrap_or_default()
                .iter()
                .position(|&(v, _)| {
                    crate::localize::footprint_overlap(&loc.db, v, &tp) >= DIAG_OVERLAP
                })
                .map_or(0, |i| i + 1)
        });
        // Pass 1: near the prior (tracking); pass 2: the whole database.
        let mut passes = Vec::new();
        let near: Option<Vec<usize>> = prior.filter(|_| tracking).map(|p| {
            let r2 = loc.cfg.prior_radius_m.powi(2);
            (0..loc.db.len())
                .filter(|&i| {
                    let q = loc.db.pose(i).position;
                    (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= r2
                })
                .collect()
        });
        let mut retrieve_ms = 0.0;
        let subsets: Vec<Option<&[usize]>> = match near.as_deref() {
            Some(s) if !s.is_empty() => vec![Some(s), None],
            _ => vec![None],
        };
        for subset in subsets {
            let s = Instant::now();
            let cands = crate::localize::retrieve_candidates(
                &loc.db,
                &loc.cfg,
                &f.keypoints,
                &f.descriptors,
                &g,
                max_n,
                subset,
            )?;
            retrieve_ms += s.elapsed().as_secs_f64() * 1e3;
            let (res, _) = loc.match_candidates(&f, &cands, qs.attitude.get(&name))?;
            let ok = res.iter().any(|r| r.reject.is_none());
            passes.push(res);
            if ok {
                break;
            }
        }
        base.retrieve_ms = retrieve_ms;
        for (slot, &n) in top_ns.iter().enumerate() {
            let fix = fix_for(loc, &passes, n, base);
            if n == max_n && fix.status.is_ok() {
                prior = fix.pose.map(|p| p.position);
            }
            let (e3, e2) = position_errors(fix.pose.filter(|_| fix.status.is_ok()), truth_enu);
            out[slot].push(Row {
                image: name.clone(),
                status: fix.status.to_string(),
                latency_ms: fix.times.total_ms(),
                fix: Some(fix),
                truth_enu,
                err_3d_m: e3,
                err_2d_m: e2,
                truth_rank,
            });
        }
    }
    progress(qs.images.len(), qs.images.len());
    Ok(out)
}

/// Writes `poses.csv` (and `details.csv` with errors and uncertainties).
pub fn write_poses(path: &Path, rows: &[Row]) -> Result<(), Error> {
    let mut s = String::from(
        "image,status,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg,inliers,candidate,latency_ms,sigma_h_m,sigma_v_m\n",
    );
    let mut d = String::from("image,status,err_3d_m,err_2d_m,sigma_h_m,sigma_v_m,qw,qx,qy,qz,candidate_x,candidate_y,candidate_z,x,y,z\n");
    let o = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_default();
    for r in rows {
        match (&r.fix, r.status.as_str()) {
            (Some(f), "ok") => {
                let (p, g) = (
                    f.pose.unwrap_or(crate::camera::Pose {
                        position: [0.0; 3],
                        heading_deg: 0.0,
                        tilt_deg: 0.0,
                        roll_deg: 0.0,
                    }),
                    f.geodetic,
                );
                let g = g.unwrap_or(Geodetic {
                    lat_deg: f64::NAN,
                    lon_deg: f64::NAN,
                    alt_m: f64::NAN,
                });
                s.push_str(&format!(
                    "{},ok,{:.9},{:.9},{:.3},{:.3},{:.3},{:.3},{},{},{:.1},{},{}\n",
                    r.image,
                    g.lat_deg,
                    g.lon_deg,
                    g.alt_m,
                    p.heading_deg,
                    p.tilt_deg,
                    p.roll_deg,
                    f.inliers,
                    f.candidate.map(|c| c.to_string()).unwrap_or_default(),
                    r.latency_ms,
                    o(f.sigma_h_m),
                    o(f.sigma_v_m)
                ));
                let q = p.quaternion_wxyz();
                let c = f
                    .candidate_pose
                    .map(|c| c.position)
                    .unwrap_or([f64::NAN; 3]);
                d.push_str(&format!(
                    "{},ok,{},{},{},{},{:.6},{:.6},{:.6},{:.6},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}\n",
                    r.image,
                    o(r.err_3d_m),
                    o(r.err_2d_m),
                    o(f.sigma_h_m),
                    o(f.sigma_v_m),
                    q[0],
                    q[1],
                    q[2],
                    q[3],
                    c[0],
                    c[1],
                    c[2],
                    p.position[0],
                    p.position[1],
                    p.position[2]
                ));
            }
            _ => {
                let inl = r
                    .fix
                    .as_ref()
                    .map(|f| f.inliers.to_string())
                    .unwrap_or_default();
                s.push_str(&format!(
                    "{},{},,,,,,,{},,{:.1},,\n",
                    r.image, r.status, inl, r.latency_ms
                ));
                d.push_str(&format!("{},{},,,,,,,,,,,,,,\n", r.image, r.status));
            }
        }
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))?;
    let dp = path.with_file_name("details.csv");
    std::fs::write(&dp, d).map_err(|e| Error::io(&dp, e))?;
    write_candidates(&path.with_file_name("candidates.csv"), rows)
}

/// Writes `candidates.csv`: per frame and candidate tried, the matches, inliers, the evidence of
/// the acceptance rule (with the 1-sigma horizontal uncertainty of its pose), the candidate's
/// distance from the truth, and why it was rejected.
fn write_candidates(path: &Path, rows: &[Row]) -> Result<(), Error> {
    let mut s = String::from(
        "image,truth_rank,order,view,matches,inliers,inlier_ratio,spread,overlap,height_agl_m,sigma_h_m,correction_m,err_3d_m,reject,pnp_sigma_h_m,design_effect,map_sigma_h_m,split_sigma_h_m,alternatives_sigma_h_m,alternative_m,attitude_deg\n",
    );
    let o = |v: f64| {
        if v.is_finite() {
            format!("{v:.3}")
        } else {
            String::new()
        }
    };
    for r in rows {
        let Some(f) = &r.fix else { continue };
        let rank = r.truth_rank.map(|k| k.to_string()).unwrap_or_default();
        for (k, c) in f.candidates.iter().enumerate() {
            let (e3, _) = position_errors(c.pose, r.truth_enu);
            let t = c.terms;
            let term =
                |g: fn(&crate::localize::ErrorTerms) -> f64| o(t.as_ref().map_or(f64::NAN, g));
            s.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
                r.image,
                rank,
                k,
                c.view,
                c.matches,
                c.inliers,
                o(c.inlier_ratio),
                o(c.spread),
                o(c.overlap),
                o(c.height_above_ground_m),
                o(c.position_cov
                    .map_or(f64::NAN, |c| crate::localize::uncertainty::sigma_h(&c))),
                o(c.correction_m),
                e3.map(o).unwrap_or_default(),
                c.reject.map_or("accepted", |r| r.as_str()),
                term(|t| t.pnp_h_m),
                term(|t| t.design_effect),
                term(|t| t.map_h_m),
                term(|t| t.split_h_m),
                term(|t| t.alternatives_h_m),
                term(|t| t.alternative_m),
                term(|t| t.attitude_deg),
            ));
        }
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}

/// Writes `poses.csv`, `details.csv`, `summary.json` and the plots into `out`.
pub fn write_outputs(
    db: &crate::db::Database,
    qs: &QuerySet,
    out: &Path,
    top_ns: &[usize],
    rows: &[Vec<Row>],
) -> Result<Summary, Error> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    write_poses(&out.join("poses.csv"), &rows[0])?;
    for (n, r) in top_ns.iter().zip(rows).skip(1) {
        write_poses(&out.join(format!("poses_top{n}.csv")), r)?;
    }
    let per: Vec<Metrics> = top_ns
        .iter()
        .zip(rows)
        .map(|(&n, r)| metrics(n, r))
        .collect();
    let summary = Summary {
        main: per[0].clone(),
        per_top_n: per,
        retrieval: retrieval_recall(&rows[0]),
        database: db.dir.display().to_string(),
        query_set: qs.dir.display().to_string(),
    };
    if !qs.truth.is_empty() {
        let p = out.join("summary.json");
        let text =
            serde_json::to_string_pretty(&summary).map_err(|e| Error::Config(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| Error::io(&p, e))?;
    }
    plot_trajectory(db, &rows[0], &out.join("trajectory.png"))?;
    if rows[0].iter().any(|r| r.truth_enu.is_some()) {
        plot_altitude(&rows[0], &out.join("altitude.png"))?;
    }
    if summary.retrieval.frames > 0 {
        plot_recall(&summary.retrieval, &out.join("retrieval_recall.png"))?;
    }
    if let Some(c) = &summary.main.calibration {
        plot_reliability(c, &out.join("reliability.png"))?;
    }
    Ok(summary)
}

fn to_mat(img: &RgbImage) -> Result<Mat, Error> {
    let m = img.to_mat_rgb()?;
    let mut bgr = Mat::default();
    imgproc::cvt_color(&m, &mut bgr, imgproc::COLOR_RGB2BGR, 0)?;
    Ok(bgr)
}

fn text(m: &mut Mat, s: &str, at: Point, colour: Scalar) -> Result<(), Error> {
    imgproc::put_text(
        m,
        s,
        at,
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.5,
        Scalar::all(0.0),
        3,
        imgproc::LINE_AA,
        false,
    )?;
    imgproc::put_text(
        m,
        s,
        at,
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.5,
        colour,
        1,
        imgproc::LINE_AA,
        false,
    )?;
    Ok(())
}

/// Top view: truth (green line), initial candidates (blue), refined poses (red), corrections (yellow).
fn plot_trajectory(db: &crate::db::Database, rows: &[Row], path: &Path) -> Result<(), Error> {
    let (mut m, info) = match db.overview() {
        Some((img, info)) => (to_mat(&img)?, info),
        None => {
            let ps: Vec<[f64; 3]> = (0..db.len()).map(|i| db.pose(i).position).collect();
            let (x0, y0, x1, y1) = ps
                .iter()
                .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
                    (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
                });
            let blank = RgbImage {
                width: 800,
                height: 800,
                data: vec![40; 800 * 800 * 3],
            };
            (
                to_mat(&blank)?,
                crate::db::OverviewInfo {
                    min_x: x0 - 50.0,
                    min_y: y0 - 50.0,
                    max_x: x1 + 50.0,
                    max_y: y1 + 50.0,
                },
            )
        }
    };
    let (w, h) = (m.cols() as f64, m.rows() as f64);
    let px = |p: [f64; 3]| {
        Point::new(
            ((p[0] - info.min_x) / (info.max_x - info.min_x) * w) as i32,
            ((info.max_y - p[1]) / (info.max_y - info.min_y) * h) as i32,
        )
    };
    let truth: Vector<Point> = rows.iter().filter_map(|r| r.truth_enu.map(px)).collect();
    if truth.len() > 1 {
        let mut pts = Vector::<Vector<Point>>::new();
        pts.push(truth);
        imgproc::polylines(
            &mut m,
            &pts,
            false,
            Scalar::new(0.0, 220.0, 0.0, 0.0),
            2,
            imgproc::LINE_AA,
            0,
        )?;
    }
    for r in rows {
        let Some(f) = r.fix.as_ref().filter(|_| r.status == "ok") else {
            continue;
        };
        if let (Some(c), Some(p)) = (f.candidate_pose, f.pose) {
            imgproc::line(
                &mut m,
                px(c.position),
                px(p.position),
                Scalar::new(0.0, 220.0, 255.0, 0.0),
                1,
                imgproc::LINE_AA,
                0,
            )?;
            imgproc::circle(
                &mut m,
                px(c.position),
                3,
                Scalar::new(255.0, 80.0, 0.0, 0.0),
                -1,
                imgproc::LINE_AA,
                0,
            )?;
            imgproc::circle(
                &mut m,
                px(p.position),
                3,
                Scalar::new(0.0, 0.0, 255.0, 0.0),
                -1,
                imgproc::LINE_AA,
                0,
            )?;
        }
    }
    let acc = rows.iter().filter(|r| r.status == "ok").count();
    text(
        &mut m,
        &format!(
            "truth (green), candidate (blue), refined (red), correction (yellow): {acc}/{} fixes",
            rows.len()
        ),
        Point::new(10, 20),
        Scalar::all(255.0),
    )?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}

/// Retrieval recall@k: share of frames whose truth-seeing view is within the first k retrieved.
fn plot_recall(r: &RetrievalRecall, path: &Path) -> Result<(), Error> {
    let (w, h, margin) = (720usize, 380usize, 60i32);
    let blank = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let mut m = to_mat(&blank)?;
    let (w, h) = (w as i32, h as i32);
    let kmax = RECALL_KS.iter().copied().max().unwrap_or(50) as f64;
    let p = |k: f64, y: f64| {
        Point::new(
            margin + ((k / kmax) * (w - 2 * margin) as f64) as i32,
            h - margin - (y * (h - 2 * margin) as f64) as i32,
        )
    };
    let black = Scalar::all(0.0);
    let put = |m: &mut Mat, s: &str, at: Point| {
        imgproc::put_text(
            m,
            s,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.42,
            black,
            1,
            imgproc::LINE_AA,
            false,
        )
    };
    for (a, b) in [((0.0, 0.0), (kmax, 0.0)), ((0.0, 0.0), (0.0, 1.0))] {
        imgproc::line(
            &mut m,
            p(a.0, a.1),
            p(b.0, b.1),
            black,
            1,
            imgproc::LINE_8,
            0,
        )?;
    }
    let pts: Vector<Point> = r.recall_at.iter().map(|(&k, &v)| p(k as f64, v)).collect();
    let mut poly = Vector::<Vector<Point>>::new();
    poly.push(pts);
    imgproc::polylines(
        &mut m,
        &poly,
        false,
        Scalar::new(200.0, 80.0, 0.0, 0.0),
        2,
        imgproc::LINE_AA,
        0,
    )?;
    for (n, (&k, &v)) in r.recall_at.iter().enumerate() {
        let at = p(k as f64, v);
        imgproc::circle(&mut m, at, 3, black, -1, imgproc::LINE_AA, 0)?;
        // Labels alternate above and below the curve so that close points stay readable.
        let dy = if n % 2 == 0 { -10 } else { 18 };
        put(
            &mut m,
            &format!("{:.0}%", v * 100.0),
            at + Point::new(-12, dy),
        )?;
        put(
            &mut m,
            &k.to_string(),
            p(k as f64, 0.0) + Point::new(-6, 18),
        )?;
    }
    put(&mut m, "100%", p(0.0, 1.0) + Point::new(-45, 4))?;
    put(&mut m, "0%", p(0.0, 0.0) + Point::new(-30, 4))?;
    put(
        &mut m,
        "k (retrieved views)",
        p(kmax, 0.0) + Point::new(-120, 36),
    )?;
    put(
        &mut m,
        &format!(
            "retrieval recall@k: share of {} frames with a view the truth camera sees in the top k",
            r.frames
        ),
        Point::new(10, 22),
    )?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}

/// Reliability diagram: claimed probability (x) against the share of fixes whose error is inside
/// the claimed region (y), horizontal (blue) and vertical (orange); an honest sigma lies on the
/// diagonal, an optimistic one below it.
fn plot_reliability(c: &Calibration, path: &Path) -> Result<(), Error> {
    let (w, h, margin) = (520usize, 520usize, 60i32);
    let blank = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let mut m = to_mat(&blank)?;
    let (w, h) = (w as i32, h as i32);
    let p = |x: f64, y: f64| {
        Point::new(
            margin + (x * (w - 2 * margin) as f64) as i32,
            h - margin - (y * (h - 2 * margin) as f64) as i32,
        )
    };
    let black = Scalar::all(0.0);
    let grey = Scalar::all(170.0);
    for (a, b) in [((0.0, 0.0), (1.0, 0.0)), ((0.0, 0.0), (0.0, 1.0))] {
        imgproc::line(
            &mut m,
            p(a.0, a.1),
            p(b.0, b.1),
            black,
            1,
            imgproc::LINE_8,
            0,
        )?;
    }
    imgproc::line(
        &mut m,
        p(0.0, 0.0),
        p(1.0, 1.0),
        grey,
        1,
        imgproc::LINE_AA,
        0,
    )?;
    let curves = [
        (Scalar::new(200.0, 80.0, 0.0, 0.0), true),
        (Scalar::new(0.0, 140.0, 255.0, 0.0), false),
    ];
    for (colour, horizontal) in curves {
        let pts: Vector<Point> = std::iter::once(p(0.0, 0.0))
            .chain(c.reliability.iter().map(|r| {
                p(
                    r.claimed,
                    if horizontal {
                        r.observed_h
                    } else {
                        r.observed_v
                    },
                )
            }))
            .collect();
        let mut poly = Vector::<Vector<Point>>::new();
        poly.push(pts.clone());
        imgproc::polylines(&mut m, &poly, false, colour, 2, imgproc::LINE_AA, 0)?;
        for q in pts.iter().skip(1) {
            imgproc::circle(&mut m, q, 3, colour, -1, imgproc::LINE_AA, 0)?;
        }
    }
    let put = |m: &mut Mat, s: &str, at: Point, colour: Scalar| {
        imgproc::put_text(
            m,
            s,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.42,
            colour,
            1,
            imgproc::LINE_AA,
            false,
        )
    };
    put(
        &mut m,
        &format!(
            "claimed vs observed coverage of {} fixes (diagonal = honest)",
            c.fixes
        ),
        Point::new(10, 22),
        black,
    )?;
    for (k, (name, within, max)) in [
        ("horizontal (blue)", c.within_sigma_h, c.max_ratio_h),
        ("vertical (orange)", c.within_sigma_v, c.max_ratio_v),
    ]
    .into_iter()
    .enumerate()
    {
        put(
            &mut m,
            &format!(
                "{name}: within 1/2/3 sigma {:.0}/{:.0}/{:.0}%, max {max:.1} sigma",
                within[0] * 100.0,
                within[1] * 100.0,
                within[2] * 100.0
            ),
            Point::new(10, 40 + 16 * k as i32),
            curves[k].0,
        )?;
    }
    put(
        &mut m,
        "claimed probability",
        p(1.0, 0.0) + Point::new(-150, 36),
        black,
    )?;
    put(&mut m, "observed", p(0.0, 1.0) + Point::new(-55, -8), black)?;
    put(&mut m, "0", p(0.0, 0.0) + Point::new(-15, 15), black)?;
    put(&mut m, "1", p(1.0, 0.0) + Point::new(-4, 18), black)?;
    put(&mut m, "1", p(0.0, 1.0) + Point::new(-15, 4), black)?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}

/// Altitude against ground distance travelled: truth (green line) and estimates (red dots).
fn plot_altitude(rows: &[Row], path: &Path) -> Result<(), Error> {
    let (w, h, margin) = (900, 400, 50);
    let blank = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let mut m = to_mat(&blank)?;
    let mut dist = Vec::new();
    let mut d = 0.0;
    let mut last: Option<[f64; 3]> = None;
    for r in rows {
        if let (Some(t), Some(l)) = (r.truth_enu, last) {
            d += ((t[0] - l[0]).powi(2) + (t[1] - l[1]).powi(2)).sqrt();
        }
        if r.truth_enu.is_some() {
            last = r.truth_enu;
        }
        dist.push(d);
    }
    let alts: Vec<f64> = rows
        .iter()
        .flat_map(|r| {
            let est = r
                .fix
                .as_ref()
                .filter(|_| r.status == "ok")
                .and_then(|f| f.pose)
                .map(|p| p.position[2]);
            r.truth_enu.map(|t| t[2]).into_iter().chain(est)
        })
        .collect();
    if alts.is_empty() {
        return Ok(());
    }
    let (lo, hi) = alts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = (lo - 5.0, hi + 5.0);
    let dmax = d.max(1.0);
    let p = |x: f64, y: f64| {
        Point::new(
            margin + ((x / dmax) * (w as f64 - 2.0 * margin as f64)) as i32,
            h as i32 - margin - (((y - lo) / (hi - lo)) * (h as f64 - 2.0 * margin as f64)) as i32,
        )
    };
    let black = Scalar::all(0.0);
    imgproc::line(
        &mut m,
        p(0.0, lo),
        p(dmax, lo),
        black,
        1,
        imgproc::LINE_8,
        0,
    )?;
    imgproc::line(&mut m, p(0.0, lo), p(0.0, hi), black, 1, imgproc::LINE_8, 0)?;
    let truth: Vector<Point> = rows
        .iter()
        .zip(&dist)
        .filter_map(|(r, &x)| r.truth_enu.map(|t| p(x, t[2])))
        .collect();
    if truth.len() > 1 {
        let mut pts = Vector::<Vector<Point>>::new();
        pts.push(truth);
        imgproc::polylines(
            &mut m,
            &pts,
            false,
            Scalar::new(0.0, 160.0, 0.0, 0.0),
            2,
            imgproc::LINE_AA,
            0,
        )?;
    }
    for (r, &x) in rows.iter().zip(&dist) {
        if let Some(pz) = r
            .fix
            .as_ref()
            .filter(|_| r.status == "ok")
            .and_then(|f| f.pose)
            .map(|q| q.position[2])
        {
            imgproc::circle(
                &mut m,
                p(x, pz),
                3,
                Scalar::new(0.0, 0.0, 230.0, 0.0),
                -1,
                imgproc::LINE_AA,
                0,
            )?;
        }
    }
    let put = |m: &mut Mat, s: &str, at: Point| {
        imgproc::put_text(
            m,
            s,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.45,
            black,
            1,
            imgproc::LINE_AA,
            false,
        )
    };
    put(
        &mut m,
        "altitude (m, local Up) vs ground distance travelled (m): truth green, estimate red",
        Point::new(margin, 25),
    )?;
    put(
        &mut m,
        &format!("{lo:.0}"),
        Point::new(5, h as i32 - margin),
    )?;
    put(&mut m, &format!("{hi:.0}"), Point::new(5, margin))?;
    put(
        &mut m,
        &format!("{dmax:.0} m"),
        Point::new(w as i32 - margin - 30, h as i32 - margin + 20),
    )?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}
