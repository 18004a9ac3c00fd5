//! Candidate camera poses over the search area: positions on a square grid inside the area polygon,
//! times altitudes above ground, tilts and headings (the published method's quantisation).

use geoloc_core::camera::{Camera, Pose};
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_core::map::MapData;

use crate::error::BuildError;

/// The pose list and how it was made.
#[derive(Debug, Clone)]
pub struct PoseGrid {
    pub poses: Vec<Pose>,
    pub positions: usize,
    pub spacing_m: f64,
    pub headings: Vec<f64>,
    /// Positions dropped because the DEM has no ground there.
    pub dropped_positions: usize,
}

/// The published spacing rule: a quarter of the shorter side of the nadir footprint at `alt`.
pub fn default_spacing(cam: &Camera, alt: f64) -> f64 {
    let (w, h) = cam.nadir_footprint(alt);
    w.min(h) / 4.0
}

fn inside(poly: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut c = false;
    let n = poly.len();
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + n - 1) % n]);
        if (a[1] > y) != (b[1] > y) && x < (b[0] - a[0]) * (y - a[1]) / (b[1] - a[1]) + a[0] {
            c = !c;
        }
    }
    c
}

/// The search polygon in ENU metres.
pub fn polygon_enu(frame: &EnuFrame, latlon: &[[f64; 2]]) -> Vec<[f64; 2]> {
    latlon
        .iter()
        .map(|p| {
            let e = frame.to_enu(Geodetic {
                lat_deg: p[0],
                lon_deg: p[1],
                alt_m: 0.0,
            });
            [e[0], e[1]]
        })
        .collect()
}

/// Builds the pose list. Order: positions row by row (south to north, west to east), then altitude,
/// tilt, heading.
pub fn make_grid(
    map: &MapData,
    cam: &Camera,
    area: &[[f64; 2]],
    altitudes: &[f64],
    tilts: &[f64],
    heading_step: f64,
    spacing: Option<f64>,
) -> Result<PoseGrid, BuildError> {
    let min_alt = altitudes.iter().copied().fold(f64::MAX, f64::min);
    let spacing_m = spacing.unwrap_or_else(|| default_spacing(cam, min_alt));
    let poly = polygon_enu(&map.frame, area);
    let (x0, y0, x1, y1) = poly
        .iter()
        .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
            (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
        });
    let nx = ((x1 - x0) / spacing_m).floor() as usize + 1;
    let ny = ((y1 - y0) / spacing_m).floor() as usize + 1;
    if nx * ny > 2_000_000 {
        return Err(BuildError::Config(format!(
            "{nx} x {ny} grid positions: spacing_m {spacing_m} is too small for the area"
        )));
    }
    let sx = (x0 + x1) / 2.0 - (nx - 1) as f64 * spacing_m / 2.0;
    let sy = (y0 + y1) / 2.0 - (ny - 1) as f64 * spacing_m / 2.0;
    let nh = (360.0 / heading_step).round().max(1.0) as usize;
    let headings: Vec<f64> = (0..nh).map(|k| k as f64 * 360.0 / nh as f64).collect();
    let (mut poses, mut positions, mut dropped) = (Vec::new(), 0, 0);
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (sx + i as f64 * spacing_m, sy + j as f64 * spacing_m);
            if !(inside(&poly, x, y) || (nx == 1 && ny == 1)) {
                continue;
            }
            let mut any = false;
            for &alt in altitudes {
                let Some(g) = map.ground_height(x, y, (alt * 0.5).max(5.0)) else {
                    continue;
                };
                any = true;
                for &t in tilts {
                    for &h in &headings {
                        poses.push(Pose {
                            position: [x, y, g + alt],
                            heading_deg: h,
                            tilt_deg: t,
                            roll_deg: 0.0,
                        });
                    }
                }
            }
            if any {
                positions += 1;
            } else {
                dropped += 1;
            }
        }
    }
    if poses.is_empty() {
        return Err(BuildError::Config(if dropped > 0 {
            "the search area lies outside the DEM: no grid position has ground below it".into()
        } else {
            format!("the grid is empty: no position of a {spacing_m:.1} m grid falls inside the search area")
        }));
    }
    Ok(PoseGrid {
        poses,
        positions,
        spacing_m,
        headings,
        dropped_positions: dropped,
    })
}
