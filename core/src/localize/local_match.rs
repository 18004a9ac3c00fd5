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
    /// Database keypoints and decoded descriptors, cached per view on first use (bounded).
    cache: std::collections::HashMap<usize, (Vec<[f32; 2]>, features::Descriptors<'static>)>,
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
        let (dk, dd) = self.cache.entry(view).or_insert_with(|| {
            let k: Vec<[f32; 2]> = db.keypoints(view).iter().map(|k| [k.u, k.v]).collect();
            (k, db.descriptors(view))
        });
        let (w, h) = (cam.width as usize, cam.height as usize);
        let pairs = self.matcher.match_pair(
            MatchSide {
                keypoints,
                descriptors,
                width: w,
                height: h,
            },
            MatchSide {
                keypoints: dk,
                descriptors: dd,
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
                .map(|&(_, j)| [kps[j].x as f64, kps[j].y as f64, kps[j].z as f64])
                .collect(),
            match_ms: s.elapsed().as_secs_f64() * 1e3,
        })
    }
}
