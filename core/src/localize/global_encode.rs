//! Stage "global-encode": local features and the global descriptor of a prepared query image.

use std::time::Instant;

use crate::db::Database;
use crate::features::{FeatureConfig, GlobalKind, ImageDescriptor, LocalExtractor, LocalFeatures};
use crate::image::RgbView;
use crate::onnx::EffnetDescriptor;
use crate::Error;

use super::config::LocalizerConfig;
use super::types::{check_model, model_path, resolve_threads, StageTimes};

enum GlobalBackend {
    Vlad(crate::vlad::Codebook),
    Effnet(EffnetDescriptor),
}

/// Stage "global-encode": local features and the global descriptor of a prepared query image,
/// with exactly the backends and settings the database was built with.
pub struct QueryEncoder {
    extractor: Box<dyn LocalExtractor>,
    global: GlobalBackend,
}

impl QueryEncoder {
    /// The encoder for a database.
    pub fn new(db: &Database, cfg: &LocalizerConfig) -> Result<Self, Error> {
        let fi = &db.manifest.features;
        let threads = resolve_threads(cfg.threads);
        let mut fc: FeatureConfig = fi.config.clone();
        fc.threads = threads;
        fc.execution = cfg.execution.clone();
        fc.max_keypoints = cfg.query_keypoints.unwrap_or(fc.max_keypoints);
        if let Some(name) = fc.local.model_file() {
            let p = model_path(&cfg.models_dir, &fi.config.local_model, name);
            check_model(db, &p)?;
            fc.local_model = Some(p);
        }
        let global = match fc.global {
            GlobalKind::Vlad => {
                GlobalBackend::Vlad(db.codebook().cloned().ok_or_else(|| Error::Database {
                    path: db.dir.clone(),
                    msg: "VLAD database without codebook.bin".into(),
                })?)
            }
            GlobalKind::Effnet => {
                let p = model_path(
                    &cfg.models_dir,
                    &fi.config.global_model,
                    "effnet_lite0_gem.onnx",
                );
                check_model(db, &p)?;
                GlobalBackend::Effnet(EffnetDescriptor::new(&p, threads, &cfg.execution)?)
            }
        };
        Ok(Self {
            extractor: crate::extractors::local_extractor(&fc)?,
            global,
        })
    }

    /// Local features and global descriptor of an image read in place (e.g. a frame in shared
    /// memory); fills `local_ms` and `global_ms` of `t`.
    pub fn encode(
        &mut self,
        img: RgbView<'_>,
        mask: Option<&[bool]>,
        t: &mut StageTimes,
    ) -> Result<(LocalFeatures, Vec<f32>), Error> {
        let s = Instant::now();
        let f = self.extractor.extract(img, mask)?;
        t.local_ms = s.elapsed().as_secs_f64() * 1e3;
        let s = Instant::now();
        let g = match &mut self.global {
            GlobalBackend::Vlad(cb) => cb.aggregate(&f),
            GlobalBackend::Effnet(e) => e.describe(img)?,
        };
        t.global_ms = s.elapsed().as_secs_f64() * 1e3;
        Ok((f, g))
    }
}
