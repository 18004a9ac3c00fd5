//! `geoloc export`: a run's fixes as GeoJSON, KML and GPX, read back with GDAL/OGR and compared with
//! poses.csv and truth.csv; bad input is a clear error.

use std::collections::BTreeMap;
use std::path::Path;

use geoloc_db_builder::simulate::FlightOptions;
use geoloc_tests::*;

/// A poses.csv row: status, (lat, lon, alt_m) and sigma_h_m.
type PoseCsv = (String, Option<[f64; 3]>, Option<f64>);

/// poses.csv rows by image.
fn poses(path: &Path) -> BTreeMap<String, PoseCsv> {
    let text = std::fs::read_to_string(path).expect("poses.csv");
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).expect("column");
    let (i, st, la, lo, al, sh) = (
        col("image"),
        col("status"),
        col("lat"),
        col("lon"),
        col("alt_m"),
        col("sigma_h_m"),
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let n = |k: usize| f.get(k).and_then(|v| v.parse::<f64>().ok());
            let pos = match (n(la), n(lo), n(al)) {
                (Some(a), Some(b), Some(c)) => Some([a, b, c]),
                _ => None,
            };
            (f[i].to_string(), (f[st].to_string(), pos, n(sh)))
        })
        .collect()
}

/// Metres between two (lat, lon) points (flat-earth, fine at these distances).
fn metres(a: (f64, f64), b: (f64, f64)) -> f64 {
    let dn = (a.0 - b.0) * 111_320.0;
    let de = (a.1 - b.1) * 111_320.0 * a.0.to_radians().cos();
    dn.hypot(de)
}

#[test]
fn a_run_exports_to_geojson_kml_and_gpx_that_ogr_reads_back_as_poses_csv() {
    let tmp = tempfile::tempdir().expect("tmp");
    small_db_and_flight(
        tmp.path(),
        FlightOptions {
            frames: 8,
            ..Default::default()
        },
    );
    let out = tmp.path().join("out");
    let flight = tmp.path().join("flight");
    localize_summary(&tmp.path().join("db"), &flight, &out, &["--no-tracking"]);
    let truth_csv = flight.join("truth.csv");
    let said = run_ok(&["export", s(&out), "--truth", s(&truth_csv)]);
    let p = poses(&out.join("poses.csv"));
    let accepted: Vec<(&String, [f64; 3], f64)> = p
        .iter()
        .filter(|(_, v)| v.0 == "ok")
        .map(|(k, v)| {
            (
                k,
                v.1.expect("accepted with a position"),
                v.2.expect("sigma"),
            )
        })
        .collect();
    assert!(accepted.len() >= 6, "the easy flight localizes: {p:?}");
    assert!(
        said.contains(&format!(
            "{} frames, {} accepted, 8 with truth",
            p.len(),
            accepted.len()
        )),
        "{said}"
    );
    let truth = geoloc_core::queryset::read_truth(&truth_csv).expect("truth");

    // GeoJSON: one feature per frame, a sigma circle per accepted fix, the truth, two tracks.
    let g = ogr_read(&out.join("fixes.geojson"));
    let kind = |k: &str| -> Vec<&OgrFeature> {
        g.iter()
            .filter(|f| f.fields.get("kind").map(String::as_str) == Some(k))
            .collect()
    };
    let fixes = kind("fix");
    assert_eq!(fixes.len(), p.len(), "every frame, rejected ones too");
    for f in &fixes {
        let name = &f.fields["name"];
        let (status, pos, sigma) = &p[name];
        assert_eq!(&f.fields["status"], status, "{name}");
        match pos.filter(|_| status == "ok") {
            Some(q) => {
                assert_eq!(f.points.len(), 1, "{name}: {f:?}");
                let (lon, lat, z) = f.points[0];
                // Longitude first (RFC 7946), to the digits poses.csv has.
                assert!(
                    (lat - q[0]).abs() < 1e-8 && (lon - q[1]).abs() < 1e-8,
                    "{name}: {f:?} vs {q:?}"
                );
                assert!((z - q[2]).abs() < 1e-3, "{name}: height {z} vs {}", q[2]);
                let s: f64 = f.fields["sigma_h_m"].parse().expect("sigma");
                assert!((s - sigma.expect("sigma")).abs() < 1e-6);
                let err: f64 = f.fields["err_h_m"].parse().expect("err_h_m");
                let t = &truth[name.as_str()];
                let want = metres((q[0], q[1]), (t.lat, t.lon));
                assert!((err - want).abs() < 0.05, "{name}: err_h_m {err} vs {want}");
            }
            None => assert!(
                f.points.is_empty(),
                "a rejected frame has no position: {f:?}"
            ),
        }
    }
    let circles = kind("sigma1");
    assert_eq!(circles.len(), accepted.len());
    for c in &circles {
        let (_, pos, sigma) = &p[&c.fields["name"]];
        let (q, r) = (pos.expect("pos"), sigma.expect("sigma"));
        assert!(c.points.len() >= 36, "{c:?}");
        for &(lon, lat, _) in &c.points {
            let d = metres((lat, lon), (q[0], q[1]));
            assert!(
                (d - r).abs() < 0.01 * r + 0.01,
                "{}: ring at {d} m, sigma_h {r}",
                c.fields["name"]
            );
        }
    }
    assert_eq!(kind("truth").len(), 8);
    let track = kind("track");
    assert_eq!(track.len(), 1);
    assert_eq!(track[0].points.len(), accepted.len());
    assert_eq!(kind("truth_track").len(), 1);

    // KML: the same fixes (accepted only), as placemarks in a folder each.
    let k = ogr_read(&out.join("fixes.kml"));
    let kml_fixes: Vec<&OgrFeature> = k.iter().filter(|f| f.layer == "fixes").collect();
    assert_eq!(kml_fixes.len(), accepted.len(), "{k:?}");
    for f in kml_fixes {
        let name = &f.fields["Name"];
        let q = p[name].1.expect("pos");
        let (lon, lat, _) = f.points[0];
        assert!(
            (lat - q[0]).abs() < 1e-8 && (lon - q[1]).abs() < 1e-8,
            "{name}"
        );
    }
    assert_eq!(
        k.iter().filter(|f| f.layer == "sigma1").count(),
        accepted.len()
    );
    assert_eq!(k.iter().filter(|f| f.layer == "truth").count(), 8);

    // GPX: waypoints with their heights as ele, and the two tracks.
    let x = ogr_read(&out.join("fixes.gpx"));
    let wpt: Vec<&OgrFeature> = x.iter().filter(|f| f.layer == "waypoints").collect();
    assert_eq!(wpt.len(), accepted.len());
    for f in wpt {
        let name = &f.fields["name"];
        let q = p[name].1.expect("pos");
        let (lon, lat, _) = f.points[0];
        assert!(
            (lat - q[0]).abs() < 1e-8 && (lon - q[1]).abs() < 1e-8,
            "{name}"
        );
        let ele: f64 = f.fields["ele"].parse().expect("ele");
        assert!((ele - q[2]).abs() < 1e-3, "{name}: ele {ele} vs {}", q[2]);
        assert!(f.fields["desc"].contains("sigma_h_m="), "{f:?}");
    }
    let tracks: Vec<&OgrFeature> = x.iter().filter(|f| f.layer == "tracks").collect();
    assert_eq!(tracks.len(), 2, "fixes and truth");
    assert_eq!(tracks[0].points.len(), accepted.len());
    assert_eq!(tracks[1].points.len(), 8);
}

#[test]
fn export_of_bad_input_is_a_clear_error() {
    let tmp = tempfile::tempdir().expect("tmp");
    let o = geoloc(&["export", s(tmp.path())]);
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("has no poses.csv"), "{err}");

    let head = "image,status,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg,inliers,candidate,latency_ms,sigma_h_m,sigma_v_m\n";
    for (rows, says) in [
        ("a.jpg,ok,47.3,nan,400,0,90,0,30,1,10,1,1\n", "line 2"),
        ("a.jpg,ok,,,,,,,,,,,\n", "without a position"),
        ("a.jpg,ok,97.3,8.5,400,0,90,0,30,1,10,1,1\n", "out of range"),
    ] {
        std::fs::write(tmp.path().join("poses.csv"), format!("{head}{rows}")).expect("write");
        let o = geoloc(&["export", s(tmp.path())]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{rows}: {err}");
        assert!(
            err.contains(says) && !err.contains("panicked"),
            "{rows}: {err}"
        );
    }
    // A western longitude is a value, and a truth file naming other images is refused.
    std::fs::write(
        tmp.path().join("poses.csv"),
        format!("{head}a.jpg,ok,30.17,-98.09,400,0,90,0,30,1,10,1,1\n"),
    )
    .expect("write");
    std::fs::write(
        tmp.path().join("t.csv"),
        "image,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg\nb.jpg,30.17,-98.09,400,,,\n",
    )
    .expect("write");
    let o = geoloc(&[
        "export",
        s(tmp.path()),
        "--truth",
        s(&tmp.path().join("t.csv")),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("no image of"), "{err}");
    let o = geoloc(&["export", s(tmp.path()), "--format", "shp"]);
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    run_ok(&["export", s(tmp.path()), "--format", "geojson"]);
    let g: Vec<OgrFeature> = ogr_read(&tmp.path().join("fixes.geojson"))
        .into_iter()
        .filter(|f| f.fields.get("kind").map(String::as_str) == Some("fix"))
        .collect();
    let (lon, lat, _) = g[0].points[0];
    assert!(
        (lon + 98.09).abs() < 1e-9 && (lat - 30.17).abs() < 1e-9,
        "{g:?}"
    );
}
