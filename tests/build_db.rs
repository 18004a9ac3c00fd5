//! Database builds: contents, 3D points, corruption detection, shards and resume.

use geoloc_core::camera::Pose;
use geoloc_core::db::Database;
use geoloc_db_builder::{build, AreaConfig, BuildOptions};
use geoloc_tests::*;

fn build_small(
    dir: &std::path::Path,
    local: &str,
    shard: Option<(usize, usize)>,
    name: &str,
) -> std::path::PathBuf {
    let cfg = AreaConfig::from_str(&small_synthetic_config(local, ""), dir).expect("config");
    let out = dir.join(name);
    build(
        &cfg,
        &BuildOptions {
            out: out.clone(),
            resume: false,
            shard,
            progress: false,
            stop: None,
            codebook: None,
        },
    )
    .expect("build");
    out
}

#[test]
fn database_holds_every_pose_and_true_3d_points() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = build_small(tmp.path(), "orb", None, "db");
    let db = Database::open(&out).expect("open");
    db.verify().expect("checksums");
    assert_eq!(db.len(), 9 * 4, "3 x 3 positions x 4 headings");
    let m = &db.manifest;
    assert_eq!(m.features.global_dim, db.global_matrix().len() / db.len());
    let cam = m.camera;
    // The surface the views were rendered from: a stored point lies on it, not only on its ray.
    let cfg = AreaConfig::from_str(&small_synthetic_config("orb", ""), tmp.path()).expect("config");
    let map = geoloc_db_builder::load_map(&cfg, &cam).expect("map");
    let mut dz: Vec<f64> = Vec::new();
    let mut total = 0;
    for i in 0..db.len() {
        let pose: Pose = db.pose(i);
        let kps = db.keypoints(i);
        assert!(kps.len() > 100, "view {i} has only {} keypoints", kps.len());
        assert_eq!(db.descriptors(i).len(), kps.len());
        // Each stored 3D point projects back onto its keypoint.
        for k in kps {
            let pc = pose.world_to_cam(&nalgebra::Vector3::new(k.x as f64, k.y as f64, k.z as f64));
            let (u, v) = cam.project(&pc).expect("in front");
            assert!(
                (u - k.u as f64).abs() < 0.05 && (v - k.v as f64).abs() < 0.05,
                "view {i}: ({u},{v}) vs ({},{})",
                k.u,
                k.v
            );
            // Its height is the surface model's there (bilinear between cell centres; the renderer's
            // mesh runs through the same centres).
            if let Some(z) = map.terrain.sample(k.x as f64, k.y as f64) {
                dz.push((k.z as f64 - z).abs());
            }
        }
        let g = &db.global_matrix()[i * m.features.global_dim..(i + 1) * m.features.global_dim];
        let n: f32 = g.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-3, "global descriptor norm {n}");
        total += kps.len();
    }
    // Most points lie on the surface to a fraction of a centimetre; those on walls and roof edges (a
    // vertical mesh face: a hair sideways is metres of height) are the tail. A depth wrong along the
    // ray moves them all.
    dz.sort_by(f64::total_cmp);
    let q = |p: f64| dz[((dz.len() - 1) as f64 * p) as usize];
    let res = map.terrain.res;
    assert!(dz.len() > 1000, "{} points on the surface model", dz.len());
    assert!(
        q(0.5) < 0.01 * res && q(0.9) < 0.5 * res,
        "stored 3D points off the surface model: median {:.3} m, 90th percentile {:.3} m (cell {res} m)",
        q(0.5),
        q(0.9)
    );
    assert_eq!(total, m.keypoints);
    assert!(
        db.total_bytes() as f64 / (db.len() as f64) < 100e3,
        "bytes per view"
    );
}

#[test]
fn corrupt_truncated_and_foreign_databases_are_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = build_small(tmp.path(), "orb", None, "db");
    // Flip one byte of the descriptors: open works (sizes fine), verify fails.
    let dp = out.join("descriptors.bin");
    let mut b = std::fs::read(&dp).expect("read");
    b[100] ^= 0xFF;
    std::fs::write(&dp, &b).expect("write");
    let db = Database::open(&out).expect("structure is intact");
    let e = db.verify().expect_err("checksum must fail");
    assert!(e.to_string().contains("checksum"), "{e}");
    drop(db);
    // Truncate the keypoints.
    let kp = out.join("keypoints.bin");
    let b = std::fs::read(&kp).expect("read");
    std::fs::write(&kp, &b[..b.len() - 7]).expect("write");
    let e = Database::open(&out).err().expect("truncated must fail");
    assert!(e.to_string().contains("truncated"), "{e}");
    // Another version.
    let out2 = build_small(tmp.path(), "orb", None, "db2");
    let mp = out2.join("manifest.json");
    let text = std::fs::read_to_string(&mp).expect("manifest");
    std::fs::write(&mp, text.replace("\"version\": 1", "\"version\": 99")).expect("write");
    let e = Database::open(&out2).err().expect("version must fail");
    assert!(e.to_string().contains("version 99"), "{e}");
    // An edited manifest.
    std::fs::write(
        &mp,
        text.replace("\"spacing_m\": 30.0", "\"spacing_m\": 31.0"),
    )
    .expect("write");
    let e = Database::open(&out2)
        .err()
        .expect("edited manifest must fail");
    assert!(e.to_string().contains("manifest checksum"), "{e}");
}

#[test]
fn shards_merge_into_the_same_database_as_one_build() {
    let tmp = tempfile::tempdir().expect("tmp");
    let whole = build_small(tmp.path(), "sift", None, "whole");
    let s0 = build_small(tmp.path(), "sift", Some((0, 2)), "s0");
    let s1 = build_small(tmp.path(), "sift", Some((1, 2)), "s1");
    let a = Database::open(&s0).expect("s0");
    let b = Database::open(&s1).expect("s1");
    assert_eq!(a.len() + b.len(), 36);
    drop((a, b));
    let merged = tmp.path().join("merged");
    let e = geoloc_db_builder::merge::merge(std::slice::from_ref(&s1), &merged)
        .err()
        .expect("one shard is not enough");
    assert!(e.to_string().contains("2 shards"), "{e}");
    geoloc_db_builder::merge::merge(&[s1, s0], &merged).expect("merge");
    let w = Database::open(&whole).expect("whole");
    let m = Database::open(&merged).expect("merged");
    assert_eq!(
        w.manifest.files, m.manifest.files,
        "merged files must equal the single build's"
    );
    assert_eq!(w.manifest.db_id, m.manifest.db_id);
}

#[test]
fn shards_reading_one_shared_codebook_merge_into_the_same_database_and_a_foreign_one_is_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    let whole = build_small(tmp.path(), "sift", None, "whole");
    let cfg =
        AreaConfig::from_str(&small_synthetic_config("sift", ""), tmp.path()).expect("config");
    let cb = tmp.path().join("codebook.bin");
    assert!(geoloc_db_builder::train_shared_codebook(&cfg, &cb, false).expect("codebook"));
    let shard = |i: usize, codebook: &std::path::Path| {
        let stem = codebook
            .file_stem()
            .map(|s| s.to_string_lossy().to_string());
        let out = tmp
            .path()
            .join(format!("part-{i}-{}", stem.unwrap_or_default()));
        build(
            &cfg,
            &BuildOptions {
                out: out.clone(),
                shard: Some((i, 2)),
                codebook: Some(codebook.to_path_buf()),
                ..Default::default()
            },
        )
        .map(|_| out)
    };
    let parts: Vec<_> = (0..2).map(|i| shard(i, &cb).expect("shard")).collect();
    let merged = tmp.path().join("merged");
    geoloc_db_builder::merge::merge(&parts, &merged).expect("merge");
    let (w, m) = (
        Database::open(&whole).expect("whole"),
        Database::open(&merged).expect("merged"),
    );
    assert_eq!(
        w.manifest.files, m.manifest.files,
        "a shared codebook must give the single build's files"
    );
    assert_eq!(w.manifest.db_id, m.manifest.db_id);
    // The codebook of another config (ORB features) is refused, and so is a cut one.
    let orb = AreaConfig::from_str(&small_synthetic_config("orb", ""), tmp.path()).expect("config");
    let foreign = tmp.path().join("orb-codebook.bin");
    assert!(geoloc_db_builder::train_shared_codebook(&orb, &foreign, false).expect("codebook"));
    let e = shard(0, &foreign)
        .err()
        .expect("foreign codebook")
        .to_string();
    assert!(e.contains("another config"), "{e}");
    let cut = tmp.path().join("cut.bin");
    let bytes = std::fs::read(&cb).expect("read");
    std::fs::write(&cut, &bytes[..bytes.len() - 8]).expect("write");
    let e = shard(1, &cut).err().expect("cut codebook").to_string();
    assert!(e.contains("damaged"), "{e}");
}

#[test]
fn an_interrupted_build_resumes_to_the_same_database() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg_path = write_config(tmp.path(), &small_synthetic_config("orb", ""));
    let reference = build_small(tmp.path(), "orb", None, "reference");
    // Start a real build process and kill it once its first checkpoint exists.
    let out = tmp.path().join("db");
    let mut child = std::process::Command::new(geoloc_bin())
        .args([
            "build-db",
            "--config",
            cfg_path.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
        ])
        .stderr(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("spawn geoloc");
    let partial = tmp.path().join("db.partial");
    let first = partial.join("chunk-000000.bin");
    let t0 = std::time::Instant::now();
    while !first.exists() && t0.elapsed().as_secs() < 120 {
        if child.try_wait().expect("wait").is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    // The area needs more than one chunk of 32 views: after the first checkpoint the build still
    // renders the next, far longer than the 20 ms poll, so a finished build here is a failure (it
    // used to return early and count as a pass without exercising the resume path).
    let views = Database::open(&reference)
        .expect("reference")
        .manifest
        .views;
    assert!(views > 32, "{views} views: one chunk, nothing to resume");
    assert!(
        !out.exists(),
        "the build finished before it could be interrupted: the resume path was not exercised"
    );
    assert!(first.exists(), "no checkpoint appeared");
    assert!(
        Database::open(&out).is_err(),
        "an interrupted build must not look like a database"
    );
    // Without --resume the leftover is reported.
    let o = geoloc(&[
        "build-db",
        "--config",
        cfg_path.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    let o = geoloc(&[
        "build-db",
        "--config",
        cfg_path.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--resume",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        !stdout.contains(" 0 resumed"),
        "nothing was resumed: {stdout}"
    );
    let a = Database::open(&reference).expect("reference");
    let b = Database::open(&out).expect("resumed");
    assert_eq!(a.manifest.files, b.manifest.files);
    assert!(!partial.exists(), "checkpoints are removed after success");
}

#[test]
fn the_plan_measures_a_sample_and_predicts_the_build() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg_path = write_config(tmp.path(), &small_synthetic_config("orb", ""));
    let c = cfg_path.to_str().expect("utf8");
    let o = geoloc(&[
        "build-db",
        "--config",
        c,
        "--plan",
        "--json",
        "--target-hours",
        "0.5",
        "--cpus-per-task",
        "2",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p: serde_json::Value = serde_json::from_slice(&o.stdout).expect("plan json");
    assert_eq!(p["poses"], 36, "{p}");
    assert!(p["cpu_s_per_view"].as_f64() > Some(0.0), "{p}");
    assert_eq!(p["shards"], 1, "a 36-view build fits one shard: {p}");
    assert!(p["mem_mb_per_task"].as_u64() > Some(100), "{p}");
    let out = tmp.path().join("db");
    let o = geoloc(&[
        "build-db",
        "--config",
        c,
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let db = Database::open(&out).expect("db");
    let per_view = db.total_bytes() as f64 / db.len() as f64;
    let planned = p["bytes_per_view"].as_f64().expect("bytes");
    assert!(
        (planned / per_view - 1.0).abs() < 0.25,
        "planned {planned:.0} B per view, built {per_view:.0}"
    );
    // Forced to more shards than one: the plan says what each costs.
    let o = geoloc(&[
        "build-db", "--config", c, "--plan", "--json", "--shards", "4",
    ]);
    let p: serde_json::Value = serde_json::from_slice(&o.stdout).expect("plan json");
    assert_eq!(p["shards"], 4);
    assert_eq!(p["views_per_shard_max"], 9);
}

#[test]
fn batch_jobs_get_their_shard_from_the_engine_and_exit_codes_that_say_whether_to_retry() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg_path = write_config(tmp.path(), &small_synthetic_config("orb", ""));
    let c = cfg_path.to_str().expect("utf8");
    let run = |env: &[(&str, &str)], out: &str| {
        let mut cmd = std::process::Command::new(geoloc_bin());
        cmd.args(["build-db", "--config", c, "--out", out, "--shard", "auto"]);
        for k in [
            "SLURM_ARRAY_TASK_ID",
            "SLURM_ARRAY_TASK_COUNT",
            "JOB_COMPLETION_INDEX",
            "GEOLOC_SHARD_COUNT",
        ] {
            cmd.env_remove(k);
        }
        cmd.envs(env.iter().copied());
        cmd.output().expect("run geoloc")
    };
    let parts = tmp.path().join("part-{index}.db");
    let parts = parts.to_str().expect("utf8");
    // Not in a batch job: a clear error, exit 2 (do not retry).
    let o = run(&[], parts);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("SLURM_ARRAY_TASK_ID"));
    // One path for every task of the array: refused.
    let o = run(
        &[("JOB_COMPLETION_INDEX", "1"), ("GEOLOC_SHARD_COUNT", "2")],
        tmp.path().join("one.db").to_str().expect("utf8"),
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("{index}"));
    // Kubernetes index 1 of 2 and Slurm task 0 of 2 build the two halves, each in its own path.
    let o = run(
        &[("JOB_COMPLETION_INDEX", "1"), ("GEOLOC_SHARD_COUNT", "2")],
        parts,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(
        &[
            ("SLURM_ARRAY_TASK_ID", "0"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ],
        parts,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a = Database::open(&tmp.path().join("part-0.db")).expect("shard 0");
    let b = Database::open(&tmp.path().join("part-1.db")).expect("shard 1");
    assert_eq!((a.manifest.shard.index, b.manifest.shard.index), (0, 1));
    assert_eq!(a.len() + b.len(), 36);
    // A missing config is bad input (2), not a transient error.
    let o = geoloc(&[
        "build-db",
        "--config",
        "/nonexistent/area.toml",
        "--out",
        "/tmp/x.db",
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn sigterm_stops_a_build_at_a_checkpoint_and_a_second_build_of_the_same_path_is_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    // 7 x 7 positions x 4 headings: 196 views, 7 checkpoints.
    let text = synthetic_config("orb", (47.3769, 8.5417), 91.0, 600.0, "");
    let cfg_path = write_config(tmp.path(), &text);
    let out = tmp.path().join("db");
    let args = [
        "build-db",
        "--config",
        cfg_path.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
    ];
    let mut child = std::process::Command::new(geoloc_bin())
        .args(args)
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("spawn geoloc");
    let partial = tmp.path().join("db.partial");
    let t0 = std::time::Instant::now();
    while !partial.join("chunk-000000.bin").exists() {
        assert!(t0.elapsed().as_secs() < 120, "no checkpoint appeared");
        assert!(
            child.try_wait().expect("wait").is_none(),
            "build ended early"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    // Stopped (SIGSTOP) so that it cannot finish meanwhile on a fast machine, it still holds its
    // lock: a second build of the same path is refused, exit 2.
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGSTOP).expect("SIGSTOP");
    let mut again = args.to_vec();
    again.push("--resume");
    let o = geoloc(&again);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("another build"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // SIGTERM while stopped, delivered when it continues: it stops at its next checkpoint.
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("SIGTERM");
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGCONT).expect("SIGCONT");
    let o = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(143), "{err}");
    assert!(err.contains("--resume"), "{err}");
    assert!(!out.exists() && partial.join("chunk-000000.bin").exists());
    let o = geoloc(&again);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!String::from_utf8_lossy(&o.stdout).contains(" 0 resumed"));
    Database::open(&out)
        .expect("resumed database")
        .verify()
        .expect("checksums");
}

#[test]
fn a_gpu_execution_provider_that_does_not_load_is_an_error_not_a_cpu_build() {
    let Some(shared) = require_shared() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let models = shared.join("models");
    let extra = format!("models_dir = {:?}", models.to_str().expect("utf8"));
    let cfg_path = write_config(tmp.path(), &small_synthetic_config("xfeat", &extra));
    let out = tmp.path().join("db");
    let o = geoloc(&[
        "build-db",
        "--config",
        cfg_path.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--execution-provider",
        "cuda",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    // CUDA can run only where ONNX Runtime ships its CUDA provider beside the runtime library and
    // the machine has an NVIDIA device; anywhere else a build that succeeds ran on the CPU.
    let runtime = glob_one(&repo_root().join(".venv/lib"), "libonnxruntime.so");
    let cuda = runtime.is_some_and(|r| {
        r.with_file_name("libonnxruntime_providers_cuda.so")
            .exists()
    }) && std::path::Path::new("/dev/nvidiactl").exists();
    if cuda {
        assert!(
            o.status.success(),
            "CUDA is here, the build must use it: {err}"
        );
        Database::open(&out).expect("the CUDA build's database");
    } else {
        assert_eq!(
            o.status.code(),
            Some(2),
            "no CUDA here: the build must refuse, not build on the CPU: {err}"
        );
        assert!(err.contains("no fallback to CPU"), "{err}");
        assert!(!out.exists());
    }
}

/// The first file under `dir` (any depth) whose name starts with `prefix`.
fn glob_one(dir: &std::path::Path, prefix: &str) -> Option<std::path::PathBuf> {
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if e.file_name().to_string_lossy().starts_with(prefix) {
                return Some(p);
            }
        }
    }
    None
}
