//! Checks an area's maps before hours of building (`geoloc check-map`): what each raster declares
//! (CRS, units, orientation, nodata), whether both cover the search grid, their resolutions against
//! the renders', the heights' plausibility, and how well the ortho lies on the surface model
//! (co-registration, estimated from the ortho's brightness edges against the surface model's height
//! edges); draws a preview with the search area, the grid and the problems.
//!
//! Nothing here is tuned to a site: the thresholds are stated with each finding and follow from the
//! map's own resolutions (a shift is reported when it exceeds two ortho pixels and one surface-model
//! cell, the accuracy a standard orthophoto claims), or from physical limits (heights on Earth).

use std::path::{Path, PathBuf};

use geoloc_core::map::MapData;
use geoloc_core::maploader::{describe_raster, RasterInfo};
use opencv::core::{Mat, Point, Scalar, Vector, CV_8UC3};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use serde::Serialize;

use crate::{load_map, AreaConfig, BuildError};

/// How bad a finding is: a `problem` would make a bad database (exit code 3), a `warning` may, a
/// `note` is for the record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    Problem,
    Warning,
    Note,
}

/// One thing the check found.
#[derive(Debug, Clone, Serialize)]
pub struct Finding {
    pub severity: Severity,
    /// Short machine-readable code (`no_overlap`, `heights_unit`, `coregistration`, ...).
    pub code: &'static str,
    pub message: String,
}

/// One raster as the check saw it.
#[derive(Debug, Clone, Serialize)]
pub struct RasterCheck {
    pub path: PathBuf,
    pub crs: String,
    pub epsg: Option<i32>,
    pub linear_unit: String,
    pub band_unit: String,
    pub size: (usize, usize),
    pub bands: usize,
    pub pixel_size_m: f64,
    pub rows_south_up: bool,
    pub nodata: Option<f64>,
    /// Share of the loaded area without data (masked ortho pixels, nodata heights).
    pub nodata_share: Option<f64>,
}

impl RasterCheck {
    fn new(path: &Path, i: &RasterInfo) -> Self {
        Self {
            path: path.to_path_buf(),
            crs: i.crs.clone(),
            epsg: i.epsg,
            linear_unit: i.linear_unit.clone(),
            band_unit: i.band_unit.clone(),
            size: i.size,
            bands: i.bands,
            pixel_size_m: i.pixel_size_m,
            rows_south_up: i.rows_south_up,
            nodata: i.nodata,
            nodata_share: None,
        }
    }
}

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
#[derive(Debug, Clone, Serialize)]
pub struct MapCheck {
    pub ortho: Option<RasterCheck>,
    pub dem: Option<RasterCheck>,
    /// Grid positions and the share of them with both maps under them.
    pub positions: usize,
    pub positions_covered: f64,
    /// Ground resolution of the renders at the lowest grid altitude, nadir (m per pixel).
    pub render_gsd_m: Option<f64>,
    /// Ortho resolution used for the database (after `ortho_resolution_m`).
    pub ortho_used_m: Option<f64>,
    pub heights_m: Option<(f64, f64)>,
    pub coregistration: Option<Coregistration>,
    pub findings: Vec<Finding>,
    pub preview: Option<PathBuf>,
}

impl MapCheck {
    /// True when a finding would make a bad database.
    pub fn has_problems(&self) -> bool {
        self.findings
            .iter()
            .any(|f| f.severity == Severity::Problem)
    }

    fn add(&mut self, severity: Severity, code: &'static str, message: String) {
        self.findings.push(Finding {
            severity,
            code,
            message,
        });
    }
}

/// Lowest plausible and highest plausible surface height on Earth (m; Dead Sea shore, Everest with
/// margin): outside them the heights are in another unit, offset, or garbage.
const HEIGHT_RANGE_M: (f64, f64) = (-450.0, 8900.0);

/// Checks the maps of `cfg`; writes the preview PNG to `preview` when given.
pub fn check_map(cfg: &AreaConfig, preview: Option<&Path>) -> Result<MapCheck, BuildError> {
    let mut r = MapCheck {
        ortho: None,
        dem: None,
        positions: 0,
        positions_covered: 0.0,
        render_gsd_m: None,
        ortho_used_m: None,
        heights_m: None,
        coregistration: None,
        findings: Vec::new(),
        preview: None,
    };
    let cam = cfg.camera()?;
    let (Some(o), Some(d)) = (&cfg.map.ortho, &cfg.map.dem) else {
        r.add(
            Severity::Note,
            "synthetic",
            "a synthetic map: nothing to check".into(),
        );
        return Ok(r);
    };
    let (op, dp) = (cfg.resolve(o), cfg.resolve(d));
    let origin = cfg.area_centre();

    // What each raster declares.
    let oi = describe_raster(&op, origin)?;
    let di = describe_raster(&dp, origin)?;
    r.ortho = Some(RasterCheck::new(&op, &oi));
    r.dem = Some(RasterCheck::new(&dp, &di));
    for (role, i) in [("ortho", &oi), ("surface model", &di)] {
        if i.rows_south_up {
            r.add(
                Severity::Warning,
                "south_up",
                format!(
                    "the {role}'s rows run south to north (positive row step in its geotransform): legal, \
                     but often a raster written upside down; the co-registration below tells"
                ),
            );
        }
        if i.rotated {
            r.add(
                Severity::Note,
                "rotated",
                format!("the {role}'s geotransform is rotated or sheared (resampled exactly)"),
            );
        }
    }
    if oi.bands < 3 {
        r.add(
            Severity::Warning,
            "ortho_bands",
            format!(
                "the ortho has {} band(s): read as grey; features of colour imagery do not apply",
                oi.bands
            ),
        );
    }
    match (di.band_unit.trim().is_empty(), di.band_unit_m) {
        (_, None) => r.add(
            Severity::Problem,
            "heights_unit",
            format!(
                "the surface model's unit '{}' is neither metres nor feet",
                di.band_unit
            ),
        ),
        (true, _) if !di.geographic && (di.linear_unit_m - 0.3048).abs() < 1e-3 => r.add(
            Severity::Problem,
            "heights_unit",
            format!(
                "the surface model's heights declare no unit, are read as metres, and its CRS is in {}: \
                 heights in such a CRS are usually feet (3.28x too high if so). Declare the unit \
                 (`gdal_edit.py -units ft` or `-units m`) and check again",
                di.linear_unit
            ),
        ),
        (true, _) => r.add(
            Severity::Note,
            "heights_unit",
            "the surface model's heights declare no unit: read as metres".into(),
        ),
        _ => {}
    }

    // Resolutions against the renders'.
    let min_alt = cfg
        .grid
        .altitudes_agl_m
        .iter()
        .copied()
        .fold(f64::MAX, f64::min);
    let gsd = 2.0 * min_alt * (cam.hfov_deg().to_radians() / 2.0).tan() / cam.width as f64;
    r.render_gsd_m = Some(gsd);
    let used = cfg
        .map
        .ortho_resolution_m
        .unwrap_or(0.0)
        .max(oi.pixel_size_m);
    r.ortho_used_m = Some(used);
    if used > 4.0 * gsd {
        r.add(
            Severity::Warning,
            "ortho_coarse",
            format!(
                "the ortho ({used:.2} m per pixel) is {:.1}x coarser than the renders at {min_alt:.0} m \
                 ({gsd:.2} m per pixel): renders are blurred, fewer keypoints match",
                used / gsd
            ),
        );
    }
    if di.pixel_size_m > 10.0 {
        r.add(
            Severity::Warning,
            "dsm_coarse",
            format!(
                "the surface model's cells are {:.1} m: roofs and trees are smoothed away, 3D points carry \
                 metres of error (the fixes' error model counts it)",
                di.pixel_size_m
            ),
        );
    }

    // Overlap with the area (the loader's own test, as the build would meet it).
    let map = match load_map(cfg, &cam) {
        Ok(m) => m,
        Err(e) => {
            r.add(Severity::Problem, "no_overlap", e.to_string());
            return Ok(r);
        }
    };
    nodata_shares(&mut r, &map);
    let heights = map.terrain.min_max().map(|(a, b)| (a as f64, b as f64));
    r.heights_m = heights;
    match heights {
        None => r.add(
            Severity::Problem,
            "no_heights",
            "the surface model has no valid height over the area".into(),
        ),
        Some((lo, hi)) if lo < HEIGHT_RANGE_M.0 || hi > HEIGHT_RANGE_M.1 => r.add(
            Severity::Problem,
            "heights_range",
            format!(
                "heights {lo:.1}..{hi:.1} m lie outside what Earth has ({:.0}..{:.0} m): another unit, \
                 an offset or a wrong nodata value",
                HEIGHT_RANGE_M.0, HEIGHT_RANGE_M.1
            ),
        ),
        Some((lo, hi)) if hi - lo < 0.01 => r.add(
            Severity::Warning,
            "heights_flat",
            format!("the surface model is flat ({lo:.2} m everywhere): a placeholder?"),
        ),
        _ => {}
    }
    let grid = crate::build::pose_grid(cfg, &map, &cam)?;
    let mut positions: Vec<(f64, f64)> = grid
        .poses
        .iter()
        .map(|p| (p.position[0], p.position[1]))
        .collect();
    positions.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    positions.dedup();
    r.positions = positions.len();
    let covered = positions
        .iter()
        .filter(|&&(x, y)| {
            map.terrain.sample(x, y).is_some() && map.texture.sample_rgb(x, y).is_some()
        })
        .count();
    r.positions_covered = if positions.is_empty() {
        0.0
    } else {
        covered as f64 / positions.len() as f64
    };
    if positions.is_empty() {
        r.add(
            Severity::Problem,
            "no_positions",
            "the search area holds no grid position with map under it".into(),
        );
    } else if r.positions_covered < 0.95 {
        r.add(
            if covered == 0 {
                Severity::Problem
            } else {
                Severity::Warning
            },
            "coverage",
            format!(
                "{} of {} grid positions have no map under them ({:.0} % covered)",
                positions.len() - covered,
                positions.len(),
                100.0 * r.positions_covered
            ),
        );
    }

    // Co-registration.
    match coregistration(&map) {
        Some(c) => {
            let (e, n) = (c.shift_m[0], c.shift_m[1]);
            let tol = (2.0 * used).max(di.pixel_size_m);
            let sig = c.sigma_m[0].hypot(c.sigma_m[1]);
            let beyond = c.share_beyond(tol);
            if c.peak < COREG_TRUSTED {
                r.add(
                    Severity::Warning,
                    "coregistration",
                    format!(
                        "the ortho's edges and the surface model's correlate weakly (peak {:.2} < {COREG_TRUSTED}): \
                         not measured (the best match, {e:.1} m E, {n:.1} m N, is not trusted). The surface model \
                         shows little relief at its resolution, shadows dominate the ortho's edges, or a raster is \
                         flipped or of another place; declare what you know ([map] coregistration_sigma_m)",
                        c.peak
                    ),
                );
            } else if c.at_limit {
                r.add(
                    Severity::Warning,
                    "coregistration",
                    format!(
                        "not measured: the ortho's best match with the surface model stays on the edge of the \
                         search window ({e:.1} m E, {n:.1} m N; searched +-{:.0} m), which is a failed \
                         measurement, not a shift. Compare the rasters by eye (the preview), and declare what \
                         you know ([map] coregistration_sigma_m, ortho_shift_m)",
                        c.searched_m
                    ),
                );
            } else if e.hypot(n) - 2.0 * sig > tol && beyond >= 0.95 && c.beats_unshifted >= 0.95 {
                r.add(
                    Severity::Problem,
                    "coregistration",
                    format!(
                        "the ortho lies {e:.1} m east and {n:.1} m north of the surface model (+-{sig:.1} m, 1 sigma \
                         over {COREG_DRAWS} draws of the area's tiles: more than 2 sigma beyond the tolerance of \
                         {tol:.1} m = 2 ortho pixels or one surface cell, {:.0} % of the draws beyond it; edge \
                         correlation {:.2} there, {:.2} unshifted): fix the rasters, or set [map] ortho_shift_m = [{:.1}, {:.1}] if the surface \
                         model is the right one",
                        100.0 * beyond,
                        c.peak,
                        c.at_zero,
                        -e,
                        -n
                    ),
                );
            } else if e.hypot(n) > tol {
                r.add(
                    Severity::Warning,
                    "coregistration",
                    format!(
                        "cannot tell whether the ortho is off the surface model: the estimate {e:.1} m E, \
                         {n:.1} m N (+-{sig:.1} m over {COREG_DRAWS} draws of the area's tiles) is not 2 sigma \
                         beyond the tolerance of {tol:.1} m ({:.0} % of the draws beyond it; {:.0} % correlate \
                         better than no shift; edge \
                         correlation {:.2} there, {:.2} unshifted); declare what you know ([map] \
                         coregistration_sigma_m)",
                        100.0 * beyond,
                        100.0 * c.beats_unshifted,
                        c.peak,
                        c.at_zero
                    ),
                );
            } else {
                r.add(
                    Severity::Note,
                    "coregistration",
                    format!(
                        "ortho on the surface model within {tol:.1} m (estimated {e:.1} m E, {n:.1} m N, \
                         +-{sig:.1} m; edge correlation {:.2})",
                        c.peak
                    ),
                );
            }
            r.coregistration = Some(c);
        }
        None => r.add(
            Severity::Warning,
            "coregistration",
            "the area is too small or too empty to estimate the co-registration".into(),
        ),
    }

    if let Some(p) = preview {
        draw_preview(&map, cfg, &positions, &r, p)?;
        r.preview = Some(p.to_path_buf());
    }
    Ok(r)
}

fn nodata_shares(r: &mut MapCheck, map: &MapData) {
    let t = &map.terrain;
    let nan = t.data.iter().filter(|v| !v.is_finite()).count();
    let dem_share = nan as f64 / t.data.len().max(1) as f64;
    let x = &map.texture;
    let masked = x.data.iter().filter(|p| p[3] == 0).count();
    let ortho_share = masked as f64 / x.data.len().max(1) as f64;
    for (share, role, code) in [
        (ortho_share, "ortho", "ortho_nodata"),
        (dem_share, "surface model", "dem_nodata"),
    ] {
        if share > 0.05 {
            r.add(
                Severity::Warning,
                code,
                format!(
                    "{:.0} % of the loaded area has no {role} data (views there see less map)",
                    100.0 * share
                ),
            );
        }
    }
    if let Some(o) = r.ortho.as_mut() {
        o.nodata_share = Some(ortho_share);
    }
    if let Some(d) = r.dem.as_mut() {
        d.nodata_share = Some(dem_share);
    }
}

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
const COREG_TRUSTED: f64 = 0.15;

/// Largest side of the correlation grid (cells): a crop about the map's centre beyond it.
const COREG_MAX_CELLS: usize = 384;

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
const COREG_TILES: usize = 4;
/// Bootstrap draws of the tiles.
const COREG_DRAWS: usize = 200;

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

/// The ortho (1024 pixels on the longer side) with the surface model's missing cells in red, the search
/// area's outline in yellow, the grid positions in cyan (red where no map lies under them) and the
/// findings written in the corner.
fn draw_preview(
    map: &MapData,
    cfg: &AreaConfig,
    positions: &[(f64, f64)],
    r: &MapCheck,
    path: &Path,
) -> Result<(), BuildError> {
    let cv = |e: opencv::Error| BuildError::Core(geoloc_core::Error::OpenCv(e));
    let (x0, y0, x1, y1) = map.extent();
    // 1024 pixels on the longer side, the ortho upsampled where it is coarser: readable whatever
    // the area's size or the ortho's resolution.
    let s = (x1 - x0).max(y1 - y0) / 1024.0;
    let (w, h) = (
        ((x1 - x0) / s).ceil().max(1.0) as i32,
        ((y1 - y0) / s).ceil().max(1.0) as i32,
    );
    let mut img = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(0.0)).map_err(cv)?;
    for row in 0..h {
        for col in 0..w {
            let (x, y) = (x0 + (col as f64 + 0.5) * s, y1 - (row as f64 + 0.5) * s);
            let px = match (map.texture.sample_rgb(x, y), map.terrain.sample(x, y)) {
                (Some(p), Some(_)) => [p[2] as u8, p[1] as u8, p[0] as u8],
                (Some(p), None) => [p[2] as u8 / 2, p[1] as u8 / 2, 128 + p[0] as u8 / 2],
                (None, _) => [0, 0, 96],
            };
            *img.at_2d_mut::<opencv::core::Vec3b>(row, col).map_err(cv)? = px.into();
        }
    }
    let to_px = |x: f64, y: f64| Point::new(((x - x0) / s) as i32, ((y1 - y) / s) as i32);
    let poly = crate::grid::polygon_enu(&map.frame, &cfg.area_polygon());
    let mut pts: Vector<Point> = Vector::new();
    for p in &poly {
        pts.push(to_px(p[0], p[1]));
    }
    let mut polys: Vector<Vector<Point>> = Vector::new();
    polys.push(pts);
    imgproc::polylines(
        &mut img,
        &polys,
        true,
        Scalar::new(0.0, 255.0, 255.0, 0.0),
        2,
        imgproc::LINE_8,
        0,
    )
    .map_err(cv)?;
    for &(x, y) in positions {
        let ok = map.terrain.sample(x, y).is_some() && map.texture.sample_rgb(x, y).is_some();
        let colour = if ok {
            Scalar::new(255.0, 255.0, 0.0, 0.0)
        } else {
            Scalar::new(0.0, 0.0, 255.0, 0.0)
        };
        imgproc::circle(&mut img, to_px(x, y), 2, colour, -1, imgproc::LINE_8, 0).map_err(cv)?;
    }
    let mut line_y = 26;
    for f in r.findings.iter().filter(|f| f.severity != Severity::Note) {
        let text = format!("{:?}: {}", f.severity, f.code);
        let colour = match f.severity {
            Severity::Problem => Scalar::new(0.0, 0.0, 255.0, 0.0),
            _ => Scalar::new(0.0, 200.0, 255.0, 0.0),
        };
        for (c, t) in [(Scalar::all(0.0), 3), (colour, 1)] {
            imgproc::put_text(
                &mut img,
                &text,
                Point::new(10, line_y),
                imgproc::FONT_HERSHEY_SIMPLEX,
                0.7,
                c,
                t,
                imgproc::LINE_AA,
                false,
            )
            .map_err(cv)?;
        }
        line_y += 28;
    }
    let ok =
        imgcodecs::imwrite(path.to_string_lossy().as_ref(), &img, &Vector::new()).map_err(cv)?;
    if !ok {
        return Err(BuildError::Core(geoloc_core::Error::Image(format!(
            "could not write the preview {}",
            path.display()
        ))));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use geoloc_core::synth::{generate, SynthParams};

    /// On the synthetic area (buildings and trees stand up in its surface model, and the texture is
    /// drawn from the same scene) the edges line up, and a texture moved 3 m east is found 3 m east.
    #[test]
    fn coregistration_measures_its_own_uncertainty_and_an_edge_peak_is_no_measurement() {
        let mut map = generate(&SynthParams::default());
        map.texture.x0 += 3.0;
        let c = coregistration(&map).expect("estimate");
        let sig = c.sigma_m[0].hypot(c.sigma_m[1]);
        assert!(!c.at_limit && sig > 0.0 && sig < 1.0, "{c:?}");
        assert!((c.shift_m[0] - 3.0).abs() < 3.0 * sig + 0.3, "{c:?}");
        assert!(
            c.share_beyond(1.0) > 0.95 && c.beats_unshifted > 0.95,
            "{c:?}"
        );
        // Beyond the widest search: never taken for a shift of the search's size.
        map.texture.x0 += 60.0;
        let c = coregistration(&map).expect("estimate");
        assert!(c.at_limit || c.peak < COREG_TRUSTED, "{c:?}");
    }

    #[test]
    fn coregistration_finds_a_known_shift() {
        let mut map = generate(&SynthParams::default());
        let c = coregistration(&map).expect("estimate");
        assert!(c.peak > 0.2, "{c:?}");
        assert!(c.shift_m[0].hypot(c.shift_m[1]) < 0.5, "{c:?}");
        map.texture.x0 += 3.0;
        let c = coregistration(&map).expect("estimate");
        assert!(
            (c.shift_m[0] - 3.0).abs() < 0.5 && c.shift_m[1].abs() < 0.5,
            "{c:?}"
        );
    }
}
