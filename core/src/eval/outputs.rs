//! The evaluation's files: `poses.csv`, `details.csv`, `candidates.csv`, `summary.json`, and the
//! plots (`plots.rs`) written beside them.

use std::path::Path;

use serde::Serialize;

use crate::geodesy::Geodetic;
use crate::queryset::QuerySet;
use crate::Error;

use super::plots::{plot_altitude, plot_recall, plot_reliability, plot_trajectory};
use super::row::{position_errors, Row};
use super::stats::{metrics, retrieval_recall, Metrics, RetrievalRecall};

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
pub(super) fn clean(s: &str) -> String {
    s.replace([',', '\n', '\r'], ";")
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
