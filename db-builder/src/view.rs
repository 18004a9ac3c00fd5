//! One database view: render -> keypoint mask -> local features -> 3D points -> global descriptor,
//! with the feature backends and the time each step took.

use std::time::Instant;

use geoloc_core::camera::{Camera, Pose};
use geoloc_core::db::{self, KeypointRecord, ViewRecord};
use geoloc_core::features::ImageDescriptor;
use geoloc_core::features::{self, FeatureConfig, GlobalKind, LocalExtractor, LocalFeatures};
use geoloc_core::image::RgbView;
use geoloc_core::map::MapData;
use geoloc_core::onnx::EffnetDescriptor;
use geoloc_core::render::{back_project, render, RenderOptions, Rendered};
use geoloc_core::vlad::Codebook;
use rayon::prelude::*;

use crate::config::AreaConfig;
use crate::error::BuildError;

use crate::chunk::CHUNK;
use crate::codebook::{codebook_sample, train_codebook};
use crate::progress::Progress;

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
