//! The VLAD codebook of a build: the views it is trained on, its k-means, and the shared codebook
//! file a cluster build's shards read instead of each training their own.

use std::path::Path;

use geoloc_core::camera::Pose;
use geoloc_core::vlad::Codebook;

use crate::error::BuildError;

pub(crate) const CODEBOOK_VIEWS: usize = 96;
/// Most descriptor rows the VLAD codebook's k-means sees.
pub(crate) const CODEBOOK_SAMPLES: usize = 60_000;

/// The fixed, shard-independent sample of the grid that trains the VLAD codebook.
pub(crate) fn codebook_sample(poses: &[Pose]) -> Vec<Pose> {
    let step = (poses.len() / CODEBOOK_VIEWS).max(1);
    poses
        .iter()
        .step_by(step)
        .take(CODEBOOK_VIEWS)
        .copied()
        .collect()
}

/// Trains the VLAD codebook on descriptor rows (`dim` wide) from the sample views.
pub(crate) fn train_codebook(rows: &[f32], dim: usize, k: usize) -> Result<Codebook, BuildError> {
    let n = rows.len() / dim.max(1);
    let stride = (n / CODEBOOK_SAMPLES).max(1);
    let sampled: Vec<f32> = (0..n)
        .step_by(stride)
        .flat_map(|i| rows[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    Codebook::train(&sampled, dim, k, 0x6765_6f6c).ok_or_else(|| {
        BuildError::State(format!(
            "too few local features ({n}) in the sample views to train a {k}-word VLAD codebook: \
             is the map textured, and does the camera see it?"
        ))
    })
}
/// First line of a shared codebook file; the build hash, the clusters and the width follow it,
/// then the centroids as little-endian f32.
const SHARED_CODEBOOK_MAGIC: &str = "geoloc-codebook 1";

/// Writes a shared codebook file for the build `hash` (atomically: a temporary file renamed).
pub(crate) fn write_shared_codebook(
    out: &Path,
    hash: &str,
    cb: &Codebook,
) -> Result<(), BuildError> {
    let mut bytes = format!("{SHARED_CODEBOOK_MAGIC} {hash} {} {}\n", cb.k, cb.dim).into_bytes();
    bytes.extend_from_slice(bytemuck::cast_slice(&cb.centroids));
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| geoloc_core::Error::io(dir, e))?;
    }
    let tmp = out.with_extension("tmp");
    std::fs::write(&tmp, &bytes).map_err(|e| geoloc_core::Error::io(&tmp, e))?;
    std::fs::rename(&tmp, out).map_err(|e| geoloc_core::Error::io(out, e))?;
    Ok(())
}

/// Reads a codebook written by [`crate::build::train_shared_codebook`], refusing one of another build (config,
/// map, models or grid: the hash differs) or a damaged one.
pub(crate) fn read_shared_codebook(
    path: &Path,
    hash: &str,
    k: usize,
) -> Result<Codebook, BuildError> {
    let bad = |why: &str| {
        BuildError::Config(format!(
            "--codebook {}: {why}; train it with `geoloc build-db --config <this config> --codebook-only --out FILE`",
            path.display()
        ))
    };
    // Unreadable is bad input too (exit 2, not a transient I/O error to retry).
    let bytes = std::fs::read(path).map_err(|e| bad(&format!("cannot read it ({e})")))?;
    let nl = bytes
        .iter()
        .position(|&b| b == b'\n')
        .ok_or_else(|| bad("not a codebook file"))?;
    let head = String::from_utf8_lossy(&bytes[..nl]).to_string();
    let fields: Vec<&str> = head.split_whitespace().collect();
    let [m0, m1, h, kk, dd] = fields[..] else {
        return Err(bad("not a codebook file"));
    };
    if format!("{m0} {m1}") != SHARED_CODEBOOK_MAGIC {
        return Err(bad("not a codebook file"));
    }
    if h != hash {
        return Err(bad(
            "trained for another config, map, models or grid than this build's",
        ));
    }
    let (Ok(fk), Ok(dim)) = (kk.parse::<usize>(), dd.parse::<usize>()) else {
        return Err(bad("damaged header"));
    };
    let data = &bytes[nl + 1..];
    if fk != k || dim == 0 || data.len() != k * dim * 4 {
        return Err(bad("damaged: its size does not match its header"));
    }
    let centroids: Vec<f32> = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if !centroids.iter().all(|v| v.is_finite()) {
        return Err(bad("damaged: non-finite centroids"));
    }
    Ok(Codebook { k, dim, centroids })
}
