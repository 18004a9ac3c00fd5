//! Stage "local-match": query features matched against the stored features of candidate views.

use std::borrow::Cow;
use std::time::Instant;

use crate::db::Database;
use crate::features::{self};
use crate::matcher::{matcher_file, matcher_for, MatchSide, Matcher};
use crate::Error;

use super::{model_path, resolve_threads, LocalizerConfig};

/// 2D query keypoints matched to the stored 3D points of one database view: owned (from the
/// matcher) or borrowed in place from a matches message in shared memory.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Correspondences<'a> {
    pub view: usize,
    /// Query pixels.
    pub pts2: Cow<'a, [[f64; 2]]>,
    /// ENU points (m).
    pub pts3: Cow<'a, [[f64; 3]]>,
    pub match_ms: f64,
}

/// Stage "local-match": matches query features against database views.
pub struct CandidateMatcher {
    matcher: Box<dyn Matcher>,
    /// Stored keypoints per view the matcher sees, the strongest by score (`None`: all).
    view_keypoints: Option<usize>,
    /// Per view, cached on first use (bounded): the pixels and decoded descriptors of the
    /// keypoints the matcher sees, and their indices among the view's stored keypoints.
    cache: std::collections::HashMap<usize, ViewSide>,
}

/// One database view as the matcher sees it.
struct ViewSide {
    pixels: Vec<[f32; 2]>,
    descriptors: features::Descriptors<'static>,
    stored: Vec<usize>,
}

impl ViewSide {
    /// The strongest `budget` stored keypoints of `view` (all of them without a budget), in
    /// their stored order.
    fn new(db: &Database, view: usize, budget: Option<usize>) -> Self {
        let kps = db.keypoints(view);
        let mut stored = db.strongest_keypoints(view, budget.unwrap_or(kps.len()));
        stored.sort_unstable();
        Self {
            pixels: stored.iter().map(|&i| [kps[i].u, kps[i].v]).collect(),
            descriptors: db.descriptor_rows(view, &stored),
            stored,
        }
    }
}

const MATCH_CACHE_VIEWS: usize = 4096;

impl CandidateMatcher {
    /// The matcher of a database's feature family.
    pub fn new(db: &Database, cfg: &LocalizerConfig) -> Result<Self, Error> {
        let fi = &db.manifest.features;
        let kind = fi.config.local;
        let model =
            matcher_file(kind).map(|n| model_path(&cfg.models_dir, &fi.config.local_model, n));
        if let Some(p) = &model {
            if !p.is_file() {
                return Err(Error::Model {
                    path: p.clone(),
                    msg: "matcher not found: pass the folder holding the models (--models-dir)"
                        .into(),
                });
            }
        }
        Ok(Self {
            matcher: matcher_for(kind, model.as_deref(), resolve_threads(cfg.threads))?,
            view_keypoints: cfg.view_max_keypoints,
            cache: Default::default(),
        })
    }

    /// Matches query features `(keypoints, descriptors)` with view `view`.
    pub fn match_view(
        &mut self,
        db: &Database,
        keypoints: &[[f32; 2]],
        descriptors: &features::Descriptors,
        view: usize,
    ) -> Result<Correspondences<'static>, Error> {
        let cam = db.manifest.camera;
        let s = Instant::now();
        if self.cache.len() >= MATCH_CACHE_VIEWS && !self.cache.contains_key(&view) {
            self.cache.clear();
        }
        let budget = self.view_keypoints;
        let side = self
            .cache
            .entry(view)
            .or_insert_with(|| ViewSide::new(db, view, budget));
        let (w, h) = (cam.width as usize, cam.height as usize);
        let pairs = self.matcher.match_pair(
            MatchSide {
                keypoints,
                descriptors,
                width: w,
                height: h,
            },
            MatchSide {
                keypoints: &side.pixels,
                descriptors: &side.descriptors,
                width: w,
                height: h,
            },
        )?;
        let kps = db.keypoints(view);
        Ok(Correspondences {
            view,
            pts2: pairs
                .iter()
                .map(|&(i, _)| [keypoints[i][0] as f64, keypoints[i][1] as f64])
                .collect(),
            pts3: pairs
                .iter()
                .map(|&(_, j)| {
                    let k = &kps[side.stored[j]];
                    [k.x as f64, k.y as f64, k.z as f64]
                })
                .collect(),
            match_ms: s.elapsed().as_secs_f64() * 1e3,
        })
    }
}
