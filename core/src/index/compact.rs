//! The memory-mapped index (`index.bin`): its header and sections checked on open, and the search
//! over the lists a query probes.

use rayon::prelude::*;

use crate::Error;

use super::pca::{dot, dot_i8, normalise, quantise, Pca};
use super::settings::IndexLayout;

pub(super) const MAGIC: &[u8; 4] = b"GLIX";
pub(super) const FORMAT_VERSION: u32 = 1;
pub(super) const HEADER_BYTES: usize = 32;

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
