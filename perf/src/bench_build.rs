//! Benchmark of the database build: rendering views/s, feature extraction views/s per backend,
//! whole-build views/s, bytes per view and database open time, on the built-in synthetic area.
//!
//! `cargo run --release -p geoloc-perf --bin bench-build -- [--models ../shared/models] [--views 64]`

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use geoloc_core::camera::Pose;
use geoloc_core::db::Database;
use geoloc_core::extractors::local_extractor;
use geoloc_core::features::{FeatureConfig, GlobalKind, ImageDescriptor, LocalKind};
use geoloc_core::image::RgbImage;
use geoloc_core::onnx::EffnetDescriptor;
use geoloc_core::render::{render, RenderOptions};
use geoloc_db_builder::config::demo_config;
use geoloc_db_builder::{build, load_map, BuildOptions};
use rayon::prelude::*;

#[derive(Parser)]
struct Args {
    /// Folder with the ONNX models (adds XFeat, ALIKED and EfficientNet to the run).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Views per measurement.
    #[arg(long, default_value_t = 64)]
    views: usize,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let cfg = demo_config(LocalKind::Sift);
    let cam = cfg.camera()?;
    let map = load_map(&cfg, &cam)?;
    let threads = rayon::current_num_threads();
    println!(
        "# bench-build: {} views per measurement, {threads} threads, camera {}x{}",
        args.views, cam.width, cam.height
    );
    let poses: Vec<Pose> = (0..args.views)
        .map(|i| Pose {
            position: [
                (i % 8) as f64 * 20.0 - 70.0,
                (i / 8) as f64 * 20.0 - 70.0,
                95.0,
            ],
            heading_deg: (i * 45 % 360) as f64,
            tilt_deg: 45.0,
            roll_deg: 0.0,
        })
        .collect();
    let ropts = RenderOptions {
        max_range_m: cfg.render.max_range_m,
        ..RenderOptions::default()
    };
    let t = Instant::now();
    let views: Vec<RgbImage> = poses
        .par_iter()
        .map(|p| {
            let r = render(&map, &cam, p, &ropts);
            RgbImage {
                width: r.width,
                height: r.height,
                data: r.rgb,
            }
        })
        .collect();
    let s = t.elapsed().as_secs_f64();
    println!(
        "render            {:8.1} views/s  ({:.1} ms per view per thread)",
        views.len() as f64 / s,
        s * 1e3 * threads as f64 / views.len() as f64
    );

    let mut kinds = vec![(LocalKind::Sift, None), (LocalKind::Orb, None)];
    if let Some(m) = &args.models {
        kinds.push((LocalKind::Xfeat, Some(m.join("xfeat_k2048.onnx"))));
        kinds.push((LocalKind::Aliked, Some(m.join("aliked_n16_k2048.onnx"))));
    }
    for (kind, model) in kinds {
        let fc = FeatureConfig {
            local: kind,
            global: GlobalKind::Vlad,
            max_keypoints: kind.default_max_keypoints(),
            vlad_clusters: 32,
            local_model: model,
            global_model: None,
            threads,
            execution: Default::default(),
        };
        let n = if kind == LocalKind::Aliked {
            views.len().min(16)
        } else {
            views.len()
        };
        let t = Instant::now();
        let count: usize = if geoloc_core::extractors::parallel_extractors(kind) {
            views[..n]
                .par_iter()
                .map_init(
                    || local_extractor(&fc),
                    |e, v| {
                        e.as_mut()
                            .ok()
                            .and_then(|e| e.extract(v.view(), None).ok())
                            .map_or(0, |f| f.keypoints.len())
                    },
                )
                .sum()
        } else {
            let mut e = local_extractor(&fc)?;
            let mut c = 0;
            for v in &views[..n] {
                c += e.extract(v.view(), None)?.keypoints.len();
            }
            c
        };
        let s = t.elapsed().as_secs_f64();
        println!(
            "local {:<10}  {:8.1} views/s  ({} keypoints per view)",
            format!("{kind:?}"),
            n as f64 / s,
            count / n
        );
    }
    if let Some(m) = &args.models {
        let mut g = EffnetDescriptor::new(
            &m.join("effnet_lite0_gem.onnx"),
            threads,
            &Default::default(),
        )?;
        let t = Instant::now();
        for v in &views {
            g.describe(v.view())?;
        }
        println!(
            "global Effnet     {:8.1} views/s",
            views.len() as f64 / t.elapsed().as_secs_f64()
        );
    }

    // Whole builds of the demo area.
    let tmp = tempfile::tempdir()?;
    let mut builds = vec![
        ("sift+vlad", demo_config(LocalKind::Sift)),
        ("orb+vlad", demo_config(LocalKind::Orb)),
    ];
    if let Some(m) = &args.models {
        let mut c = demo_config(LocalKind::Xfeat);
        c.features.models_dir = Some(m.clone());
        c.features.global = GlobalKind::Effnet;
        builds.push(("xfeat+effnet", c));
    }
    for (name, c) in builds {
        let out = tmp.path().join(name);
        let r = build(
            &c,
            &BuildOptions {
                out: out.clone(),
                resume: false,
                shard: None,
                progress: false,
                stop: None,
                codebook: None,
            },
        )
        .context(name)?;
        let db = Database::open(&out)?;
        let bytes = db.total_bytes();
        drop(db);
        let t = Instant::now();
        let reps = 200;
        for _ in 0..reps {
            let d = Database::open(&out)?;
            std::hint::black_box(d.global_matrix().len());
        }
        let open_ms = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        println!(
            "build {:<12} {:8.1} views/s  ({} views in {:.1} s), {:.1} KB/view, open {:.3} ms",
            name,
            r.manifest.views as f64 / r.seconds_total,
            r.manifest.views,
            r.seconds_total,
            bytes as f64 / r.manifest.views as f64 / 1e3,
            open_ms
        );
    }
    Ok(())
}
