//! Checkpoint chunks of a running build: a few dozen finished views per file, written atomically, so
//! `--resume` skips what is done. Layout: magic, version, view count, views, SHA-256 trailer.

use std::path::Path;

use geoloc_core::camera::Pose;
use geoloc_core::db::{KeypointRecord, ViewRecord};
use sha2::{Digest, Sha256};

use crate::error::BuildError;

/// Views per checkpoint chunk.
pub(crate) const CHUNK: usize = 32;

const MAGIC: &[u8; 4] = b"GLCK";
const VERSION: u32 = 2;

fn put_u32(b: &mut Vec<u8>, v: usize) {
    b.extend_from_slice(&(v as u32).to_le_bytes());
}

/// Writes views to `path` (via a temporary file and rename).
pub fn write_chunk(path: &Path, views: &[ViewRecord]) -> Result<(), BuildError> {
    let mut b = Vec::new();
    b.extend_from_slice(MAGIC);
    put_u32(&mut b, VERSION as usize);
    put_u32(&mut b, views.len());
    for v in views {
        let p = &v.pose;
        for x in [
            p.position[0],
            p.position[1],
            p.position[2],
            p.heading_deg,
            p.tilt_deg,
            p.roll_deg,
        ] {
            b.extend_from_slice(&x.to_le_bytes());
        }
        put_u32(&mut b, v.global.len());
        b.extend_from_slice(bytemuck::cast_slice(&v.global));
        put_u32(&mut b, v.keypoints.len());
        b.extend_from_slice(bytemuck::cast_slice(&v.keypoints));
        put_u32(&mut b, v.descriptors.len());
        b.extend_from_slice(&v.descriptors);
        b.extend_from_slice(&v.coverage.to_le_bytes());
    }
    let h = Sha256::digest(&b);
    b.extend_from_slice(&h);
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, &b).map_err(|e| geoloc_core::Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| geoloc_core::Error::io(path, e))?;
    Ok(())
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.at..self.at + n)?;
        self.at += n;
        Some(s)
    }
    fn u32(&mut self) -> Option<usize> {
        self.take(4)
            .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize)
    }
    fn f64(&mut self) -> Option<f64> {
        let s = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Some(f64::from_le_bytes(a))
    }
}

/// Reads a chunk; `None` if it is missing, truncated or fails its checksum (it is then rebuilt).
pub fn read_chunk(path: &Path) -> Option<Vec<ViewRecord>> {
    let b = std::fs::read(path).ok()?;
    if b.len() < 44 || &b[..4] != MAGIC {
        return None;
    }
    let (body, sum) = b.split_at(b.len() - 32);
    if Sha256::digest(body).as_slice() != sum {
        return None;
    }
    let mut r = Reader { b: body, at: 4 };
    if r.u32()? != VERSION as usize {
        return None;
    }
    let n = r.u32()?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let p: Vec<f64> = (0..6).map(|_| r.f64()).collect::<Option<_>>()?;
        let g = r.u32()?;
        let global: Vec<f32> = r
            .take(g * 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let k = r.u32()?;
        let kb = r.take(k * std::mem::size_of::<KeypointRecord>())?;
        let keypoints: Vec<KeypointRecord> = bytemuck::pod_collect_to_vec(kb);
        let d = r.u32()?;
        let descriptors = r.take(d)?.to_vec();
        let c = r.take(4)?;
        let coverage = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        out.push(ViewRecord {
            pose: Pose {
                position: [p[0], p[1], p[2]],
                heading_deg: p[3],
                tilt_deg: p[4],
                roll_deg: p[5],
            },
            global,
            keypoints,
            descriptors,
            coverage,
        });
    }
    Some(out)
}
