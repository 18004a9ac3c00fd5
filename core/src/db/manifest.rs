//! The database's format: the manifest and what it records (grid, features, shards, map error,
//! retrieval rule), the keypoint record, and the descriptor encodings.

use std::path::Path;

use bytemuck::{Pod, Zeroable};
use half::slice::HalfFloatSliceExt;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::camera::Camera;
use crate::features::{DescEncoding, Descriptors, FeatureConfig};
use crate::geodesy::Geodetic;
use crate::index::{IndexLayout, IndexSettings};
use crate::onnx::hex;
use crate::Error;

/// Format name in the manifest.
pub const FORMAT: &str = "geoloc-db";
/// Format version this code reads and writes.
pub const VERSION: u32 = 1;

/// One stored keypoint: pixel position in the rendered view and the ENU point it sees.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct KeypointRecord {
    pub u: f32,
    pub v: f32,
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub score: f32,
}

/// Size and checksum of one file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    pub bytes: u64,
    pub sha256: String,
}

/// Which slice of the full pose list a database holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardInfo {
    pub index: usize,
    pub count: usize,
    /// Index of the first pose of this shard in the full list.
    pub first_pose: usize,
    pub poses_total: usize,
}

/// The pose grid the database was built from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridInfo {
    pub spacing_m: f64,
    pub altitudes_agl_m: Vec<f64>,
    pub tilts_deg: Vec<f64>,
    pub heading_step_deg: f64,
    /// Search area as a lat/lon polygon.
    pub area: Vec<[f64; 2]>,
    /// Hash of everything that determines the pose list and the descriptors (map, camera, grid, features).
    pub build_hash: String,
}

/// Descriptor layout and backends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureInfo {
    pub config: FeatureConfig,
    pub desc_encoding: DescEncoding,
    /// Elements per descriptor (bytes for bits).
    pub desc_dim: usize,
    pub global_dim: usize,
    /// SHA-256 of the model files used, by file name.
    pub model_sha256: std::collections::BTreeMap<String, String>,
}

/// Where `overview.png` lies in the local frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OverviewInfo {
    pub min_x: f64,
    pub min_y: f64,
    pub max_x: f64,
    pub max_y: f64,
}

/// The manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    /// Identity of this database's content (hash of the file checksums and the build hash).
    pub db_id: String,
    pub created_by: String,
    pub origin: Geodetic,
    pub camera: Camera,
    pub grid: GridInfo,
    pub shard: ShardInfo,
    pub features: FeatureInfo,
    pub views: usize,
    pub keypoints: usize,
    pub map_source: String,
    /// Ground resolution of the orthophoto the views were rendered from (m per pixel); the vehicle
    /// brings its query to this effective resolution. `None` in databases built before it existed.
    #[serde(default)]
    pub map_resolution_m: Option<f64>,
    /// What the map may be wrong by (rasters' resolutions, declared co-registration and height
    /// error), for the fixes' error model; `None` in databases built before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_error: Option<MapError>,
    /// A small picture of the map for plots (`overview.png`), with its ENU extent.
    #[serde(default)]
    pub overview: Option<OverviewInfo>,
    pub files: std::collections::BTreeMap<String, FileEntry>,
    /// Which views retrieval may return (database hygiene); `None` in databases built before it
    /// existed, which are then filtered with [`RetrievalRule::default`] and full coverage.
    #[serde(default)]
    pub retrieval: Option<RetrievalRule>,
    /// When the database gets a compact retrieval index (`index.bin`, [`crate::index`]); `None` in
    /// databases built before it existed (no index).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index_settings: Option<IndexSettings>,
    /// The compact index this database has, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<IndexLayout>,
    /// SHA-256 of the manifest serialised without this field.
    #[serde(default)]
    pub checksum: String,
}

/// What the map itself may be wrong by, as the database's builder knew it (stored in the manifest).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapError {
    /// Ground resolution of the orthophoto the views were rendered from (m).
    pub ortho_resolution_m: f64,
    /// Cell size of the surface model (m).
    pub dsm_resolution_m: f64,
    /// 1-sigma horizontal co-registration error per axis of the ortho against the surface model and
    /// the world (m): declared in the area config (`[map] coregistration_sigma_m`), else
    /// [`MapError::default_coregistration`].
    pub coregistration_m: f64,
    /// 1-sigma height error of the surface model (m): declared (`[map] dsm_sigma_m`), else the
    /// surface model's cell size.
    pub dsm_vertical_m: f64,
    /// Whether either sigma above was declared by the integrator (true) or both defaulted.
    #[serde(default)]
    pub declared: bool,
    /// What the integrator declared (the sigmas above are recomputed from these and the rasters'
    /// resolutions when a database is opened, so the defaults follow the current rule).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub declared_coregistration_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub declared_dsm_sigma_m: Option<f64>,
}

impl MapError {
    /// The map error of rasters of these resolutions with optional declared sigmas. Undeclared:
    /// - co-registration per axis: twice the ortho's ground sample distance (the horizontal RMSE
    ///   that orthoimagery accuracy classes such as ASPRS 2014's state as a multiple of the pixel,
    ///   2 px for a standard product) and the surface model's quantisation (an edge is placed only
    ///   within its cell: cell / sqrt(12)), in quadrature;
    /// - the surface model's height error: its cell size (a height model holds no relief finer than
    ///   its cells, and its vertical accuracy is rarely better than that).
    ///
    /// Both are conventions about the rasters, true of any site; an integrator who knows the map's
    /// accuracy (check points, the producer's report) declares it.
    pub fn new(ortho_m: f64, dsm_m: f64, coreg: Option<f64>, dsm_sigma: Option<f64>) -> Self {
        Self {
            ortho_resolution_m: ortho_m,
            dsm_resolution_m: dsm_m,
            coregistration_m: coreg.unwrap_or_else(|| Self::default_coregistration(ortho_m, dsm_m)),
            dsm_vertical_m: dsm_sigma.unwrap_or(dsm_m),
            declared: coreg.is_some() || dsm_sigma.is_some(),
            declared_coregistration_m: coreg,
            declared_dsm_sigma_m: dsm_sigma,
        }
    }

    /// The undeclared co-registration (m, per axis): 2 ortho pixels and the surface model's
    /// quantisation in quadrature.
    pub fn default_coregistration(ortho_m: f64, dsm_m: f64) -> f64 {
        ((2.0 * ortho_m).powi(2) + dsm_m * dsm_m / 12.0).sqrt()
    }

    /// The database's map error; databases built before it was stored fall back to their ortho's
    /// resolution for both rasters (1 m when not even that is known).
    pub fn of(manifest: &Manifest) -> Self {
        match manifest.map_error {
            Some(m) => Self::new(
                m.ortho_resolution_m,
                m.dsm_resolution_m,
                m.declared_coregistration_m,
                m.declared_dsm_sigma_m,
            ),
            None => {
                let r = manifest
                    .map_resolution_m
                    .filter(|r| *r > 0.0)
                    .unwrap_or(1.0);
                Self::new(r, r, None, None)
            }
        }
    }

    /// Per-axis horizontal sigma of the whole map's placement (m).
    pub fn horizontal_m(&self) -> f64 {
        self.coregistration_m
    }
}

/// Database hygiene: a view is a retrieval candidate only if it sees enough map and has enough
/// keypoints. A view at the map's edge that sees little or nothing has few or no keypoints and a
/// degenerate global vector; it can never be localized against, and must not take a place in the
/// top-n. The thresholds are stored so that the vehicle applies the builder's rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetrievalRule {
    /// Fewest fraction of the view's pixels that see the map.
    pub min_valid_fraction: f64,
    /// Fewest stored keypoints (with 3D points).
    pub min_keypoints: usize,
    /// Views left out of retrieval by this rule (filled in by the writer).
    #[serde(default)]
    pub excluded_views: usize,
}

impl Default for RetrievalRule {
    fn default() -> Self {
        Self {
            min_valid_fraction: 0.3,
            min_keypoints: 50,
            excluded_views: 0,
        }
    }
}

impl RetrievalRule {
    /// Whether a view with this coverage, keypoint count and global descriptor may be retrieved.
    /// A global vector whose norm is far from 1 (all-zero VLAD of an empty view) never is.
    pub fn admits(&self, coverage: f32, keypoints: usize, global: &[f32]) -> bool {
        self.admits_usable(coverage, keypoints, usable_global(global))
    }

    pub(super) fn admits_usable(
        &self,
        coverage: f32,
        keypoints: usize,
        usable_global: bool,
    ) -> bool {
        f64::from(coverage) >= self.min_valid_fraction
            && keypoints >= self.min_keypoints
            && usable_global
    }
}

/// Whether a global vector is a real descriptor: finite, and (L2-normalised) not near zero.
pub(super) fn usable_global(global: &[f32]) -> bool {
    let norm2: f32 = global.iter().map(|x| x * x).sum();
    norm2.is_finite() && norm2 > 0.25
}

pub(super) fn db_err(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Database {
        path: path.to_path_buf(),
        msg: msg.to_string(),
    }
}

pub(super) fn manifest_checksum(m: &Manifest) -> Result<String, Error> {
    let mut v = serde_json::to_value(m).map_err(|e| Error::Config(e.to_string()))?;
    if let Some(o) = v.as_object_mut() {
        o.remove("checksum");
    }
    Ok(hex(&Sha256::digest(v.to_string().as_bytes())))
}

/// Bytes per stored descriptor.
pub fn desc_bytes(enc: DescEncoding, dim: usize) -> usize {
    match enc {
        DescEncoding::F16 => dim * 2,
        DescEncoding::U8 | DescEncoding::Bits => dim,
    }
}

/// Encodes descriptors for storage.
pub fn encode_descriptors(d: &Descriptors, enc: DescEncoding) -> Result<Vec<u8>, Error> {
    match (d, enc) {
        (Descriptors::Float { data, .. }, DescEncoding::F16) => {
            let h: Vec<half::f16> = data.iter().map(|&x| half::f16::from_f32(x)).collect();
            Ok(bytemuck::cast_slice(&h).to_vec())
        }
        (Descriptors::Float { data, .. }, DescEncoding::U8) => Ok(data
            .iter()
            .map(|&x| x.round().clamp(0.0, 255.0) as u8)
            .collect()),
        (Descriptors::Binary { data, .. }, DescEncoding::Bits) => Ok(data.to_vec()),
        _ => Err(Error::Backend(format!(
            "descriptors cannot be stored as {enc:?}"
        ))),
    }
}

/// Decodes stored descriptors.
pub fn decode_descriptors(bytes: &[u8], enc: DescEncoding, dim: usize) -> Descriptors<'static> {
    let b = desc_bytes(enc, dim).max(1);
    let rows: Vec<usize> = (0..bytes.len() / b).collect();
    decode_descriptor_rows(bytes, enc, dim, &rows)
}

/// Decoded descriptors of the rows `rows` (indices into `bytes`' rows) only, in that order; rows
/// past the end are skipped.
pub fn decode_descriptor_rows(
    bytes: &[u8],
    enc: DescEncoding,
    dim: usize,
    rows: &[usize],
) -> Descriptors<'static> {
    let b = desc_bytes(enc, dim);
    let row = |r: usize| bytes.get(r * b..(r + 1) * b);
    match enc {
        DescEncoding::Bits => Descriptors::Binary {
            bytes: dim,
            data: rows
                .iter()
                .filter_map(|&r| row(r))
                .flatten()
                .copied()
                .collect::<Vec<u8>>()
                .into(),
        },
        DescEncoding::U8 => Descriptors::Float {
            dim,
            data: rows
                .iter()
                .filter_map(|&r| row(r))
                .flatten()
                .map(|&v| v as f32)
                .collect::<Vec<f32>>()
                .into(),
        },
        DescEncoding::F16 => {
            let mut out = Vec::with_capacity(rows.len() * dim);
            for x in rows.iter().filter_map(|&r| row(r)) {
                let start = out.len();
                out.resize(start + dim, 0.0);
                match bytemuck::try_cast_slice::<u8, half::f16>(x) {
                    // Aligned: the vectorised conversion (F16C where the CPU has it).
                    Ok(h) => h.convert_to_f32_slice(&mut out[start..]),
                    Err(_) => {
                        for (o, c) in out[start..].iter_mut().zip(x.chunks_exact(2)) {
                            *o = half::f16::from_le_bytes([c[0], c[1]]).to_f32();
                        }
                    }
                }
            }
            Descriptors::Float {
                dim,
                data: out.into(),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decoding chosen rows gives the rows of the whole decode, for every encoding, aligned or not.
    #[test]
    fn decoding_rows_matches_decoding_all_then_selecting() {
        let dim = 8;
        let data: Vec<f32> = (0..5 * dim).map(|i| (i as f32 * 0.37).sin()).collect();
        let float = Descriptors::Float {
            dim,
            data: data.clone().into(),
        };
        let bits = Descriptors::Binary {
            bytes: dim,
            data: (0..5 * dim as u8).collect::<Vec<u8>>().into(),
        };
        let rows = [4, 0, 2, 2];
        for (d, enc) in [
            (&float, DescEncoding::F16),
            (&float, DescEncoding::U8),
            (&bits, DescEncoding::Bits),
        ] {
            let d = match enc {
                DescEncoding::U8 => &Descriptors::Float {
                    dim,
                    data: data
                        .iter()
                        .map(|v| (v.abs() * 200.0).round())
                        .collect::<Vec<_>>()
                        .into(),
                },
                _ => d,
            };
            let bytes = encode_descriptors(d, enc).expect("encode");
            let all = decode_descriptors(&bytes, enc, dim);
            assert_eq!(all.len(), 5, "{enc:?}");
            let want = all.select(&rows);
            assert_eq!(
                decode_descriptor_rows(&bytes, enc, dim, &rows),
                want,
                "{enc:?}"
            );
            // One byte off the alignment of the f16 values.
            let mut shifted = vec![0u8];
            shifted.extend_from_slice(&bytes);
            assert_eq!(
                decode_descriptor_rows(&shifted[1..], enc, dim, &rows),
                want,
                "{enc:?} unaligned"
            );
            // Rows past the end are skipped.
            assert_eq!(decode_descriptor_rows(&bytes, enc, dim, &[9]).len(), 0);
        }
        // f16 keeps the values to its precision.
        let bytes = encode_descriptors(&float, DescEncoding::F16).expect("encode");
        let Descriptors::Float { data: back, .. } =
            decode_descriptors(&bytes, DescEncoding::F16, dim)
        else {
            panic!("f16 decodes to floats");
        };
        assert!(back.iter().zip(&data).all(|(a, b)| (a - b).abs() < 1e-3));
    }
}
