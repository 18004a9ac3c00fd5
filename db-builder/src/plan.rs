//! `build-db --plan`: what a build will cost before it runs — poses, bytes, CPU-hours measured on a
//! sample of real views on this machine, memory, and the shard count for a target wall time.

use std::time::Instant;

use geoloc_core::camera::Pose;
use geoloc_core::features::GlobalKind;
use nix::sys::resource::{getrusage, UsageWho};
use serde::Serialize;

use crate::build::load_map;
use crate::build::pose_grid;
use crate::chunk::CHUNK;
use crate::codebook::{codebook_sample, train_codebook, CODEBOOK_SAMPLES};
use crate::config::AreaConfig;
use crate::error::BuildError;
use crate::view::{Backends, StepTimes, ViewMaker};

/// What to plan for.
#[derive(Debug, Clone)]
pub struct PlanOptions {
    /// Views rendered and described to measure the cost per view (spread over the grid).
    pub sample_views: usize,
    /// Wall time one shard job should take.
    pub target_hours: f64,
    /// CPUs each shard job gets (the estimate assumes the work scales with them).
    pub cpus_per_task: usize,
    /// Plan for this many shards instead of recommending a count.
    pub shards: Option<usize>,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            sample_views: 16,
            target_hours: 2.0,
            cpus_per_task: 4,
            shards: None,
        }
    }
}

/// The plan of a build (everything measured on this machine, extrapolated linearly).
#[derive(Debug, Clone, Serialize)]
pub struct Plan {
    pub poses: usize,
    pub positions: usize,
    pub spacing_m: f64,
    pub views_per_shard_max: usize,
    /// Database bytes per view, from the sample's records (poses, global, keypoints, descriptors).
    pub bytes_per_view: f64,
    pub bytes_total: f64,
    pub sample_views: usize,
    /// CPU seconds (all threads) per view, and wall seconds per view with this machine's threads.
    pub cpu_s_per_view: f64,
    pub wall_s_per_view: f64,
    pub threads: usize,
    /// Wall seconds per view of each step in the sample.
    pub steps_per_view: StepTimes,
    /// Loading the map (every job does it once).
    pub map_cpu_s: f64,
    /// Extra views every shard renders to train the shard-independent VLAD codebook (0 for EffNet),
    /// and the k-means on them (CPU s, extrapolated from the sample).
    pub codebook_views: usize,
    pub codebook_kmeans_cpu_s: f64,
    /// Fixed CPU seconds of every shard job (map + codebook).
    pub per_shard_overhead_cpu_s: f64,
    pub cpu_hours_total: f64,
    pub shards: usize,
    pub cpus_per_task: usize,
    pub wall_hours_per_shard: f64,
    pub target_hours: f64,
    /// Peak resident memory of this plan run (map + one chunk of views) and the request to make.
    pub peak_rss_mb: f64,
    pub mem_mb_per_task: u64,
    /// Set when no shard count reaches the target (the fixed per-shard cost alone exceeds it).
    pub note: Option<String>,
}

fn cpu_s() -> f64 {
    getrusage(UsageWho::RUSAGE_SELF)
        .map(|u| {
            let t = |v: nix::sys::time::TimeVal| v.tv_sec() as f64 + v.tv_usec() as f64 * 1e-6;
            t(u.user_time()) + t(u.system_time())
        })
        .unwrap_or(0.0)
}

fn peak_rss_mb() -> f64 {
    // Linux reports ru_maxrss in KiB.
    getrusage(UsageWho::RUSAGE_SELF)
        .map(|u| u.max_rss() as f64 / 1024.0)
        .unwrap_or(0.0)
}

/// Measures a sample of the build's views and plans the build.
pub fn plan(cfg: &AreaConfig, opts: &PlanOptions) -> Result<Plan, BuildError> {
    if !(opts.target_hours > 0.0 && opts.target_hours.is_finite()) {
        return Err(BuildError::Config(format!(
            "--target-hours {} must be a positive number",
            opts.target_hours
        )));
    }
    if opts.cpus_per_task == 0 || opts.sample_views == 0 || opts.shards == Some(0) {
        return Err(BuildError::Config(
            "--cpus-per-task, --plan-sample and --shards must be at least 1".into(),
        ));
    }
    let cam = cfg.camera()?;
    let fc = cfg.feature_config()?;
    let backends = Backends::new(&fc)?;
    let (c0, t0) = (cpu_s(), Instant::now());
    let map = load_map(cfg, &cam)?;
    let map_cpu_s = cpu_s() - c0;
    let map_wall = t0.elapsed().as_secs_f64();
    let grid = pose_grid(cfg, &map, &cam)?;
    let poses = grid.poses.len();
    let step = (poses / opts.sample_views).max(1);
    let sample: Vec<Pose> = grid
        .poses
        .iter()
        .step_by(step)
        .take(opts.sample_views)
        .copied()
        .collect();
    let (enc, _) = fc.local.encoding();
    let mut maker = ViewMaker::new(cfg, &map, &cam, backends, enc);
    // A codebook from the sample itself, only so that the sample's records are complete.
    let (codebook, kmeans_cpu_s, codebook_views) = if fc.global == GlobalKind::Vlad {
        let mut rows = Vec::new();
        let mut dim = 0;
        for part in sample.chunks(CHUNK) {
            dim = maker
                .descriptor_rows(part, &mut rows, |_| false)?
                .unwrap_or(dim);
        }
        let c = cpu_s();
        let cb = train_codebook(&rows, dim, fc.vlad_clusters)?;
        let measured = cpu_s() - c;
        // k-means is linear in the rows: the real codebook sees up to its sample cap.
        let n = (rows.len() / dim.max(1)).max(1);
        let real_rows =
            (n / sample.len().max(1) * codebook_sample(&grid.poses).len()).min(CODEBOOK_SAMPLES);
        (
            Some(cb),
            measured * real_rows as f64 / n as f64,
            codebook_sample(&grid.poses).len(),
        )
    } else {
        (None, 0.0, 0)
    };
    maker.steps = StepTimes::default();
    let (c0, t0) = (cpu_s(), Instant::now());
    let mut bytes = 0usize;
    for part in sample.chunks(CHUNK) {
        for r in maker.records(part, codebook.as_ref())? {
            bytes += 48 + 8 + r.global.len() * 4 + r.keypoints.len() * 24 + r.descriptors.len();
        }
    }
    let n = sample.len().max(1) as f64;
    let cpu_s_per_view = (cpu_s() - c0) / n;
    let wall_s_per_view = t0.elapsed().as_secs_f64() / n;
    let st = maker.steps;
    let steps_per_view = StepTimes {
        map: map_wall,
        render: st.render / n,
        features: st.features / n,
        points: st.points / n,
        global: st.global / n,
        io: st.io / n,
    };
    let bytes_per_view = bytes as f64 / n;
    let overhead = map_cpu_s + codebook_views as f64 * cpu_s_per_view + kmeans_cpu_s;
    let budget = opts.target_hours * 3600.0 * opts.cpus_per_task as f64;
    let work = poses as f64 * cpu_s_per_view;
    let max_shards = poses.div_ceil(CHUNK).max(1);
    let (shards, note) = match opts.shards {
        Some(s) => (s.min(poses.max(1)), None),
        None if budget > overhead => (((work / (budget - overhead)).ceil() as usize).clamp(1, max_shards), None),
        None => (
            max_shards,
            Some(format!(
                "the fixed cost of every shard ({:.2} h on {} CPUs: map and codebook) exceeds --target-hours {}",
                overhead / 3600.0 / opts.cpus_per_task as f64,
                opts.cpus_per_task,
                opts.target_hours
            )),
        ),
    };
    let per_shard = poses.div_ceil(shards.max(1));
    let peak = peak_rss_mb();
    Ok(Plan {
        poses,
        positions: grid.positions,
        spacing_m: grid.spacing_m,
        views_per_shard_max: per_shard,
        bytes_per_view,
        bytes_total: bytes_per_view * poses as f64,
        sample_views: sample.len(),
        cpu_s_per_view,
        wall_s_per_view,
        threads: rayon::current_num_threads(),
        steps_per_view,
        map_cpu_s,
        codebook_views,
        codebook_kmeans_cpu_s: kmeans_cpu_s,
        per_shard_overhead_cpu_s: overhead,
        cpu_hours_total: (work + shards as f64 * overhead) / 3600.0,
        shards,
        cpus_per_task: opts.cpus_per_task,
        wall_hours_per_shard: (overhead + per_shard as f64 * cpu_s_per_view)
            / opts.cpus_per_task as f64
            / 3600.0,
        target_hours: opts.target_hours,
        peak_rss_mb: peak,
        // Headroom for the chunk being assembled and the allocator: 1.5x the measured peak + 256 MB.
        mem_mb_per_task: (peak * 1.5 + 256.0).ceil() as u64,
        note,
    })
}
