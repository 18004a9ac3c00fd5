//! geoloc build-db: what a build and a plan print.

pub(crate) fn print_build(r: &geoloc_db_builder::BuildReport) {
    let m = &r.manifest;
    let s = &r.steps;
    println!(
        "built {} views ({} new, {} resumed) of {} poses in {:.1} s (map {:.1} s, render {:.1} s, features {:.1} s, 3D points {:.1} s, global {:.1} s, I/O {:.1} s)",
        m.views, r.views_built, r.views_resumed, r.poses_total, r.seconds_total, s.map, s.render, s.features, s.points, s.global, s.io
    );
    let bytes: u64 = m.files.values().map(|e| e.bytes).sum();
    println!(
        "database: {} keypoints, {:.2} MB, {:.1} KB per view, id {}",
        m.keypoints,
        bytes as f64 / 1e6,
        bytes as f64 / m.views.max(1) as f64 / 1e3,
        m.db_id
    );
    if let Some(r) = &m.retrieval {
        println!(
            "retrieval: {} of {} views left out (less than {:.0} % of the view on the map or fewer than {} keypoints)",
            r.excluded_views,
            m.views,
            r.min_valid_fraction * 100.0,
            r.min_keypoints
        );
    }
}

pub(crate) fn print_plan(p: &geoloc_db_builder::Plan) {
    let s = &p.steps_per_view;
    println!(
        "poses: {} ({} positions at {:.1} m spacing)",
        p.poses, p.positions, p.spacing_m
    );
    println!(
        "database: {:.1} KB per view, {:.2} GB in all",
        p.bytes_per_view / 1e3,
        p.bytes_total / 1e9
    );
    println!(
        "measured on {} views here ({} threads): {:.3} CPU-s per view, {:.3} s wall (render {:.1} ms, features {:.1} ms, 3D points {:.1} ms, global {:.1} ms per view); map load {:.1} s",
        p.sample_views, p.threads, p.cpu_s_per_view, p.wall_s_per_view,
        s.render * 1e3, s.features * 1e3, s.points * 1e3, s.global * 1e3, s.map
    );
    println!(
        "every shard job: map load + {} codebook views + k-means = {:.0} CPU-s",
        p.codebook_views, p.per_shard_overhead_cpu_s
    );
    println!(
        "total: {:.2} CPU-hours; {} shards of at most {} views, {:.2} h each on {} CPUs (target {} h), memory {} MB per job (peak here {:.0} MB)",
        p.cpu_hours_total, p.shards, p.views_per_shard_max, p.wall_hours_per_shard, p.cpus_per_task,
        p.target_hours, p.mem_mb_per_task, p.peak_rss_mb
    );
    if let Some(n) = &p.note {
        println!("note: {n}");
    }
    println!(
        "slurm: deploy/slurm/submit.sh --config CONFIG --out OUT --shards {} --cpus-per-task {} --mem {}",
        p.shards, p.cpus_per_task, p.mem_mb_per_task
    );
}
