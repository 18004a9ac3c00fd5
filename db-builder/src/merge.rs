//! Joins shard databases built with `--shard I/N` into one database.

use std::path::{Path, PathBuf};

use geoloc_core::db::{desc_bytes, Database, DbWriter, Manifest, ShardInfo, ViewRecord};

use crate::error::BuildError;

/// Merges shards (any order) into `out`; they must come from the same build and cover all N shards.
pub fn merge(shards: &[PathBuf], out: &Path) -> Result<Manifest, BuildError> {
    if shards.is_empty() {
        return Err(BuildError::Config("no shard databases given".into()));
    }
    let mut dbs = shards
        .iter()
        .map(|p| Database::open(p))
        .collect::<Result<Vec<_>, _>>()?;
    dbs.sort_by_key(|d| d.manifest.shard.index);
    let first = &dbs[0].manifest;
    let n = first.shard.count;
    if dbs.len() != n {
        return Err(BuildError::State(format!(
            "the build has {n} shards, {} were given",
            dbs.len()
        )));
    }
    let mut next_pose = 0;
    for (i, d) in dbs.iter().enumerate() {
        let m = &d.manifest;
        if m.grid.build_hash != first.grid.build_hash {
            return Err(BuildError::State(format!(
                "{} comes from another build (config, map or models differ)",
                d.dir.display()
            )));
        }
        if m.shard.index != i || m.shard.count != n {
            return Err(BuildError::State(format!(
                "shard {i}/{n} is missing or given twice"
            )));
        }
        if m.shard.first_pose != next_pose {
            return Err(BuildError::State(format!(
                "{}: shard does not continue the pose list",
                d.dir.display()
            )));
        }
        if m.files.get("codebook.bin").map(|e| &e.sha256)
            != first.files.get("codebook.bin").map(|e| &e.sha256)
        {
            return Err(BuildError::State(
                "the shards' VLAD codebooks differ: rebuild them with the same version".into(),
            ));
        }
        next_pose += m.views;
    }
    if next_pose != first.shard.poses_total {
        return Err(BuildError::State(format!(
            "the shards hold {next_pose} of {} poses",
            first.shard.poses_total
        )));
    }
    let fi = &first.features;
    let mut w = DbWriter::create(
        out,
        fi.global_dim,
        desc_bytes(fi.desc_encoding, fi.desc_dim),
    )?;
    for d in &dbs {
        let g = d.manifest.features.global_dim;
        for i in 0..d.len() {
            w.push(&ViewRecord {
                pose: d.pose(i),
                global: d.global_matrix()[i * g..(i + 1) * g].to_vec(),
                keypoints: d.keypoints(i).to_vec(),
                descriptors: d.descriptor_bytes(i).to_vec(),
                coverage: d.coverage(i),
            })?;
        }
    }
    if first.overview.is_some() {
        let p = dbs[0].dir.join("overview.png");
        w.add_file(
            "overview.png",
            std::fs::read(&p).map_err(|e| geoloc_core::Error::io(&p, e))?,
        );
    }
    let mut m = first.clone();
    m.shard = ShardInfo {
        index: 0,
        count: 1,
        first_pose: 0,
        poses_total: next_pose,
    };
    Ok(w.finish(m, dbs[0].codebook())?)
}
