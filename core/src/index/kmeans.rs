//! The coarse quantiser's spherical k-means: deterministic for any thread count.

use rayon::prelude::*;

use super::pca::normalise;

/// k-means iterations of the coarse quantiser.
const KMEANS_ITERATIONS: usize = 16;

/// Rows per matrix product in the batched steps (fixed, so results do not depend on threads).
pub(super) const BATCH: usize = 2048;

/// For every row of `data` (`dims` wide) the row of `cent` with the largest inner product, by
/// blocked matrix products over fixed batches of rows (in parallel, deterministic).
pub(super) fn assign(data: &[f32], cent: &[f32], dims: usize) -> Vec<usize> {
    let k = cent.len() / dims;
    let Ok(c) = ndarray::ArrayView2::from_shape((k, dims), cent) else {
        return vec![0; data.len() / dims];
    };
    data.par_chunks(BATCH * dims)
        .flat_map_iter(|chunk| {
            let m = chunk.len() / dims;
            let scores = ndarray::ArrayView2::from_shape((m, dims), chunk)
                .map(|x| x.dot(&c.t()))
                .ok();
            (0..m).map(move |i| match &scores {
                Some(s) => {
                    s.row(i)
                        .iter()
                        .enumerate()
                        .fold(
                            (f32::NEG_INFINITY, 0),
                            |b, (j, &v)| if v > b.0 { (v, j) } else { b },
                        )
                        .1
                }
                None => 0,
            })
        })
        .collect()
}

/// Spherical k-means (inner product, centroids renormalised), seeded with evenly spaced rows;
/// deterministic for any thread count (assignment in fixed batches, sums in row order).
pub(super) fn kmeans(data: &[f32], dims: usize, k: usize) -> Vec<f32> {
    let n = data.len() / dims;
    let mut cent: Vec<f32> = (0..k)
        .flat_map(|i| {
            data[(i * n / k) * dims..(i * n / k + 1) * dims]
                .iter()
                .copied()
        })
        .collect();
    for _ in 0..KMEANS_ITERATIONS {
        let assign = assign(data, &cent, dims);
        let mut sums = vec![0f64; k * dims];
        let mut counts = vec![0usize; k];
        for (x, &a) in data.chunks_exact(dims).zip(&assign) {
            counts[a] += 1;
            for (s, &v) in sums[a * dims..(a + 1) * dims].iter_mut().zip(x) {
                *s += f64::from(v);
            }
        }
        for (j, c) in cent.chunks_exact_mut(dims).enumerate() {
            if counts[j] == 0 {
                continue; // keeps its previous position (re-seeded below)
            }
            let s = &sums[j * dims..(j + 1) * dims];
            let mut v: Vec<f32> = s.iter().map(|&x| x as f32).collect();
            if normalise(&mut v) {
                c.copy_from_slice(&v);
            }
        }
        rebalance(&mut cent, &counts, dims);
    }
    cent
}

/// Lists far below the mean size are moved next to the largest lists (as faiss does for empty
/// ones): the large centroid and the moved one become a slightly perturbed pair, which the next
/// assignment splits. Unbalanced lists make a query that lands in a large list scan much more
/// than `nprobe / nlist` of the index (measured: median 202 entries and largest 11,291 at 2 M views
/// without this).
fn rebalance(cent: &mut [f32], counts: &[usize], dims: usize) {
    let k = counts.len();
    let mean = counts.iter().sum::<usize>() as f64 / k.max(1) as f64;
    let mut small: Vec<usize> = (0..k)
        .filter(|&j| (counts[j] as f64) < mean / 8.0)
        .collect();
    let mut large: Vec<usize> = (0..k).filter(|&j| counts[j] as f64 > 2.0 * mean).collect();
    large.sort_by(|&a, &b| counts[b].cmp(&counts[a]).then(a.cmp(&b)));
    small.truncate(large.len());
    const EPS: f32 = 1.0 / 256.0;
    for (&s, &l) in small.iter().zip(&large) {
        for d in 0..dims {
            let sign = if d % 2 == 0 { 1.0 } else { -1.0 };
            let v = cent[l * dims + d];
            cent[s * dims + d] = v * (1.0 + sign * EPS);
            cent[l * dims + d] = v * (1.0 - sign * EPS);
        }
        normalise(&mut cent[s * dims..(s + 1) * dims]);
        normalise(&mut cent[l * dims..(l + 1) * dims]);
    }
}
