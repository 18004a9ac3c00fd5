//! VLAD global descriptors: a k-means codebook trained on the area's own rendered views, and the
//! aggregation of an image's local descriptors into one vector (intra-normalised, signed square root,
//! L2-normalised). Works for float and binary descriptors (bits expand to 0/1).

use rayon::prelude::*;

use crate::features::{Descriptors, LocalFeatures};

/// A VLAD codebook: `k` centroids of dimension `dim`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Codebook {
    pub k: usize,
    pub dim: usize,
    pub centroids: Vec<f32>,
}

fn dist2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

impl Codebook {
    /// Deterministic k-means (k-means++ seeding from a fixed seed, 20 Lloyd iterations) over `samples`
    /// (row-major, `dim` wide). Needs at least `k` samples.
    pub fn train(samples: &[f32], dim: usize, k: usize, seed: u64) -> Option<Self> {
        let n = samples.len() / dim.max(1);
        if dim == 0 || n < k || k == 0 {
            return None;
        }
        let row = |i: usize| &samples[i * dim..(i + 1) * dim];
        let mut state = seed ^ 0x5DEE_CE66_D1CE_4E5B;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut cent: Vec<f32> = row((next() * n as f64) as usize % n).to_vec();
        let mut d2: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|i| dist2(row(i), &cent[0..dim]))
            .collect();
        for c in 1..k {
            let total: f64 = d2.iter().map(|&v| v as f64).sum();
            let mut target = next() * total;
            let mut pick = n - 1;
            for (i, &v) in d2.iter().enumerate() {
                target -= v as f64;
                if target <= 0.0 {
                    pick = i;
                    break;
                }
            }
            cent.extend_from_slice(row(pick));
            let new = &cent[c * dim..(c + 1) * dim];
            d2.par_iter_mut()
                .enumerate()
                .for_each(|(i, d)| *d = d.min(dist2(row(i), new)));
        }
        let mut cb = Codebook {
            k,
            dim,
            centroids: cent,
        };
        for _ in 0..20 {
            let assign: Vec<usize> = (0..n).into_par_iter().map(|i| cb.nearest(row(i))).collect();
            let mut sums = vec![0f64; k * dim];
            let mut counts = vec![0usize; k];
            for (i, &a) in assign.iter().enumerate() {
                counts[a] += 1;
                for (s, v) in sums[a * dim..(a + 1) * dim].iter_mut().zip(row(i)) {
                    *s += *v as f64;
                }
            }
            for c in 0..k {
                if counts[c] > 0 {
                    for j in 0..dim {
                        cb.centroids[c * dim + j] = (sums[c * dim + j] / counts[c] as f64) as f32;
                    }
                }
            }
        }
        Some(cb)
    }

    /// Index of the nearest centroid.
    pub fn nearest(&self, v: &[f32]) -> usize {
        let mut best = (f32::MAX, 0);
        for c in 0..self.k {
            let d = dist2(v, &self.centroids[c * self.dim..(c + 1) * self.dim]);
            if d < best.0 {
                best = (d, c);
            }
        }
        best.1
    }

    /// Length of the VLAD vector.
    pub fn output_dim(&self) -> usize {
        self.k * self.dim
    }

    /// The VLAD vector of a set of local features.
    pub fn aggregate(&self, f: &LocalFeatures) -> Vec<f32> {
        aggregate_descriptors(self, &f.descriptors)
    }
}

fn aggregate_descriptors(cb: &Codebook, d: &Descriptors) -> Vec<f32> {
    let mut v = vec![0f32; cb.output_dim()];
    let mut row = Vec::with_capacity(cb.dim);
    for i in 0..d.len() {
        d.row_f32(i, &mut row);
        if row.len() != cb.dim {
            continue;
        }
        let c = cb.nearest(&row);
        for (acc, (x, m)) in v[c * cb.dim..(c + 1) * cb.dim]
            .iter_mut()
            .zip(row.iter().zip(&cb.centroids[c * cb.dim..]))
        {
            *acc += x - m;
        }
    }
    for c in 0..cb.k {
        crate::features::l2_normalize(&mut v[c * cb.dim..(c + 1) * cb.dim]);
    }
    v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
    crate::features::l2_normalize(&mut v);
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kmeans_finds_separated_clusters_and_vlad_is_unit() {
        let mut s = Vec::new();
        for i in 0..300 {
            let c = (i % 3) as f32 * 10.0;
            s.extend_from_slice(&[
                c + (i as f32 * 0.37).sin() * 0.1,
                -c + (i as f32 * 0.91).cos() * 0.1,
            ]);
        }
        let cb = Codebook::train(&s, 2, 3, 7).expect("trained");
        let mut xs: Vec<i32> = (0..3).map(|c| cb.centroids[c * 2].round() as i32).collect();
        xs.sort();
        assert_eq!(xs, vec![0, 10, 20]);
        let f = LocalFeatures {
            keypoints: vec![[0.0, 0.0]; 2],
            scores: vec![1.0; 2],
            descriptors: Descriptors::Float {
                dim: 2,
                data: vec![0.5, 0.0, 10.0, -9.0].into(),
            },
        };
        let v = cb.aggregate(&f);
        let n: f32 = v.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-5);
        assert!(Codebook::train(&s[..4], 2, 3, 7).is_none());
    }
}
