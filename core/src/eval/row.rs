//! One evaluated frame: its fix, status, latency and errors against the truth, and the constants
//! of the retrieval diagnosis.

use crate::localize::Fix;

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
