//! Onboard localization end to end: exact self-localization, off-grid views within a stated bound,
//! refusal of places outside the map, per-image statuses for bad images, and the query-set command.

use std::path::Path;

use geoloc_core::camera::Pose;
use geoloc_core::image::RgbImage;
use geoloc_core::localize::{Localizer, LocalizerConfig, QueryCamera, QueryPreparer, Status};
use geoloc_core::render::{render, RenderOptions};
use geoloc_core::synth::{generate, SynthParams};
use geoloc_db_builder::{build, load_map, AreaConfig, BuildOptions};
use geoloc_tests::*;

fn small_db(dir: &Path) -> (AreaConfig, std::path::PathBuf) {
    let cfg = AreaConfig::from_str(&small_synthetic_config("sift", ""), dir).expect("config");
    let out = dir.join("db");
    build(
        &cfg,
        &BuildOptions {
            out: out.clone(),
            ..Default::default()
        },
    )
    .expect("build");
    (cfg, out)
}

fn angle_diff(a: f64, b: f64) -> f64 {
    ((a - b + 540.0) % 360.0 - 180.0).abs()
}

#[test]
fn rendered_views_localize_back_exactly_and_off_grid_within_bounds() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (cfg, db) = small_db(tmp.path());
    let cam = cfg.camera().expect("camera");
    let map = load_map(&cfg, &cam).expect("map");
    let mut loc = Localizer::open(&db, LocalizerConfig::default()).expect("localizer");
    let ropts = RenderOptions {
        max_range_m: cfg.render.max_range_m,
        ..RenderOptions::default()
    };
    // A database view, rendered again, localizes back to its own pose.
    for view in [0usize, 17, 35] {
        let p = loc.db.pose(view);
        let r = render(&map, &cam, &p, &ropts);
        let img = RgbImage::new(r.width, r.height, r.rgb).expect("img");
        let fix = loc.localize(&img, None, None, None).expect("localize");
        assert_eq!(fix.status, Status::Ok, "view {view}: {fix:?}");
        let e = fix.pose.expect("pose");
        let d = (0..3)
            .map(|k| (e.position[k] - p.position[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(d < 0.05, "view {view}: {d} m from its own pose");
        assert!(
            angle_diff(e.heading_deg, p.heading_deg) < 0.1
                && (e.tilt_deg - p.tilt_deg).abs() < 0.1
                && e.roll_deg.abs() < 0.1,
            "{e:?}"
        );
        assert_eq!(
            fix.candidate,
            Some(view),
            "its own view is the best candidate"
        );
        let g = fix.geodetic.expect("wgs84");
        let back = loc.frame().to_enu(g);
        assert!(
            (back[0] - e.position[0]).abs() < 1e-6,
            "WGS84 output is the local pose"
        );
    }
    // Off the grid: 9 m away from the nearest position, 12 m higher, 15 deg heading and 6 deg tilt
    // off, 2 deg roll. Bound: 1.5 m in 3D and 1 deg in heading.
    let base = loc.db.pose(16);
    let p = Pose {
        position: [
            base.position[0] + 6.0,
            base.position[1] - 7.0,
            base.position[2] + 12.0,
        ],
        heading_deg: base.heading_deg + 15.0,
        tilt_deg: base.tilt_deg + 6.0,
        roll_deg: 2.0,
    };
    let r = render(&map, &cam, &p, &ropts);
    let img = RgbImage::new(r.width, r.height, r.rgb).expect("img");
    let fix = loc.localize(&img, None, None, None).expect("localize");
    assert_eq!(fix.status, Status::Ok, "{fix:?}");
    let e = fix.pose.expect("pose");
    let d = (0..3)
        .map(|k| (e.position[k] - p.position[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(d < 1.5, "off-grid error {d} m");
    assert!(
        angle_diff(e.heading_deg, p.heading_deg) < 1.0,
        "heading {} vs {}",
        e.heading_deg,
        p.heading_deg
    );
    assert!(fix.sigma_h_m.expect("sigma") > 0.0);
}

#[test]
fn places_outside_the_map_are_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (cfg, db) = small_db(tmp.path());
    let cam = cfg.camera().expect("camera");
    let mut loc = Localizer::open(&db, LocalizerConfig::default()).expect("localizer");
    // Another synthetic world (other seed): real texture, wrong place.
    let other = generate(&SynthParams {
        seed: 77,
        size_m: 400.0,
        ..SynthParams::default()
    });
    for (k, pose) in [
        Pose {
            position: [10.0, -20.0, 80.0],
            heading_deg: 30.0,
            tilt_deg: 50.0,
            roll_deg: 0.0,
        },
        Pose {
            position: [-40.0, 30.0, 90.0],
            heading_deg: 250.0,
            tilt_deg: 60.0,
            roll_deg: 0.0,
        },
    ]
    .iter()
    .enumerate()
    {
        let r = render(&other, &cam, pose, &RenderOptions::default());
        let img = RgbImage::new(r.width, r.height, r.rgb).expect("img");
        let fix = loc.localize(&img, None, None, None).expect("localize");
        assert_ne!(
            fix.status,
            Status::Ok,
            "case {k}: a place outside the map got a fix: {fix:?}"
        );
        assert!(fix.pose.is_none());
    }
    // A black frame (nothing seen).
    let black = RgbImage::new(
        cam.width as usize,
        cam.height as usize,
        vec![0; (cam.width * cam.height * 3) as usize],
    )
    .expect("img");
    let fix = loc.localize(&black, None, None, None).expect("localize");
    assert_ne!(fix.status, Status::Ok);
    // A query camera far narrower than the database camera cannot be mapped onto it.
    let mut narrow = cam;
    narrow.fx *= 2.0;
    narrow.fy *= 2.0;
    let e = QueryPreparer::new(
        QueryCamera {
            camera: narrow,
            dist: [0.0; 5],
        },
        cam,
    )
    .err()
    .expect("refused");
    assert!(e.to_string().contains("cannot be mapped"), "{e}");
}

#[test]
fn query_set_with_bad_images_gets_per_image_statuses() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (cfg, db) = small_db(tmp.path());
    let qdir = tmp.path().join("q");
    let r = geoloc_db_builder::simulate::simulate_flight(
        &cfg,
        &qdir,
        &geoloc_db_builder::simulate::FlightOptions {
            frames: 4,
            ..Default::default()
        },
    )
    .expect("simulate");
    assert_eq!(r.frames, 4);
    let images = qdir.join("images");
    std::fs::write(
        images.join("a_corrupt.jpg"),
        b"\xff\xd8\xff\xe0 definitely not a jpeg",
    )
    .expect("write");
    std::fs::write(images.join("b_empty.png"), b"").expect("write");
    RgbImage::new(100, 80, vec![128; 100 * 80 * 3])
        .expect("img")
        .write(&images.join("c_small.png"))
        .expect("write");
    std::os::unix::fs::symlink(
        tmp.path().join("nowhere.png"),
        images.join("d_dangling.png"),
    )
    .expect("symlink");
    let out = tmp.path().join("out");
    let o = geoloc(&[
        "localize",
        "--db",
        db.to_str().expect("utf8"),
        "--queries",
        qdir.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--top-n",
        "1,3",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(out.join("poses.csv")).expect("poses.csv");
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some(
            "image,status,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg,inliers,candidate,latency_ms,sigma_h_m,sigma_v_m"
        )
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 8);
    let status = |name: &str| {
        rows.iter()
            .find(|r| r[0] == name)
            .map(|r| r[1].to_string())
            .unwrap_or_default()
    };
    assert!(
        status("a_corrupt.jpg").starts_with("unreadable"),
        "{}",
        status("a_corrupt.jpg")
    );
    assert!(
        status("b_empty.png").starts_with("unreadable"),
        "{}",
        status("b_empty.png")
    );
    assert!(
        status("c_small.png").starts_with("wrong size"),
        "{}",
        status("c_small.png")
    );
    assert!(
        status("d_dangling.png").starts_with("unreadable"),
        "{}",
        status("d_dangling.png")
    );
    for r in &rows {
        assert_eq!(r.len(), 13, "{r:?}");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).expect("summary"))
            .expect("json");
    assert_eq!(v["queries"], 8);
    for k in [
        "accepted",
        "recall_5m",
        "rmse_3d_m",
        "rmse_2d_m",
        "median_err_3d_m",
        "p90_err_3d_m",
        "mean_latency_ms",
    ] {
        assert!(v.get(k).is_some(), "summary lacks {k}");
    }
    assert_eq!(v["per_top_n"].as_array().expect("list").len(), 2);
    // Judged from poses.csv against truth.csv, not from the program's own count.
    let j = judge_run(&db, &out, &qdir);
    assert!(
        j.correct >= 3 && j.false_accepts == 0 && j.marginal == 0,
        "the 4 simulated frames mostly localize, within 5 m: {j:?}"
    );
    assert_summary_agrees(&v, &j);
    assert!(out.join("trajectory.png").exists() && out.join("altitude.png").exists());
}

/// `simulate-flight --camera`: a flight flown with its own camera (larger, wider, more distorted
/// than the database's) is rendered by that camera, carries it in its camera.toml, and localizes;
/// a camera that cannot cover the database camera's view is refused before anything is rendered.
#[test]
fn a_flight_with_its_own_camera_is_rendered_by_it_and_localizes() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (_, db) = small_db(tmp.path());
    let cfg = write_config(tmp.path(), &small_synthetic_config("sift", ""));
    // The database camera is 320 x 240 at 80 deg; this one 400 x 300 at 92 deg with barrel distortion.
    let f = 200.0 / (46.0f64).to_radians().tan();
    let cam = |name: &str, f: f64, k1: f64| {
        let p = tmp.path().join(name);
        std::fs::write(
            &p,
            format!("width = 400\nheight = 300\nfx = {f}\nfy = {f}\ncx = 201.5\ncy = 148.5\nk1 = {k1}\nk2 = 0.01\n"),
        )
        .expect("write camera");
        p
    };
    let wide = cam("wide.toml", f, -0.11);
    let q = tmp.path().join("q");
    run_ok(&[
        "simulate-flight",
        "--config",
        s(&cfg),
        "--out",
        s(&q),
        "--frames",
        "6",
        "--seed",
        "3",
        "--camera",
        s(&wide),
    ]);
    let written = std::fs::read_to_string(q.join("camera.toml")).expect("camera.toml");
    assert!(
        written.contains("width = 400") && written.contains("k1 = -0.11"),
        "{written}"
    );
    let img = std::fs::read_dir(q.join("images"))
        .expect("images")
        .flatten()
        .next()
        .expect("an image")
        .path();
    let m = RgbImage::read(&img).expect("image");
    assert_eq!((m.width, m.height), (400, 300));
    let out = tmp.path().join("out");
    run_ok(&[
        "localize",
        "--db",
        s(&db),
        "--queries",
        s(&q),
        "--out",
        s(&out),
        "--top-n",
        "3",
    ]);
    let j = judge_run(&db, &out, &q);
    assert!(
        j.correct >= 4 && j.false_accepts == 0 && j.marginal == 0,
        "the wide, distorted camera's frames localize: {j:?}"
    );
    // A 40 deg camera covers far less than the database camera's 80 deg: refused, exit 2.
    let narrow = cam("narrow.toml", 200.0 / (20.0f64).to_radians().tan(), 0.0);
    let o = geoloc(&[
        "simulate-flight",
        "--config",
        s(&cfg),
        "--out",
        s(&tmp.path().join("n")),
        "--frames",
        "2",
        "--camera",
        s(&narrow),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("flight's camera") && err.contains("covers only"),
        "{err}"
    );
    assert!(!tmp.path().join("n/images").exists(), "nothing rendered");
}
