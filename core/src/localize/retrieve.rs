//! Stage "retrieve": global retrieval over the database (exact scan or the compact index), the
//! geometric re-ranking of its list, and the views near a prior fix.

use nalgebra::Vector3;
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, Vector, CV_64F};
use opencv::prelude::*;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::db::Database;
use crate::features::{self};
use crate::Error;

use super::config::{LocalizerConfig, Retrieval};
use super::types::k_mat;
use super::uncertainty::rot_from_rvec;

/// The re-ranking's geometric check of one view, independent of the learned matcher: the RANSAC
/// PnP inliers of the mutual nearest-neighbour matches on the view's stored 3D points, and where
/// that solve puts the camera. The matching cascade uses it to corroborate (or contradict) a fix
/// before it skips the other candidates ([`super::corroborated`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewEvidence {
    pub view: usize,
    pub inliers: usize,
    /// Camera centre of the cheap solve (ENU m).
    pub centre: [f64; 3],
}

/// What retrieval gives local matching: the candidate views, best first, as `(view, similarity)`,
/// and the re-ranking's geometric evidence on the views it verified (empty without re-ranking).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Retrieved {
    pub candidates: Vec<(usize, f32)>,
    pub evidence: Vec<ViewEvidence>,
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
        let s = crate::index::dot(row, query);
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
/// geometry sorts it to the front at a fraction of the learned matcher's cost. The verified views'
/// solves come back as [`ViewEvidence`].
pub fn rerank(
    db: &Database,
    cfg: &LocalizerConfig,
    keypoints: &[[f32; 2]],
    descriptors: &features::Descriptors,
    cands: &[(usize, f32)],
    keep: usize,
) -> Result<Retrieved, Error> {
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
            let vi = db.strongest_keypoints(view, k);
            let vd = db.descriptor_rows(view, &vi);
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
    // (view, similarity, inliers, mutual matches, solved camera centre)
    type Scored = (usize, f32, usize, usize, Option<[f64; 3]>);
    let mut scored: Vec<Scored> = tier1[..verify]
        .par_iter()
        .map(|(view, sim, p3, p2)| -> Result<_, Error> {
            let (inl, centre) = ransac_inliers(&cam, p3, p2, cfg.ransac_px, 100)?;
            let o = db.pose(*view).position;
            let centre = centre.map(|c| [c[0] + o[0], c[1] + o[1], c[2] + o[2]]);
            Ok((*view, *sim, inl, p3.len(), centre))
        })
        .collect::<Result<_, _>>()?;
    scored.sort_by(|a, b| b.2.cmp(&a.2).then(b.3.cmp(&a.3)).then(b.1.total_cmp(&a.1)));
    let evidence = scored
        .iter()
        .filter_map(|&(view, _, inliers, _, centre)| {
            centre.map(|centre| ViewEvidence {
                view,
                inliers,
                centre,
            })
        })
        .collect();
    Ok(Retrieved {
        candidates: scored
            .into_iter()
            .map(|(v, s, _, _, _)| (v, s))
            .chain(tier1[verify..].iter().map(|t| (t.0, t.1)))
            .take(keep)
            .collect(),
        evidence,
    })
}

/// A view's mutual matches in re-ranking: view, similarity, 3D points (relative to the view's
/// camera), query pixels.
type Tier1 = (usize, f32, Vec<[f64; 3]>, Vec<[f64; 2]>);

/// Inliers of a plain RANSAC PnP (AP3P, no refinement), the cheap geometric score of re-ranking,
/// and the camera centre it solved (in the frame of `p3`; `None` without a finite solution).
fn ransac_inliers(
    cam: &Camera,
    p3: &[[f64; 3]],
    p2: &[[f64; 2]],
    px: f64,
    iterations: i32,
) -> Result<(usize, Option<[f64; 3]>), Error> {
    if p3.len() < 6 || p3.len() != p2.len() {
        return Ok((0, None));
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
    if !ok {
        return Ok((0, None));
    }
    let (mut rv, mut tv) = (Mat::default(), Mat::default());
    rvec.convert_to(&mut rv, CV_64F, 1.0, 0.0)?;
    tvec.convert_to(&mut tv, CV_64F, 1.0, 0.0)?;
    let idx: Vec<usize> = (0..inl.rows())
        .filter_map(|i| inl.at_2d::<i32>(i, 0).ok().map(|&k| k as usize))
        .filter(|&k| k < p3.len())
        .collect();
    let (r, t) = (rv.data_typed::<f64>()?, tv.data_typed::<f64>()?);
    if r.len() != 3 || t.len() != 3 {
        return Ok((inl.rows().max(0) as usize, None));
    }
    // A pose is a camera that has its inliers in front of it: RANSAC's minimal solver also
    // returns mirrored solutions whose points lie behind the camera and still reproject. Such a
    // solve says nothing about where the camera is.
    let rot = rot_from_rvec(&Vector3::new(r[0], r[1], r[2]));
    let tv3 = Vector3::new(t[0], t[1], t[2]);
    let in_front = idx
        .iter()
        .all(|&k| (rot * Vector3::new(p3[k][0], p3[k][1], p3[k][2]) + tv3).z > 0.0);
    let c = -(rot.transpose() * tv3);
    let centre = (in_front && c.iter().all(|v| v.is_finite())).then_some([c.x, c.y, c.z]);
    Ok((inl.rows().max(0) as usize, centre))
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
    let dots = dots.as_standard_layout();
    let Some(dots) = dots.as_slice() else {
        return Ok(Vec::new()); // unreachable: a standard-layout array is one slice
    };
    let na: Vec<f32> = ma.rows().into_iter().map(|r| r.dot(&r)).collect();
    let nb: Vec<f32> = mb.rows().into_iter().map(|r| r.dot(&r)).collect();
    let r2 = ratio * ratio;
    let (b1, b2, bj, best_b) = nearest_two(dots, &na, &nb, m);
    let fwd: Vec<(usize, f32, f32)> = (0..m).map(|i| (bj[i] as usize, b1[i], b2[i])).collect();
    Ok(fwd
        .iter()
        .enumerate()
        .filter(|(i, (j, b1, b2))| best_b[*j].1 == *i && *b1 < r2 * *b2)
        .map(|(i, (j, _, _))| (i, *j))
        .collect())
}

/// Per query row (columns of `dots`, `m` wide) its two smallest squared distances and the view row
/// of the smallest; per view row its smallest and the query row holding it. On x86-64 with AVX2
/// (checked at run time) the same loop compiled for AVX2: the baseline SSE2 has no blend, and this
/// loop is most of re-ranking's time. Same values and ties either way.
type Nearest = (Vec<f32>, Vec<f32>, Vec<u32>, Vec<(f32, usize)>);

fn nearest_two(dots: &[f32], na: &[f32], nb: &[f32], m: usize) -> Nearest {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
            // `nearest_two_avx2`.
            return unsafe { nearest_two_avx2(dots, na, nb, m) };
        }
    }
    nearest_two_portable(dots, na, nb, m)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn nearest_two_avx2(dots: &[f32], na: &[f32], nb: &[f32], m: usize) -> Nearest {
    nearest_two_portable(dots, na, nb, m)
}

#[inline(always)]
fn nearest_two_portable(dots: &[f32], na: &[f32], nb: &[f32], m: usize) -> Nearest {
    let n = nb.len();
    // Walk `dots` row by row (view descriptor j), keeping each query row's best two and each view
    // descriptor's best query row. Each pass is one simple branch-free loop, so that it vectorises
    // (a loop that does all at once does not); the row is padded with f32::MAX, which never wins.
    // The same values and ties (first index wins) as a scan with `<`. Indices are u32 to keep the
    // selects one lane wide (n is a few thousand at most).
    const L: usize = 8;
    let m8 = m.div_ceil(L) * L;
    let (mut b1, mut b2, mut bj) = (vec![f32::MAX; m8], vec![f32::MAX; m8], vec![0u32; m8]);
    let mut best_b = vec![(f32::MAX, 0usize); n];
    let mut row = vec![f32::MAX; m8];
    for (j, col) in dots.chunks_exact(m).enumerate() {
        let (nbj, ju) = (nb[j], j as u32);
        for ((x, &dot), &a) in row.iter_mut().zip(col).zip(na) {
            *x = a + nbj - 2.0 * dot;
        }
        let per_query = row
            .iter()
            .zip(b1.iter_mut())
            .zip(b2.iter_mut().zip(bj.iter_mut()));
        for ((&x, b1), (b2, bj)) in per_query {
            let better = x < *b1;
            let second = if x < *b2 { x } else { *b2 };
            *b2 = if better { *b1 } else { second };
            *bj = if better { ju } else { *bj };
            *b1 = if better { x } else { *b1 };
        }
        let mut lmin = [f32::MAX; L];
        for xs in row.chunks_exact(L) {
            for l in 0..L {
                lmin[l] = if xs[l] < lmin[l] { xs[l] } else { lmin[l] };
            }
        }
        let min = lmin
            .iter()
            .fold(f32::MAX, |acc, &x| if x < acc { x } else { acc });
        if min < f32::MAX {
            // The first index holding it: the first lane-wide chunk that holds it, then within.
            let chunk = row
                .chunks_exact(L)
                .position(|xs| xs.iter().fold(false, |any, &x| any | (x == min)));
            let first = chunk.and_then(|c| {
                let xs = &row[c * L..(c + 1) * L];
                xs.iter().position(|&x| x == min).map(|l| c * L + l)
            });
            if let Some(i) = first {
                best_b[j] = (min, i);
            }
        }
    }
    (b1, b2, bj, best_b)
}

/// Top-`n` views by the configured retrieval (`cfg.retrieval`): the exact scan ([`retrieve`]) or
/// the database's compact index ([`crate::index`]: PCA-whitened int8 codes; an IVF search over the
/// whole database, the exact scan of the codes inside a `subset`). Similarities of the index are
/// in the whitened space, comparable only with each other.
pub fn retrieve_global(
    db: &Database,
    cfg: &LocalizerConfig,
    query: &[f32],
    n: usize,
    subset: Option<&[usize]>,
) -> Result<Vec<(usize, f32)>, Error> {
    match (cfg.retrieval, db.index()) {
        (Retrieval::Exact, _) | (Retrieval::Auto, None) => Ok(retrieve(db, query, n, subset)),
        (Retrieval::Index | Retrieval::Auto, Some(ix)) => {
            let Some(q) = ix.project(query) else {
                return Ok(Vec::new());
            };
            Ok(match subset {
                Some(s) => ix.search_exact(&q, n, Some(s)),
                None => ix.search(&q, n, cfg.nprobe),
            })
        }
        (Retrieval::Index, None) => Err(Error::Config(format!(
            "retrieval 'index': {} has no compact index (build it with [index] build = \"always\" \
             in the area config, or `geoloc index-db`)",
            db.dir.display()
        ))),
    }
}

/// Retrieval as the localizer runs it: the top `n` by global similarity, or with re-ranking
/// (`cfg.rerank > n`) the best `n` of the top `rerank_pool` after [`rerank`], with its
/// evidence.
pub fn retrieve_candidates(
    db: &Database,
    cfg: &LocalizerConfig,
    keypoints: &[[f32; 2]],
    descriptors: &features::Descriptors,
    global: &[f32],
    n: usize,
    subset: Option<&[usize]>,
) -> Result<Retrieved, Error> {
    if cfg.rerank > n {
        let pool = retrieve_global(db, cfg, global, cfg.rerank, subset)?;
        rerank(db, cfg, keypoints, descriptors, &pool, n)
    } else {
        Ok(Retrieved {
            candidates: retrieve_global(db, cfg, global, n, subset)?,
            evidence: Vec::new(),
        })
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cheap_solve_puts_the_camera_where_it_is() {
        use crate::camera::Pose;
        let cam = Camera::from_hfov(640, 480, 80.0).expect("camera");
        let pose = Pose {
            position: [0.0, 0.0, 70.0],
            heading_deg: 30.0,
            tilt_deg: 50.0,
            roll_deg: 0.0,
        };
        let (r_cw, c) = (pose.r_cam_from_world(), Vector3::from(pose.position));
        let (mut p3, mut p2) = (Vec::new(), Vec::new());
        for i in 0..60 {
            let (u, v) = ((i * 37 % 600) as f64 + 20.0, (i * 53 % 440) as f64 + 20.0);
            let d = pose.r_world_from_cam() * cam.ray(u, v);
            let t = -c.z / d.z; // the ground plane z = 0
            let w = c + d * t;
            let q = r_cw * (w - c);
            p3.push([w.x, w.y, w.z + (i % 5) as f64 * 0.2]);
            p2.push([cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy]);
        }
        let (inl, centre) = ransac_inliers(&cam, &p3, &p2, 3.0, 100).expect("solve");
        assert!(inl >= 50, "{inl} inliers");
        let centre = centre.expect("a camera with its points in front");
        let d = (0..3)
            .map(|k| (centre[k] - pose.position[k]).powi(2))
            .sum::<f64>();
        assert!(
            d.sqrt() < 0.5,
            "centre {centre:?} against {:?}",
            pose.position
        );
    }

    #[test]
    fn the_nearest_two_kernel_is_the_same_compiled_either_way() {
        let mut s = 5u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 1000) as f32 / 100.0
        };
        // 37 query rows (not a multiple of the lane width), 23 view rows, with repeated values.
        let (m, n) = (37, 23);
        let dots: Vec<f32> = (0..m * n).map(|_| rnd().round()).collect();
        let na: Vec<f32> = (0..m).map(|_| rnd()).collect();
        let nb: Vec<f32> = (0..n).map(|_| rnd()).collect();
        let fast = nearest_two(&dots, &na, &nb, m);
        assert_eq!(fast, nearest_two_portable(&dots, &na, &nb, m));
        // And both the plain scan's answer: per view row the first query row of its minimum.
        for j in 0..n {
            let d: Vec<f32> = (0..m)
                .map(|i| na[i] + nb[j] - 2.0 * dots[j * m + i])
                .collect();
            let min = d.iter().copied().fold(f32::MAX, f32::min);
            let first = d.iter().position(|&x| x == min).expect("a minimum");
            assert_eq!(fast.3[j], (min, first), "view row {j}");
        }
    }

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
        let float = |data: Vec<f32>| features::Descriptors::Float {
            dim,
            data: data.into(),
        };
        let db = float(b);
        // The fast matcher's pairs, checked equal to the reference matcher's.
        let alike = |q: &features::Descriptors, what: &str| {
            let fast = mutual_nn(q, &db, 0.9).expect("fast");
            let reference = crate::matcher::NearestNeighbourMatcher { ratio: 0.9 }
                .match_descriptors(q, &db)
                .expect("reference");
            assert_eq!(fast, reference, "{what}");
            fast
        };
        let fast = alike(&float(a.clone()), "120 query rows");
        assert!(
            fast.len() >= 50 && fast.iter().filter(|(i, j)| i == j).count() >= 50,
            "the noisy copies match back: {} pairs",
            fast.len()
        );
        // Query counts that are not a multiple of the walk's 8 lanes, and a query row repeated
        // (a tie: the first index wins, as in a plain scan).
        for rows in [117usize, 61, 3] {
            let mut q: Vec<f32> = a[..rows * dim].to_vec();
            q.extend_from_slice(&a[..dim]);
            let fast = alike(&float(q), &format!("{rows} query rows"));
            assert!(
                fast.iter().all(|&(i, _)| i != rows),
                "the repeat of row 0 never wins"
            );
        }
    }
}
