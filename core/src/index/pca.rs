//! PCA-whitening of global descriptors and their int8 codes, with the dot products the search uses.

use crate::Error;

/// PCA-whitening: `y = W (x - mean)`, rows of `W` the leading eigenvectors divided by the square
/// root of their eigenvalue; the result is L2-normalised.
#[derive(Debug, Clone, PartialEq)]
pub struct Pca {
    pub dim_in: usize,
    pub dims: usize,
    pub mean: Vec<f32>,
    /// `dims x dim_in`, row-major.
    pub proj: Vec<f32>,
}

impl Pca {
    /// Learns the whitening from `rows` (each `dim_in` long).
    pub fn learn(rows: &[&[f32]], dim_in: usize, dims: usize) -> Result<Self, Error> {
        let n = rows.len();
        if n < 2 || dims == 0 || dims > dim_in || rows.iter().any(|r| r.len() != dim_in) {
            return Err(Error::Config(format!(
                "PCA of {n} rows of {dim_in} values to {dims} dimensions is not possible"
            )));
        }
        let mut mean = vec![0f64; dim_in];
        for r in rows {
            for (m, &x) in mean.iter_mut().zip(r.iter()) {
                *m += f64::from(x);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let centred: Vec<f32> = rows
            .iter()
            .flat_map(|r| {
                r.iter()
                    .zip(&mean)
                    .map(|(&x, &m)| (f64::from(x) - m) as f32)
            })
            .collect();
        let x = ndarray::ArrayView2::from_shape((n, dim_in), &centred)
            .map_err(|e| Error::Config(e.to_string()))?;
        // The eigenvectors of the covariance X^T X / (n-1) (dim_in x dim_in), or, with fewer rows
        // than dimensions, those of the Gram matrix X X^T / (n-1) (n x n: same non-zero
        // eigenvalues, u = X^T v / sqrt((n-1) lambda)) - a small database then costs milliseconds
        // instead of a 2048 x 2048 decomposition.
        let gram = n < dim_in;
        let m = if gram { x.dot(&x.t()) } else { x.t().dot(&x) };
        let k = m.nrows();
        let c =
            nalgebra::DMatrix::<f64>::from_fn(k, k, |i, j| f64::from(m[(i, j)]) / (n - 1) as f64);
        let eig = c.symmetric_eigen();
        let mut order: Vec<usize> = (0..k).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let top = eig.eigenvalues[order[0]].max(0.0);
        let mut proj = Vec::with_capacity(dims * dim_in);
        for &j in order.iter().take(dims) {
            let lambda = eig.eigenvalues[j].max(0.0);
            let v = eig.eigenvectors.column(j);
            let u: Vec<f64> = if gram {
                // u = X^T v, normalised (its norm is sqrt((n-1) lambda) up to rounding).
                let mut u = vec![0f64; dim_in];
                for (r, &vr) in v.iter().enumerate() {
                    for (ud, &xd) in u.iter_mut().zip(&centred[r * dim_in..(r + 1) * dim_in]) {
                        *ud += vr * f64::from(xd);
                    }
                }
                let norm = u.iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-30);
                u.iter().map(|a| a / norm).collect()
            } else {
                v.iter().copied().collect()
            };
            // Whitening; the floor only keeps a zero-variance direction finite.
            let w = 1.0 / (lambda + 1e-9 * top + 1e-30).sqrt();
            // A deterministic sign: the largest component positive.
            let big = u
                .iter()
                .fold(0.0f64, |a, &b| if b.abs() > a.abs() { b } else { a });
            let sgn = if big < 0.0 { -w } else { w };
            proj.extend(u.iter().map(|&e| (e * sgn) as f32));
        }
        // Fewer components than asked (rank-limited Gram path): pad with zero rows.
        proj.resize(dims * dim_in, 0.0);
        Ok(Self {
            dim_in,
            dims,
            mean: mean.iter().map(|&m| m as f32).collect(),
            proj,
        })
    }

    /// The identity (for descriptors that are already compact).
    pub fn identity(dims: usize) -> Self {
        let mut proj = vec![0f32; dims * dims];
        (0..dims).for_each(|i| proj[i * dims + i] = 1.0);
        Self {
            dim_in: dims,
            dims,
            mean: vec![0.0; dims],
            proj,
        }
    }

    /// Whitened, L2-normalised projection of `x` into `out` (`dims` long); false when `x` has the
    /// wrong length or projects to zero or non-finite values.
    pub fn apply(&self, x: &[f32], out: &mut [f32]) -> bool {
        if x.len() != self.dim_in || out.len() != self.dims {
            return false;
        }
        let c: Vec<f32> = x.iter().zip(&self.mean).map(|(a, m)| a - m).collect();
        for (o, row) in out.iter_mut().zip(self.proj.chunks_exact(self.dim_in)) {
            *o = dot(row, &c);
        }
        normalise(out)
    }
}

pub(super) fn normalise(v: &mut [f32]) -> bool {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if !n.is_finite() || n <= 1e-12 {
        return false;
    }
    v.iter_mut().for_each(|x| *x /= n);
    true
}

/// f32 inner product with 8 independent accumulators (vectorises; a plain `zip().sum()` is one
/// dependent chain of scalar adds, since float addition may not be reordered).
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Inner product of two int8 codes (exact, in i32). On x86-64 with AVX2 (checked at run time)
/// the same loop compiled for AVX2: the baseline SSE2 has no cheap int8 widening, and the scan
/// of the codes is where retrieval spends its time. Other targets (aarch64: NEON) use the
/// portable loop.
pub(super) fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
            // `dot_i8_avx2`.
            return unsafe { dot_i8_avx2(a, b) };
        }
    }
    dot_i8_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_i8_avx2(a: &[i8], b: &[i8]) -> i32 {
    dot_i8_portable(a, b)
}

#[inline(always)]
fn dot_i8_portable(a: &[i8], b: &[i8]) -> i32 {
    let mut acc = [0i32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: i32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| i32::from(x) * i32::from(y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..16 {
            acc[k] += i32::from(x[k]) * i32::from(y[k]);
        }
    }
    acc.iter().sum::<i32>() + tail
}

/// int8 code of a unit vector and its scale (`x ~ scale * code`).
pub(super) fn quantise(x: &[f32], code: &mut [i8]) -> f32 {
    let m = x.iter().fold(0f32, |a, &b| a.max(b.abs()));
    if m <= 0.0 || !m.is_finite() {
        code.iter_mut().for_each(|c| *c = 0);
        return 0.0;
    }
    for (c, &v) in code.iter_mut().zip(x) {
        *c = (v * 127.0 / m).round().clamp(-127.0, 127.0) as i8;
    }
    m / 127.0
}
