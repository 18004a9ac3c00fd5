//! The local-feature extractor for a feature config: the factory beside the backends it chooses
//! between (OpenCV's SIFT and ORB in `features.rs`, the ONNX models in `onnx.rs`).

use crate::features::{FeatureConfig, LocalExtractor, LocalKind, OpenCvExtractor};
use crate::onnx::OnnxExtractor;
use crate::Error;

/// Builds the local extractor for `cfg`.
pub fn local_extractor(cfg: &FeatureConfig) -> Result<Box<dyn LocalExtractor>, Error> {
    match cfg.local {
        LocalKind::Sift | LocalKind::Orb => Ok(Box::new(OpenCvExtractor::new(
            cfg.local,
            cfg.max_keypoints,
        )?)),
        LocalKind::Xfeat | LocalKind::Aliked => {
            let path = cfg.local_model.as_ref().ok_or_else(|| {
                Error::Config(format!(
                    "{:?} needs a model path (features.models_dir)",
                    cfg.local
                ))
            })?;
            Ok(Box::new(OnnxExtractor::new(
                path,
                cfg.local,
                cfg.max_keypoints,
                cfg.threads,
                &cfg.execution,
            )?))
        }
    }
}

/// Whether extractors of this kind are cheap to create, so one per worker thread is fine.
pub fn parallel_extractors(kind: LocalKind) -> bool {
    matches!(kind, LocalKind::Sift | LocalKind::Orb)
}
