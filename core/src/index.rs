//! Retrieval that scales to large areas: global descriptors PCA-whitened (learned at build time) to a
//! few hundred dimensions, stored as int8 codes, and an inverted file (IVF) over them, all in one
//! memory-mapped file of the database (`index.bin`). The exact f32 scan stays the reference.
//!
//! Why an own IVF and not an HNSW crate: the index must be memory-mapped and opened in milliseconds
//! like the rest of the database (HNSW crates load their graph into the heap), built
//! deterministically so that sharded and single-process builds stay byte-identical (parallel HNSW
//! inserts are not), and restricted cheaply to a subset of views (the tracking prior). An IVF with
//! contiguous lists of int8 codes is all three; at 2 M views it needs a few per cent of the lists
//! per query (`perf/results/2026-12-15-retrieval.md`).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::Error;

const MAGIC: &[u8; 4] = b"GLIX";
const FORMAT_VERSION: u32 = 1;
const HEADER_BYTES: usize = 32;
/// Most views used to learn the PCA and the coarse centroids (evenly spaced over the database).
const LEARN_SAMPLE: usize = 20_000;
/// Most views the coarse centroids are learned from.
const IVF_SAMPLE: usize = 100_000;
/// k-means iterations of the coarse quantiser.
const KMEANS_ITERATIONS: usize = 16;

/// When a database gets an index, and its shape (area config `[index]`, recorded in the manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndexSettings {
    /// "auto" (when the database has at least `min_views` retrievable views), "always" or "never".
    pub build: String,
    /// Dimensions after PCA-whitening (at most the global descriptor's).
    pub dims: usize,
    /// The size from which "auto" builds an index: below it the exact scan is fast enough.
    pub min_views: usize,
    /// Inverted lists (0 = about the square root of the views).
    pub nlist: usize,
}

impl Default for IndexSettings {
    fn default() -> Self {
        Self {
            build: "auto".into(),
            dims: 256,
            min_views: 10_000,
            nlist: 0,
        }
    }
}

impl IndexSettings {
    /// Checks the values (used when an area config is read).
    pub fn validate(&self) -> Result<(), Error> {
        if !matches!(self.build.as_str(), "auto" | "always" | "never") {
            return Err(Error::Config(format!(
                "[index] build = '{}': use \"auto\", \"always\" or \"never\"",
                self.build
            )));
        }
        if !(8..=4096).contains(&self.dims) {
            return Err(Error::Config(format!(
                "[index] dims = {}: use 8 to 4096",
                self.dims
            )));
        }
        Ok(())
    }

    /// Whether a database with `views` retrievable views gets an index.
    pub fn wanted(&self, views: usize) -> bool {
        match self.build.as_str() {
            "always" => views > 0,
            "never" => false,
            _ => views >= self.min_views,
        }
    }
}

/// What an index holds (the manifest's record of `index.bin`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexLayout {
    pub dims: usize,
    pub nlist: usize,
    /// Indexed views (the retrievable ones).
    pub entries: usize,
    /// Lists searched per query by default.
    pub nprobe: usize,
}

/// Default lists probed: enough for recall@10 >= 0.95 of the exact scan of the codes on the
/// benchmark's clustered descriptors at 20 k - 2 M views (`bench-retrieval`).
pub fn default_nprobe(nlist: usize) -> usize {
    (nlist / 16).clamp(8, 256).min(nlist)
}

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

fn normalise(v: &mut [f32]) -> bool {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if !n.is_finite() || n <= 1e-12 {
        return false;
    }
    v.iter_mut().for_each(|x| *x /= n);
    true
}

/// f32 inner product with 8 independent accumulators (vectorises).
fn dot(a: &[f32], b: &[f32]) -> f32 {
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
fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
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
fn quantise(x: &[f32], code: &mut [i8]) -> f32 {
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

/// Rows per matrix product in the batched steps (fixed, so results do not depend on threads).
const BATCH: usize = 2048;

/// For every row of `data` (`dims` wide) the row of `cent` with the largest inner product, by
/// blocked matrix products over fixed batches of rows (in parallel, deterministic).
fn assign(data: &[f32], cent: &[f32], dims: usize) -> Vec<usize> {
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
fn kmeans(data: &[f32], dims: usize, k: usize) -> Vec<f32> {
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

/// Builds `index.bin` from the database's global descriptors: `row(view)` gives view `view`'s
/// descriptor, `views` the ones to index (the retrievable views, ascending). Returns the file's
/// bytes and its layout.
pub fn build<'a>(
    row: impl Fn(usize) -> &'a [f32] + Sync,
    dim_in: usize,
    total_views: usize,
    views: &[usize],
    settings: &IndexSettings,
    pca: Option<Pca>,
) -> Result<(Vec<u8>, IndexLayout), Error> {
    let n = views.len();
    if n == 0 {
        return Err(Error::Config("no retrievable views to index".into()));
    }
    let sample: Vec<usize> = if n <= LEARN_SAMPLE {
        views.to_vec()
    } else {
        (0..LEARN_SAMPLE)
            .map(|i| views[i * n / LEARN_SAMPLE])
            .collect()
    };
    let dims = settings
        .dims
        .min(dim_in)
        .min(sample.len().saturating_sub(1))
        .max(1);
    let pca = match pca {
        Some(p) => p,
        None => {
            let rows: Vec<&[f32]> = sample.iter().map(|&v| row(v)).collect();
            Pca::learn(&rows, dim_in, dims)?
        }
    };
    let dims = pca.dims;
    // Projection of a set of views, batched through matrix products: rows of `(x - mean) W^T`,
    // L2-normalised (a view that projects to nothing gets a zero vector).
    let project = |vs: &[usize]| -> Vec<f32> {
        let Ok(w) = ndarray::ArrayView2::from_shape((dims, pca.dim_in), &pca.proj) else {
            return vec![0.0; vs.len() * dims];
        };
        vs.par_chunks(BATCH)
            .flat_map_iter(|c| {
                let x: Vec<f32> = c
                    .iter()
                    .flat_map(|&v| row(v).iter().zip(&pca.mean).map(|(a, m)| a - m))
                    .collect();
                let mut y: Vec<f32> = ndarray::ArrayView2::from_shape((c.len(), pca.dim_in), &x)
                    .map(|x| x.dot(&w.t()).iter().copied().collect())
                    .unwrap_or_else(|_| vec![0.0; c.len() * dims]);
                for r in y.chunks_exact_mut(dims) {
                    if !normalise(r) {
                        r.iter_mut().for_each(|v| *v = 0.0);
                    }
                }
                y
            })
            .collect()
    };
    let nlist = if settings.nlist > 0 {
        settings.nlist
    } else {
        ((n as f64).sqrt().round() as usize).max(1)
    }
    .min(n);
    // The coarse centroids learn from about 32 views per list (at most IVF_SAMPLE).
    let ivf_n = (32 * nlist).clamp(LEARN_SAMPLE, IVF_SAMPLE).min(n);
    let ivf_sample: Vec<usize> = (0..ivf_n).map(|i| views[i * n / ivf_n]).collect();
    let cent = kmeans(&project(&ivf_sample), dims, nlist);
    // Every indexed view: its code, scale and list (in batches, so memory stays bounded).
    let mut coded: Vec<(usize, f32, Vec<i8>)> = Vec::with_capacity(n);
    for vs in views.chunks(64 * BATCH) {
        let y = project(vs);
        let lists = assign(&y, &cent, dims);
        coded.extend(y.chunks_exact(dims).zip(lists).map(|(y, l)| {
            let mut code = vec![0i8; dims];
            let s = quantise(y, &mut code);
            (l, s, code)
        }));
    }
    let mut lists: Vec<Vec<usize>> = vec![Vec::new(); nlist];
    for (e, c) in coded.iter().enumerate() {
        lists[c.0].push(e);
    }
    let layout = IndexLayout {
        dims,
        nlist,
        entries: n,
        nprobe: default_nprobe(nlist),
    };
    let mut out = Vec::with_capacity(HEADER_BYTES + n * (dims + 12));
    out.extend_from_slice(MAGIC);
    for x in [
        FORMAT_VERSION,
        dim_in as u32,
        dims as u32,
        nlist as u32,
        n as u32,
        total_views as u32,
        layout.nprobe as u32,
    ] {
        out.extend_from_slice(&x.to_le_bytes());
    }
    let f32s = |out: &mut Vec<u8>, v: &[f32]| v.iter().for_each(|x| out.extend(x.to_le_bytes()));
    f32s(&mut out, &pca.mean);
    f32s(&mut out, &pca.proj);
    f32s(&mut out, &cent);
    let mut off = 0u32;
    out.extend(off.to_le_bytes());
    for l in &lists {
        off += l.len() as u32;
        out.extend(off.to_le_bytes());
    }
    let mut entry_of_view = vec![u32::MAX; total_views];
    let mut k = 0u32;
    for l in &lists {
        for &e in l {
            out.extend((views[e] as u32).to_le_bytes());
            if let Some(slot) = entry_of_view.get_mut(views[e]) {
                *slot = k;
            }
            k += 1;
        }
    }
    entry_of_view
        .iter()
        .for_each(|x| out.extend(x.to_le_bytes()));
    for l in &lists {
        for &e in l {
            out.extend(coded[e].1.to_le_bytes());
        }
    }
    for l in &lists {
        for &e in l {
            out.extend(coded[e].2.iter().map(|&c| c as u8));
        }
    }
    Ok((out, layout))
}

/// Bytes in 4-byte aligned memory, as a memory map gives them (for an index built in memory:
/// benchmarks, tests).
pub struct AlignedBytes {
    words: Vec<u32>,
    len: usize,
}

impl AlignedBytes {
    /// An aligned copy of `bytes`.
    pub fn copy_of(bytes: &[u8]) -> Self {
        let words = bytes
            .chunks(4)
            .map(|c| {
                let mut w = [0u8; 4];
                w[..c.len()].copy_from_slice(c);
                u32::from_le_bytes(w)
            })
            .collect();
        Self {
            words,
            len: bytes.len(),
        }
    }
}

impl AsRef<[u8]> for AlignedBytes {
    fn as_ref(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }
}

/// An index over the bytes of `index.bin` (a memory map), checked when opened.
pub struct CompactIndex<B: AsRef<[u8]>> {
    bytes: B,
    dim_in: usize,
    dims: usize,
    nlist: usize,
    entries: usize,
    views: usize,
    nprobe: usize,
    // Byte offsets of the sections.
    mean: usize,
    proj: usize,
    cent: usize,
    offsets: usize,
    ids: usize,
    entry_of_view: usize,
    scales: usize,
    codes: usize,
}

fn bad(msg: impl Into<String>) -> Error {
    Error::Config(format!("index.bin: {}", msg.into()))
}

impl<B: AsRef<[u8]> + Sync> CompactIndex<B> {
    /// Checks the header, the section sizes against the file, and the list offsets.
    pub fn open(bytes: B, views: usize) -> Result<Self, Error> {
        let b = bytes.as_ref();
        if b.len() < HEADER_BYTES || &b[..4] != MAGIC {
            return Err(bad("not an index file"));
        }
        if !(b.as_ptr() as usize).is_multiple_of(4) {
            return Err(bad("not 4-byte aligned in memory"));
        }
        let u = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as usize;
        if u(4) != FORMAT_VERSION as usize {
            return Err(bad(format!("format version {}", u(4))));
        }
        let (dim_in, dims, nlist, entries, nviews, nprobe) =
            (u(8), u(12), u(16), u(20), u(24), u(28));
        if nviews != views || dims == 0 || nlist == 0 || entries > views || dim_in == 0 {
            return Err(bad(format!(
                "made for {nviews} views ({dims} dims, {nlist} lists, {entries} entries), the database has {views}"
            )));
        }
        let mean = HEADER_BYTES;
        let proj = mean + dim_in * 4;
        let cent = proj + dims * dim_in * 4;
        let offsets = cent + nlist * dims * 4;
        let ids = offsets + (nlist + 1) * 4;
        let entry_of_view = ids + entries * 4;
        let scales = entry_of_view + views * 4;
        let codes = scales + entries * 4;
        let end = codes + entries * dims;
        if b.len() != end {
            return Err(bad(format!("{} bytes, {end} expected", b.len())));
        }
        let this = Self {
            bytes,
            dim_in,
            dims,
            nlist,
            entries,
            views,
            nprobe: nprobe.clamp(1, nlist),
            mean,
            proj,
            cent,
            offsets,
            ids,
            entry_of_view,
            scales,
            codes,
        };
        let offs = this.u32s(this.offsets, nlist + 1);
        if offs[0] != 0 || offs[nlist] as usize != entries || offs.windows(2).any(|w| w[0] > w[1]) {
            return Err(bad("list offsets are not ascending to the entry count"));
        }
        if this
            .u32s(this.ids, entries)
            .iter()
            .any(|&v| v as usize >= views)
            || this
                .u32s(this.entry_of_view, views)
                .iter()
                .any(|&e| e != u32::MAX && e as usize >= entries)
        {
            return Err(bad("a view id or entry is out of range"));
        }
        if this
            .f32s(this.mean, dim_in + dims * dim_in + nlist * dims)
            .iter()
            .any(|x| !x.is_finite())
            || this
                .f32s(this.scales, entries)
                .iter()
                .any(|x| !x.is_finite())
        {
            return Err(bad("non-finite values"));
        }
        Ok(this)
    }

    fn f32s(&self, at: usize, n: usize) -> &[f32] {
        bytemuck::cast_slice(&self.bytes.as_ref()[at..at + n * 4])
    }

    fn u32s(&self, at: usize, n: usize) -> &[u32] {
        bytemuck::cast_slice(&self.bytes.as_ref()[at..at + n * 4])
    }

    fn code(&self, e: usize) -> &[i8] {
        bytemuck::cast_slice(&self.bytes.as_ref()[self.codes + e * self.dims..][..self.dims])
    }

    /// The layout recorded in the file.
    pub fn layout(&self) -> IndexLayout {
        IndexLayout {
            dims: self.dims,
            nlist: self.nlist,
            entries: self.entries,
            nprobe: self.nprobe,
        }
    }

    /// The whitening of this index.
    pub fn pca(&self) -> Pca {
        Pca {
            dim_in: self.dim_in,
            dims: self.dims,
            mean: self.f32s(self.mean, self.dim_in).to_vec(),
            proj: self.f32s(self.proj, self.dims * self.dim_in).to_vec(),
        }
    }

    /// The compact query of a global descriptor (`None` if it has the wrong length or is empty).
    pub fn project(&self, global: &[f32]) -> Option<Vec<f32>> {
        if global.len() != self.dim_in {
            return None;
        }
        let mean = self.f32s(self.mean, self.dim_in);
        let proj = self.f32s(self.proj, self.dims * self.dim_in);
        let c: Vec<f32> = global.iter().zip(mean).map(|(a, m)| a - m).collect();
        let mut y: Vec<f32> = proj.chunks_exact(self.dim_in).map(|r| dot(r, &c)).collect();
        normalise(&mut y).then_some(y)
    }

    /// Approximate inner product of a quantised query (`q` = `scale` x code) with entry `e`.
    fn score(&self, q: &[i8], scale: f32, e: usize) -> f32 {
        self.f32s(self.scales, self.entries)[e] * scale * dot_i8(q, self.code(e)) as f32
    }

    /// The `nprobe` lists (0 = the index's default) whose centroids are nearest to `q`, nearest
    /// first, as `(list, similarity)`.
    fn probe(&self, q: &[f32], nprobe: usize) -> Vec<(usize, f32)> {
        let cent = self.f32s(self.cent, self.nlist * self.dims);
        let mut lists: Vec<(usize, f32)> = cent
            .chunks_exact(self.dims)
            .enumerate()
            .map(|(i, c)| (i, dot(c, q)))
            .collect();
        let p = if nprobe == 0 { self.nprobe } else { nprobe }.min(self.nlist);
        top(&mut lists, p);
        lists
    }

    /// Top `n` views by approximate inner product, probing the `nprobe` nearest lists (0 = the
    /// index's default), most similar first, as `(view, similarity)`.
    pub fn search(&self, q: &[f32], n: usize, nprobe: usize) -> Vec<(usize, f32)> {
        if q.len() != self.dims || n == 0 {
            return Vec::new();
        }
        let lists = self.probe(q, nprobe);
        let mut qc = vec![0i8; self.dims];
        let qs = quantise(q, &mut qc);
        let offs = self.u32s(self.offsets, self.nlist + 1);
        let ranges: Vec<std::ops::Range<usize>> = lists
            .iter()
            .map(|&(l, _)| offs[l] as usize..offs[l + 1] as usize)
            .collect();
        // Each list keeps its own best n (no buffer of every scanned entry), then they are merged.
        let mut hits: Vec<(usize, f32)> = ranges
            .par_iter()
            .map(|r| {
                let mut best = Vec::with_capacity(n + 1);
                for e in r.clone() {
                    keep_best(&mut best, n, (e, self.score(&qc, qs, e)));
                }
                best
            })
            .reduce(Vec::new, |mut a, b| {
                for h in b {
                    keep_best(&mut a, n, h);
                }
                a
            });
        top(&mut hits, n);
        let ids = self.u32s(self.ids, self.entries);
        hits.into_iter()
            .map(|(e, s)| (ids[e] as usize, s))
            .collect()
    }

    /// Top `n` by the exact scan of every code (`subset`: only those views); the reference for
    /// [`CompactIndex::search`] and the search inside a tracking prior.
    pub fn search_exact(&self, q: &[f32], n: usize, subset: Option<&[usize]>) -> Vec<(usize, f32)> {
        if q.len() != self.dims || n == 0 {
            return Vec::new();
        }
        let ids = self.u32s(self.ids, self.entries);
        let mut qc = vec![0i8; self.dims];
        let qs = quantise(q, &mut qc);
        let mut hits: Vec<(usize, f32)> = match subset {
            None => (0..self.entries)
                .into_par_iter()
                .with_min_len(4096)
                .fold(Vec::new, |mut b, e| {
                    keep_best(&mut b, n, (ids[e] as usize, self.score(&qc, qs, e)));
                    b
                })
                .reduce(Vec::new, |mut a, b| {
                    for h in b {
                        keep_best(&mut a, n, h);
                    }
                    a
                }),
            Some(s) => {
                let eov = self.u32s(self.entry_of_view, self.views);
                s.iter()
                    .filter_map(|&v| eov.get(v).copied().filter(|&e| e != u32::MAX))
                    .map(|e| (ids[e as usize] as usize, self.score(&qc, qs, e as usize)))
                    .collect()
            }
        };
        top(&mut hits, n);
        hits
    }

    /// Entries in each inverted list (balance diagnostics).
    pub fn list_sizes(&self) -> Vec<usize> {
        self.u32s(self.offsets, self.nlist + 1)
            .windows(2)
            .map(|w| (w[1] - w[0]) as usize)
            .collect()
    }

    /// Entries a search with `nprobe` lists scans for the compact query `q`.
    pub fn scanned(&self, q: &[f32], nprobe: usize) -> usize {
        let lists = self.probe(q, nprobe);
        let sizes = self.list_sizes();
        lists.iter().map(|&(l, _)| sizes[l]).sum()
    }

    /// Bytes of the index per indexed view.
    pub fn bytes_per_view(&self) -> f64 {
        self.bytes.as_ref().len() as f64 / self.entries.max(1) as f64
    }
}

/// Adds `h` to `best` (at most `n`, highest score first, ties by lower entry) if it belongs there.
fn keep_best(best: &mut Vec<(usize, f32)>, n: usize, h: (usize, f32)) {
    let before = |a: &(usize, f32), b: &(usize, f32)| a.1 > b.1 || (a.1 == b.1 && a.0 < b.0);
    if best.len() == n && !best.last().is_some_and(|l| before(&h, l)) {
        return;
    }
    if h.1.is_nan() {
        return;
    }
    let at = best.partition_point(|x| before(x, &h));
    best.insert(at, h);
    best.truncate(n);
}

/// Keeps the `n` highest scores, highest first (NaN last).
fn top(v: &mut Vec<(usize, f32)>, n: usize) {
    let order = |a: &(usize, f32), b: &(usize, f32)| {
        let (x, y) = (a.1, b.1);
        y.total_cmp(&x).then(a.0.cmp(&b.0))
    };
    v.iter_mut()
        .filter(|x| x.1.is_nan())
        .for_each(|x| x.1 = f32::NEG_INFINITY);
    if n < v.len() {
        v.select_nth_unstable_by(n, order);
        v.truncate(n);
    }
    v.sort_by(order);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rnd(s: &mut u64) -> f32 {
        *s ^= *s << 13;
        *s ^= *s >> 7;
        *s ^= *s << 17;
        (*s % 20_001) as f32 / 10_000.0 - 1.0
    }

    /// Clustered unit vectors: `n` views around `n / 20` places.
    fn clustered(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        let places: Vec<f32> = (0..(n / 20).max(1) * dim).map(|_| rnd(&mut s)).collect();
        let mut out = Vec::with_capacity(n * dim);
        for i in 0..n {
            let p = &places[(i % (n / 20).max(1)) * dim..][..dim];
            let mut v: Vec<f32> = p.iter().map(|&x| x + 0.6 * rnd(&mut s)).collect();
            normalise(&mut v);
            out.extend(v);
        }
        out
    }

    #[test]
    fn fewer_rows_than_dimensions_whiten_the_same_way() {
        // 40 rows in 64 dimensions (the Gram path) against the same rows padded to fewer
        // dimensions than rows (the covariance path): the same projections up to sign.
        let (n, d, k) = (40, 64, 8);
        let mut s = 9u64;
        let basis: Vec<f32> = (0..k * d).map(|_| rnd(&mut s)).collect();
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| {
                let z: Vec<f32> = (0..k).map(|i| rnd(&mut s) * (k - i) as f32).collect();
                (0..d)
                    .map(|j| {
                        (0..k).map(|i| z[i] * basis[i * d + j]).sum::<f32>() + 0.01 * rnd(&mut s)
                    })
                    .collect()
            })
            .collect();
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        let gram = Pca::learn(&refs, d, 4).expect("gram path");
        // The covariance path on the same data: more rows than dimensions by repeating them.
        let twice: Vec<&[f32]> = refs.iter().chain(refs.iter()).copied().collect();
        let twice: Vec<&[f32]> = twice.iter().chain(twice.iter()).copied().collect();
        assert!(twice.len() > d);
        let cov = Pca::learn(&twice, d, 4).expect("covariance path");
        let (mut a, mut b) = (vec![0f32; 4], vec![0f32; 4]);
        for r in &rows {
            assert!(gram.apply(r, &mut a) && cov.apply(r, &mut b));
            for i in 0..4 {
                assert!((a[i].abs() - b[i].abs()).abs() < 2e-2, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn int8_dot_is_exact() {
        let mut s = 17u64;
        for len in [0, 5, 16, 33, 256] {
            let a: Vec<i8> = (0..len).map(|_| (rnd(&mut s) * 127.0) as i8).collect();
            let b: Vec<i8> = (0..len).map(|_| (rnd(&mut s) * 127.0) as i8).collect();
            let want: i32 = a
                .iter()
                .zip(&b)
                .map(|(&x, &y)| i32::from(x) * i32::from(y))
                .sum();
            assert_eq!(dot_i8(&a, &b), want, "length {len}");
        }
    }

    #[test]
    fn whitening_decorrelates_and_normalises() {
        let (n, d) = (400, 12);
        let mut s = 5u64;
        // Correlated data: x = A z.
        let a: Vec<f32> = (0..d * d).map(|_| rnd(&mut s)).collect();
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| {
                let z: Vec<f32> = (0..d).map(|_| rnd(&mut s)).collect();
                (0..d)
                    .map(|i| dot(&a[i * d..(i + 1) * d], &z) + 3.0)
                    .collect()
            })
            .collect();
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        let pca = Pca::learn(&refs, d, 6).expect("pca");
        // Without the final normalisation, whitened components have unit variance and no correlation.
        let c = pca.proj.chunks_exact(d).collect::<Vec<_>>();
        let y: Vec<Vec<f32>> = rows
            .iter()
            .map(|r| {
                let x: Vec<f32> = r.iter().zip(&pca.mean).map(|(a, m)| a - m).collect();
                c.iter().map(|w| dot(w, &x)).collect()
            })
            .collect();
        for i in 0..6 {
            for j in 0..6 {
                let cov = y.iter().map(|v| v[i] * v[j]).sum::<f32>() / (n - 1) as f32;
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((cov - want).abs() < 0.05, "cov[{i}][{j}] = {cov}");
            }
        }
        let mut out = vec![0f32; 6];
        assert!(pca.apply(&rows[0], &mut out));
        assert!((out.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
        assert!(!pca.apply(&rows[0][..5], &mut out), "wrong length refused");
    }

    #[test]
    fn ivf_finds_what_the_exact_scan_finds_and_checks_its_file() {
        let (n, d) = (3000, 32);
        let data = clustered(n, d, 11);
        let views: Vec<usize> = (0..n).filter(|v| v % 7 != 3).collect(); // some not retrievable
        let settings = IndexSettings {
            build: "always".into(),
            dims: d,
            ..Default::default()
        };
        let (bytes, layout) = build(
            |v| &data[v * d..(v + 1) * d],
            d,
            n,
            &views,
            &settings,
            Some(Pca::identity(d)),
        )
        .expect("build");
        let buf = AlignedBytes::copy_of(&bytes);
        let aligned: &[u8] = buf.as_ref();
        let idx = CompactIndex::open(aligned, n).expect("open");
        assert_eq!(idx.layout(), layout);
        let mut s = 3u64;
        let (mut found, mut total) = (0, 0);
        for t in 0..50 {
            let v = views[t * 37 % views.len()];
            let mut q: Vec<f32> = data[v * d..(v + 1) * d]
                .iter()
                .map(|&x| x + 0.1 * rnd(&mut s))
                .collect();
            normalise(&mut q);
            let exact = idx.search_exact(&q, 10, None);
            assert!(
                exact.iter().all(|(v, _)| v % 7 != 3),
                "excluded views never returned"
            );
            let approx = idx.search(&q, 10, 0);
            total += exact.len();
            found += approx
                .iter()
                .filter(|a| exact.iter().any(|e| e.0 == a.0))
                .count();
            // Restricted to a subset: only those views.
            let subset: Vec<usize> = (0..n).filter(|x| x % 2 == 0).collect();
            let sub = idx.search_exact(&q, 5, Some(&subset));
            assert!(sub.iter().all(|(x, _)| x % 2 == 0 && x % 7 != 3));
        }
        let recall = found as f64 / total as f64;
        assert!(
            recall >= 0.9,
            "recall@10 of the IVF against the exact scan: {recall}"
        );
        // Every file defect is refused.
        assert!(CompactIndex::open(&aligned[..aligned.len() - 4], n).is_err());
        assert!(CompactIndex::open(aligned, n + 1).is_err());
        let mut broken = aligned.to_vec();
        broken[4] = 9;
        assert!(CompactIndex::open(broken.as_slice(), n).is_err());
    }
}
