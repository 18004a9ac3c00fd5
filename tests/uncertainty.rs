//! Honest uncertainty: a map whose ortho is moved against its surface model gives fixes whose
//! claimed sigma covers the error once the integrator declares it (and not before: the test can
//! fail), poses.csv carries the sigmas, and summary.json's calibration is what poses.csv and
//! truth.csv say (recomputed here).

use std::path::Path;

use geoloc_core::db::Database;
use geoloc_core::geodesy::EnuFrame;
use geoloc_tests::*;

/// Per accepted fix: (horizontal error, sigma_h, vertical error, sigma_v), from poses.csv and
/// truth.csv alone.
fn errors_and_sigmas(db: &Path, out: &Path, queries: &Path) -> Vec<(f64, f64, f64, f64)> {
    let frame = EnuFrame::new(Database::open(db).expect("db").manifest.origin);
    let fixes = read_positions(&out.join("poses.csv"), &frame, &["sigma_h_m", "sigma_v_m"]);
    let truth = read_positions(&queries.join("truth.csv"), &frame, &[]);
    fixes
        .iter()
        .map(|(name, (p, sig))| {
            let (t, _) = truth
                .get(name)
                .unwrap_or_else(|| panic!("no truth for {name}"));
            let eh = ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2)).sqrt();
            assert!(
                sig[0] > 0.0 && sig[1] > 0.0,
                "{name}: poses.csv carries positive sigmas: {sig:?}"
            );
            (eh, sig[0], (p[2] - t[2]).abs(), sig[1])
        })
        .collect()
}

/// `localize_summary` at top-3 with `extra`.
fn localize(db: &Path, queries: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["--top-n", "3"];
    args.extend_from_slice(extra);
    localize_summary(db, queries, out, &args)
}

/// The ortho moved 3 m east against its surface model (a co-registration error), declared by the
/// integrator in the area config: every accepted fix lies within 3 claimed sigma of the truth, or
/// the frame is rejected. The same database with the declaration overridden to 0 claims sigmas
/// that the 3 m error escapes (so this test fails if the declared term is dropped).
#[test]
fn a_declared_co_registration_error_is_covered_by_the_claimed_sigma() {
    let tmp = tempfile::tempdir().expect("tmp");
    let world = small_synthetic_config("sift", "")
        .replace("spacing_m = 30.0", "spacing_m = 20.0")
        .replace("heading_step_deg = 90.0", "heading_step_deg = 45.0");
    let world_dir = tmp.path().join("world");
    std::fs::create_dir_all(&world_dir).expect("mkdir");
    let world_cfg = write_config(&world_dir, &world);
    let shifted = world.replace(
        "[map]\n",
        "[map]\northo_shift_m = [3.0, 0.0]\ncoregistration_sigma_m = 3.0\n",
    );
    let cfg = write_config(tmp.path(), &shifted);
    let db = tmp.path().join("db");
    run_ok(&["build-db", "--config", s(&cfg), "--out", s(&db)]);
    let m = Database::open(&db).expect("db").manifest;
    let me = m.map_error.expect("the manifest holds the map error");
    assert_eq!(me.declared_coregistration_m, Some(3.0), "{me:?}");
    // The flight sees the world as it is: the ortho where the surface model says.
    let q = tmp.path().join("flight");
    run_ok(&[
        "simulate-flight",
        "--config",
        s(&world_cfg),
        "--out",
        s(&q),
        "--frames",
        "12",
        "--seed",
        "4",
    ]);

    let honest = tmp.path().join("declared");
    let v = localize(&db, &q, &honest, &[]);
    let e = errors_and_sigmas(&db, &honest, &q);
    assert!(
        e.len() >= 6,
        "most frames are still placed with the shifted ortho: {} of 12 ({v})",
        e.len()
    );
    let mean_err = e.iter().map(|x| x.0).sum::<f64>() / e.len() as f64;
    assert!(
        mean_err > 1.5,
        "the fixes carry the map's 3 m shift (mean horizontal error {mean_err:.2} m)"
    );
    for (k, x) in e.iter().enumerate() {
        assert!(
            x.0 <= 3.0 * x.1,
            "fix {k}: {:.2} m off claims sigma_h {:.2} m",
            x.0,
            x.1
        );
    }

    let blind = tmp.path().join("undeclared");
    localize(&db, &q, &blind, &["--coregistration-sigma-m", "0"]);
    let e0 = errors_and_sigmas(&db, &blind, &q);
    let escaped = e0.iter().filter(|x| x.0 > 3.0 * x.1).count();
    assert!(
        escaped * 2 >= e0.len(),
        "without the declared term the 3 m shift escapes most sigmas: {escaped} of {}",
        e0.len()
    );
}

/// summary.json's calibration (shares within 1, 2, 3 sigma, largest error / sigma) is what
/// poses.csv and truth.csv say, and the reliability diagram is written.
#[test]
fn calibration_in_the_summary_is_recomputed_from_poses_and_truth() {
    let tmp = tempfile::tempdir().expect("tmp");
    let text = small_synthetic_config("sift", "");
    let cfg = write_config(tmp.path(), &text);
    let db = tmp.path().join("db");
    run_ok(&["build-db", "--config", s(&cfg), "--out", s(&db)]);
    let q = tmp.path().join("flight");
    run_ok(&[
        "simulate-flight",
        "--config",
        s(&cfg),
        "--out",
        s(&q),
        "--frames",
        "10",
        "--seed",
        "9",
        "--off-nominal",
    ]);
    let out = tmp.path().join("out");
    let v = localize(&db, &q, &out, &[]);
    let e = errors_and_sigmas(&db, &out, &q);
    assert!(!e.is_empty(), "some fixes: {v}");
    let c = &v["calibration"];
    assert_eq!(c["fixes"].as_u64(), Some(e.len() as u64), "{c}");
    let n = e.len() as f64;
    for k in 0..3 {
        let kk = (k + 1) as f64;
        let h = e.iter().filter(|x| x.0 <= kk * x.1).count() as f64 / n;
        let vv = e.iter().filter(|x| x.2 <= kk * x.3).count() as f64 / n;
        let got_h = c["within_sigma_h"][k].as_f64().expect("within_sigma_h");
        let got_v = c["within_sigma_v"][k].as_f64().expect("within_sigma_v");
        // poses.csv rounds to the millimetre: a fix on the boundary may flip.
        assert!(
            (got_h - h).abs() <= 1.0 / n + 1e-9,
            "{kk} sigma_h: {got_h} vs {h}"
        );
        assert!(
            (got_v - vv).abs() <= 1.0 / n + 1e-9,
            "{kk} sigma_v: {got_v} vs {vv}"
        );
    }
    let max_h = e.iter().map(|x| x.0 / x.1).fold(0.0, f64::max);
    let got = c["max_ratio_h"].as_f64().expect("max_ratio_h");
    assert!(
        (got - max_h).abs() <= 0.02 * max_h.max(1.0),
        "max ratio {got} vs {max_h}"
    );
    assert!(out.join("reliability.png").is_file());
    assert_eq!(
        c["reliability"].as_array().map(|a| a.len()),
        Some(10),
        "{c}"
    );
}
