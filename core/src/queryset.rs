//! Query sets on disk: `camera.toml` (intrinsics and optional OpenCV distortion), `images/` (PNG or
//! JPEG), an optional `truth.csv` (`image,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg`, the last
//! three may be empty) and an optional `attitude.csv` (`image,tilt_deg,roll_deg,sigma_deg`: the
//! camera's gravity direction as the vehicle's IMU knows it, with its 1-sigma angle).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::localize::{AttitudePrior, QueryCamera};
use crate::Error;

/// `camera.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraFile {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub k1: f64,
    #[serde(default)]
    pub k2: f64,
    #[serde(default)]
    pub p1: f64,
    #[serde(default)]
    pub p2: f64,
    #[serde(default)]
    pub k3: f64,
}

impl CameraFile {
    /// Reads a `camera.toml` and gives the query camera it describes.
    pub fn read(path: &Path) -> Result<QueryCamera, Error> {
        let text =
            std::fs::read_to_string(path).map_err(|e| qerr(path, format!("cannot read: {e}")))?;
        let cam: CameraFile = toml::from_str(&text).map_err(|e| qerr(path, e))?;
        // The file named once, before the reason.
        cam.query_camera().map_err(|e| match e {
            Error::Config(why) => qerr(path, why),
            e => e,
        })
    }

    /// The query camera it describes.
    pub fn query_camera(&self) -> Result<QueryCamera, Error> {
        let dist = [self.k1, self.k2, self.p1, self.p2, self.k3];
        if dist.iter().any(|d| !d.is_finite()) {
            return Err(Error::Config(format!(
                "distortion coefficients must be finite numbers, got k1={} k2={} p1={} p2={} k3={}",
                self.k1, self.k2, self.p1, self.p2, self.k3
            )));
        }
        Ok(QueryCamera {
            camera: Camera::new(self.width, self.height, self.fx, self.fy, self.cx, self.cy)?,
            dist: [self.k1, self.k2, self.p1, self.p2, self.k3],
        })
    }

    /// From a query camera.
    pub fn from_query(q: &QueryCamera) -> Self {
        let c = q.camera;
        let d = q.dist;
        Self {
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            k1: d[0],
            k2: d[1],
            p1: d[2],
            p2: d[3],
            k3: d[4],
        }
    }
}

/// One row of `truth.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub lat: f64,
    pub lon: f64,
    pub alt_m: f64,
    pub heading_deg: Option<f64>,
    pub tilt_deg: Option<f64>,
    pub roll_deg: Option<f64>,
}

/// The header of `truth.csv`.
pub const TRUTH_HEADER: &str = "image,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg";

/// An opened query set.
#[derive(Debug, Clone)]
pub struct QuerySet {
    pub dir: PathBuf,
    pub camera: QueryCamera,
    /// Image files, sorted by name.
    pub images: Vec<PathBuf>,
    /// Truth by image file name.
    pub truth: BTreeMap<String, Truth>,
    /// Attitude priors by image file name (`attitude.csv`; empty without one).
    pub attitude: BTreeMap<String, AttitudePrior>,
}

/// The header of `attitude.csv`.
pub const ATTITUDE_HEADER: &str = "image,tilt_deg,roll_deg,sigma_deg";

fn qerr(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Config(format!("{}: {msg}", path.display()))
}

impl QuerySet {
    /// Opens a query set directory.
    pub fn open(dir: &Path) -> Result<Self, Error> {
        let camera = CameraFile::read(&dir.join("camera.toml"))?;
        let idir = dir.join("images");
        let rd = std::fs::read_dir(&idir)
            .map_err(|e| qerr(&idir, format!("cannot list images: {e}")))?;
        let mut images: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension()
                    .map(|e| {
                        matches!(
                            e.to_string_lossy().to_ascii_lowercase().as_str(),
                            "png" | "jpg" | "jpeg"
                        )
                    })
                    .unwrap_or(false)
            })
            .collect();
        images.sort();
        let tp = dir.join("truth.csv");
        let truth = if tp.exists() {
            match_truth(&tp, read_truth(&tp)?, &images)?
        } else {
            BTreeMap::new()
        };
        let ap = dir.join("attitude.csv");
        let attitude = if ap.exists() {
            match_truth(&ap, read_attitude(&ap)?, &images)?
        } else {
            BTreeMap::new()
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            camera,
            images,
            truth,
            attitude,
        })
    }

    /// Replaces the attitude priors with those of another `attitude.csv` (or none).
    pub fn with_attitude(mut self, path: Option<&Path>) -> Result<Self, Error> {
        self.attitude = match path {
            Some(p) => match_truth(p, read_attitude(p)?, &self.images)?,
            None => BTreeMap::new(),
        };
        Ok(self)
    }

    /// Replaces the attitude priors with those each photo carries in its own metadata (the DJI
    /// gimbal angles of its XMP packet, [`crate::xmp`]) at `sigma_deg`; photos without are left
    /// without a prior, as is a photo whose packet cannot be read (a warning names it: one bad
    /// file does not stop a flight, as a bad image does not).
    pub fn with_photo_attitude(mut self, sigma_deg: f64) -> Self {
        let mut attitude = BTreeMap::new();
        for p in &self.images {
            let Some(n) = p.file_name() else { continue };
            match crate::xmp::photo_attitude(p, sigma_deg) {
                Ok(Some(a)) => {
                    attitude.insert(n.to_string_lossy().to_string(), a);
                }
                Ok(None) => {}
                Err(e) => tracing::warn!("no attitude prior for {}: {e}", p.display()),
            }
        }
        self.attitude = attitude;
        self
    }
}

/// Reads `attitude.csv`.
pub fn read_attitude(path: &Path) -> Result<BTreeMap<String, AttitudePrior>, Error> {
    let mut out = BTreeMap::new();
    for (line, f) in read_rows(path, ATTITUDE_HEADER)? {
        let num = |s: &str| required(path, line, s);
        let a = AttitudePrior {
            tilt_deg: num(&f[1])?,
            roll_deg: num(&f[2])?,
            sigma_deg: num(&f[3])?,
        };
        if !(a.tilt_deg.abs() <= 90.0
            && a.roll_deg.abs() <= 180.0
            && a.sigma_deg > 0.0
            && a.sigma_deg <= 90.0)
        {
            return Err(qerr(
                path,
                format!(
                    "line {line}: tilt must be in [-90, 90], roll in [-180, 180] and sigma in (0, 90] degrees"
                ),
            ));
        }
        out.insert(f[0].trim().to_string(), a);
    }
    Ok(out)
}

/// Writes `attitude.csv`.
pub fn write_attitude(path: &Path, rows: &[(String, AttitudePrior)]) -> Result<(), Error> {
    let mut s = String::from(ATTITUDE_HEADER);
    s.push('\n');
    for (name, a) in rows {
        s.push_str(&format!(
            "{name},{:.4},{:.4},{:.4}\n",
            a.tilt_deg, a.roll_deg, a.sigma_deg
        ));
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}

/// Keys truth rows by image file name, matching a row by the file name or by its stem
/// (`IMG_0001` or `IMG_0001.png` for `images/IMG_0001.jpg`). A truth file none of whose rows names
/// an image is an error, not an evaluation without truth.
fn match_truth<T>(
    path: &Path,
    rows: BTreeMap<String, T>,
    images: &[PathBuf],
) -> Result<BTreeMap<String, T>, Error> {
    let stem = |s: &str| {
        Path::new(s)
            .file_stem()
            .map(|x| x.to_string_lossy().to_string())
            .unwrap_or_default()
    };
    let mut by_name: BTreeMap<String, String> = BTreeMap::new();
    for p in images {
        if let Some(n) = p.file_name().map(|n| n.to_string_lossy().to_string()) {
            by_name.insert(n.clone(), n.clone());
            by_name.entry(stem(&n)).or_insert(n);
        }
    }
    let total = rows.len();
    let mut out = BTreeMap::new();
    for (k, t) in rows {
        let hit = by_name.get(&k).or_else(|| by_name.get(&stem(&k)));
        if let Some(n) = hit {
            out.insert(n.clone(), t);
        }
    }
    if total > 0 && out.is_empty() && !images.is_empty() {
        return Err(qerr(
            path,
            format!(
                "none of its {total} rows names an image in images/ (by file name or stem, e.g. {}): check the image column",
                images
                    .first()
                    .and_then(|p| p.file_name())
                    .map(|n| n.to_string_lossy().to_string())
                    .unwrap_or_default()
            ),
        ));
    }
    Ok(out)
}

/// A field that is not a number.
#[derive(Debug, thiserror::Error)]
#[error("'{0}' is not a number")]
struct NotANumber(String);

/// An optional number: an empty field is `None`.
fn opt(s: &str) -> Result<Option<f64>, NotANumber> {
    let s = s.trim();
    if s.is_empty() {
        Ok(None)
    } else {
        s.parse().map(Some).map_err(|_| NotANumber(s.to_string()))
    }
}

/// The rows of a comma-separated file whose first line is `header`: (line number, fields), blank
/// lines skipped; every row has as many fields as the header.
fn read_rows(path: &Path, header: &str) -> Result<Vec<(usize, Vec<String>)>, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| qerr(path, e))?;
    let mut lines = text.lines();
    let found = lines.next().unwrap_or("").trim();
    if found != header {
        return Err(qerr(
            path,
            format!("header must be '{header}', found '{found}'"),
        ));
    }
    let fields = header.split(',').count();
    let mut out = Vec::new();
    for (n, l) in lines.enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        let f: Vec<String> = l.split(',').map(String::from).collect();
        if f.len() != fields {
            return Err(qerr(
                path,
                format!("line {}: expected {fields} fields", n + 2),
            ));
        }
        out.push((n + 2, f));
    }
    Ok(out)
}

/// A number that must be there, with the file and line in the error.
fn required(path: &Path, line: usize, s: &str) -> Result<f64, Error> {
    match opt(s) {
        Ok(Some(v)) => Ok(v),
        Ok(None) => Err(qerr(path, format!("line {line}: empty"))),
        Err(e) => Err(qerr(path, format!("line {line}: {e}"))),
    }
}

/// Reads `truth.csv`.
pub fn read_truth(path: &Path) -> Result<BTreeMap<String, Truth>, Error> {
    let mut out = BTreeMap::new();
    for (line, f) in read_rows(path, TRUTH_HEADER)? {
        let num = |s: &str| required(path, line, s);
        let o = |s: &str| opt(s).map_err(|e| qerr(path, format!("line {line}: {e}")));
        let t = Truth {
            lat: num(&f[1])?,
            lon: num(&f[2])?,
            alt_m: num(&f[3])?,
            heading_deg: o(&f[4])?,
            tilt_deg: o(&f[5])?,
            roll_deg: o(&f[6])?,
        };
        let angles = [t.heading_deg, t.tilt_deg, t.roll_deg];
        let valid = t.lat.is_finite()
            && t.lat.abs() <= 90.0
            && t.lon.is_finite()
            && t.lon.abs() <= 360.0
            && t.alt_m.is_finite()
            && angles.iter().flatten().all(|a| a.is_finite());
        if !valid {
            return Err(qerr(
                path,
                format!(
                    "line {line}: lat must be in [-90, 90], lon in [-360, 360], and every value finite"
                ),
            ));
        }
        out.insert(f[0].trim().to_string(), t);
    }
    Ok(out)
}

/// Writes `truth.csv`.
pub fn write_truth(path: &Path, rows: &[(String, Truth)]) -> Result<(), Error> {
    let mut s = String::from(TRUTH_HEADER);
    s.push('\n');
    let f = |v: Option<f64>| v.map(|x| format!("{x:.4}")).unwrap_or_default();
    for (name, t) in rows {
        s.push_str(&format!(
            "{name},{:.9},{:.9},{:.3},{},{},{}\n",
            t.lat,
            t.lon,
            t.alt_m,
            f(t.heading_deg),
            f(t.tilt_deg),
            f(t.roll_deg)
        ));
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}
