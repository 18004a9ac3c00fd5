//! Maps in the local ENU frame: a terrain height grid and an RGB texture grid with a validity mask.
//!
//! Both grids are north-up and axis-aligned with ENU. Cell (col, row) has its centre at
//! `x0 + (col + 0.5) * res`, `y0 + (row + 0.5) * res`; row 0 is the southern edge. Every map source
//! (GDAL rasters in any CRS, the synthetic demo area) produces a [`MapData`], and everything downstream
//! (pose grid, renderer) sees only this.

use crate::geodesy::EnuFrame;

/// A regular north-up grid of values over ENU metres.
#[derive(Debug, Clone)]
pub struct Grid<T> {
    pub x0: f64,
    pub y0: f64,
    pub res: f64,
    pub width: usize,
    pub height: usize,
    pub data: Vec<T>,
}

impl<T: Copy> Grid<T> {
    /// A grid filled with `fill`.
    pub fn new(x0: f64, y0: f64, res: f64, width: usize, height: usize, fill: T) -> Self {
        Self {
            x0,
            y0,
            res,
            width,
            height,
            data: vec![fill; width * height],
        }
    }

    /// The value at (col, row).
    #[inline]
    pub fn at(&self, col: usize, row: usize) -> T {
        self.data[row * self.width + col]
    }

    /// Centre of a cell in ENU metres.
    #[inline]
    pub fn centre(&self, col: usize, row: usize) -> (f64, f64) {
        (
            self.x0 + (col as f64 + 0.5) * self.res,
            self.y0 + (row as f64 + 0.5) * self.res,
        )
    }

    /// ENU extent (min_x, min_y, max_x, max_y) of the grid's cell edges.
    pub fn extent(&self) -> (f64, f64, f64, f64) {
        (
            self.x0,
            self.y0,
            self.x0 + self.width as f64 * self.res,
            self.y0 + self.height as f64 * self.res,
        )
    }

    /// Fractional cell coordinates of an ENU point, in the cell-centre convention.
    #[inline]
    pub fn frac(&self, x: f64, y: f64) -> (f64, f64) {
        (
            (x - self.x0) / self.res - 0.5,
            (y - self.y0) / self.res - 0.5,
        )
    }
}

impl Grid<f32> {
    /// Bilinear height; `None` outside the grid or next to a NaN (nodata) cell.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> Option<f64> {
        let (fc, fr) = self.frac(x, y);
        let (c0, r0) = (fc.floor(), fr.floor());
        if c0 < 0.0 || r0 < 0.0 || c0 + 1.0 >= self.width as f64 || r0 + 1.0 >= self.height as f64 {
            return None;
        }
        let (c, r) = (c0 as usize, r0 as usize);
        let (tx, ty) = (fc - c0, fr - r0);
        let v00 = self.at(c, r) as f64;
        let v10 = self.at(c + 1, r) as f64;
        let v01 = self.at(c, r + 1) as f64;
        let v11 = self.at(c + 1, r + 1) as f64;
        let v = (v00 * (1.0 - tx) + v10 * tx) * (1.0 - ty) + (v01 * (1.0 - tx) + v11 * tx) * ty;
        v.is_finite().then_some(v)
    }

    /// Minimum and maximum finite value.
    pub fn min_max(&self) -> Option<(f32, f32)> {
        let mut it = self.data.iter().copied().filter(|v| v.is_finite());
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
    }
}

/// `x.floor()` for |x| < 1e15 without a call into libm (x86-64's baseline has no rounding
/// instruction): truncation is exact there, and stepping down once for negative fractions gives
/// the floor, bit for bit (-0.0 aside, which compares equal).
#[inline(always)]
fn floor_exact(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

impl Grid<[u8; 4]> {
    /// Bilinear RGB (alpha 0 = masked); `None` outside the grid or next to a masked cell.
    #[inline(always)]
    pub fn sample_rgb(&self, x: f64, y: f64) -> Option<[f32; 3]> {
        let (fc, fr) = self.frac(x, y);
        if !(fc.abs() < 1e15 && fr.abs() < 1e15) {
            return None; // NaN, infinite or far outside: never inside the grid
        }
        let (c0, r0) = (floor_exact(fc), floor_exact(fr));
        if c0 < 0.0 || r0 < 0.0 || c0 + 1.0 >= self.width as f64 || r0 + 1.0 >= self.height as f64 {
            return None;
        }
        let (c, r) = (c0 as usize, r0 as usize);
        let (tx, ty) = ((fc - c0) as f32, (fr - r0) as f32);
        let p = [
            self.at(c, r),
            self.at(c + 1, r),
            self.at(c, r + 1),
            self.at(c + 1, r + 1),
        ];
        if p.iter().any(|q| q[3] == 0) {
            return None;
        }
        let w = [
            (1.0 - tx) * (1.0 - ty),
            tx * (1.0 - ty),
            (1.0 - tx) * ty,
            tx * ty,
        ];
        let mut out = [0f32; 3];
        for (q, wk) in p.iter().zip(w) {
            for k in 0..3 {
                out[k] += q[k] as f32 * wk;
            }
        }
        Some(out)
    }
}

/// A north-up RGB picture of the texture over an ENU box, at most `max_side` pixels on a side
/// (masked areas black). Returns the image and the box actually covered.
pub fn overview(
    map: &MapData,
    bbox: (f64, f64, f64, f64),
    max_side: usize,
) -> (crate::image::RgbImage, (f64, f64, f64, f64)) {
    let e = map.extent();
    let b = (
        bbox.0.max(e.0),
        bbox.1.max(e.1),
        bbox.2.min(e.2),
        bbox.3.min(e.3),
    );
    let (w_m, h_m) = ((b.2 - b.0).max(1.0), (b.3 - b.1).max(1.0));
    let px = (w_m.max(h_m) / max_side as f64).max(map.texture.res);
    let (w, h) = (
        ((w_m / px).round() as usize).max(1),
        ((h_m / px).round() as usize).max(1),
    );
    let mut data = vec![0u8; w * h * 3];
    for r in 0..h {
        for c in 0..w {
            let x = b.0 + (c as f64 + 0.5) * px;
            let y = b.3 - (r as f64 + 0.5) * px;
            if let Some(rgb) = map.texture.sample_rgb(x, y) {
                for k in 0..3 {
                    data[(r * w + c) * 3 + k] = rgb[k].round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    (
        crate::image::RgbImage {
            width: w,
            height: h,
            data,
        },
        (b.0, b.1, b.0 + w as f64 * px, b.1 + h as f64 * px),
    )
}

/// A map ready for rendering: terrain (surface model, NaN = nodata) and texture, in one ENU frame.
#[derive(Debug, Clone)]
pub struct MapData {
    pub frame: EnuFrame,
    pub terrain: Grid<f32>,
    pub texture: Grid<[u8; 4]>,
    /// Human-readable source description (file names or "synthetic seed N").
    pub source: String,
}

impl MapData {
    /// Area-averages the texture to about `res` metres (an integer factor of its resolution; a
    /// texture already that coarse is kept). Only pixels with alpha count; a block without any
    /// stays transparent.
    pub fn coarsen_texture(&mut self, res: f64) {
        let t = &self.texture;
        let k = (res / t.res).round() as usize;
        if k < 2 {
            return;
        }
        let (w, h) = (t.width / k, t.height / k);
        let mut out = Grid::new(t.x0, t.y0, t.res * k as f64, w.max(1), h.max(1), [0u8; 4]);
        for r in 0..out.height {
            for c in 0..out.width {
                let mut acc = [0u32; 3];
                let mut n = 0u32;
                for rr in r * k..((r + 1) * k).min(t.height) {
                    for cc in c * k..((c + 1) * k).min(t.width) {
                        let p = t.data[rr * t.width + cc];
                        if p[3] > 0 {
                            for i in 0..3 {
                                acc[i] += u32::from(p[i]);
                            }
                            n += 1;
                        }
                    }
                }
                if n * 2 >= (k * k) as u32 {
                    let v = |i: usize| ((acc[i] + n / 2) / n) as u8;
                    out.data[r * out.width + c] = [v(0), v(1), v(2), 255];
                }
            }
        }
        self.texture = out;
    }

    /// Ground resolution of the texture (m per pixel).
    pub fn texture_resolution_m(&self) -> f64 {
        self.texture.res
    }

    /// ENU extent covered by both terrain and texture.
    pub fn extent(&self) -> (f64, f64, f64, f64) {
        let a = self.terrain.extent();
        let b = self.texture.extent();
        (a.0.max(b.0), a.1.max(b.1), a.2.min(b.2), a.3.min(b.3))
    }

    /// Mean finite terrain height in a square window of half-size `radius` about (x, y);
    /// the ground reference for altitudes above ground.
    pub fn ground_height(&self, x: f64, y: f64, radius: f64) -> Option<f64> {
        let t = &self.terrain;
        let (fc, fr) = t.frac(x, y);
        let rc = (radius / t.res).ceil().max(0.0) as i64;
        let step = ((2 * rc + 1) / 32).max(1) as usize;
        let (mut sum, mut n) = (0.0, 0usize);
        for r in ((fr.round() as i64 - rc)..=(fr.round() as i64 + rc)).step_by(step) {
            for c in ((fc.round() as i64 - rc)..=(fc.round() as i64 + rc)).step_by(step) {
                if r < 0 || c < 0 || r as usize >= t.height || c as usize >= t.width {
                    continue;
                }
                let v = t.at(c as usize, r as usize);
                if v.is_finite() {
                    sum += v as f64;
                    n += 1;
                }
            }
        }
        (n > 0).then(|| sum / n as f64)
    }
}
