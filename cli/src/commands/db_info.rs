//! geoloc db-info: a database's manifest, sizes and checks.

use crate::*;

pub(crate) fn db_info(dir: &Path, json: bool, verify: bool) -> Result<()> {
    let t = std::time::Instant::now();
    let db = Database::open(dir)?;
    let open_ms = t.elapsed().as_secs_f64() * 1e3;
    if verify {
        db.verify()?;
    }
    let m = &db.manifest;
    let bytes = db.total_bytes();
    let f = &m.features;
    if json {
        let v = serde_json::json!({
            "views": m.views,
            "keypoints": m.keypoints,
            "bytes": bytes,
            "bytes_per_view": bytes as f64 / m.views.max(1) as f64,
            "keypoints_per_view": m.keypoints as f64 / m.views.max(1) as f64,
            "local": f.config.local,
            "global": f.config.global,
            "desc_encoding": f.desc_encoding,
            "desc_dim": f.desc_dim,
            "global_dim": f.global_dim,
            "models": f.model_sha256,
            "origin": m.origin,
            "camera": m.camera,
            "area": m.grid.area,
            "spacing_m": m.grid.spacing_m,
            "altitudes_agl_m": m.grid.altitudes_agl_m,
            "tilts_deg": m.grid.tilts_deg,
            "heading_step_deg": m.grid.heading_step_deg,
            "shard": m.shard,
            "db_id": m.db_id,
            "version": m.version,
            "map_source": m.map_source,
            "verified": verify,
            "open_ms": open_ms,
            "retrieval_rule": db.retrieval_rule(),
            "retrievable_views": db.retrievable().len(),
            "excluded_views": m.views - db.retrievable().len(),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "database   {} (format v{}, id {})",
        dir.display(),
        m.version,
        m.db_id
    );
    println!(
        "views      {} ({} keypoints, {:.0} per view)",
        m.views,
        m.keypoints,
        m.keypoints as f64 / m.views.max(1) as f64
    );
    let rule = db.retrieval_rule();
    println!(
        "retrieval  {} views retrievable, {} left out (< {:.0} % of the view on the map, < {} keypoints, or a degenerate global vector)",
        db.retrievable().len(),
        m.views - db.retrievable().len(),
        rule.min_valid_fraction * 100.0,
        rule.min_keypoints
    );
    match (m.index, m.files.get("index.bin")) {
        (Some(l), Some(e)) => println!(
            "index      {} views, PCA-whitened to {} dims, int8, {} lists ({} probed), {:.0} B per view",
            l.entries,
            l.dims,
            l.nlist,
            l.nprobe,
            e.bytes as f64 / l.entries.max(1) as f64
        ),
        _ => println!("index      none (exact scan; `geoloc index-db` adds one)"),
    }
    println!(
        "size       {:.2} MB, {:.1} KB per view",
        bytes as f64 / 1e6,
        bytes as f64 / m.views.max(1) as f64 / 1e3
    );
    println!(
        "features   local {:?} ({}-d {:?}), global {:?} ({}-d)",
        f.config.local, f.desc_dim, f.desc_encoding, f.config.global, f.global_dim
    );
    println!(
        "camera     {}x{}, hfov {:.1} deg",
        m.camera.width,
        m.camera.height,
        m.camera.hfov_deg()
    );
    println!(
        "grid       spacing {:.1} m, altitudes {:?} m AGL, tilts {:?} deg, heading step {:.1} deg",
        m.grid.spacing_m, m.grid.altitudes_agl_m, m.grid.tilts_deg, m.grid.heading_step_deg
    );
    let (la, lo): (Vec<f64>, Vec<f64>) = m.grid.area.iter().map(|p| (p[0], p[1])).unzip();
    let mn = |v: &[f64]| v.iter().copied().fold(f64::MAX, f64::min);
    let mx = |v: &[f64]| v.iter().copied().fold(f64::MIN, f64::max);
    println!(
        "area       lat {:.6}..{:.6}, lon {:.6}..{:.6}",
        mn(&la),
        mx(&la),
        mn(&lo),
        mx(&lo)
    );
    println!(
        "origin     {:.7}, {:.7}",
        m.origin.lat_deg, m.origin.lon_deg
    );
    if m.shard.count > 1 {
        println!(
            "shard      {}/{} (poses {}.. of {})",
            m.shard.index, m.shard.count, m.shard.first_pose, m.shard.poses_total
        );
    }
    println!("map        {}", m.map_source);
    println!(
        "opened in  {open_ms:.2} ms{}",
        if verify { ", checksums verified" } else { "" }
    );
    Ok(())
}
