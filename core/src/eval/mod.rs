//! Localization of a whole query set and its honest evaluation: the run loop (this file), the
//! statistics (`stats.rs`: recall within 5 m, RMSE, percentiles, latency, calibration, per top-n),
//! the files (`outputs.rs`: `poses.csv`, `details.csv`, `candidates.csv`, `summary.json`) and the
//! plots (`plots.rs`: trajectory over the map, altitude against distance, recall, reliability).

mod outputs;
mod plots;
mod row;
mod stats;

pub use outputs::*;
pub use row::*;
pub use stats::*;

use std::time::Instant;

use crate::features::LocalFeatures;
use crate::geodesy::Geodetic;
use crate::image::RgbImage;
use crate::localize::{CandidateResult, Fix, Localizer, QueryPreparer, StageTimes};
use crate::queryset::QuerySet;
use crate::Error;

use outputs::clean;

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
