//! Trusting the right poses: views that see no map never take a place in retrieval, off-nominal
//! flights at the published 10 m spacing give no false accepts, real photos (Caliterra) localize
//! against a satellite-grade ortho, and user input that real data has (negative longitudes, truth
//! rows without an extension) is understood.

use std::path::Path;

use geoloc_core::db::Database;
use geoloc_core::localize::retrieve;
use geoloc_tests::*;

/// A synthetic area whose search grid reaches past the map's edge: the outer views, tilted outwards,
/// see little or no map.
fn edge_config() -> String {
    synthetic_config("sift", (47.3769, 8.5417), 95.0, 200.0, "")
        .replace("spacing_m = 30.0", "spacing_m = 45.0")
}

/// Simulates a flight over an area config.
fn simulate(cfg: &Path, out: &Path, frames: usize, extra: &[&str]) {
    let frames = frames.to_string();
    let mut args = vec![
        "simulate-flight",
        "--config",
        s(cfg),
        "--out",
        s(out),
        "--frames",
        frames.as_str(),
    ];
    args.extend_from_slice(extra);
    run_ok(&args);
}

#[test]
fn views_that_see_no_map_are_left_out_of_retrieval() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg = write_config(tmp.path(), &edge_config());
    let db_dir = tmp.path().join("edge.db");
    let out = run_ok(&["build-db", "--config", s(&cfg), "--out", s(&db_dir)]);
    assert!(out.contains("views left out"), "build-db reports: {out}");
    let db = Database::open(&db_dir).expect("open");
    let rule = db.retrieval_rule();
    let g = db.manifest.features.global_dim;
    let excluded: Vec<usize> = (0..db.len()).filter(|&i| !db.is_retrievable(i)).collect();
    assert!(
        !excluded.is_empty() && excluded.len() < db.len() / 2,
        "the map edge leaves some views out, not most: {} of {}",
        excluded.len(),
        db.len()
    );
    assert_eq!(
        db.manifest.retrieval.as_ref().map(|r| r.excluded_views),
        Some(excluded.len()),
        "the manifest counts the same views"
    );
    for &i in &excluded {
        let norm2: f32 = db.global_matrix()[i * g..(i + 1) * g]
            .iter()
            .map(|x| x * x)
            .sum();
        assert!(
            f64::from(db.coverage(i)) < rule.min_valid_fraction
                || db.keypoints(i).len() < rule.min_keypoints
                || norm2 < 0.25,
            "view {i} was left out without a reason"
        );
    }
    // Every real view as a query: the whole ranked list never holds an excluded view, and the
    // view itself comes first.
    for q in (0..db.len()).filter(|&i| db.is_retrievable(i)).step_by(3) {
        let query = db.global_matrix()[q * g..(q + 1) * g].to_vec();
        let ranked = retrieve(&db, &query, db.len(), None);
        assert_eq!(ranked.len(), db.len() - excluded.len());
        assert_eq!(ranked[0].0, q, "a view retrieves itself first");
        assert!(
            ranked.windows(2).all(|w| w[0].1 >= w[1].1),
            "ranked by similarity"
        );
        assert!(ranked.iter().all(|(v, _)| db.is_retrievable(*v)));
    }
    let info = run_ok(&["db-info", s(&db_dir), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&info).expect("json");
    assert_eq!(v["excluded_views"].as_u64(), Some(excluded.len() as u64));
}

/// A synthetic area at the published 10 m spacing, flown off-nominal (altitude 0.7-1.5x the
/// database's, tilt +-20 deg about it): no fix more than 10 m off, and most frames within 5 m.
#[test]
fn off_nominal_flight_at_10m_spacing_has_no_false_accepts() {
    let tmp = tempfile::tempdir().expect("tmp");
    let text = small_synthetic_config("sift", "")
        .replace("spacing_m = 30.0", "spacing_m = 10.0")
        .replace("heading_step_deg = 90.0", "heading_step_deg = 45.0");
    let cfg = write_config(tmp.path(), &text);
    let db = tmp.path().join("db");
    run_ok(&["build-db", "--config", s(&cfg), "--out", s(&db)]);
    let q = tmp.path().join("flight");
    simulate(&cfg, &q, 16, &["--seed", "5", "--off-nominal"]);
    // The flight really is off-nominal: heights above the map's ground from 0.7x to 1.5x of 60 m.
    let truth = std::fs::read_to_string(q.join("truth.csv")).expect("truth");
    let tilts: Vec<f64> = truth
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(5)?.parse().ok())
        .collect();
    let (tmin, tmax) = tilts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &t| (a.min(t), b.max(t)));
    assert!(tmin < 40.0 && tmax > 60.0, "tilts {tmin}..{tmax}");
    let out = tmp.path().join("out");
    let v = localize_summary(&db, &q, &out, &["--top-n", "3"]);
    // Judged from poses.csv and truth.csv, not from the code's own summary.
    let j = judge_run(&db, &out, &q);
    assert_eq!(j.frames, 16, "{j:?}");
    assert_eq!(j.false_accepts, 0, "no fix > 10 m off: {j:?}");
    assert!(j.correct >= 14, "at least 14 of 16 within 5 m: {j:?}");
    assert_eq!(
        j.correct + j.marginal + j.rejected,
        16,
        "every frame is classified once"
    );
    assert_summary_agrees(&v, &j);
}

/// Real drone photos against a map made hard the way real maps are: the ortho averaged to 0.5 m,
/// the grid to the map's edge, the database at 70 m while the photos are 36-54 m above ground
/// (`perf/areas/caliterra-hard.toml`). Measured 15/15 within 5 m at top-3 with no false accept
/// (the published rule: 8/15); this fails below 14/15 or on any false accept.
#[test]
fn caliterra_real_photos_localize_against_a_coarse_map() {
    let shared = shared().expect("../shared (with data/caliterra) must lie beside the repository");
    let cal = shared.join("data/caliterra");
    assert!(cal.join("queries/truth.csv").is_file(), "{}", cal.display());
    let tmp = tempfile::tempdir().expect("tmp");
    // Built once and kept between runs under a key of its config, maps, models and the builder's
    // sources (the builder's own tests build theirs).
    let db = cached_db(&repo_root().join("perf/areas/caliterra-hard.toml"));
    let out = tmp.path().join("out");
    let v = localize_summary(
        &db,
        &cal.join("queries"),
        &out,
        &["--top-n", "3", "--models-dir", s(&shared.join("models"))],
    );
    // Judged from poses.csv and the photos' SfM truth, not from the code's own summary.
    let j = judge_run(&db, &out, &cal.join("queries"));
    assert_eq!(j.frames, 15, "{j:?}");
    assert_eq!(j.false_accepts, 0, "{j:?}");
    assert!(j.correct >= 14, "real photos within 5 m: {j:?}");
    let rmse = j.rmse_3d_m.expect("rmse");
    assert!(rmse <= 2.0, "3D RMSE {rmse} m");
    assert_summary_agrees(&v, &j);
    // Retrieval diagnostics exist and say where the truth's view ranked.
    let r = &v["retrieval"];
    assert_eq!(r["frames"].as_u64(), Some(15), "{r}");
    assert!(
        r["recall_at"]["50"].as_f64().expect("recall@50")
            >= r["recall_at"]["1"].as_f64().expect("recall@1")
    );
}

/// A copy of the Caliterra query set whose photos carry a DJI-style XMP packet (an APP1 segment
/// after the start of image, `drone-dji:GimbalPitchDegree` / `GimbalRollDegree` attributes as DJI
/// writes them) with the truth's tilt and roll, the pitch moved by `pitch_off_deg`.
fn caliterra_with_xmp(cal: &Path, dir: &Path, pitch_off_deg: f64) -> std::path::PathBuf {
    let q = dir.join("queries");
    std::fs::create_dir_all(q.join("images")).expect("dir");
    for f in ["camera.toml", "truth.csv"] {
        std::fs::copy(cal.join("queries").join(f), q.join(f)).expect("copy");
    }
    let truth = std::fs::read_to_string(cal.join("queries/truth.csv")).expect("truth");
    for l in truth.lines().skip(1) {
        let f: Vec<&str> = l.split(',').collect();
        let (tilt, roll): (f64, f64) = (f[5].parse().expect("tilt"), f[6].parse().expect("roll"));
        let xmp = format!(
            "http://ns.adobe.com/xap/1.0/\0<?xpacket begin=\"\u{feff}\" id=\"W5M0MpCehiHzreSzNTczkc9d\"?>\
             <x:xmpmeta xmlns:x=\"adobe:ns:meta/\"><rdf:RDF xmlns:rdf=\"http://www.w3.org/1999/02/22-rdf-syntax-ns#\">\
             <rdf:Description rdf:about=\"DJI Meta Data\" xmlns:drone-dji=\"http://www.dji.com/drone-dji/1.0/\" \
             drone-dji:AbsoluteAltitude=\"+377.53\" drone-dji:GimbalRollDegree=\"{roll:+.2}\" \
             drone-dji:GimbalYawDegree=\"+3.80\" drone-dji:GimbalPitchDegree=\"{:+.2}\" \
             drone-dji:FlightRollDegree=\"+1.10\" drone-dji:FlightPitchDegree=\"-2.30\"/>\
             </rdf:RDF></x:xmpmeta><?xpacket end=\"w\"?>",
            -(tilt + pitch_off_deg)
        );
        let jpeg = std::fs::read(cal.join("queries/images").join(f[0])).expect("photo");
        assert_eq!(jpeg[..2], [0xFF, 0xD8], "{} is a JPEG", f[0]);
        let mut out = jpeg[..2].to_vec();
        out.extend_from_slice(&[0xFF, 0xE1]);
        out.extend_from_slice(&((xmp.len() + 2) as u16).to_be_bytes());
        out.extend_from_slice(xmp.as_bytes());
        out.extend_from_slice(&jpeg[2..]);
        std::fs::write(q.join("images").join(f[0]), out).expect("write");
    }
    q
}

/// The camera's attitude from the photos' own metadata (`--attitude-from-photo`): read from a
/// DJI-style XMP packet, used as the prior (the real photos localize with it; a pitch 30 deg wrong
/// gets the fixes refused as disagreeing with it).
#[test]
fn the_attitude_a_photo_carries_in_its_xmp_is_the_prior() {
    let shared = shared().expect("../shared (with data/caliterra) must lie beside the repository");
    let cal = shared.join("data/caliterra");
    let tmp = tempfile::tempdir().expect("tmp");
    let db = cached_db(&repo_root().join("perf/areas/caliterra-hard.toml"));
    let models = shared.join("models");
    let run = |name: &str, pitch_off: f64| {
        let q = caliterra_with_xmp(&cal, &tmp.path().join(name), pitch_off);
        let out = tmp.path().join(name).join("out");
        let said = run_ok(&[
            "localize",
            "--db",
            s(&db),
            "--queries",
            s(&q),
            "--out",
            s(&out),
            "--top-n",
            "3",
            "--models-dir",
            s(&models),
            "--attitude-from-photo",
        ]);
        assert!(
            said.contains(
                "attitude from the photos' metadata: 15 of 15 photos carry one (sigma 3 deg)"
            ),
            "{said}"
        );
        (
            judge_run(&db, &out, &q),
            std::fs::read_to_string(out.join("poses.csv")).expect("poses"),
        )
    };
    let (right, _) = run("right", 0.0);
    assert_eq!(right.false_accepts, 0, "{right:?}");
    assert!(right.correct >= 14, "with their own attitude: {right:?}");
    let (wrong, poses) = run("wrong", 30.0);
    assert_eq!(wrong.false_accepts, 0, "{wrong:?}");
    let refused = poses
        .lines()
        .filter(|l| l.contains(",attitude_mismatch,"))
        .count();
    assert!(
        refused >= 12 && wrong.accepted <= 3,
        "a pitch 30 deg wrong must be refused: {refused} attitude mismatches, {wrong:?}"
    );
}

/// Negative coordinates are values, not flags, and a truth.csv naming images without their
/// extension still matches them (or says clearly that nothing matched).
#[test]
fn negative_longitudes_and_truth_rows_by_stem() {
    let tmp = tempfile::tempdir().expect("tmp");
    let text = synthetic_config("sift", (30.1711, -98.0896), 31.0, 400.0, "");
    let cfg = write_config(tmp.path(), &text);
    let prefix = tmp.path().join("view");
    run_ok(&[
        "render",
        "--config",
        s(&cfg),
        "--lat",
        "30.1711",
        "--lon",
        "-98.0896",
        "--heading",
        "-30",
        "--out",
        s(&prefix),
    ]);
    assert!(tmp.path().join("view.png").is_file());

    // Truth by stem: a flight whose truth.csv names `frame_0000` for `frame_0000.jpg`.
    let db = tmp.path().join("db");
    run_ok(&["build-db", "--config", s(&cfg), "--out", s(&db)]);
    let q = tmp.path().join("flight");
    simulate(&cfg, &q, 3, &[]);
    let t = std::fs::read_to_string(q.join("truth.csv")).expect("truth");
    std::fs::write(q.join("truth.csv"), t.replace(".jpg,", ",")).expect("write");
    let v = localize_summary(&db, &q, &tmp.path().join("out"), &[]);
    assert_eq!(v["with_truth"].as_u64(), Some(3), "{v}");
    // Rows that name no image at all are an error that says so.
    std::fs::write(
        q.join("truth.csv"),
        "image,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg\nIMG_9999,30.17,-98.08,400,0,90,0\n",
    )
    .expect("write");
    let o = geoloc(&[
        "localize",
        "--db",
        s(&db),
        "--queries",
        s(&q),
        "--out",
        s(&tmp.path().join("out2")),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("names an image"), "{err}");
}
