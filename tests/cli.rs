//! The `geoloc` command: help, errors with meaningful exit codes, db-info JSON.

use geoloc_tests::*;

#[test]
fn help_lists_the_subcommands() {
    let o = geoloc(&["--help"]);
    assert!(o.status.success());
    let s = String::from_utf8_lossy(&o.stdout);
    for c in ["build-db", "db-info", "render", "demo", "merge-db"] {
        assert!(s.contains(c), "--help lacks {c}: {s}");
    }
    let o = geoloc(&["build-db", "--help"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("quarter of the shorter side"));
}

#[test]
fn bad_configs_are_clear_errors_not_panics() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cases: Vec<(String, &str)> = vec![
        (
            small_synthetic_config("orb", "colour = true"),
            "unknown field",
        ),
        (
            small_synthetic_config("orb", "")
                .replace("altitudes_agl_m = [60.0]", "altitudes_agl_m = []"),
            "altitudes_agl_m",
        ),
        (
            small_synthetic_config("orb", "").replace("hfov_deg = 80.0", ""),
            "hfov_deg",
        ),
        (
            small_synthetic_config("xfeat", "models_dir = \"/nonexistent\""),
            "does not exist",
        ),
        (
            small_synthetic_config("orb", "")
                .replace("spacing_m = 30.0", "spacing_m = 500.0")
                .replace("origin = [47.3769, 8.5417] }", "origin = [10.0, 10.0] }"),
            "outside the DEM",
        ),
    ];
    for (i, (text, want)) in cases.iter().enumerate() {
        let d = tmp.path().join(format!("c{i}"));
        std::fs::create_dir_all(&d).expect("dir");
        let cfg = write_config(&d, text);
        let out = d.join("db");
        let o = geoloc(&[
            "build-db",
            "--config",
            cfg.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "case {i}: {err}");
        assert!(err.contains(want), "case {i}: expected '{want}' in: {err}");
        assert!(!err.contains("panicked"), "case {i} panicked: {err}");
        assert!(!out.exists());
    }
    let o = geoloc(&["db-info", tmp.path().to_str().expect("utf8")]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("manifest"));
}

#[test]
fn build_then_db_info_json() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg = write_config(
        tmp.path(),
        &small_synthetic_config("sift", "global = \"vlad\"\nvlad_clusters = 8"),
    );
    let out = tmp.path().join("db");
    let o = geoloc(&[
        "build-db",
        "--config",
        cfg.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("36 poses") && err.contains("estimated database size"),
        "{err}"
    );
    let o = geoloc(&["db-info", out.to_str().expect("utf8"), "--json"]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(v["views"], 36);
    assert_eq!(v["global_dim"], 8 * 128);
    assert_eq!(v["local"], "sift");
    assert!(v["bytes_per_view"].as_f64().expect("number") > 1000.0);
    // A second build into the same folder is refused.
    let o = geoloc(&[
        "build-db",
        "--config",
        cfg.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("already exists"));
}
