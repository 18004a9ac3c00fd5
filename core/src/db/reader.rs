//! Opens a database: memory-maps its files, checks them against the manifest, watches them for
//! replacement, and serves views, keypoints and descriptors.

use std::fs::File;
use std::path::{Path, PathBuf};

use memmap2::Mmap;

use crate::camera::Pose;
use crate::features::Descriptors;
use crate::index::CompactIndex;
use crate::vlad::Codebook;
use crate::Error;

use super::manifest::*;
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
