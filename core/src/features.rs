//! Feature backends: local keypoints/descriptors and global image descriptors, behind one interface.
//!
//! Two families, both real: ONNX models through ONNX Runtime (XFeat, ALIKED, EfficientNet-GeM; see
//! [`crate::onnx`]) and classical OpenCV features (SIFT, ORB) that need no model files. Global
//! descriptors come either from a network or from VLAD aggregation of the local descriptors
//! ([`crate::vlad`]). The database builder and the onboard services construct backends with the same
//! [`FeatureConfig`], so both compute identical descriptors.

use std::borrow::Cow;
use std::path::PathBuf;

use opencv::core::{KeyPoint, Mat, Vector};
use opencv::features2d::{ORB_ScoreType, ORB, SIFT};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::image::RgbView;
use crate::Error;

/// Local feature family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LocalKind {
    Xfeat,
    Aliked,
    Sift,
    Orb,
}

/// Global descriptor family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GlobalKind {
    Vlad,
    Effnet,
}

/// How descriptors are stored in the database.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DescEncoding {
    /// IEEE half floats (learned float descriptors).
    F16,
    /// Unsigned bytes (SIFT, whose values are integers 0..255: lossless).
    U8,
    /// Packed bits compared by Hamming distance (ORB).
    Bits,
}

impl LocalKind {
    /// Default keypoints kept per view, chosen to stay well under 100 KB per database view.
    pub fn default_max_keypoints(self) -> usize {
        match self {
            LocalKind::Xfeat => 512,
            LocalKind::Aliked => 320,
            LocalKind::Sift => 400,
            LocalKind::Orb => 1000,
        }
    }

    /// Storage encoding and descriptor length (elements; bytes for `Bits`).
    pub fn encoding(self) -> (DescEncoding, usize) {
        match self {
            LocalKind::Xfeat => (DescEncoding::F16, 64),
            LocalKind::Aliked => (DescEncoding::F16, 128),
            LocalKind::Sift => (DescEncoding::U8, 128),
            LocalKind::Orb => (DescEncoding::Bits, 32),
        }
    }

    /// The MANIFEST file name of the ONNX model, for ONNX backends.
    pub fn model_file(self) -> Option<&'static str> {
        match self {
            LocalKind::Xfeat => Some("xfeat_k2048.onnx"),
            LocalKind::Aliked => Some("aliked_n16_k2048.onnx"),
            _ => None,
        }
    }
}

/// Feature settings shared by the builder and the onboard side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureConfig {
    pub local: LocalKind,
    pub global: GlobalKind,
    pub max_keypoints: usize,
    /// VLAD codebook size.
    pub vlad_clusters: usize,
    /// Resolved model paths (absent for classical backends).
    pub local_model: Option<PathBuf>,
    pub global_model: Option<PathBuf>,
    /// ONNX Runtime intra-op threads.
    pub threads: usize,
    /// Where ONNX Runtime runs the models (not part of a database: a setting of the machine).
    #[serde(skip)]
    pub execution: crate::execution::Execution,
}

/// Descriptors of one image: owned (`Descriptors<'static>`, from an extractor or the database) or
/// borrowed in place from a stage message in shared memory (no copy).
#[derive(Debug, Clone, PartialEq)]
pub enum Descriptors<'a> {
    /// Row-major `n x dim` floats.
    Float { dim: usize, data: Cow<'a, [f32]> },
    /// Row-major `n x bytes` packed bits.
    Binary { bytes: usize, data: Cow<'a, [u8]> },
}

impl Descriptors<'_> {
    /// Number of rows.
    pub fn len(&self) -> usize {
        match self {
            Descriptors::Float { dim, data } => data.len() / (*dim).max(1),
            Descriptors::Binary { bytes, data } => data.len() / (*bytes).max(1),
        }
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The first `n` rows (all when there are fewer), borrowed: with features stored strongest
    /// first, the strongest `n`.
    pub fn head(&self, n: usize) -> Descriptors<'_> {
        let n = n.min(self.len());
        match self {
            Descriptors::Float { dim, data } => Descriptors::Float {
                dim: *dim,
                data: Cow::Borrowed(&data[..n * dim]),
            },
            Descriptors::Binary { bytes, data } => Descriptors::Binary {
                bytes: *bytes,
                data: Cow::Borrowed(&data[..n * bytes]),
            },
        }
    }

    /// Keeps the rows in `keep` (in that order).
    pub fn select(&self, keep: &[usize]) -> Descriptors<'static> {
        match self {
            Descriptors::Float { dim, data } => Descriptors::Float {
                dim: *dim,
                data: keep
                    .iter()
                    .flat_map(|&i| data[i * dim..(i + 1) * dim].iter().copied())
                    .collect(),
            },
            Descriptors::Binary { bytes, data } => Descriptors::Binary {
                bytes: *bytes,
                data: keep
                    .iter()
                    .flat_map(|&i| data[i * bytes..(i + 1) * bytes].iter().copied())
                    .collect(),
            },
        }
    }

    /// Row `i` as floats (bits expand to 0/1), for VLAD.
    pub fn row_f32(&self, i: usize, out: &mut Vec<f32>) {
        out.clear();
        match self {
            Descriptors::Float { dim, data } => {
                out.extend_from_slice(&data[i * dim..(i + 1) * dim])
            }
            Descriptors::Binary { bytes, data } => {
                for b in &data[i * bytes..(i + 1) * bytes] {
                    for k in 0..8 {
                        out.push(((b >> k) & 1) as f32);
                    }
                }
            }
        }
    }

    /// Length of a row as floats.
    pub fn float_dim(&self) -> usize {
        match self {
            Descriptors::Float { dim, .. } => *dim,
            Descriptors::Binary { bytes, .. } => bytes * 8,
        }
    }
}

/// Keypoints (pixels, (0,0) = centre of the top-left pixel), scores and descriptors, strongest first.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalFeatures {
    pub keypoints: Vec<[f32; 2]>,
    pub scores: Vec<f32>,
    pub descriptors: Descriptors<'static>,
}

impl LocalFeatures {
    /// Keeps the rows in `keep`.
    pub fn select(&self, keep: &[usize]) -> Self {
        Self {
            keypoints: keep.iter().map(|&i| self.keypoints[i]).collect(),
            scores: keep.iter().map(|&i| self.scores[i]).collect(),
            descriptors: self.descriptors.select(keep),
        }
    }

    /// Sorts by score, strongest first, and keeps at most `n`.
    pub fn strongest(&self, n: usize) -> Self {
        let mut idx: Vec<usize> = (0..self.keypoints.len()).collect();
        idx.sort_by(|&a, &b| self.scores[b].total_cmp(&self.scores[a]));
        idx.truncate(n);
        self.select(&idx)
    }
}

/// A local feature extractor. Features come strongest first (the ONNX models sort by score, the
/// OpenCV ones are sorted here), so the first `n` rows are the strongest `n`: the matching cascade
/// relies on it.
pub trait LocalExtractor: Send {
    /// Extracts at most the configured number of keypoints; `mask` (row-major, true = usable) limits
    /// where keypoints may lie.
    fn extract(&mut self, img: RgbView<'_>, mask: Option<&[bool]>) -> Result<LocalFeatures, Error>;
}

/// Classical OpenCV features.
pub struct OpenCvExtractor {
    kind: LocalKind,
    max_keypoints: usize,
}

impl OpenCvExtractor {
    /// SIFT or ORB with `max_keypoints` features.
    pub fn new(kind: LocalKind, max_keypoints: usize) -> Result<Self, Error> {
        match kind {
            LocalKind::Sift | LocalKind::Orb => Ok(Self {
                kind,
                max_keypoints,
            }),
            other => Err(Error::Backend(format!(
                "{other:?} is not an OpenCV backend"
            ))),
        }
    }
}

fn mask_mat(mask: Option<&[bool]>, w: usize, h: usize) -> Result<Mat, Error> {
    match mask {
        None => Ok(Mat::default()),
        Some(m) => {
            if m.len() != w * h {
                return Err(Error::Image("mask size does not match the image".into()));
            }
            let bytes: Vec<u8> = m.iter().map(|&v| if v { 255 } else { 0 }).collect();
            let flat = Mat::from_slice(&bytes)?;
            Ok(flat.reshape(1, h as i32)?.try_clone()?)
        }
    }
}

impl LocalExtractor for OpenCvExtractor {
    fn extract(&mut self, img: RgbView<'_>, mask: Option<&[bool]>) -> Result<LocalFeatures, Error> {
        let gray = img.to_gray()?;
        let m = mask_mat(mask, img.width, img.height)?;
        let mut kps = Vector::<KeyPoint>::new();
        let mut desc = Mat::default();
        match self.kind {
            LocalKind::Sift => {
                let mut s = SIFT::create_with_descriptor_type(
                    self.max_keypoints as i32,
                    3,
                    0.02,
                    10.0,
                    1.6,
                    opencv::core::CV_8U,
                )?;
                s.detect_and_compute(&gray, &m, &mut kps, &mut desc, false)?;
            }
            _ => {
                let mut o = ORB::create(
                    self.max_keypoints as i32,
                    1.2,
                    8,
                    31,
                    0,
                    2,
                    ORB_ScoreType::HARRIS_SCORE,
                    31,
                    10,
                )?;
                o.detect_and_compute(&gray, &m, &mut kps, &mut desc, false)?;
            }
        }
        let n = kps.len();
        let (enc, dim) = self.kind.encoding();
        let bytes = if n == 0 {
            Vec::new()
        } else {
            desc.data_bytes()?.to_vec()
        };
        if bytes.len() != n * dim {
            return Err(Error::Backend(format!(
                "OpenCV returned {} descriptor bytes for {n} keypoints",
                bytes.len()
            )));
        }
        let descriptors = match enc {
            DescEncoding::Bits => Descriptors::Binary {
                bytes: dim,
                data: bytes.into(),
            },
            _ => Descriptors::Float {
                dim,
                data: bytes.iter().map(|&b| b as f32).collect(),
            },
        };
        let f = LocalFeatures {
            keypoints: kps.iter().map(|k| [k.pt().x, k.pt().y]).collect(),
            scores: kps.iter().map(|k| k.response()).collect(),
            descriptors,
        };
        Ok(f.strongest(self.max_keypoints))
    }
}

/// A global descriptor that is computed from the image itself (a network).
pub trait ImageDescriptor: Send {
    /// An L2-normalised descriptor.
    fn describe(&mut self, img: RgbView<'_>) -> Result<Vec<f32>, Error>;
}

/// L2-normalises a vector in place (no-op for the zero vector).
pub fn l2_normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}
