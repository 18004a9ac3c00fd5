//! Capture sources: a query-set folder (in file order), a video file, or a live V4L2 camera through
//! OpenCV's videoio. Video and camera sources take their calibration from a `camera.toml`.

use std::path::PathBuf;

use geoloc_core::image::RgbImage;
use geoloc_core::localize::QueryCamera;
use geoloc_core::queryset::{CameraFile, QuerySet};
use opencv::core::Mat;
use opencv::prelude::*;
use opencv::videoio::{VideoCapture, CAP_ANY, CAP_PROP_FRAME_COUNT, CAP_V4L2};

use crate::config::{PipelineConfig, SourceKind};
use crate::runtime::StageError;

/// An open source of frames.
pub enum Source {
    Dir(QuerySet),
    Stream {
        cap: VideoCapture,
        total: Option<usize>,
        next: usize,
    },
}

/// The camera calibration of the configured source.
pub fn source_camera(cfg: &PipelineConfig) -> Result<QueryCamera, StageError> {
    let p = &cfg.pipeline;
    let path = match (p.source_kind, &p.camera) {
        (SourceKind::Dir, None) => cfg.resolve(&p.source).join("camera.toml"),
        (_, Some(c)) => cfg.resolve(c),
        (kind, None) => {
            return Err(StageError::Config(format!(
                "[pipeline] source_kind = \"{}\" needs `camera` (a camera.toml)",
                kind.name()
            )))
        }
    };
    let text = std::fs::read_to_string(&path)
        .map_err(|e| StageError::Config(format!("{}: {e}", path.display())))?;
    let cf: CameraFile = toml::from_str(&text)
        .map_err(|e| StageError::Config(format!("{}: {e}", path.display())))?;
    Ok(cf.query_camera()?)
}

/// The query set of the source: the folder itself, or (streams) a set with no images and no truth
/// whose frames are named `frame_NNNNNN` by the sink.
pub fn source_set(cfg: &PipelineConfig) -> Result<QuerySet, StageError> {
    if cfg.pipeline.source_kind == SourceKind::Dir {
        let mut qs = QuerySet::open(&cfg.resolve(&cfg.pipeline.source))?;
        if let Some(m) = cfg.pipeline.max_frames {
            qs.images.truncate(m);
        }
        return Ok(qs);
    }
    Ok(QuerySet {
        dir: cfg.resolve(&cfg.pipeline.source),
        camera: source_camera(cfg)?,
        images: Vec::new(),
        truth: Default::default(),
        attitude: Default::default(),
    })
}

/// Output name of frame `index` of a stream.
pub fn stream_frame_name(index: usize) -> String {
    format!("frame_{index:06}")
}

/// The name of frame `index` in outputs: its image's file name, else the stream name.
pub fn frame_name(qs: &QuerySet, index: usize) -> String {
    qs.images
        .get(index)
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| stream_frame_name(index))
}

impl Source {
    /// Opens the configured source.
    pub fn open(cfg: &PipelineConfig) -> Result<Self, StageError> {
        let p = &cfg.pipeline;
        match p.source_kind {
            SourceKind::Dir => Ok(Source::Dir(source_set(cfg)?)),
            kind => {
                let cap = if kind == SourceKind::V4l2 {
                    let dev = p.source.to_string_lossy().to_string();
                    match dev.parse::<i32>() {
                        Ok(i) => VideoCapture::new(i, CAP_V4L2),
                        Err(_) => VideoCapture::from_file(&dev, CAP_V4L2),
                    }
                } else {
                    VideoCapture::from_file(
                        cfg.resolve(&p.source).to_string_lossy().as_ref(),
                        CAP_ANY,
                    )
                }
                .map_err(geoloc_core::Error::from)?;
                if !cap.is_opened().map_err(geoloc_core::Error::from)? {
                    return Err(StageError::Config(format!(
                        "cannot open the {} source {}",
                        kind.name(),
                        p.source.display()
                    )));
                }
                let total = if kind == SourceKind::Video {
                    cap.get(CAP_PROP_FRAME_COUNT)
                        .ok()
                        .filter(|n| *n > 0.0)
                        .map(|n| n as usize)
                } else {
                    None
                };
                let total = match (total, p.max_frames) {
                    (Some(t), Some(m)) => Some(t.min(m)),
                    (t, m) => t.or(m),
                };
                Ok(Source::Stream {
                    cap,
                    total,
                    next: 0,
                })
            }
        }
    }

    /// Frames in the source, when known.
    pub fn total(&self) -> Option<usize> {
        match self {
            Source::Dir(q) => Some(q.images.len()),
            Source::Stream { total, .. } => *total,
        }
    }

    /// Skips to frame `index` (a restarted capture resumes where it stopped).
    pub fn seek(&mut self, index: usize) -> Result<(), StageError> {
        if let Source::Stream { cap, next, .. } = self {
            let mut m = Mat::default();
            while *next < index {
                if !cap.read(&mut m).map_err(geoloc_core::Error::from)? {
                    break;
                }
                *next += 1;
            }
        }
        Ok(())
    }

    /// The next frame: `None` at the end; `Some(Err)` for a frame that could not be read.
    pub fn read(&mut self, index: usize) -> Option<Result<RgbImage, StageError>> {
        match self {
            Source::Dir(q) => {
                let p: &PathBuf = q.images.get(index)?;
                Some(RgbImage::read(p).map_err(StageError::from))
            }
            Source::Stream { cap, total, next } => {
                if total.is_some_and(|t| index >= t) {
                    return None;
                }
                let mut m = Mat::default();
                match cap.read(&mut m) {
                    Ok(true) if !m.empty() => {
                        *next += 1;
                        Some(RgbImage::from_mat_bgr(&m).map_err(StageError::from))
                    }
                    Ok(_) => None,
                    Err(e) => Some(Err(StageError::Core(e.into()))),
                }
            }
        }
    }
}
