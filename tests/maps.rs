//! Map loading through GDAL: CRS and unit handling against files of known truth, real Autzen data in
//! two CRSs, and clear errors for bad rasters.

use geoloc_core::maploader::{load_gdal, write_geotiff};
use geoloc_core::synth::{generate, SynthParams};
use geoloc_tests::*;

fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p) as usize]
}

#[test]
fn geotiffs_in_metres_and_feet_load_back_to_the_same_map() {
    let tmp = tempfile::tempdir().expect("tmp");
    let truth = generate(&SynthParams {
        size_m: 240.0,
        ..SynthParams::default()
    });
    let o = truth.frame.origin;
    // Metres; feet across (heights in metres); feet across and up (the band's unit "ft").
    for units in ["m", "ft", "ft-z"] {
        let (op, dp) = (
            tmp.path().join(format!("o_{units}.tif")),
            tmp.path().join(format!("d_{units}.tif")),
        );
        write_geotiff(&truth, &op, &dp, units).expect("write");
        let m =
            load_gdal(&op, &dp, (o.lat_deg, o.lon_deg), (-90.0, -90.0, 90.0, 90.0)).expect("load");
        assert!(
            (m.terrain.res - 1.0).abs() < 0.01,
            "{units}: terrain res {}",
            m.terrain.res
        );
        assert!(
            (m.texture.res - 0.3).abs() < 0.01,
            "{units}: texture res {}",
            m.texture.res
        );
        let mut dh = Vec::new();
        for r in (0..m.terrain.height).step_by(3) {
            for c in (0..m.terrain.width).step_by(3) {
                let (x, y) = m.terrain.centre(c, r);
                if let (Some(a), Some(b)) = (truth.terrain.sample(x, y), m.terrain.sample(x, y)) {
                    dh.push((a - b).abs());
                }
            }
        }
        assert!(dh.len() > 2000);
        assert!(
            percentile(dh.clone(), 0.5) < 0.02,
            "{units}: median height error {}",
            percentile(dh.clone(), 0.5)
        );
        assert!(
            percentile(dh.clone(), 0.9) < 0.3,
            "{units}: p90 height error {}",
            percentile(dh, 0.9)
        );
        let mut dc = Vec::new();
        for r in (0..m.texture.height).step_by(7) {
            for c in (0..m.texture.width).step_by(7) {
                let (x, y) = m.texture.centre(c, r);
                if let Some(t) = truth.texture.sample_rgb(x, y) {
                    let got = m.texture.at(c, r);
                    assert_eq!(got[3], 255, "{units}: valid texture marked invalid");
                    dc.push(
                        (0..3)
                            .map(|k| (got[k] as f64 - t[k] as f64).abs())
                            .sum::<f64>()
                            / 3.0,
                    );
                }
            }
        }
        assert!(
            percentile(dc.clone(), 0.5) < 1.0,
            "{units}: median colour error {}",
            percentile(dc.clone(), 0.5)
        );
        assert!(
            percentile(dc.clone(), 0.95) < 12.0,
            "{units}: p95 colour error {}",
            percentile(dc, 0.95)
        );
    }
}

#[test]
fn bad_rasters_get_clear_errors() {
    let tmp = tempfile::tempdir().expect("tmp");
    let truth = generate(&SynthParams {
        size_m: 100.0,
        ..SynthParams::default()
    });
    let (op, dp) = (tmp.path().join("o.tif"), tmp.path().join("d.tif"));
    write_geotiff(&truth, &op, &dp, "m").expect("write");
    let o = truth.frame.origin;
    let origin = (o.lat_deg, o.lon_deg);
    let missing = tmp.path().join("missing.tif");
    let e = load_gdal(&missing, &dp, origin, (-10.0, -10.0, 10.0, 10.0))
        .err()
        .expect("missing");
    assert!(e.to_string().contains("does not exist"), "{e}");
    let junk = tmp.path().join("junk.tif");
    std::fs::write(&junk, b"II*\0 this is not a tiff").expect("write");
    let e = load_gdal(&op, &junk, origin, (-10.0, -10.0, 10.0, 10.0))
        .err()
        .expect("corrupt");
    assert!(e.to_string().contains("junk.tif"), "{e}");
    let e = load_gdal(&op, &dp, origin, (500.0, 500.0, 600.0, 600.0))
        .err()
        .expect("outside");
    assert!(e.to_string().contains("outside the maps"), "{e}");
    // A DEM 10 km away does not overlap the ortho.
    let far = generate(&SynthParams {
        size_m: 100.0,
        origin: geoloc_core::geodesy::Geodetic {
            lat_deg: o.lat_deg + 0.1,
            lon_deg: o.lon_deg,
            alt_m: 0.0,
        },
        ..SynthParams::default()
    });
    let (op2, dp2) = (tmp.path().join("o2.tif"), tmp.path().join("d2.tif"));
    write_geotiff(&far, &op2, &dp2, "m").expect("write");
    let e = load_gdal(&op, &dp2, origin, (-10.0, -10.0, 10.0, 10.0))
        .err()
        .expect("no overlap");
    assert!(e.to_string().contains("do not overlap"), "{e}");
    // A truncated GeoTIFF.
    let bytes = std::fs::read(&op).expect("read");
    let trunc = tmp.path().join("trunc.tif");
    std::fs::write(&trunc, &bytes[..bytes.len() / 3]).expect("write");
    let e = load_gdal(&trunc, &dp, origin, (-40.0, -40.0, 40.0, 40.0))
        .err()
        .expect("truncated");
    assert!(e.to_string().contains("trunc.tif"), "{e}");
}

/// The same real photo in UTM (metres) and in Oregon Lambert (international feet) must resample to
/// the same ENU texture.
#[test]
fn autzen_ortho_in_two_crs_agree() {
    let Some(shared) = require_shared() else {
        return;
    };
    let d = shared.join("data/autzen");
    // The centre of the DSM, 44.0569 N 123.0683 W (Autzen Stadium).
    let origin = (44.0569, -123.0683);
    let region = (-150.0, -150.0, 150.0, 150.0);
    let a = load_gdal(
        &d.join("ortho_0.3m_utm10n.tif"),
        &d.join("dsm_1m_utm10n.tif"),
        origin,
        region,
    )
    .expect("utm");
    let b = load_gdal(
        &d.join("ortho_1ft_oregon_lambert.tif"),
        &d.join("dsm_1m_utm10n.tif"),
        origin,
        region,
    )
    .expect("lambert");
    assert!(
        (a.texture.res - 0.3).abs() < 0.02,
        "utm res {}",
        a.texture.res
    );
    assert!(
        (b.texture.res - 0.3048).abs() < 0.02,
        "lambert res {}",
        b.texture.res
    );
    let (lo, hi) = a.terrain.min_max().expect("heights");
    assert!(
        lo > 100.0 && hi < 200.0,
        "Autzen heights are about 130 m: {lo}..{hi}"
    );
    let gray = |p: [f32; 3]| (p[0] + p[1] + p[2]) as f64 / 3.0;
    let (mut diffs, mut shifted) = (Vec::new(), Vec::new());
    for r in (0..a.texture.height).step_by(5) {
        for c in (0..a.texture.width).step_by(5) {
            let (x, y) = a.texture.centre(c, r);
            if let (Some(p), Some(q), Some(s)) = (
                a.texture.sample_rgb(x, y),
                b.texture.sample_rgb(x, y),
                b.texture.sample_rgb(x + 3.0, y),
            ) {
                diffs.push((gray(p) - gray(q)).abs());
                shifted.push((gray(p) - gray(s)).abs());
            }
        }
    }
    assert!(diffs.len() > 10_000);
    let (m, ms) = (percentile(diffs, 0.5), percentile(shifted, 0.5));
    // Same place: small differences (JPEG and resampling); 3 m off: much larger.
    assert!(m < 6.0, "median grey difference {m}");
    assert!(
        ms > 2.0 * m,
        "a 3 m shift should differ far more ({ms} vs {m})"
    );
}

/// A small database over the real Autzen maps through the whole builder: every view has keypoints
/// whose 3D points lie on the DSM surface.
#[test]
fn autzen_database_points_lie_on_the_dsm() {
    let Some(shared) = require_shared() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let text = std::fs::read_to_string(repo_root().join("perf/autzen.toml"))
        .expect("perf/autzen.toml")
        .replace("../../shared", &shared.display().to_string())
        .replace("spacing_m = 20.0", "spacing_m = 200.0")
        .replace("heading_step_deg = 30.0", "heading_step_deg = 90.0")
        .replace("local = \"xfeat\"", "local = \"orb\"");
    let cfg = geoloc_db_builder::AreaConfig::from_str(&text, tmp.path()).expect("config");
    let out = tmp.path().join("autzen.db");
    geoloc_db_builder::build(
        &cfg,
        &geoloc_db_builder::BuildOptions {
            out: out.clone(),
            ..Default::default()
        },
    )
    .expect("build");
    let db = geoloc_core::db::Database::open(&out).expect("open");
    assert_eq!(db.len(), 9 * 4);
    let cam = cfg.camera().expect("camera");
    let map = geoloc_db_builder::load_map(&cfg, &cam).expect("map");
    let mut off = Vec::new();
    for i in 0..db.len() {
        let k = db.keypoints(i);
        assert!(k.len() > 300, "view {i}: {} keypoints", k.len());
        for p in k.iter().step_by(10) {
            if let Some(h) = map.terrain.sample(p.x as f64, p.y as f64) {
                off.push((h - p.z as f64).abs());
            }
        }
    }
    // Points come from the rendered mesh: on the DSM surface up to its triangulation (1 m cells).
    assert!(
        percentile(off.clone(), 0.5) < 0.05,
        "median {}",
        percentile(off.clone(), 0.5)
    );
    assert!(
        percentile(off.clone(), 0.9) < 0.5,
        "p90 {}",
        percentile(off, 0.9)
    );
}
