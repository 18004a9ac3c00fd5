//! The build itself: map loading, pose grid, then per view render -> local features -> 3D points ->
//! global descriptor, checkpointed in chunks and assembled into a database at the end.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use geoloc_core::camera::{Camera, Pose};
use geoloc_core::db::{
    self, DbWriter, FeatureInfo, GridInfo, KeypointRecord, Manifest, ShardInfo, ViewRecord,
};
use geoloc_core::features::{self, FeatureConfig, GlobalKind, LocalExtractor, LocalFeatures};
use geoloc_core::geodesy::Geodetic;
use geoloc_core::image::RgbView;
use geoloc_core::map::MapData;
use geoloc_core::onnx::{file_sha256, hex, EffnetDescriptor};
use geoloc_core::render::{back_project, render, RenderOptions, Rendered};
use geoloc_core::synth::{generate, SynthParams};
use geoloc_core::vlad::Codebook;
use geoloc_core::{features::ImageDescriptor, maploader};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use crate::chunk::{read_chunk, write_chunk};
use crate::config::AreaConfig;
use crate::grid::{make_grid, polygon_enu, PoseGrid};
use crate::BuildError;

pub(crate) const CHUNK: usize = 32;
const CODEBOOK_VIEWS: usize = 96;
/// Most descriptor rows the VLAD codebook's k-means sees.
pub(crate) const CODEBOOK_SAMPLES: usize = 60_000;

/// How to run a build.
#[derive(Debug, Clone, Default)]
pub struct BuildOptions {
    pub out: PathBuf,
    pub resume: bool,
    /// `(index, count)`: build only slice `index` of `count`.
    pub shard: Option<(usize, usize)>,
    pub progress: bool,
    /// Set (by a signal handler) to stop at the next checkpoint with [`BuildError::Interrupted`].
    pub stop: Option<Arc<AtomicBool>>,
    /// The area's VLAD codebook, trained once by [`train_shared_codebook`] (`build-db
    /// --codebook-only`) and read by every shard instead of trained by each; refused unless it was
    /// trained for this config, map, models and grid.
    pub codebook: Option<PathBuf>,
}

/// Where a build's time went, summed over views (seconds of wall time per step; steps run one after
/// another, each parallel inside).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StepTimes {
    pub map: f64,
    pub render: f64,
    pub features: f64,
    pub points: f64,
    pub global: f64,
    pub io: f64,
}

/// What a build did.
#[derive(Debug, Clone)]
pub struct BuildReport {
    pub manifest: Manifest,
    pub poses_total: usize,
    pub views_built: usize,
    pub views_resumed: usize,
    pub seconds_total: f64,
    pub steps: StepTimes,
}

/// Loads the map of a config: the synthetic area, or the GDAL rasters cropped to the search area plus
/// the distance a camera of the grid can see.
pub fn load_map(cfg: &AreaConfig, cam: &Camera) -> Result<MapData, BuildError> {
    let mut map = load_map_full(cfg, cam)?;
    if let Some(r) = cfg.map.ortho_resolution_m {
        map.coarsen_texture(r);
    }
    if let Some([e, n]) = cfg.map.ortho_shift_m {
        map.texture.x0 += e;
        map.texture.y0 += n;
    }
    Ok(map)
}

fn load_map_full(cfg: &AreaConfig, cam: &Camera) -> Result<MapData, BuildError> {
    if let Some(s) = &cfg.map.synthetic {
        return Ok(generate(&SynthParams {
            seed: s.seed,
            size_m: s.size_m,
            origin: Geodetic {
                lat_deg: s.origin[0],
                lon_deg: s.origin[1],
                alt_m: 0.0,
            },
            ..SynthParams::default()
        }));
    }
    let (Some(o), Some(d)) = (&cfg.map.ortho, &cfg.map.dem) else {
        return Err(BuildError::Config("[map] needs ortho and dem".into()));
    };
    let poly = cfg.area_polygon();
    let origin = cfg.area_centre();
    let frame = geoloc_core::geodesy::EnuFrame::new(Geodetic {
        lat_deg: origin.0,
        lon_deg: origin.1,
        alt_m: 0.0,
    });
    let pe = polygon_enu(&frame, &poly);
    let (x0, y0, x1, y1) = pe
        .iter()
        .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
            (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
        });
    let margin = visible_margin(cfg, cam);
    let region = (x0 - margin, y0 - margin, x1 + margin, y1 + margin);
    Ok(maploader::load_gdal(
        &cfg.resolve(o),
        &cfg.resolve(d),
        origin,
        region,
    )?)
}

/// How far beyond the search area a camera of the grid can see (bounded by `max_range_m`).
fn visible_margin(cfg: &AreaConfig, cam: &Camera) -> f64 {
    let half_v = cam.vfov_deg() / 2.0;
    let half_h = (cam.hfov_deg() / 2.0).to_radians();
    let mut m: f64 = 0.0;
    for &alt in &cfg.grid.altitudes_agl_m {
        for &t in &cfg.grid.tilts_deg {
            let top = t - half_v;
            let d = if top <= 1.0 {
                cfg.render.max_range_m
            } else {
                alt / top.to_radians().tan()
            };
            m = m.max(d / half_h.cos());
        }
    }
    m.min(cfg.render.max_range_m) + 20.0
}

/// Usable-pixel mask: valid and with a valid 5x5 neighbourhood (keypoints on the map's edge would
/// describe the black void, which a real camera never sees).
fn keypoint_mask(r: &Rendered) -> Vec<bool> {
    let (w, h) = (r.width, r.height);
    // Integral image of invalid pixels; a pixel is usable when its 5x5 window has none.
    let mut ii = vec![0u32; (w + 1) * (h + 1)];
    for v in 0..h {
        let mut row = 0u32;
        for u in 0..w {
            row += u32::from(!r.valid(u, v));
            ii[(v + 1) * (w + 1) + u + 1] = ii[v * (w + 1) + u + 1] + row;
        }
    }
    let mut m = vec![false; w * h];
    for v in 2..h.saturating_sub(2) {
        for u in 2..w.saturating_sub(2) {
            let (u0, v0, u1, v1) = (u - 2, v - 2, u + 3, v + 3);
            let bad = ii[v1 * (w + 1) + u1] + ii[v0 * (w + 1) + u0]
                - ii[v0 * (w + 1) + u1]
                - ii[v1 * (w + 1) + u0];
            m[v * w + u] = bad == 0;
        }
    }
    m
}

/// Keypoints with their 3D points from the depth map; drops those without depth.
fn lift(
    cam: &Camera,
    pose: &Pose,
    r: &Rendered,
    f: &LocalFeatures,
) -> (Vec<KeypointRecord>, Vec<usize>) {
    let (mut recs, mut keep) = (Vec::new(), Vec::new());
    for (i, k) in f.keypoints.iter().enumerate() {
        let Some(d) = r.depth_at(k[0] as f64, k[1] as f64) else {
            continue;
        };
        let p = back_project(cam, pose, k[0] as f64, k[1] as f64, d);
        recs.push(KeypointRecord {
            u: k[0],
            v: k[1],
            x: p[0] as f32,
            y: p[1] as f32,
            z: p[2] as f32,
            score: f.scores[i],
        });
        keep.push(i);
    }
    (recs, keep)
}

pub(crate) struct Backends {
    fc: FeatureConfig,
    /// ONNX local extractors (empty for OpenCV backends). On the CPU: one single-threaded session per
    /// configured thread, each describing its share of a chunk's views (measured faster than one
    /// session with all threads: the model's small convolutions scale poorly across threads). On a
    /// GPU: one session.
    onnx_local: Vec<Box<dyn LocalExtractor>>,
    effnet: Option<EffnetDescriptor>,
}

impl Backends {
    pub(crate) fn new(fc: &FeatureConfig) -> Result<Self, BuildError> {
        let onnx_local = if geoloc_core::extractors::parallel_extractors(fc.local) {
            Vec::new()
        } else {
            let (sessions, threads) = if fc.execution.provider == geoloc_core::onnx::Provider::Cpu {
                (fc.threads.max(1), 1)
            } else {
                (1, fc.threads.max(1))
            };
            let one = FeatureConfig {
                threads,
                ..fc.clone()
            };
            (0..sessions)
                .map(|_| geoloc_core::extractors::local_extractor(&one))
                .collect::<Result<Vec<_>, _>>()?
        };
        let effnet = match (&fc.global, &fc.global_model) {
            (GlobalKind::Effnet, Some(p)) => {
                Some(EffnetDescriptor::new(p, fc.threads, &fc.execution)?)
            }
            (GlobalKind::Effnet, None) => {
                return Err(BuildError::Config("effnet needs a model".into()))
            }
            _ => None,
        };
        Ok(Self {
            fc: fc.clone(),
            onnx_local,
            effnet,
        })
    }

    /// Local features of rendered views, in order (parallel over views in every backend).
    fn extract(
        &mut self,
        views: &[(Rendered, Vec<bool>)],
    ) -> Result<Vec<LocalFeatures>, BuildError> {
        fn img(r: &Rendered) -> Result<RgbView<'_>, geoloc_core::Error> {
            RgbView::new(r.width, r.height, &r.rgb)
        }
        if !self.onnx_local.is_empty() {
            let per = views.len().div_ceil(self.onnx_local.len()).max(1);
            let parts: Vec<Result<Vec<LocalFeatures>, BuildError>> = self
                .onnx_local
                .par_iter_mut()
                .zip(views.par_chunks(per))
                .map(|(e, part)| {
                    part.iter()
                        .map(|(r, m)| Ok(e.extract(img(r)?, Some(m))?))
                        .collect()
                })
                .collect();
            let mut out = Vec::with_capacity(views.len());
            for p in parts {
                out.extend(p?);
            }
            return Ok(out);
        }
        let fc = self.fc.clone();
        views
            .par_iter()
            .map_init(
                || geoloc_core::extractors::local_extractor(&fc),
                |e, (r, m)| match e {
                    Ok(e) => Ok(e.extract(img(r)?, Some(m))?),
                    Err(err) => Err(BuildError::Core(geoloc_core::Error::Backend(
                        err.to_string(),
                    ))),
                },
            )
            .collect()
    }
}

/// The fixed, shard-independent sample of the grid that trains the VLAD codebook.
pub(crate) fn codebook_sample(poses: &[Pose]) -> Vec<Pose> {
    let step = (poses.len() / CODEBOOK_VIEWS).max(1);
    poses
        .iter()
        .step_by(step)
        .take(CODEBOOK_VIEWS)
        .copied()
        .collect()
}

/// Trains the VLAD codebook on descriptor rows (`dim` wide) from the sample views.
pub(crate) fn train_codebook(rows: &[f32], dim: usize, k: usize) -> Result<Codebook, BuildError> {
    let n = rows.len() / dim.max(1);
    let stride = (n / CODEBOOK_SAMPLES).max(1);
    let sampled: Vec<f32> = (0..n)
        .step_by(stride)
        .flat_map(|i| rows[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    Codebook::train(&sampled, dim, k, 0x6765_6f6c).ok_or_else(|| {
        BuildError::State(format!(
            "too few local features ({n}) in the sample views to train a {k}-word VLAD codebook: \
             is the map textured, and does the camera see it?"
        ))
    })
}

/// Makes database views from poses: render -> keypoint mask -> local features -> 3D points ->
/// global descriptor, timing each step.
pub(crate) struct ViewMaker<'a> {
    pub map: &'a MapData,
    pub cam: &'a Camera,
    pub ropts: RenderOptions,
    pub backends: Backends,
    pub enc: features::DescEncoding,
    pub steps: StepTimes,
    /// Views rendered and described for the VLAD codebook that this build also stores: kept
    /// (depth and features; the colour is not needed once described) until their chunk comes,
    /// so that no view is rendered and described twice.
    kept: Vec<(Pose, Rendered, LocalFeatures)>,
}

/// The renderer's settings for every view of a config's loaded map: its range, and the terrain's
/// height range found once instead of per view.
pub fn render_options(cfg: &AreaConfig, map: &MapData) -> RenderOptions {
    RenderOptions {
        max_range_m: cfg.render.max_range_m,
        height_range: map.terrain.min_max(),
        ..RenderOptions::default()
    }
}

/// The pose grid of a config over its loaded map.
pub fn pose_grid(cfg: &AreaConfig, map: &MapData, cam: &Camera) -> Result<PoseGrid, BuildError> {
    let g = &cfg.grid;
    make_grid(
        map,
        cam,
        &cfg.area_polygon(),
        &g.altitudes_agl_m,
        &g.tilts_deg,
        g.heading_step_deg,
        g.spacing_m,
    )
}

impl<'a> ViewMaker<'a> {
    /// A view maker with the config's render settings and no time spent yet.
    pub fn new(
        cfg: &AreaConfig,
        map: &'a MapData,
        cam: &'a Camera,
        backends: Backends,
        enc: features::DescEncoding,
    ) -> Self {
        Self {
            map,
            cam,
            ropts: render_options(cfg, map),
            backends,
            enc,
            steps: StepTimes::default(),
            kept: Vec::new(),
        }
    }

    /// Rendered views with their local features: those kept from the codebook's sample, the
    /// others rendered (in parallel) and described now.
    pub fn local(&mut self, poses: &[Pose]) -> Result<Vec<(Rendered, LocalFeatures)>, BuildError> {
        let mut have: Vec<Option<(Rendered, LocalFeatures)>> = poses
            .iter()
            .map(|p| {
                let k = self.kept.iter().position(|(q, _, _)| q == p)?;
                let (_, r, f) = self.kept.swap_remove(k);
                Some((r, f))
            })
            .collect();
        let missing: Vec<Pose> = poses
            .iter()
            .zip(&have)
            .filter(|(_, h)| h.is_none())
            .map(|(p, _)| *p)
            .collect();
        let mut made = self.local_new(&missing)?.into_iter();
        for h in have.iter_mut().filter(|h| h.is_none()) {
            *h = made.next();
        }
        have.into_iter()
            .map(|h| h.ok_or_else(|| BuildError::State("a view was not made".into())))
            .collect()
    }

    /// Renders `poses` (in parallel) and extracts their local features.
    fn local_new(&mut self, poses: &[Pose]) -> Result<Vec<(Rendered, LocalFeatures)>, BuildError> {
        if poses.is_empty() {
            return Ok(Vec::new());
        }
        let t = Instant::now();
        let (map, cam, ropts) = (self.map, self.cam, &self.ropts);
        let views: Vec<(Rendered, Vec<bool>)> = poses
            .par_iter()
            .map(|p| {
                let r = render(map, cam, p, ropts);
                let m = keypoint_mask(&r);
                (r, m)
            })
            .collect();
        self.steps.render += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let feats = self.backends.extract(&views)?;
        self.steps.features += t.elapsed().as_secs_f64();
        Ok(views.into_iter().map(|(r, _)| r).zip(feats).collect())
    }

    /// Renders `poses` and appends their local descriptors, as f32 rows, to `rows` (the VLAD
    /// codebook's training data); returns the row width (None without any keypoint). The views
    /// for which `stored` holds are kept for [`ViewMaker::records`].
    pub fn descriptor_rows(
        &mut self,
        poses: &[Pose],
        rows: &mut Vec<f32>,
        stored: impl Fn(&Pose) -> bool,
    ) -> Result<Option<usize>, BuildError> {
        let mut dim = None;
        let mut row = Vec::new();
        for (p, (mut r, f)) in poses.iter().zip(self.local(poses)?) {
            for i in 0..f.descriptors.len() {
                f.descriptors.row_f32(i, &mut row);
                dim = Some(row.len());
                rows.extend_from_slice(&row);
            }
            if stored(p) {
                r.rgb = Vec::new();
                self.kept.push((*p, r, f));
            }
        }
        Ok(dim)
    }

    /// Trains the area's VLAD codebook of `k` words on the fixed sample of `grid` (the same for
    /// every shard, [`codebook_sample`]); the sample views for which `stored` holds are kept for
    /// [`ViewMaker::records`]. `None` when `stopped` says so between chunks.
    pub fn train_area_codebook(
        &mut self,
        grid: &[Pose],
        k: usize,
        progress: bool,
        stopped: impl Fn() -> bool,
        stored: impl Fn(&Pose) -> bool,
    ) -> Result<Option<Codebook>, BuildError> {
        let sample = codebook_sample(grid);
        let mut pb = Progress::new(progress, sample.len() as u64, "codebook");
        let (mut rows, mut dim) = (Vec::new(), 0);
        for part in sample.chunks(CHUNK) {
            if stopped() {
                pb.finish();
                return Ok(None);
            }
            dim = self
                .descriptor_rows(part, &mut rows, &stored)?
                .unwrap_or(dim);
            pb.inc(part.len() as u64);
        }
        pb.finish();
        train_codebook(&rows, dim, k).map(Some)
    }

    /// Complete database records of `poses`.
    pub fn records(
        &mut self,
        poses: &[Pose],
        codebook: Option<&Codebook>,
    ) -> Result<Vec<ViewRecord>, BuildError> {
        let views = self.local(poses)?;
        let t = Instant::now();
        let cam = self.cam;
        let lifted: Vec<(Vec<KeypointRecord>, LocalFeatures)> = poses
            .par_iter()
            .zip(&views)
            .map(|(pose, (r, f))| {
                let (kps, keep) = lift(cam, pose, r, f);
                (kps, f.select(&keep))
            })
            .collect();
        self.steps.points += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut recs = Vec::with_capacity(poses.len());
        for ((pose, (r, _)), (kps, f)) in poses.iter().zip(&views).zip(lifted) {
            let global = match (codebook, self.backends.effnet.as_mut()) {
                (Some(cb), _) => cb.aggregate(&f),
                (None, Some(e)) => e.describe(RgbView::new(r.width, r.height, &r.rgb)?)?,
                (None, None) => return Err(BuildError::State("no global backend".into())),
            };
            recs.push(ViewRecord {
                pose: *pose,
                global,
                keypoints: kps,
                descriptors: db::encode_descriptors(&f.descriptors, self.enc)?,
                coverage: r.valid_fraction() as f32,
            });
        }
        self.steps.global += t.elapsed().as_secs_f64();
        Ok(recs)
    }
}

/// The SHA-256 of every model file a feature config names, by file name.
fn model_hashes(
    fc: &FeatureConfig,
) -> Result<std::collections::BTreeMap<String, String>, BuildError> {
    let mut models = std::collections::BTreeMap::new();
    for p in [&fc.local_model, &fc.global_model].into_iter().flatten() {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        models.insert(name, file_sha256(p)?);
    }
    Ok(models)
}

/// First line of a shared codebook file; the build hash, the clusters and the width follow it,
/// then the centroids as little-endian f32.
const SHARED_CODEBOOK_MAGIC: &str = "geoloc-codebook 1";

/// Trains an area's VLAD codebook alone, exactly as a build would, and writes it to `out` with
/// the build hash it belongs to (`geoloc build-db --codebook-only`): the shards of a cluster build
/// read it (`--codebook`) instead of each rendering and describing the sample views and running
/// k-means. `Ok(false)`, and nothing written, when the config's global descriptor needs no
/// codebook (EffNet).
pub fn train_shared_codebook(
    cfg: &AreaConfig,
    out: &Path,
    progress: bool,
) -> Result<bool, BuildError> {
    let cam = cfg.camera()?;
    let fc = cfg.feature_config()?;
    if fc.global != GlobalKind::Vlad {
        return Ok(false);
    }
    let models = model_hashes(&fc)?;
    let backends = Backends::new(&fc)?;
    let map = load_map(cfg, &cam)?;
    let grid = pose_grid(cfg, &map, &cam)?;
    let hash = build_hash(cfg, &fc, &cam, &map, &grid, &models);
    let (enc, _) = fc.local.encoding();
    let mut maker = ViewMaker::new(cfg, &map, &cam, backends, enc);
    let cb = maker
        .train_area_codebook(&grid.poses, fc.vlad_clusters, progress, || false, |_| false)?
        .ok_or_else(|| BuildError::State("codebook training stopped".into()))?;
    let mut bytes = format!("{SHARED_CODEBOOK_MAGIC} {hash} {} {}\n", cb.k, cb.dim).into_bytes();
    bytes.extend_from_slice(bytemuck::cast_slice(&cb.centroids));
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| geoloc_core::Error::io(dir, e))?;
    }
    let tmp = out.with_extension("tmp");
    std::fs::write(&tmp, &bytes).map_err(|e| geoloc_core::Error::io(&tmp, e))?;
    std::fs::rename(&tmp, out).map_err(|e| geoloc_core::Error::io(out, e))?;
    Ok(true)
}

/// Reads a codebook written by [`train_shared_codebook`], refusing one of another build (config,
/// map, models or grid: the hash differs) or a damaged one.
fn read_shared_codebook(path: &Path, hash: &str, k: usize) -> Result<Codebook, BuildError> {
    let bad = |why: &str| {
        BuildError::Config(format!(
            "--codebook {}: {why}; train it with `geoloc build-db --config <this config> --codebook-only --out FILE`",
            path.display()
        ))
    };
    // Unreadable is bad input too (exit 2, not a transient I/O error to retry).
    let bytes = std::fs::read(path).map_err(|e| bad(&format!("cannot read it ({e})")))?;
    let nl = bytes
        .iter()
        .position(|&b| b == b'\n')
        .ok_or_else(|| bad("not a codebook file"))?;
    let head = String::from_utf8_lossy(&bytes[..nl]).to_string();
    let fields: Vec<&str> = head.split_whitespace().collect();
    let [m0, m1, h, kk, dd] = fields[..] else {
        return Err(bad("not a codebook file"));
    };
    if format!("{m0} {m1}") != SHARED_CODEBOOK_MAGIC {
        return Err(bad("not a codebook file"));
    }
    if h != hash {
        return Err(bad(
            "trained for another config, map, models or grid than this build's",
        ));
    }
    let (Ok(fk), Ok(dim)) = (kk.parse::<usize>(), dd.parse::<usize>()) else {
        return Err(bad("damaged header"));
    };
    let data = &bytes[nl + 1..];
    if fk != k || dim == 0 || data.len() != k * dim * 4 {
        return Err(bad("damaged: its size does not match its header"));
    }
    let centroids: Vec<f32> = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if !centroids.iter().all(|v| v.is_finite()) {
        return Err(bad("damaged: non-finite centroids"));
    }
    Ok(Codebook { k, dim, centroids })
}

fn build_hash(
    cfg: &AreaConfig,
    fc: &FeatureConfig,
    cam: &Camera,
    map: &MapData,
    grid: &PoseGrid,
    models: &std::collections::BTreeMap<String, String>,
) -> String {
    let mut h = Sha256::new();
    h.update(format!("v{}", db::VERSION));
    h.update(serde_json::to_string(&cfg.map).unwrap_or_default());
    h.update(serde_json::to_string(&cfg.grid).unwrap_or_default());
    h.update(serde_json::to_string(&cfg.render).unwrap_or_default());
    h.update(serde_json::to_string(cam).unwrap_or_default());
    let mut fc2 = fc.clone();
    fc2.local_model = None;
    fc2.global_model = None;
    fc2.threads = 0;
    h.update(serde_json::to_string(&fc2).unwrap_or_default());
    h.update(serde_json::to_string(models).unwrap_or_default());
    h.update(format!("{:?}", map.frame.origin));
    h.update(grid.poses.len().to_le_bytes());
    hex(&h.finalize())[..32].to_string()
}

/// A progress bar on a terminal; without one (batch logs, CI), a line every 10 % with rate and ETA.
struct Progress {
    bar: ProgressBar,
    plain: bool,
    len: u64,
    pos: u64,
    msg: String,
    next_pct: u64,
    start: Instant,
}

impl Progress {
    fn new(show: bool, len: u64, msg: &str) -> Self {
        use std::io::IsTerminal;
        let tty = std::io::stderr().is_terminal();
        let bar = if show && tty {
            let b = ProgressBar::new(len);
            b.set_style(
                ProgressStyle::with_template(
                    "{msg:>10} [{bar:40}] {pos}/{len} views, {per_sec}, eta {eta}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b.set_message(msg.to_string());
            b
        } else {
            ProgressBar::hidden()
        };
        Self {
            bar,
            plain: show && !tty,
            len,
            pos: 0,
            msg: msg.to_string(),
            next_pct: 10,
            start: Instant::now(),
        }
    }

    fn inc(&mut self, n: u64) {
        self.bar.inc(n);
        self.pos += n;
        if self.plain && self.len > 0 {
            let pct = self.pos * 100 / self.len;
            if pct >= self.next_pct {
                let dt = self.start.elapsed().as_secs_f64();
                let rate = self.pos as f64 / dt.max(1e-9);
                eprintln!(
                    "{}: {}/{} views ({pct} %), {rate:.1} views/s, eta {:.0} s",
                    self.msg,
                    self.pos,
                    self.len,
                    (self.len - self.pos) as f64 / rate.max(1e-9)
                );
                self.next_pct = (pct / 10 + 1) * 10;
            }
        }
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// Runs a build (or one shard of it) into `opts.out`.
pub fn build(cfg: &AreaConfig, opts: &BuildOptions) -> Result<BuildReport, BuildError> {
    let t0 = Instant::now();
    let cam = cfg.camera()?;
    let fc = cfg.feature_config()?;
    if opts.out.exists() {
        return Err(BuildError::State(format!(
            "{} already exists; choose another --out or remove it",
            opts.out.display()
        )));
    }
    let models = model_hashes(&fc)?;
    // Load backends before the (possibly long) map step, so a bad model fails fast.
    let backends = Backends::new(&fc)?;
    let t = Instant::now();
    let map = load_map(cfg, &cam)?;
    let t_map = t.elapsed().as_secs_f64();
    let area = cfg.area_polygon();
    let g = &cfg.grid;
    let grid = pose_grid(cfg, &map, &cam)?;
    let total = grid.poses.len();
    let (si, sn) = opts.shard.unwrap_or((0, 1));
    if sn == 0 || si >= sn {
        return Err(BuildError::Config(format!(
            "--shard {si}/{sn}: the index must be below the count"
        )));
    }
    let first = total * si / sn;
    let last = total * (si + 1) / sn;
    let (enc, desc_dim) = fc.local.encoding();
    let dbytes = db::desc_bytes(enc, desc_dim);
    let global_dim_est = match fc.global {
        GlobalKind::Vlad => {
            fc.vlad_clusters
                * if enc == features::DescEncoding::Bits {
                    desc_dim * 8
                } else {
                    desc_dim
                }
        }
        GlobalKind::Effnet => 1280,
    };
    let per_view = 48 + 8 + global_dim_est * 4 + fc.max_keypoints * (24 + dbytes);
    let hash = build_hash(cfg, &fc, &cam, &map, &grid, &models);
    if opts.progress {
        eprintln!(
            "grid: {} positions ({:.1} m spacing{}) x {} altitudes x {} tilts x {} headings = {} poses{}",
            grid.positions,
            grid.spacing_m,
            if g.spacing_m.is_none() { ", default rule" } else { "" },
            g.altitudes_agl_m.len(),
            g.tilts_deg.len(),
            grid.headings.len(),
            total,
            if sn > 1 { format!(", this shard {si}/{sn}: poses {first}..{last}") } else { String::new() }
        );
        if grid.dropped_positions > 0 {
            eprintln!(
                "grid: {} positions dropped (no DEM ground below them)",
                grid.dropped_positions
            );
        }
        eprintln!(
            "estimated database size: {:.1} MB (at most {:.1} KB per view: {} keypoints, {}-d {:?} global)",
            (last - first) as f64 * per_view as f64 / 1e6,
            per_view as f64 / 1e3,
            fc.max_keypoints,
            global_dim_est,
            fc.global
        );
    }

    // Work directory for checkpoints.
    let name = opts
        .out
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "db".into());
    let work = opts.out.with_file_name(format!("{name}.partial"));
    let stamp = work.join("build-hash");
    if work.exists() {
        if !opts.resume {
            return Err(BuildError::State(format!(
                "{} holds an interrupted build: pass --resume to continue it, or remove it",
                work.display()
            )));
        }
        let old = std::fs::read_to_string(&stamp).unwrap_or_default();
        if old.trim() != format!("{hash} {si}/{sn}") {
            return Err(BuildError::State(format!(
                "{} belongs to a build with another config, map, models or shard: remove it to start afresh",
                work.display()
            )));
        }
    } else {
        std::fs::create_dir_all(&work).map_err(|e| geoloc_core::Error::io(&work, e))?;
        std::fs::write(&stamp, format!("{hash} {si}/{sn}"))
            .map_err(|e| geoloc_core::Error::io(&stamp, e))?;
    }

    // One build of one path at a time: a second job given the same --out is refused, not interleaved.
    let lock_path = work.join("lock");
    let lock =
        std::fs::File::create(&lock_path).map_err(|e| geoloc_core::Error::io(&lock_path, e))?;
    if lock.try_lock().is_err() {
        return Err(BuildError::State(format!(
            "another build is writing {} (its lock {} is held): give each job its own --out",
            opts.out.display(),
            lock_path.display()
        )));
    }

    let mut maker = ViewMaker::new(cfg, &map, &cam, backends, enc);
    maker.steps.map = t_map;
    let stopped = || opts.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst));
    let interrupted = |done: usize| BuildError::Interrupted {
        done,
        total: last - first,
        partial: work.clone(),
    };

    // VLAD codebook from a fixed, shard-independent sample of the whole grid.
    let codebook = if fc.global == GlobalKind::Vlad {
        let cb_path = work.join("codebook.bin");
        let existing = std::fs::read(&cb_path)
            .ok()
            .filter(|b| b.len() % 4 == 0 && !b.is_empty());
        let cb = if let Some(b) = existing {
            let c: Vec<f32> = b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            Codebook {
                k: fc.vlad_clusters,
                dim: c.len() / fc.vlad_clusters,
                centroids: c,
            }
        } else {
            let cb = match &opts.codebook {
                Some(shared) => read_shared_codebook(shared, &hash, fc.vlad_clusters)?,
                None => {
                    let mine = &grid.poses[first..last];
                    maker
                        .train_area_codebook(
                            &grid.poses,
                            fc.vlad_clusters,
                            opts.progress,
                            stopped,
                            |p| mine.contains(p),
                        )?
                        .ok_or_else(|| interrupted(0))?
                }
            };
            let tmp = cb_path.with_extension("tmp");
            std::fs::write(&tmp, bytemuck::cast_slice(&cb.centroids))
                .map_err(|e| geoloc_core::Error::io(&tmp, e))?;
            std::fs::rename(&tmp, &cb_path).map_err(|e| geoloc_core::Error::io(&cb_path, e))?;
            cb
        };
        Some(cb)
    } else {
        None
    };

    // Views, chunk by chunk.
    let poses = &grid.poses[first..last];
    let nchunks = poses.len().div_ceil(CHUNK);
    let mut pb = Progress::new(opts.progress, poses.len() as u64, "views");
    let (mut built, mut resumed) = (0, 0);
    let mut global_dim = None;
    for c in 0..nchunks {
        let path = work.join(format!("chunk-{c:06}.bin"));
        let part = &poses[c * CHUNK..((c + 1) * CHUNK).min(poses.len())];
        if let Some(v) = read_chunk(&path)
            .filter(|v| v.len() == part.len() && v.iter().zip(part).all(|(a, b)| a.pose == *b))
        {
            resumed += v.len();
            global_dim = v.first().map(|x| x.global.len()).or(global_dim);
            pb.inc(part.len() as u64);
            continue;
        }
        if stopped() {
            pb.finish();
            return Err(interrupted(built + resumed));
        }
        let recs = maker.records(part, codebook.as_ref())?;
        global_dim = recs.first().map(|r| r.global.len()).or(global_dim);
        let t = Instant::now();
        write_chunk(&path, &recs)?;
        maker.steps.io += t.elapsed().as_secs_f64();
        built += recs.len();
        pb.inc(part.len() as u64);
    }
    pb.finish();
    if stopped() {
        return Err(interrupted(built + resumed));
    }
    let t_assemble = Instant::now();

    // Assemble the database.
    let global_dim = global_dim.unwrap_or(global_dim_est);
    let mut w = DbWriter::create(&opts.out, global_dim, dbytes)?;
    for c in 0..nchunks {
        let path = work.join(format!("chunk-{c:06}.bin"));
        let views = read_chunk(&path).ok_or_else(|| {
            BuildError::State(format!(
                "checkpoint {} vanished or is corrupt",
                path.display()
            ))
        })?;
        for v in &views {
            w.push(v)?;
        }
    }
    // A small map picture for plots: the search area and a quarter of its size around it.
    let pe = polygon_enu(&map.frame, &area);
    let (x0, y0, x1, y1) = pe
        .iter()
        .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
            (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
        });
    let pad = 0.25 * (x1 - x0).max(y1 - y0);
    let (ov, ob) = geoloc_core::map::overview(&map, (x0 - pad, y0 - pad, x1 + pad, y1 + pad), 1024);
    w.add_file("overview.png", ov.encode(".png", None)?);
    let manifest = Manifest {
        format: db::FORMAT.into(),
        version: db::VERSION,
        db_id: String::new(),
        created_by: format!("geoloc {}", env!("CARGO_PKG_VERSION")),
        origin: map.frame.origin,
        camera: cam,
        grid: GridInfo {
            spacing_m: grid.spacing_m,
            altitudes_agl_m: g.altitudes_agl_m.clone(),
            tilts_deg: g.tilts_deg.clone(),
            heading_step_deg: 360.0 / grid.headings.len() as f64,
            area,
            build_hash: hash,
        },
        shard: ShardInfo {
            index: si,
            count: sn,
            first_pose: first,
            poses_total: total,
        },
        features: FeatureInfo {
            config: fc.clone(),
            desc_encoding: enc,
            desc_dim,
            global_dim,
            model_sha256: models,
        },
        views: 0,
        keypoints: 0,
        map_source: map.source.clone(),
        map_resolution_m: Some(map.texture_resolution_m()),
        map_error: Some(geoloc_core::localize::MapError::new(
            map.texture_resolution_m(),
            map.terrain.res,
            cfg.map.coregistration_sigma_m,
            cfg.map.dsm_sigma_m,
        )),
        overview: Some(db::OverviewInfo {
            min_x: ob.0,
            min_y: ob.1,
            max_x: ob.2,
            max_y: ob.3,
        }),
        files: Default::default(),
        retrieval: Some(cfg.retrieval.clone()),
        index_settings: Some(cfg.index.clone()),
        index: None,
        checksum: String::new(),
    };
    let manifest = w.finish(manifest, codebook.as_ref())?;
    drop(lock);
    std::fs::remove_dir_all(&work).map_err(|e| geoloc_core::Error::io(&work, e))?;
    maker.steps.io += t_assemble.elapsed().as_secs_f64();
    Ok(BuildReport {
        manifest,
        poses_total: total,
        views_built: built,
        views_resumed: resumed,
        seconds_total: t0.elapsed().as_secs_f64(),
        steps: maker.steps,
    })
}

/// Default output folder next to a config: `<config stem>.db`.
pub fn default_out(config: &Path) -> PathBuf {
    config.with_extension("db")
}
