//! Writes a database: every file hashed as it is written into a temporary directory, the manifest
//! last, then the directory renamed into place.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use sha2::{Digest, Sha256};

use crate::camera::Pose;
use crate::index::IndexSettings;
use crate::onnx::hex;
use crate::vlad::Codebook;
use crate::Error;

use super::manifest::*;
use super::reader::Database;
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
pub(super) fn writing_dir(out: &Path) -> Result<PathBuf, Error> {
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
pub(super) fn publish(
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

impl Database {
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
                build: crate::index::IndexBuild::Always,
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
}
