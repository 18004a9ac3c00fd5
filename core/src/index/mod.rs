//! Retrieval that scales to large areas: global descriptors PCA-whitened (learned at build time) to a
//! few hundred dimensions, stored as int8 codes, and an inverted file (IVF) over them, all in one
//! memory-mapped file of the database (`index.bin`). The exact f32 scan stays the reference.
//! This file builds the index; `settings.rs` is what the area config and the manifest record,
//! `pca.rs` the whitening and the int8 codes, `kmeans.rs` the coarse quantiser, `compact.rs` the
//! memory-mapped reader and its search.
//!
//! Why an own IVF and not an HNSW crate: the index must be memory-mapped and opened in milliseconds
//! like the rest of the database (HNSW crates load their graph into the heap), built
//! deterministically so that sharded and single-process builds stay byte-identical (parallel HNSW
//! inserts are not), and restricted cheaply to a subset of views (the tracking prior). An IVF with
//! contiguous lists of int8 codes is all three; at 2 M views it needs a few per cent of the lists
//! per query (`perf/results/2026-12-15-retrieval.md`).

mod compact;
mod kmeans;
mod pca;
mod settings;

pub use compact::*;
pub(crate) use pca::dot;
pub use pca::Pca;
pub use settings::*;

use rayon::prelude::*;

use crate::Error;

use compact::{FORMAT_VERSION, HEADER_BYTES, MAGIC};
use kmeans::{assign, kmeans, BATCH};
use pca::{normalise, quantise};

/// Most views used to learn the PCA and the coarse centroids (evenly spaced over the database).
const LEARN_SAMPLE: usize = 20_000;
/// Most views the coarse centroids are learned from.
const IVF_SAMPLE: usize = 100_000;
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

#[cfg(test)]
mod tests {
    use super::pca::{dot, dot_i8};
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
            build: IndexBuild::Always,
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
