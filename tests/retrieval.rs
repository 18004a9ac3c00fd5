//! The compact retrieval index (PCA-whitened int8 codes in an IVF, `index.bin`): built by
//! `build-db` when asked, added to an existing database by `index-db` (the same bytes), used by
//! `localize --retrieval index` with the accuracy of the exact scan on a simulated flight, refused
//! when missing or altered.

use geoloc_core::db::Database;
use geoloc_tests::*;

/// A synthetic area of 6 x 6 positions x 4 headings (144 views) with `index` lines in `[index]`.
fn config(index: &str) -> String {
    synthetic_config(
        "sift",
        (47.3769, 8.5417),
        75.0,
        400.0,
        &format!("\n[index]\n{index}\n"),
    )
}

fn summary(dir: &std::path::Path) -> serde_json::Value {
    let p = dir.join("summary.json");
    serde_json::from_str(&std::fs::read_to_string(&p).expect("summary.json")).expect("json")
}

#[test]
fn compact_index_is_built_added_used_and_checked() {
    let tmp = tempfile::tempdir().expect("tmp");
    let d = tmp.path();
    std::fs::create_dir_all(d.join("a")).expect("mkdir");
    std::fs::create_dir_all(d.join("b")).expect("mkdir");
    let with = write_config(&d.join("a"), &config("build = \"always\"\ndims = 64"));
    let without = write_config(&d.join("b"), &config("build = \"never\"\ndims = 64"));
    let (db_ix, db_plain) = (d.join("ix.db"), d.join("plain.db"));
    run_ok(&["build-db", "--config", s(&with), "--out", s(&db_ix)]);
    run_ok(&["build-db", "--config", s(&without), "--out", s(&db_plain)]);
    let info = run_ok(&["db-info", s(&db_ix)]);
    assert!(info.contains("PCA-whitened to 64 dims"), "db-info: {info}");
    let ix = Database::open(&db_ix).expect("open");
    let layout = ix.manifest.index.expect("index in the manifest");
    assert_eq!(layout.entries, ix.retrievable().len());
    assert!(Database::open(&db_plain).expect("open").index().is_none());

    // index-db adds the same index to the database built without one: the build is deterministic.
    let added = d.join("added.db");
    let out = run_ok(&[
        "index-db",
        "--db",
        s(&db_plain),
        "--out",
        s(&added),
        "--dims",
        "64",
    ]);
    assert!(out.contains("views indexed"), "index-db: {out}");
    let a = std::fs::read(added.join("index.bin")).expect("index.bin");
    assert_eq!(
        a,
        std::fs::read(db_ix.join("index.bin")).expect("index.bin")
    );
    assert!(geoloc(&["db-info", s(&added)]).status.success());

    // A simulated flight: the index finds what the exact scan finds.
    let flight = d.join("flight");
    run_ok(&[
        "simulate-flight",
        "--config",
        s(&with),
        "--out",
        s(&flight),
        "--frames",
        "12",
    ]);
    let mut res = Vec::new();
    let mut judged = Vec::new();
    for r in ["exact", "index"] {
        let o = d.join(format!("loc-{r}"));
        run_ok(&[
            "localize",
            "--db",
            s(&db_ix),
            "--queries",
            s(&flight),
            "--out",
            s(&o),
            "--retrieval",
            r,
            "--no-tracking",
        ]);
        let v = summary(&o);
        // Judged from poses.csv and truth.csv, not from the code's own summary.
        let j = judge_run(&db_ix, &o, &flight);
        assert_summary_agrees(&v, &j);
        judged.push(j);
        res.push(v);
    }
    let ok = |k: usize| judged[k].correct;
    let recall3 = |v: &serde_json::Value| v["retrieval"]["recall_at"]["3"].as_f64().unwrap_or(0.0);
    assert!(
        ok(0) >= 8,
        "the exact scan localizes the flight: {:?}",
        judged[0]
    );
    assert!(
        ok(1) + 1 >= ok(0),
        "index {:?} vs exact {:?}",
        judged[1],
        judged[0]
    );
    assert_eq!(judged[1].false_accepts, 0, "{:?}", judged[1]);
    assert!(
        recall3(&res[1]) + 0.1 >= recall3(&res[0]),
        "retrieval recall@3: {} vs {}",
        res[1],
        res[0]
    );

    // Without an index, `--retrieval index` is refused with what to do.
    let o = geoloc(&[
        "localize",
        "--db",
        s(&db_plain),
        "--queries",
        s(&flight),
        "--out",
        s(&d.join("x")),
        "--retrieval",
        "index",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no compact index"),
        "stderr: {err}"
    );

    // An altered index is refused when the database is opened.
    truncate_to_half(&added.join("index.bin"));
    let e = Database::open(&added).err().expect("refused").to_string();
    assert!(e.contains("index.bin"), "{e}");
    // And a bad [index] setting in the area config is a clear error.
    let bad = write_config(d, &config("build = \"sometimes\""));
    let o = geoloc(&[
        "build-db",
        "--config",
        s(&bad),
        "--out",
        s(&d.join("bad.db")),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("build = \"sometimes\"")
            && err.contains("`sometimes`, expected one of `auto`, `always`, `never`"),
        "stderr: {err}"
    );
}
