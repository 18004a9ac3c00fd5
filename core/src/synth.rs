//! The built-in synthetic demo area: deterministic from a seed, no input files.
//!
//! Rolling terrain, field parcels with different textures (crop rows, meadow, ploughed soil, orchards),
//! hedges, roads with lane markings, and buildings and trees that stand up in the surface model.

use rayon::prelude::*;

use crate::geodesy::{EnuFrame, Geodetic};
use crate::map::{Grid, MapData};

/// Parameters of the synthetic area.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthParams {
    pub seed: u64,
    /// Side of the square area (m), centred on the origin.
    pub size_m: f64,
    /// Texture cell size (m).
    pub texture_res: f64,
    /// Terrain cell size (m).
    pub terrain_res: f64,
    /// Geodetic origin of the area.
    pub origin: Geodetic,
}

impl Default for SynthParams {
    fn default() -> Self {
        Self {
            seed: 1,
            size_m: 700.0,
            texture_res: 0.3,
            terrain_res: 1.0,
            origin: Geodetic {
                lat_deg: 47.3769,
                lon_deg: 8.5417,
                alt_m: 0.0,
            },
        }
    }
}

#[inline]
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[inline]
fn hash2(seed: u64, i: i64, j: i64) -> u64 {
    mix(seed ^ mix((i as u64).wrapping_mul(0x1000_0000_01B3) ^ mix(j as u64)))
}

#[inline]
fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1] with unit wavelength.
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (xi, yi) = (x.floor(), y.floor());
    let (tx, ty) = (x - xi, y - yi);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (i, j) = (xi as i64, yi as i64);
    let v = |a, b| unit(hash2(seed, i + a, j + b));
    let a = v(0, 0) * (1.0 - sx) + v(1, 0) * sx;
    let b = v(0, 1) * (1.0 - sx) + v(1, 1) * sx;
    a * (1.0 - sy) + b * sy
}

fn fbm(seed: u64, x: f64, y: f64, wavelength: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0 / wavelength);
    for o in 0..octaves {
        sum += amp * value_noise(seed.wrapping_add(o as u64 * 7919), x * f, y * f);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

const PARCEL: f64 = 70.0;
const TREE_CELL: f64 = 12.0;

struct Surface {
    seed: u64,
    roads: Vec<(f64, f64, f64, f64)>, // point, direction (unit), for straight roads
}

#[derive(Clone, Copy)]
struct Sample {
    height: f64,
    rgb: [f64; 3],
}

impl Surface {
    fn new(seed: u64, size: f64) -> Self {
        let mut roads = Vec::new();
        for k in 0..4u64 {
            let h = mix(seed ^ (0xA0 + k));
            let ang = unit(h) * std::f64::consts::PI;
            let off = (unit(mix(h)) - 0.5) * size * 0.7;
            let (dx, dy) = (ang.cos(), ang.sin());
            roads.push((-dy * off, dx * off, dx, dy));
        }
        Self { seed, roads }
    }

    fn ground(&self, x: f64, y: f64) -> f64 {
        25.0 * fbm(self.seed ^ 1, x, y, 400.0, 3) + 4.0 * fbm(self.seed ^ 2, x, y, 90.0, 2)
    }

    /// Nearest and second-nearest parcel seeds: (parcel id hash, distance gap to the border).
    fn parcel(&self, x: f64, y: f64) -> (u64, f64) {
        let (ci, cj) = ((x / PARCEL).floor() as i64, (y / PARCEL).floor() as i64);
        let (mut best, mut second, mut id) = (f64::MAX, f64::MAX, 0u64);
        for di in -1..=1 {
            for dj in -1..=1 {
                let h = hash2(self.seed ^ 3, ci + di, cj + dj);
                let sx = ((ci + di) as f64 + 0.15 + 0.7 * unit(h)) * PARCEL;
                let sy = ((cj + dj) as f64 + 0.15 + 0.7 * unit(mix(h))) * PARCEL;
                let d = ((x - sx).powi(2) + (y - sy).powi(2)).sqrt();
                if d < best {
                    second = best;
                    best = d;
                    id = h;
                } else if d < second {
                    second = d;
                }
            }
        }
        (id, (second - best) / 2.0)
    }

    fn sample(&self, x: f64, y: f64) -> Sample {
        let ground = self.ground(x, y);
        let fine = value_noise(self.seed ^ 5, x * 2.2, y * 2.2) - 0.5;
        let mid = fbm(self.seed ^ 6, x, y, 6.0, 3) - 0.5;
        let (pid, border) = self.parcel(x, y);
        let kind = pid % 5;
        let ang = unit(mix(pid ^ 9)) * std::f64::consts::PI;
        let (ca, sa) = (ang.cos(), ang.sin());
        let u = x * ca + y * sa;
        let v = -x * sa + y * ca;
        let period = 1.5 + 3.0 * unit(mix(pid ^ 11));
        let tint = unit(mix(pid ^ 13));
        let mut rgb = match kind {
            0 => {
                // crop rows
                let s = (u / period * std::f64::consts::TAU).sin();
                let base = [90.0 + 60.0 * tint, 140.0 + 40.0 * tint, 60.0];
                base.map(|c| c * (0.75 + 0.25 * s))
            }
            1 => {
                // meadow
                let m = fbm(pid, x, y, 10.0, 3);
                [70.0 + 60.0 * m, 120.0 + 70.0 * m, 50.0 + 30.0 * m]
            }
            2 => {
                // ploughed soil
                let s = ((u / (period * 0.6)) * std::f64::consts::TAU).sin();
                [
                    120.0 + 30.0 * s + 30.0 * tint,
                    90.0 + 20.0 * s,
                    60.0 + 10.0 * s,
                ]
            }
            3 => {
                // orchard: dots on a lattice
                let (gu, gv) = ((u / 5.0).fract().abs() - 0.5, (v / 5.0).fract().abs() - 0.5);
                let dot = if gu * gu + gv * gv < 0.06 { 0.45 } else { 1.0 };
                [150.0 * dot, 170.0 * dot, 90.0 * dot]
            }
            _ => {
                // bare soil with patches
                let m = fbm(pid ^ 17, x, y, 25.0, 4);
                [170.0 + 50.0 * m, 150.0 + 40.0 * m, 110.0 + 30.0 * m]
            }
        };
        if border < 1.2 {
            rgb = [40.0, 70.0, 35.0]; // hedges
        }
        let mut height = ground;
        // Roads (and a dashed centre line).
        for &(px, py, dx, dy) in &self.roads {
            let (rx, ry) = (x - px, y - py);
            let along = rx * dx + ry * dy;
            let across = (-rx * dy + ry * dx).abs();
            if across < 4.0 {
                let dash = (along / 6.0).rem_euclid(1.0) < 0.5 && across < 0.15;
                rgb = if dash {
                    [235.0, 235.0, 225.0]
                } else if across > 3.6 {
                    [200.0, 200.0, 195.0]
                } else {
                    [75.0, 75.0, 80.0]
                };
            }
        }
        let on_road = |x: f64, y: f64| {
            self.roads
                .iter()
                .any(|&(px, py, dx, dy)| (-(x - px) * dy + (y - py) * dx).abs() < 8.0)
        };
        // Buildings: up to two per parcel cell, rectangles rotated with the parcel.
        let (ci, cj) = ((x / PARCEL).floor() as i64, (y / PARCEL).floor() as i64);
        for di in -1..=1 {
            for dj in -1..=1 {
                for b in 0..2u64 {
                    let h = hash2(self.seed ^ (21 + b), ci + di, cj + dj);
                    if unit(h) > 0.45 {
                        continue;
                    }
                    let bx = ((ci + di) as f64 + 0.2 + 0.6 * unit(mix(h ^ 1))) * PARCEL;
                    let by = ((cj + dj) as f64 + 0.2 + 0.6 * unit(mix(h ^ 2))) * PARCEL;
                    if on_road(bx, by) {
                        continue;
                    }
                    let (hw, hl) = (4.0 + 8.0 * unit(mix(h ^ 3)), 5.0 + 12.0 * unit(mix(h ^ 4)));
                    let a = unit(mix(h ^ 5)) * std::f64::consts::PI;
                    let (c, s) = (a.cos(), a.sin());
                    let (lx, ly) = ((x - bx) * c + (y - by) * s, -(x - bx) * s + (y - by) * c);
                    if lx.abs() < hl && ly.abs() < hw {
                        let bh = 5.0 + 15.0 * unit(mix(h ^ 6));
                        height = self.ground(bx, by) + bh;
                        let roof = unit(mix(h ^ 7));
                        let ridge = if ly.abs() < 0.3 {
                            0.6
                        } else if ly > 0.0 {
                            1.0
                        } else {
                            0.8
                        };
                        let edge = if hl - lx.abs() < 0.5 || hw - ly.abs() < 0.5 {
                            0.5
                        } else {
                            1.0
                        };
                        let base = if roof < 0.5 {
                            [170.0, 70.0, 50.0]
                        } else {
                            [140.0, 140.0, 150.0]
                        };
                        rgb = base.map(|q| q * ridge * edge);
                    }
                }
            }
        }
        // Trees: round crowns that stand up in the surface model.
        let (ti, tj) = (
            (x / TREE_CELL).floor() as i64,
            (y / TREE_CELL).floor() as i64,
        );
        for di in -1..=1 {
            for dj in -1..=1 {
                let h = hash2(self.seed ^ 31, ti + di, tj + dj);
                let density = if kind == 1 { 0.35 } else { 0.08 };
                if unit(h) > density {
                    continue;
                }
                let tx = ((ti + di) as f64 + unit(mix(h ^ 1))) * TREE_CELL;
                let ty = ((tj + dj) as f64 + unit(mix(h ^ 2))) * TREE_CELL;
                if on_road(tx, ty) {
                    continue;
                }
                let r = 2.0 + 3.0 * unit(mix(h ^ 3));
                let d2 = (x - tx).powi(2) + (y - ty).powi(2);
                if d2 < r * r {
                    let th = 6.0 + 10.0 * unit(mix(h ^ 4));
                    let dome = self.ground(tx, ty) + th * (1.0 - d2 / (r * r)).sqrt().max(0.3);
                    if dome > height {
                        height = dome;
                        let shade = 0.6 + 0.4 * (1.0 - d2 / (r * r)).sqrt();
                        rgb = [30.0 * shade + 20.0, 90.0 * shade + 10.0, 30.0 * shade];
                    }
                }
            }
        }
        let n = 22.0 * fine + 35.0 * mid;
        Sample {
            height,
            rgb: rgb.map(|c| c + n),
        }
    }
}

/// Generates the synthetic area.
pub fn generate(p: &SynthParams) -> MapData {
    let surf = Surface::new(p.seed, p.size_m);
    let half = p.size_m / 2.0;
    let tw = (p.size_m / p.texture_res).round() as usize;
    let mut texture = Grid::new(-half, -half, p.texture_res, tw, tw, [0u8; 4]);
    texture
        .data
        .par_chunks_mut(tw)
        .enumerate()
        .for_each(|(row, out)| {
            let y = -half + (row as f64 + 0.5) * p.texture_res;
            for (col, px) in out.iter_mut().enumerate() {
                let x = -half + (col as f64 + 0.5) * p.texture_res;
                let s = surf.sample(x, y);
                *px = [s.rgb[0], s.rgb[1], s.rgb[2], 255.0]
                    .map(|c| c.round().clamp(0.0, 255.0) as u8);
            }
        });
    let hw = (p.size_m / p.terrain_res).round() as usize;
    let mut terrain = Grid::new(-half, -half, p.terrain_res, hw, hw, 0f32);
    terrain
        .data
        .par_chunks_mut(hw)
        .enumerate()
        .for_each(|(row, out)| {
            let y = -half + (row as f64 + 0.5) * p.terrain_res;
            for (col, h) in out.iter_mut().enumerate() {
                let x = -half + (col as f64 + 0.5) * p.terrain_res;
                *h = surf.sample(x, y).height as f32;
            }
        });
    MapData {
        frame: EnuFrame::new(p.origin),
        terrain,
        texture,
        source: format!("synthetic seed {} ({} m square)", p.seed, p.size_m),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_has_relief() {
        let p = SynthParams {
            size_m: 200.0,
            ..Default::default()
        };
        let a = generate(&p);
        let b = generate(&p);
        assert_eq!(a.texture.data, b.texture.data);
        assert_eq!(a.terrain.data, b.terrain.data);
        let (lo, hi) = a.terrain.min_max().expect("finite");
        assert!(hi - lo > 5.0, "relief {lo}..{hi}");
        let c = generate(&SynthParams { seed: 2, ..p });
        assert_ne!(a.texture.data, c.texture.data);
    }
}
