//! Simulated flights: a query set made from a map. A smooth trajectory over the search area with
//! positions and headings off the grid, altitude varying around the nominal, tilt varying (30-60 deg by
//! default), small roll, and the photometric changes of a real camera: exposure, gamma, colour cast,
//! blur, noise, vignetting, JPEG compression, and lens distortion written into the image (and given in
//! `camera.toml`).

use std::path::Path;

use geoloc_core::camera::{Camera, Pose};
use geoloc_core::image::RgbImage;
use geoloc_core::localize::{AttitudePrior, QueryCamera};
use geoloc_core::queryset::{write_attitude, write_truth, CameraFile, Truth};
use geoloc_core::render::{render, RenderOptions};
use opencv::core::{Mat, Point2f, Size, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};
use rayon::prelude::*;

use crate::config::AreaConfig;
use crate::error::BuildError;
use crate::grid::polygon_enu;

/// Flight settings.
#[derive(Debug, Clone)]
pub struct FlightOptions {
    pub frames: usize,
    pub seed: u64,
    /// Nominal altitude above ground (default: the first grid altitude).
    pub altitude_agl_m: Option<f64>,
    /// Relative altitude swing (0.2 = +-20 %).
    pub altitude_swing: f64,
    /// Instead of the swing: the altitude moves between these factors of the nominal (e.g.
    /// `[0.7, 1.5]` for an off-nominal flight).
    pub altitude_factors: Option<[f64; 2]>,
    pub tilt_min_deg: f64,
    pub tilt_max_deg: f64,
    pub max_roll_deg: f64,
    /// Photometric changes and lens distortion (off: clean pinhole renders).
    pub realistic: bool,
    /// Fraction of the search area's half-size the trajectory spans.
    pub extent: f64,
    /// Write `attitude.csv`: each frame's tilt and roll from the truth plus Gaussian noise of this
    /// 1-sigma (deg), as an IMU and camera mount would report them; `None` = no file.
    pub attitude_noise_deg: Option<f64>,
    /// The flight's own camera (another size, field of view or lens than the database's); it must
    /// cover the database camera's view after undistortion. `None`: [`flight_camera`].
    pub camera: Option<QueryCamera>,
}

impl Default for FlightOptions {
    fn default() -> Self {
        Self {
            frames: 60,
            seed: 1,
            altitude_agl_m: None,
            altitude_swing: 0.2,
            altitude_factors: None,
            tilt_min_deg: 30.0,
            tilt_max_deg: 60.0,
            max_roll_deg: 3.0,
            realistic: true,
            extent: 0.75,
            attitude_noise_deg: Some(1.0),
            camera: None,
        }
    }
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
}

/// The query camera of a simulated flight: the database camera with mild barrel distortion and a
/// slightly wider view, so that it covers the database camera after undistortion.
pub fn flight_camera(db: &Camera, realistic: bool) -> QueryCamera {
    if !realistic {
        return QueryCamera {
            camera: *db,
            dist: [0.0; 5],
        };
    }
    let mut c = *db;
    c.fx *= 0.93;
    c.fy *= 0.93;
    c.cx += 2.5;
    c.cy -= 1.5;
    QueryCamera {
        camera: c,
        dist: [-0.06, 0.012, 0.0004, -0.0003, 0.0],
    }
}

/// Renders what a distorted camera sees: an ideal pinhole render wide enough for every distorted
/// pixel, then remapped through the distortion model.
fn render_distorted(
    map: &geoloc_core::map::MapData,
    q: &QueryCamera,
    pose: &Pose,
    opts: &RenderOptions,
) -> Result<RgbImage, BuildError> {
    let c = q.camera;
    if q.dist.iter().all(|&d| d == 0.0) {
        let r = render(map, &c, pose, opts);
        return Ok(RgbImage::new(r.width, r.height, r.rgb)?);
    }
    // Undistorted positions (normalised) of every distorted pixel.
    let (w, h) = (c.width as usize, c.height as usize);
    let mut pts = Vector::<Point2f>::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            pts.push(Point2f::new(u as f32, v as f32));
        }
    }
    let k = Mat::from_slice_2d(&[[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])
        .map_err(geoloc_core::Error::from)?;
    let dist = Mat::from_slice(&q.dist)
        .map_err(geoloc_core::Error::from)?
        .try_clone()
        .map_err(geoloc_core::Error::from)?;
    let mut und = Vector::<Point2f>::new();
    calib3d::undistort_points(&pts, &mut und, &k, &dist, &Mat::default(), &Mat::default())
        .map_err(geoloc_core::Error::from)?;
    let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for p in und.iter() {
        x0 = x0.min(p.x);
        y0 = y0.min(p.y);
        x1 = x1.max(p.x);
        y1 = y1.max(p.y);
    }
    let (f, fy) = (c.fx, c.fy);
    let (iw, ih) = (
        ((x1 - x0) as f64 * f).ceil() as u32 + 4,
        ((y1 - y0) as f64 * fy).ceil() as u32 + 4,
    );
    let ideal = Camera::new(
        iw,
        ih,
        f,
        fy,
        -(x0 as f64) * f + 2.0,
        -(y0 as f64) * fy + 2.0,
    )?;
    let r = render(map, &ideal, pose, opts);
    let src = RgbImage::new(r.width, r.height, r.rgb)?.to_mat_rgb()?;
    let mx: Vec<f32> = und
        .iter()
        .map(|p| (p.x as f64 * f + ideal.cx) as f32)
        .collect();
    let my: Vec<f32> = und
        .iter()
        .map(|p| (p.y as f64 * fy + ideal.cy) as f32)
        .collect();
    let mxm = Mat::from_slice(&mx)
        .and_then(|m| m.reshape(1, h as i32)?.try_clone())
        .map_err(geoloc_core::Error::from)?;
    let mym = Mat::from_slice(&my)
        .and_then(|m| m.reshape(1, h as i32)?.try_clone())
        .map_err(geoloc_core::Error::from)?;
    let mut dst = Mat::default();
    imgproc::remap(
        &src,
        &mut dst,
        &mxm,
        &mym,
        imgproc::INTER_LINEAR,
        opencv::core::BORDER_CONSTANT,
        opencv::core::Scalar::all(0.0),
    )
    .map_err(geoloc_core::Error::from)?;
    Ok(RgbImage::new(
        w,
        h,
        dst.data_bytes().map_err(geoloc_core::Error::from)?.to_vec(),
    )?)
}

/// Exposure, gamma, colour cast, vignetting, blur and noise.
fn photometric(img: &RgbImage, rng: &mut Rng) -> Result<RgbImage, BuildError> {
    let gain = rng.range(0.75, 1.25);
    let gamma = rng.range(0.8, 1.25);
    let cast = [
        rng.range(0.92, 1.08),
        rng.range(0.95, 1.05),
        rng.range(0.92, 1.08),
    ];
    let vig = rng.range(0.15, 0.35);
    let noise = rng.range(1.5, 5.0);
    let blur = rng.range(0.0, 1.2);
    let (w, h) = (img.width, img.height);
    let (cx, cy, r2) = (w as f64 / 2.0, h as f64 / 2.0, (w * w + h * h) as f64 / 4.0);
    let mut seed = rng.0;
    let mut out = img.data.clone();
    for v in 0..h {
        for u in 0..w {
            let d2 = ((u as f64 - cx).powi(2) + (v as f64 - cy).powi(2)) / r2;
            let fall = 1.0 - vig * d2;
            for k in 0..3 {
                let i = (v * w + u) * 3 + k;
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                let n = ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * noise * 1.7;
                let x = (img.data[i] as f64 / 255.0 * gain * cast[k] * fall)
                    .clamp(0.0, 1.0)
                    .powf(gamma)
                    * 255.0
                    + n;
                out[i] = x.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    rng.0 = seed;
    let mut o = RgbImage::new(w, h, out)?;
    if blur > 0.3 {
        let m = o.to_mat_rgb()?;
        let mut b = Mat::default();
        imgproc::gaussian_blur(
            &m,
            &mut b,
            Size::new(0, 0),
            blur,
            blur,
            opencv::core::BORDER_REFLECT,
        )
        .map_err(geoloc_core::Error::from)?;
        o = RgbImage::new(
            w,
            h,
            b.data_bytes().map_err(geoloc_core::Error::from)?.to_vec(),
        )?;
    }
    Ok(o)
}

/// What a simulated flight wrote.
#[derive(Debug, Clone)]
pub struct FlightReport {
    pub frames: usize,
    pub length_m: f64,
    pub camera: QueryCamera,
}

/// Simulates a flight over the config's search area and writes a query set into `out`.
pub fn simulate_flight(
    cfg: &AreaConfig,
    out: &Path,
    opts: &FlightOptions,
) -> Result<FlightReport, BuildError> {
    if opts.frames == 0 {
        return Err(BuildError::Config(
            "a flight needs at least one frame".into(),
        ));
    }
    if !(opts.tilt_min_deg > 0.0
        && opts.tilt_max_deg <= 90.0
        && opts.tilt_min_deg <= opts.tilt_max_deg)
    {
        return Err(BuildError::Config(
            "tilts must satisfy 0 < min <= max <= 90".into(),
        ));
    }
    if let Some([lo, hi]) = opts.altitude_factors {
        if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
            return Err(BuildError::Config(format!(
                "altitude factors must satisfy 0 < low <= high, not {lo}..{hi}"
            )));
        }
    }
    let db_cam = cfg.camera()?;
    let mut flight_cfg = cfg.clone();
    flight_cfg.grid.tilts_deg = vec![opts.tilt_min_deg, opts.tilt_max_deg];
    let map = crate::build::load_map(&flight_cfg, &db_cam)?;
    let q = opts
        .camera
        .unwrap_or_else(|| flight_camera(&db_cam, opts.realistic));
    // A camera whose undistorted view does not cover the database camera's cannot be localized:
    // refused before anything is rendered, with the localizer's own reason.
    geoloc_core::localize::QueryPreparer::new(q, db_cam)
        .map_err(|e| BuildError::Config(format!("the flight's camera: {e}")))?;
    let poly = polygon_enu(&map.frame, &cfg.area_polygon());
    let (x0, y0, x1, y1) = poly
        .iter()
        .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
            (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
        });
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (ax, ay) = ((x1 - x0) / 2.0 * opts.extent, (y1 - y0) / 2.0 * opts.extent);
    let alt0 = opts.altitude_agl_m.unwrap_or(cfg.grid.altitudes_agl_m[0]);
    let mut rng = Rng(opts.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let (ph1, ph2, ph3, ph4) = (
        rng.range(0.0, std::f64::consts::TAU),
        rng.range(0.0, std::f64::consts::TAU),
        rng.range(0.0, std::f64::consts::TAU),
        rng.range(0.0, std::f64::consts::TAU),
    );
    // A figure-eight (Lissajous 1:2) over the area, sampled evenly in time.
    let path = |s: f64| {
        let a = std::f64::consts::TAU * s;
        (
            cx + ax * (a + ph1).sin(),
            cy + ay * (2.0 * (a + ph1)).sin() * 0.9,
        )
    };
    let mut poses = Vec::with_capacity(opts.frames);
    let mut length = 0.0;
    let mut last: Option<(f64, f64)> = None;
    for i in 0..opts.frames {
        let s = (i as f64 + 0.37) / opts.frames as f64;
        let (x, y) = path(s);
        let (xn, yn) = path(s + 1e-4);
        let travel = (xn - x).atan2(yn - y).to_degrees();
        let heading =
            (travel + 20.0 * (std::f64::consts::TAU * 3.0 * s + ph3).sin()).rem_euclid(360.0);
        let tm = (opts.tilt_min_deg + opts.tilt_max_deg) / 2.0;
        let ta = (opts.tilt_max_deg - opts.tilt_min_deg) / 2.0;
        let tilt = tm + ta * (std::f64::consts::TAU * 2.0 * s + ph4).sin();
        let roll = opts.max_roll_deg * (std::f64::consts::TAU * 5.0 * s).sin();
        let wave = (std::f64::consts::TAU * 1.5 * s + ph2).sin();
        let alt = match opts.altitude_factors {
            Some([lo, hi]) => alt0 * (lo + (hi - lo) * 0.5 * (1.0 + wave)),
            None => alt0 * (1.0 + opts.altitude_swing * wave),
        };
        let ground = map
            .ground_height(x, y, (alt * 0.5).max(5.0))
            .ok_or_else(|| {
                BuildError::Config("the flight passes over a place without DEM".into())
            })?;
        if let Some(l) = last {
            length += ((x - l.0).powi(2) + (y - l.1).powi(2)).sqrt();
        }
        last = Some((x, y));
        poses.push(Pose {
            position: [x, y, ground + alt],
            heading_deg: heading,
            tilt_deg: tilt,
            roll_deg: roll,
        });
    }
    let images = out.join("images");
    std::fs::create_dir_all(&images).map_err(|e| geoloc_core::Error::io(&images, e))?;
    let ropts = crate::view::render_options(cfg, &map);
    let seeds: Vec<u64> = (0..poses.len())
        .map(|_| (rng.next() * u64::MAX as f64) as u64 | 1)
        .collect();
    let names: Vec<String> = poses
        .par_iter()
        .zip(seeds.par_iter())
        .enumerate()
        .map(|(i, (p, &seed))| -> Result<String, BuildError> {
            let mut r = Rng(seed);
            let mut img = render_distorted(&map, &q, p, &ropts)?;
            let (name, bytes) = if opts.realistic {
                img = photometric(&img, &mut r)?;
                let quality = r.range(60.0, 90.0) as i32;
                (
                    format!("frame_{i:04}.jpg"),
                    img.encode(".jpg", Some(quality))?,
                )
            } else {
                (format!("frame_{i:04}.png"), img.encode(".png", None)?)
            };
            let path = images.join(&name);
            std::fs::write(&path, bytes).map_err(|e| geoloc_core::Error::io(&path, e))?;
            Ok(name)
        })
        .collect::<Result<_, _>>()?;
    let rows: Vec<(String, Truth)> = names
        .into_iter()
        .zip(&poses)
        .map(|(n, p)| {
            let g = map.frame.to_geodetic(p.position);
            (
                n,
                Truth {
                    lat: g.lat_deg,
                    lon: g.lon_deg,
                    alt_m: g.alt_m,
                    heading_deg: Some(p.heading_deg),
                    tilt_deg: Some(p.tilt_deg),
                    roll_deg: Some(p.roll_deg),
                },
            )
        })
        .collect();
    write_truth(&out.join("truth.csv"), &rows)?;
    if let Some(sigma) = opts.attitude_noise_deg {
        let mut rng = Rng(opts.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        let mut gauss = || {
            let (u1, u2) = (rng.next().max(1e-12), rng.next());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        };
        let att: Vec<(String, AttitudePrior)> = rows
            .iter()
            .zip(&poses)
            .map(|((n, _), p)| {
                let tilt = (p.tilt_deg + sigma * gauss()).clamp(-90.0, 90.0);
                let roll = p.roll_deg + sigma * gauss();
                (
                    n.clone(),
                    AttitudePrior {
                        tilt_deg: tilt,
                        roll_deg: roll,
                        sigma_deg: sigma.max(0.01),
                    },
                )
            })
            .collect();
        write_attitude(&out.join("attitude.csv"), &att)?;
    }
    let cf = toml::to_string(&CameraFile::from_query(&q))
        .map_err(|e| BuildError::Config(e.to_string()))?;
    let cp = out.join("camera.toml");
    std::fs::write(&cp, cf).map_err(|e| geoloc_core::Error::io(&cp, e))?;
    Ok(FlightReport {
        frames: poses.len(),
        length_m: length,
        camera: q,
    })
}
