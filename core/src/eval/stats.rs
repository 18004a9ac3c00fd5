//! The evaluation's statistics: accuracy and recall per top-n, the calibration of the claimed
//! sigmas, and where retrieval loses the truth's view.

use serde::Serialize;

use crate::localize::StageTimes;

use crate::stats::percentile;

use super::row::{Row, RECALL_KS};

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
