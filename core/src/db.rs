//! The localization database: a directory the vehicle memory-maps and opens in milliseconds.
//!
//! Files (all little-endian, fixed-size records, see ARCHITECTURE.md):
//! - `manifest.json`: format name and version, checksum of itself, origin, camera, grid, features,
//!   counts, and the size and SHA-256 of every other file;
//! - `poses.bin`: per view `[x, y, z, heading_deg, tilt_deg, roll_deg]` as f64 (ENU metres);
//! - `global.bin`: per view the global descriptor, f32 x `global_dim`;
//! - `kp_offsets.bin`: `views + 1` u64 prefix sums into the keypoint arrays;
//! - `keypoints.bin`: per keypoint a [`KeypointRecord`] (2D pixel, 3D ENU point, score);
//! - `descriptors.bin`: per keypoint `desc_bytes` bytes (f16, u8 or packed bits);
//! - `codebook.bin` (VLAD only): `k x dim` f32 centroids.
//!
//! Writing is atomic: files go to a temporary directory that is renamed into place only after the
//! manifest (written last) is synced, so an interrupted build never leaves a database that looks valid.
//! Databases are never rewritten in place (a mapped file truncated under a reader gives SIGBUS).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use bytemuck::{Pod, Zeroable};
use half::slice::HalfFloatSliceExt;
use memmap2::Mmap;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::camera::{Camera, Pose};
use crate::features::{DescEncoding, Descriptors, FeatureConfig};
use crate::geodesy::Geodetic;
use crate::index::{CompactIndex, IndexLayout, IndexSettings};
use crate::onnx::hex;
use crate::vlad::Codebook;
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

    fn admits_usable(&self, coverage: f32, keypoints: usize, usable_global: bool) -> bool {
        f64::from(coverage) >= self.min_valid_fraction
            && keypoints >= self.min_keypoints
            && usable_global
    }
}

/// Whether a global vector is a real descriptor: finite, and (L2-normalised) not near zero.
fn usable_global(global: &[f32]) -> bool {
    let norm2: f32 = global.iter().map(|x| x * x).sum();
    norm2.is_finite() && norm2 > 0.25
}

fn db_err(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Database {
        path: path.to_path_buf(),
        msg: msg.to_string(),
    }
}

fn manifest_checksum(m: &Manifest) -> Result<String, Error> {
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

/// One view ready to store.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewRecord {
    pub pose: Pose,
    pub global: Vec<f32>,
    pub keypoints: Vec<KeypointRecord>,
    /// Encoded descriptors, `keypoints.len() * desc_bytes`.
    pub descriptors: Vec<u8>,
    /// Fraction of the view's pixels that see the map (0..1).
    pub coverage: f32,
}

struct HashedFile {
    name: &'static str,
    w: BufWriter<File>,
    h: Sha256,
    bytes: u64,
}

impl HashedFile {
    fn create(dir: &Path, name: &'static str) -> Result<Self, Error> {
        let p = dir.join(name);
        let f = File::create(&p).map_err(|e| Error::io(&p, e))?;
        Ok(Self {
            name,
            w: BufWriter::with_capacity(1 << 20, f),
            h: Sha256::new(),
            bytes: 0,
        })
    }
    fn write(&mut self, dir: &Path, b: &[u8]) -> Result<(), Error> {
        self.h.update(b);
        self.bytes += b.len() as u64;
        self.w
            .write_all(b)
            .map_err(|e| Error::io(dir.join(self.name), e))
    }
    fn finish(self, dir: &Path) -> Result<(&'static str, FileEntry), Error> {
        let p = dir.join(self.name);
        let f = self
            .w
            .into_inner()
            .map_err(|e| Error::io(&p, e.into_error()))?;
        f.sync_all().map_err(|e| Error::io(&p, e))?;
        Ok((
            self.name,
            FileEntry {
                bytes: self.bytes,
                sha256: hex(&self.h.finalize()),
            },
        ))
    }
}

/// Streams views into a new database directory, atomically published by [`DbWriter::finish`].
pub struct DbWriter {
    out: PathBuf,
    tmp: PathBuf,
    poses: HashedFile,
    global: HashedFile,
    offsets: HashedFile,
    kps: HashedFile,
    desc: HashedFile,
    views: usize,
    keypoints: u64,
    global_dim: usize,
    desc_bytes: usize,
    extra: Vec<(&'static str, Vec<u8>)>,
    /// Per view: coverage, keypoint count, whether the global vector is usable (|g|^2 > 0.25).
    hygiene: Vec<(f32, usize, bool)>,
}

impl DbWriter {
    /// Starts a database that will appear at `out`; `out` must not exist.
    pub fn create(out: &Path, global_dim: usize, desc_bytes: usize) -> Result<Self, Error> {
        let tmp = writing_dir(out)?;
        let mut w = Self {
            out: out.to_path_buf(),
            poses: HashedFile::create(&tmp, "poses.bin")?,
            global: HashedFile::create(&tmp, "global.bin")?,
            offsets: HashedFile::create(&tmp, "kp_offsets.bin")?,
            kps: HashedFile::create(&tmp, "keypoints.bin")?,
            desc: HashedFile::create(&tmp, "descriptors.bin")?,
            tmp,
            views: 0,
            keypoints: 0,
            global_dim,
            desc_bytes,
            extra: Vec::new(),
            hygiene: Vec::new(),
        };
        let t = w.tmp.clone();
        w.offsets.write(&t, &0u64.to_le_bytes())?;
        Ok(w)
    }

    /// Appends one view.
    pub fn push(&mut self, v: &ViewRecord) -> Result<(), Error> {
        if v.global.len() != self.global_dim {
            return Err(Error::Backend(format!(
                "global descriptor has {} values, expected {}",
                v.global.len(),
                self.global_dim
            )));
        }
        if v.descriptors.len() != v.keypoints.len() * self.desc_bytes {
            return Err(Error::Backend(
                "descriptor bytes do not match the keypoint count".into(),
            ));
        }
        let t = self.tmp.clone();
        let p = &v.pose;
        let pose = [
            p.position[0],
            p.position[1],
            p.position[2],
            p.heading_deg,
            p.tilt_deg,
            p.roll_deg,
        ];
        self.poses.write(&t, bytemuck::cast_slice(&pose))?;
        self.global.write(&t, bytemuck::cast_slice(&v.global))?;
        self.kps.write(&t, bytemuck::cast_slice(&v.keypoints))?;
        self.desc.write(&t, &v.descriptors)?;
        self.keypoints += v.keypoints.len() as u64;
        self.offsets.write(&t, &self.keypoints.to_le_bytes())?;
        self.views += 1;
        self.hygiene
            .push((v.coverage, v.keypoints.len(), usable_global(&v.global)));
        Ok(())
    }

    /// Adds a small extra file (e.g. `overview.png`), checksummed like the others.
    pub fn add_file(&mut self, name: &'static str, bytes: Vec<u8>) {
        self.extra.push((name, bytes));
    }

    /// Writes the codebook, the manifest, and publishes the directory. `manifest.files`, counts,
    /// `db_id` and `checksum` are filled in here.
    pub fn finish(
        self,
        mut manifest: Manifest,
        codebook: Option<&Codebook>,
    ) -> Result<Manifest, Error> {
        let t = self.tmp.clone();
        let mut rule = manifest.retrieval.clone().unwrap_or_default();
        rule.excluded_views = self
            .hygiene
            .iter()
            .filter(|&&(c, k, usable)| !rule.admits_usable(c, k, usable))
            .count();
        manifest.retrieval = Some(rule.clone());
        let coverage: Vec<f32> = self.hygiene.iter().map(|h| h.0).collect();
        let mut f = HashedFile::create(&t, "coverage.bin")?;
        f.write(&t, bytemuck::cast_slice(&coverage))?;
        let (n, e) = f.finish(&t)?;
        let mut files = std::collections::BTreeMap::new();
        files.insert(n.to_string(), e);
        for f in [self.poses, self.global, self.offsets, self.kps, self.desc] {
            let (n, e) = f.finish(&t)?;
            files.insert(n.to_string(), e);
        }
        let mut extra = self.extra;
        let settings = manifest.index_settings.clone().unwrap_or_default();
        let retrievable: Vec<usize> = (0..self.hygiene.len())
            .filter(|&i| {
                let (c, k, usable) = self.hygiene[i];
                rule.admits_usable(c, k, usable)
            })
            .collect();
        manifest.index = None;
        // Shards get no index: it is learned over the whole database when they are merged.
        if manifest.shard.count <= 1 && settings.wanted(retrievable.len()) {
            let gp = t.join("global.bin");
            let gf = File::open(&gp).map_err(|e| Error::io(&gp, e))?;
            // SAFETY: our own temporary file, finished and synced above, not modified while mapped.
            let gm = unsafe { Mmap::map(&gf) }.map_err(|e| Error::io(&gp, e))?;
            let g: &[f32] = bytemuck::try_cast_slice(&gm[..])
                .map_err(|e| db_err(&gp, format!("global.bin: {e}")))?;
            let d = self.global_dim;
            let (bytes, layout) = crate::index::build(
                |v| &g[v * d..(v + 1) * d],
                d,
                self.views,
                &retrievable,
                &settings,
                None,
            )?;
            extra.push(("index.bin", bytes));
            manifest.index = Some(layout);
        }
        for (name, bytes) in &extra {
            let mut f = HashedFile::create(&t, name)?;
            f.write(&t, bytes)?;
            let (n, e) = f.finish(&t)?;
            files.insert(n.to_string(), e);
        }
        if let Some(cb) = codebook {
            let mut f = HashedFile::create(&t, "codebook.bin")?;
            f.write(&t, bytemuck::cast_slice(&cb.centroids))?;
            let (n, e) = f.finish(&t)?;
            files.insert(n.to_string(), e);
        }
        manifest.views = self.views;
        manifest.keypoints = self.keypoints as usize;
        publish(manifest, files, &t, &self.out)
    }
}

/// The empty temporary directory a database that will appear at `out` is written in (`out` must not
/// exist; a leftover of an interrupted write is removed).
fn writing_dir(out: &Path) -> Result<PathBuf, Error> {
    if out.exists() {
        return Err(db_err(
            out,
            "already exists; choose another --out or remove it",
        ));
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "db".into());
    let tmp = out.with_file_name(format!(".{name}.writing"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    Ok(tmp)
}

/// Fills in format, `db_id`, files and checksum, writes the manifest last (synced) and renames the
/// temporary directory `tmp` to `out`.
fn publish(
    mut manifest: Manifest,
    files: std::collections::BTreeMap<String, FileEntry>,
    t: &Path,
    out: &Path,
) -> Result<Manifest, Error> {
    manifest.format = FORMAT.into();
    manifest.version = VERSION;
    let mut h = Sha256::new();
    h.update(manifest.grid.build_hash.as_bytes());
    for (n, e) in &files {
        h.update(n.as_bytes());
        h.update(e.sha256.as_bytes());
    }
    manifest.db_id = hex(&h.finalize())[..16].to_string();
    manifest.files = files;
    manifest.checksum = String::new();
    manifest.checksum = manifest_checksum(&manifest)?;
    let mp = t.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| Error::Config(e.to_string()))?;
    let mut f = File::create(&mp).map_err(|e| Error::io(&mp, e))?;
    f.write_all(text.as_bytes())
        .map_err(|e| Error::io(&mp, e))?;
    f.sync_all().map_err(|e| Error::io(&mp, e))?;
    std::fs::rename(t, out).map_err(|e| Error::io(out, e))?;
    Ok(manifest)
}

/// An open, memory-mapped database.
pub struct Database {
    pub dir: PathBuf,
    pub manifest: Manifest,
    poses: Mmap,
    global: Mmap,
    offsets: Mmap,
    kps: Mmap,
    desc: Mmap,
    codebook: Option<Codebook>,
    index: Option<CompactIndex<Mmap>>,
    /// Per view: fraction of pixels that see the map (1.0 where the database does not record it).
    coverage: Vec<f32>,
    /// Views that retrieval may return ([`RetrievalRule`]), ascending.
    retrievable: Vec<usize>,
    /// The files as they were when mapped (see [`Database::check_files`]).
    watched: Vec<Watched>,
}

/// One mapped file: its open handle and its identity when it was opened.
struct Watched {
    name: &'static str,
    file: Option<File>,
    id: FileId,
}

/// What identifies a file's contents cheaply: device, inode, size and modification time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FileId {
    dev: u64,
    ino: u64,
    len: u64,
    mtime_ns: i128,
}

impl FileId {
    fn of(m: &std::fs::Metadata) -> Self {
        use std::os::unix::fs::MetadataExt;
        Self {
            dev: m.dev(),
            ino: m.ino(),
            len: m.len(),
            mtime_ns: m.mtime() as i128 * 1_000_000_000 + m.mtime_nsec() as i128,
        }
    }
}

/// How the database on disk relates to an open [`Database`] ([`Database::check_files`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FileCheck {
    /// Every path still names the files that are mapped, unchanged.
    Unchanged,
    /// A path no longer names a readable file (moved away, removed, no permission). The mapped
    /// files are untouched and stay valid; a restart would fail until the database is back.
    Detached(String),
    /// A different file was installed at a path (e.g. a new database renamed into place): the mapped
    /// files are still valid, and a restart picks up the new database.
    Replaced(String),
}

fn map_file(
    dir: &Path,
    name: &'static str,
    entry: Option<&FileEntry>,
    watched: &mut Vec<Watched>,
) -> Result<Mmap, Error> {
    let p = dir.join(name);
    let e = entry.ok_or_else(|| db_err(dir, format!("manifest does not list {name}")))?;
    let f = File::open(&p).map_err(|e| db_err(dir, format!("{name}: {e}")))?;
    let meta = f.metadata().map_err(|e| Error::io(&p, e))?;
    let len = meta.len();
    if len != e.bytes {
        return Err(db_err(
            dir,
            format!(
                "{name} has {len} bytes, the manifest says {} (truncated or altered)",
                e.bytes
            ),
        ));
    }
    // SAFETY: database files are never modified in place (writers publish new directories by rename),
    // so the mapping stays valid for the lifetime of `Database`; `Database::check_files` detects a
    // file that was modified anyway before the pipeline reads it again.
    let m = unsafe { Mmap::map(&f) }.map_err(|e| Error::io(&p, e))?;
    watched.push(Watched {
        name,
        id: FileId::of(&meta),
        file: Some(f),
    });
    Ok(m)
}

impl Database {
    /// Compares the mapped files with what is on disk now, cheaply (one `fstat` and one `stat` per
    /// file, no reads). `Err` when a mapped file itself was modified in place (its size or
    /// modification time changed): reading it could give wrong data or SIGBUS, so the caller must
    /// stop using this database. Databases are immutable by rule; a new one is installed by
    /// building it elsewhere and renaming it into place, which gives [`FileCheck::Replaced`].
    pub fn check_files(&self) -> Result<FileCheck, Error> {
        let mut state = FileCheck::Unchanged;
        for w in &self.watched {
            if let Some(f) = &w.file {
                let now = f
                    .metadata()
                    .map(|m| FileId::of(&m))
                    .map_err(|e| Error::io(self.dir.join(w.name), e))?;
                if now.len != w.id.len || now.mtime_ns != w.id.mtime_ns {
                    return Err(db_err(
                        &self.dir,
                        format!(
                            "{} was modified in place while mapped ({} -> {} bytes): stopping before reading it (databases are immutable; install a new one by renaming it into place)",
                            w.name, w.id.len, now.len
                        ),
                    ));
                }
            }
            if state != FileCheck::Unchanged {
                continue;
            }
            match std::fs::metadata(self.dir.join(w.name)) {
                Err(e) => {
                    state = FileCheck::Detached(format!("{}: {e}", self.dir.join(w.name).display()))
                }
                Ok(m) => {
                    let id = FileId::of(&m);
                    if id.dev != w.id.dev || id.ino != w.id.ino {
                        state = FileCheck::Replaced(format!(
                            "{} is a different file now",
                            self.dir.join(w.name).display()
                        ));
                    }
                }
            }
        }
        Ok(state)
    }

    /// Opens and structurally checks a database (sizes, counts, offsets); see [`Database::verify`]
    /// for the full checksum pass.
    pub fn open(dir: &Path) -> Result<Self, Error> {
        let mp = dir.join("manifest.json");
        if !dir.is_dir() {
            return Err(db_err(dir, "not a directory"));
        }
        let text = std::fs::read_to_string(&mp)
            .map_err(|e| db_err(dir, format!("no readable manifest.json: {e}")))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| db_err(dir, format!("manifest.json is not valid JSON: {e}")))?;
        let fmt = v.get("format").and_then(|f| f.as_str()).unwrap_or("");
        let ver = v.get("version").and_then(|f| f.as_u64()).unwrap_or(0);
        if fmt != FORMAT {
            return Err(db_err(
                dir,
                format!("not a geoloc database (format '{fmt}')"),
            ));
        }
        if ver != VERSION as u64 {
            return Err(db_err(dir, format!("database format version {ver}, this geoloc reads version {VERSION}: rebuild it")));
        }
        let manifest: Manifest =
            serde_json::from_value(v).map_err(|e| db_err(dir, format!("manifest.json: {e}")))?;
        if manifest_checksum(&manifest)? != manifest.checksum {
            return Err(db_err(
                dir,
                "manifest checksum mismatch (the manifest was altered or corrupted)",
            ));
        }
        let f = &manifest.files;
        let mut watched = Vec::new();
        if let Ok(m) = std::fs::metadata(&mp) {
            // The manifest was read into memory: only its path's identity is watched.
            watched.push(Watched {
                name: "manifest.json",
                file: None,
                id: FileId::of(&m),
            });
        }
        let w = &mut watched;
        let poses = map_file(dir, "poses.bin", f.get("poses.bin"), w)?;
        let global = map_file(dir, "global.bin", f.get("global.bin"), w)?;
        let offsets = map_file(dir, "kp_offsets.bin", f.get("kp_offsets.bin"), w)?;
        let kps = map_file(dir, "keypoints.bin", f.get("keypoints.bin"), w)?;
        let desc = map_file(dir, "descriptors.bin", f.get("descriptors.bin"), w)?;
        let n = manifest.views;
        let fi = &manifest.features;
        let db = desc_bytes(fi.desc_encoding, fi.desc_dim);
        let k = manifest.keypoints;
        let checks = [
            (poses.len(), n * 48, "poses.bin"),
            (global.len(), n * fi.global_dim * 4, "global.bin"),
            (offsets.len(), (n + 1) * 8, "kp_offsets.bin"),
            (
                kps.len(),
                k * std::mem::size_of::<KeypointRecord>(),
                "keypoints.bin",
            ),
            (desc.len(), k * db, "descriptors.bin"),
        ];
        for (have, want, name) in checks {
            if have != want {
                return Err(db_err(
                    dir,
                    format!("{name} has {have} bytes, {want} expected from the counts"),
                ));
            }
        }
        let codebook = match f.get("codebook.bin") {
            Some(_) => {
                let m = map_file(dir, "codebook.bin", f.get("codebook.bin"), &mut watched)?;
                let cent: Vec<f32> = m
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
                let kk = fi.config.vlad_clusters;
                if kk == 0 || !cent.len().is_multiple_of(kk) {
                    return Err(db_err(
                        dir,
                        "codebook.bin does not hold vlad_clusters centroids",
                    ));
                }
                Some(Codebook {
                    k: kk,
                    dim: cent.len() / kk,
                    centroids: cent,
                })
            }
            None => None,
        };
        let index = match manifest.index {
            Some(layout) => {
                let m = map_file(dir, "index.bin", f.get("index.bin"), &mut watched)?;
                let ix = CompactIndex::open(m, n).map_err(|e| db_err(dir, e))?;
                if ix.layout() != layout {
                    return Err(db_err(dir, "index.bin does not match the manifest's index"));
                }
                Some(ix)
            }
            None => None,
        };
        let coverage: Vec<f32> = match f.get("coverage.bin") {
            Some(e) => {
                let m = map_file(dir, "coverage.bin", Some(e), &mut watched)?;
                if m.len() != n * 4 {
                    return Err(db_err(
                        dir,
                        format!("coverage.bin has {} bytes, {} expected", m.len(), n * 4),
                    ));
                }
                m.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect()
            }
            None => vec![1.0; n],
        };
        let mut this = Self {
            dir: dir.to_path_buf(),
            manifest,
            poses,
            global,
            offsets,
            kps,
            desc,
            codebook,
            index,
            coverage,
            retrievable: Vec::new(),
            watched,
        };
        let offs = this.offsets();
        if offs.first() != Some(&0)
            || offs.last() != Some(&(k as u64))
            || offs.windows(2).any(|w| w[0] > w[1])
        {
            return Err(db_err(dir, "keypoint offsets are inconsistent"));
        }
        let rule = this.retrieval_rule();
        let g = this.manifest.features.global_dim;
        this.retrievable = (0..n)
            .filter(|&i| {
                let kp = (offs[i + 1] - offs[i]) as usize;
                rule.admits(
                    this.coverage[i],
                    kp,
                    &this.global_matrix()[i * g..(i + 1) * g],
                )
            })
            .collect();
        Ok(this)
    }

    /// The hygiene rule retrieval applies (the manifest's, or the default for older databases).
    pub fn retrieval_rule(&self) -> RetrievalRule {
        self.manifest.retrieval.clone().unwrap_or_default()
    }

    /// Views that retrieval may return, ascending.
    pub fn retrievable(&self) -> &[usize] {
        &self.retrievable
    }

    /// Whether view `i` may be a retrieval candidate.
    pub fn is_retrievable(&self, i: usize) -> bool {
        self.retrievable.binary_search(&i).is_ok()
    }

    /// Fraction of view `i`'s pixels that see the map.
    pub fn coverage(&self, i: usize) -> f32 {
        self.coverage.get(i).copied().unwrap_or(0.0)
    }

    /// Recomputes every file's SHA-256 against the manifest.
    pub fn verify(&self) -> Result<(), Error> {
        for (name, e) in &self.manifest.files {
            let got = crate::onnx::file_sha256(&self.dir.join(name))?;
            if got != e.sha256 {
                return Err(db_err(
                    &self.dir,
                    format!("{name}: checksum mismatch (file corrupted)"),
                ));
            }
        }
        Ok(())
    }

    /// Number of views.
    pub fn len(&self) -> usize {
        self.manifest.views
    }

    /// Whether the database has no views.
    pub fn is_empty(&self) -> bool {
        self.manifest.views == 0
    }

    fn offsets(&self) -> &[u64] {
        bytemuck::cast_slice(&self.offsets[..])
    }

    /// Pose of view `i`.
    pub fn pose(&self, i: usize) -> Pose {
        let p: &[f64] = bytemuck::cast_slice(&self.poses[i * 48..(i + 1) * 48]);
        Pose {
            position: [p[0], p[1], p[2]],
            heading_deg: p[3],
            tilt_deg: p[4],
            roll_deg: p[5],
        }
    }

    /// The global descriptor matrix, `views x global_dim`, row-major.
    pub fn global_matrix(&self) -> &[f32] {
        bytemuck::cast_slice(&self.global[..])
    }

    /// Keypoints of view `i`.
    pub fn keypoints(&self, i: usize) -> &[KeypointRecord] {
        let o = self.offsets();
        let all: &[KeypointRecord] = bytemuck::cast_slice(&self.kps[..]);
        &all[o[i] as usize..o[i + 1] as usize]
    }

    /// Raw stored descriptors of view `i`.
    pub fn descriptor_bytes(&self, i: usize) -> &[u8] {
        let o = self.offsets();
        let fi = &self.manifest.features;
        let b = desc_bytes(fi.desc_encoding, fi.desc_dim);
        &self.desc[o[i] as usize * b..o[i + 1] as usize * b]
    }

    /// Decoded descriptors of view `i`.
    pub fn descriptors(&self, i: usize) -> Descriptors<'static> {
        let fi = &self.manifest.features;
        decode_descriptors(self.descriptor_bytes(i), fi.desc_encoding, fi.desc_dim)
    }

    /// Indices of view `i`'s `k` strongest stored keypoints by score, strongest first (ties in
    /// stored order); all of them when it has no more than `k`.
    pub fn strongest_keypoints(&self, i: usize, k: usize) -> Vec<usize> {
        let kps = self.keypoints(i);
        let mut idx: Vec<usize> = (0..kps.len()).collect();
        idx.sort_by(|&a, &b| kps[b].score.total_cmp(&kps[a].score));
        idx.truncate(k);
        idx
    }

    /// Decoded descriptors of the keypoints `rows` of view `i` only, in that order.
    pub fn descriptor_rows(&self, i: usize, rows: &[usize]) -> Descriptors<'static> {
        let fi = &self.manifest.features;
        decode_descriptor_rows(
            self.descriptor_bytes(i),
            fi.desc_encoding,
            fi.desc_dim,
            rows,
        )
    }

    /// The compact retrieval index, if the database has one ([`crate::index`]).
    pub fn index(&self) -> Option<&CompactIndex<Mmap>> {
        self.index.as_ref()
    }

    /// A copy of this database at `out` with a compact retrieval index learned from its global
    /// descriptors (replacing any it had): the files are copied, `index.bin` is added, and the new
    /// database is published atomically like a build. For databases built without one.
    pub fn write_with_index(
        &self,
        out: &Path,
        settings: &IndexSettings,
    ) -> Result<Manifest, Error> {
        settings.validate()?;
        let t = writing_dir(out)?;
        let mut files = self.manifest.files.clone();
        files.remove("index.bin");
        for n in files.keys() {
            std::fs::copy(self.dir.join(n), t.join(n))
                .map_err(|e| Error::io(self.dir.join(n), e))?;
        }
        let d = self.manifest.features.global_dim;
        let g = self.global_matrix();
        let (bytes, layout) = crate::index::build(
            |v| &g[v * d..(v + 1) * d],
            d,
            self.len(),
            self.retrievable(),
            &IndexSettings {
                build: "always".into(),
                ..settings.clone()
            },
            None,
        )?;
        let mut f = HashedFile::create(&t, "index.bin")?;
        f.write(&t, &bytes)?;
        let (n, e) = f.finish(&t)?;
        files.insert(n.to_string(), e);
        let mut manifest = self.manifest.clone();
        manifest.index_settings = Some(settings.clone());
        manifest.index = Some(layout);
        publish(manifest, files, &t, out)
    }

    /// The VLAD codebook, for VLAD databases.
    pub fn codebook(&self) -> Option<&Codebook> {
        self.codebook.as_ref()
    }

    /// The overview picture and its ENU extent, when the database has one.
    pub fn overview(&self) -> Option<(crate::image::RgbImage, OverviewInfo)> {
        let info = self.manifest.overview.clone()?;
        let img = crate::image::RgbImage::read(&self.dir.join("overview.png")).ok()?;
        Some((img, info))
    }

    /// Total bytes of the database files.
    pub fn total_bytes(&self) -> u64 {
        self.manifest.files.values().map(|e| e.bytes).sum()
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
