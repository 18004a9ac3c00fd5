//! A run's fixes in the formats GIS and ground-station tools read: GeoJSON, KML and GPX, written
//! through GDAL/OGR's own drivers from `poses.csv` (the same file `localize` and the pipeline's sink
//! write), with the truth when there is one.
//!
//! What goes in each file (WGS84 longitude/latitude; heights as in `poses.csv`, metres above the WGS84
//! ellipsoid):
//! - GeoJSON (RFC 7946): one feature per frame (`kind` = `fix`; a point for an accepted frame, no
//!   geometry for a rejected one, `status` saying why), the track of accepted fixes (`track`), each fix's
//!   horizontal 1-sigma region (`sigma1`: the circle of radius `sigma_h_m`, the radial RMS the fix
//!   claims), and the truth's points and track (`truth`, `truth_track`) when given.
//! - KML: the same as folders `fixes`, `track`, `sigma1`, `truth`, `truth_track` (rejected frames are
//!   left out: KML has no place without a position).
//! - GPX: accepted fixes as waypoints (name = image, `ele`, sigma and inliers as extensions) and the
//!   tracks `fixes` and `truth`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gdal::spatial_ref::{AxisMappingStrategy, SpatialRef};
use gdal::vector::OGRwkbGeometryType as Wkb;
use gdal::vector::{Feature, FieldValue, Geometry, LayerAccess, LayerOptions, OGRFieldType};
use gdal::DriverManager;

use crate::geodesy::{EnuFrame, Geodetic};
use crate::queryset::Truth;
use crate::Error;

/// One row of `poses.csv`: a frame, accepted (`status` = "ok", with a position) or not.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseRow {
    pub image: String,
    pub status: String,
    /// Latitude, longitude (deg) and height (m), for accepted frames.
    pub position: Option<Geodetic>,
    pub heading_deg: Option<f64>,
    pub inliers: Option<i64>,
    pub sigma_h_m: Option<f64>,
    pub sigma_v_m: Option<f64>,
    pub latency_ms: Option<f64>,
}

fn out_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Output {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// Reads a run's `poses.csv` (the header names the columns; `image`, `status`, `lat`, `lon` and
/// `alt_m` are required). An accepted row without a finite position is an error, not a silent skip.
pub fn read_poses(path: &Path) -> Result<Vec<PoseRow>, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines
        .next()
        .ok_or_else(|| out_err(path, "empty file (no header)"))?
        .split(',')
        .map(str::trim)
        .collect();
    let col = |n: &str| head.iter().position(|h| *h == n);
    let need =
        |n: &str| col(n).ok_or_else(|| out_err(path, format!("no column `{n}` in the header")));
    let (ci, cs, cla, clo, cal) = (
        need("image")?,
        need("status")?,
        need("lat")?,
        need("lon")?,
        need("alt_m")?,
    );
    let (ch, cin, csh, csv, clat) = (
        col("heading_deg"),
        col("inliers"),
        col("sigma_h_m"),
        col("sigma_v_m"),
        col("latency_ms"),
    );
    let mut rows = Vec::new();
    for (k, l) in lines.enumerate() {
        let line = k + 2;
        if l.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = l.split(',').map(str::trim).collect();
        let get = |c: Option<usize>| c.and_then(|i| f.get(i)).copied().unwrap_or("");
        let num = |c: Option<usize>| -> Result<Option<f64>, Error> {
            let s = get(c);
            if s.is_empty() {
                return Ok(None);
            }
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(Some(v)),
                _ => Err(out_err(
                    path,
                    format!("line {line}: `{s}` is not a finite number"),
                )),
            }
        };
        let image = get(Some(ci)).to_string();
        let status = get(Some(cs)).to_string();
        if image.is_empty() || status.is_empty() {
            return Err(out_err(path, format!("line {line}: no image or status")));
        }
        let position = match (num(Some(cla))?, num(Some(clo))?, num(Some(cal))?) {
            (Some(lat), Some(lon), Some(alt)) => {
                if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
                    return Err(out_err(
                        path,
                        format!("line {line}: lat {lat}, lon {lon} out of range"),
                    ));
                }
                Some(Geodetic {
                    lat_deg: lat,
                    lon_deg: lon,
                    alt_m: alt,
                })
            }
            _ => None,
        };
        if status == "ok" && position.is_none() {
            return Err(out_err(
                path,
                format!("line {line}: an accepted fix without a position"),
            ));
        }
        rows.push(PoseRow {
            image,
            status,
            position,
            heading_deg: num(ch)?,
            inliers: num(cin)?.map(|v| v as i64),
            sigma_h_m: num(csh)?,
            sigma_v_m: num(csv)?,
            latency_ms: num(clat)?,
        });
    }
    Ok(rows)
}

/// A GIS format [`export`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    GeoJson,
    Kml,
    Gpx,
}

impl Format {
    pub const ALL: [Format; 3] = [Format::GeoJson, Format::Kml, Format::Gpx];

    /// The file name extension.
    pub fn extension(self) -> &'static str {
        match self {
            Format::GeoJson => "geojson",
            Format::Kml => "kml",
            Format::Gpx => "gpx",
        }
    }

    fn driver(self) -> &'static str {
        match self {
            Format::GeoJson => "GeoJSON",
            Format::Kml => "KML",
            Format::Gpx => "GPX",
        }
    }

    /// Parses `geojson`, `kml` or `gpx`.
    pub fn parse(s: &str) -> Option<Format> {
        match s.to_ascii_lowercase().as_str() {
            "geojson" | "json" => Some(Format::GeoJson),
            "kml" => Some(Format::Kml),
            "gpx" => Some(Format::Gpx),
            _ => None,
        }
    }
}

/// What [`export`] wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub files: Vec<PathBuf>,
    pub frames: usize,
    pub accepted: usize,
    pub with_truth: usize,
}

/// Points of the circle of radius `r` metres about `g` (closed ring, 36 segments), as (lon, lat).
pub fn sigma_ring(g: Geodetic, r: f64) -> Vec<(f64, f64)> {
    let frame = EnuFrame::new(g);
    (0..=36)
        .map(|k| {
            let a = (k % 36) as f64 * std::f64::consts::TAU / 36.0;
            let p = frame.to_geodetic([r * a.cos(), r * a.sin(), 0.0]);
            (p.lon_deg, p.lat_deg)
        })
        .collect()
}

fn wgs84() -> Result<SpatialRef, gdal::errors::GdalError> {
    let mut srs = SpatialRef::from_epsg(4326)?;
    // Longitude first, as GeoJSON, KML and GPX store it (EPSG:4326's own axis order is lat, lon).
    srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    Ok(srs)
}

fn point(g: Geodetic) -> Result<Geometry, gdal::errors::GdalError> {
    let mut p = Geometry::empty(Wkb::wkbPoint25D)?;
    p.add_point((g.lon_deg, g.lat_deg, g.alt_m));
    Ok(p)
}

fn line(points: &[Geodetic]) -> Result<Geometry, gdal::errors::GdalError> {
    let mut l = Geometry::empty(Wkb::wkbLineString25D)?;
    for g in points {
        l.add_point((g.lon_deg, g.lat_deg, g.alt_m));
    }
    Ok(l)
}

fn ring_polygon(ring: &[(f64, f64)]) -> Result<Geometry, gdal::errors::GdalError> {
    let mut r = Geometry::empty(Wkb::wkbLinearRing)?;
    for &p in ring {
        r.add_point_2d(p);
    }
    let mut poly = Geometry::empty(Wkb::wkbPolygon)?;
    poly.add_geometry(r)?;
    Ok(poly)
}

/// A feature to write: geometry (or none) and field values by name.
struct Item {
    layer: &'static str,
    geometry: Option<Geometry>,
    fields: Vec<(&'static str, FieldValue)>,
}

/// The features of a run, in one list for every format (each format groups them its own way).
fn items(
    rows: &[PoseRow],
    truth: &BTreeMap<String, Truth>,
) -> Result<Vec<Item>, gdal::errors::GdalError> {
    let mut out = Vec::new();
    let s = |v: &str| FieldValue::StringValue(v.to_string());
    let d = |v: Option<f64>| v.map(FieldValue::RealValue);
    let mut track = Vec::new();
    let mut truth_track = Vec::new();
    for r in rows {
        let mut fields = vec![("name", s(&r.image)), ("status", s(&r.status))];
        for (n, v) in [
            ("sigma_h_m", r.sigma_h_m),
            ("sigma_v_m", r.sigma_v_m),
            ("heading_deg", r.heading_deg),
            ("latency_ms", r.latency_ms),
        ] {
            if let Some(v) = d(v) {
                fields.push((n, v));
            }
        }
        if let Some(i) = r.inliers {
            fields.push(("inliers", FieldValue::Integer64Value(i)));
        }
        let t = lookup_truth(truth, &r.image);
        if let (Some(p), Some(t)) = (r.position.filter(|_| r.status == "ok"), t) {
            let f = EnuFrame::new(Geodetic {
                lat_deg: t.lat,
                lon_deg: t.lon,
                alt_m: t.alt_m,
            });
            let e = f.to_enu(p);
            fields.push(("err_h_m", FieldValue::RealValue(e[0].hypot(e[1]))));
            fields.push((
                "err_3d_m",
                FieldValue::RealValue((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt()),
            ));
        }
        let accepted = r.status == "ok";
        let geometry = match (accepted, r.position) {
            (true, Some(p)) => {
                track.push(p);
                Some(point(p)?)
            }
            _ => None,
        };
        if let (true, Some(p), Some(sh)) = (accepted, r.position, r.sigma_h_m) {
            out.push(Item {
                layer: "sigma1",
                geometry: Some(ring_polygon(&sigma_ring(p, sh))?),
                fields: vec![
                    ("name", s(&r.image)),
                    ("sigma_h_m", FieldValue::RealValue(sh)),
                ],
            });
        }
        out.push(Item {
            layer: "fixes",
            geometry,
            fields,
        });
        if let Some(t) = t {
            let g = Geodetic {
                lat_deg: t.lat,
                lon_deg: t.lon,
                alt_m: t.alt_m,
            };
            truth_track.push(g);
            out.push(Item {
                layer: "truth",
                geometry: Some(point(g)?),
                fields: vec![("name", s(&r.image))],
            });
        }
    }
    if track.len() >= 2 {
        out.push(Item {
            layer: "track",
            geometry: Some(line(&track)?),
            fields: vec![("name", s("fixes"))],
        });
    }
    if truth_track.len() >= 2 {
        out.push(Item {
            layer: "truth_track",
            geometry: Some(line(&truth_track)?),
            fields: vec![("name", s("truth"))],
        });
    }
    Ok(out)
}

/// The truth row of an image, by file name or by stem (as the localizer matches them).
pub fn lookup_truth<'a>(truth: &'a BTreeMap<String, Truth>, image: &str) -> Option<&'a Truth> {
    truth.get(image).or_else(|| {
        let stem = Path::new(image).file_stem()?.to_str()?;
        truth.get(stem)
    })
}

fn field_type(v: &FieldValue) -> OGRFieldType::Type {
    match v {
        FieldValue::RealValue(_) => OGRFieldType::OFTReal,
        FieldValue::Integer64Value(_) | FieldValue::IntegerValue(_) => OGRFieldType::OFTInteger64,
        _ => OGRFieldType::OFTString,
    }
}

/// Writes one format's file.
fn write_one(format: Format, path: &Path, items: &[Item]) -> Result<(), gdal::errors::GdalError> {
    let driver = DriverManager::get_driver_by_name(format.driver())?;
    let mut ds = driver.create_vector_only(path)?;
    let srs = wgs84()?;
    // Which layers each format gets, and under which name.
    let groups: Vec<(&str, Vec<&Item>, Wkb::Type)> = match format {
        // GeoJSON holds one layer: every item, told apart by `kind`.
        Format::GeoJson => vec![("run", items.iter().collect(), Wkb::wkbUnknown)],
        Format::Kml => ["fixes", "track", "sigma1", "truth", "truth_track"]
            .iter()
            .map(|&n| {
                let v: Vec<&Item> = items
                    .iter()
                    .filter(|i| i.layer == n && i.geometry.is_some())
                    .collect();
                (n, v, Wkb::wkbUnknown)
            })
            .filter(|(_, v, _)| !v.is_empty())
            .collect(),
        Format::Gpx => vec![
            (
                "waypoints",
                items
                    .iter()
                    .filter(|i| i.layer == "fixes" && i.geometry.is_some())
                    .collect(),
                Wkb::wkbPoint,
            ),
            (
                "tracks",
                items
                    .iter()
                    .filter(|i| i.layer == "track" || i.layer == "truth_track")
                    .collect(),
                Wkb::wkbMultiLineString,
            ),
        ],
    };
    let layer_opts: &[&str] = match format {
        Format::GeoJson => &["RFC7946=YES", "COORDINATE_PRECISION=9", "WRITE_NAME=NO"],
        _ => &[],
    };
    for (name, group, ty) in groups {
        let layer = ds.create_layer(LayerOptions {
            name,
            srs: Some(&srs),
            ty,
            options: Some(layer_opts),
        })?;
        // The fields of every item of the layer, in first-seen order (GPX has its own schema:
        // name and desc, the rest as extensions).
        let mut names: Vec<(String, OGRFieldType::Type)> = Vec::new();
        let mut add = |n: &str, t| {
            if !names.iter().any(|(m, _)| m == n) {
                names.push((n.to_string(), t));
            }
        };
        if format == Format::GeoJson {
            add("kind", OGRFieldType::OFTString);
        }
        for it in &group {
            for (n, v) in &it.fields {
                let n = match (format, *n) {
                    (Format::Kml, "name") => "Name",
                    (_, n) => n,
                };
                add(n, field_type(v));
            }
        }
        if format != Format::Gpx {
            let defs: Vec<(&str, OGRFieldType::Type)> =
                names.iter().map(|(n, t)| (n.as_str(), *t)).collect();
            layer.create_defn_fields(&defs)?;
        }
        for it in group {
            let mut f = Feature::new(layer.defn())?;
            let mut set = |n: &str, v: &FieldValue| -> Result<(), gdal::errors::GdalError> {
                if let Ok(i) = f.field_index(n) {
                    f.set_field(i, v)?;
                }
                Ok(())
            };
            if format == Format::GeoJson {
                set("kind", &FieldValue::StringValue(kind(it.layer).to_string()))?;
            }
            let mut desc = Vec::new();
            for (n, v) in &it.fields {
                match (format, *n) {
                    (Format::Kml, "name") => set("Name", v)?,
                    (Format::Gpx, "name") => set("name", v)?,
                    (Format::Gpx, n) => desc.push(format!("{n}={}", value_text(v))),
                    (_, n) => set(n, v)?,
                }
            }
            if let (Format::Gpx, Some(g)) = (format, &it.geometry) {
                // GPX keeps the height in <ele>, a field of its own.
                if it.layer == "fixes" && g.point_count() == 1 {
                    set("ele", &FieldValue::RealValue(g.get_point(0).2))?;
                }
            }
            if format == Format::Gpx && !desc.is_empty() {
                set("desc", &FieldValue::StringValue(desc.join("; ")))?;
            }
            if let Some(g) = &it.geometry {
                let g = if format == Format::Gpx && it.layer.ends_with("track") {
                    let mut m = Geometry::empty(Wkb::wkbMultiLineString25D)?;
                    m.add_geometry(g.clone())?;
                    m
                } else {
                    g.clone()
                };
                f.set_geometry(g)?;
            }
            f.create(&layer)?;
        }
    }
    Ok(())
}

fn kind(layer: &str) -> &str {
    match layer {
        "fixes" => "fix",
        other => other,
    }
}

fn value_text(v: &FieldValue) -> String {
    match v {
        FieldValue::RealValue(x) => format!("{x:.3}"),
        FieldValue::Integer64Value(x) => x.to_string(),
        FieldValue::IntegerValue(x) => x.to_string(),
        FieldValue::StringValue(s) => s.clone(),
        other => format!("{other:?}"),
    }
}

/// Writes `STEM.geojson`, `STEM.kml`, `STEM.gpx` (the formats asked for) into `out` from a run's
/// rows and, where given, the truth (rows matched by image name or stem). Existing files are replaced.
pub fn export(
    rows: &[PoseRow],
    truth: &BTreeMap<String, Truth>,
    out: &Path,
    stem: &str,
    formats: &[Format],
) -> Result<Exported, Error> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let items = items(rows, truth).map_err(|e| out_err(out, e.to_string()))?;
    let mut files = Vec::new();
    for &f in formats {
        let path = out.join(format!("{stem}.{}", f.extension()));
        if path.exists() {
            std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
        }
        write_one(f, &path, &items).map_err(|e| out_err(&path, e.to_string()))?;
        files.push(path);
    }
    Ok(Exported {
        files,
        frames: rows.len(),
        accepted: rows.iter().filter(|r| r.status == "ok").count(),
        with_truth: rows
            .iter()
            .filter(|r| lookup_truth(truth, &r.image).is_some())
            .count(),
    })
}
