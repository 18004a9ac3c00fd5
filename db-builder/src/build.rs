//! The build itself: map loading, pose grid, then per view (`view.rs`) render -> local features ->
//! 3D points -> global descriptor, checkpointed in chunks and assembled into a database at the end.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use geoloc_core::camera::Camera;
use geoloc_core::db::{self, DbWriter, FeatureInfo, GridInfo, Manifest, ShardInfo};
use geoloc_core::features::{self, FeatureConfig, GlobalKind};
use geoloc_core::geodesy::Geodetic;
use geoloc_core::map::MapData;
use geoloc_core::maploader;
use geoloc_core::onnx::{file_sha256, hex};
use geoloc_core::synth::{generate, SynthParams};
use geoloc_core::vlad::Codebook;
use sha2::{Digest, Sha256};

use crate::chunk::{read_chunk, write_chunk};
use crate::config::AreaConfig;
use crate::error::BuildError;
use crate::grid::{make_grid, polygon_enu, PoseGrid};

use crate::chunk::CHUNK;
use crate::codebook::{read_shared_codebook, write_shared_codebook};
use crate::progress::Progress;
use crate::view::{Backends, StepTimes, ViewMaker};

/// How to run a build.
#[derive(Debug, Clone, Default)]
pub struct BuildOptions {
    pub out: PathBuf,
    pub resume: bool,
    /// `(index, count)`: build only slice `index` of `count`.
    pub shard: Option<(usize, usize)>,
    pub progress: bool,
    /// Set (by a signal handler) to stop at the next checkpoint with [`BuildError::Interrupted`].
    pub stop: Option<Arc<AtomicBool>>,
    /// The area's VLAD codebook, trained once by [`train_shared_codebook`] (`build-db
    /// --codebook-only`) and read by every shard instead of trained by each; refused unless it was
    /// trained for this config, map, models and grid.
    pub codebook: Option<PathBuf>,
}

/// What a build did.
#[derive(Debug, Clone)]
pub struct BuildReport {
    pub manifest: Manifest,
    pub poses_total: usize,
    pub views_built: usize,
    pub views_resumed: usize,
    pub seconds_total: f64,
    pub steps: StepTimes,
}

/// Loads the map of a config: the synthetic area, or the GDAL rasters cropped to the search area plus
/// the distance a camera of the grid can see.
pub fn load_map(cfg: &AreaConfig, cam: &Camera) -> Result<MapData, BuildError> {
    let mut map = load_map_full(cfg, cam)?;
    if let Some(r) = cfg.map.ortho_resolution_m {
        map.coarsen_texture(r);
    }
    if let Some([e, n]) = cfg.map.ortho_shift_m {
        map.texture.x0 += e;
        map.texture.y0 += n;
    }
    Ok(map)
}

fn load_map_full(cfg: &AreaConfig, cam: &Camera) -> Result<MapData, BuildError> {
    if let Some(s) = &cfg.map.synthetic {
        return Ok(generate(&SynthParams {
            seed: s.seed,
            size_m: s.size_m,
            origin: Geodetic {
                lat_deg: s.origin[0],
                lon_deg: s.origin[1],
                alt_m: 0.0,
            },
            ..SynthParams::default()
        }));
    }
    let (Some(o), Some(d)) = (&cfg.map.ortho, &cfg.map.dem) else {
        return Err(BuildError::Config("[map] needs ortho and dem".into()));
    };
    let poly = cfg.area_polygon();
    let origin = cfg.area_centre();
    let frame = geoloc_core::geodesy::EnuFrame::new(Geodetic {
        lat_deg: origin.0,
        lon_deg: origin.1,
        alt_m: 0.0,
    });
    let pe = polygon_enu(&frame, &poly);
    let (x0, y0, x1, y1) = pe
        .iter()
        .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
            (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
        });
    let margin = visible_margin(cfg, cam);
    let region = (x0 - margin, y0 - margin, x1 + margin, y1 + margin);
    Ok(maploader::load_gdal(
        &cfg.resolve(o),
        &cfg.resolve(d),
        origin,
        region,
    )?)
}

/// How far beyond the search area a camera of the grid can see (bounded by `max_range_m`).
fn visible_margin(cfg: &AreaConfig, cam: &Camera) -> f64 {
    let half_v = cam.vfov_deg() / 2.0;
    let half_h = (cam.hfov_deg() / 2.0).to_radians();
    let mut m: f64 = 0.0;
    for &alt in &cfg.grid.altitudes_agl_m {
        for &t in &cfg.grid.tilts_deg {
            let top = t - half_v;
            let d = if top <= 1.0 {
                cfg.render.max_range_m
            } else {
                alt / top.to_radians().tan()
            };
            m = m.max(d / half_h.cos());
        }
    }
    m.min(cfg.render.max_range_m) + 20.0
}

/// The pose grid of a config over its loaded map.
pub fn pose_grid(cfg: &AreaConfig, map: &MapData, cam: &Camera) -> Result<PoseGrid, BuildError> {
    let g = &cfg.grid;
    make_grid(
        map,
        cam,
        &cfg.area_polygon(),
        &g.altitudes_agl_m,
        &g.tilts_deg,
        g.heading_step_deg,
        g.spacing_m,
    )
}

/// The SHA-256 of every model file a feature config names, by file name.
fn model_hashes(
    fc: &FeatureConfig,
) -> Result<std::collections::BTreeMap<String, String>, BuildError> {
    let mut models = std::collections::BTreeMap::new();
    for p in [&fc.local_model, &fc.global_model].into_iter().flatten() {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        models.insert(name, file_sha256(p)?);
    }
    Ok(models)
}

/// Trains an area's VLAD codebook alone, exactly as a build would, and writes it to `out` with
/// the build hash it belongs to (`geoloc build-db --codebook-only`): the shards of a cluster build
/// read it (`--codebook`) instead of each rendering and describing the sample views and running
/// k-means. `Ok(false)`, and nothing written, when the config's global descriptor needs no
/// codebook (EffNet).
pub fn train_shared_codebook(
    cfg: &AreaConfig,
    out: &Path,
    progress: bool,
) -> Result<bool, BuildError> {
    let cam = cfg.camera()?;
    let fc = cfg.feature_config()?;
    if fc.global != GlobalKind::Vlad {
        return Ok(false);
    }
    let models = model_hashes(&fc)?;
    let backends = Backends::new(&fc)?;
    let map = load_map(cfg, &cam)?;
    let grid = pose_grid(cfg, &map, &cam)?;
    let hash = build_hash(cfg, &fc, &cam, &map, &grid, &models);
    let (enc, _) = fc.local.encoding();
    let mut maker = ViewMaker::new(cfg, &map, &cam, backends, enc);
    let cb = maker
        .train_area_codebook(&grid.poses, fc.vlad_clusters, progress, || false, |_| false)?
        .ok_or_else(|| BuildError::State("codebook training stopped".into()))?;
    write_shared_codebook(out, &hash, &cb)?;
    Ok(true)
}

fn build_hash(
    cfg: &AreaConfig,
    fc: &FeatureConfig,
    cam: &Camera,
    map: &MapData,
    grid: &PoseGrid,
    models: &std::collections::BTreeMap<String, String>,
) -> String {
    let mut h = Sha256::new();
    h.update(format!("v{}", db::VERSION));
    h.update(serde_json::to_string(&cfg.map).unwrap_or_default());
    h.update(serde_json::to_string(&cfg.grid).unwrap_or_default());
    h.update(serde_json::to_string(&cfg.render).unwrap_or_default());
    h.update(serde_json::to_string(cam).unwrap_or_default());
    let mut fc2 = fc.clone();
    fc2.local_model = None;
    fc2.global_model = None;
    fc2.threads = 0;
    h.update(serde_json::to_string(&fc2).unwrap_or_default());
    h.update(serde_json::to_string(models).unwrap_or_default());
    h.update(format!("{:?}", map.frame.origin));
    h.update(grid.poses.len().to_le_bytes());
    hex(&h.finalize())[..32].to_string()
}

/// Runs a build (or one shard of it) into `opts.out`.
pub fn build(cfg: &AreaConfig, opts: &BuildOptions) -> Result<BuildReport, BuildError> {
    let t0 = Instant::now();
    let cam = cfg.camera()?;
    let fc = cfg.feature_config()?;
    if opts.out.exists() {
        return Err(BuildError::State(format!(
            "{} already exists; choose another --out or remove it",
            opts.out.display()
        )));
    }
    let models = model_hashes(&fc)?;
    // Load backends before the (possibly long) map step, so a bad model fails fast.
    let backends = Backends::new(&fc)?;
    let t = Instant::now();
    let map = load_map(cfg, &cam)?;
    let t_map = t.elapsed().as_secs_f64();
    let area = cfg.area_polygon();
    let g = &cfg.grid;
    let grid = pose_grid(cfg, &map, &cam)?;
    let total = grid.poses.len();
    let (si, sn) = opts.shard.unwrap_or((0, 1));
    if sn == 0 || si >= sn {
        return Err(BuildError::Config(format!(
            "--shard {si}/{sn}: the index must be below the count"
        )));
    }
    let first = total * si / sn;
    let last = total * (si + 1) / sn;
    let (enc, desc_dim) = fc.local.encoding();
    let dbytes = db::desc_bytes(enc, desc_dim);
    let global_dim_est = match fc.global {
        GlobalKind::Vlad => {
            fc.vlad_clusters
                * if enc == features::DescEncoding::Bits {
                    desc_dim * 8
                } else {
                    desc_dim
                }
        }
        GlobalKind::Effnet => 1280,
    };
    let per_view = 48 + 8 + global_dim_est * 4 + fc.max_keypoints * (24 + dbytes);
    let hash = build_hash(cfg, &fc, &cam, &map, &grid, &models);
    if opts.progress {
        eprintln!(
            "grid: {} positions ({:.1} m spacing{}) x {} altitudes x {} tilts x {} headings = {} poses{}",
            grid.positions,
            grid.spacing_m,
            if g.spacing_m.is_none() { ", default rule" } else { "" },
            g.altitudes_agl_m.len(),
            g.tilts_deg.len(),
            grid.headings.len(),
            total,
            if sn > 1 { format!(", this shard {si}/{sn}: poses {first}..{last}") } else { String::new() }
        );
        if grid.dropped_positions > 0 {
            eprintln!(
                "grid: {} positions dropped (no DEM ground below them)",
                grid.dropped_positions
            );
        }
        eprintln!(
            "estimated database size: {:.1} MB (at most {:.1} KB per view: {} keypoints, {}-d {:?} global)",
            (last - first) as f64 * per_view as f64 / 1e6,
            per_view as f64 / 1e3,
            fc.max_keypoints,
            global_dim_est,
            fc.global
        );
    }

    // Work directory for checkpoints.
    let name = opts
        .out
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "db".into());
    let work = opts.out.with_file_name(format!("{name}.partial"));
    let stamp = work.join("build-hash");
    if work.exists() {
        if !opts.resume {
            return Err(BuildError::State(format!(
                "{} holds an interrupted build: pass --resume to continue it, or remove it",
                work.display()
            )));
        }
        let old = std::fs::read_to_string(&stamp).unwrap_or_default();
        if old.trim() != format!("{hash} {si}/{sn}") {
            return Err(BuildError::State(format!(
                "{} belongs to a build with another config, map, models or shard: remove it to start afresh",
                work.display()
            )));
        }
    } else {
        std::fs::create_dir_all(&work).map_err(|e| geoloc_core::Error::io(&work, e))?;
        std::fs::write(&stamp, format!("{hash} {si}/{sn}"))
            .map_err(|e| geoloc_core::Error::io(&stamp, e))?;
    }

    // One build of one path at a time: a second job given the same --out is refused, not interleaved.
    let lock_path = work.join("lock");
    let lock =
        std::fs::File::create(&lock_path).map_err(|e| geoloc_core::Error::io(&lock_path, e))?;
    if lock.try_lock().is_err() {
        return Err(BuildError::State(format!(
            "another build is writing {} (its lock {} is held): give each job its own --out",
            opts.out.display(),
            lock_path.display()
        )));
    }

    let mut maker = ViewMaker::new(cfg, &map, &cam, backends, enc);
    maker.steps.map = t_map;
    let stopped = || opts.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst));
    let interrupted = |done: usize| BuildError::Interrupted {
        done,
        total: last - first,
        partial: work.clone(),
    };

    // VLAD codebook from a fixed, shard-independent sample of the whole grid.
    let codebook = if fc.global == GlobalKind::Vlad {
        let cb_path = work.join("codebook.bin");
        let existing = std::fs::read(&cb_path)
            .ok()
            .filter(|b| b.len() % 4 == 0 && !b.is_empty());
        let cb = if let Some(b) = existing {
            let c: Vec<f32> = b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            Codebook {
                k: fc.vlad_clusters,
                dim: c.len() / fc.vlad_clusters,
                centroids: c,
            }
        } else {
            let cb = match &opts.codebook {
                Some(shared) => read_shared_codebook(shared, &hash, fc.vlad_clusters)?,
                None => {
                    let mine = &grid.poses[first..last];
                    maker
                        .train_area_codebook(
                            &grid.poses,
                            fc.vlad_clusters,
                            opts.progress,
                            stopped,
                            |p| mine.contains(p),
                        )?
                        .ok_or_else(|| interrupted(0))?
                }
            };
            let tmp = cb_path.with_extension("tmp");
            std::fs::write(&tmp, bytemuck::cast_slice(&cb.centroids))
                .map_err(|e| geoloc_core::Error::io(&tmp, e))?;
            std::fs::rename(&tmp, &cb_path).map_err(|e| geoloc_core::Error::io(&cb_path, e))?;
            cb
        };
        Some(cb)
    } else {
        None
    };

    // Views, chunk by chunk.
    let poses = &grid.poses[first..last];
    let nchunks = poses.len().div_ceil(CHUNK);
    let mut pb = Progress::new(opts.progress, poses.len() as u64, "views");
    let (mut built, mut resumed) = (0, 0);
    let mut global_dim = None;
    for c in 0..nchunks {
        let path = work.join(format!("chunk-{c:06}.bin"));
        let part = &poses[c * CHUNK..((c + 1) * CHUNK).min(poses.len())];
        if let Some(v) = read_chunk(&path)
            .filter(|v| v.len() == part.len() && v.iter().zip(part).all(|(a, b)| a.pose == *b))
        {
            resumed += v.len();
            global_dim = v.first().map(|x| x.global.len()).or(global_dim);
            pb.inc(part.len() as u64);
            continue;
        }
        if stopped() {
            pb.finish();
            return Err(interrupted(built + resumed));
        }
        let recs = maker.records(part, codebook.as_ref())?;
        global_dim = recs.first().map(|r| r.global.len()).or(global_dim);
        let t = Instant::now();
        write_chunk(&path, &recs)?;
        maker.steps.io += t.elapsed().as_secs_f64();
        built += recs.len();
        pb.inc(part.len() as u64);
    }
    pb.finish();
    if stopped() {
        return Err(interrupted(built + resumed));
    }
    let t_assemble = Instant::now();

    // Assemble the database.
    let global_dim = global_dim.unwrap_or(global_dim_est);
    let mut w = DbWriter::create(&opts.out, global_dim, dbytes)?;
    for c in 0..nchunks {
        let path = work.join(format!("chunk-{c:06}.bin"));
        let views = read_chunk(&path).ok_or_else(|| {
            BuildError::State(format!(
                "checkpoint {} vanished or is corrupt",
                path.display()
            ))
        })?;
        for v in &views {
            w.push(v)?;
        }
    }
    // A small map picture for plots: the search area and a quarter of its size around it.
    let pe = polygon_enu(&map.frame, &area);
    let (x0, y0, x1, y1) = pe
        .iter()
        .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
            (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
        });
    let pad = 0.25 * (x1 - x0).max(y1 - y0);
    let (ov, ob) = geoloc_core::map::overview(&map, (x0 - pad, y0 - pad, x1 + pad, y1 + pad), 1024);
    w.add_file("overview.png", ov.encode(".png", None)?);
    let manifest = Manifest {
        format: db::FORMAT.into(),
        version: db::VERSION,
        db_id: String::new(),
        created_by: format!("geoloc {}", env!("CARGO_PKG_VERSION")),
        origin: map.frame.origin,
        camera: cam,
        grid: GridInfo {
            spacing_m: grid.spacing_m,
            altitudes_agl_m: g.altitudes_agl_m.clone(),
            tilts_deg: g.tilts_deg.clone(),
            heading_step_deg: 360.0 / grid.headings.len() as f64,
            area,
            build_hash: hash,
        },
        shard: ShardInfo {
            index: si,
            count: sn,
            first_pose: first,
            poses_total: total,
        },
        features: FeatureInfo {
            config: fc.clone(),
            desc_encoding: enc,
            desc_dim,
            global_dim,
            model_sha256: models,
        },
        views: 0,
        keypoints: 0,
        map_source: map.source.clone(),
        map_resolution_m: Some(map.texture_resolution_m()),
        map_error: Some(geoloc_core::localize::MapError::new(
            map.texture_resolution_m(),
            map.terrain.res,
            cfg.map.coregistration_sigma_m,
            cfg.map.dsm_sigma_m,
        )),
        overview: Some(db::OverviewInfo {
            min_x: ob.0,
            min_y: ob.1,
            max_x: ob.2,
            max_y: ob.3,
        }),
        files: Default::default(),
        retrieval: Some(cfg.retrieval.clone()),
        index_settings: Some(cfg.index.clone()),
        index: None,
        checksum: String::new(),
    };
    let manifest = w.finish(manifest, codebook.as_ref())?;
    drop(lock);
    std::fs::remove_dir_all(&work).map_err(|e| geoloc_core::Error::io(&work, e))?;
    maker.steps.io += t_assemble.elapsed().as_secs_f64();
    Ok(BuildReport {
        manifest,
        poses_total: total,
        views_built: built,
        views_resumed: resumed,
        seconds_total: t0.elapsed().as_secs_f64(),
        steps: maker.steps,
    })
}

/// Default output folder next to a config: `<config stem>.db`.
pub fn default_out(config: &Path) -> PathBuf {
    config.with_extension("db")
}
