//! Renderer benchmark on an area config's own map and pose grid: milliseconds per view on one
//! thread (median of rounds, views alternating), and a hash of every rendered colour and depth
//! byte, so that two builds of the renderer can be compared for speed and for identical output.

use std::hash::Hasher;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use geoloc_core::render::render;
use geoloc_db_builder::build::{load_map, pose_grid};
use geoloc_db_builder::config::AreaConfig;
use geoloc_db_builder::view::render_options;

#[derive(Parser)]
#[command(
    about = "Render every k-th pose of an area config's grid; ms per view and an output hash"
)]
struct Args {
    /// Area config (its map and grid).
    #[arg(long)]
    config: PathBuf,
    /// Views rendered (evenly spread over the grid).
    #[arg(long, default_value_t = 96)]
    views: usize,
    /// Rounds over those views (the median round is reported).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let cfg = AreaConfig::from_file(&args.config).context("area config")?;
    let cam = cfg.camera()?;
    let map = load_map(&cfg, &cam)?;
    let grid = pose_grid(&cfg, &map, &cam)?;
    let n = args.views.clamp(1, grid.poses.len().max(1));
    let poses: Vec<_> = (0..n)
        .filter_map(|i| grid.poses.get(i * grid.poses.len() / n).copied())
        .collect();
    let ropts = render_options(&cfg, &map);
    let mut rounds = Vec::new();
    let mut hash = 0u64;
    for _ in 0..args.rounds.max(1) {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        let t = Instant::now();
        for p in &poses {
            let r = render(&map, &cam, p, &ropts);
            h.write(&r.rgb);
            for d in &r.depth {
                h.write_u32(d.to_bits());
            }
        }
        rounds.push(t.elapsed().as_secs_f64() * 1e3 / poses.len() as f64);
        hash = h.finish();
    }
    rounds.sort_by(f64::total_cmp);
    println!(
        "render {:.2} ms per view on one thread (median of {} rounds over {} views; min {:.2}), output hash {hash:016x}",
        rounds[rounds.len() / 2],
        rounds.len(),
        poses.len(),
        rounds[0]
    );
    Ok(())
}
