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

/// One configuration: every key of a pipeline's `[localize]` table is a flag of `geoloc localize`
/// with the same name (`--no-<key>` for a setting on by default), and every flag of the localizer's
/// settings is a key the pipeline config takes.
#[test]
fn localize_flags_and_the_pipeline_localize_table_are_one_list() {
    let o = geoloc(&["localize", "--help"]);
    assert!(o.status.success());
    let help = String::from_utf8_lossy(&o.stdout);
    let flags: Vec<String> = help
        .split_whitespace()
        .filter_map(|w| w.strip_prefix("--"))
        .map(|w| w.trim_end_matches([',', '.', ')']).to_string())
        .filter(|w| !w.is_empty() && w.chars().all(|c| c.is_ascii_lowercase() || c == '-'))
        .collect();
    // The TOML's keys, nested tables flattened, as the pipeline's config writes them.
    let cfg =
        serde_json::to_value(geoloc_core::localize::LocalizerConfig::default()).expect("json");
    let mut keys: Vec<(Option<String>, String, serde_json::Value)> = Vec::new();
    for (k, v) in cfg.as_object().expect("object") {
        match v.as_object() {
            Some(inner) => {
                for (ik, iv) in inner {
                    keys.push((Some(k.clone()), ik.clone(), iv.clone()));
                }
            }
            None => keys.push((None, k.clone(), v.clone())),
        }
    }
    assert!(keys.len() >= 25, "{} localizer settings", keys.len());
    let base = "[pipeline]\ndb = \"db\"\nsource = \"q\"\nout = \"o\"\n[stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n";
    for (table, key, default) in &keys {
        let flag = key.replace('_', "-");
        assert!(
            flags.contains(&flag) || flags.contains(&format!("no-{flag}")),
            "[localize] {key} is no flag of geoloc localize"
        );
        // The key is taken by the pipeline config (with a value of its type).
        let value = match default {
            serde_json::Value::Null if key == "models_dir" => "\"models\"".to_string(),
            serde_json::Value::Null if key.ends_with("_m") => "1.0".to_string(),
            serde_json::Value::Null => "64".to_string(),
            serde_json::Value::String(s) => format!("\"{s}\""),
            v => v.to_string(),
        };
        let section = match table {
            Some(t) => format!("[localize.{t}]"),
            None => "[localize]".to_string(),
        };
        let text = format!("{base}{section}\n{key} = {value}\n");
        if let Err(e) =
            geoloc_services::PipelineConfig::from_str(&text, std::path::Path::new("/tmp"))
        {
            panic!("{section} {key} = {value}: {e}");
        }
    }
    // And no flag of the localizer's settings is missing from the table: the flags after the
    // command's own (files, tracking, execution provider, attitude) are all keys.
    let own = [
        "db",
        "queries",
        "out",
        "top-n",
        "no-tracking",
        "execution-provider",
        "trt-cache",
        "trt-fp16",
        "gpu",
        "attitude",
        "no-attitude",
        "attitude-from-photo",
        "photo-attitude-sigma-deg",
        "help",
        "no-cascade",
        "no-resolution-match",
    ];
    for f in &flags {
        let k = f.replace('-', "_");
        assert!(
            own.contains(&f.as_str()) || keys.iter().any(|(_, key, _)| *key == k),
            "--{f} is no key of [localize]"
        );
    }
}
