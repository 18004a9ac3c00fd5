//! Reads a georeferenced orthophoto and a DEM/DSM through GDAL (any CRS, any linear unit) and resamples
//! both onto north-up grids in the local ENU frame.
//!
//! The source-pixel position of every target cell is computed exactly (ENU -> WGS84 -> raster CRS ->
//! inverse geotransform) on a lattice every 16 cells and interpolated bilinearly in between (the same
//! approximation GDAL's warper makes; its error is far below a millimetre over 16 cells). Nodata values,
//! mask bands and alpha bands are honoured: masked ortho pixels and nodata heights become invalid.

use std::path::Path;

use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::Dataset;
use rayon::prelude::*;

use crate::geodesy::{EnuFrame, Geodetic};
use crate::map::{Grid, MapData};
use crate::Error;

const LATTICE: usize = 16;
/// Largest texture grid resampled into memory (pixels); coarser beyond it.
const MAX_TEXTURE_PIXELS: f64 = 160e6;

/// An ENU rectangle (min_x, min_y, max_x, max_y).
pub type EnuBox = (f64, f64, f64, f64);

struct Raster {
    path: std::path::PathBuf,
    ds: Dataset,
    gt: [f64; 6],
    inv: [f64; 6],
    to_crs: CoordTransform,
    size: (usize, usize),
}

fn map_err(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Map {
        path: path.to_path_buf(),
        msg: msg.to_string(),
    }
}

impl Raster {
    fn open(path: &Path) -> Result<Self, Error> {
        if !path.exists() {
            return Err(map_err(path, "file does not exist"));
        }
        let ds =
            Dataset::open(path).map_err(|e| map_err(path, format!("GDAL cannot open it: {e}")))?;
        let srs = ds
            .spatial_ref()
            .map_err(|_| map_err(path, "the raster has no coordinate reference system"))?;
        let gt = ds
            .geo_transform()
            .map_err(|_| map_err(path, "the raster has no geotransform (not georeferenced)"))?;
        let det = gt[1] * gt[5] - gt[2] * gt[4];
        if det.abs() < 1e-30 || !det.is_finite() {
            return Err(map_err(path, "degenerate geotransform"));
        }
        let inv = [
            (gt[2] * gt[3] - gt[0] * gt[5]) / det,
            gt[5] / det,
            -gt[2] / det,
            (gt[0] * gt[4] - gt[1] * gt[3]) / det,
            -gt[4] / det,
            gt[1] / det,
        ];
        let mut wgs = SpatialRef::from_epsg(4326).map_err(|e| map_err(path, e))?;
        wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let mut srs = srs;
        srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let to_crs = CoordTransform::new(&wgs, &srs)
            .map_err(|e| map_err(path, format!("no transform from WGS84: {e}")))?;
        let size = ds.raster_size();
        Ok(Self {
            path: path.to_path_buf(),
            ds,
            gt,
            inv,
            to_crs,
            size,
        })
    }

    fn crs_to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        let i = &self.inv;
        // GDAL pixel coordinates have (0,0) at the corner; shift to the cell-centre convention.
        (
            i[0] + i[1] * x + i[2] * y - 0.5,
            i[3] + i[4] * x + i[5] * y - 0.5,
        )
    }

    fn pixel_to_crs(&self, col: f64, row: f64) -> (f64, f64) {
        let g = &self.gt;
        (
            g[0] + g[1] * col + g[2] * row,
            g[3] + g[4] * col + g[5] * row,
        )
    }

    /// ENU bounding box of the raster footprint.
    fn enu_footprint(&self, frame: &EnuFrame) -> Result<EnuBox, Error> {
        let mut srs = self.ds.spatial_ref().map_err(|e| map_err(&self.path, e))?;
        srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let mut wgs = SpatialRef::from_epsg(4326).map_err(|e| map_err(&self.path, e))?;
        wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let ct = CoordTransform::new(&srs, &wgs).map_err(|e| map_err(&self.path, e))?;
        let (w, h) = (self.size.0 as f64, self.size.1 as f64);
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for k in 0..=32 {
            let s = k as f64 / 32.0;
            for (c, r) in [(s * w, 0.0), (s * w, h), (0.0, s * h), (w, s * h)] {
                let (x, y) = self.pixel_to_crs(c, r);
                xs.push(x);
                ys.push(y);
            }
        }
        ct.transform_coords(&mut xs, &mut ys, &mut [])
            .map_err(|e| {
                map_err(
                    &self.path,
                    format!("footprint outside the CRS's valid area: {e}"),
                )
            })?;
        let mut b = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (lon, lat) in xs.iter().zip(&ys) {
            let e = frame.to_enu(Geodetic {
                lat_deg: *lat,
                lon_deg: *lon,
                alt_m: 0.0,
            });
            b = (b.0.min(e[0]), b.1.min(e[1]), b.2.max(e[0]), b.3.max(e[1]));
        }
        Ok(b)
    }

    /// Approximate pixel size in metres near the raster centre.
    fn pixel_size_m(&self, frame: &EnuFrame) -> Result<f64, Error> {
        let (c, r) = (self.size.0 as f64 / 2.0, self.size.1 as f64 / 2.0);
        let mut srs = self.ds.spatial_ref().map_err(|e| map_err(&self.path, e))?;
        srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let mut wgs = SpatialRef::from_epsg(4326).map_err(|e| map_err(&self.path, e))?;
        wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let ct = CoordTransform::new(&srs, &wgs).map_err(|e| map_err(&self.path, e))?;
        let pts = [
            self.pixel_to_crs(c, r),
            self.pixel_to_crs(c + 10.0, r),
            self.pixel_to_crs(c, r + 10.0),
        ];
        let mut xs: Vec<f64> = pts.iter().map(|p| p.0).collect();
        let mut ys: Vec<f64> = pts.iter().map(|p| p.1).collect();
        ct.transform_coords(&mut xs, &mut ys, &mut [])
            .map_err(|e| map_err(&self.path, e))?;
        let e: Vec<[f64; 3]> = xs
            .iter()
            .zip(&ys)
            .map(|(lon, lat)| {
                frame.to_enu(Geodetic {
                    lat_deg: *lat,
                    lon_deg: *lon,
                    alt_m: 0.0,
                })
            })
            .collect();
        let d = |a: [f64; 3], b: [f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() / 10.0
        };
        Ok(d(e[0], e[1]).min(d(e[0], e[2])))
    }

    /// Source pixel coordinates and curvature offsets (U - h) of every cell of `grid`, row-major.
    fn pixel_map<T: Copy + Sync>(
        &self,
        frame: &EnuFrame,
        grid: &Grid<T>,
        zref: f64,
    ) -> Result<(Vec<[f32; 2]>, Vec<f32>), Error> {
        let lw = grid.width.div_ceil(LATTICE) + 1;
        let lh = grid.height.div_ceil(LATTICE) + 1;
        let (mut xs, mut ys, mut offs) = (
            Vec::with_capacity(lw * lh),
            Vec::with_capacity(lw * lh),
            Vec::new(),
        );
        for j in 0..lh {
            for i in 0..lw {
                let (x, y) = grid.centre(0, 0);
                let (x, y) = (
                    x + (i * LATTICE) as f64 * grid.res,
                    y + (j * LATTICE) as f64 * grid.res,
                );
                let g = frame.to_geodetic([x, y, zref]);
                xs.push(g.lon_deg);
                ys.push(g.lat_deg);
                offs.push(zref - g.alt_m);
            }
        }
        self.to_crs
            .transform_coords(&mut xs, &mut ys, &mut [])
            .map_err(|e| {
                map_err(
                    &self.path,
                    format!("cannot project the area into the raster's CRS: {e}"),
                )
            })?;
        let lat: Vec<(f64, f64)> = xs
            .iter()
            .zip(&ys)
            .map(|(x, y)| self.crs_to_pixel(*x, *y))
            .collect();
        let mut pix = vec![[0f32; 2]; grid.width * grid.height];
        let mut off = vec![0f32; grid.width * grid.height];
        pix.par_chunks_mut(grid.width)
            .zip(off.par_chunks_mut(grid.width))
            .enumerate()
            .for_each(|(row, (prow, orow))| {
                let (j, ty) = (row / LATTICE, (row % LATTICE) as f64 / LATTICE as f64);
                for col in 0..grid.width {
                    let (i, tx) = (col / LATTICE, (col % LATTICE) as f64 / LATTICE as f64);
                    let k = j * lw + i;
                    let bl = |a: f64, b: f64, c: f64, d: f64| {
                        (a * (1.0 - tx) + b * tx) * (1.0 - ty) + (c * (1.0 - tx) + d * tx) * ty
                    };
                    let px = bl(lat[k].0, lat[k + 1].0, lat[k + lw].0, lat[k + lw + 1].0);
                    let py = bl(lat[k].1, lat[k + 1].1, lat[k + lw].1, lat[k + lw + 1].1);
                    prow[col] = [px as f32, py as f32];
                    orow[col] = bl(offs[k], offs[k + 1], offs[k + lw], offs[k + lw + 1]) as f32;
                }
            });
        Ok((pix, off))
    }

    /// The pixel window (x, y, w, h) covering the given source coordinates, with a 2-pixel margin.
    fn window(&self, pix: &[[f32; 2]]) -> Option<(usize, usize, usize, usize)> {
        let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for p in pix {
            x0 = x0.min(p[0]);
            y0 = y0.min(p[1]);
            x1 = x1.max(p[0]);
            y1 = y1.max(p[1]);
        }
        let cx0 = (x0.floor() as i64 - 2).max(0);
        let cy0 = (y0.floor() as i64 - 2).max(0);
        let cx1 = (x1.ceil() as i64 + 2).min(self.size.0 as i64 - 1);
        let cy1 = (y1.ceil() as i64 + 2).min(self.size.1 as i64 - 1);
        (cx1 > cx0 && cy1 > cy0).then(|| {
            (
                cx0 as usize,
                cy0 as usize,
                (cx1 - cx0 + 1) as usize,
                (cy1 - cy0 + 1) as usize,
            )
        })
    }

    /// Per-pixel validity of the window from the band's mask (nodata, mask band, alpha).
    fn read_mask(
        &self,
        band: usize,
        win: (usize, usize, usize, usize),
    ) -> Result<Option<Vec<u8>>, Error> {
        let b = self
            .ds
            .rasterband(band)
            .map_err(|e| map_err(&self.path, e))?;
        let flags = b.mask_flags().map_err(|e| map_err(&self.path, e))?;
        if flags.is_all_valid() {
            return Ok(None);
        }
        let m = b.open_mask_band().map_err(|e| map_err(&self.path, e))?;
        let buf = m
            .read_as::<u8>(
                (win.0 as isize, win.1 as isize),
                (win.2, win.3),
                (win.2, win.3),
                None,
            )
            .map_err(|e| map_err(&self.path, format!("reading mask: {e}")))?;
        Ok(Some(buf.into_shape_and_vec().1))
    }

    fn read_f32(&self, band: usize, win: (usize, usize, usize, usize)) -> Result<Vec<f32>, Error> {
        let b = self
            .ds
            .rasterband(band)
            .map_err(|e| map_err(&self.path, e))?;
        let buf = b
            .read_as::<f32>(
                (win.0 as isize, win.1 as isize),
                (win.2, win.3),
                (win.2, win.3),
                None,
            )
            .map_err(|e| {
                map_err(
                    &self.path,
                    format!("reading band {band}: {e} (file truncated or corrupt?)"),
                )
            })?;
        Ok(buf.into_shape_and_vec().1)
    }
}

fn bilinear(src: &[f32], valid: Option<&[u8]>, w: usize, h: usize, x: f32, y: f32) -> Option<f32> {
    let (x0, y0) = (x.floor(), y.floor());
    if x0 < 0.0 || y0 < 0.0 || x0 as usize + 1 >= w || y0 as usize + 1 >= h {
        return None;
    }
    let (c, r) = (x0 as usize, y0 as usize);
    let idx = [
        r * w + c,
        r * w + c + 1,
        (r + 1) * w + c,
        (r + 1) * w + c + 1,
    ];
    if let Some(m) = valid {
        if idx.iter().any(|&k| m[k] == 0) {
            return None;
        }
    }
    let (tx, ty) = (x - x0, y - y0);
    let v = (src[idx[0]] * (1.0 - tx) + src[idx[1]] * tx) * (1.0 - ty)
        + (src[idx[2]] * (1.0 - tx) + src[idx[3]] * tx) * ty;
    v.is_finite().then_some(v)
}

/// What a raster says about itself (for `geoloc check-map`): its CRS and units, size, resolution,
/// orientation, nodata and where it lies in the ENU frame of the area.
#[derive(Debug, Clone)]
pub struct RasterInfo {
    pub crs: String,
    pub epsg: Option<i32>,
    pub geographic: bool,
    /// The CRS's horizontal unit and metres per unit (1 for degrees: see `geographic`).
    pub linear_unit: String,
    pub linear_unit_m: f64,
    /// The first band's unit string as the loader reads it ("" = none declared, read as metres).
    pub band_unit: String,
    /// Metres per band unit as the loader applies it (None: a unit the loader refuses).
    pub band_unit_m: Option<f64>,
    pub size: (usize, usize),
    pub bands: usize,
    /// Pixel size (m) near the raster's centre.
    pub pixel_size_m: f64,
    /// Rows run south to north (positive geotransform row step): legal, but often a raster written
    /// upside down.
    pub rows_south_up: bool,
    /// The geotransform has rotation or shear terms.
    pub rotated: bool,
    pub nodata: Option<f64>,
    /// ENU bounding box of the footprint.
    pub footprint: EnuBox,
}

/// Reads what [`RasterInfo`] holds for `path`, in the ENU frame about `origin` (lat, lon).
pub fn describe_raster(path: &Path, origin: (f64, f64)) -> Result<RasterInfo, Error> {
    let frame = EnuFrame::new(Geodetic {
        lat_deg: origin.0,
        lon_deg: origin.1,
        alt_m: 0.0,
    });
    let r = Raster::open(path)?;
    let srs = r.ds.spatial_ref().map_err(|e| map_err(path, e))?;
    let bands = r.ds.raster_count();
    let (band_unit, nodata) = if bands > 0 {
        let b = r.ds.rasterband(1).map_err(|e| map_err(path, e))?;
        (b.unit(), b.no_data_value())
    } else {
        (String::new(), None)
    };
    Ok(RasterInfo {
        crs: srs.name().unwrap_or_default(),
        epsg: srs.auth_code().ok(),
        geographic: srs.is_geographic(),
        linear_unit: if srs.is_geographic() {
            "degree".into()
        } else {
            srs.linear_units_name().unwrap_or_default()
        },
        linear_unit_m: if srs.is_geographic() {
            1.0
        } else {
            srs.linear_units()
        },
        band_unit_m: unit_scale(&band_unit),
        band_unit,
        size: r.size,
        bands,
        pixel_size_m: r.pixel_size_m(&frame)?,
        rows_south_up: r.gt[5] > 0.0,
        rotated: r.gt[2] != 0.0 || r.gt[4] != 0.0,
        nodata,
        footprint: r.enu_footprint(&frame)?,
    })
}

/// Metres per unit of a band's `unit` string.
fn unit_scale(unit: &str) -> Option<f64> {
    match unit.trim().to_ascii_lowercase().as_str() {
        "" | "m" | "metre" | "meter" | "metres" | "meters" => Some(1.0),
        "ft" | "foot" | "feet" | "international foot" => Some(0.3048),
        "us-ft" | "us survey foot" | "ftus" | "us_survey_foot" => Some(1200.0 / 3937.0),
        _ => None,
    }
}

/// Loads `ortho` and `dem` into ENU grids about `origin` (its altitude is ignored: the frame's origin
/// is on the ellipsoid), covering `region` clipped to where both rasters have data.
pub fn load_gdal(
    ortho: &Path,
    dem: &Path,
    origin: (f64, f64),
    region: EnuBox,
) -> Result<MapData, Error> {
    let frame = EnuFrame::new(Geodetic {
        lat_deg: origin.0,
        lon_deg: origin.1,
        alt_m: 0.0,
    });
    let o = Raster::open(ortho)?;
    let d = Raster::open(dem)?;
    if o.ds.raster_count() == 0 {
        return Err(map_err(ortho, "the orthophoto has no bands"));
    }
    if d.ds.raster_count() == 0 {
        return Err(map_err(dem, "the DEM has no bands"));
    }
    let fo = o.enu_footprint(&frame)?;
    let fd = d.enu_footprint(&frame)?;
    let both = (
        fo.0.max(fd.0),
        fo.1.max(fd.1),
        fo.2.min(fd.2),
        fo.3.min(fd.3),
    );
    if both.0 >= both.2 || both.1 >= both.3 {
        return Err(Error::Geometry(format!(
            "the orthophoto {} and the DEM {} do not overlap",
            ortho.display(),
            dem.display()
        )));
    }
    let r = (
        region.0.max(both.0),
        region.1.max(both.1),
        region.2.min(both.2),
        region.3.min(both.3),
    );
    if r.0 >= r.2 || r.1 >= r.3 {
        return Err(Error::Geometry(format!(
            "the requested area ({:.0}..{:.0} E, {:.0}..{:.0} N m about the origin) lies outside the maps \
             (their common extent is {:.0}..{:.0} E, {:.0}..{:.0} N)",
            region.0, region.2, region.1, region.3, both.0, both.2, both.1, both.3
        )));
    }

    // Terrain.
    let dres = d.pixel_size_m(&frame)?.max(0.05);
    let tw = ((r.2 - r.0) / dres).floor().max(2.0) as usize;
    let th = ((r.3 - r.1) / dres).floor().max(2.0) as usize;
    let mut terrain = Grid::new(r.0, r.1, dres, tw, th, f32::NAN);
    let band = d.ds.rasterband(1).map_err(|e| map_err(dem, e))?;
    let z_unit = unit_scale(&band.unit()).ok_or_else(|| {
        map_err(
            dem,
            format!(
                "unknown vertical unit '{}' (expected metres or feet)",
                band.unit()
            ),
        )
    })?;
    let (z_scale, z_off) = (
        band.scale().unwrap_or(1.0) * z_unit,
        band.offset().unwrap_or(0.0) * z_unit,
    );
    let nodata = band.no_data_value();
    let (pix, _) = d.pixel_map(&frame, &terrain, 0.0)?;
    let win = d
        .window(&pix)
        .ok_or_else(|| Error::Geometry("the area does not cover any DEM pixel".into()))?;
    let mut hv = d.read_f32(1, win)?;
    if let Some(nd) = nodata {
        for v in hv.iter_mut() {
            if (*v as f64 - nd).abs() <= 1e-6 * nd.abs().max(1.0) {
                *v = f32::NAN;
            }
        }
    }
    let mask = d.read_mask(1, win)?;
    let zref = {
        let finite: Vec<f32> = hv.iter().copied().filter(|v| v.is_finite()).collect();
        if finite.is_empty() {
            return Err(map_err(dem, "the DEM has no valid height in the area"));
        }
        finite.iter().map(|&v| v as f64).sum::<f64>() / finite.len() as f64 * z_scale + z_off
    };
    let (pix, off) = d.pixel_map(&frame, &terrain, zref)?;
    terrain
        .data
        .par_iter_mut()
        .zip(pix.par_iter().zip(off.par_iter()))
        .for_each(|(t, (p, c))| {
            if let Some(v) = bilinear(
                &hv,
                mask.as_deref(),
                win.2,
                win.3,
                p[0] - win.0 as f32,
                p[1] - win.1 as f32,
            ) {
                *t = (v as f64 * z_scale + z_off + *c as f64) as f32;
            }
        });
    drop(hv);

    // Texture.
    let mut ores = o.pixel_size_m(&frame)?.max(0.02);
    let area = (r.2 - r.0) * (r.3 - r.1);
    if area / (ores * ores) > MAX_TEXTURE_PIXELS {
        ores = (area / MAX_TEXTURE_PIXELS).sqrt();
        tracing::warn!("orthophoto resampled at {ores:.2} m to fit memory");
    }
    let ow = ((r.2 - r.0) / ores).floor().max(2.0) as usize;
    let oh = ((r.3 - r.1) / ores).floor().max(2.0) as usize;
    let mut texture = Grid::new(r.0, r.1, ores, ow, oh, [0u8; 4]);
    let (pix, _) = o.pixel_map(&frame, &texture, zref)?;
    let win = o
        .window(&pix)
        .ok_or_else(|| Error::Geometry("the area does not cover any orthophoto pixel".into()))?;
    let nb = o.ds.raster_count();
    let color_bands: Vec<usize> = if nb >= 3 {
        vec![1, 2, 3]
    } else {
        vec![1, 1, 1]
    };
    let mut chans = Vec::new();
    for &b in &color_bands[..if nb >= 3 { 3 } else { 1 }] {
        let mut v = o.read_f32(b, win)?;
        let band = o.ds.rasterband(b).map_err(|e| map_err(ortho, e))?;
        if band.band_type() != gdal::raster::GdalDataType::UInt8 {
            let hi = v
                .iter()
                .copied()
                .filter(|x| x.is_finite())
                .fold(0f32, f32::max);
            if hi > 255.0 {
                let s = 255.0 / hi;
                v.iter_mut().for_each(|x| *x *= s);
            } else if hi <= 1.0 {
                v.iter_mut().for_each(|x| *x *= 255.0);
            }
        }
        chans.push(v);
    }
    let mut valid = o.read_mask(1, win)?;
    if nb == 4 || nb == 2 {
        let alpha = o.read_f32(nb, win)?;
        let a: Vec<u8> = alpha.iter().map(|&x| u8::from(x > 0.0)).collect();
        valid = Some(match valid {
            Some(m) => m
                .iter()
                .zip(&a)
                .map(|(p, q)| u8::from(*p > 0 && *q > 0))
                .collect(),
            None => a,
        });
    }
    texture
        .data
        .par_iter_mut()
        .zip(pix.par_iter())
        .for_each(|(t, p)| {
            let (x, y) = (p[0] - win.0 as f32, p[1] - win.1 as f32);
            let mut rgb = [0u8; 4];
            for k in 0..3 {
                let ch = &chans[k.min(chans.len() - 1)];
                match bilinear(ch, valid.as_deref(), win.2, win.3, x, y) {
                    Some(v) => rgb[k] = v.round().clamp(0.0, 255.0) as u8,
                    None => return,
                }
            }
            rgb[3] = 255;
            *t = rgb;
        });
    Ok(MapData {
        frame,
        terrain,
        texture,
        source: format!("{} + {}", ortho.display(), dem.display()),
    })
}

/// Writes an ENU map as two GeoTIFFs in a transverse Mercator CRS centred on the frame origin
/// (`units` "m"; "ft": feet across, heights in metres without a unit, the ambiguous case; "ft-z":
/// heights in feet too, the band's unit type "ft"), so the GDAL path can be exercised with files of
/// a known truth.
pub fn write_geotiff(map: &MapData, ortho: &Path, dem: &Path, units: &str) -> Result<(), Error> {
    let o = map.frame.origin;
    let (unit, k) = match units {
        "ft" | "ft-z" => ("ft", 0.3048),
        _ => ("m", 1.0),
    };
    let kz = if units == "ft-z" { k } else { 1.0 };
    let proj = format!(
        "+proj=tmerc +lat_0={} +lon_0={} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +towgs84=0,0,0 +units={unit} +no_defs",
        o.lat_deg, o.lon_deg
    );
    let srs = SpatialRef::from_proj4(&proj).map_err(|e| map_err(ortho, e))?;
    let wkt = srs.to_wkt().map_err(|e| map_err(ortho, e))?;
    let drv = gdal::DriverManager::get_driver_by_name("GTiff").map_err(|e| map_err(ortho, e))?;
    let t = &map.texture;
    let mut ds = drv
        .create_with_band_type::<u8, _>(ortho, t.width, t.height, 4)
        .map_err(|e| map_err(ortho, e))?;
    let (x0, _, _, y1) = t.extent();
    ds.set_geo_transform(&[x0 / k, t.res / k, 0.0, y1 / k, 0.0, -t.res / k])
        .map_err(|e| map_err(ortho, e))?;
    ds.set_projection(&wkt).map_err(|e| map_err(ortho, e))?;
    for b in 0..4 {
        let mut data = vec![0u8; t.width * t.height];
        for row in 0..t.height {
            for col in 0..t.width {
                data[(t.height - 1 - row) * t.width + col] = t.at(col, row)[b];
            }
        }
        let mut band = ds.rasterband(b + 1).map_err(|e| map_err(ortho, e))?;
        let mut buf = gdal::raster::Buffer::new((t.width, t.height), data);
        band.write((0, 0), (t.width, t.height), &mut buf)
            .map_err(|e| map_err(ortho, e))?;
        if b == 3 {
            band.set_color_interpretation(gdal::raster::ColorInterpretation::AlphaBand)
                .map_err(|e| map_err(ortho, e))?;
        }
    }
    let h = &map.terrain;
    let mut ds = drv
        .create_with_band_type::<f32, _>(dem, h.width, h.height, 1)
        .map_err(|e| map_err(dem, e))?;
    let (x0, _, _, y1) = h.extent();
    ds.set_geo_transform(&[x0 / k, h.res / k, 0.0, y1 / k, 0.0, -h.res / k])
        .map_err(|e| map_err(dem, e))?;
    ds.set_projection(&wkt).map_err(|e| map_err(dem, e))?;
    let mut data = vec![0f32; h.width * h.height];
    for row in 0..h.height {
        for col in 0..h.width {
            let v = h.at(col, row);
            // Heights in feet for "ft-z", as a US state-plane DSM has them.
            data[(h.height - 1 - row) * h.width + col] = if v.is_finite() {
                (f64::from(v) / kz) as f32
            } else {
                -9999.0
            };
        }
    }
    let mut band = ds.rasterband(1).map_err(|e| map_err(dem, e))?;
    band.set_no_data_value(Some(-9999.0))
        .map_err(|e| map_err(dem, e))?;
    let mut buf = gdal::raster::Buffer::new((h.width, h.height), data);
    band.write((0, 0), (h.width, h.height), &mut buf)
        .map_err(|e| map_err(dem, e))?;
    drop(ds);
    if units == "ft-z" {
        // The band's unit type where GDAL keeps what a format cannot hold (its PAM side file;
        // the gdal crate has no setter for it): the loader must read the heights as feet.
        let mut aux = dem.as_os_str().to_owned();
        aux.push(".aux.xml");
        std::fs::write(
            &aux,
            "<PAMDataset>\n  <PAMRasterBand band=\"1\">\n    <UnitType>ft</UnitType>\n  </PAMRasterBand>\n</PAMDataset>\n",
        )
        .map_err(|e| Error::io(std::path::PathBuf::from(aux), e))?;
    }
    Ok(())
}
