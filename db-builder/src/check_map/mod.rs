//! Checks an area's maps before hours of building (`geoloc check-map`): what each raster declares
//! (CRS, units, orientation, nodata), whether both cover the search grid, their resolutions against
//! the renders', the heights' plausibility, and how well the ortho lies on the surface model
//! (co-registration, `coregistration.rs`: estimated from the ortho's brightness edges against the
//! surface model's height edges); draws a preview with the search area, the grid and the problems.
//!
//! Nothing here is tuned to a site: the thresholds are stated with each finding and follow from the
//! map's own resolutions (a shift is reported when it exceeds two ortho pixels and one surface-model
//! cell, the accuracy a standard orthophoto claims), or from physical limits (heights on Earth).

mod coregistration;

pub use coregistration::{coregistration, Coregistration};

use std::path::{Path, PathBuf};

use geoloc_core::map::MapData;
use geoloc_core::maploader::{describe_raster, RasterInfo};
use opencv::core::{Mat, Point, Scalar, Vector, CV_8UC3};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use serde::Serialize;

use crate::build::load_map;
use crate::config::AreaConfig;
use crate::error::BuildError;

use coregistration::{COREG_DRAWS, COREG_TRUSTED};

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
            let verdict = coreg_verdict(&c, tol);
            if verdict == CoregVerdict::Weak {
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
            } else if verdict == CoregVerdict::NotMeasured {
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
            } else if verdict == CoregVerdict::Problem {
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
            } else if verdict == CoregVerdict::CannotTell {
                r.add(
                    Severity::Warning,
                    "coregistration",
                    format!(
                        "cannot tell whether the ortho is off the surface model: the estimate {e:.1} m E, \
                         {n:.1} m N (+-{sig:.1} m over {COREG_DRAWS} draws of the area's tiles) is neither 2 sigma \
                         beyond the tolerance of {tol:.1} m nor within it in 95 % of the draws ({:.0} % of the draws beyond it; {:.0} % correlate \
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

/// What a co-registration estimate says against the tolerance `tol` (m).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CoregVerdict {
    /// The edges correlate too weakly to trust any peak.
    Weak,
    /// The peak stayed on the widest search window's edge.
    NotMeasured,
    /// More than 2 sigma beyond the tolerance, beyond it in >= 95 % of the draws and better than
    /// no shift in >= 95 %.
    Problem,
    /// Neither significantly beyond the tolerance nor significantly within it: an all-clear would
    /// claim more than the rasters show.
    CannotTell,
    /// Within the tolerance, and so in >= 95 % of the draws.
    Within,
}

fn coreg_verdict(c: &Coregistration, tol: f64) -> CoregVerdict {
    let d = c.shift_m[0].hypot(c.shift_m[1]);
    let sig = c.sigma_m[0].hypot(c.sigma_m[1]);
    if c.peak < COREG_TRUSTED {
        CoregVerdict::Weak
    } else if c.at_limit {
        CoregVerdict::NotMeasured
    } else if d - 2.0 * sig > tol && c.share_beyond(tol) >= 0.95 && c.beats_unshifted >= 0.95 {
        CoregVerdict::Problem
    } else if d <= tol && c.share_beyond(tol) <= 0.05 {
        CoregVerdict::Within
    } else {
        CoregVerdict::CannotTell
    }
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

/// The ortho (1024 pixels wide, at most 3072 tall) with the surface model's missing cells in red, the search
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
    // 1024 pixels wide (3072 tall at most: an area over 3 times taller than wide is drawn
    // narrower), the ortho upsampled where it is coarser: readable on a screen whatever the area's
    // size, shape or the ortho's resolution.
    let s = ((x1 - x0) / 1024.0).max((y1 - y0) / 3072.0);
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
    fn an_estimate_is_within_the_tolerance_only_by_more_than_two_sigma() {
        let est = |e: f64, sigma: f64, draws: Vec<[f64; 2]>| Coregistration {
            shift_m: [e, 0.0],
            peak: 0.3,
            at_zero: 0.1,
            cell_m: 1.0,
            searched_m: 8.0,
            at_limit: false,
            sigma_m: [sigma, 0.0],
            draws_m: draws,
            beats_unshifted: 1.0,
        };
        // 0.9 m with a 1-sigma of 4.4 m: no all-clear (an 8 m shift of a real pair read so).
        let spread = vec![[5.0, 0.0], [-4.0, 0.0], [0.5, 0.0], [3.0, 1.0]];
        assert_eq!(
            coreg_verdict(&est(0.9, 4.4, spread), 1.0),
            CoregVerdict::CannotTell
        );
        assert_eq!(
            coreg_verdict(&est(0.2, 0.2, vec![[0.2, 0.1]; 20]), 1.0),
            CoregVerdict::Within
        );
        assert_eq!(
            coreg_verdict(&est(4.0, 0.5, vec![[4.0, 0.0]; 10]), 1.0),
            CoregVerdict::Problem
        );
        // Beyond by the estimate but not by 2 sigma.
        assert_eq!(
            coreg_verdict(&est(2.0, 1.0, vec![[2.0, 0.0]; 10]), 1.0),
            CoregVerdict::CannotTell
        );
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
