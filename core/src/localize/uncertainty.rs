//! The error model of a fix (part of stage "pnp"): the covariance a fix claims is the PnP term
//! (reprojection scatter, inflated by the residuals' measured spatial correlation), plus the errors
//! every inlier shares (the map's co-registration and ground resolution, the surface model's height
//! error and slope), plus the other poses the same matches explain nearly as well (the tilt/position
//! trade-off of a near-planar scene), plus, when the camera's attitude is known, its agreement.
//!
//! Every number comes from the geometry of the solve, the database's manifest (the rasters'
//! resolutions, what the integrator declared) or the residuals of the frame itself; nothing is fitted
//! to a data set. ARCHITECTURE.md ("The error model of a fix") lists the terms.

use nalgebra::{DMatrix, Matrix3, Matrix3x6, Matrix6, Rotation3, Unit, Vector3, Vector6};

use crate::camera::Camera;
use crate::db::MapError;

/// A prior on the camera's attitude: the gravity direction (tilt and roll) from the vehicle's IMU
/// and the camera mount, with its 1-sigma angle. Heading is not used (magnetometers are often wrong
/// near metal and the image fixes heading well).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudePrior {
    pub tilt_deg: f64,
    pub roll_deg: f64,
    pub sigma_deg: f64,
}

impl AttitudePrior {
    /// Gravity (world down) in the camera frame of this tilt and roll (heading does not matter).
    pub fn gravity_in_camera(&self) -> Vector3<f64> {
        let p = crate::camera::Pose {
            position: [0.0; 3],
            heading_deg: 0.0,
            tilt_deg: self.tilt_deg,
            roll_deg: self.roll_deg,
        };
        p.r_world_from_cam().transpose() * Vector3::new(0.0, 0.0, -1.0)
    }

    /// Angle (deg) between this prior's gravity and that of a camera orientation.
    pub fn angle_deg(&self, r_world_from_cam: &Matrix3<f64>) -> f64 {
        let g = r_world_from_cam.transpose() * Vector3::new(0.0, 0.0, -1.0);
        g.dot(&self.gravity_in_camera())
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }
}

/// The terms of a fix's uncertainty, kept for diagnostics (`candidates.csv`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorTerms {
    /// Horizontal 1-sigma of the PnP term alone, before the correlation inflation (m).
    pub pnp_h_m: f64,
    /// Design effect of the residuals' spatial correlation (>= 1): the PnP covariance is scaled by it.
    pub design_effect: f64,
    /// Horizontal 1-sigma of the map's shared errors (shift, height, slope) at this geometry (m).
    pub map_h_m: f64,
    /// Horizontal 1-sigma of the image halves' disagreement beyond their noise (m).
    pub split_h_m: f64,
    /// Horizontal 1-sigma of the spread between the solution and the other local minima (m).
    pub alternatives_h_m: f64,
    /// Farthest other local minimum with a weight of at least 1 % (m; 0 when none).
    pub alternative_m: f64,
    /// Angle between the solved gravity and the attitude prior (deg; NaN without a prior).
    pub attitude_deg: f64,
}

/// Rotation of a rotation vector.
pub(crate) fn rot_from_rvec(r: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::from_scaled_axis(*r).matrix()
}

/// Reprojection residuals (u, v interleaved) of `idx` under pose `p` = (rvec, tvec).
pub(crate) fn residuals(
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

/// Camera centre of a pose vector.
pub(crate) fn centre_of(p: &Vector6<f64>) -> Vector3<f64> {
    let r = rot_from_rvec(&Vector3::new(p[0], p[1], p[2]));
    -(r.transpose() * Vector3::new(p[3], p[4], p[5]))
}

fn step(k: usize) -> f64 {
    if k < 3 {
        1e-6
    } else {
        1e-4
    }
}

/// The linearised solve at a pose: the residual Jacobian's normal matrix, its inverse, and the
/// Jacobian of the camera centre with respect to the pose vector.
pub(crate) struct Linearisation {
    jt: DMatrix<f64>,
    jtj_inv: Matrix6<f64>,
    jc: Matrix3x6<f64>,
    pub(crate) base: Vec<f64>,
}

impl Linearisation {
    pub(crate) fn at(
        cam: &Camera,
        p: &Vector6<f64>,
        pts3: &[Vector3<f64>],
        pts2: &[[f64; 2]],
        idx: &[usize],
    ) -> Option<Self> {
        let base = residuals(cam, p, pts3, pts2, idx);
        if base.iter().any(|r| !r.is_finite()) {
            return None;
        }
        let mut jt = DMatrix::<f64>::zeros(6, base.len());
        let mut jc = Matrix3x6::<f64>::zeros();
        let c0 = centre_of(p);
        for k in 0..6 {
            let mut q = *p;
            q[k] += step(k);
            let r1 = residuals(cam, &q, pts3, pts2, idx);
            for (j, (a, b)) in r1.iter().zip(&base).enumerate() {
                jt[(k, j)] = (a - b) / step(k);
            }
            let ck = centre_of(&q);
            for a in 0..3 {
                jc[(a, k)] = (ck[a] - c0[a]) / step(k);
            }
        }
        let jtj: Matrix6<f64> = Matrix6::from_iterator((&jt * jt.transpose()).iter().copied());
        let jtj_inv = jtj.try_inverse()?;
        Some(Self {
            jt,
            jtj_inv,
            jc,
            base,
        })
    }

    /// Residual variance per component (px^2).
    pub(crate) fn sigma2(&self) -> f64 {
        let n = self.base.len() as f64;
        self.base.iter().map(|r| r * r).sum::<f64>() / (n - 6.0).max(1.0)
    }

    /// Covariance of the camera centre for independent pixel noise of variance `s2`.
    pub(crate) fn centre_cov(&self, s2: f64) -> Matrix3<f64> {
        self.jc * (self.jtj_inv * s2) * self.jc.transpose()
    }

    /// How the camera centre moves when the residuals change by `dr` (one Gauss-Newton step).
    fn centre_shift(&self, dr: &[f64]) -> Vector3<f64> {
        let d = nalgebra::DVector::from_column_slice(dr);
        let g = &self.jt * d;
        let dp = -(self.jtj_inv * Vector6::from_iterator(g.iter().copied()));
        self.jc * dp
    }
}

/// Image cells per side over which the residuals' spatial correlation is measured.
const CELLS: usize = 4;

/// The design effect of spatially correlated residuals (Kish: 1 + (m - 1) rho, rho the intra-cell
/// correlation from a one-way analysis of variance over a 4 x 4 grid of image cells, m the mean
/// inliers per cell). Matches of a real photo against a render share errors over image regions (a
/// surface model that misses a roof, a seam in the ortho, an unmodelled lens); independent noise gives
/// 1, errors shared by whole regions give up to m. Both residual components are pooled.
pub fn design_effect(cam: &Camera, pix: &[[f64; 2]], res: &[f64]) -> f64 {
    let n = pix.len();
    if n < 2 * CELLS || res.len() != 2 * n {
        return 1.0;
    }
    let cell = |p: &[f64; 2]| {
        let cx = ((p[0] / cam.width as f64) * CELLS as f64).clamp(0.0, CELLS as f64 - 1.0) as usize;
        let cy =
            ((p[1] / cam.height as f64) * CELLS as f64).clamp(0.0, CELLS as f64 - 1.0) as usize;
        cy * CELLS + cx
    };
    let mut cnt = [0usize; CELLS * CELLS];
    let mut sum = [[0.0f64; 2]; CELLS * CELLS];
    for (i, p) in pix.iter().enumerate() {
        let c = cell(p);
        cnt[c] += 1;
        sum[c][0] += res[2 * i];
        sum[c][1] += res[2 * i + 1];
    }
    let k = cnt.iter().filter(|&&c| c > 0).count();
    if k < 2 {
        return 1.0;
    }
    let mut ssb = 0.0;
    let mut ssw = 0.0;
    for a in 0..2 {
        let grand = res.iter().skip(a).step_by(2).sum::<f64>() / n as f64;
        for c in 0..CELLS * CELLS {
            if cnt[c] > 0 {
                let m = sum[c][a] / cnt[c] as f64;
                ssb += cnt[c] as f64 * (m - grand).powi(2);
            }
        }
        for (i, p) in pix.iter().enumerate() {
            let c = cell(p);
            ssw += (res[2 * i + a] - sum[c][a] / cnt[c] as f64).powi(2);
        }
    }
    let msb = ssb / (2.0 * (k as f64 - 1.0));
    let msw = ssw / (2.0 * (n as f64 - k as f64)).max(1.0);
    let sq: f64 = cnt.iter().map(|&c| (c * c) as f64).sum();
    let m0 = (n as f64 - sq / n as f64) / (k as f64 - 1.0);
    let rho = ((msb - msw) / (msb + (m0 - 1.0) * msw)).clamp(0.0, 1.0);
    if !rho.is_finite() {
        return 1.0;
    }
    1.0 + (n as f64 / k as f64 - 1.0) * rho
}

/// Covariance of the camera centre from the map's errors that every inlier shares: the whole map
/// shifted horizontally (co-registration) and vertically (the surface model's height error), and
/// tilted (the surface model's slope over the footprint). The slope's sigma is that of a plane
/// fitted to height errors independent per surface-model cell: sigma_z sqrt(2) / (R sqrt(N)), R the
/// inliers' RMS ground radius and N = 2 pi R^2 / cell^2 the cells under them (at least one): a coarse
/// model under a small footprint tilts the solve, a fine one hardly. Each mode's 1-sigma perturbation
/// of the 3D points is carried through the linearised solve; the modes are independent.
pub(crate) fn map_cov(
    cam: &Camera,
    lin: &Linearisation,
    p: &Vector6<f64>,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    idx: &[usize],
    m: &MapError,
) -> Matrix3<f64> {
    let n = idx.len().max(1) as f64;
    let g: Vector3<f64> = idx.iter().map(|&i| pts3[i]).sum::<Vector3<f64>>() / n;
    let radius = (idx
        .iter()
        .map(|&i| (pts3[i].x - g.x).powi(2) + (pts3[i].y - g.y).powi(2))
        .sum::<f64>()
        / n)
        .sqrt()
        .max(1.0);
    let h = m.horizontal_m();
    let z = m.dsm_vertical_m;
    let cells = (2.0 * std::f64::consts::PI * radius * radius
        / m.dsm_resolution_m.max(1e-3).powi(2))
    .max(1.0);
    let slope = z * std::f64::consts::SQRT_2 / cells.sqrt();
    type Mode = Box<dyn Fn(&Vector3<f64>) -> Vector3<f64>>;
    let modes: [Mode; 5] = [
        Box::new(move |_| Vector3::new(h, 0.0, 0.0)),
        Box::new(move |_| Vector3::new(0.0, h, 0.0)),
        Box::new(move |_| Vector3::new(0.0, 0.0, z)),
        Box::new(move |q| Vector3::new(0.0, 0.0, slope * (q.x - g.x) / radius)),
        Box::new(move |q| Vector3::new(0.0, 0.0, slope * (q.y - g.y) / radius)),
    ];
    let mut cov = Matrix3::zeros();
    let mut moved = pts3.to_vec();
    // The sensitivity is taken at 1 % of each mode (linear), then scaled to the mode's sigma.
    const SCALE: f64 = 0.01;
    for mode in &modes {
        for &i in idx {
            moved[i] = pts3[i] + mode(&pts3[i]) * SCALE;
        }
        let r1 = residuals(cam, p, &moved, pts2, idx);
        let dr: Vec<f64> = r1.iter().zip(&lin.base).map(|(a, b)| a - b).collect();
        if dr.iter().all(|v| v.is_finite()) {
            let dc = lin.centre_shift(&dr) / SCALE;
            cov += dc * dc.transpose();
        }
    }
    cov
}

/// Levenberg-Marquardt refinement of a pose vector (rvec, tvec) on the correspondences `idx`: the
/// sum of squared reprojection errors under the database camera (pinhole, no distortion), over a
/// rotation perturbation on the left (R <- exp([w]x) R) and the translation, with the analytic
/// Jacobian and Marquardt's damping of the normal matrix's diagonal; at most 30 iterations, ending
/// when a step moves the pose by less than 1e-10 or the cost stops falling (the criteria of the
/// OpenCV `solvePnPRefineLM` it replaced, whose matrix traffic cost ~20x the arithmetic). A step
/// that puts a point behind the camera is refused. `None` for fewer than 3 points or a pose that
/// is not finite.
pub(crate) fn refine_lm(
    cam: &Camera,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    idx: &[usize],
    p: &Vector6<f64>,
) -> Option<Vector6<f64>> {
    if idx.len() < 3 || p.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut r = rot_from_rvec(&Vector3::new(p[0], p[1], p[2]));
    let mut t = Vector3::new(p[3], p[4], p[5]);
    let mut cur = normal_equations(cam, &r, &t, pts3, pts2, idx);
    let mut lambda = 1e-3;
    for _ in 0..30 {
        let mut damped = cur.jtj;
        for k in 0..6 {
            damped[(k, k)] += lambda * cur.jtj[(k, k)].max(1e-12);
        }
        let Some(ch) = damped.cholesky() else {
            lambda *= 10.0;
            continue;
        };
        let d = ch.solve(&-cur.jtr);
        let r2 = Rotation3::from_scaled_axis(Vector3::new(d[0], d[1], d[2])).matrix() * r;
        let t2 = t + Vector3::new(d[3], d[4], d[5]);
        let trial = normal_equations(cam, &r2, &t2, pts3, pts2, idx);
        if trial.behind <= cur.behind && trial.cost < cur.cost {
            let fell = cur.cost - trial.cost;
            (r, t, cur) = (r2, t2, trial);
            lambda = (lambda / 10.0).max(1e-12);
            if d.norm() < 1e-10 || fell <= 1e-15 * cur.cost.max(1e-300) {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e12 || d.norm() < 1e-10 {
                break;
            }
        }
    }
    let rv = Rotation3::from_matrix_unchecked(r).scaled_axis();
    let q = Vector6::new(rv.x, rv.y, rv.z, t.x, t.y, t.z);
    q.iter().all(|v| v.is_finite()).then_some(q)
}

/// The Gauss-Newton normal equations of the reprojection error at (R, t), the Jacobian taken with
/// respect to a left rotation perturbation and the translation.
struct Normal {
    jtj: Matrix6<f64>,
    jtr: Vector6<f64>,
    cost: f64,
    /// Points at or behind the camera (left out of the sums).
    behind: usize,
}

fn normal_equations(
    cam: &Camera,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    idx: &[usize],
) -> Normal {
    let mut n = Normal {
        jtj: Matrix6::zeros(),
        jtr: Vector6::zeros(),
        cost: 0.0,
        behind: 0,
    };
    for &i in idx {
        let y = r * pts3[i];
        let x = y + t;
        if x.z <= 1e-9 || !x.z.is_finite() {
            n.behind += 1;
            continue;
        }
        let iz = 1.0 / x.z;
        let (u, v) = (cam.fx * x.x * iz + cam.cx, cam.fy * x.y * iz + cam.cy);
        let (ru, rv) = (u - pts2[i][0], v - pts2[i][1]);
        // d(u, v)/dX, then dX/dw = -[y]x (left perturbation) and dX/dt = I: a residual's row is
        // (y x d, d) for its d = d(residual)/dX.
        let row = |d: Vector3<f64>| {
            let w = y.cross(&d);
            Vector6::new(w.x, w.y, w.z, d.x, d.y, d.z)
        };
        let ju = row(Vector3::new(cam.fx * iz, 0.0, -cam.fx * x.x * iz * iz));
        let jv = row(Vector3::new(0.0, cam.fy * iz, -cam.fy * x.y * iz * iz));
        n.jtj += ju * ju.transpose() + jv * jv.transpose();
        n.jtr += ju * ru + jv * rv;
        n.cost += ru * ru + rv * rv;
    }
    n
}

/// The pose vector of a camera rotated, centre and orientation together, by `angle` about a world
/// axis through `pivot` (the image of the pivot stays put: the tilt/position trade-off).
fn rotated_about(
    p: &Vector6<f64>,
    pivot: &Vector3<f64>,
    axis: Vector3<f64>,
    angle: f64,
) -> Vector6<f64> {
    let rot = Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle);
    let r_cw = rot_from_rvec(&Vector3::new(p[0], p[1], p[2]));
    let c = centre_of(p);
    let c2 = pivot + rot * (c - pivot);
    let r_wc2 = rot * r_cw.transpose();
    let r_cw2 = r_wc2.transpose();
    let t2 = -(r_cw2 * c2);
    let rv = Rotation3::from_matrix_unchecked(r_cw2).scaled_axis();
    Vector6::new(rv.x, rv.y, rv.z, t2.x, t2.y, t2.z)
}

/// A local minimum of the robust reprojection cost other than the solution.
#[derive(Debug, Clone)]
pub(crate) struct Minimum {
    pub p: Vector6<f64>,
    /// [`robust_cost`] over all matches.
    pub cost: f64,
    /// Its inliers (residual at most tau).
    pub inliers: Vec<usize>,
}

/// The truncated quadratic cost of a pose over all matches, sum of min(r^2, tau^2) (the negative
/// log-likelihood of an inlier/outlier mixture: a match off by more than tau costs the same however
/// far off it is), and the inliers (residual at most tau).
pub(crate) fn robust_cost(
    cam: &Camera,
    p: &Vector6<f64>,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    tau: f64,
) -> (f64, Vec<usize>) {
    let all: Vec<usize> = (0..pts3.len()).collect();
    let r = residuals(cam, p, pts3, pts2, &all);
    let t2 = tau * tau;
    let mut cost = 0.0;
    let mut inl = Vec::new();
    for i in all {
        let e = r[2 * i].powi(2) + r[2 * i + 1].powi(2);
        if e.is_finite() && e <= t2 {
            cost += e;
            inl.push(i);
        } else {
            cost += t2;
        }
    }
    (cost, inl)
}

/// Other local minima of the robust cost: refinements started from the solution rotated about its
/// inliers' centroid by 5, 12 and 25 deg, both ways, about the east, north and across-view axes
/// (the tilt/position trade-off of a near-planar scene, the planar pose ambiguity, a set of matches
/// that a tilted pose explains as well), each refined on the solution's inliers, then on the inliers
/// it has itself. Minima whose centre lies within 0.5 m of the solution's are the solution.
pub(crate) fn other_minima(
    cam: &Camera,
    p: &Vector6<f64>,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    idx: &[usize],
    tau: f64,
) -> Vec<Minimum> {
    let n = idx.len().max(1) as f64;
    let pivot: Vector3<f64> = idx.iter().map(|&i| pts3[i]).sum::<Vector3<f64>>() / n;
    let c0 = centre_of(p);
    let view = (pivot - c0).normalize();
    let side = view.cross(&Vector3::z());
    let mut axes = vec![Vector3::x(), Vector3::y()];
    if side.norm() > 0.1 {
        axes.push(side);
    }
    let mut out: Vec<Minimum> = Vec::new();
    for axis in axes {
        for deg in [5.0f64, 12.0, 25.0, -5.0, -12.0, -25.0] {
            let start = rotated_about(p, &pivot, axis, deg.to_radians());
            let Some(q) = refine_lm(cam, pts3, pts2, idx, &start) else {
                continue;
            };
            let (mut cost, mut inl) = robust_cost(cam, &q, pts3, pts2, tau);
            let mut q = q;
            if inl.len() >= 6 {
                if let Some(q2) = refine_lm(cam, pts3, pts2, &inl, &q) {
                    let (c2, i2) = robust_cost(cam, &q2, pts3, pts2, tau);
                    if c2 < cost && i2.len() >= 6 {
                        (q, cost, inl) = (q2, c2, i2);
                    }
                }
            }
            let c = centre_of(&q);
            if inl.len() < 6
                || !cost.is_finite()
                || (c - c0).norm() < 0.5
                || out.iter().any(|m| (centre_of(&m.p) - c).norm() < 0.5)
            {
                continue;
            }
            out.push(Minimum {
                p: q,
                cost,
                inliers: inl,
            });
        }
    }
    out
}

/// Covariance of the camera centre from errors confined to image regions that the pose absorbs
/// (unmodelled relief on one side of the image, a local ortho distortion): the inliers are split at
/// their median column, then at their median row, each half is solved on its own (refinement from
/// the solution), and the halves' disagreement beyond what their own covariances explain is taken
/// as the bias of the whole: d d^T (1 - 1 / m^2) / 4 where m^2 = d^T (C_a + C_b)^-1 d > 1 (a region
/// bias moves its half by d and the whole by about d / 2). Splits with fewer than 12 inliers a side
/// are skipped.
pub(crate) fn split_cov(
    cam: &Camera,
    p: &Vector6<f64>,
    pts3: &[Vector3<f64>],
    pts2: &[[f64; 2]],
    idx: &[usize],
    s2: f64,
) -> Matrix3<f64> {
    let mut total = Matrix3::zeros();
    for axis in 0..2 {
        let mut by: Vec<usize> = idx.to_vec();
        by.sort_by(|&a, &b| pts2[a][axis].total_cmp(&pts2[b][axis]));
        let (a, b) = by.split_at(by.len() / 2);
        if a.len() < 12 || b.len() < 12 {
            continue;
        }
        let mut halves = Vec::with_capacity(2);
        for half in [a, b] {
            let Some(q) = refine_lm(cam, pts3, pts2, half, p) else {
                break;
            };
            let Some(l) = Linearisation::at(cam, &q, pts3, pts2, half) else {
                break;
            };
            halves.push((centre_of(&q), l.centre_cov(s2)));
        }
        if let [(ca, pa), (cb, pb)] = halves[..] {
            let d = ca - cb;
            let Some(inv) = (pa + pb).try_inverse() else {
                continue;
            };
            let m2 = (d.transpose() * inv * d)[(0, 0)];
            if m2.is_finite() && m2 > 1.0 {
                total += d * d.transpose() * ((1.0 - 1.0 / m2) / 4.0);
            }
        }
    }
    total / 2.0
}

/// Weights of the solution (index 0) and the other minima as hypotheses: exp(-chi^2 / 2) with chi^2
/// the reprojection error above the best, in units of the residual variance times the design
/// effect, plus the attitude prior's (angle / sigma)^2 when there is one.
pub(crate) fn hypothesis_weights(chi2: &[f64]) -> Vec<f64> {
    let lo = chi2.iter().copied().fold(f64::INFINITY, f64::min);
    let w: Vec<f64> = chi2.iter().map(|c| (-(c - lo) / 2.0).exp()).collect();
    let s: f64 = w.iter().sum();
    w.iter().map(|x| x / s).collect()
}

/// Horizontal 1-sigma (m) of a 3x3 position covariance: sqrt of the trace of its horizontal block
/// (the radial RMS).
pub fn sigma_h(c: &Matrix3<f64>) -> f64 {
    (c[(0, 0)] + c[(1, 1)]).max(0.0).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera::from_hfov(640, 480, 80.0).expect("camera")
    }

    fn grid_pixels(n: usize) -> Vec<[f64; 2]> {
        (0..n)
            .map(|i| [((i * 37) % 640) as f64, ((i * 53) % 480) as f64])
            .collect()
    }

    /// A camera 80 m above undulating ground, tilted, its 3D points and their noisy pixels.
    fn solve_scene(noise_px: f64) -> (Vector6<f64>, Vec<Vector3<f64>>, Vec<[f64; 2]>) {
        let truth = Vector6::new(2.4, 0.3, -0.2, 3.0, -5.0, 90.0);
        let r = rot_from_rvec(&Vector3::new(truth[0], truth[1], truth[2]));
        let t = Vector3::new(truth[3], truth[4], truth[5]);
        let c = -(r.transpose() * t);
        let mut s = 11u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 20_001) as f64 / 10_000.0 - 1.0
        };
        let (mut pts3, mut pts2) = (Vec::new(), Vec::new());
        for px in grid_pixels(150) {
            // The ray through the pixel, to ground at z = 3 sin(x / 9).
            let ray = r.transpose() * cam().ray(px[0], px[1]);
            let mut d = (c.z - 0.0) / -ray.z;
            for _ in 0..20 {
                let p = c + ray * d;
                d += (3.0 * (p.x / 9.0).sin() - p.z) / ray.z;
            }
            pts3.push(c + ray * d);
            pts2.push([px[0] + noise_px * rnd(), px[1] + noise_px * rnd()]);
        }
        (truth, pts3, pts2)
    }

    #[test]
    fn refinement_finds_the_pose_from_a_rotated_start_and_agrees_with_opencv() {
        use opencv::core::{Mat, Point2f, Point3f, TermCriteria, Vector, CV_64F};
        use opencv::prelude::*;
        let (truth, pts3, pts2) = solve_scene(0.0);
        let all: Vec<usize> = (0..pts3.len()).collect();
        let pivot = pts3.iter().sum::<Vector3<f64>>() / pts3.len() as f64;
        let start = rotated_about(&truth, &pivot, Vector3::x(), 12f64.to_radians());
        let q = refine_lm(&cam(), &pts3, &pts2, &all, &start).expect("refined");
        let off = (centre_of(&q) - centre_of(&truth)).norm();
        assert!(off < 1e-6, "exact pixels: the true centre, {off} m off");
        // With noisy pixels: the minimum OpenCV's solvePnPRefineLM finds from the same start.
        let (_, pts3, pts2) = solve_scene(0.8);
        let ours = refine_lm(&cam(), &pts3, &pts2, &all, &start).expect("refined");
        let obj: Vector<Point3f> = pts3
            .iter()
            .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
            .collect();
        let img: Vector<Point2f> = pts2
            .iter()
            .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
            .collect();
        let k = crate::localize::types::k_mat(&cam()).expect("K");
        let as_mat = |v: &[f64]| {
            let m = Mat::from_slice(v).expect("mat").try_clone().expect("clone");
            let mut d = Mat::default();
            m.convert_to(&mut d, CV_64F, 1.0, 0.0).expect("f64");
            d.reshape(1, 3).expect("3x1").try_clone().expect("clone")
        };
        let (mut rv, mut tv) = (
            as_mat(&start.as_slice()[..3]),
            as_mat(&start.as_slice()[3..]),
        );
        let crit = TermCriteria::new(3, 30, 1e-10).expect("criteria");
        opencv::calib3d::solve_pnp_refine_lm(
            &obj,
            &img,
            &k,
            &Mat::default(),
            &mut rv,
            &mut tv,
            crit,
        )
        .expect("OpenCV refine");
        let (r, t) = (
            rv.data_typed::<f64>().expect("r"),
            tv.data_typed::<f64>().expect("t"),
        );
        let theirs = Vector6::new(r[0], r[1], r[2], t[0], t[1], t[2]);
        let d = (centre_of(&ours) - centre_of(&theirs)).norm();
        assert!(d < 1e-3, "ours and OpenCV's minimum {d} m apart");
        let noisy_off = (centre_of(&ours) - centre_of(&truth)).norm();
        assert!(
            noisy_off > 1e-4 && noisy_off < 0.5,
            "noise moves the centre a little: {noisy_off} m"
        );
    }

    #[test]
    fn independent_residuals_have_no_design_effect_and_shared_ones_do() {
        let pix = grid_pixels(160);
        let mut s = 7u64;
        let mut noise = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 2001) as f64 / 1000.0 - 1.0
        };
        let indep: Vec<f64> = (0..320).map(|_| noise()).collect();
        let d0 = design_effect(&cam(), &pix, &indep);
        assert!(d0 < 1.6, "independent noise: {d0}");
        // The same noise plus an offset shared by each image cell.
        let shared: Vec<f64> = pix
            .iter()
            .enumerate()
            .flat_map(|(i, p)| {
                let c = ((p[0] / 160.0) as usize + 4 * (p[1] / 120.0) as usize) as f64;
                let off = if (c as usize).is_multiple_of(2) {
                    2.0
                } else {
                    -2.0
                };
                [indep[2 * i] + off, indep[2 * i + 1] - off]
            })
            .collect();
        let d1 = design_effect(&cam(), &pix, &shared);
        assert!(d1 > 4.0, "cell-shared errors: {d1}");
    }

    #[test]
    fn a_map_shifted_horizontally_moves_the_camera_by_the_shift() {
        let cam = cam();
        let pose = crate::camera::Pose {
            position: [0.0, 0.0, 60.0],
            heading_deg: 20.0,
            tilt_deg: 70.0,
            roll_deg: 0.0,
        };
        let r_cw = pose.r_world_from_cam().transpose();
        let c = Vector3::from(pose.position);
        let (mut p3, mut p2) = (Vec::new(), Vec::new());
        for i in 0..100 {
            let (u, v) = (((i * 61) % 640) as f64, ((i * 29) % 480) as f64);
            let ray = pose.r_world_from_cam() * cam.ray(u, v);
            let t = -c.z / ray.z;
            p3.push(c + ray * t + Vector3::new(0.0, 0.0, (i % 5) as f64));
            let q = r_cw * (p3[i] - c);
            let (pu, pv) = cam.project(&q).expect("in front");
            p2.push([pu, pv]);
        }
        let rv = Rotation3::from_matrix_unchecked(r_cw).scaled_axis();
        let t = -(r_cw * c);
        let p = Vector6::new(rv.x, rv.y, rv.z, t.x, t.y, t.z);
        let idx: Vec<usize> = (0..100).collect();
        let lin = Linearisation::at(&cam, &p, &p3, &p2, &idx).expect("linearisation");
        let m = MapError {
            ortho_resolution_m: 0.0,
            dsm_resolution_m: 1.0,
            coregistration_m: 2.0,
            dsm_vertical_m: 0.0,
            declared: true,
            declared_coregistration_m: Some(2.0),
            declared_dsm_sigma_m: Some(0.0),
        };
        let cov = map_cov(&cam, &lin, &p, &p3, &p2, &idx, &m);
        assert!((cov[(0, 0)] - 4.0).abs() < 0.05, "{cov}");
        assert!((cov[(1, 1)] - 4.0).abs() < 0.05, "{cov}");
        assert!((sigma_h(&cov) - 8f64.sqrt()).abs() < 0.02);
    }

    #[test]
    fn hypothesis_weights_favour_the_better_fit() {
        let w = hypothesis_weights(&[0.0, 2.0, 40.0]);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(w[0] > w[1] && w[1] > w[2] && w[2] < 1e-6);
    }
}
