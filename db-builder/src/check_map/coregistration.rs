//! The ortho's offset against the surface model: the ortho's brightness edges correlated with the
//! surface model's height edges over a widening search, with its 1-sigma from a bootstrap over
//! tiles of the area and a test against no shift.

use geoloc_core::map::MapData;
use serde::Serialize;

/// The ortho's offset against the surface model, from edge correlation.
#[derive(Debug, Clone, Serialize)]
pub struct Coregistration {
    /// Where the ortho's content lies relative to the surface model's (m, east and north): the
    /// correction is `[map] ortho_shift_m` = the negative.
    pub shift_m: [f64; 2],
    /// Normalised correlation of the edge maps at the best shift and at no shift.
    pub peak: f64,
    pub at_zero: f64,
    /// The grid the correlation ran on (m per cell) and the search radius (m), widened from
    /// max(8 m, 8 cells) up to 24 m while the peak lay on the window's edge.
    pub cell_m: f64,
    pub searched_m: f64,
    /// The peak still lay on the window's edge at the widest search: not a measurement.
    pub at_limit: bool,
    /// The estimate's 1-sigma (m, east and north): the spread of the estimate over tiles of the
    /// area drawn with replacement (a bootstrap, `COREG_DRAWS` draws of `COREG_TILES`^2 tiles).
    pub sigma_m: [f64; 2],
    /// The bootstrap's estimates (m).
    #[serde(skip)]
    pub draws_m: Vec<[f64; 2]>,
    /// The share of the draws whose best shift correlates better than no shift.
    pub beats_unshifted: f64,
}

/// The whole report.
/// Sobel gradient magnitude of a grid (NaN where any neighbour is NaN).
fn gradient(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    let mut g = vec![f64::NAN; w * h];
    for r in 1..h.saturating_sub(1) {
        for c in 1..w.saturating_sub(1) {
            let a = |dc: isize, dr: isize| {
                v[(r as isize + dr) as usize * w + (c as isize + dc) as usize]
            };
            let gx = (a(1, -1) + 2.0 * a(1, 0) + a(1, 1)) - (a(-1, -1) + 2.0 * a(-1, 0) + a(-1, 1));
            let gy = (a(-1, 1) + 2.0 * a(0, 1) + a(1, 1)) - (a(-1, -1) + 2.0 * a(0, -1) + a(1, -1));
            g[r * w + c] = gx.hypot(gy);
        }
    }
    g
}

/// Two passes of a 5 x 5 box mean (NaN cells left out; NaN where a window has none).
fn smooth(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    let mut cur = v.to_vec();
    for _ in 0..2 {
        let mut next = vec![f64::NAN; w * h];
        for r in 0..h {
            for c in 0..w {
                let (mut acc, mut n) = (0.0, 0);
                for rr in r.saturating_sub(2)..(r + 3).min(h) {
                    for cc in c.saturating_sub(2)..(c + 3).min(w) {
                        let x = cur[rr * w + cc];
                        if x.is_finite() {
                            acc += x;
                            n += 1;
                        }
                    }
                }
                if n > 0 && cur[r * w + c].is_finite() {
                    next[r * w + c] = acc / n as f64;
                }
            }
        }
        cur = next;
    }
    cur
}

/// The value minus its mean over a 31 x 31 window: edges of objects rather than the terrain's slope
/// (a hillside has a strong height gradient everywhere and no edge in the ortho).
fn high_pass(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    // Summed-area tables of the finite values and of their count.
    let mut sum = vec![0.0; (w + 1) * (h + 1)];
    let mut cnt = vec![0.0; (w + 1) * (h + 1)];
    for r in 0..h {
        for c in 0..w {
            let x = v[r * w + c];
            let (a, n) = if x.is_finite() { (x, 1.0) } else { (0.0, 0.0) };
            let i = (r + 1) * (w + 1) + c + 1;
            sum[i] = a + sum[i - 1] + sum[i - (w + 1)] - sum[i - (w + 1) - 1];
            cnt[i] = n + cnt[i - 1] + cnt[i - (w + 1)] - cnt[i - (w + 1) - 1];
        }
    }
    let rect = |t: &[f64], r0: usize, c0: usize, r1: usize, c1: usize| {
        t[r1 * (w + 1) + c1] - t[r0 * (w + 1) + c1] - t[r1 * (w + 1) + c0] + t[r0 * (w + 1) + c0]
    };
    let mut out = vec![f64::NAN; w * h];
    for r in 0..h {
        for c in 0..w {
            let x = v[r * w + c];
            if !x.is_finite() {
                continue;
            }
            let (r0, r1) = (r.saturating_sub(15), (r + 16).min(h));
            let (c0, c1) = (c.saturating_sub(15), (c + 16).min(w));
            let n = rect(&cnt, r0, c0, r1, c1);
            if n > 0.0 {
                out[r * w + c] = x - rect(&sum, r0, c0, r1, c1) / n;
            }
        }
    }
    out
}

/// Edge correlation from which the co-registration estimate is trusted (a normalised correlation: 0 for
/// unrelated edge maps, 1 for identical ones).
pub(super) const COREG_TRUSTED: f64 = 0.15;

/// Largest side of the correlation grid (cells): a crop about the map's centre beyond it.
pub(super) const COREG_MAX_CELLS: usize = 384;

/// The ortho's shift against the surface model: brightness edges of the ortho (averaged onto a grid
/// of the surface model's cells, or of two ortho pixels when finer) against the surface model's
/// height edges, normalised cross-correlation over integer shifts up to max(8 m, 8 cells), refined
/// to a fraction of a cell by a parabola through the peak's neighbours.
pub fn coregistration(map: &MapData) -> Option<Coregistration> {
    let (x0, y0, x1, y1) = map.extent();
    let cell = map.terrain.res.max(2.0 * map.texture.res);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let w = (((x1 - x0) / cell) as usize).min(COREG_MAX_CELLS);
    let h = (((y1 - y0) / cell) as usize).min(COREG_MAX_CELLS);
    let rad = ((8.0 / cell).ceil() as usize).max(8).min(w.min(h) / 4);
    if w < 4 * rad || h < 4 * rad || rad < 2 {
        return None;
    }
    let (gx0, gy0) = (cx - w as f64 * cell / 2.0, cy - h as f64 * cell / 2.0);
    // Brightness per cell: the mean of a k x k lattice of texture samples inside it.
    let k = ((cell / map.texture.res).round() as usize).clamp(1, 6);
    let mut lum = vec![f64::NAN; w * h];
    let mut hgt = vec![f64::NAN; w * h];
    for r in 0..h {
        for c in 0..w {
            let (x, y) = (gx0 + (c as f64 + 0.5) * cell, gy0 + (r as f64 + 0.5) * cell);
            hgt[r * w + c] = map.terrain.sample(x, y).unwrap_or(f64::NAN);
            let (mut acc, mut n) = (0.0, 0);
            for i in 0..k {
                for j in 0..k {
                    let sx = x + ((i as f64 + 0.5) / k as f64 - 0.5) * cell;
                    let sy = y + ((j as f64 + 0.5) / k as f64 - 0.5) * cell;
                    if let Some(p) = map.texture.sample_rgb(sx, sy) {
                        acc += 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64;
                        n += 1;
                    }
                }
            }
            if n * 2 >= k * k {
                lum[r * w + c] = acc / n as f64;
            }
        }
    }
    // Edges at the scale the surface model resolves: both edge maps smoothed over about two cells
    // (a photogrammetric or gridded LiDAR surface blurs roofs and trees over a few cells, while
    // the ortho's edges are sharp and also hold texture).
    let ga = high_pass(&smooth(&gradient(&lum, w, h), w, h), w, h);
    let gb = high_pass(&smooth(&gradient(&hgt, w, h), w, h), w, h);
    // The correlation is summed per tile (COREG_TILES x COREG_TILES over the grid), so that the
    // estimate can be repeated on tiles drawn with replacement (a bootstrap): its spread is the
    // estimate's uncertainty, measured from the rasters themselves.
    let rmax = ((24.0 / cell).ceil() as usize).max(rad).min(w.min(h) / 4);
    let mut rad = rad;
    loop {
        let est = estimate_at(&ga, &gb, w, h, rad)?;
        let (_, bx, by) = est.peak.0;
        let on_edge = bx.unsigned_abs() == rad || by.unsigned_abs() == rad;
        if on_edge && rad < rmax {
            rad = (2 * rad).min(rmax); // a peak on the window's edge: look farther
            continue;
        }
        return Some(est.finish(cell, rad, on_edge));
    }
}

/// A correlation peak: (correlation, dx, dy) of the best integer shift, the refined shift (cells),
/// and the correlation at no shift.
type Peak = ((f64, isize, isize), [f64; 2], f64);

/// Tiles per side of the correlation grid for the bootstrap.
pub(super) const COREG_TILES: usize = 4;
/// Bootstrap draws of the tiles.
pub(super) const COREG_DRAWS: usize = 200;

/// Correlation moments (n, sum a, sum b, sum aa, sum bb, sum ab) of each tile at each shift.
struct TileMoments {
    rad: usize,
    /// `[shift][tile]`, shift index `(dy + rad) * (2 rad + 1) + dx + rad`.
    m: Vec<[[f64; 6]; COREG_TILES * COREG_TILES]>,
    /// The peak over all tiles.
    peak: Peak,
}

fn ncc_of(m: &[f64; 6]) -> Option<f64> {
    let [n, sa, sb, saa, sbb, sab] = *m;
    if n < 100.0 {
        return None;
    }
    let va = saa - sa * sa / n;
    let vb = sbb - sb * sb / n;
    (va > 0.0 && vb > 0.0).then(|| (sab - sa * sb / n) / (va * vb).sqrt())
}

/// The moments of the ortho's edges `ga` shifted by up to `rad` cells against the surface
/// model's `gb`, per tile.
fn estimate_at(ga: &[f64], gb: &[f64], w: usize, h: usize, rad: usize) -> Option<TileMoments> {
    let ri = rad as isize;
    let side = 2 * rad + 1;
    let (iw, ih) = (w - 2 * rad, h - 2 * rad);
    let mut m = vec![[[0.0; 6]; COREG_TILES * COREG_TILES]; side * side];
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let acc = &mut m[((dy + ri) as usize) * side + (dx + ri) as usize];
            for r in ri..(h as isize - ri) {
                let ty = ((r - ri) as usize * COREG_TILES / ih).min(COREG_TILES - 1);
                for c in ri..(w as isize - ri) {
                    let a = ga[((r + dy) * w as isize + c + dx) as usize];
                    let b = gb[(r * w as isize + c) as usize];
                    if a.is_finite() && b.is_finite() {
                        let tx = ((c - ri) as usize * COREG_TILES / iw).min(COREG_TILES - 1);
                        let t = &mut acc[ty * COREG_TILES + tx];
                        t[0] += 1.0;
                        t[1] += a;
                        t[2] += b;
                        t[3] += a * a;
                        t[4] += b * b;
                        t[5] += a * b;
                    }
                }
            }
        }
    }
    let mut tm = TileMoments {
        rad,
        m,
        peak: ((f64::MIN, 0, 0), [0.0; 2], f64::NAN),
    };
    let all: Vec<usize> = (0..COREG_TILES * COREG_TILES).collect();
    tm.peak = tm.peak(&all)?;
    Some(tm)
}

impl TileMoments {
    /// The correlation at every shift over the tiles `tiles` (a tile may repeat).
    fn table(&self, tiles: &[usize]) -> Vec<f64> {
        self.m
            .iter()
            .map(|per| {
                let mut s = [0.0; 6];
                for &t in tiles {
                    for k in 0..6 {
                        s[k] += per[t][k];
                    }
                }
                ncc_of(&s).unwrap_or(f64::NAN)
            })
            .collect()
    }

    /// The best integer shift over `tiles` and its sub-cell refinement (cells).
    fn peak(&self, tiles: &[usize]) -> Option<Peak> {
        let table = self.table(tiles);
        let (ri, side) = (self.rad as isize, 2 * self.rad + 1);
        let at = |dx: isize, dy: isize| -> f64 {
            if dx.abs() > ri || dy.abs() > ri {
                return f64::NAN;
            }
            table[((dy + ri) as usize) * side + (dx + ri) as usize]
        };
        let mut best = (f64::MIN, 0isize, 0isize);
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                let v = at(dx, dy);
                if v.is_finite() && v > best.0 {
                    best = (v, dx, dy);
                }
            }
        }
        if best.0 == f64::MIN {
            return None;
        }
        let refine = |m: f64, z: f64, p: f64| -> f64 {
            let d = m - 2.0 * z + p;
            if d.is_finite() && d < 0.0 {
                (0.5 * (m - p) / d).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        };
        let (v, bx, by) = best;
        let fx = bx as f64 + refine(at(bx - 1, by), v, at(bx + 1, by));
        let fy = by as f64 + refine(at(bx, by - 1), v, at(bx, by + 1));
        Some((best, [fx, fy], at(0, 0)))
    }

    /// The estimate over all tiles, and its bootstrap over the tiles (seeded: the same rasters
    /// give the same report).
    fn finish(&self, cell: f64, rad: usize, at_limit: bool) -> Coregistration {
        let all: Vec<usize> = (0..COREG_TILES * COREG_TILES).collect();
        let ((v, _, _), f, zero) = self.peak;
        let mut rng = fastrand::Rng::with_seed(7);
        let mut draws: Vec<[f64; 2]> = Vec::with_capacity(COREG_DRAWS);
        let mut beats_zero = 0usize;
        for _ in 0..COREG_DRAWS {
            let pick: Vec<usize> = (0..all.len()).map(|_| rng.usize(0..all.len())).collect();
            if let Some(((bv, _, _), bf, bz)) = self.peak(&pick) {
                draws.push([bf[0] * cell, bf[1] * cell]);
                if bv > bz {
                    beats_zero += 1;
                }
            }
        }
        let n = draws.len().max(1) as f64;
        let mean = [
            draws.iter().map(|d| d[0]).sum::<f64>() / n,
            draws.iter().map(|d| d[1]).sum::<f64>() / n,
        ];
        let sd = [0, 1].map(|k| {
            (draws.iter().map(|d| (d[k] - mean[k]).powi(2)).sum::<f64>() / (n - 1.0).max(1.0))
                .sqrt()
        });
        Coregistration {
            shift_m: [f[0] * cell, f[1] * cell],
            sigma_m: sd,
            draws_m: draws,
            beats_unshifted: beats_zero as f64 / n,
            peak: v,
            at_zero: zero,
            cell_m: cell,
            searched_m: rad as f64 * cell,
            at_limit,
        }
    }
}

impl Coregistration {
    /// The share of the bootstrap's estimates farther than `tol` from no shift.
    pub fn share_beyond(&self, tol: f64) -> f64 {
        let n = self.draws_m.len().max(1) as f64;
        self.draws_m
            .iter()
            .filter(|d| d[0].hypot(d[1]) > tol)
            .count() as f64
            / n
    }
}
